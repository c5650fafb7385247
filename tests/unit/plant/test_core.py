"""The plant's protocol (plant/core.py) driven input by input with explicit times: the start wait, the lockstep
barrier and its timeouts, stops, the leader's absence, the realtime period with its deadline misses, what
the plant learns of the goal (its progress lines, its last line and its result: a compose run is watched
through them) and its sense-to-command latency."""

from __future__ import annotations

import json
import logging
import math
from typing import Any

import numpy as np
import pytest

from bus_config import defaults as D
from bus_config.node.core import Outputs, Publish
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from plant.core import PlantCore, PlantSettings
from plant.goal import GoalWatch
from plant.integrators import step
from plant.kinematics import initial_state, tip_position

K = Keys("arm")
V = {1: [0.1, -0.2, 0.05], 2: [0.0, 0.3, -0.1], 3: [-0.2, 0.1, 0.2]}
W = {1: [0.0, 0.1, 0.2], 2: [0.3, 0.0, -0.1], 3: [0.05, -0.2, 0.1]}


class Plant:
    """A plant core and every output it gave, fed with explicit times."""

    def __init__(self, now: float = 0.0, **settings: Any) -> None:
        base = {"segments": 3, "dt": 0.01, "duration": 0.05, "cmd_timeout": 1.0, "start_timeout": 10.0}
        self.s = PlantSettings(**{**base, **settings})
        self.core = PlantCore(self.s, log=logging.getLogger("test.plant"))
        self.outs: Outputs = list(self.core.start(now))
        self.mark = 0  # outputs before this index are old news

    def _take(self, outs: Outputs) -> Outputs:
        self.outs += outs
        return outs

    def live(self, key: str, alive: bool, now: float) -> Outputs:
        return self._take(self.core.on_liveliness(key, alive, now))

    def up(self, now: float = 0.0, segments: tuple[int, ...] | None = None, leader: bool = True) -> Outputs:
        outs: Outputs = []
        for i in segments if segments is not None else range(1, self.s.segments + 1):
            outs += self.live(K.alive(i), True, now)
        if leader:
            outs += self.live(K.leader_alive(), True, now)
        return outs

    def cmd(self, i: int, now: float, tick: int | None = None, stage: int | None = None,
            v: list[float] | None = None, w: list[float] | None = None, term: bool = True) -> Outputs:
        """Segment i's command; the live end's holds the leader's term (``term``), as an end agent's does while
        it sees the leader."""
        tick = self.core.tick if tick is None else tick
        stage = self.core.stage if stage is None else stage
        with_term = term and i == self.core.end_named
        payload = codec.encode_cmd(tick, stage, i, v if v is not None else V[i], w if w is not None else W[i],
                                   with_term=with_term)
        return self._take(self.core.on_message(K.cmd(i), payload, now))

    def answer(self, now: float, who: tuple[int, ...] | None = None, term: bool = True) -> Outputs:
        """Every segment in ``who`` (all) commands its fixed rates for the current round."""
        outs: Outputs = []
        for i in who if who is not None else range(1, self.s.segments + 1):
            outs += self.cmd(i, now, term=term)
        return outs

    def timer(self, now: float) -> Outputs:
        return self._take(self.core.on_timer(now))

    def poll_until(self, end: float) -> Outputs:
        """Fire the timer as a runtime does, at its time, until ``end`` (or until none is set)."""
        outs: Outputs = []
        while self.core.timer is not None and self.core.timer <= end:
            outs += self.timer(self.core.timer)
        return outs


def decoded(outs: Outputs, kind: str) -> list[Any]:
    found = []
    for o in outs:
        if type(o) is Publish:
            k, _i, msg = codec.decode_key(o.key, o.payload)
            if k == kind:
                found.append(msg)
    return found


def events(outs: Outputs, kind: str | None = None) -> list[Any]:
    return [e for e in decoded(outs, "event") if kind is None or e.kind == kind]


def rounds(outs: Outputs) -> list[tuple[int, int]]:
    return [(m.tick, m.stage) for m in decoded(outs, "tip")]


def state(core: PlantCore) -> tuple[np.ndarray, np.ndarray]:
    """The plant's current (p, R) as arrays, whichever form it keeps them in."""
    p, R = core.state
    return np.array(p, dtype=float), np.array(R, dtype=float).reshape(core.n, 3, 3)


def rates(cmds: dict[int, tuple[list[float], list[float]]], n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    v, w = np.zeros((n, 3)), np.zeros((n, 3))
    for i, (vi, wi) in cmds.items():
        v[i - 1], w[i - 1] = vi, wi
    return v, w


# ------------------------------------------------------------------ the start


def test_the_run_starts_once_every_segment_and_the_leader_are_up() -> None:
    plant = Plant()
    outs = plant.up(0.5, leader=False)
    assert [(e.kind, e.segment) for e in events(outs)] == [("join", 1), ("join", 2), ("join", 3)]
    assert len(outs) == 3 and plant.core.phase == "waiting"  # no sense before the leader is up
    outs = plant.live(K.leader_alive(), True, 1.0)
    (start,) = events(outs, "start")
    assert json.loads(start.detail) == {"segments": 3, "mode": "lockstep", "ticks": 5, "dt": 0.01,
                                        "integrator": "euler", "segment_length": D.SEGMENT_LENGTH,
                                        "init_bend": D.INIT_BEND}
    assert events(outs, "start_incomplete") == [] and rounds(outs) == [(0, 0)]
    senses = decoded(outs, "sense")
    assert [(s.index, s.prev_index, s.next_index, s.is_end) for s in senses] == [(1, 0, 2, False), (2, 1, 3, False),
                                                                                 (3, 2, 0, True)]
    p0, R0 = initial_state(3, D.SEGMENT_LENGTH, D.INIT_BEND)
    (tip,) = decoded(outs, "tip")
    assert list(tip.tip) == tip_position(p0, R0).tolist() and tip.end_index == 3
    assert plant.core.stats()["start_missing"] == [] and not plant.core.stats()["start_without_leader"]


def test_the_start_event_gives_a_robot_descriptions_lengths() -> None:
    """Arcs of a robot description's own lengths: the ``start`` event says them (its ``segment_length`` is not
    what the arcs start at), and the first sense is of those arcs."""
    plant = Plant(lengths=(1.5, 1.2, 1.0))
    outs = plant.up(0.5)
    (start,) = events(outs, "start")
    assert json.loads(start.detail)["lengths"] == [1.5, 1.2, 1.0]
    p0, _R0 = initial_state(3, np.array([1.5, 1.2, 1.0]), D.INIT_BEND)
    assert [list(s.p) for s in decoded(outs, "sense")] == p0.tolist()


def test_the_start_line_says_a_recorder_it_waits_for_waits_for_the_others_too() -> None:
    """The recorder declares its token once it has heard every agent and the leader: while one is missing, the line
    says the recorder waits for them too (it is up, not lost); with the others in, it names the recorder alone."""
    core = PlantCore(PlantSettings(segments=2, wait_recorder=True))
    assert core.waiting_line(5.0, 0.0) == ("waiting 5s for 2 of 2 segments [1, 2], the leader, the recorder (which "
                                           "waits for them too)")
    core.live, core.leader_alive = {1, 2}, True
    assert core.waiting_line(5.0, 0.0) == "waiting 5s for the recorder"


def test_the_start_waits_start_timeout_then_runs_with_those_present(caplog: pytest.LogCaptureFixture) -> None:
    plant = Plant()
    plant.up(1.0, segments=(1, 3), leader=False)
    assert plant.core.timer == D.START_REPORT_EVERY
    with caplog.at_level(logging.INFO, logger="test.plant"):
        assert plant.timer(D.START_REPORT_EVERY) == []
    assert "waiting 5s for 1 of 3 segments [2], the leader" in caplog.text
    assert plant.core.timer == 10.0  # the start timeout comes before the next report
    outs = plant.timer(10.0)
    (incomplete,) = events(outs, "start_incomplete")
    assert json.loads(incomplete.detail) == {"missing": [2], "leader": False, "claimed": []}
    assert rounds(outs) == [(0, 0)]
    senses = {s.index: s for s in decoded(outs, "sense")}
    assert (senses[1].next_index, senses[3].prev_index) == (0, 0)  # 2 is missing: the chain is split there
    stats = plant.core.stats()
    assert stats["start_missing"] == [2] and stats["start_without_leader"]


def test_a_start_that_hears_nobody_says_what_to_check_once_at_the_agents_warning(
        caplog: pytest.LogCaptureFixture) -> None:
    """No agent and no leader after NO_SENSE_WARNING s (when the agents warn of no plant): one warning with the
    plant's hint; one that hears somebody gives none."""
    for leader in (False, True):
        plant = Plant(start_timeout=60.0)
        plant.core.no_agents_hint = "give this plant --listen ENDPOINT"
        if leader:
            plant.live(K.leader_alive(), True, 0.0)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="test.plant"):
            plant.poll_until(4 * D.NO_SENSE_WARNING)
        hints = [r for r in caplog.records if "give this plant --listen ENDPOINT" in r.getMessage()]
        if leader:
            assert hints == []
        else:
            (hint,) = hints
            assert hint.levelno == logging.WARNING and "no agent and no leader in 10s" in hint.getMessage()


def test_no_agent_at_all_is_no_run() -> None:
    plant = Plant()
    plant.live(K.leader_alive(), True, 0.0)
    outs = plant.poll_until(10.0)
    assert plant.core.done and plant.core.status == "no_agents" and plant.core.tips == []
    (end,) = events(outs, "run_end")
    assert json.loads(end.detail) == {"status": "no_agents", "ticks": 0}
    assert decoded(outs, "sense") == []  # nothing sensed, not even a final configuration


@pytest.mark.parametrize("plant_kind", ["kinematic", "pcc"])
def test_a_run_that_never_started_took_no_wall_time_and_has_no_extremes(plant_kind: str) -> None:
    """No tick ran: the wall time is 0 (not the monotonic clock's value) and the shape's extremes are None, so the
    result and the stats are strict JSON (no Infinity)."""
    from plant.pcc_core import make_plant

    s = PlantSettings(segments=2, dt=0.01, duration=0.05, start_timeout=0.5, plant=plant_kind)
    core = make_plant(s, log=logging.getLogger("test.plant"))
    core.start(337.5)  # a monotonic clock's value, as a process sees it
    while core.timer is not None:
        core.on_timer(core.timer)
    assert core.status == "no_agents"
    stats, result = core.stats(), core.result()
    assert stats["wall"] == 0.0 and stats["ticks_per_s"] is None and stats["achieved_rate_hz"] is None
    for what in (stats, result):
        assert (what["length_range"], what["max_bend"], what["max_junction_angle"]) == (None, None, None)
        json.dumps(what, allow_nan=False)  # raises on an Infinity or a NaN


def test_a_run_that_ran_has_its_wall_time_and_its_extremes() -> None:
    plant = Plant(now=100.0)
    plant.up(100.0)
    plant.poll_until(100.0)
    k = 0
    while not plant.core.done:
        k += 1
        plant.answer(100.0 + 0.1 * k)
    assert plant.core.stats()["wall"] == pytest.approx(0.1 * k)  # from tick 0 to the end, not from the clock's 0
    stats = plant.core.stats()
    assert len(stats["length_range"]) == 3 and all(math.isfinite(x) for r in stats["length_range"] for x in r)
    # the extremes over every state of the run, tick 0 to the last, replayed here with the same Euler steps
    from plant.kinematics import chord_to_arc, junction_angles

    p, R = initial_state(3, D.SEGMENT_LENGTH, D.INIT_BEND)
    v, w = rates({i: (V[i], W[i]) for i in (1, 2, 3)})
    seen = [(p, R)]
    for _ in range(k):
        p, R = step("euler", p, R, 0.01, lambda *_: (v, w))
        seen.append((p, R))
    assert np.allclose(state(plant.core)[0], p, rtol=0, atol=1e-12)  # the plant went through these states
    bend = max(float(np.abs(chord_to_arc(q)[1]).max()) for q, _ in seen)
    junction = max(float(junction_angles(q, S).max()) for q, S in seen)
    assert stats["max_bend"] == pytest.approx(bend, rel=1e-12) and stats["max_bend"] > D.INIT_BEND
    assert stats["max_junction_angle"] == pytest.approx(junction, rel=1e-9) and junction > 0.0


def test_a_plant_that_waits_for_the_recorder_starts_with_it() -> None:
    plant = Plant(wait_recorder=True)
    plant.up(0.0)
    assert plant.core.phase == "waiting"
    outs = plant.live(K.recorder_alive(), True, 0.2)
    assert rounds(outs) == [(0, 0)]
    (repeat,) = events(plant.live(K.recorder_alive(), True, 0.3), "start")  # a recorder that came after it
    assert json.loads(repeat.detail)["repeated"] is True


def test_a_token_of_an_index_the_robot_lacks_is_rejected_and_sensed_never() -> None:
    plant = Plant()
    assert plant.live(K.alive(4), True, 0.0) == []
    assert plant.core.rejects.by_reason == {"index": 1} and 4 not in plant.core.live


def test_a_stop_while_waiting_ends_the_run_at_tick_0() -> None:
    plant = Plant()
    plant.up(0.0, segments=(1,))
    outs = plant._take(plant.core.on_stop(1.0))
    assert plant.core.done and plant.core.status == "stopped"
    assert events(outs, "start_incomplete") == [] and plant.core.tips and plant.core.done_ticks == 0


def test_a_claim_reserves_the_lowest_free_slot() -> None:
    plant = Plant()
    plant.up(0.0, segments=(1,), leader=False)
    reply, outs = plant.core.on_query(K.claim(), codec.encode_claim("host-1"), 0.5)
    assert codec.decode_claim_reply(reply, "host-1") == codec.Slot(2, False)
    (claim,) = events(outs, "claim")
    assert claim.segment == 2 and json.loads(claim.detail) == {"claimer": "host-1", "is_end": False}
    assert plant.core.on_query(K.claim(), b"\xff", 0.5) == (None, [])
    assert plant.core.rejects.total == 1


# ------------------------------------------------------------------ the lockstep barrier


def running(**settings: Any) -> Plant:
    plant = Plant(**settings)
    plant.up(0.0)
    return plant


def test_the_round_closes_on_the_last_live_command_with_an_euler_step() -> None:
    plant = running()
    p0, R0 = state(plant.core)
    assert rounds(plant.answer(0.0, (1, 2))) == []  # 3 is still missing
    outs = plant.cmd(3, 0.0)
    assert rounds(outs) == [(1, 0)]
    v, w = rates({i: (V[i], W[i]) for i in (1, 2, 3)})
    p1, R1 = state(plant.core)
    assert np.array_equal(p1, p0 + 0.01 * v)  # p += v dt, exactly
    p_ref, R_ref = step("euler", p0, R0, 0.01, lambda *_: (v, w))
    assert np.array_equal(p1, p_ref) and np.array_equal(R1, R_ref)
    (tip,) = decoded(outs, "tip")
    assert list(tip.tip) == tip_position(p1, R1).tolist()
    assert plant.core.tick_seconds == [0.0]


def test_a_whole_run_ends_with_the_final_configuration_and_run_end() -> None:
    plant = running()
    for _ in range(5):
        outs = plant.answer(0.0)
    finals = decoded(outs, "sense")
    assert len(finals) == 3 and all(s.final and s.tick == 5 for s in finals)
    (end,) = events(outs, "run_end")
    assert json.loads(end.detail) == {"status": "ok", "ticks": 5}
    result = plant.core.result()
    assert plant.core.done and len(result["tips"]) == 6 and result["status"] == "ok"
    assert result["tips"][-1] == tip_position(np.array(result["p"]), np.array(result["R"])).tolist()


def test_a_death_closes_the_round_and_the_dead_segment_is_held_still() -> None:
    plant = running()
    p0, _ = state(plant.core)
    plant.answer(0.0, (1, 2))
    outs = plant.live(K.alive(3), False, 0.1)
    (death,) = events(outs, "death")
    assert death.segment == 3 and json.loads(death.detail) == {"detected_by": "liveliness"}
    assert rounds(outs) == [(1, 0)]
    p1, _ = state(plant.core)
    assert np.array_equal(p1[2], p0[2]) and not np.array_equal(p1[:2], p0[:2])
    senses = {s.index: s for s in decoded(outs, "sense")}
    assert senses[2].is_end and senses[2].next_index == 0  # 2 is the live end now
    assert not senses[3].is_end and (senses[3].prev_index, senses[3].next_index) == (0, 0)  # sensed alone
    (tip,) = decoded(outs, "tip")
    assert tip.end_index == 2


def test_a_command_of_another_round_is_refused_stale_or_future_and_a_duplicate_too() -> None:
    plant = running()
    plant.answer(0.0)  # round (1, 0) is open
    plant.cmd(1, 0.0, tick=0)
    plant.cmd(1, 0.0, tick=2)
    plant.cmd(1, 0.0, tick=1, stage=1)  # a later stage of this tick is a later round
    plant.cmd(2, 0.0)
    plant.cmd(2, 0.0)
    assert plant.core.rejects.by_reason == {"stale": 1, "future": 2, "duplicate": 1}
    plant.cmd(3, 0.0, v=[2 * D.MAX_CMD_RATE, 0.0, 0.0])
    assert plant.core.rejects.by_reason["range"] == 1
    assert plant.core.tick == 1  # none of them counted: 1 and 3 are still awaited
    assert rounds(plant.answer(0.0, (1, 3))) == [(2, 0)]


def test_a_silent_agent_is_timed_out_after_cmd_timeout_and_held_still() -> None:
    plant = running()
    p0, _ = state(plant.core)
    plant.answer(0.0, (1, 3))
    assert plant.poll_until(0.999) == [] and plant.core.tick == 0  # polls, no timeout yet
    outs = plant.poll_until(1.0)
    (stale,) = events(outs, "stale")
    assert stale.segment == 2 and json.loads(stale.detail) == {"detected_by": "cmd timeout", "timeout_s": 1.0}
    assert rounds(outs) == [(1, 0)] and plant.core.silent == {2}
    p1, _ = state(plant.core)
    assert np.array_equal(p1[1], p0[1])
    senses = {s.index: s for s in decoded(outs, "sense")}
    assert (senses[2].prev_index, senses[2].next_index, senses[2].is_end) == (0, 0, False)  # sensed alone
    assert senses[1].next_index == 0 and senses[3].prev_index == 0


def test_a_silent_neighbour_too_is_named_on_the_stale_events() -> None:
    plant = running()
    plant.answer(0.0, (1,))
    outs = plant.poll_until(1.0)
    details = {e.segment: json.loads(e.detail) for e in events(outs, "stale")}
    assert details == {2: {"detected_by": "cmd timeout", "timeout_s": 1.0, "neighbours_silent": [3]},
                       3: {"detected_by": "cmd timeout", "timeout_s": 1.0, "neighbours_silent": [2],
                           "waits_for_term": True}}  # 3, the live end, may be waiting for the leader's term too


def test_a_silent_agent_rejoins_with_a_command_of_the_current_round() -> None:
    plant = running()
    plant.answer(0.0, (1, 3))
    plant.poll_until(1.0)  # 2 is silent from round (1, 0)
    assert plant.cmd(2, 1.0) == []  # a command of the current round, though not expected: noted
    outs = plant.answer(1.0, (1, 3))
    (rejoin,) = events(outs, "rejoin")
    assert rejoin.segment == 2 and json.loads(rejoin.detail) == {"detected_by": "command"}
    assert plant.core.silent == set() and plant.core.expected == {1, 2, 3}
    p_before, _ = state(plant.core)
    assert rounds(plant.answer(1.0)) == [(3, 0)]  # the next round waits for 2 again and takes its command
    p_after, _ = state(plant.core)
    assert np.array_equal(p_after[1], p_before[1] + 0.01 * np.array(V[2]))
    assert plant.core.stale_rounds == 2  # ticks 0 and 1 held a live segment still


def test_every_live_agent_silent_makes_the_clock_wait_a_timeout_per_round() -> None:
    plant = running()
    plant.poll_until(1.0)  # nobody answered round 0: all three silent
    assert plant.core.silent == {1, 2, 3} and plant.core.tick == 1
    plant.poll_until(1.999)
    assert plant.core.tick == 1  # the idle round waits for one of them
    plant.poll_until(2.0)
    assert plant.core.tick == 2  # then goes on, holding everyone still
    outs = plant.cmd(2, 2.5)  # one answers: the idle round closes at once
    assert rounds(outs) == [(3, 0)] and [e.segment for e in events(outs, "rejoin")] == [2]


def test_every_agent_dead_makes_the_clock_wait_a_timeout_per_round_not_run_out() -> None:
    """Every agent's token gone (a killed launcher's children leave before the plant sees its own stop): the
    clock waits a timeout per round as for silent agents.  It used to close each empty round at once, opening
    the next from inside the last, and a 60 000-tick run ended in a RecursionError instead of its figures."""
    plant = running()
    for i in (1, 2, 3):
        plant.live(K.alive(i), False, 0.1)
    assert plant.core.live == set() and plant.core.tick == 1  # the round the last death closed
    plant.poll_until(1.0)
    assert plant.core.tick == 1  # the empty round waits
    plant.poll_until(1.1)
    assert plant.core.tick == 2  # a timeout later it goes on, one round per timeout
    outs = plant.live(K.alive(2), True, 1.2)  # one comes back: it takes part from the next round
    assert [e.segment for e in events(outs, "join")] == [2]
    plant.poll_until(2.1)
    assert plant.core.tick == 3 and plant.core.expected == {2}
    for i in (2,):
        plant.live(K.alive(i), False, 2.2)
    assert plant.core.tick == 4  # its death closed the round it was awaited in; the next one waits again
    p_held, _ = state(plant.core)
    plant.core.on_stop(2.3)  # a stop while nobody is there to answer ends the run at once, not a timeout later:
    assert plant.core.done and plant.core.status == "stopped" and plant.core.tick == 5  # after the step it was in
    assert np.array_equal(state(plant.core)[0], p_held)  # taken with everyone held still


def test_a_lockstep_run_with_no_agent_for_start_timeout_ends_agents_gone() -> None:
    """Every agent gone for good: the clock waits a timeout per round (above), and once nobody has been live for
    start_timeout s the run ends with status agents_gone instead of waiting out every remaining tick; an agent
    back within that time starts the count again."""
    plant = running(duration=1.0, start_timeout=3.0)  # 100 ticks, 1 s timeout: 99 s held without the rule
    for i in (1, 2, 3):
        plant.live(K.alive(i), False, 0.1)
    plant.poll_until(2.5)
    assert plant.core.tick == 3 and not plant.core.done  # rounds closed at 1.1 and 2.1
    plant.live(K.alive(1), True, 2.6)
    plant.live(K.alive(1), False, 2.7)  # alone again from 2.7: the end comes 3 s after that, not after 0.1
    plant.poll_until(5.0)
    assert not plant.core.done
    plant.poll_until(6.2)
    assert plant.core.done and plant.core.status == "agents_gone"
    assert 5.7 <= plant.core.last_poll <= 6.2 and plant.core.tick < 10
    (end,) = events(plant.outs, "run_end")
    assert json.loads(end.detail)["status"] == "agents_gone"


def test_a_late_timer_after_the_plant_itself_paused_extends_the_deadline() -> None:
    """A poll SELF_PAUSE late means the plant was stopped (not scheduled): its agents were not silent."""
    plant = running()
    plant.answer(0.0, (1, 3))
    plant.timer(0.05)
    assert plant.timer(0.05 + D.SELF_PAUSE + 0.9) == []  # 1.45 s: past cmd_timeout, but the pause does not count
    assert plant.core.tick == 0 and plant.core.deadline == pytest.approx(1.0 + D.SELF_PAUSE + 0.9, rel=1e-12)
    plant.poll_until(1.0 + D.SELF_PAUSE + 0.9 - 1e-9)
    assert plant.core.tick == 0
    (stale,) = events(plant.poll_until(3.0), "stale")
    assert stale.segment == 2


def test_an_unknown_control_command_is_counted_and_changes_nothing() -> None:
    plant = running()
    plant.answer(0.0)
    assert plant._take(plant.core.on_message(K.control(), codec.encode_control("noop", "mallory"), 0.1)) == []
    assert plant.core.rejects.by_reason == {"command": 1} and not plant.core.done


def test_a_control_stop_ends_the_run_at_once_logged_and_recorded_with_its_sender(
        caplog: pytest.LogCaptureFixture) -> None:
    plant = running()
    plant.answer(0.0)
    plant.answer(0.0, (1,))
    with caplog.at_level("WARNING"):
        outs = plant._take(plant.core.on_message(K.control(), codec.encode_control("stop", "operator-ana"), 0.1))
    assert plant.core.done and plant.core.status == "stopped" and plant.core.done_ticks == 2
    (control,) = events(outs, "control")
    assert control.source == "plant" and control.tick == 1  # the tick whose round it arrived in
    assert json.loads(control.detail) == {"command": "stop", "sender": "operator-ana"}
    assert "stop asked over the bus by operator-ana at tick 1" in caplog.text
    assert json.loads(events(outs, "run_end")[0].detail) == {"status": "stopped", "ticks": 2}
    assert all(s.final for s in decoded(outs, "sense"))


def test_a_flood_of_stops_is_one_event_and_a_count(caplog: pytest.LogCaptureFixture) -> None:
    """Stops after the first (anyone on the open bus may send them, as fast as it likes): no event each, one log
    line, and their count in the closing figures."""
    plant = running()
    plant.answer(0.0)
    outs: list = []
    with caplog.at_level("WARNING"):
        for k in range(50):
            outs += plant._take(plant.core.on_message(K.control(), codec.encode_control("stop", f"m{k}"), 0.1))
    assert [json.loads(e.detail)["sender"] for e in events(outs, "control")] == ["m0"]
    assert caplog.text.count("stop asked again") == 1 and caplog.text.count("stop asked over the bus") == 1
    assert plant.core.stats()["stops_after"] == 49


def test_a_stop_from_a_sender_of_any_length_or_character_is_recorded_validly() -> None:
    plant = running()
    plant.answer(0.0)
    sender = "\n" * codec.MAX_STRING
    outs = plant._take(plant.core.on_message(K.control(), codec.encode_control("stop", sender), 0.1))
    (control,) = events(outs, "control")
    codec.decode("event", codec.encode_event("control", "plant", detail=control.detail))
    assert json.loads(control.detail)["sender"] == "?" * codec.MAX_SENDER and plant.core.status == "stopped"


def test_a_stop_with_no_sender_says_so() -> None:
    plant = running()
    plant.answer(0.0)
    outs = plant._take(plant.core.on_message(K.control(), codec.encode_control("stop"), 0.1))
    assert json.loads(events(outs, "control")[0].detail)["sender"] == ""
    assert plant.core.status == "stopped"


def test_a_stop_signal_ends_the_run_after_the_whole_step() -> None:
    plant = running(integrator="rk4")
    plant.answer(0.0)  # stage 0 of tick 0
    assert plant._take(plant.core.on_stop(0.1)) == [] and not plant.core.done  # mid-step: the step goes on
    for stage in (1, 2):
        assert rounds(plant.answer(0.1)) == [(0, stage + 1)]
    outs = plant.answer(0.1)  # stage 3: the step is whole
    assert plant.core.done and plant.core.status == "stopped" and plant.core.done_ticks == 1
    assert [e.kind for e in events(outs)] == ["run_end"]


def test_while_the_leader_is_gone_the_robot_is_held_exactly_still() -> None:
    plant = running()
    plant.answer(0.0)
    held = state(plant.core)
    (lost,) = events(plant.live(K.leader_alive(), False, 0.1), "leader_lost")
    assert json.loads(lost.detail) == {"detected_by": "liveliness"}
    for _ in range(2):
        plant.answer(0.1, term=False)  # the agents still answer (without a term)
        p, R = state(plant.core)
        assert np.array_equal(p, held[0]) and np.array_equal(R, held[1])
    back = plant.live(K.leader_alive(), True, 0.2)
    assert not events(back, "leader_back")  # its token alone: the end may not have seen it, nor it the tip
    assert rounds(back) == [(3, 0)]  # the open round's tip again, for a leader that subscribed after it
    plant.answer(0.2, term=False)  # the end agent had not seen the token: a round of consensus alone
    p, R = state(plant.core)
    assert np.array_equal(p, held[0]) and np.array_equal(R, held[1])
    (resumed,) = events(plant.answer(0.2), "leader_back")  # the end's command holds the term: this round moves
    assert resumed.tick == 4 and json.loads(resumed.detail) == {"detected_by": "term", "token_tick": 3}
    assert not np.array_equal(state(plant.core)[0], held[0])


def test_a_returned_leader_is_sent_the_open_rounds_tip_until_its_term_comes() -> None:
    """Lockstep: the end agent waits for the new leader's term, which needs the tip; the plant sends it again
    every RESEND_AFTER s until the end's command holds the term, and no more after."""
    plant = running()
    plant.answer(0.0)
    plant.live(K.leader_alive(), False, 0.05)
    plant.answer(0.1, term=False)  # round 2 opens at 0.1
    (again,) = decoded(plant.live(K.leader_alive(), True, 0.15), "tip")
    assert (again.tick, again.stage) == (2, 0)
    resent = decoded(plant.poll_until(0.15 + 2.5 * D.RESEND_AFTER), "tip")
    assert [(m.tick, m.stage) for m in resent] == [(2, 0), (2, 0)]  # RESEND_AFTER and twice it after the token
    assert all(m.SerializeToString() == again.SerializeToString() for m in resent)
    assert plant.core.stats()["tip_resends"] == 3
    assert events(plant.answer(0.3), "leader_back")  # the term is in: the next tip is the next tick's, sent once
    assert decoded(plant.poll_until(0.3 + 0.9 * plant.s.cmd_timeout), "tip") == []
    assert plant.core.stats()["tip_resends"] == 3


def test_a_term_from_a_segment_not_the_live_end_does_not_resume_the_robot() -> None:
    plant = running()
    plant.answer(0.0)
    held = state(plant.core)
    plant.live(K.leader_alive(), False, 0.1)
    plant.live(K.leader_alive(), True, 0.2)
    assert plant.core.end_named == 3
    payload = codec.encode_cmd(plant.core.tick, 0, 1, V[1], W[1], with_term=True)
    outs = plant._take(plant.core.on_message(K.cmd(1), payload, 0.2))
    outs += plant.answer(0.2, (2, 3), term=False)
    assert rounds(outs) == [(2, 0)] and not events(outs, "leader_back")
    assert np.array_equal(state(plant.core)[0], held[0])


def test_a_refused_command_with_the_term_does_not_resume_the_robot() -> None:
    """Only an accepted command ends the hold: the live end's command of the round before, or of a round to come,
    is refused as stale or future, and the robot stays still until the round's own command holds the term."""
    plant = running()
    plant.answer(0.0)
    plant.live(K.leader_alive(), False, 0.1)
    plant.answer(0.1, term=False)
    held = state(plant.core)
    plant.live(K.leader_alive(), True, 0.2)
    k = plant.core.tick
    outs = plant.cmd(3, 0.2, tick=k - 1) + plant.cmd(3, 0.2, tick=k + 1)
    assert plant.core.rejects.by_reason == {"stale": 1, "future": 1} and not events(outs, "leader_back")
    outs = plant.answer(0.2, term=False)
    assert not events(outs, "leader_back") and np.array_equal(state(plant.core)[0], held[0])
    assert events(plant.answer(0.3), "leader_back") and not np.array_equal(state(plant.core)[0], held[0])


def test_an_rk4_step_resumes_whole_on_a_stage_0_term_only() -> None:
    """The term first in a stage-1 command (the end agent saw the new leader's token mid-step) moves nothing: the
    step's four stages are held, and the next step, whose stage-0 command holds the term, moves whole."""
    plant = running(integrator="rk4")
    for _ in range(4):
        plant.answer(0.0)  # tick 0's four stages
    plant.live(K.leader_alive(), False, 0.1)
    for _ in range(4):
        plant.answer(0.1, term=False)
    held = state(plant.core)
    plant.live(K.leader_alive(), True, 0.2)
    plant.answer(0.2, term=False)  # stage 0 without the term
    outs = []
    for _ in range(3):
        outs += plant.answer(0.2)  # stages 1-3 with it
    assert not events(outs, "leader_back") and plant.core.stage == 0
    assert np.array_equal(state(plant.core)[0], held[0]) and np.array_equal(state(plant.core)[1], held[1])
    (back,) = events(plant.answer(0.3), "leader_back")
    assert back.tick == plant.core.tick
    for _ in range(3):
        plant.answer(0.3)
    moved = state(plant.core)
    v, w = rates({i: (V[i], W[i]) for i in (1, 2, 3)})
    p_ref, R_ref = step("rk4", *held, 0.01, lambda *_: (v, w))  # one whole step of the commands
    assert np.array_equal(moved[0], p_ref) and np.array_equal(moved[1], R_ref)


def test_a_realtime_plant_holds_after_the_leaders_token_until_the_ends_command_holds_its_term() -> None:
    plant = realtime()
    plant.cmd(3, 0.001, tick=0)
    tick(plant)
    plant.live(K.leader_alive(), False, 0.011)
    plant.live(K.leader_alive(), True, 0.012)
    held = plant.core.configuration()[0]
    plant.cmd(3, 0.013, tick=1, term=False)
    tick(plant)
    assert np.array_equal(plant.core.configuration()[0], held)  # its token alone moves nothing
    (back,) = events(plant.cmd(3, 0.023, tick=2), "leader_back")
    assert json.loads(back.detail) == {"detected_by": "term", "token_tick": 1}
    tick(plant)
    assert not np.array_equal(plant.core.configuration()[0], held)


def test_rk4_plays_four_rounds_per_tick_and_steps_as_the_integrator() -> None:
    plant = running(integrator="rk4")
    p0, R0 = state(plant.core)
    seen = rounds(plant.outs)
    for _ in range(8):
        seen += rounds(plant.answer(0.0))
    assert seen == [(t, s) for t in range(3) for s in range(4)][:9]
    v, w = rates({i: (V[i], W[i]) for i in (1, 2, 3)})
    p1, R1 = step("rk4", p0, R0, 0.01, lambda *_: (v, w))
    p2, R2 = step("rk4", p1, R1, 0.01, lambda *_: (v, w))
    assert all(np.array_equal(a, b) for a, b in zip(state(plant.core), (p2, R2), strict=True))


# ------------------------------------------------------------------ realtime


def realtime(**settings: Any) -> Plant:
    plant = Plant(mode="realtime", rate=100.0, duration=0.2, stale=0.03, **settings)
    plant.up(0.0)
    return plant


def tick(plant: Plant, late: float = 0.0) -> float:
    """Fire the realtime plant's period timer ``late`` s after it is due; the time it fired."""
    due = plant.core.timer
    assert due is not None
    plant.timer(due + late)
    return due + late


def test_realtime_ticks_on_the_period_timer_and_holds_each_newest_command() -> None:
    plant = realtime()
    assert plant.core.dt == 0.01 and plant.core.ticks == 20 and plant.core.timer == 0.01
    p0 = plant.core.configuration()[0]
    plant.cmd(1, 0.001, tick=0)  # answers tick 0's sense
    assert plant.timer(0.0099) == [] and plant.core.tick == 0  # early: nothing
    tick(plant)
    tick(plant)  # no newer command: the same one, held
    assert plant.core.tick == 2
    expected = p0[0] + 0.01 * np.array(V[1]) + 0.01 * np.array(V[1])
    p = plant.core.configuration()[0]
    assert np.array_equal(p[0], expected) and np.array_equal(p[1:], p0[1:])
    assert plant.core.deadline_misses == 0


def test_realtime_commands_older_than_stale_count_as_zero() -> None:
    plant = realtime()
    p0 = plant.core.configuration()[0]
    plant.cmd(1, 0.005, tick=0)
    for _ in range(3):
        tick(plant)  # at 0.01, 0.02, 0.03 it is 0.005, 0.015, 0.025 s old: fresh, held
    moved = plant.core.configuration()[0]
    assert np.array_equal(moved[0], p0[0] + 0.01 * np.array(V[1]) + 0.01 * np.array(V[1]) + 0.01 * np.array(V[1]))
    tick(plant)  # 0.035 s old now, beyond stale (0.03 s): zero
    assert np.array_equal(plant.core.configuration()[0], moved)


def test_realtime_marks_an_agent_stale_once_the_first_commands_had_time() -> None:
    plant = realtime()
    outs: Outputs = []
    for k in range(1, 8):
        for i in (1, 2):
            plant.cmd(i, plant.core.timer - 0.005, tick=k - 1)
        outs += plant.core.on_timer(plant.core.timer)
    stale = events(outs, "stale")
    assert [(e.segment, e.tick) for e in stale] == [(3, 6)]  # from 2 * stale of sim time on, not before
    assert json.loads(stale[0].detail) == {"detected_by": "command age", "stale_s": 0.03}
    plant.cmd(3, plant.core.timer - 0.005, tick=7)
    outs = plant.core.on_timer(plant.core.timer)
    assert [e.segment for e in events(outs, "rejoin")] == [3] and plant.core.stale_rounds == 2
    assert plant.core.rejects.total == 0


def test_a_realtime_command_exactly_stale_s_old_still_moves_its_segment_and_one_a_float_older_is_none() -> None:
    """Realtime: a zero-order hold of each segment's newest command, and commands older than ``stale`` s count as
    zero, the segment held still and marked ``stale`` (docs/design.md, "Plant"; ``_mark_stale_realtime``).  The hold
    and the mark are the one rule: a command exactly ``stale`` s old is fresh (its segment moves by it, no mark); one
    older by the next float is none, and the segment is held and marked in that same tick.  At 128 Hz with
    ``stale`` 1/32 s (four periods) every time here is exact in binary, so the age is ``stale`` exactly."""
    period, stale = 1 / 128, 1 / 32
    received = 6 * period
    for at, fresh in ((10 * period, True), (math.nextafter(10 * period, math.inf), False)):
        plant = Plant(mode="realtime", rate=128.0, duration=0.25, stale=stale)
        plant.up(0.0)
        assert plant.core.dt == period and plant.core.stale == stale
        for _ in range(6):
            tick(plant)
        plant.cmd(1, received, tick=6)  # as tick 6's senses go out
        for _ in range(3):
            tick(plant)  # 1, 2, 3 periods old: fresh, held
        assert plant.core.tick == 9 and plant.core.silent == {2, 3}  # the marking is on (from 2 * stale of sim time)
        assert (at - received == stale) is fresh and at - received >= stale
        before = plant.core.configuration()[0]
        outs = plant.timer(at)
        after = plant.core.configuration()[0]
        assert plant.core.tick == 10
        if fresh:
            assert np.array_equal(after[0], before[0] + period * np.array(V[1]))
            assert events(outs, "stale") == [] and 1 not in plant.core.silent
        else:
            assert np.array_equal(after, before)
            assert [(e.segment, e.tick) for e in events(outs, "stale")] == [(1, 10)]
            assert plant.core.silent == {1, 2, 3}
        assert np.array_equal(after[1:], before[1:])


def test_realtime_refuses_commands_of_the_future_out_of_order_or_too_old() -> None:
    plant = realtime()
    for _ in range(5):
        tick(plant)
    now = plant.core.timer - 0.005
    plant.cmd(1, now, tick=6)  # a tick not sensed yet
    plant.cmd(1, now, tick=4)
    plant.cmd(1, now, tick=3)  # not after 4
    plant.cmd(2, now, tick=5 - plant.core.max_cmd_lag - 1)  # a backlog's
    assert plant.core.rejects.by_reason == {"future": 1, "stale": 2}


def test_deadline_misses_are_counted_exactly_for_a_late_timer() -> None:
    """A tick handled more than half a period late is a miss; more than a period late, the schedule restarts."""
    plant = realtime()
    period = 0.01
    tick(plant)  # on time
    due = plant.core.timer
    tick(plant, 0.6 * period)  # 0.6 period late: a miss, the schedule kept
    assert plant.core.deadline_misses == 1 and plant.core.timer == due + period
    tick(plant, 0.4 * period)  # 0.4 period late: no miss
    assert plant.core.deadline_misses == 1
    fired = tick(plant, 3.5 * period)  # stalled 3.5 periods: one miss, and no burst to catch up
    assert plant.core.deadline_misses == 2 and plant.core.timer == fired + period
    for _ in range(3):
        tick(plant)
    assert plant.core.deadline_misses == 2 and plant.core.tick == 7
    assert plant.core.stats()["deadline_misses"] == 2


def test_realtime_ends_after_its_ticks_with_a_final_sense() -> None:
    plant = realtime()
    outs = plant.poll_until(1.0)
    assert plant.core.done and plant.core.done_ticks == 20
    assert all(s.final and s.realtime for s in decoded(outs, "sense")[-3:])
    assert json.loads(events(outs, "run_end")[0].detail) == {"status": "ok", "ticks": 20}


# ------------------------------------------------------------------ the goal, progress and latency



def leader_waypoints(points: list[list[float]], gamma: float, *, start: int = 0, source: str = "leader",
                     total: int | None = None) -> bytes:
    """The leader's event of a list's part (``total``: the whole list's length; this part's end by default)."""
    total = start + len(points) if total is None else total
    return codec.encode_event("waypoints", source, tick=0, detail={"waypoints": points, "start": start,
                                                                   "total": total, "gain": 1.0, "gamma": gamma})


class Event:
    def __init__(self, payload: bytes) -> None:
        msg = codec.decode("event", payload)
        self.source, self.kind, self.detail = msg.source, msg.kind, msg.detail


def test_the_goal_is_the_last_waypoint_the_leader_announced() -> None:
    goal = GoalWatch()
    assert goal.result([0.0, 0.0, 1.0]) == {"final_target": None, "final_error": None, "converged": None}
    assert not goal.on_event(Event(leader_waypoints([[9.0, 9.0, 9.0]], 0.5, source="seg2")))  # not the leader's
    assert not goal.on_event(Event(codec.encode_event("join", "leader", detail={"waypoints": [[1, 2, 3]]})))
    assert not goal.on_event(Event(leader_waypoints([[1.0, 2.0, 0.0], [3.0, 4.0, 0.0]], 0.25, total=3)))
    assert goal.on_event(Event(leader_waypoints([[0.0, 4.0, 0.0]], 0.25, start=2)))  # the second part ends it
    assert goal.waypoints == [[1.0, 2.0, 0.0], [3.0, 4.0, 0.0], [0.0, 4.0, 0.0]] and goal.gamma == 0.25
    assert not goal.on_event(Event(leader_waypoints([[1.0, 2.0, 0.0], [3.0, 4.0, 0.0], [0.0, 4.0, 0.0]], 0.25)))
    tip = [0.3, 4.0, 0.4]
    assert goal.error(tip) == pytest.approx(0.5, rel=1e-15)  # a 3-4-5 triangle scaled by 0.1
    assert goal.converged(tip) is False and goal.converged([0.0, 4.0, 0.2]) is True
    # a hostile announcement (a NaN waypoint, which JSON spells NaN) changes nothing
    bad = codec.encode_event("waypoints", "leader", detail='{"waypoints": [[NaN, 0, 0]], "gamma": 0.1}')
    assert not goal.on_event(Event(bad)) and goal.final == [0.0, 4.0, 0.0] and goal.gamma == 0.25


def test_forged_waypoints_parts_are_refused_counted_and_logged_at_a_bounded_rate(
        caplog: pytest.LogCaptureFixture) -> None:
    """The review's forgery: 2000 events of 50 points at start 10**9 grew the goal to 100,000 waypoints with
    2000 log lines and no rejection.  A part must restart the list or continue it, within MAX_WAYPOINTS."""
    plant = Plant()
    forged = codec.encode_event("waypoints", "leader", detail={"waypoints": [[1.0, 2.0, 3.0]] * 50, "start": 10**9})
    with caplog.at_level(logging.INFO, logger="test.plant"):
        for k in range(2000):
            assert plant.core.on_message(K.event(), forged, k * 1e-4) == []  # 0.2 s of the plant's clock
        assert plant.core.goal.waypoints is None and plant.core.rejects.by_reason == {"size": 2000}
        plant.core.on_message(K.event(), leader_waypoints([[1.0, 2.0, 0.0], [3.0, 4.0, 0.0]], 0.25), 0.3)
        plant.core.on_message(K.event(), leader_waypoints([[0.0, 4.0, 0.0]], 0.25, start=5), 0.3)  # past the end
        plant.core.on_message(K.event(), leader_waypoints([[0.0, 4.0, 0.0]], 0.25, start=1), 0.3)  # inside it
    assert plant.core.goal.waypoints == [[1.0, 2.0, 0.0], [3.0, 4.0, 0.0]]
    assert plant.core.rejects.by_reason == {"size": 2000, "order": 2} and plant.core.result()["rejected"] == 2002
    lines = [r.getMessage() for r in caplog.records]
    assert sum("rejected" in ln for ln in lines) == 2  # one per reason within its interval, not one per event
    assert sum(ln.startswith("goal:") for ln in lines) == 1


def test_the_plant_logs_progress_and_ends_with_final_error_and_converged(caplog: pytest.LogCaptureFixture) -> None:
    final = [0.5, 2.0, 0.0]
    with caplog.at_level(logging.INFO, logger="test.plant"):
        plant = Plant(duration=0.05)
        plant._take(plant.core.on_message(K.event(), leader_waypoints([final], 0.01), 0.0))
        plant.up(0.0)
        for k in range(5):
            plant.answer(0.001 * k)
    assert plant.core.done and plant.core.status == "ok"
    result = plant.core.result()
    tip = np.array(result["tips"][-1])
    expected = math.dist(tip.tolist(), final)
    assert result["final_target"] == final and result["final_error"] == pytest.approx(expected, rel=1e-15)
    assert result["converged"] is (expected < 0.01)
    lines = [r.getMessage() for r in caplog.records]
    assert any(ln.startswith("tick 0 of 5, sim 0.00 s, |E| ") and "to the last waypoint" in ln for ln in lines)
    (end,) = [ln for ln in lines if ln.startswith("run end:")]
    assert f"final_error {expected:.6g} cm" in end and f"converged {expected < 0.01}" in end


def test_without_a_goal_the_plant_says_so(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="test.plant"):
        plant = running(duration=0.02)
        for k in range(2):
            plant.answer(0.001 * k)
    assert plant.core.result()["final_error"] is None
    assert any("final_error unknown (no goal heard)" in r.getMessage() for r in caplog.records)
    assert any("no goal heard yet" in r.getMessage() for r in caplog.records)


def test_progress_lines_come_every_few_seconds_of_the_plants_clock(caplog: pytest.LogCaptureFixture) -> None:
    every = D.PLANT_PROGRESS_EVERY
    with caplog.at_level(logging.INFO, logger="test.plant"):
        plant = running(duration=1.0)
        for k in range(100):  # 100 ticks over 4.5 progress periods of the injected clock
            plant.answer(k * 4.5 * every / 100)
    progress = [r.getMessage() for r in caplog.records if r.getMessage().startswith("tick ")]
    assert len(progress) == 5  # at 0, 1, 2, 3 and 4 periods


def test_lockstep_sense_to_command_latency_is_each_commands_wait_after_its_round() -> None:
    plant = running(duration=0.02)
    plant.cmd(1, 0.002)
    plant.cmd(2, 0.005)
    plant.cmd(3, 0.011)  # the round of tick 0 opened at 0.0
    plant.answer(0.02)  # tick 1's round opened at 0.011
    stats = plant.core.stats()
    assert plant.core.sense_to_cmd == pytest.approx([0.002, 0.005, 0.011, 0.009, 0.009, 0.009], abs=1e-15)
    # sorted 2, 5, 9, 9, 9, 11 ms: the median 9; the 99th percentile 0.99 * 5 = 4.95 of the way, 9 + 0.95 * 2
    assert stats["sense_to_cmd_p50_ms"] == pytest.approx(9.0) and stats["sense_to_cmd_p99_ms"] == pytest.approx(10.9)


def test_realtime_sense_to_command_latency_is_from_the_senses_of_the_tick_answered() -> None:
    plant = realtime()
    plant.cmd(1, 0.004, tick=0)  # the senses of tick 0 went out at 0.0
    t1 = tick(plant)  # tick 1 at 0.01
    plant.cmd(2, t1 + 0.0025, tick=1)
    plant.cmd(3, t1 + 0.003, tick=0)  # an answer to the older tick: its own sense time
    assert plant.core.sense_to_cmd == pytest.approx([0.004, 0.0025, 0.013], abs=1e-12)


def test_the_plant_takes_events_but_is_not_moved_by_them() -> None:
    """Events only inform the log: a hostile one is counted, and the state does not change."""
    plant = running()
    before = plant.core.configuration()
    assert plant._take(plant.core.on_message(K.event(), b"\xff\x00garbage", 0.0)) == []
    assert sum(plant.core.rejects.by_reason.values()) == 1
    plant._take(plant.core.on_message(K.event(), leader_waypoints([[1.0, 1.0, 1.0]], 0.1), 0.0))
    after = plant.core.configuration()
    assert np.array_equal(after[0], before[0]) and np.array_equal(after[1], before[1])
    assert events(plant.outs, "waypoints") == []




def test_a_command_on_a_key_that_is_no_command_of_1_to_n_is_refused_by_what_is_wrong_with_the_key() -> None:
    """The plant takes its N command keys from a table; any other key on its subscription is parsed as before:
    a segment beyond N, another robot's key, a state on the command wildcard, a command whose index is not its
    key's."""
    plant = running()
    plant.answer(0.0)  # round (1, 0) is open
    payload = codec.encode_cmd(1, 0, 4, V[1], W[1])
    plant.core.on_message(K.cmd(4), payload, 0.0)
    plant.core.on_message(Keys("other").cmd(1), codec.encode_cmd(1, 0, 1, V[1], W[1]), 0.0)
    plant.core.on_message(K.state(1), codec.encode_state(1, 0, 1, [0.0] * 3, np.eye(3)), 0.0)
    plant.core.on_message(K.cmd(2), codec.encode_cmd(1, 0, 1, V[1], W[1]), 0.0)
    assert plant.core.rejects.by_reason == {"index": 2, "key": 2}
    assert plant.core.tick == 1 and not plant.core.round_cmds  # none of them counted
    assert rounds(plant.answer(0.0)) == [(2, 0)]


# ------------------------------------------------------------------ found by the mutation campaign


def turn_cmd(plant: Plant, i: int, turn: list[float], now: float, stage: int | None = None) -> Outputs:
    """Segment i's command of the current round (its fixed rates) with the shape term's null-space turn."""
    payload = codec.encode_cmd(plant.core.tick, plant.core.stage if stage is None else stage, i, V[i], W[i], turn,
                               with_term=i == plant.core.end_named)
    return plant._take(plant.core.on_message(K.cmd(i), payload, now))


def test_a_null_turn_beyond_the_rate_limit_is_refused_as_range_and_the_round_waits() -> None:
    plant = running()
    plant.answer(0.0, (1, 2))
    assert turn_cmd(plant, 3, [0.0, 0.0, 2 * D.MAX_CMD_RATE], 0.0) == []
    assert plant.core.rejects.by_reason == {"range": 1} and plant.core.tick == 0  # not taken: 3 is awaited
    assert rounds(plant.cmd(3, 0.0)) == [(1, 0)]


def test_an_rk4_step_turns_by_its_stage_0_commands_turn_only() -> None:
    """The null-space turn is applied once per step, after it: the stage-0 command's; a later stage's is none."""
    runs = []
    for later in ([0.4, -0.3, 0.2], None):
        plant = running(integrator="rk4")
        for stage in range(4):
            plant.answer(0.0, (1, 3))
            turn = [0.1, 0.2, -0.3] if stage == 0 else later
            if turn is None:
                plant.cmd(2, 0.0)
            else:
                turn_cmd(plant, 2, turn, 0.0)
        assert plant.core.tick == 1
        runs.append(state(plant.core))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    plain = running(integrator="rk4")
    for _ in range(4):
        plain.answer(0.0)
    assert not np.array_equal(state(plain.core)[1][1], runs[0][1][1])  # the stage-0 turn did turn segment 2


def test_a_segment_that_dies_in_the_round_is_held_still_turn_and_all() -> None:
    plant = running()
    p0, R0 = state(plant.core)
    turn_cmd(plant, 3, [0.1, 0.2, -0.3], 0.0)
    plant.live(K.alive(3), False, 0.05)  # its token vanished before the round closed
    assert rounds(plant.answer(0.1, (1, 2))) == [(1, 0)]
    p1, R1 = state(plant.core)
    assert np.array_equal(p1[2], p0[2]) and np.array_equal(R1[2], R0[2])
    assert not np.array_equal(p1[:2], p0[:2])


def test_a_recorder_seen_once_before_the_start_is_not_waited_for_again() -> None:
    """Only the start waits for a recorder; one whose token came and went (a restarted one is on its way) has
    seen every publisher by then."""
    plant = Plant(wait_recorder=True)
    plant.live(K.recorder_alive(), True, 0.1)
    plant.live(K.recorder_alive(), False, 0.2)
    outs = plant.up(0.3)
    assert rounds(outs) == [(0, 0)] and len(events(outs, "start")) == 1


def test_a_realtime_plant_keeps_the_sense_times_of_the_ticks_a_command_may_answer_only() -> None:
    """No tracked object per tick (docs/design.md, "The cycle collector"): the send times of ticks no command may
    still answer (older than ``max_cmd_lag``) are let go."""
    plant = realtime()
    for _ in range(5 * plant.core.max_cmd_lag):
        tick(plant)
    kept = plant.core.sense_times
    assert len(kept) <= plant.core.max_cmd_lag + 1
    assert min(kept) >= plant.core.tick - plant.core.max_cmd_lag


def test_the_command_window_is_the_whole_periods_the_staleness_limit_takes() -> None:
    """``max_cmd_lag``: the periods ``stale`` s take, rounded up; 0.07 s at 100 Hz is 7 periods, not the 8 that
    its product, 7.000000000000001, would round up to (a command answering a sense 80 ms old taken as fresh)."""
    from bus_config.defaults import periods_in

    assert 0.07 * 100 > 7
    assert [periods_in(s, 100.0) for s in (0.07, 0.0701, 0.1, 0.025)] == [7, 8, 10, 3]
    assert periods_in(1 / 32, 128.0) == 4 and periods_in(0.3, 10.0) == 3


def test_a_realtime_command_max_cmd_lag_ticks_old_is_taken_from_its_ticks_senses_and_one_older_is_stale() -> None:
    """Realtime: the plant takes a command up to ``max_cmd_lag`` ticks old (an older one answers a sense long gone),
    and keeps the send time of every tick such a command may answer, for its sense-to-command latency (docs/design.md,
    "Plant": in realtime from the senses of the tick a command answers, to the command).  So one exactly
    ``max_cmd_lag`` ticks old is taken and its latency is from that tick's senses; one a tick older is stale; and the
    send times kept are exactly those of the ``max_cmd_lag + 1`` ticks the window allows."""
    plant = realtime()
    lag = plant.core.max_cmd_lag
    sent = {0: 0.0}  # tick 0's senses went out at the start
    for k in range(1, 2 * lag + 1):
        sent[k] = tick(plant)
    now_tick = plant.core.tick
    assert plant.core.sense_times == {k: sent[k] for k in range(now_tick - lag, now_tick + 1)}
    now = sent[now_tick] + 0.004
    before = list(plant.core.sense_to_cmd)
    plant.cmd(1, now, tick=now_tick - lag - 1)
    assert plant.core.rejects.by_reason == {"stale": 1} and plant.core.sense_to_cmd == before
    plant.cmd(1, now, tick=now_tick - lag)
    assert plant.core.rejects.by_reason == {"stale": 1}  # taken
    assert plant.core.latest_cmds[1][2] == now
    assert plant.core.sense_to_cmd == [*before, now - sent[now_tick - lag]]


def test_an_rk4_plants_tip_names_the_live_end_and_its_frame_after_a_death() -> None:
    plant = running(integrator="rk4")
    plant.answer(0.0, (1, 2))
    outs = plant.live(K.alive(3), False, 0.1)
    (tip,) = decoded(outs, "tip")
    assert (tip.tick, tip.stage, tip.end_index) == (0, 1, 2)  # the next stage's round, without 3
    senses = {s.index: s for s in decoded(outs, "sense")}
    assert senses[2].is_end and not senses[3].is_end
    for _ in range(3):  # the step's other stages: 1 and 2 answer
        outs = plant.answer(0.2, (1, 2))
    (tip,) = decoded(outs, "tip")
    _p, R = state(plant.core)
    assert (tip.tick, tip.stage, tip.end_index) == (1, 0, 2) and list(tip.r_end) == R[1].reshape(9).tolist()


def test_a_segment_back_within_the_round_it_died_in_is_held_still_by_the_timeout() -> None:
    """Its command in, its token gone and a new one up within one round: the round waits for it as for any
    segment it sensed (a new process has no sense of this round and sends nothing, a flickering one may answer,
    and its neighbours, which hold it live again, wait for its state), so the round ends by the command timeout,
    the segment held still with a stale event, and it takes part again once it answers a later round."""
    plant = running()
    p0, _ = state(plant.core)
    plant.cmd(3, 0.0)
    plant.live(K.alive(3), False, 0.01)
    plant.live(K.alive(3), True, 0.02)
    assert rounds(plant.answer(0.03, (1, 2))) == []  # still waiting for 3
    outs = plant.poll_until(1.0)
    assert rounds(outs) == [(1, 0)]
    (stale,) = events(outs, "stale")
    assert stale.segment == 3 and plant.core.silent == {3}
    p1, _ = state(plant.core)
    assert np.array_equal(p1[2], p0[2]) and not np.array_equal(p1[:2], p0[:2])
    plant.answer(1.0, (3, 1, 2))  # the next round: 3 answers first (sensed alone), and is back from the round after
    assert plant.core.silent == set() and events(plant.outs, "rejoin")


# ----------------------------------------------------------------------------- found by a mutation campaign


def test_the_goal_shows_the_list_as_received_so_far_and_the_target_without_a_tip() -> None:
    """plant/goal.py: ``waypoints`` is the announced list as received so far (a part of a longer list
    included, and a restart's first part replacing a complete list), ``final`` its last point; the result
    names the final target even before any tip is known."""
    goal = GoalWatch()
    assert not goal.on_event(Event(leader_waypoints([[1.0, 2.0, 0.0], [3.0, 4.0, 0.0]], 0.25, total=3)))
    assert goal.waypoints == [[1.0, 2.0, 0.0], [3.0, 4.0, 0.0]] and goal.final == [3.0, 4.0, 0.0]
    assert goal.on_event(Event(leader_waypoints([[0.0, 4.0, 0.0]], 0.25, start=2)))
    assert not goal.on_event(Event(leader_waypoints([[5.0, 5.0, 5.0]], 0.25, total=2)))  # a new list begins
    assert goal.waypoints == [[5.0, 5.0, 5.0]] and goal.final == [5.0, 5.0, 5.0]
    assert goal.result(None) == {"final_target": [5.0, 5.0, 5.0], "final_error": None, "converged": None}


def test_the_goal_counts_a_refused_part_at_the_time_it_came(caplog: pytest.LogCaptureFixture) -> None:
    """A refused part is counted under its reason at its own time: two refusals of one reason further apart
    than the counter's interval are both logged, two within it once."""
    from bus_config.node.guards import RejectCounter

    log = logging.getLogger("test_goal_rejects")
    caplog.set_level(logging.INFO, logger=log.name)
    rejects = RejectCounter(log, interval=1.0)
    goal = GoalWatch(rejects)
    bad = Event(codec.encode_event("waypoints", "leader", detail='{"waypoints": [[NaN, 0, 0]]}'))
    for now in (10.0, 10.5, 12.0):
        assert goal.on_event(bad, now) is False
    assert rejects.by_reason == {"nonfinite": 3}
    seen = [r for r in caplog.records if r.name == log.name]
    assert len(seen) == 2  # at 10 s and at 12 s; the one at 10.5 s waits for the next line


def test_the_run_end_line_names_the_stale_rounds_and_the_deadline_misses(caplog: pytest.LogCaptureFixture) -> None:
    """The counts are in the closing figures; the log's last line says them too, when there are any."""
    core = PlantCore(PlantSettings(segments=2))
    assert core.end_notes() == []
    core.stale_rounds, core.deadline_misses, core.worst_late = 3, 1, 0.0042
    assert core.end_notes() == ["3 stale rounds", "1 deadline miss (worst 4.2 ms late)"]


def test_the_pcc_plants_run_end_line_names_the_stops_held() -> None:
    from plant.pcc_core import PccPlantCore

    core = PccPlantCore(PlantSettings(segments=2, plant="pcc"))
    assert core.end_notes() == []
    core.shape.stops, core.stale_rounds = 257, 1
    assert core.end_notes() == ["1 stale round", "held at a stop 257 times (a segment-tick at two stops is two)"]
