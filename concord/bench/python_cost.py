"""The Python of concord's cores a tick, on the loopback bus (docs/bench_loop.md, "Where concord's time goes").

The loopback bus (``concord.sim.loopback``) runs the plant, the agents and the leader in one
process, fed the same bytes as in a distributed run, so no message crosses a process and no
thread is woken: what a tick takes there is the work of the cores themselves (decode, validate,
the law, the shape term, the step, encode).  Each core's inputs are timed as they are fed, by the
wall clock (one thread: on an otherwise idle machine, its CPU); ``rest_ms`` is the rest of the run:
the loopback bus's queue and delivery, which a real bus replaces with zenoh's, the timing itself and
the plant's closing figures.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from concord.config import make_config
from concord.sim.loopback import LoopbackRun

#: a core's inputs once it has started, each timed (bus_config/node/core.py; ``start`` came with the bus's ``add``)
INPUTS = ("on_message", "on_timer", "on_liveliness", "on_matched", "on_query", "on_stop")


def _timed(method: Callable[..., Any], role: str, spent: dict[str, float]) -> Callable[..., Any]:
    def call(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return method(*args, **kwargs)
        finally:
            spent[role] += time.perf_counter() - t0

    return call


def time_inputs(core: Any, role: str, spent: dict[str, float]) -> None:
    """From now on, every input of ``core`` adds its time to ``spent[role]``."""
    spent.setdefault(role, 0.0)
    for name in INPUTS:
        method = getattr(core, name, None)
        if method is not None:
            setattr(core, name, _timed(method, role, spent))


def python_per_tick(segments: int, mode: str, ticks: int, dt: float = 0.01, rate: float = 100.0) -> dict:
    """One loopback run of ``ticks`` ticks as ``concord bench loop`` runs concord (``concord.bench.loop``
    ``concord_run``): ms a tick of the plant, all the agents, one agent on average, the leader, the three together
    (``cores_ms``) and the rest (``rest_ms``)."""
    cfg = make_config(None, {"segments": segments, "duration": ticks * dt, "dt": dt, "mode": mode, "rate": rate})
    run = LoopbackRun(cfg, cfg.waypoints())
    spent: dict[str, float] = {}
    time_inputs(run.plant, "plant", spent)
    time_inputs(run.leader, "leader", spent)
    for agent in run.agents.values():
        time_inputs(agent, "agents", spent)
    t0 = time.perf_counter()
    result = run.run()
    wall = time.perf_counter() - t0
    done = result["ticks"]
    if not done:
        raise RuntimeError(f"the loopback run of {segments} segments stepped no tick ({result.get('status')})")
    ms = {role: 1e3 * s / done for role, s in spent.items()}
    cores = ms["plant"] + ms["agents"] + ms["leader"]
    return {"segments": segments, "ticks": done, "plant_ms": ms["plant"], "agents_ms": ms["agents"],
            "agent_ms": ms["agents"] / segments, "leader_ms": ms["leader"], "cores_ms": cores,
            "rest_ms": max(0.0, 1e3 * wall / done - cores)}
