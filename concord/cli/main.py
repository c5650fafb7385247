"""The ``concord`` command line: sim, up, faults, report, replay, resim, bench, creds (docs/design.md)."""

from __future__ import annotations

import argparse
import difflib
import functools
import math
import os
import re
import shlex
import shutil
import sys
import tempfile
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from bus_config.defaults import (
    CMD_TIMEOUT,
    CONTROLLER,
    CONTROLLERS,
    EXIT_BAD_INPUT,
    EXIT_BROKEN_PIPE,
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    EXIT_RUN_FAILED,
    GAIN_MARGIN,
    LINK,
    LINKS,
    MAX_RT_PRIORITY,
    MAX_TICKS,
    NEAR_BASE_FRACTION,
    PEER_MAX_SEGMENTS,
    PLANT,
    PLANTS,
    REALISATIONS,
    REALISE,
    REPAIR,
    REPAIRS,
    ROBOT,
    RT_PRIORITY,
    RUN_PARAMS,
    SHAPE,
    STALE,
    START_TIMEOUT,
    TARGET,
    param_problem,
)
from bus_config.node.args import POINT_METAVAR, PointHelpFormatter
from bus_config.node.files import file_stamp, free_stamp, in_use, keep_earlier, missing_dirs, remove_empty
from bus_config.node.proc import exit_process
from bus_config.node.text import apart, brief, flag_hints, one_line, strict_json
from concord.cli import entry as early_entry
from concord.cli.entry import print_run_end, stopped_early
from concord.cli.outputs import (
    RERUN_URL_SCHEMES,
    check_display,
    check_rerun_target,
    kind_of,
    nothing_in_the_way,
    path_arg,
    regular_file,
    same_file,
    writable_dir,
    writable_file,
)
from concord.cli.sim_progress import SimProgress
from concord.config import (
    SUITE_TIMEOUT,
    ConfigError,
    RunConfig,
    check_config_event,
    check_distributed,
    chord_limits,
    consensus_chord,
    distributed_segments_problem,
    farthest_waypoint,
    is_auto,
    load_scenario,
    make_config,
    robot_reach,
    validate,
)
from recorder import MCAP_SUFFIX, RRD_SUFFIX, rerun_serves
from recorder.mcap_read import is_mcap, nothing_read

LINK_NAMES = {"tcp": "tcp", "unix": "unix sockets"}
EXIT_OUTPUT_FAILED = EXIT_RUN_FAILED  # replay: the viewer, server or file did not take the whole stream
MAX_SERIES_SEGMENT_TICKS = 20_000_000  # segments x ticks kept for series.npz: 480 MB of chords
MAX_BISECTION_STEPS = 12  # --delay-margin --steps: 12 halvings take the bracket below 0.1 ms
BENCH_RATE = 500.0  # Hz: bench realtime's plant rate, bench wake's periods per s
BENCH_DURATION = 60.0  # s: a bench realtime or wake run, a bench loop --ceiling trial
BENCH_QUICK_DURATION = 5.0  # s: the same with --quick
THREADS_MIN_DURATION = 4.0  # s: the shortest run --threads samples (its middle half, START_S after its launch)

if TYPE_CHECKING:
    from concord.launch.launcher import Launcher


class UsageError(Exception):
    """Bad command-line input; reported on one line with exit code 2."""


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", PointHelpFormatter)  # --target X Y [Z]
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:  # one line, exit 2, no usage dump
        raise UsageError(message)


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def check_rt_priority(priority: int | None) -> int:
    """A ``--rt-priority``: the run parameter's rule, then whether the OS grants it here (ConfigError if not)."""
    if priority is None:
        return RT_PRIORITY
    problem = param_problem("rt_priority", priority)
    if problem:
        raise ConfigError(f"--rt-priority: {problem}, got {priority}")
    if priority:
        from bus_config.node.sched import fifo_refusal

        refusal = fifo_refusal(priority)
        if refusal:
            raise ConfigError(f"--rt-priority {priority}: {refusal}")
    return priority


def _gain(text: str) -> float | str:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"neither a number nor auto: {text!r}") from None


def default_text(value: object) -> str:
    """``(default X)`` of a flag's help, from its value in bus_config/defaults.py (a point as ``X Y Z``)."""
    if isinstance(value, (tuple, list)):
        shown = " ".join(f"{c:g}" for c in value)
    elif isinstance(value, float):
        shown = f"{value:g}"
    else:
        shown = str(value)
    return f"(default {shown})"


def _param_default(name: str) -> str:
    return default_text(RUN_PARAMS[name].default)


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", type=path_arg,
                   help="scenario TOML file (its keys stand in for the defaults below)")
    p.add_argument("--segments", type=int, help=f"number of segments N {_param_default('segments')}")
    p.add_argument("--segment-length", type=_float, dest="segment_length",
                   help=f"arc length of each segment, cm {_param_default('segment_length')}")
    p.add_argument("--init-bend", type=_float, dest="init_bend",
                   help=f"initial bend of each arc, rad {_param_default('init_bend')}")
    p.add_argument("--gain", type=_gain, help=f"tip gain K, 1/s {_param_default('gain')}, or auto: {GAIN_MARGIN:g} of "
                   "the largest K that keeps every chord inside the robot description's length limits (concord gains)")
    p.add_argument("--gamma", type=_float, help=f"waypoint switching radius, cm {_param_default('gamma')}")
    p.add_argument("--dt", type=_float, help=f"time step, s {_param_default('dt')}")
    p.add_argument("--duration", type=_float, help=f"simulated time, s {_param_default('duration')}")
    p.add_argument("--target", type=_float, nargs="+", metavar=POINT_METAVAR,
                   help=f"point target, cm {default_text(TARGET)}")
    p.add_argument("--trajectory", help="asu, or a .csv/.json waypoint file (instead of --target)")
    p.add_argument("--spacing", type=_float,
                   help=f"waypoint spacing of built-in trajectories, cm {_param_default('spacing')}")
    p.add_argument("--integrator", choices=RUN_PARAMS["integrator"].choices,
                   help=f"euler (as the paper) or rk4 {_param_default('integrator')}")
    p.add_argument("--shape", choices=RUN_PARAMS["shape"].choices,
                   help="free: the paper's law; continuous: tangent continuity through each segment's null space "
                        f"{_param_default('shape')}")
    p.add_argument("--shape-gain", type=_float, dest="shape_gain",
                   help=f"k_s of shape continuity, 1/s {_param_default('shape_gain')}")
    p.add_argument("--plant", choices=PLANTS,
                   help=f"kinematic: the paper's plant; pcc: a PCC robot, two rates per arc, planar "
                        f"{default_text(PLANT)}")
    p.add_argument("--realise", choices=REALISATIONS,
                   help="--plant pcc: exact, the frame rate relayed within the tick; late, a tick late; naive, "
                        f"ignored (it does not converge) {default_text(REALISE)}")
    p.add_argument("--robot-file", type=path_arg, metavar="FILE",
                   help="a robot description (robots/NAME.toml): lengths, length and bend limits, base clamp")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line last")


def _version() -> str:
    """The installed package's version (a checkout that is not installed has none)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("concord")
    except PackageNotFoundError:
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="concord", description="Decentralized consensus control of soft continuum robots.")
    parser.add_argument("--version", action="version", version=f"concord {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sim = sub.add_parser("sim", help="in-process simulation, no bus")
    _add_run_flags(sim)
    sim.add_argument("--controller", choices=CONTROLLERS,
                     help=f"consensus (eq. 3-5) or centralized, the minimum-norm baseline {default_text(CONTROLLER)}")
    sim.add_argument("--out", type=path_arg, help="write the run's series (series.npz, summary.json) to this directory")
    sim.add_argument("--record", type=path_arg, metavar="FILE.mcap",
                     help="write the run's bus traffic to this MCAP file (the channels of 'concord up')")

    up = sub.add_parser("up", help="plant + N agents + leader, each its own OS process, over Zenoh")
    _add_run_flags(up)
    up.add_argument("--mode", choices=RUN_PARAMS["mode"].choices,
                    help="lockstep: each tick waits for every command; realtime: the plant on its period "
                         f"{_param_default('mode')}")
    up.add_argument("--rate", type=_float, help=f"realtime: plant rate, Hz {_param_default('rate')}")
    up.add_argument("--time-scale", type=_float, dest="time_scale",
                    help=f"realtime: simulated s per wall s {_param_default('time_scale')}")
    up.add_argument("--run-dir", type=path_arg,
                    help="where logs, PIDs and results go (default runs/<name>-<time>-<pid>)")
    up.add_argument("--robot", default=ROBOT,
                    help=f"the bus's robot name: keys are concord/<robot>/... {default_text(ROBOT)}; not a robot "
                         "description (its lengths and limits): that is --robot-file, or the scenario's robot key")
    up.add_argument("--cmd-timeout", type=_float, default=None,
                    help=f"lockstep: hold an agent still after this many wall s of silence (default {CMD_TIMEOUT:g})")
    up.add_argument("--start-timeout", type=_float, default=None,
                    help=f"wall s to wait for every agent and the leader to join before the run starts with those "
                         f"present (default {START_TIMEOUT:g})")
    up.add_argument("--stale", type=_float, default=None,
                    help=f"realtime: commands older than this many wall s count as zero (default {STALE:g})")
    up.add_argument("--rt-priority", type=int, default=None, dest="rt_priority", metavar="P",
                    help=f"run the plant's threads on SCHED_FIFO at priority P, 1-{MAX_RT_PRIORITY}, in either mode, "
                         "so that a realtime period starts on time (needs root, CAP_SYS_NICE or RLIMIT_RTPRIO; "
                         "default 0: the OS's scheduling)")
    up.add_argument("--fault", action="append", default=[], metavar="SPEC",
                    help="inject a fault, e.g. kill:seg3@5s, stop:seg2@3s+2s, delay:seg4=50ms@2s+5s, "
                         "restart:leader@6s, term:recorder@4s; times are sim s, or wall s with w (+2sw) "
                         "(repeatable; docs/design.md, Faults)")
    up.add_argument("--repair", choices=REPAIRS,
                    help=f"bridge: the two neighbours of a dead segment sum over each other; none: the chain "
                         f"may split there, each part reaching consensus within itself {default_text(REPAIR)}")
    up.add_argument("--record", type=path_arg, metavar="FILE.mcap",
                    help="MCAP file the recorder writes (default <run-dir>/run.mcap)")
    up.add_argument("--no-record", action="store_true", dest="no_record", help="run without the recorder")
    up.add_argument("--rerun", metavar="TARGET",
                    help="stream live to Rerun: spawn (a viewer here), serve[:WEB[:GRPC]] (a web viewer served from "
                         "this machine until Ctrl-C, for a headless one: its page on port WEB reads the run from "
                         "port GRPC, free ones unless given; on every interface, unauthenticated: Rerun's servers "
                         "take no address; from another machine, an ssh tunnel of both ports, which the run prints), "
                         "save:OUT.rrd (or OUT.rrd) or rerun+http://HOST:PORT/proxy")
    up.add_argument("--topology", choices=("peer", "router"),
                    help=f"peer: the plant listens, every process a zenoh peer; router: a router process, every "
                         f"process its client (default: peer up to {PEER_MAX_SEGMENTS} segments, router above)")
    up.add_argument("--link", choices=LINKS,
                    help=f"peer topology: how the processes reach each other, tcp or unix sockets (default {LINK})")
    up.add_argument("--secure", action="store_true",
                    help="router with authentication and access control, every process its own identity "
                         "(fresh credentials in <run-dir>/creds unless --creds; docs/secure.md)")
    up.add_argument("--creds", type=path_arg, metavar="DIR",
                    help="use this 'concord creds' directory (implies --secure)")
    up.add_argument("--tls", action="store_true",
                    help="TLS links: a CA and router certificate, openssl (implies --secure)")

    gains = sub.add_parser("gains", help="the largest gain whose chords stay inside the robot's length limits")
    _add_run_flags(gains)
    from concord.analysis.domain import add_arguments as add_domain_arguments

    add_domain_arguments(sub.add_parser("domain", help="where the law works on the PCC plant: maps and tables"))

    faults = sub.add_parser("faults", help="run a suite of fault-injection scenarios and tabulate them",
                            description=f"Run each scenario of a suite as 'concord up' does, with its [[faults]], "
                                        f"and tabulate them. {SUITE_TIMEOUT}.")
    faults.add_argument("suite", nargs="?", type=path_arg,
                        help="a scenario TOML with [[faults]], or a directory of them")
    faults.add_argument("--delay-margin", action="store_true",
                        help="instead: bisect the uniform agent delay where convergence is lost (realtime)")
    faults.add_argument("--steps", type=int, default=None,
                        help="--delay-margin: bisection steps (default: until the bracket is within 5 %% of it)")
    faults.add_argument("--run-root", type=path_arg,
                        help="where each run's directory goes (default: runs/faults-<time>-<pid>/ for a suite, "
                             "runs/delay-margin-<time>-<pid>/ for --delay-margin)")
    faults.add_argument("--json", action="store_true", help="print the results as one JSON line last")

    from concord.cli.creds import add_parser as add_creds_parser

    add_creds_parser(sub)

    report = sub.add_parser("report", help="the paper's figures as PNG and PDF")
    report.add_argument("run", type=path_arg, metavar="RUN",
                        help="a RUN.mcap, or a run directory (series.npz of 'concord sim --out', or run.mcap)")
    report.add_argument("--out", type=path_arg, required=True, help="directory for the PNG and PDF files")

    replay = sub.add_parser("replay", help="an MCAP of a run into Rerun (also a truncated one)")
    replay.add_argument("mcap", type=path_arg, metavar="RUN", help="RUN.mcap, or a run directory (its run.mcap)")
    where = replay.add_mutually_exclusive_group()
    where.add_argument("--save", type=path_arg, metavar="OUT.rrd",
                       help="write an .rrd file (default: RUN.rrd next to the MCAP)")
    where.add_argument("--connect", metavar="URL", help="send to a Rerun viewer/server, rerun+http://HOST:PORT/proxy")
    where.add_argument("--spawn", action="store_true", help="start a Rerun viewer")
    replay.add_argument("--every", type=int, default=1, help="draw the arcs every k-th tick")
    replay.add_argument("--json", action="store_true", help="print the replay statistics as one JSON line last")

    resim = sub.add_parser("resim", help="re-run every agent's law on its recorded inputs; compare bit for bit")
    resim.add_argument("mcap", type=path_arg, metavar="RUN", help="RUN.mcap, or a run directory (its run.mcap)")
    resim.add_argument("--check", action="store_true",
                       help="exit 1 if any recorded command differs from the law, or none was recorded to check")
    resim.add_argument("--json", action="store_true", help="print the report as one JSON line last")

    bench = sub.add_parser("bench", help="benchmarks (figures and JSON, not tests)")
    bench.add_argument("what", choices=BENCH_WHAT,
                       help="sim: the in-process simulation; record: the recorder; loop: concord beside the bare"
                            " loop; ab: ways of moving messages compared; realtime: a rate held on wall-clock time;"
                            " wake: how late the OS wakes a thread that sleeps until each period")
    bench.add_argument("--segments", type=int, nargs="+",
                       help="loop, ab, realtime: sizes N (default 5 15 50, ab 5 15, realtime 5; --quick: 5)")
    bench.add_argument("--mode", choices=RUN_PARAMS["mode"].choices,
                       help="loop: timing mode (lockstep, the default and only one: a realtime loop runs at its rate, "
                            "which bench realtime measures)")
    bench.add_argument("--ticks", type=int, help="loop, ab: ticks per trial (default 2000, ab 1000; --quick: 300)")
    bench.add_argument("--repeats", type=int,
                       help="loop, ab, realtime, wake: interleaved repeats (default 3, realtime and wake 1; --quick:"
                            " 1)")
    bench.add_argument("--variants", nargs="+", metavar="NAME",
                       help="ab: the ways to compare, the first is the baseline (default: all of them; --quick: "
                            "default and zenoh)")
    bench.add_argument("--concord", action="store_true", help="ab: also run concord's own loop with each variant")
    bench.add_argument("--rate", type=float,
                       help=f"realtime: plant rate; wake: periods per s; Hz (default {BENCH_RATE:g})")
    bench.add_argument("--duration", type=float,
                       help=f"realtime, wake, loop's --ceiling: s per realtime run (default {BENCH_DURATION:g}; "
                            f"--quick: {BENCH_QUICK_DURATION:g})")
    bench.add_argument("--rt-priority", type=int, nargs="+", dest="rt_priority", metavar="P",
                       help="realtime, wake, loop's --ceiling: the plant's (wake: the waking thread's) SCHED_FIFO "
                            "priority, 0 for the OS's scheduling "
                            "(default 0; needs root, CAP_SYS_NICE or RLIMIT_RTPRIO); realtime takes several and runs "
                            "them interleaved, each --repeats times (so does wake); loop takes one")
    bench.add_argument("--beside", nargs="+", choices=("none", "idle", "busy"),
                       help="wake: what runs beside the waking thread, a process per core: none, idle (a busy loop on "
                            "SCHED_IDLE, which keeps a core from halting) or busy (a busy loop on the OS's scheduling);"
                            " several are interleaved (default none)")
    bench.add_argument("--ceiling", action="store_true",
                       help="loop, realtime: find the highest rate sustained for --duration s by bisection")
    bench.add_argument("--bare", action="store_true",
                       help="realtime: also run the bare loop in realtime beside each run (the same rate and "
                            "priority): what the message graph alone holds, and the cores it keeps busy")
    bench.add_argument("--threads", action="store_true",
                       help="realtime: each run's CPU by role (plant, agent: all agents, leader) and kind of thread "
                            "(main, python, zenoh), in cores, and the threads' wakes a tick, over the middle half of "
                            "the run")
    bench.add_argument("--json", action="store_true", help="also print the result as one JSON line, last")
    bench.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    return parser


def _overrides(args: argparse.Namespace) -> dict:
    keys = ("segments", "segment_length", "init_bend", "gain", "gamma", "dt", "duration", "target",
            "trajectory", "spacing", "integrator", "controller", "mode", "rate", "time_scale", "repair", "shape",
            "shape_gain", "plant", "realise")
    out = {k: getattr(args, k, None) for k in keys}
    out["robot"] = getattr(args, "robot_file", None)
    if out["target"] is not None and len(out["target"]) not in (2, 3):
        raise ConfigError("--target: expected X Y [Z]")
    if out["target"] is not None and out["trajectory"] is not None:
        raise ConfigError("--target and --trajectory: give one, not both")
    return out


def config_from_args(args: argparse.Namespace) -> tuple[RunConfig, Path | None]:
    """Defaults, then the scenario file, then the flags; ``args.scenario_keys`` keeps the file's keys."""
    scenario, base = (None, None)
    if args.scenario:
        scenario, base = load_scenario(args.scenario)
    args.scenario_keys = sorted(scenario or {})
    args.scenario_values = dict(scenario or {})
    overrides = _overrides(args)
    try:
        cfg = make_config(scenario, overrides, base)
    except ConfigError as exc:  # a value of the file's, not overridden by a flag: name the file, as its types are
        head = re.match(r"[A-Za-z_]*", exc.field)
        assert head is not None  # the pattern matches the empty string too
        key = head.group()  # robot.bend_limit: a [robot] table's
        if scenario and key in scenario and overrides.get(key) is None:
            raise ConfigError(f"scenario {args.scenario}: {exc}") from None
        raise
    notes = settings_of_the_other_mode(args, cfg.mode)
    given = _given(args, ("realise", "shape", "shape_gain", "gain"))
    notes += plant_notes(cfg.plant, given=given, shape=cfg.shape, named={n: _named(args, n) for n in given})
    notes += description_notes(cfg, _given(args, ("segment_length", "spacing")), lambda n: _named(args, n))
    auto = is_auto(given.get("gain")) and getattr(args, "command", None) != "gains"
    if auto and (note := gain_bound_note(cfg.plant, cfg.bend_limit, _auto_named(_named(args, "gain")))):
        notes.append(note)
    if not math.isclose(cfg.ticks * cfg.dt, cfg.duration, rel_tol=1e-9):
        notes.append(f"duration {cfg.duration:g} s is {cfg.duration / cfg.dt:.4g} steps of {cfg.dt:g} s; the run "
                     f"takes {cfg.ticks} ({cfg.ticks * cfg.dt:g} s)")
    args.config_notes = notes  # each command says them once nothing can refuse its run (a refusal is one line)
    return cfg, base


def say_notes(notes: list[str]) -> None:
    """Each note, one line on stderr."""
    for line in notes:
        print(f"concord: note: {line}", file=sys.stderr)


def _print_summary(summary: dict, as_json: bool) -> None:
    lines = [
        f"segments {summary['segments']}  gain {summary['gain']:g}  dt {summary['dt']:g}  ticks {summary['ticks']}",
        f"tip error {summary['initial_error']:.6g} cm"
        + (" to waypoint 1" if summary.get("waypoints", 1) > 1 else "")
        + f" -> {summary['final_error']:.6g} cm" + (" to the last" if summary.get("waypoints", 1) > 1 else "")
        + f"  ({'converged' if summary['converged'] else 'NOT converged'})",
        f"waypoints reached {summary['waypoints_reached']}/{summary['waypoints']}",
    ]
    cut = summary.get("heading_for")
    if summary.get("rmse") is not None:
        what = "path RMSE" if summary.get("waypoints", 1) > 1 else "RMS distance to the target after its arrival"
        part = " (of the path so far)" if cut and summary["waypoints"] > 1 else ""
        lines.append(f"{what} {summary['rmse']:.6g} cm = {summary['rmse_pct_length']:.4g} % of length{part}")
    if cut and summary.get("waypoints", 1) > 1:
        lines.append(_cut_short_line(summary, cut))
    lines.extend(_shape_lines(summary))
    lines.extend(_run_lines(summary))
    print("\n".join(lines))
    _print_next(summary, as_json)


def _print_next(summary: dict, as_json: bool) -> None:
    """A summary's next steps and, with ``--json``, the summary as the last line."""
    for step in summary.get("next") or []:
        print(f"next: {step}")
    if as_json:
        print(strict_json(summary))


def _cut_short_line(summary: dict, cut: dict) -> str:
    """A trajectory the run ended before: where the leader was heading, and the time the rest would take at the
    pace of the waypoints reached (a pace, not a promise: waypoints far apart take longer)."""
    line = (f"the run ended heading for waypoint {cut['waypoint']} of {summary['waypoints']}, {_g3(cut['error'])} cm "
            f"from it")
    reached, last = summary["waypoints_reached"], cut.get("last_arrival_s")
    if reached and last:
        pace = last / reached
        line += (f"; at the pace so far ({pace:.3g} s a waypoint) all {summary['waypoints']} take about "
                 f"{pace * summary['waypoints']:.3g} s: give a longer --duration")
    return line


def _g3(x: object) -> str:
    """A summary's figure to three digits, ``n/a`` for one it could not give (non-finite: null)."""
    return f"{x:.3g}" if isinstance(x, (int, float)) and not isinstance(x, bool) else "n/a"


def _shape_lines(summary: dict) -> list[str]:
    """What the robot's shape went through: junction angles, bends, chord lengths, and the limits it broke."""
    if summary.get("length_range") is None:
        return []
    ends = [x for r in summary["length_range"] for x in (r or []) if isinstance(x, (int, float))]
    lo, hi = (min(ends), max(ends)) if ends else (None, None)  # a figure that went non-finite is null in it
    pcc = summary.get("plant") == "pcc"  # a PCC plant's lengths are its arcs', the paper's model's its chords
    shape = "PCC arcs" if pcc else f"shape {summary.get('shape', '?')}"
    lines = [f"{shape}: largest junction angle {_g3(summary.get('max_junction_angle'))} rad, "
             f"bends up to {_g3(summary.get('max_bend'))} rad, {'arc lengths' if pcc else 'chords'} {_g3(lo)} to "
             f"{_g3(hi)} cm"]
    first = summary.get("first_violation")
    if first:  # the paper's plant moves chords and frames with no limits: it is watched, not held
        value, bound = apart(first["value"], first["bound"])
        lines.append(f"past the robot's limits {summary['limit_violations']} time(s) (a segment going past one; "
                     f"this plant is not held at them); first at tick {first['tick']}: segment {first['segment']} "
                     f"{first['limit']} {value} (limit {bound})")
    stop = summary.get("first_stop")
    if stop:  # a PCC plant holds an arc at its stops: the law's command is then not what the arc does
        asked, bound = apart(stop["asked"], stop["bound"])
        lines.append(f"held at its stops {summary['stops_held']} segment-tick(s); first at tick {stop['tick']}: "
                     f"segment {stop['segment']} {stop['limit']} asked {asked} (stop {bound})")
    at = summary.get("clearance_at")
    if pcc and at:  # how near two arcs that are not neighbours came: a body thicker than that would touch itself
        arcs = f"arcs {at['arcs'][0]} and {at['arcs'][1]}"
        near, within = summary["min_clearance"], at.get("within")
        accuracy = f"; measured as polylines, within {within:.2g} cm of the arcs' distance" \
            if isinstance(within, float) and within > 0 else ""
        lines.append(f"{arcs} cross or touch at tick {at['tick']}: no robot's body can" if near == 0 else
                     f"arcs that are not neighbours {_g3(near)} cm apart at the nearest ({arcs}, at tick "
                     f"{at['tick']}{accuracy})")
    damped = summary.get("damped_commands")
    if pcc and isinstance(damped, int) and damped > 0:  # near a singular arc the realisation is approximate
        lines.append(f"damped near a singular arc {damped} command(s) (largest mu {_g3(summary.get('max_damping'))}): "
                     "each realised the law's rates only approximately (docs/design.md, \"PCC plant\")")
    return lines


def failed_children(summary: dict) -> dict[str, int]:
    """The children of a distributed run that exited non-zero on their own (no fault targeted them)."""
    targeted = {f.get("target") for f in summary.get("faults") or []}
    return {name: code for name, code in (summary.get("exit_codes") or {}).items()
            if code not in (0, None) and name not in targeted}


def _run_lines(summary: dict) -> list[str]:
    """A distributed run's extras for the human summary: timing, status, faults, where its files are."""
    lines = []
    stale, ticks = summary.get("stale_rounds") or 0, summary.get("ticks")
    if summary.get("mode") == "realtime" and summary.get("achieved_rate_hz") is not None:
        from concord.bench.realtime import miss_detail

        lines.append(f"realtime {summary['achieved_rate_hz']:.1f} Hz of {summary['rate_hz']:g} Hz, "
                     f"{summary['deadline_misses']} deadline misses{miss_detail(summary)}"
                     + (f", {stale} ticks with a segment held still (stale)" if stale else ""))
    if summary.get("rt_priority"):
        on, total = summary.get("plant_fifo_threads") or [None, None]
        held = f"{on} of {total} threads" if on is not None else "its threads' count unknown: no closing figures"
        lines.append(f"the plant on SCHED_FIFO at priority {summary['rt_priority']} ({held})")
    if summary.get("mode") == "lockstep" and stale:
        faulted = any(f.get("phase") == "start" and f.get("action") not in ("kill", "term")  # a process that
                      for f in summary.get("faults") or [])  # ended is out of the chain, not held
        lines.append(f"{stale} of {ticks} ticks held a silent segment still (silent: no command within "
                     f"--cmd-timeout {summary.get('cmd_timeout')} s, and none since; the ticks after that wait go on "
                     "without it), "
                     + ("as its faults make them" if faulted else
                        "so this run differs from 'concord sim'; on a slow machine, raise --cmd-timeout"))
    if summary.get("start_missing") or summary.get("start_without_leader"):
        who = [f"segments {summary.get('start_missing')}"] if summary.get("start_missing") else []
        who += ["the leader"] if summary.get("start_without_leader") else []
        lines.append(f"started without {' and '.join(who)}: not up within --start-timeout "
                     f"{summary.get('start_timeout'):g} s")
    if summary.get("topology") == "router" and not summary.get("secure"):
        lines.append("bus: router topology (a router process, every other process its client)")
    if summary.get("link") not in (None, LINK) and summary.get("topology") == "peer":
        lines.append(f"bus: peers over {LINK_NAMES[summary['link']]} (--link {summary['link']})")
    if summary.get("status") not in (None, "ok"):
        lines.append(f"status {summary['status']}")
    secure = summary.get("secure")
    if secure:
        lines.append(f"secure bus: router with passwords and access control{', TLS' if secure.get('tls') else ''}"
                     f" (credentials in {secure.get('creds')})")
    for stop in summary.get("bus_stops") or []:
        lines.append(f"stopped over the bus at sim {stop['sim_time']:.2f} s by {stop['sender'] or 'an unnamed sender'}"
                     " (anyone on an open bus may send a stop: --secure)")
    for change in summary.get("target_changes") or []:
        last = change["waypoints"][-1]
        lines.append(f"target changed over the bus at sim {change['sim_time']:.2f} s"
                     f" by {change.get('sender') or 'an unnamed sender'}: {len(change['waypoints'])} "
                     f"waypoint(s), to ({', '.join(f'{c:g}' for c in last)}); the error above is to the target in "
                     "force at the end")
    gone = summary.get("leader_gone")
    if gone:
        held = f" ({ticks - gone['tick']} ticks)" if isinstance(ticks, int) and ticks >= gone["tick"] else ""
        lines.append(f"no leader from sim {gone['sim_time']:.2f} s to the end (leader_lost, no leader_back): the "
                     f"plant held the robot still from there{held}, for want of the leader's term")
    outcomes = summary.get("fault_outcomes") or []
    fired = [f for f in summary.get("faults") or [] if f.get("phase") == "start"]
    if fired and not outcomes:  # no outcome to give (a summary read back from an earlier version, say)
        lines.append("faults " + ", ".join(f"{f['spec']} (sim {f['sim_time']:.2f} s)" for f in fired))
    for out in outcomes:
        if "recovery_ms" in out:  # a restart: how long until the process was back in the loop
            seen = ("not back in the loop by the end" if out["recovery_ms"] is None else
                    f"back in the loop after {out['recovery_ms']:.0f} ms")
        else:
            seen = ("no detection (the recorder is nobody's peer)" if out.get("target") == "recorder" else
                    "the run ended with it" if out.get("target") == "plant" and out.get("action") in ("kill", "term")
                    else
                    "not detected" if out["detection_ms"] is None else f"detected after {out['detection_ms']:.0f} ms")
        first = out.get("arrived_before") is False  # never within gamma before it: its arrival is the first
        back = ("not within gamma by the end" if out["reconverge_s"] is None and first else
                "not back within gamma by the end" if out["reconverge_s"] is None else
                f"within gamma {out['reconverge_s']:.2f} s after it, for the first time (it had not arrived before it)"
                if first else f"back within gamma {out['reconverge_s']:.2f} s after it")
        worst = "" if out["max_error_after"] is None else \
            f", |E| {out['max_error_after']:.3g} cm at it and no larger after" if out.get("error_grew") is False else \
            f", largest |E| after it {out['max_error_after']:.3g} cm"
        lines.append(f"fault {out['spec']} at sim {out['sim_time']:.2f} s: {seen}{worst}, {back}")
    if summary.get("run_dir"):
        lines.append(f"run {summary['run_dir']}" + (f"  recorded {summary['mcap']}" if summary.get("mcap") else ""))
    elif summary.get("mcap"):
        lines.append(f"recorded {summary['mcap']}")
    return lines


def _scenario_faults(args: argparse.Namespace, cfg: RunConfig) -> list:
    """The scenario file's ``[[faults]]``, parsed; a bad one names the file, as the file's other errors do."""
    from concord.faults.inject import parse_faults

    try:
        return parse_faults(cfg.faults, cfg.segments, cfg.duration)
    except ConfigError as exc:
        raise ConfigError(f"scenario {args.scenario}: faults: {exc}") from None


def _unmake(run_dir: Path, made: list[Path]) -> None:
    """A run refused before anything ran: its directory, made for it, goes, and each parent made for it that is
    empty now (``runs/``)."""
    shutil.rmtree(run_dir, ignore_errors=True)
    remove_empty(made[1:])  # another run's, or not empty: kept


def leaves_no_new_empty_out(command: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """``command`` (one that writes into ``--out``), whose ``--out`` directory, if the command made it (and the
    parents it made for it), goes again when it ends with nothing in it: refused, stopped, or its write failed (an
    empty directory is all ``rmdir`` takes, so nothing written is lost)."""

    @functools.wraps(command)
    def run(args: argparse.Namespace) -> int:
        made = missing_dirs(Path(args.out)) if getattr(args, "out", None) else []
        code = EXIT_RUN_FAILED
        try:
            code = command(args)
            return code
        finally:
            if code not in (EXIT_OK, EXIT_NOT_CONVERGED):
                remove_empty(made)  # the leaf first, then each parent the command made for it

    return run


def not_in_another_run(flag: str, record: Path, own: Path | None = None) -> None:
    """A recording may not go into the directory of another ``concord up`` run (``own``: this run's), a link's
    where it points: beside that run's logs and results, ``report`` and ``resim`` of the directory would take it for
    that run's (ConfigError). A run's directory is one with a run's marks (``RUN_MARKS``), not any file a run
    also writes (a user's own waypoints.json)."""
    from concord.launch.run_dir import RUN_MARKS, its_run_files, run_files_in

    where = Path(os.path.realpath(record)).parent
    if own is not None and where == own.resolve():
        return
    if held := run_files_in(where, RUN_MARKS):
        raise ConfigError(f"{flag}: {record.parent if record.parent.resolve() == where else where} holds another "
                          f"'concord up' run ({its_run_files(held)}), which a recording there would pass for; give a "
                          "path of its own")


@leaves_no_new_empty_out
def cmd_sim(args: argparse.Namespace) -> int:
    from concord.sim.vectorised import simulate

    cfg, base = config_from_args(args)
    if args.record and cfg.controller != "consensus":
        raise ConfigError("--record: a recording is the bus traffic of the distributed protocol, and the "
                          "centralized baseline has no bus; record a consensus run (or give --out)")
    if args.record:
        check_config_event(cfg)  # else the recording would lack its config
    waypoints = cfg.waypoints(base)
    if args.record:
        writable_file("--record", args.record, MCAP_SUFFIX)
        not_in_another_run("--record", Path(args.record))
    if cfg.faults:
        _scenario_faults(args, cfg)  # a bad spec is bad input here too
    if args.out:
        from concord.launch.run_dir import its_run_files, run_files_in

        if held := run_files_in(Path(args.out)):  # its report would be of this sim's series, not of the run's
            raise ConfigError(f"--out: {args.out} holds a 'concord up' run ({its_run_files(held)}); "
                              "give a directory of its own")
        if cfg.segments * (cfg.ticks + 1) > MAX_SERIES_SEGMENT_TICKS:
            raise ConfigError(f"--out: {cfg.segments} segments x {cfg.ticks + 1} ticks of chords is more than "
                              f"{MAX_SERIES_SEGMENT_TICKS:.0e} (the series keeps every tick); shorten the run")
        writable_dir("--out", Path(args.out))
        for name in ("series.npz", "summary.json"):  # told now, not after the run
            nothing_in_the_way("--out", Path(args.out) / name, "an output", "name another --out")
    keep_chords = bool(args.out)  # only series.npz needs every tick's chords
    result = None
    notes = list(args.config_notes)
    if cfg.faults:
        notes.append(f"sim injects no faults ({len(cfg.faults)} in the scenario); 'concord up' and 'concord faults' "
                     "do")
    if cfg.mode == "realtime":
        notes.append(f"mode realtime: sim steps the run in lockstep at time_scale / rate = {cfg.dt:g} s; concord up "
                     "runs it in realtime")
    named = {"shape": _named(args, "shape"), **{n: _named(args, n) for n in _given(args, ("shape_gain",))}}
    for line in baseline_notes(cfg.controller, cfg.shape, named):
        notes.append(line)
        cfg = replace(cfg, shape="free")  # as it runs (concord.sim.vectorised): the summary's shape says so
    notes += reach_notes(cfg, waypoints)
    if args.record:  # the last refusal there can be: then the notes (a refused run is one line)
        notes += _keep_all_earlier([("--record", Path(args.record))])
    say_notes(notes)
    if args.record:
        from concord.sim.loopback import LoopbackRun

        lockstep = RunConfig(**{**cfg.to_dict(), "mode": "lockstep"})  # sim steps realtime's dt in lockstep
        try:
            run = LoopbackRun(lockstep, waypoints, record=args.record)
            early_entry.recording_underway = str(args.record)  # open: a stop from here on leaves what it wrote
            summary = run.summary(run.run(), mcap=str(args.record))
            early_entry.recording_underway = None  # written whole
        except OSError as exc:
            raise ConfigError(f"--record: cannot write {args.record} ({exc.strerror or exc})") from None
        if args.out:
            result = simulate(cfg, waypoints, record_chords=True, watch=True, progress=_sim_progress(cfg, waypoints))
    else:
        result = simulate(cfg, waypoints, record_chords=keep_chords, watch=True, progress=_sim_progress(cfg, waypoints))
        summary = result.summary()
    if args.out:
        from concord.analysis.series import write_series

        assert result is not None

        def write(partial: Path) -> list[Path]:
            write_series(partial, result, summary)
            return [partial / "series.npz", partial / "summary.json"]

        try:
            _write_beside(Path(args.out), write)  # both files, or neither (an earlier run's kept, renamed)
        except OSError as exc:  # a full disk, say
            print(f"concord: error: --out: cannot write the series in {args.out} ({exc.strerror or one_line(exc)})",
                  file=sys.stderr)
            return EXIT_OUTPUT_FAILED
    _print_summary(summary, args.json)
    return EXIT_OK if summary["converged"] else EXIT_NOT_CONVERGED


def _sim_progress(cfg: RunConfig, waypoints: Any) -> SimProgress | None:
    """``concord sim``'s progress lines on stderr for a long run (the PCC plant's simulation takes none)."""
    return None if cfg.plant == "pcc" else SimProgress(cfg.ticks, cfg.dt, len(waypoints))


#: flags of ``concord up`` (and scenario keys) that only one timing mode uses
MODE_FLAGS = {"lockstep": ("cmd_timeout",), "realtime": ("rate", "time_scale", "stale")}


def _given(args: argparse.Namespace, names: tuple[str, ...]) -> dict[str, object]:
    """The flags among ``names`` given on the command line, and those keys of the scenario file (by value)."""
    keys, values = getattr(args, "scenario_keys", []), getattr(args, "scenario_values", {})
    return {n: values.get(n) if getattr(args, n, None) is None else getattr(args, n)
            for n in names if getattr(args, n, None) is not None or n in keys}


def _flag(name: str) -> str:
    """``--shape-gain`` for ``shape_gain``: the flag of a setting (as ``Param.flag``, for those outside RUN_PARAMS)."""
    return "--" + name.replace("_", "-")


def _auto_named(gain: str) -> str:
    """How a note names ``--gain auto`` given how it names the gain (:func:`_named`; a scenario's key as it is)."""
    return "--gain auto" if gain == "--gain" else gain


def _named(args: argparse.Namespace, name: str) -> str:
    """How a note names a setting by where it came from: its flag (``--shape``), the scenario's key with its
    value and file (``shape = "free" (s.toml)``), or the default (``shape continuous (the default)``)."""
    if getattr(args, name, None) is not None:
        return _flag(name)
    values = getattr(args, "scenario_values", {})
    if name in values:
        value = values[name]
        return f"{name} = {chr(34) + value + chr(34) if isinstance(value, str) else value} ({args.scenario})"
    return f"{name} {RUN_PARAMS[name].default} (the default)"


def plant_notes(plant: str, given: dict[str, object], shape: str = SHAPE,
                named: dict[str, str] | None = None) -> list[str]:
    """What the run's plant makes of the settings given: the paper's plant realises nothing; a PCC robot's arcs
    are tangent by their kinematics (no null-space turn).  ``named``: how to name each setting given
    (:func:`_named`: a scenario's key by its file), its flag when not there.  What ``--gain auto`` leaves out is
    :func:`gain_bound_note`'s."""
    def name(key: str) -> str:
        return (named or {}).get(key) or _flag(key)

    notes = []
    if plant != "pcc" and "realise" in given:
        notes.append(f"{name('realise')} only applies on the PCC plant (--plant pcc); the paper's plant takes the law "
                     "as it is")
    if plant != "pcc" and shape == "free" and "shape_gain" in given:
        notes.append(f"{name('shape_gain')} only applies with --shape continuous; this run's shapes are free")
    if plant == "pcc":
        shapes = [name(n) for n in ("shape", "shape_gain") if n in given]
        if shapes:
            notes.append(f"{' and '.join(shapes)}: a PCC robot's arcs are joined tangentially by their kinematics, "
                         "so its agents add no null-space turn")
    return notes


def description_notes(cfg: RunConfig, given: dict[str, object], named: Callable[..., str]) -> list[str]:
    """Settings the run's robot description or waypoints make nothing of: the arcs' start lengths of a robot
    description over a ``segment_length`` other than theirs, and ``spacing`` where no built-in trajectory is
    densified."""
    from tip_leader.trajectories import BUILTIN

    notes = []
    if "segment_length" in given and cfg.lengths is not None and any(length != given["segment_length"]
                                                                      for length in cfg.lengths):  # else: the same
        notes.append(f"{named('segment_length')}: the robot description sets each arc's start length "
                     f"({_span(cfg.lengths)} cm)")
    if "spacing" in given and cfg.trajectory not in BUILTIN:
        notes.append(f"{named('spacing')}: only a built-in trajectory ({', '.join(sorted(BUILTIN))}) is densified; "
                     "this run's waypoints are taken as given")
    return notes


def _span(values: list[float]) -> str:
    """``1`` for equal values, else ``0.6 to 1.4``."""
    low, high = min(values), max(values)
    return f"{low:g}" if low == high else f"{low:g} to {high:g}"


def gain_bound_note(plant: str, bend_limit: float | None, what: str) -> str | None:
    """What the gain bound ``what`` (concord/analysis/gains.py: the chords' lengths inside their limits) leaves
    out, in one note: the bends, under a ``bend_limit``; None when it leaves out nothing the robot limits (a PCC
    plant has no such bound: :func:`concord.config.gain_limits` refuses it)."""
    if plant != "pcc" and bend_limit is not None:
        return (f"{what} keeps the chords' lengths in, not the bends: the run may still break bend_limit "
                f"{bend_limit:g} rad")
    return None


def reach_notes(cfg: RunConfig, waypoints: Any) -> list[str]:
    """Notes on where the robot cannot go: a waypoint farther from the base than it reaches (``robot_reach``),
    and an end the consensus puts outside a segment's chords (``consensus_chord``, ``chord_limits``).

    Without limits the plant gets anywhere all the same, the paper's model by stretching its chords past their
    arcs, the PCC plant by stretching its arcs. The paper's model is not held at its limits and goes past them;
    the PCC plant's arcs stop at theirs (``plant.pcc.step``).
    """
    pcc = cfg.plant == "pcc"
    notes = []
    far, reach = farthest_waypoint(waypoints), robot_reach(cfg)
    if far is not None and far[1] > reach:
        index, distance = far
        what = "the target" if cfg.trajectory is None else f"waypoint {index + 1} of trajectory {cfg.trajectory}"
        where = f"{what} lies {distance:.4g} cm from the base"
        beyond = [k + 1 for k, point in enumerate(waypoints) if math.hypot(*point) > reach]
        if len(beyond) > 1:  # how many, not only the farthest
            where += f" (the farthest of {len(beyond)} of its {len(waypoints)} waypoints out of reach: " \
                     f"{_spans(beyond)})"
        if cfg.length_limits and pcc:
            notes.append(f"{where}, beyond the {reach:.4g} cm the robot reaches with every arc at its length limit: "
                         "the PCC plant holds its arcs at those stops, short of it")  # the tip: at most the arcs' sum
        elif cfg.length_limits:
            notes.append(f"{where}, beyond the {reach:.4g} cm the robot reaches with every chord at its length "
                         "limit: it gets there only past its limits")
        else:
            how = ("the PCC plant, which has no length limits, gets there by stretching its arcs" if pcc else
                   "the paper's model, which has no length limits, gets there by stretching its chords past their "
                   "arcs")
            notes.append(f"{where}, beyond the {reach:.4g} cm of the robot's arcs laid straight: {how}; a robot "
                         "description (--robot-file, robots/) sets limits")
    length = sum(cfg.start_lengths())
    if far is not None and far[1] < NEAR_BASE_FRACTION * length:  # coordinates in metres, or mm read as cm
        what = f"the target lies {far[1]:.3g} cm from the base" if cfg.trajectory is None else \
            f"every waypoint of trajectory {cfg.trajectory} lies within {far[1]:.3g} cm of the base"
        notes.append(f"{what}, under {NEAR_BASE_FRACTION:.0%} of the robot's {length:.4g} cm: its segments shrink "
                     "toward nothing to reach it (coordinates are in cm)")
    limits = chord_limits(cfg)
    if limits and len(waypoints) and math.hypot(*waypoints[-1]) <= reach:  # else: said above
        chord = consensus_chord(waypoints[-1], cfg.segments)
        outside = [i + 1 for i, (lo, hi) in enumerate(limits) if not lo <= chord <= hi]
        if outside:
            segs = _segment_list(outside, cfg.segments)
            end = "the target" if cfg.trajectory is None else "the last waypoint"
            head = f"at {end} the consensus puts every chord at |p_d| / N = {chord:.4g} cm (eq. 33)"
            notes.append(f"{head}, which the arcs of {segs} cannot make within their stops: the PCC plant holds "
                         "them at their stops, and may not reach it" if pcc else
                         f"{head}, outside the length limits of {segs}: the paper's model goes past them")
    return notes


def robot_name_notes(name: str, cfg: RunConfig, robots: Path = Path("robots")) -> list[str]:
    """A note when ``up --robot NAME`` looks meant as a robot description (a scenario's key of the same name is
    one, ``robot = "robots/NAME.toml"``, and the flag only names the bus's keys): a description of that name in
    ``robots``, or the run's own description's name; any other name is the bus's keys, as given."""
    if name == ROBOT:
        return []
    keys = f"--robot {name} names the bus's keys (concord/{name}/...), not the robot the run drives"
    if (robots / f"{name}.toml").is_file():
        return [f"{keys}; {robots / name}.toml is a robot description: --robot-file {robots / name}.toml drives it"]
    named = Path(cfg.robot).stem if isinstance(cfg.robot, str) else (cfg.robot or {}).get("name")
    if name == named:  # the description's own name: meant as it, maybe; the run drives it all the same
        what = cfg.robot if isinstance(cfg.robot, str) else f"the scenario's [robot] table {name}"
        return [f"{keys}, which is {what}"]
    return []


def _spans(indices: list[int]) -> str:
    """``4-18``, ``3, 7-9 and 12``: sorted 1-based indices as runs."""
    runs: list[list[int]] = []
    for k in indices:
        if runs and k == runs[-1][1] + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    parts = [f"{a}-{b}" if b > a else f"{a}" for a, b in runs]
    return parts[0] if len(parts) == 1 else f"{', '.join(parts[:-1])} and {parts[-1]}"


def _segment_list(indices: list[int], segments: int) -> str:
    """``segment 3``, ``segments 1, 2 and 5``, ``every segment`` (all ``segments`` of them)."""
    if len(indices) == segments > 1:
        return "every segment"
    if len(indices) == 1:
        return f"segment {indices[0]}"
    return f"segments {', '.join(map(str, indices[:-1]))} and {indices[-1]}"


def baseline_notes(controller: str, shape: str, named: dict[str, str]) -> list[str]:
    """What the centralized baseline makes of the shape settings: nothing (it has no null-space term), so a
    continuous shape, given or the default, runs free.  ``named``: how to name the shape and, if given, the shape
    gain (:func:`_named`)."""
    if controller != "centralized" or shape != "continuous":
        return []
    return [f"{' and '.join(named[n] for n in ('shape', 'shape_gain') if n in named)}: the centralized baseline has "
            "no shape continuity; the run is free"]


def settings_of_the_other_mode(args: argparse.Namespace, mode: str) -> list[str]:
    """A note for each given flag or scenario key that the run's timing mode does not use."""
    keys = getattr(args, "scenario_keys", [])
    notes = []
    for other, names in MODE_FLAGS.items():
        if other == mode:
            continue
        given = [_flag(n) for n in names if getattr(args, n, None) is not None]
        given += [f"{n} ({args.scenario})" for n in names if n in keys and getattr(args, n, None) is None]
        if given:
            verb = "applies" if len(given) == 1 else "apply"
            notes.append(f"{', '.join(given)} only {verb} in {other} mode; this run is {mode}")
    return notes


def _up_failed(args: argparse.Namespace, run_dir: Path, line: str, code: int) -> int:
    """A run that could not happen: one line on stderr and, with ``--json``, a last line that says so."""
    print(f"concord: {line}", file=sys.stderr)
    if args.json:
        print_run_end("failed", code, run_dir)
    return code


def run_processes(segments: int, recording: bool, router: bool) -> int:
    """The processes of a distributed run: the plant, the agents, the leader, the recorder when one records or
    streams (``Launch.recording``), and the router of the router topology."""
    return segments + 2 + recording + router


def cmd_up(args: argparse.Namespace) -> int:
    from bus_config.wire.keys import validate_robot
    from concord.launch.launcher import Launch, Launcher, bus_switches, default_topology
    from concord.launch.run_dir import (
        PIDS_FILE,
        UP_REFUSES,
        claim_run_dir,
        default_run_dir,
        its_run_files,
        run_files_in,
        run_name,
    )

    if args.segments is not None and (problem := distributed_segments_problem(args.segments)):  # up's, not sim's
        raise ConfigError(f"--segments: {problem}")
    for name in ("cmd_timeout", "stale", "start_timeout"):  # the processes' one rule (bounds included), before
        value = getattr(args, name)                       # any note on the flags
        problem = None if value is None else param_problem(name, value)
        if problem:
            raise ConfigError(f"{_flag(name)}: {problem}, got {value:g}")
    cfg, base = config_from_args(args)
    waypoints = cfg.waypoints(base)
    try:
        robot = validate_robot(args.robot)
    except ValueError as exc:
        raise ConfigError(f"--robot: {exc} (--robot names the bus's keys, concord/<robot>/...; a robot "
                          "description is --robot-file FILE)") from None
    check_distributed(cfg)
    args.rt_priority = check_rt_priority(args.rt_priority)
    args.cmd_timeout = CMD_TIMEOUT if args.cmd_timeout is None else args.cmd_timeout
    args.stale = STALE if args.stale is None else args.stale
    args.start_timeout = START_TIMEOUT if args.start_timeout is None else args.start_timeout
    if args.no_record and args.record:
        raise ConfigError("--record and --no-record: give one, not both")
    rerun_file = None
    if args.rerun is not None:
        rerun_file = check_rerun_target(args.rerun)
    from concord.faults.inject import parse_faults

    faults = _scenario_faults(args, cfg) + parse_faults(args.fault, cfg.segments, cfg.duration)
    if args.fault:  # the run's configuration, as its config event records it, has every fault it runs
        cfg = replace(cfg, faults=[*cfg.faults, *args.fault])
    record = writable_file("--record", args.record, MCAP_SUFFIX) if args.record else None
    run_dir = Path(args.run_dir) if args.run_dir else default_run_dir(cfg)
    notes = list(args.config_notes)  # said once nothing can refuse the run
    if not args.run_dir and args.scenario and "name" not in args.scenario_values and cfg.name == RunConfig.name:
        notes.append(f"the scenario's file name {Path(args.scenario).stem[:40]!r} is no run name (up to 64 letters, "
                     f"digits, '.', '_' and '-'), so the run is named {run_name(cfg)}; a name key in the file names "
                     "it")
    if held := run_files_in(run_dir, UP_REFUSES):
        raise ConfigError(f"--run-dir: {run_dir} holds a run, earlier or still going ({its_run_files(held)}); "
                          "give a new directory, or remove that one first")
    if record is not None:
        not_in_another_run("--record", record, run_dir)
    recorded = record is not None or args.rerun is not None or not args.no_record  # a recorder is sent its config
    if recorded:
        check_config_event(cfg)
    if record is None and not args.no_record:
        record = run_dir / "run.mcap"
        # the recording's default place (--record checked its own)
        nothing_in_the_way("--run-dir", record, "the recording", "give another directory")
    if record is not None and in_use(record):
        raise ConfigError(f"--record: {record}: another recorder is writing it; give another path")
    if record is not None and rerun_file is not None and same_file(record, rerun_file):
        raise ConfigError(f"--rerun: {args.rerun} is the MCAP the recorder writes; save the stream elsewhere")
    secure_run = bool(args.secure or args.creds or args.tls)
    if secure_run and rerun_serves(args.rerun):
        raise ConfigError("--rerun serve: Rerun's viewer would serve the run on every interface, unauthenticated, "
                          "beside a secure bus; save it (--rerun save:PATH) or replay the recording")
    if secure_run and args.topology == "peer":
        raise ConfigError("--topology peer: a secure run needs the router topology")
    topology = args.topology or default_topology(cfg.segments)
    if args.link == "unix" and (secure_run or topology != "peer"):
        why = (("--secure" if args.secure else "--creds" if args.creds else "--tls") if secure_run else
               "--topology router" if args.topology else
               f"the router topology, which {cfg.segments} segments take (above {PEER_MAX_SEGMENTS}; "
               "--topology peer to insist)")
        raise ConfigError(f"--link unix: the open peer topology only, not with {why}")
    if args.topology is None and topology == "router" and not secure_run:
        peers = run_processes(cfg.segments, recording=record is not None or args.rerun is not None, router=False)
        notes.append(f"{cfg.segments} segments: the router topology (a mesh of {peers} zenoh peers, each linked to "
                     "every other, stalls here); --topology peer to insist")
    link = args.link or (LINK if topology == "peer" and not secure_run else "tcp")
    made_dirs = missing_dirs(run_dir)  # the run directory and any parent of it made for it (runs/), the leaf first
    made_run_dir = bool(made_dirs)
    writable_dir("--run-dir", run_dir)
    secure: dict[str, Any] = {}  # the Launch fields of a secure run (secure_launch)
    secure_info: dict[str, Any] | None = None
    if secure_run:
        from concord.cli.creds import secure_launch

        try:
            secure, secure_info = secure_launch(run_dir, cfg.segments, robot, creds_dir=args.creds, tls=args.tls,
                                                bridge=cfg.repair == "bridge")
        except ConfigError:
            if made_run_dir:  # refused before anything ran: leave nothing behind
                _unmake(run_dir, made_dirs)
            raise
    elif topology == "router":
        secure = {"topology": "router"}
    if not claim_run_dir(run_dir):
        raise ConfigError(f"--run-dir: {run_dir} was taken by another run just now (its pids.json); "
                          "give a new directory")
    try:  # an earlier file there is kept, renamed (both or neither)
        notes += _keep_all_earlier([(flag, path) for flag, path in (("--record", record), ("--rerun", rerun_file))
                                    if path is not None])
    except ConfigError:  # refused before anything ran: the run directory is given back as it was
        (run_dir / PIDS_FILE).unlink(missing_ok=True)
        if made_run_dir:
            _unmake(run_dir, made_dirs)
        raise
    say_notes(notes + reach_notes(cfg, waypoints) + robot_name_notes(args.robot, cfg))
    launcher = Launcher(cfg, waypoints, Launch(**secure, run_dir=run_dir, robot=robot, cmd_timeout=args.cmd_timeout,
                                               start_timeout=args.start_timeout, rt_priority=args.rt_priority,
                                               stale=args.stale, progress=sys.stdout.isatty(),
                                               record=record, rerun=args.rerun, faults=faults,
                                               bridge=cfg.repair == "bridge", link=link))
    _warn_of_switches(args)
    switches = "".join(f"; {name}={value} from the environment" for name, value in bus_switches().items())
    processes = run_processes(cfg.segments, launcher.opts.recording, launcher.opts.topology == "router")
    print(f"concord up: {_run_goal(cfg, waypoints)}; {processes} processes; "
          f"run directory {run_dir}{switches}", flush=True)
    try:
        return _up_run(args, cfg, launcher, run_dir, record, rerun_file, secure, secure_info, link)
    finally:
        launcher.end_serving()  # a recorder left serving never outlives the command


def _up_run(args: argparse.Namespace, cfg: RunConfig, launcher: Launcher, run_dir: Path, record: Path | None,
            rerun_file: Path | None, secure: dict, secure_info: dict | None, link: str) -> int:
    """``concord up``'s run, once it is launched: its summary, its serving (``--rerun serve``), its exit code."""
    from concord.launch.launcher import StartRefusedError, exit_text

    try:
        summary, code = launcher.run()
    except StartRefusedError as exc:  # the recorder's path in use, a child that refused its profile
        return _up_failed(args, run_dir, f"error: {exc}", EXIT_BAD_INPUT)
    except RuntimeError as exc:
        return _up_failed(args, run_dir, str(exc), EXIT_RUN_FAILED)
    except BrokenPipeError:  # the reader of stdout left (up --rerun serve | head -1): exit 141, as any command
        raise
    except OSError as exc:  # the run directory cannot take a log or pids.json (a full disk)
        return _up_failed(args, run_dir, f"error: cannot write {exc.filename or run_dir}: {exc.strerror or exc}; "
                          "the run is stopped", EXIT_RUN_FAILED)
    if launcher.hurry:
        print("concord: a second stop signal killed what was still closing; the recording may lack its last "
              "chunk (concord report and replay read the rest)", file=sys.stderr)
    if summary is None:
        if launcher.interrupted is None:  # the plant died (a fault) and no recording tells what it did
            print(f"concord: the plant died before the run was done{reached_text(launcher.reached, cfg.duration)}; "
                  f"no recording to summarise (exit {code}); logs in {run_dir}/logs", file=sys.stderr)
        else:
            ticked = record is not None and recorded_a_tick(record)
            unrecorded = "" if ticked or record is None else "; it was stopped before its first tick was recorded"
            print(f"concord: the run ended early (exit {code}){reached_text(launcher.reached, cfg.duration)}; logs in "
                  f"{run_dir}/logs{unrecorded}", file=sys.stderr)
            checkable = record is not None and ticked and resim_has_work(record)
            for step in _next_steps(run_dir, record if ticked else None, rerun_file, resim=checkable):
                print(f"next: {step}", flush=True)
        if args.json:  # a script reading the last line learns how it ended
            print_run_end("ended_early" if launcher.interrupted is not None else "cut_short", code, run_dir,
                          launcher.reached)
        return code
    summary["topology"] = secure.get("topology", "peer")
    summary["link"] = link
    if secure_info is not None:
        summary["secure"] = secure_info
    for miss in summary.get("faults_not_fired") or []:
        print(f"concord: warning: fault {miss['spec']} ({miss['phase']}) did not happen: {miss['reason']}",
              file=sys.stderr)
    for name, child_code in (failed_children(summary) if code == 0 else {}).items():
        how = ("did not leave after SIGTERM and was killed" if name in (summary.get("killed_after_grace") or [])
               else f"ended ({exit_text(child_code)}), not by an injected fault")
        print(f"concord: warning: {name} {how}; see {run_dir}/logs/{name}.log", file=sys.stderr)
    if summary.get("recording_error"):
        _say_recording_error(summary["recording_error"])
    if launcher.opts.serving:  # the recorder finishes its MCAP once the serving ends: the next steps come then,
        _print_summary(summary, False)  # and with --json the JSON line, last
        served = "serving" in (summary.get("recorder") or {})  # (else it ended with the run, and was told of)
        launcher.serve_until_stopped()  # a Ctrl-C that ends the serving is no failed run
        whole = _served_end(launcher, summary, run_dir, record) if served else True
        summary["next"] = _next_steps(run_dir, record, rerun_file, resim=whole)
        _print_next(summary, args.json)
    else:  # a run stopped in its first ticks (over the bus, say) may have nothing for resim to check
        checkable = (summary.get("ticks") or 0) > 2 or (record is not None and resim_has_work(record))
        summary["next"] = _next_steps(run_dir, record, rerun_file, resim=checkable)
        _print_summary(summary, args.json)
    if code != 0:
        return code
    if summary.get("recording_error"):
        return EXIT_OUTPUT_FAILED
    return EXIT_OK if summary["converged"] else EXIT_NOT_CONVERGED


def _say_recording_error(error: str) -> None:
    print(f"concord: error: the recording stopped early: cannot write {error}; the file keeps what was written "
          "before (concord report and replay read it)", file=sys.stderr)


def _served_end(launcher: Launcher, summary: dict, run_dir: Path, record: Path | None) -> bool:
    """How the recorder of ``--rerun serve`` ended, once the serving has: its closing counts into ``summary``, and
    one line: its recording finished, or why not. Whether its recording is whole."""
    from concord.launch.launcher import exit_text

    launcher.served_summary(summary)
    code = launcher.children["recorder"].popen.returncode
    if launcher.recorder_killed():
        print("concord: a second stop signal killed the recorder before it finished its MCAP; the recording "
              "lacks its last chunk and its index (concord report and replay read the rest)", file=sys.stderr)
    elif summary.get("recording_error"):
        _say_recording_error(summary["recording_error"])
    elif code != 0 or not summary["recorder"]:
        print(f"concord: warning: the recorder ended ({exit_text(code)}) without its closing counts as the serving "
              f"ended; the recording may be incomplete; see {run_dir}/logs/recorder.log", file=sys.stderr)
    else:
        print(f"concord: the serving ended{f'; {record} is finished' if record is not None else ''}",
              file=sys.stderr)
        return True
    return False


def _keep_earlier(flag: str, path: Path, stamp: str | None = None, say: bool = True) -> str | None:
    """An earlier run's file at ``path`` is renamed with its time (or ``stamp``), not written over (as ``up`` keeps
    them); where it went. Said in a note (:func:`kept_note`) unless ``say`` is False (then the caller says it)."""
    try:
        kept = keep_earlier(path, stamp)
    except OSError as exc:
        raise ConfigError(f"{flag}: cannot move the earlier {path} aside ({exc.strerror or exc})") from None
    if kept and say:
        say_notes([kept_note(path, kept)])
    return kept


def kept_note(path: Path, kept: str) -> str:
    """The note that an earlier file at ``path`` was kept, renamed, as ``kept``."""
    return f"{path} held an earlier file: kept as {kept}"


def _keep_all_earlier(files: list[tuple[str, Path]]) -> list[str]:
    """:func:`_keep_earlier` of each (flag, path), or of none: a refusal puts back what it had moved. The notes."""
    moved: list[tuple[Path, str]] = []
    try:
        for flag, path in files:
            if (kept := _keep_earlier(flag, path, say=False)) is not None:
                moved.append((path, kept))
    except ConfigError:
        for path, kept in reversed(moved):
            os.replace(kept, path)
        raise
    return [kept_note(path, kept) for path, kept in moved]


def reached_text(reached: dict | None, duration: float) -> str:
    """``, at tick 975 (9.75 of 30 s), |E| 2.729e-03 cm``: where a run that ended early had got, as its progress
    view last heard it ("" if unknown; ``|E|`` is the leader's last term's)."""
    if not reached:
        return ""
    error = f", |E| {reached['error']:.3e} cm" if "error" in reached else ""
    return f", at tick {reached['tick']} ({reached['sim_time']:.2f} of {duration:g} s){error}"


def _run_goal(cfg: RunConfig, waypoints: object) -> str:
    """``5 segments to (-1.5, 3.5, 0) cm, K 0.764 1/s, lockstep, continuous shapes``."""
    wp = list(waypoints)  # type: ignore[call-overload]
    goal = (f"to ({', '.join(f'{c:g}' for c in wp[0])}) cm" if len(wp) == 1 else
            f"along {cfg.trajectory or 'a trajectory'} ({len(wp)} waypoints)")
    segments = f"{cfg.segments} segment{'s' if cfg.segments != 1 else ''}"
    shapes = "PCC arcs" if cfg.plant == "pcc" else f"{cfg.shape} shapes"  # arcs are tangent by their kinematics
    return f"{segments} {goal}, K {cfg.gain:g} 1/s, {cfg.mode}, {shapes}"


def command_as_run(argv0: str | None = None, which: Callable[[str], str | None] = shutil.which) -> str:
    """How to run ``concord`` again as this one was: ``concord`` if that is on the PATH and the same program,
    else the path it was run by (``.venv/bin/concord`` from a venv not activated), or ``python -m concord``."""
    argv0 = sys.argv[0] if argv0 is None else argv0
    if Path(argv0).name != "concord":  # python -m concord
        return f"{shlex.quote(sys.executable)} -m concord"
    found = which("concord")
    if found and Path(found).resolve() == Path(argv0).resolve():
        return "concord"
    return shlex.quote(argv0)


def recorded_a_tick(record: Path, kind: str = "tip", tick: int = 0) -> bool:
    """Whether the recording at ``record`` holds one of the plant's tips: a tick that report and replay can read (a
    run stopped in its start has none, or no readable file at all); with ``kind``, a message of that kind instead;
    with ``tick``, one of that tick or later."""
    from bus_config.wire import codec
    from recorder.mcap_read import McapFile

    def reaches(data: bytes) -> bool:
        try:
            return codec.decode(kind, data).tick >= tick
        except ValueError:  # a malformed message on file (the recorder keeps what it refuses): not the run's
            return False

    try:
        with McapFile(record) as recording:
            return any(tick <= 0 or reaches(message[-1]) for message in recording.messages([kind]))
    except (OSError, ValueError):
        return False


def resim_has_work(record: Path) -> bool:
    """Whether ``resim --check`` of the recording at ``record`` has a command to check (else it exits 1): some
    agent's command, and the plant's tip of tick 2, so that tick 1's commands came with their senses, neighbours'
    states and term on file (a run stopped in its first round has commands whose inputs are not all there)."""
    return recorded_a_tick(record, "cmd") and recorded_a_tick(record, "tip", 2)


def _next_steps(run_dir: Path, record: Path | None, rerun_file: Path | None, resim: bool = True) -> list[str]:
    """What to do with a finished run: its figures, its Rerun file, its re-simulation (unless not ``resim``)."""
    steps = []  # each a shell line as it can be pasted: its paths quoted, its note a comment
    me = command_as_run()
    viewer = _viewer_as_run(me)
    if record is not None and record.exists():
        where = shlex.quote(str(run_dir if record == run_dir / "run.mcap" else record))
        steps += [f"{me} report {where} --out {shlex.quote(str(run_dir / 'figures'))}",
                  f"{me} replay {where}   # writes {Path(record).with_suffix(RRD_SUFFIX)}; open it with "
                  f"{shlex.quote(viewer)}"]
        steps += [f"{me} resim {where} --check"] if resim else []
    if rerun_file is not None and rerun_file.exists():
        steps.append(f"{shlex.quote(viewer)} {shlex.quote(str(rerun_file))}   # the live stream, saved")
    return steps


def _viewer_as_run(me: str) -> str:
    """The Rerun viewer as concord was run: ``rerun`` beside a ``concord`` on the PATH, ``.venv/bin/rerun`` beside
    ``.venv/bin/concord`` if it is there, else beside this Python (python -m concord, a concord linked from
    elsewhere)."""
    words = shlex.split(me)  # (as typed, unquoted)
    beside = words[0][: -len("concord")] + "rerun" if len(words) == 1 and Path(words[0]).name == "concord" else ""
    return ("rerun" if me == "concord" else beside if beside and os.path.isfile(beside)
            else str(Path(sys.executable).with_name("rerun")))


def cmd_faults(args: argparse.Namespace) -> int:
    from concord.faults.suite import SuiteInterruptedError, format_suite

    try:
        return _run_faults(args)
    except SuiteInterruptedError as exc:  # the first Ctrl-C ends the whole suite, not just its current run
        if exc.partial is not None:
            print(format_suite(exc.partial), flush=True)
            if args.json:  # a script reading the last line gets the runs so far too
                print(strict_json({**exc.partial, "interrupted": True}), flush=True)
        print(f"concord: faults: {exc}; the runs so far are above", file=sys.stderr)
        return exc.code


def _run_faults(args: argparse.Namespace) -> int:
    from concord.faults.suite import default_run_root, delay_margin, format_delay_margin, format_suite, run_suite

    def run_root(kind: str) -> Path:  # given or not, a place the runs can be written, checked before any starts
        from concord.launch.run_dir import RUN_MARKS, its_run_files, run_files_in

        root = writable_dir("--run-root", Path(args.run_root) if args.run_root else default_run_root(kind))
        if held := run_files_in(root, RUN_MARKS):  # the suite's runs beside that run's files would pass for its
            raise ConfigError(f"--run-root: {root} is the directory of a run ({its_run_files(held)}); give a new "
                              "directory for the suite's runs")
        return root

    if args.steps is not None and not args.delay_margin:
        raise ConfigError("--steps: only with --delay-margin (the bisection's steps)")
    if args.steps is not None and not 0 <= args.steps <= MAX_BISECTION_STEPS:
        raise ConfigError(f"--steps: must be between 0 and {MAX_BISECTION_STEPS}, got {args.steps}")
    if args.delay_margin:
        if args.suite:
            raise ConfigError("--delay-margin runs its own scenario; give no suite")
        root = run_root("delay-margin")
        _warn_of_switches(args)
        from concord.launch.launcher import StartRefusedError

        try:
            result = delay_margin(steps=args.steps, run_root=root)
        except (RuntimeError, StartRefusedError) as exc:  # a run of processes failed: the bisection cannot go on
            print(f"concord: error: faults --delay-margin: {one_line(exc)}; its runs are in {root}", file=sys.stderr)
            return EXIT_RUN_FAILED
        print("\n".join(format_delay_margin(result)))
        if args.json:
            print(strict_json(result))
        return EXIT_OK
    if not args.suite:
        raise ConfigError("faults: give a suite file or directory, or --delay-margin")
    from concord.faults.suite import check_run_root, load_suite, suite_descriptions

    suite = load_suite(Path(args.suite))
    if not any(cfg.faults for _file, cfg in suite):  # nothing to inject: minutes of runs that test no fault
        first = suite[0][0]
        why = (f"{first} has no [[faults]]: nothing to inject; concord up {first} runs it as it is, or give it a "
               "[[faults]] table" if len(suite) == 1 else
               f"no scenario of {args.suite} has [[faults]]: nothing to inject; concord up FILE runs one as it is, or "
               "give them [[faults]] tables")
        raise ConfigError(f"faults: {why} (docs/design.md, \"Faults\")")
    root = run_root("faults")
    check_run_root(root, suite)
    unfaulted = [file.name for file, cfg in suite if not cfg.faults]
    if unfaulted:  # once nothing can refuse the suite
        print(f"concord: note: {', '.join(unfaulted)}: no [[faults]]; run{'s' if len(unfaulted) == 1 else ''} "
              "without a fault", file=sys.stderr)
    descriptions = [file.name for file in suite_descriptions(Path(args.suite))]
    if descriptions:
        print(f"concord: note: {', '.join(descriptions)}: a robot description, not a scenario: not run (a scenario "
              "names it as robot = \"FILE\")", file=sys.stderr)
    _warn_of_switches(args)
    result = run_suite(Path(args.suite), root, suite)
    print(format_suite(result), flush=True)
    if args.json:
        print(strict_json(result))
    return EXIT_OK if all(r.get("converged") for r in result["runs"]) else EXIT_NOT_CONVERGED


def cannot_report(run: str, exc: BaseException) -> str:
    """``RUN: cannot make the report: why``, the input named once (a reader's reason may begin with it)."""
    why = one_line(exc)
    for name in (str(Path(run)), run):
        if why.startswith(f"{name}: "):
            why = why[len(name) + 2:]
            break
    return f"{run}: cannot make the report: {why}"


@leaves_no_new_empty_out
def cmd_report(args: argparse.Namespace) -> int:
    from zipfile import BadZipFile

    from concord.analysis.series import read_series
    from recorder.figures import write_figures

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out: {out} exists and is not a directory")
    try:
        series, source, why = _read_report_input(Path(args.run), read_series)
    except ConfigError:
        raise
    except FileNotFoundError as exc:
        print(f"concord: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (OSError, ValueError, KeyError, BadZipFile) as exc:  # not a run, a damaged series.npz
        print(f"concord: error: {cannot_report(args.run, exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = writable_dir("--out", out)
    try:
        paths = _write_beside(out, lambda partial: write_figures(series, partial))
    except OSError as exc:  # a full disk, say: the figures written so far were in the hidden directory, gone
        print(f"concord: error: --out: cannot write the figures in {out} ({exc.strerror or one_line(exc)})",
              file=sys.stderr)
        return EXIT_OUTPUT_FAILED
    except ConfigError:  # about --out (a ValueError too): its own line
        raise
    except (ValueError, KeyError) as exc:  # the series read could not be drawn: the input's, as a bad file is
        print(f"concord: error: {cannot_report(args.run, exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if source != Path(args.run):  # a run directory's file (a file named is the one read)
        print(f"concord: report of {source}{why}", file=sys.stderr)  # after the figures: a failure is one line
    for path in paths:
        print(path)
    return EXIT_OK


def _write_beside(out: Path, write: Callable[[Path], list[Path]]) -> list[Path]:
    """``write(dir)`` into a hidden directory in ``out``, then every file it wrote moved into ``out``, an earlier
    file of that name kept, renamed with its time: all of them land, or none (a failure midway puts back what
    it moved and renamed, and the hidden directory goes)."""
    partial = Path(tempfile.mkdtemp(prefix=".partial-", dir=out))
    try:
        written = write(partial)
        targets = [out / path.name for path in written]
        for target in targets:  # every name checked before any file moves
            nothing_in_the_way("--out", target, "an output", "name another --out")
        kept: list[tuple[Path, str]] = []  # (the earlier file's path, where it went)
        moved: list[Path] = []
        earlier = [t for t in targets if t.is_file() and t.stat().st_size]
        newest = max(earlier, key=lambda t: t.stat().st_mtime) if earlier else None
        stamp = free_stamp(earlier, file_stamp(newest)) if newest else None  # one for the set, free for each
        try:
            for target in targets:
                if (where := _keep_earlier("--out", target, stamp, say=False)) is not None:
                    kept.append((target, where))
            for path, target in zip(written, targets, strict=True):
                os.replace(path, target)
                moved.append(target)
        except BaseException:
            for target in moved:
                target.unlink(missing_ok=True)
            for target, where in kept:
                os.replace(where, target)
            raise
        if len(kept) == 1:
            say_notes([kept_note(*kept[0])])
        elif kept:
            names = [Path(where).name for _t, where in kept]
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            print(f"concord: note: {out} held {len(kept)} earlier files: each kept as NAME.{stamp}.EXT ({shown})",
                  file=sys.stderr)
        return moved
    finally:
        shutil.rmtree(partial, ignore_errors=True)


def _runs_hint(path: Path, recorded: bool = False) -> str:
    """Which run directories lie directly inside ``path`` (a fault suite's ``--run-root``), as the end of an
    error ("" for none); ``recorded``: only those with a ``run.mcap``."""
    names = ("run.mcap",) if recorded else ("run.mcap", "series.npz")
    try:
        runs = sorted(d.name for d in path.iterdir() if d.is_dir() and any((d / n).is_file() for n in names))
    except OSError:
        return ""
    if len(runs) == 1:
        return f"it holds the run directory {runs[0]}: give that"
    more = ", ..." if len(runs) > 3 else ""
    return f"it holds {len(runs)} run directories ({', '.join(runs[:3])}{more}): give one" if runs else ""


def _read_report_input(path: Path, read_series) -> tuple[object, Path, str]:
    """A run's Series (concord.series.Series) from an MCAP file, a run directory's series.npz, or a run
    directory's run.mcap; with the file it read and, for a directory that holds both, why that one."""
    if not path.exists():
        raise ConfigError(f"{path}: no such file or directory")
    if path.is_dir():  # a run directory: its series.npz or its run.mcap, each of which must be a file
        for name in ("series.npz", "run.mcap"):
            if kind_of(path / name) is not None:
                raise ConfigError(f"{path / name}: is {kind_of(path / name)}, not a file")
    elif kind_of(path) is not None:
        raise ConfigError(f"{path}: is {kind_of(path)}, not an MCAP file")
    if path.is_file() and is_mcap(path):
        return _series_of_mcap(path), path, ""
    if path.is_file() and path.suffix != ".npz":
        raise ConfigError(f"{path}: not an MCAP file (give RUN.mcap, a run directory or its series.npz)")
    if path.is_file():
        return read_series(path), path, ""
    series, mcap = path / "series.npz", path / "run.mcap"
    if not series.exists() and not mcap.exists():
        raise ConfigError(f"{path}: holds neither series.npz ('concord sim --out') nor run.mcap ('concord up'); "
                          + (_runs_hint(path) or "give the MCAP file itself if the run was recorded elsewhere"))
    chosen, why = (series if series.exists() else mcap), ""
    if series.exists() and mcap.exists():  # two runs, perhaps (a sim's --out beside an earlier recording)
        chosen = mcap if mcap.stat().st_mtime > series.stat().st_mtime else series
        other = series if chosen == mcap else mcap
        why = f": {path} holds both series.npz and run.mcap, and this is the newer (give {other} for the other)"
    if chosen == mcap:
        return _series_of_mcap(mcap), mcap, why
    return read_series(series), series, why


def _series_of_mcap(path: Path):  # -> concord.series.Series
    """The figures' series of a recorded run; a note on stderr when the file was not read whole."""
    from concord.analysis.runlog import read_run, series_from_run
    from recorder.mcap_read import damage_note

    run = read_run(path)
    if note := damage_note(run.complete, run.bad_chunks):
        print(f"concord: note: {path}: {note}; the figures show what was read", file=sys.stderr)
    if run.runs_in_file > 1:
        print(f"concord: note: {path} holds {run.runs_in_file} runs (a recorder that outlived its plant recorded "
              "the next one too); the figures are of the last one", file=sys.stderr)
    return series_from_run(run)


def _mcap_arg(text: str) -> Path:
    """An MCAP file given by name, or the ``run.mcap`` of a run directory (as ``concord up`` makes them)."""
    path = Path(text)
    if path.is_dir():
        if not (path / "run.mcap").exists():
            from concord.launch.run_dir import RUN_MARKS, run_files_in

            if run_files_in(path, RUN_MARKS):  # a run's directory: its run kept no recording here
                raise ConfigError(f"{text}: a run's directory with no run.mcap in it (a run with --no-record keeps "
                                  "none, one with --record FILE keeps it there: give that file)")
            if (path / "series.npz").is_file():  # concord sim --out's: its figures, no recording
                raise ConfigError(f"{text}: the series of 'concord sim --out' (series.npz), no recording: "
                                  "concord report draws it; replay and resim need a run's MCAP (concord sim "
                                  "--record FILE, or concord up)")
            runs = _runs_hint(path, recorded=True)
            raise ConfigError(f"{text}: a directory with no run.mcap in it{'; ' + runs if runs else ''}")
        path = path / "run.mcap"
    what = kind_of(path)
    if what is not None:
        raise ConfigError(f"{path}: is {what}, not an MCAP file")
    if not path.is_file():
        raise ConfigError(f"{text}: no such MCAP file")
    if not is_mcap(path):
        raise ConfigError(f"{text}: not an MCAP file")
    return path


def cmd_replay(args: argparse.Namespace) -> int:
    path = _mcap_arg(args.mcap)
    if args.every < 1:
        raise ConfigError("--every: must be >= 1")
    out = None
    if args.connect is not None:
        if not args.connect.startswith(RERUN_URL_SCHEMES):
            raise ConfigError(f"--connect: {args.connect!r}: give a rerun+http://HOST:PORT/proxy URL "
                              "(--spawn starts a viewer, --save writes a file)")
        check_rerun_target(args.connect, "--connect")
        target = args.connect
    elif args.spawn:
        target = "spawn"
        check_display("--spawn")
    else:
        out = check_rerun_target("save:" + (args.save or str(path.with_suffix(RRD_SUFFIX))), "--save")
        assert out is not None
        if same_file(out, path):
            raise ConfigError(f"--save: {out} is the MCAP being replayed; name another file"
                              + ("" if args.save else " with --save"))
        if out.is_file() and in_use(out):  # known before the replay, not after it
            raise ConfigError(f"--save: another process is writing {out} (a live run's stream?); name another file")
        target = f"save:{out}"
    from recorder.replay import replay

    # An .rrd is written beside its name and moved there only once the replay is whole: a failed or
    # interrupted replay leaves an existing file as it was, and no stub.
    partial = None if out is None else out.with_name(f".{out.name}.partial-{os.getpid()}")
    from recorder.rerun_view import StreamNotClosedError

    try:
        stats = replay(path, target if partial is None else f"save:{partial}", every=args.every)
    except StreamNotClosedError as exc:  # the viewer or server stopped taking the stream
        _discard(partial)
        where = "--save" if out is not None else "--spawn" if args.spawn else f"--connect {target}"
        print(f"concord: error: {where}: {exc}", file=sys.stderr)
        return EXIT_OUTPUT_FAILED
    except (OSError, ValueError, RuntimeError) as exc:  # RuntimeError: the viewer went away mid-stream
        _discard(partial)
        print(f"concord: error: {args.mcap}: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BaseException:
        _discard(partial)
        raise
    if not stats["decoded"]:
        _discard(partial)
        why = nothing_read(stats["messages"], stats.get("complete", True), stats.get("bad_chunks", 0))
        print(f"concord: error: {args.mcap}: {why}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if partial is not None:
        assert out is not None  # partial is named after out
        try:
            _keep_earlier("--save", out)  # an earlier file there (a live run's stream, say) is kept, renamed
        except ConfigError:
            _discard(partial)
            raise
        try:
            os.replace(partial, out)
        except OSError as exc:
            _discard(partial)
            print(f"concord: error: --save: cannot write {out} ({exc.strerror or exc})", file=sys.stderr)
            return EXIT_OUTPUT_FAILED
    stats["target"] = target
    from recorder.recording import VIEW_KINDS

    drawn = ", ".join(f"{kind}s" for kind in sorted(VIEW_KINDS))
    print(f"{stats['decoded']} of {stats['messages']} messages drawn ({drawn}; the others, such as states and "
          f"commands, are not drawn) ({stats['ticks']} tick{'' if stats['ticks'] == 1 else 's'}{_damage(stats)}) "
          f"-> {target} in {stats['seconds']:.2f} s ({stats['messages_per_s'] or 0:.0f} messages/s)")
    if args.json:
        print(strict_json(stats))
    return EXIT_OK


def _discard(path: Path | None) -> None:
    if path is not None:
        path.unlink(missing_ok=True)


def _damage(stats: dict) -> str:
    """``, truncated file`` and/or ``, N damaged chunks skipped`` for a file that was not read whole."""
    from recorder.mcap_read import damage_note

    note = damage_note(bool(stats.get("complete")), int(stats.get("bad_chunks", 0)))
    return f", {note}" if note else ""


def cmd_resim(args: argparse.Namespace) -> int:
    from concord.analysis.resim import format_report, resim_check

    path = _mcap_arg(args.mcap)
    try:
        report = resim_check(path)
    except (OSError, ValueError) as exc:
        print(f"concord: error: {args.mcap}: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for line in format_report(report):
        print(line)
    if args.json:
        print(strict_json(report))
    if args.check and (report["mismatches"] or not report["commands_checked"]):
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _bench_progress(line: str) -> None:
    print(f"concord bench: {line}", file=sys.stderr, flush=True)


def _bench_priorities(args: argparse.Namespace) -> list[int]:
    """The plant's SCHED_FIFO priorities of a benchmark (``[0]``: the OS's scheduling): realtime compares several,
    each once; loop takes one, for its ceilings; the others run no realtime plant."""
    given = args.rt_priority
    if given is None:
        return [RT_PRIORITY]
    if args.what not in ("loop", "realtime", "wake"):
        raise ConfigError(f"--rt-priority: bench {args.what} runs no realtime plant (loop's --ceiling, realtime "
                          "and wake take it)")
    if args.what == "loop" and not args.ceiling:
        raise ConfigError("--rt-priority: bench loop's lockstep runs have no realtime plant; it takes a priority "
                          "only for its realtime ceilings (--ceiling)")
    if args.what == "loop" and len(given) > 1:
        raise ConfigError("--rt-priority: loop takes one priority, for its ceilings (--ceiling); realtime compares "
                          "several")
    if len(set(given)) < len(given):
        raise ConfigError("--rt-priority: give each priority once")
    return [check_rt_priority(p) for p in given]


def _bench_rate_duration(args: argparse.Namespace) -> tuple[float, float]:
    """A benchmark's ``--rate`` and ``--duration``, defaults taken (``--quick``: a shorter run); ConfigError for a
    run they cannot make."""
    from concord.bench.wake import rate_problem

    rate = BENCH_RATE if args.rate is None else args.rate
    duration = (args.duration if args.duration is not None else BENCH_QUICK_DURATION if args.quick
                else BENCH_DURATION)
    problem = rate_problem(rate, duration)
    if problem:
        raise ConfigError(problem)
    return rate, duration


def _load_line(load: dict) -> str:
    """``the machine's load average (1, 5, 15 min): 0.4 0.9 1.2 at the start, ... at the end``."""
    def shown(three: list[float]) -> str:
        return " ".join(f"{x:.2g}" for x in three)

    return (f"the machine's load average (1, 5, 15 min): {shown(load['start'])} at the start (other work), "
            f"{shown(load['end'])} at the end (the benchmark's too), on {os.cpu_count() or 1} cores")


def _twice(values: list) -> str:
    """The first value of ``values`` that comes again."""
    return str(next(v for k, v in enumerate(values) if v in values[:k]))


def _bench_distributed(args: argparse.Namespace) -> int:
    """``concord bench loop|ab|realtime`` (their flags checked first: a bad one costs no run)."""
    from concord.bench.variants import QUICK_VARIANTS, VARIANTS, distinct, variant

    quick, what = args.quick, args.what
    default_sizes = {"loop": [5, 15, 50], "ab": [5, 15], "realtime": [5]}[what]
    sizes = args.segments or ([5] if quick else default_sizes)
    ticks = args.ticks if args.ticks is not None else 300 if quick else 1000 if what == "ab" else 2000
    repeats = args.repeats if args.repeats is not None else 1 if quick else 3
    for flag, value in (("--ticks", ticks), ("--repeats", repeats)):
        if value < 1:
            raise ConfigError(f"{flag} must be >= 1, got {value}")
    if ticks > MAX_TICKS:
        raise ConfigError(f"--ticks: at most {MAX_TICKS}, got {brief(str(ticks))}")
    if len(set(sizes)) < len(sizes):  # a size twice would pool its runs into one row, under half the repeats
        raise ConfigError(f"--segments: {_twice(sizes)} given twice")
    if args.variants and len(set(args.variants)) < len(args.variants):
        raise ConfigError(f"--variants: {_twice(args.variants)} given twice (a variant against itself)")
    for n in sizes:
        if problem := distributed_segments_problem(n):
            raise ConfigError(f"--segments: {problem}")
    rate, duration = _bench_rate_duration(args)
    if what == "loop" and args.mode == "realtime":  # its ticks/s would be the plant's rate, and no bare loop beside
        raise ConfigError("--mode realtime: bench loop measures the lockstep loop's speed beside the bare loop; a "
                          "realtime loop runs at its rate: bench realtime --rate HZ measures its misses, stale rounds "
                          "and latency")
    if args.threads and duration < THREADS_MIN_DURATION:
        raise ConfigError(f"--threads: needs a --duration of at least {THREADS_MIN_DURATION:g} s, got {duration:g} "
                          "(its window is the run's middle half, after its processes' start: a shorter run's would "
                          "be their start)")
    try:
        variants = ([variant(name) for name in args.variants] if args.variants else
                    [variant(name) for name in QUICK_VARIANTS] if quick else distinct(list(VARIANTS.values())))
    except ValueError as exc:
        raise ConfigError(f"--variants: {exc}") from None
    priorities = _bench_priorities(args)
    _warn_of_switches(args)  # bench loop and realtime run concord beside the bare loop (ab sets its own switches)
    from concord.bench import BenchStopped
    from concord.bench.ab import bench_ab, format_bench_ab
    from concord.bench.loop import bench_loop, format_bench_loop
    from concord.bench.realtime import bench_realtime, format_bench_realtime

    form = {"loop": format_bench_loop, "ab": format_bench_ab, "realtime": format_bench_realtime}[what]
    load = list(os.getloadavg())  # the machine's load as the benchmark began, and as it ended: a busy moment shows
    try:
        if what == "loop":
            result = bench_loop(sizes, args.mode or "lockstep", ticks, repeats=repeats,
                                ceiling_s=duration if args.ceiling else None, rt_priority=priorities[0],
                                progress=_bench_progress)
        elif what == "ab":
            result = bench_ab(sizes, variants, repeats, ticks, concord=args.concord, progress=_bench_progress)
        else:
            result = bench_realtime(sizes, rate, duration, priorities, 1 if args.repeats is None else repeats,
                                    ceiling_runs=args.ceiling, bare=args.bare, threads=args.threads,
                                    progress=_bench_progress)
    except BenchStopped as stop:  # what ended before the stop, then the stop's exit
        stop.partial["load_average"] = {"start": load, "end": list(os.getloadavg())}
        print(f"interrupted: what {what} measured before the stop\n{form(stop.partial)}", flush=True)
        if args.json:
            print(strict_json(stop.partial))
        raise
    result["load_average"] = {"start": load, "end": list(os.getloadavg())}
    print(form(result), flush=True)
    print(_load_line(result["load_average"]), flush=True)
    if args.json:
        print(strict_json(result))
    failed = sum("error" in trial for trial in result["trials"]) if what == "ab" else 0  # ab's trials that failed
    if failed:  # the table has the rest; the exit says it is not whole
        print(f"concord bench ab: {failed} of {len(result['trials'])} trials failed (the table's failed column)",
              file=sys.stderr)
        return EXIT_RUN_FAILED
    return EXIT_OK


BENCH_WHAT = ("sim", "record", "loop", "ab", "realtime", "wake")  # concord bench's benchmarks

#: the benchmarks that take each of bench's flags (``--rt-priority``: :func:`_bench_priorities`; ``--json`` and
#: ``--quick``: every one); a flag given to another is refused, not left unread
BENCH_FLAGS: dict[str, tuple[str, ...]] = {
    "segments": ("loop", "ab", "realtime"), "mode": ("loop",), "ticks": ("loop", "ab"),
    "repeats": ("loop", "ab", "realtime", "wake"), "variants": ("ab",), "concord": ("ab",),
    "rate": ("realtime", "wake"), "duration": ("realtime", "wake", "loop"), "beside": ("wake",),
    "ceiling": ("loop", "realtime"), "bare": ("realtime",), "threads": ("realtime",),
}


def _refuse_flags_of_other_benchmarks(args: argparse.Namespace) -> None:
    """A flag only other benchmarks take (:data:`BENCH_FLAGS`) is refused, naming them; so is loop's ``--duration``
    without its ``--ceiling``."""
    what = args.what
    for name, takers in BENCH_FLAGS.items():
        value = getattr(args, name)
        if value is None or value is False or what in takers:
            continue
        flag = _flag(name)
        if what == "wake" and {"loop", "ab"} & set(takers):  # a loop's flag
            raise ConfigError(f"{flag}: bench wake runs no loop, only a thread that sleeps until each period")
        why = " (bench loop always runs the bare loop, in lockstep)" if (name, what) == ("bare", "loop") else ""
        named = takers[0] if len(takers) == 1 else f"{', '.join(takers[:-1])} and {takers[-1]}"
        verb = "takes" if len(takers) == 1 else "take"
        raise ConfigError(f"{flag}: only bench {named} {verb} it, not bench {what}{why}")
    if what == "loop" and args.duration is not None and not args.ceiling:
        raise ConfigError("--duration: bench loop takes it for its realtime ceilings (--ceiling); its lockstep runs "
                          "are --ticks long")


def _bench_wake(args: argparse.Namespace) -> int:
    """``concord bench wake``: the OS's timer wakes, on each priority beside each of ``--beside``."""
    from concord.bench.wake import bench_wake, format_bench_wake

    repeats = 1 if args.repeats is None else args.repeats
    if repeats < 1:
        raise ConfigError("--repeats must be >= 1")
    rate, duration = _bench_rate_duration(args)
    beside = args.beside or ["none"]
    if len(set(beside)) < len(beside):
        raise ConfigError("--beside: give each once")
    result = bench_wake(rate, duration, _bench_priorities(args), repeats, beside, progress=_bench_progress)
    print(format_bench_wake(result), flush=True)
    if args.json:
        print(strict_json(result))
    return EXIT_OK


def cmd_bench(args: argparse.Namespace) -> int:
    """``concord bench WHAT``: a benchmark whose processes or runs fail is one line and exit 3."""
    from concord.launch.launcher import StartRefusedError

    try:
        return _bench(args)
    except (RuntimeError, StartRefusedError) as exc:  # a run of processes failed: no figures to give
        print(f"concord: error: bench {args.what}: {one_line(exc)}", file=sys.stderr)
        return EXIT_RUN_FAILED


def _bench(args: argparse.Namespace) -> int:
    _refuse_flags_of_other_benchmarks(args)
    if args.what == "wake":
        return _bench_wake(args)
    if args.what in ("loop", "ab", "realtime"):
        return _bench_distributed(args)
    _bench_priorities(args)  # refuses a --rt-priority given to a benchmark that runs no plant
    if args.what == "record":
        from concord.bench.record import bench_record, format_bench_record

        result = bench_record(quick=args.quick, progress=_bench_progress)
        print(format_bench_record(result), flush=True)
        if args.json:
            print(strict_json(result))
        return EXIT_OK
    from concord.bench.sim import bench_sim, format_bench

    result = bench_sim(quick=args.quick)
    print(format_bench(result), flush=True)
    if args.json:
        print(strict_json(result))
    return EXIT_OK


def cmd_gains(args: argparse.Namespace) -> int:
    """``concord gains``: the gain bound of the closed form (concord/analysis/gains.py), with the binding limit."""
    from concord.config import gain_limits

    # a flag's gain is checked as sim checks it, then left out (a scenario's is checked as its other keys are)
    gain_given = args.gain is not None
    given = args.gain
    if gain_given and given != "auto" and (problem := param_problem("gain", given)):
        raise ConfigError(f"gain: {problem}, got {brief(str(given))}")
    args.gain = None
    cfg, base = config_from_args(args)
    if gain_given and given != "auto":  # and the step it would take (eq. 24's bound), with sim's line
        validate(replace(cfg, gain=float(given)))
    bound = gain_limits(cfg, base, field="concord gains")
    say_notes(args.config_notes)  # after the bound: a run it refuses is one line
    if note := gain_bound_note(cfg.plant, cfg.bend_limit, "this gain bound"):
        print(f"concord: note: {note}", file=sys.stderr)
    out = {"gain_bound": bound.gain, "auto_gain": None if bound.gain is None else GAIN_MARGIN * bound.gain,
           "binding": bound.binding, "dwells": bound.dwells, "segments": cfg.segments,
           "length_limits": cfg.length_limits, "waypoints": len(cfg.waypoints(base)), "duration": cfg.duration}
    b = bound.binding
    if bound.gain is None:
        print(bound.no_gain())
    else:
        print(f"largest gain keeping every chord inside its limits: K = {bound.gain:.6g} 1/s"
              + (f" (above it segment {b['segment']} breaks its {b['limit']})" if b.get("segment") else
                 f" ({b['limit']})"))
        print(f"--gain auto takes {GAIN_MARGIN:g} of it: K = {GAIN_MARGIN * bound.gain:.6g} 1/s (the bound is the "
              f"continuous-time law's; a run's Euler steps of dt = {cfg.dt:g} s pass it by O(K dt), so a gain just "
              "below it can still break a limit by a little)")
        if given != "auto":  # the gain the run would take: --gain's, else the scenario's or the default
            run_gain = float(given if gain_given else cfg.gain)
            out["run_gain"] = run_gain
            print(f"{'the gain given' if gain_given else 'the run gain (without --gain)'}, K = {run_gain:.6g} 1/s, is "
                  + ("above the bound: its chords would leave their length limits (give --gain auto, or a lower one)"
                     if run_gain > bound.gain else "within the bound"))
        if bound.dwells:  # the time to within gamma of each waypoint at the bound (of the target, for one)
            what = "dwell per waypoint" if len(bound.dwells) > 1 else "dwell at the target"
            print(f"{what} (eq. 37) at the bound: " + ", ".join(f"{d:.3g}" for d in bound.dwells) + " s")
    if args.json:
        print(strict_json(out))
    return EXIT_OK if bound.gain is not None else EXIT_NOT_CONVERGED


@leaves_no_new_empty_out
def cmd_domain(args: argparse.Namespace) -> int:
    """``concord domain``: the PCC plant's maps over gain, step, target and N (concord/analysis/domain.py)."""
    from concord.analysis.domain import map_files, robot_arg, run

    if args.robot_file is not None:
        regular_file("--robot-file", args.robot_file)
    if args.out is not None:
        writable_dir("--out", args.out)
        for path in map_files(args.out, args.quick).values():  # told now, not after minutes of maps
            nothing_in_the_way("--out", path, "a map", "name another --out")
    try:
        robot_arg(args.robot_file)  # a robot description it cannot read is refused before anything is made
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    # an earlier map is kept, not drawn over: moved aside once the new maps are made, just before they are drawn
    try:
        return run(args, keep_earlier=lambda path: _keep_earlier("--out", path))
    except OSError as exc:  # a full disk while the maps are drawn
        print(f"concord: error: --out: cannot write the maps in {args.out} ({exc.strerror or one_line(exc)})",
              file=sys.stderr)
        return EXIT_OUTPUT_FAILED


def cmd_creds(args: argparse.Namespace) -> int:
    from concord.cli.creds import cmd_creds as run

    return run(args)


COMMANDS = {"creds": cmd_creds, "gains": cmd_gains, "domain": cmd_domain,
            "sim": cmd_sim, "up": cmd_up, "faults": cmd_faults, "report": cmd_report, "bench": cmd_bench,
            "replay": cmd_replay, "resim": cmd_resim}


#: the commands that start concord's processes or the bare loop's with this one's environment (bench ab gives each
#: of its variants its own switches; bench sim and wake start none of them)
LAUNCHING = frozenset((("up", None), ("faults", None), ("bench", "loop"), ("bench", "realtime")))
#: the others that start some of concord's processes, which log at this one's CONCORD_LOG: bench ab's concord runs
#: and bench record's recorder
LOGGING = frozenset((("bench", "ab"), ("bench", "record")))


def _check_log_level() -> None:
    """ConfigError for a ``CONCORD_LOG`` that is no level: each process started with it would say so only in its
    own log, and log at INFO."""
    from bus_config.node.logs import log_level_problem

    problem = log_level_problem()
    if problem:
        raise ConfigError(problem)


def _check_inherited_settings() -> list[str]:
    """The bus switches a launched process inherits, read as the benchmarks read them (ConfigError for one the
    processes would refuse: they would refuse it only once started, and the run with it); the warnings to give,
    once the command's input is checked, of those they do not run well on (:func:`_warn_of_switches`)."""
    from concord.bench.variants import switch_warnings, variant_from_env

    _check_log_level()
    try:
        return switch_warnings(variant_from_env())
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _warn_of_switches(args: argparse.Namespace) -> None:
    """Just before a command starts its processes, after every refusal of its input (one line each): a warning on
    stderr for each bus switch of the environment they do not run well on."""
    for warning in getattr(args, "switch_warnings", []):
        print(f"concord: warning: {warning}", file=sys.stderr)


def _commands_of(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """A parser's subcommands by name ({} for one without)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(subs[0].choices) if subs else {}


def _flags_of(parser: argparse.ArgumentParser, words: list[str]) -> list[str]:
    """The flags of the command ``words`` chose; for ``concord bench WHAT ...``, those that benchmark takes
    (:data:`BENCH_FLAGS`: ``bench wake --tiks`` is near no flag of wake's)."""
    chosen: list[str] = []
    for word in words:
        if (sub := _commands_of(parser).get(word)) is not None:
            parser, chosen = sub, [*chosen, word]
    flags = list(parser._option_string_actions)
    if chosen == ["bench"] and (what := _positional(parser, words[words.index("bench") + 1:])) in BENCH_WHAT:
        theirs = {_flag(name) for name, takers in BENCH_FLAGS.items() if what not in takers}
        flags = [flag for flag in flags if flag not in theirs]
    return flags


def _positional(parser: argparse.ArgumentParser, words: list[str]) -> str | None:
    """The first word of ``words`` that is no flag nor a flag's value (``bench --mode realtime loop``: loop)."""
    skip: float = 0
    for word in words:
        if word.startswith("-"):
            flag = word.split("=", 1)[0]
            begun = [a for f, a in parser._option_string_actions.items() if f.startswith(flag)]  # --mo: --mode
            action = parser._option_string_actions.get(flag) or (begun[0] if len(set(begun)) == 1 else None)
            nargs = action.nargs if action is not None and "=" not in word else 0
            skip = math.inf if nargs in ("+", "*") else nargs if isinstance(nargs, int) else 1
        elif skip > 0:
            skip -= 1
        else:
            return word
    return None


def _flags_elsewhere(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Each long flag of a ``concord`` command -> the commands that take it (``concord up or concord sim``)."""
    takers: dict[str, list[str]] = {}
    for name, sub in _commands_of(parser).items():
        for flag in sub._option_string_actions:
            if flag.startswith("--") and flag != "--help":
                takers.setdefault(flag, []).append(f"concord {name}")
    return {flag: " or ".join(names) for flag, names in takers.items()}


def _command_hint(message: str, parser: argparse.ArgumentParser) -> str | None:
    """No command, or one misspelt: the commands, and the one it is near (None: another error)."""
    commands = next(list(a.choices) for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    if message == "the following arguments are required: command":
        return f"give a command: {', '.join(commands)} (concord COMMAND --help for each; the README's quick start " \
               "begins with concord up)"
    typed = re.match(r"argument command: invalid choice: '([^']*)'", message)
    if typed is None:
        return None
    near = difflib.get_close_matches(typed.group(1), commands, n=1, cutoff=0.6)
    return (f"{typed.group(1)!r} is no command" + (f" (did you mean {near[0]}?)" if near else "")
            + f"; the commands: {', '.join(commands)}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    early_entry.recording_underway = None  # this command's own, once it opens one (cmd_sim)
    try:
        args = parser.parse_args(argv)
        command = (args.command, getattr(args, "what", None))
        if command in LAUNCHING:
            args.switch_warnings = _check_inherited_settings()
        elif command in LOGGING:
            _check_log_level()
        return COMMANDS[args.command](args)
    except UsageError as exc:
        words = sys.argv[1:] if argv is None else argv
        hinted = _command_hint(str(exc), parser) or flag_hints(str(exc), _flags_of(parser, words), words,
                                                       _flags_elsewhere(parser))
        print(f"concord: error: {hinted}", file=sys.stderr)
    except ConfigError as exc:
        print(f"concord: error: {exc}", file=sys.stderr)
    except KeyboardInterrupt as stop:  # before a launcher took the signals over (concord.cli.entry)
        return stopped_early(stop, sys.argv[1:] if argv is None else argv)
    return EXIT_BAD_INPUT


def entry() -> None:
    """The ``concord`` console script: :func:`main`, then leave without the interpreter's teardown.

    A reader that leaves early (``concord sim | head -2``) ends the output quietly, not in a traceback. An output
    that cannot be written (``concord sim > file`` on a full disk) loses the rest of it and not the command: one
    line on stderr says so, and a command that would have exited 0 or 1 exits 3.
    """
    code = run_with_kept_stdout_failure(main)
    exit_process(code)


def run_with_kept_stdout_failure(command: Callable[[], int]) -> int:
    """``command()``'s exit code, with this process's stdout one whose failure is kept
    (:class:`concord.cli.outputs.KeptFailureStream`) and told in one line when it ends."""
    import errno

    from concord.cli.outputs import KeptFailureStream

    closed = sys.stdout is None  # started with its stdout closed (concord ... >&-): nothing it prints goes anywhere
    stdout = KeptFailureStream(sys.stdout, OSError(errno.EBADF, "it is closed") if closed else None)
    sys.stdout = stdout  # type: ignore[assignment]
    try:
        code = command()
        stdout.flush()
        if stdout.failure is not None:
            why = stdout.failure.strerror or str(stdout.failure)
            print(f"concord: error: cannot write to stdout ({why}); what this command printed after that is lost",
                  file=sys.stderr)
            if code in (EXIT_OK, EXIT_NOT_CONVERGED):
                return EXIT_OUTPUT_FAILED
        return code
    except BrokenPipeError:
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt as stop:  # a stop signal after the command's own handlers were gone
        return stopped_early(stop, sys.argv[1:])
    finally:
        sys.stdout = stdout.stream


if __name__ == "__main__":
    entry()
