"""``concord resim RUN.mcap --check``: replay every agent's recorded inputs through its core, bit for bit.

For each recorded ``cmd`` of agent i at round (tick, stage) that the plant
would take (it decodes, and it is the first of its round), the inputs are
what agent i had for that round:

* its own ``sense`` (``p_i``, ``rel_i`` and the neighbours it names);
* the ``state`` of each neighbour the sense names; a neighbour with a
  recorded ``death``/``stale`` event may also have been dropped from the sum;
* with ``is_end``, the leader's ``term`` of the round addressed to segment i
  (or none, if the leader was gone);
* on a PCC plant with the exact relay, the upstream neighbour's second ``state``
  of the round, marked ``relayed`` (its frame-rate relay); with the late relay the
  relay rides in the neighbour's state already.

Each candidate set of inputs is fed, as the recorded bytes, to a fresh
:class:`segment_agent.core.AgentCore` (the code the agent ran: its
validation, its choice of inputs, the law and the encoding), and the command
it sends has to be the recorded payload, byte for byte.  A message the agent
would have refused (malformed, NaN, from the wrong index) is no input.  A
command whose inputs are not all on file (a truncated log, a message the
recorder never got) is counted as unverifiable, not as a mismatch.  In realtime mode an
agent works on the newest data it has, which the log cannot pin down (the
recorder's receive order is not the agent's); the check then passes a command
if the law gives it bit for bit for some choice among the newest inputs recorded
before it and those of the ticks around its own (``REALTIME_LAG_TICKS`` before to
``REALTIME_AHEAD_TICKS`` after: a neighbour held up, an agent fallen behind), or
none of an input (not received yet, or its source dropped as dead); failing those, for
an agent held up (a neighbour's states went on by more than the window between its
command before and this one: stopped, then thawed, it answers the sense it holds with
the states it has worked off so far, in the order they came), each neighbour's states
from the one its last command checked used to the newest recorded before the command
(:func:`held_up`, :func:`backlog`, ``BACKLOG_TRIES``).
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus_config import defaults as D
from bus_config.node.core import Publish
from bus_config.node.text import brief_list
from bus_config.wire import codec
from recorder.mcap_read import McapFile, damage_note, nothing_read
from recorder.messages import parse
from segment_agent.core import AgentCore, run_realise, run_shape_gain
from segment_agent.local_law import sense_links

QUIET = logging.getLogger("concord.resim")
QUIET.addHandler(logging.NullHandler())
QUIET.propagate = False

Round = tuple[int, int]
RECENT = 4  # realtime: the newest inputs of each kind tried per command
# realtime: also the inputs of the ticks around the command's own: a neighbour held up leaves the agent with
# its state of some ticks ago, and an agent that fell behind answers its sense with newer states in hand
REALTIME_LAG_TICKS = 32
REALTIME_AHEAD_TICKS = 32
#: what an agent process runs unless its flags or environment say otherwise (segment_agent/process.py)
AGENT_DEFAULT_SHAPE = (run_shape_gain(D.SHAPE, D.SHAPE_GAIN), True)
AGENT_DEFAULT_REALISE = D.REALISE
#: realtime: a missing input this many ticks before a command (to the one after) makes it unverifiable: the
#: ticks the agent's newest inputs come from.  Not the candidates' whole window: a loss anywhere in 65 ticks
#: would then hide an altered input near it (tests/system/test_resim.py saw 20 mismatches become unverifiable)
GAP_TICKS = RECENT
#: realtime: an agent takes each neighbour's states in the order they come, so one held up (stopped, then thawed)
#: works off its backlog of them while it answers the sense it holds.  Held up: a neighbour's states went on by
#: more than the window's ticks between the agent's command before and this one.  Its command, if no input of the
#: window gives it, is tried with each neighbour's states from the one its last command checked used to the newest
#: recorded before this one, pairs of near ticks first; after this many replays it is unverifiable
BACKLOG_TRIES = 20_000
START_SKEW_TICKS = 50  # a start event after more ticks than this of a run opens the next run
NO_CHOICE, OUT_OF_TRIES = "no choice gives it", "out of tries"  # how a search for a command's inputs ends


@dataclass
class AgentCheck:
    """The outcome for one agent."""

    index: int
    checked: int = 0
    mismatches: int = 0
    unverifiable: int = 0
    backlog_too_long: int = 0  # of them: held up, its backlog not searched through in BACKLOG_TRIES replays
    ticks: set[tuple[int, int]] = field(default_factory=set)  # (run, tick): a file may hold several runs
    first_mismatches: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"index": self.index, "commands_checked": self.checked, "ticks_checked": len(self.ticks),
                "mismatches": self.mismatches, "unverifiable": self.unverifiable,
                "backlog_too_long": self.backlog_too_long, "first_mismatches": self.first_mismatches}


def _candidates(recent: tuple[Any, ...], extra: tuple[Any, ...]) -> tuple[Any, ...]:
    """Distinct candidate messages, newest first, then None.

    None: the agent may have had none yet although the recorder had one (it
    got the term or state first), or may have dropped its source as dead.
    """
    out: list[Any] = []
    for m in (*recent, *extra):
        if m is not None and all(m is not o for o in out):
            out.append(m)
    out.append(None)
    return tuple(out)


#: tick offsets of :func:`around`, nearest first: 0, -1, +1, -2, +2, ...
AROUND = tuple(sorted(range(-REALTIME_LAG_TICKS, REALTIME_AHEAD_TICKS + 1), key=lambda d: (abs(d), d > 0)))


def _gap(streams: list[tuple[dict, Any, int]], tick: int) -> bool:
    """Whether the recorder missed an input a realtime command of ``tick`` may have been made from: for a
    stream (the inputs by (sender, round), what shows the sender had one to send, the sender), a tick of the
    window the agent's newest inputs come from (``GAP_TICKS`` before ``tick`` to the one after) at which the
    sender had one but the file has none.  A tick with no such sign is no gap."""
    return any(any((j, (t, 0)) in s for s in sent) and (j, (t, 0)) not in store
               for store, sent, j in streams for t in range(max(0, tick - GAP_TICKS), tick + 2))


def backlog(by_round: dict[tuple[int, Round], Any], index: int, tick: int, since: int | None,
            newest: int | None) -> list[Any]:
    """Realtime: the states of ``index`` recorded outside :func:`around`'s window of ``tick``, from ``since`` (the
    one the agent's last command checked used; None: none, so no backlog) to ``newest`` (the newest recorded before
    the command, and a few more the agent may have had before the recorder did; None: the window's end), oldest
    first: what an agent working off a backlog may have had as its newest, whether the sense it answered waited
    with it (states far ahead of the sense) or came as the newest (far behind it)."""
    if since is None:
        return []
    last = tick + REALTIME_AHEAD_TICKS if newest is None else newest + RECENT
    window = range(tick - REALTIME_LAG_TICKS, tick + REALTIME_AHEAD_TICKS + 1)
    found = (by_round.get((index, (t, 0))) for t in range(since, last + 1) if t not in window)
    return [m for m in found if m is not None]


def held_up(newest: dict[int, int | None], heard: dict[int, int | None], tick: int) -> bool:
    """Realtime: whether an agent's command of ``tick`` may come from a backlog of states: some neighbour's newest
    recorded state (``newest``) went on by more than the window (``REALTIME_LAG_TICKS``) since the agent's command
    before (``heard``: the newest of each then), or is more than the window (``REALTIME_AHEAD_TICKS``) ahead of the
    sense it answers.  The agent (or a neighbour: a search it cannot fail for) was held up meanwhile: stopped,
    then thawed, it answers the sense it holds with the states it has worked off so far."""
    return any(now is not None and (now - tick > REALTIME_AHEAD_TICKS
                                    or ((then := heard.get(j)) is not None and now - then > REALTIME_LAG_TICKS))
               for j, now in newest.items())


def near_pairs(prevs: list[Any], nexts: list[Any], tried: set[int]) -> Iterable[tuple[Any, Any]]:
    """The pairs (prev, next) of a backlog search, those of two states of near ticks first (an agent works off its
    two neighbours' backlogs side by side), then those with none of one; a pair of two in ``tried`` (ids: the
    window's, tried already) left out.  Made as they are taken: a long backlog's are never all built."""
    states_p, states_n = [m for m in prevs if m is not None], [m for m in nexts if m is not None]
    by_tick: dict[int, list[Any]] = {}
    for m in states_n:
        by_tick.setdefault(int(m.tick), []).append(m)
    if states_p and by_tick:
        span = max(max(by_tick), max(m.tick for m in states_p)) - min(min(by_tick), min(m.tick for m in states_p))
        for d in range(span + 1):
            for p in states_p:
                for t in ((p.tick,) if d == 0 else (p.tick - d, p.tick + d)):
                    for n in by_tick.get(t, ()):
                        if id(p) not in tried or id(n) not in tried:
                            yield p, n
    none_p, none_n = None in prevs, None in nexts
    for p, n in [*((p, None) for p in states_p if none_n), *((None, n) for n in states_n if none_p)]:
        if id(p) not in tried or id(n) not in tried:
            yield p, n


def around(by_round: dict[tuple[int, Round], Any], index: int, tick: int) -> tuple[Any, ...]:
    """Realtime: the messages of ``index`` recorded for the ticks around ``tick``, nearest first
    (``tick``, the one before, the one after, ...), from ``REALTIME_LAG_TICKS`` before it to
    ``REALTIME_AHEAD_TICKS`` after it."""
    found = (by_round.get((index, (tick + d, 0))) for d in AROUND)
    return tuple(m for m in found if m is not None)


class Resim:
    """Collects a run's messages and checks every agent's commands."""

    def __init__(self, path: str | os.PathLike[str], keep: int = 5) -> None:
        self.path = Path(path)
        self.keep = keep
        self.mode = "lockstep"
        self.agents: dict[int, AgentCheck] = {}
        self.malformed = 0
        self.messages = 0
        self.complete = True
        self.bad_chunks = 0
        self.concord_messages = 0
        self.died: set[int] = set()  # segments with a recorded death/stale event
        self.death_ticks: dict[int, set[int]] = {}  # segment -> the ticks of the plant's death events of it
        self.leader_lost = False  # a recorded leader_lost event: an end agent may have gone without a term
        self.stopped_at: int | None = None  # the last tick of a run stopped by a signal
        self.runs = 1  # plant runs in the file (a recorder that outlived its plant records the next one too)
        self.refused = 0  # well-formed messages their receiver refuses (values, indices, a repeated command)
        self.raw: dict[int, bytes] = {}  # id of a kept message -> its payload, as recorded
        self.robot = "arm"
        self.cmd_rounds: set[tuple[int, Round]] = set()  # lockstep: the rounds of each agent's command so far
        self.cmd_ticks: dict[int, int] = {}  # realtime: each agent's newest command tick
        self.shape: dict[int, tuple[float, bool]] = {}  # segment (0: the run's) -> its shape gain and base clamp
        self.realise: dict[int, str] = {}  # segment (0: the run's) -> how it realised the law on a PCC plant
        self.realise_override: str | None = None  # replay every agent with this realisation instead (tests)
        self.pcc_realise: dict[int, str] = {}  # segment (0: the run's) -> how it would follow a PCC plant's senses
        self.configured = False  # the run has a launcher's config event (its agents end with it)
        self.relay_rounds: dict[tuple[int, Round], Any] = {}  # the run's relayed states, by sender and round
        self.defaulted: set[int] = set()  # agents with no settings on file, replayed with an agent's defaults
        self.pcc_cmds = False  # some command of the run carried a PCC realisation: its agents ran on a PCC plant
        self.pcc_defaulted = False  # an agent of a PCC run was replayed with the default realisation
        self.relay_seen: dict[int, str] = {}  # agent -> the realisation its recorded states show (exact, late)
        self.inferred: dict[int, str] = {}  # agents with no settings on file replayed with the realisation shown

    def _note_shape(self, event: Any) -> None:
        """The shape term an agent ran (its ``join`` event), or the run's (its ``config`` event: key 0)."""
        try:
            detail = json.loads(event.detail)
        except ValueError:
            return
        if not isinstance(detail, dict):
            return
        if event.kind == "config":
            self.configured = True
            gain = run_shape_gain(detail.get("shape"), detail.get("shape_gain", 0.0))
            key = 0
            realise = run_realise(detail.get("plant"), detail.get("realise", ""))
            follow = detail.get("realise")  # the run's --realise (concord up passes it to every agent of a PCC run)
        else:
            gain, key, realise = detail.get("shape_gain", 0.0), event.segment, detail.get("realise", "")
            follow = detail.get("pcc_realise", realise)
        if isinstance(gain, (int, float)) and not isinstance(gain, bool) and gain >= 0:
            self.shape[key] = (float(gain), bool(detail.get("clamped_base", True)))
        if realise in ("", *D.REALISATIONS):
            self.realise[key] = realise
        if follow in D.REALISATIONS:
            self.pcc_realise[key] = follow

    def _accepted(self, kind: str, data: bytes, index: int | None, msg: Any) -> bool:
        """Whether the message's receiver takes it: the agents' and the plant's validation
        (``bus_config.wire.codec.decode``), the plant's bound on rates, and one command per round
        (lockstep) or newer ticks only (realtime), as ``plant.core.PlantCore`` takes them."""
        try:
            codec.decode(kind, data, index=None if kind == "term" else index)
        except codec.BadMessage:
            return False
        if kind != "cmd":
            return True
        if max(map(abs, (*msg.v, *msg.omega))) > D.MAX_CMD_RATE:
            return False
        if self.mode == "realtime":
            if msg.tick <= self.cmd_ticks.get(msg.index, -1):
                return False
            self.cmd_ticks[msg.index] = msg.tick
            return True
        here = (msg.index, (msg.tick, msg.stage))
        if here in self.cmd_rounds:
            return False
        self.cmd_rounds.add(here)
        return True

    def _check_run(self, senses: dict, states: dict, terms: dict, pending: list, cmds: list,
                   relays: dict | None = None) -> None:
        """Check one run's commands against the inputs recorded for them (``relays``: the states marked
        ``relayed``, by sender and round)."""
        relays = relays or {}
        self.relay_rounds = relays
        if self.mode == "realtime":
            sent_cmd = {(c.index, (c.tick, c.stage)) for c in cmds}
            used: dict[tuple[int, int], int] = {}  # (agent, neighbour) -> the tick of the state its last check used
            heard: dict[int, dict[int, int | None]] = {}  # agent -> the newest state of each neighbour at its command
            for cmd, _newest, prevs, nexts, terms_, relayed in pending:
                i, k = cmd.index, cmd.tick
                pj, nj = _links(senses.get((i, (k, cmd.stage))), i)
                # the newest inputs recorded before the command, and those of the ticks around its own
                # (the recorder may have received them in another order than the agent)
                extra_p = around(states, pj, k)
                extra_n = around(states, nj, k)
                extra_t = around(terms, i, k)
                sense = senses.get((i, (k, cmd.stage)))
                # what says an input was sent: a neighbour's command or sense of the tick (it answers its sense
                # with its state, and sends its command after it; the recorder may lose both of its messages
                # together), the end's sense of the tick (the leader answers the tip sent with it)
                streams = [(states, (sent_cmd, senses), j) for j in (pj, nj) if j > 0] + \
                    ([(terms, (senses,), i)] if sense is not None and sense.is_end else [])
                since: dict[int, int | None] = {j: used.get((i, j)) for j in (pj, nj)}
                newest: dict[int, int | None] = {  # (recent_state is by i - 1 and i + 1: not across a gap)
                    j: max((m.tick for m in recent), default=None) if j == side and j > 0 else None
                    for j, side, recent in ((pj, i - 1, prevs), (nj, i + 1, nexts))}

                def older(k: int = k, since: dict[int, int | None] = since, newest: dict[int, int | None] = newest,
                          links: tuple[int, int] = (pj, nj)) -> tuple[list, ...]:
                    return tuple(backlog(states, j, k, since[j], newest[j]) if j > 0 else [] for j in links)

                matched = self._check(cmd, sense, _candidates(prevs, extra_p), _candidates(nexts, extra_n),
                                      _candidates(terms_, extra_t), realtime=True, relays=_candidates(relayed, ()),
                                      gap=lambda k=k, streams=streams: _gap(streams, k),
                                      older=older if held_up(newest, heard.get(i, {}), k) else None)
                heard[i] = newest
                for j, state in zip((pj, nj), matched or (), strict=False):
                    if state is not None:
                        used[(i, j)] = state.tick
        else:
            for cmd in cmds:
                i, rnd = cmd.index, (cmd.tick, cmd.stage)
                pj, nj = _links(senses.get((i, rnd)), i)
                self._check(cmd, senses.get((i, rnd)), (states.get((pj, rnd)),), (states.get((nj, rnd)),),
                            (terms.get((i, rnd)),), realtime=False, relays=(relays.get((pj, rnd)),))

    def _agent(self, i: int) -> AgentCheck:
        a = self.agents.get(i)
        if a is None:
            a = self.agents[i] = AgentCheck(i)
        return a

    def run(self) -> dict[str, Any]:
        """Read the file once and check; returns the report."""
        # lockstep: inputs by round; realtime: the newest of each before the command
        senses: dict[tuple[int, Round], Any] = {}
        states: dict[tuple[int, Round], Any] = {}
        relays: dict[tuple[int, Round], Any] = {}  # the states marked relayed (exact PCC relay)
        terms: dict[tuple[int, Round], Any] = {}
        recent_state: dict[int, deque[Any]] = {}
        recent_relay: dict[int, deque[Any]] = {}
        recent_term: dict[int, deque[Any]] = {}
        newest_sense: dict[int, Any] = {}
        pending: list[tuple[Any, ...]] = []  # every command: (cmd, sense, prevs, nexts, terms, relays), for realtime
        cmds: list[Any] = []
        newest_tick = -1  # of this run's senses so far
        next_mode: str | None = None  # from a start event of the next run
        mode_known = False  # this run's mode is known: from its start event, else from its first sense
        ended = False  # this run's run_end is in: a join or config event after it is the next run's
        next_settings: list[Any] = []  # those events, noted once this run is checked
        with McapFile(self.path) as f:
            for ch, _lt, _pt, _seq, data in f.messages(("sense", "state", "cmd", "term", "event")):
                kind = ch.kind
                assert kind is not None  # messages(kinds) yields only channels of those kinds
                try:
                    msg = parse(kind, data, ch.index)
                except ValueError:
                    self.malformed += 1
                    continue
                self.concord_messages += 1
                if kind != "event":
                    if not self._accepted(kind, data, ch.index, msg):
                        self.refused += 1  # its receiver refuses it: no input, no command to check
                        continue
                    self.raw[id(msg)] = data
                    self.robot = ch.robot or self.robot
                    if kind == "cmd" and not self.pcc_cmds and msg.HasField("length_rate"):
                        self.pcc_cmds = True
                    if kind == "state" and (msg.relayed or msg.relay):
                        self._note_relay(msg.index, msg.relayed)
                if kind == "event":
                    if msg.kind in ("death", "stale") and msg.segment:
                        self.died.add(msg.segment)
                    if msg.kind == "death" and msg.segment and msg.source == "plant":
                        self.death_ticks.setdefault(msg.segment, set()).add(msg.tick)
                    if msg.kind == "leader_lost":
                        self.leader_lost = True
                    if msg.kind == "run_end":
                        self.stopped_at = _stopped_at(msg.detail)
                        ended = True
                    if msg.kind in ("join", "config"):
                        (next_settings.append if ended else self._note_shape)(msg)
                    if msg.kind == "start":
                        try:
                            detail = json.loads(msg.detail)
                        except ValueError:
                            detail = {}
                        mode = str(detail.get("mode", self.mode)) if isinstance(detail, dict) else self.mode
                        if newest_tick > START_SKEW_TICKS:
                            next_mode = mode  # the start of a next run, before its tick 0
                        else:
                            self.mode, mode_known = mode, True  # this run's (it may come after its first messages)
                    continue
                if kind == "sense" and msg.tick == 0 and msg.stage == 0 and newest_tick > 0:
                    self.cmd_rounds.clear()
                    self.cmd_ticks.clear()  # realtime: the next run's ticks start again at 0
                    # The plant's sense of tick 0 again (its messages come in order, the agents' may
                    # not): a plant started another run on the bus this recorder still listened to.
                    # Check the run before against its own inputs, then start afresh.
                    self._check_run(senses, states, terms, pending, cmds, relays)
                    for store in (senses, states, relays, terms, recent_state, recent_relay, recent_term,
                                  newest_sense, self.died, self.death_ticks):
                        store.clear()
                    pending, cmds = [], []
                    self.runs += 1
                    # each run's agents are replayed with that run's settings: those its join and config events
                    # give, else, after a run started by hand (no config event), those of the run before (agents
                    # that outlive a plant's run joined once); a launched run's agents end with it
                    if self.configured or any(ev.kind == "config" for ev in next_settings):  # launched, before or now
                        self.shape.clear()
                        self.realise.clear()
                        self.pcc_realise.clear()
                    self.configured = False
                    self.pcc_cmds = False
                    self.relay_seen.clear()
                    for ev in next_settings:
                        self._note_shape(ev)
                    next_settings, ended = [], False
                    newest_tick = 0
                    mode_known = next_mode is not None
                    if next_mode is not None:
                        self.mode, next_mode = next_mode, None
                if kind == "sense":
                    newest_tick = max(newest_tick, msg.tick)
                    if not mode_known:  # no start event (a recorder started mid-run): the plant's sense says it
                        self.mode, mode_known = ("realtime" if msg.realtime else "lockstep"), True
                rnd = (msg.tick, msg.stage)
                if kind == "sense":
                    senses.setdefault((msg.index, rnd), msg)
                    newest_sense[msg.index] = msg
                elif kind == "state":
                    states.setdefault((msg.index, rnd), msg)
                    if msg.relayed:
                        relays.setdefault((msg.index, rnd), msg)
                        recent_relay.setdefault(msg.index, deque(maxlen=RECENT)).appendleft(msg)
                    else:
                        recent_state.setdefault(msg.index, deque(maxlen=RECENT)).appendleft(msg)
                elif kind == "term":
                    terms.setdefault((msg.index, rnd), msg)
                    recent_term.setdefault(msg.index, deque(maxlen=RECENT)).appendleft(msg)
                else:
                    cmds.append(msg)
                    i = msg.index
                    # whatever the mode so far: a run's start event may come after its first commands, and a
                    # realtime run checks every command from these snapshots
                    pending.append((msg, newest_sense.get(i), tuple(recent_state.get(i - 1, ())),
                                    tuple(recent_state.get(i + 1, ())), tuple(recent_term.get(i, ())),
                                    tuple(recent_relay.get(i - 1, ()))))
            self.messages, self.complete, self.bad_chunks = f.seen, f.complete, f.bad_chunks
        if not self.concord_messages:
            raise ValueError(nothing_read(self.messages, self.complete, self.bad_chunks,
                                          "concord sense, state, command, term or event"))
        self._check_run(senses, states, terms, pending, cmds, relays)
        return self.report()

    def _check(self, cmd: Any, sense: Any, prevs: tuple[Any, ...], nexts: tuple[Any, ...], terms: tuple[Any, ...],
               *, realtime: bool, relays: tuple[Any, ...] = (None,), gap: Any = None,
               older: Callable[[], tuple[list[Any], ...]] | None = None) -> tuple[Any, Any] | None:
        """One command against the agent's core; lockstep passes one candidate per input, realtime the recent ones.

        An input the agent must have had but the file lacks (its sense; in lockstep the state of a present
        neighbour that did not die; the term, unless the command matches without one) makes the command
        unverifiable, not a mismatch: the recorder did not get it (e.g. the file ends there).  So does, in the
        round of a neighbour's death or the one before, a state of it the file lacks when the command matches
        without it in no way: a process killed just after a put can have reached its neighbour and not the
        recorder.  Realtime:
        ``gap()`` says whether a neighbour's states or the term have a tick missing from the file in the
        window the check searches; a command no candidate gives is then unverifiable too (a realtime
        recorder may miss a message under congestion: docs/design.md, "Congestion").
        """
        a = self._agent(cmd.index)
        if sense is None:
            a.unverifiable += 1
            return None
        i = cmd.index
        want = self.raw[id(cmd)]
        missing = False

        def neighbours(j: int, present: bool, candidates: tuple[Any, ...]) -> list[Any]:
            nonlocal missing
            if not present:
                return [None]
            out = list(candidates)
            if not realtime:
                if out == [None] and (j not in self.died or self._dying(j, cmd.tick)):
                    missing = True
                elif out[0] is not None and j in self.died:
                    out.append(None)  # its token may have vanished for the agent although its state is on file
            return out

        pj, nj = _links(sense, i)
        prev_c = neighbours(pj, pj > 0, prevs)
        next_c = neighbours(nj, nj > 0, nexts)
        exact = self._realise_for(i, sense) == "exact" and pj > 0
        relay_c = neighbours(pj, exact, relays) if exact else [None]
        term_c = list(terms) if sense.is_end else [None]
        if sense.is_end and not realtime and self._may_lack_term(cmd.tick) \
                and all(t is not None for t in term_c):
            term_c.append(None)  # the leader's token was gone for the agent although its term is on file
        first: bytes | None = None

        def matching(pairs: Iterable[tuple[Any, Any]], budget: float = math.inf) -> tuple[Any, Any] | str:
            """The first pair (prev, next) whose replay is the command; else ``NO_CHOICE``, or ``OUT_OF_TRIES``
            when the budget of replays ran out first."""
            nonlocal first
            for prev, nxt in pairs:
                for relayed in self._relays_with(pj, prev, relay_c) if exact and realtime else relay_c:
                    for term in term_c:
                        budget -= 1
                        if budget < 0:
                            return OUT_OF_TRIES
                        got = self._replay(i, sense, pj, prev, nj, nxt, term, realtime, relayed)
                        if got == want:
                            return prev, nxt
                        first = first or got
            return NO_CHOICE

        found = matching((prev, nxt) for prev in prev_c for nxt in next_c)
        searched = False
        if found == NO_CHOICE and older is not None and any(backlogs := older()):  # working off a backlog
            searched = True
            window = {id(m) for m in (*prev_c, *next_c)}
            prevs_b = [*(m for m in backlogs[0] if id(m) not in window), *prev_c]
            nexts_b = [*(m for m in backlogs[1] if id(m) not in window), *next_c]
            found = matching(near_pairs(prevs_b, nexts_b, window), budget=BACKLOG_TRIES)
            if found == OUT_OF_TRIES:
                a.unverifiable += 1
                a.backlog_too_long += 1
                return None
        if isinstance(found, tuple):
            a.checked += 1
            a.ticks.add((self.runs, cmd.tick))
            return found
        if missing or (sense.is_end and not realtime and all(t is None for t in term_c)) \
                or (gap is not None and gap()):
            a.unverifiable += 1
            return None
        a.checked += 1
        a.ticks.add((self.runs, cmd.tick))
        a.mismatches += 1
        why = "the agent's core sends another command" + (
            f" for every input recorded from tick {cmd.tick - REALTIME_LAG_TICKS} to "
            f"{cmd.tick + REALTIME_AHEAD_TICKS}" + (", and every neighbour's state from the one its last command "
                                                    "checked used" if searched else "")
            if realtime else "")
        replayed = codec.decode("cmd", first) if first else None
        self._note(a, cmd, why, v=list(replayed.v) if replayed else None,
                   omega=list(replayed.omega) if replayed else None)
        return None

    def _relays_with(self, pj: int, prev: Any, others: list[Any]) -> list[Any]:
        """Realtime, exact relay: the relayed states an agent can have had with the upstream state ``prev`` as its
        newest: the relayed copy of its round (an upstream agent sends it with its command, right after the
        state) or of the round before, or none yet."""
        if prev is None:
            return others
        near = [self.relay_rounds.get((pj, (prev.tick - d, 0))) for d in (0, 1)]
        return [*(m for m in near if m is not None), None]

    def _realise(self, i: int) -> str:
        """How agent i realised the law on a PCC plant (its join event, else the run's config; "": it did not;
        with neither on file, an agent's default: ``exact`` on a PCC plant)."""
        if self.realise_override is not None:
            return self.realise_override
        if i in self.realise or 0 in self.realise:
            return self.realise.get(i, self.realise.get(0, ""))
        self.defaulted.add(i)
        if not self.pcc_cmds:
            return ""
        return self._default_realise(i)

    def _note_relay(self, i: int, relayed: bool) -> None:
        """Agent i sent a state carrying a relay: marked relayed, an exact agent's (its second state of a round);
        unmarked with a frame rate in it, a late agent's (segment_agent/core.py ``_relay_out``)."""
        self.relay_seen[i] = "exact" if relayed or self.relay_seen.get(i) == "exact" else "late"

    def _default_realise(self, i: int) -> str:
        """The realisation of an agent of a PCC run with no settings on file: as its recorded states show, else
        as the run's other agents' show when they agree (the end segment relays to nobody), else an agent's
        default (``AGENT_DEFAULT_REALISE``)."""
        shown = self.relay_seen.get(i)
        if shown is None and len(set(self.relay_seen.values())) == 1:
            shown = next(iter(self.relay_seen.values()))
        if shown is not None:
            self.inferred[i] = shown
            return shown
        self.pcc_defaulted = True
        return AGENT_DEFAULT_REALISE

    def _realise_for(self, i: int, sense: Any) -> str:
        """How agent i realised the law for this sense: as the plant's kind and realisation in it say
        (segment_agent/core.py ``_follow_plant``; without the realisation, agent i's ``pcc_realise`` on file, else
        what its states show, else an agent's default; none on the paper's plant), or, for a sense that does not say
        the kind (recorded before senses did), as :meth:`_realise` finds."""
        if self.realise_override is not None or not sense.HasField("pcc"):
            return self._realise(i)
        if not sense.pcc:
            return ""
        if sense.HasField("realise"):  # the run's, which every agent follows
            return str(sense.realise)
        found = self.pcc_realise.get(i, self.pcc_realise.get(0))
        if found is not None:
            return found
        self.defaulted.add(i)
        return self._default_realise(i)

    def _shape_of(self, i: int) -> tuple[float, bool]:
        """Agent i's shape gain and base clamp: its join event, else the run's config; with neither on file (a
        segment may publish no event on the secure bus, and a run started by hand has no launcher's config
        event), what an agent process runs unless told otherwise (``AGENT_DEFAULT_SHAPE``)."""
        found = self.shape.get(i, self.shape.get(0))
        if found is not None:
            return found
        self.defaulted.add(i)
        return AGENT_DEFAULT_SHAPE

    def _replay(self, i: int, sense: Any, pj: int, prev: Any, nj: int, nxt: Any, term: Any,
                realtime: bool, relayed: Any = None) -> bytes | None:
        """The command a fresh core of agent ``i`` sends for this sense and these inputs (None: none).

        A None input is one the agent did not have: in lockstep a neighbour it dropped as dead or a leader
        gone (its token vanished), in realtime one not received yet.  ``relayed``: the upstream neighbour's
        state marked relayed (exact PCC relay), fed before its state in realtime, after it in lockstep.
        """
        gain, clamped = self._shape_of(i)
        core = AgentCore(i, "realtime" if realtime else "lockstep", robot=self.robot, log=QUIET, shape_gain=gain,
                         clamped_base=clamped, realise=self._realise_for(i, sense))
        core.start(0.0)
        keys = core.keys
        outs: list[Any] = []
        for j in (pj, nj):
            if j:
                core.listen_to(j)
        sense_in = (keys.sense(i), self._sense_bytes(sense), 0.0)
        if not realtime:  # lockstep: the command goes out once the round's inputs are in
            outs += core.on_message(*sense_in)
        elif relayed is not None:
            outs += core.on_message(keys.state(pj), self.raw[id(relayed)], 0.0)
        for j, state in ((pj, prev), (nj, nxt)):
            if not j:
                continue
            if state is not None:
                outs += core.on_message(keys.state(j), self.raw[id(state)], 0.0)
            elif not realtime:
                outs += core.on_liveliness(keys.alive(j), False, 0.0)
        if relayed is not None and not realtime:
            outs += core.on_message(keys.state(pj), self.raw[id(relayed)], 0.0)
        if term is not None:
            outs += core.on_message(keys.term(), self.raw[id(term)], 0.0)
        elif sense.is_end and not realtime:
            outs += core.on_liveliness(keys.leader_alive(), False, 0.0)
        if realtime:  # realtime: the sense sends the command from the newest inputs at hand
            outs += core.on_message(*sense_in)
        cmd_key = keys.cmd(i)
        sent = [out.payload for out in outs if type(out) is Publish and out.key == cmd_key]
        return sent[-1] if sent else None

    def _sense_bytes(self, sense: Any) -> bytes:
        """The sense as recorded; with ``realise_override``, saying that realisation (the replay follows it)."""
        raw = self.raw[id(sense)]
        if self.realise_override is None or not sense.pcc:
            return raw
        other = type(sense).FromString(raw)
        other.realise = self.realise_override
        return bytes(other.SerializeToString())

    def _dying(self, j: int, tick: int) -> bool:
        """Whether ``tick`` is the round of a recorded death of segment ``j`` or the round before (the plant sees a
        death within the round it happens in, or in the next)."""
        return any(d - 1 <= tick <= d for d in self.death_ticks.get(j, ()))

    def _may_lack_term(self, tick: int) -> bool:
        """Lockstep: whether an end agent may have acted without the leader's term at ``tick``.

        It does so while the leader's liveliness token is gone: after a leader was lost, or in
        the last rounds of a run that a signal stopped (the leader may have left first).
        """
        return self.leader_lost or (self.stopped_at is not None and tick >= self.stopped_at - 1)

    def _note(self, a: AgentCheck, cmd: Any, why: str, **extra: Any) -> None:
        if len(a.first_mismatches) < self.keep:
            a.first_mismatches.append({"tick": cmd.tick, "stage": cmd.stage, "why": why,
                                       "recorded_v": list(cmd.v), "recorded_omega": list(cmd.omega), **extra})

    def report(self) -> dict[str, Any]:
        agents = [self.agents[i].as_dict() for i in sorted(self.agents)]
        return {
            "mcap": str(self.path), "mode": self.mode, "complete": self.complete, "messages": self.messages,
            "bad_chunks": self.bad_chunks,
            "agents": agents, "commands_checked": sum(a["commands_checked"] for a in agents),
            "mismatches": sum(a["mismatches"] for a in agents), "malformed": self.malformed,
            "unverifiable": sum(a["unverifiable"] for a in agents), "refused": self.refused,
            "exact": self.mode == "lockstep", "runs": self.runs, "defaulted": sorted(self.defaulted),
            "defaults": {"shape_gain": AGENT_DEFAULT_SHAPE[0], "clamped_base": AGENT_DEFAULT_SHAPE[1],
                         "realise": AGENT_DEFAULT_REALISE if self.pcc_defaulted else ""},
            "realise_shown": {str(i): r for i, r in sorted(self.inferred.items())},
        }


def resim_check(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Check every agent's recorded commands against the law; see the module docstring."""
    return Resim(path).run()


def format_report(report: dict[str, Any]) -> Iterable[str]:
    """Human-readable lines of a :func:`resim_check` report."""
    note = damage_note(report["complete"], report.get("bad_chunks", 0))
    yield f"{report['mcap']}: {report['mode']} run, {report['messages']} messages" + (f" ({note})" if note else "")
    if report.get("runs", 1) > 1:
        yield (f"  it holds {report['runs']} runs (a recorder that outlived its plant recorded the next one too); "
               "each run's commands are checked against that run's inputs")
    for a in report["agents"]:
        long = a.get("backlog_too_long", 0)
        why = ([f"{a['unverifiable'] - long} without their inputs on file"] if a["unverifiable"] > long else []) + \
            ([f"{long} after it or a neighbour was held up, with a backlog too long to search in {BACKLOG_TRIES} "
              "replays"] if long else [])
        unverified = f"  ({', '.join(why)})" if why else ""
        yield (f"  seg{a['index']:<3} {a['ticks_checked']:7d} ticks  {a['commands_checked']:7d} commands  "
               f"{a['mismatches']:5d} {_mismatches(a['mismatches'])}{unverified}")
        for m in a["first_mismatches"][:1]:
            yield f"         first: tick {m['tick']} stage {m['stage']}: {m['why']}"
    if report.get("defaulted"):
        d = report["defaults"]
        shown = sorted(set((report.get("realise_shown") or {}).values()))
        realised = ([f"realise {'/'.join(shown)} as their recorded states show"] if shown else []) + \
            ([f"realise {d['realise']}"] if d["realise"] else [])
        used = (f"{' or '.join(realised)}, no null-space turn" if realised else  # a PCC agent's arcs are tangent
                f"k_s {d['shape_gain']:g}, base {'clamped' if d['clamped_base'] else 'free'}")
        yield (f"  seg {brief_list(report['defaulted'])[1:-1]}: no settings on file (no join or config event), "
               f"replayed with an agent's defaults ({used})")
    verdict = "bit-exact" if report["mismatches"] == 0 else "MISMATCH"
    if not report["commands_checked"]:
        verdict = "nothing to check (no agent command with its inputs on file)"
    if report["mode"] == "realtime" and report["mismatches"] == 0:
        verdict += (f" (realtime: for some choice among the inputs recorded from {REALTIME_LAG_TICKS} ticks "
                    f"before each command to {REALTIME_AHEAD_TICKS} after; for an agent held up, each neighbour's "
                    "states from the one its last command checked used to the newest recorded before it)")
    checked, wrong = report["commands_checked"], report["mismatches"]
    yield f"{checked} command{'' if checked == 1 else 's'} checked, {wrong} {_mismatches(wrong)}: {verdict}"


def _mismatches(n: int) -> str:
    return "mismatch" if n == 1 else "mismatches"


def _stopped_at(detail: str) -> int | None:
    """The last tick of a ``run_end`` event whose status is not ok (a signal stopped the run)."""
    try:
        info = json.loads(detail)
        return None if info.get("status") == "ok" else int(info["ticks"])
    except (ValueError, TypeError, KeyError, AttributeError):
        return None


def _links(sense: Any, i: int) -> tuple[int, int]:
    """The neighbours a sense names, as the agent reads them (``sense_links``): (prev, next), 0 for none; both
    chain neighbours when no sense is on file."""
    return (i - 1, i + 1) if sense is None else sense_links(sense, i)
