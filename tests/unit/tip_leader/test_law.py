"""The leader's law: the tip error and its term (eq. 5-6), the switching rule (eq. 7-9), the dwell time
(eq. 37) and the built-in trajectory, against values computed here.

The leader process runs the plain-float forms; they must give the numpy forms' bits (the simulation's).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tip_leader.law import (
    Switcher,
    dwell_time,
    error_norm,
    error_norm_floats,
    leader_term,
    leader_term_floats,
    tip_error,
    tip_error_floats,
)
from tip_leader.trajectories import (
    MAX_COORD,
    MAX_WAYPOINTS,
    WaypointError,
    asu,
    asu_corners,
    densify,
    validate_waypoints,
)

Array = np.ndarray
EPS = np.finfo(float).eps


def _same(a: object, b: object) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


def _random_rotation(rng: np.random.Generator) -> Array:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# ---------------------------------------------------------------- eq. 5-6


def test_eq5_error_and_eq6_term_by_hand() -> None:
    """E = tip - target; the end segment's extra input is -R_N^T K E, so R_N u = -K E (the tip's own rate)."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        tip, target = rng.normal(size=(2, 3)) * 3
        R = _random_rotation(rng)
        K = float(rng.uniform(0.01, 3.0))
        E = tip_error(tip, target)
        assert _same(E, [tip[0] - target[0], tip[1] - target[1], tip[2] - target[2]])
        u = leader_term(R, E, K)
        np.testing.assert_allclose(u, -(R.T @ (K * E)), rtol=0, atol=8 * EPS * K * np.abs(E).max())
        np.testing.assert_allclose(R @ u, -K * E, rtol=0, atol=16 * EPS * K * np.abs(E).max())
        assert error_norm(E) == pytest.approx(math.hypot(*E), rel=2 * EPS)


def test_the_term_vanishes_at_the_target_and_scales_with_the_gain() -> None:
    R = _random_rotation(np.random.default_rng(2))
    target = np.array([-1.5, 3.5, 0.0])
    assert not np.any(leader_term(R, tip_error(target.copy(), target), 0.764))
    E = np.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(leader_term(R, E, 2.0), 2.0 * leader_term(R, E, 1.0), rtol=2 * EPS, atol=0)


@pytest.mark.parametrize("magnitude", [1e-300, 1e-6, 1.0, 1e150, 1e300])
def test_leader_floats_equal_numpy_leader(magnitude: float) -> None:
    """The leader process's plain-float eq. 5-6 and |E| give the numpy law's bits (overflow included)."""
    rng = np.random.default_rng(int(np.log10(magnitude)) % 2**31)
    for _ in range(50):
        tip, target = rng.normal(size=3) * magnitude, rng.normal(size=3) * magnitude
        R_end = _random_rotation(rng)
        gain = float(rng.uniform(0.01, 2.0))
        with np.errstate(all="ignore"):
            error = tip_error(tip, target)
            u, norm = leader_term(R_end, error, gain), error_norm(error)
        fe = tip_error_floats(tip.tolist(), target.tolist())
        assert _same(error, fe)
        assert _same(u, leader_term_floats(R_end.reshape(9).tolist(), fe, gain))
        assert _same(np.float64(norm), np.float64(error_norm_floats(fe)))


# ---------------------------------------------------------------- eq. 37


@pytest.mark.parametrize(("gain", "gamma", "e_l"), [(0.764, 0.01, 2.0), (0.0382, 0.01, 5.0), (0.25, 0.01, 1.0),
                                                     (1.0, 1e-6, 1e3)])
def test_eq37_dwell_is_the_time_the_exponential_takes_to_reach_gamma(gain: float, gamma: float, e_l: float) -> None:
    """|E_l| e^{-K T_l} = gamma: T_l = -(1/K) log(gamma / |E_l|)."""
    t = dwell_time(gain, gamma, e_l)
    assert t > 0
    assert e_l * math.exp(-gain * t) == pytest.approx(gamma, rel=64 * EPS * max(1.0, gain * t))
    assert dwell_time(2 * gain, gamma, e_l) == pytest.approx(t / 2, rel=4 * EPS)  # twice the gain, half the dwell


def test_eq37_no_dwell_inside_the_ball() -> None:
    assert dwell_time(0.764, 0.01, 0.01) == 0.0
    assert dwell_time(0.764, 0.01, 0.005) == 0.0


# ---------------------------------------------------------------- eq. 7-9


def test_switcher_holds_a_waypoint_until_the_tip_is_strictly_inside_gamma() -> None:
    """Eq. 7-9: |E^(l)| < gamma switches to l+1 (the boundary itself does not); the last one is held."""
    wps = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    sw = Switcher(wps, 0.25)
    assert (sw.active, sw.reached, sw.done) == (0, 0, False)
    assert not sw.update([1.25, 0.0, 0.0])  # on the sphere |E| = gamma: not inside
    assert (sw.active, sw.reached) == (0, 0)
    assert sw.update([1.0, 0.2, 0.0])  # inside: switch
    assert (sw.active, sw.reached) == (1, 1)
    np.testing.assert_array_equal(sw.target, wps[1])
    assert sw.target_floats == [0.0, 1.0, 0.0]
    assert not sw.update([1.0, 0.2, 0.0])  # the new waypoint is far: hold it
    assert sw.update(np.array([0.0, 1.0, 0.1]))
    assert (sw.active, sw.reached, sw.done) == (2, 2, False)
    assert not sw.update([0.0, 0.0, 0.9])  # the last one reached: counted, held, no switch
    assert (sw.active, sw.reached, sw.done) == (2, 3, True)
    assert not sw.update([5.0, 5.0, 5.0])
    assert (sw.active, sw.reached) == (2, 3)


def test_switcher_takes_floats_and_arrays_alike() -> None:
    """Eq. 7-9's switch sees the same |E| from a tip as an array (the simulation) or as floats (the leader)."""
    waypoints = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for tip in ([1.0, 0.005, 0.0], np.array([1.0, 0.005, 0.0])):
        sw = Switcher(waypoints, 0.01)
        assert sw.update(tip) and (sw.active, sw.reached) == (1, 1)
        assert not sw.update(tip)


def test_one_waypoint_is_regulation() -> None:
    sw = Switcher(np.array([[-1.5, 3.5, 0.0]]), 0.01)
    assert not sw.update([-1.5, 3.5, 0.02])
    assert not sw.update([-1.5, 3.5, 0.001])  # reached, but there is no next one to switch to
    assert sw.done and sw.active == 0


# ---------------------------------------------------------------- the ASU trajectory


def test_densify_splits_every_edge_into_equal_pieces_no_longer_than_the_spacing() -> None:
    corners = np.array([[0.0, 0.0, 0.0], [2.5, 0.0, 0.0], [2.5, 0.3, 0.0], [2.5, 0.3, 1.0]])
    pts = densify(corners, 1.0)
    # edges of 2.5, 0.3 and 1.0: ceil -> 3, 1, 1 pieces (an edge exactly one spacing long is one piece)
    assert len(pts) == 1 + 3 + 1 + 1
    np.testing.assert_allclose(pts[:4, 0], [0.0, 2.5 / 3, 5.0 / 3, 2.5], rtol=2 * EPS)
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.max() <= 1.0 + 4 * EPS
    for c in corners:  # every corner is kept
        assert np.abs(pts - c).sum(axis=1).min() <= 4 * EPS


def test_densify_refuses_a_spacing_that_makes_too_many_points() -> None:
    with pytest.raises(WaypointError, match=f"more than the limit of {MAX_WAYPOINTS}"):
        densify(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]), 1e-5)


def test_asu_letters_fit_their_box_and_stay_within_reach() -> None:
    """The letters are 0.25 L high, 0.18 L wide, 0.07 L apart, centred on x = 0 with the baseline at 0.42 L."""
    L = 15.0
    corners = asu_corners(L)
    assert len(corners) == 5 + 6 + 4
    assert np.all(corners[:, 2] == 0.0)
    np.testing.assert_allclose([corners[:, 0].min(), corners[:, 0].max()], [-(3 * 0.18 + 2 * 0.07) * L / 2,
                                                                           (3 * 0.18 + 2 * 0.07) * L / 2])
    np.testing.assert_allclose([corners[:, 1].min(), corners[:, 1].max()], [0.42 * L, (0.42 + 0.25) * L])
    assert np.linalg.norm(corners, axis=1).max() < L  # a robot of length L reaches every point
    pts = asu(L, 1.0)
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).max() <= 1.0 + 1e-12
    np.testing.assert_array_equal(pts[0], corners[0])
    np.testing.assert_array_equal(pts[-1], corners[-1])


def test_the_last_waypoint_is_reached_once_however_long_the_tip_stays() -> None:
    """Eq. 7-9: ``reached`` counts waypoints whose ball the tip entered, so it never exceeds their number; a tip
    that stays in the last ball (regulation) reaches it once, and nothing switches."""
    sw = Switcher(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), 0.1)
    assert sw.update([1.0, 0.0, 0.0]) and (sw.active, sw.reached) == (1, 1)
    for _ in range(5):
        assert not sw.update([0.0, 1.0, 0.0])
    assert (sw.active, sw.reached, sw.done) == (1, 2, True)


def test_densify_cuts_an_edge_of_k_spacings_into_k_pieces() -> None:
    """The fewest equal pieces no longer than the spacing: ``ceil(|edge| / spacing)`` of the edge's true length.
    An edge whose length is k spacings only up to rounding (coordinates such as 0.1 and 0.4 are not exact) is
    k pieces, not k + 1."""
    for k in range(1, 31):
        a, b = 0.1, 0.1 + k * 0.1
        pts = densify(np.array([[a, 0.0, 0.0], [b, 0.0, 0.0]]), 0.1)
        assert len(pts) == k + 1, (k, b - a)
        np.testing.assert_allclose(np.diff(pts[:, 0]), (b - a) / k, rtol=0, atol=4 * EPS * b)  # ulps of the coordinates


def test_densify_counts_an_edge_shorter_than_the_spacing_as_a_piece_before_refusing() -> None:
    """The count checked against MAX_WAYPOINTS is the count made: ``1 + sum max(1, ceil(|edge| / spacing))``.
    A long edge of MAX_WAYPOINTS - 3 spacings and four short ones make MAX_WAYPOINTS + 2 points: refused,
    though the short edges' lengths add up to only two spacings."""
    long_end = float(MAX_WAYPOINTS - 3)
    corners = np.array([[0.0, 0.0, 0.0], [long_end, 0.0, 0.0], *[[long_end + 0.5 * j, 0.0, 0.0] for j in range(1, 5)]])
    with pytest.raises(WaypointError, match=f"more than the limit of {MAX_WAYPOINTS}"):
        densify(corners, 1.0)


def test_asu_letters_are_the_letters() -> None:
    """Each letter in its own box (origin at its lower left, w = 0.18 L wide, h = 0.25 L high):
    the A's legs run from its feet (0, 0) and (w, 0) to its apex (w/2, h), and its crossbar's ends lie on the
    legs at one height; the S is its own point reflection through its centre (w/2, h/2), traced backwards; the U
    its own mirror image in x = w/2, traced backwards."""
    L = 15.0
    w, h, gap = 0.18 * L, 0.25 * L, 0.07 * L
    corners = asu_corners(L)[:, :2]
    x0, y0 = -(3 * w + 2 * gap) / 2.0, 0.42 * L
    letters = [corners[:5], corners[5:11], corners[11:]]
    letters = [c - [x0 + k * (w + gap), y0] for k, c in enumerate(letters)]
    tol = 8 * EPS * L
    a, s, u = letters
    for c in letters:
        np.testing.assert_allclose([c[:, 0].min(), c[:, 0].max(), c[:, 1].min(), c[:, 1].max()], [0, w, 0, h],
                                   rtol=0, atol=tol)
    np.testing.assert_allclose(a[:3], [[0, 0], [w / 2, h], [w, 0]], rtol=0, atol=tol)

    def on_segment(q: Array, p0: Array, p1: Array) -> bool:
        d, e = p1 - p0, q - p0
        return abs(d[0] * e[1] - d[1] * e[0]) <= tol * L and -tol <= d @ e <= d @ d + tol

    assert on_segment(a[3], a[1], a[2]) and on_segment(a[4], a[0], a[1])  # the crossbar's ends on the legs
    assert abs(a[3, 1] - a[4, 1]) <= tol and tol < a[3, 1] < h - tol
    np.testing.assert_allclose(s + s[::-1], np.tile([w, h], (len(s), 1)), rtol=0, atol=tol)
    np.testing.assert_allclose(u[:, 0] + u[::-1, 0], w, rtol=0, atol=tol)
    np.testing.assert_allclose(u[:, 1], u[::-1, 1], rtol=0, atol=tol)


def test_a_waypoint_exactly_at_the_coordinate_limit_is_within_it() -> None:
    """A waypoint is refused when it lies farther than MAX_COORD from the base: one exactly that far (along an
    axis, or at (0.6, 0.8) of it, whose norm is exact) is not; the next float beyond it is."""
    ok = validate_waypoints(np.array([[MAX_COORD, 0.0, 0.0], [0.6 * MAX_COORD, 0.8 * MAX_COORD, 0.0]]))
    assert ok.shape == (2, 3)
    beyond = float(np.nextafter(MAX_COORD, math.inf))
    for point in ([beyond, 0.0, 0.0], [0.0, 0.6 * MAX_COORD, 0.8 * beyond]):
        with pytest.raises(WaypointError, match="lies farther than"):
            validate_waypoints(np.array([point]))
