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
order within 1/2 of p: a wrong law leaves an error that does not shrink with h), and bounds its size too (an
error that shrinks at the right order can still be too large): Euler's by the second-order remainder of each
Lie-Euler step, summed as the closed loop carries it; RK4's by RK4's own error on the linear closed loop,
``P(-A h)^k`` against ``e^{-A k h}`` (P the RK4 polynomial).  Values that must be exact (a dwell in whole ticks)
are asserted exactly, with the margin the measured error allows.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from consensus import ChordModes, chord_modes, path_eigenvalues, path_laplacian
from euler_bound import euler_run_with_bound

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


def _consensus_bound(x0: Array, target: Array, gain: float, t: Array) -> tuple[Array, Array]:
    """What the exact closed loop leaves of ``Gp_i - p_d / N`` at times t: bounds on ``max_i |Y_i|`` per
    coordinate, (T, 3), and on ``max_i |Y_i|`` itself, (T,).

    ``Y = X - p_d / N`` splits into its mean, ``1 E^T / N`` (the tip error, ``E(t) = E0 e^{-K t}``), and its spread
    ``P Y`` (``P = I - 1 1^T / N``), which obeys ``d(PY)/dt = -L PY - K P e_N E^T`` (``P L = L``, ``L 1 = 0``).
    L is symmetric and at least lambda_2 on the spread, so by variation of constants
    ``|PY(t)| <= e^{-lambda_2 t} |PY(0)| + K |P e_N| |E0| (e^{-lambda_2 t} - e^{-K t}) / (K - lambda_2)``
    (Frobenius norms; ``|P e_N| = sqrt(1 - 1/N)``), and ``max_i |Y_i| <= |PY| + |E| / N``.  The coordinates
    are independent systems, so the same holds column by column."""
    n = len(x0)
    lam2 = path_eigenvalues(n)[1]
    t = np.asarray(t, dtype=float)[:, None]
    y0 = x0 - target / n
    spread = np.linalg.norm(y0 - y0.mean(axis=0), axis=0)  # (3,) |PY(0)| per coordinate
    e0 = y0.sum(axis=0)  # (3,) E0
    forced = (np.exp(-lam2 * t) - np.exp(-gain * t)) / (gain - lam2)
    lead = gain * math.sqrt(1.0 - 1.0 / n)
    columns = np.exp(-lam2 * t) * spread + lead * forced * np.abs(e0) + np.exp(-gain * t) * np.abs(e0) / n
    whole = (np.exp(-lam2 * t) * np.linalg.norm(spread) + lead * forced * np.linalg.norm(e0)
             + np.exp(-gain * t) * np.linalg.norm(e0) / n)
    return columns, whole[:, 0]


def _rk4_growth(z: float) -> float:
    """RK4's step on ``y' = lambda y``, z = lambda h: ``y_{k+1} = P(z) y_k``, ``P = 1 + z + z^2/2 + z^3/6 + z^4/24``."""
    return 1.0 + z + z**2 / 2.0 + z**3 / 6.0 + z**4 / 24.0


def _rk4_growth_matrix(m: Array) -> Array:
    """``P(m)`` for a matrix: RK4's step on ``dY/dt = -A Y`` is ``Y_{k+1} = P(-A h) Y_k``."""
    m2 = m @ m
    return np.eye(len(m)) + m + m2 / 2.0 + m2 @ m / 6.0 + m2 @ m2 / 24.0


def _linear_rk4_deviation(res: SimResult) -> Array:
    """RK4's own error on the linear closed loop ``dY/dt = -A Y`` (tests/support/consensus.py), from the run's
    start: per tick ``max |P(-A h)^k Y0 - e^{-A k h} Y0|`` over the chords' coordinates, the size of the error
    an RK4 step makes on these modes, with no simulation in it."""
    cfg = res.config
    n, pd = cfg.segments, np.array(cfg.target)
    a = path_laplacian(n) + cfg.gain * np.outer(np.eye(n)[-1], np.ones(n))
    growth = _rk4_growth_matrix(-cfg.dt * a)
    exact = _modes(res).chords(_times(res)) - pd / n
    y = res.p_global[0] - pd / n
    out = np.empty(len(exact))
    for k in range(len(exact)):
        out[k] = np.abs(y - exact[k]).max()
        y = growth @ y
    return out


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
    """|E_k| = |E0| e^{-K k h} (eq. 24-26), up to RK4's O(h^4), and of RK4's size.

    The tip's own mode alone would give ``P(-K h)^k`` against ``e^{-K k h}`` (RK4 on Edot = -K E, a closed form);
    but an RKMK4 step moves each chord through its frame, ``R exp(sigma) p``, so the law's cancellation holds at
    every stage and not across the step, and the frames add terms of the chords' size: the N chords' (eq. 21
    sums them), each of the size of RK4's error on the linear loop, D (``_linear_rk4_deviation``), against
    |E0|.  That part is no closed form: measured, it is 0.15 to 2.8 times ``D / |E0|`` (the bound allows N = 5),
    and the tip's own mode is 4e-5 (K = 0.0382) to 0.85 (3D target) of the whole deviation."""
    devs = []
    for res in rk4_pair:
        cfg = res.config
        E = theory.error_norms(res)
        dev, checked = theory.exponential_deviation(E, cfg.gain, cfg.dt)
        assert checked == len(E)  # e^{-0.764 * 20} = 2e-7 of E0: every sample is above the window's 1e-8
        k = np.arange(len(E))
        own = np.abs(_rk4_growth(-cfg.gain * cfg.dt) ** k * np.exp(cfg.gain * cfg.dt * k) - 1.0).max()
        assert dev <= own + cfg.segments * _linear_rk4_deviation(res).max() / E[0], (dev, own)
        devs.append(dev)
    _assert_order(*devs, 4)


def test_chords_follow_the_closed_loop_solution_to_rk4_order(rk4_pair: list[SimResult]) -> None:
    """Every global chord Gp_i(t) is the linear solution of eq. 3-6, up to RK4's O(h^4), and of the size of
    RK4's own error on that linear loop (``P(-A h)^k`` against ``e^{-A k h}``, no simulation in it): the frames'
    terms (see above) are of that order and size, measured 0.93 to 2.3 times it; 3 times bounds it, so an error
    constant grown by a third fails."""
    devs = []
    for res in rk4_pair:
        dev = float(np.abs(res.p_global - _modes(res).chords(_times(res))).max())
        assert dev <= 3.0 * _linear_rk4_deviation(res).max()
        devs.append(dev)
    _assert_order(*devs, 4)


def test_3d_target_leaves_the_plane() -> None:
    """Out of plane: the start is planar (z = 0, frames about z); the chords reach z = p_d,z / N and the frames tilt.

    The closed form keeps within its slow-mode bound (``_consensus_bound``) at every tick; in z the start has
    no spread (every chord at z = 0), so all that is left there is what the tip error's z forces through the
    leader's term.  The run's final chords are the closed form's within the integrator's own error, as the two
    steps measure it: with an observed order of at least 3.5, ``|X_h/2 - X| <= |X_h - X_h/2| / (2^3.5 - 1)``."""
    coarse, res = _rk4_pair("3D target")
    cfg = res.config
    pd, n = np.array(cfg.target), cfg.segments
    assert np.all(res.p_global[0][:, 2] == 0.0)
    t = _times(res)
    exact = _modes(res).chords(t)
    columns, whole = _consensus_bound(res.p_global[0], pd, cfg.gain, t)
    slack = 64 * EPS * np.linalg.norm(pd)  # the closed form's own round-off (an eigendecomposition)
    assert np.all(_consensus_error(exact, pd) <= whole + slack)
    assert np.all(np.abs(exact - pd / n).max(axis=1) <= columns + slack)
    assert columns[-1, 2] < 1e-2 * abs(pd[2]) / n  # the bound in z: z = 0 is far from p_d,z / N = 0.4
    final = res.p_global[-1]
    own = float(np.abs(coarse.p_global[-1] - final).max()) / (2**3.5 - 1)
    assert float(np.abs(final - exact[-1]).max()) <= own
    assert np.abs(final[:, 2] - pd[2] / n).max() <= columns[-1, 2] + own + slack
    assert _consensus_error(final, pd) <= whole[-1] + math.sqrt(3) * own + slack
    assert np.abs(res.R_final[:, :2, 2]).max() > 1e-2  # the frames' z axes left global z


def test_tip_error_euler_follows_its_discrete_rate_to_first_order() -> None:
    """Euler: |E_k| = |E0| (1 - K h)^k, up to O(h) (the second-order terms of each Lie-Euler step), and no more
    than those terms make: at every tick the tip error vector is within the bound of tests/support/euler_bound.py of
    ``(1 - K h)^k E_0``, which its norm's deviation then is too."""
    devs = []
    for h in (0.02, 0.01):
        res, bound = euler_run_with_bound(RunConfig(gain=0.764, duration=10.0, integrator="euler", dt=h))
        cfg = res.config
        E_vec = res.tips - np.array(cfg.target)
        q = (1.0 - cfg.gain * h) ** np.arange(len(E_vec))
        assert np.all(np.linalg.norm(E_vec - q[:, None] * E_vec[0], axis=1) <= bound)
        dev = theory.discrete_rate_deviation(theory.error_norms(res), cfg.gain, h)
        assert dev <= bound.max() / np.linalg.norm(E_vec[0])
        devs.append(dev)
    _assert_order(*devs, 1)


def test_euler_figures_of_the_design() -> None:
    """docs/design.md ("What the paper proves"): over 200 ticks of the bent 5-segment start |E_k| departs from
    ``|E0| (1 - K dt)^k`` by at most 0.010 %, and by 0.0054 % over the same 2 s at dt = 0.005 (each bound here
    to its last printed digit); from ``|E0| e^{-Kt}`` it departs by 0.59 %, of which ``(1 - K dt)^k``'s own is
    0.585 % (a closed form: ``(1 - K dt)^200 e^{2K} - 1``, checked here as the design prints it)."""
    K, T = 0.764, 2.0
    rel = {}
    for h, claim in ((0.01, 0.0105e-2), (0.005, 0.00545e-2)):
        res = theory.run(RunConfig(gain=K, duration=T, integrator="euler", dt=h))
        E = theory.error_norms(res)
        k = np.arange(len(E))
        rel[h] = float(np.abs(E / (E[0] * (1.0 - K * h) ** k) - 1.0).max())
        assert rel[h] < claim, (h, rel[h])
        if h == 0.01:
            assert len(E) == 201
            own = (1.0 - K * h) ** 200 * math.exp(K * T) - 1.0  # the discrete rate against the exponential
            assert 0.5845e-2 <= -own < 0.5855e-2, own
            departure = E[-1] / (E[0] * math.exp(-K * T)) - 1.0
            assert 0.585e-2 <= -departure < 0.595e-2, departure
    _assert_order(rel[0.01], rel[0.005], 1)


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
    euler = (1.0 - lam2 * h) ** cfg.ticks * math.exp(lam2 * T)
    assert abs(left / exact - euler) < lam2 * h
    # the closed form within its slow-mode bound (e^{-lambda_2 T} of the start's spread, and the tip's forcing)
    _columns, whole = _consensus_bound(res.p_global[0], pd, cfg.gain, [T])
    assert exact <= whole[0]
    # the frames stay rotations (each step's product and exponential round to a few ulps, at most linearly), so
    # |p_i| = |R_i p_i| to that: every prismatic length reaches |p_d| / N as the chords do, within the bound
    frames = np.abs(np.einsum("nji,njk->nik", res.R_final, res.R_final) - np.eye(3)).max()
    assert frames <= 4 * EPS * cfg.ticks
    lengths = np.linalg.norm(res.p_final, axis=1)
    assert np.all(np.abs(lengths - np.linalg.norm(res.p_global[-1], axis=1)) <= (3 * frames + 4 * EPS) * lengths)
    assert np.abs(lengths - np.linalg.norm(pd) / 5).max() <= whole[0] * (euler + lam2 * h) + 8 * EPS * lengths.max()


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


# ---------------------------------------------------------------- the measures themselves, on series of known deviation


def test_exponential_deviation_is_the_largest_relative_departure_above_the_window() -> None:
    """``|E_k| = |E0| e^{-K k h} (1 + d_k)`` with a known ``d_k`` (1e-3 sin k over the first 1000 ticks), down to a
    round-off floor of 1e-11 |E0|: the measure is ``max |d_k|`` over the samples above ``EXP_WINDOW |E0|``, whose
    number is the ticks with ``e^{-K k h} > EXP_WINDOW``, ``floor(log(1 / EXP_WINDOW) / (K h)) + 1``; the floor
    below the window (far from the exponential) is not counted."""
    K, h, e0 = 0.764, 0.01, 4.0
    k = np.arange(4000)
    d = np.where(k < 1000, 1e-3 * np.sin(k), 0.0)
    E = np.maximum(e0 * np.exp(-K * h * k) * (1.0 + d), 1e-11 * e0)
    dev, samples = theory.exponential_deviation(E, K, h)
    assert samples == math.floor(math.log(1.0 / theory.EXP_WINDOW) / (K * h)) + 1
    assert dev == pytest.approx(float(np.abs(d).max()), rel=1e-9)


def test_discrete_rate_deviation_is_the_largest_departure_from_the_euler_rate_over_e0() -> None:
    """``|E_k| = |E0| ((1 - K h)^k + c_k)`` with a known ``c_k``: the measure is ``max |c_k|``, relative to |E0|."""
    K, h, e0 = 0.764, 0.01, 4.0
    k = np.arange(1000)
    c = 2e-4 * np.sin(0.37 * k) * np.exp(-0.001 * k)
    dev = theory.discrete_rate_deviation(e0 * ((1.0 - K * h) ** k + c), K, h)
    assert dev == pytest.approx(float(np.abs(c).max()), rel=1e-9)
