"""The robot model against its closed forms: eq. 1 (the PCC arc and its chord), the PCC start, frames, arcs.

Every expected value is computed here independently of ``plant.kinematics`` (eq. 1 without cancellation,
rotations from QR, the matrix exponential as its Taylor series); the batched fast paths are checked against
the same functions called segment by segment, bit for bit.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from plant.kinematics import (
    COMPONENT_MIN,
    arc_points,
    arc_to_chord,
    chord_to_arc,
    exp_so3,
    initial_state,
    junction_angles,
    matmul,
    matTmul,
    relative_rotations,
    rotations_from_relative,
    segment_bases,
    tip_position,
)

Array = np.ndarray
RNG_SEED = 20240601
EPS = np.finfo(float).eps


def _random_rotations(rng: np.random.Generator, n: int) -> Array:
    """Random rotations from QR with the sign fixed (det +1), independent of the code under test."""
    out = np.empty((n, 3, 3))
    for k in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r))
        if np.linalg.det(q) < 0:
            q[:, 0] = -q[:, 0]
        out[k] = q
    return out


def _hat(w: Array) -> Array:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _expm_series(a: Array, terms: int = 60) -> Array:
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


def _rotz(t: float) -> Array:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _chord_closed_form(L: float, a: float) -> Array:
    """Eq. 1, written without cancellation: L [sin a / a, 2 sin^2(a/2) / a, 0] (limit [L, 0, 0] at a = 0)."""
    if a == 0.0:
        return np.array([L, 0.0, 0.0])
    return np.array([L * math.sin(a) / a, L * 2.0 * math.sin(a / 2.0) ** 2 / a, 0.0])


def _same(a: Array, b: Array) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


# ---------------------------------------------------------------- eq. 1


BENDS = [0.0, 1e-9, -1e-9, 3e-7, 0.3, -0.3, 1.0, -2.5, 3.0, 6.0, -6.0]


@pytest.mark.parametrize("a", BENDS)
def test_eq1_round_trip_arc_chord_arc(a: float) -> None:
    """A few ulps each way: eq. 1 is a handful of well-conditioned operations (|a| < 2 pi)."""
    rng = np.random.default_rng(RNG_SEED)
    for L in np.concatenate(([1.0], rng.uniform(0.01, 50.0, size=5))):
        p = arc_to_chord(L, a)
        assert np.all(np.isfinite(p))
        np.testing.assert_allclose(p, _chord_closed_form(L, a), rtol=8 * EPS, atol=8 * EPS * L)
        L_back, a_back = chord_to_arc(p)
        assert abs(float(L_back) - L) <= 8 * EPS * L
        assert abs(float(a_back) - a) <= 8 * EPS * abs(a)


def test_eq1_round_trip_random_batch() -> None:
    """Random (L, a) with |a| < 2 pi - 0.3, both signs, batched: chord_to_arc inverts arc_to_chord."""
    rng = np.random.default_rng(RNG_SEED + 1)
    L = rng.uniform(0.01, 100.0, size=500)
    a = rng.uniform(-2 * math.pi + 0.3, 2 * math.pi - 0.3, size=500)
    p = arc_to_chord(L, a)
    assert p.shape == (500, 3)
    assert np.all(p[:, 2] == 0.0)
    L_back, a_back = chord_to_arc(p)
    # near |a| = 2 pi the chord is short and atan2 loses digits in proportion to 1 / sin(a / 2)
    cond = 1.0 / np.abs(np.sin(a / 2.0))
    assert np.all(np.abs(L_back - L) <= 16 * EPS * cond * L)
    assert np.all(np.abs(a_back - a) <= 16 * EPS * cond * np.maximum(np.abs(a), 1.0))


def test_eq1_round_trip_chord_arc_chord() -> None:
    """The other way: any planar chord (angle away from +-pi) maps to an arc whose chord is itself."""
    rng = np.random.default_rng(RNG_SEED + 2)
    r = rng.uniform(1e-3, 20.0, size=400)
    phi = rng.uniform(-math.pi + 0.15, math.pi - 0.15, size=400)
    phi[:4] = [0.0, 1e-10, -1e-10, 1e-7]
    p = np.stack((r * np.cos(phi), r * np.sin(phi), np.zeros_like(r)), axis=1)
    L, a = chord_to_arc(p)
    np.testing.assert_allclose(a, 2.0 * phi, rtol=4 * EPS, atol=0.0)  # the bend is twice the chord's angle
    assert np.all(L >= r * (1 - EPS))  # an arc is never shorter than its chord
    np.testing.assert_allclose(arc_to_chord(L, a), p, rtol=0, atol=16 * EPS * r.max())


@pytest.mark.parametrize("a", [2e-6, -2e-6, 1e-5, 1e-4, 1e-3])
def test_eq1_small_bends_just_above_the_series_threshold(a: float) -> None:
    """Bends a little above the small-angle switch: eq. 1 must not lose digits to 1 - cos a cancellation."""
    p = arc_to_chord(1.0, a)
    np.testing.assert_allclose(p, _chord_closed_form(1.0, a), rtol=4 * EPS, atol=0.0)
    _, a_back = chord_to_arc(p)
    assert abs(float(a_back) - a) <= 4 * EPS * abs(a)


@pytest.mark.parametrize("a", [1e-7, -5e-7, 9.9e-7])
def test_eq1_series_branch_is_accurate_to_round_off(a: float) -> None:
    """Below the switch the series sin a / a = 1 - a^2/6, (1 - cos a)/a = a/2 - a^3/24 is used; its
    truncation error (a^4/120, a^5/720) is below one ulp there."""
    np.testing.assert_allclose(arc_to_chord(2.0, a), _chord_closed_form(2.0, a), rtol=2 * EPS, atol=0.0)


def test_eq1_length_tends_to_chord_norm_without_nan() -> None:
    for y in [0.0, 1e-300, 1e-200, 1e-30, 1e-12, 1e-9, 1e-7, -1e-9]:
        p = np.array([2.0, y, 0.0])
        L, a = chord_to_arc(p)
        assert np.isfinite(L) and np.isfinite(a)
        # L = |p| (a/2) / sin(a/2) = |p| (1 + a^2/24 + ...), a = 2 atan(y / 2)
        assert abs(float(L) - math.hypot(2.0, y) * (1 + math.atan2(y, 2.0) ** 2 / 6.0)) <= 2 * EPS * 2.0
        assert abs(float(a) - 2.0 * math.atan2(y, 2.0)) <= EPS * abs(a)
    # a sequence a -> 0: L/|p| = (a/2)/sin(a/2) -> 1 monotonically
    ratios = []
    for a in [1.0, 0.1, 1e-2, 1e-4, 1e-6, 1e-8, 0.0]:
        L, _ = chord_to_arc(_chord_closed_form(1.0, a))
        ratios.append(float(L) / float(np.linalg.norm(_chord_closed_form(1.0, a))))
    assert np.all(np.isfinite(ratios))
    assert all(r1 >= r2 - EPS for r1, r2 in itertools.pairwise(ratios))
    assert abs(ratios[-1] - 1.0) <= EPS
    assert abs(ratios[0] - 0.5 / math.sin(0.5)) <= 4 * EPS


# ---------------------------------------------------------------- initial shape


START_CASES = [(5, 1.0, 0.3), (15, 1.0, 0.3), (5, 1.0, -0.7), (7, 2.5, 1e-9), (4, 0.5, 0.0), (3, 1.0, 1.2)]


@pytest.mark.parametrize(("n", "L", "a0"), START_CASES)
def test_initial_state_is_pcc_with_theta_steps_a0(n: int, L: float, a0: float) -> None:
    p, R = initial_state(n, L, a0)
    assert p.shape == (n, 3) and R.shape == (n, 3, 3)
    for i in range(n):  # R_i = Rz(i a0), p_i = eq. 1 of (L, a0): a few ulps of sin/cos of i a0
        np.testing.assert_allclose(R[i], _rotz(a0 * i), rtol=0, atol=4 * EPS * max(1, i))
        np.testing.assert_allclose(p[i], _chord_closed_form(L, a0), rtol=8 * EPS, atol=8 * EPS * L)


@pytest.mark.parametrize(("n", "L", "a0"), START_CASES)
def test_initial_state_is_tangent_continuous(n: int, L: float, a0: float) -> None:
    """Arc i ends with tangent angle theta_i + a0 = theta_{i+1}: every junction angle is zero (to round-off)."""
    p, R = initial_state(n, L, a0)
    ang = junction_angles(p, R)
    assert ang.shape == (n - 1,)
    assert np.all(np.abs(ang) <= 64 * EPS * n), ang


@pytest.mark.parametrize(("n", "L", "a0"), START_CASES)
def test_initial_tip_is_one_long_arc(n: int, L: float, a0: float) -> None:
    """Eq. 21 on the start: N tangent-continuous arcs (L, a0) form one arc of length N L and bend N a0."""
    p, R = initial_state(n, L, a0)
    np.testing.assert_allclose(tip_position(p, R), _chord_closed_form(n * L, n * a0), rtol=0,
                               atol=16 * EPS * n * n * L)


# ---------------------------------------------------------------- frames


def test_relative_rotations_round_trip() -> None:
    rng = np.random.default_rng(RNG_SEED + 3)
    R = _random_rotations(rng, 9)
    rel = relative_rotations(R)
    assert _same(rel[0], R[0])  # rel_1 is R_1 itself, relative to the fixed base
    for i in range(1, 9):
        np.testing.assert_allclose(rel[i], R[i - 1].T @ R[i], rtol=0, atol=8 * EPS)
    np.testing.assert_allclose(rotations_from_relative(rel), R, rtol=0, atol=64 * EPS)
    rel2 = _random_rotations(rng, 6)
    np.testing.assert_allclose(relative_rotations(rotations_from_relative(rel2)), rel2, rtol=0, atol=64 * EPS)


def test_tip_is_the_sum_of_global_chords_eq21() -> None:
    """Eq. 21: Gp_tip = sum_i R_i p_i, and each segment's base is the sum of the chords before it."""
    rng = np.random.default_rng(RNG_SEED + 9)
    p = rng.normal(size=(6, 3))
    R = _random_rotations(rng, 6)
    chords = [R[i] @ p[i] for i in range(6)]
    np.testing.assert_allclose(tip_position(p, R), sum(chords), rtol=0, atol=32 * EPS)
    np.testing.assert_allclose(segment_bases(p, R), [sum(chords[:i], np.zeros(3)) for i in range(6)], rtol=0,
                               atol=32 * EPS)


EXP_ANGLES = [0.0, 1e-12, 1e-9, 3e-7, 9.9e-7, 1.01e-6, 1e-5, 1e-3, 0.1, 1.0, 2.0, 3.0, math.pi - 1e-9, 5.0]


@pytest.mark.parametrize("angle", EXP_ANGLES)
def test_exp_so3_matches_series_and_is_a_rotation(angle: float) -> None:
    rng = np.random.default_rng(RNG_SEED + 4)
    for _ in range(4):
        axis = rng.normal(size=3)
        w = axis / np.linalg.norm(axis) * angle
        E = exp_so3(w)
        np.testing.assert_allclose(E.T @ E, np.eye(3), rtol=0, atol=16 * EPS)
        assert abs(np.linalg.det(E) - 1.0) <= 16 * EPS
        np.testing.assert_allclose(E, _expm_series(_hat(w)), rtol=0, atol=32 * EPS)
        # the rotation turns by |w| about w: w is fixed, and the trace is 1 + 2 cos|w|
        np.testing.assert_allclose(E @ w, w, rtol=0, atol=16 * EPS * max(angle, 1e-300))
        assert abs(np.trace(E) - (1.0 + 2.0 * math.cos(angle))) <= 16 * EPS


def test_exp_so3_batched() -> None:
    rng = np.random.default_rng(RNG_SEED + 5)
    w = rng.normal(size=(4, 5, 3)) * rng.uniform(0, 3, size=(4, 5, 1))
    w[0, 0] = 0.0
    w[0, 1] = [1e-8, -2e-8, 0.0]
    E = exp_so3(w)
    assert E.shape == (4, 5, 3, 3)
    for idx in np.ndindex(4, 5):
        np.testing.assert_allclose(E[idx], _expm_series(_hat(w[idx])), rtol=0, atol=32 * EPS)


# ---------------------------------------------------------------- the batched paths, bit for bit


@pytest.mark.parametrize("scales", [(0.0, 1e-8, 1e-3, 1.0), (1e-9,), (0.5,)], ids=["mixed", "tiny", "large"])
@pytest.mark.parametrize("n", [1, 2, 7, COMPONENT_MIN, COMPONENT_MIN + 75])
def test_plant_batch_equals_per_segment(n: int, scales: tuple[float, ...]) -> None:
    """exp_so3 (small-angle series, Rodrigues, or both), matmul and the relative rotations: chain == per segment.

    Chains of COMPONENT_MIN and more take the component-major path; the bits must not change.
    """
    rng = np.random.default_rng(3000 + n)
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    R = q * np.sign(np.linalg.det(q))[:, None, None]
    w = rng.normal(size=(n, 3)) * rng.choice(scales, size=(n, 1))
    if n > 1:
        w[0, :2] = 0.0  # planar: exact zeros in x and y
    E = exp_so3(w)
    RE = matmul(R, E)
    rel = relative_rotations(R)
    for i in range(n):
        assert _same(E[i], exp_so3(w[i].copy())), i
        assert _same(RE[i], matmul(R[i].copy(), E[i].copy())), i
        want = R[0] if i == 0 else matTmul(R[i - 1].copy(), R[i].copy())
        assert _same(rel[i], want), i


# ---------------------------------------------------------------- arcs


def _bases_and_ends(p: Array, R: Array) -> tuple[Array, Array]:
    gp = np.einsum("nij,nj->ni", R, p)
    ends = np.cumsum(gp, axis=0)
    bases = np.vstack((np.zeros(3), ends[:-1]))
    return bases, ends


def test_arc_points_on_a_circle_2d() -> None:
    """Planar arcs: sample k lies on the circle of radius L/a through the base, tangent to frame x, at arc
    length s L: base + (L/a) [sin(th + a s) - sin th, cos th - cos(th + a s)] in the heading th of frame i."""
    rng = np.random.default_rng(RNG_SEED + 6)
    n = 6
    L = rng.uniform(0.5, 2.0, size=n)
    a = rng.uniform(-3.0, 3.0, size=n)
    a[1] = 0.0
    a[2] = 1e-9
    th = rng.uniform(-math.pi, math.pi, size=n)
    p = arc_to_chord(L, a)
    R = np.stack([_rotz(t) for t in th])
    pts = arc_points(p, R, samples=17)
    assert pts.shape == (n, 17, 3)
    bases, ends = _bases_and_ends(p, R)
    np.testing.assert_allclose(pts[:, 0], bases, rtol=0, atol=64 * EPS)
    np.testing.assert_allclose(pts[:, -1], ends, rtol=0, atol=64 * EPS)
    assert np.all(pts[..., 2] == 0.0)
    s = np.linspace(0.0, 1.0, 17)
    for i in range(n):
        if abs(a[i]) < 1e-3:  # (nearly) straight: L/a is huge, so eq. 1 at (s L, s a), turned by th
            circle = bases[i] + np.array([_rotz(th[i]) @ _chord_closed_form(L[i] * sk, a[i] * sk) for sk in s])
        else:
            r = L[i] / a[i]
            circle = bases[i] + r * np.stack((np.sin(th[i] + a[i] * s) - math.sin(th[i]),
                                              math.cos(th[i]) - np.cos(th[i] + a[i] * s), 0.0 * s), axis=1)
        np.testing.assert_allclose(pts[i], circle, rtol=0, atol=1e-12 * (1 + L.sum()))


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
    L, a = chord_to_arc(p)
    for i in range(n):
        # the arc starts tangent to frame x and lies in the plane spanned by frame x and the chord
        normal = np.cross(R[i][:, 0], R[i] @ p[i])
        normal /= np.linalg.norm(normal)
        np.testing.assert_allclose((pts[i] - bases[i]) @ normal, 0.0, atol=1e-12)
        # a circle of radius L/|a|: every sample is that far from the centre (on the side the chord bends to)
        radius = L[i] / abs(a[i])
        side = np.cross(normal, R[i][:, 0]) * np.sign(a[i])
        centre = bases[i] + radius * side
        np.testing.assert_allclose(np.linalg.norm(pts[i] - centre, axis=1), radius, rtol=1e-12)
        # consecutive samples are equally spaced chords of arc length L/8: 2 r sin(a/16)
        gaps = np.linalg.norm(np.diff(pts[i], axis=0), axis=1)
        np.testing.assert_allclose(gaps, 2 * radius * abs(math.sin(a[i] / 16.0)), rtol=1e-11)


@pytest.mark.parametrize("angle", [1e-8, 1e-6, 1e-3, 0.03, 0.05, 0.0999, 0.09999999, 0.1, 0.3, 1.0])
def test_exp_so3_small_entries_are_rodrigues_to_a_few_ulps_of_themselves(angle: float) -> None:
    """Rodrigues in closed form: about z, ``exp(hat(t e_z)) = Rz(t)``; about ``u = (1, 1, 0)/sqrt 2`` the entry
    (0, 1) is ``(1 - cos t) u_0 u_1 = sin^2(t/2)`` and (0, 2) is ``sin(t) u_1``.  These entries are small (of size
    t or t^2), so an error of a few ulps of 1 would hide in the tests above; here each must hold to a few ulps of
    itself, as ``sin t / t`` and ``(1 - cos t)/t^2`` must in their series (t < 0.1: every term kept to t^8) and in
    their trig forms.  The references are evaluated without cancellation (``1 - cos t = 2 sin^2(t/2)``)."""
    t = angle
    Ez = exp_so3(np.array([0.0, 0.0, t]))
    assert abs(Ez[1, 0] - math.sin(t)) <= 2 * EPS * math.sin(t)
    assert abs(Ez[0, 1] + math.sin(t)) <= 2 * EPS * math.sin(t)
    assert abs(Ez[0, 0] - math.cos(t)) <= EPS and Ez[0, 2] == Ez[1, 2] == Ez[2, 0] == Ez[2, 1] == 0.0
    r = 1.0 / math.sqrt(2.0)
    E = exp_so3(np.array([t * r, t * r, 0.0]))
    vers = math.sin(t / 2.0) ** 2  # (1 - cos t) / 2
    assert abs(E[0, 1] - vers) <= 8 * EPS * vers
    assert abs(E[0, 2] - math.sin(t) * r) <= 4 * EPS * math.sin(t) * r
