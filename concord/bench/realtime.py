"""``concord bench realtime``: a distributed realtime run at a fixed rate, and the highest rate it sustains.

A real arm runs on a wall-clock period, not in lockstep.  One run at ``--rate`` Hz for
``--duration`` s reports the rate achieved, the deadline misses (a tick more than half a
period late), the stale rounds (ticks that held some live segment still because its newest
command was too old) and the plant's sense-to-command latency (from publishing tick k's
senses to taking an agent's command of tick k), p50 and p99.  ``--ceiling`` then finds, by
bisection on a geometric scale, the highest rate sustained for the whole duration with no
miss and no stale round (docs/bench_loop.md).  ``--rt-priority`` puts the plant's threads on
SCHED_FIFO; several priorities (0: the OS's own scheduling) are run interleaved, ``--repeats``
times, as an A/B.
"""

from __future__ import annotations

import math
import statistics
import tempfile
from collections.abc import Callable
from functools import partial
from pathlib import Path

from bus_config import defaults as D
from concord.bench.ab import rotated

CEILING_STEPS = 6  # bisection steps: the bracket's ratio shrinks to about its 64th root
LOWEST_RATE = 20.0  # Hz: where the ceiling search starts looking


def realtime_run(segments: int, rate: float, duration: float, rt_priority: int = D.RT_PRIORITY) -> dict:
    """One realtime run of ``duration`` s at ``rate`` Hz (no recorder), the plant on SCHED_FIFO at
    ``rt_priority`` (0: the OS's scheduling): its timing figures."""
    from concord.config import make_config
    from concord.launch.launcher import Launch, Launcher

    cfg = make_config(None, {"segments": segments, "mode": "realtime", "rate": rate, "duration": duration})
    with tempfile.TemporaryDirectory(prefix="concord-realtime-") as tmp:
        launcher = Launcher(cfg, cfg.waypoints(), Launch(run_dir=Path(tmp), monitor=False, rt_priority=rt_priority))
        summary, code = launcher.run()
        stats = launcher.process_stats()
    if summary is None:
        raise RuntimeError(f"the realtime run failed (exit {code})")
    plant = stats.get("plant", {})
    return {
        "segments": segments, "rate_hz": rate, "duration_s": duration, "status": summary["status"],
        "ticks": summary["ticks"], "achieved_rate_hz": summary.get("achieved_rate_hz"),
        "deadline_misses": summary["deadline_misses"], "stale_rounds": summary["stale_rounds"],
        "sense_to_cmd_p50_ms": plant.get("sense_to_cmd_p50_ms"),
        "sense_to_cmd_p99_ms": plant.get("sense_to_cmd_p99_ms"),
        "plant_cpu_s": plant.get("cpu_s"), "rt_priority": rt_priority,
        "plant_fifo_threads": plant.get("fifo_threads"), "plant_threads": plant.get("threads"),
    }


def sustained(run: dict) -> bool:
    """A run that kept its rate: it ended normally with no deadline miss and no stale round."""
    return run["status"] == "ok" and run["deadline_misses"] == 0 and run["stale_rounds"] == 0


def ceiling(segments: int, duration: float, *, high: float = D.MAX_REALTIME_RATE, low: float = LOWEST_RATE,
            steps: int = CEILING_STEPS, run: Callable[[int, float, float], dict] = realtime_run,
            progress: Callable[[str], None] | None = None) -> dict:
    """The highest rate in [low, high] sustained for ``duration`` s, by bisection of log(rate).

    ``high`` is tried first (sustained: that is the answer), then ``low`` (not sustained: none
    is); between them each probe halves the bracket's log.  Every probe is kept.
    """
    probes: list[dict] = []

    def probe(rate: float) -> bool:
        try:
            result = run(segments, rate, duration)
        except Exception as exc:  # a run that fails at a rate does not sustain it
            result = {"rate_hz": rate, "error": f"{type(exc).__name__}: {exc}", "status": "failed"}
        result["sustained"] = "error" not in result and sustained(result)
        probes.append(result)
        if progress:
            progress(f"N = {segments} at {rate:.0f} Hz: {'sustained' if result['sustained'] else 'not sustained'}")
        return result["sustained"]

    if probe(high):
        return {"segments": segments, "ceiling_hz": high, "bracket_hz": [high, None], "probes": probes}
    if not probe(low):
        return {"segments": segments, "ceiling_hz": None, "bracket_hz": [None, low], "probes": probes}
    good, bad = low, high
    for _ in range(steps):
        mid = math.sqrt(good * bad)
        if probe(mid):
            good = mid
        else:
            bad = mid
    return {"segments": segments, "ceiling_hz": good, "bracket_hz": [good, bad], "probes": probes}


def bench_realtime(sizes: list[int], rate: float, duration: float, priorities: list[int], repeats: int = 1, *,
                   ceiling_runs: bool = False, run: Callable[..., dict] = realtime_run,
                   progress: Callable[[str], None] | None = None) -> dict:
    """Every size at ``rate`` with each priority, interleaved: repeat r runs the priorities rotated by r, so that
    none always meets the same moment of the machine; then, with ``ceiling_runs``, each size's ceiling with each
    priority.  ``summary`` gives each (size, priority) its runs' deadline misses, median and range."""
    runs: list[dict] = []
    for r in range(repeats):
        for n in sizes:
            for p in rotated(priorities, r):
                try:
                    one = run(n, rate, duration, p)
                except Exception as exc:  # a run that failed is reported, and the others go on
                    one = {"segments": n, "rate_hz": rate, "rt_priority": p, "status": "failed",
                           "error": f"{type(exc).__name__}: {exc}"}
                runs.append(one)
                if progress:
                    progress(format_run(one))
    result: dict = {"benchmark": "realtime", "runs": runs, "summary": summarise(runs, sizes, priorities)}
    if ceiling_runs:
        result["ceilings"] = [{**ceiling(n, duration, run=partial(run, rt_priority=p), progress=progress),
                               "rt_priority": p} for n in sizes for p in priorities]
    return result


def summarise(runs: list[dict], sizes: list[int], priorities: list[int]) -> list[dict]:
    """Per size and priority: how many runs, how many sustained, and their deadline misses (median, lowest,
    highest; runs that failed left out)."""
    out = []
    for n in sizes:
        for p in priorities:
            mine = [r for r in runs if r.get("segments") == n and r.get("rt_priority") == p]
            misses = [r["deadline_misses"] for r in mine if "error" not in r]
            out.append({"segments": n, "rt_priority": p, "runs": len(mine),
                        "sustained": sum("error" not in r and sustained(r) for r in mine),
                        "misses_median": statistics.median(misses) if misses else None,
                        "misses_range": [min(misses), max(misses)] if misses else None})
    return out


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _scheduling(r: dict) -> str:
    p = r.get("rt_priority")
    return f", plant on SCHED_FIFO {p}" if p else ""


def format_run(r: dict) -> str:
    """One run as a line."""
    if "error" in r:
        return f"N = {r.get('segments', '?')} at {r['rate_hz']:.0f} Hz{_scheduling(r)}: failed: {r['error']}"
    return (f"N = {r['segments']} at {r['rate_hz']:.0f} Hz{_scheduling(r)} for {r['duration_s']:g} s: achieved"
            f" {_num(r['achieved_rate_hz'], '.1f')} Hz, {r['deadline_misses']} deadline misses,"
            f" {r['stale_rounds']} stale rounds, sense to command p50 {_num(r['sense_to_cmd_p50_ms'], '.2f')} ms"
            f" p99 {_num(r['sense_to_cmd_p99_ms'], '.2f')} ms ({r['status']})")


def format_bench_realtime(result: dict) -> str:
    """Every run, each size's and priority's misses when there are several runs of it, then the ceilings."""
    lines = [format_run(r) for r in result["runs"]]
    for s in result.get("summary", []):
        if s["runs"] > 1 and s["misses_range"] is not None:
            low, high = s["misses_range"]
            lines.append(f"N = {s['segments']}{_scheduling(s)}: {s['sustained']} of {s['runs']} runs sustained, "
                         f"deadline misses median {s['misses_median']:g} [{low}-{high}]")
    for c in result.get("ceilings", []):
        lines += ["  probe: " + format_run(p) for p in c["probes"]]
        good, bad = c["bracket_hz"]
        what = f"ceiling N = {c['segments']}{_scheduling(c)}"
        if c["ceiling_hz"] is None:
            lines.append(f"{what}: not even {bad:.0f} Hz is sustained")
        elif bad is None:
            lines.append(f"{what}: {good:.0f} Hz, the highest rate tried, is sustained")
        else:
            lines.append(f"{what}: {good:.0f} Hz sustained, {bad:.0f} Hz not")
    return "\n".join(lines)
