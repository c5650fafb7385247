"""Runs on the PCC plant: what the law does there, against the theory (docs/design.md, "PCC plant"); its
recordings re-simulated bit for bit; the command line's ``--plant pcc`` and what it refuses.

Theory.  With the exact relay a segment realises the law's global chord rate exactly, so in continuous
time the tip error is the paper's ``|E0| e^{-K t}`` (eq. 24).  Euler on the arcs' two rates is first order:
the discrete ``|E_k|`` departs from it by ``O(dt)`` uniformly on the window (here ``|E| > 1e-6 |E0|``, about
18 s at K = 0.764): with an expansion ``c1 dt + c2 dt^2`` (both terms of one sign), halving dt divides the
departure by 2 to 4.  (The paper's plant stepped by Euler follows ``|E0| (1 - K dt)^k`` instead; the PCC plant
does not, its arcs being no linear coordinates of the chords.)  The lockstep bus equals ``concord sim
--plant pcc`` bit for bit (tests/unit/concord/test_pcc_loopback.py), so these runs are the distributed ones.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from recordings import record, rewrite

from bus_config.wire import codec
from bus_config.wire import concord_pb2 as pb
from bus_config.wire.keys import Keys
from concord.analysis.resim import Resim, resim_check
from concord.cli.main import main
from concord.config import RunConfig, validate
from concord.sim.pcc import simulate_config

KEYS = Keys("arm")
K = 0.764
TARGET = [-1.5, 3.5, 0.0]
WINDOW = 1e-6  # the must-show's window: while |E| > 1e-6 |E0|


def regulation_deviation(dt: float, realise_mode: str = "exact") -> tuple[float, float]:
    """``max | |E_k| / (|E0| e^{-K k dt}) - 1 |`` while ``|E_k| > 1e-6 |E0|`` (5 segments, the paper's K and
    target), and the time the window closes."""
    cfg = validate(RunConfig(segments=5, dt=dt, duration=18.5, gain=K, target=TARGET, plant="pcc",
                             realise=realise_mode))
    tips = simulate_config(cfg, cfg.waypoints()).tips
    E = np.linalg.norm(tips - np.array(TARGET), axis=1)
    k = np.arange(len(E))
    live = E > WINDOW * E[0]
    assert not live[-1], "the run must reach the end of the window"
    dev = np.abs(E / (E[0] * np.exp(-K * k * dt)) - 1.0)[live]
    return float(dev.max()), float(k[live][-1] * dt)


@pytest.fixture(scope="module")
def deviations() -> dict[float, tuple[float, float]]:
    """dt 0.01 and 0.005 only (about 2 s): docs/results.md's and docs/design.md's figures at dt 0.002 and 0.001
    (0.76 % and 0.32 %) are this function run by hand, 3 and 6 s more, and no test here checks them."""
    return {dt: regulation_deviation(dt) for dt in (0.01, 0.005)}


def test_five_segment_regulation_follows_e_minus_kt_within_5_percent_down_to_1e6(deviations: dict) -> None:
    dev, closes = deviations[0.005]
    assert dev <= 0.05
    assert closes == pytest.approx(np.log(1.0 / WINDOW) / K, abs=0.1)  # e^{-K t} reaches 1e-6 then: it decayed


def test_the_departure_from_e_minus_kt_is_first_order_in_dt(deviations: dict) -> None:
    coarse, fine = deviations[0.01][0], deviations[0.005][0]
    assert 2.0 <= coarse / fine <= 4.0


def test_the_naive_realisation_does_not_converge(capsys: pytest.CaptureFixture[str]) -> None:
    """``--realise naive`` (``v_i`` alone, the frame's turn ignored) leaves the law's global chord rate
    unrealised: where ``|E0| e^{-K t}`` would be 1e-7 of the start after 20 s, the tip is still most of its
    way off, the arcs driven into their stop at zero length (a robot without length limits has that one)."""
    capsys.readouterr()
    code = main(["sim", "--plant", "pcc", "--realise", "naive", "--segments", "5", "--duration", "20", "--json"])
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert code == 1 and summary["realise"] == "naive" and not summary["converged"]
    assert summary["final_error"] > 0.5 * summary["initial_error"], summary["final_error"]
    assert min(lo for lo, _ in summary["length_range"]) == 0.0 and summary["stops_held"] > 0


# ------------------------------------------------------------------ recordings


@pytest.fixture(scope="module", params=["exact", "late"])
def recorded(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp(request.param) / "run.mcap"
    return record(path, segments=4, duration=0.4, target=[-1.0, 3.0], plant="pcc", realise=request.param)


def test_resim_replays_every_pcc_command_bit_for_bit(recorded) -> None:
    rep = resim_check(recorded.path)
    assert rep["mismatches"] == 0 and rep["unverifiable"] == 0 and rep["refused"] == 0
    assert rep["commands_checked"] == 4 * 40


def test_resim_of_a_pcc_run_fails_with_another_realisation(recorded) -> None:
    """The check can fail: exact replayed as late, every command that took a frame rate differs (not the first
    segment's: its frame does not turn); late replayed as naive, every command (naive drops the turn too)."""
    check = Resim(recorded.path)
    exact = recorded.cfg.realise == "exact"
    check.realise_override = "late" if exact else "naive"
    rep = check.run()
    per = {a["index"]: a["mismatches"] for a in rep["agents"]}
    assert per == ({1: 0, 2: 40, 3: 40, 4: 40} if exact else {1: 40, 2: 40, 3: 40, 4: 40})


def _nudged_relay(src: Path, dst: Path, index: int, tick: int, relayed: bool) -> None:
    """``src`` with segment ``index``'s state of ``tick`` (its ``relayed`` copy, or the first) carrying its relay
    changed by a part in 1e9."""
    def change(topic: str, data: bytes) -> bytes:
        if topic != KEYS.state(index):
            return data
        msg = pb.State.FromString(data)
        if msg.tick != tick or msg.relayed != relayed:
            return data
        msg.relay = msg.relay * (1.0 + 1e-9) + 1e-12
        return codec.encode(msg)

    assert rewrite(src, dst, change) == 1


def test_an_altered_relay_is_reported_at_its_downstream_neighbour_only(recorded, tmp_path: Path) -> None:
    bad = tmp_path / "relay.mcap"
    exact = recorded.cfg.realise == "exact"
    _nudged_relay(recorded.path, bad, 2, 20, relayed=exact)  # exact: the relayed copy; late: the state itself
    rep = resim_check(bad)
    per = {a["index"]: a["mismatches"] for a in rep["agents"]}
    assert per == {1: 0, 2: 0, 3: 1, 4: 0}


def test_resim_of_a_pcc_run_with_a_dead_segment(tmp_path: Path) -> None:
    from concord.config import make_config
    from concord.sim.loopback import LoopbackRun

    cfg = make_config(None, {"segments": 4, "duration": 0.6, "plant": "pcc", "realise": "exact",
                             "target": [-1.0, 3.0]})
    run = LoopbackRun(cfg, cfg.waypoints(), record=tmp_path / "run.mcap", latency=1e-3, timing={"cmd_timeout": 0.2})
    run.on_tick(20, lambda: run.bus.kill("seg2"))
    run.run()
    rep = resim_check(tmp_path / "run.mcap")
    assert rep["mismatches"] == 0 and rep["commands_checked"] >= 3 * 60


# ------------------------------------------------------------------ the command line


@pytest.mark.parametrize(("argv", "words"), [
    (["--target", "1", "2", "1"], ["target", "planar", "z = 1"]),
    (["--integrator", "rk4"], ["integrator", "euler"]),
    (["--controller", "centralized"], ["controller", "consensus"]),
], ids=["spatial-target", "rk4", "centralized"])
def test_sim_and_up_refuse_what_the_pcc_plant_cannot_do(argv: list[str], words: list[str],
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    for command in ("sim", "up"):
        if command == "up" and "--controller" in argv:
            continue
        capsys.readouterr()
        code = main([command, "--plant", "pcc", "--duration", "0.05", *argv])
        err = capsys.readouterr().err
        assert code == 2 and all(w in err for w in words), err
        assert len(err.strip().splitlines()) == 1


def test_a_spatial_trajectory_and_a_free_base_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "wp.csv").write_text("x,y,z\n1.0,2.0,0.0\n1.0,2.5,0.5\n")
    (tmp_path / "free.toml").write_text('segments = 5\nlength = 1.0\nbase = "free"\n')
    for argv, word in ((["--trajectory", str(tmp_path / "wp.csv")], "planar"),
                       (["--robot-file", str(tmp_path / "free.toml")], "clamped")):
        capsys.readouterr()
        assert main(["sim", "--plant", "pcc", "--duration", "0.05", *argv]) == 2
        assert word in capsys.readouterr().err


def test_the_pcc_summary_reports_the_arcs_the_realisation_and_the_stops(capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    code = main(["sim", "--plant", "pcc", "--realise", "late", "--duration", "0.5", "--json"])
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert code == 1  # not converged in half a second
    assert summary["plant"] == "pcc" and summary["realise"] == "late" and summary["stops_held"] == 0
    assert summary["max_damping"] == 0.0 and summary["damped_commands"] == 0
    assert len(summary["final_bends"]) == 5 and summary["max_bend"] >= max(map(abs, summary["final_bends"]))
    main(["sim", "--plant", "pcc", "--realise", "late", "--duration", "0.5"])
    out = capsys.readouterr().out
    shape = next(ln for ln in out.splitlines() if "junction angle" in ln)
    assert shape.startswith("PCC arcs:") and "arc lengths" in shape and "chords" not in shape, shape
    assert "damped" not in out  # none was


def test_the_pcc_summary_says_how_many_commands_were_damped(capsys: pytest.CaptureFixture[str]) -> None:
    """A target at the base drives the arcs toward L = 0, where the realisation is singular: the text summary
    gives the count and the largest mu its --json line has."""
    capsys.readouterr()
    main(["sim", "--plant", "pcc", "--target", "0", "0", "--duration", "10", "--json"])
    lines = capsys.readouterr().out.splitlines()
    summary = json.loads(lines[-1])
    assert summary["damped_commands"] > 0 and summary["max_damping"] > 0
    (said,) = [ln for ln in lines if ln.startswith("damped near a singular arc")]
    assert said.startswith(f"damped near a singular arc {summary['damped_commands']} command(s) (largest mu "
                           f"{summary['max_damping']:.3g})"), said


def test_a_plant_without_length_limits_holds_its_arcs_at_zero_length(capsys: pytest.CaptureFixture[str]) -> None:
    """With no robot description 30 s toward a target at the base drive the arcs to zero length (the free Euler
    step took one past 0 by round-off): each is held at 0, never below, and the summary says where it held."""
    capsys.readouterr()
    code = main(["sim", "--plant", "pcc", "--target", "0", "0", "--duration", "30", "--json"])
    lines = capsys.readouterr().out.splitlines()
    summary = json.loads(lines[-1])
    assert code == 0 and min(lo for lo, _ in summary["length_range"]) == 0.0 and summary["stops_held"] > 0
    assert min(summary["final_arc_lengths"]) == 0.0
    (said,) = [ln for ln in lines if ln.startswith("held at its stops")]
    assert "length_min" in said and said.endswith("(stop 0)"), said
    # an arc held at L = 0 keeps its bend: its chord, 0, reads as a bend of 0, which put a junction angle of
    # 2 pi - |a| (1.37 rad here) into the summary of arcs tangent by their kinematics
    assert max(abs(a) for a, L in zip(summary["final_bends"], summary["final_arc_lengths"], strict=True) if L == 0) > 1
    assert summary["max_junction_angle"] < 1e-12


@pytest.mark.parametrize("realise_mode", ["exact", "late"])
def test_a_realtime_pcc_run_converges_and_resimulates(tmp_path: Path, realise_mode: str) -> None:
    """Realtime (100 Hz on the virtual clock, 1 ms a hop): each agent realises from the newest relay at hand,
    and the tip error still falls as the loop's roots say: tick 0's commands have no term (E_1 = E_0), then
    no slower than ``1 - K dt`` (no lag) and no faster than the tip's ``z^2 - z + K dt = 0`` (the term a tick
    late), each to the PCC arcs' Euler departure (docs/design.md: 1.4 % while |E| >= gamma at this step);
    every command of a recording is the agent's core on some of the inputs recorded around it."""
    from concord.config import make_config
    from concord.sim.loopback import LoopbackRun

    settings = {"segments": 3, "plant": "pcc", "realise": realise_mode, "mode": "realtime", "rate": 100.0,
                "target": [-1.0, 2.5]}
    cfg = make_config(None, {**settings, "duration": 3.0})
    result = LoopbackRun(cfg, cfg.waypoints(), latency=1e-3).run()
    E = np.linalg.norm(np.array(result["tips"]) - np.array(cfg.target), axis=1)
    assert result["deadline_misses"] == 0 and result["stale_rounds"] == 0
    assert np.all(np.diff(E[10:]) < 0)
    h, k, departure = cfg.dt, len(E) - 1, 0.014
    slowest, fastest = 1 - cfg.gain * h, (1 + math.sqrt(1 - 4 * h * cfg.gain)) / 2
    assert E[1] == E[0]
    assert (1 - departure) * fastest ** (k - 1) < E[-1] / E[0] < (1 + departure) * slowest ** (k - 1)
    short = make_config(None, {**settings, "duration": 0.5})
    LoopbackRun(short, short.waypoints(), record=tmp_path / "run.mcap", latency=1e-3).run()
    rep = resim_check(tmp_path / "run.mcap")
    assert rep["mode"] == "realtime" and rep["mismatches"] == 0 and rep["commands_checked"] == 3 * 50


# ----------------------------------------------------------------------------- found by a mutation campaign


def _pcc_plant(segments: int = 3) -> Any:
    """A PCC plant core of ``segments`` unit arcs, started, every agent and the leader up: round (0, 0) open."""
    from plant.core import PlantSettings
    from plant.pcc_core import make_plant

    core = make_plant(PlantSettings(segments=segments, dt=0.01, duration=0.05, cmd_timeout=1.0, start_timeout=10.0,
                                    plant="pcc"), log=logging.getLogger("test.pcc"))
    core.start(0.0)
    for i in range(1, segments + 1):
        core.on_liveliness(KEYS.alive(i), True, 0.0)
    core.on_liveliness(KEYS.leader_alive(), True, 0.0)
    assert (core.tick, core.stage) == (0, 0)
    return core


def _pcc_cmd(core: Any, i: int, rates: tuple[float, float] | None) -> None:
    pcc = None if rates is None else (*rates, 0.0, 0.0)
    payload = codec.encode_cmd(core.tick, core.stage, i, [0.0] * 3, [0.0] * 3, pcc=pcc,
                               with_term=i == core.end_named)
    core.on_message(KEYS.cmd(i), payload, 0.0)


def test_a_pcc_command_beyond_max_cmd_rate_or_without_its_rates_is_refused() -> None:
    """Either rate beyond D.MAX_CMD_RATE is a ``range`` reject, a command of the paper's plant (no (L', a')) a
    ``plant`` one; none of them counts for the round.  Rates up to the bound are taken, and the round's Euler
    step moves each arc by dt times its rates (docs/design.md, "PCC plant")."""
    from bus_config import defaults as D

    core = _pcc_plant()
    _pcc_cmd(core, 3, (2 * D.MAX_CMD_RATE, 0.0))
    _pcc_cmd(core, 1, (0.0, -1.5 * D.MAX_CMD_RATE))
    _pcc_cmd(core, 2, None)
    assert core.rejects.by_reason == {"range": 2, "plant": 1} and core.tick == 0
    rates = {1: (0.5, -0.25), 2: (-0.125, 0.75), 3: (0.0, -2.0)}
    L0, a0 = core.arm.L.copy(), core.arm.a.copy()
    for i, r in rates.items():
        _pcc_cmd(core, i, r)
    assert core.tick == 1  # every command of the round taken: an Euler step
    np.testing.assert_array_equal(core.arm.L, L0 + 0.01 * np.array([rates[i][0] for i in (1, 2, 3)]))
    np.testing.assert_array_equal(core.arm.a, a0 + 0.01 * np.array([rates[i][1] for i in (1, 2, 3)]))
    stats = core.stats()
    assert (stats["max_length_rate"], stats["max_bend_rate"]) == (0.5, 2.0)  # the largest |L'| and |a'|
    edge = _pcc_plant(1)
    _pcc_cmd(edge, 1, (D.MAX_CMD_RATE * 1e-6, -D.MAX_CMD_RATE))  # at the bound: no reject
    assert edge.rejects.by_reason == {} and edge.tick == 1


def test_a_stop_is_reported_once_per_excursion_and_counted_per_segment_tick() -> None:
    """PccWatch.held: a stop the arm reaches is news once; held on, it is counted (stops_held, segment-ticks)
    but not told again; after the segment left it, reaching it again is a new excursion."""
    from types import SimpleNamespace

    from plant.pcc_core import PccWatch
    from plant.robot import Robot

    watch = PccWatch(Robot((1.0, 1.0), ((0.5, 1.5), (0.5, 1.5))))
    at_max, at_min = (1, "length_max", 1.6, 1.5), (2, "length_min", 0.4, 0.5)
    news = [watch.held(SimpleNamespace(held=held), tick) for tick, held in
            enumerate([[at_max], [at_max, at_min], [at_min], [], [at_max]], start=1)]
    assert news == [[at_max], [at_min], [], [], [at_max]]
    summary = watch.summary()
    assert summary["stops_held"] == 1 + 2 + 1 + 0 + 1 and summary["limit_violations"] == 0
    assert summary["first_stop"] == {"tick": 1, "segment": 1, "limit": "length_max", "asked": 1.6, "bound": 1.5}


def test_a_pcc_plant_without_its_leader_holds_every_arc_exactly_still() -> None:
    """No leader in the loop, no goal: the agents' commands still close the rounds, but the arm does not move
    (docs/design.md, "PCC plant"); with the leader the same commands moved it."""
    core = _pcc_plant()
    rates = {1: (0.5, -0.25), 2: (-0.125, 0.75), 3: (0.25, 1.0)}
    L0, a0 = core.arm.L.copy(), core.arm.a.copy()
    for i, r in rates.items():
        _pcc_cmd(core, i, r)
    assert core.tick == 1 and not np.array_equal(core.arm.L, L0) and not np.array_equal(core.arm.a, a0)
    core.on_liveliness(KEYS.leader_alive(), False, 0.0)
    L1, a1 = core.arm.L.copy(), core.arm.a.copy()
    for tick in (2, 3):
        for i, r in rates.items():
            _pcc_cmd(core, i, r)
        assert core.tick == tick  # the round closed on its commands ...
        np.testing.assert_array_equal(core.arm.L, L1)  # ... and held the arcs
        np.testing.assert_array_equal(core.arm.a, a1)


def test_a_realtime_pcc_plant_drops_a_command_older_than_the_staleness_limit() -> None:
    """Realtime at 100 Hz, stale 0.03 s: a command is held while fresh (each period an Euler step of its rates)
    and counts as zero once older than the limit, before the staleness marking starts (2 * stale in)."""
    from plant.core import PlantSettings
    from plant.pcc_core import make_plant

    core = make_plant(PlantSettings(segments=2, duration=0.2, mode="realtime", rate=100.0, stale=0.03,
                                    plant="pcc"), log=logging.getLogger("test.pcc"))
    core.start(0.0)
    for key in (KEYS.alive(1), KEYS.alive(2), KEYS.leader_alive()):
        core.on_liveliness(key, True, 0.0)
    assert core.stale == 0.03 and core.dt == 0.01
    L, a = core.arm.L.copy(), core.arm.a.copy()
    core.on_message(KEYS.cmd(1), codec.encode_cmd(0, 0, 1, [0.0] * 3, [0.0] * 3, pcc=(0.5, -0.25, 0.0, 0.0)), 0.005)
    for _ in range(3):  # at 0.01, 0.02, 0.03 it is 0.005, 0.015, 0.025 s old: fresh, held
        core.on_timer(core.timer)
        L[0] += 0.01 * 0.5
        a[0] += 0.01 * -0.25
    np.testing.assert_array_equal(core.arm.L, L)
    np.testing.assert_array_equal(core.arm.a, a)
    core.on_timer(core.timer)  # 0.035 s old: stale, zero
    assert core.tick == 4 and core.silent == set()  # not marked silent yet: the filter alone holds it
    np.testing.assert_array_equal(core.arm.L, L)
    np.testing.assert_array_equal(core.arm.a, a)


def test_the_pcc_watch_takes_the_size_of_a_negative_bend() -> None:
    """PccWatch's max_bend is the largest |a_i|: a bend of -0.8 beside +0.2 is 0.8, exactly."""
    from plant import pcc
    from plant.pcc_core import PccWatch
    from plant.robot import Robot

    watch = PccWatch(Robot((1.0, 1.0)))
    arm = pcc.Arm(np.array([1.0, 1.0]), np.array([0.2, -0.8]))
    watch.observe(arm, arm.chords(), arm.frame_angles(), 0)
    assert watch.summary()["max_bend"] == 0.8
