"""Segment i's protocol as a sans-IO state machine: eq. 3-4 from local data only (docs/design.md, "Agent").

It hears its own ``sense``, its two neighbours' ``state`` and, once it is the
live end of the chain, ``leader/term``; it publishes ``state`` and ``cmd`` and
holds the liveliness token ``seg/<i>/alive``.  It knows nothing of N, of
other segments' frames, or of the target.

lockstep: the command for round (tick, stage) goes out once the neighbours'
states (and, at the end, the leader's term) of that round are in; a neighbour
whose token vanishes is left out of the sum.  A state that never arrived is
recovered: the waiting agent re-sends its own, marked ``waiting``, after
RESEND_AFTER and then ever less often, and a neighbour that sees such a
re-send of its current round answers with its own state once.
realtime: the command goes out on every sense, from the newest data at hand.

On a PCC plant (``realise``: ``exact``, ``late`` or ``naive``, the run's, as each sense says it; docs/design.md,
"PCC plant") the law's ``(v_i, omega_i)`` is realised as the arc's two rates ``(L_i', a_i')`` (segment_agent/
realise.py), against
the frame rate ``psi_i'`` relayed from the upstream neighbour j: ``late`` takes ``r_j`` from j's state of the
round (what j realised the round before); ``exact`` waits for j's second state of the round, marked
``relayed``, which j sends once its own command is out (lockstep: a sweep down the chain), and takes
``r_j = psi_j' + a_j'`` of this round from it; ``naive`` ignores the frame.  No upstream neighbour (the first
segment, or one dead or silent without a bridge): ``psi_i' = 0``.  The agent follows the plant's kind, as it
follows its mode: a sense that says the plant is a PCC robot's (``pcc``) has it realise the law as the sense says
(``realise``; a sense that does not say it, by ``pcc_realise``, its ``--realise``), one that says it is the paper's
has it send ``(v_i, omega_i)`` alone, with its shape term.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from bus_config import defaults as D
from bus_config.node.core import CoreBase, Notify, Outputs, Publish, Subscribe, Token, Watch
from bus_config.node.guards import RejectCounter, TickGuard
from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from bus_config.wire.keys import Keys
from segment_agent.local_law import FloatMsg, segment_command_floats, sense_links
from segment_agent.realise import realise as realise_rates
from segment_agent.realise import relay
from segment_agent.shape import base_mismatch, junction_mismatch, null_rate

Round = tuple[int, int]
#: One of an agent's buffers by round: a neighbour's states, its relayed frame rates, or the leader's terms.
RoundBuffer = dict[Round, FloatMsg] | dict[Round, float] | dict[Round, list[float]]


def run_shape_gain(shape: str | None, shape_gain: float) -> float:
    """The null-space gain k_s an agent of a run runs: the run's ``shape_gain`` for continuous shapes, 0 (the
    paper's law, free shapes) otherwise; the process, the loopback run and resim all take it from here."""
    return shape_gain if shape == "continuous" else 0.0


def run_realise(plant: str | None, realise: str) -> str:
    """The realisation an agent of a run uses: the run's ``realise`` on a PCC plant, none ("") on the paper's."""
    return realise if plant == "pcc" else ""


class AgentCore(CoreBase):
    """Segment ``index``'s rounds, neighbours and re-sends around the pure law (``segment_command_floats``)."""

    def __init__(self, index: int, mode: str = D.MODE, *, robot: str = D.ROBOT, end: bool = False, pid: int = 0,
                 shape_gain: float = 0.0, clamped_base: bool = True, realise: str = "",
                 pcc_realise: str = D.REALISE, log: logging.Logger | None = None) -> None:
        if realise and realise not in D.REALISATIONS:  # "": it does not, the paper's plant takes (v, omega)
            raise ValueError(f"realise: must be one of {', '.join(D.REALISATIONS)} (or empty), got {realise!r}")
        if pcc_realise not in D.REALISATIONS:
            raise ValueError(f"pcc_realise: must be one of {', '.join(D.REALISATIONS)}, got {pcc_realise!r}")
        self.i, self.mode, self.pid = index, mode, pid
        self.realise = realise  # on a PCC plant: exact, late or naive ("": the paper's plant)
        self.pcc_realise = realise or pcc_realise  # what it realises once a sense says the plant is a PCC robot's
        # shape continuity (0: free shapes); a PCC robot's arcs are continuous by their kinematics: no null turn
        self.own_shape_gain = shape_gain  # the gain it runs on the paper's plant
        self.shape_gain, self.clamped_base = (0.0 if realise else shape_gain), clamped_base
        self.log = log or logging.getLogger(f"seg{index}")
        self.keys = Keys(robot)
        self.k_sense, self.k_state, self.k_cmd = self.keys.sense(index), self.keys.state(index), self.keys.cmd(index)
        self.k_event, self.k_term, self.k_leader = self.keys.event(), self.keys.term(), self.keys.leader_alive()
        self.k_recorder = self.keys.recorder_alive()
        self.rejects = RejectCounter(self.log, name=f"seg{index} rejected")
        self.guard = TickGuard.for_node()
        self.subscriptions: list[str] = []
        self.state_keys: dict[str, int] = {}  # a neighbour's state key -> its index
        self.alive_keys: dict[str, int] = {}  # a neighbour's token -> its index
        self.buffered: dict[int, dict[Round, FloatMsg]] = {}
        self.latest: dict[int, FloatMsg] = {}
        self.dead: set[int] = set()  # neighbours whose token this agent saw vanish
        self.left_out: set[int] = set()  # of those, the ones the plant has since dropped from beside this agent
        self.named: tuple[int, int] = (0, 0)  # the neighbours the newest sense named
        self.terms: dict[Round, list[float]] = {}
        self.latest_term: list[float] | None = None
        self.leader_alive = True
        self.term_subscribed = False
        self.end_at_start = end
        self.round: Round | None = None
        self.sense: tuple[list[float], list[float], int, int, bool] | None = None
        self.done_round: Round | None = None
        self.state_bytes: bytes | None = None
        self.state_sent = 0.0
        self.resend_gap = D.RESEND_AFTER  # s to wait before the next re-send of this round's state
        self.resends = 0
        self.answers = 0  # own states re-sent because a neighbour repeated its state (answer_repeat)
        self.answered: dict[int, float] = {}
        # PCC: the frame rates relayed by the upstream neighbours, by round (lockstep) or the newest (realtime): exact,
        # in their states marked relayed; late, carried by their plain states (kept whatever this agent realises now:
        # a neighbour's state can come before the sense that says the plant's kind and realisation)
        self.relays: dict[int, dict[Round, float]] = {}
        self.latest_relay: dict[int, float] = {}
        self.carried: dict[int, dict[Round, float]] = {}
        self.latest_carried: dict[int, float] = {}
        self.sent_relay = 0.0  # r_i of this agent's last command (late: its next state carries it)
        self.relayed_bytes: bytes | None = None  # exact: the round's state marked relayed, once the command is out
        self.max_damping = 0.0
        self.damped = 0
        self.commands = 0
        self.joined = False
        self.join_by = self.quiet_by = 0.0
        self.changes = 0  # changes of the plant's mode or kind followed

    # ------------------------------------------------------------------ start and declarations

    def start(self, now: float) -> Outputs:
        # the newest sense only: an agent fallen behind a realtime plant answers the newest configuration, not
        # a backlog whose commands the plant would refuse as too old (in lockstep one sense waits at a time)
        outs: Outputs = [self._subscribe(self.k_sense, keep=1)]
        for j in (self.i - 1, self.i + 1):
            if j >= 1 and not (self.end_at_start and j > self.i):  # the end segment has no successor to hear
                outs += self.listen_to(j)
        outs += [Watch(self.k_leader), Watch(self.k_recorder), Token(self.keys.alive(self.i)), Notify(self.k_event)]
        if self.end_at_start:  # a claimed end slot: the first round need not wait for a term re-send
            outs += self._subscribe_term(now)
        self.join_by, self.quiet_by = now + D.JOIN_WAIT, now + D.NO_SENSE_WARNING
        self._set_timer()
        return outs

    def _subscribe(self, key: str, keep: int = 0) -> Subscribe:
        self.subscriptions.append(key)
        return Subscribe(key, keep)

    def listen_to(self, j: int) -> Outputs:
        """Listen to segment j's state and token (i±1 from the start; across a gap when bridged)."""
        if j in self.buffered:
            return []
        self.buffered[j] = {}
        self.relays[j] = {}
        self.carried[j] = {}
        key = self.keys.state(j)
        self.state_keys[key] = j
        self.alive_keys[self.keys.alive(j)] = j
        return [self._subscribe(key), Watch(self.keys.alive(j))]

    def _subscribe_term(self, now: float) -> Outputs:
        """Become the receiver of the leader's term (the live end of the chain)."""
        if self.term_subscribed:
            return []
        self.term_subscribed = True
        sub = self._subscribe(self.k_term, keep=1)  # the newest term, as the newest sense
        return [sub, self._event("subscriptions", {"keys": list(self.subscriptions)})]

    def _event(self, kind: str, detail: dict) -> Publish:
        tick = self.round[0] if self.round else 0
        return Publish(self.k_event, codec.encode_event(kind, f"seg{self.i}", tick=tick, segment=self.i,
                                                        detail=detail))

    # ------------------------------------------------------------------ inputs

    def on_liveliness(self, key: str, alive: bool, now: float) -> Outputs:
        if key == self.k_recorder:
            # A recorder's token comes after its subscriptions: the join reaches it now.  An event
            # subscriber known before (the plant, a launcher) need not have been the recorder.
            return self._announce_join(repeated=self.joined) if alive else []
        if key == self.k_leader:
            self.leader_alive = alive
            self.guard.reset("term")
            # no round sums over a term of a leader gone, nor one in flight from it when a new one comes: the
            # new leader sends its own (and again every RESEND_AFTER s), so the end's with_term is the new one's
            self.latest_term = None
            self.terms.clear()
            return self._try_command(now)
        j = self.alive_keys.get(key)
        if j is None:
            return []
        (self.dead.discard if alive else self.dead.add)(j)
        self.left_out.discard(j)
        if not alive:  # a realtime round never sums over the state, or the relayed rate, of a process gone
            self.latest.pop(j, None)
            self.latest_relay.pop(j, None)
            self.latest_carried.pop(j, None)
        self.guard.reset(("state", j))  # a restarted neighbour starts its ticks afresh
        return self._try_command(now)

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        try:
            if key == self.k_sense:
                return self._on_sense(codec.decode("sense", payload, index=self.i), now)
            j = self.state_keys.get(key)
            if j is not None:
                outs = self._on_state(j, codec.decode("state", payload, index=j), now)
            elif key == self.k_term:
                outs = self._on_term(codec.decode("term", payload), now)
            else:
                raise BadMessage("key", f"nothing of this agent's arrives on {key[:80]}")
        except BadMessage as exc:
            if exc.reason != "duplicate":
                self.rejects.reject(exc.reason, str(exc), now)
            return []
        self._set_timer()
        return outs

    def on_matched(self, key: str, now: float) -> Outputs:
        if key == self.k_event and not self.joined:
            return self._announce_join()
        return []

    def on_timer(self, now: float) -> Outputs:
        outs: Outputs = []
        if self.quiet_by and now >= self.quiet_by:
            self.quiet_by = 0.0
            if self.sense is None:
                self.log.warning("no sense from the plant within %g s (a plant waits for every agent before its "
                                 "first tick; if none is up, check --connect and --profile)", D.NO_SENSE_WARNING)
        if not self.joined and now >= self.join_by:
            outs += self._announce_join()
        if self._stuck() and now >= self.state_sent + self.resend_gap:
            outs += self._resend(now)
        self._set_timer()
        return outs

    def on_stop(self, now: float) -> Outputs:
        self.done = True
        return []

    # ------------------------------------------------------------------ the protocol

    def _new_run(self) -> None:
        """A plant started a new run (round 0 after a pause, or the first): forget the old run's rounds and ticks."""
        if self.round is not None:
            self.log.info("a new run (round 0 after round %s)", self.round)
        for source in [("state", j) for j in self.buffered] + ["term"]:
            self.guard.reset(source)
        bufs: list[RoundBuffer] = [*self.buffered.values(), *self.relays.values(), *self.carried.values(), self.terms]
        for buf in bufs:  # the new run's round 0 may be in
            for old in [k for k in buf if k > (0, 0)]:
                del buf[old]
        self.latest.clear()
        self.latest_relay.clear()
        self.latest_carried.clear()
        self.sent_relay = 0.0
        self.changes = 0  # a new run's changes of the plant's mode or kind are told afresh
        self.latest_term = None
        self.done_round = None

    def _check_ahead(self, what: str, tick: int) -> None:
        """A neighbour's state or the leader's term may not run ahead of this agent's own round.

        In lockstep nobody gets a round more than one ahead of a live agent; realtime allows jitter.
        """
        ahead = 1 if self.mode == "lockstep" else D.MAX_AHEAD
        if self.round is not None and tick > self.round[0] + ahead:
            raise BadMessage("future", f"{what}: tick {tick}, this agent is at {self.round[0]}")

    def _on_sense(self, msg: Any, now: float) -> Outputs:
        if msg.final:  # the run's last configuration, for the record: no round to answer
            return []
        new = {j for j in (msg.prev_index, msg.next_index) if j and j not in self.buffered}
        if len(self.buffered) + len(new) > D.MAX_NEIGHBOURS:
            raise BadMessage("index", f"sense: neighbours {sorted(new)} beyond {D.MAX_NEIGHBOURS} in all")
        self.guard.check("plant", msg.tick, msg.stage, now)
        if (msg.tick, msg.stage) == (0, 0) and (self.round is None or self.round > (0, 0)):
            # round 0 after a pause, or this agent's first round: what it heard before is no run of its
            # own (an agent beyond a shorter robot hears its neighbour's whole run, ticks and all)
            self._new_run()
        outs = self._follow_mode("realtime" if msg.realtime else "lockstep")
        if msg.HasField("pcc"):  # the plant's kind, and on a PCC plant the run's realisation
            realise = (msg.realise if msg.HasField("realise") else self.pcc_realise) if msg.pcc else ""
            if realise != self.realise:
                outs += self._follow_plant(realise)
        self.round = (msg.tick, msg.stage)
        i = self.i
        prev_j, next_j = sense_links(msg, i)
        for j in (prev_j, next_j):
            if j:
                outs += self.listen_to(j)
        if self.dead:
            self._rejoined_by_plant((prev_j, next_j), alone=not (prev_j or next_j or msg.is_end))
        self.named = (prev_j, next_j)
        p, rel = msg.p[:], msg.rel[:]  # plain floats (validated: 3 and 9, finite)
        self.sense = (p, rel, prev_j, next_j, msg.is_end)
        self.state_bytes = codec.encode_state(msg.tick, msg.stage, i, p, rel, relay=self._relay_out())
        self.relayed_bytes = None
        outs.append(Publish(self.k_state, self.state_bytes))
        self.state_sent = now
        self.resend_gap = D.RESEND_AFTER
        if msg.is_end:
            outs += self._subscribe_term(now)
        self._purge()
        outs += self._try_command(now)
        self._set_timer()
        return outs

    def _rejoined_by_plant(self, named: tuple[int, int], alone: bool) -> None:
        """A neighbour this agent saw die, which the plant has dropped from beside this agent since and now names
        again: the plant has seen the token of its new process, which has not reached this agent yet (the new
        process's link to this one can come up after its link to the plant).  The plant waits for its command
        this round, so this agent waits for its state: summed on one side only, the pair's consensus terms would
        not cancel (eq. 5).

        Dropped means named by the sense before and not by this one, while this agent takes part (a sense that
        names nobody, a silent agent's, says nothing of its neighbours).  A dead neighbour the plant has not
        dropped (it still names it, or names it newly across a bridge) is one whose death the plant has not
        seen yet: the round goes on without it."""
        for j in sorted(self.dead):
            if j not in named:
                if j in self.named and not alone:
                    self.left_out.add(j)
            elif j in self.left_out:
                self.dead.discard(j)
                self.left_out.discard(j)
                self.log.info("neighbour %d is back in the plant's sense before its token reached this agent", j)

    @property
    def realtime(self) -> bool:  # type: ignore[override]
        """The run is realtime (the mode followed from the plant's senses)."""
        return self.mode == "realtime"

    def _follow_mode(self, mode: str) -> Outputs:
        """The plant is the clock: take its timing mode (a realtime agent under a lockstep plant would
        answer each sense with the neighbours' states of the round before)."""
        if mode == self.mode:
            return []
        told = self._told_change()
        if told is not None:
            self.log.warning("the plant runs %s; this agent follows it (it was %s)%s", mode, self.mode, told)
        self.mode = mode
        return [] if told is None else [self._event("mode", {"mode": mode})]

    def _told_change(self) -> str | None:
        """A change of the plant's mode or kind, followed: the first two and then every power of two are logged and
        announced (the log line's note, "" for the first two; None: not told), so that senses that keep flipping it
        (a forger's, on the open bus) flood neither the log nor the bus."""
        self.changes += 1
        k = self.changes
        if k > 2 and k & (k - 1):
            return None
        return f"; change {k} of the plant's mode or kind (from the third, only every power of two is told)" \
            if k > 2 else ""

    def _follow_plant(self, realise: str) -> Outputs:
        """The plant says what it is: on a PCC robot's, realise the law as the arcs' two rates, as the run's
        ``realise`` says (every agent alike: an exact agent below a late one would wait for a relay never sent); on
        the paper's (``realise`` ""), send ``(v_i, omega_i)`` with the shape term (a PCC plant refuses commands
        without the two rates, and the paper's plant would take no null turn from an agent realising the law)."""
        was, self.realise = self.realise, realise
        if realise:
            self.pcc_realise = realise
        self.shape_gain = 0.0 if realise else self.own_shape_gain
        self.sent_relay = 0.0
        told = self._told_change()
        if told is None:
            return []
        plant = "pcc" if realise else "kinematic"
        self.log.warning("the plant is %s; this agent follows it (it was %s)%s",
                         f"a PCC robot's, realising the law {realise}" if realise else "the paper's",
                         f"realising it {was}" if was else "for the paper's plant", told)
        return [self._event("plant", {"plant": plant, "realise": realise})]

    def _vouched(self, tick: int) -> bool:
        """A neighbour's tick at this agent's own round (``_check_ahead`` bounds it above): genuine, however far
        it jumped from that neighbour's last one (both were frozen, or their messages dropped meanwhile)."""
        return self.round is not None and tick >= self.round[0] - 1

    def _new_round(self, source: Any, msg: Any, seen: dict, now: float) -> bool:
        """Whether a neighbour's state or the term is of a round this agent may still use (else it is dropped);
        BadMessage ``duplicate`` for one it holds, or another reason for one it refuses.

        Lockstep keeps each round apart (``seen``: the buffered rounds): a round this agent has left is of no
        use (a restarted neighbour's first states may be of any tick), but for round (0, 0), a new run's; any
        other round within ``_check_ahead`` is taken, so that a forged round ahead (a stage the run does not
        have) takes only its own place and the genuine rounds before it still come in.  Realtime takes only what
        is newer than the source's newest.
        """
        if self.mode != "lockstep":
            self.guard.check(source, msg.tick, msg.stage, now, vouched=self._vouched(msg.tick))
            return True
        round_ = (msg.tick, msg.stage)
        if msg.stage > D.MAX_STAGE:
            raise BadMessage("range", f"{source}: stage {msg.stage} above {D.MAX_STAGE}")
        if round_ in seen:
            raise BadMessage("duplicate", f"{source}: tick {msg.tick} stage {msg.stage} seen already")
        # round (0, 0) after later ones: a plant's new run, whose first states and term may come before its sense
        return self.round is None or round_ >= self.round or round_ == (0, 0)

    def _on_state(self, j: int, msg: Any, now: float) -> Outputs:
        self._check_ahead(f"state {j}", msg.tick)
        try:
            if not self._new_round(("state", j), msg, self.buffered[j], now):
                return []
        except BadMessage as exc:
            if exc.reason != "duplicate":
                raise
            if msg.relayed:  # the second state of the round: its relay
                return self._on_relay(j, msg, now)
            return self._answer_repeat(j, (msg.tick, msg.stage), now) if msg.waiting else []  # it still waits
        # a first copy marked waiting: its first copy was lost, and it may lack mine as well
        outs = self._answer_repeat(j, (msg.tick, msg.stage), now) if msg.waiting else []
        nb = (msg.p[:], msg.rel[:])
        self.latest[j] = nb
        if not msg.relayed and (msg.relay or j in self.latest_carried):  # late: a plain state's rate (none on the
            # paper's plant: 0, and no neighbour that carried one)
            self._keep(self.carried, self.latest_carried, j, (msg.tick, msg.stage), msg.relay)
        if msg.relayed and j < self.i:  # exact: a first copy marked relayed (the plain one was lost)
            self._keep(self.relays, self.latest_relay, j, (msg.tick, msg.stage), msg.relay)
        if self.mode == "lockstep":
            buf = self.buffered[j]
            buf[(msg.tick, msg.stage)] = nb
            if len(buf) > D.MAX_BUFFERED_ROUNDS:
                buf.pop(min(buf))
            outs += self._try_command(now)
        return outs

    def _keep(self, rounds: dict[int, dict[Round, float]], latest: dict[int, float], j: int, round_: Round,
              rate: float) -> None:
        """The frame rate neighbour j relays for ``round_`` (the newest, in realtime), exact or late."""
        latest[j] = rate
        if self.mode == "lockstep":
            buf = rounds[j]
            buf[round_] = rate
            if len(buf) > D.MAX_BUFFERED_ROUNDS:
                buf.pop(min(buf))

    def _on_relay(self, j: int, msg: Any, now: float) -> Outputs:
        """Exact relay: neighbour j's state of a round it had sent already, marked ``relayed``: its ``r_j`` of the
        round (taken from an upstream neighbour only, once)."""
        if j > self.i:
            return []
        round_ = (msg.tick, msg.stage)
        if self.mode == "lockstep":
            if round_ in self.relays[j]:
                return []  # a re-send for a neighbour that missed it: this agent had it
            self._keep(self.relays, self.latest_relay, j, round_, msg.relay)
            return self._try_command(now) if self.realise == "exact" else []
        self._keep(self.relays, self.latest_relay, j, round_, msg.relay)
        return []

    def _answer_repeat(self, j: int, round_: Round, now: float) -> Outputs:
        """Neighbour j re-sent its state of my current round, marked ``waiting``: it is still stuck, maybe for mine.

        A state published before the link to a neighbour was up never reaches it,
        and only the waiting side repeats itself; so send mine again, unmarked, at most
        every RESEND_AFTER s per neighbour.  An answer is not marked, so it is never
        answered: two neighbours in a stalled round do not keep answering each other
        (at N = 100 that ping-pong took every core).
        """
        if (self.mode == "lockstep" and round_ == self.round and self.state_bytes is not None
                and now - self.answered.get(j, -math.inf) > D.RESEND_AFTER):
            self.answered[j] = now
            self.answers += 1
            if self.realise == "exact" and self.done_round == round_ and self.relayed_bytes is not None:
                return [Publish(self.k_state, self.relayed_bytes)]  # the state and this round's relay at once
            return [Publish(self.k_state, self.state_bytes)]
        return []

    def _on_term(self, msg: Any, now: float) -> Outputs:
        if msg.index != self.i:
            return []  # meant for another segment (failover elsewhere)
        self._check_ahead("term", msg.tick)
        if not self._new_round("term", msg, self.terms, now):
            return []
        u = msg.u[:]
        self.latest_term = u
        if self.mode != "lockstep":
            return []
        self.terms[(msg.tick, msg.stage)] = u
        if len(self.terms) > D.MAX_BUFFERED_ROUNDS:
            self.terms.pop(min(self.terms))
        return self._try_command(now)

    def _purge(self) -> None:
        r = self.round
        assert r is not None  # called by _on_sense once it has set the round
        bufs: list[RoundBuffer] = [*self.buffered.values(), *self.relays.values(), *self.carried.values()]
        for buf in bufs:
            for old in [k for k in buf if k < r]:
                del buf[old]
        for old in [k for k in self.terms if k < r]:
            del self.terms[old]

    def inputs(self) -> tuple[FloatMsg | None, FloatMsg | None, list[float] | None] | None:
        """The current round's neighbour states and leader term, as the law takes them; None while one is
        missing (lockstep; realtime takes the newest at hand)."""
        assert self.sense is not None and self.round is not None
        _p, _rel, prev_j, next_j, is_end = self.sense
        lockstep = self.mode == "lockstep"
        msgs: list[FloatMsg | None] = []
        for j in (prev_j, next_j):
            if not j or j in self.dead:
                msgs.append(None)
                continue
            nb = self.buffered[j].get(self.round) if lockstep else self.latest.get(j)
            if nb is None and lockstep:
                return None  # wait for this neighbour's state of this round
            msgs.append(nb)
        term = None
        if is_end and self.leader_alive:
            term = self.terms.get(self.round) if lockstep else self.latest_term
            if term is None and lockstep:
                return None  # wait for the leader's term of this round
        return msgs[0], msgs[1], term

    def _try_command(self, now: float) -> Outputs:
        """The command of the current round once its inputs are in (lockstep) or at once (realtime)."""
        if self.sense is None or self.done_round == self.round:
            return []
        have = self.inputs()
        if have is None:
            return []
        psi = self._frame_rate()
        if psi is None:
            return []  # exact: wait for the upstream neighbour's command of this round (its relay)
        p, rel = self.sense[0], self.sense[1]
        v, w = segment_command_floats(p, rel, *have)
        round_ = self.round
        assert round_ is not None
        if not all(map(math.isfinite, v + w)):  # inputs so large the law overflows
            self.rejects.reject("nonfinite", f"round {round_}: the law overflowed; holding still", now)
            v, w = [0.0] * 3, [0.0] * 3
        null = self._null_turn(have) if self.shape_gain and round_[1] == 0 else None
        pcc = self._realised(p, v, w, psi, now) if self.realise else None
        self.done_round = round_
        self.commands += 1
        with_term = have[2] is not None  # the plant resumes a run held for the leader on such a command
        outs: Outputs = [Publish(self.k_cmd, codec.encode_cmd(round_[0], round_[1], self.i, v, w, null, pcc,
                                                              with_term))]
        if self.realise == "exact" and self.sense[3]:  # the relay for the downstream neighbour: a second state
            self.relayed_bytes = codec.encode_state(round_[0], round_[1], self.i, p, rel, relay=self.sent_relay,
                                                    relayed=True)
            outs.append(Publish(self.k_state, self.relayed_bytes))
        return outs

    def _frame_rate(self) -> float | None:
        """``psi_i'``, the rate at which this segment's frame turns, as relayed by its upstream neighbour j
        (``r_j``): 0 with none (the first segment, or j dead or silent) or when naive; None: exact, lockstep,
        and j's command of this round is not in yet."""
        if self.realise in ("", "naive"):
            return 0.0
        assert self.sense is not None
        prev_j = self.sense[2]
        if not prev_j or prev_j in self.dead:
            return 0.0
        round_ = self.round
        assert round_ is not None  # a sense set it
        lockstep = self.mode == "lockstep"
        if self.realise == "late":  # carried by j's state of the round (in: the round's inputs are), 0 if none
            return self.carried[prev_j].get(round_, 0.0) if lockstep else self.latest_carried.get(prev_j, 0.0)
        if lockstep:
            return self.relays[prev_j].get(round_)
        return self.latest_relay.get(prev_j, 0.0)

    def _realised(self, p: list[float], v: list[float], w: list[float], psi: float, now: float
                  ) -> tuple[float, float, float, float]:
        """The law's ``(v_i, omega_i)`` as the arc's rates: ``(L', a', psi', damping)`` (segment_agent/realise.py);
        the relay this agent passes on is ``psi' + a'``."""
        l_rate, a_rate, mu = realise_rates(p, v, w, psi, naive=self.realise == "naive")
        if not (math.isfinite(l_rate) and math.isfinite(a_rate)):
            self.rejects.reject("nonfinite", f"round {self.round}: the realisation overflowed; holding still", now)
            l_rate = a_rate = mu = 0.0
        self.sent_relay = relay(psi, a_rate)
        self.max_damping = max(self.max_damping, mu)
        self.damped += mu > 0.0
        return l_rate, a_rate, psi, mu

    def _relay_out(self) -> float:
        """What this agent's state carries down the chain: late, ``r_i`` of its last command; else 0."""
        return self.sent_relay if self.realise == "late" else 0.0

    def _null_turn(self, have: tuple[FloatMsg | None, FloatMsg | None, list[float] | None]) -> list[float] | None:
        """Shape continuity: ``omega_i = -k_s (delta_{i-1} - D delta_i)`` from the junctions this segment shares
        with its adjacent neighbours (and a clamped base), in its null space (segment_agent/shape.py)."""
        assert self.sense is not None
        p, rel, prev_j, next_j, _end = self.sense
        prev, nxt, _term = have
        i = self.i
        if i == 1:
            before = base_mismatch(rel) if self.clamped_base else None
        else:
            before = junction_mismatch(prev[0], rel) if prev is not None and prev_j == i - 1 else None
        after = junction_mismatch(p, nxt[1]) if nxt is not None and next_j == i + 1 else None
        if before is None and after is None:
            return None
        turn = null_rate(self.shape_gain, before, after)
        return turn if all(map(math.isfinite, turn)) else None

    def _stuck(self) -> bool:
        return (self.mode == "lockstep" and self.state_bytes is not None and self.sense is not None
                and self.done_round != self.round)

    def _resend(self, now: float) -> Outputs:
        """A neighbour that joined the mesh late may have missed this round's state: send it again, marked
        ``waiting``, so that a neighbour whose state this agent lacks answers with it.

        Receivers drop the copy as a duplicate if they had it already.  The wait doubles after
        each re-send of a round (up to MAX_RESEND_GAP): a round that is slow, not lost, costs a
        few re-sends, not one every RESEND_AFTER.
        """
        assert self.sense is not None and self.round is not None
        p, rel = self.sense[0], self.sense[1]
        self.state_sent = now
        self.resend_gap = min(2.0 * self.resend_gap, D.MAX_RESEND_GAP)
        self.resends += 1
        return [Publish(self.k_state, codec.encode_state(self.round[0], self.round[1], self.i, p, rel, waiting=True,
                                                         relay=self._relay_out()))]

    def _announce_join(self, repeated: bool = False) -> Outputs:
        """The ``join`` event (what a resim replays this agent with: the gain of its shape term on the paper's
        plant, the realisation it runs now and the one it follows a PCC plant with; a replay takes the plant's kind
        from each sense, as the agent does), once an event
        subscriber is known (sent at once, it was lost now and then: the mesh had not reached the recorder yet),
        or after ``JOIN_WAIT`` s with none; and again, ``repeated``, to each recorder whose token appears."""
        self.joined = True
        self._set_timer()
        detail = {"keys": list(self.subscriptions), "pid": self.pid, "shape_gain": self.own_shape_gain,
                  "clamped_base": self.clamped_base, "realise": self.realise, "pcc_realise": self.pcc_realise}
        if repeated:
            detail["repeated"] = True
        return [self._event("join", detail)]

    def _set_timer(self) -> None:
        """The earliest of the quiet warning, the join announcement and the next re-send that is due (None)."""
        timer = self.quiet_by or None
        if not self.joined and self.join_by and (timer is None or self.join_by < timer):
            timer = self.join_by
        if self._stuck():
            resend = self.state_sent + self.resend_gap
            if resend and (timer is None or resend < timer):
                timer = resend
        self.timer = timer

    def stats(self) -> dict:
        out = {"process": f"seg{self.i}", "commands": self.commands, "state_resends": self.resends,
               "state_answers": self.answers, "rejected": self.rejects.total,
               "rejected_by_reason": self.rejects.by_reason, "subscriptions": list(self.subscriptions)}
        if self.realise:
            out.update(realise=self.realise, max_damping=self.max_damping, damped_commands=self.damped)
        return out
