"""``concord sim``'s progress on stderr, for a run long enough to need it (a clock given, so tests set the time)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import IO, Any

from bus_config import defaults as D
from tip_leader.law import error_norm_floats, tip_error_floats

#: ticks between two looks at the clock (a look costs about as much as a small chain's tick)
LOOK_EVERY = 64


class SimProgress:
    """A ``simulate(progress=...)`` callback: every ``every`` s of wall time (none in a run shorter than that),
    one line with the tick, the sim time, the waypoints reached and the error to the active one."""

    def __init__(self, ticks: int, dt: float, waypoints: int, *, every: float = D.PROGRESS_EVERY,
                 clock: Callable[[], float] = time.monotonic, out: IO[str] | None = None) -> None:
        self.ticks, self.dt, self.waypoints, self.every, self.clock = ticks, dt, waypoints, every, clock
        self.out = out
        self.next_at = clock() + every
        self.lines = 0

    def __call__(self, k: int, tip: Any, switcher: Any) -> None:
        if k % LOOK_EVERY or self.clock() < self.next_at:
            return
        self.next_at = self.clock() + self.every
        self.lines += 1
        error = error_norm_floats(tip_error_floats(list(map(float, tip)), switcher.target_floats))  # |E|, eq. 5
        print(f"concord sim: tick {k} of {self.ticks}, sim {k * self.dt:.2f} s, waypoints reached "
              f"{switcher.reached}/{self.waypoints}, |E| {error:.3g} cm", file=self.out or sys.stderr, flush=True)
