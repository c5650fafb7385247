"""The cycle collector's pauses in a process, as its adapter sees them (docs/design.md, "The cycle collector").

A collection holds the GIL: no thread of the process runs Python until it ends.  :class:`GcWatch` notes
when each one began and ended, on the adapter's clock, so that a process can say how many of its late
periods fell in one (:func:`overlapping`).  It belongs to the adapter, not to a core: it reads a clock.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable, Iterable
from typing import Any

from bus_config import defaults as D

#: pauses shorter than this are counted but not kept: alone they make no deadline miss at the highest realtime
#: rate (half its period is 0.5 ms), and the young collections of a long run would fill the list
MIN_KEPT_PAUSE_S = 1e-4


def in_pauses(interval: tuple[float, float], pauses: list[tuple[float, float]]) -> bool:
    """Whether ``interval`` ``(begin, end)`` shares some time with a pause ``(begin, end)``; ``pauses`` in order
    of their beginning, as :class:`GcWatch` keeps them (only those that began before the interval ended can)."""
    from bisect import bisect_left

    begin, end = interval
    k = bisect_left(pauses, (end, -float("inf")))  # the pauses that began before this interval ended
    return any(pauses[j][1] > begin for j in range(k))


def overlapping(intervals: Iterable[tuple[float, float]], pauses: list[tuple[float, float]]) -> int:
    """How many of ``intervals`` share some time with a pause (:func:`in_pauses`)."""
    return sum(in_pauses(interval, pauses) for interval in intervals)


class GcWatch:
    """Counts the collections of each generation from :meth:`install` on, with their longest and total time,
    and keeps the first ``keep`` of them that took :data:`MIN_KEPT_PAUSE_S` or more, as ``(begin, end)`` on
    ``clock``."""

    def __init__(self, clock: Callable[[], float] = time.monotonic, keep: int = D.LATE_NOTED) -> None:
        self.clock, self.keep = clock, keep
        self.counts = [0, 0, 0]
        self.longest = self.total = 0.0
        self.pauses: list[tuple[float, float]] = []
        self._began: float | None = None
        self._installed = False

    def install(self) -> GcWatch:
        if not self._installed:
            gc.callbacks.append(self._on_gc)
            self._installed = True
        return self

    def remove(self) -> None:
        if self._installed:
            gc.callbacks.remove(self._on_gc)
            self._installed = False

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        now = self.clock()
        if phase == "start":
            self._began = now
            return
        began, self._began = self._began, None
        if began is None:  # installed during a collection
            return
        gen = int(info.get("generation", 2))
        self.counts[min(max(gen, 0), 2)] += 1
        took = now - began
        self.total += took
        self.longest = max(self.longest, took)
        if took >= MIN_KEPT_PAUSE_S and len(self.pauses) < self.keep:
            self.pauses.append((began, now))

    def figures(self) -> dict[str, Any]:
        """The counts by generation, and the longest and total pause in ms."""
        return {"gc_collections": list(self.counts), "gc_longest_ms": self.longest * 1e3,
                "gc_total_ms": self.total * 1e3}

    def overlapping(self, intervals: Iterable[tuple[float, float]]) -> int:
        """How many of ``intervals`` (on this watch's clock) a collection it kept fell in."""
        return overlapping(intervals, self.pauses)

    def in_pause(self, interval: tuple[float, float]) -> bool:
        """Whether a collection it kept fell in ``interval``."""
        return in_pauses(interval, self.pauses)
