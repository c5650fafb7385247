"""``concord bench loop``: ticks/s, tick latency, CPU and RSS of a real distributed run.

Each size runs the plant, N agents and the leader as separate processes in
lockstep (no recorder), then the in-process simulation of the same scenario
and, in lockstep, the bare loop (``concord.bench.bare``: the same processes and
messages, with none of concord's work), side by side in one invocation.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from concord.bench.bare import bare_loop
from concord.bench.bus import SINGLE_THREAD_RUNTIME, bus_floor, cpu_ceiling, messages_per_tick
from concord.config import make_config
from concord.launch.launcher import Launch, Launcher
from concord.sim.vectorised import simulate

TARGETS = {5: 1000.0, 15: 500.0}
RSS_TARGET_MB = 60.0


def _sim_ticks_per_s(cfg) -> float:
    waypoints = cfg.waypoints()
    t0 = time.perf_counter()
    simulate(cfg, waypoints, record_chords=False, snapshots=2)
    return cfg.ticks / (time.perf_counter() - t0)


def bench_one(segments: int, mode: str, ticks: int, rate: float = 100.0) -> dict:
    """One distributed run of ``ticks`` ticks, plus the in-process simulation of the same run."""
    dt = 0.01
    cfg = make_config(None, {"segments": segments, "duration": ticks * dt, "dt": dt, "mode": mode, "rate": rate})
    with tempfile.TemporaryDirectory(prefix="concord-bench-") as tmp:
        launcher = Launcher(cfg, cfg.waypoints(), Launch(run_dir=Path(tmp)))
        summary, code = launcher.run()
        if summary is None:
            raise RuntimeError(f"the benchmark run failed (exit {code})")
        stats = launcher.process_stats()
    agents = [s for name, s in stats.items() if name.startswith("seg")]
    plant = stats.get("plant", {})
    row = {
        "segments": segments,
        "mode": mode,
        "ticks": summary["ticks"],
        "ticks_per_s": summary["ticks_per_s"],
        "tick_p50_ms": plant.get("tick_p50_ms"),
        "tick_p99_ms": plant.get("tick_p99_ms"),
        "sim_ticks_per_s": _sim_ticks_per_s(cfg),
        "processes": {name: {"cpu_s": s.get("cpu_s"), "max_rss_mb": s.get("max_rss_mb")} for name, s in stats.items()},
        "agent_rss_mb_max": max((s.get("max_rss_mb", 0.0) for s in agents), default=None),
        "agent_cpu_s_mean": sum(s.get("cpu_s", 0.0) for s in agents) / len(agents) if agents else None,
        "stale_rounds": summary["stale_rounds"],
    }
    if mode == "lockstep":
        bare = bare_loop(segments, ticks)
        row["bare_ticks_per_s"] = bare["ticks_per_s"]
        row["ratio_to_bare"] = row["ticks_per_s"] / bare["ticks_per_s"]
        # The same bare loop on zenoh's runtime folded onto one thread: the cheapest setting measured.
        row["bare_single_thread_runtime_ticks_per_s"] = bare_loop(segments, ticks, runtime=SINGLE_THREAD_RUNTIME)[
            "ticks_per_s"]
        target = TARGETS.get(segments)
        row["target_ticks_per_s"] = target
        row["meets_target"] = None if target is None else row["ticks_per_s"] >= target
    row["meets_rss_target"] = row["agent_rss_mb_max"] is not None and row["agent_rss_mb_max"] < RSS_TARGET_MB
    return row


def bench_loop(segments: list[int], mode: str, ticks: int, floor_round_trips: int = 2000) -> dict:
    """All sizes, one after another in this invocation, then the bus floor and each size's CPU ceiling."""
    rows = [bench_one(n, mode, ticks) for n in segments]
    floor = bus_floor(floor_round_trips)  # the runtime the processes use
    single = bus_floor(floor_round_trips, SINGLE_THREAD_RUNTIME)  # side by side, for comparison
    cores = os.cpu_count() or 1
    floor["cores"] = single["cores"] = cores
    for row in rows:
        n = row["segments"]
        row["messages_per_tick"] = messages_per_tick(n)
        row["cpu_ceiling_ticks_per_s"] = cpu_ceiling(n, floor["cpu_per_message_us"] * 1e-6, cores)
        row["cpu_ceiling_single_thread_runtime"] = cpu_ceiling(n, single["cpu_per_message_us"] * 1e-6, cores)
    return {"benchmark": "loop", "rows": rows, "bus_floor": floor, "bus_floor_single_thread_runtime": single}


def format_bench_loop(result: dict) -> str:
    lines = [
        f"{'N':>4} {'mode':>9} {'ticks':>6} {'ticks/s':>9} {'p50 ms':>7} {'p99 ms':>7} {'sim ticks/s':>11}"
        f" {'agent RSS MB':>12} {'agent CPU s':>11} {'plant CPU s':>11} {'ceiling':>8} {'bare loop':>9}",
    ]
    for r in result["rows"]:
        plant_cpu = r["processes"].get("plant", {}).get("cpu_s") or 0.0
        p50 = r["tick_p50_ms"] if r["tick_p50_ms"] is not None else float("nan")
        p99 = r["tick_p99_ms"] if r["tick_p99_ms"] is not None else float("nan")
        lines.append(
            f"{r['segments']:>4} {r['mode']:>9} {r['ticks']:>6} {r['ticks_per_s']:>9.0f} {p50:>7.2f}"
            f" {p99:>7.2f} {r['sim_ticks_per_s']:>11.0f} {r['agent_rss_mb_max'] or 0:>12.1f}"
            f" {r['agent_cpu_s_mean'] or 0:>11.2f} {plant_cpu:>11.2f} {r.get('cpu_ceiling_ticks_per_s', 0):>8.0f}"
            f" {r.get('bare_ticks_per_s', 0):>9.0f}"
        )
    floor, single = result.get("bus_floor"), result.get("bus_floor_single_thread_runtime")
    if floor:
        lines.append(
            f"bus floor (ping-pong of two processes, {floor['round_trips']} round trips): RTT {floor['rtt_us']:.0f} us,"
            f" CPU {floor['cpu_per_message_us']:.0f} us per message (both ends)"
        )
    if single:
        ceilings = " / ".join(f"{r['cpu_ceiling_single_thread_runtime']:.0f}" for r in result["rows"])
        lines.append(
            f"  same with ZENOH_RUNTIME on one thread: RTT {single['rtt_us']:.0f} us,"
            f" CPU {single['cpu_per_message_us']:.0f} us per message; ceilings {ceilings} ticks/s"
        )
        lines.append(
            f"ceiling = {floor['cores']} cores / (messages per tick x CPU per message), messages per tick ="
            " (7N + 2) / 2: the most ticks/s the CPU allows if the processes did nothing but move messages"
        )
    if any("bare_ticks_per_s" in r for r in result["rows"]):
        lines.append("bare loop = the same processes and messages with struct payloads and no validation, law or"
                     " logging (concord.bench.bare), run right after each size")
        singles = " / ".join(f"{r.get('bare_single_thread_runtime_ticks_per_s', 0):.0f}" for r in result["rows"])
        lines.append(f"  same with ZENOH_RUNTIME on one thread: {singles} ticks/s")
    for r in result["rows"]:
        target = r.get("target_ticks_per_s")
        if target:
            verdict = "MET" if r["meets_target"] else "MISSED"
            lines.append(f"target N = {r['segments']}: >= {target:.0f} ticks/s, measured {r['ticks_per_s']:.0f}"
                         f" (CPU ceiling {r.get('cpu_ceiling_ticks_per_s', 0):.0f},"
                         f" bare loop {r.get('bare_ticks_per_s', 0):.0f},"
                         f" {r.get('bare_single_thread_runtime_ticks_per_s', 0):.0f} on one thread)  {verdict}")
    return "\n".join(lines)
