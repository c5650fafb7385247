"""Segment i's protocol (segment_agent/core.py) driven input by input with explicit times: rounds, re-sends and
answers, dead and bridged neighbours, the leader's term, the timing mode, new runs, and the timer's duties.

A lockstep round whose state message was lost: the waiting neighbour repeats itself, and is answered.  A
state published before the link to a neighbour is up never reaches that neighbour, which then waits in its
round and re-sends its own state, marked ``waiting``, after RESEND_AFTER and then after twice as long each
time.  The agent that sees such a re-send of its current round sends its own state of that round again,
unmarked, at most once per RESEND_AFTER per neighbour; an unmarked copy (an answer) is never answered.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np
import pytest
from fuzzing import rot_z

from bus_config import defaults as D
from bus_config.node.core import Notify, Outputs, Publish, Subscribe, Token, Watch
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from segment_agent.core import AgentCore

K = Keys("arm")
P_MINE, P_PREV, P_NEXT = [0.9, 0.2, 0.1], [0.7, -0.3, 0.2], [1.1, 0.4, -0.2]
REL = rot_z(0.3)


def sense(tick: int = 0, stage: int = 0, index: int = 2, n: int = 3, **over: Any) -> bytes:
    """Segment ``index``'s sense of round (tick, stage); ``prev_index``/``next_index`` name bridged neighbours."""
    link_prev, link_next = over.pop("prev_index", 0), over.pop("next_index", 0)
    return codec.encode_sense(tick, stage, index, tick * 0.01, over.pop("p", P_MINE), over.pop("rel", REL),
                              over.pop("has_prev", index > 1), over.pop("has_next", index < n),
                              over.pop("is_end", index == n), link_prev, link_next, over.pop("realtime", False),
                              over.pop("final", False))


def state(j: int, tick: int = 0, stage: int = 0, waiting: bool = False, p: list[float] | None = None) -> bytes:
    return codec.encode_state(tick, stage, j, p if p is not None else (P_PREV if j < 2 else P_NEXT), REL, waiting)


def published(outs: Outputs, key: str) -> list[bytes]:
    return [o.payload for o in outs if type(o) is Publish and o.key == key]


def commands(outs: Outputs, i: int = 2) -> list[Any]:
    return [codec.decode("cmd", b, index=i) for b in published(outs, K.cmd(i))]


def events(outs: Outputs) -> list[Any]:
    return [codec.decode("event", b) for b in published(outs, K.event())]


class Driven:
    """An agent core and every output it gave, fed with explicit times."""

    def __init__(self, index: int = 2, mode: str = "lockstep", now: float = 0.0, **kw: Any) -> None:
        self.core = AgentCore(index, mode, log=logging.getLogger(f"test.seg{index}"), **kw)
        self.i = index
        self.outs: Outputs = list(self.core.start(now))

    def msg(self, key: str, payload: bytes, now: float) -> Outputs:
        outs = self.core.on_message(key, payload, now)
        self.outs += outs
        return outs

    def sense(self, now: float, **kw: Any) -> Outputs:
        return self.msg(K.sense(self.i), sense(**{"index": self.i, **kw}), now)

    def state(self, j: int, now: float, **kw: Any) -> Outputs:
        return self.msg(K.state(j), state(j, **kw), now)

    def live(self, key: str, alive: bool, now: float) -> Outputs:
        outs = self.core.on_liveliness(key, alive, now)
        self.outs += outs
        return outs

    def timer(self, now: float) -> Outputs:
        outs = self.core.on_timer(now)
        self.outs += outs
        return outs

    def states(self) -> list[bytes]:
        return published(self.outs, K.state(self.i))

    def cmds(self) -> list[Any]:
        return commands(self.outs, self.i)


def middle_agent_done_with_round_zero(now: float = 0.0) -> Driven:
    agent = Driven(2)
    agent.sense(now)
    for j in (1, 3):
        agent.state(j, now)
    return agent


def paper_command(p: list[float], rel: np.ndarray, prev: list[float] | None, nxt: list[float] | None,
                  term: list[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 3-4 computed independently: u = (rel_i^T p_{i-1} - p_i) + (rel_{i+1} p_{i+1} - p_i) + term, then
    (v, omega) = G^+ u with G = [I, -hat(p)] (the chord rate v + omega x p), by numpy's pseudo-inverse."""
    pv = np.array(p)
    u = np.zeros(3)
    if prev is not None:
        u += rel.T @ np.array(prev) - pv
    if nxt is not None:
        u += rel @ np.array(nxt) - pv  # every test neighbour shares the rel below
    if term is not None:
        u += np.array(term)
    hat = np.array([[0.0, -pv[2], pv[1]], [pv[2], 0.0, -pv[0]], [-pv[1], pv[0], 0.0]])
    rates = np.linalg.pinv(np.hstack([np.eye(3), -hat])) @ u
    return rates[:3], rates[3:]


def assert_command(cmd: Any, expected: tuple[np.ndarray, np.ndarray]) -> None:
    """The agent's (v, omega) against the independent one, to float round-off (pinv's SVD, a few ulps)."""
    v, w = expected
    scale = max(np.abs(v).max(), np.abs(w).max())
    assert np.allclose(cmd.v, v, rtol=0, atol=1e-14 * scale)
    assert np.allclose(cmd.omega, w, rtol=0, atol=1e-14 * scale)


# ------------------------------------------------------------------ declarations


def test_start_declares_its_sense_its_neighbours_the_leader_and_its_token() -> None:
    agent = Driven(2)
    # the newest sense and term only (a realtime agent fallen behind answers the newest); every state, in order
    assert agent.outs == [Subscribe(K.sense(2), keep=1), Subscribe(K.state(1)), Watch(K.alive(1)),
                          Subscribe(K.state(3)), Watch(K.alive(3)), Watch(K.leader_alive()), Watch(K.recorder_alive()),
                          Token(K.alive(2)), Notify(K.event())]
    first = Driven(1)
    assert [o.key for o in first.outs if type(o) is Subscribe] == [K.sense(1), K.state(2)]  # no segment 0
    end = Driven(3, end=True)  # a claimed end slot listens to the term from the start
    assert Subscribe(K.term(), keep=1) in end.outs and Subscribe(K.term(), keep=1) not in agent.outs


# ------------------------------------------------------------------ lockstep rounds


def test_the_command_of_a_round_waits_for_both_neighbours_and_is_eq_3_4() -> None:
    agent = Driven(2)
    outs = agent.sense(0.0)
    assert published(outs, K.state(2)) == [codec.encode_state(0, 0, 2, P_MINE, REL)]  # my state, unmarked
    assert agent.state(1, 0.0) == []  # 3 is still missing
    (cmd,) = commands(agent.state(3, 0.0))
    assert (cmd.tick, cmd.stage, cmd.index) == (0, 0, 2)
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, P_NEXT))
    assert agent.state(3, 0.0) == []  # a duplicate: no second command
    assert agent.core.rejects.total == 0  # and no rejection (a re-delivery)
    assert agent.core.commands == 1


def test_a_neighbours_state_of_the_next_round_waits_for_that_round() -> None:
    agent = middle_agent_done_with_round_zero()
    agent.state(1, 0.0, tick=1, p=[0.5, 0.5, 0.5])  # 1 is a round ahead: buffered
    agent.state(3, 0.0, tick=1)
    assert len(agent.cmds()) == 1
    (cmd,) = commands(agent.sense(0.0, tick=1))  # round 1 begins here: both states are in already
    assert cmd.tick == 1
    assert_command(cmd, paper_command(P_MINE, REL, [0.5, 0.5, 0.5], P_NEXT))


def test_a_state_two_rounds_ahead_is_refused_as_future() -> None:
    agent = middle_agent_done_with_round_zero()
    assert agent.state(1, 0.0, tick=2) == []
    assert agent.core.rejects.by_reason == {"future": 1}


def test_an_agent_stopped_for_a_while_takes_up_the_plants_round_from_its_backlog() -> None:
    """Thawed after a stop, an agent is handed the newest sense of each batch of its backlog (keep 1), so the
    rounds jump by more than MAX_AHEAD: the first jump is refused, the next sense in order is served at once (it
    waited RESYNC_AFTER s before, and missed the rest of a short run)."""
    agent = Driven(2)
    agent.sense(0.0, tick=300)
    agent.sense(0.002, tick=301)
    jump = 301 + D.MAX_AHEAD + 15
    assert agent.sense(2.0, tick=jump) == []
    assert agent.core.rejects.by_reason == {"future": 1}
    outs = agent.sense(2.001, tick=jump + 30)
    assert agent.core.round == (jump + 30, 0)
    assert [codec.decode("state", b).tick for b in published(outs, K.state(2))] == [jump + 30]
    assert agent.sense(2.002, tick=jump + 31) and agent.core.rejects.total == 1


def test_rk4_stages_are_rounds_of_their_own() -> None:
    agent = middle_agent_done_with_round_zero()
    agent.sense(0.0, stage=1)
    agent.state(1, 0.0, stage=1)
    assert len(agent.cmds()) == 1
    agent.state(3, 0.0, stage=1)
    assert [(c.tick, c.stage) for c in agent.cmds()] == [(0, 0), (0, 1)]


def test_a_message_on_a_key_not_its_own_is_rejected_as_key() -> None:
    agent = Driven(2)
    agent.msg(K.state(7), state(7), 0.0)
    assert agent.core.rejects.by_reason == {"key": 1}


def test_a_final_sense_is_for_the_record_and_starts_no_round() -> None:
    agent = middle_agent_done_with_round_zero()
    assert agent.sense(0.0, tick=1, final=True) == []
    assert agent.core.round == (0, 0)


# ------------------------------------------------------------------ dead and bridged neighbours


def test_a_dead_neighbour_is_left_out_of_the_sum() -> None:
    agent = Driven(2)
    agent.sense(0.0)
    agent.state(1, 0.0)
    (cmd,) = commands(agent.live(K.alive(3), False, 0.1))  # 3's token vanished: the round goes on without it
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None))
    agent.live(K.alive(3), True, 0.2)  # back: its next state counts again
    agent.sense(0.3, tick=1)
    agent.state(1, 0.3, tick=1)
    assert len(agent.cmds()) == 1
    (cmd,) = commands(agent.state(3, 0.3, tick=1))
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, P_NEXT))


def test_a_restarted_neighbour_starts_its_ticks_afresh() -> None:
    agent = middle_agent_done_with_round_zero()
    for t in range(1, 4):
        agent.sense(0.0, tick=t)
        agent.state(1, 0.0, tick=t)
        agent.state(3, 0.0, tick=t)
    agent.live(K.alive(3), False, 0.1)
    agent.live(K.alive(3), True, 0.1)
    agent.sense(0.1, tick=4)
    agent.state(1, 0.1, tick=4)
    agent.state(3, 0.1, tick=2)  # whatever tick the new process sends first
    assert agent.core.rejects.by_reason == {}  # is not stale: the guard forgot the old process's ticks


def test_a_neighbour_seen_dead_that_the_sense_still_names_is_left_out() -> None:
    """The plant opened the round before it saw the death: the round goes on without the dead neighbour."""
    agent = middle_agent_done_with_round_zero()
    agent.live(K.alive(3), False, 0.1)
    agent.sense(0.1, tick=1)  # names 3 still
    (cmd,) = commands(agent.state(1, 0.1, tick=1))
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None))


def test_a_neighbour_the_plant_takes_back_before_its_token_arrives_is_waited_for() -> None:
    """A restarted neighbour: the plant saw its new token and names it again, before that token reached this
    agent.  The agent waits for its state and sums over it, as the neighbour sums over this agent's (eq. 5)."""
    agent = middle_agent_done_with_round_zero()
    agent.live(K.alive(3), False, 0.1)
    agent.sense(0.1, tick=1, has_next=False)  # the plant saw 3 go too
    assert len(commands(agent.state(1, 0.1, tick=1))) == 1
    agent.sense(0.2, tick=2)  # 3 is back in the plant's chain; its token has not arrived here
    assert agent.state(1, 0.2, tick=2) == []  # waits for 3's state of the round
    (cmd,) = commands(agent.state(3, 0.2, tick=2))
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, P_NEXT))
    agent.live(K.alive(3), True, 0.3)  # the token, late: nothing changes
    agent.sense(0.3, tick=3)
    agent.state(1, 0.3, tick=3)
    assert len(agent.cmds()) == 3
    (cmd,) = commands(agent.state(3, 0.3, tick=3))
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, P_NEXT))


def test_a_dead_neighbour_never_beside_the_agent_since_its_death_is_not_taken_back() -> None:
    """Dropped from beside the agent means named by one sense and not by the next.  Segment 4, once a bridged
    neighbour of 2, dies while 3 is back between them; when 3 dies too and the plant, not yet aware of 4's death,
    bridges 2 to 4, the round goes on without 4 (it is not waited for: its state would never come)."""
    agent = Driven(2)
    agent.sense(0.0, tick=0, n=5, prev_index=1, next_index=4)  # 3 was gone: bridged to 4
    agent.sense(0.0, tick=1, n=5)  # 3 is back
    agent.live(K.alive(4), False, 0.1)
    agent.sense(0.1, tick=2, n=5)  # 4 is not beside 2: nothing dropped
    agent.live(K.alive(3), False, 0.2)
    agent.sense(0.2, tick=3, n=5, prev_index=1, next_index=4)
    (cmd,) = commands(agent.state(1, 0.2, tick=3))
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None))


def test_a_silent_agents_sense_drops_no_neighbour() -> None:
    """A sense that names nobody (the plant holds this agent still) says nothing of its neighbours: a neighbour
    this agent saw die and the plant names again afterwards is one whose death the plant has not seen."""
    agent = middle_agent_done_with_round_zero()
    agent.live(K.alive(3), False, 0.1)
    agent.sense(0.1, tick=1, has_prev=False, has_next=False)  # held still, sensed alone
    agent.sense(0.2, tick=2)
    (cmd,) = commands(agent.state(1, 0.2, tick=2))
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None))


def test_a_realtime_round_never_sums_over_a_dead_neighbours_last_state() -> None:
    agent = Driven(2, mode="realtime")
    agent.sense(0.0, realtime=True)
    agent.state(1, 0.0)
    agent.state(3, 0.0)
    agent.live(K.alive(3), False, 0.1)
    agent.live(K.alive(3), True, 0.2)  # a new process, no state from it yet
    (cmd,) = commands(agent.sense(0.2, tick=1, realtime=True))
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None))


def test_a_bridged_neighbour_from_the_sense_is_listened_to_and_summed_over() -> None:
    agent = Driven(3)
    agent.core.on_liveliness(K.alive(2), False, 0.0)  # 2 is dead; the plant bridges 1 and 3
    outs = agent.sense(0.0, index=3, n=4, prev_index=1, next_index=4)
    assert Subscribe(K.state(1)) in outs and Watch(K.alive(1)) in outs
    assert agent.state(4, 0.0) == []  # 1 is missing
    (cmd,) = commands(agent.state(1, 0.0), 3)
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, P_NEXT))
    again = agent.sense(0.0, tick=1, index=3, n=4, prev_index=1, next_index=4)
    assert not [o for o in again if type(o) is Subscribe]  # listened to once


def test_no_more_than_max_neighbours_are_ever_listened_to() -> None:
    agent = Driven(2)
    for j in range(4, 4 + D.MAX_NEIGHBOURS - 2):
        agent.sense(0.0, tick=j, next_index=j)
    assert len(agent.core.buffered) == D.MAX_NEIGHBOURS
    agent.sense(0.0, tick=200, next_index=500)
    assert agent.core.rejects.by_reason == {"index": 1} and 500 not in agent.core.buffered


# ------------------------------------------------------------------ the leader's term


def term(index: int, tick: int = 0, stage: int = 0, u: list[float] | None = None) -> bytes:
    return codec.encode_term(tick, stage, index, u or [0.3, -0.1, 0.2], 0, 1.0)


def test_the_live_end_waits_for_the_term_and_adds_it() -> None:
    end = Driven(3)
    outs = end.sense(0.0, index=3)
    assert Subscribe(K.term(), keep=1) in outs
    (sub_event,) = events(outs)
    assert sub_event.kind == "subscriptions" and K.term() in sub_event.detail
    end.state(2, 0.0, p=P_PREV)
    assert end.cmds() == []  # waits for the term
    end.msg(K.term(), term(2), 0.0)  # meant for segment 2 (the end elsewhere): ignored
    assert end.cmds() == [] and end.core.rejects.total == 0
    (cmd,) = commands(end.msg(K.term(), term(3), 0.0), 3)
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None, [0.3, -0.1, 0.2]))


def test_a_command_says_whether_it_holds_the_leaders_term() -> None:
    """with_term: the end's command with the term of its round; the end's while the leader is gone, and a middle
    segment's, without.  A term of the leader gone, or one that was on its way from it, is never taken for the
    new leader's: the round waits for the new one's."""
    end = Driven(3)
    end.sense(0.0, index=3)
    end.state(2, 0.0, p=P_PREV)
    (cmd,) = commands(end.msg(K.term(), term(3), 0.0), 3)
    assert cmd.with_term
    end.sense(0.01, index=3, tick=1)
    end.state(2, 0.01, p=P_PREV, tick=1)
    end.msg(K.term(), term(3, tick=1), 0.01)  # tick 1's term came...
    end.live(K.leader_alive(), False, 0.02)  # ...and its leader went
    end.sense(0.03, index=3, tick=2)
    (cmd,) = commands(end.state(2, 0.03, p=P_PREV, tick=2), 3)
    assert not cmd.with_term  # no leader: consensus alone, said so
    end.sense(0.04, index=3, tick=3)
    end.msg(K.term(), term(3, tick=3, u=[9.0, 9.0, 9.0]), 0.04)  # still on its way from the leader gone
    end.live(K.leader_alive(), True, 0.05)  # the new leader's token
    assert commands(end.state(2, 0.05, p=P_PREV, tick=3), 3) == []  # waits for the new leader's term
    (cmd,) = commands(end.msg(K.term(), term(3, tick=3), 0.06), 3)
    assert cmd.with_term
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None, [0.3, -0.1, 0.2]))
    middle = middle_agent_done_with_round_zero()
    assert [c.with_term for c in middle.cmds()] == [False]


def test_a_segment_not_at_the_end_neither_listens_to_nor_waits_for_a_term() -> None:
    agent = Driven(2)
    outs = agent.sense(0.0)
    assert Subscribe(K.term(), keep=1) not in outs
    agent.state(1, 0.0)
    assert len(commands(agent.state(3, 0.0))) == 1


def test_the_end_goes_on_without_a_term_while_the_leader_is_gone() -> None:
    end = Driven(3)
    end.sense(0.0, index=3)
    end.state(2, 0.0, p=P_PREV)
    (cmd,) = commands(end.live(K.leader_alive(), False, 0.5), 3)
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None))
    end.live(K.leader_alive(), True, 0.6)
    end.sense(0.6, index=3, tick=1)
    end.state(2, 0.6, tick=1, p=P_PREV)
    assert len(end.cmds()) == 1  # the leader is back: the round waits for its term again


def test_a_segment_that_becomes_the_end_takes_the_term_from_then_on() -> None:
    agent = Driven(2)
    agent.sense(0.0)
    agent.state(1, 0.0)
    agent.state(3, 0.0)
    outs = agent.sense(0.0, tick=1, has_next=False, is_end=True)  # 3 died: 2 is the live end now
    assert Subscribe(K.term(), keep=1) in outs
    agent.state(1, 0.0, tick=1)
    assert len(agent.cmds()) == 1
    (cmd,) = commands(agent.msg(K.term(), term(2, tick=1), 0.0))
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None, [0.3, -0.1, 0.2]))


# ------------------------------------------------------------------ re-sends and answers


def test_a_repeated_state_of_the_current_round_is_answered_with_mine() -> None:
    agent = middle_agent_done_with_round_zero(now=10.0)
    assert len(agent.cmds()) == 1  # round 0 is done here
    mine = agent.states()
    assert len(mine) == 1

    agent.state(1, 10.01, waiting=True)  # 1 still waits
    assert agent.states() == mine * 2  # my state of round 0 again, byte for byte (unmarked)
    assert codec.decode("state", agent.states()[-1], index=2).tick == 0

    agent.state(1, 10.01 + D.RESEND_AFTER / 2, waiting=True)  # within RESEND_AFTER: rate-limited
    assert len(agent.states()) == 2
    agent.state(3, 10.02, waiting=True)  # each neighbour has its own limit
    assert len(agent.states()) == 3

    agent.state(1, 10.01 + 1.5 * D.RESEND_AFTER, waiting=True)
    assert len(agent.states()) == 4
    assert len(agent.cmds()) == 1  # answering never sends a second command
    assert agent.core.answers == 3
    assert agent.core.rejects.by_reason == {}  # a repeat is not a bad message


def test_an_answer_is_not_answered() -> None:
    """An unmarked copy of the current round is a neighbour's answer, not a neighbour that waits: answering it
    made two agents in a stalled round send each other their states every RESEND_AFTER (N = 100 collapsed)."""
    agent = middle_agent_done_with_round_zero()
    sent = len(agent.states())
    for k in range(1, 4):
        agent.state(1, k * 1.5 * D.RESEND_AFTER)
    assert len(agent.states()) == sent and agent.core.answers == 0


def test_a_first_copy_marked_waiting_is_answered_too() -> None:
    """The neighbour's first copy was lost and its re-send is the first to arrive: it may lack mine as well."""
    agent = Driven(2)
    agent.sense(0.0)
    agent.state(1, 0.0, waiting=True)
    assert len(agent.states()) == 2 and agent.core.answers == 1


def test_a_repeat_of_an_older_round_is_not_answered() -> None:
    agent = middle_agent_done_with_round_zero()
    agent.sense(0.0, tick=1)  # round 1 begins
    sent = len(agent.states())
    agent.state(1, 1.5 * D.RESEND_AFTER, waiting=True)  # a late copy of round 0
    assert len(agent.states()) == sent and agent.core.answers == 0


def test_a_stuck_agent_re_sends_marked_and_ever_less_often() -> None:
    """The re-sent state is marked ``waiting``, and the wait doubles (capped at MAX_RESEND_GAP) within a round."""
    agent = Driven(2)
    agent.core.on_matched(K.event(), 0.0)  # the join is out: the timer is the re-send's alone
    agent.sense(0.0)  # waits for 1 and 3
    assert agent.core.timer == D.RESEND_AFTER
    assert agent.timer(D.RESEND_AFTER / 2) == []  # not yet
    gaps, now = [], 0.0
    for _ in range(8):
        due = agent.core.timer
        assert due is not None
        gaps.append(due - now)
        now = due
        outs = agent.timer(now)
        assert len(published(outs, K.state(2))) == 1
    resent = [codec.decode("state", b, index=2) for b in agent.states()[1:]]
    assert len(resent) == 8 and all(m.waiting and m.tick == 0 for m in resent)
    assert not codec.decode("state", agent.states()[0], index=2).waiting  # the round's first copy is not marked
    expected = [min(D.RESEND_AFTER * 2**k, D.MAX_RESEND_GAP) for k in range(8)]
    assert gaps == pytest.approx(expected, rel=1e-12)  # sums of times: round-off only
    assert gaps[-1] == pytest.approx(D.MAX_RESEND_GAP, rel=1e-12) and agent.core.resends == 8
    agent.sense(now, tick=1)  # a new round starts afresh
    assert agent.core.resend_gap == D.RESEND_AFTER and agent.core.timer == now + D.RESEND_AFTER


def test_an_agent_done_with_its_round_does_not_re_send() -> None:
    agent = middle_agent_done_with_round_zero()
    agent.core.on_matched(K.event(), 0.0)
    assert agent.core.timer == D.NO_SENSE_WARNING  # only the no-sense check is left, no re-send
    sent = len(agent.states())
    agent.timer(D.NO_SENSE_WARNING)
    assert len(agent.states()) == sent and agent.core.timer is None


# ------------------------------------------------------------------ timing mode


def test_an_agent_follows_the_timing_mode_its_senses_carry() -> None:
    """The plant is the clock: an agent started in the other mode takes the plant's, both ways round."""
    agent = Driven(2, "realtime")  # a realtime agent under a lockstep plant
    agent.sense(0.0)
    assert agent.core.mode == "lockstep"
    assert agent.cmds() == []  # it waits for its neighbours' states of round 0, as lockstep must
    agent.state(1, 0.0)
    assert agent.cmds() == []
    agent.state(3, 0.0)
    assert len(agent.cmds()) == 1

    agent = Driven(2, "lockstep")  # a lockstep agent under a realtime plant
    outs = agent.sense(0.0, realtime=True)
    assert agent.core.mode == "realtime"
    assert len(commands(outs)) == 1  # at once, from the newest data at hand
    assert [e.kind for e in events(agent.outs) if e.kind == "mode"] == ["mode"]


def test_realtime_answers_every_sense_from_the_newest_states_and_term() -> None:
    end = Driven(3, "realtime")
    (cmd,) = commands(end.sense(0.0, index=3, realtime=True), 3)  # nothing heard yet: no neighbour, no term
    assert list(cmd.v) == [0.0, 0.0, 0.0] and list(cmd.omega) == [0.0, 0.0, 0.0]
    assert end.state(2, 0.001, p=P_PREV) == []  # realtime: a state sends nothing by itself
    assert end.msg(K.term(), term(3), 0.002) == []
    (cmd,) = commands(end.sense(0.01, index=3, tick=1, realtime=True), 3)
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, None, [0.3, -0.1, 0.2]))
    end.state(2, 0.011, tick=1, p=[0.2, 0.2, 0.2])
    (cmd,) = commands(end.sense(0.02, index=3, tick=2, realtime=True), 3)
    assert_command(cmd, paper_command(P_MINE, REL, [0.2, 0.2, 0.2], None, [0.3, -0.1, 0.2]))
    assert end.core.resends == 0  # realtime never re-sends a state


# ------------------------------------------------------------------ new runs


def test_round_zero_after_a_pause_starts_a_new_run() -> None:
    agent = middle_agent_done_with_round_zero()
    for t in range(1, 6):
        agent.sense(0.0, tick=t)
        agent.state(1, 0.0, tick=t)
        agent.state(3, 0.0, tick=t)
    agent.state(1, 0.0, tick=6)  # an early state of a round the old run never had
    assert len(agent.cmds()) == 6
    later = D.RESTART_AFTER * 2
    agent.sense(later)  # a plant started again: round (0, 0)
    assert agent.core.round == (0, 0) and agent.core.buffered[1] == {} and agent.core.done_round is None
    agent.state(1, later)  # the neighbours' round 0 is not stale: their old ticks are forgotten
    (cmd,) = commands(agent.state(3, later))
    assert cmd.tick == 0 and agent.core.rejects.by_reason == {}


def test_a_new_runs_first_state_may_come_before_its_sense() -> None:
    """A plant started again: a neighbour's state of round (0, 0) reaches this agent before the plant's sense of
    it does; it is kept for the new run, which is answered as soon as its sense and the other state are in."""
    agent = middle_agent_done_with_round_zero()
    for t in range(1, 6):
        agent.sense(0.0, tick=t)
        agent.state(1, 0.0, tick=t)
        agent.state(3, 0.0, tick=t)
    later = D.RESTART_AFTER * 2
    assert agent.state(1, later) == []  # round (0, 0) of the new run, early
    agent.sense(later)
    (cmd,) = commands(agent.state(3, later))
    assert cmd.tick == 0 and agent.core.rejects.by_reason == {}


def test_a_sense_of_round_zero_right_after_a_later_round_is_stale() -> None:
    agent = middle_agent_done_with_round_zero()
    agent.sense(0.0, tick=1)
    agent.sense(D.RESTART_AFTER / 2)  # no pause: a replayed old sense, not a new run
    assert agent.core.round == (1, 0)
    assert agent.core.rejects.by_reason == {"stale": 1}


# ------------------------------------------------------------------ the timer: no sense, join


def test_no_sense_within_the_warning_time_is_logged(caplog: pytest.LogCaptureFixture) -> None:
    agent = Driven(2)
    agent.core.on_matched(K.event(), 0.0)
    with caplog.at_level(logging.WARNING, logger="test.seg2"):
        agent.timer(D.NO_SENSE_WARNING / 2)
        assert "no sense" not in caplog.text
        assert agent.core.timer == D.NO_SENSE_WARNING
        agent.timer(D.NO_SENSE_WARNING)
    assert caplog.text.count("no sense from the plant") == 1
    assert agent.core.timer is None  # said once


def test_an_agent_that_had_a_sense_says_nothing(caplog: pytest.LogCaptureFixture) -> None:
    agent = middle_agent_done_with_round_zero()
    with caplog.at_level(logging.WARNING, logger="test.seg2"):
        agent.timer(D.NO_SENSE_WARNING)
    assert "no sense" not in caplog.text


def test_the_join_goes_out_once_a_subscriber_is_known() -> None:
    agent = Driven(2, pid=4321)
    (join,) = events(agent.core.on_matched(K.event(), 1.0))
    assert join.kind == "join" and join.source == "seg2" and join.segment == 2
    assert '"pid":4321' in join.detail and K.state(1) in join.detail
    assert agent.core.on_matched(K.event(), 2.0) == []
    assert [e.kind for e in events(agent.timer(D.JOIN_WAIT))] == []


def test_the_join_goes_out_on_the_timer_when_no_subscriber_is_known() -> None:
    agent = Driven(2, now=5.0)
    assert agent.core.timer == 5.0 + min(D.JOIN_WAIT, D.NO_SENSE_WARNING)
    assert events(agent.timer(5.0 + D.JOIN_WAIT - 0.5)) == []
    (join,) = events(agent.timer(5.0 + D.JOIN_WAIT))
    assert join.kind == "join"
    assert agent.core.on_matched(K.event(), 20.0) == []  # once


def test_a_recorder_whose_token_appears_hears_the_join_first_or_again() -> None:
    """An event subscriber known first may be the plant or a launcher, not the recorder: the recorder's token
    (declared after its subscriptions) brings the join to it, again if it was out already."""
    agent = Driven(1, pid=77, shape_gain=5.0)
    assert Watch(K.recorder_alive()) in agent.outs
    (first,) = events(agent.core.on_matched(K.event(), 1.0))  # the plant's subscription
    (again,) = events(agent.core.on_liveliness(K.recorder_alive(), True, 2.0))
    assert (again.kind, again.segment) == ("join", 1)
    detail = json.loads(again.detail)
    assert detail["repeated"] is True and detail["shape_gain"] == 5.0 and detail["pid"] == 77
    assert "repeated" not in json.loads(first.detail)
    assert agent.core.on_liveliness(K.recorder_alive(), False, 3.0) == []  # a recorder gone: nothing to tell
    fresh = Driven(2)
    (join,) = events(fresh.core.on_liveliness(K.recorder_alive(), True, 0.5))  # before any match: the first join
    assert "repeated" not in json.loads(join.detail)
    assert events(fresh.timer(D.JOIN_WAIT)) == [] and fresh.core.on_matched(K.event(), 9.0) == []


def test_stats_count_commands_re_sends_answers_and_rejections() -> None:
    agent = middle_agent_done_with_round_zero()
    agent.state(1, 0.01, waiting=True)
    agent.state(1, 0.02, tick=9)
    stats = agent.core.stats()
    assert stats["process"] == "seg2" and stats["commands"] == 1 and stats["state_answers"] == 1
    assert stats["rejected"] == 1 and stats["rejected_by_reason"] == {"future": 1}
    assert stats["subscriptions"] == [K.sense(2), K.state(1), K.state(3)]


# ------------------------------------------------------------------ found by the mutation campaign


def test_a_sense_or_state_whose_index_is_not_its_keys_is_refused_as_index() -> None:
    agent = Driven(2)
    assert agent.msg(K.sense(2), sense(index=3), 0.0) == []  # segment 3's sense on 2's key: no round of 2's
    assert agent.core.round is None and agent.states() == []
    agent.sense(0.0)
    agent.state(1, 0.0)
    assert agent.msg(K.state(3), state(1), 0.0) == []  # 1's state on 3's key: not 3's
    assert agent.cmds() == [] and agent.core.rejects.by_reason == {"index": 2}
    (cmd,) = commands(agent.state(3, 0.0))
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, P_NEXT))


def test_a_realtime_state_more_than_max_ahead_past_the_agents_round_is_refused_as_future() -> None:
    agent = Driven(2, "realtime")
    agent.sense(0.0, realtime=True)
    agent.state(1, 0.001, tick=D.MAX_AHEAD, p=[0.5, 0.5, 0.5])  # within the window: jitter
    agent.state(3, 0.002, tick=D.MAX_AHEAD + 1)
    assert agent.core.rejects.by_reason == {"future": 1}
    (cmd,) = commands(agent.sense(0.01, tick=1, realtime=True))
    assert_command(cmd, paper_command(P_MINE, REL, [0.5, 0.5, 0.5], None))


def test_a_state_of_a_stage_no_integrator_has_is_refused_and_pushes_no_genuine_round_out() -> None:
    agent = middle_agent_done_with_round_zero()
    agent.state(1, 0.0, tick=1)  # genuine, a round early
    forged = range(D.MAX_STAGE + 1, D.MAX_STAGE + 2 + D.MAX_BUFFERED_ROUNDS)  # RK4 has stages 0..MAX_STAGE
    for stage in forged:
        assert agent.state(1, 0.0, tick=1, stage=stage) == []
    assert agent.core.rejects.by_reason == {"range": len(forged)}
    agent.sense(0.0, tick=1)
    (cmd,) = commands(agent.state(3, 0.0, tick=1))
    assert cmd.tick == 1
    assert_command(cmd, paper_command(P_MINE, REL, P_PREV, P_NEXT))


def test_a_realtime_end_takes_no_term_of_a_leader_gone_once_a_new_one_is_up() -> None:
    end = Driven(3, "realtime")
    end.sense(0.0, index=3, realtime=True)
    end.msg(K.term(), term(3), 0.001)
    (cmd,) = commands(end.sense(0.01, index=3, tick=1, realtime=True), 3)
    assert cmd.with_term
    end.live(K.leader_alive(), False, 0.011)
    end.live(K.leader_alive(), True, 0.012)  # a new leader: no term from it yet
    (cmd,) = commands(end.sense(0.02, index=3, tick=2, realtime=True), 3)
    assert not cmd.with_term
    assert_command(cmd, paper_command(P_MINE, REL, None, None))
    end.msg(K.term(), term(3, tick=2, u=[0.1, 0.0, 0.0]), 0.021)  # the new leader's
    (cmd,) = commands(end.sense(0.03, index=3, tick=3, realtime=True), 3)
    assert cmd.with_term
    assert_command(cmd, paper_command(P_MINE, REL, None, None, [0.1, 0.0, 0.0]))


def test_a_realtime_neighbour_restarted_starts_its_ticks_afresh() -> None:
    agent = Driven(2, "realtime")
    agent.sense(0.0, realtime=True)
    agent.state(1, 0.001, tick=10)  # the old process's newest
    agent.live(K.alive(1), False, 0.002)
    agent.live(K.alive(1), True, 0.003)
    agent.state(1, 0.004, tick=3, p=[0.5, 0.5, 0.5])  # whatever tick the new process sends first
    assert agent.core.rejects.by_reason == {}
    (cmd,) = commands(agent.sense(0.01, tick=1, realtime=True))
    assert_command(cmd, paper_command(P_MINE, REL, [0.5, 0.5, 0.5], None))


def test_a_realtime_neighbour_far_past_its_last_tick_is_taken_at_the_agents_own_round_only() -> None:
    """Both frozen, or their messages dropped meanwhile: a neighbour's tick far past its last one is genuine at this
    agent's own round or the one before, which the plant's senses vouch for; before that it is refused as future."""
    agent = Driven(2, "realtime")
    agent.sense(0.0, realtime=True)
    agent.state(1, 0.0)
    agent.state(3, 0.0)
    r = 10 * D.MAX_AHEAD
    agent.sense(1.0, tick=r - 1, realtime=True)  # far: refused on its own...
    agent.sense(1.001, tick=r, realtime=True)  # ...taken when the next one follows it
    assert agent.core.round == (r, 0) and agent.core.rejects.by_reason == {"future": 1}
    agent.state(1, 1.002, tick=r - 1, p=[0.5, 0.5, 0.5])  # the round before the agent's: vouched for
    agent.state(3, 1.003, tick=r - 2, p=[0.1, 0.2, 0.3])  # before that: a jump nothing vouches for
    assert agent.core.rejects.by_reason == {"future": 2}
    (cmd,) = commands(agent.sense(1.01, tick=r + 1, realtime=True))
    assert_command(cmd, paper_command(P_MINE, REL, [0.5, 0.5, 0.5], P_NEXT))


def test_a_re_sent_term_or_a_re_delivered_sense_is_a_duplicate_not_a_rejection() -> None:
    """The leader re-sends its term every RESEND_AFTER s: the end drops the copies silently (counted, they would
    be logged as rejections every second of a slow round)."""
    end = Driven(3)
    end.sense(0.0, index=3)
    end.state(2, 0.0, p=P_PREV)
    assert len(commands(end.msg(K.term(), term(3), 0.0), 3)) == 1
    assert end.msg(K.term(), term(3), D.RESEND_AFTER) == []
    assert end.msg(K.sense(3), sense(index=3), D.RESEND_AFTER) == []
    assert end.core.rejects.total == 0 and end.core.commands == 1


def test_a_realtime_new_run_holds_no_term_of_the_run_before() -> None:
    end = Driven(3, "realtime")
    for t in range(3):
        end.sense(0.01 * t, index=3, tick=t, realtime=True)
        end.msg(K.term(), term(3, tick=t), 0.01 * t)
    later = 0.02 + 2 * D.RESTART_AFTER
    (cmd,) = commands(end.sense(later, index=3, realtime=True), 3)  # a plant started again: round (0, 0)
    assert not cmd.with_term
    assert_command(cmd, paper_command(P_MINE, REL, None, None))


def test_the_null_turn_takes_no_junction_across_a_bridge() -> None:
    """Shape continuity turns a frame by the junctions it shares with its adjacent neighbours: a neighbour across a
    bridged gap shares none with it."""
    bridged = Driven(3, shape_gain=5.0)
    bridged.live(K.alive(2), False, 0.0)
    bridged.sense(0.0, index=3, n=4, prev_index=1, next_index=4)
    bridged.state(1, 0.0)
    (cmd,) = commands(bridged.state(4, 0.0), 3)
    alone = Driven(3, shape_gain=5.0)  # the same junction after it, none before
    alone.sense(0.0, index=3, n=4, has_prev=False)
    (ref,) = commands(alone.state(4, 0.0), 3)
    assert len(cmd.null_omega) == 3 and any(cmd.null_omega)
    assert list(cmd.null_omega) == list(ref.null_omega)


def test_the_null_turn_rides_on_stage_0_commands_only() -> None:
    """The plant turns each frame once per step, by the stage-0 command's turn; later RK4 stages carry none."""
    agent = Driven(2, shape_gain=5.0)
    for stage in (0, 1):
        agent.sense(0.0, stage=stage)
        agent.state(1, 0.0, stage=stage)
        agent.state(3, 0.0, stage=stage)
    first, second = agent.cmds()
    assert (first.stage, second.stage) == (0, 1)
    assert len(first.null_omega) == 3 and list(second.null_omega) == []


def test_a_realtime_new_run_takes_its_neighbours_ticks_afresh() -> None:
    """A plant started again after RESTART_AFTER s of quiet: a neighbour's states of the new run count, though its
    last state of the old run came later than the plant's last sense (its quiet is shorter)."""
    agent = Driven(2, "realtime")
    for t in range(3):
        agent.sense(0.01 * t, tick=t, realtime=True)
    t0 = 0.02
    agent.state(1, t0 + D.RESTART_AFTER / 2, tick=2)  # late, as realtime states are
    new = t0 + 1.25 * D.RESTART_AFTER
    agent.sense(new, realtime=True)  # the new run's round (0, 0)
    agent.state(1, new, p=[0.5, 0.5, 0.5])  # the new run's state of round 0
    assert agent.core.rejects.by_reason == {}
    (cmd,) = commands(agent.sense(new + 0.01, tick=1, realtime=True))
    assert_command(cmd, paper_command(P_MINE, REL, [0.5, 0.5, 0.5], None))


def test_a_realtime_new_leaders_terms_start_afresh() -> None:
    end = Driven(3, "realtime")
    end.sense(0.0, index=3, realtime=True)
    end.msg(K.term(), term(3, tick=10), 0.001)  # the old leader's newest
    end.live(K.leader_alive(), False, 0.002)
    end.live(K.leader_alive(), True, 0.003)
    end.msg(K.term(), term(3, tick=2, u=[0.1, 0.0, 0.0]), 0.004)  # whatever tick the new leader sends first
    assert end.core.rejects.by_reason == {}
    (cmd,) = commands(end.sense(0.01, index=3, tick=2, realtime=True), 3)
    assert cmd.with_term
    assert_command(cmd, paper_command(P_MINE, REL, None, None, [0.1, 0.0, 0.0]))


def test_a_new_run_forgets_the_old_runs_states_of_every_round_after_0_0() -> None:
    """A run stopped in tick 0's second RK4 stage and started again: the new run's stage-1 states are its own."""
    agent = Driven(2)
    agent.sense(0.0)
    agent.state(1, 0.0)
    agent.state(3, 0.0)
    agent.sense(0.0, stage=1)
    agent.state(1, 0.0, stage=1, p=[9.0, 9.0, 9.0])  # the old run's
    later = 2 * D.RESTART_AFTER
    agent.sense(later)  # round (0, 0) of a new run
    agent.state(1, later)
    agent.state(3, later)
    agent.sense(later, stage=1)
    agent.state(1, later, stage=1, p=[0.5, 0.5, 0.5])
    (cmd,) = commands(agent.state(3, later, stage=1))
    assert (cmd.tick, cmd.stage) == (0, 1)
    assert_command(cmd, paper_command(P_MINE, REL, [0.5, 0.5, 0.5], P_NEXT))
