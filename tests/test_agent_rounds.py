"""A lockstep round whose state message was lost: the waiting neighbour repeats itself, and is answered.

A state published before the link to a neighbour is up never reaches that
neighbour, which then waits in its round and re-sends its own state, marked
``waiting``, after RESEND_AFTER and then after twice as long each time.  The
agent that sees such a re-send of its current round sends its own state of that
round again, unmarked, at most once per RESEND_AFTER per neighbour; an unmarked
copy (an answer) is never answered.
"""

from __future__ import annotations

import logging
import time

from fuzzing import FakeBus, valid

from bus_config.wire import codec, keys

K = keys.Keys("arm")
LOG = logging.getLogger("agent-rounds")


def _middle_agent_done_with_round_zero():
    from segment_agent.process import Agent

    bus = FakeBus("seg2")
    agent = Agent(bus, 2, "lockstep", LOG)
    agent.handle("sense", (K.sense(2), valid("sense", tick=0, index=2, n=3)))
    for j in (1, 3):
        agent.handle("state", (K.state(j), valid("state", tick=0, index=j, n=3)))
    return agent, bus


def _states(bus: FakeBus) -> list[bytes]:
    return [payload for key, payload in bus.published if key == K.state(2)]


def test_a_repeated_state_of_the_current_round_is_answered_with_mine() -> None:
    from segment_agent.process import RESEND_AFTER

    agent, bus = _middle_agent_done_with_round_zero()
    assert [k for k, _ in bus.published].count(K.cmd(2)) == 1  # round 0 is done here
    mine = _states(bus)
    assert len(mine) == 1

    agent.handle("state", (K.state(1), valid("state", tick=0, index=1, n=3, waiting=True)))  # 1 still waits
    assert _states(bus) == mine * 2  # my state of round 0 again, byte for byte (unmarked)
    assert codec.decode("state", _states(bus)[-1], index=2).tick == 0

    agent.handle("state", (K.state(1), valid("state", tick=0, index=1, n=3, waiting=True)))  # at once: rate-limited
    assert len(_states(bus)) == 2
    agent.handle("state", (K.state(3), valid("state", tick=0, index=3, n=3, waiting=True)))  # its own limit
    assert len(_states(bus)) == 3

    time.sleep(RESEND_AFTER * 1.5)
    agent.handle("state", (K.state(1), valid("state", tick=0, index=1, n=3, waiting=True)))
    assert len(_states(bus)) == 4
    assert [k for k, _ in bus.published].count(K.cmd(2)) == 1  # answering never sends a second command
    assert agent.answers == 3
    assert agent.rejects.by_reason == {}  # a repeat is not a bad message


def test_an_answer_is_not_answered() -> None:
    """An unmarked copy of the current round is a neighbour's answer, not a neighbour that waits: answering it
    made two agents in a stalled round send each other their states every RESEND_AFTER (N = 100 collapsed)."""
    from segment_agent.process import RESEND_AFTER

    agent, bus = _middle_agent_done_with_round_zero()
    sent = len(_states(bus))
    for _ in range(3):
        time.sleep(RESEND_AFTER * 1.5)
        agent.handle("state", (K.state(1), valid("state", tick=0, index=1, n=3)))
    assert len(_states(bus)) == sent and agent.answers == 0


def test_a_first_copy_marked_waiting_is_answered_too() -> None:
    """The neighbour's first copy was lost and its re-send is the first to arrive: it may lack mine as well."""
    from segment_agent.process import Agent

    bus = FakeBus("seg2")
    agent = Agent(bus, 2, "lockstep", LOG)
    agent.handle("sense", (K.sense(2), valid("sense", tick=0, index=2, n=3)))
    agent.handle("state", (K.state(1), valid("state", tick=0, index=1, n=3, waiting=True)))
    assert len(_states(bus)) == 2 and agent.answers == 1


def test_a_stuck_agent_re_sends_marked_and_ever_less_often() -> None:
    """resend_if_stuck: the re-sent state is marked ``waiting``, and the wait doubles (capped) within a round."""
    from segment_agent.process import MAX_RESEND_GAP, RESEND_AFTER, Agent

    bus = FakeBus("seg2")
    agent = Agent(bus, 2, "lockstep", LOG)
    agent.handle("sense", (K.sense(2), valid("sense", tick=0, index=2, n=3)))  # waits for 1 and 3
    agent.resend_if_stuck()
    assert len(_states(bus)) == 1  # not yet: RESEND_AFTER has not passed
    gaps = []
    for _ in range(6):
        agent.state_sent -= agent.resend_gap + 1e-3  # as if that long had passed
        gaps.append(agent.resend_gap)
        agent.resend_if_stuck()
    resent = [codec.decode("state", b, index=2) for b in _states(bus)[1:]]
    assert len(resent) == 6 and all(m.waiting and m.tick == 0 for m in resent)
    assert not codec.decode("state", _states(bus)[0], index=2).waiting  # the round's first copy is not marked
    assert gaps == [min(RESEND_AFTER * 2**k, MAX_RESEND_GAP) for k in range(6)]
    agent.handle("sense", (K.sense(2), valid("sense", tick=1, index=2, n=3)))  # a new round starts afresh
    assert agent.resend_gap == RESEND_AFTER


def test_a_repeat_of_an_older_round_is_not_answered() -> None:
    from segment_agent.process import RESEND_AFTER

    agent, bus = _middle_agent_done_with_round_zero()
    agent.handle("sense", (K.sense(2), valid("sense", tick=1, index=2, n=3)))  # round 1 begins
    sent = len(_states(bus))
    time.sleep(RESEND_AFTER * 1.5)
    agent.handle("state", (K.state(1), valid("state", tick=0, index=1, n=3, waiting=True)))  # a late copy of round 0
    assert len(_states(bus)) == sent
    assert agent.answers == 0


def _cmds(bus: FakeBus) -> list[bytes]:
    return [payload for key, payload in bus.published if key == K.cmd(2)]


def test_an_agent_follows_the_timing_mode_its_senses_carry() -> None:
    """The plant is the clock: an agent started in the other mode takes the plant's, both ways round."""
    from segment_agent.process import Agent

    bus = FakeBus("seg2")
    agent = Agent(bus, 2, "realtime", LOG)  # a realtime agent under a lockstep plant
    agent.handle("sense", (K.sense(2), valid("sense", tick=0, index=2, n=3)))
    assert agent.mode == "lockstep"
    assert _cmds(bus) == []  # it waits for its neighbours' states of round 0, as lockstep must
    agent.handle("state", (K.state(1), valid("state", tick=0, index=1, n=3)))
    assert _cmds(bus) == []
    agent.handle("state", (K.state(3), valid("state", tick=0, index=3, n=3)))
    assert len(_cmds(bus)) == 1

    bus = FakeBus("seg2")
    agent = Agent(bus, 2, "lockstep", LOG)  # a lockstep agent under a realtime plant
    agent.handle("sense", (K.sense(2), valid("sense", tick=0, index=2, n=3, realtime=True)))
    assert agent.mode == "realtime"
    assert len(_cmds(bus)) == 1  # at once, from the newest data at hand
    modes = [codec.decode("event", payload) for key, payload in bus.published if key == K.event()]
    assert [e.kind for e in modes if e.kind == "mode"] == ["mode"]
