"""The consensus law (eq. 3-4) against its definition, and its three implementations against each other.

* eq. 4: ``G_i^+`` in closed form is numpy's pseudo-inverse of ``G_i = [I, -hat(p_i)]``; ``G_i G_i^+ = I``, so
  the chord moves as ``d(R_i p_i)/dt = R_i u_i``;
* eq. 3: ``R_i u_i = sum_j (R_j p_j - R_i p_i)`` over the live neighbours, computed here from global chords,
  plus ``-K E`` at the end segment;
* the chain form (``chain_rates``, both of its paths), the per-segment form (``segment_command``) and the
  agents' plain-float form (``segment_command_floats``) give the same bits.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant.kinematics import exp_so3, relative_rotations
from segment_agent.law import (
    COMPONENT_MIN,
    NeighbourMsg,
    chain_inputs,
    chain_rates,
    consensus_input,
    g_matrix,
    pinv_matrix,
    pinv_rates,
    segment_command,
)
from segment_agent.local_law import segment_command_floats
from tip_leader.law import leader_term

Array = np.ndarray
EPS = np.finfo(float).eps
BIG = COMPONENT_MIN  # from here on chains take the component-major path
SIZES = [1, 2, 7, BIG, BIG + 75]  # small chains: the broadcasting path; the last two the component-major one


def _same(a: Array, b: Array) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


def _hat(w: Array) -> Array:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _rotation(axis_angle: Array) -> Array:
    """Rodrigues, written here independently of plant.kinematics."""
    th = float(np.linalg.norm(axis_angle))
    if th == 0.0:
        return np.eye(3)
    K = _hat(axis_angle / th)
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def _random_rotations(rng: np.random.Generator, n: int) -> Array:
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    return q * np.sign(np.linalg.det(q))[:, None, None]


def _random_chain(rng: np.random.Generator, n: int) -> tuple[Array, Array, Array]:
    p = rng.normal(size=(n, 3)) * rng.uniform(0.1, 2.0, size=(n, 1))
    R = _random_rotations(rng, n)
    term = leader_term(R[-1], rng.normal(size=3), 0.764)
    return p, R, term


def _floats(p: Array, rel: Array, prev: tuple[Array, Array] | None, nxt: tuple[Array, Array] | None,
            term: Array | None) -> tuple[list[float], list[float]]:
    """``segment_command_floats`` of numpy inputs, as an agent gets them off the wire (lists of floats)."""
    def msg(m: tuple[Array, Array] | None) -> tuple[list[float], list[float]] | None:
        return None if m is None else (m[0].tolist(), m[1].reshape(9).tolist())

    return segment_command_floats(p.tolist(), rel.reshape(9).tolist(), msg(prev), msg(nxt),
                                  None if term is None else term.tolist())


# ---------------------------------------------------------------- eq. 4


coord = st.floats(min_value=-500.0, max_value=500.0, allow_nan=False, allow_infinity=False)
small = st.floats(min_value=-1e-3, max_value=1e-3, allow_nan=False, allow_infinity=False)
vec = st.one_of(st.tuples(coord, coord, coord), st.tuples(coord, coord, st.just(0.0)), st.tuples(small, small, small))
uvec = st.tuples(*(st.floats(min_value=-10.0, max_value=10.0, allow_nan=False),) * 3)
rotvec = st.tuples(*(st.floats(min_value=-4.0, max_value=4.0, allow_nan=False),) * 3)


@settings(max_examples=300, deadline=None)
@given(p=vec, u=uvec, w=rotvec)
def test_eq4_closed_form_pseudo_inverse_and_chord_rate(p: tuple, u: tuple, w: tuple) -> None:
    p, u = np.array(p), np.array(u)
    G = g_matrix(p)
    np.testing.assert_array_equal(G, np.hstack((np.eye(3), -_hat(p))))
    Gp = np.linalg.pinv(G)  # numpy's SVD pseudo-inverse: the minimum-norm solution
    # G^+ = G^T (G G^T)^-1 has entries of size 1/|p| at most; SVD and closed form agree to a few ulps of 1
    np.testing.assert_allclose(pinv_matrix(p), Gp, rtol=0, atol=1e-12)
    v, omega = pinv_rates(p, u)
    scale = max(1.0, float(np.abs(u).max()))
    np.testing.assert_allclose(np.concatenate((v, omega)), Gp @ u, rtol=0, atol=1e-12 * scale)
    # G G^+ = I: v + omega x p = u, so Gpdot_i = d/dt (R p) = R (omega x p + v) = R u
    R = _rotation(np.array(w))
    np.testing.assert_allclose(R @ (v + np.cross(omega, p)), R @ u, rtol=0, atol=1e-12 * scale)


def test_eq4_chord_rate_by_finite_difference() -> None:
    """The same fact through the plant's own update: (R exp(hat(omega) h)(p + v h) - R p) / h -> R u.

    The difference quotient is off by O(h) (the second-order terms of the update, |omega| |v| h and
    |omega|^2 |p| h) plus the round-off of a difference over h (|p| eps / h).
    """
    rng = np.random.default_rng(11)
    h = 1e-6
    for _ in range(20):
        p = rng.normal(size=3) * 2
        u = rng.normal(size=3)
        R = _rotation(rng.normal(size=3))
        v, omega = pinv_rates(p, u)
        fd = (R @ exp_so3(omega * h) @ (p + v * h) - R @ p) / h
        wn, vn, pn = (float(np.linalg.norm(x)) for x in (omega, v, p))
        bound = h * (wn * vn + wn * wn * pn) + 8 * EPS * (1 + pn) / h
        assert np.abs(fd - R @ u).max() <= bound


# ---------------------------------------------------------------- eq. 3


def _eq3_global(p: Array, R: Array, i: int, live: Array, term: Array | None, end: int) -> Array:
    """R_i u_i = sum over live neighbours j of (R_j p_j - R_i p_i), plus R_i (-R_N^T K E) at the end."""
    gp = np.einsum("nij,nj->ni", R, p)
    out = np.zeros(3)
    for j in (i - 1, i + 1):
        if 0 <= j < len(p) and live[j]:
            out += gp[j] - gp[i]
    if term is not None and i == end:
        out += R[i] @ term
    return out


@pytest.mark.parametrize("n", [2, 3, 6])
def test_eq3_is_the_sum_of_chord_differences_in_the_global_frame(n: int) -> None:
    """Every implementation's u_i = v_i + omega_i x p_i, seen globally, is eq. 3 computed from global chords."""
    rng = np.random.default_rng(40 + n)
    for trial in range(6):
        p, R, term = _random_chain(rng, n)
        rel = relative_rotations(R)
        live = np.ones(n, dtype=bool) if trial == 0 else rng.random(n) > 0.3
        live[-1] = live[-1] or not live.any()
        end = int(np.flatnonzero(live)[-1])
        v, w = chain_rates(p, rel, term, live=live, term_index=end)
        for i in np.flatnonzero(live):
            want = _eq3_global(p, R, i, live, term, end)
            scale = 1.0 + float(np.abs(want).max())
            u_chain = v[i] + np.cross(w[i], p[i])
            np.testing.assert_allclose(R[i] @ u_chain, want, rtol=0, atol=64 * EPS * scale * (1 + p[i] @ p[i]))
            prev = (p[i - 1], rel[i - 1]) if i > 0 and live[i - 1] else None
            nxt = (p[i + 1], rel[i + 1]) if i + 1 < n and live[i + 1] else None
            fv, fw = _floats(p[i], rel[i], prev, nxt, term if i == end else None)
            u_floats = np.array(fv) + np.cross(fw, p[i])
            np.testing.assert_allclose(R[i] @ u_floats, want, rtol=0, atol=64 * EPS * scale * (1 + p[i] @ p[i]))


def test_eq3_input_of_one_segment_by_hand() -> None:
    """Two neighbours, their chords in my frame, and the term: u = (rel^T p_prev - p) + (rel_next p_next - p) + t."""
    rng = np.random.default_rng(5)
    p, p_prev, p_next, term = rng.normal(size=(4, 3))
    rel, rel_next = _random_rotations(rng, 2)
    u = consensus_input(p, rel, NeighbourMsg(p_prev, np.eye(3)), NeighbourMsg(p_next, rel_next), term)
    np.testing.assert_allclose(u, (rel.T @ p_prev - p) + (rel_next @ p_next - p) + term, rtol=0, atol=32 * EPS)
    alone = consensus_input(p, rel, None, None, None)
    assert _same(alone, np.zeros(3))  # no neighbour, no term: no input
    np.testing.assert_allclose(consensus_input(p, rel, None, None, term), term, rtol=0, atol=0)


def test_consensus_is_an_equilibrium_and_the_input_points_to_it() -> None:
    """Equal global chords (Gp_i = Gp_j, eq. 33) give u = 0; a chord longer than its neighbours' shrinks."""
    rng = np.random.default_rng(6)
    R = _random_rotations(rng, 4)
    c = rng.normal(size=3)
    p = np.stack([R[i].T @ c for i in range(4)])  # every global chord is c
    v, w = chain_rates(p, relative_rotations(R), None)
    assert np.abs(v).max() <= 16 * EPS * np.abs(c).max() and np.abs(w).max() <= 16 * EPS * np.abs(c).max()
    p2 = p.copy()
    p2[1] = 2.0 * p[1]  # segment 2 twice as long as its neighbours, same direction
    v2, w2 = chain_rates(p2, relative_rotations(R), None)
    assert v2[1] @ p2[1] < 0  # it moves back along its own chord
    np.testing.assert_allclose(R[1] @ (v2[1] + np.cross(w2[1], p2[1])), -2 * R[1] @ p[1], rtol=1e-12)


# ---------------------------------------------------------------- the three forms, bit for bit


def _per_segment_rates(p: Array, rel: Array, term: Array | None, live: Array,
                       term_index: int) -> tuple[list[Array | None], list[Array | None]]:
    """Eq. 3-4 segment by segment, each from its own ``p_i``, ``rel_i`` and its live neighbours' messages."""
    n = len(p)
    vs: list[Array | None] = []
    ws: list[Array | None] = []
    for i in range(n):
        if not live[i]:
            vs.append(None)
            ws.append(None)
            continue
        prev = NeighbourMsg(p[i - 1].copy(), rel[i - 1].copy()) if i > 0 and live[i - 1] else None
        nxt = NeighbourMsg(p[i + 1].copy(), rel[i + 1].copy()) if i + 1 < n and live[i + 1] else None
        v, w = segment_command(p[i].copy(), rel[i].copy(), prev, nxt, term if i == term_index else None)
        vs.append(v)
        ws.append(w)
    return vs, ws


@pytest.mark.parametrize("n", SIZES)
def test_chain_rates_equal_segment_command_all_live(n: int) -> None:
    rng = np.random.default_rng(1000 + n)
    for _ in range(3):
        p, R, term = _random_chain(rng, n)
        rel = relative_rotations(R)
        v, w = chain_rates(p, rel, term)
        vs, ws = _per_segment_rates(p, rel, term, np.ones(n, dtype=bool), n - 1)
        for i in range(n):
            assert _same(v[i], vs[i]), i
            assert _same(w[i], ws[i]), i


@pytest.mark.parametrize("n", SIZES)
def test_chain_rates_equal_segment_command_with_dead_segments(n: int) -> None:
    rng = np.random.default_rng(2000 + n)
    for trial in range(4):
        p, R, term = _random_chain(rng, n)
        rel = relative_rotations(R)
        live = rng.random(n) > 0.3
        if trial == 0:
            live[-1] = False  # the end segment is dead: the leader term goes to the last live one
        if not live.any():
            live[0] = True
        k = int(np.flatnonzero(live)[-1])
        v, w = chain_rates(p, rel, term, live=live, term_index=k)
        u = chain_inputs(p, rel, term, live=live, term_index=k)
        vs, ws = _per_segment_rates(p, rel, term, live, k)
        for i in range(n):
            if live[i]:
                assert _same(v[i], vs[i]), i
                assert _same(w[i], ws[i]), i
            else:  # a dead segment has no input and no rates
                assert not np.any(u[i]) and not np.any(v[i]) and not np.any(w[i]), i


@pytest.mark.parametrize("magnitude", [1e-300, 1e-8, 1.0, 1e3, 1e120, 1e200], ids=lambda m: f"{m:g}")
def test_float_law_equals_numpy_law(magnitude: float) -> None:
    """The agents' plain-float law gives segment_command's bits, for every mix of neighbours and term.

    The magnitudes reach underflow and overflow (inf, then nan), whose bits must agree too.
    """
    rng = np.random.default_rng(int(-np.log10(magnitude) * 7) % 2**31)
    for trial in range(40):
        p, R, term = _random_chain(rng, 3)
        p = p * magnitude * rng.uniform(0.5, 2.0)
        rel = relative_rotations(R)
        term = term * magnitude
        for mask in range(8):
            has_prev, has_next, has_term = mask & 1, mask & 2, mask & 4
            prev = NeighbourMsg(p[0].copy(), rel[0].copy()) if has_prev else None
            nxt = NeighbourMsg(p[2].copy(), rel[2].copy()) if has_next else None
            lead = term if has_term else None
            with np.errstate(all="ignore"):  # overflow is part of the comparison
                v, w = segment_command(p[1].copy(), rel[1].copy(), prev, nxt, lead)
            fv, fw = _floats(p[1], rel[1], (p[0], rel[0]) if has_prev else None,
                             (p[2], rel[2]) if has_next else None, lead)
            assert _same(v, fv), (trial, mask)
            assert _same(w, fw), (trial, mask)
            assert all(type(x) is float for x in fv + fw)


@pytest.mark.parametrize("n", [3, BIG])
def test_a_dead_segment_takes_no_part_whatever_its_state_or_the_leaders_term(n: int) -> None:
    """Eq. 3 sums over live neighbours only, so a dead segment's own state (here not even a number) enters no
    one's input, and a dead segment has no input and no rates, even when the leader's term is addressed to it
    (the default: segment N, here dead).  Every live segment's rates are those of the same chain with the dead
    segments' states replaced by anything else."""
    rng = np.random.default_rng(3000 + n)
    p, R, term = _random_chain(rng, n)
    rel = relative_rotations(R)
    live = np.ones(n, dtype=bool)
    live[[1, n - 1]] = False
    v_ref, w_ref = chain_rates(p, rel, None, live=live)  # no term: the live segments' rates without it
    p_bad, rel_bad = p.copy(), rel.copy()
    p_bad[~live], rel_bad[~live] = np.nan, np.nan
    u = chain_inputs(p_bad, rel_bad, term, live=live)
    v, w = chain_rates(p_bad, rel_bad, term, live=live)
    assert not np.any(u[~live]) and not np.any(v[~live]) and not np.any(w[~live])
    assert _same(v[live], v_ref[live]) and _same(w[live], w_ref[live])
