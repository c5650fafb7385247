"""The segment agent process: eq. 3-4 for one segment, from local data only.

It listens to its own ``sense``, its two neighbours' ``state`` and, once it is
the live end of the chain, ``leader/term``; it publishes ``state`` and ``cmd``
and holds the liveliness token ``seg/<i>/alive``.  It knows nothing of N, of
other segments' frames, or of the target.

lockstep: the command for round (tick, stage) is sent once the neighbours'
states (and, at the end, the leader's term) for that round are in; a neighbour
whose token vanishes is dropped from the sum.
realtime: the command is sent on every sense, from the newest data at hand.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

from bus_config.node.args import ProcessArgumentParser
from bus_config.node.guards import RejectCounter, TickGuard
from bus_config.node.logs import setup_logging
from bus_config.node.proc import Serial, StopFlag, emit_stats, install_delay_hook
from bus_config.transport.bus import Bus
from bus_config.transport.claim import claim_slot, claimer_id
from bus_config.transport.session import add_bus_arguments, profile_logs_in, profile_user
from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from bus_config.wire.keys import MAX_SEGMENTS
from segment_agent.local_law import FloatMsg, segment_command_floats

Round = tuple[int, int]
MAX_BUFFERED_ROUNDS = 64
RESEND_AFTER = 0.05  # s a lockstep round may wait before this agent re-sends its state
MAX_RESEND_GAP = 1.0  # s: the wait doubles after each re-send in one round, up to this
# Hostile input: how far a message's tick may run ahead (of its source's newest, and of this
# agent's own round), how long a source may go without an accepted message before any tick
# is taken again, and how many distinct neighbours (bridging) an agent ever listens to.
MAX_AHEAD = 64
RESYNC_AFTER = 3.0
RESTART_AFTER = 0.1  # s without a sense before one of round (0, 0) starts a new run (a plant started again)
MAX_NEIGHBOURS = 64
JOIN_WAIT = 10.0  # s the join event waits for a recorder's subscription to be known
NO_SENSE_WARNING = 10.0  # s without a first sense before the agent says it hears no plant
LEADER_ALIVE = "leader/alive"


class Agent:
    """Segment i's logic around the pure law; all bus input arrives through one inbox."""

    def __init__(self, bus: Bus, index: int, mode: str, log) -> None:
        self.bus, self.i, self.mode, self.log = bus, index, mode, log
        self.keys = bus.keys
        self.inbox = Serial(self.handle)
        self.rejects = RejectCounter(log, name=f"seg{index} rejected")
        self.guard = TickGuard(max_ahead=MAX_AHEAD, max_stage=codec.MAX_STAGE, resync_after=RESYNC_AFTER,
                               restart_after=RESTART_AFTER)
        self.neighbours = [j for j in (index - 1, index + 1) if j >= 1]
        self.buffered: dict[int, dict[Round, FloatMsg]] = {}
        self.latest: dict[int, FloatMsg] = {}
        self.dead: set[int] = set()
        self.terms: dict[Round, list[float]] = {}
        self.latest_term: list[float] | None = None
        self.leader_alive = True
        self.term_subscribed = False
        self.round: Round | None = None
        self.sense = None
        self.done_round: Round | None = None
        self.state_bytes: bytes | None = None
        self.state_sent = 0.0
        self.resend_gap = RESEND_AFTER  # s to wait before the next re-send of this round's state
        self.resends = 0
        self.answers = 0  # own states re-sent because a neighbour repeated its state (answer_repeat)
        self.answered: dict[int, float] = {}
        self.commands = 0
        self.pub_state = bus.publisher(self.keys.state(index), express=True)
        self.pub_cmd = bus.publisher(self.keys.cmd(index), express=True)
        self.pub_event = bus.publisher(self.keys.event())
        bus.subscribe(self.keys.sense(index), self.inbox.feeder("sense"))
        for j in self.neighbours:
            self.add_neighbour(j)
        bus.watch_liveliness(f"concord/{bus.robot}/{LEADER_ALIVE}", self._on_leader)
        self.token = bus.declare_token(self.keys.alive(index))

    # --------------------------------------------------------------- callbacks (zenoh threads)

    def _on_liveliness(self, key: str, alive: bool) -> None:
        self.inbox.put("live", (key, alive))

    def _on_leader(self, _key: str, alive: bool) -> None:
        self.inbox.put("leader", alive)

    # --------------------------------------------------------------- main thread

    def add_neighbour(self, j: int) -> None:
        """Listen to segment j's state and token (i±1 from the start; across a gap when bridged)."""
        if j not in self.buffered:
            self.buffered[j] = {}
            self.bus.subscribe(self.keys.state(j), self.inbox.feeder("state"))
            self.bus.watch_liveliness(self.keys.alive(j), self._on_liveliness)

    def subscribe_term(self) -> None:
        """Become the receiver of the leader's term (the live end of the chain)."""
        if not self.term_subscribed:
            self.bus.subscribe(self.keys.term(), self.inbox.feeder("term"))
            self.term_subscribed = True
            self.event("subscriptions", {"keys": self.bus.declared_subscriptions})

    def event(self, kind: str, detail: dict) -> None:
        tick = self.round[0] if self.round else 0
        self.pub_event(codec.encode_event(kind, f"seg{self.i}", tick=tick, segment=self.i, detail=detail))

    def handle(self, kind: str, item) -> None:
        if kind == "live":
            key, alive = item
            j = int(key.rstrip("/").split("/")[-2])
            (self.dead.discard if alive else self.dead.add)(j)
            self.guard.reset(("state", j))  # a restarted neighbour starts its ticks afresh
            self.try_command()
            return
        if kind == "leader":
            self.leader_alive = bool(item)
            self.guard.reset("term")
            self.try_command()
            return
        key, payload = item
        try:
            if kind == "sense":
                self.on_sense(codec.decode("sense", payload, index=self.i))
            elif kind == "state":
                j = int(key.split("/")[-2])
                if j not in self.buffered:
                    raise BadMessage("index", f"state from non-neighbour {j}")
                self.on_state(j, codec.decode("state", payload, index=j))
            elif kind == "term":
                self.on_term(codec.decode("term", payload))
        except BadMessage as exc:
            if exc.reason != "duplicate":
                self.rejects.reject(exc.reason, str(exc))

    def new_run(self) -> None:
        """A plant started a new run (round 0 after a pause, or the first): forget the old run's rounds and ticks."""
        if self.round is not None:
            self.log.info("a new run (round 0 after round %s)", self.round)
        for source in [("state", j) for j in self.buffered] + ["term"]:
            self.guard.reset(source)
        for buf in [*self.buffered.values(), self.terms]:  # the new run's round 0 may be in already
            for old in [k for k in buf if k > (0, 0)]:
                del buf[old]
        self.latest.clear()
        self.latest_term = None
        self.done_round = None

    def check_ahead(self, what: str, tick: int) -> None:
        """A neighbour's state or the leader's term may not run ahead of this agent's own round.

        In lockstep nobody gets a round more than one ahead of a live agent; realtime allows jitter.
        """
        ahead = 1 if self.mode == "lockstep" else MAX_AHEAD
        if self.round is not None and tick > self.round[0] + ahead:
            raise BadMessage("future", f"{what}: tick {tick}, this agent is at {self.round[0]}")

    def on_sense(self, msg) -> None:
        if msg.final:  # the run's last configuration, for the record: no round to answer
            return
        new = {j for j in (msg.prev_index, msg.next_index) if j and j not in self.buffered}
        if len(self.buffered) + len(new) > MAX_NEIGHBOURS:
            raise BadMessage("index", f"sense: neighbours {sorted(new)} beyond {MAX_NEIGHBOURS} in all")
        self.guard.check("plant", msg.tick, msg.stage)
        self.follow_mode("realtime" if msg.realtime else "lockstep")
        if (msg.tick, msg.stage) == (0, 0) and (self.round is None or self.round > (0, 0)):
            # round 0 after a pause, or this agent's first round: what it heard before is no run of its
            # own (an agent beyond a shorter robot hears its neighbour's whole run, ticks and all)
            self.new_run()
        self.round = (msg.tick, msg.stage)
        prev_j = msg.prev_index or (self.i - 1 if msg.has_prev and self.i > 1 else 0)
        next_j = msg.next_index or (self.i + 1 if msg.has_next else 0)
        for j in (prev_j, next_j):
            if j and j != self.i:
                self.add_neighbour(j)
        p, rel = list(msg.p), list(msg.rel)  # plain floats (validated: 3 and 9, finite)
        self.sense = (p, rel, prev_j if prev_j != self.i else 0, next_j if next_j != self.i else 0, msg.is_end)
        self.state_bytes = codec.encode_state(msg.tick, msg.stage, self.i, p, rel)
        self.pub_state(self.state_bytes)
        self.state_sent = time.monotonic()
        self.resend_gap = RESEND_AFTER
        if msg.is_end:
            self.subscribe_term()
        self.purge()
        self.try_command()

    def follow_mode(self, mode: str) -> None:
        """The plant is the clock: take its timing mode (a realtime agent under a lockstep plant would
        answer each sense with the neighbours' states of the round before)."""
        if mode != self.mode:
            self.log.warning("the plant runs %s; this agent follows it (it was %s)", mode, self.mode)
            self.mode = mode
            self.event("mode", {"mode": mode})

    def vouched(self, tick: int) -> bool:
        """A neighbour's tick at this agent's own round (check_ahead bounds it above): genuine, however far
        it jumped from that neighbour's last one (both were frozen, or their messages dropped meanwhile)."""
        return self.round is not None and tick >= self.round[0] - 1

    def on_state(self, j: int, msg) -> None:
        self.check_ahead(f"state {j}", msg.tick)
        try:
            self.guard.check(("state", j), msg.tick, msg.stage, vouched=self.vouched(msg.tick))
        except BadMessage as exc:
            if exc.reason == "duplicate" and msg.waiting:
                self.answer_repeat(j, (msg.tick, msg.stage))
            raise
        if msg.waiting:  # its first copy was lost: it may lack mine as well
            self.answer_repeat(j, (msg.tick, msg.stage))
        nb = (list(msg.p), list(msg.rel))
        self.latest[j] = nb
        if self.mode == "lockstep":
            buf = self.buffered[j]
            buf[(msg.tick, msg.stage)] = nb
            if len(buf) > MAX_BUFFERED_ROUNDS:
                buf.pop(min(buf))
            self.try_command()

    def answer_repeat(self, j: int, round_: tuple[int, int]) -> None:
        """Neighbour j re-sent its state of my current round, marked ``waiting``: it is still stuck, maybe for mine.

        A state published before the link to a neighbour was up never reaches it,
        and only the waiting side repeats itself; so send mine again, unmarked, at most
        every RESEND_AFTER s per neighbour. An answer is not marked, so it is never
        answered: two neighbours in a stalled round do not keep answering each other
        (at N = 100 that ping-pong took every core).
        """
        now = time.monotonic()
        if (self.mode == "lockstep" and round_ == self.round and self.state_bytes is not None
                and now - self.answered.get(j, -math.inf) > RESEND_AFTER):
            self.answered[j] = now
            self.pub_state(self.state_bytes)
            self.answers += 1

    def on_term(self, msg) -> None:
        if msg.index != self.i:
            return  # meant for another segment (failover elsewhere)
        self.check_ahead("term", msg.tick)
        self.guard.check("term", msg.tick, msg.stage, vouched=self.vouched(msg.tick))
        u = list(msg.u)
        self.latest_term = u
        if self.mode == "lockstep":
            self.terms[(msg.tick, msg.stage)] = u
            if len(self.terms) > MAX_BUFFERED_ROUNDS:
                self.terms.pop(min(self.terms))
            self.try_command()

    def purge(self) -> None:
        r = self.round
        for buf in self.buffered.values():
            for old in [k for k in buf if k < r]:
                del buf[old]
        for old in [k for k in self.terms if k < r]:
            del self.terms[old]

    def try_command(self) -> None:
        """Send the command for the current round once its inputs are in (lockstep) or at once (realtime)."""
        if self.sense is None or self.done_round == self.round:
            return
        p, rel, prev_j, next_j, is_end = self.sense
        lockstep = self.mode == "lockstep"
        msgs: list[FloatMsg | None] = []
        for j in (prev_j, next_j):
            if not j or j in self.dead:
                msgs.append(None)
                continue
            nb = self.buffered[j].get(self.round) if lockstep else self.latest.get(j)
            if nb is None and lockstep:
                return  # wait for this neighbour's state of this round
            msgs.append(nb)
        term = None
        if is_end and self.leader_alive:
            term = self.terms.get(self.round) if lockstep else self.latest_term
            if term is None and lockstep:
                return  # wait for the leader's term of this round
        v, w = segment_command_floats(p, rel, msgs[0], msgs[1], term)
        if not all(map(math.isfinite, v + w)):  # inputs so large the law overflows
            self.rejects.reject("nonfinite", f"round {self.round}: the law overflowed; holding still")
            v, w = [0.0] * 3, [0.0] * 3
        self.pub_cmd(codec.encode_cmd(self.round[0], self.round[1], self.i, v, w))
        self.done_round = self.round
        self.commands += 1

    def run(self, stop: StopFlag) -> None:
        """Everything happens in the bus callbacks; the main thread announces the join, then waits for a signal."""
        join_by = time.monotonic() + JOIN_WAIT
        quiet_by = time.monotonic() + NO_SENSE_WARNING
        joined = False
        while not stop.wait(RESEND_AFTER):
            if quiet_by is not None and time.monotonic() > quiet_by:
                quiet_by = None
                if self.sense is None:
                    self.log.warning("no sense from the plant within %g s (a plant waits for every agent before its "
                                     "first tick; if none is up, check --connect and --profile)", NO_SENSE_WARNING)
            if not joined and (self.pub_event.matching or time.monotonic() > join_by):
                joined = self.inbox.run_if_free(self.announce_join, RESEND_AFTER)
            self.inbox.run_if_free(self.resend_if_stuck, RESEND_AFTER)

    def announce_join(self) -> None:
        """The ``join`` event, once a recorder's subscription is known (sent at once, it was lost now and
        then: the mesh had not reached the recorder yet), or after ``JOIN_WAIT`` s with none."""
        self.event("join", {"keys": self.bus.declared_subscriptions, "pid": os.getpid()})

    def resend_if_stuck(self) -> None:
        """A neighbour that joined the mesh late may have missed this round's state: send it again, marked
        ``waiting`` so that a neighbour whose state this agent lacks answers with it.

        Receivers drop the copy as a duplicate if they had it already. The wait doubles after
        each re-send of a round (up to MAX_RESEND_GAP): a round that is slow, not lost, costs a
        few re-sends, not one every RESEND_AFTER.
        """
        if (self.mode == "lockstep" and self.state_bytes is not None and self.sense is not None
                and self.done_round != self.round and time.monotonic() - self.state_sent > self.resend_gap):
            p, rel = self.sense[0], self.sense[1]
            self.pub_state(codec.encode_state(self.round[0], self.round[1], self.i, p, rel, waiting=True))
            self.state_sent = time.monotonic()
            self.resend_gap = min(2.0 * self.resend_gap, MAX_RESEND_GAP)
            self.resends += 1


def _index_arg(text: str) -> int | str:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        index = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 1 or 'auto', got {text!r}") from None
    if not 1 <= index <= MAX_SEGMENTS:
        raise argparse.ArgumentTypeError(f"must be between 1 and {MAX_SEGMENTS} (or 'auto'), got {text.strip()[:20]}")
    return index


def build_parser() -> ProcessArgumentParser:
    parser = ProcessArgumentParser(prog="python -m segment_agent", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--index", type=_index_arg, default=parser.env("--index", "SEGMENT_INDEX"),
        help="this segment's index i (1..N, base to tip), or 'auto' to claim a free slot from the plant "
             "(env SEGMENT_INDEX)",
    )
    env = parser.env
    parser.add_argument("--claim-timeout", type=float, default=env("--claim-timeout", "CONCORD_CLAIM_TIMEOUT", "0"),
                        help="--index auto: give up after this many s without a slot (0: keep asking; "
                             "env CONCORD_CLAIM_TIMEOUT)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default=env("--mode", "CONCORD_MODE", "lockstep"),
                        help="the timing mode to expect (env CONCORD_MODE); the agent follows the mode the plant's "
                             "senses carry, and logs a change")
    add_bus_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.index is None:
        print("segment_agent: error: --index: required (a number >= 1 or 'auto'; env SEGMENT_INDEX)",
              file=sys.stderr)
        return 2
    if not (args.claim_timeout >= 0 and args.claim_timeout != float("inf")):
        print(f"segment_agent: error: {parser.origin('--claim-timeout')}: must be a finite number >= 0",
              file=sys.stderr)
        return 2
    auto = args.index == "auto"
    if auto and profile_logs_in(args.profile):
        print("segment_agent: error: --index auto: on a secure bus an agent's credentials fix its index; "
              "give --index N", file=sys.stderr)
        return 2
    user = None if auto else profile_user(args.profile)
    if user is not None and user.startswith("seg") and user != f"seg{args.index}":
        print(f"segment_agent: error: --index {args.index}: the profile logs in as {user}, whom the bus grants "
              f"only segment {user[3:]}'s keys; give --index {user[3:]} or that segment's profile", file=sys.stderr)
        return 2
    log = setup_logging("seg?" if auto else f"seg{args.index}")
    stop = StopFlag()
    try:
        bus = Bus.from_args(args, name="seg" if auto else f"seg{args.index}")
    except ValueError as exc:
        print(f"segment_agent: error: {exc}", file=sys.stderr)
        return 2
    slot = None
    if auto:
        claimer = claimer_id()
        log.info("claiming a slot as %s", claimer)
        try:
            slot = claim_slot(bus, claimer, stop=stop, timeout=args.claim_timeout, log=log)
        finally:
            if slot is None:
                bus.close()
        if slot is None:
            log.warning("no slot claimed (%s)", "stopped" if stop else f"none within {args.claim_timeout:g}s")
            return 0 if stop else 1
        args.index = slot.index
        bus.name = f"seg{slot.index}"
        log = setup_logging(f"seg{slot.index}")
        log.info("claimed slot %d%s as %s", slot.index, " (the end segment)" if slot.is_end else "", claimer)
    install_delay_hook(bus, f"seg{args.index}")
    agent = Agent(bus, args.index, args.mode, log)
    if slot is not None and slot.is_end:
        with agent.inbox.lock:  # callbacks may already be running
            agent.subscribe_term()  # the first round need not wait for a term resend
    log.info("up: subscribed %s", ", ".join(bus.declared_subscriptions))
    t0 = time.monotonic()
    try:
        agent.run(stop)
    finally:
        if agent.term_subscribed:
            log.info("subscribed %s", ", ".join(bus.declared_subscriptions))
        agent.rejects.flush()
        emit_stats({
            "process": f"seg{args.index}", "commands": agent.commands, "state_resends": agent.resends,
            "state_answers": agent.answers,
            "rejected": agent.rejects.total,
            "rejected_by_reason": agent.rejects.by_reason, "subscriptions": bus.declared_subscriptions,
            "numpy_loaded": "numpy" in sys.modules,  # never: it would cost the agent ~15 MB of RSS
            "wall": time.monotonic() - t0,
        })
        bus.close()
    return 0
