"""``python -m plant``: the plant, :class:`plant.core.PlantCore` on a zenoh bus.

Flags, the bus, then the core runs its start wait and the run; at the end the
process writes ``--result`` (every tick's tip and the final state) and exits.
The protocol itself is in ``plant/core.py``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from bus_config import defaults as D
from bus_config.node.args import ProcessArgumentParser
from bus_config.node.files import keep_earlier, write_atomically
from bus_config.node.logs import setup_logging
from bus_config.node.proc import StopFlag, emit_stats
from bus_config.node.runtime import NodeRuntime
from bus_config.node.sched import fifo_threads, refused, run_on_fifo
from bus_config.node.text import strict_json
from bus_config.transport.bus import Bus
from bus_config.transport.delay import install_delay_hook
from bus_config.transport.session import add_bus_arguments
from plant.core import PlantSettings
from plant.pcc import base_problem, integrator_problem
from plant.pcc_core import make_plant
from plant.robot_file import load as load_robot

#: the run parameters the plant takes (bus_config.defaults.RUN_PARAMS)
PARAMS = ("segments", "segment_length", "init_bend", "dt", "duration", "integrator", "mode", "rate", "time_scale",
          "cmd_timeout", "stale", "start_timeout", "claim_hold")


def build_parser() -> ProcessArgumentParser:
    parser = ProcessArgumentParser(prog="python -m plant", description=__doc__.splitlines()[0], name="plant")
    parser.add_params(*PARAMS, "rt_priority")
    parser.add_argument("--wait-recorder", action="store_true",
                        help="also wait for the recorder's token (concord/<robot>/recorder/alive) before tick 0")
    parser.add_argument("--bridge", action="store_true", default=os.environ.get(D.ENV_REPAIR) == "bridge",
                        help=f"neighbours of a dead segment sum over each other (repair: bridge; env {D.ENV_REPAIR})")
    parser.add_argument("--robot-file", default=parser.env("--robot-file", "CONCORD_ROBOT_FILE"),
                        help="a robot description (TOML, or JSON as a run directory keeps it): each segment's start "
                             "length, its length and bend limits (env CONCORD_ROBOT_FILE)")
    parser.add_argument("--plant", choices=D.PLANTS, default=parser.env("--plant", D.ENV_PLANT, D.PLANT),
                        help="kinematic: the paper's plant (three rates per segment); pcc: a PCC robot that could be "
                             f"built (each arc's length and bend, planar, base clamped; env {D.ENV_PLANT})")
    parser.add_argument("--realise", choices=D.REALISATIONS, default=parser.env("--realise", D.ENV_REALISE, D.REALISE),
                        help="--plant pcc: how every agent realises the law, said in every sense, which the agents "
                             "follow: the frame rate relayed within the tick (exact), one tick late (late), or "
                             f"ignored (naive: it does not converge); env {D.ENV_REALISE}")
    parser.add_argument("--result", default=parser.env("--result", "CONCORD_RESULT"),
                        help="write the run's tips and final state here (JSON; env CONCORD_RESULT)")
    add_bus_arguments(parser)
    return parser


def _refused(args: argparse.Namespace, parser: ProcessArgumentParser) -> str | None:
    """The first problem with the flags, naming each value as its flag or its variable."""
    problem = parser.check_params(args, *PARAMS, "rt_priority")
    if problem:
        return problem
    if args.mode == "realtime" and (problem := D.realtime_step_problem(args.rate, args.time_scale)) is not None:
        return f"{parser.origin('--rate')}: {problem}"
    step = args.time_scale / args.rate if args.mode == "realtime" else args.dt  # PlantSettings.step
    if (problem := D.run_length_problem(args.duration, step)) is not None:
        return f"{parser.origin('--duration')}: {problem}"
    if os.environ.get(D.ENV_REPAIR, D.REPAIR) not in (*D.REPAIRS, ""):
        return f"{D.ENV_REPAIR}: must be {' or '.join(D.REPAIRS)}, got {os.environ[D.ENV_REPAIR][:20]!r}"
    if args.plant == "pcc" and (problem := integrator_problem(args.integrator)) is not None:
        return f"{parser.origin('--integrator')}: {problem}"
    if args.result and (Path(args.result).is_dir() or not Path(args.result).parent.is_dir()):
        return (f"{parser.origin('--result')}: cannot write {args.result} (a directory, or in a directory that "
                "does not exist)")
    return None


def no_agents_hint(profile: str) -> str:
    """What to check when no agent came: the by-hand recipe on a peer bus, the agents' router otherwise."""
    if profile == "peer":
        return "is every process on this bus? (give this plant --listen ENDPOINT and the others --connect ENDPOINT)"
    return ("did any agent start, on the same router? (under compose: docker-compose up --scale segment=N; "
            "every agent needs the router's endpoint, CONCORD_CONNECT)")


def realtime_scheduling(priority: int) -> str | None:
    """With ``priority`` > 0 every thread of this process goes on SCHED_FIFO at it; the reason it cannot, or None."""
    if not priority:
        return None
    try:
        run_on_fifo(priority)
    except OSError as exc:
        return refused(priority, exc.strerror or type(exc).__name__)
    return None


def scheduling_stats(priority: int) -> dict[str, int]:
    """The closing figures of the scheduling asked for: the priority, and how many threads hold it of how many."""
    if not priority:
        return {}
    on, total = fifo_threads(priority)
    return {"rt_priority": priority, "fifo_threads": on, "threads": total}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    problem = _refused(args, parser)
    if problem:
        print(f"plant: error: {problem}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    robot = None
    if args.robot_file:
        given = parser.given("--segments")  # else the description sets N
        who = parser.origin("--segments")  # the flag, or the variable with its value
        try:
            robot = load_robot(args.robot_file, args.segments if given else None,
                               (f"--segments {args.segments}" if who == "--segments" else who) if given else None)
        except ValueError as exc:
            print(f"plant: error: {parser.origin('--robot-file')}: {exc}", file=sys.stderr)
            return D.EXIT_BAD_INPUT
        if args.plant == "pcc" and (problem := base_problem(robot.clamped_base)) is not None:
            print(f"plant: error: {parser.origin('--robot-file')}: {problem}", file=sys.stderr)
            return D.EXIT_BAD_INPUT
        args.segments = len(robot.lengths)
    problem = realtime_scheduling(args.rt_priority)
    if problem:
        print(f"plant: error: {parser.origin('--rt-priority')}: {problem}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    log = setup_logging("plant")
    if robot is not None and parser.given("--segment-length"):
        log.warning("%s: left out: the robot description %s sets each arc's start length",
                    parser.origin("--segment-length"), args.robot_file)
    stop = StopFlag()
    try:
        bus = Bus.from_args(args, name="plant")
    except ValueError as exc:
        print(f"plant: error: {exc}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    settings = PlantSettings(**{name: getattr(args, name) for name in PARAMS}, wait_recorder=args.wait_recorder,
                             bridge=args.bridge, robot=bus.robot, plant=args.plant, realise=args.realise)
    if robot is not None:
        settings.lengths, settings.length_limits, settings.bend_limit = robot.lengths, robot.length_limits, \
            robot.bend_limit
    core = make_plant(settings, log=log, no_agents_hint=no_agents_hint(args.profile))
    runtime = NodeRuntime(bus, core, log)
    if core.realtime:  # a wait that ends more than half a period late makes a deadline miss by itself
        runtime.late_wake_s = 0.5 * core.period
    install_delay_hook(runtime, "plant", log)
    status = "stopped"
    try:
        runtime.run(stop)
        status = core.status
    finally:
        if not core.done:  # an exception on the way: the run's last events still go out
            core.status = status = "failed"
        result = core.result()
        try:
            if args.result:
                if kept := keep_earlier(args.result):
                    log.warning("%s held an earlier run's result: kept as %s", args.result, kept)
                write_atomically(Path(args.result), strict_json(result))
        except OSError as exc:
            log.error("cannot write the result %s (%s)", args.result, exc.strerror or exc)
            status = "no result"
        finally:
            core.rejects.flush()
            emit_stats({**core.stats(), "superseded": bus.superseded, **scheduling_stats(args.rt_priority),
                        **runtime.gc.figures(), **(runtime.miss_causes(core.late_ticks) if core.realtime else {})})
            bus.close()
    if status == "no_agents":
        return D.EXIT_RUN_FAILED
    if status == "stopped" and stop.signal is not None:
        return D.EXIT_SIGNAL + stop.signal  # a stop asked for (docker-compose down, Ctrl-C) is no failed run
    return D.EXIT_OK if status == "ok" else D.EXIT_RUN_FAILED
