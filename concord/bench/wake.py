"""The OS's timer wakes: how late this machine wakes a thread that sleeps until each period is due.

A realtime plant's period starts when its main thread's wait ends (``bus_config/node/proc.py``
``StopFlag.wait``). This benchmark runs only that wait, with nothing else in its process: one thread
that sleeps until each period of ``--rate`` Hz is due, on SCHED_FIFO at ``--rt-priority`` if asked.
Each period's lateness is when its wait ended less when it was due. It counts a deadline miss by the
plant's own rule (``plant/core.py`` ``period_lateness``). No loop of processes can start its periods
more reliably than this. ``--beside`` says what else runs meanwhile, one process per core:
``none``; ``idle``, a busy loop on SCHED_IDLE, which keeps a core from halting and gives way to any
other thread; or ``busy``, a busy loop on the OS's scheduling, as a loop that keeps every core busy
would (docs/bench_loop.md, "What made each deadline miss").

``python -m concord.bench.wake --rate HZ --duration S [--rt-priority P]`` prints one run's figures as
JSON; ``--spin idle|busy`` is a process that runs beside it until it is killed.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from array import array
from collections.abc import Callable

from bus_config import defaults as D
from bus_config.node.args import ProcessArgumentParser
from bus_config.node.proc import exit_process
from concord.bench.ab import rotated
from concord.bench.bare import MAX_DURATION_S

BESIDE = ("none", "idle", "busy")
SPIN_START_S = 0.5  # the spinners' time to start before the wakes are measured
RUN_SLACK_S = 60.0  # a run's process is stopped this long after its duration
PARENT_CHECK_EVERY = 1_000_000  # a spinner's loops between looks at whether its parent is still there


def rate_problem(rate: float, duration: float) -> str | None:
    """Why a run of ``duration`` s at ``rate`` Hz cannot be made (None: it can): a finite rate up to the realtime
    plant's highest, a duration up to an hour, and at least one period in it."""
    import math

    if not (math.isfinite(rate) and 0 < rate <= D.MAX_REALTIME_RATE):
        return f"--rate must be in (0, {D.MAX_REALTIME_RATE:g}] Hz, got {rate:g}"
    if not (math.isfinite(duration) and 0 < duration <= MAX_DURATION_S):
        return f"--duration must be a number of s in (0, {MAX_DURATION_S:g}], got {duration:g}"
    if duration * rate < 1:
        return f"--duration {duration:g} s holds no period of {1 / rate:g} s: give at least one"
    return None


def wake_lateness(rate: float, duration: float, clock: Callable[[], float],
                  wait: Callable[[float], object]) -> array:
    """Every period's lateness, s, over ``duration`` s at ``rate`` Hz: ``wait(s)`` sleeps until the next period is
    due on ``clock``; a period more than one period late starts the schedule again from then, as the plant's
    does (``plant/core.py`` ``period_lateness``)."""
    from plant.core import period_lateness

    period = 1.0 / rate
    lates = array("d")
    due = clock() + period
    for _ in range(max(1, round(rate * duration))):
        while (left := due - clock()) > 0:  # a wait that ends early (a signal) waits again, as the plant's does
            wait(left)
        now = clock()
        lates.append(now - due)
        _missed, due = period_lateness(now, due, period)
        due += period
    return lates


def lateness_figures(lates: array | list[float], rate: float) -> dict:
    """The wakes, the deadline misses among them (more than half a period late), and the lateness's p50, p99 (µs)
    and highest (ms)."""
    from plant.core import period_lateness

    period = 1.0 / rate
    ordered = sorted(lates)
    n = len(ordered)
    if not n:
        return {"wakes": 0, "deadline_misses": 0, "late_p50_us": None, "late_p99_us": None, "late_max_ms": None}
    return {"wakes": n, "deadline_misses": sum(period_lateness(late, 0.0, period)[0] for late in lates),
            "late_p50_us": ordered[n // 2] * 1e6, "late_p99_us": ordered[min(n - 1, int(0.99 * n))] * 1e6,
            "late_max_ms": ordered[-1] * 1e3}


def spin(policy: str) -> int:
    """Keep one core busy until killed, or until the process that started it is gone (``idle``: on SCHED_IDLE,
    giving way to any other thread)."""
    if policy == "idle":
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    parent = os.getppid()
    while os.getppid() == parent:
        for _ in range(PARENT_CHECK_EVERY):
            pass
    return 0


def _child(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "concord.bench.wake", *args]


def wake_run(rate: float, duration: float, rt_priority: int = 0, beside: str = "none") -> dict:
    """One run in a process of its own, with ``beside`` on every core; every process it starts is ended and
    reaped by its PID."""
    cores = os.cpu_count() or 1
    spinners: list[subprocess.Popen] = []
    run: subprocess.Popen | None = None
    try:
        if beside != "none":
            for _ in range(cores):  # each one kept as it starts: a start that fails leaves none behind
                spinners.append(subprocess.Popen(_child(["--spin", beside])))
            time.sleep(SPIN_START_S)
        run = subprocess.Popen(_child(["--rate", repr(rate), "--duration", repr(duration), "--rt-priority",
                                       str(rt_priority)]), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = run.communicate(timeout=duration + RUN_SLACK_S)
    finally:
        for proc in [*spinners, run]:
            if proc is not None and proc.poll() is None:
                proc.kill()
            if proc is not None:
                proc.wait()
    if run.returncode != 0:
        raise RuntimeError(f"the wake run exited {run.returncode}: {(err.strip().splitlines() or [''])[-1]}")
    return {**json.loads(out.strip().splitlines()[-1]), "beside": beside, "spinners": len(spinners)}


def bench_wake(rate: float, duration: float, priorities: list[int], repeats: int = 1,
               beside: list[str] | None = None, *, run: Callable[..., dict] = wake_run,
               progress: Callable[[str], None] | None = None) -> dict:
    """Each priority with each of ``beside``, interleaved: repeat r runs them rotated by r; ``summary`` gives each
    pair how many runs had no miss, and their misses and highest lateness (median and range)."""
    trials = [(p, b) for p in priorities for b in (beside or ["none"])]
    runs: list[dict] = []
    for r in range(repeats):
        for p, b in rotated(trials, r):
            try:
                one = run(rate, duration, p, b)
            except Exception as exc:  # a run that failed is reported, and the others go on
                one = {"rate_hz": rate, "duration_s": duration, "rt_priority": p, "beside": b,
                       "error": f"{type(exc).__name__}: {exc}"}
            runs.append(one)
            if progress:
                progress(format_wake_run(one))
    summary = []
    for p, b in trials:
        mine = [x for x in runs if x.get("rt_priority") == p and x.get("beside") == b]
        ok = [x for x in mine if "error" not in x]
        misses = [x["deadline_misses"] for x in ok]
        worst = [x["late_max_ms"] for x in ok if x.get("late_max_ms") is not None]
        summary.append({"rt_priority": p, "beside": b, "runs": len(mine),
                        "without_miss": sum(m == 0 for m in misses),
                        "misses_median": statistics.median(misses) if misses else None,
                        "misses_range": [min(misses), max(misses)] if misses else None,
                        "late_max_ms_median": statistics.median(worst) if worst else None,
                        "late_max_ms_range": [min(worst), max(worst)] if worst else None})
    return {"benchmark": "wake", "rate_hz": rate, "duration_s": duration, "runs": runs, "summary": summary}


def _scheduling(p: int) -> str:
    return f"SCHED_FIFO {p}" if p else "the OS's scheduling"


def format_wake_run(r: dict) -> str:
    """One run as a line."""
    head = f"wakes at {r['rate_hz']:g} Hz on {_scheduling(r['rt_priority'])}, beside {r['beside']}"
    if "error" in r:
        return f"{head}: failed: {r['error']}"
    return (f"{head} for {r['duration_s']:g} s: {r['wakes']} wakes, {r['deadline_misses']} more than half a period "
            f"late; lateness p50 {r['late_p50_us']:.0f} µs, p99 {r['late_p99_us']:.0f} µs, highest "
            f"{r['late_max_ms']:.2f} ms")


def format_bench_wake(result: dict) -> str:
    """Every run, then each pair's runs without a miss."""
    lines = [format_wake_run(r) for r in result["runs"]]
    for s in result["summary"]:
        if s["misses_range"] is None:
            lines.append(f"{_scheduling(s['rt_priority'])}, beside {s['beside']}: every run failed")
            continue
        low, high = s["misses_range"]
        wlow, whigh = s["late_max_ms_range"]
        lines.append(f"{_scheduling(s['rt_priority'])}, beside {s['beside']}: {s['without_miss']} of {s['runs']} runs "
                     f"without a miss, misses median {s['misses_median']:g} [{low}-{high}], highest lateness median "
                     f"{s['late_max_ms_median']:.2f} ms [{wlow:.2f}-{whigh:.2f}]")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = ProcessArgumentParser(prog="python -m concord.bench.wake", description=__doc__.splitlines()[0],
                                   name="bench_wake")
    parser.add_argument("--rate", type=float, help="Hz")
    parser.add_argument("--duration", type=float, help="s")
    parser.add_argument("--rt-priority", type=int, default=0, dest="rt_priority",
                        help="this thread on SCHED_FIFO at this priority (default 0: the OS's scheduling)")
    parser.add_argument("--spin", choices=BESIDE[1:], help="instead: keep a core busy until killed")
    args = parser.parse_args(argv)
    if args.spin:
        return spin(args.spin)
    from bus_config.node.sched import fifo_refusal, run_on_fifo

    if args.rate is None or args.duration is None:
        parser.error("--rate and --duration are needed (or --spin)")
    problem = rate_problem(args.rate, args.duration)
    if problem:
        parser.error(problem)
    if not 0 <= args.rt_priority <= D.MAX_RT_PRIORITY:
        parser.error(f"--rt-priority must be between 0 and {D.MAX_RT_PRIORITY}")
    if args.rt_priority:
        refusal = fifo_refusal(args.rt_priority)
        if refusal:
            parser.error(f"--rt-priority {args.rt_priority}: {refusal}")
        run_on_fifo(args.rt_priority)
    from bus_config.node.proc import StopFlag

    stop = StopFlag(grace=None)
    lates = wake_lateness(args.rate, args.duration, time.monotonic, stop.wait)
    print(json.dumps({"rate_hz": args.rate, "duration_s": args.duration, "rt_priority": args.rt_priority,
                      **lateness_figures(lates, args.rate)}), flush=True)
    return 0


if __name__ == "__main__":
    exit_process(main())
