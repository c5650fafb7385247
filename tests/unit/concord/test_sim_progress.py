"""``concord sim``'s progress lines (concord/cli/sim_progress.py), on a fake clock."""

from __future__ import annotations

import io

import numpy as np
from fake_clock import FakeClock

from concord.cli.sim_progress import LOOK_EVERY, SimProgress
from tip_leader.law import Switcher


def test_a_line_every_period_and_none_before_the_first() -> None:
    """A line only once ``every`` s have passed since the start (a short run prints none), then once per period,
    at a tick the clock is looked at; the error is |tip - active waypoint| (a 3-4-5 triangle: 5 cm)."""
    clock, out = FakeClock(), io.StringIO()
    switcher = Switcher(np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]]), 0.01)
    switcher.active = switcher.reached = 1
    progress = SimProgress(1000, 0.01, 2, every=5.0, clock=clock, out=out)
    tip = np.zeros(3)
    for k in range(3 * LOOK_EVERY):
        clock.now = 4.9 * k / (3 * LOOK_EVERY)  # under 5 s throughout
        progress(k, tip, switcher)
    assert out.getvalue() == ""
    clock.now = 5.0
    progress(LOOK_EVERY + 1, tip, switcher)  # not a tick the clock is looked at
    assert out.getvalue() == ""
    progress(4 * LOOK_EVERY, tip, switcher)
    clock.now = 9.9
    progress(5 * LOOK_EVERY, tip, switcher)  # within the period after that line
    assert out.getvalue().splitlines() == [
        f"concord sim: tick {4 * LOOK_EVERY} of 1000, sim {4 * LOOK_EVERY * 0.01:.2f} s, waypoints reached 1/2, "
        "|E| 5 cm"]
    clock.now = 10.0
    progress(6 * LOOK_EVERY, tip, switcher)
    assert len(out.getvalue().splitlines()) == 2 and progress.lines == 2
