"""The tip leader's protocol (tip_leader/core.py) driven tip by tip with explicit times: the term of eq. 6,
the switching of eq. 7-9 on stage 0 only, term re-sends, new runs, resuming at the nearest waypoint, targets."""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np
import pytest
from fuzzing import rot_z

from bus_config import defaults as D
from bus_config.node.core import Outputs, Publish, Subscribe, Token, Watch
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from tip_leader.core import LeaderCore

K = Keys("arm")
GAIN, GAMMA = 0.764, 0.01
WAYPOINTS = np.array([[1.0, 2.0, 0.5], [-1.0, 3.0, 0.0], [0.5, 3.5, -0.5], [2.0, 1.0, 1.0]])
R_END = rot_z(0.7) @ np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.4), -np.sin(0.4)], [0.0, np.sin(0.4), np.cos(0.4)]])


def tip(tick: int, at: np.ndarray | list[float], stage: int = 0, end: int = 5, segments: int = 5,
        r_end: np.ndarray = R_END, realtime: bool = False) -> bytes:
    return codec.encode_tip(tick, stage, tick * 0.01, at, r_end, segments, end, realtime)


def terms(outs: Outputs) -> list[Any]:
    return [codec.decode("term", o.payload) for o in outs if type(o) is Publish and o.key == K.term()]


def events(outs: Outputs, kind: str | None = None) -> list[Any]:
    found = [codec.decode("event", o.payload) for o in outs if type(o) is Publish and o.key == K.event()]
    return [e for e in found if kind is None or e.kind == kind]


def leader(waypoints: np.ndarray = WAYPOINTS, **kw: Any) -> LeaderCore:
    core = LeaderCore(waypoints, GAIN, GAMMA, log=logging.getLogger("test.leader"), **kw)
    core.start(0.0)
    return core


def paper_term(tip_at: np.ndarray, target: np.ndarray, r_end: np.ndarray = R_END) -> np.ndarray:
    """Eq. 6 by numpy's matrix product: ``u_N = -R_N^T K E`` with ``E = tip - target`` (eq. 5)."""
    return -(r_end.T @ (GAIN * (np.asarray(tip_at) - target)))


def test_start_declares_its_subscriptions_and_token() -> None:
    core = LeaderCore(WAYPOINTS, GAIN, GAMMA)
    assert core.start(0.0) == [Subscribe(K.tip(), keep=1), Subscribe(K.target()), Watch(K.recorder_alive()),
                               Token(K.leader_alive())]


def test_the_term_is_minus_r_end_transposed_k_e_for_the_live_end_segment() -> None:
    core = leader()
    at = np.array([0.3, 2.4, 0.9])
    (term,) = terms(core.on_message(K.tip(), tip(0, at, end=3), 0.0))
    assert term.index == 3  # the live end the tip names, not N
    assert np.allclose(term.u, paper_term(at, WAYPOINTS[0]), rtol=0, atol=4 * np.finfo(float).eps * GAIN * 3)
    assert term.waypoint == 0 and term.error == pytest.approx(np.linalg.norm(at - WAYPOINTS[0]), rel=1e-15)
    assert (term.tick, term.stage) == (0, 0)
    (term,) = terms(core.on_message(K.tip(), tip(0, at, stage=2, end=0, segments=4), 0.0))
    assert term.index == 4 and term.stage == 2  # no end named: the last segment


def test_switching_happens_on_stage_0_only() -> None:
    """Eq. 7-9: an RK4 plant's intermediate evaluation inside the gamma ball moves no target."""
    core = leader()
    near = WAYPOINTS[0] + np.array([GAMMA / 2, 0.0, 0.0])
    outs = core.on_message(K.tip(), tip(0, near, stage=1), 0.0)
    assert core.switcher.active == 0 and events(outs, "waypoint") == []
    (term,) = terms(outs)
    assert np.allclose(term.u, paper_term(near, WAYPOINTS[0]), rtol=0, atol=1e-16)

    outs = core.on_message(K.tip(), tip(1, near, stage=0), 0.01)
    assert core.switcher.active == 1 and core.switcher.reached == 1
    (switch,) = events(outs, "waypoint")
    assert json.loads(switch.detail) == {"reached": 0, "next": 1, "of": 4} and switch.tick == 1
    (term,) = terms(outs)  # this very tick's term is already toward the next waypoint
    assert term.waypoint == 1
    assert np.allclose(term.u, paper_term(near, WAYPOINTS[1]), rtol=0, atol=8 * np.finfo(float).eps)


def test_a_tip_just_outside_the_ball_does_not_switch() -> None:
    core = leader()
    core.on_message(K.tip(), tip(0, WAYPOINTS[0] + np.array([0.0, 0.0, GAMMA * 1.01])), 0.0)
    assert core.switcher.active == 0


def test_the_last_waypoint_is_held_after_it_is_reached() -> None:
    core = leader(WAYPOINTS[:1])
    outs = core.on_message(K.tip(), tip(0, WAYPOINTS[0]), 0.0)
    (switch,) = events(outs, "waypoint")
    assert json.loads(switch.detail)["next"] is None and core.switcher.active == 0 and core.switcher.done


def test_the_waypoints_are_announced_with_the_first_tip_and_again_to_a_late_recorder() -> None:
    core = leader()
    assert core.on_liveliness(K.recorder_alive(), True, 0.0) == []  # nothing announced yet
    (announce,) = events(core.on_message(K.tip(), tip(0, [0.0, 0.0, 5.0]), 0.0), "waypoints")
    detail = json.loads(announce.detail)
    assert detail["waypoints"] == WAYPOINTS.tolist() and detail["gain"] == GAIN and detail["gamma"] == GAMMA
    assert events(core.on_message(K.tip(), tip(1, [0.0, 0.0, 5.0]), 0.01), "waypoints") == []
    (again,) = events(core.on_liveliness(K.recorder_alive(), True, 0.02), "waypoints")
    assert json.loads(again.detail)["repeated"] is True and again.tick == 1


def test_a_long_waypoint_list_is_announced_in_parts_that_fit_an_event() -> None:
    many = np.column_stack([np.linspace(-3, 3, 400), np.linspace(1, 4, 400), np.zeros(400)])
    core = leader(many)
    parts = [json.loads(e.detail) for e in events(core.on_message(K.tip(), tip(0, [0.0, 0.0, 5.0]), 0.0))]
    assert len(parts) > 1 and all(len(json.dumps(p, separators=(",", ":"))) <= codec.MAX_STRING for p in parts)
    assert [point for p in parts for point in p["waypoints"]] == many.tolist()
    assert [p["start"] for p in parts] == [sum(len(q["waypoints"]) for q in parts[:k]) for k in range(len(parts))]


# ------------------------------------------------------------------ re-sends


def test_the_term_is_re_sent_on_the_timer_at_most_leader_max_resends_times() -> None:
    core = leader()
    (first,) = [o for o in core.on_message(K.tip(), tip(3, [0.0, 0.0, 5.0]), 0.3) if o.key == K.term()]
    assert core.timer == 0.3 + D.RESEND_AFTER
    assert core.on_timer(0.3 + D.RESEND_AFTER / 2) == [] and core.timer == 0.3 + D.RESEND_AFTER  # early: wait on
    sent = []
    while core.timer is not None:
        due = core.timer
        sent += core.on_timer(due)
        assert core.timer is None or core.timer == due + D.RESEND_AFTER
    assert sent == [first] * D.LEADER_MAX_RESENDS  # byte for byte the same term, then quiet
    assert core.resends == D.LEADER_MAX_RESENDS
    core.on_message(K.tip(), tip(4, [0.0, 0.0, 5.0]), 5.0)  # a new tip: a new term, and re-sends afresh
    assert core.resends == 0 and len(core.on_timer(5.0 + D.RESEND_AFTER)) == 1


def test_no_term_no_re_send() -> None:
    core = leader()
    assert core.timer == D.NO_SENSE_WARNING and core.on_timer(1.0) == []  # the timer is the quiet warning's


def test_a_leader_that_hears_no_tip_says_so_once(caplog: pytest.LogCaptureFixture) -> None:
    """As an agent says when no sense comes: the plant may be elsewhere (--connect), or wait for others."""
    core = leader()
    with caplog.at_level("WARNING", logger="test.leader"):
        assert core.on_timer(D.NO_SENSE_WARNING) == [] and core.timer is None
        core.on_timer(2 * D.NO_SENSE_WARNING)
    assert caplog.text.count("no tip from the plant within") == 1
    heard = leader()
    heard.on_message(K.tip(), tip(0, [0.0, 1.0, 0.0]), 0.5)
    assert heard.timer == 0.5 + D.RESEND_AFTER  # a tip came: no warning is due
    with caplog.at_level("WARNING", logger="test.leader"):
        while heard.timer is not None:
            heard.on_timer(heard.timer)
    assert caplog.text.count("no tip from the plant within") == 1


# ------------------------------------------------------------------ runs, resume, targets


def test_tick_zero_after_a_later_tick_starts_a_new_run_from_the_first_waypoint() -> None:
    core = leader()
    core.on_message(K.tip(), tip(0, WAYPOINTS[0]), 0.0)
    core.on_message(K.tip(), tip(5, WAYPOINTS[1]), 0.05)
    assert core.switcher.active == 2
    outs = core.on_message(K.tip(), tip(0, WAYPOINTS[2] + 1.0), 0.05 + 2 * D.RESTART_AFTER)  # a plant started again
    assert core.switcher.active == 0 and core.switcher.reached == 0
    assert len(events(outs, "waypoints")) == 1  # announced again, for the new run's recording
    (term,) = terms(outs)
    assert term.waypoint == 0 and core.rejects.total == 0


def test_a_tick_zero_without_a_pause_is_a_stale_replay() -> None:
    core = leader()
    core.on_message(K.tip(), tip(0, WAYPOINTS[0]), 0.0)
    core.on_message(K.tip(), tip(5, WAYPOINTS[1]), 0.05)
    assert terms(core.on_message(K.tip(), tip(0, [0.0, 0.0, 5.0]), 0.06)) == []
    assert core.switcher.active == 2 and core.rejects.by_reason == {"stale": 1}


@pytest.mark.parametrize("nearest", [0, 2, 3])
def test_a_resumed_leader_takes_up_the_waypoint_nearest_the_tip(nearest: int) -> None:
    core = leader(resume=True)
    at = WAYPOINTS[nearest] + np.array([0.2, -0.1, 0.05])  # nearest that one, outside its ball
    assert int(np.argmin(np.linalg.norm(WAYPOINTS - at, axis=1))) == nearest
    (term,) = terms(core.on_message(K.tip(), tip(40, at), 4.0))
    assert core.switcher.active == nearest and core.switcher.reached == nearest  # those before count as reached
    assert term.waypoint == nearest
    assert np.allclose(term.u, paper_term(at, WAYPOINTS[nearest]), rtol=0, atol=1e-15)
    other = (nearest + 1) % len(WAYPOINTS)
    core.on_message(K.tip(), tip(41, WAYPOINTS[other] + 0.1), 4.01)  # only the first tip resumes
    assert core.switcher.active == nearest


def test_a_sender_of_any_length_or_character_leaves_a_valid_event() -> None:
    """The sender may be up to MAX_STRING characters of anything; escaped as JSON it could outgrow an event."""
    core = leader()
    core.on_message(K.tip(), tip(7, [0.0, 0.0, 5.0]), 0.0)
    sender = "\x00" * codec.MAX_STRING
    outs = core.on_message(K.target(), codec.encode_target([[0.5, 0.5, 3.0]], 0.05, sender), 0.1)
    (target,) = events(outs, "target")
    codec.decode("event", codec.encode_event("target", "leader", detail=target.detail))  # a valid event
    assert json.loads(target.detail)["sender"] == "?" * codec.MAX_SENDER


def test_a_target_message_replaces_the_waypoints() -> None:
    core = leader()
    core.on_message(K.tip(), tip(7, [0.0, 0.0, 5.0]), 0.0)
    new = [[0.5, 0.5, 3.0], [1.0, 1.0, 2.0]]
    outs = core.on_message(K.target(), codec.encode_target(new, 0.05, "operator-ana"), 0.1)
    (target,) = events(outs, "target")
    assert json.loads(target.detail) == {"waypoints": 2, "gamma": 0.05, "sender": "operator-ana"}
    (announce,) = events(outs, "waypoints")
    assert json.loads(announce.detail)["waypoints"] == new and announce.tick == 7
    at = np.array([0.0, 0.0, 5.0])
    (term,) = terms(core.on_message(K.tip(), tip(8, at), 0.2))
    assert np.allclose(term.u, paper_term(at, np.array(new[0])), rtol=0, atol=1e-15)
    core.on_message(K.target(), codec.encode_target([1.0, 2.0, 3.0]), 0.3)  # gamma 0: the leader's is kept
    assert core.switcher.gamma == 0.05 and core.switcher.waypoints.tolist() == [[1.0, 2.0, 3.0]]


def test_a_target_beyond_the_workspace_bound_is_rejected_as_target() -> None:
    core = leader()
    assert core.on_message(K.target(), codec.encode_target([2 * D.MAX_COORD, 0.0, 0.0]), 0.0) == []
    assert core.rejects.by_reason == {"target": 1} and core.switcher.waypoints.tolist() == WAYPOINTS.tolist()


def test_a_term_no_agent_could_take_is_not_sent_and_the_tip_changes_nothing() -> None:
    """At the highest gain a tip 2000 cm off makes a term past a command's limit, which the agents would refuse:
    the leader sends none, and the refused tip changes nothing: the genuine tip of the same tick is answered and
    the waypoints are announced with it (they go out with the first tip taken); a term at the limit goes out."""
    core = LeaderCore(WAYPOINTS, D.MAX_GAIN, GAMMA)
    core.start(0.0)
    target = np.asarray(WAYPOINTS[0], dtype=float)
    far = target + np.array([2000.0, 0.0, 0.0])
    assert core.on_message(K.tip(), tip(1, far), 0.0) == []  # no term, no event
    assert core.rejects.by_reason == {"range": 1} and not core.announced
    at = target + np.array([0.0, 0.0, 0.999 * D.MAX_CMD_RATE / D.MAX_GAIN])
    outs = core.on_message(K.tip(), tip(1, at), 0.0)  # the genuine tip of tick 1: no duplicate
    (term,) = terms(outs)
    assert term.tick == 1 and max(map(abs, term.u)) <= D.MAX_CMD_RATE and term.error > 0
    events = [codec.decode("event", o.payload).kind for o in outs if type(o) is Publish and o.key == K.event()]
    assert "waypoints" in events and core.duplicates == 0


def test_a_refused_tip_at_a_waypoint_does_not_move_the_leader_on() -> None:
    """A tip inside waypoint 0's ball whose term (to waypoint 1, then) is refused leaves the leader on waypoint 0:
    the switch is made with the term only."""
    core = LeaderCore(WAYPOINTS, D.MAX_GAIN, GAMMA)
    core.start(0.0)
    core.on_message(K.tip(), tip(1, WAYPOINTS[0] + np.array([0.0, 0.0, 1.0])), 0.0)  # taken: |E| 1 cm
    assert core.switcher.active == 0
    forged = np.asarray(WAYPOINTS[0]) + np.array([0.0, 0.0, 0.5 * GAMMA])  # inside the ball...
    forged_tip = codec.encode_tip(2, 0, 0.02, forged, R_END, 5, 5, False)
    core.gain = 2 * D.MAX_CMD_RATE / (0.5 * GAMMA)  # ... but whose term (to waypoint 1) is past the limit
    assert terms(core.on_message(K.tip(), forged_tip, 0.0)) == [] and core.rejects.by_reason == {"range": 1}
    assert (core.switcher.active, core.switcher.reached) == (0, 0)


def test_a_message_on_another_key_is_rejected_as_key() -> None:
    core = leader()
    core.on_message(K.state(2), b"", 0.0)
    assert core.rejects.by_reason == {"key": 1}


@pytest.mark.parametrize("started, plant", [("lockstep", "realtime"), ("realtime", "lockstep")])
def test_a_leader_follows_the_timing_mode_its_tips_carry(started: str, plant: str) -> None:
    """The plant is the clock: a leader started with the other --mode takes the plant's from its first tip,
    says so once in an event, and its term is the same eq. 6 either way."""
    core = leader(mode=started)
    at = np.array([0.3, 2.4, 0.9])
    outs = core.on_message(K.tip(), tip(0, at, realtime=plant == "realtime"), 0.0)
    assert core.realtime is (plant == "realtime")
    assert [json.loads(e.detail) for e in events(outs, "mode")] == [{"mode": plant}]
    (term,) = terms(outs)
    np.testing.assert_array_equal(term.u, paper_term(at, WAYPOINTS[0]))
    again = core.on_message(K.tip(), tip(1, at, realtime=plant == "realtime"), 0.01)
    assert events(again, "mode") == [] and core.realtime is (plant == "realtime")


# ------------------------------------------------------------------ found by the mutation campaign


def test_tick_zero_after_tick_one_starts_a_new_run_too() -> None:
    """The shortest run before a new one: its tick 1 was the last tip the leader answered."""
    core = leader()
    core.on_message(K.tip(), tip(0, WAYPOINTS[0]), 0.0)
    core.on_message(K.tip(), tip(1, WAYPOINTS[1]), 0.01)
    assert core.switcher.active == 2
    outs = core.on_message(K.tip(), tip(0, [0.0, 0.0, 5.0]), 0.01 + 2 * D.RESTART_AFTER)
    assert (core.switcher.active, core.switcher.reached) == (0, 0)
    assert len(events(outs, "waypoints")) == 1
    (term,) = terms(outs)
    assert term.waypoint == 0 and core.rejects.total == 0


def test_a_tip_the_plant_sends_again_is_counted_a_duplicate_and_answered_once() -> None:
    core = leader()
    at = [0.0, 0.0, 5.0]
    assert len(terms(core.on_message(K.tip(), tip(3, at), 0.3))) == 1
    assert core.on_message(K.tip(), tip(3, at), 0.3 + D.RESEND_AFTER) == []  # the plant's re-send of its tip
    stats = core.stats()
    assert (stats["duplicates"], stats["rejected"], stats["terms"]) == (1, 0, 1)


@pytest.mark.parametrize(("gain", "stages", "warned"), [(199.0, 1, False), (200.0, 1, True), (250.0, 4, False),
                                                         (278.5, 4, True)])
def test_a_gain_the_plants_step_makes_unstable_is_warned_of_once(gain: float, stages: int, warned: bool,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    """The step is the plant's (0.01 s here, read off its tips), which a leader started by hand learns only from
    them: ``K dt`` at Euler's 2 (its error ``(1 - K dt)^k``) or rk4's 2.785 (four stages a tick) is warned of, once."""
    for first in (0, 7):  # from the run's start, or started mid-run (its first tip stage 0 of tick 7)
        caplog.clear()
        core = LeaderCore(WAYPOINTS, gain, GAMMA, log=logging.getLogger("test.leader"))
        core.start(0.0)
        with caplog.at_level("WARNING", logger="test.leader"):
            for tick in range(first, first + 4):
                for stage in range(stages):
                    core.on_message(K.tip(), tip(tick, [0.0, 1.0, 0.0], stage=stage), 0.0)
        said = [r.getMessage() for r in caplog.records if "K dt" in r.getMessage()]
        assert len(said) == (1 if warned else 0), (first, said)
    if warned:
        bound = 2.0 if stages == 1 else 2.785
        assert f"at or beyond {bound:g}" in said[0] and f"give a gain below {bound / 0.01:.4g} 1/s" in said[0]
