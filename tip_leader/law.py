"""The tip leader's law: the error term of eq. 5-6 and the switching rule of eq. 7-9."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

Array = np.ndarray
#: What the float versions below compute on: floats (the leader's process), or one array per component
#: (``concord.sim.pcc``, a batch of runs: the same operations elementwise).
Num = TypeVar("Num", float, Array)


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


# The same three on plain floats, for the leader process: the same operations in the same order,
# so the same bits (tests/unit/tip_leader/test_law.py), without numpy's per-call cost on 3-vectors.


def tip_error_floats(tip: Sequence[Num] | Array, target: Sequence[Num]) -> list[Num]:
    """Eq. 5 on floats (``tip_error``); ``tip`` may be an array (:meth:`Switcher.update`)."""
    return [tip[0] - target[0], tip[1] - target[1], tip[2] - target[2]]


def leader_term_floats(r_end: Sequence[Num], error: Sequence[Num], gain: float | Num) -> list[Num]:
    """Eq. 6 on floats (``leader_term``); ``r_end`` is ``R_N``'s nine entries, row-major."""
    k0, k1, k2 = gain * error[0], gain * error[1], gain * error[2]
    return [-(r_end[j] * k0 + r_end[3 + j] * k1 + r_end[6 + j] * k2) for j in range(3)]


def error_norm_floats(error: Sequence[float]) -> float:
    """``error_norm`` on floats."""
    return math.sqrt(error[0] * error[0] + error[1] * error[1] + error[2] * error[2])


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
    def target_floats(self) -> list[float]:
        """The active waypoint as three floats."""
        return self.waypoints[self.active].tolist()

    @property
    def done(self) -> bool:
        return self.reached >= len(self.waypoints)

    def update(self, tip: Array | Sequence[float]) -> bool:
        """Feed one tip sample (an array or three floats); return True when the active waypoint changes."""
        if self.done:
            return False
        if error_norm_floats(tip_error_floats(tip, self.target_floats)) < self.gamma:
            self.reached += 1
            if self.active + 1 < len(self.waypoints):
                self.active += 1
                return True
        return False
