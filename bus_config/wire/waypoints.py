"""The leader's ``waypoints`` events, parsed and put together (docs/design.md, "Leader").

The leader announces its waypoint list in parts, each an event
``{"waypoints": [[x, y, z], ...], "start", "total", "gain", "gamma"[, "repeated"]}``: ``start`` is the
index of the part's first point, ``total`` the list's length.  Every consumer (the plant's goal, the
recorder's scene and Rerun view, the launcher's target changes, a run log) takes them through one
:class:`Announcements`: it parses each event once, accepts a part only if it restarts the list
(``start`` 0) or continues it (``start`` equal to the points held), keeps the list within
``MAX_WAYPOINTS``, and appends in place, so an announcement costs time linear in its points.  A part it
refuses raises :class:`BadMessage`, whose ``reason`` the caller counts.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from itertools import chain
from typing import Any

from bus_config.defaults import MAX_COORD, MAX_WAYPOINTS
from bus_config.wire.codec import BadMessage


@dataclass(frozen=True, slots=True)
class Part:
    """One ``waypoints`` event, checked: its points, where they start, and what else it says."""

    points: list[list[float]]
    start: int
    total: int | None  # None: the event does not say (the part is the whole list)
    gain: float | None  # None: absent or no finite number
    gamma: float | None  # None: absent or no positive finite number
    repeated: bool  # the leader's repeat of a list announced before (for a recorder that joined late)

    @property
    def end(self) -> int:
        """The index after the part's last point."""
        return self.start + len(self.points)


def _count(value: Any) -> bool:
    return type(value) is int and value >= 0


def _number(value: Any) -> float | None:
    """A JSON number as a finite float (None: no number, not finite, or an integer beyond a float)."""
    if type(value) is float:
        return value if math.isfinite(value) else None
    if type(value) is int:
        try:
            return float(value)
        except OverflowError:  # JSON integers have any number of digits
            return None
    return None


def _point(w: Any) -> list[float]:
    if not isinstance(w, list) or len(w) != 3:
        raise BadMessage("size", "waypoints event: a waypoint is not a list of 3 numbers")
    x, y, z = w
    point = [_number(x), _number(y), _number(z)]
    if None in point:
        raise BadMessage("nonfinite", f"waypoints event: a waypoint {str(w)[:80]} is not 3 finite numbers")
    if not all(abs(c) <= MAX_COORD for c in point):  # type: ignore[arg-type]
        raise BadMessage("range", f"waypoints event: a waypoint coordinate beyond {MAX_COORD:g} cm")
    return point  # type: ignore[return-value]


def _points(raw: list) -> list[list[float]]:
    """The part's points checked: each 3 finite numbers within MAX_COORD.  Floats all (the leader's): the
    parsed lists themselves; else each point made of floats."""
    if all(type(w) is list and len(w) == 3 for w in raw):
        flat = list(chain.from_iterable(raw))
        if all(type(c) is float for c in flat) and all(map(math.isfinite, flat)):
            if max(map(abs, flat)) > MAX_COORD:
                raise BadMessage("range", f"waypoints event: a waypoint coordinate beyond {MAX_COORD:g} cm")
            return raw
    return [_point(w) for w in raw]


def parse_part(detail: str, limit: int = MAX_WAYPOINTS) -> Part:
    """The part a ``waypoints`` event's detail carries (its JSON parsed once), or :class:`BadMessage`."""
    try:
        d = json.loads(detail)
    except (ValueError, RecursionError) as exc:  # bad JSON; JSON nested deeper than the parser goes
        raise BadMessage("parse", f"waypoints event: {str(exc)[:80]}") from None
    if not isinstance(d, dict) or not isinstance(d.get("waypoints"), list):
        raise BadMessage("parse", "waypoints event: no 'waypoints' list")
    start, total, raw = d.get("start", 0), d.get("total"), d["waypoints"]
    if not _count(start) or not (total is None or _count(total)):
        raise BadMessage("value", "waypoints event: 'start' and 'total' must be counts")
    if not raw:
        raise BadMessage("size", "waypoints event: no waypoint")
    if start + len(raw) > limit or (total is not None and total > limit):
        raise BadMessage("size", f"waypoints event: more than the limit of {limit} waypoints")
    gamma = _number(d.get("gamma"))
    return Part(_points(raw), start, total, _number(d.get("gain")),
                gamma if gamma is not None and gamma > 0 else None, d.get("repeated") is True)


@dataclass(frozen=True, slots=True)
class Taken:
    """What an accepted part did."""

    part: Part
    restart: bool  # start 0: a new list
    complete: bool  # the part ends its announcement (``total`` reached, or no ``total`` given)
    same: bool  # the announcement so far repeats the last complete list, point for point
    new: bool  # complete, and not the last complete list again: a new list to log or draw


class Announcements:
    """The waypoint list the ``waypoints`` events announce, put together in place from its parts.

    ``points`` is the newest list as received so far (a restart makes a new list object; a continuation
    extends it); ``complete`` the last list whose announcement ended.  ``compared`` counts the points
    compared with that list (each received point at most once): the whole work is linear in the points.
    """

    def __init__(self, limit: int = MAX_WAYPOINTS) -> None:
        self.limit = limit
        self.points: list[list[float]] = []
        self.complete: list[list[float]] | None = None
        self.gain: float | None = None
        self.gamma: float | None = None
        self.compared = 0
        self._same = False

    def take(self, detail: str) -> Taken:
        """Take one event's detail; :class:`BadMessage` (nothing changed) if its part is refused."""
        part = parse_part(detail, self.limit)
        held = len(self.points)
        restart = part.start == 0
        if not restart and part.start != held:
            raise BadMessage("order", f"waypoints part starts at {part.start}, the list holds {held}")
        if not restart and self.points is self.complete:  # an ended announcement takes no more parts
            raise BadMessage("order", f"waypoints part at {part.start} after the announcement of {held} ended")
        done = self.complete
        same = (restart or self._same) and done is not None and self._matches(done, part)
        if restart:
            self.points = part.points  # the part's own list: no copy
        else:
            self.points.extend(part.points)
        self._same = same
        complete = part.total is None or part.end >= part.total
        new = complete and not (same and done is not None and part.end == len(done))
        if complete:
            self.complete = self.points
        if part.gain is not None:
            self.gain = part.gain
        if part.gamma is not None:
            self.gamma = part.gamma
        return Taken(part, restart, complete, same, new)

    def _matches(self, done: list[list[float]], part: Part) -> bool:
        """Whether ``part`` has the points ``done`` has at its indices (compared one by one, not sliced)."""
        start = part.start
        if part.end > len(done):
            return False
        self.compared += len(part.points)
        return all(done[start + k] == p for k, p in enumerate(part.points))
