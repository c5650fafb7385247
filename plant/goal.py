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
from typing import TYPE_CHECKING, Any

from bus_config.wire.codec import BadMessage
from bus_config.wire.waypoints import Announcements

if TYPE_CHECKING:
    from bus_config.node.guards import RejectCounter


def tip_distance(tip: Sequence[float], point: Sequence[float]) -> float:
    """``|tip - point|`` (cm)."""
    return math.sqrt(sum((a - b) * (a - b) for a, b in zip(tip, point, strict=True)))


class GoalWatch:
    """The leader's announced waypoints and gamma; the error to the final waypoint and whether it is within gamma.

    The parts of the announcements are put together by :class:`Announcements` (in place, each event's
    JSON parsed once); a part it refuses is counted by ``rejects``, if given, under its reason.
    """

    def __init__(self, rejects: RejectCounter | None = None) -> None:
        self.announced = Announcements()
        self.rejects = rejects

    @property
    def waypoints(self) -> list[list[float]] | None:
        """The announced list as received so far (None: no announcement heard)."""
        return self.announced.points or None

    @property
    def gamma(self) -> float | None:
        """The leader's switching radius as last announced (None: not heard)."""
        return self.announced.gamma

    def on_event(self, event: Any, now: float = 0.0) -> bool:
        """Take a leader ``waypoints`` event (any other event is not about the goal); whether it completed an
        announcement of a list other than the last one (a new goal to log)."""
        if event.source != "leader" or event.kind != "waypoints":
            return False
        try:
            return self.announced.take(event.detail).new
        except BadMessage as exc:
            if self.rejects is not None:
                self.rejects.reject(exc.reason, str(exc), now)
            return False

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
