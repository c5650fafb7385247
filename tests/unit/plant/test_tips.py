"""The plant's tip log (plant/tips.py): every tick's tip kept bit for bit, and a plant whose ticks leave no
object behind for Python's cycle collector (a list per tick made the collector pause the realtime plant)."""

from __future__ import annotations

import gc
import math
import struct
from typing import Any

import pytest

from concord.config import RunConfig
from concord.sim.loopback import LoopbackRun
from plant.tips import TipLog


def test_the_log_gives_back_every_tip_bit_for_bit() -> None:
    tips = [[0.1, -2.5, 3.0], [math.pi, -0.0, 5e-324], [1e300, -1e-300, 7.0]]
    log = TipLog()
    assert len(log) == 0 and not log and log.tolist() == []
    for tip in tips:
        log.append(tip)
    assert len(log) == 3 and log
    assert log.tolist() == tips and log == tips
    assert [struct.pack("<d", x) for x in log[1]] == [struct.pack("<d", x) for x in tips[1]]  # -0.0 stays -0.0
    assert log[-1] == tips[2] and log[0] == tips[0] and log[-3] == tips[0]
    with pytest.raises(IndexError):
        log[3]
    with pytest.raises(IndexError):
        log[-4]


def test_a_tip_is_three_coordinates() -> None:
    log = TipLog()
    with pytest.raises(ValueError, match="3 coordinates"):
        log.append([1.0, 2.0])
    assert len(log) == 0  # nothing half-written


def _tracked_reachable(root: Any) -> int:
    """The objects the cycle collector tracks that ``root`` reaches (classes, modules and functions aside)."""
    seen: set[int] = set()
    stack, count = [root], 0
    while stack:
        obj = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if not gc.is_tracked(obj) or isinstance(obj, type) or type(obj).__name__ in (
                "module", "function", "builtin_function_or_method", "method"):
            continue
        count += 1
        stack.extend(gc.get_referents(obj))
    return count


@pytest.mark.parametrize("mode, plant", [("realtime", "kinematic"), ("lockstep", "kinematic"),
                                         ("realtime", "pcc"), ("lockstep", "pcc")])
def test_no_core_keeps_an_object_per_tick_for_the_collector(mode: str, plant: str) -> None:
    """At tick 1 000 and at tick 2 000 of one run, the same number of tracked objects held by the plant, the leader
    and every agent (the plant's list per tick held one more each tick: 1 000 more here).  Counted within one run,
    so that nothing the run shares with others (loggers, caches) moves the count.  What is counted is what the
    collector walks, its pauses' cost; objects it does not track (floats, tuples of atoms) cost it nothing."""
    cfg = RunConfig(segments=5, mode=mode, rate=500.0, dt=0.002, duration=5.0, plant=plant, integrator="euler")
    run = LoopbackRun(cfg, cfg.waypoints())
    held: list[dict[str, int]] = []

    def count() -> None:
        gc.collect()  # a collection stops tracking the tuples of atoms it meets: counted after one, counts compare
        held.append({"plant": _tracked_reachable(run.plant), "leader": _tracked_reachable(run.leader),
                     **{f"seg{i}": _tracked_reachable(agent) for i, agent in run.agents.items()}})

    run.on_tick(1000, count)
    run.on_tick(2000, count)
    result = run.run()
    assert result["status"] == "ok" and result["ticks"] == 2500 and len(held) == 2
    assert held[1] == held[0], held  # the 1 000 ticks between left nothing behind in any core


def test_two_logs_are_equal_when_their_tips_are() -> None:
    """Equality is tip for tip, not by length: a log of other tips, or of one more, is another log."""
    a, b, c = TipLog(), TipLog(), TipLog()
    for tip in ([0.0, 1.0, 2.0], [3.0, 4.0, 5.0]):
        a.append(tip)
        b.append(tip)
    c.append([0.0, 1.0, 2.0])
    c.append([3.0, 4.0, 5.5])
    assert a == b and a != c
    assert a == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]] and a != [[0.0, 1.0, 2.0], [3.0, 4.0, 5.5]]
    b.append([6.0, 7.0, 8.0])
    assert a != b
