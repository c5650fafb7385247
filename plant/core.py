"""The plant's protocol as a sans-IO state machine: the robot's true state, its sensors, and the clock
(docs/design.md, "Plant").

It integrates the commands ``(v_i, omega_i)`` it hears on ``seg/*/cmd`` and
plays every segment's sensor (``seg/<i>/sense``: ``p_i`` and ``rel_i``) and the
tip localisation sensor (``tip``).  A hardware bridge could take its place.

Start: it waits until every slot 1..N is held by an agent's token, the leader
is up and (with ``wait_recorder``) a recorder records, or ``start_timeout`` s;
then it runs with those present, holding the others still.
lockstep: one bus round per integrator evaluation; the round closes when every
live agent's command is in (a token that vanishes drops its agent; an agent
silent for ``cmd_timeout`` s is held still from that round until its commands
come back).  The round that completes a step starts the next at once.
realtime: a fixed period (the core's timer), a zero-order hold of each
segment's newest command, and commands older than ``stale`` s count as zero.
Dead or silent segments are held still, and so is the whole robot while the
leader is gone, and after its token is back until the live end's command
holds its term (the token can reach the plant before the end segment, and
before the leader hears the tip).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from bus_config import defaults as D
from bus_config.node.core import CoreBase, Outputs, Publish, Serve, Subscribe, Watch
from bus_config.node.guards import RejectCounter
from bus_config.node.text import brief_list
from bus_config.wire import codec
from bus_config.wire.codec import BadMessage, decode_claim, encode_claim_reply
from bus_config.wire.keys import Keys
from plant import rows
from plant.claims import ClaimBook
from plant.goal import GoalWatch
from plant.integrators import Stages, stages, step
from plant.kinematics import initial_state, null_turn, relative_rotations, tip_position
from plant.robot import Robot, ShapeWatch
from plant.tips import TipLog
from plant.topology import Links, chain_links, sensed_rotations

Vec = tuple[float, ...]  # three finite floats of a validated command
#: One rate of a segment's command as a plant holds it (``round_cmds``, ``latest_cmds``), as its ``_rates`` makes
#: it: a 3-vector (``v_i``, ``omega_i``) on the paper's plant, a float (``L_i'``, ``a_i'``) on the PCC plant.
Rate = Vec | float
VecCmds = dict[int, tuple[Vec, Vec]]  # the paper's plant's commands of a step: segment -> (v_i, omega_i)
ALONE = Links(0, 0, False)
ZERO: Vec = (0.0, 0.0, 0.0)


@dataclass
class PlantSettings:
    """What a plant run needs (the plant's flags; ``concord.config.RunConfig`` for a launched run)."""

    segments: int = D.SEGMENTS
    segment_length: float = D.SEGMENT_LENGTH
    init_bend: float = D.INIT_BEND
    dt: float = D.DT
    duration: float = D.DURATION
    integrator: str = D.INTEGRATOR
    mode: str = D.MODE
    rate: float = D.RATE
    time_scale: float = D.TIME_SCALE
    cmd_timeout: float = D.CMD_TIMEOUT
    stale: float = D.STALE
    start_timeout: float = D.START_TIMEOUT
    claim_hold: float = D.CLAIM_HOLD
    wait_recorder: bool = False
    bridge: bool = False
    robot: str = D.ROBOT
    lengths: tuple[float, ...] | None = None  # each arc's start length (a robot description's), else segment_length
    length_limits: tuple[tuple[float, float], ...] | None = None  # each chord's (L_min, L_max), cm
    bend_limit: float | None = None  # rad
    plant: str = D.PLANT  # kinematic: the paper's plant (PlantCore); pcc: two rates per arc (plant/pcc_core.py)
    realise: str = D.REALISE  # pcc: how every agent realises the law, said in every sense (the agents follow it)

    def robot_model(self) -> Robot:
        """The robot this plant is (plant/robot.py): its start lengths and limits."""
        lengths = self.lengths or tuple([self.segment_length] * self.segments)
        return Robot(tuple(lengths), self.length_limits, self.bend_limit)

    @property
    def step(self) -> float:
        """Simulated s per tick: ``dt``, or one period ``time_scale / rate`` in realtime."""
        return self.time_scale / self.rate if self.mode == "realtime" else self.dt

    @property
    def ticks(self) -> int:
        return round(self.duration / self.step)


def rates_array(n: int, cmds: dict[int, tuple[Vec, Vec]]) -> tuple[np.ndarray, np.ndarray]:
    """The (N, 3) rates ``v`` and ``omega`` of one round; a segment without a command holds still."""
    v, w = np.zeros((n, 3)), np.zeros((n, 3))
    if cmds:
        idx = np.array(list(cmds), dtype=np.intp) - 1
        v[idx] = [c[0] for c in cmds.values()]
        w[idx] = [c[1] for c in cmds.values()]
    return v, w


def period_lateness(now: float, due: float, period: float) -> tuple[bool, float]:
    """A realtime period due at ``due`` that ended at ``now``: whether it is a deadline miss (more than half a
    period late), and the time the schedule goes on from (``now`` once past a whole period: no backlog is
    caught up)."""
    late = now - due
    return late > 0.5 * period, now if late > period else due


def latency_percentiles(seconds: list[float], name: str = "tick") -> dict[str, float | None]:
    """p50 and p99 of ``seconds``, in ms, as ``<name>_p50_ms`` and ``<name>_p99_ms``."""
    if not seconds:
        return {f"{name}_p50_ms": None, f"{name}_p99_ms": None}
    ms = np.array(seconds) * 1e3
    return {f"{name}_p50_ms": float(np.percentile(ms, 50)), f"{name}_p99_ms": float(np.percentile(ms, 99))}


class PlantCore(CoreBase):
    """The plant: true state, sensors, the lockstep barrier or the realtime period (see the module docstring)."""

    #: the plant's kind, in every sense: agents follow it (the paper's plant takes ``(v, omega)``; None leaves it
    #: out of the senses, as a plant did before the field existed)
    PCC: bool | None = False

    def __init__(self, settings: PlantSettings, *, log: logging.Logger | None = None,
                 no_agents_hint: str = "is every process on this bus?") -> None:
        s = self.s = settings
        self.log = log or logging.getLogger("plant")
        self.no_agents_hint = no_agents_hint
        self.realtime = s.mode == "realtime"
        self.realise_said = s.realise if self.PCC else None  # the run's realisation, in every sense of a PCC plant
        n = self.n = s.segments
        self.dt = s.step
        self.ticks = s.ticks
        self.keys = k = Keys(s.robot)
        self.k_cmd_all, self.k_control, self.k_event, self.k_tip = k.seg_all("cmd"), k.control(), k.event(), k.tip()
        self.k_alive_all, self.k_leader, self.k_recorder = k.seg_all("alive"), k.leader_alive(), k.recorder_alive()
        self.k_sense = [k.sense(i) for i in range(1, n + 1)]
        self.cmd_index = {k.cmd(i): i for i in range(1, n + 1)}  # the keys a command of 1..N comes on
        self.p, self.R = initial_state(n, np.array(s.lengths) if s.lengths else s.segment_length, s.init_bend)
        self.shape = ShapeWatch(s.robot_model(), history=False)  # the extremes reached and the limits broken
        self.progress_at = 0.0
        # sense to command: from a round's senses (lockstep) or a tick's (realtime) to each command of it
        self.sense_to_cmd: list[float] = []
        self.round_opened = 0.0
        self.sense_times: dict[int, float] = {}  # realtime: the publication time of each recent tick
        self.rejects = RejectCounter(self.log, name="plant rejected")
        self.goal = GoalWatch(self.rejects)  # the leader's announced waypoints: for the log and the result only
        self.claims = ClaimBook(n, s.claim_hold)
        self.live: set[int] = set()
        self.leader_alive = False  # its token
        self.leader_token_tick: int | None = None  # the tick its token came back in, while no term has come
        self.tip_bytes = b""  # the newest tip: sent again while a returned leader's term has not come
        self.tip_resend_at = 0.0
        self.tip_resends = 0
        self.end_named = 0  # the live end the newest senses named, whose command holds the leader's term
        self.recorder_alive = not s.wait_recorder  # True: nobody to wait for
        self.silent: set[int] = set()
        self.phase = "waiting"  # then "running", then "done"
        self.status = "ok"
        self.alone_since: float | None = None  # when the last live agent went, while none is live
        self.stopped = False  # a control "stop": end at once
        self.stops_after = 0  # stops asked once the run ends already (counted, not recorded)
        self.stop_asked = False  # a signal: end after this step
        self.tick = 0
        self.stage = 0
        self.tips = TipLog()  # no list per tick: nothing left behind for the cycle collector (plant/tips.py)
        self.deadline_misses = 0
        self.late_ticks: list[tuple[float, float]] = []  # (due, begun) of the first D.LATE_NOTED misses
        self.worst_late = 0.0  # s: the most any missed tick began late
        self.tick_seconds: list[float] = []  # lockstep: the time of each tick's bus rounds
        self.stale_rounds = 0  # ticks in which some live segment was held still as silent
        self.start_missing: list[int] = []
        self.leader_at_start = True
        self.start_detail: dict | None = None  # the run's set-up, once tick 0 is near
        self.t_start: float | None = None  # when tick 0 was near (None: the run never started)
        self.t_end: float | None = None
        self._links_key: frozenset[int] | None = None
        self._links: dict[int, Links] = {}
        # the start wait
        self.start_by = self.report_at = self.waited_from = 0.0
        self.hinted = False  # the start's hint that nobody is on this bus, said once
        # lockstep rounds
        # Euler on float rows for short chains: lockstep's steps (rk4 is numpy's), and every realtime step
        self.on_rows = n <= D.ROWS_MAX and (s.integrator == "euler" or s.mode == "realtime")
        self.state: tuple[Any, Any] = (self.p, self.R)
        self.expected: set[int] = set()
        self.round_cmds: dict[int, tuple[Rate, Rate]] = {}
        self.turns: dict[int, Vec] = {}  # the step's null-space turns (shape continuity), from its stage-0 commands
        self.round_open = False
        self.deadline = self.last_poll = self.tick_started = 0.0
        self.held_this_tick = False
        self.stepper: Stages | None = None
        self.tip_now: list[float] = []
        # realtime
        self.latest_cmds: dict[int, tuple[Rate, Rate, float]] = {}
        self.latest_turns: dict[int, Vec] = {}
        self.cmd_ticks: dict[int, int] = {}  # the tick of each segment's newest command
        self.period = 1.0 / s.rate
        self.stale = D.realtime_stale(s.stale, s.rate)
        self.max_cmd_lag = D.periods_in(self.stale, s.rate)  # a command more ticks old answers a sense long gone
        self.next_t = 0.0

    # ------------------------------------------------------------------ declarations and events

    def start(self, now: float) -> Outputs:
        self.start_by, self.waited_from = now + self.s.start_timeout, now
        self.report_at = now + D.START_REPORT_EVERY
        self.timer = min(self.start_by, self.report_at)
        return [Subscribe(self.k_cmd_all, keep=D.CMD_KEEP_PER_SEGMENT * self.n), Subscribe(self.k_control),
                Subscribe(self.k_event), Watch(self.k_alive_all), Serve(self.keys.claim()), Watch(self.k_leader),
                Watch(self.k_recorder)]

    def _event(self, kind: str, segment: int = 0, detail: str | Mapping[str, Any] = "") -> Publish:
        return Publish(self.k_event, codec.encode_event(kind, "plant", tick=self.tick, sim_time=self.tick * self.dt,
                                                        segment=segment, detail=detail))

    # ------------------------------------------------------------------ inputs

    def on_liveliness(self, key: str, alive: bool, now: float) -> Outputs:
        if key == self.k_leader:
            outs: Outputs = []
            if alive != self.leader_alive and self.tips:
                if alive:
                    self.leader_token_tick = self.tick
                    self.log.info("the leader's token is back; the robot stays still until the live end's command "
                                  "holds its term")
                    outs += self._resend_tip(now)  # it may have subscribed after this round's tip went out
                else:
                    outs.append(self._event("leader_lost", 0, {"detected_by": "liveliness"}))
                    self.log.warning("the leader is gone; holding the robot still until it is back")
            self.leader_alive = alive
            if not alive:
                self.leader_token_tick = None
            return outs + self._progress(now)
        if key == self.k_recorder:
            self.recorder_alive = self.recorder_alive or alive  # only the start waits for it
            outs = []
            if alive and self.start_detail is not None:  # a recorder that joined after the start: tell it the set-up
                outs.append(self._event("start", detail={**self.start_detail, "repeated": True}))
            return outs + self._progress(now)
        try:
            i = int(key.split("/")[-2])
        except (ValueError, IndexError):
            return []
        self.claims.token(i, alive)
        if not 1 <= i <= self.n:
            if alive:  # an agent started with an index this robot does not have: say so, once per index
                self.rejects.reject("index", f"an agent holds seg/{i}/alive, but this robot has {self.n} segments; "
                                             "it gets no sense", now)
            return []
        outs = []
        if alive and i not in self.live:
            self.live.add(i)
            self.alone_since = None
            self.silent.discard(i)
            outs.append(self._event("join", i))
            if self.tips:  # after the start: a return (a restarted agent, or one that came late)
                self.log.info("segment %d joined (liveliness token); it takes part from the next round", i)
        elif not alive and i in self.live:
            self.live.discard(i)
            if not self.live:
                self.alone_since = now
            self.silent.discard(i)
            self.round_cmds.pop(i, None)
            self.latest_cmds.pop(i, None)
            outs.append(self._event("death", i, {"detected_by": "liveliness"}))
            self.log.warning("segment %d died (liveliness token gone); holding it still", i)
        return outs + self._progress(now)

    def on_query(self, key: str, payload: bytes | None, now: float) -> tuple[bytes | None, Outputs]:
        """A claim (``--index auto``): reserve a free slot for the claimer."""
        try:
            claimer = decode_claim(payload)
        except BadMessage as exc:
            self.rejects.reject(exc.reason, f"claim query: {exc}", now)
            return None, []
        slot = self.claims.claim(claimer, now)
        outs: Outputs = []
        if slot is None:
            self.log.debug("claim by %s: no free slot", claimer)  # it asks again every second or so
        else:
            self.log.info("claim by %s: slot %d%s", claimer, slot.index, " (end)" if slot.is_end else "")
            outs.append(self._event("claim", slot.index, {"claimer": claimer, "is_end": slot.is_end}))
        return encode_claim_reply(claimer, slot, self.claims.hold), outs

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        try:
            if key == self.k_control:
                return self._on_control(codec.decode("control", payload), now)
            if key == self.k_event:
                self._on_event(codec.decode("event", payload), now)
                return []
            i = self.cmd_index.get(key)
            if i is None:  # no key of a command of 1..N: decode_key says what is wrong with it
                kind, i, msg = codec.decode_key(key, payload, max_index=self.n, robot=self.s.robot)
                if kind != "cmd":
                    raise BadMessage("key", f"{kind} on the plant's command subscription")
                assert i is not None  # a cmd key names its segment (keys.parse)
            else:
                msg = codec.decode("cmd", payload, index=i, max_index=self.n)
            (v, w), turn = self._rates(i, msg)
            if self.s.mode == "lockstep":
                if (msg.tick, msg.stage) != (self.tick, self.stage):
                    why = "future" if (msg.tick, msg.stage) > (self.tick, self.stage) else "stale"
                    raise BadMessage(why, f"cmd {i}: round {msg.tick}/{msg.stage}, now {self.tick}/{self.stage}")
                if i in self.round_cmds:
                    raise BadMessage("duplicate", f"cmd {i} repeated (two agents started with index {i}?)")
                self.round_cmds[i] = (v, w)
                back = self._leader_answered(i, msg)
                self.sense_to_cmd.append(now - self.round_opened)
                if turn and msg.stage == 0:
                    self.turns[i] = turn
                if self.round_open and not (self.expected & self.live) - self.round_cmds.keys():
                    return back + self._close_round(now)
                return back
            # realtime: an agent answers the sense of a tick: never a later one, and in order
            if msg.tick > self.tick:
                raise BadMessage("future", f"cmd {i}: tick {msg.tick}, now {self.tick}")
            if msg.tick <= self.cmd_ticks.get(i, -1):
                raise BadMessage("stale", f"cmd {i}: tick {msg.tick} not after {self.cmd_ticks[i]}")
            if self.tick - msg.tick > self.max_cmd_lag:  # an agent working off a backlog (after a freeze)
                raise BadMessage("stale", f"cmd {i}: tick {msg.tick} is {self.tick - msg.tick} ticks old")
            self.cmd_ticks[i] = msg.tick
            back = self._leader_answered(i, msg)
            self.latest_cmds[i] = (v, w, now)
            sent = self.sense_times.get(msg.tick)
            if sent is not None:
                self.sense_to_cmd.append(now - sent)
            if turn:
                self.latest_turns[i] = turn
            else:
                self.latest_turns.pop(i, None)
            return back
        except BadMessage as exc:
            self.rejects.reject(exc.reason, str(exc), now)
        return []

    def _on_event(self, msg: Any, now: float) -> None:
        """An event on the bus: the leader's waypoints tell the plant what its log and result measure against
        (one log line per announcement of a new list; a refused part is counted in ``rejects``)."""
        if self.goal.on_event(msg, now):
            self.log.info("goal: %d waypoint(s), the last (%s) cm, gamma %s cm (the leader's waypoints event)",
                          len(self.goal.waypoints or []), ", ".join(f"{c:g}" for c in self.goal.final or []),
                          "?" if self.goal.gamma is None else f"{self.goal.gamma:g}")

    def _note_tick(self, now: float) -> None:
        """A tick's senses go out now: keep the time (realtime latency) and, every few seconds, log progress."""
        if self.s.mode == "realtime":
            self.sense_times[self.tick] = now
            self.sense_times.pop(self.tick - self.max_cmd_lag - 1, None)
        if now >= self.progress_at:
            self.progress_at = now + D.PLANT_PROGRESS_EVERY
            if self.tips:
                self.log.info("%s", self.progress_line(self.tips[-1]))

    def progress_line(self, tip: list[float]) -> str:
        """``tick 120 of 4000, sim 1.20 s, |E| 0.312 cm to the last waypoint, not within gamma``."""
        error, inside = self.goal.error(tip), self.goal.converged(tip)
        where = ("no goal heard yet" if error is None else
                 f"|E| {error:.3g} cm to the last waypoint, " + ("within gamma" if inside else "not within gamma"))
        return f"tick {self.tick} of {self.ticks}, sim {self.tick * self.dt:.2f} s, {where}"

    def _on_control(self, msg: Any, now: float) -> Outputs:
        """A control message: ``stop`` ends the run at once, logged and recorded with the sender it names
        (anyone on the open bus may send one; on the secure bus only the operator may)."""
        name = codec.sender_name(msg.sender)
        sender = name or "an unnamed sender"
        if msg.command != "stop":
            raise BadMessage("command", f"control command {msg.command[:40]!r} from {sender[:40]}: only stop is known")
        if self.stopped:  # a stop after the first: the run ends already (a flood adds no event, and one line)
            if not self.stops_after:
                self.log.warning("stop asked again over the bus by %s; the run ends already (further ones are "
                                 "counted, not logged)", sender)
            self.stops_after += 1
            return []
        self.log.warning("stop asked over the bus by %s at tick %d; ending the run", sender, self.tick)
        self.stopped = True
        return [self._event("control", 0, {"command": "stop", "sender": name}),
                *self._progress(now)]

    @property
    def leader_in_loop(self) -> bool:
        """The leader's term moves the robot: its token is up and, if it came back during the run, the live end's
        command has held its term since (before the start the first round waits for the term anyway)."""
        return self.leader_alive and self.leader_token_tick is None

    def _leader_answered(self, i: int, msg: Any) -> Outputs:
        """Segment i's accepted command ``msg``: if it holds the leader's term, i is the live end, and the leader's
        token came back since the robot was held for it, the leader is in the loop again and this round moves
        (``leader_back``).  Only a stage-0 command resumes: an RK4 step moves whole or not at all."""
        if (not msg.with_term or self.leader_token_tick is None or i != self.end_named or not self.leader_alive
                or msg.stage != 0):
            return []
        token_tick, self.leader_token_tick = self.leader_token_tick, None
        self.log.info("the leader is back: its term is in segment %d's command of tick %d", i, self.tick)
        return [self._event("leader_back", 0, {"detected_by": "term", "token_tick": token_tick})]

    def _resend_tip(self, now: float) -> Outputs:
        """Lockstep, a returned leader whose term has not come: the open round's tip again, every
        ``RESEND_AFTER`` s (its subscription can reach the plant after its token; it ignores a tip it answered)."""
        if self.s.mode != "lockstep" or not self.round_open or not self.tip_bytes:
            return []
        self.tip_resend_at = now + D.RESEND_AFTER
        self.timer = min(self.timer, self.tip_resend_at) if self.timer is not None else self.tip_resend_at
        self.tip_resends += 1
        return [Publish(self.k_tip, self.tip_bytes)]

    def _rates(self, i: int, msg: Any) -> tuple[tuple[Rate, Rate], Vec]:
        """What a validated command asks of segment i: ``(v_i, omega_i)`` and its null-space turn (or none)."""
        v, w = tuple(msg.v), tuple(msg.omega)  # finite, 3 each (validated); arrays once per round
        turn = tuple(msg.null_omega)  # none, or 3 finite values (validated)
        if max(map(abs, v + w + turn)) > D.MAX_CMD_RATE:
            raise BadMessage("range", f"cmd {i}: rate beyond {D.MAX_CMD_RATE:g}")
        return (v, w), turn

    def start_settings(self) -> dict:
        """The run's set-up, as the ``start`` event tells it."""
        s = self.s
        return {"segments": s.segments, "mode": s.mode, "ticks": self.ticks, "dt": self.dt,
                "integrator": s.integrator if s.mode == "lockstep" else "euler",
                "segment_length": s.segment_length, "init_bend": s.init_bend,
                **({"lengths": list(s.lengths)} if s.lengths else {})}  # a robot description's, which start the arcs

    def on_timer(self, now: float) -> Outputs:
        if self.phase == "waiting":
            if now >= self.report_at:
                self.report_at = now + D.START_REPORT_EVERY
                self.log.info("%s", self.waiting_line(now - self.waited_from, now))
                if not (self.live or self.leader_alive or self.hinted) and now - self.waited_from >= D.NO_SENSE_WARNING:
                    self.hinted = True  # nobody at all: the bus is likely not one (the agents warn at this time too)
                    self.log.warning("no agent and no leader in %.0fs; %s", now - self.waited_from,
                                     self.no_agents_hint)
            self.timer = min(self.start_by, self.report_at)
            return self._progress(now)
        if self.phase != "running":
            return []
        if self.s.mode == "realtime":
            return self._realtime_tick(now) if now >= self.next_t else []
        if not self.round_open:
            return []
        if now - self.last_poll > D.SELF_PAUSE:  # this process was stopped or not scheduled: not the agents' silence
            self.deadline += now - self.last_poll
        self.last_poll = now
        outs = self._resend_tip(now) if self.leader_token_tick is not None and now >= self.tip_resend_at else []
        if now < self.deadline:
            self.timer = min(self.deadline, now + D.POLL)
            if outs:
                self.timer = min(self.timer, self.tip_resend_at)
            return outs
        return outs + self._time_out(now)

    def on_stop(self, now: float) -> Outputs:
        self.stop_asked = True
        return self._progress(now)

    # ------------------------------------------------------------------ the start

    def missing(self) -> list[int]:
        """Slots 1..N that no agent's liveliness token holds right now."""
        return sorted(set(range(1, self.n + 1)) - self.live)

    def waiting_line(self, waited: float, now: float) -> str:
        """What the start still waits for: ``waiting 5s for segments [...] (...), the leader, the recorder``."""
        missing = self.missing()
        reserved = self.claims.snapshot(now)["reserved"]
        what = [f"{len(missing)} of {self.n} segments {brief_list(missing)}"
                + (f" ({sorted(reserved)} claimed, token pending)" if reserved else "")] if missing else []
        what += [] if self.leader_alive else ["the leader"]
        if not self.recorder_alive:  # concord up's recorder declares its token once it has heard every process
            what.append("the recorder" + (" (which waits for them too)" if what else ""))
        return f"waiting {waited:.0f}s for {', '.join(what) or 'nothing'}"

    def _progress(self, now: float) -> Outputs:
        """Whatever an input lets happen now: the start, a round that closes, the end."""
        if self.phase == "waiting":
            everyone = len(self.live) == self.n and self.leader_alive and self.recorder_alive
            if everyone or now >= self.start_by or self.stop_asked:
                return self._begin(now)
            return []
        if self.phase == "running" and self.s.mode == "lockstep" and self.round_open:
            waiting = (self.expected & self.live) - self.round_cmds.keys()
            # Every live agent silent, or none live at all: the clock waits for one to answer or to join (up
            # to the timeout), so that sim time does not run out while nobody controls the robot and nobody
            # could rejoin (and a round that closed at once would open the next one, and so on, at once).
            idle = not self.expected and not self.round_cmds and (bool(self.live & self.silent) or not self.live)
            if not (waiting or idle) or self.stopped or (idle and self.stop_asked):  # nobody to wait for
                return self._close_round(now)
        return []

    def _begin(self, now: float) -> Outputs:
        """Leave the start wait: no run with nobody to control the robot, else tick 0."""
        outs: Outputs = []
        stopping = self.stop_asked
        self.start_missing = [] if stopping else self.missing()
        self.leader_at_start = self.leader_alive or stopping
        if not self.live and not stopping:
            self.status = "no_agents"
            self.log.error("no segment agent joined within %g s; %s", self.s.start_timeout, self.no_agents_hint)
            return self._end(now, outs, final=False)
        if (self.start_missing or not self.leader_alive) and not stopping:
            self.log.warning("starting without segments %s%s", self.start_missing,
                             "" if self.leader_alive else " and the leader")
            outs.append(self._event("start_incomplete", detail={
                "missing": self.start_missing, "leader": self.leader_alive,
                "claimed": sorted(self.claims.snapshot(now)["reserved"])}))
        s = self.s
        self.start_detail = self.start_settings()
        outs.append(self._event("start", detail=self.start_detail))
        if not stopping:
            self.log.info("start: %d segments, %s, %d ticks of %g s", s.segments, s.mode, self.ticks, self.dt)
        self.phase = "running"
        self.t_start = now
        if s.mode == "realtime":
            if self.stale > s.stale:
                self.log.info("--stale %g s is shorter than this rate allows; commands count as stale after %g s",
                              s.stale, self.stale)
            self.next_t = now
        if self.on_rows:
            self.state = (self.p.tolist(), self.R.reshape(self.n, 9).tolist())
        if s.mode == "realtime":
            return outs + self._realtime_publish(now)
        return outs + self._begin_tick(now)

    def _end(self, now: float, outs: Outputs, final: bool = True) -> Outputs:
        """The run is over: (lockstep) the last configuration for the record, then ``run_end``."""
        if self.phase == "running":
            self.p, self.R = self.configuration()
            if self.s.mode == "lockstep":
                self.stage = 0
                if final:
                    outs += self._publish(self.p, self.R, 0, self.live - self.silent, final=True)
        return self._finish(now, outs)

    def _finish(self, now: float, outs: Outputs) -> Outputs:
        """The end of every run: its status, a last log line of how it ended, ``run_end``."""
        if self.status == "ok" and (self.stopped or self.stop_asked):
            self.status = "stopped"
        self.t_end = now
        self.phase = "done"
        self.done = True
        self.timer = None
        self.round_open = False
        if self.tips:  # tick 0 was reached: the run has end figures
            end = self.goal.result(self.tips[-1] if self.tips else None)
            error = "unknown (no goal heard)" if end["final_error"] is None else f"{end['final_error']:.6g} cm"
            self.log.info("run end: status %s, %d ticks, final_error %s, converged %s%s", self.status, self.done_ticks,
                          error, end["converged"], "".join(f", {what}" for what in self.end_notes()))
        outs.append(self._event("run_end", detail={"status": self.status, "ticks": self.done_ticks}))
        return outs

    def end_notes(self) -> list[str]:
        """What else the run end's log line says, when there is any: the stale rounds and deadline misses (the closing
        figures have every count)."""
        notes = [f"{self.stale_rounds} stale round{'s' if self.stale_rounds != 1 else ''}"] if self.stale_rounds else []
        if self.deadline_misses:
            notes.append(f"{self.deadline_misses} deadline miss{'es' if self.deadline_misses != 1 else ''} (worst "
                         f"{self.worst_late * 1e3:.3g} ms late)")
        return notes

    def configuration(self) -> tuple[np.ndarray, np.ndarray]:
        """The robot's configuration now, ``(p_i, R_i)`` as arrays, whatever form it is stepped in (float rows,
        a lockstep stepper's arrays, or the realtime arrays)."""
        if self.on_rows:
            p_rows, r_rows = self.state
            return np.array(p_rows), np.array(r_rows).reshape(self.n, 3, 3)
        if self.s.mode == "lockstep" and self.phase == "running":
            return np.asarray(self.state[0]), np.asarray(self.state[1])
        return np.asarray(self.p), np.asarray(self.R)

    @property
    def done_ticks(self) -> int:
        return max(len(self.tips) - 1, 0)

    # ------------------------------------------------------------------ sensors

    def links(self, active: set[int]) -> dict[int, Links]:
        """``chain_links`` of the active set, kept while the set stays the same."""
        key = frozenset(active)
        if self._links_key != key:
            self._links_key, self._links = key, chain_links(self.n, active, self.s.bridge)
        return self._links

    def _publish(self, p: np.ndarray, R: np.ndarray, stage: int, active: set[int], final: bool = False) -> Outputs:
        """The sensors of round (tick, stage), the tip first, from the state as arrays.

        ``final``: the run's last configuration, sensed for the record; the agents do not answer it.
        ``active`` segments sum over each other (``chain_links``); any other one (silent, dead) is
        sensed alone: a silent agent's answer marks it rejoined, and a dead one's sensor still
        reports its frozen chord to the recorder.
        """
        links = self.links(active)
        rel_rows = sensed_rotations(R, relative_rotations(R), links).reshape(self.n, 9).tolist()
        end = max(active) if active else self.n
        return self._play(tip_position(p, R).tolist(), end, R[end - 1], p.tolist(), rel_rows, links, stage, final)

    def _publish_rows(self, p_rows: list[list[float]], r_rows: list[list[float]], tip: list[float], stage: int,
                      active: set[int], final: bool = False) -> Outputs:
        """:meth:`_publish` from the state as float rows (:mod:`plant.rows`), its tip computed already."""
        links = self.links(active)
        end = max(active) if active else self.n
        return self._play(tip, end, r_rows[end - 1], p_rows, rows.sensed(r_rows, links), links, stage, final)

    def _play(self, tip: list[float], end: int, r_end: Any, p_rows: list[list[float]], rel_rows: list[list[float]],
              links: dict[int, Links], stage: int, final: bool) -> Outputs:
        """The tip (with the frame of the live end segment ``end``), then every segment's sense."""
        t = self.tick * self.dt
        tick = self.tick
        realtime = self.realtime
        self.tip_bytes, self.end_named = codec.encode_tip(tick, stage, t, tip, r_end, self.n, end, realtime), end
        outs: Outputs = [Publish(self.k_tip, self.tip_bytes)]
        encode, keys, pcc, realise = codec.encode_sense, self.k_sense, self.PCC, self.realise_said
        for i in range(1, self.n + 1):
            link = links.get(i, ALONE)
            outs.append(Publish(keys[i - 1], encode(tick, stage, i, t, p_rows[i - 1], rel_rows[i - 1], link.prev > 0,
                                                    link.next > 0, link.is_end, link.prev, link.next, realtime,
                                                    final, pcc, realise)))
        return outs

    def _rejoin(self, indices: set[int]) -> Outputs:
        """Silent segments whose commands came back take part again from the next round."""
        outs: Outputs = []
        for i in sorted(indices & self.silent):
            self.silent.discard(i)
            outs.append(self._event("rejoin", i, {"detected_by": "command"}))
            self.log.info("segment %d is back; it takes part from the next round", i)
        return outs

    # ------------------------------------------------------------------ lockstep

    def _begin_tick(self, now: float) -> Outputs:
        """Tick k: note the tip; unless the run ends here, open the first round of the step."""
        state = self.state
        self.tip_now = rows.tip(*state) if self.on_rows else tip_position(*state).tolist()
        self.tips.append(self.tip_now)
        outs = self._watch_rows(*state) if self.on_rows else self._watch(*state)
        if self.tick == self.ticks or self.stop_asked or self.stopped:
            return self._end(now, outs)
        self.tick_started = now
        self.held_this_tick = False
        self.turns = {}
        if self.on_rows:
            return outs + self._open_round(0, now, lambda active: self._publish_rows(*state, self.tip_now, 0, active))
        self.stepper = stages(self.s.integrator, *state, self.dt)
        p, R, stage = next(self.stepper)
        return outs + self._open_round(stage, now, lambda active: self._publish(p, R, stage, active))

    def _watch(self, p: np.ndarray, R: np.ndarray) -> Outputs:
        """This tick's shape against the robot's limits: an event for each limit a segment breaks."""
        return self._limit_events(self.shape.observe(p, R, self.tick))

    def _watch_rows(self, p_rows: list[list[float]], r_rows: list[list[float]]) -> Outputs:
        """:meth:`_watch` of the state as float rows."""
        return self._limit_events(self.shape.observe_rows(p_rows, r_rows, self.tick))

    def _limit_events(self, broken: list[tuple[int, str, float, float]]) -> Outputs:
        return [self._event("limit", seg, {"limit": what, "value": value, "bound": bound})
                for seg, what, value, bound in broken]

    def _open_round(self, stage: int, now: float, publish: Any) -> Outputs:
        """One bus round: play the sensors to the segments expected, then wait for their commands."""
        self.stage = stage
        self.round_cmds = {}
        self.expected = self.live - self.silent
        self.round_open = True
        if stage == 0:
            self._note_tick(now)
        outs = publish(self.expected)
        self.round_opened = now
        self.last_poll = now
        self.tip_resend_at = now + D.RESEND_AFTER
        self.deadline = now + self.s.cmd_timeout
        self.timer = min(self.deadline, now + D.POLL)
        return outs + self._progress(now)

    def _time_out(self, now: float) -> Outputs:
        """No command from some live agents within ``cmd_timeout``: hold them still from this round."""
        waiting = (self.expected & self.live) - self.round_cmds.keys()
        outs: Outputs = []
        links = self.links(self.expected)
        for i in sorted(waiting - self.silent):
            # A neighbour silent too: i may only be waiting for its state (lockstep), so both go
            # still for this round, and i rejoins at the next one, which it plays without it.
            link = links.get(i, ALONE)
            also = [j for j in (link.prev, link.next) if j and j in waiting]
            # the live end's command waits for the leader's term too: a frozen or slow leader (whose token
            # stays until its lease lapses) shows first as this segment's silence
            term = link.is_end and self.leader_alive
            outs.append(self._event("stale", i, {"detected_by": "cmd timeout", "timeout_s": self.s.cmd_timeout,
                                                 **({"neighbours_silent": also} if also else {}),
                                                 **({"waits_for_term": True} if term else {})}))
            why = [f"neighbour {' and '.join(map(str, also))} silent too: it may be waiting for its state"] if also \
                else []
            why += ["the live end: it may be waiting for the leader's term"] if term else []
            self.log.warning("segment %d silent for %.2fs; holding it still%s", i, self.s.cmd_timeout,
                             f" ({'; '.join(why)})" if why else "")
        self.silent |= waiting
        if (not self.live and self.alone_since is not None and now - self.alone_since >= self.s.start_timeout
                and not self.stop_asked):
            # nobody has controlled the robot for as long as the start waits for them: the run is over, not
            # held for its remaining ticks at a timeout each (an hour at the defaults)
            self.status = "agents_gone"
            self.log.error("no segment agent live for %g s (start_timeout); the run ends", self.s.start_timeout)
            self.stop_asked = True  # the round closes at once and the run ends after it
        return outs + self._close_round(now)

    def _close_round(self, now: float) -> Outputs:
        """The round's commands are in (or timed out): the next stage's round, or the step and the next tick."""
        self.round_open = False
        held = self.expected & self.live  # an agent whose token vanished in the round is held still
        cmds = cast(VecCmds, {i: c for i, c in self.round_cmds.items() if i in held})  # this plant's _rates: vectors
        if self.stage == 0:
            self.turns = {i: w for i, w in self.turns.items() if i in held}
        self.held_this_tick |= bool(self.live & self.silent)  # a live segment held still (stale_rounds)
        outs = self._rejoin(set(self.round_cmds) - self.expected)
        if not self.leader_in_loop:
            cmds = {}  # no goal: hold still (consensus alone would move the tip by O(dt^2) per step)
            self.turns = {}
        if self.on_rows:
            stepped = self._euler_rows(cmds)
            finite = self._all_finite(stepped)
        else:
            assert self.stepper is not None
            try:
                p_s, R_s, stage = self.stepper.send(rates_array(self.n, cmds))
            except StopIteration as finished:
                stepped = finished.value
                finite = self._all_finite(stepped)
            else:
                return outs + self._open_round(stage, now, lambda active: self._publish(p_s, R_s, stage, active))
        if self.turns and finite:
            stepped = self._turned(stepped)
            finite = self._all_finite(stepped)
        self.tick_seconds.append(now - self.tick_started)
        self.stale_rounds += self.held_this_tick
        if finite:
            self.state = stepped
        else:
            self.rejects.reject("nonfinite", f"tick {self.tick}: integration gave a non-finite state; held", now)
        self.tick += 1
        return outs + self._begin_tick(now)

    def _all_finite(self, state: tuple[Any, Any]) -> bool:
        """Every chord and frame entry of ``state`` (rows or arrays, as the plant steps) is finite."""
        if self.on_rows:
            return rows.all_finite(state[0]) and rows.all_finite(state[1])
        return bool(np.all(np.isfinite(state[0])) and np.all(np.isfinite(state[1])))

    def _euler_rows(self, cmds: dict[int, tuple[Vec, Vec]]) -> tuple[list[list[float]], list[list[float]]]:
        """One Euler step of the state as float rows (:mod:`plant.rows`), a segment without a command held still;
        a step that turns a segment by 0.1 rad or more is numpy's."""
        n = self.n
        p_rows, r_rows = self.state
        v_rows = [cmds[i][0] if i in cmds else ZERO for i in range(1, n + 1)]
        w_rows = [cmds[i][1] if i in cmds else ZERO for i in range(1, n + 1)]
        stepped = rows.euler(p_rows, r_rows, self.dt, v_rows, w_rows)
        if stepped is None:
            p, R = step("euler", np.array(p_rows), np.array(r_rows).reshape(n, 3, 3), self.dt,
                        lambda *_: (np.array(v_rows), np.array(w_rows)))
            stepped = p.tolist(), R.reshape(n, 9).tolist()
        return stepped

    def _turned(self, state: tuple[Any, Any]) -> tuple[Any, Any]:
        """The step's null-space turns applied exactly (``plant.kinematics.null_turn``), on rows or arrays."""
        n = self.n
        if self.on_rows:
            turn_rows = [self.turns.get(i, ZERO) for i in range(1, n + 1)]
            turned = rows.null_turn(state[0], state[1], turn_rows, self.dt)
            if turned is not None:
                return turned
        turns = np.zeros((n, 3))
        for i, w in self.turns.items():
            turns[i - 1] = w
        if self.on_rows:  # a turn of 0.1 rad or more in one step: numpy's
            p, R = null_turn(np.array(state[0]), np.array(state[1]).reshape(n, 3, 3), turns, self.dt)
            return p.tolist(), R.reshape(n, 9).tolist()
        return null_turn(state[0], state[1], turns, self.dt)

    # ------------------------------------------------------------------ realtime

    def _realtime_publish(self, now: float) -> Outputs:
        """Tick k of a realtime run: note the tip, mark stale segments, play the sensors; the run may end here."""
        state: tuple[Any, Any] = self.state if self.on_rows else (self.p, self.R)  # rows or arrays, as on_rows says
        p, R = state
        tip = rows.tip(p, R) if self.on_rows else tip_position(p, R).tolist()
        self.tips.append(tip)
        self._note_tick(now)
        outs = (self._watch_rows(p, R) if self.on_rows else self._watch(p, R)) + self._mark_stale_realtime(now)
        last = self.tick == self.ticks
        active = self._active_realtime()
        outs += (self._publish_rows(p, R, tip, 0, active, final=last) if self.on_rows
                 else self._publish(p, R, 0, active, final=last))
        return self._after_realtime_publish(now, outs, last)

    def _active_realtime(self) -> set[int]:
        """The segments that move this realtime tick; a tick with some live segment held still counts stale
        (as in lockstep)."""
        if self.live & self.silent:
            self.stale_rounds += 1
        return self.live - self.silent

    def _after_realtime_publish(self, now: float, outs: Outputs, last: bool) -> Outputs:
        """The run ends after tick k's senses (its last tick, or a stop), or waits for the next period."""
        if last or self.stop_asked or self.stopped:
            return self._end(now, outs)
        self.next_t += self.period
        self.timer = self.next_t
        return outs

    def _note_lateness(self, now: float) -> None:
        due = self.next_t
        missed, self.next_t = period_lateness(now, due, self.period)
        self.deadline_misses += missed
        if missed:
            self.worst_late = max(self.worst_late, now - due)
            if len(self.late_ticks) < D.LATE_NOTED:
                self.late_ticks.append((due, now))

    def _realtime_tick(self, now: float) -> Outputs:
        """The period is over: step with each segment's newest fresh command (a zero-order hold), then tick k+1."""
        self._note_lateness(now)
        moving = self.live - self.silent if self.leader_in_loop else set()
        cmds = cast(VecCmds, {i: (v, w) for i, (v, w, t_recv) in self.latest_cmds.items()  # this plant's _rates
                              if i in moving and now - t_recv <= self.stale})
        self.turns = {i: t for i, t in self.latest_turns.items() if i in cmds}
        if self.on_rows:
            stepped = self._euler_rows(cmds)
            if self.turns:
                stepped = self._turned(stepped)
            if self._all_finite(stepped):
                self.state = stepped
        else:
            v, w = rates_array(self.n, cmds)
            arrays = step("euler", self.p, self.R, self.dt, lambda *_: (v, w))
            if self.turns:
                arrays = self._turned(arrays)
            if self._all_finite(arrays):
                self.p, self.R = arrays
        self.tick += 1
        return self._realtime_publish(now)

    def _mark_stale_realtime(self, now: float) -> Outputs:
        """Realtime staleness: a live agent whose newest command is older than ``stale`` s is silent."""
        if self.tick * self.dt < 2 * self.stale * self.s.time_scale:
            return []  # the first commands are still on their way
        outs: Outputs = []
        for i in sorted(self.live):
            cmd = self.latest_cmds.get(i)
            fresh = cmd is not None and now - cmd[2] <= self.stale
            if not fresh and i not in self.silent:
                self.silent.add(i)
                outs.append(self._event("stale", i, {"detected_by": "command age", "stale_s": self.stale}))
                self.log.warning("segment %d: no command for %.2fs; holding it still", i, self.stale)
            elif fresh and i in self.silent:
                outs += self._rejoin({i})
        return outs

    # ------------------------------------------------------------------ the result

    def stats(self) -> dict:
        start, end = self.t_start, self.t_end  # a run that never started took no wall time
        wall = end - start if start is not None and end is not None else 0.0
        done = self.done_ticks
        return {
            "process": "plant", "status": self.status, "ticks": done, "wall": wall,
            "ticks_per_s": done / wall if wall > 0 else None,
            "achieved_rate_hz": done / wall if wall > 0 else None,
            "deadline_misses": self.deadline_misses, "stale_rounds": self.stale_rounds,
            "worst_miss_ms": self.worst_late * 1e3 if self.deadline_misses else None,
            "rejected": self.rejects.total, "rejected_by_reason": self.rejects.by_reason,
            "dt": self.dt, "start_missing": self.start_missing, "start_without_leader": not self.leader_at_start,
            "tip_resends": self.tip_resends, "stops_after": self.stops_after,
            **latency_percentiles(self.tick_seconds), **latency_percentiles(self.sense_to_cmd, "sense_to_cmd"),
            **self.shape.summary(),
        }

    def result(self) -> dict:
        """The run's figures, every tick's tip and the state (``plant_result.json``; the last one, or where a
        run that failed stopped)."""
        p, R = self.configuration()
        return {**self.stats(), **self.goal.result(self.tips[-1] if self.tips else None), "tips": self.tips.tolist(),
                "p": p.tolist(), "R": R.tolist()}
