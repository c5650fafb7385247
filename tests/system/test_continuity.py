"""The "ASU" task of paper Fig. 9 with tangent continuity (scenarios/paper_asu_continuous.toml), in process.

Too long for the unit lane: 18 400 ticks of 15 segments (about 15 s), and beside it the same scenario with
``shape = "free"`` (the paper's law as in scenarios/paper_asu.toml, about 5 s).  Theory (docs/design.md, "Shape"):
continuity turns each frame in its segment's null space, which moves no global chord, so the continuous run's tip
is the free run's at every tick to round-off (tests/unit/concord/test_continuity.py checks the first 40 s; here
the whole run).  So both runs reach the waypoints at the same ticks and have the same path RMSE, to round-off
(docs/results.md gives 0.009748 % for both; the paper's own figure, 0.16 %, is sixteen times looser and would
pass a tip that strays far off the letters).  On its own, too, the continuous run must keep the free run's geometric
bound (tests/system/test_theory_figures.py): between switches the tip runs straight at the next waypoint, bent
by Euler by at most one step's contraction ``K dt |E_l|``, from a switch point within gamma of the letters; so
every sample from the first arrival to the last is within ``gamma + K dt max |E_l|`` of the waypoint polyline,
and their RMS is too.  Once the tip has reached the first waypoint no junction is ever kinked by more than
0.1 rad: checked at every tick of the run, not on snapshots.  The figures ``concord report`` draws from it have
the smooth arcs and the junction angles of that run.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from concord.analysis.metrics import point_to_polyline, replay_switching
from concord.config import load_scenario, make_config
from concord.sim.vectorised import SimResult, simulate
from plant.kinematics import junction_angles

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "paper_asu_continuous.toml"
JUNCTION = 0.1  # rad
EPS = np.finfo(float).eps


@functools.cache
def _run() -> tuple[SimResult, dict, np.ndarray]:
    """The run, its summary, and its largest junction angle at every tick 0..T."""
    data, base = load_scenario(SCENARIO)
    cfg = make_config(data, {}, base)
    largest: list[float] = []

    def wrap(rates, _switcher):  # every tick's state is the one its first evaluation (stage 0) sees
        def watched(p: np.ndarray, R: np.ndarray, stage: int):
            if stage == 0:
                largest.append(float(junction_angles(p, R).max()))
            return rates(p, R, stage)
        return watched

    res = simulate(cfg, cfg.waypoints(base), record_chords=False, watch=True, wrap_rates=wrap)
    largest.append(float(junction_angles(res.p_final, res.R_final).max()))  # the last tick's state
    return res, res.summary(), np.array(largest)


@functools.cache
def _free() -> tuple[SimResult, dict]:
    """The same scenario with the paper's free shapes: everything else (gain, gamma, step, waypoints) its own."""
    data, base = load_scenario(SCENARIO)
    cfg = make_config(data, {"shape": "free"}, base)
    res = simulate(cfg, cfg.waypoints(base), record_chords=False)
    return res, res.summary()


def _round_off(res: SimResult) -> float:
    """What round-off can make of a difference in the chords (tests/unit/concord/test_continuity.py): an ulp of the
    largest coordinate per operation on each of N chords, every step, damped by the closed loop at its slowest rate
    ``min(K, lambda_2)``, ``lambda_2 = 2 - 2 cos(pi / N)`` (eq. 33), so at most ``1 / (dt rho)`` steps' worth."""
    cfg = res.config
    rho = min(cfg.gain, 2.0 - 2.0 * math.cos(math.pi / cfg.segments))
    return cfg.segments * EPS * float(np.abs(res.tips).max()) / (cfg.dt * rho)


def test_asu_with_continuity_has_the_free_runs_tip_at_every_tick() -> None:
    res, _summary, _ = _run()
    free, _ = _free()
    assert res.config.shape == "continuous" and free.config.shape == "free"
    assert res.tips.shape == free.tips.shape == (res.config.ticks + 1, 3)
    np.testing.assert_array_equal(res.waypoints, free.waypoints)
    assert np.abs(res.tips - free.tips).max() <= _round_off(free)


def test_asu_with_continuity_reaches_every_waypoint_on_the_path() -> None:
    """Every waypoint, at the free run's ticks, and the free run's path RMSE to round-off: an RMS of distances to a
    set moves by at most the largest move of a sample, here at most the tips' round-off."""
    res, summary, _ = _run()
    free, free_summary = _free()
    assert res.config.shape == "continuous" and res.config.segments == 15
    assert summary["converged"] and summary["waypoints_reached"] == summary["waypoints"] == 50
    assert summary["arrival_ticks"] == free_summary["arrival_ticks"]
    assert abs(summary["rmse"] - free_summary["rmse"]) <= _round_off(free)
    assert summary["rmse_pct_length"] == pytest.approx(100.0 * summary["rmse"] / 15.0, rel=4 * EPS)  # of 15 x 1 cm


def test_asu_with_continuity_stays_within_euler_bound_of_the_letters() -> None:
    """``gamma + K dt max |E_l|`` (the module's docstring) for every sample counted in the RMSE, and so for the RMSE;
    ``E_l`` the error right after each switch, as the leader saw it."""
    res, summary, _ = _run()
    cfg = res.config
    hist = replay_switching(res.tips, res.waypoints, cfg.gamma)
    assert hist.arrivals == summary["arrival_ticks"] and len(hist.switch_errors) == len(res.waypoints) - 1
    bound = cfg.gamma + cfg.gain * cfg.dt * max(hist.switch_errors)
    d = point_to_polyline(res.tips[hist.arrivals[0] : hist.arrivals[-1] + 1], res.waypoints)
    assert d.max() <= bound
    assert summary["rmse"] == pytest.approx(float(np.sqrt(np.mean(d * d))), rel=1e-12)
    assert summary["rmse"] <= bound


def test_asu_with_continuity_keeps_every_junction_within_a_tenth_of_a_radian() -> None:
    res, summary, largest = _run()
    assert len(largest) == res.config.ticks + 1
    first = summary["arrival_ticks"][0]
    assert largest[first:].max() <= JUNCTION
    assert largest.max() == pytest.approx(summary["max_junction_angle"], rel=1e-12)  # the watch saw the same
    free_like = res.shape["max_bend"]
    assert free_like > 2.0  # smooth arcs, strongly bent: the alternating bends of a continuous chain
