"""What the paper proves, checked on the simulation against the closed forms (``concord.analysis.theory``).

With ``G G^+ = I`` the closed loop is linear in the global chords (tests/support/consensus.py):
``dY/dt = -A Y`` with ``A = L + K e_N 1^T``.  Its solution gives every claim at once:

1. ``lambda_2 = 2 - 2 cos(pi/N)`` of the path Laplacian, and A's spectrum ``{K} u {lambda_k}``;
2. ``|E(t)| = |E0| e^{-Kt}`` (eq. 24, 26) and the chords ``X(t)`` themselves;
3. ``Gp_i -> p_d / N`` (eq. 33) at the rate ``lambda_2``;
4. the dwell per waypoint ``T_l = -(1/K) log(gamma / |E_l|)`` (eq. 37), and straight lines between switches;
5. the centralized baseline's exponential law.

Tolerances: a simulation differs from the closed form by its integrator's error, ``C h^p`` (p = 4 for RK4, 1
for Euler).  Each check runs two steps h and h/2 and asserts that the deviation falls by 2^p (an observed
order within 1/2 of p: a wrong law leaves an error that does not shrink with h); values that must be exact
(a dwell in whole ticks) are asserted exactly, with the margin the measured error allows.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from consensus import ChordModes, chord_modes, path_eigenvalues, path_laplacian

from concord.analysis import theory
from concord.analysis.metrics import replay_switching
from concord.config import RunConfig
from concord.sim.vectorised import SimResult

Array = np.ndarray
EPS = np.finfo(float).eps
PAPER = "paper_regulation_k0.764.toml"


def _order(coarse: float, fine: float) -> float:
    """The observed order of a deviation measured at steps h and h/2."""
    assert fine > 1e3 * EPS, "the finer deviation is round-off: the step is too small to measure an order"
    return math.log2(coarse / fine)


def _assert_order(coarse: float, fine: float, order: int) -> None:
    assert abs(_order(coarse, fine) - order) < 0.5, (coarse, fine)


def _runs(cfg: RunConfig, steps: tuple[float, float], waypoints: Array | None = None) -> list[SimResult]:
    return [theory.run(RunConfig(**{**cfg.to_dict(), "dt": h}), waypoints) for h in steps]


def _times(res: SimResult) -> Array:
    return np.arange(len(res.tips)) * res.config.dt


def _modes(res: SimResult) -> ChordModes:
    return chord_modes(res.p_global[0], np.array(res.config.target), res.config.gain)


def _consensus_error(chords: Array, target: Array) -> Array:
    """``max_i |Gp_i - p_d / N|`` per tick."""
    return np.linalg.norm(chords - target / chords.shape[-2], axis=-1).max(axis=-1)


# ---------------------------------------------------------------- 1. the spectrum


@pytest.mark.parametrize("n", [2, 3, 5, 15, 50])
def test_path_laplacian_spectrum(n: int) -> None:
    """The path graph's Laplacian has eigenvalues 2 - 2 cos(k pi / N); lambda_2 is the k = 1 one."""
    eig = np.linalg.eigvalsh(path_laplacian(n))
    np.testing.assert_allclose(eig, path_eigenvalues(n), rtol=0, atol=64 * EPS * n)
    assert abs(theory.path_laplacian_lambda2(n) - eig[1]) <= 64 * EPS * n


def test_lambda2_of_five_segments_is_two_minus_the_golden_ratio() -> None:
    """cos(pi/5) = phi/2, so lambda_2 = 2 - phi = (3 - sqrt 5)/2 for the paper's five segments."""
    assert theory.path_laplacian_lambda2(5) == pytest.approx((3.0 - math.sqrt(5.0)) / 2.0, rel=4 * EPS)


@pytest.mark.parametrize("gain", [0.764, 0.0382])
def test_closed_loop_spectrum_is_the_gain_and_the_laplacian(gain: float) -> None:
    """A = L + K e_N 1^T: 1^T A = K 1^T, and A v = L v for 1^T v = 0, so eig(A) = {K} u {lambda_k, k >= 1}."""
    modes = chord_modes(np.zeros((5, 3)), np.zeros(3), gain)
    want = np.sort(np.concatenate(([gain], path_eigenvalues(5)[1:])))
    np.testing.assert_allclose(modes.rates, want, rtol=0, atol=64 * EPS)
    # the paper's gains: K = 2 lambda_2 leaves lambda_2 the slowest mode; K = lambda_2 / 10 makes K the slowest
    slowest = min(gain, theory.path_laplacian_lambda2(5))
    assert modes.rates[0] == pytest.approx(slowest, rel=64 * EPS)


# ---------------------------------------------------------------- 2. the tip error and the chords


CASES = {
    "K=0.764": {},
    "K=0.0382": {"gain": 0.0382},
    "3D target": {"target": [2.0, 2.0, 2.0]},
}


@functools.cache
def _rk4_pair(case: str) -> list[SimResult]:
    """The paper's five segments, integrated with RK4 at h = 0.1 and 0.05 s for 20 s."""
    cfg = theory.scenario(PAPER, integrator="rk4", duration=20.0, **CASES[case])
    return _runs(cfg, (0.1, 0.05))


@pytest.fixture(params=list(CASES))
def rk4_pair(request: pytest.FixtureRequest) -> list[SimResult]:
    return _rk4_pair(request.param)


def test_tip_error_is_exponential_to_rk4_order(rk4_pair: list[SimResult]) -> None:
    """|E_k| = |E0| e^{-K k h} (eq. 24-26), up to RK4's O(h^4)."""
    devs = []
    for res in rk4_pair:
        E = theory.error_norms(res)
        dev, checked = theory.exponential_deviation(E, res.config.gain, res.config.dt)
        assert checked == len(E)  # e^{-0.764 * 20} = 2e-7 of E0: every sample is above the window's 1e-8
        devs.append(dev)
    _assert_order(*devs, 4)


def test_chords_follow_the_closed_loop_solution_to_rk4_order(rk4_pair: list[SimResult]) -> None:
    """Every global chord Gp_i(t) is the linear solution of eq. 3-6, up to RK4's O(h^4)."""
    devs = [float(np.abs(res.p_global - _modes(res).chords(_times(res))).max()) for res in rk4_pair]
    _assert_order(*devs, 4)


def test_3d_target_leaves_the_plane() -> None:
    """Out of plane: the start is planar (z = 0, frames about z); the chords reach z = p_d,z / N and the frames tilt."""
    res = _rk4_pair("3D target")[1]
    pd = np.array(res.config.target)
    assert np.all(res.p_global[0][:, 2] == 0.0)
    final = res.p_global[-1]
    exact = _modes(res).chords([20.0])[0]
    left = _consensus_error(final, pd)  # what the slow mode has left: the closed form's, to RK4's error
    assert abs(left - _consensus_error(exact, pd)) <= np.linalg.norm(final - exact, axis=1).max()
    assert np.abs(final[:, 2] - pd[2] / 5).max() <= left
    assert np.abs(res.R_final[:, :2, 2]).max() > 1e-2  # the frames' z axes left global z


def test_tip_error_euler_follows_its_discrete_rate_to_first_order() -> None:
    """Euler: |E_k| = |E0| (1 - K h)^k, up to O(h) (the second-order terms of each Lie-Euler step)."""
    cfg = RunConfig(gain=0.764, duration=10.0, integrator="euler")
    devs = [theory.discrete_rate_deviation(theory.error_norms(r), r.config.gain, r.config.dt)
            for r in _runs(cfg, (0.02, 0.01))]
    _assert_order(*devs, 1)


# ---------------------------------------------------------------- 3. consensus (eq. 33)


def test_every_chord_reaches_pd_over_n_in_the_shipped_scenario() -> None:
    """The paper's scenario as shipped (Euler, dt 0.01, 50 s): what is left of Gp_i - p_d/N is the slow mode,
    which Euler decays by (1 - lambda_2 h)^k instead of e^{-lambda_2 t}; the rest of its error is O(h) smaller."""
    cfg = theory.scenario(PAPER)
    assert cfg.integrator == "euler" and cfg.ticks == 5000
    res = theory.run(cfg)
    pd = np.array(cfg.target)
    modes = _modes(res)
    lam2, h, T = modes.rates[0], cfg.dt, cfg.duration
    assert lam2 == pytest.approx(theory.path_laplacian_lambda2(5), rel=64 * EPS)
    assert _consensus_error(res.p_global[0], pd) > 0.1  # the start is far from consensus
    left = _consensus_error(res.p_global[-1], pd)
    exact = _consensus_error(modes.chords([T])[0], pd)
    assert abs(left / exact - (1.0 - lam2 * h) ** cfg.ticks * math.exp(lam2 * T)) < lam2 * h
    # |p_i| = |Gp_i| (a rotation keeps lengths): every prismatic length is within that of |p_d| / N
    lengths = np.linalg.norm(res.p_final, axis=1)
    assert np.abs(lengths - np.linalg.norm(pd) / 5).max() <= left + 8 * EPS * np.linalg.norm(pd)


def _slope_weights(t: Array) -> Array:
    """w with slope = sum_i w_i y_i for the least-squares line through (t_i, y_i)."""
    c = t - t.mean()
    return c / (c @ c)


def test_late_consensus_rate_is_lambda2() -> None:
    """Eq. 33: late on, max_i |Gp_i - p_d/N| decays at lambda_2 (K = 2 lambda_2 is faster).

    ``theory.consensus_rate`` fits log of it over the window 1e-9..1e-3.  The fit of the closed-form chords
    differs from lambda_2 by the other modes, bounded here from their amplitudes (|log(1 + eps)|, eps their
    size against the lambda_2 mode's); the simulation's fit differs from that by the integrator's error.
    Least squares: |slope(y + e) - slope(y)| <= sum_i |w_i| max |e|.
    """
    cfg = theory.scenario(PAPER, integrator="rk4", dt=0.1, duration=60.0)
    res = theory.run(cfg)
    pd = np.array(cfg.target)
    modes = _modes(res)
    t = _times(res)
    exact = SimResult(cfg, res.waypoints, res.tips, res.p_final, res.R_final, modes.chords(t))
    rate, samples = theory.consensus_rate(res)
    rate_exact, samples_exact = theory.consensus_rate(exact)
    lam2 = theory.path_laplacian_lambda2(5)
    low, high = theory.CONSENSUS_WINDOW
    dev_sim, dev_exact = _consensus_error(res.p_global, pd), _consensus_error(exact.p_global, pd)
    window = (dev_exact < high) & (dev_exact > low)
    assert samples == samples_exact == window.sum()
    assert np.all(np.diff(np.flatnonzero(window)) == 1)  # one contiguous late-time window
    # its length: from 1e-3 down to 1e-9 at lambda_2 takes log(1e6) / lambda_2 = 36 s
    assert abs(samples * cfg.dt - math.log(high / low) / lam2) <= 2 * cfg.dt
    weights = np.abs(_slope_weights(t[window])).sum()
    # the other modes against the lambda_2 one (the slowest), within the window
    slow = np.linalg.norm(modes.mode(0, t[window]), axis=-1)  # (T, N)
    rest = np.linalg.norm(exact.p_global[window] - pd / 5 - modes.mode(0, t[window]), axis=-1)
    eps = rest.max(axis=1) / slow.max(axis=1)
    assert eps.max() < 1e-2  # the window is late: lambda_2's mode dominates
    assert abs(rate_exact - lam2) <= weights * np.abs(np.log1p(-eps)).max()
    integrator = np.abs(np.log(dev_sim[window] / dev_exact[window])).max()
    assert abs(rate - rate_exact) <= weights * integrator


# ---------------------------------------------------------------- 4. dwell (eq. 37) and straight lines


@pytest.fixture(scope="module")
def dwell_pair() -> list[SimResult]:
    """Four waypoints a few cm apart, RK4 at h = 0.1 and 0.05 s (theory.DWELL_CONFIG at coarser steps)."""
    return _runs(theory.DWELL_CONFIG, (0.1, 0.05), theory.DWELL_WAYPOINTS)


def _straight_line_deviation(res: SimResult, wps: Array) -> float:
    """Between switches E(t) = E_l e^{-K(t - t_l)} as a vector (the tip runs straight at the next waypoint):
    the largest |E_k - E_l e^{-K m h}| / |E_l| over every stretch from a switch to the next arrival."""
    cfg = res.config
    hist = replay_switching(res.tips, wps, cfg.gamma)
    worst = 0.0
    for j in range(1, len(hist.arrivals)):
        k0, k1 = hist.arrivals[j - 1], hist.arrivals[j]
        e0 = res.tips[k0] - wps[j]
        t = (np.arange(k0, k1 + 1) - k0) * cfg.dt
        model = wps[j] + np.outer(np.exp(-cfg.gain * t), e0)
        worst = max(worst, float(np.linalg.norm(res.tips[k0 : k1 + 1] - model, axis=1).max() / np.linalg.norm(e0)))
    return worst


def test_tip_moves_on_straight_lines_between_switches(dwell_pair: list[SimResult]) -> None:
    """Between switches the tip error decays as one vector, up to RK4's O(h^4)."""
    _assert_order(*(_straight_line_deviation(res, theory.DWELL_WAYPOINTS) for res in dwell_pair), 4)


def test_dwell_time_per_waypoint_in_whole_ticks(dwell_pair: list[SimResult]) -> None:
    """From a switch (|E_l| to the next waypoint) the tip enters gamma after m ticks, m the first with
    |E_l| e^{-K m h} < gamma: m = floor(T_l / h) + 1, exactly, as long as T_l / h lies farther from a
    whole number than the measured error moves it (a relative error d in |E| moves it by d / (K h))."""
    wps = theory.DWELL_WAYPOINTS
    for res in dwell_pair:
        cfg = res.config
        hist = replay_switching(res.tips, wps, cfg.gamma)
        assert len(hist.arrivals) == len(wps)  # every one reached
        dwells = theory.dwell_times(res, wps)
        assert len(dwells) == len(wps) - 1
        error = _straight_line_deviation(res, wps)
        for j, d in enumerate(dwells):
            # the tip switched within gamma of waypoint j, so |E_l| is the waypoints' distance to gamma
            assert abs(d["error_at_switch"] - np.linalg.norm(wps[j + 1] - wps[j])) < cfg.gamma
            ticks = d["predicted"] / cfg.dt
            assert abs(ticks - round(ticks)) * cfg.gain * cfg.dt > 10 * error, (j, ticks)
            assert d["measured"] == pytest.approx(cfg.dt * (math.floor(ticks) + 1), rel=4 * EPS), j


# ---------------------------------------------------------------- 5. the centralized baseline


def test_centralized_exponential_law_to_rk4_order() -> None:
    cfg = theory.scenario(PAPER, integrator="rk4", duration=10.0, controller="centralized")
    devs = [theory.exponential_deviation(theory.error_norms(r), r.config.gain, r.config.dt)[0]
            for r in _runs(cfg, (0.1, 0.05))]
    _assert_order(*devs, 4)
