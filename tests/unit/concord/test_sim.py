"""The in-process simulation (``concord.sim.vectorised``) and the centralized baseline (``concord.sim.centralized``).

(1) ``simulate`` equals a slow reference loop that runs the leader (eq. 5-9) and the law (eq. 3-4)
    segment by segment and integrates with ``plant.integrators``, bit for bit;
(2) with the component-major fast paths switched off (``COMPONENT_MIN`` out of reach) the simulation runs
    the plain broadcasting code; the fast paths must give the same bits;
(3) the centralized controller gives the same tip velocity ``-K E`` with the minimum-norm joint rates.

Equality is on the bytes of the float64 arrays (so even the sign of a zero counts), not ``allclose``.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from consensus import chord_modes

import plant.integrators
import plant.kinematics
import segment_agent.law
from concord.cli.main import main
from concord.config import RunConfig, make_config
from concord.sim.centralized import centralized_rates, tip_jacobian
from concord.sim.vectorised import simulate
from plant.integrators import step
from plant.kinematics import global_chords, initial_state, matTmul, relative_rotations, tip_position
from segment_agent.law import NeighbourMsg, chain_rates, segment_command
from tip_leader.law import Switcher, leader_term, tip_error

Array = np.ndarray
EPS = np.finfo(float).eps
BIG = plant.kinematics.COMPONENT_MIN  # from here on chains take the component-major path
assert segment_agent.law.COMPONENT_MIN == BIG


def _same(a: Array, b: Array) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


def _rotation(axis_angle: Array) -> Array:
    """Rodrigues, written here independently of plant.kinematics."""
    th = float(np.linalg.norm(axis_angle))
    if th == 0.0:
        return np.eye(3)
    k = axis_angle / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


# ---------------------------------------------------------------- (1) the slow loop


def _law_per_segment(p: Array, rel: Array, term: Array) -> tuple[Array, Array]:
    n = len(p)
    vs, ws = [], []
    for i in range(n):
        prev = NeighbourMsg(p[i - 1].copy(), rel[i - 1].copy()) if i > 0 else None
        nxt = NeighbourMsg(p[i + 1].copy(), rel[i + 1].copy()) if i + 1 < n else None
        v, w = segment_command(p[i].copy(), rel[i].copy(), prev, nxt, term if i == n - 1 else None)
        vs.append(v)
        ws.append(w)
    return np.array(vs), np.array(ws)


def _reference_run(n: int, waypoints: Array, gain: float, gamma: float, dt: float, ticks: int,
                   integrator: str) -> tuple[Array, Array, Array]:
    """The slow loop: leader (eq. 5-9), law per segment (eq. 3-4), plant per segment (Euler) or per chain (RK4)."""
    p, R = initial_state(n, 1.0, 0.3)
    switcher = Switcher(waypoints, gamma)
    tips = np.empty((ticks + 1, 3))

    def rates(pp: Array, RR: Array, stage: int) -> tuple[Array, Array]:
        tip = tip_position(pp, RR)
        if stage == 0:
            switcher.update(tip)
        term = leader_term(RR[-1], tip_error(tip, switcher.target), gain)
        rel = np.array([RR[0]] + [matTmul(RR[i - 1].copy(), RR[i].copy()) for i in range(1, n)])
        return _law_per_segment(pp, rel, term)

    for k in range(ticks + 1):
        tips[k] = tip_position(p, R)
        if k == ticks:
            break
        if integrator == "euler":
            v, w = rates(p, R, 0)
            rows = [step("euler", p[i].copy(), R[i].copy(), dt, lambda *_, vi=v[i], wi=w[i]: (vi, wi))
                    for i in range(n)]
            p = np.array([r[0] for r in rows])
            R = np.array([r[1] for r in rows])
        else:
            p, R = step("rk4", p, R, dt, rates)
    return tips, p, R


@pytest.mark.parametrize(
    ("n", "integrator", "waypoints", "ticks"),
    [
        (5, "euler", [[-1.5, 3.5, 0.0]], 150),  # the paper's planar regulation case
        (7, "euler", [[-2.0, 3.0, 1.5], [-1.0, 4.0, 1.0], [0.0, 4.0, 2.0]], 150),  # 3D, switching waypoints
        (BIG + 3, "euler", [[10.0, 30.0, 5.0], [12.0, 28.0, 6.0]], 20),
        (7, "rk4", [[-2.0, 3.0, 1.5], [-1.0, 4.0, 1.0]], 100),
        (BIG, "rk4", [[10.0, 20.0, 5.0]], 10),
    ],
)
def test_sim_equals_reference_loop(n: int, integrator: str, waypoints: list[list[float]], ticks: int) -> None:
    wp = np.array(waypoints, dtype=float)
    cfg = make_config(None, {"segments": n, "gain": 4.0, "gamma": 0.2, "dt": 0.01, "duration": ticks * 0.01,
                             "integrator": integrator, "target": waypoints[0], "shape": "free"})  # the paper's law
    res = simulate(cfg, wp, record_chords=False, snapshots=2)
    tips, p, R = _reference_run(n, wp, cfg.gain, cfg.gamma, cfg.dt, ticks, integrator)
    assert _same(res.tips, tips)
    assert _same(res.p_final, p)
    assert _same(res.R_final, R)


@pytest.mark.parametrize(("n", "integrator"), [(BIG, "euler"), (3 * BIG + 5, "euler"), (BIG + 1, "rk4")])
def test_fast_paths_equal_plain_formulas(n: int, integrator: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The whole simulation with and without the component-major paths: the same bits."""
    wp = np.array([[0.3 * n, 0.5 * n, 0.2 * n], [0.3 * n, 0.4 * n, 0.3 * n]])
    cfg = make_config(None, {"segments": n, "gain": 2.0, "gamma": 0.5, "dt": 0.01, "duration": 0.3,
                             "integrator": integrator, "target": wp[0].tolist()})
    fast = simulate(cfg, wp, record_chords=True, snapshots=2)
    for module in (plant.kinematics, plant.integrators, segment_agent.law):
        monkeypatch.setattr(module, "COMPONENT_MIN", 10**18)
    plain = simulate(cfg, wp, record_chords=True, snapshots=2)
    assert _same(fast.tips, plain.tips)
    assert _same(fast.p_global, plain.p_global)
    assert _same(fast.p_final, plain.p_final)
    assert _same(fast.R_final, plain.R_final)


# ---------------------------------------------------------------- (3) the centralized baseline


def _jacobian(p: Array, R: Array) -> Array:
    """Tip Jacobian from the chord-rate fact d(R_i p_i)/dt = R_i (v_i + omega_i x p_i)."""
    cols = []
    for i in range(len(p)):
        px = np.array([[0, -p[i, 2], p[i, 1]], [p[i, 2], 0, -p[i, 0]], [-p[i, 1], p[i, 0], 0]])
        cols.append(np.hstack((R[i], -R[i] @ px)))
    return np.hstack(cols)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_centralized_is_the_minimum_norm_solution(seed: int) -> None:
    """Both controllers give Edot = -K E; the centralized rates are the shortest that do (orthogonal to J's null
    space), so |q_cons|^2 = |q_cent|^2 + |q_cons - q_cent|^2 (Pythagoras)."""
    cfg = RunConfig()
    p, R = initial_state(cfg.segments, cfg.segment_length, cfg.init_bend)
    if seed:  # also away from the start: a random perturbed state
        rng = np.random.default_rng(seed)
        p = p + 0.2 * rng.normal(size=p.shape)
        R = np.stack([Ri @ _rotation(0.3 * rng.normal(size=3)) for Ri in R])
    E = tip_position(p, R) - np.array(cfg.target)
    K = cfg.gain
    v_c, w_c = chain_rates(p, relative_rotations(R), leader_term(R[-1], E, K))
    v_z, w_z = centralized_rates(p, R, E, K)
    q_cons = np.concatenate((v_c, w_c), axis=1).ravel()
    q_cent = np.concatenate((v_z, w_z), axis=1).ravel()
    J = _jacobian(p, R)
    np.testing.assert_allclose(tip_jacobian(p, R), J, rtol=0, atol=16 * EPS)
    scale = K * float(np.abs(E).max())
    np.testing.assert_allclose(J @ q_cons, -K * E, rtol=0, atol=1e-13 * scale)  # the same Edot = -K E
    np.testing.assert_allclose(J @ q_cent, -K * E, rtol=0, atol=1e-13 * scale)
    n_cons, n_cent = np.linalg.norm(q_cons), np.linalg.norm(q_cent)
    assert n_cent < n_cons
    # pinv's q_cent lies in J's row space to the SVD's round-off: the cross term is a few ulps of |q|^2
    assert abs(n_cons**2 - n_cent**2 - np.linalg.norm(q_cons - q_cent) ** 2) < 1e-12 * n_cons**2


def _sim_json(capsys: pytest.CaptureFixture, *argv: str) -> dict:
    main(["sim", *argv, "--json"])
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_centralized_and_consensus_reach_the_target_with_different_shapes(capsys: pytest.CaptureFixture) -> None:
    """``concord sim`` (in process), both controllers: eq. 21's tip reaches p_d; only consensus gives p_d / N.

    Eq. 24 under Euler: ``|E_k| = |E0| (1 - K dt)^k`` (1e-6 cm here) up to the Lie-Euler step's O(dt) terms, so
    each controller's departure ``d(dt) = |E_k| / (|E0| (1 - K dt)^k) - 1`` halves with dt (an observed order
    within 1/2 of 1; a wrong K adds ``-(dK) T``, which does not shrink: 1.5 % for a gain 0.1 % off), and d(dt),
    the tolerance, is what the pair measures, ``|d(dt) - d(dt/2)| / (1 - 2^{-1/2})``: each controller its own
    (consensus about 1.6 %, centralized 5e-5, the step of its frames' turn)."""
    args = ("--segments", "5", "--gain", "0.764", "--duration", "20", "--target", "-1.5", "3.5", "0")
    runs = {ctrl: {dt: _sim_json(capsys, *args, "--controller", ctrl, "--dt", f"{dt:g}") for dt in (0.01, 0.005)}
            for ctrl in ("consensus", "centralized")}
    cons, cent = runs["consensus"][0.01], runs["centralized"][0.01]
    pd = np.array([-1.5, 3.5, 0.0])
    for ctrl, by_dt in runs.items():
        d = {dt: s["final_error"] / (s["initial_error"] * (1 - 0.764 * dt) ** round(20.0 / dt)) - 1.0
             for dt, s in by_dt.items()}
        assert d[0.01] / d[0.005] > 0 and abs(math.log2(d[0.01] / d[0.005]) - 1.0) < 0.5, (ctrl, d)
        tol = abs(d[0.01] - d[0.005]) / (1.0 - 2.0**-0.5)
        s = by_dt[0.01]
        assert s["converged"] and s["final_error"] == pytest.approx(s["initial_error"] * (1 - 0.764 * 0.01) ** 2000,
                                                                    rel=tol), (ctrl, d)
    for s in (cons, cent):
        assert s["final_error"] == pytest.approx(np.linalg.norm(np.subtract(s["final_tip"], pd)), rel=4 * EPS)
        gp = np.array(s["final_p_global"])
        np.testing.assert_allclose(gp.sum(axis=0), s["final_tip"], rtol=0, atol=1e-12)  # eq. 21
    gp_cons, gp_cent = np.array(cons["final_p_global"]), np.array(cent["final_p_global"])
    # consensus: the closed-loop chords (tests/support/consensus.py) are left with the slow mode lambda_2, which
    # Euler decays by (1 - lambda_2 dt)^k instead of e^{-lambda_2 t} (the rest of its error is O(dt) smaller)
    modes = chord_modes(global_chords(*initial_state(5, 1.0, 0.3)), pd, 0.764)
    lam2, ticks = modes.rates[0], 2000
    exact = np.linalg.norm(modes.chords([20.0])[0] - pd / 5, axis=1).max()
    euler = (1.0 - lam2 * 0.01) ** ticks * math.exp(lam2 * 20.0)
    assert abs(np.linalg.norm(gp_cons - pd / 5, axis=1).max() / exact - euler) < lam2 * 0.01
    assert np.linalg.norm(gp_cent - pd / 5, axis=1).max() > 100 * exact  # the centralized shape is another
    assert np.ptp(cent["final_lengths"]) > 0.1 and cent["controller"] == "centralized"
