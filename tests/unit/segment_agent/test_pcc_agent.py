"""Segment i realising the law on a PCC plant (segment_agent/core.py, segment_agent/realise.py; docs/design.md,
"PCC plant"), driven input by input with explicit times: what it waits for, what it sends, the relay it
carries, and the recovery of a relayed state that never arrived.
"""

from __future__ import annotations

import json
import logging
import math
from typing import Any

import pytest
from fuzzing import rot_z

from bus_config import defaults as D
from bus_config.node.core import Outputs, Publish
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from segment_agent import realise
from segment_agent.core import AgentCore
from segment_agent.local_law import segment_command_floats

K = Keys("arm")
P1, P2, P3 = [0.95, 0.15, 0.0], [0.9, 0.25, 0.0], [0.85, 0.3, 0.0]
REL = rot_z(0.3).reshape(-1).tolist()


def agent(i: int, realise_mode: str) -> AgentCore:
    core = AgentCore(i, "lockstep", realise=realise_mode, log=logging.getLogger(f"test.pcc{i}"))
    core.start(0.0)
    return core


def sense(i: int, p: list[float], tick: int = 0, n: int = 3) -> bytes:
    return codec.encode_sense(tick, 0, i, tick * 0.01, p, REL, i > 1, i < n, i == n)


def published(outs: Outputs, key: str) -> list[Any]:
    kind = key.rsplit("/", 1)[1]
    return [codec.decode(kind, o.payload) for o in outs if type(o) is Publish and o.key == key]


def test_exact_waits_for_the_upstream_relayed_state_and_realises_against_it() -> None:
    a2 = agent(2, "exact")
    outs = a2.on_message(K.sense(2), sense(2, P2), 0.0)
    outs += a2.on_message(K.state(1), codec.encode_state(0, 0, 1, P1, REL), 0.0)
    outs += a2.on_message(K.state(3), codec.encode_state(0, 0, 3, P3, REL), 0.0)
    assert not published(outs, K.cmd(2))  # both states in, but not segment 1's relay of the round
    r1 = 0.375
    outs = a2.on_message(K.state(1), codec.encode_state(0, 0, 1, P1, REL, relay=r1, relayed=True), 0.0)
    [cmd] = published(outs, K.cmd(2))
    v, w = segment_command_floats(P2, REL, (P1, REL), (P3, REL))
    assert (cmd.length_rate, cmd.bend_rate, cmd.damping) == realise.realise(P2, v, w, r1)
    assert cmd.frame_rate == r1 and list(cmd.v) == v and list(cmd.omega) == w
    [relayed] = published(outs, K.state(2))  # with the command: the state again, marked, with this round's relay
    assert relayed.relayed and relayed.relay == r1 + cmd.bend_rate and list(relayed.p) == P2


def test_late_takes_the_relay_in_the_upstream_state_and_carries_its_own_to_the_next_round() -> None:
    a2 = agent(2, "late")
    outs = a2.on_message(K.sense(2), sense(2, P2), 0.0)
    [first] = published(outs, K.state(2))
    assert first.relay == 0.0  # round 0: nothing realised yet
    r1 = -0.25
    outs = a2.on_message(K.state(1), codec.encode_state(0, 0, 1, P1, REL, relay=r1), 0.0)
    outs += a2.on_message(K.state(3), codec.encode_state(0, 0, 3, P3, REL), 0.0)
    [cmd] = published(outs, K.cmd(2))
    assert cmd.frame_rate == r1 and not [s for s in published(outs, K.state(2)) if s.relayed]
    [nxt] = published(a2.on_message(K.sense(2), sense(2, P2, tick=1), 0.01), K.state(2))
    assert nxt.relay == r1 + cmd.bend_rate and not nxt.relayed


@pytest.mark.parametrize("realise_mode", ["exact", "late", "naive"])
def test_the_first_segment_turns_with_no_frame_before_it(realise_mode: str) -> None:
    a1 = agent(1, realise_mode)
    outs = a1.on_message(K.sense(1), sense(1, P1), 0.0)
    outs += a1.on_message(K.state(2), codec.encode_state(0, 0, 2, P2, REL), 0.0)
    [cmd] = published(outs, K.cmd(1))
    v, w = segment_command_floats(P1, REL, None, (P2, REL))
    assert cmd.frame_rate == 0.0
    assert (cmd.length_rate, cmd.bend_rate) == realise.realise(P1, v, w, 0.0, naive=realise_mode == "naive")[:2]
    assert bool(published(outs, K.state(1))[-1].relayed) is (realise_mode == "exact")


def test_a_dead_upstream_neighbour_relays_nothing() -> None:
    a2 = agent(2, "exact")
    a2.on_liveliness(K.alive(1), True, 0.0)
    outs = a2.on_message(K.sense(2), sense(2, P2), 0.0)
    outs += a2.on_message(K.state(3), codec.encode_state(0, 0, 3, P3, REL), 0.0)
    assert not published(outs, K.cmd(2))
    [cmd] = published(a2.on_liveliness(K.alive(1), False, 0.0), K.cmd(2))
    assert cmd.frame_rate == 0.0


def test_a_lost_relayed_state_is_recovered_by_the_waiting_re_send() -> None:
    """Segment 3 never got 2's relayed state (it was sent before their link was up): it re-sends its own
    state marked waiting after RESEND_AFTER; 2 answers with its relayed state, and 3 commands."""
    a2, a3 = agent(2, "exact"), agent(3, "exact")
    outs2 = a2.on_message(K.sense(2), sense(2, P2), 0.0)
    outs2 += a2.on_message(K.state(1), codec.encode_state(0, 0, 1, P1, REL, relay=0.0, relayed=False), 0.0)
    outs2 += a2.on_message(K.state(1), codec.encode_state(0, 0, 1, P1, REL, relay=0.1, relayed=True), 0.0)
    outs2 += a2.on_message(K.state(3), codec.encode_state(0, 0, 3, P3, REL), 0.0)
    [cmd2] = published(outs2, K.cmd(2))
    plain2 = next(o.payload for o in outs2 if type(o) is Publish and o.key == K.state(2))
    outs3 = a3.on_message(K.sense(3), sense(3, P3), 0.0)
    outs3 += a3.on_message(K.state(2), plain2, 0.0)  # the plain state arrives; its relayed copy is lost
    outs3 += a3.on_message(K.term(), codec.encode_term(0, 0, 3, [0.1, -0.1, 0.0]), 0.0)
    assert not published(outs3, K.cmd(3))
    resend = a3.on_timer(D.RESEND_AFTER + 1e-3)
    [waiting] = [o.payload for o in resend if type(o) is Publish and o.key == K.state(3)]
    assert codec.decode("state", waiting).waiting
    answer = a2.on_message(K.state(3), waiting, D.RESEND_AFTER + 2e-3)
    [again] = published(answer, K.state(2))
    assert again.relayed and again.relay == 0.1 + cmd2.bend_rate
    [cmd3] = published(a3.on_message(K.state(2), answer[0].payload, D.RESEND_AFTER + 3e-3), K.cmd(3))
    assert cmd3.frame_rate == again.relay


def test_an_agent_on_a_pcc_plant_runs_no_null_space_turn_and_says_how_it_realises() -> None:
    a2 = AgentCore(2, "lockstep", shape_gain=5.0, realise="late", log=logging.getLogger("test.pcc"))
    assert a2.shape_gain == 0.0  # a PCC robot's arcs are continuous by their kinematics
    a2.start(0.0)
    [join] = published(a2._announce_join(), K.event())
    assert json.loads(join.detail)["realise"] == "late"
    with pytest.raises(ValueError, match="realise"):
        AgentCore(2, realise="sideways")


def test_no_sense_and_term_the_codec_admits_make_a_command_that_is_not_finite() -> None:
    """A chord past any run's and a term past a command's limit are refused; at the bounds (a chord of 1e12 cm,
    where J_f's normal matrix loses every digit) a realisation that fails holds the segment still, counted."""
    a1 = agent(1, "exact")
    beyond = a1.on_message(K.sense(1), codec.encode_sense(0, 0, 1, 0.0, [1e200, 1e200, 0.0], REL, False, False,
                                                            True), 0.0)
    assert beyond == [] and a1.rejects.by_reason == {"range": 1}
    big = [D.MAX_POSITION, D.MAX_POSITION, 0.0]
    outs = a1.on_message(K.sense(1), codec.encode_sense(0, 0, 1, 0.0, big, REL, False, False, True), 0.0)
    outs += a1.on_message(K.term(), codec.encode_term(0, 0, 1, [D.MAX_CMD_RATE, -D.MAX_CMD_RATE, 0.0]), 0.0)
    [cmd] = published(outs, K.cmd(1))
    assert all(map(math.isfinite, (cmd.length_rate, cmd.bend_rate, cmd.frame_rate, cmd.damping)))
    assert a1.rejects.by_reason == {"range": 1, "nonfinite": 1}  # the realisation at the bounds overflows ...
    assert (cmd.length_rate, cmd.bend_rate, cmd.frame_rate) == (0.0, 0.0, 0.0)  # ... and holds the segment still


# ------------------------------------------------------------------ the plant's kind, followed


def said(i: int, p: list[float], pcc: bool | None, tick: int = 0, n: int = 3, realise: str | None = None,
         realtime: bool = False) -> bytes:
    """A sense whose plant says its kind (``pcc``; None: a plant that does not say it) and, on a PCC plant, the
    run's realisation (None: it does not say)."""
    return codec.encode_sense(tick, 0, i, tick * 0.01, p, REL, i > 1, i < n, i == n, i - 1, 0 if i == n else i + 1,
                              realtime=realtime, pcc=pcc, realise=realise)


def round_of(a2: AgentCore, tick: int, pcc: bool | None, relay: float | None = None) -> list[Any]:
    """Agent 2's command of ``tick``: its sense, both states, and segment 1's relayed state if ``relay``."""
    outs = a2.on_message(K.sense(2), said(2, P2, pcc, tick), tick * 0.01)
    outs += a2.on_message(K.state(1), codec.encode_state(tick, 0, 1, P1, REL), tick * 0.01)
    outs += a2.on_message(K.state(3), codec.encode_state(tick, 0, 3, P3, REL), tick * 0.01)
    if relay is not None:
        outs += a2.on_message(K.state(1), codec.encode_state(tick, 0, 1, P1, REL, relay=relay, relayed=True),
                              tick * 0.01)
    return published(outs, K.cmd(2))


def test_an_agent_started_for_the_papers_plant_follows_a_pcc_plants_senses_and_back() -> None:
    """The plant's kind is in every sense: an agent started for the paper's plant (``realise`` "") realises the law
    as the arc's two rates once a sense says the plant is a PCC robot's (with its ``pcc_realise``, the same
    equation as an agent started for it), announces it, and sends ``(v, omega)`` with its shape term again once
    a sense says the paper's; a sense that says nothing leaves it as it is."""
    a2 = AgentCore(2, "lockstep", shape_gain=5.0, log=logging.getLogger("test.follow"))
    a2.start(0.0)
    v, w = segment_command_floats(P2, REL, (P1, REL), (P3, REL))
    [cmd] = round_of(a2, 0, None)
    assert not cmd.HasField("length_rate") and len(cmd.null_omega) == 3  # the paper's plant, its shape term
    outs = a2.on_message(K.sense(2), said(2, P2, True, 1), 0.01)
    [event] = [e for e in published(outs, K.event()) if e.kind == "plant"]
    assert json.loads(event.detail) == {"plant": "pcc", "realise": D.REALISE}
    outs += a2.on_message(K.state(1), codec.encode_state(1, 0, 1, P1, REL), 0.01)
    outs += a2.on_message(K.state(3), codec.encode_state(1, 0, 3, P3, REL), 0.01)
    assert not published(outs, K.cmd(2))  # exact: it waits for segment 1's relay, as an agent started for it does
    r1 = 0.375
    [cmd] = published(a2.on_message(K.state(1), codec.encode_state(1, 0, 1, P1, REL, relay=r1, relayed=True), 0.01),
                      K.cmd(2))
    assert (cmd.length_rate, cmd.bend_rate, cmd.damping) == realise.realise(P2, v, w, r1)
    assert len(cmd.null_omega) == 0  # a PCC robot's arcs are tangent by their kinematics: no null turn
    [cmd] = round_of(a2, 2, None, relay=r1)  # a sense that does not say: still PCC
    assert cmd.HasField("length_rate")
    outs = a2.on_message(K.sense(2), said(2, P2, False, 3), 0.03)
    assert [json.loads(e.detail) for e in published(outs, K.event()) if e.kind == "plant"] == [
        {"plant": "kinematic", "realise": ""}]
    outs += a2.on_message(K.state(1), codec.encode_state(3, 0, 1, P1, REL), 0.03)
    outs += a2.on_message(K.state(3), codec.encode_state(3, 0, 3, P3, REL), 0.03)
    [cmd] = published(outs, K.cmd(2))
    assert not cmd.HasField("length_rate") and len(cmd.null_omega) == 3
    assert (list(cmd.v), list(cmd.omega)) == (v, w)


@pytest.mark.parametrize("own", ["exact", "late"])
@pytest.mark.parametrize("run", ["exact", "late", None])
def test_a_relay_that_comes_before_the_sense_saying_pcc_is_kept(own: str, run: str | None) -> None:
    """Segment 1's states can reach agent 2 before agent 2's own first sense says the plant is a PCC robot's and
    the run's realisation (``run``; None: not said, the agent's ``own`` then): their relay is kept whatever the
    agent realised then, so the round needs no re-send, and it is the one of the realisation followed."""
    a2 = AgentCore(2, "lockstep", pcc_realise=own, log=logging.getLogger("test.follow"))
    a2.start(0.0)
    realise_mode = run or own
    r1 = -0.125
    early = codec.encode_state(5, 0, 1, P1, REL, relay=r1 if realise_mode == "late" else 0.0)
    outs = a2.on_message(K.state(1), early, 0.05)
    if realise_mode == "exact":
        outs += a2.on_message(K.state(1), codec.encode_state(5, 0, 1, P1, REL, relay=r1, relayed=True), 0.05)
    outs += a2.on_message(K.state(3), codec.encode_state(5, 0, 3, P3, REL), 0.05)
    outs += a2.on_message(K.sense(2), said(2, P2, True, 5, realise=run), 0.05)
    [cmd] = published(outs, K.cmd(2))
    assert cmd.frame_rate == r1 and a2.realise == realise_mode


def test_an_agent_takes_the_runs_realisation_from_the_sense_not_its_own_flag() -> None:
    """An agent started ``--realise exact`` in a late run: it realises late (it takes the rate segment 1's state
    carries, and sends no relayed state), and says so once; an exact agent below a late one would have waited for a
    relayed state never sent."""
    a2 = AgentCore(2, "lockstep", realise="exact", log=logging.getLogger("test.follow"))
    a2.start(0.0)
    r1 = 0.25
    outs = a2.on_message(K.sense(2), said(2, P2, True, 3, realise="late"), 0.03)
    [event] = [e for e in published(outs, K.event()) if e.kind == "plant"]
    assert json.loads(event.detail) == {"plant": "pcc", "realise": "late"}
    outs += a2.on_message(K.state(1), codec.encode_state(3, 0, 1, P1, REL, relay=r1), 0.03)
    outs += a2.on_message(K.state(3), codec.encode_state(3, 0, 3, P3, REL), 0.03)
    [cmd] = published(outs, K.cmd(2))
    v, w = segment_command_floats(P2, REL, (P1, REL), (P3, REL))
    assert cmd.frame_rate == r1 and (cmd.length_rate, cmd.bend_rate, cmd.damping) == realise.realise(P2, v, w, r1)
    assert not [st for st in published(outs, K.state(2)) if st.relayed]


def test_a_sense_with_a_realisation_no_agent_knows_is_refused() -> None:
    a2 = AgentCore(2, "lockstep", log=logging.getLogger("test.follow"))
    a2.start(0.0)
    bad = said(2, P2, True, 0, realise="sideways")
    with pytest.raises(codec.BadMessage, match="realise 'sideways' is none of exact, late, naive"):
        codec.decode("sense", bad, index=2)
    assert a2.on_message(K.sense(2), bad, 0.0) == [] and a2.realise == "" and a2.rejects.total == 1


def test_an_agent_refuses_a_realisation_it_does_not_know() -> None:
    with pytest.raises(ValueError, match="pcc_realise"):
        AgentCore(2, pcc_realise="sideways")


@pytest.mark.parametrize(("started", "kind"), [("late", False), ("", True)])
def test_the_join_event_says_what_a_replay_needs_whichever_kind_the_agent_follows_later(
        started: str, kind: bool) -> None:
    """The join event may go out before the first sense or after it: either way it says the gain the agent runs on
    the paper's plant (not the 0 it runs on a PCC robot's) and the realisation it follows a PCC plant with, which
    with the sense's kind are what a replay of any of its commands needs."""
    for first_sense in (False, True):
        a2 = AgentCore(2, "lockstep", shape_gain=2.0, realise=started, pcc_realise="late",
                       log=logging.getLogger("test.join"))
        a2.start(0.0)
        if first_sense:
            a2.on_message(K.sense(2), said(2, P2, kind), 0.0)
        (join,) = [e for e in published(a2.on_matched(K.event(), 0.1), K.event()) if e.kind == "join"]
        detail = json.loads(join.detail)
        assert (detail["shape_gain"], detail["pcc_realise"]) == (2.0, "late"), (first_sense, detail)


def test_senses_that_keep_flipping_the_plants_kind_flood_neither_the_log_nor_the_bus(
        caplog: pytest.LogCaptureFixture) -> None:
    """Each flip is followed (each round's command is of the kind its sense says), but only the first two changes and
    then every power of two are logged and announced: 7 of 64."""
    a2 = AgentCore(2, "lockstep", pcc_realise="late", log=logging.getLogger("test.flip"))
    a2.start(0.0)
    announced, kinds = 0, []
    with caplog.at_level("WARNING", logger="test.flip"):
        for tick in range(64):
            outs = a2.on_message(K.sense(2), said(2, P2, tick % 2 == 0, tick), 0.0)
            outs += a2.on_message(K.state(1), codec.encode_state(tick, 0, 1, P1, REL), 0.0)
            outs += a2.on_message(K.state(3), codec.encode_state(tick, 0, 3, P3, REL), 0.0)
            [cmd] = published(outs, K.cmd(2))
            kinds.append(cmd.HasField("length_rate"))
            announced += sum(e.kind == "plant" for e in published(outs, K.event()))
    assert kinds == [tick % 2 == 0 for tick in range(64)]
    assert announced == caplog.text.count("this agent follows it") == 7  # changes 1, 2, 4, 8, 16, 32, 64
    assert "change 64 of the plant's mode or kind" in caplog.text


# ------------------------------------------------------------------ the relays kept, by round and newest


def late_agent(mode: str = "lockstep") -> AgentCore:
    a2 = AgentCore(2, mode, pcc_realise="late", log=logging.getLogger("test.carried"))
    a2.start(0.0)
    return a2


def test_lockstep_late_takes_the_rate_of_its_rounds_state_not_the_newest() -> None:
    """Segment 1 a round ahead (its state of round 6 in before segment 3's of round 5): round 5's command takes the
    rate segment 1's state of round 5 carried."""
    a2 = late_agent()
    outs = a2.on_message(K.sense(2), said(2, P2, True, 5, realise="late"), 0.05)
    outs += a2.on_message(K.state(1), codec.encode_state(5, 0, 1, P1, REL, relay=0.25), 0.05)
    outs += a2.on_message(K.state(1), codec.encode_state(6, 0, 1, P1, REL, relay=-0.5), 0.05)
    outs += a2.on_message(K.state(3), codec.encode_state(5, 0, 3, P3, REL), 0.05)
    [cmd] = published(outs, K.cmd(2))
    assert (cmd.tick, cmd.frame_rate) == (5, 0.25)


def test_realtime_late_takes_the_newest_rate_even_once_it_is_zero() -> None:
    """A rate of 0 after a rate that was not is kept too (the newest is what a realtime agent takes)."""
    a2 = late_agent("realtime")
    a2.on_message(K.state(1), codec.encode_state(5, 0, 1, P1, REL, relay=0.25), 0.05)
    a2.on_message(K.state(1), codec.encode_state(6, 0, 1, P1, REL, relay=0.0), 0.06)
    a2.on_message(K.state(3), codec.encode_state(6, 0, 3, P3, REL), 0.06)
    [cmd] = published(a2.on_message(K.sense(2), said(2, P2, True, 6, realise="late", realtime=True), 0.06), K.cmd(2))
    assert cmd.frame_rate == 0.0


def test_a_neighbour_gone_or_a_new_run_takes_its_carried_rate_with_it() -> None:
    """Realtime: a neighbour whose token went, and came back, has carried no rate since (0 until its next state);
    a new run forgets the old run's rates."""
    a2 = late_agent("realtime")
    a2.on_message(K.state(1), codec.encode_state(5, 0, 1, P1, REL, relay=0.25), 0.05)
    a2.on_liveliness(K.alive(1), False, 0.06)
    a2.on_liveliness(K.alive(1), True, 0.07)
    a2.on_message(K.state(3), codec.encode_state(6, 0, 3, P3, REL), 0.07)
    assert a2.latest_carried == {}
    other = late_agent()
    other.on_message(K.sense(2), said(2, P2, True, 5, realise="late"), 0.05)
    other.on_message(K.state(1), codec.encode_state(5, 0, 1, P1, REL, relay=0.25), 0.05)
    other.on_message(K.sense(2), said(2, P2, True, 0, realise="late"), 0.05 + D.RESTART_AFTER + 1)  # a new run
    assert other.latest_carried == {} and all(not buf for buf in other.carried.values())


def test_a_relayed_first_copy_before_the_first_sense_is_kept_and_not_taken_for_a_carried_rate() -> None:
    """The plain state lost: segment 1's state marked relayed comes first, before agent 2's own first sense says the
    run is exact; it is the round's relay (no re-send needed), and no late rate."""
    a2 = AgentCore(2, "lockstep", log=logging.getLogger("test.carried"))  # started for the paper's plant
    a2.start(0.0)
    outs = a2.on_message(K.state(1), codec.encode_state(5, 0, 1, P1, REL, relay=0.375, relayed=True), 0.05)
    outs += a2.on_message(K.state(3), codec.encode_state(5, 0, 3, P3, REL), 0.05)
    outs += a2.on_message(K.sense(2), said(2, P2, True, 5, realise="exact"), 0.05)
    [cmd] = published(outs, K.cmd(2))
    assert cmd.frame_rate == 0.375 and a2.latest_carried == {}
