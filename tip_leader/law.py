"""The tip leader's law: the error term of eq. 5-6 and the switching rule of eq. 7-9."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Array = np.ndarray


def tip_error(tip: Array, target: Array) -> Array:
    """Eq. 5: ``E = Gp_tip - Gp_d``."""
    return tip - target


def leader_term(R_end: Array, error: Array, gain: float) -> Array:
    """Eq. 6: the end segment's extra input ``-R_N^T K E``, expressed in frame N."""
    ke = gain * error
    return -(R_end[0, :] * ke[0] + R_end[1, :] * ke[1] + R_end[2, :] * ke[2])


def error_norm(error: Array) -> float:
    """Euclidean norm of the tip error, in a fixed summation order."""
    return float(np.sqrt(error[0] * error[0] + error[1] * error[1] + error[2] * error[2]))


def dwell_time(gain: float, gamma: float, error_at_switch: float) -> float:
    """Eq. 37: time to shrink ``|E_l|`` to ``gamma`` under ``Edot = -K E``."""
    if error_at_switch <= gamma:
        return 0.0
    return -np.log(gamma / error_at_switch) / gain


@dataclass
class Switcher:
    """Eq. 7-9: hold waypoint l until ``|E^(l)| < gamma``, then move to l+1.

    ``active`` is the index of the waypoint being tracked; ``reached`` counts
    the waypoints whose gamma ball the tip has entered.  The last waypoint is
    held after it is reached (regulation).
    """

    waypoints: Array
    gamma: float
    active: int = 0
    reached: int = 0

    @property
    def target(self) -> Array:
        return self.waypoints[self.active]

    @property
    def done(self) -> bool:
        return self.reached >= len(self.waypoints)

    def update(self, tip: Array) -> bool:
        """Feed one tip sample; return True when the active waypoint changes."""
        if self.done:
            return False
        if error_norm(tip_error(tip, self.target)) < self.gamma:
            self.reached += 1
            if self.active + 1 < len(self.waypoints):
                self.active += 1
                return True
        return False
