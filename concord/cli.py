"""The ``concord`` command line: sim, up, report, bench (see DESIGN section 4)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from concord.config import ConfigError, RunConfig, load_scenario, make_config

EXIT_OK = 0
EXIT_NOT_CONVERGED = 1
EXIT_BAD_INPUT = 2
MAX_UP_SEGMENTS = 200


class UsageError(Exception):
    """Bad command-line input; reported on one line with exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, no usage dump
        raise UsageError(message)


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="scenario TOML file")
    p.add_argument("--segments", type=int, help="number of segments N")
    p.add_argument("--segment-length", type=_float, dest="segment_length", help="arc length of each segment, cm")
    p.add_argument("--init-bend", type=_float, dest="init_bend", help="initial bend of each arc, rad")
    p.add_argument("--gain", type=_float, help="tip gain K, 1/s")
    p.add_argument("--gamma", type=_float, help="waypoint switching radius, cm")
    p.add_argument("--dt", type=_float, help="time step, s")
    p.add_argument("--duration", type=_float, help="simulated time, s")
    p.add_argument("--target", type=_float, nargs="+", metavar="X", help="point target: X Y [Z], cm")
    p.add_argument("--trajectory", help="asu, or a .csv/.json waypoint file")
    p.add_argument("--spacing", type=_float, help="waypoint spacing of built-in trajectories, cm")
    p.add_argument("--integrator", choices=("euler", "rk4"))
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line last")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="concord", description="Decentralized consensus control of soft continuum robots.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sim = sub.add_parser("sim", help="in-process simulation, no bus")
    _add_run_flags(sim)
    sim.add_argument("--controller", choices=("consensus", "centralized"))
    sim.add_argument("--out", help="write the run's series (series.npz, summary.json) to this directory")

    up = sub.add_parser("up", help="plant + N agents + leader, each its own OS process, over Zenoh")
    _add_run_flags(up)
    up.add_argument("--mode", choices=("lockstep", "realtime"))
    up.add_argument("--rate", type=_float, help="realtime: plant rate, Hz")
    up.add_argument("--time-scale", type=_float, dest="time_scale", help="realtime: simulated s per wall s")
    up.add_argument("--run-dir", help="where logs, PIDs and results go (default runs/<name>-<time>)")
    up.add_argument("--robot", default="arm", help="robot name: keys are concord/<robot>/...")
    up.add_argument("--cmd-timeout", type=_float, default=2.0,
                    help="lockstep: hold an agent still after this many wall s of silence")
    up.add_argument("--stale", type=_float, default=0.1,
                    help="realtime: commands older than this many wall s count as zero")

    report = sub.add_parser("report", help="the paper's figures as PNG")
    report.add_argument("run", help="a run directory written by 'concord sim --out'")
    report.add_argument("--out", required=True, help="directory for the PNG files")

    bench = sub.add_parser("bench", help="benchmarks (figures and JSON, not tests)")
    bench.add_argument("what", choices=("sim",))
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    return parser


def _overrides(args: argparse.Namespace) -> dict:
    keys = ("segments", "segment_length", "init_bend", "gain", "gamma", "dt", "duration", "target",
            "trajectory", "spacing", "integrator", "controller", "mode", "rate", "time_scale")
    out = {k: getattr(args, k, None) for k in keys}
    if out["target"] is not None and len(out["target"]) not in (2, 3):
        raise ConfigError("--target: expected X Y [Z]")
    if out["target"] is not None and out["trajectory"] is not None:
        raise ConfigError("--target and --trajectory: give one, not both")
    return out


def config_from_args(args: argparse.Namespace) -> tuple[RunConfig, Path | None]:
    """Defaults, then the scenario file, then the flags."""
    scenario, base = (None, None)
    if args.scenario:
        scenario, base = load_scenario(args.scenario)
    return make_config(scenario, _overrides(args)), base


def _print_summary(summary: dict, as_json: bool) -> None:
    lines = [
        f"segments {summary['segments']}  gain {summary['gain']:g}  dt {summary['dt']:g}  ticks {summary['ticks']}",
        f"tip error {summary['initial_error']:.6g} cm -> {summary['final_error']:.6g} cm"
        f"  ({'converged' if summary['converged'] else 'NOT converged'})",
        f"waypoints reached {summary['waypoints_reached']}/{summary['waypoints']}",
    ]
    if summary.get("rmse") is not None:
        lines.append(f"path RMSE {summary['rmse']:.6g} cm = {summary['rmse_pct_length']:.4g} % of length")
    print("\n".join(lines))
    if as_json:
        print(json.dumps(summary, allow_nan=False, default=_json_default))


def _json_default(obj: object) -> object:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(type(obj).__name__)


def cmd_sim(args: argparse.Namespace) -> int:
    from concord.sim import simulate

    cfg, base = config_from_args(args)
    waypoints = cfg.waypoints(base)
    result = simulate(cfg, waypoints)
    summary = result.summary()
    if args.out:
        from concord.series import write_series

        write_series(Path(args.out), result, summary)
    _print_summary(summary, args.json)
    return EXIT_OK if summary["converged"] else EXIT_NOT_CONVERGED


def cmd_up(args: argparse.Namespace) -> int:
    from bus_config.keys import validate_robot
    from concord.launcher import Launch, Launcher, default_run_dir

    cfg, base = config_from_args(args)
    waypoints = cfg.waypoints(base)
    try:
        robot = validate_robot(args.robot)
    except ValueError as exc:
        raise ConfigError(f"--robot: {exc}") from None
    for name in ("cmd_timeout", "stale"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            raise ConfigError(f"--{name.replace('_', '-')}: must be a finite number > 0")
    if cfg.segments > MAX_UP_SEGMENTS:
        raise ConfigError(f"segments: at most {MAX_UP_SEGMENTS} for a distributed run (one process each)")
    if cfg.mode == "realtime" and cfg.integrator != "euler":
        raise ConfigError("integrator: realtime mode integrates with euler (zero-order hold)")
    run_dir = Path(args.run_dir) if args.run_dir else default_run_dir(cfg)
    launcher = Launcher(cfg, waypoints, Launch(run_dir=run_dir, robot=robot, cmd_timeout=args.cmd_timeout,
                                               stale=args.stale, progress=sys.stdout.isatty()))
    try:
        summary, code = launcher.run()
    except RuntimeError as exc:
        print(f"concord: {exc}", file=sys.stderr)
        return 3
    if summary is None:
        print(f"concord: the run ended early (exit {code}); logs in {run_dir}/logs", file=sys.stderr)
        return code
    _print_summary(summary, args.json)
    if code != 0:
        return code
    return EXIT_OK if summary["converged"] else EXIT_NOT_CONVERGED


def cmd_report(args: argparse.Namespace) -> int:
    from zipfile import BadZipFile

    from concord.series import read_series
    from recorder.figures import write_figures

    try:
        series = read_series(Path(args.run))
        paths = write_figures(series, Path(args.out))
    except FileNotFoundError as exc:
        print(f"concord: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (OSError, ValueError, KeyError, BadZipFile) as exc:  # not a run, a damaged series.npz, a bad --out
        print(f"concord: error: {args.run}: cannot make the report: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for path in paths:
        print(path)
    return EXIT_OK


def cmd_bench(args: argparse.Namespace) -> int:
    from concord.bench import bench_sim, format_bench

    result = bench_sim(quick=args.quick)
    print(format_bench(result), flush=True)
    if args.json:
        print(json.dumps(result))
    return EXIT_OK


COMMANDS = {"sim": cmd_sim, "up": cmd_up, "report": cmd_report, "bench": cmd_bench}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return COMMANDS[args.command](args)
    except UsageError as exc:
        print(f"concord: error: {exc}", file=sys.stderr)
    except ConfigError as exc:
        print(f"concord: error: {exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("concord: interrupted", file=sys.stderr)
        return 130
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
