"""What the paper proves (DESIGN section 1), checked against the closed forms on the real code.

1. eq. 4 closed-form pseudo-inverse, and Gpdot_i = R_i u_i;  2. |E(t)| = |E0| e^{-Kt} (eq. 24, 26);
3. Gp_i -> p_d / N (eq. 33);  4. lambda_2 of the path Laplacian sets the consensus rate;
5. dwell time T_l = -(1/K) log(gamma / |E_l|) (eq. 37);  6. the ASU tracking figure;
7. a 3D target;  8. the centralized minimum-norm baseline.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from concord.analysis import theory
from concord.sim.centralized import centralized_rates
from concord.config import RunConfig
from concord.analysis.metrics import point_to_polyline, replay_switching
from concord.sim.vectorised import SimResult
from plant.kinematics import initial_state, relative_rotations, tip_position
from segment_agent.law import chain_rates, g_matrix, pinv_matrix, pinv_rates
from tip_leader.law import leader_term
from tip_leader.trajectories import asu

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
LAMBDA2_N5 = 2.0 - 2.0 * math.cos(math.pi / 5)  # 0.381966...


def _cli() -> list[str]:
    script = Path(sys.executable).with_name("concord")
    return [str(script)] if script.exists() else [sys.executable, "-m", "concord"]


def _run_cli(*args: str, timeout: float = 120.0) -> tuple[int, dict]:
    proc = subprocess.run([*_cli(), *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert lines, proc.stderr
    return proc.returncode, json.loads(lines[-1])


_scenario, _run = theory.scenario, theory.run


def _error_norms(res: SimResult, target: np.ndarray) -> np.ndarray:
    return np.linalg.norm(res.tips - target, axis=1)


def _assert_exponential(E: np.ndarray, gain: float, dt: float, rel: float) -> int:
    """|E_k| = |E_0| e^{-K k dt} to relative ``rel`` while |E| > 1e-8 |E_0|; returns the samples checked."""
    assert theory.EXP_WINDOW == 1e-8
    assert (E[: int(1.0 / dt)] > theory.EXP_WINDOW * E[0]).all()  # at least the first second is meaningful
    worst, checked = theory.exponential_deviation(E, gain, dt)
    assert worst < rel, worst
    return checked


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues, written here independently of plant.kinematics."""
    th = float(np.linalg.norm(axis_angle))
    if th == 0.0:
        return np.eye(3)
    k = axis_angle / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


# ---------------------------------------------------------------- shared runs


@pytest.fixture(scope="module")
def fast_rk4() -> SimResult:
    """The K = 0.764 paper scenario, integrated with RK4."""
    return _run(_scenario("paper_regulation_k0.764.toml", integrator="rk4"))


@pytest.fixture(scope="module")
def target_3d_rk4() -> SimResult:
    return _run(_scenario("paper_regulation_k0.764.toml", integrator="rk4", target=[2.0, 2.0, 2.0]))


# ---------------------------------------------------------------- 1. eq. 4 closed form


coord = st.floats(min_value=-500.0, max_value=500.0, allow_nan=False, allow_infinity=False)
small = st.floats(min_value=-1e-3, max_value=1e-3, allow_nan=False, allow_infinity=False)
vec = st.one_of(st.tuples(coord, coord, coord), st.tuples(coord, coord, st.just(0.0)), st.tuples(small, small, small))
uvec = st.tuples(*(st.floats(min_value=-10.0, max_value=10.0, allow_nan=False),) * 3)
rotvec = st.tuples(*(st.floats(min_value=-4.0, max_value=4.0, allow_nan=False),) * 3)


@settings(max_examples=300, deadline=None)
@given(p=vec, u=uvec, w=rotvec)
def test_1_closed_form_pseudo_inverse_and_chord_rate(p: tuple, u: tuple, w: tuple) -> None:
    p = np.array(p)
    u = np.array(u)
    G = g_matrix(p)
    np.testing.assert_array_equal(G, np.hstack((np.eye(3), -np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]],
                                                                         [-p[1], p[0], 0]]))))
    Gp = np.linalg.pinv(G)
    np.testing.assert_allclose(pinv_matrix(p), Gp, rtol=0, atol=1e-12)
    v, omega = pinv_rates(p, u)
    scale = max(1.0, float(np.abs(u).max()))
    np.testing.assert_allclose(np.concatenate((v, omega)), Gp @ u, rtol=0, atol=1e-12 * scale)
    # Gpdot_i = d/dt (R p) = Rdot p + R pdot = R (omega x p + v) = R u, because G G^+ = I
    R = _rotation(np.array(w))
    np.testing.assert_allclose(R @ (v + np.cross(omega, p)), R @ u, rtol=0, atol=1e-12 * scale)


def test_1_chord_rate_by_finite_difference() -> None:
    """The same fact through the plant's own update: (R exp(hat(omega) h)(p + v h) - R p) / h -> R u."""
    from plant.kinematics import exp_so3

    rng = np.random.default_rng(11)
    for _ in range(20):
        p = rng.normal(size=3) * 2
        u = rng.normal(size=3)
        R = _rotation(rng.normal(size=3))
        v, omega = pinv_rates(p, u)
        h = 1e-6
        fd = (R @ exp_so3(omega * h) @ (p + v * h) - R @ p) / h
        np.testing.assert_allclose(fd, R @ u, rtol=0, atol=1e-5 * (1 + np.linalg.norm(u)))


# ---------------------------------------------------------------- 2. tip error law


def test_2_tip_error_is_exponential_rk4_fast_gain(fast_rk4: SimResult) -> None:
    cfg = fast_rk4.config
    assert cfg.gain == 0.764 and cfg.segments == 5 and cfg.dt == 0.01
    n = _assert_exponential(_error_norms(fast_rk4, np.array(cfg.target)), cfg.gain, cfg.dt, 1e-6)
    assert n * cfg.dt > 20.0  # e^{-0.764 t} > 1e-8 until t = 24 s


def test_2_tip_error_is_exponential_rk4_slow_gain() -> None:
    cfg = _scenario("paper_regulation_k0.0382.toml", integrator="rk4", duration=40.0)
    assert cfg.gain == 0.0382 and cfg.segments == 5 and cfg.dt == 0.01
    res = _run(cfg)
    n = _assert_exponential(_error_norms(res, np.array(cfg.target)), cfg.gain, cfg.dt, 1e-6)
    assert n == cfg.ticks + 1  # the whole run is checked


@pytest.mark.parametrize("gain", [0.764, 0.0382])
def test_2_tip_error_euler_is_first_order_in_dt(gain: float) -> None:
    """Euler: |E_k| = |E_0| (1 - K dt)^k up to O(dt): deviation / |E0| < 0.01 dt, and it halves with dt."""
    devs = []
    for dt in (0.01, 0.005):
        cfg = RunConfig(gain=gain, dt=dt, duration=10.0, integrator="euler")
        res = _run(cfg)
        dev = theory.discrete_rate_deviation(_error_norms(res, np.array(cfg.target)), gain, dt)
        assert dev < 0.01 * dt, (dt, dev)
        devs.append(dev)
    assert 1.7 <= devs[0] / devs[1] <= 2.3, devs


# ---------------------------------------------------------------- 3. consensus (eq. 33)


def _assert_consensus(res: SimResult) -> None:
    cfg = res.config
    pd = np.array(cfg.target)
    n = cfg.segments
    final = res.p_global[-1]
    assert np.linalg.norm(final - pd / n, axis=1).max() < 1e-6
    lengths = np.linalg.norm(res.p_final, axis=1)  # prismatic lengths |p_i| = |Gp_i|
    assert lengths.max() - lengths.min() < 1e-6
    assert abs(lengths.mean() - np.linalg.norm(pd) / n) < 1e-6
    # the start is far from consensus, so this is a real convergence
    assert np.linalg.norm(res.p_global[0] - pd / n, axis=1).max() > 0.1


def test_3_every_chord_reaches_pd_over_n_paper_scenario() -> None:
    cfg = _scenario("paper_regulation_k0.764.toml")  # as shipped: Euler, dt 0.01, 50 s
    assert cfg.gain == 0.764 and cfg.segments == 5
    _assert_consensus(_run(cfg))


def test_3_every_chord_reaches_pd_over_n_3d_target(target_3d_rk4: SimResult) -> None:
    _assert_consensus(target_3d_rk4)


# ---------------------------------------------------------------- 4. lambda_2


def test_4_lambda2_closed_form_and_measured_rate(fast_rk4: SimResult) -> None:
    n = 5
    lap = 2.0 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    lap[0, 0] = lap[-1, -1] = 1.0
    eig = np.linalg.eigvalsh(lap)
    np.testing.assert_allclose(eig, [2.0 - 2.0 * math.cos(k * math.pi / n) for k in range(n)], atol=1e-12)
    assert abs(eig[1] - LAMBDA2_N5) < 1e-12 and theory.path_laplacian_lambda2(n) == LAMBDA2_N5
    assert abs(LAMBDA2_N5 - 0.382) < 1e-3

    cfg = fast_rk4.config
    dev = np.linalg.norm(fast_rk4.p_global - np.array(cfg.target) / n, axis=2).max(axis=1)
    low, high = theory.CONSENSUS_WINDOW
    assert np.all(np.diff(np.nonzero((dev < high) & (dev > low))[0]) == 1)  # one contiguous late-time window
    rate, samples = theory.consensus_rate(fast_rk4)
    assert samples > 1000  # a long window, well resolved
    assert abs(rate - LAMBDA2_N5) < 0.01 * LAMBDA2_N5, rate


# ---------------------------------------------------------------- 5. dwell time (eq. 37)


def test_5_dwell_time_per_waypoint() -> None:
    waypoints, cfg = theory.DWELL_WAYPOINTS, theory.DWELL_CONFIG
    res = _run(cfg, waypoints)
    dwells = theory.dwell_times(res, waypoints)
    assert len(replay_switching(res.tips, waypoints, cfg.gamma).arrivals) == len(waypoints)  # every one reached
    assert len(dwells) == len(waypoints) - 1
    for j, d in enumerate(dwells):
        e_l, measured, predicted = d["error_at_switch"], d["measured"], d["predicted"]
        assert e_l > 1.0  # "a few cm apart": a dwell of several seconds
        assert abs(predicted - math.log(e_l / cfg.gamma) / cfg.gain) < 1e-12
        assert abs(measured - predicted) <= cfg.dt + 1e-9, (j, measured, predicted)
        assert measured >= predicted - 1e-6  # never arrives before the law allows


# ---------------------------------------------------------------- 6. ASU


def test_6_asu_tracking_via_cli(tmp_path: Path) -> None:
    rc, s = _run_cli("sim", str(SCENARIOS / "paper_asu.toml"), "--json", "--out", str(tmp_path))
    assert rc == 0
    assert s["segments"] == 15 and s["gain"] == 0.25
    gamma = 0.01
    expected = asu(15.0, 1.0)
    assert s["waypoints"] == len(expected)
    assert s["waypoints_reached"] == s["waypoints"]
    assert s["rmse"] is not None
    assert s["rmse_pct_length"] <= 0.16
    assert abs(s["rmse_pct_length"] - 100.0 * s["rmse"] / 15.0) < 1e-12
    assert s["rmse"] <= gamma  # geometric bound
    np.testing.assert_allclose(s["final_target"], expected[-1], atol=1e-12)  # the last waypoint
    assert abs(np.linalg.norm(np.subtract(s["final_tip"], s["final_target"])) - s["final_error"]) < 1e-12

    z = np.load(tmp_path / "series.npz")
    tips, wps = z["tips"], z["waypoints"]
    np.testing.assert_allclose(wps, expected, atol=1e-12)
    hist = replay_switching(tips, wps, gamma)
    assert hist.arrivals == s["arrival_ticks"]
    dt, gain = float(z["dt"]), float(z["gain"])
    for j in range(1, len(wps)):
        k0, k1 = hist.arrivals[j - 1], hist.arrivals[j]
        q = tips[k0]
        assert np.linalg.norm(q - wps[j - 1]) < gamma  # the segment starts within gamma of the previous one
        e_l = np.linalg.norm(wps[j] - q)
        u = (wps[j] - q) / e_l
        off = tips[k0 : k1 + 1] - q
        perp = np.linalg.norm(off - np.outer(off @ u, u), axis=1)
        # Euler (the scenario's integrator) bends the straight line by at most one step's contraction
        assert perp.max() <= gain * dt * e_l, (j, perp.max())
    d = point_to_polyline(tips[hist.arrivals[0] : hist.arrivals[-1] + 1], wps)
    assert float(np.sqrt(np.mean(d * d))) == pytest.approx(s["rmse"], rel=1e-12)


def test_6_asu_straight_line_closed_form_rk4() -> None:
    """Between switches the tip is wp_l + (q - wp_l) e^{-K (t - t_switch)}: a straight line, exactly."""
    cfg = _scenario("paper_asu.toml", integrator="rk4", duration=80.0)
    wps = cfg.waypoints()
    res = _run(cfg, wps)
    hist = replay_switching(res.tips, wps, cfg.gamma)
    assert len(hist.arrivals) >= 4
    for j in range(1, len(hist.arrivals)):
        k0, k1 = hist.arrivals[j - 1], hist.arrivals[j]
        q = res.tips[k0]
        e0 = q - wps[j]
        t = (np.arange(k0, k1 + 1) - k0) * cfg.dt
        model = wps[j] + np.outer(np.exp(-cfg.gain * t), e0)
        err = np.linalg.norm(res.tips[k0 : k1 + 1] - model, axis=1)
        assert err.max() <= 1e-6 * np.linalg.norm(e0), (j, err.max())


# ---------------------------------------------------------------- 7. 3D


def test_7_3d_target_converges_exponentially_out_of_plane(target_3d_rk4: SimResult) -> None:
    cfg = target_3d_rk4.config
    pd = np.array([2.0, 2.0, 2.0])
    np.testing.assert_array_equal(cfg.target, pd)
    E = _error_norms(target_3d_rk4, pd)
    _assert_exponential(E, cfg.gain, cfg.dt, 1e-6)
    assert E[-1] < 1e-9
    # out of plane: the start is planar (z = 0, frames about z), the end is not
    assert np.all(target_3d_rk4.p_global[0][:, 2] == 0.0)
    final = target_3d_rk4.p_global[-1]
    np.testing.assert_allclose(final[:, 2], pd[2] / cfg.segments, atol=1e-6)
    R = target_3d_rk4.R_final
    tilt = np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1)))  # angle of each frame's z axis from global z
    assert tilt.max() > 1.0, tilt
    assert np.abs(R[:, :2, 2]).max() > 1e-2


# ---------------------------------------------------------------- 8. centralized baseline


def _jacobian(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Tip Jacobian from the chord-rate fact d(R_i p_i)/dt = R_i (v_i + omega_i x p_i)."""
    cols = []
    for i in range(len(p)):
        px = np.array([[0, -p[i, 2], p[i, 1]], [p[i, 2], 0, -p[i, 0]], [-p[i, 1], p[i, 0], 0]])
        cols.append(np.hstack((R[i], -R[i] @ px)))
    return np.hstack(cols)


def test_8_centralized_exponential_law_in_process() -> None:
    cfg = _scenario("paper_regulation_k0.764.toml", integrator="rk4", duration=25.0, controller="centralized")
    res = _run(cfg)
    _assert_exponential(_error_norms(res, np.array(cfg.target)), cfg.gain, cfg.dt, 1e-6)


def test_8_centralized_vs_consensus_final_shape_via_cli() -> None:
    scen = str(SCENARIOS / "paper_regulation_k0.764.toml")
    rc_c, cons = _run_cli("sim", scen, "--json")
    rc_z, cent = _run_cli("sim", scen, "--json", "--controller", "centralized")
    assert rc_c == 0 and rc_z == 0
    assert cons["converged"] and cent["converged"]
    pd = np.array([-1.5, 3.5, 0.0])
    for s in (cons, cent):
        gp = np.array(s["final_p_global"])
        assert np.linalg.norm(gp.sum(axis=0) - pd) < 1e-9  # same target reached (eq. 21)
        assert s["final_error"] < 1e-9
    gp_cons = np.array(cons["final_p_global"])
    gp_cent = np.array(cent["final_p_global"])
    assert np.linalg.norm(gp_cons - pd / 5, axis=1).max() < 1e-6  # equal chords p_d / N
    assert np.linalg.norm(gp_cent - pd / 5, axis=1).max() > 0.1  # the centralized shape is different
    lengths = np.array(cent["final_lengths"])
    assert lengths.max() - lengths.min() > 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_8_centralized_is_the_minimum_norm_solution(seed: int) -> None:
    cfg = RunConfig()
    p, R = initial_state(cfg.segments, cfg.segment_length, cfg.init_bend)
    if seed:  # also away from the start: a random perturbed state
        rng = np.random.default_rng(seed)
        p = p + 0.2 * rng.normal(size=p.shape)
        R = np.stack([Ri @ _rotation(0.3 * rng.normal(size=3)) for Ri in R])
    target = np.array(cfg.target)
    E = tip_position(p, R) - target
    K = cfg.gain
    v_c, w_c = chain_rates(p, relative_rotations(R), leader_term(R[-1], E, K))
    v_z, w_z = centralized_rates(p, R, E, K)
    q_cons = np.concatenate((v_c, w_c), axis=1).ravel()
    q_cent = np.concatenate((v_z, w_z), axis=1).ravel()
    J = _jacobian(p, R)
    np.testing.assert_allclose(J @ q_cons, -K * E, atol=1e-12)  # the same Edot = -K E
    np.testing.assert_allclose(J @ q_cent, -K * E, atol=1e-12)
    n_cons, n_cent = np.linalg.norm(q_cons), np.linalg.norm(q_cent)
    assert n_cent < n_cons
    # minimum norm <=> q_cent is orthogonal to the null space of J: |q_cons|^2 = |q_cent|^2 + |q_cons - q_cent|^2
    assert abs(n_cons**2 - n_cent**2 - np.linalg.norm(q_cons - q_cent) ** 2) < 1e-10 * n_cons**2


def test_the_readme_theory_figures_command_prints_what_these_tests_check() -> None:
    """``python -m concord.analysis.theory --json`` (the README's command for these rows) reports the same bounds."""
    proc = subprocess.run([sys.executable, "-m", "concord.analysis.theory", "--json"], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    f = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(proc.stdout.strip().splitlines()) == 5  # four lines of figures, then the JSON
    assert set(f["exponential_max_rel_deviation_rk4"]) == {"K=0.764", "K=0.0382", "3D target (2,2,2)"}
    assert max(f["exponential_max_rel_deviation_rk4"].values()) < 1e-6
    assert all(dev < 0.01 * float(k.removeprefix("dt="))
               for k, dev in f["euler_discrete_rate_deviation_k0.764"].items())
    assert abs(f["consensus_rate_k0.764"] - LAMBDA2_N5) < 0.01 * LAMBDA2_N5
    assert len(f["dwell_times_s"]) == 3
    assert all(abs(d["measured"] - d["predicted"]) <= 0.01 + 1e-9 for d in f["dwell_times_s"])
