"""The tip leader: the tip-error term, waypoint switching and trajectories."""
