"""``concord bench realtime``: a distributed realtime run at a fixed rate, and the highest rate it sustains.

A real arm runs on a wall-clock period, not in lockstep.  One run at ``--rate`` Hz for
``--duration`` s reports the rate achieved, the deadline misses (a tick more than half a
period late), the stale rounds (ticks that held some live segment still because its newest
command was too old) and the plant's sense-to-command latency (from publishing tick k's
senses to taking an agent's command of tick k), p50 and p99.  ``--ceiling`` then finds, by
bisection on a geometric scale, the highest rate sustained for the whole duration with no
miss and no stale round (docs/bench_loop.md).  ``--rt-priority`` puts the plant's threads on
SCHED_FIFO; several priorities (0: the OS's own scheduling) are run interleaved, ``--repeats``
times, as an A/B.  ``--bare`` runs the bare loop in realtime (``concord.bench.bare``) beside
each run, at the same rate and priority: what the message graph alone holds, and the share of
the machine it takes, measured a moment apart.  Every run reports the CPU of all its
processes over its wall time (``cores_busy``) and what the whole machine was busy with and
lost to its host (``machine_busy``, ``machine_steal``, from /proc/stat); ``--threads`` adds each
run's CPU by role and kind of thread, and its threads' wakes a tick (``concord.bench.threads``).
"""

from __future__ import annotations

import math
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from bus_config import defaults as D
from concord.bench import stopped
from concord.bench.ab import rotated
from concord.bench.bus import children_cpu_seconds
from concord.bench.threads import ThreadSampler, sampling_window

PROC_STAT = "/proc/stat"
LOOPS = ("concord", "bare")

CEILING_STEPS = 6  # bisection steps: the bracket's ratio shrinks to about its 64th root
LOWEST_RATE = 20.0  # Hz: where the ceiling search starts looking


def realtime_run(segments: int, rate: float, duration: float, rt_priority: int = D.RT_PRIORITY) -> dict:
    """One realtime run of ``duration`` s at ``rate`` Hz (no recorder), the plant on SCHED_FIFO at
    ``rt_priority`` (0: the OS's scheduling): its timing figures."""
    from concord.config import make_config
    from concord.launch.launcher import Launch, Launcher, stop_if_interrupted

    cfg = make_config(None, {"segments": segments, "mode": "realtime", "rate": rate, "duration": duration})
    with tempfile.TemporaryDirectory(prefix="concord-realtime-") as tmp:
        launcher = Launcher(cfg, cfg.waypoints(), Launch(run_dir=Path(tmp), monitor=False, rt_priority=rt_priority))
        cpu0, wall0 = children_cpu_seconds(), time.monotonic()
        try:
            summary, code = launcher.run()  # every child is reaped: their CPU is in this process's children's
        finally:
            stop_if_interrupted(launcher)  # a stop signal in the run, whatever became of the run
        cpu = children_cpu_seconds() - cpu0
        wall = time.monotonic() - wall0
        stats = launcher.process_stats()
    if summary is None:
        raise RuntimeError(f"the realtime run failed (exit {code})")
    plant = stats.get("plant", {})
    return {
        "loop": "concord", "cpu_s": cpu, "cores_busy": cpu / wall if wall > 0 else None,
        "segments": segments, "rate_hz": rate, "duration_s": duration, "status": summary["status"],
        "ticks": summary["ticks"], "achieved_rate_hz": summary.get("achieved_rate_hz"),
        "deadline_misses": summary["deadline_misses"], "stale_rounds": summary["stale_rounds"],
        "sense_to_cmd_p50_ms": plant.get("sense_to_cmd_p50_ms"),
        "sense_to_cmd_p99_ms": plant.get("sense_to_cmd_p99_ms"),
        "plant_cpu_s": plant.get("cpu_s"), "rt_priority": rt_priority,
        "plant_fifo_threads": plant.get("fifo_threads"), "plant_threads": plant.get("threads"),
        "worst_miss_ms": plant.get("worst_miss_ms"), "misses_in_gc": plant.get("misses_in_gc"),
        "misses_in_wake": plant.get("misses_in_wake"), "misses_in_work": plant.get("misses_in_work"),
        "misses_noted": plant.get("misses_noted"),
        "plant_gc_collections": plant.get("gc_collections"), "plant_gc_longest_ms": plant.get("gc_longest_ms"),
    }


def bare_run(segments: int, rate: float, duration: float, rt_priority: int = D.RT_PRIORITY) -> dict:
    """The bare loop in realtime (``concord.bench.bare``), with the figures :func:`realtime_run` gives."""
    from concord.bench.bare import bare_realtime

    return bare_realtime(segments, rate, duration, rt_priority)


def read_proc_stat(path: str = PROC_STAT) -> list[int]:
    """The machine's CPU time so far by state (the ``cpu`` line of /proc/stat: user, nice, system, idle, iowait,
    irq, softirq, steal, ...), in clock ticks."""
    with open(path) as f:
        fields = f.readline().split()
    if not fields or fields[0] != "cpu":
        raise ValueError(f"{path}: no cpu line")
    return [int(x) for x in fields[1:]]


def machine_shares(before: list[int], after: list[int], wall: float, cores: int,
                   ticks_per_s: float) -> dict[str, float | None]:
    """Of the machine's time over ``wall`` s between two :func:`read_proc_stat` readings (``cores`` cores, the
    counters in ``ticks_per_s``): the share it was busy (not idle, waiting on IO or taken by its host) and the
    share its host took (steal); None for an empty interval.

    Idle and steal are whole-interval clocks, but the busy counters are sampled at the kernel's tick, which
    misses a loop that wakes and sleeps between ticks: busy is what the idle, IO-wait and steal clocks leave.
    """
    capacity = wall * cores * ticks_per_s
    if capacity <= 0:
        return {"machine_busy": None, "machine_steal": None}
    d = [b - a for a, b in zip(before, after, strict=False)] + [0] * 8
    idle, iowait, steal = d[3], d[4], d[7]
    return {"machine_busy": min(1.0, max(0.0, 1.0 - (idle + iowait + steal) / capacity)),
            "machine_steal": min(1.0, max(0.0, steal / capacity))}


def measured(run: Callable[..., dict], *args: object, stat: Callable[[], list[int]] = read_proc_stat,
             clock: Callable[[], float] = time.monotonic, cores: int | None = None,
             ticks_per_s: float | None = None) -> dict:
    """``run(*args)``, with the machine's shares over it (none where /proc/stat cannot be read); ``cores`` and
    ``ticks_per_s`` default to this machine's."""
    try:
        before = stat()
    except (OSError, ValueError):
        before = None
    start = clock()
    result = run(*args)
    wall = clock() - start
    if before is None:
        return result
    try:
        after = stat()
    except (OSError, ValueError):
        return result
    per_s = ticks_per_s if ticks_per_s is not None else os.sysconf("SC_CLK_TCK")
    return {**result, **machine_shares(before, after, wall, cores or os.cpu_count() or 1, per_s)}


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


def _sampler(duration: float) -> ThreadSampler:
    return ThreadSampler(*sampling_window(duration)).start()


def bench_realtime(sizes: list[int], rate: float, duration: float, priorities: list[int], repeats: int = 1, *,
                   ceiling_runs: bool = False, bare: bool = False, threads: bool = False,
                   run: Callable[..., dict] = realtime_run, bare_loop: Callable[..., dict] = bare_run,
                   stat: Callable[[], list[int]] = read_proc_stat, sample: Callable[[float], Any] = _sampler,
                   progress: Callable[[str], None] | None = None) -> dict:
    """Every size at ``rate`` with each priority (and with ``bare``, the bare loop at each), interleaved: repeat r
    runs them rotated by r, so that none always meets the same moment of the machine; then, with
    ``ceiling_runs``, each size's ceiling with each priority.  ``summary`` gives each (size, priority, loop) its
    runs' deadline misses, median and range.  ``threads``: each run's CPU by role and kind of thread, over the
    middle of the run (:mod:`concord.bench.threads`)."""
    loops = list(LOOPS) if bare else ["concord"]
    runner = {"concord": run, "bare": bare_loop}
    trials = [(p, loop) for p in priorities for loop in loops]
    runs: list[dict] = []
    total = repeats * len(sizes) * len(trials)

    def so_far() -> dict:
        return {"benchmark": "realtime", "runs": runs, "summary": summarise(runs, sizes, priorities, loops)}

    try:
        for r in range(repeats):
            for n in sizes:
                for p, loop in rotated(trials, r):
                    if progress:  # the run's figures come in the report; here, what runs now and how many are left
                        progress(f"run {len(runs) + 1} of {total}: {_loop({'loop': loop})}N = {n} at {rate:.0f} Hz"
                                 f"{_scheduling({'rt_priority': p})} for {duration:g} s")
                    sampler = sample(duration) if threads else None
                    try:
                        one = measured(runner[loop], n, rate, duration, p, stat=stat)
                    except Exception as exc:  # a run that failed is reported, and the others go on
                        one = {"segments": n, "rate_hz": rate, "rt_priority": p, "status": "failed",
                               "error": f"{type(exc).__name__}: {exc}"}
                    if sampler is not None:
                        one["threads"] = sampler.result()
                        one["thread_wakes_per_tick"] = per_tick(sampler.wakes(), rate)
                    one["loop"] = loop
                    runs.append(one)
    except KeyboardInterrupt as stop:  # the runs that ended, not the one it stopped
        raise stopped(stop, so_far() if runs else None) from None
    result = so_far()
    if ceiling_runs:
        result["ceilings"] = []
        try:
            for n in sizes:
                for p in priorities:
                    result["ceilings"].append({**ceiling(n, duration, run=partial(run, rt_priority=p),
                                                         progress=progress), "rt_priority": p})
        except KeyboardInterrupt as stop:  # the runs, and the ceilings found before it
            raise stopped(stop, result) from None
    return result


def summarise(runs: list[dict], sizes: list[int], priorities: list[int],
              loops: list[str] | tuple[str, ...] = ("concord",)) -> list[dict]:
    """Per size, priority and loop: how many runs, how many sustained, their deadline misses and the cores their
    processes kept busy (median, lowest, highest; runs that failed left out)."""
    out = []
    for n in sizes:
        for p in priorities:
            for loop in loops:
                mine = [r for r in runs if r.get("segments") == n and r.get("rt_priority") == p
                        and r.get("loop", "concord") == loop]
                ok = [r for r in mine if "error" not in r]
                misses = [r["deadline_misses"] for r in ok]
                busy = [r["cores_busy"] for r in ok if r.get("cores_busy") is not None]
                out.append({"segments": n, "rt_priority": p, "loop": loop, "runs": len(mine),
                            "sustained": sum(sustained(r) for r in ok),
                            "misses_median": statistics.median(misses) if misses else None,
                            "misses_range": [min(misses), max(misses)] if misses else None,
                            "cores_busy_median": statistics.median(busy) if busy else None,
                            "cores_busy_range": [min(busy), max(busy)] if busy else None})
    return out


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _scheduling(r: dict) -> str:
    p = r.get("rt_priority")
    return f", plant on SCHED_FIFO {p}" if p else ""


def _loop(r: dict) -> str:
    return "bare loop, " if r.get("loop") == "bare" else ""


def _load(r: dict) -> str:
    """The cores the run's processes kept busy, and the machine's busy and steal shares, where measured."""
    parts = []
    if r.get("cores_busy") is not None:
        parts.append(f"{r['cores_busy']:.2f} cores busy")
    if r.get("machine_busy") is not None:
        parts.append(f"machine {100 * r['machine_busy']:.0f} % busy, {100 * r['machine_steal']:.1f} % stolen")
    return f"; {', '.join(parts)}" if parts else ""


def miss_detail(r: dict) -> str:
    """How late the worst missed tick began; where the plant's process told them apart, how many began after a
    wait that ended late, in a garbage collection, or late in the plant's own work."""
    if not r.get("deadline_misses") or r.get("worst_miss_ms") is None:
        return ""
    worst = f" (the worst {r['worst_miss_ms']:.2f} ms late"
    if r.get("misses_in_wake") is None:
        return worst + ")"
    noted = r.get("misses_noted")
    of = f" of the first {noted}" if noted is not None and noted < r["deadline_misses"] else ""
    return (f"{worst};{of} {r['misses_in_wake']} after a wait that ended late, {r['misses_in_gc']} in a garbage"
            f" collection, {r.get('misses_in_work', 0)} in the plant's own work)")


def format_run(r: dict) -> str:
    """One run as a line."""
    if "error" in r:
        return (f"{_loop(r)}N = {r.get('segments', '?')} at {r['rate_hz']:.0f} Hz{_scheduling(r)}: failed:"
                f" {r['error']}")
    return (f"{_loop(r)}N = {r['segments']} at {r['rate_hz']:.0f} Hz{_scheduling(r)} for {r['duration_s']:g} s:"
            f" achieved {_num(r['achieved_rate_hz'], '.1f')} Hz,"
            f" {r['deadline_misses']} deadline misses{miss_detail(r)},"
            f" {r['stale_rounds']} stale rounds, sense to command p50 {_num(r['sense_to_cmd_p50_ms'], '.2f')} ms"
            f" p99 {_num(r['sense_to_cmd_p99_ms'], '.2f')} ms; {_verdict(r)}{_load(r)}")


def _verdict(r: dict) -> str:
    """Whether the run was sustained (no miss, no stale round), or how it ended when it did not run out."""
    if r["status"] != "ok":
        return f"not sustained: the run ended early (status {r['status']})"
    return "sustained" if sustained(r) else "not sustained"


def per_tick(wakes: dict[str, dict[str, float]], rate: float) -> dict[str, dict[str, float]]:
    """Wakes a second by role and kind (``concord.bench.threads.thread_wakes``) as wakes a period of ``rate``."""
    return {role: {kind: w / rate for kind, w in kinds.items()} for role, kinds in wakes.items()}


def _by_kind(figures: dict[str, dict[str, float]], digits: int) -> str:
    return "; ".join(f"{role} {s['all']:.{digits}f} (main {s['main']:.{digits}f}, python {s['python']:.{digits}f}, "
                     f"zenoh {s['zenoh']:.{digits}f})" for role, s in sorted(figures.items()))


def format_threads(shares: dict[str, dict[str, float]], wakes: dict[str, dict[str, float]] | None = None) -> str:
    """A run's CPU by role and kind of thread, in cores, as one line; with ``wakes``, a second line of its threads'
    wakes a tick."""
    if not shares:
        return "  threads: none sampled (the run ended before its window ended: a longer --duration has one)"
    line = "  threads, cores: " + _by_kind(shares, 3)
    return line + ("\n  threads, wakes a tick: " + _by_kind(wakes, 2) if wakes else "")


def format_bench_realtime(result: dict) -> str:
    """Every run (with its threads' CPU, if sampled), each size's and priority's misses when there are several
    runs of it, then the ceilings."""
    lines = []
    for r in result["runs"]:
        lines.append(format_run(r))
        if "threads" in r:
            lines.append(format_threads(r["threads"], r.get("thread_wakes_per_tick")))
    for s in result.get("summary", []):
        if s["runs"] > 1 and s["misses_range"] is not None:
            low, high = s["misses_range"]
            busy = ""
            if s.get("cores_busy_range"):
                b_low, b_high = s["cores_busy_range"]
                busy = f", cores busy median {s['cores_busy_median']:.2f} [{b_low:.2f}-{b_high:.2f}]"
            lines.append(f"{_loop(s)}N = {s['segments']}{_scheduling(s)}: {s['sustained']} of {s['runs']} runs"
                         f" sustained, deadline misses median {s['misses_median']:g} [{low}-{high}]{busy}")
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
