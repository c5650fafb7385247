"""The PCC plant distributed (plant/pcc_core.py, segment_agent/core.py's realisation, concord/sim/loopback.py):
the plant, N agents and the leader on the loopback bus, on the virtual clock.

* lockstep equals ``concord sim --plant pcc`` (``concord.sim.pcc.simulate_config``) bit for bit, with each
  realisation, through waypoint switches and with the robot's stops holding;
* on the wire, every command solves the realisation equation ``J_f (L', a') = v + (omega_z - psi') z x p``
  (to the round-off of a 2x2 normal-equations solve, ``eps kappa(J_f)^2``), and the frame rate it took is the
  relay the protocol promises: exact, the upstream bend rates of the same round summed in chain order; late,
  the upstream neighbour's relay of the round before; naive, none;
* faults: a dead segment holds its bend and length and its downstream neighbour's relay treats it as zero (a
  bridged neighbour takes the relay across the gap, exact, for the dead one's bend rate is zero); a frozen
  segment stalls the exact sweep below it for one round, then the chain goes on without it;
* the plant refuses commands without the two rates; the summary reports the damping and the stops.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from bus_config import defaults as D
from bus_config.wire import codec
from concord.config import RunConfig, make_config, validate
from concord.sim.loopback import LoopbackRun
from concord.sim.pcc import arm_of, simulate_config
from concord.sim.vectorised import simulate
from plant.kinematics import rotz
from plant.pcc_core import PccPlantCore
from segment_agent import realise
from segment_agent.core import AgentCore, run_shape_gain

EPS = float(np.finfo(float).eps)
TARGET = [-1.5, 3.5, 0.0]
LATENCY = 1e-3  # s per hop: the virtual clock moves with every message (0 settles a round at once)


def pcc_cfg(**kw: Any) -> RunConfig:
    return validate(RunConfig(**{"segments": 5, "dt": 0.01, "duration": 0.6, "target": TARGET, "plant": "pcc",
                                 **kw}))


class Wire:
    """Every command and event of a run, and the plant's arcs at each tick's first round."""

    def __init__(self, run: LoopbackRun) -> None:
        self.run = run
        self.cmds: dict[int, dict[int, Any]] = {}
        self.events: list[Any] = []
        self.arcs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.senses: dict[tuple[int, int], Any] = {}
        run.bus.taps.append(self._tap)

    def _tap(self, _t: float, _sender: str, key: str, payload: bytes) -> None:
        keys = self.run.keys
        if key.endswith("/cmd"):
            msg = codec.decode("cmd", payload)
            self.cmds.setdefault(msg.tick, {})[msg.index] = msg
        elif key.endswith("/sense"):
            msg = codec.decode("sense", payload)
            self.senses[(msg.tick, msg.index)] = msg
        elif key == keys.event():
            self.events.append(codec.decode("event", payload))
        elif key == keys.tip():
            msg = codec.decode("tip", payload)
            arm = self.run.plant.arm
            self.arcs[msg.tick] = (arm.L.copy(), arm.a.copy())

    def of(self, kind: str) -> list[Any]:
        return [e for e in self.events if e.kind == kind]


def wired(cfg: RunConfig, latency: float = 0.0, **kw: Any) -> tuple[LoopbackRun, Wire]:
    run = LoopbackRun(cfg, cfg.waypoints(), latency=latency, **kw)
    return run, Wire(run)


# ------------------------------------------------------------------ lockstep equals the simulation


def assert_equals_the_simulation(cfg: RunConfig, latency: float = 0.0, waypoints: np.ndarray | None = None
                                 ) -> tuple[LoopbackRun, dict, Wire]:
    waypoints = cfg.waypoints() if waypoints is None else waypoints
    run = LoopbackRun(cfg, waypoints, latency=latency)
    wire = Wire(run)
    result = run.run()
    sim = simulate_config(cfg, waypoints)
    assert isinstance(run.plant, PccPlantCore) and all(a.realise == cfg.realise for a in run.agents.values())
    assert result["status"] == "ok" and result["rejected"] == 0
    assert np.array_equal(np.array(result["tips"]), sim.tips)
    assert np.array_equal(result["lengths"], sim.shape["final_arc_lengths"])
    assert np.array_equal(result["bends"], sim.shape["final_bends"])
    assert np.array_equal(np.array(result["p"]), sim.p_final) and np.array_equal(np.array(result["R"]), sim.R_final)
    dist, ref = run.summary(result), sim.summary()
    assert {k: v for k, v in dist.items() if k in ref} == ref  # every figure of the summary, the same
    return run, result, wire


@pytest.mark.parametrize("realise_mode", ["exact", "late", "naive"])
def test_lockstep_equals_the_simulation_bit_for_bit(realise_mode: str) -> None:
    assert_equals_the_simulation(pcc_cfg(realise=realise_mode), latency=LATENCY)


@pytest.mark.parametrize("realise_mode", ["exact", "late"])
def test_a_tracking_run_held_at_its_stops_equals_the_simulation(realise_mode: str) -> None:
    """Unequal arcs whose stops hold (bend 0.6 rad, lengths 0.9..1.2 cm), waypoints that switch."""
    robot = {"lengths": [1.1, 1.0, 0.9, 1.0], "length_limits": [0.9, 1.2], "bend_limit": 0.6}
    cfg = make_config({"robot": robot, "gain": 1.5, "gamma": 0.05, "dt": 0.02, "duration": 3.0},
                      {"plant": "pcc", "realise": realise_mode})
    arm = arm_of(cfg)
    tip0 = arm.tip(arm.chords(), arm.frame_angles())
    waypoints = np.array([tip0 + j * np.array([0.05, -0.1, 0.0]) for j in range(1, 6)])
    run, result, wire = assert_equals_the_simulation(cfg, waypoints=waypoints)
    assert run.leader.switcher.reached >= 2  # it switched
    assert result["stops_held"] > 0 and result["first_stop"] is not None
    lo, hi = np.array(result["length_range"]).T
    assert lo.min() >= 0.9 and hi.max() <= 1.2 and result["max_bend"] <= 0.6  # the stops held it inside
    stops = wire.of("stop")
    assert stops and {e.segment for e in stops} <= set(range(1, 5))


# ------------------------------------------------------------------ the realisation and the relay on the wire


def realisation_residual(msg: Any, sense: Any) -> tuple[float, float]:
    """``|J_f x - t|`` of one command against its sense, and the bound ``16 eps kappa(J_f)^2 |t|`` of the damped
    normal-equations solve (``J_f`` at the arc the agent reads off its chord)."""
    p = list(sense.p)
    j = np.array(realise.chord_jacobian(*realise.arc_of_chord(p))).reshape(2, 2)
    turn = msg.omega[2] - msg.frame_rate
    t = np.array([msg.v[0] - turn * p[1], msg.v[1] + turn * p[0]])
    x = np.array([msg.length_rate, msg.bend_rate])
    scale = float(np.abs(t).max() + np.abs(j).max() * np.abs(x).max())
    return float(np.abs(j @ x - t).max()), 16 * EPS * np.linalg.cond(j) ** 2 * scale


def test_exact_relay_sums_the_upstream_bend_rates_of_the_round_and_realises_the_law() -> None:
    run, wire = wired(pcc_cfg(realise="exact"), latency=LATENCY)
    run.run()
    for k, cmds in wire.cmds.items():
        assert set(cmds) == {1, 2, 3, 4, 5}
        total = 0.0
        for i in range(1, 6):
            assert cmds[i].frame_rate == total  # bit for bit: psi_i' = a_1' + ... + a_{i-1}', in chain order
            total += cmds[i].bend_rate
            assert cmds[i].damping == 0.0  # far from a singular J_f
            residual, bound = realisation_residual(cmds[i], wire.senses[(k, i)])
            assert residual <= bound, (k, i)
    assert max(abs(c.bend_rate) for c in wire.cmds[0].values()) > 0.1  # the frames did turn


def test_late_relay_is_the_upstream_relay_of_the_round_before() -> None:
    run, wire = wired(pcc_cfg(realise="late"), latency=LATENCY)
    result = run.run()
    assert sorted(wire.cmds) == list(range(result["ticks"])) and result["ticks"] > 2  # every tick's commands seen
    assert any(c.frame_rate != 0.0 for cmds in wire.cmds.values() for c in cmds.values())  # a relay was carried
    for k, cmds in wire.cmds.items():
        for i in range(1, 6):
            before = wire.cmds.get(k - 1)
            expected = 0.0 if i == 1 or before is None else before[i - 1].frame_rate + before[i - 1].bend_rate
            assert cmds[i].frame_rate == expected, (k, i)
            residual, bound = realisation_residual(cmds[i], wire.senses[(k, i)])
            assert residual <= bound, (k, i)


def test_naive_realisation_ignores_the_frame() -> None:
    run, wire = wired(pcc_cfg(realise="naive", duration=0.2))
    run.run()
    for k, cmds in wire.cmds.items():
        for i, msg in cmds.items():
            assert msg.frame_rate == 0.0
            p = list(wire.senses[(k, i)].p)
            j = np.array(realise.chord_jacobian(*realise.arc_of_chord(p))).reshape(2, 2)
            x = np.array([msg.length_rate, msg.bend_rate])
            assert np.abs(j @ x - np.array(msg.v[:2])).max() <= 16 * EPS * np.linalg.cond(j) ** 2 * np.abs(x).sum()
    assert any(abs(m.omega[2]) > 1e-3 for c in wire.cmds.values() for m in c.values())  # there was a turn to drop


# ------------------------------------------------------------------ faults


def test_a_dead_segment_holds_its_arc_and_its_downstream_relay_treats_it_as_zero() -> None:
    cfg = pcc_cfg(realise="exact", duration=1.0)
    run, wire = wired(cfg, latency=LATENCY, timing={"cmd_timeout": 0.2})
    run.on_tick(30, lambda: run.bus.kill("seg3"))
    result = run.run()
    assert [(e.tick, e.segment) for e in wire.of("death")] == [(30, 3)] and result["rejected"] == 0
    L31, a31 = wire.arcs[31]
    for k in range(31, 100):
        assert wire.arcs[k][0][2] == L31[2] and wire.arcs[k][1][2] == a31[2]  # its length and bend, held
        assert 3 not in wire.cmds[k]
        assert wire.cmds[k][4].frame_rate == 0.0  # no upstream neighbour: psi_4' = 0
        assert wire.cmds[k][2].frame_rate == wire.cmds[k][1].bend_rate  # above the gap, the relay goes on
    assert not np.array_equal(wire.arcs[99][1][[0, 1, 3, 4]], a31[[0, 1, 3, 4]])  # the others move


@pytest.mark.parametrize("realise_mode", ["exact", "late"])
def test_a_bridged_neighbour_takes_the_relay_across_the_dead_segment(realise_mode: str) -> None:
    """Across the gap the relay is still the frame rate: the dead segment's bend rate is zero."""
    cfg = pcc_cfg(realise=realise_mode, duration=1.0, repair="bridge")
    run, wire = wired(cfg, latency=LATENCY, timing={"cmd_timeout": 0.2})
    run.on_tick(30, lambda: run.bus.kill("seg3"))
    run.run()
    for k in range(32, 100):
        src = wire.cmds[k if realise_mode == "exact" else k - 1][2]
        assert wire.cmds[k][4].frame_rate == src.frame_rate + src.bend_rate, k
        assert wire.senses[(k, 4)].prev_index == 2
    # and the rel_4 it senses is the turn from frame 2 to frame 4: a_2 + a_3
    _lengths, a = wire.arcs[60]
    sensed = np.array(wire.senses[(60, 4)].rel).reshape(3, 3)
    theta = np.cumsum(np.concatenate(([0.0], a[:-1])))
    assert np.array_equal(sensed, rotz(theta[3] - theta[1]))


def test_a_frozen_segment_stalls_the_exact_sweep_below_it_for_one_round_then_the_chain_goes_on() -> None:
    cfg = pcc_cfg(realise="exact", duration=2.0)
    run, wire = wired(cfg, latency=LATENCY, timing={"cmd_timeout": 0.2})

    def freeze() -> None:
        run.bus.freeze("seg3")
        run.bus.at(run.bus.now + 0.5, lambda: run.bus.thaw("seg3"))

    run.on_tick(50, freeze)
    result = run.run()
    stale = {e.segment: e.tick for e in wire.of("stale")}
    assert stale == {2: 50, 3: 50, 4: 50, 5: 50}  # 2 waits for 3's state; 4 and 5 for the relay through 3
    rejoined = {e.segment: e.tick for e in wire.of("rejoin")}
    assert rejoined[2] == rejoined[4] == rejoined[5] == 51 and rejoined[3] > 51
    back = rejoined[3]
    for k in range(back + 1, 200):  # 3 back in the chain: the sweep is whole again
        assert wire.cmds[k][4].frame_rate == wire.cmds[k][3].frame_rate + wire.cmds[k][3].bend_rate
    E = np.linalg.norm(np.array(result["tips"]) - TARGET, axis=1)
    # back in the chain, the tip error follows e^{-K t} again, within Euler's O(dt): n (K dt)^2 over n steps
    n = len(E) - 1 - (back + 1)
    assert np.all(np.diff(E[back + 1:]) < 0)
    assert abs(E[-1] / E[back + 1] / np.exp(-cfg.gain * n * cfg.dt) - 1.0) <= 2 * n * (cfg.gain * cfg.dt) ** 2


# ------------------------------------------------------------------ the plant


def test_the_pcc_plant_refuses_a_command_without_the_two_rates_and_holds_that_segment_still() -> None:
    cfg = pcc_cfg(realise="exact", duration=0.2)
    run, wire = wired(cfg, latency=LATENCY, timing={"cmd_timeout": 0.05})
    run.plant.PCC = None  # its senses do not say its kind, so an agent for the paper's plant stays one:
    run.agents[2].realise = ""  # (v, omega) only
    result = run.run()
    assert result["rejected_by_reason"].get("plant", 0) >= 1
    L0, a0 = wire.arcs[0]
    assert wire.arcs[19][0][1] == L0[1] and wire.arcs[19][1][1] == a0[1]
    assert [e.segment for e in wire.of("stale")][:1] == [2]


class AgentsStartedForThePapersPlant(LoopbackRun):
    """Every agent started without ``--plant pcc`` (``realise`` ""), as processes started by hand are: each follows
    the plant's kind from its senses, with ``pcc_realise``, the run's ``--realise``."""

    def agent(self, i: int) -> AgentCore:
        return AgentCore(i, self.cfg.mode, robot=self.robot, log=self.log, pcc_realise=self.cfg.realise,
                         shape_gain=run_shape_gain(self.cfg.shape, self.cfg.shape_gain))


class AgentsStartedForAPccPlant(LoopbackRun):
    """Every agent started with ``--plant pcc``, under the plant of the paper's model."""

    def agent(self, i: int) -> AgentCore:
        return AgentCore(i, self.cfg.mode, robot=self.robot, log=self.log, realise=D.REALISE,
                         shape_gain=run_shape_gain(self.cfg.shape, self.cfg.shape_gain))


@pytest.mark.parametrize("realise_mode", ["exact", "late"])
def test_agents_started_for_the_papers_plant_follow_a_pcc_plant_and_equal_the_simulation(realise_mode: str) -> None:
    """A PCC plant with agents started for the paper's plant: they follow its kind from the first sense, so the run
    is ``concord sim --plant pcc`` bit for bit (before, the plant refused every command and the run crawled at one
    tick a command timeout), and each agent says so in a ``plant`` event."""
    cfg = pcc_cfg(realise=realise_mode, duration=0.3)
    run = AgentsStartedForThePapersPlant(cfg, cfg.waypoints(), latency=LATENCY)
    wire = Wire(run)
    result = run.run()
    sim = simulate_config(cfg, cfg.waypoints())
    assert result["status"] == "ok" and result["rejected"] == 0 and result["stale_rounds"] == 0
    assert np.array_equal(np.array(result["tips"]), sim.tips)
    assert np.array_equal(result["bends"], sim.shape["final_bends"])
    assert sorted(e.segment for e in wire.of("plant")) == [1, 2, 3, 4, 5]
    assert {e.detail for e in wire.of("plant")} == {json.dumps({"plant": "pcc", "realise": realise_mode},
                                                               separators=(",", ":"))}


class AgentsStartedEachTheirOwnWay(LoopbackRun):
    """Agents started by hand with different ``--realise`` (and some with ``--plant pcc``): each follows the run's
    realisation, which the plant's senses say."""

    def agent(self, i: int) -> AgentCore:
        own = D.REALISATIONS[i % len(D.REALISATIONS)]
        return AgentCore(i, self.cfg.mode, robot=self.robot, log=self.log, realise=own if i % 2 else "",
                         pcc_realise=own)


@pytest.mark.parametrize("realise_mode", ["exact", "late"])
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_agents_started_with_different_realisations_follow_the_runs(realise_mode: str, mode: str) -> None:
    """An exact agent below a late one waited for a relayed state never sent (lockstep: a tick a command timeout);
    in realtime each took a frame rate of 0 and the run went astray.  Every agent now realises the law as the
    plant's senses say: lockstep is ``concord sim --plant pcc`` bit for bit, and in realtime every command's frame
    rate is the one its realisation relays, as in a run whose agents were started alike."""
    over = {"mode": "realtime", "rate": 100.0} if mode == "realtime" else {}
    cfg = pcc_cfg(realise=realise_mode, duration=0.3, **over)
    run = AgentsStartedEachTheirOwnWay(cfg, cfg.waypoints(), latency=LATENCY)
    assert len({a.pcc_realise for a in run.agents.values()}) == 3
    result = run.run()
    assert {a.realise for a in run.agents.values()} == {realise_mode} and result["rejected"] == 0
    alike = LoopbackRun(cfg, cfg.waypoints(), latency=LATENCY).run()
    assert np.array_equal(np.array(result["tips"]), np.array(alike["tips"]))
    if mode == "lockstep":
        assert np.array_equal(np.array(result["tips"]), simulate_config(cfg, cfg.waypoints()).tips)


def test_agents_started_for_a_pcc_plant_follow_the_papers_plant_and_equal_the_simulation() -> None:
    """The reverse: agents started with ``--plant pcc`` under the paper's plant send ``(v, omega)`` and their shape
    term (which a PCC agent drops), so the run with continuous shapes is the in-process simulation's bit for bit."""
    cfg = make_config(None, {"segments": 4, "duration": 0.3, "target": [-1.0, 3.0]})
    assert cfg.shape == "continuous" and cfg.shape_gain > 0
    run = AgentsStartedForAPccPlant(cfg, cfg.waypoints())
    result = run.run()
    assert result["rejected"] == 0 and all(a.realise == "" for a in run.agents.values())
    assert np.array_equal(np.array(result["tips"]), simulate(cfg, cfg.waypoints(), record_chords=False).tips)


def test_the_pcc_plant_integrates_with_euler_only() -> None:
    from plant.core import PlantSettings

    with pytest.raises(ValueError, match="euler"):
        PccPlantCore(PlantSettings(plant="pcc", integrator="rk4"))


def test_the_start_event_and_the_agents_join_events_name_the_plant_and_the_realisation() -> None:
    cfg = make_config({"robot": {"segments": 5, "length": 1.0, "bend_limit": 2.0}, "duration": 0.05},
                      {"plant": "pcc", "realise": "late"})
    run, wire = wired(cfg)
    run.run()
    run.bus.run(until=run.bus.now + D.JOIN_WAIT + 0.1)  # with no recorder, an agent announces itself after this
    start = json.loads(wire.of("start")[0].detail)
    assert start["plant"] == "pcc" and start["bend_limit"] == 2.0 and start["lengths"] == [1.0] * 5
    assert {json.loads(e.detail)["realise"] for e in wire.of("join") if e.source.startswith("seg")} == {"late"}


def test_damping_near_a_singular_chord_is_in_the_command_and_the_summary() -> None:
    """Arcs bent to 6.2 rad (their chords nearly vanish, ``det J_f = L (1 - cos a) / a^2``): the agents damp."""
    cfg = make_config(None, {"segments": 3, "init_bend": 6.2, "target": [0.1, 0.2], "duration": 0.05,
                             "plant": "pcc"})
    run, wire = wired(cfg)
    result = run.run()
    damped = [m.damping for c in wire.cmds.values() for m in c.values()]
    assert min(damped) > 0.0 and max(damped) <= D.MAX_DAMPING
    assert result["damped_commands"] == len(damped) and result["max_damping"] == max(damped)
    summary = run.summary(result)
    assert summary["damped_commands"] == len(damped) and summary["max_damping"] == max(damped)


# ------------------------------------------------------------------ hostile commands


def test_the_pcc_plants_state_stays_finite_and_inside_its_stops_under_hostile_commands() -> None:
    """Before every genuine command, hostile copies of it (fuzzing.hostile: NaN, huge values, wrong sizes, half a
    PCC command, past and future ticks, garbage); the plant takes the genuine one, refuses the rest by the
    codec's reasons or its own (rates beyond the bound, a duplicate, no two rates), and its arcs stay finite
    and within the stops; everything it publishes decodes."""
    import random

    from fuzzing import Driver, RandomSource, hostile

    from plant.core import PlantSettings

    n = 3
    s = PlantSettings(segments=n, duration=0.2, cmd_timeout=0.05, start_timeout=60.0, plant="pcc",
                      length_limits=((0.8, 1.2),) * n, bend_limit=0.6)
    d = Driver(PccPlantCore(s))
    for i in range(1, n + 1):
        d.liveliness(d.core.keys.alive(i), True)
    d.liveliness(d.core.keys.leader_alive(), True)
    src = RandomSource(random.Random(20260523))
    seen = 0
    while not d.core.done:
        if seen == len(d.published):
            d.timer()
            continue
        key, payload = d.published[seen]
        seen += 1
        if not key.endswith("/sense"):
            continue
        msg = codec.decode("sense", payload)
        if msg.final:
            continue
        i = msg.index
        genuine = codec.encode_cmd(msg.tick, 0, i, [0.1, 0.2, 0.0], [0.0, 0.0, 0.5], None, (2.0, -9.0, 0.3, 0.0))
        for _ in range(6):
            d.message(d.core.keys.cmd(i), hostile(src, "cmd", genuine, tick=msg.tick, n=n))
        d.message(d.core.keys.cmd(i), genuine)
    core = d.core
    assert core.status == "ok" and len(core.tips) == core.ticks + 1
    assert set(core.rejects.by_reason) <= {"parse", "size", "nonfinite", "value", "index", "future", "stale",
                                          "duplicate", "range", "plant"}
    assert np.isfinite(core.arm.L).all() and np.isfinite(core.arm.a).all()
    assert (core.arm.L >= 0.8).all() and (core.arm.L <= 1.2).all() and (np.abs(core.arm.a) <= 0.6).all()
    assert core.shape.stops > 0  # the genuine commands drive the arcs into their stops
    d.decoded(max_index=n)
