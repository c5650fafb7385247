"""``concord bench loop``: concord's distributed loop beside the bare loop, the bus floor and the realtime ceiling.

Each repeat runs, for every size, concord in lockstep (the plant, N agents and the leader
as processes, no recorder) and the bare loop (``concord.bench.bare``: the same processes
and messages with none of concord's work), one right after the other in an order that
alternates from repeat to repeat, so each ratio compares two runs a moment apart; after each pair,
the same run's cores on the loopback bus, in one process (``concord.bench.python_cost``), give
concord's own Python a tick.  The bus floor (two processes in ping-pong) runs once per repeat.
With ``--ceiling`` each size then gets its highest sustained realtime rate
(``concord.bench.realtime``), the plant on SCHED_FIFO with ``--rt-priority``.  The report
gives medians and spreads over the repeats (docs/bench_loop.md).
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from bus_config import defaults as D
from concord.bench import stopped
from concord.bench.ab import spread
from concord.bench.bare import bare_loop
from concord.bench.bus import bus_floor, cpu_ceiling, messages_per_tick
from concord.bench.python_cost import python_per_tick
from concord.bench.realtime import ceiling as realtime_ceiling
from concord.bench.realtime import realtime_run
from concord.bench.variants import Variant, variant_from_env
from concord.config import make_config
from concord.launch.launcher import Launch, Launcher, stop_if_interrupted
from concord.sim.vectorised import simulate

RATIO_GOAL = 0.9  # concord's ticks/s over the bare loop's, measured in the same run
RSS_GOAL_MB = 60.0  # an agent's peak resident memory


def _sim_ticks_per_s(cfg) -> float:
    t0 = time.perf_counter()
    simulate(cfg, cfg.waypoints(), record_chords=False, snapshots=2)
    return cfg.ticks / (time.perf_counter() - t0)


def concord_run(segments: int, mode: str, ticks: int, rate: float = 100.0) -> dict:
    """One distributed run of ``ticks`` ticks: ticks/s, tick latency, stale rounds, each process's CPU and RSS."""
    dt = 0.01
    cfg = make_config(None, {"segments": segments, "duration": ticks * dt, "dt": dt, "mode": mode, "rate": rate})
    with tempfile.TemporaryDirectory(prefix="concord-bench-") as tmp:
        launcher = Launcher(cfg, cfg.waypoints(), Launch(run_dir=Path(tmp), monitor=False))
        try:
            summary, code = launcher.run()
        finally:
            stop_if_interrupted(launcher)  # a stop signal in the run, whatever became of the run
        if summary is None:
            raise RuntimeError(f"the benchmark run failed (exit {code})")
        stats = launcher.process_stats()
    agents = [s for name, s in stats.items() if name.startswith("seg")]
    plant = stats.get("plant", {})
    return {
        "ticks": summary["ticks"], "ticks_per_s": summary["ticks_per_s"],
        "tick_p50_ms": plant.get("tick_p50_ms"), "tick_p99_ms": plant.get("tick_p99_ms"),
        "stale_rounds": summary["stale_rounds"],
        "processes": {name: {"cpu_s": s.get("cpu_s"), "max_rss_mb": s.get("max_rss_mb")} for name, s in stats.items()},
        "agent_rss_mb_max": max((s.get("max_rss_mb", 0.0) for s in agents), default=None),
        "agent_cpu_s_mean": sum(s.get("cpu_s", 0.0) for s in agents) / len(agents) if agents else None,
        "plant_cpu_s": plant.get("cpu_s"),
    }


def bench_loop(segments: list[int], mode: str, ticks: int, *, repeats: int = 3, floor_round_trips: int = 2000,
               ceiling_s: float | None = None, concord: Callable[..., dict] = concord_run,
               bare: Callable[..., dict] = bare_loop, floor: Callable[..., dict] = bus_floor,
               ceiling: Callable[..., dict] = realtime_ceiling, rt_priority: int = D.RT_PRIORITY,
               python: Callable[..., dict] = python_per_tick, variant: Variant | None = None,
               progress: Callable[[str], None] | None = None) -> dict:
    """Interleaved pairs of concord and the bare loop per size and repeat, the floor per repeat, each pair
    followed by the Python of concord's cores a tick on the loopback bus, then ceilings (the plant on SCHED_FIFO
    at ``rt_priority`` if it is > 0).  The bare loop and the floor move their messages as ``variant`` says (None: as
    this process's environment gives concord's processes, ``variant_from_env``), so each pair compares like with
    like."""
    variant = variant or variant_from_env()
    pairs: dict[int, list[dict]] = {n: [] for n in segments}
    floors: list[dict] = []
    try:
        for r in range(repeats):
            floors.append(floor(floor_round_trips, variant=variant))
            for n in segments:
                pairs[n].append(_pair(r, n, mode, ticks, concord, bare, python, variant))
                if progress:
                    pair = pairs[n][-1]
                    progress(f"repeat {r + 1} of {repeats}, N = {n}: concord {pair['concord']['ticks_per_s']:.0f} "
                             "ticks/s" + (f", bare {pair['bare']['ticks_per_s']:.0f}" if "bare" in pair else ""))
    except KeyboardInterrupt as stop:  # the pairs that ended, not the one it stopped
        done = [n for n in segments if pairs[n]]
        got = max((len(pairs[n]) for n in done), default=0)  # the repeats begun, the last maybe not ended
        raise stopped(stop, _loop_result(done, pairs, floors, mode, ticks, got, variant, floor_round_trips, sim=False)
                      if done and floors else None) from None
    result = _loop_result(segments, pairs, floors, mode, ticks, repeats, variant, floor_round_trips)
    if ceiling_s is not None:
        on_fifo = {"run": partial(realtime_run, rt_priority=rt_priority)} if rt_priority else {}
        result["ceilings"] = []
        result["rt_priority"] = rt_priority
        try:
            for n, row in zip(segments, result["rows"], strict=True):
                c = ceiling(n, ceiling_s, progress=progress, **on_fifo)
                result["ceilings"].append(c)
                row["realtime_ceiling_hz"] = c["ceiling_hz"]
                row["realtime_bracket_hz"] = c["bracket_hz"]
        except KeyboardInterrupt as stop:  # the pairs, and the ceilings found before it
            raise stopped(stop, result) from None
    return result


def _verdict(row: dict[str, Any]) -> str | None:
    """The row's goal: ``missed`` by a stale round or the RSS whatever the ratio, else ``undecided`` if a pair had
    concord faster than its bare loop, else ``met`` or ``missed`` by the ratio (None: no bare loop beside)."""
    if row["ratio_to_bare"]["median"] is None:
        return None
    if row["stale_rounds"] or not row["meets_rss_goal"]:
        return "missed"
    if row["ratio_above_one"]:
        return "undecided"
    return "met" if row["meets_ratio_goal"] else "missed"


def _pair(r: int, n: int, mode: str, ticks: int, concord: Callable[..., dict], bare: Callable[..., dict],
          python: Callable[..., dict], variant: Variant) -> dict:
    """Repeat ``r``'s pair at N = ``n``: concord and the bare loop, in turn first (lockstep), the ratio, and the
    cores' Python on the loopback bus after them."""
    first_bare = r % 2 == 1 and mode == "lockstep"
    pair: dict = {"repeat": r}
    if first_bare:
        pair["bare"] = bare(n, ticks, variant=variant)
    pair["concord"] = concord(n, mode, ticks)
    if mode == "lockstep" and not first_bare:
        pair["bare"] = bare(n, ticks, variant=variant)
    if "bare" in pair:
        pair["ratio"] = pair["concord"]["ticks_per_s"] / pair["bare"]["ticks_per_s"]
        # a ratio of RATIO_GOAL leaves concord this much more than the bare loop's tick, in ms
        pair["allowance_ms"] = 1e3 / pair["bare"]["ticks_per_s"] * (1.0 / RATIO_GOAL - 1.0)
    pair["python"] = python(n, mode, ticks)
    return pair


def _loop_result(segments: list[int], pairs: dict[int, list[dict]], floors: list[dict], mode: str, ticks: int,
                 repeats: int, variant: Variant, floor_round_trips: int, sim: bool = True) -> dict[str, Any]:
    """The rows of the sizes ``segments`` from their pairs, and the bus floor; ``sim``: each row's in-process
    simulation speed too (seconds of work: a stopped benchmark's rows go without it)."""
    cores = os.cpu_count() or 1
    cpu_per_message = spread([f["cpu_per_message_us"] for f in floors])
    rows = []
    for n in segments:
        ps = pairs[n]
        rss = [p["concord"]["agent_rss_mb_max"] for p in ps if p["concord"]["agent_rss_mb_max"] is not None]
        row: dict[str, Any] = {  # a JSON row of the result
            "segments": n, "mode": mode, "ticks": ticks,
            "concord_ticks_per_s": spread([p["concord"]["ticks_per_s"] for p in ps]),
            "bare_ticks_per_s": spread([p["bare"]["ticks_per_s"] for p in ps if "bare" in p]),
            "ratio_to_bare": spread([p["ratio"] for p in ps if "ratio" in p]),
            "tick_p50_ms": spread([p["concord"]["tick_p50_ms"] for p in ps if p["concord"]["tick_p50_ms"]]),
            "tick_p99_ms": spread([p["concord"]["tick_p99_ms"] for p in ps if p["concord"]["tick_p99_ms"]]),
            "cores_python_ms": spread([p["python"]["cores_ms"] for p in ps]),
            "python_by_role_ms": {role: spread([p["python"][f"{role}_ms"] for p in ps])["median"]
                                  for role in ("plant", "agent", "leader", "rest")},
            "allowance_ms": spread([p["allowance_ms"] for p in ps if "allowance_ms" in p]),
            "stale_rounds": sum(p["concord"]["stale_rounds"] or 0 for p in ps),
            "agent_rss_mb_max": max(rss, default=None),
            "messages_per_tick": messages_per_tick(n),
            "cpu_ceiling_ticks_per_s": cpu_ceiling(n, cpu_per_message["median"] * 1e-6, cores),
            "sim_ticks_per_s": _sim_ticks_per_s(make_config(None, {"segments": n, "duration": ticks * 0.01}))
            if sim else None,
            "pairs": ps,
        }
        row["meets_ratio_goal"] = row["ratio_to_bare"]["median"] is not None and \
            row["ratio_to_bare"]["median"] >= RATIO_GOAL
        row["meets_rss_goal"] = row["agent_rss_mb_max"] is not None and row["agent_rss_mb_max"] < RSS_GOAL_MB
        # concord faster than the bare loop of its own messages: a moment of the machine, not of either loop
        row["ratio_above_one"] = (row["ratio_to_bare"]["high"] or 0.0) > 1.0
        row["goal"] = _verdict(row)
        rows.append(row)
    return {"benchmark": "loop", "repeats": repeats, "cores": cores, "rows": rows, "switches": variant.env({}),
            "bus_floor": {"rtt_us": spread([f["rtt_us"] for f in floors]), "cpu_per_message_us": cpu_per_message,
                          "round_trips": floor_round_trips}}


def _mid(s: dict, fmt: str = ".0f") -> str:
    if s.get("median") is None:
        return "-"
    return f"{s['median']:{fmt}} [{s['low']:{fmt}}-{s['high']:{fmt}}]"


def format_bench_loop(result: dict) -> str:
    """The table: medians [lowest-highest] over the repeats."""
    paired = any(r["ratio_to_bare"]["median"] is not None for r in result["rows"])
    lines = [f"{result['repeats']} repeat{'s' if result['repeats'] != 1 else ''}"
             + (" of interleaved pairs" if paired else " (realtime: no bare loop beside)")
             + "; median [lowest-highest]",
             f"{'N':>4} {'concord ticks/s':>18} {'bare ticks/s':>18} {'ratio':>17} {'p99 ms':>16}"
             f" {'stale':>5} {'agent RSS MB':>12} {'CPU ceiling':>11} {'realtime Hz':>11} {'Python ms':>17}"]
    for r in result["rows"]:
        ceiling = r.get("realtime_ceiling_hz")
        rt = "-" if "realtime_bracket_hz" not in r else "none" if ceiling is None else f"{ceiling:.0f}"
        lines.append(f"{r['segments']:>4} {_mid(r['concord_ticks_per_s']):>18} {_mid(r['bare_ticks_per_s']):>18}"
                     f" {_mid(r['ratio_to_bare'], '.2f'):>17} {_mid(r['tick_p99_ms'], '.2f'):>16}"
                     f" {r['stale_rounds']:>5} {r['agent_rss_mb_max'] or 0:>12.1f}"
                     f" {r['cpu_ceiling_ticks_per_s']:>11.0f} {rt:>11} {_mid(r['cores_python_ms'], '.2f'):>17}")
    floor = result["bus_floor"]
    lines.append(f"bus floor (two processes in ping-pong, {floor['round_trips']} round trips): RTT"
                 f" {_mid(floor['rtt_us'])} us, CPU {_mid(floor['cpu_per_message_us'])} us per message")
    if result.get("rt_priority"):
        lines.append(f"realtime Hz: the plant's threads on SCHED_FIFO at priority {result['rt_priority']}")
    if result.get("switches"):
        lines.append("moving messages with " + " ".join(f"{k}={v}" for k, v in sorted(result["switches"].items()))
                     + " from this environment, for every process of this benchmark")
    lines.append("p99 ms = concord's tick, the plant's 99th percentile; stale = its stale rounds (a segment held"
                 " still, its command not in by the command timeout); agent RSS MB = the largest agent's peak resident"
                 " set; realtime Hz = the highest realtime rate sustained (no deadline miss, no stale round) for the"
                 " probe's duration, by bisection")
    lines.append(f"CPU ceiling = {result['cores']} cores / (messages per tick x CPU per message), messages per tick"
                 " = (7N + 2) / 2: the most ticks/s if the processes did nothing but move messages")
    if paired:
        lines.append("bare loop = the same processes and messages with struct payloads and no validation, law or"
                     " logging (concord.bench.bare); ratio = concord / the bare loop run beside it")
    lines.append("Python ms = the work of concord's cores a tick (plant, agents, leader), run on the loopback bus"
                 " after each run (concord.bench.python_cost): no message crosses a process; each input timed by the"
                 " wall clock, so a busy machine shows more")
    for r in result["rows"]:
        role = r["python_by_role_ms"]
        allowance = r["allowance_ms"]["median"]
        bare_tps = r["bare_ticks_per_s"]["median"]
        cores_ms = r["cores_python_ms"]["median"]
        lines.append(f"N = {r['segments']}: the cores' Python {cores_ms:.2f} ms a tick"
                     f" (plant {role['plant']:.2f}, an agent {role['agent']:.3f}, leader {role['leader']:.3f}),"
                     f" at least {cores_ms / result['cores']:.2f} ms of the tick spread evenly over"
                     f" {result['cores']} cores"
                     + ("" if allowance is None else
                        f"; a ratio of {RATIO_GOAL} leaves concord {allowance:.2f} ms a tick more than the bare"
                        f" loop's {1e3 / bare_tps:.2f} ms (the median of each pair's)"))
    for r in result["rows"]:
        if r["ratio_to_bare"]["median"] is not None:
            lines.append(f"goal N = {r['segments']}: ratio >= {RATIO_GOAL}, no stale round, agent RSS <"
                         f" {RSS_GOAL_MB:.0f} MB: ratio {r['ratio_to_bare']['median']:.2f}, {r['stale_rounds']} stale,"
                         f" {r['agent_rss_mb_max'] or 0:.1f} MB  "
                         + (f"UNDECIDED: a pair had concord faster than the bare loop beside it (ratio "
                            f"{r['ratio_to_bare']['high']:.2f}), which the machine's moments make, not the loops: "
                            "run more --repeats" if r.get("goal") == "undecided" else str(r.get("goal")).upper()))
    return "\n".join(lines)
