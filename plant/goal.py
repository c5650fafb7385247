"""What the plant learns of the goal, so that its log and its result say how a run is doing (docs/design.md,
"Plant"): the waypoint list the leader announces in its ``waypoints`` events, and the tip's distance to
the last waypoint of it.

The plant does not control anything with it: the target stays the leader's alone.  On the open bus
anyone can publish an event that claims to come from the leader, so these figures are what the bus
said, the same as a recorder's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from bus_config.wire.codec import waypoints_from_event


def tip_distance(tip: Sequence[float], point: Sequence[float]) -> float:
    """``|tip - point|`` (cm)."""
    return math.sqrt(sum((a - b) * (a - b) for a, b in zip(tip, point, strict=True)))


class GoalWatch:
    """The leader's announced waypoints and gamma; the error to the final waypoint and whether it is within gamma."""

    def __init__(self) -> None:
        self.waypoints: list[list[float]] | None = None
        self.gamma: float | None = None

    def on_event(self, event: Any) -> bool:
        """Take a leader ``waypoints`` event (any other event is not about the goal); whether it changed it."""
        if event.source != "leader" or event.kind != "waypoints":
            return False
        points = waypoints_from_event(event.detail, self.waypoints)
        if not points or any(len(p) != 3 or not all(map(math.isfinite, p)) for p in points):
            return False
        changed = points != self.waypoints
        self.waypoints = points
        gamma = _gamma(event.detail)
        if gamma is not None:
            self.gamma = gamma
        return changed

    @property
    def final(self) -> list[float] | None:
        """The last waypoint, the one a run ends at (None: no announcement heard)."""
        return self.waypoints[-1] if self.waypoints else None

    def error(self, tip: Sequence[float]) -> float | None:
        """The tip's distance to the final waypoint (None: no announcement heard)."""
        final = self.final
        return None if final is None else tip_distance(tip, final)

    def converged(self, tip: Sequence[float]) -> bool | None:
        """Whether the tip is within gamma of the final waypoint (None: not known)."""
        error = self.error(tip)
        return None if error is None or self.gamma is None else error < self.gamma

    def result(self, tip: Sequence[float] | None) -> dict:
        """``final_target``, ``final_error`` and ``converged`` for the plant's result (None where not known)."""
        if tip is None:
            return {"final_target": self.final, "final_error": None, "converged": None}
        return {"final_target": self.final, "final_error": self.error(tip), "converged": self.converged(tip)}


def _gamma(detail: str) -> float | None:
    import json

    try:
        value = json.loads(detail).get("gamma")
    except (ValueError, AttributeError):
        return None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0:
        return float(value)
    return None
