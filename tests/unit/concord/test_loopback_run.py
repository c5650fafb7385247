"""The distributed protocol on the loopback bus (concord/sim/loopback.py): the plant, N agents and the leader
as the processes run them, on the virtual clock.

* lockstep equals the in-process simulation bit for bit;
* the paper's closed forms hold on the distributed protocol: ``|E_k| = |E0| (1 - K dt)^k`` (Euler) and RK4's
  discrete rate on a straight robot, ``Edot = -K E`` for the commanded tip rate in every round, and the
  consensus of the chords at the path Laplacian's ``lambda_2`` (eq. 33);
* faults on the virtual clock: dead, frozen and restarted agents, a dead, frozen and restarted leader, the
  bridge repair, and a stalled realtime plant's deadline misses.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import pytest

from bus_config import defaults as D
from bus_config.wire import codec
from concord.config import RunConfig
from concord.sim.loopback import LoopbackRun
from concord.sim.vectorised import simulate
from plant.kinematics import global_chords, initial_state, tip_position
from segment_agent.core import AgentCore
from tip_leader.core import LeaderCore

EPS = float(np.finfo(float).eps)
TARGET_3D = [1.0, 2.5, 1.5]
FAULT_TIMING = {"cmd_timeout": 0.2}
LATENCY = 1e-3  # s per hop in fault runs: the virtual clock moves with every round (0 settles a round at once)


class Trace:
    """What a run's bus carried, by tick: the plant's state at each stage-0 round, every command, term and
    event, and when each tick's tip went out."""

    def __init__(self, run: LoopbackRun) -> None:
        self.run = run
        self.state: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.tip: dict[int, np.ndarray] = {}
        self.tip_time: dict[int, float] = {}
        self.cmds: dict[tuple[int, int], dict[int, tuple[np.ndarray, np.ndarray]]] = {}
        self.terms: list[Any] = []
        self.events: list[Any] = []
        run.bus.taps.append(self._tap)

    def _tap(self, t: float, sender: str, key: str, payload: bytes) -> None:
        if sender not in self.run.bus.nodes:  # what a test injects is no part of the run's own traffic
            return
        keys = self.run.keys
        if key == keys.tip():
            msg = codec.decode("tip", payload)
            if msg.stage == 0:
                p, R = self.run.plant.state  # the state this round senses (it steps only once the round closes)
                n = self.run.plant.n
                self.state[msg.tick] = (np.array(p, dtype=float), np.array(R, dtype=float).reshape(n, 3, 3))
                self.tip[msg.tick] = np.array(msg.tip)
                self.tip_time[msg.tick] = t
        elif key.endswith("/cmd"):
            msg = codec.decode("cmd", payload)
            self.cmds.setdefault((msg.tick, msg.stage), {})[msg.index] = (np.array(msg.v), np.array(msg.omega))
        elif key == keys.term():
            self.terms.append(codec.decode("term", payload))
        elif key == keys.event():
            self.events.append(codec.decode("event", payload))

    def of(self, kind: str, source: str = "plant") -> list[Any]:
        return [e for e in self.events if e.kind == kind and e.source == source]

    def tip_rate(self, tick: int, live: Iterable[int]) -> tuple[np.ndarray, float]:
        """The tip rate the round's commands ask for, ``sum_i R_i (v_i + omega_i x p_i)`` over ``live`` (the
        chord rate of an RPR link), and the size of its terms (the scale of its round-off)."""
        p, R = self.state[tick]
        cmds = self.cmds[(tick, 0)]
        total, size = np.zeros(3), 0.0
        for i in live:
            v, w = cmds[i]
            chord_rate = R[i - 1] @ (v + np.cross(w, p[i - 1]))
            total += chord_rate
            size += np.abs(R[i - 1]).sum() * (np.abs(v).sum() + np.abs(w).sum() * np.abs(p[i - 1]).sum())
        return total, size


def assert_tip_obeys_minus_k_e(trace: Trace, ticks: Iterable[int], live: Callable[[int], list[int]],
                               target: np.ndarray, gain: float) -> None:
    """Eq. 24 at the discrete level: in every round the commanded tip rate is ``-K E`` (the Laplacian terms of
    the live edges cancel in ``sum_i R_i u_i``), to the round-off of the law and of this sum (a few dozen
    roundings of terms no larger than ``size``)."""
    checked = 0
    for k in ticks:
        rate, size = trace.tip_rate(k, live(k))
        error = trace.tip[k] - target
        assert np.abs(rate + gain * error).max() <= 32 * EPS * (size + gain * np.abs(error).sum()), k
        checked += 1
    assert checked > 0


def run_cfg(**kw: Any) -> RunConfig:
    return RunConfig(**{"segments": 5, "dt": 0.01, "duration": 2.0, "target": TARGET_3D, **kw})


def fault_run(cfg: RunConfig, waypoints: np.ndarray | None = None, **kw: Any) -> tuple[LoopbackRun, Trace]:
    run = LoopbackRun(cfg, cfg.waypoints() if waypoints is None else waypoints, latency=LATENCY,
                      timing={**FAULT_TIMING, **kw.pop("timing", {})}, **kw)
    return run, Trace(run)


def error_norm(tips: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.linalg.norm(tips - target, axis=-1)


# ------------------------------------------------------------------ lockstep equals the simulation


def assert_bit_for_bit(cfg: RunConfig, waypoints: np.ndarray) -> LoopbackRun:
    run = LoopbackRun(cfg, waypoints)
    result = run.run()
    sim = simulate(cfg, waypoints, record_chords=False)
    assert result["status"] == "ok" and result["rejected"] == 0
    tips = np.array(result["tips"])
    assert tips.shape == sim.tips.shape
    assert np.array_equal(tips, sim.tips)
    assert np.array_equal(np.array(result["p"]), sim.p_final) and np.array_equal(np.array(result["R"]), sim.R_final)
    return run


@pytest.mark.parametrize("segments", [1, 5, 24, 25])  # 24 = ROWS_MAX, the last chain stepped on float rows
def test_lockstep_euler_equals_the_simulation_bit_for_bit(segments: int) -> None:
    cfg = run_cfg(segments=segments, duration=0.25, target=[0.3 * segments, 0.4 * segments, 1.0])  # a 3-D target
    run = assert_bit_for_bit(cfg, cfg.waypoints())
    assert run.plant.on_rows is (segments <= 24)


@pytest.mark.parametrize("segments", [1, 5, 24, 25])
def test_lockstep_rk4_equals_the_simulation_bit_for_bit(segments: int) -> None:
    cfg = run_cfg(segments=segments, integrator="rk4", duration=0.05 if segments > 5 else 0.2,
                  target=[0.3 * segments, 0.4 * segments, 1.0])
    assert_bit_for_bit(cfg, cfg.waypoints())


def test_a_tracking_run_equals_the_simulation_bit_for_bit_through_its_switches() -> None:
    tip0 = tip_position(*initial_state(5, 1.0, 0.3))
    step = np.array([-0.06, 0.05, 0.04])
    waypoints = np.array([tip0 + j * step for j in range(1, 6)])
    cfg = run_cfg(duration=1.0, dt=0.02, gain=2.0, gamma=0.1)
    run = assert_bit_for_bit(cfg, waypoints)
    assert run.leader.switcher.reached >= 3  # the run did switch, several times


# ------------------------------------------------------------------ the paper's closed forms


def straight_run(integrator: str) -> tuple[np.ndarray, RunConfig]:
    """A straight robot (no bend) and a target on its axis: every command stays along the axis (``omega = 0``),
    so the tip moves exactly as the integrator steps ``Edot = -K E``."""
    cfg = run_cfg(init_bend=0.0, target=[3.2, 0.0, 0.0], integrator=integrator, duration=1.5)
    result = LoopbackRun(cfg, cfg.waypoints()).run()
    return np.array(result["tips"]), cfg


def test_euler_tip_error_is_one_minus_k_dt_to_the_k() -> None:
    tips, cfg = straight_run("euler")
    E = error_norm(tips, np.array(cfg.target))
    k = np.arange(len(E))
    closed = E[0] * (1.0 - cfg.gain * cfg.dt) ** k
    # each step rounds N chord updates and the N-term tip sum, each by at most eps of the tip's size
    assert np.all(np.abs(E - closed) <= k * 2 * cfg.segments * EPS * np.abs(tips).max())
    assert E[-1] < 0.4 * E[0]  # and it did decay


def test_rk4_tip_error_follows_rk4s_discrete_rate_and_the_exponential() -> None:
    tips, cfg = straight_run("rk4")
    E = error_norm(tips, np.array(cfg.target))
    k = np.arange(len(E))
    h = cfg.gain * cfg.dt
    rate = 1.0 - h + h**2 / 2 - h**3 / 6 + h**4 / 24  # RK4 on a linear equation: its Taylor polynomial
    assert np.all(np.abs(E - E[0] * rate**k) <= k * 8 * cfg.segments * EPS * np.abs(tips).max())
    # and the exponential (eq. 24) within RK4's global error: R(h) e^h = 1 + h^5 / 120 (1 + 0.95 h + O(h^2)),
    # so after k steps the relative error is k h^5 / 120 (1 + h) at most
    assert np.all(np.abs(E / (E[0] * np.exp(-h * k)) - 1.0) <= (1 + h) * k * h**5 / 120)


def test_in_every_round_the_commanded_tip_rate_is_minus_k_e() -> None:
    cfg = run_cfg(duration=1.0)
    run, trace = fault_run(cfg)
    run.run()
    assert_tip_obeys_minus_k_e(trace, range(100), lambda k: [1, 2, 3, 4, 5], np.array(TARGET_3D), cfg.gain)


def chord_spread(trace: Trace, live: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Per tick: ``|Gp_i - mean|`` over the live chords (2-norm over segments) and their mean."""
    spread, mean = [], []
    for k in sorted(trace.state):
        chords = global_chords(*trace.state[k])[np.array(live) - 1]
        mean.append(chords.mean(axis=0))
        spread.append(np.linalg.norm(chords - mean[-1]))
    return np.array(spread), np.array(mean)


def late_rate(spread: np.ndarray, dt: float) -> float:
    """The decay rate of ``spread`` in its late, linear window (1e-8 .. 1e-3 cm)."""
    window = (spread > 1e-8) & (spread < 1e-3)
    assert window.sum() > 50
    t = np.arange(len(spread)) * dt
    return float(-np.polyfit(t[window], np.log(spread[window]), 1)[0])


def euler_consensus_rate(n: int, dt: float) -> float:
    """Eq. 33 stepped by Euler: the slowest consensus mode shrinks by ``1 - lambda_2 dt`` a step,
    ``lambda_2 = 2 - 2 cos(pi / n)`` of the n-node path."""
    return -math.log(1.0 - (2.0 - 2.0 * math.cos(math.pi / n)) * dt) / dt


def test_the_chords_reach_consensus_at_lambda_2_and_share_the_target() -> None:
    """Gp_i -> p_d / N, at the rate of the path Laplacian's lambda_2 (K above it, so that mode is the late one;
    the faster modes and the O(spread^2) rotation terms are far below 1e-6 of it in the window)."""
    cfg = run_cfg(dt=0.1, duration=30.0, gain=1.5)
    run = LoopbackRun(cfg, cfg.waypoints())
    trace = Trace(run)
    result = run.run()
    spread, _ = chord_spread(trace, [1, 2, 3, 4, 5])
    assert late_rate(spread, cfg.dt) == pytest.approx(euler_consensus_rate(5, cfg.dt), rel=1e-6)
    chords = global_chords(np.array(result["p"]), np.array(result["R"]))
    assert np.abs(chords - np.array(TARGET_3D) / 5).max() < 1e-4  # p_d / N, as far as the spread is gone


# ------------------------------------------------------------------ dead, frozen and restarted agents


def test_a_killed_middle_agent_is_held_still_and_the_live_chain_still_obeys_minus_k_e() -> None:
    cfg = run_cfg()
    run, trace = fault_run(cfg)
    run.on_tick(50, lambda: run.bus.kill("seg3"))
    result = run.run()
    assert [(e.tick, e.segment) for e in trace.of("death")] == [(50, 3)]
    assert all(3 not in trace.cmds[(k, 0)] for k in range(50, 200))
    held = trace.state[50][0][2]
    assert all(np.array_equal(trace.state[k][0][2], held) for k in range(50, 200))  # its chord, frozen

    def live(k: int) -> list[int]:
        return [1, 2, 3, 4, 5] if k < 50 else [1, 2, 4, 5]

    assert_tip_obeys_minus_k_e(trace, range(200), live, np.array(TARGET_3D), cfg.gain)
    E = error_norm(np.array(result["tips"]), np.array(TARGET_3D))
    assert np.all(np.diff(E) < 0)  # it converges all along, the chain split or not


def test_a_tick_action_fires_on_the_plants_own_tip_only() -> None:
    """A tip the codec refuses, or a valid one of an earlier tick from another sender, fires no tick's action
    and stops no run: the kill happens at the plant's own tip of its tick, as in a run with no such tip."""
    cfg = run_cfg(duration=0.5)
    run, trace = fault_run(cfg)
    run.on_tick(30, lambda: run.bus.kill("seg3"))
    forged = codec.encode_tip(30, 0, 0.3, [0.0, 0.0, 1.0], [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], 5, 5)
    run.bus.publish(run.keys.tip(), b"\xff", sender="intruder")
    run.bus.publish(run.keys.tip(), forged, sender="intruder")
    result = run.run()
    assert [(e.tick, e.segment) for e in trace.of("death")] == [(30, 3)]
    assert result["status"] == "ok" and result["ticks"] == cfg.ticks


def test_a_killed_end_agent_hands_the_term_to_the_nearest_live_segment() -> None:
    cfg = run_cfg()
    run, trace = fault_run(cfg)
    run.on_tick(50, lambda: run.bus.kill("seg5"))
    run.run()
    assert {t.index for t in trace.terms if t.tick < 50} == {5}
    assert {t.index for t in trace.terms if t.tick > 50} == {4}
    assert run.agents[4].term_subscribed and not run.agents[3].term_subscribed
    # the round the end died in was planned with 5 at the end, so it had no term at all: the Laplacian terms
    # alone, whose sum is zero; from the next round on, the term reaches segment 4
    rate, size = trace.tip_rate(50, [1, 2, 3, 4])
    assert np.abs(rate).max() <= 32 * EPS * size
    assert_tip_obeys_minus_k_e(trace, range(51, 200), lambda k: [1, 2, 3, 4], np.array(TARGET_3D), cfg.gain)


def test_a_frozen_leader_shows_as_the_live_ends_silence_and_the_stale_event_says_so() -> None:
    """A frozen leader keeps its token (until its lease lapses), so the plant sees only that the end segment's
    command does not come, which waits for the leader's term: its stale event says it is the live end that may
    be waiting for the term.  The plant then plays segment 4 as the live end, which waits for the term in turn,
    and says the same; no other segment is held."""
    cfg = run_cfg(duration=2.0)
    run, trace = fault_run(cfg)

    def freeze() -> None:
        run.bus.freeze("leader")
        run.bus.at(run.bus.now + 0.5, lambda: run.bus.thaw("leader"))  # longer than cmd_timeout

    run.on_tick(50, freeze)
    run.run()
    held = [(e.segment, json.loads(e.detail)) for e in trace.of("stale")]
    term = {"detected_by": "cmd timeout", "timeout_s": 0.2, "waits_for_term": True}
    assert held == [(5, term), (4, term)], held


def test_a_frozen_agent_and_its_waiting_neighbours_go_stale_then_rejoin() -> None:
    """A freeze longer than cmd_timeout: 3 sends no state, so 2 and 4 wait for it; all three time out, and the
    neighbours' stale events name it.  2 and 4, sensed alone, answer at once; 3 rejoins once thawed."""
    cfg = run_cfg(duration=3.0)
    run, trace = fault_run(cfg)
    thaw_after = 0.5  # s, longer than cmd_timeout

    def freeze() -> None:
        run.bus.freeze("seg3")
        run.bus.at(run.bus.now + thaw_after, lambda: run.bus.thaw("seg3"))

    run.on_tick(50, freeze)
    result = run.run()
    stale = {e.segment: json.loads(e.detail) for e in trace.of("stale")}
    assert stale == {2: {"detected_by": "cmd timeout", "timeout_s": 0.2, "neighbours_silent": [3]},
                     3: {"detected_by": "cmd timeout", "timeout_s": 0.2, "neighbours_silent": [2, 4]},
                     4: {"detected_by": "cmd timeout", "timeout_s": 0.2, "neighbours_silent": [3]}}
    assert {e.tick for e in trace.of("stale")} == {50}
    rejoins = [(e.segment, e.tick) for e in trace.of("rejoin")]
    assert rejoins[:2] == [(2, 51), (4, 51)] and len(rejoins) == 3 and rejoins[2][0] == 3
    back = rejoins[2][1]
    assert trace.tip_time[back] >= trace.tip_time[50] + thaw_after  # not before the thaw
    assert result["stale_rounds"] == back - 50 + 1  # every tick from the freeze to the rejoin held 3 still
    assert set(result["rejected_by_reason"]) == {"stale"}  # its backlog's commands, of rounds long gone
    assert all(3 in trace.cmds[(k, 0)] for k in range(back + 1, 300))
    assert_tip_obeys_minus_k_e(trace, range(back + 1, 300), lambda k: [1, 2, 3, 4, 5], np.array(TARGET_3D),
                               cfg.gain)
    E = error_norm(np.array(result["tips"]), np.array(TARGET_3D))
    assert np.all(np.diff(E[back:]) < 0)


def test_a_killed_agent_restarted_takes_part_again() -> None:
    cfg = run_cfg()
    run, trace = fault_run(cfg)
    fresh = AgentCore(3, cfg.mode, log=run.log)
    run.on_tick(50, lambda: run.bus.kill("seg3"))
    run.on_tick(100, lambda: run.bus.add("seg3", fresh))
    result = run.run()
    assert [e.segment for e in trace.of("death")] == [3]
    assert [e.tick for e in trace.of("join") if e.segment == 3 and e.tick > 0] == [100]
    assert fresh.commands == 100 and result["rejected"] == 0  # ticks 100..199 (100 alone, not counted)

    def live(k: int) -> list[int]:
        return [1, 2, 4, 5] if 50 <= k <= 100 else [1, 2, 3, 4, 5]

    assert_tip_obeys_minus_k_e(trace, range(200), live, np.array(TARGET_3D), cfg.gain)
    p_at_restart = trace.state[101][0][2]
    assert not np.array_equal(trace.state[150][0][2], p_at_restart)  # its chord moves again


def test_the_bridge_repair_keeps_the_chain_in_consensus_across_a_dead_segment() -> None:
    """--repair bridge: 2 and 4 sum over each other, so the live chords are one path of 4 and agree (at its
    lambda_2); without it the chain splits and its two parts do not agree."""
    cfg = run_cfg(dt=0.05, duration=25.0, gain=1.5, repair="bridge")
    run, trace = fault_run(cfg)
    run.on_tick(20, lambda: run.bus.kill("seg3"))
    run.run()
    assert run.plant.s.bridge and "concord/arm/seg/4/state" in run.agents[2].subscriptions
    spread, _ = chord_spread(trace, [1, 2, 4, 5])
    assert late_rate(spread[20:], cfg.dt) == pytest.approx(euler_consensus_rate(4, cfg.dt), rel=1e-6)
    assert_tip_obeys_minus_k_e(trace, range(20, 100), lambda k: [1, 2, 4, 5], np.array(TARGET_3D), cfg.gain)

    split, split_trace = fault_run(run_cfg(dt=0.05, duration=10.0, gain=1.5))
    split.on_tick(20, lambda: split.bus.kill("seg3"))
    split.run()
    parts, _ = chord_spread(split_trace, [1, 2, 4, 5])
    assert parts[-1] > 0.1  # two parts, each in consensus within itself, not with each other
    assert "concord/arm/seg/4/state" not in split.agents[2].subscriptions


# ------------------------------------------------------------------ the leader


def test_a_killed_leader_leaves_the_tip_exactly_still() -> None:
    cfg = run_cfg(duration=1.0)
    run, trace = fault_run(cfg)
    run.on_tick(50, lambda: run.bus.kill("leader"))
    result = run.run()
    tips = np.array(result["tips"])
    assert [e.tick for e in trace.of("leader_lost")] == [50]
    assert np.all(tips[50:] == tips[50])  # zero drift, not a small one
    assert not np.array_equal(tips[49], tips[50])  # it moved until then


def test_a_frozen_leader_makes_the_run_crawl_then_hold_still_until_a_new_leader() -> None:
    """stop:leader: the frozen leader's token stays, so every round waits cmd_timeout for its term (a tick per
    timeout); once its lease lapses (here a kill after ``lease`` s) the plant holds the robot exactly still, and a
    new leader sets it moving again."""
    cfg = run_cfg(duration=2.0)
    run, trace = fault_run(cfg)
    timeout, lease = FAULT_TIMING["cmd_timeout"], 2.0
    new_leader = LeaderCore(cfg.waypoints(), cfg.gain, cfg.gamma, log=run.log, resume=True)

    def freeze() -> None:
        run.bus.freeze("leader")
        run.bus.at(run.bus.now + lease, lambda: run.bus.kill("leader"))

    run.on_tick(50, freeze)
    run.on_tick(100, lambda: run.bus.add("leader", new_leader))
    result = run.run()
    crawl = round(lease / timeout)
    lost = [e.tick for e in trace.of("leader_lost")]
    assert lost == [50 + crawl]
    gaps = np.diff([trace.tip_time[k] for k in range(50, 50 + crawl + 1)])
    assert np.allclose(gaps, timeout, rtol=0, atol=1e-12)  # one tick per cmd_timeout
    assert {e.segment for e in trace.of("stale")} == {4, 5}  # the live end in turn, waiting for the term
    tips = np.array(result["tips"])
    assert np.all(tips[lost[0]:101] == tips[lost[0]])  # exactly still while the leader is gone
    assert [e.tick for e in trace.of("leader_back")] == [100]
    assert not np.array_equal(tips[102], tips[101])
    E = error_norm(tips, np.array(TARGET_3D))
    assert E[-1] < 0.5 * E[100]


@pytest.mark.parametrize(("token_lag", "subscribe_lag"), [(0.03, 0.01), (0.01, 0.04)])
def test_a_restarted_leader_moves_no_round_before_its_term_is_in(token_lag: float, subscribe_lag: float) -> None:
    """The new leader's token reaches the plant before the end agent (``token_lag``), and its tip subscription
    takes hold after its token (``subscribe_lag``): the plant holds the robot until the end's command holds the
    term, sends the open round's tip again for a leader that missed it, and every round after obeys -K E."""
    cfg = run_cfg(duration=2.0)
    run, trace = fault_run(cfg)
    new_leader = LeaderCore(cfg.waypoints(), cfg.gain, cfg.gamma, log=run.log)

    def restart() -> None:
        run.bus.set_token_lag("seg5", token_lag)
        run.bus.add("leader", new_leader, subscribe_lag=subscribe_lag)

    run.on_tick(50, lambda: run.bus.kill("leader"))
    run.on_tick(100, restart)
    result = run.run()
    (lost,) = [e.tick for e in trace.of("leader_lost")]
    (back,) = trace.of("leader_back")
    assert lost == 50 and json.loads(back.detail) == {"detected_by": "term", "token_tick": 100}
    assert back.tick > 100  # the token alone moved nothing
    tips = np.array(result["tips"])
    assert np.all(tips[lost:back.tick + 1] == tips[lost]) and not np.array_equal(tips[back.tick + 1], tips[lost])
    assert trace.of("stale") == []  # a leader deaf to the round's first tip heard it again: no round timed out
    resent = run.plant.stats()["tip_resends"]
    assert resent >= 1 and (resent > 1) == (subscribe_lag > token_lag)  # more than the one at the token if deaf
    last = max(k for k in trace.tip if (k, 0) in trace.cmds and len(trace.cmds[(k, 0)]) == 5)
    assert_tip_obeys_minus_k_e(trace, range(back.tick, last + 1), lambda k: [1, 2, 3, 4, 5], np.array(TARGET_3D),
                               cfg.gain)
    assert np.all(np.diff(error_norm(tips[back.tick:], np.array(TARGET_3D))) < 0)  # Edot = -K E: every tick closer


def test_a_restarted_leader_resumes_at_the_waypoint_nearest_the_tip() -> None:
    """A tracking run: the leader dies between waypoints 1 and 2, the robot holds still, and the restarted
    leader (resume) takes up the waypoint nearest the held tip, not the first, and the run reaches the last."""
    tip0 = tip_position(*initial_state(5, 1.0, 0.3))
    step = np.array([-0.4, 0.3, 0.2])
    waypoints = np.array([tip0 + j * step for j in range(1, 5)])
    cfg = run_cfg(duration=12.0, dt=0.02, gain=1.5, gamma=0.02)
    run, trace = fault_run(cfg, waypoints)
    new_leader = LeaderCore(waypoints, cfg.gain, cfg.gamma, log=run.log, resume=True)
    plan: dict[str, int] = {}

    def on_switch(_t: float, _sender: str, key: str, payload: bytes) -> None:
        if key == run.keys.event() and not plan:
            event = codec.decode("event", payload)
            if event.kind == "waypoint" and json.loads(event.detail)["next"] == 2:
                plan["kill"], plan["restart"] = event.tick + 30, event.tick + 60  # some way toward waypoint 2
                run.on_tick(plan["kill"], lambda: run.bus.kill("leader"))
                run.on_tick(plan["restart"], lambda: run.bus.add("leader", new_leader))

    run.bus.taps.append(on_switch)
    result = run.run()
    tips = np.array(result["tips"])
    held = tips[plan["kill"]]
    assert np.all(tips[plan["kill"]:plan["restart"] + 1] == held)
    nearest = int(np.argmin(np.linalg.norm(waypoints - held, axis=1)))
    assert nearest == 2
    first = next(t for t in trace.terms if t.tick >= plan["restart"] + 1)
    assert first.waypoint == nearest  # resumed there, not at waypoint 0
    resumed = [json.loads(e.detail)["reached"] for e in trace.of("waypoint", "leader") if e.tick > plan["restart"]]
    assert resumed == [2, 3]  # it reached 2 and then 3: none before 2 again
    assert new_leader.switcher.reached == 4 and error_norm(tips[-1], waypoints[-1]) < cfg.gamma


# ------------------------------------------------------------------ realtime


def test_a_stalled_realtime_plant_counts_its_deadline_misses_exactly() -> None:
    """The plant frozen between ticks for a known time: its next tick comes late by that time less the half
    period left; more than half a period late is a miss (plant/core.py)."""
    cfg = run_cfg(segments=3, duration=0.5, mode="realtime", rate=100.0, target=[-1.0, 2.0, 0.5])
    run = LoopbackRun(cfg, cfg.waypoints())
    period = 1.0 / cfg.rate
    stalls = [(0.105, 1.1 * period), (0.205, 0.8 * period), (0.305, 4.5 * period)]  # late 0.6, 0.3, 4 periods
    for at, length in stalls:
        run.bus.at(at, lambda: run.bus.freeze("plant"))
        run.bus.at(at + length, lambda: run.bus.thaw("plant"))
    result = run.run()
    assert result["deadline_misses"] == 2
    assert result["ticks"] == 50 and result["status"] == "ok"
    # each miss noted as (due, begun): the ticks due at 0.11 and 0.31 s began when their stalls ended
    (due1, begun1), (due2, begun2) = run.plant.late_ticks
    assert (due1, begun1) == pytest.approx((0.11, 0.105 + 1.1 * period), abs=1e-9)
    assert (due2, begun2) == pytest.approx((0.31, 0.305 + 4.5 * period), abs=1e-9)
    assert result["worst_miss_ms"] == pytest.approx(4.0 * period * 1e3, abs=1e-6)



def test_the_plant_keeps_its_first_misses_and_the_worst_of_all(monkeypatch: pytest.MonkeyPatch) -> None:
    """With room for one miss noted (defaults LATE_NOTED), the plant keeps the first and still reports the
    lateness of the worst, the later one."""
    from bus_config import defaults as D

    monkeypatch.setattr(D, "LATE_NOTED", 1)
    cfg = run_cfg(segments=3, duration=0.5, mode="realtime", rate=100.0, target=[-1.0, 2.0, 0.5])
    run = LoopbackRun(cfg, cfg.waypoints())
    period = 1.0 / cfg.rate
    for at, length in [(0.105, 1.1 * period), (0.305, 4.5 * period)]:
        run.bus.at(at, lambda: run.bus.freeze("plant"))
        run.bus.at(at + length, lambda: run.bus.thaw("plant"))
    result = run.run()
    assert result["deadline_misses"] == 2 and len(run.plant.late_ticks) == 1
    assert run.plant.late_ticks[0][0] == pytest.approx(0.11, abs=1e-9)
    assert result["worst_miss_ms"] == pytest.approx(4.0 * period * 1e3, abs=1e-6)
    assert run.bus.now == pytest.approx(0.5 + 4 * period, abs=1e-9)  # the 4 periods lost are not caught up


@pytest.mark.parametrize("shape", ["continuous", "free"])
def test_a_realtime_run_on_float_rows_equals_it_on_numpy_bit_for_bit(shape: str,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The realtime plant steps short chains on float rows (plant/rows.py), as lockstep does: the same run on
    numpy's arrays (ROWS_MAX 0) gives every tip and the final state to the bit, through a frozen agent held
    still and back, and (continuous shapes) every step's null-space turns."""
    from bus_config import defaults as D
    from plant import rows

    stepped = {"euler": 0, "null_turn": 0}  # steps the rows took (not handed to numpy)

    def counted(name: str) -> Any:
        original = getattr(rows, name)

        def call(*args: Any) -> Any:
            out = original(*args)
            stepped[name] += out is not None
            return out
        return call

    def play() -> tuple[LoopbackRun, dict]:
        cfg = run_cfg(duration=0.6, mode="realtime", rate=100.0, shape=shape)
        run = LoopbackRun(cfg, cfg.waypoints(), timing={"stale": 0.05})
        run.bus.at(0.2, lambda: run.bus.freeze("seg3"))
        run.bus.at(0.35, lambda: run.bus.thaw("seg3"))
        return run, run.run()

    for name in stepped:
        monkeypatch.setattr(rows, name, counted(name))
    rows_run, on_rows = play()
    assert stepped["euler"] == 60 and (stepped["null_turn"] > 30 if shape == "continuous" else not stepped["null_turn"])
    monkeypatch.setattr(D, "ROWS_MAX", 0)
    numpy_run, on_numpy = play()
    assert stepped["euler"] == 60  # none on rows this time
    assert rows_run.plant.on_rows and not numpy_run.plant.on_rows
    assert on_rows["stale_rounds"] > 0 and on_rows["ticks"] == 60  # seg3 was held still for a while
    for key in ("tips", "p", "R", "stale_rounds", "deadline_misses"):
        assert json.dumps(on_rows[key]) == json.dumps(on_numpy[key]), key  # repr: every bit, -0.0 too


def test_an_unstalled_realtime_run_misses_no_deadline() -> None:
    cfg = run_cfg(segments=3, duration=0.3, mode="realtime", rate=100.0)
    result = LoopbackRun(cfg, cfg.waypoints()).run()
    assert result["deadline_misses"] == 0 and result["stale_rounds"] == 0 and result["ticks"] == 30
    E = error_norm(np.array(result["tips"]), np.array(TARGET_3D))
    assert E[-1] < E[0]


def test_up_and_sim_announce_the_same_config_and_resim_and_runlog_read_either_alike(tmp_path: Any) -> None:
    """One builder (concord.config.config_event_detail) for ``concord up``'s and the loopback run's ``config``
    event: the same keys and values (timing included) but for where it is recorded and who says it; the
    recorded one reads back whole (runlog) and sets the run's shape term as the other would (resim)."""
    from concord.analysis.resim import Resim
    from concord.analysis.runlog import read_run
    from concord.launch.launcher import Launch, Launcher

    cfg = run_cfg(segments=3, duration=0.05, shape="continuous", shape_gain=2.0)
    waypoints = cfg.waypoints()
    timing = {"cmd_timeout": 2.5, "stale": 0.3}
    launch = Launch(run_dir=tmp_path / "up", record=tmp_path / "up.mcap", **timing)
    up = Launcher(cfg, waypoints, launch).config_detail()
    record = tmp_path / "sim.mcap"
    run = LoopbackRun(cfg, waypoints, record=record, timing=timing)
    sim = run.config_detail()
    assert list(up) == list(sim)  # the same keys, in the same order
    assert (up["source"], sim["source"]) == ("concord up", "concord sim")
    assert (up["cmd_timeout"], up["stale"], sim["cmd_timeout"], sim["stale"]) == (2.5, 0.3, 2.5, 0.3)
    assert (up["record"], sim["record"]) == (str(tmp_path / "up.mcap"), str(record))
    same = {k: v for k, v in up.items() if k not in ("source", "record")}
    assert same == {k: v for k, v in sim.items() if k not in ("source", "record")}
    run.run()
    assert read_run(record).config == json.loads(json.dumps(sim, allow_nan=False))  # strict JSON, read back whole
    shapes = []
    for detail in (up, sim):
        resim = Resim(record)
        resim._note_shape(codec.decode("event", codec.encode_event("config", "x", detail=detail)))
        shapes.append((resim.shape, resim.realise))
    assert shapes[0] == shapes[1] == ({0: (2.0, True)}, {0: ""})


def test_a_long_configuration_is_announced_whole_and_one_too_long_for_an_event_is_refused(tmp_path: Any) -> None:
    """A run's config event carries its whole configuration: a description longer than an event's kind may be and a
    robot of 120 arcs with their limits reach every core and the recording whole (the plant refuses nothing); a
    configuration whose event would be longer than ``MAX_DETAIL`` is refused before the run, naming what made it
    long, and the largest a scenario file can give a distributed run fits."""
    from concord.analysis.runlog import read_run
    from concord.config import config_event_problem, make_config

    n = 120
    lengths = [1.0 + k / 7919.0 for k in range(n)]  # full-precision floats, as a measured robot's
    robot = {"segments": n, "lengths": lengths, "length_limits": [[0.5 + k / 6007.0, 1.5 + k / 5003.0]
                                                                 for k in range(n)]}
    cfg = make_config({"description": "d" * (2 * D.MAX_STRING), "robot": robot, "duration": 0.03,
                       "target": [3.0, 40.0, 0.0]}, {})
    assert config_event_problem(cfg) is None
    record = tmp_path / "long.mcap"
    run = LoopbackRun(cfg, cfg.waypoints(), record=record)
    result = run.run()
    assert result["rejected"] == 0 and run.plant.rejects.total == 0
    config = read_run(record).config
    assert config["description"] == cfg.description and config["lengths"] == lengths
    assert config["length_limits"] == robot["length_limits"]

    wide = make_config({"robot": {"segments": 60_000, "length": 1.2345678901234567,
                                  "length_limits": [0.1234567890123456, 2.345678901234567]}}, {})
    problem = config_event_problem(wide)
    assert problem is not None and problem.startswith("robot: the run's configuration takes ") and \
        "60000 arcs" in problem and f"more than the {D.MAX_DETAIL} an event carries" in problem, problem
    biggest = {"segments": D.MAX_DISTRIBUTED_SEGMENTS, "length": 1.2345678901234567,
               "length_limits": [0.1234567890123456, 2.345678901234567]}
    ascii_ = make_config({"description": "d" * D.MAX_SCENARIO_BYTES, "robot": biggest}, {})
    assert config_event_problem(ascii_) is None  # a scenario file's longest plain description, the most arcs up runs
    said = make_config({"description": "\u00e9" * (D.MAX_SCENARIO_BYTES // 2), "robot": biggest}, {})  # 2 bytes each
    problem = config_event_problem(said)  # escaped in JSON to six characters each
    assert problem is not None and problem.startswith("description: ") and "give a shorter one" in problem, problem


def test_a_run_that_overshoots_a_far_target_is_no_message_any_core_refuses() -> None:
    """K dt = 1.4 (inside Euler's bound of 2) overshoots: one segment's tip goes past its target at the farthest
    a target may be, beyond MAX_COORD, and its error still falls as |1 - K dt|^k. Every sense, state, term and
    tip of it is within the codec's bounds: no core refuses one, and the run converges."""
    from concord.config import make_config

    cfg = make_config(None, {"segments": 1, "dt": 10.0, "gain": 0.14, "target": [0.99 * D.MAX_COORD, 0.0, 0.0],
                             "duration": 600.0, "shape": "free"})
    run = LoopbackRun(cfg, cfg.waypoints())
    result = run.run()
    tips = np.asarray(result["tips"])
    assert np.abs(tips[:, 0]).max() > D.MAX_COORD  # the overshoot this is about
    cores = [run.plant, run.leader, *run.agents.values()]
    assert [c.rejects.total for c in cores] == [0] * len(cores)
    assert result["stale_rounds"] == 0 and np.linalg.norm(tips[-1] - cfg.target) < cfg.gamma
