"""``concord domain`` and the two plants side by side (concord/analysis/domain.py): the map's robot from a robot
description, the deviation from ``e^{-K t}`` per leg against closed forms, the results table, and what the
command refuses.  The maps themselves: tests/unit/concord/test_domain.py.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from concord.analysis import domain
from concord.cli.main import main
from plant.robot import Robot as RobotDescription


def test_the_maps_robot_is_the_descriptions() -> None:
    desc = RobotDescription((1.0, 1.2, 0.8), ((0.5, 1.5), (0.6, 1.8), (0.4, 1.2)), 2.5)
    robot = domain.Robot.of(desc, init_bend=0.1, stops=True)
    assert robot.segment_length == pytest.approx(1.0) and robot.bend_max == 2.5 and robot.stops
    assert robot.length_range == (0.4, 1.8) and robot.init_bend == 0.1
    free = domain.Robot.of(RobotDescription((1.0, 1.0)))
    assert free.bend_max == 2.0 * math.pi and free.length_range == (0.0, math.inf) and not free.stops


def test_leg_deviation_is_zero_on_the_closed_form_and_sees_a_departure() -> None:
    """Tips on ``p_d + E0 e^{-K t}`` (two legs): no deviation; one sample off by 1 % of its |E|: 1 %."""
    K, dt, gamma = 0.8, 0.01, 0.05
    t = np.arange(900) * dt
    start, first, second = np.array([3.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.0])
    leg1 = first + (start - first) * np.exp(-K * t)[:, None]
    switch = int(np.argmax(np.linalg.norm(leg1 - first, axis=1) < gamma))
    tip_at = leg1[switch]
    leg2 = second + (tip_at - second) * np.exp(-K * t)[:, None]
    tips = np.vstack((leg1[:switch], leg2))
    waypoints = np.array([first, second])
    assert domain.leg_deviation(tips, waypoints, gamma, K, dt) == pytest.approx(0.0, abs=1e-12)
    bent = tips.copy()
    k = switch + 50
    bent[k] = second + (tips[k] - second) * 1.01
    assert domain.leg_deviation(bent, waypoints, gamma, K, dt) == pytest.approx(0.01, rel=1e-9)


def _legs(K: float, dt: float, gamma: float, start: np.ndarray, waypoints: np.ndarray,
          ticks: int = 900) -> tuple[np.ndarray, list[int]]:
    """Tips on the closed form ``p_l + E_l e^{-K (t - t_l)}`` leg by leg from ``start``, each leg switching to the
    next waypoint at the first tick within ``gamma`` of its own (the last one run for ``ticks``); the switches."""
    t = np.arange(ticks) * dt
    tips, switches, at = [], [], np.asarray(start, dtype=float)
    for j, wp in enumerate(waypoints):
        leg = wp + (at - wp) * np.exp(-K * t)[:, None]
        if j == len(waypoints) - 1:
            tips.append(leg)
            break
        switch = int(np.argmax(np.linalg.norm(leg - wp, axis=1) < gamma))
        switches.append(sum(len(x) for x in tips) + switch)
        tips.append(leg[:switch])
        at = leg[switch]
    return np.vstack(tips), switches


WAYPOINTS = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])


def test_leg_deviation_sees_a_departure_in_the_first_leg_too() -> None:
    K, dt, gamma = 0.8, 0.01, 0.05
    tips, switches = _legs(K, dt, gamma, np.array([3.0, 0.0, 0.0]), WAYPOINTS[:2])
    assert switches[0] > 100 and domain.leg_deviation(tips, WAYPOINTS[:2], gamma, K, dt) == pytest.approx(0, abs=1e-12)
    bent = tips.copy()
    bent[40] = WAYPOINTS[0] + (tips[40] - WAYPOINTS[0]) * 0.98  # 2 % short of e^{-K t} 0.4 s into the first leg
    assert domain.leg_deviation(bent, WAYPOINTS[:2], gamma, K, dt) == pytest.approx(0.02, rel=1e-9)


def test_leg_deviation_of_a_run_that_starts_at_its_first_waypoint_begins_with_its_second_leg() -> None:
    """Within gamma of the first waypoint at tick 0: the switch is at once, and the run's legs go to the second
    and third waypoints, on the closed form: no deviation (and no empty leg before them)."""
    K, dt, gamma = 0.8, 0.01, 0.05
    tips, switches = _legs(K, dt, gamma, WAYPOINTS[0] + [0.5 * gamma, 0.0, 0.0], WAYPOINTS)
    assert switches[0] == 0 and switches[1] > 100
    assert domain.leg_deviation(tips, WAYPOINTS, gamma, K, dt) == pytest.approx(0.0, abs=1e-12)
    bent = tips.copy()
    bent[30] = WAYPOINTS[1] + (tips[30] - WAYPOINTS[1]) * 1.03
    assert domain.leg_deviation(bent, WAYPOINTS, gamma, K, dt) == pytest.approx(0.03, rel=1e-9)


def test_a_regulation_batch_lasts_twice_the_slowest_dwell_and_its_hold() -> None:
    """Eq. 37's dwell ``T = ln(|E0| / gamma) / K`` of every run in the batch: the batch lasts
    ``max(reach_factor T + hold / K)`` (``Criteria``), whatever the tick cap."""
    from plant import pcc

    robot, criteria = domain.Robot(), domain.Criteria()
    L, a = domain.initial_arcs(1, 3, robot.segment_length, robot.init_bend)
    start = pcc.tip(L, a)[0]
    gains = np.array([0.25, 2.0, 0.764])
    waypoints = (start + np.array([[0.6, 0.0, 0.0], [0.0, -0.3, 0.0], [0.2, 0.2, 0.0]]))[:, None, :]
    e0 = np.linalg.norm(waypoints[:, 0] - start, axis=1)
    want = max(criteria.reach_factor * math.log(e / criteria.gamma) / k + criteria.hold / k
               for k, e in zip(gains, e0, strict=True))
    _batch, duration = domain._regulate("exact", 3, 0.05, gains, waypoints, robot, criteria, max_ticks=2)
    assert duration == pytest.approx(want, rel=1e-12)
    assert duration == pytest.approx(2 * math.log(0.6 / criteria.gamma) / 0.25 + 3.0 / 0.25, rel=1e-12)


def test_the_results_table_sets_the_plants_side_by_side(capsys: pytest.CaptureFixture[str]) -> None:
    rows = domain.results_rows(tasks=("regulation",), duration=2.0)
    assert [r["plant"] for r in rows] == ["kinematic", "pcc exact", "pcc late"]
    table = domain.results_table(rows)
    lines = table.splitlines()
    assert len(lines) == 2 + 3 and all(line.count("|") == 8 for line in lines)
    assert [line.split(" | ")[1] for line in lines[2:]] == ["kinematic", "pcc exact", "pcc late"]
    # each row is its run's summary: the same figures as ``concord sim`` gives for it
    exact = rows[1]
    argv = ["sim", "--plant", "pcc", "--realise", "exact", "--segments", "5", "--gain", "0.764", "--dt", "0.01",
            "--duration", "2", "--target", "-1.5", "3.5", "--json"]
    capsys.readouterr()
    main(argv)
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    ranges = np.array(summary["length_range"])
    assert (exact["max_bend"], exact["rmse_pct"], exact["reached"]) == (summary["max_bend"],
                                                                        summary["rmse_pct_length"],
                                                                        summary["waypoints_reached"])
    assert (exact["length_low"], exact["length_high"]) == (ranges[:, 0].min(), ranges[:, 1].max())


def test_concord_domain_refuses_a_missing_robot_file(capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["domain", "--quick", "--robot-file", "no/such.toml"]) == 2
    assert "no such file" in capsys.readouterr().err


def test_concord_domain_says_a_robot_file_that_is_a_directory_is_one(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture) -> None:
    assert main(["domain", "--quick", "--robot-file", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"concord: error: --robot-file: {tmp_path} is a directory, not a file"], err


def _maps_made_at_once(monkeypatch: pytest.MonkeyPatch, out: Path, drawn: list[set[str]],
                       made: Callable[[], None] = lambda: None) -> None:
    """``run``'s maps and tables made at once (the 20 s of maps left out); ``drawn`` gets ``out``'s files as the
    regulation map is drawn, and ``made()`` runs as the regulation map is made."""
    def regulation(**_kw: object) -> str:
        made()
        return "map"

    monkeypatch.setattr(domain, "regulation_map", regulation)
    monkeypatch.setattr(domain, "tracking_map", lambda name, **_kw: SimpleNamespace(trajectory=name))
    for name in ("regulation_table", "regulation_legend", "tracking_table", "tracking_legend"):
        monkeypatch.setattr(domain, name, lambda *_a: "")
    monkeypatch.setattr(domain, "draw_regulation", lambda _m, _p: drawn.append({p.name for p in out.iterdir()}))
    monkeypatch.setattr(domain, "draw_tracking", lambda _t, _p: None)


def test_concord_domain_keeps_earlier_maps_in_its_out_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """No command writes over a file: a map of an earlier ``--out`` run is renamed with its time once the new maps
    are made, just before they are drawn."""
    files = domain.map_files(tmp_path, quick=True)
    assert set(files) == {"regulation", *domain.QUICK_TRAJECTORIES}
    files["regulation"].write_text("an earlier map")
    drawn: list[set[str]] = []
    there: list[set[str]] = []
    _maps_made_at_once(monkeypatch, tmp_path, drawn, made=lambda: there.append({p.name for p in tmp_path.iterdir()}))
    assert main(["domain", "--quick", "--out", str(tmp_path)]) == 0
    assert there == [{"pcc_regulation.png"}]  # still in its place while the maps are made
    kept = [p for p in drawn[0] if p.startswith("pcc_regulation.") and p != "pcc_regulation.png"]
    assert drawn == [set(kept)] and len(kept) == 1, drawn  # moved aside before the drawing, nothing else there
    assert (tmp_path / kept[0]).read_text() == "an earlier map"
    err = capsys.readouterr().err
    assert "held an earlier file" in err and "concord domain: the regulation map ..." in err, err


def test_concord_domain_refused_or_stopped_leaves_its_out_directory_as_it_was(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Bad input moves nothing (a robot description with its length limits the wrong way round), and neither does
    a stop while the maps are made."""
    files = domain.map_files(tmp_path, quick=True)
    files["regulation"].write_text("an earlier map")
    bad = tmp_path / "inverted.toml"
    bad.write_text("segments = 5\nlength = 1.0\nlength_limits = [1.5, 0.5]\n")
    assert main(["domain", "--quick", "--out", str(tmp_path), "--robot-file", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("concord: error:"), err
    assert {p.name for p in tmp_path.iterdir()} == {"pcc_regulation.png", "inverted.toml"}

    def stop() -> None:
        raise KeyboardInterrupt

    drawn: list[set[str]] = []
    _maps_made_at_once(monkeypatch, tmp_path, drawn, made=stop)
    with pytest.raises(KeyboardInterrupt):
        domain.run(SimpleNamespace(robot_file=None, quick=True, table=False, out=tmp_path),
                   keep_earlier=lambda _p: pytest.fail("moved aside before the maps were made"))
    assert files["regulation"].read_text() == "an earlier map" and drawn == []


# ----------------------------------------------------------------------------- found by a mutation campaign


class _Batch(SimpleNamespace):
    """The figures of a PccBatch the map's fields read, for runs made up by hand."""

    @property
    def ticks(self) -> int:
        return len(self.errors) - 1

    @property
    def diverged(self) -> np.ndarray:
        return self.diverged_at >= 0

    @property
    def reached(self) -> np.ndarray:
        return (self.arrivals >= 0).sum(axis=1)

    def arrival_list(self, run: int) -> list[int]:
        a = self.arrivals[run]
        return a[a >= 0].tolist()


def _batch(errors: np.ndarray, arrivals: list[list[int]], dt: float, **figures: list[float]) -> _Batch:
    b = errors.shape[1]
    base = {"deviation_euler": [0.1] * b, "bend_peak": [1.0] * b, "length_low": [0.5] * b,
            "length_high": [1.5] * b, "sigma_low": [0.3] * b, "bend_clamps": [0] * b, "length_clamps": [0] * b,
            "diverged_at": [-1] * b}
    base.update(figures)
    return _Batch(errors=errors, arrivals=np.array(arrivals), dts=np.full(b, dt),
                  **{k: np.array(v) for k, v in base.items()})


def test_a_regulation_succeeds_only_by_every_criterion() -> None:
    """Criteria: enter the gamma ball within reach_factor T (T of eq. 37; the run's tick, which comes up to one
    step after the entry), be inside it at the end, |E| within 1 +- fidelity of Euler's (the bound itself
    within), bends at most bend_max and lengths within the robot's range (both bounds within).  Eight runs:
    all good; entering on the first tick past 2T; back out of the ball at the end; Euler's deviation at the
    fidelity and just above it; at the bend and length bounds; a length below its range; entering a tick later
    than the first past 2T, which is more than a step late."""
    gamma, dt, crit = 0.01, 0.01, domain.Criteria()
    robot = domain.Robot(bend_max=2.0, length_range=(0.2, 3.0))
    two_t = crit.reach_factor * math.log(1.0 / gamma)  # K = 1, |E0| = 1
    late = math.floor(two_t / dt) + 1  # the first tick past 2T
    runs = 8
    errors = np.full((1200, runs), 0.005)
    errors[0] = 1.0
    errors[-1, 2] = 0.02  # run 2 ends outside the ball
    arrivals = [[500], [late], [500], [500], [500], [500], [500], [late + 1]]
    batch = _batch(errors, arrivals, dt, deviation_euler=[0.1, 0.1, 0.1, 0.5, 0.5 + 1e-9, 0.1, 0.1, 0.1],
                   bend_peak=[1.0] * 5 + [2.0, 1.0, 1.0], length_low=[0.5] * 5 + [0.2, 0.1, 0.5],
                   length_high=[1.5] * 5 + [3.0, 1.5, 1.5])
    f = domain._regulation_fields(batch, np.ones(runs), 20.0, robot, crit)
    assert f["arrived"].tolist() == [True, True, False, True, True, True, True, False]
    assert f["faithful"].tolist() == [True, True, True, True, False, True, True, True]
    assert f["within"].tolist() == [True] * 6 + [False, True]
    assert f["success"].tolist() == [True, True, False, True, False, True, False, False]


def test_a_tracking_run_succeeds_only_within_the_rmse_and_its_time_is_its_last_arrival() -> None:
    """Tracking: every waypoint reached, within the robot, and a path RMSE of at most rmse_pct % of the length;
    the sim time is the last arrival's (the run's end when it missed one)."""
    wps = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    dt, length, crit = 0.01, 10.0, domain.Criteria()
    ticks = 100
    x = np.linspace(0.0, 1.0, ticks + 1)
    near = np.stack((x, np.full_like(x, 0.001), np.zeros_like(x)), axis=1)  # 0.01 % of the length off the path
    far = near + np.array([0.0, 0.1, 0.0])  # 1 %
    tips = np.stack((near, far, near), axis=1)
    errors = np.full((ticks + 1, 3), 0.005)
    batch = _batch(errors, [[0, 80], [0, 80], [0, -1]], dt)
    batch.tips = tips
    f = domain._tracking_fields(batch, wps, length, domain.Robot(), crit)
    assert f["complete"].tolist() == [True, True, False]
    assert f["rmse_pct"][0] == pytest.approx(0.01, rel=1e-9) and f["rmse_pct"][1] > crit.rmse_pct
    assert f["success"].tolist() == [True, False, False]
    assert f["sim_time"].tolist() == pytest.approx([0.8, 0.8, 1.0], rel=1e-12)


def test_the_tracking_time_is_twice_the_dwells_of_eq_37_along_the_legs() -> None:
    from concord.sim.pcc import initial_arcs
    from plant import pcc

    L, a = initial_arcs(1, 3, 1.0, 0.3)
    start = pcc.tip(L[:1], a[:1])[0]
    wps = start + np.array([[0.5, 0.0, 0.0], [0.5, 0.2, 0.0]])
    gain, crit = 0.8, domain.Criteria()
    want = 2.0 * (math.log(0.5 / crit.gamma) + math.log(0.2 / crit.gamma)) / gain
    assert domain._tracking_time(wps, L, a, gain, crit) == pytest.approx(want, rel=1e-12)


def test_leg_deviation_ignores_the_round_off_floor_below_floor_times_e_l() -> None:
    """One leg on ``p_d + E0 e^{-K t}`` that bottoms out at 1e-9 |E0| (round-off): the samples below
    ``floor |E_l|`` (1e-6) are not compared, so the deviation stays at the round-off of |E| there (the floor's
    samples would be some e^25 off)."""
    K, dt = 0.8, 0.01
    t = np.arange(4000) * dt
    wp, start = np.array([1.0, 0.0, 0.0]), np.array([3.0, 0.0, 0.0])
    tips = wp + (start - wp) * np.maximum(np.exp(-K * t), 1e-9)[:, None]
    assert domain.leg_deviation(tips, wp[None, :], 0.05, K, dt) == pytest.approx(0.0, abs=1e-9)  # round-off of |E|
