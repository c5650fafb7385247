"""The robot model (DESIGN section 1) against its closed forms: eq. 1, the PCC start, frames, arcs, integrators."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from concord.config import RunConfig
from concord.sim.vectorised import simulate
from plant.integrators import step
from plant.kinematics import (
    arc_points,
    arc_to_chord,
    chord_to_arc,
    exp_so3,
    initial_state,
    junction_angles,
    relative_rotations,
    rotations_from_relative,
    tip_position,
)

RNG_SEED = 20240601


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Haar-ish random rotations from QR, det fixed to +1 (independent of the code under test)."""
    out = np.empty((n, 3, 3))
    for k in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r))
        if np.linalg.det(q) < 0:
            q[:, 0] = -q[:, 0]
        out[k] = q
    return out


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _expm_series(a: np.ndarray, terms: int = 60) -> np.ndarray:
    """Matrix exponential as its Taylor series sum_k A^k / k!, with scaling and squaring for |A| > 1/2."""
    norm = float(np.abs(a).sum(axis=1).max())
    squarings = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    b = a / (2.0**squarings)
    out = np.eye(3)
    term = np.eye(3)
    for k in range(1, terms):
        term = term @ b / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def _rotz(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _chord_closed_form(L: float, a: float) -> np.ndarray:
    """Eq. 1, written without cancellation: L [sin a / a, 2 sin^2(a/2) / a, 0] (limit [L, 0, 0] at a = 0)."""
    if a == 0.0:
        return np.array([L, 0.0, 0.0])
    return np.array([L * math.sin(a) / a, L * 2.0 * math.sin(a / 2.0) ** 2 / a, 0.0])


# ---------------------------------------------------------------- eq. 1


BENDS = [0.0, 1e-9, -1e-9, 3e-7, 0.3, -0.3, 1.0, -2.5, 3.0, 6.0, -6.0]


@pytest.mark.parametrize("a", BENDS)
def test_eq1_round_trip_arc_chord_arc(a: float) -> None:
    rng = np.random.default_rng(RNG_SEED)
    for L in np.concatenate(([1.0], rng.uniform(0.01, 50.0, size=5))):
        p = arc_to_chord(L, a)
        assert np.all(np.isfinite(p))
        np.testing.assert_allclose(p, _chord_closed_form(L, a), rtol=1e-12, atol=1e-15 * L)
        L_back, a_back = chord_to_arc(p)
        assert abs(float(L_back) - L) <= 1e-12 * L
        assert abs(float(a_back) - a) <= 1e-12 * max(abs(a), 1e-300) + 1e-300


def test_eq1_round_trip_random_batch() -> None:
    """Random (L, a) with |a| < 2 pi - 0.3, both signs, batched: chord_to_arc inverts arc_to_chord."""
    rng = np.random.default_rng(RNG_SEED + 1)
    L = rng.uniform(0.01, 100.0, size=500)
    a = rng.uniform(-2 * math.pi + 0.3, 2 * math.pi - 0.3, size=500)
    p = arc_to_chord(L, a)
    assert p.shape == (500, 3)
    assert np.all(p[:, 2] == 0.0)
    L_back, a_back = chord_to_arc(p)
    np.testing.assert_allclose(L_back, L, rtol=1e-12)
    np.testing.assert_allclose(a_back, a, rtol=1e-11, atol=1e-14)


def test_eq1_round_trip_chord_arc_chord() -> None:
    """The other way: any planar chord (angle away from +-pi) maps to an arc whose chord is itself."""
    rng = np.random.default_rng(RNG_SEED + 2)
    r = rng.uniform(1e-3, 20.0, size=400)
    phi = rng.uniform(-math.pi + 0.15, math.pi - 0.15, size=400)
    phi[:4] = [0.0, 1e-10, -1e-10, 1e-7]
    p = np.stack((r * np.cos(phi), r * np.sin(phi), np.zeros_like(r)), axis=1)
    L, a = chord_to_arc(p)
    np.testing.assert_allclose(a, 2.0 * phi, rtol=1e-12, atol=1e-15)
    assert np.all(L >= r * (1 - 1e-15))  # an arc is never shorter than its chord
    np.testing.assert_allclose(arc_to_chord(L, a), p, rtol=1e-12, atol=1e-12 * r.max())


@pytest.mark.parametrize("a", [2e-6, -2e-6, 1e-5, 1e-4, 1e-3])
def test_eq1_small_bends_just_above_the_series_threshold(a: float) -> None:
    """Bends a little above the small-angle switch: eq. 1 must not lose digits to 1 - cos a cancellation."""
    L = 1.0
    p = arc_to_chord(L, a)
    np.testing.assert_allclose(p, _chord_closed_form(L, a), rtol=1e-12, atol=0.0)
    _, a_back = chord_to_arc(p)
    assert abs(float(a_back) - a) <= 1e-11 * abs(a)


def test_eq1_length_tends_to_chord_norm_without_nan() -> None:
    for y in [0.0, 1e-300, 1e-200, 1e-30, 1e-12, 1e-9, 1e-7, -1e-9]:
        p = np.array([2.0, y, 0.0])
        L, a = chord_to_arc(p)
        assert np.isfinite(L) and np.isfinite(a)
        assert abs(float(L) - float(np.linalg.norm(p))) <= 1e-14 * 2.0
        assert abs(float(a) - 2.0 * math.atan2(y, 2.0)) <= 1e-15
    # a sequence a -> 0: L/|p| = (a/2)/sin(a/2) -> 1 monotonically
    ratios = []
    for a in [1.0, 0.1, 1e-2, 1e-4, 1e-6, 1e-8, 0.0]:
        p = _chord_closed_form(1.0, a)
        L, _ = chord_to_arc(p)
        ratios.append(float(L) / float(np.linalg.norm(p)))
    assert np.all(np.isfinite(ratios))
    assert all(r1 >= r2 - 1e-15 for r1, r2 in itertools.pairwise(ratios))
    assert abs(ratios[-1] - 1.0) <= 1e-15
    assert abs(ratios[0] - 0.5 / math.sin(0.5)) <= 1e-14


# ---------------------------------------------------------------- initial shape


START_CASES = [(5, 1.0, 0.3), (15, 1.0, 0.3), (5, 1.0, -0.7), (7, 2.5, 1e-9), (4, 0.5, 0.0), (3, 1.0, 1.2)]


@pytest.mark.parametrize(("n", "L", "a0"), START_CASES)
def test_initial_state_is_pcc_with_theta_steps_a0(n: int, L: float, a0: float) -> None:
    p, R = initial_state(n, L, a0)
    assert p.shape == (n, 3) and R.shape == (n, 3, 3)
    theta = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    assert abs(theta[0]) <= 1e-15
    np.testing.assert_allclose(np.diff(np.unwrap(theta)), a0, rtol=0, atol=1e-12)
    for i in range(n):
        np.testing.assert_allclose(R[i], _rotz(a0 * i), rtol=0, atol=1e-12)
        np.testing.assert_allclose(p[i], _chord_closed_form(L, a0), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(("n", "L", "a0"), START_CASES)
def test_initial_state_is_tangent_continuous(n: int, L: float, a0: float) -> None:
    """Arc i ends with tangent angle theta_i + a0 = theta_{i+1}: every junction angle is zero."""
    p, R = initial_state(n, L, a0)
    ang = junction_angles(p, R)
    assert ang.shape == (n - 1,)
    assert np.all(np.abs(ang) <= 1e-12), ang


@pytest.mark.parametrize(("n", "L", "a0"), START_CASES)
def test_initial_tip_is_one_long_arc(n: int, L: float, a0: float) -> None:
    """N tangent-continuous arcs (L, a0) form one arc of length N L and bend N a0."""
    p, R = initial_state(n, L, a0)
    np.testing.assert_allclose(tip_position(p, R), _chord_closed_form(n * L, n * a0), rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- frames


def test_relative_rotations_round_trip() -> None:
    rng = np.random.default_rng(RNG_SEED + 3)
    R = _random_rotations(rng, 9)
    rel = relative_rotations(R)
    np.testing.assert_allclose(rel[0], R[0], atol=1e-15)
    for i in range(1, 9):
        np.testing.assert_allclose(rel[i], R[i - 1].T @ R[i], atol=1e-14)
    np.testing.assert_allclose(rotations_from_relative(rel), R, atol=1e-13)
    rel2 = _random_rotations(rng, 6)
    np.testing.assert_allclose(relative_rotations(rotations_from_relative(rel2)), rel2, atol=1e-13)


EXP_ANGLES = [0.0, 1e-12, 1e-9, 3e-7, 9.9e-7, 1.01e-6, 1e-5, 1e-3, 0.1, 1.0, 2.0, 3.0, math.pi - 1e-9, 5.0]


@pytest.mark.parametrize("angle", EXP_ANGLES)
def test_exp_so3_matches_series_and_is_a_rotation(angle: float) -> None:
    rng = np.random.default_rng(RNG_SEED + 4)
    for _ in range(4):
        axis = rng.normal(size=3)
        w = axis / np.linalg.norm(axis) * angle
        E = exp_so3(w)
        np.testing.assert_allclose(E.T @ E, np.eye(3), rtol=0, atol=1e-14)
        assert abs(np.linalg.det(E) - 1.0) <= 1e-14
        np.testing.assert_allclose(E, _expm_series(_hat(w)), rtol=0, atol=1e-14)
        # first-order behaviour for tiny angles: exp(hat w) = I + hat(w) + O(|w|^2)
        if angle <= 1e-5:
            np.testing.assert_allclose(E - np.eye(3), _hat(w), rtol=0, atol=angle * angle + 1e-300)


def test_exp_so3_batched() -> None:
    rng = np.random.default_rng(RNG_SEED + 5)
    w = rng.normal(size=(4, 5, 3)) * rng.uniform(0, 3, size=(4, 5, 1))
    w[0, 0] = 0.0
    w[0, 1] = [1e-8, -2e-8, 0.0]
    E = exp_so3(w)
    assert E.shape == (4, 5, 3, 3)
    for idx in np.ndindex(4, 5):
        np.testing.assert_allclose(E[idx], _expm_series(_hat(w[idx])), rtol=0, atol=1e-14)


# ---------------------------------------------------------------- arcs


def _bases_and_ends(p: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gp = np.einsum("nij,nj->ni", R, p)
    ends = np.cumsum(gp, axis=0)
    bases = np.vstack((np.zeros(3), ends[:-1]))
    return bases, ends


def test_arc_points_endpoints_2d() -> None:
    rng = np.random.default_rng(RNG_SEED + 6)
    n = 6
    L = rng.uniform(0.5, 2.0, size=n)
    a = rng.uniform(-3.0, 3.0, size=n)
    a[1] = 0.0
    a[2] = 1e-9
    p = arc_to_chord(L, a)
    R = np.stack([_rotz(t) for t in rng.uniform(-math.pi, math.pi, size=n)])
    pts = arc_points(p, R, samples=17)
    assert pts.shape == (n, 17, 3)
    bases, ends = _bases_and_ends(p, R)
    np.testing.assert_allclose(pts[:, 0], bases, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pts[:, -1], ends, rtol=0, atol=1e-12)
    assert np.all(pts[..., 2] == 0.0)
    # every sample lies at arc-length fraction s on the arc: its chord from the base is eq. 1 with (sL, sa)
    s = np.linspace(0.0, 1.0, 17)
    for i in range(n):
        for k in (4, 8, 12):
            local = _chord_closed_form(L[i] * s[k], a[i] * s[k])
            np.testing.assert_allclose(pts[i, k] - bases[i], R[i] @ local, rtol=0, atol=1e-12)


def test_arc_points_endpoints_3d() -> None:
    rng = np.random.default_rng(RNG_SEED + 7)
    n = 7
    p = rng.normal(size=(n, 3))
    p[:, 0] = np.abs(p[:, 0]) + 0.1
    p[3, 1] = -abs(p[3, 1])  # negative y with out-of-plane z
    p[4, 1] = 0.0  # chord in the x-z plane
    R = _random_rotations(rng, n)
    pts = arc_points(p, R, samples=9)
    bases, ends = _bases_and_ends(p, R)
    np.testing.assert_allclose(pts[:, 0], bases, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pts[:, -1], ends, rtol=0, atol=1e-12)
    # the arc starts tangent to frame x and lies in the plane spanned by frame x and the chord
    for i in range(n):
        normal = np.cross(R[i][:, 0], R[i] @ p[i])
        normal /= np.linalg.norm(normal)
        np.testing.assert_allclose((pts[i] - bases[i]) @ normal, 0.0, atol=1e-12)


# ---------------------------------------------------------------- integrators


def test_rk4_exact_for_constant_body_rates() -> None:
    """p' = v, R' = R hat(omega) with constant (v, omega): p = p0 + v t, R = R0 exp(hat(omega) t)."""
    rng = np.random.default_rng(RNG_SEED + 8)
    n = 4
    p0 = rng.normal(size=(n, 3))
    R0 = _random_rotations(rng, n)
    v = rng.normal(size=(n, 3))
    w = rng.normal(size=(n, 3)) * 1.5
    calls = []

    def rates(p: np.ndarray, R: np.ndarray, stage: int) -> tuple[np.ndarray, np.ndarray]:
        calls.append(stage)
        return v, w

    dt, steps = 0.05, 40
    p, R = p0, R0
    for _ in range(steps):
        p, R = step("rk4", p, R, dt, rates)
    assert calls[:4] == [0, 1, 2, 3]
    T = dt * steps
    np.testing.assert_allclose(p, p0 + v * T, rtol=0, atol=1e-12)
    for i in range(n):
        np.testing.assert_allclose(R[i], R0[i] @ _expm_series(_hat(w[i]) * T), rtol=0, atol=1e-12)
    # Lie-Euler is exact for this ODE as well
    p, R = p0, R0
    for _ in range(steps):
        p, R = step("euler", p, R, dt, rates)
    np.testing.assert_allclose(p, p0 + v * T, rtol=0, atol=1e-12)
    for i in range(n):
        np.testing.assert_allclose(R[i], R0[i] @ _expm_series(_hat(w[i]) * T), rtol=0, atol=1e-12)


def _closed_loop_state(integrator: str, dt: float, duration: float = 2.0) -> np.ndarray:
    cfg = RunConfig(integrator=integrator, dt=dt, duration=duration)
    res = simulate(cfg, cfg.waypoints(), record_chords=False, snapshots=2)
    return np.concatenate((res.p_final.ravel(), res.R_final.ravel()))


def _order_ratio(integrator: str, dt: float) -> float:
    ref = _closed_loop_state("rk4", dt / 8)
    e1 = np.abs(_closed_loop_state(integrator, dt) - ref).max()
    e2 = np.abs(_closed_loop_state(integrator, dt / 2) - ref).max()
    assert e2 > 0
    return float(e1 / e2)


def test_rk4_is_fourth_order_on_the_closed_loop() -> None:
    ratio = _order_ratio("rk4", 0.1)
    assert 10.0 < ratio < 22.0, ratio


def test_euler_is_first_order_on_the_closed_loop() -> None:
    ratio = _order_ratio("euler", 0.02)
    assert 1.7 < ratio < 2.3, ratio
