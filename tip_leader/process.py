"""The tip leader process: eq. 5-9 on the tip sensor; the only process that knows the target.

It listens to ``tip`` and ``target``, publishes the end segment's term on
``leader/term`` and waypoint switches on ``event``, and holds the liveliness
token ``leader/alive``.  Switching (eq. 7-9) happens on stage-0 samples only,
so an RK4 plant's intermediate evaluations never move the target.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from bus_config.node.args import ProcessArgumentParser
from bus_config.node.guards import RejectCounter, TickGuard
from bus_config.node.logs import setup_logging
from bus_config.node.proc import Serial, StopFlag, emit_stats, install_delay_hook
from bus_config.transport.bus import Bus
from bus_config.transport.session import add_bus_arguments
from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from tip_leader.law import Switcher, error_norm_floats, leader_term_floats, tip_error_floats
from tip_leader.trajectories import WaypointError, resolve_trajectory, validate_waypoints

RESEND_AFTER = 0.05  # s without a new tip before the last term is sent again
MAX_RESENDS = 20  # per term; then the leader stays quiet until the next tip
MAX_AHEAD = 64  # hostile input: a tip tick this far past the newest is refused (see codec.TickGuard)
RESYNC_AFTER = 3.0  # s without an accepted tip before any tick is taken again (a restarted plant)
RESTART_AFTER = 0.1  # s without an accepted tip before a tip of round (0, 0) starts a new run


class Leader:
    """Switching state plus the bus around the pure eq. 5-9 functions."""

    def __init__(self, bus: Bus, waypoints: np.ndarray, gain: float, gamma: float, log, resume: bool = False) -> None:
        self.bus, self.log = bus, log
        self.resume = resume
        self.keys = bus.keys
        self.gain = gain
        self.switcher = Switcher(waypoints, gamma)
        self.inbox = Serial(self.handle)  # handled on the bus thread that delivers the tip: no hand-off
        self.rejects = RejectCounter(log, name="leader rejected")
        self.guard = TickGuard(max_ahead=MAX_AHEAD, max_stage=codec.MAX_STAGE, resync_after=RESYNC_AFTER,
                               restart_after=RESTART_AFTER)
        self.last_term: bytes | None = None
        self.last_sent = 0.0
        self.resends = 0
        self.terms_sent = 0
        self.announced = False  # the waypoint list goes out as an event with the first tip
        self.last_tick, self.last_time = 0, 0.0
        self.pub_term = bus.publisher(self.keys.term(), express=True)
        self.pub_event = bus.publisher(self.keys.event())
        bus.subscribe(self.keys.tip(), self.inbox.feeder("tip"))
        bus.subscribe(self.keys.target(), self.inbox.feeder("target"))
        bus.watch_liveliness(f"concord/{bus.robot}/recorder/alive", lambda _k, alive: self.inbox.put("recorder", alive))
        self.token = bus.declare_token(f"concord/{bus.robot}/leader/alive")

    def event(self, kind: str, tick: int, sim_time: float, detail: dict) -> None:
        self.pub_event(codec.encode_event(kind, "leader", tick=tick, sim_time=sim_time, detail=detail))

    def announce_waypoints(self, tick: int, sim_time: float, repeated: bool = False) -> None:
        """Event ``waypoints``: the list being tracked, ``{"waypoints": [[x, y, z], ...], "gain", "gamma"}``.

        A list too long for one event string goes out in parts; each part's ``start`` is its first index.
        ``repeated``: the same list again, for a recorder that came after it (``"repeated": true``).
        """
        sw = self.switcher
        pts = sw.waypoints.tolist()
        step = len(pts)
        while True:
            parts = [pts[k : k + step] for k in range(0, len(pts), step)]
            details = [{"waypoints": part, "start": k * step, "total": len(pts), "gain": self.gain, "gamma": sw.gamma,
                        **({"repeated": True} if repeated else {})} for k, part in enumerate(parts)]
            if step == 1 or all(len(json.dumps(d, separators=(",", ":"))) <= codec.MAX_STRING for d in details):
                break
            step = max(1, step // 2)
        for detail in details:
            self.event("waypoints", tick, sim_time, detail)
        self.announced = True

    def on_tip(self, msg) -> None:
        self.guard.check("plant", msg.tick, msg.stage)
        if (msg.tick, msg.stage) == (0, 0) and self.last_tick > 0:  # a plant started a new run: start over
            self.switcher = Switcher(self.switcher.waypoints, self.switcher.gamma)
            self.announced = False
            self.log.info("a new run (tick 0 after tick %d): from the first waypoint again", self.last_tick)
        self.last_tick, self.last_time = msg.tick, msg.sim_time
        if not self.announced:
            self.announce_waypoints(msg.tick, msg.sim_time)
        tip, r_end = list(msg.tip), list(msg.r_end)  # plain floats (validated: 3 and 9, finite)
        if self.resume:
            self.switcher = resume_nearest(self.switcher, np.array(tip))
            self.resume = False
            self.log.info("resumed at waypoint %d of %d", self.switcher.active + 1, len(self.switcher.waypoints))
        sw = self.switcher
        if msg.stage == 0:
            before = sw.reached
            switched = sw.update(tip)
            if sw.reached > before:
                self.event("waypoint", msg.tick, msg.sim_time,
                           {"reached": sw.reached - 1, "next": sw.active if switched else None,
                            "of": len(sw.waypoints)})
        error = tip_error_floats(tip, sw.target_floats)
        u = leader_term_floats(r_end, error, self.gain)
        end = msg.end_index or msg.segments
        if end < 1:
            raise BadMessage("index", f"tip {msg.tick}: names no end segment (segments {msg.segments})")
        norm = error_norm_floats(error)
        if not (all(map(math.isfinite, u)) and math.isfinite(norm)):  # a tip so far off that the term overflows
            raise BadMessage("nonfinite", f"tip {msg.tick}: the term overflows; none sent")
        self.last_term = codec.encode_term(msg.tick, msg.stage, end, u, sw.active, norm)
        self.pub_term(self.last_term)
        self.last_sent = time.monotonic()
        self.resends = 0
        self.terms_sent += 1

    def on_target(self, msg) -> None:
        points = validate_waypoints(np.array(msg.points, dtype=float).reshape(-1, 3), "target message")
        gamma = msg.gamma if msg.gamma > 0 else self.switcher.gamma
        self.switcher = Switcher(points, gamma)
        self.event("target", 0, 0.0, {"waypoints": len(points), "gamma": gamma})
        self.announce_waypoints(self.last_tick, self.last_time)
        self.log.info("new target: %d waypoint(s), gamma %g", len(points), gamma)

    def handle(self, kind: str, item) -> None:
        if kind == "recorder":
            if item and self.announced:  # a recorder that came after the announcement: tell it K, gamma, waypoints
                self.announce_waypoints(self.last_tick, self.last_time, repeated=True)
            return
        _key, payload = item
        try:
            if kind == "tip":
                self.on_tip(codec.decode("tip", payload))
            elif kind == "target":
                self.on_target(codec.decode("target", payload))
        except (BadMessage, WaypointError) as exc:
            reason = exc.reason if isinstance(exc, BadMessage) else "target"
            if reason != "duplicate":
                self.rejects.reject(reason, str(exc))

    def run(self, stop: StopFlag) -> None:
        """Everything happens in the bus callbacks; the main thread only resends a term nobody answered."""
        while not stop.wait(RESEND_AFTER):
            self.inbox.run_if_free(self.resend_if_stuck, RESEND_AFTER)

    def resend_if_stuck(self) -> None:
        """A new end segment may have subscribed after the term went out: send it again."""
        if (self.last_term is not None and self.resends < MAX_RESENDS
                and time.monotonic() - self.last_sent > RESEND_AFTER):
            self.pub_term(self.last_term)
            self.last_sent = time.monotonic()
            self.resends += 1


def resume_nearest(switcher: Switcher, tip: np.ndarray) -> Switcher:
    """A restarted leader takes up the waypoint nearest the tip (the ones before it count as reached)."""
    nearest = int(np.argmin(np.linalg.norm(switcher.waypoints - tip, axis=1)))
    return Switcher(switcher.waypoints, switcher.gamma, active=nearest, reached=nearest)


def build_parser() -> ProcessArgumentParser:
    parser = ProcessArgumentParser(prog="python -m tip_leader", description=__doc__.splitlines()[0])
    env = parser.env
    parser.add_argument("--gain", type=float, default=env("--gain", "CONCORD_GAIN", "0.764"),
                        help="K of Edot = -K E, 1/s (env CONCORD_GAIN; default %(default)s)")
    parser.add_argument("--gamma", type=float, default=env("--gamma", "CONCORD_GAMMA", "0.01"),
                        help="switch to the next waypoint once |E| < gamma, cm (eq. 7-9; env CONCORD_GAMMA; "
                             "default %(default)s)")
    parser.add_argument("--target", type=float, nargs="+", metavar="X", default=None,
                        help="X Y [Z] cm (env CONCORD_TARGET as X,Y[,Z]; default -1.5,3.5,0)")
    parser.add_argument("--trajectory", default=env("--trajectory", "CONCORD_TRAJECTORY"),
                        help="asu, or a .csv/.json waypoint file (overrides --target; env CONCORD_TRAJECTORY)")
    parser.add_argument("--robot-length", type=float, default=env("--robot-length", "CONCORD_ROBOT_LENGTH", "5"),
                        help="size of built-in trajectories, cm (env CONCORD_ROBOT_LENGTH; default %(default)s)")
    parser.add_argument("--resume", action="store_true",
                        help="after a restart: take up the waypoint nearest the tip instead of the first")
    parser.add_argument("--spacing", type=float, default=env("--spacing", "CONCORD_SPACING", "1.0"),
                        help="waypoint spacing of built-in trajectories, cm (env CONCORD_SPACING; default %(default)s)")
    add_bus_arguments(parser)
    return parser


def waypoints_from_args(args: argparse.Namespace) -> np.ndarray:
    if args.trajectory:
        return resolve_trajectory(args.trajectory, args.robot_length, args.spacing)
    source = "--target"
    if args.target is None:
        text = os.environ.get("CONCORD_TARGET", "-1.5,3.5,0")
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
        for name in ("gain", "gamma", "robot_length", "spacing"):
            if not (math.isfinite(getattr(args, name)) and getattr(args, name) > 0):
                raise WaypointError(f"{parser.origin('--' + name.replace('_', '-'))}: must be a finite number > 0")
        waypoints = waypoints_from_args(args)
    except WaypointError as exc:
        print(f"tip_leader: error: {exc}", file=sys.stderr)
        return 2
    log = setup_logging("leader")
    stop = StopFlag()
    try:
        bus = Bus.from_args(args, name="leader")
    except ValueError as exc:
        print(f"tip_leader: error: {exc}", file=sys.stderr)
        return 2
    install_delay_hook(bus, "leader")
    leader = Leader(bus, waypoints, args.gain, args.gamma, log, resume=args.resume)
    log.info("up: %d waypoint(s), K %g, gamma %g", len(waypoints), args.gain, args.gamma)
    try:
        leader.run(stop)
    finally:
        leader.rejects.flush()
        emit_stats({"process": "leader", "terms": leader.terms_sent, "rejected": leader.rejects.total,
                    "rejected_by_reason": leader.rejects.by_reason,
                    "waypoints_reached": leader.switcher.reached})
        bus.close()
    return 0


