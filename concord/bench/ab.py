"""``concord bench ab``: ways of moving messages compared as interleaved A/B trials in one invocation.

This machine's speed moves by 2x within minutes, so a figure means something only beside
another measured a moment earlier.  Each repeat runs every variant once per size, in an
order rotated from repeat to repeat, on the bare loop (``concord.bench.bare``), on the bus
floor (``concord.bench.bus``) and, with ``--concord``, on concord's own lockstep loop.  Every
trial is compared with the baseline's trial of the same repeat; the report gives medians
and spreads (lowest and highest) of the figures and of those paired ratios.
"""

from __future__ import annotations

import functools
import os
import signal
import statistics
import tempfile
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from concord.bench import stopped
from concord.bench.bare import bare_loop
from concord.bench.bus import bus_floor
from concord.bench.variants import SWITCHES as _SWITCHES
from concord.bench.variants import Variant


@contextmanager
def variant_environment(variant: Variant) -> Iterator[None]:
    """This process's environment switched to ``variant`` (for a launcher's children), restored after."""
    saved = {var: os.environ.get(var) for var in _SWITCHES}
    wanted = variant.env({})
    try:
        for var in _SWITCHES:
            os.environ.pop(var, None)
        os.environ.update(wanted)
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


#: s a concord trial may take to start (a variant whose links never come up fails instead of waiting a minute)
TRIAL_START_TIMEOUT = 30.0
#: lowest rate, ticks/s, a concord trial may run at before it is stopped as failed: a variant whose every
#: round waits out the command timeout (1 s) would otherwise take ``ticks`` seconds
TRIAL_SLOWEST = 10.0


def trial_limit(ticks: int) -> float:
    """Wall s after which a concord trial of ``ticks`` ticks is stopped and counted as failed."""
    return TRIAL_START_TIMEOUT + 15.0 + ticks / TRIAL_SLOWEST


def concord_loop(segments: int, ticks: int, variant: Variant, limit: float | None = None) -> dict:
    """One lockstep run of concord (no recorder) with ``variant``'s settings: ticks/s and stale rounds.

    A run still going after ``limit`` wall s (default :func:`trial_limit`) is stopped as a stop signal
    would stop it, and the trial fails with ``RuntimeError``.
    """
    from concord.config import make_config
    from concord.launch.launcher import Launch, Launcher, stop_if_interrupted

    limit = trial_limit(ticks) if limit is None else limit
    cfg = make_config(None, {"segments": segments, "duration": ticks * 0.01, "dt": 0.01, "mode": "lockstep"})
    with variant_environment(variant), tempfile.TemporaryDirectory(prefix="concord-ab-") as tmp:
        launcher = Launcher(cfg, cfg.waypoints(), Launch(run_dir=Path(tmp), monitor=False, link=variant.link,
                                                         start_timeout=TRIAL_START_TIMEOUT))
        timed_out = threading.Event()

        def stop() -> None:
            timed_out.set()
            launcher.interrupted = launcher.interrupted or signal.SIGTERM

        timer = threading.Timer(limit, stop)
        timer.daemon = True
        timer.start()
        try:
            summary, code = launcher.run()
        finally:
            timer.cancel()
            stop_if_interrupted(launcher)  # a stop signal ends the benchmark; the time limit's own stop, the trial
    if timed_out.is_set():
        raise RuntimeError(f"the run was stopped after {limit:g} s (slower than {TRIAL_SLOWEST:g} ticks/s)")
    if summary is None:
        raise RuntimeError(f"the run failed (exit {code})")
    return {"ticks_per_s": summary["ticks_per_s"], "stale_rounds": summary["stale_rounds"]}


def rotated(items: list, by: int) -> list:
    """``items`` rotated left by ``by`` (each repeat starts with another variant)."""
    if not items:
        return []
    by %= len(items)
    return items[by:] + items[:by]


def spread(values: list[float]) -> dict:
    """Median, lowest and highest of ``values`` (None for none)."""
    if not values:
        return {"median": None, "low": None, "high": None, "n": 0}
    return {"median": statistics.median(values), "low": min(values), "high": max(values), "n": len(values)}


def _trial(run: Callable[[], dict]) -> dict:
    try:
        return run()
    except Exception as exc:  # a variant that deadlocks or fails is a finding, not the end of the bench
        return {"error": f"{type(exc).__name__}: {exc}"}


def ab_trials(segments: list[int], variants: list[Variant], repeats: int, ticks: int, *,
              floor_round_trips: int = 2000, concord: bool = False,
              bare: Callable[..., dict] = bare_loop, floor: Callable[..., dict] = bus_floor,
              loop: Callable[..., dict] = concord_loop, progress: Callable[[str], None] | None = None,
              into: list[dict] | None = None) -> list[dict]:
    """Every trial, interleaved: repeat by repeat, each size, each variant in that repeat's rotated order (appended
    to ``into`` as each ends, if given)."""
    trials: list[dict] = [] if into is None else into

    def add(bench: str, r: int, n: int | None, v: Variant, run: Callable[[], dict]) -> None:
        trial = {"bench": bench, "repeat": r, "segments": n, "variant": v.name, **_trial(run)}
        trials.append(trial)
        if progress:
            figure = _figure(trial)
            said = trial["error"] if figure is None else f"{figure:.0f} {'round trips/s' if n is None else 'ticks/s'}"
            progress(f"repeat {r + 1} of {repeats}: {bench}{'' if n is None else f' N={n}'} {v.name}: {said}")

    for r in range(repeats):
        order = rotated(variants, r)
        for v in order:
            add("floor", r, None, v, functools.partial(floor, floor_round_trips, variant=v))
        for n in segments:
            for v in order:
                add("bare", r, n, v, functools.partial(bare, n, ticks, variant=v))
                if concord:
                    add("concord", r, n, v, functools.partial(loop, n, ticks, v))
        if progress:
            progress(f"repeat {r + 1} of {repeats} done")
    return trials


def _figure(trial: dict) -> float | None:
    """A trial's figure, larger is better: ticks/s, or round trips per s for the bus floor."""
    if "error" in trial:
        return None
    if trial["bench"] == "floor":
        return 1e6 / trial["rtt_us"]
    return trial["ticks_per_s"]


def summarise(trials: list[dict], baseline: str) -> list[dict]:
    """Per bench, size and variant: the figure's spread over repeats and its paired ratio to ``baseline``."""
    groups: dict[tuple, list[dict]] = {}
    for t in trials:
        groups.setdefault((t["bench"], t["segments"], t["variant"]), []).append(t)
    out = []
    for (bench, n, name), ts in groups.items():
        base = {t["repeat"]: _figure(t) for t in groups.get((bench, n, baseline), [])}
        figures = [f for f in map(_figure, ts) if f is not None]
        ratios = [f / b for t in ts
                  if (f := _figure(t)) is not None and (b := base.get(t["repeat"]))]
        row = {"bench": bench, "segments": n, "variant": name, "figure": spread(figures),
               "ratio_to_baseline": spread(ratios), "failures": sum("error" in t for t in ts),
               "errors": sorted({t["error"] for t in ts if "error" in t})}
        if bench == "floor":
            row["cpu_per_message_us"] = spread([t["cpu_per_message_us"] for t in ts if "error" not in t])
        if bench == "concord":
            row["stale_rounds"] = sum(t.get("stale_rounds", 0) for t in ts if "error" not in t)
        out.append(row)
    return out


def bench_ab(segments: list[int], variants: list[Variant], repeats: int, ticks: int, **kw) -> dict:
    """The trials and their summary (the first variant is the baseline); a stop signal ends it with the trials that
    ended (:class:`concord.bench.BenchStopped`)."""
    trials: list[dict] = []
    try:
        ab_trials(segments, variants, repeats, ticks, into=trials, **kw)
    except KeyboardInterrupt as stop:
        done = 1 + max(t["repeat"] for t in trials) if trials else 0  # the repeats begun, the last maybe not ended
        raise stopped(stop, _ab_result(variants, done, ticks, trials) if trials else None) from None
    return _ab_result(variants, repeats, ticks, trials)


def _ab_result(variants: list[Variant], repeats: int, ticks: int, trials: list[dict]) -> dict:
    return {"benchmark": "ab", "baseline": variants[0].name, "repeats": repeats, "ticks": ticks,
            "variants": {v.name: v.about for v in variants}, "summary": summarise(trials, variants[0].name),
            "trials": trials}


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def format_bench_ab(result: dict) -> str:
    """The summary as a table: median [low, high] of each figure and of its paired ratio to the baseline."""
    repeats = result["repeats"]
    lines = [f"{repeats} interleaved repeat{'s' if repeats != 1 else ''}, {result['ticks']} ticks per loop trial;"
             f" ratio = the trial / the baseline's trial of the same repeat ({result['baseline']})",
             f"{'bench':>7} {'N':>3} {'variant':>19} {'median':>8} {'low':>8} {'high':>8}"
             f" {'ratio':>6} {'low':>6} {'high':>6} {'failed':>6}  unit"]
    for row in result["summary"]:
        f, q = row["figure"], row["ratio_to_baseline"]
        unit = "round trips/s" if row["bench"] == "floor" else "ticks/s"
        if row["bench"] == "floor" and row["cpu_per_message_us"]["median"] is not None:
            unit += f" (CPU {row['cpu_per_message_us']['median']:.0f} us/message)"
        if row.get("stale_rounds"):
            unit += f", {row['stale_rounds']} stale rounds"
        lines.append(f"{row['bench']:>7} {row['segments'] or '':>3} {row['variant']:>19}"
                     f" {_num(f['median'], '.0f'):>8} {_num(f['low'], '.0f'):>8} {_num(f['high'], '.0f'):>8}"
                     f" {_num(q['median'], '.2f'):>6} {_num(q['low'], '.2f'):>6} {_num(q['high'], '.2f'):>6}"
                     f" {row['failures']:>6}  {unit}")
        for err in row["errors"][:1]:
            lines.append(f"{'':>12}failed: {err[:100]}")
    for name, about in result["variants"].items():
        lines.append(f"  {name}: {about}")
    return "\n".join(lines)
