"""The tip leader's protocol as a sans-IO state machine: eq. 5-9 on the tip sensor (docs/design.md, "Leader").

It hears ``tip`` and ``target``, publishes the end segment's term on
``leader/term`` and waypoint switches on ``event``, and holds the liveliness
token ``leader/alive``.  It is the only node that knows the target.
Switching (eq. 7-9) happens on stage-0 samples only, so an RK4 plant's
intermediate evaluations never move the target.
"""

from __future__ import annotations

import json
import logging
import math
from typing import Any

import numpy as np

from bus_config import defaults as D
from bus_config.node.core import CoreBase, Outputs, Publish, Subscribe, Token, Watch
from bus_config.node.guards import RejectCounter, TickGuard
from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from bus_config.wire.keys import Keys
from tip_leader.law import Switcher, error_norm_floats, leader_term_floats, tip_error_floats
from tip_leader.trajectories import WaypointError, validate_waypoints


def resume_nearest(switcher: Switcher, tip: np.ndarray) -> Switcher:
    """A restarted leader takes up the waypoint nearest the tip (the ones before it count as reached)."""
    nearest = int(np.argmin(np.linalg.norm(switcher.waypoints - tip, axis=1)))
    return Switcher(switcher.waypoints, switcher.gamma, active=nearest, reached=nearest)


class LeaderCore(CoreBase):
    """Switching state and term re-sends around the pure eq. 5-9 functions."""

    def __init__(self, waypoints: np.ndarray, gain: float, gamma: float, *, robot: str = D.ROBOT,
                 resume: bool = False, robot_length: float = D.SEGMENTS * D.SEGMENT_LENGTH,
                 mode: str = D.MODE, log: logging.Logger | None = None) -> None:
        self.max_gamma = D.MAX_GAMMA_FRACTION * robot_length  # a target's gamma may be no larger
        self.log = log or logging.getLogger("leader")
        self.resume = resume
        self.realtime = mode == "realtime"  # the run's mode: as given (--mode) until a tip tells the plant's
        self.keys = Keys(robot)
        self.k_tip, self.k_target, self.k_term = self.keys.tip(), self.keys.target(), self.keys.term()
        self.k_event, self.k_recorder = self.keys.event(), self.keys.recorder_alive()
        self.gain = gain
        self.switcher = Switcher(waypoints, gamma)
        self.rejects = RejectCounter(self.log, name="leader rejected")
        self.guard = TickGuard.for_node()
        self.last_term: bytes | None = None
        self.last_sent = 0.0
        self.resends = 0
        self.terms_sent = 0
        self.duplicates = 0  # tips seen already (re-deliveries, the plant's resends)
        self.announced = False  # the waypoint list goes out as an event with the first tip
        self.last_tick, self.last_time = 0, 0.0
        self.stages_seen = 1  # the most stages of a tick heard: 4 with rk4
        self.first_tick: int | None = None  # the run's first tick this leader heard (it may start mid-run)
        self.step_checked = False
        self.quiet_by = 0.0  # when to say that no tip came (0: said, or a tip came)

    def _check_step(self, step: float) -> None:
        """The plant's step, read off its first tips: with it, ``K dt`` at or beyond the integrator's bound makes
        the error grow (eq. 6 in discrete time, ``E_{k+1} = (1 - K dt) E_k`` with Euler); ``concord`` refuses such
        a gain before a run, a leader started by hand warns once it knows the step."""
        integrator = "rk4" if self.stages_seen > 1 else "euler"
        bound = D.STABLE_STEP[integrator]
        if self.gain * step >= bound:
            self.log.warning("gain K = %g 1/s with the plant's step %g s: K dt = %.3g, at or beyond %g, where %s lets "
                             "the error grow; give a gain below %.4g 1/s", self.gain, step, self.gain * step, bound,
                             integrator, bound / step)

    def start(self, now: float) -> Outputs:
        self.quiet_by = self.timer = now + D.NO_SENSE_WARNING
        # the newest tip only (a leader fallen behind a realtime plant answers its newest tip, not a backlog)
        return [Subscribe(self.k_tip, keep=1), Subscribe(self.k_target), Watch(self.k_recorder),
                Token(self.keys.leader_alive())]

    def _event(self, kind: str, tick: int, sim_time: float, detail: dict) -> Publish:
        return Publish(self.k_event, codec.encode_event(kind, "leader", tick=tick, sim_time=sim_time, detail=detail))

    def _announce_waypoints(self, tick: int, sim_time: float, repeated: bool = False) -> Outputs:
        """Event ``waypoints``: the list being tracked, ``{"waypoints": [[x, y, z], ...], "gain", "gamma"}``.

        A list whose detail would pass ``MAX_STRING`` characters goes out in parts; each part's ``start`` is its
        first index.
        ``repeated``: the same list again, for a recorder that came after it (``"repeated": true``).
        """
        sw = self.switcher
        pts = sw.waypoints.tolist()
        step = len(pts)
        while True:
            parts = [pts[k : k + step] for k in range(0, len(pts), step)]
            details = [{"waypoints": part, "start": k * step, "total": len(pts), "gain": self.gain, "gamma": sw.gamma,
                        **({"repeated": True} if repeated else {})} for k, part in enumerate(parts)]
            if step == 1 or all(len(json.dumps(d, separators=(",", ":"))) <= D.MAX_STRING for d in details):
                break
            step = max(1, step // 2)
        self.announced = True
        return [self._event("waypoints", tick, sim_time, detail) for detail in details]

    def _follow_mode(self, realtime: bool, tick: int, sim_time: float) -> Outputs:
        """The plant is the clock: take its timing mode from its tips (a leader started by hand with the wrong
        ``--mode`` would send its terms with the other mode's congestion control)."""
        if realtime == self.realtime:
            return []
        mode = "realtime" if realtime else "lockstep"
        self.log.warning("the plant runs %s; the leader follows it", mode)
        self.realtime = realtime
        return [self._event("mode", tick, sim_time, {"mode": mode})]

    # ------------------------------------------------------------------ inputs

    def on_liveliness(self, key: str, alive: bool, now: float) -> Outputs:
        if key == self.k_recorder and alive and self.announced:
            # a recorder that came after the announcement: tell it K, gamma and the waypoints
            return self._announce_waypoints(self.last_tick, self.last_time, repeated=True)
        return []

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        try:
            if key == self.k_tip:
                return self._on_tip(codec.decode("tip", payload), now)
            if key == self.k_target:
                return self._on_target(codec.decode("target", payload))
            raise BadMessage("key", f"nothing of the leader's arrives on {key[:80]}")
        except (BadMessage, WaypointError) as exc:
            reason = exc.reason if isinstance(exc, BadMessage) else "target"
            if reason == "duplicate":  # a re-delivery, or the plant's tip sent again: counted, not logged
                self.duplicates += 1
            else:
                self.rejects.reject(reason, str(exc), now)
            return []

    def _on_tip(self, msg: Any, now: float) -> Outputs:
        """The term of a tip; every check comes before anything of the leader changes, so that a tip it refuses
        (stale, a duplicate, a term no agent could take) leaves the genuine one of its tick to be answered."""
        tip, r_end = list(msg.tip), list(msg.r_end)  # plain floats (validated: 3 and 9, finite, bounded)
        new_run = (msg.tick, msg.stage) == (0, 0) and self.last_tick > 0  # a plant started a new run: start over
        sw = self.switcher
        sw = Switcher(sw.waypoints, sw.gamma) if new_run else Switcher(sw.waypoints, sw.gamma, sw.active, sw.reached)
        if self.resume:
            sw = resume_nearest(sw, np.array(tip))
        before = sw.reached
        switched = sw.update(tip) if msg.stage == 0 else False
        error = tip_error_floats(tip, sw.target_floats)
        u = leader_term_floats(r_end, error, self.gain)
        norm = error_norm_floats(error)
        if not (max(map(abs, u)) <= D.MAX_CMD_RATE and math.isfinite(norm)):  # no agent could take it
            raise BadMessage("range", f"tip {msg.tick}: the term {max(map(abs, u)):.3g} is beyond a command's limit "
                                      f"({D.MAX_CMD_RATE:g}); none sent")
        self.guard.check("plant", msg.tick, msg.stage, now)
        # taken: from here on the tip changes the leader
        outs: Outputs = self._follow_mode(msg.realtime, msg.tick, msg.sim_time)
        if new_run:
            self.announced = False
            self.log.info("a new run (tick 0 after tick %d): from the first waypoint again", self.last_tick)
        self.last_tick, self.last_time = msg.tick, msg.sim_time
        self.quiet_by = 0.0
        if new_run or self.first_tick is None:  # the step is checked again for each run
            self.first_tick, self.stages_seen, self.step_checked = msg.tick, 1, False
        self.stages_seen = max(self.stages_seen, msg.stage + 1)
        if not self.step_checked and msg.tick > self.first_tick + 1 and msg.stage == 0:  # a whole tick heard
            self.step_checked = True
            self._check_step(msg.sim_time / msg.tick)
        if not self.announced:
            outs += self._announce_waypoints(msg.tick, msg.sim_time)
        if self.resume:
            self.resume = False
            self.log.info("resumed at waypoint %d of %d", sw.active + 1, len(sw.waypoints))
        self.switcher = sw
        if sw.reached > before:
            outs.append(self._event("waypoint", msg.tick, msg.sim_time,
                                    {"reached": sw.reached - 1, "next": sw.active if switched else None,
                                     "of": len(sw.waypoints)}))
        end = msg.end_index or msg.segments  # the codec holds it to 1..segments
        self.last_term = codec.encode_term(msg.tick, msg.stage, end, u, sw.active, norm)
        outs.append(Publish(self.k_term, self.last_term))
        self.last_sent = now
        self.resends = 0
        self.terms_sent += 1
        self.timer = now + D.RESEND_AFTER
        return outs

    def _on_target(self, msg: Any) -> Outputs:
        points = validate_waypoints(np.array(msg.points, dtype=float).reshape(-1, 3), "target message")
        gamma = msg.gamma if msg.gamma > 0 else self.switcher.gamma
        if gamma > self.max_gamma:
            raise BadMessage("gamma", f"target.gamma {gamma:g} cm beyond {D.MAX_GAMMA_FRACTION:g} of the robot's "
                                      f"length ({self.max_gamma:g} cm)")
        self.switcher = Switcher(points, gamma)
        name = codec.sender_name(msg.sender)
        sender = name or "an unnamed sender"
        self.log.warning("new target over the bus from %s: %d waypoint(s), gamma %g", sender, len(points), gamma)
        return [self._event("target", self.last_tick, self.last_time,
                            {"waypoints": len(points), "gamma": gamma, "sender": name}),
                *self._announce_waypoints(self.last_tick, self.last_time)]

    def on_timer(self, now: float) -> Outputs:
        """No tip yet after ``NO_SENSE_WARNING`` s: say so, once; and a new end segment may have subscribed after
        the term went out: send it again."""
        if self.quiet_by and now >= self.quiet_by:
            self.quiet_by = 0.0
            self.log.warning("no tip from the plant within %g s (a plant waits for every agent and the leader before "
                             "its first tick; if none is up, check --connect and --profile)", D.NO_SENSE_WARNING)
        outs = self._resend_term(now)
        if self.quiet_by and (self.timer is None or self.quiet_by < self.timer):
            self.timer = self.quiet_by
        return outs

    def _resend_term(self, now: float) -> Outputs:
        """The last term again, every ``RESEND_AFTER`` s, at most ``LEADER_MAX_RESENDS`` times."""
        if self.last_term is None or self.resends >= D.LEADER_MAX_RESENDS:
            self.timer = None
            return []
        due = self.last_sent + D.RESEND_AFTER  # the timer's own sum: ``now - last_sent`` can round below
        if now < due:  # RESEND_AFTER at the due time itself, which ended the re-sends for good
            self.timer = due
            return []
        self.last_sent = now
        self.resends += 1
        self.timer = now + D.RESEND_AFTER
        return [Publish(self.k_term, self.last_term)]

    def stats(self) -> dict:
        return {"process": "leader", "terms": self.terms_sent, "duplicates": self.duplicates,
                "rejected": self.rejects.total, "rejected_by_reason": self.rejects.by_reason,
                "waypoints_reached": self.switcher.reached}
