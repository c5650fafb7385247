"""``concord faults SUITE.toml|DIR``: run fault-injection scenarios and tabulate what the robot did.

Each scenario is a normal scenario file with ``[[faults]]`` tables; a directory
is run file by file in name order.  Every run is recorded, and its row is read
back from the MCAP:

* ``detection_ms``: wall time from the launcher's ``fault`` event to the first
  detection event (``death``, ``stale``, ``leader_lost``) after it, both as the
  recorder received them;
* ``reconverge_s``: sim time from the first fault until the tip error last
  left the gamma ball (``None`` if it ends outside);
* ``max_error_after_fault``: the largest tip error from the first fault on (cm);
* ``lost_ticks``: tip samples missing from the MCAP (ticks the plant ran, minus
  distinct ticks recorded).

``concord faults --delay-margin`` bisects the wall delay of every agent's outgoing
messages (realtime) until the bracket is within ``precision`` (5 %) of its lower end,
and gives beside it the margin of the loop's characteristic equation
(:mod:`concord.faults.margin`) and the consensus theory's ``tau* = pi / (2 lambda_max)``.
A run converges if its tip error's envelope still shrinks in its last quarter
(:func:`delay_decays`); :func:`loopback_delay_run` is the same run on the loopback bus.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bus_config import defaults as D
from bus_config.node.text import one_line
from bus_config.wire import codec
from concord.analysis.metrics import replay_switching
from concord.analysis.runlog import event_detail
from concord.config import (
    SUITE_TIMEOUT,
    ConfigError,
    RunConfig,
    check_config_event,
    check_distributed,
    is_robot_description,
    load_scenario,
    make_config,
    path_laplacian_lambda_max,
)
from concord.faults.inject import parse_faults
from concord.faults.margin import model_margin
from concord.launch.launcher import Launch, Launcher, StartRefusedError
from concord.launch.run_dir import holds_a_run
from recorder.mcap_read import read_messages

DETECTION_SLACK_NS = 250_000_000  # a detection sent just before the fault ended may be logged just after


def suite_descriptions(path: Path) -> list[Path]:
    """The robot descriptions among a suite directory's ``*.toml`` (its scenarios may name them): not run."""
    return [f for f in sorted(path.glob("*.toml")) if is_robot_description(f)] if path.is_dir() else []


def suite_files(path: Path) -> list[Path]:
    """The scenario files of a suite: one file, or every ``*.toml`` of a directory but its robot descriptions."""
    if path.is_dir():
        descriptions = suite_descriptions(path)
        files = [f for f in sorted(path.glob("*.toml")) if f not in descriptions]
        if not files:
            only = f" (only robot descriptions: {', '.join(f.name for f in descriptions)})" if descriptions else ""
            raise ConfigError(f"faults: no .toml scenario in {path}{only}")
        return files
    if not path.exists():
        raise ConfigError(f"faults: {path} does not exist")
    return [path]


def load_suite(path: Path) -> list[tuple[Path, RunConfig]]:
    """Every scenario of the suite, validated before anything runs."""
    out = []
    for file in suite_files(path):
        data, base = load_scenario(file)
        try:  # a relative robot file or trajectory is the scenario's neighbour, as for concord up
            cfg = check_distributed(make_config(data, {}, base))
            check_config_event(cfg)  # every suite run is recorded
            parse_faults(cfg.faults, cfg.segments, cfg.duration)
        except ConfigError as exc:
            raise ConfigError(f"{file}: {exc}") from None
        out.append((file, cfg))
    return out


def _events(mcap: Path) -> list[tuple[int, Any]]:  # (log time, the decoded Event)
    out = []
    for _channel, log_time, _pub, _seq, data in read_messages(mcap, ["event"]):
        try:
            out.append((log_time, codec.decode("event", data)))
        except codec.BadMessage:
            continue
    return out


def _recorded_tip_ticks(mcap: Path) -> set[int]:
    ticks = set()
    for _channel, _log, _pub, _seq, data in read_messages(mcap, ["tip"]):
        try:
            msg = codec.decode("tip", data)
        except codec.BadMessage:
            continue
        if msg.stage == 0:
            ticks.add(msg.tick)
    return ticks


def first_detection_ms(events: list[tuple[int, Any]]) -> float | None:
    """ms from the first fault to its detection, from the recorded events ``(log_time_ns, event)``.

    A detection is a ``death`` or ``stale`` event of the faulted segment (for the leader, ``leader_lost``,
    or the ``stale`` of the live end that waits for its term: a frozen leader keeps its token until its lease
    lapses), logged between the fault's start and ``DETECTION_SLACK_NS`` after its end (a kill has no end).
    Anything else, such as another segment held still under load, is no detection of it.
    """
    starts = [(t, e) for t, e in events if e.kind == "fault"]
    if not starts:
        return None
    t0, fault = starts[0]
    detail = event_detail(fault)
    ends = [t for t, e in events
            if e.kind == "fault_end" and t >= t0 and event_detail(e).get("spec") == detail.get("spec")]
    t_end = ends[0] + DETECTION_SLACK_NS if ends else float("inf")
    if detail.get("target") == "leader":
        def detects(e: Any) -> bool:
            return e.kind == "leader_lost" or (e.kind == "stale" and bool(event_detail(e).get("waits_for_term")))
    else:
        def detects(e: Any) -> bool:
            return e.kind in ("death", "stale") and fault.segment > 0 and e.segment == fault.segment
    hits = [t for t, e in events if t0 <= t <= t_end and detects(e)]
    return (min(hits) - t0) / 1e6 if hits else None


def recovery_ms(events: list[tuple[int, Any]], t0: int, target: str) -> float | None:
    """ms from a restart fault at ``t0`` (ns) until its target is back in the loop, from the events: the plant's
    ``leader_back`` for the leader (once the live end's command holds the new leader's term), its ``join`` of
    segment N for segN; None if neither came."""
    if target == "leader":
        def back(e: Any) -> bool:
            return e.kind == "leader_back"
    else:
        index = int(target[3:]) if target.startswith("seg") and target[3:].isdigit() else -1

        def back(e: Any) -> bool:
            return e.kind == "join" and e.source == "plant" and e.segment == index
    hits = [t for t, e in events if t >= t0 and back(e)]
    return (min(hits) - t0) / 1e6 if hits else None


def fault_outcomes(events: list[tuple[int, Any]], fired: list[dict], tips: np.ndarray, waypoints: np.ndarray,
                   gamma: float, dt: float) -> list[dict]:
    """Each fault that fired: when it was detected (ms after it, from the events ``(log_time_ns, event)``; for a
    restart, when its target was back in the loop, :func:`recovery_ms`), the largest tip error after it and whether
    it grew past its value at the fault, when the tip was back within gamma for good (s after it; None if never),
    and whether it had been within gamma before the fault at all."""
    errors = replay_switching(tips, waypoints, gamma).errors
    out = []
    for fault in fired:
        if fault.get("phase") != "start":
            continue
        spec = fault.get("spec")
        ours = [(t, e) for t, e in events
                if e.kind not in ("fault", "fault_end") or event_detail(e).get("spec") == spec]
        detectable = fault.get("target") != "recorder" and any(e.kind == "fault" for _t, e in ours)
        action = fault.get("action") or str(spec).partition(":")[0]
        restart = action == "restart" and detectable
        t0 = next((t for t, e in ours if e.kind == "fault"), None)
        start = round(fault["sim_time"] / dt)
        after = errors[min(len(errors) - 1, start):]
        outside = np.nonzero(after >= gamma)[0]
        back = None if len(outside) and outside[-1] == len(after) - 1 else \
            (0.0 if len(outside) == 0 else float((outside[-1] + 1) * dt))
        out.append({"spec": spec, "target": fault.get("target"), "action": action, "sim_time": fault["sim_time"],
                    "detection_ms": first_detection_ms(ours) if detectable and not restart else None,
                    **({"recovery_ms": recovery_ms(ours, t0, str(fault.get("target"))) if t0 is not None else None}
                       if restart else {}),
                    "max_error_after": float(after.max()) if len(after) else None, "reconverge_s": back,
                    # the tip within gamma before the fault (else "back within gamma" is its first arrival), and
                    # whether |E| ever grew past its value at the fault
                    "arrived_before": bool(np.any(errors[:start] < gamma)),
                    "error_grew": bool(len(after) and after.max() > after[0])})
    return out




def analyse(cfg: RunConfig, summary: dict, mcap: Path, tips: np.ndarray, waypoints: np.ndarray) -> dict:
    """One row of the table from a finished run."""
    events = _events(mcap)
    faults = [(t, e) for t, e in events if e.kind == "fault"]
    fired = [f for f in summary.get("faults", []) if f.get("phase") == "start"]
    t_fault = faults[0][1].sim_time if faults else (fired[0]["sim_time"] if fired else None)
    detection_ms = first_detection_ms(events)
    not_fired = [f"{m['spec']} ({m['phase']}): {m['reason']}" for m in summary.get("faults_not_fired") or []]
    errors = replay_switching(tips, waypoints, cfg.gamma).errors
    dt = summary["dt"]
    # nothing fired: no "after the fault" (the whole run would count as after it)
    after = errors[min(len(errors) - 1, round(t_fault / dt)):] if t_fault is not None else errors[:0]
    outside = np.nonzero(after >= cfg.gamma)[0]
    reconverge = None
    if summary["converged"] and t_fault is not None:
        reconverge = 0.0 if len(outside) == 0 else float((outside[-1] + 1) * dt)
    recorded = _recorded_tip_ticks(mcap)
    return {
        "scenario": cfg.name,
        "faults": ", ".join(cfg.faults),
        "repair": cfg.repair,
        "mode": cfg.mode,
        "detection_ms": detection_ms,
        "converged": summary["converged"],
        "reconverge_s": reconverge,
        "final_error": summary["final_error"],
        "max_error_after_fault": float(after.max()) if len(after) else None,
        "lost_ticks": (summary["ticks"] + 1) - len(recorded),
        "status": summary.get("status"),
        "stale_rounds": summary.get("stale_rounds"),
        "replaced_processes": summary.get("replaced_processes", []),
        "final_lengths": summary["final_lengths"],
        "not_fired": not_fired,
    }


class SuiteInterruptedError(Exception):
    """Ctrl-C or SIGTERM during a suite's run: the suite stops there; ``code`` is 128 + signal."""

    def __init__(self, code: int, partial: dict | None = None) -> None:
        super().__init__(f"interrupted (exit {code})")
        self.code, self.partial = code, partial


def default_run_root(kind: str) -> Path:
    """Where a fault suite's runs (``kind`` ``faults``) or the delay margin's (``delay-margin``) go when no
    ``--run-root`` is given: a new directory under ``runs/``, named for the time and this process."""
    return Path("runs") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"


def check_run_root(run_root: Path, suite: list[tuple[Path, RunConfig]]) -> None:
    """ConfigError if a run of the suite would go where an earlier run is (``run_root/<scenario>``)."""
    earlier = [str(Path(run_root) / f.stem) for f, _ in suite if holds_a_run(Path(run_root) / f.stem)]
    if earlier:
        raise ConfigError(f"--run-root: {earlier[0]} holds an earlier run; give a new directory")


def run_suite(path: Path, run_root: Path | None = None,
              suite: list[tuple[Path, RunConfig]] | None = None) -> dict:
    """Run every scenario of the suite at ``path`` (``suite``: its scenarios, :func:`load_suite` read already);
    return the rows."""
    suite = load_suite(path) if suite is None else suite
    if run_root is not None:
        check_run_root(run_root, suite)
    root = Path(run_root) if run_root else default_run_root("faults")
    rows: list[dict] = []
    current: tuple[RunConfig, Path] | None = None  # the run whose launcher was made last: it may have no row yet

    def row_of(cfg: RunConfig, run_dir: Path, status: str) -> dict:
        return {"scenario": cfg.name, "faults": ", ".join(cfg.faults), "repair": cfg.repair, "status": status,
                "run_dir": str(run_dir)}

    def stopped(code: int) -> SuiteInterruptedError:
        """The suite ends here: a run started and not done says so in its row, and no later run starts."""
        if current is not None and (not rows or rows[-1]["run_dir"] != str(current[1])):
            rows.append(row_of(*current, f"interrupted (exit {code})"))
        return SuiteInterruptedError(code, {"suite": str(path), "run_root": str(root), "runs": rows})

    try:  # a stop signal outside a launcher's run (while a run is analysed) ends the suite as well
        for file, cfg in suite:
            run_dir = root / file.stem
            record = run_dir / "run.mcap"
            faults = parse_faults(cfg.faults, cfg.segments, cfg.duration)
            waypoints = cfg.waypoints(file.parent)
            launcher = Launcher(cfg, waypoints, Launch(run_dir=run_dir, record=record, faults=faults,
                                                       bridge=cfg.repair == "bridge",
                                                       cmd_timeout=D.FAULT_CMD_TIMEOUT))
            current = (cfg, run_dir)
            try:
                summary, code = launcher.run()
            except (RuntimeError, StartRefusedError) as exc:  # no run to analyse (the plant ran no tick, a child
                code = D.EXIT_BAD_INPUT if isinstance(exc, StartRefusedError) else D.EXIT_RUN_FAILED  # refused)
                print(f"concord: faults: {cfg.name}: {one_line(exc)}", file=sys.stderr)
                rows.append(row_of(cfg, run_dir, f"failed (exit {code})"))
                continue
            if summary is None:
                if launcher.interrupted is not None:
                    raise stopped(code)
                rows.append(row_of(cfg, run_dir, f"failed (exit {code})"))
                continue
            row = analyse(cfg, summary, record, _tips_of(launcher), waypoints)
            row["run_dir"] = str(run_dir)
            rows.append(row)
            if launcher.interrupted is not None:  # a stop that came as the run closed: it is whole, the suite ends
                raise stopped(D.EXIT_SIGNAL + launcher.interrupted)
    except KeyboardInterrupt as stop:
        raise stopped(D.EXIT_SIGNAL + getattr(stop, "signum", signal.SIGINT)) from None
    return {"suite": str(path), "run_root": str(root), "runs": rows}


def _tips_of(launcher: Launcher) -> np.ndarray:
    """Every tick's tip: the plant's result, or the recording if the plant died."""

    if launcher.result_path.exists():
        return np.array(json.loads(launcher.result_path.read_text())["tips"], dtype=float)
    from concord.analysis.runlog import read_run

    record = launcher.opts.record
    assert record is not None  # no plant result: Launcher.run had a summary only from the recording
    return read_run(record).tips


def fault_cell(faults: str, repair: str, width: int = 34) -> str:
    """A run's faults in the table's column of ``width``, with the repair when it is not the default: a list too
    long for the column is cut with ``...`` before the repair, which is always shown."""
    tail = f", repair {repair}" if repair != D.REPAIR else ""
    if len(faults) + len(tail) <= width:
        return faults + tail
    return faults[:max(width - len(tail) - 3, 0)] + "..." + tail


def format_suite(result: dict) -> str:
    head = f"{'scenario':<26} {'fault':<34} {'detect ms':>9} {'conv':>5} {'reconv s':>8} {'final |E|':>10}" \
           f" {'max |E|':>8} {'lost':>5}  status"
    lines = [head]
    for r in result["runs"]:
        if "converged" not in r:
            lines.append(f"{r['scenario']:<26} {fault_cell(r['faults'], r.get('repair', D.REPAIR)):<34} {r['status']}")
            continue
        det = "-" if r["detection_ms"] is None else f"{r['detection_ms']:.1f}"
        faults = fault_cell(r["faults"], r.get("repair", D.REPAIR))
        rec = "-" if r["reconverge_s"] is None else f"{r['reconverge_s']:.2f}"
        worst = "-" if r["max_error_after_fault"] is None else f"{r['max_error_after_fault']:.3f}"
        lines.append(
            f"{r['scenario']:<26} {faults:<34} {det:>9} {'yes' if r['converged'] else 'NO':>5} {rec:>8}"
            f" {r['final_error']:>10.2e} {worst:>8} {r['lost_ticks']:>5}  {r.get('status') or 'ok'}"
        )
        lines.extend(f"  {r['scenario']}: fault {miss} did not happen" for miss in r.get("not_fired") or [])
    lines.append("detect ms: from the first fault to a death or stale event of its own target (for the leader, "
                 "leader_lost or the live end's stale waiting for its term); conv: the tip within gamma at the end; "
                 "reconv s: sim time from the first fault until the tip last entered the gamma ball; max |E|: the "
                 "largest tip error after the fault (cm); lost: ticks the plant ran that the recording lacks (a "
                 "killed recorder's)")
    lines.append(SUITE_TIMEOUT[0].lower() + SUITE_TIMEOUT[1:])
    if result.get("run_root"):
        lines.append(f"runs (logs and MCAP of each) in {result['run_root']}")
    return "\n".join(lines)


def delay_margin_theory(n: int) -> float:
    """``tau* = pi / (2 lambda_max(L))``: the delay beyond which ``xdot = -L x(t - tau)`` loses stability."""
    return float(np.pi / (2.0 * path_laplacian_lambda_max(n)))


ROUNDOFF = 1e-12  # |E| / |E0| this small is round-off: converged, whatever its last wiggles do
DECAY = 0.95  # a quarter's envelope must shrink at least this much: an oscillation that holds its size is no decay


def delay_decays(errors: np.ndarray) -> tuple[bool, float]:
    """Whether a delayed run converges, and the ratio it is judged by.

    Inside its margin the linear loop decays geometrically once the start's transient is gone, beyond it
    a root outside the unit circle grows: the run converges if its last quarter's largest error is below
    the quarter's before by DECAY (the ratio, ``rho^(ticks / 4)`` of the dominant root; DECAY moves the
    boundary by a root modulus of ``1 - 0.05 / (ticks / 4)`` at most) and below the error it started
    from, or the error is at round-off.  A run whose late error exceeds its start has grown out of the
    small errors the linear loop describes: bounded by the arm's reach, its error then swings without
    a trend, and a quarter that happens to swing less is no decay (a 0.3-s delay of processes, N = 5:
    late errors of 10 to 440 cm from a start of 4.8, ratios from 0.92 to 5.9).
    """
    e = np.asarray(errors, dtype=float)
    q = len(e) // 4
    if q == 0 or not np.all(np.isfinite(e)):
        return False, math.nan
    late = e[3 * q :].max()
    ratio = float(late / e[2 * q : 3 * q].max()) if e[2 * q : 3 * q].max() > 0 else 0.0
    return bool(e[-1] <= ROUNDOFF * e[0] or (ratio < DECAY and late < e[0])), ratio


def _delay_config(segments: int, time_scale: float, duration: float, rate: float, specs: list[str],
                  wall_delay: float) -> RunConfig:
    # the paper's law (free shapes): the margin's model (concord/faults/margin.py) is of that loop
    return make_config(None, {"segments": segments, "mode": "realtime", "rate": rate, "time_scale": time_scale,
                              "duration": duration, "faults": specs, "name": f"delay_{wall_delay * 1000:.0f}ms",
                              "shape": "free"})


def _delay_row(cfg: RunConfig, wall_delay: float, tips: np.ndarray, final_error: float) -> dict:
    errors = np.linalg.norm(tips - cfg.waypoints()[-1], axis=1)
    ok, ratio = delay_decays(errors)
    return {"wall_delay_s": wall_delay, "sim_delay_s": wall_delay * cfg.time_scale, "converged": ok,
            "envelope_ratio": ratio, "final_error": final_error}


DELAY_AT = 0.5  # s of sim time: when every agent's delay begins (the start's first commands are in)


def process_delay_run(segments: int, wall_delay: float, time_scale: float, duration: float, rate: float,
                      run_dir: Path) -> dict:
    """One realtime run of processes with every agent's outgoing messages held back ``wall_delay`` s."""
    specs = [f"delay:seg{i}={wall_delay * 1000:.1f}ms@{DELAY_AT:g}s+100000s" for i in range(1, segments + 1)]
    cfg = _delay_config(segments, time_scale, duration, rate, specs, wall_delay)
    launcher = Launcher(cfg, cfg.waypoints(), Launch(run_dir=run_dir, faults=parse_faults(specs, segments),
                                                     stale=max(1.0, 4 * wall_delay)))
    summary, code = launcher.run()
    if launcher.interrupted is not None:  # a stop as the run closed ends the margin's runs too
        raise SuiteInterruptedError(D.EXIT_SIGNAL + launcher.interrupted)
    if summary is None:
        raise RuntimeError(f"delay run failed (exit {code})")
    return {**_delay_row(cfg, wall_delay, _tips_of(launcher), summary["final_error"]), "run_dir": str(run_dir),
            "deadline_misses": summary.get("deadline_misses")}


def loopback_delay_run(segments: int, wall_delay: float, time_scale: float, duration: float, rate: float,
                       run_dir: Path | None = None) -> dict:
    """The same run on the loopback bus (the cores in one process, the virtual clock): deterministic."""
    from concord.sim.loopback import LoopbackRun

    cfg = _delay_config(segments, time_scale, duration, rate, [], wall_delay)
    run = LoopbackRun(cfg, cfg.waypoints(), timing={"stale": max(1.0, 4 * wall_delay)})

    def delay_every_agent() -> None:
        for i in range(1, segments + 1):
            run.bus.set_delay(f"seg{i}", wall_delay)

    run.on_tick(round(DELAY_AT / cfg.dt), delay_every_agent)
    result = run.run()
    tips = np.array(result["tips"], dtype=float)
    return _delay_row(cfg, wall_delay, tips, float(np.linalg.norm(tips[-1] - cfg.waypoints()[-1])))


def bisect_delay(run: Callable[[float, str], dict], lo: float, hi: float, precision: float,
                 steps: int | None = None) -> tuple[list[dict], float | None, float | None]:
    """Bisect the wall delay between ``lo`` (must converge) and ``hi`` (must not): the runs and the bracket.

    It stops after ``steps`` bisections, or (``steps`` None) once the bracket is narrower than ``precision``
    times its lower end.  ``run(delay, tag)`` returns a row with ``converged``.
    """
    runs = [run(lo, "d0"), run(hi, "d1")]
    if not runs[0]["converged"] or runs[1]["converged"]:
        return runs, None, None
    good, bad = lo, hi
    k = 0
    while (k < steps) if steps is not None else (bad - good > precision * good):
        mid = 0.5 * (good + bad)
        row = run(mid, f"m{k}")
        runs.append(row)
        good, bad = (mid, bad) if row["converged"] else (good, mid)
        k += 1
    return runs, good, bad


def delay_margin(segments: int = 5, lo: float = 0.05, hi: float = 0.30, steps: int | None = None,
                 precision: float = 0.05, time_scale: float = 2.0, duration: float = 30.0, rate: float = 100.0,
                 run_root: Path | None = None, loopback: bool = False) -> dict:
    """Bisect the uniform per-agent wall delay (realtime) at which convergence is lost, beside the margin
    of the loop's characteristic equation (:mod:`concord.faults.margin`) and the theory's ``tau*``.

    Every agent's outgoing messages (state and command) are held back by the same wall delay; in sim
    time that is ``delay * time_scale``.  ``loopback``: the runs on the loopback bus instead of processes.
    """
    root = Path(run_root) if run_root else None
    if root is None and not loopback:  # beside the fault suite's runs (run_suite), kept to be looked at
        root = default_run_root("delay-margin")

    def run(delay: float, tag: str) -> dict:
        if loopback:
            return loopback_delay_run(segments, delay, time_scale, duration, rate)
        assert root is not None
        return process_delay_run(segments, delay, time_scale, duration, rate, root / tag)

    runs, good, bad = bisect_delay(run, lo, hi, precision, steps)
    cfg = make_config(None, {"segments": segments})
    model = model_margin(segments, rate, time_scale, cfg.gain, cfg.waypoints()[-1])
    return {
        "segments": segments,
        "time_scale": time_scale,
        "rate_hz": rate,
        "runs": sorted(runs, key=lambda r: r["wall_delay_s"]),
        "bracket_wall_s": None if good is None or bad is None else [good, bad],  # both None, or neither
        "bracket_sim_s": None if good is None or bad is None else [good * time_scale, bad * time_scale],
        "measured_margin_sim_s": None if good is None or bad is None else 0.5 * (good + bad) * time_scale,
        "model": model,
        "model_margin_sim_s": model["sim_s"],
        "theory_tau_star_s": delay_margin_theory(segments),
        "lambda_max": path_laplacian_lambda_max(segments),
        "run_root": None if root is None else str(root),  # the runs' directories
    }


def format_delay_margin(result: dict) -> list[str]:
    """The human lines of ``concord faults --delay-margin``: each run, the bracket, the model and ``tau*``."""
    lines = [f"delay {r['sim_delay_s']:.4f} s (sim)  {'converges' if r['converged'] else 'DIVERGES'}"
             f"  late |E| ratio {r['envelope_ratio']:.3g}  final |E| {r['final_error']:.3g} cm" for r in result["runs"]]
    bracket = result["bracket_sim_s"]
    measured = "none (the first delay did not converge, or the last did)" if bracket is None else \
        f"between {bracket[0]:.4f} and {bracket[1]:.4f} s"
    model = result["model"]
    lines += [f"measured margin (sim): {measured}",
              f"characteristic equation: {model['sim_s']:.4f} s (first unstable at {model['ticks']} ticks of "
              f"command lag; root moduli {model['radius_below']:.5f} below it, {model['radius_at']:.5f} at it)",
              f"theory tau* = pi / (2 lambda_max) = {result['theory_tau_star_s']:.4f} s (every term delayed alike)"]
    if result.get("run_root"):
        lines.append(f"the runs: {result['run_root']}")
    return lines
