"""The README's theory rows as its commands print them (processes): ``python -m concord.analysis.theory --json``
at the paper's step (dt 0.01, long runs) and ``concord sim`` of the full ASU scenario (920 s, 15 segments).

The closed forms themselves are checked in process at coarser steps (tests/unit/concord/test_theory.py); here
each printed figure is held to what theory and the integrator's order say it must be at the paper's step.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from consensus import chord_modes, path_laplacian
from euler_bound import euler_run_with_bound
from proc_helpers import run_cli

from concord.analysis import theory
from concord.analysis.metrics import point_to_polyline, replay_switching
from concord.config import RunConfig
from concord.sim.vectorised import SimResult
from plant.kinematics import global_chords, initial_state
from tip_leader.trajectories import asu

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]
EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def figures() -> tuple[list[str], dict]:
    proc = subprocess.run([sys.executable, "-m", "concord.analysis.theory", "--json"], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    return lines, json.loads(lines[-1])


def test_four_lines_of_figures_then_the_json(figures: tuple[list[str], dict]) -> None:
    lines, f = figures
    assert len(lines) == 5
    assert lines[:4] == theory.format_figures(f)


def _relative_deviation(cfg: RunConfig) -> tuple[np.ndarray, np.ndarray, SimResult]:
    """|E_k / (|E_0| e^{-K k dt}) - 1| and |E_k| / |E_0| per tick; and the run."""
    res = theory.run(cfg)
    E = theory.error_norms(res)
    return np.abs(E / (E[0] * np.exp(-cfg.gain * np.arange(len(E)) * cfg.dt)) - 1.0), E / E[0], res


def _rk4_size(res: SimResult) -> float:
    """The size RK4's error may have in |E| / (|E0| e^{-Kt}) (tests/unit/concord/test_theory.py): the tip's own
    mode, ``P(-K h)^k`` against ``e^{-K k h}`` (P the RK4 polynomial), and the N chords' part, each of the size of
    RK4's error on the linear closed loop, ``max |P(-A h)^k Y0 - e^{-A k h} Y0|``, against |E0|.  No simulation in
    it but the start."""
    cfg = res.config
    n, h, K, pd = cfg.segments, cfg.dt, cfg.gain, np.array(cfg.target)
    k = np.arange(len(res.tips))
    z = -K * h
    own = np.abs((1.0 + z + z**2 / 2 + z**3 / 6 + z**4 / 24) ** k * np.exp(K * h * k) - 1.0).max()
    m = -h * (path_laplacian(n) + K * np.outer(np.eye(n)[-1], np.ones(n)))
    m2 = m @ m
    growth = np.eye(n) + m + m2 / 2 + m2 @ m / 6 + m2 @ m2 / 24
    exact = chord_modes(res.p_global[0], pd, K).chords(k * h) - pd / n
    y, linear = res.p_global[0] - pd / n, 0.0
    for exact_k in exact:
        linear = max(linear, float(np.abs(y - exact_k).max()))
        y = growth @ y
    return float(own + n * linear / np.linalg.norm(res.tips[0] - pd))


def test_exponential_deviation_at_dt_001_is_rk4s(figures: tuple[list[str], dict]) -> None:
    """The printed deviation from |E0| e^{-Kt} (RK4, dt 0.01) is RK4's error where |E| is large: against dt 0.02
    it falls sixteenfold (an observed order within 1/2 of 4) while |E| > 1e-3 |E0|, and it is of RK4's size
    there (``_rk4_size``).  Late in the window it meets the round-off of |tip - p_d| (a few ulps of |p_d| against
    an |E| of 1e-8 |E0|), which no step removes: an ulp of |tip| per chord per step, which the loop carries at
    most ``1 / (K dt)`` steps (``Edot = -K E`` for any state), ``N eps |tip| / (K dt |E|)`` relative.
    K = 0.764 (and the 3D target) leave the window (|E| = 1e-8 |E0|) by 25 s, so the same 25 s here give the
    printed figure; K = 0.0382's figure covers 250 s, of which the first 20 s are checked.  docs/results.md's
    figures (2.4e-7, 8.7e-9, 6.0e-7) bound the printed ones to their last digit."""
    _lines, f = figures
    exp = f["exponential_max_rel_deviation_rk4"]
    assert set(exp) == {"K=0.764", "K=0.0382", "3D target (2,2,2)"}
    cases = {"K=0.764": ({}, 25.0, 2.45e-7), "K=0.0382": ({"gain": 0.0382}, 20.0, 8.75e-9),
             "3D target (2,2,2)": ({"target": [2.0, 2.0, 2.0]}, 25.0, 6.05e-7)}
    for name, (extra, duration, claim) in cases.items():
        base = theory.scenario("paper_regulation_k0.764.toml", integrator="rk4", duration=duration, **extra)
        coarse, _, _ = _relative_deviation(RunConfig(**{**base.to_dict(), "dt": 0.02}))
        fine, size, res = _relative_deviation(RunConfig(**{**base.to_dict(), "dt": 0.01}))
        early = size[::2] > 1e-3  # on the coarse run's ticks (every second one of the fine run)
        assert len(early) == len(coarse)
        assert abs(math.log2(coarse[early].max() / fine[::2][early].max()) - 4) < 0.5, name
        rk4 = _rk4_size(res)
        assert fine[size > 1e-3].max() <= rk4, name
        window = size > theory.EXP_WINDOW
        cfg = res.config
        E = size * np.linalg.norm(res.tips[0] - np.array(cfg.target))
        round_off = cfg.segments * EPS * np.abs(res.tips).max() / (cfg.gain * cfg.dt * E)
        assert np.all(fine[window] <= rk4 + round_off[window]), name
        if duration == 25.0:
            assert not window[-1]  # the window ended within the run: these are all of the printed figure's samples
            assert exp[name] == fine[window].max(), name
        else:
            assert exp[name] >= fine[window].max(), name
        assert exp[name] < claim, name


def test_euler_deviation_halves_with_dt(figures: tuple[list[str], dict]) -> None:
    """The printed deviation from ``|E0| (1 - K dt)^k`` (10 s, K 0.764) is first order in dt, is what the same
    run's tips give, and is within what the Lie-Euler steps' second-order terms can make
    (tests/support/euler_bound.py, which the error vector keeps to at every tick); docs/results.md's 6.2e-5 and
    3.3e-5 bound it to their last digit."""
    _lines, f = figures
    euler = f["euler_discrete_rate_deviation_k0.764"]
    assert set(euler) == {"dt=0.01", "dt=0.005"}
    assert abs(math.log2(euler["dt=0.01"] / euler["dt=0.005"]) - 1) < 0.5
    for dt, claim in ((0.01, 6.25e-5), (0.005, 3.35e-5)):
        res, bound = euler_run_with_bound(RunConfig(gain=0.764, dt=dt, duration=10.0, integrator="euler"))
        E_vec = res.tips - np.array(res.config.target)
        q = (1.0 - 0.764 * dt) ** np.arange(len(E_vec))
        assert np.all(np.linalg.norm(E_vec - q[:, None] * E_vec[0], axis=1) <= bound)
        E = np.linalg.norm(E_vec, axis=1)
        measured = float(np.abs(E - E[0] * q).max() / E[0])
        assert euler[f"dt={dt:g}"] == pytest.approx(measured, rel=1e-12)  # so the printed figure, a norm's
        assert euler[f"dt={dt:g}"] < claim  # deviation, is within the vector's bound too


def test_consensus_rate_is_lambda2_within_the_other_modes(figures: tuple[list[str], dict]) -> None:
    """The printed late rate equals lambda_2 = (3 - sqrt 5)/2 to within what the faster modes leave in the
    window (computed from the closed-form chords of the same start on the same grid); RK4's part at dt 0.01
    (1e-4 of its part at dt 0.1, where it is 4e-9: tests/unit/concord/test_theory.py) is far below that."""
    _lines, f = figures
    lam2 = (3.0 - math.sqrt(5.0)) / 2.0
    assert f["lambda2_n5"] == pytest.approx(lam2, rel=4 * np.finfo(float).eps)
    cfg = theory.scenario("paper_regulation_k0.764.toml", integrator="rk4")
    pd = np.array(cfg.target)
    modes = chord_modes(global_chords(*initial_state(5, 1.0, 0.3)), pd, cfg.gain)
    t = np.arange(cfg.ticks + 1) * cfg.dt
    chords = modes.chords(t)
    dummy = np.zeros((len(t), 3))
    rate_exact, _ = theory.consensus_rate(SimResult(cfg, pd[None], dummy, dummy, dummy, chords))
    dev = np.linalg.norm(chords - pd / 5, axis=2).max(axis=1)
    low, high = theory.CONSENSUS_WINDOW
    window = (dev < high) & (dev > low)
    c = t[window] - t[window].mean()
    weights = np.abs(c / (c @ c)).sum()
    slow = np.linalg.norm(modes.mode(0, t[window]), axis=-1).max(axis=1)
    rest = np.linalg.norm(chords[window] - pd / 5 - modes.mode(0, t[window]), axis=-1).max(axis=1)
    bound = weights * np.abs(np.log1p(-rest / slow)).max()
    assert abs(rate_exact - lam2) <= bound
    assert abs(f["consensus_rate_k0.764"] - lam2) <= bound


def test_dwell_times_are_whole_ticks_of_eq37(figures: tuple[list[str], dict]) -> None:
    """Measured dwell = dt (floor(T_l / dt) + 1), T_l = log(|E_l| / gamma) / K (eq. 37)."""
    _lines, f = figures
    dwells = f["dwell_times_s"]
    wps, cfg = theory.DWELL_WAYPOINTS, theory.DWELL_CONFIG
    assert len(dwells) == len(wps) - 1
    for j, d in enumerate(dwells):
        assert abs(d["error_at_switch"] - np.linalg.norm(wps[j + 1] - wps[j])) < cfg.gamma
        assert d["predicted"] == pytest.approx(math.log(d["error_at_switch"] / cfg.gamma) / cfg.gain, rel=1e-14)
        assert d["measured"] == pytest.approx(cfg.dt * (math.floor(d["predicted"] / cfg.dt) + 1), rel=1e-12), j


def test_asu_tracking_of_the_paper(tmp_path: Path) -> None:
    """The full ASU scenario (Euler, dt 0.05, 15 segments): every waypoint reached; between switches the tip
    runs straight at the next waypoint, bent by Euler at most one step's contraction (K dt |E_l|).  The line
    from a switch point (within gamma of its waypoint) to the next waypoint stays within gamma of the letters'
    polyline, so the path stays within gamma + K dt max |E_l| of it."""
    r = run_cli(["sim", str(ROOT / "scenarios" / "paper_asu.toml"), "--json", "--out", str(tmp_path)])
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["segments"] == 15 and s["gain"] == 0.25
    gamma = 0.01
    expected = asu(15.0, 1.0)
    assert s["waypoints"] == len(expected) == s["waypoints_reached"]
    np.testing.assert_allclose(s["final_target"], expected[-1], rtol=0, atol=0)
    assert s["final_error"] == pytest.approx(np.linalg.norm(np.subtract(s["final_tip"], s["final_target"])),
                                             rel=1e-14)
    z = np.load(tmp_path / "series.npz")
    tips, wps = z["tips"], z["waypoints"]
    np.testing.assert_array_equal(wps, expected)
    hist = replay_switching(tips, wps, gamma)
    assert hist.arrivals == s["arrival_ticks"]
    dt, gain = float(z["dt"]), float(z["gain"])
    largest = 0.0
    for j in range(1, len(wps)):
        k0, k1 = hist.arrivals[j - 1], hist.arrivals[j]
        q = tips[k0]
        assert np.linalg.norm(q - wps[j - 1]) < gamma  # the stretch starts within gamma of the previous one
        e_l = np.linalg.norm(wps[j] - q)
        largest = max(largest, e_l)
        u = (wps[j] - q) / e_l
        off = tips[k0 : k1 + 1] - q
        perp = np.linalg.norm(off - np.outer(off @ u, u), axis=1)
        assert perp.max() <= gain * dt * e_l, (j, perp.max())
    d = point_to_polyline(tips[hist.arrivals[0] : hist.arrivals[-1] + 1], wps)
    rmse = float(np.sqrt(np.mean(d * d)))
    assert s["rmse"] == pytest.approx(rmse, rel=1e-12)
    assert d.max() <= gamma + gain * dt * largest
    assert s["rmse_pct_length"] == pytest.approx(100.0 * rmse / 15.0, rel=1e-12)
