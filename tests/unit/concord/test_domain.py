"""The map of where the law works on the PCC plant (``concord.analysis.domain``): the properties theory gives it.

* naive realisation never succeeds;
* beyond Euler's bound (``max(K, lambda_max) dt >= 2``) nothing succeeds, and well inside it (this grid's steps:
  ``max(K, lambda_max) dt <= 1.2``) the paper's plant brings the tip to every target at Euler's rate (its tip
  error obeys ``E(k+1) = (1 - K dt) E(k)`` to O(dt^2)); near the bound the consensus modes ``|1 - lambda dt|^k``
  barely decay and it need not;
* below the bound, success does not come back as the step grows (a larger step only adds error);
* a target at angle beta from the base tangent ends in the zigzag of bends ``+-2 beta``, so success needs
  ``2 |beta| <= bend_max``: behind the base (beta = pi) nothing succeeds, and the paper's plant's implied bend
  there reaches ``2 pi``;
* the exact relay follows the paper's plant, so where it succeeds the bends the paper's plant implies are
  within the robot's description too.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from concord.analysis import domain
from concord.analysis.metrics import path_rmse

DIRECTIONS = tuple(np.radians([0.0, 60.0, 120.0, 180.0, -60.0]))
DTS = (0.05, 0.2, 0.4, 0.7)  # N = 3: lambda_max = 3, so 0.7 breaks Euler's bound
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def reg() -> domain.RegulationMap:
    return domain.regulation_map(modes=("naive", "late", "exact", "kinematic"), segments=(3,), gains=(0.764,),
                                 dts=DTS, directions=DIRECTIONS, distances=(0.6,))


def _mode(m: domain.RegulationMap, mode: str) -> int:
    return m.axes["mode"].index(mode)


def test_map_shape_and_axes(reg: domain.RegulationMap) -> None:
    assert reg.shape == (4, 1, 1, len(DTS), len(DIRECTIONS), 1)
    for name in domain.REG_FIELDS:
        assert getattr(reg, name).shape == reg.shape
    assert reg.stable.shape == reg.shape
    np.testing.assert_array_equal(reg.stable[0, 0, 0, :, 0, 0], [True, True, True, False])


def test_naive_fails_everywhere(reg: domain.RegulationMap) -> None:
    assert not reg.success[_mode(reg, "naive")].any()


def test_nothing_succeeds_beyond_eulers_bound(reg: domain.RegulationMap) -> None:
    assert not reg.success[~reg.stable].any()


def test_the_papers_plant_reaches_every_target_at_eulers_rate_well_inside_the_bound(reg: domain.RegulationMap) -> None:
    kin = _mode(reg, "kinematic")
    stable = reg.stable[kin]
    assert max(3.0, 0.764) * max(np.asarray(DTS)[stable[0, 0, :, 0, 0]]) < 1.25  # lambda_max(3) = 3
    assert reg.arrived[kin][stable].all() and reg.faithful[kin][stable].all()
    assert not reg.diverged[kin][stable].any()
    # the departure from (1 - K dt)^k is the frame step's O(dt^2) a step, O(dt) over the run: a quarter of the
    # step, a quarter of the departure (and the higher orders' less); a wrong gain departs by as much at any step
    dev = reg.deviation[kin][0, 0]  # (dt, direction, distance)
    fine, coarse = DTS.index(0.05), DTS.index(0.2)
    assert np.all(dev[coarse] > 0)
    assert np.all(dev[fine] <= 0.3 * dev[coarse]), dev[fine] / dev[coarse]


@pytest.mark.parametrize("mode", ["late", "exact", "kinematic"])
def test_success_does_not_return_as_the_step_grows(reg: domain.RegulationMap, mode: str) -> None:
    i = _mode(reg, mode)
    order = np.argsort(reg.axes["dt"])
    ok = reg.success[i][:, :, order]  # (N, K, dt, direction, distance)
    stable = reg.stable[i][:, :, order]
    for idx in np.ndindex(ok.shape[:2] + ok.shape[3:]):
        seq = ok[idx[0], idx[1], :, idx[2], idx[3]][stable[idx[0], idx[1], :, idx[2], idx[3]]]
        assert all(a >= b for a, b in itertools.pairwise(seq)), (mode, idx, seq)


def test_success_needs_the_zigzag_within_the_bend_limit(reg: domain.RegulationMap) -> None:
    beta = np.abs(np.asarray(reg.axes["direction"]))
    needs = 2 * beta > reg.robot.bend_max
    assert needs.any()
    assert not reg.success[:, :, :, :, needs].any()
    behind = int(np.argmin(np.abs(beta - math.pi)))
    kin = _mode(reg, "kinematic")
    stable = reg.stable[kin][:, :, :, behind]
    assert np.all(reg.bend_peak[kin][:, :, :, behind][stable] >= 2 * math.pi - 1e-3)


def test_exact_success_implies_the_papers_plant_stays_within_the_robot(reg: domain.RegulationMap) -> None:
    exact, kin = _mode(reg, "exact"), _mode(reg, "kinematic")
    assert reg.success[exact].any()
    assert reg.within[kin][reg.success[exact]].all()


def test_regulation_table_and_figure(reg: domain.RegulationMap, tmp_path) -> None:
    table = domain.regulation_table(reg)
    for mode in reg.axes["mode"]:
        assert f"| {mode} | 3 |" in table
    share = reg.fraction(("mode", "segments"))
    assert f"| exact | 3 | {share[_mode(reg, 'exact'), 0]:.0%} |" in table
    path = domain.draw_regulation(reg, tmp_path / "reg.png")
    assert path.read_bytes()[:8] == PNG


def test_tracking_map_rmse_is_the_metric_of_the_run(tmp_path) -> None:
    """Three waypoints near the start's tip; the map's RMSE is ``path_rmse`` of the same run, as % of the length."""
    from concord.sim import pcc as sim
    from plant import pcc

    L, a = sim.initial_arcs(1, 3)
    start = pcc.tip(L, a)[0]
    wps = start + np.array([[0.3, 0.2, 0.0], [0.5, -0.1, 0.0], [0.2, -0.3, 0.0]])
    m = domain.tracking_map("short", segments=3, modes=("exact", "kinematic"), gains=(0.764,), dts=(0.05,),
                            waypoints=wps, max_ticks=3000)
    assert m.complete.all() and m.success.all()
    settings = domain.Robot().settings("exact", 0.05, m.criteria.gamma, stop_when_done=True)
    batch = sim.simulate_batch(settings, 0.764, wps, L, a, 3000)
    expected = 100 * path_rmse(batch.tips[:, 0], wps, batch.arrival_list(0)) / 3.0
    assert m.rmse_pct[0, 0, 0, 0] == expected
    table = domain.tracking_table(m)
    assert "| exact | 0.764 | 0.05 | 0.3 | 3/3 |" in table
    assert domain.draw_tracking(m, tmp_path / "track.png").read_bytes()[:8] == PNG


def test_circle_trajectory_is_a_densified_circle() -> None:
    wps = domain.circle(15.0)
    centre = np.array([0.0, 0.45 * 15.0, 0.0])
    # its corners are 0.59 cm apart: densifying to 1 cm keeps just them, all on the circle
    np.testing.assert_allclose(np.linalg.norm(wps - centre, axis=1), 0.3 * 15.0, rtol=1e-12)
    assert np.linalg.norm(np.diff(wps, axis=0), axis=1).max() <= 1.0 + 1e-12


def test_the_tables_have_a_legend_of_their_columns(reg: domain.RegulationMap, monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """success | arrived | within | faithful | diverged, each said under the tables, with the map's criteria."""
    import argparse

    track = domain.tracking_map("asu", segments=3, modes=("late",), gains=(0.25,), dts=(0.2,), max_ticks=20)
    monkeypatch.setattr(domain, "regulation_map", lambda **_kw: reg)
    monkeypatch.setattr(domain, "tracking_map", lambda *_a, **_kw: track)
    assert domain.run(argparse.Namespace(quick=True, robot_file=None, table=False, out=None)) == 0
    out = capsys.readouterr().out
    legend = out.split(domain.regulation_table(reg), 1)[1]
    for column in ("success", "arrived", "within", "faithful", "diverged"):
        assert f"\n- {column}: " in legend, column
    c = reg.criteria
    assert f"gamma ball ({c.gamma:g} cm) within {c.reach_factor:g} times eq. 37's dwell" in legend
    assert f"within 1 +- {c.fidelity:g} of Euler's" in legend and f"|a| <= {reg.robot.bend_max:.3g} rad" in legend
    tracking = out.split(domain.tracking_table(track), 1)[1]
    assert "reached: waypoints reached" in tracking and f"RMSE % at most {c.rmse_pct:g}" in tracking
