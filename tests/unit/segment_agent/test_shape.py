"""Shape continuity's pieces (segment_agent/shape.py, docs/design.md "Shape") against their definitions.

* ``rotation_log`` inverts the exponential (``plant.kinematics.exp_so3``) at every angle, with the accuracy
  the rotation's conditioning allows (``theta / sin(theta)`` near a half-turn);
* in the plane a junction mismatch is ``angle(rel_{j+1}) - 2 phi_j``, and it is the junction angle;
* a null motion moves the mismatches as ``delta' = M omega`` (``delta_0' = omega_1``, ``delta_j' = omega_{j+1}
  - D omega_j``), checked by central differences on the plant's exact turn (``plant.kinematics.null_turn``)
  with the truncation error BCH gives;
* the rule is ``omega = -k_s M^T delta`` and its step bound ``lambda_max(M M^T)`` is numpy's;
* the turn leaves every global chord, so the tip, unchanged.

M, rotations and continuous chains are built by hand in tests/support/shapes.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapes import continuous_frames, half_turn, null_matrix, random_rotation, rodrigues, rot_z

from plant.kinematics import exp_so3, global_chords, junction_angles, null_turn, relative_rotations, tip_position
from segment_agent.shape import (
    base_mismatch,
    chain_null_turns,
    junction_mismatch,
    null_rate,
    null_stability_bound,
    rotation_log,
)

Array = np.ndarray
EPS = np.finfo(float).eps
SEED = 20251222


def _rows(m: Array) -> list[float]:
    return np.asarray(m, dtype=float).ravel().tolist()


def _mismatches(p: Array, R: Array, clamped: bool) -> Array:
    """Every mismatch of a chain, stacked as M's rows are: the base (clamped), then junctions 1..N-1."""
    rel = relative_rotations(R)
    out = [base_mismatch(_rows(rel[0]))] if clamped else []
    out += [junction_mismatch(p[j].tolist(), _rows(rel[j + 1])) for j in range(len(p) - 1)]
    return np.array(out, dtype=float).ravel()


# ---------------------------------------------------------------- rotation_log


ANGLES = [0.0, 1e-300, 1e-12, 1e-8, 5e-6, 1e-4, 0.1, 1.0, 2.5, math.pi - 1e-3, math.pi - 1e-6 * 1.5, math.pi - 1e-7,
          math.pi - 1e-10, math.pi]


@pytest.mark.parametrize("theta", ANGLES)
def test_rotation_log_inverts_the_exponential(theta: float) -> None:
    """``log(exp(theta a)) = theta a``. The matrix holds each entry to an ulp; near a half-turn its skew part,
    ``2 sin(theta) a``, is small, so the vector is known to ``eps theta / sin(theta)`` there (the branch that
    takes the axis from the symmetric part, sin(theta) < 1e-6, is as good as an ulp). Small vectors are held to ulps
    of themselves, not of 1: the series branch (theta below 1e-12) must not be taken where its error shows."""
    rng = np.random.default_rng(SEED)
    s = math.sin(theta)
    cond = 1.0 if theta < 1.0 else (theta / s if s >= 1e-6 else 1.0)
    for _ in range(20):
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        w = theta * a
        got = np.array(rotation_log(_rows(exp_so3(w))))
        err = np.abs(got - w).max()
        if math.pi - theta < 1e-6:  # a half-turn's axis has no sign: -pi a is the same rotation
            err = min(err, np.abs(got + w).max())
        assert err <= 16 * EPS * theta * cond, (theta, got, w)  # relative: a small vector to ulps of itself
        assert np.linalg.norm(got) <= math.pi * (1 + 2 * EPS)


def test_rotation_log_of_an_exact_half_turn_is_pi_about_its_axis() -> None:
    """``2 a a^T - I`` (the matrices H_i of the junction mismatch) is the turn by pi about a."""
    rng = np.random.default_rng(SEED)
    for _ in range(50):
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        got = np.array(rotation_log(_rows(half_turn(a))))
        assert min(np.abs(got - math.pi * a).max(), np.abs(got + math.pi * a).max()) <= 16 * EPS


# ---------------------------------------------------------------- the junction mismatch


def test_the_planar_mismatch_is_the_frame_angle_less_twice_the_chord_angle() -> None:
    """In the plane ``delta_j = angle(rel_{j+1}) - 2 phi_j`` (phi_j: the chord's angle in frame j), wrapped to
    (-pi, pi], along z."""
    rng = np.random.default_rng(SEED)
    for _ in range(200):
        phi, t, length = rng.uniform(-1.5, 1.5), rng.uniform(-3.0, 3.0), rng.uniform(0.1, 3.0)
        got = junction_mismatch([length * math.cos(phi), length * math.sin(phi), 0.0], _rows(rot_z(t)))
        want = math.remainder(t - 2.0 * phi, 2.0 * math.pi)
        assert got[0] == 0.0 and got[1] == 0.0
        assert abs(got[2] - want) <= 32 * EPS * (abs(t) + 2 * abs(phi) + 1), (phi, t, got, want)


def test_a_chord_without_direction_has_no_mismatch() -> None:
    assert junction_mismatch([0.0, 0.0, 0.0], _rows(np.eye(3))) is None
    assert junction_mismatch([1e-13, 0.0, 0.0], _rows(np.eye(3))) is None


def test_the_mismatch_is_zero_on_a_continuous_chain_and_the_junction_angle_in_the_plane() -> None:
    """A chain built tangent-continuous has every mismatch 0; turning one frame about z by t opens its two
    junctions by |t| each, the angle between the tangents (plant.kinematics.junction_angles); in 3-D the
    tangent angle ignores a twist about the tangent, so it is at most |delta|."""
    rng = np.random.default_rng(SEED)
    n = 6
    angles = rng.uniform(-1.0, 1.0, n)
    gp = np.stack([np.cos(angles), np.sin(angles), np.zeros(n)], axis=1) * rng.uniform(0.5, 1.5, (n, 1))
    p, R = continuous_frames(gp, np.eye(3))
    assert np.abs(_mismatches(p, R, clamped=True)).max() <= 64 * EPS
    t = 0.3
    R2, p2 = R.copy(), p.copy()
    R2[3] = R[3] @ rot_z(t)
    p2[3] = rot_z(t).T @ p[3]  # the same global chord
    delta = _mismatches(p2, R2, clamped=False).reshape(-1, 3)
    np.testing.assert_allclose(np.abs(delta[:, 2]), junction_angles(p2, R2), rtol=0, atol=64 * EPS)
    np.testing.assert_allclose(np.abs(delta[:, 2]), [0, 0, t, t, 0], rtol=0, atol=64 * EPS)
    gp3 = rng.normal(size=(n, 3))
    p3, R3 = continuous_frames(gp3, random_rotation(rng))
    for i in range(n):
        R3[i] = R3[i] @ rodrigues(0.2 * rng.normal(size=3))
        p3[i] = R3[i].T @ gp3[i]
    delta3 = np.linalg.norm(_mismatches(p3, R3, clamped=False).reshape(-1, 3), axis=1)
    assert np.all(junction_angles(p3, R3) <= delta3 + 64 * EPS) and delta3.max() > 0.1


# ---------------------------------------------------------------- the first-order law delta' = M omega


@pytest.mark.parametrize("clamped", [True, False])
def test_a_null_motion_moves_the_mismatches_by_m_omega(clamped: bool) -> None:
    """At a continuous chain (delta = 0) the plant's exact turn by ``omega h`` gives
    ``delta(h) = log(exp(-h D omega_j) exp(h omega_{j+1}))``, whose central difference is ``omega_{j+1} -
    D omega_j`` up to BCH's third-order term, ``h^2 |[A, [A, B]]| / 12 <= h^2 (|A| + |B|)^3 / 6``; rounding adds
    ``eps / h`` per entry."""
    rng = np.random.default_rng(SEED)
    n = 5
    M = null_matrix(n, clamped)
    first = np.eye(3) if clamped else random_rotation(rng)
    for _ in range(5):
        gp = rng.normal(size=(n, 3))
        p, R = continuous_frames(gp, first)
        assert np.abs(_mismatches(p, R, clamped)).max() <= 256 * EPS
        omega = rng.normal(size=(n, 3))
        h = 1e-4
        plus = _mismatches(*null_turn(p, R, omega, h), clamped)
        minus = _mismatches(*null_turn(p, R, omega, -h), clamped)
        size = 2.0 * float(np.linalg.norm(omega, axis=1).max())
        tol = h * h * size**3 / 6.0 + 64 * EPS / h
        np.testing.assert_allclose((plus - minus) / (2 * h), M @ omega.ravel(), rtol=0, atol=tol)


def test_m_is_what_the_rule_transposes() -> None:
    """``omega_i = -k_s (delta_{i-1} - D delta_i)`` is ``-k_s M^T delta``: on broken chains (random frames) every
    agent's turn (``chain_null_turns``, from each one's local data) is that product."""
    rng = np.random.default_rng(SEED)
    for clamped in (True, False):
        n, k_s = 6, 3.7
        M = null_matrix(n, clamped)
        R = np.array([random_rotation(rng) for _ in range(n)])
        p = rng.normal(size=(n, 3))
        delta = _mismatches(p, R, clamped)
        turns = chain_null_turns(p.tolist(), relative_rotations(R).reshape(n, 9).tolist(), k_s, clamped)
        want = (-k_s * M.T @ delta).reshape(n, 3)
        np.testing.assert_allclose(np.array(turns), want, rtol=0, atol=16 * EPS * k_s * np.abs(delta).max())


def test_a_missing_mismatch_counts_as_zero() -> None:
    assert null_rate(2.0, None, [1.0, 2.0, 3.0]) == [2.0, -4.0, -6.0]  # -k_s (0 - D delta)
    assert null_rate(2.0, [1.0, 2.0, 3.0], None) == [-2.0, -4.0, -6.0]
    turns = chain_null_turns([[0.0, 0.0, 0.0]], [_rows(np.eye(3))], 1.0, clamped=False)
    assert turns == [None]  # one free segment: nothing to match


# ---------------------------------------------------------------- the step bound


@pytest.mark.parametrize("n", range(1, 9))
@pytest.mark.parametrize("clamped", [True, False])
def test_the_stability_bound_is_the_largest_eigenvalue_of_m_m_transposed(n: int, clamped: bool) -> None:
    """The bisection on Sturm counts gives numpy's lambda_max of M M^T (3-D blocks, D included), to round-off."""
    M = null_matrix(n, clamped)
    want = float(np.linalg.eigvalsh(M @ M.T).max()) if M.size else 0.0
    assert abs(null_stability_bound(n, clamped) - want) <= 64 * EPS * 4
    assert null_stability_bound(n, clamped) < 4.0  # Gershgorin: 2 on the diagonal, two 1s beside it


@pytest.mark.parametrize("clamped", [True, False])
def test_an_euler_step_of_the_rule_decays_below_the_bound_and_grows_above(clamped: bool) -> None:
    """``delta_{k+1} = (I - dt k_s M M^T) delta_k`` contracts iff ``dt k_s lambda_max < 2``."""
    n = 5
    A = null_matrix(n, clamped) @ null_matrix(n, clamped).T
    lam = null_stability_bound(n, clamped)
    for factor, decays in ((0.99, True), (1.01, False)):
        step = np.eye(len(A)) - (factor * 2.0 / lam) * A
        assert (np.abs(np.linalg.eigvals(step)).max() < 1.0) == decays


# ---------------------------------------------------------------- the null space


def test_a_null_turn_leaves_every_global_chord_and_the_tip() -> None:
    """Frame i by ``exp(omega_i dt)``, chord i by its inverse: ``R_i p_i`` is unchanged to round-off, though
    every frame and every local chord moved."""
    rng = np.random.default_rng(SEED)
    for _ in range(20):
        n = int(rng.integers(2, 9))
        R = np.array([random_rotation(rng) for _ in range(n)])
        p = rng.normal(size=(n, 3))
        turns, dt = rng.normal(size=(n, 3)) * 3.0, 0.05
        p2, R2 = null_turn(p, R, turns, dt)
        scale = float(np.abs(p).max())
        np.testing.assert_allclose(global_chords(p2, R2), global_chords(p, R), rtol=0, atol=16 * EPS * scale)
        np.testing.assert_allclose(tip_position(p2, R2), tip_position(p, R), rtol=0, atol=16 * n * EPS * scale)
        assert np.abs(R2 - R).max(axis=(1, 2)).min() > 1e-3 and np.abs(p2 - p).max(axis=1).min() > 1e-4
        np.testing.assert_allclose(R2, R @ np.array([rodrigues(w * dt) for w in turns]), rtol=0, atol=16 * EPS)


@pytest.mark.parametrize("gap", [1e-3, 1e-7, 1e-8, 1e-10])
def test_rotation_log_near_a_half_turn_is_the_rotation_itself(gap: float) -> None:
    """``exp(log(m)) = m`` at ``theta = pi - gap``.  Below a half-turn the rotation by ``theta`` about a and the one
    about -a differ by ``2 sin(theta)`` in their entries, so the vector's sign must come from the skew part,
    even where (``sin(theta) < 1e-6``) its axis comes from the symmetric part; the round trip holds to a few
    ulps there (the comparison above allows either sign, for a vector of norm near pi); where the skew part gives
    the axis its conditioning ``theta / sin(theta)`` applies.  Axes with zero components and negative largest
    components included."""
    rng = np.random.default_rng(SEED)
    axes = [*np.eye(3), *-np.eye(3), np.array([-0.6, 0.0, -0.8]), np.array([0.0, -0.8, 0.6]),
            *rng.normal(size=(20, 3))]
    theta = math.pi - gap
    cond = theta / math.sin(theta) if math.sin(theta) >= 1e-6 else 1.0
    for a in axes:
        a = a / np.linalg.norm(a)
        m = rodrigues(theta * a)
        got = np.array(rotation_log(_rows(m)))
        assert abs(np.linalg.norm(got) - theta) <= 16 * EPS * cond
        np.testing.assert_allclose(rodrigues(got), m, rtol=0, atol=64 * EPS * cond, err_msg=str(a))


def test_a_turn_from_data_that_is_no_number_is_no_turn() -> None:
    """A segment that hears a relative rotation that is not a number (a corrupted message) computes no turn
    (None) rather than one that is not a number: applied (None as zero), the turns still leave every global
    chord as it was (the null space), and finite."""
    rng = np.random.default_rng(SEED)
    n = 5
    R = np.array([random_rotation(rng) for _ in range(n)])
    p = rng.normal(size=(n, 3))
    rel = relative_rotations(R).reshape(n, 9)
    rel[2] = np.nan  # what segments 2 and 3 share: the junction between them
    for clamped in (True, False):
        turns = chain_null_turns(p.tolist(), rel.tolist(), 2.0, clamped)
        assert turns[1] is None and turns[2] is None
        assert all(t is not None for k, t in enumerate(turns) if k not in (1, 2))
        omega = np.array([t if t is not None else [0.0, 0.0, 0.0] for t in turns])
        p2, R2 = null_turn(p, R, omega, 0.05)
        assert np.all(np.isfinite(p2)) and np.all(np.isfinite(R2))
        np.testing.assert_allclose(global_chords(p2, R2), global_chords(p, R), rtol=0,
                                   atol=16 * EPS * float(np.abs(p).max()))
