"""``plant.rows`` (the plant's per-tick kinematics on float rows) equals the numpy kinematics bit for bit.

Equality is on the bytes of float64 values, so the sign of a zero counts.
Chains cover every branch of numpy's pairwise summation (under 8, one block
of 8..128, the recursive split above 128) and steps of every size: a turn of
0.1 rad or more in one step is numpy's (``rows.euler`` says None).
"""

from __future__ import annotations

import numpy as np
import pytest

from plant import rows
from plant.integrators import step
from plant.kinematics import COMPONENT_MIN, exp_so3, initial_state, relative_rotations, tip_position
from plant.topology import chain_links, sensed_rotations

SIZES = [1, 2, 5, 7, 8, 9, 15, 16, 17, 50, 127]


def _bits(values) -> bytes:
    return np.asarray(values, dtype=np.float64).tobytes()


def _random_chain(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    p = rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-3, 3, size=(n, 1))
    R = exp_so3(rng.standard_normal((n, 3)) * 2.0)
    return p, R


def _as_rows(p: np.ndarray, R: np.ndarray) -> tuple[list, list]:
    return p.tolist(), R.reshape(len(p), 9).tolist()


@pytest.mark.parametrize("n", [*SIZES, 128, 129, 200, 300])
def test_pairwise_sum_is_numpys(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(20):
        column = (rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-8, 8, size=(n, 3)))[:, 1]
        assert _bits(rows.pairwise_sum(column.tolist())) == _bits(np.add.reduce(column, axis=-1))
    zeros = np.full((n, 3), -0.0)[:, 1]  # a column of the (N, 3) chords, as tip_position sums it
    assert _bits(rows.pairwise_sum(zeros.tolist())) == _bits(np.add.reduce(zeros, axis=-1))


@pytest.mark.parametrize("n", SIZES)
def test_tip_and_relative_rotations_are_numpys(n: int) -> None:
    rng = np.random.default_rng(100 + n)
    for _ in range(5):
        p, R = _random_chain(n, rng)
        p_rows, r_rows = _as_rows(p, R)
        assert _bits(rows.tip(p_rows, r_rows)) == _bits(tip_position(p, R))
        assert _bits(rows.relative(r_rows)) == _bits(relative_rotations(R))


def test_bridged_sensed_rotation_is_numpys() -> None:
    p, R = _random_chain(6, np.random.default_rng(7))
    active = {1, 2, 5, 6}
    links = chain_links(6, active, bridge=True)
    want = sensed_rotations(R, relative_rotations(R), links)
    _, r_rows = _as_rows(p, R)
    assert _bits(rows.sensed(r_rows, links)) == _bits(want)


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("turn", [0.0, 1e-12, 1e-3, 0.05])
def test_euler_step_is_numpys(n: int, turn: float) -> None:
    """Every turn below the series' reach (|w dt| < 0.1) is stepped on rows, with numpy's bits."""
    rng = np.random.default_rng(1000 + n)
    dt = 0.01
    for _ in range(5):
        p, R = _random_chain(n, rng)
        v = rng.standard_normal((n, 3))
        w = rng.standard_normal((n, 3))
        w *= turn / dt / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-300)
        v[rng.integers(n)] = 0.0  # a segment held still
        w[rng.integers(n)] = 0.0
        want_p, want_R = step("euler", p, R, dt, lambda *_, v=v, w=w: (v, w))
        got = rows.euler(*_as_rows(p, R), dt, v.tolist(), w.tolist())
        assert got is not None
        assert _bits(got[0]) == _bits(want_p)
        assert _bits(got[1]) == _bits(want_R.reshape(n, 9))


def test_a_large_turn_is_left_to_numpy() -> None:
    p, R = _random_chain(3, np.random.default_rng(3))
    w = [[0.0, 0.0, 0.0], [0.0, 0.0, 10.0], [0.0, 0.0, 0.0]]  # 0.1 rad in a step of 0.01 s
    assert rows.euler(*_as_rows(p, R), 0.01, [[0.0] * 3] * 3, w) is None
    assert rows.euler(*_as_rows(p, R), 0.01, [[0.0] * 3] * 3, [[float("nan")] * 3] * 3) is None


def test_series_exp_is_the_rotation_it_approximates() -> None:
    """``exp_small`` (Taylor series to t^8) is a rotation about w by |w|, to round-off, up to its reach."""
    for w in ([0.0, 0.0, 0.0], [0.05, -0.03, 0.07], [0.0, 0.0, 0.0999], [1e-9, 0.0, -2e-9]):
        e = np.array(rows.exp_small(*w)).reshape(3, 3)
        th = float(np.linalg.norm(w))
        np.testing.assert_allclose(e.T @ e, np.eye(3), rtol=0, atol=8 * np.finfo(float).eps)
        np.testing.assert_allclose(e @ w, w, rtol=0, atol=8 * np.finfo(float).eps * max(th, 1e-300))
        assert abs(np.trace(e) - (1.0 + 2.0 * np.cos(th))) <= 8 * np.finfo(float).eps
    assert rows.exp_small(0.0, 0.0, 0.1) is None  # |w|^2 = 0.01: beyond the series' reach


def test_the_series_ends_exactly_where_numpys_does() -> None:
    """At |w|^2 exactly 0.01 numpy's ``exp_so3`` takes sin and cos, whose rounding the series does not share: the
    rows leave it to numpy; one ulp below, both take the series, bit for bit."""
    w = [0.03888016637260394, 0.034520610548565624, 0.08542048999035827]
    assert w[0] * w[0] + w[1] * w[1] + w[2] * w[2] == 0.01
    assert rows.exp_small(*w) is None
    below = [w[0], w[1], float(np.nextafter(w[2], 0.0))]
    assert _bits(rows.exp_small(*below)) == _bits(exp_so3(np.array([below]))[0].ravel())


def test_the_default_start_is_stepped_on_rows() -> None:
    p, R = initial_state(5, 1.0, 0.3)
    got = rows.euler(*_as_rows(p, R), 0.01, [[0.1, 0.2, 0.0]] * 5, [[0.0, 0.0, 0.3]] * 5)
    want_p, want_R = step("euler", p, R, 0.01, lambda *_: (np.tile([0.1, 0.2, 0.0], (5, 1)),
                                                          np.tile([0.0, 0.0, 0.3], (5, 1))))
    assert got is not None and _bits(got[0]) == _bits(want_p) and _bits(got[1]) == _bits(want_R.reshape(5, 9))


def test_all_finite() -> None:
    assert rows.all_finite([[1.0, 2.0], [3.0]])
    assert rows.all_finite([[1e308, -1e308, 1e308], [1e308]])  # the sum overflows; every value is finite
    assert rows.all_finite([[1e308, 1e308]])  # finite values whose sum overflows
    assert not rows.all_finite([[1.0, float("nan")]])
    assert not rows.all_finite([[float("inf"), -float("inf")]])


def test_rows_cover_only_the_broadcasting_path() -> None:
    """The plant takes rows only for chains the numpy kinematics runs on its broadcasting path: the rows
    copy that path's order of operations, not the component-major one."""
    from bus_config.defaults import ROWS_MAX

    assert ROWS_MAX < COMPONENT_MIN


@pytest.mark.parametrize("n", SIZES)
def test_null_turn_is_numpys(n: int) -> None:
    """Shape continuity's exact turn on rows: the same bits as ``kinematics.null_turn``, zero turns included."""
    from plant.kinematics import null_turn

    rng = np.random.default_rng(300 + n)
    for trial in range(5):
        p, R = _random_chain(n, rng)
        turns = rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-4, 1)
        turns[rng.random(n) < 0.3] = 0.0  # segments with no turn take the same operations
        if trial == 0:
            turns[:] = -0.0
        dt = 0.01
        got = rows.null_turn(*_as_rows(p, R), turns.tolist(), dt)
        big = (((turns * dt) ** 2).sum(axis=1) >= 0.01).any()
        if big:
            assert got is None  # beyond the series' range: numpy's
            continue
        want_p, want_R = null_turn(p, R, turns, dt)
        assert got is not None
        assert _bits(got[0]) == _bits(want_p) and _bits(got[1]) == _bits(want_R.reshape(n, 9))


def test_a_turn_beyond_the_series_range_is_left_to_numpy() -> None:
    p, R = _random_chain(3, np.random.default_rng(1))
    assert rows.null_turn(*_as_rows(p, R), [[0.0, 0.0, 10.0], [0.0] * 3, [0.0] * 3], 0.01) is None


@pytest.mark.parametrize("n", [2, 5, 15, 24])
def test_the_shape_figures_on_rows_are_numpys_to_a_few_ulps(n: int) -> None:
    from plant.kinematics import chord_lengths, chord_to_arc, junction_angles

    rng = np.random.default_rng(400 + n)
    for trial in range(10):
        p, R = _random_chain(n, rng)
        if trial % 2:
            p[:, 2] = 0.0  # planar chords: the offset is p_y itself
        p_rows, r_rows = _as_rows(p, R)
        bends = [rows.bend(q) for q in p_rows]
        np.testing.assert_allclose([rows.chord_length(q) for q in p_rows], chord_lengths(p), rtol=0, atol=0)
        np.testing.assert_allclose(bends, chord_to_arc(p)[1], rtol=4e-16, atol=4e-16)
        np.testing.assert_allclose(rows.junction_angles(p_rows, r_rows, bends), junction_angles(p, R),
                                   rtol=1e-13, atol=1e-13)
