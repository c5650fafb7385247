"""The buildable PCC plant (``plant.pcc``) and the agent's arithmetic on it (``segment_agent.realise``) against
closed forms and independent computations: eq. 1 and its inverse, ``J_f`` against central differences and
against its trig form in extended precision near ``a = 0``, ``det J_f = L (1 - cos a) / a^2``, the tip summed
by hand from rotation matrices, the senses' ``rel_i`` against ``R_{i-1}^T R_i``, the stops.

Tolerances: eq. 1's chords obey ``sin a / a = int_0^1 cos(a t) dt`` and ``(1 - cos a) / a = int_0^1 sin(a t) dt``,
so every derivative in ``a`` of order n is at most ``L / (n + 1)``; a central difference of step h then errs
by at most ``h^2 L / 24`` plus ``4 eps |p| / h`` of round-off.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_config import defaults as D
from plant import pcc
from plant.kinematics import relative_rotations, rotz
from segment_agent import realise

Array = np.ndarray
EPS = np.finfo(float).eps
RNG_SEED = 20260521


def _states(rng: np.random.Generator, shape: tuple[int, ...], bend: float = 5.0) -> tuple[Array, Array]:
    return rng.uniform(0.2, 3.0, shape), rng.uniform(-bend, bend, shape)


def test_eq1_chords_against_the_closed_form() -> None:
    rng = np.random.default_rng(RNG_SEED)
    L, a = _states(rng, (7, 5))
    p = pcc.chords(L, a)
    assert p.shape == (7, 5, 3)
    np.testing.assert_allclose(p[..., 0], L * np.sin(a) / a, rtol=8 * EPS / np.abs(np.sin(a)).min(), atol=0)
    # (1 - cos a) = 2 sin^2(a/2): the closed form without cancellation
    np.testing.assert_allclose(p[..., 1], L * 2.0 * np.sin(a / 2.0) ** 2 / a, rtol=8 * EPS, atol=0)
    assert np.all(p[..., 2] == 0.0)


def test_the_inverse_of_eq1_recovers_the_arc() -> None:
    """``a = 2 atan2(p_y, p_x)``, ``L = |p| (a/2) / sin(a/2)``: a few roundings, times the condition of
    ``h / sin h`` (``1 - h cot h <= 4.4`` for ``|h| <= 2.5``)."""
    rng = np.random.default_rng(RNG_SEED + 1)
    L, a = _states(rng, (400,))
    a[:5] = [0.0, 1e-9, -1e-5, 2e-4, -0.3]
    p = pcc.chords(L, a)
    for k in range(len(L)):
        length, bend = realise.arc_of_chord(p[k])
        assert abs(bend - a[k]) <= 8 * EPS * max(abs(a[k]), EPS), (k, bend, a[k])
        assert abs(length - L[k]) <= 64 * EPS * L[k], (k, length, L[k])


def test_the_agent_and_the_plant_have_the_same_jacobian() -> None:
    rng = np.random.default_rng(RNG_SEED + 2)
    L, a = _states(rng, (300,), bend=6.2)
    a[:6] = [0.0, 1e-12, -1e-3, pcc.SERIES_BEND * (1 - 1e-12), pcc.SERIES_BEND, -pcc.SERIES_BEND]
    j = pcc.chord_jacobian(L, a)
    for k in range(len(L)):
        assert realise.chord_jacobian(float(L[k]), float(a[k])) == tuple(j[k].reshape(4).tolist())


def test_jacobian_against_central_differences() -> None:
    rng = np.random.default_rng(RNG_SEED + 3)
    L, a = _states(rng, (200,), bend=6.0)
    a[:3] = [0.0, 5e-3, -2e-2]  # the series and both sides of its threshold
    h = 1e-5
    j = pcc.chord_jacobian(L, a)
    d_a = (pcc.chords(L, a + h) - pcc.chords(L, a - h))[..., :2] / (2 * h)
    d_l = (pcc.chords(L + h, a) - pcc.chords(L - h, a))[..., :2] / (2 * h)
    tol = h * h * L.max() / 24.0 + 4 * EPS * 3.0 * L.max() / h
    assert np.abs(j[..., :, 1] - d_a).max() <= tol
    assert np.abs(j[..., :, 0] - d_l).max() <= 4 * EPS * 3.0 / h  # p is linear in L: round-off only


@pytest.mark.skipif(np.finfo(np.longdouble).eps > 1e-18, reason="needs an extended-precision long double")
def test_jacobian_series_near_zero_against_extended_precision() -> None:
    """Below ``SERIES_BEND`` the series (to a^4) must match the trig forms evaluated in long double (with
    ``1 - cos a = 2 sin^2(a/2)``, the worst cancellation left, in ``a cos a - sin a``, costs ``3 eps_ld / a^2``
    of an entry of size ``a / 3``: 1e-16 at a = 1e-3), within the truncation ``a^6 / 5000`` (2e-16 at 1e-2)."""
    a = np.concatenate((np.geomspace(1e-3, pcc.SERIES_BEND, 40, endpoint=False), -np.geomspace(1e-3, 9e-3, 9)))
    j = pcc.chord_jacobian(np.ones_like(a), a)
    x = a.astype(np.longdouble)
    s, c, vers = np.sin(x), np.cos(x), 2 * np.sin(x / 2) ** 2
    exact = np.stack((s / x, (x * c - s) / (x * x), vers / x, (x * s - vers) / (x * x)), axis=-1)
    assert np.abs(j.reshape(-1, 4) - exact.astype(float)).max() <= 4 * EPS
    tiny = np.array([0.0, 1e-300, 1e-9])
    np.testing.assert_array_equal(pcc.chord_jacobian(np.ones(3), tiny)[0], [[1.0, 0.0], [0.0, 0.5]])


def test_jacobian_determinant_and_its_singularities() -> None:
    """``det J_f = L (1 - cos a) / a^2``: zero only at ``L = 0`` and ``a = +-2 pi k``, where the chord vanishes."""
    rng = np.random.default_rng(RNG_SEED + 4)
    L, a = _states(rng, (500,), bend=12.0)
    j = pcc.chord_jacobian(L, a)
    j00, j01, j10, j11 = j[..., 0, 0], j[..., 0, 1], j[..., 1, 0], j[..., 1, 1]
    # each entry's trig form rounds relative to the sizes of its terms (1 - cos a cancels near 2 pi k)
    s, c = np.abs(np.sin(a)), np.abs(np.cos(a))
    e00, e10 = 4 * EPS * s / np.abs(a), 4 * EPS * (1 + c) / np.abs(a)
    e01, e11 = 4 * EPS * L * (np.abs(a) * c + s) / a**2, 4 * EPS * L * (np.abs(a) * s + 1 + c) / a**2
    tol = (np.abs(j00) * e11 + np.abs(j11) * e00 + np.abs(j01) * e10 + np.abs(j10) * e01
           + 4 * EPS * (np.abs(j00 * j11) + np.abs(j01 * j10)))
    assert np.all(np.abs(j00 * j11 - j01 * j10 - L * 2.0 * np.sin(a / 2) ** 2 / (a * a)) <= tol)
    for bend in (2 * math.pi, -2 * math.pi, 4 * math.pi):
        sing = pcc.chord_jacobian(1.0, bend)
        assert abs(np.linalg.det(sing)) < 1e-15
        assert np.abs(pcc.chords(1.0, bend)).max() < 1e-15


def test_frames_and_tip_summed_by_hand() -> None:
    rng = np.random.default_rng(RNG_SEED + 5)
    L, a = _states(rng, (4, 6))
    theta = pcc.frame_angles(a)
    tip = pcc.tip(L, a)
    for b in range(4):
        angle, total = 0.0, np.zeros(3)
        for i in range(6):
            assert theta[b, i] == angle  # summed in chain order
            total = total + rotz(angle) @ pcc.chords(L[b, i], a[b, i])
            angle = angle + a[b, i]
        np.testing.assert_allclose(tip[b], total, rtol=0, atol=32 * EPS * L[b].sum())
    np.testing.assert_array_equal(pcc.frames(a), rotz(theta))


def test_senses_rel_is_the_relative_rotation_of_the_frames() -> None:
    rng = np.random.default_rng(RNG_SEED + 6)
    L, a = _states(rng, (3, 5))
    for base in (0.0, 0.4):
        p, rel = pcc.senses(L, a, base)
        np.testing.assert_array_equal(p, pcc.chords(L, a))
        np.testing.assert_array_equal(rel[:, 0], rotz(np.full(3, base)))
        np.testing.assert_array_equal(rel[:, 1:], rotz(a[:, :-1]))
        for b in range(3):
            frames = pcc.frames(a[b], base)
            np.testing.assert_allclose(rel[b], relative_rotations(frames), rtol=0, atol=16 * EPS * (1 + 5 * 5.0))


def test_step_is_euler_held_at_the_stops() -> None:
    L, a = np.array([[1.0, 0.5, 2.0]]), np.array([[0.1, -1.0, 3.0]])
    lr, ar = np.array([[1.0, -10.0, 10.0]]), np.array([[1.0, -30.0, 20.0]])
    free_L, free_a = pcc.step(L, a, 0.1, lr, ar)
    np.testing.assert_array_equal(free_L, L + 0.1 * lr)
    np.testing.assert_array_equal(free_a, a + 0.1 * ar)
    held_L, held_a = pcc.step(L, a, 0.1, lr, ar, limits=(0.2, 2.5), bend_limit=3.5)
    np.testing.assert_array_equal(held_L, [[1.1, 0.2, 2.5]])
    np.testing.assert_array_equal(held_a, [[0.2, -3.5, 3.5]])


def test_solve_damped_is_the_inverse_when_well_conditioned_and_damped_near_2pi() -> None:
    rng = np.random.default_rng(RNG_SEED + 7)
    for _ in range(50):
        length, bend = rng.uniform(0.5, 2.0), rng.uniform(-3.0, 3.0)
        j = realise.chord_jacobian(length, bend)
        t = rng.normal(size=2)
        x0, x1, mu = realise.solve_damped(j, *t)
        m = np.array(j).reshape(2, 2)
        cond = np.linalg.cond(m)
        assert mu == 0.0
        np.testing.assert_allclose(m @ [x0, x1], t, rtol=0, atol=16 * EPS * cond * np.abs(t).max())
    near = realise.chord_jacobian(1.0, 2 * math.pi - 1e-3)
    smallest = np.linalg.svd(np.array(near).reshape(2, 2), compute_uv=False)[-1]
    x0, x1, mu = realise.solve_damped(near, 1.0, 1.0)
    assert smallest < D.SIGMA_DAMP
    r = smallest / D.SIGMA_DAMP
    assert mu == pytest.approx(D.MAX_DAMPING * math.sqrt(1 - r * r), rel=1e-9)
    m = np.array(near).reshape(2, 2)
    expected = m.T @ np.linalg.solve(m @ m.T + mu * mu * np.eye(2), [1.0, 1.0])
    np.testing.assert_allclose([x0, x1], expected, rtol=1e-9)


@pytest.mark.parametrize("mode", ["exact", "naive"])
def test_realise_moves_the_global_chord_as_the_law_asks(mode: str) -> None:
    """docs/design.md, "The realisation": ``d(R_i p_i)/dt = R_i (J_f (L', a') + psi' z x p_i)``, and the agent solves
    ``J_f (L', a') = v_i + (omega_z - psi') z x p_i``, so the chord moves in its frame at ``v_i + omega_z z x p_i``,
    the law's ``u_i`` (planar: omega along z), whatever the frame's own turn psi'; ``naive`` ignores the frame,
    ``J_f (L', a') = v_i``.  Away from ``a = +-2 pi`` (no damping) this holds to the solve's conditioning."""
    rng = np.random.default_rng(RNG_SEED + 8)
    naive = mode == "naive"
    for _ in range(50):
        length, bend = rng.uniform(0.5, 2.0), rng.uniform(-3.0, 3.0)
        p = pcc.chords(length, bend)
        v = np.array([*rng.normal(size=2), 0.0])
        omega = np.array([0.0, 0.0, rng.normal()])
        psi = float(rng.normal())
        length_rate, bend_rate, mu = realise.realise(p.tolist(), v.tolist(), omega.tolist(), psi, naive=naive)
        assert mu == 0.0
        z_cross_p = np.array([-p[1], p[0], 0.0])
        j = pcc.chord_jacobian(length, bend)
        in_frame = np.array([*(j @ [length_rate, bend_rate]), 0.0])  # J_f (L', a')
        moved = in_frame + psi * z_cross_p  # the chord's rate in the frame, with the frame turning at psi'
        want = v if naive else v + omega[2] * z_cross_p
        got = in_frame if naive else moved
        scale = np.linalg.cond(j) * (1.0 + np.abs(want).max() + abs(psi) * np.abs(p).max())
        np.testing.assert_allclose(got, want, rtol=0, atol=64 * EPS * scale)


def test_the_arm_holds_each_stop_and_names_it() -> None:
    """docs/design.md, "PCC plant": each length is held in its ``[L_min, L_max]`` and each bend within
    ``+-bend_limit``; every stop that held is noted as (segment from 1, what, the length or bend asked, the stop)."""
    arm = pcc.Arm([1.0, 1.0, 1.0, 1.0], [0.1, 0.2, -0.3, 0.0], low=[0.5] * 4, high=[1.5] * 4, bend_limit=1.0)
    assert arm.step(0.1, np.array([-8.0, 8.0, 0.0, 1.0]), np.array([0.0, 0.0, -9.0, 1.0]))
    np.testing.assert_array_equal(arm.L, [0.5, 1.5, 1.0, 1.0 + 0.1 * 1.0])
    np.testing.assert_array_equal(arm.a, [0.1, 0.2, -1.0, 0.1])
    assert arm.held == [(1, "length_min", 1.0 + 0.1 * -8.0, 0.5), (2, "length_max", 1.0 + 0.1 * 8.0, 1.5),
                        (3, "bend", -0.3 + 0.1 * -9.0, -1.0)]


def test_without_length_limits_an_arc_is_held_at_zero_length_and_never_below() -> None:
    """docs/design.md, "PCC plant": with no description's length limits an arc's own stop holds, ``0 <= L``
    (no arc is shorter than nothing) and no upper one; it is noted as a ``length_min`` stop at 0. The batch
    simulation's stops (concord.sim.pcc) are the same."""
    from concord.sim.pcc import PccSettings, Stops

    arm = pcc.Arm([1.0, 1.0, 1.0], [0.1, 0.2, 0.3])
    assert arm.step(0.1, np.array([-20.0, 1e6, -10.0]), np.zeros(3))
    np.testing.assert_array_equal(arm.L, [0.0, 1.0 + 0.1 * 1e6, 0.0])
    assert arm.held == [(1, "length_min", 1.0 + 0.1 * -20.0, 0.0)]  # -10 * 0.1 lands on 0 itself: not held
    L, _ = Stops.of(PccSettings(), 3).hold(np.array([[-2.0], [0.0], [1e9]]), np.zeros((3, 1)))
    np.testing.assert_array_equal(L, [[0.0], [0.0], [1e9]])


def test_the_arm_takes_no_step_to_a_state_that_is_not_a_number() -> None:
    """A step whose rates are not finite is not taken: the arm keeps its state (its chords, tip and frames stay
    those of a robot) and says so."""
    arm = pcc.Arm([1.0, 2.0], [0.3, -0.4])
    before = arm.L.copy(), arm.a.copy()
    assert not arm.step(0.01, np.array([0.0, math.nan]), np.array([0.0, 0.0]))
    assert not arm.step(0.01, np.array([0.0, 0.0]), np.array([math.inf, 0.0]))
    np.testing.assert_array_equal(arm.L, before[0])
    np.testing.assert_array_equal(arm.a, before[1])


def test_the_damping_rises_as_sqrt_1_minus_r_squared_across_its_whole_band() -> None:
    """docs/design.md, "PCC plant": ``mu = 0`` while J_f's smallest singular value s is at least SIGMA_DAMP, rising
    to MAX_DAMPING as s falls to 0, as ``MAX_DAMPING sqrt(1 - r^2)``, ``r = s / SIGMA_DAMP`` (realise.damping).
    Checked across the band (r from about 0.1 to 0.95, not only near r = 0 where any curve with the right end
    value passes), in the agent's solve and in the batch simulation's (concord.sim.pcc.solver), which must agree
    bit for bit; s from numpy's SVD, mu to the closed form's conditioning in r."""
    from concord.sim.pcc import solver

    bends = np.linspace(5.45, 6.2, 16)
    seen = []
    for bend in bends:
        j = realise.chord_jacobian(1.0, float(bend))
        s = np.linalg.svd(np.array(j).reshape(2, 2), compute_uv=False)[-1]
        r = s / D.SIGMA_DAMP
        assert 0.0 < r < 1.0
        want = D.MAX_DAMPING * math.sqrt(1.0 - r * r)
        x0, x1, mu = realise.solve_damped(j, 1.0, -0.5)
        # s from the 2x2 closed form loses ~eps / r^2 relative; mu's sensitivity to r is r^2 / (1 - r^2)
        assert mu == pytest.approx(want, rel=1e-9 * (1.0 + 1.0 / (1.0 - r * r))), (bend, r)
        m = np.array(j).reshape(2, 2)
        expected = m.T @ np.linalg.solve(m @ m.T + mu * mu * np.eye(2), [1.0, -0.5])
        np.testing.assert_allclose([x0, x1], expected, rtol=1e-9)
        seen.append(r)
    assert min(seen) < 0.15 and max(seen) > 0.75  # the band was crossed
    batch = solver(np.ones(len(bends)), bends)
    np.testing.assert_array_equal(batch.mu, [realise.solve_damped(realise.chord_jacobian(1.0, float(b)), 1.0, 0.0)[2]
                                             for b in bends])
    # continuous at the band's edge: just inside it the damping is tiny, never a jump to MAX_DAMPING
    edge = next(b for b in np.linspace(5.0, 5.6, 6001)
                if np.linalg.svd(np.array(realise.chord_jacobian(1.0, float(b))).reshape(2, 2),
                                 compute_uv=False)[-1] < D.SIGMA_DAMP)
    assert 0.0 < realise.solve_damped(realise.chord_jacobian(1.0, float(edge)), 1.0, 0.0)[2] < 0.05 * D.MAX_DAMPING
