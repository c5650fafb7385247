"""``python -m tip_leader``: the tip leader, :class:`tip_leader.core.LeaderCore` on a zenoh bus.

Flags and the waypoints, the bus, then the core runs until a stop signal.  The
protocol itself is in ``tip_leader/core.py``.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from bus_config import defaults as D
from bus_config.node.args import POINT_METAVAR, ProcessArgumentParser
from bus_config.node.logs import setup_logging
from bus_config.node.proc import StopFlag, emit_stats
from bus_config.node.runtime import NodeRuntime
from bus_config.transport.bus import Bus
from bus_config.transport.delay import install_delay_hook
from bus_config.transport.session import add_bus_arguments
from tip_leader.core import LeaderCore
from tip_leader.trajectories import WaypointError, validate_waypoints
from tip_leader.trajectory_file import resolve_trajectory


def build_parser() -> ProcessArgumentParser:
    parser = ProcessArgumentParser(prog="python -m tip_leader", description=__doc__.splitlines()[0], name="tip_leader")
    env = parser.env
    parser.add_params("gain", "gamma", "mode")
    target = ",".join(f"{c:g}" for c in D.TARGET)
    parser.add_argument("--target", type=float, nargs="+", metavar=POINT_METAVAR, default=None,
                        help=f"point target, cm (env CONCORD_TARGET as X,Y[,Z]; default {target})")
    parser.add_argument("--trajectory", default=env("--trajectory", "CONCORD_TRAJECTORY"),
                        help="asu, or a .csv/.json waypoint file (overrides --target; env CONCORD_TRAJECTORY)")
    parser.add_argument("--robot-length", type=float, default=env("--robot-length", "CONCORD_ROBOT_LENGTH"),
                        help="size of built-in trajectories, cm (env CONCORD_ROBOT_LENGTH; default: segments x "
                             "segment length from CONCORD_SEGMENTS and CONCORD_SEGMENT_LENGTH, "
                             f"{D.SEGMENTS} x {D.SEGMENT_LENGTH:g})")
    parser.add_argument("--resume", action="store_true",
                        help="after a restart: take up the waypoint nearest the tip instead of the first")
    parser.add_params("spacing")
    add_bus_arguments(parser)
    return parser


def waypoints_from_args(args: argparse.Namespace) -> np.ndarray:
    if args.trajectory:
        return resolve_trajectory(args.trajectory, args.robot_length, args.spacing)
    source = "--target"
    if args.target is None:
        text = os.environ.get("CONCORD_TARGET") or ",".join(map(repr, D.TARGET))
        source = "CONCORD_TARGET"
        try:
            args.target = [float(c) for c in text.split(",")]
        except ValueError:
            raise WaypointError(f"CONCORD_TARGET: expected X,Y[,Z] numbers, got {text[:40]!r}") from None
    if len(args.target) not in (2, 3):
        raise WaypointError(f"{source}: expected X Y [Z]" if source == "--target" else f"{source}: expected X,Y[,Z]")
    return validate_waypoints(np.array([args.target]), source)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        problem = parser.check_params(args, "gain", "gamma", "spacing")
        if problem:
            raise WaypointError(problem)
        if args.robot_length is None:  # the robot's own length, as the plant of the same settings has it
            try:
                segments, length = D.RUN_PARAMS["segments"].env, D.RUN_PARAMS["segment_length"].env
                args.robot_length = (int(os.environ.get(segments) or D.SEGMENTS)
                                     * float(os.environ.get(length) or D.SEGMENT_LENGTH))
            except ValueError:
                raise WaypointError(f"{segments}, {length}: expected numbers (they size the built-in "
                                    "trajectory)") from None
        if not (0 < args.robot_length < float("inf")):
            raise WaypointError(f"{parser.origin('--robot-length')}: must be a finite number > 0")
        if args.gamma > D.MAX_GAMMA_FRACTION * args.robot_length:
            raise WaypointError(f"{parser.origin('--gamma')}: {args.gamma:g} cm is more than {D.MAX_GAMMA_FRACTION:g} "
                                f"of the robot's length ({args.robot_length:g} cm)")
        waypoints = waypoints_from_args(args)
    except WaypointError as exc:
        print(f"tip_leader: error: {exc}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    log = setup_logging("leader")
    stop = StopFlag()
    try:
        bus = Bus.from_args(args, name="leader")
    except ValueError as exc:
        print(f"tip_leader: error: {exc}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    core = LeaderCore(waypoints, args.gain, args.gamma, robot=bus.robot, resume=args.resume,
                      robot_length=args.robot_length, mode=args.mode, log=log)
    runtime = NodeRuntime(bus, core, log)
    install_delay_hook(runtime, "leader", log)
    try:
        runtime.call("start")  # its subscriptions and token declared: the line below says it is up
        log.info("up: %d waypoint(s), K %g, gamma %g; subscribed %s", len(waypoints), args.gain, args.gamma,
                 ", ".join(bus.declared_subscriptions))
        runtime.run(stop, started=True)
    finally:
        core.rejects.flush()
        emit_stats({**core.stats(), "superseded": bus.superseded, **runtime.gc.figures()})
        bus.close()
    return D.EXIT_OK


