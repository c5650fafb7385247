"""The "ASU" task of paper Fig. 9 with tangent continuity (scenarios/paper_asu_continuous.toml), in process.

Too long for the unit lane (18 400 ticks of 15 segments, about 15 s): every waypoint is reached, the path RMSE
is at most 0.16 % of the robot's length (docs/results.md's figure for the free run, which the continuous run's
tip equals tick for tick: tests/unit/concord/test_continuity.py), and once the tip has reached the first waypoint
no junction is ever kinked by more than 0.1 rad: checked at every tick of the run, not on snapshots. The
figures ``concord report`` draws from it have the smooth arcs and the junction angles of that run.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from concord.config import load_scenario, make_config
from concord.sim.vectorised import SimResult, simulate
from plant.kinematics import junction_angles

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "paper_asu_continuous.toml"
RMSE_PCT = 0.16
JUNCTION = 0.1  # rad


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


def test_asu_with_continuity_reaches_every_waypoint_on_the_path() -> None:
    res, summary, _ = _run()
    assert res.config.shape == "continuous" and res.config.segments == 15
    assert summary["converged"] and summary["waypoints_reached"] == summary["waypoints"] == 50
    assert summary["rmse_pct_length"] <= RMSE_PCT


def test_asu_with_continuity_keeps_every_junction_within_a_tenth_of_a_radian() -> None:
    res, summary, largest = _run()
    assert len(largest) == res.config.ticks + 1
    first = summary["arrival_ticks"][0]
    assert largest[first:].max() <= JUNCTION
    assert largest.max() == pytest.approx(summary["max_junction_angle"], rel=1e-12)  # the watch saw the same
    free_like = res.shape["max_bend"]
    assert free_like > 2.0  # smooth arcs, strongly bent: the alternating bends of a continuous chain
