"""The chain as rows of plain floats: the plant's per-tick kinematics without numpy.

For a short chain, numpy's per-call overhead is most of the cost of a tick.
These functions do, on Python floats, exactly the floating-point operations
of :mod:`plant.kinematics` and :func:`plant.integrators.euler_stages` for chains
under ``COMPONENT_MIN`` (the broadcasting path), in the same order, so they
give the same bits; ``tests/unit/plant/test_rows.py`` checks that against the numpy
functions.  A chord is a row ``[x, y, z]``; a frame is a row of its nine
entries, row-major.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise

from plant.kinematics import _COS_SERIES, _SERIES_THETA2, _SIN_SERIES

Row = list[float]
Rates = Sequence[Sequence[float]]  # a rate per segment (a command's: a tuple of three)
_PAIRWISE_BLOCK = 128  # numpy's PW_BLOCKSIZE


def pairwise_sum(xs: Row) -> float:
    """``numpy.add.reduce`` of a strided float64 run, bit for bit: the identity 0.0 plus numpy's
    pairwise sum of the run (so a sum of negative zeros is +0.0, as numpy's)."""
    return 0.0 + _pairwise(xs)


def _pairwise(xs: Row) -> float:
    """numpy's pairwise summation: a plain loop under 8, eight accumulators up to 128, halves above."""
    n = len(xs)
    if n < 8:
        total = 0.0
        for x in xs:
            total += x
        return total
    if n <= _PAIRWISE_BLOCK:
        acc = xs[:8]
        i = 8
        whole = n - n % 8
        while i < whole:
            for j in range(8):
                acc[j] += xs[i + j]
            i += 8
        total = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))
        for x in xs[i:]:
            total += x
        return total
    half = n // 2
    half -= half % 8
    return _pairwise(xs[:half]) + _pairwise(xs[half:])


def global_chord(p: Row, r: Row) -> Row:
    """``R_i p_i`` (eq. 21's terms), as ``kinematics.matvec``: ``(m0 p0 + m1 p1) + m2 p2`` per row."""
    p0, p1, p2 = p
    return [r[0] * p0 + r[1] * p1 + r[2] * p2, r[3] * p0 + r[4] * p1 + r[5] * p2, r[6] * p0 + r[7] * p1 + r[8] * p2]


def tip(p_rows: list[Row], r_rows: list[Row]) -> Row:
    """Eq. 21: the sum of the global chords, each component summed as ``kinematics.tip_position`` sums it."""
    chords = [global_chord(p, r) for p, r in zip(p_rows, r_rows, strict=True)]
    return [pairwise_sum([c[k] for c in chords]) for k in range(3)]


def times(a: Row, b: Row) -> Row:
    """``a b`` of two frames, as ``kinematics.matmul``: ``(ai0 b0j + ai1 b1j) + ai2 b2j``."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return [a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8]


def transpose_times(a: Row, b: Row) -> Row:
    """``a^T b`` of two frames, as ``kinematics.matTmul``: ``(a0i b0j + a1i b1j) + a2i b2j``."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    return times([a0, a3, a6, a1, a4, a7, a2, a5, a8], b)


def relative(r_rows: list[Row]) -> list[Row]:
    """``rel_i = R_{i-1}^T R_i``, ``rel_1 = R_1`` (``kinematics.relative_rotations``)."""
    return [list(r_rows[0])] + [transpose_times(a, b) for a, b in pairwise(r_rows)]


def sensed(r_rows: list[Row], links: dict) -> list[Row]:
    """``rel_i`` as segment i senses it (``topology.sensed_rotations``): across a bridged gap,
    relative to its announced predecessor j, ``R_j^T R_i``."""
    rel = relative(r_rows)
    for i, link in links.items():
        if link.prev and link.prev != i - 1:
            rel[i - 1] = transpose_times(r_rows[link.prev - 1], r_rows[i - 1])
    return rel


def _horner(t2: float, coeffs: tuple[float, ...]) -> float:
    """``kinematics._horner`` on one value: ``c0 + t2 (c1 + t2 (...))`` in its order of operations."""
    out = t2 * coeffs[-1]
    for c in coeffs[-2:0:-1]:
        out = (out + c) * t2
    return out + coeffs[0]


def exp_small(w0: float, w1: float, w2: float) -> Row | None:
    """``kinematics.exp_so3`` (Rodrigues) for one rotation vector, or None beyond the series' range.

    Only the series branch (``|w|^2 < 0.01``) is done here; a larger rotation in
    one step goes back to numpy, whose ``sin`` need not round as ``math.sin``.
    """
    s0, s1, s2 = w0 * w0, w1 * w1, w2 * w2
    t2 = s0 + s1 + s2
    if not t2 < _SERIES_THETA2:
        return None
    a, b = _horner(t2, _SIN_SERIES), _horner(t2, _COS_SERIES)
    q01, q02, q12 = w0 * w1 * b, w0 * w2 * b, w1 * w2 * b
    a0, a1, a2 = a * w0, a * w1, a * w2
    return [1.0 - (s1 + s2) * b, q01 - a2, q02 + a1,
            q01 + a2, 1.0 - (s0 + s2) * b, q12 - a0,
            q02 - a1, q12 + a0, 1.0 - (s0 + s1) * b]


def euler(p_rows: list[Row], r_rows: list[Row], dt: float, v_rows: Rates, w_rows: Rates
          ) -> tuple[list[Row], list[Row]] | None:
    """One explicit Euler step, ``p += v dt`` and ``R <- R exp(hat(w dt))`` (``integrators.euler_stages``).

    None if some segment turns by 0.1 rad or more in the step (numpy takes that step).
    """
    p_next, r_next = [], []
    for p, r, v, w in zip(p_rows, r_rows, v_rows, w_rows, strict=True):
        e = exp_small(w[0] * dt, w[1] * dt, w[2] * dt)
        if e is None:
            return None
        p_next.append([p[0] + dt * v[0], p[1] + dt * v[1], p[2] + dt * v[2]])
        r_next.append(times(r, e))
    return p_next, r_next


def null_turn(p_rows: list[Row], r_rows: list[Row], turns: Rates, dt: float
              ) -> tuple[list[Row], list[Row]] | None:
    """``kinematics.null_turn`` bit for bit: frame i turned by ``exp(hat(w_i dt))`` and its chord by the inverse,
    every segment (a zero turn too) by the same operations; None if some turn is beyond the series' range."""
    p_next, r_next = [], []
    for p, r, w in zip(p_rows, r_rows, turns, strict=True):
        s0, s1, s2 = w[0] * dt, w[1] * dt, w[2] * dt
        e, inverse = exp_small(s0, s1, s2), exp_small(-s0, -s1, -s2)
        if e is None or inverse is None:
            return None
        p_next.append(global_chord(p, inverse))  # matvec(exp(-step), p), in matvec's order
        r_next.append(times(r, e))
    return p_next, r_next


# ---------------------------------------------------------------- the shape (plant.robot.ShapeWatch's figures)
# These follow plant.kinematics' formulas with math's functions: the same values to a few ulps, not the
# same bits (numpy's atan2 and hypot need not round as math's); they feed only the watch's figures.


def chord_length(p: Row) -> float:
    """``|p_i|`` (``kinematics.chord_lengths``)."""
    return math.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2])


def bend(p: Row) -> float:
    """The signed bend ``a_i = 2 atan2(offset, p_x)`` of a chord (``kinematics.chord_to_arc``)."""
    offset = p[1] if p[2] == 0.0 else math.hypot(p[1], p[2])
    return 2.0 * math.atan2(offset, p[0])


def arc_end_tangent(p: Row, r: Row, a: float) -> Row:
    """The global unit tangent at the end of arc i of bend ``a`` (``kinematics.arc_end_tangent``)."""
    phi = 0.0 if p[2] == 0.0 else math.atan2(p[2], p[1])
    c, s, ca, sa = math.cos(phi), math.sin(phi), math.cos(a), math.sin(a)
    return global_chord([ca, c * sa, s * sa], r)


def junction_angles(p_rows: list[Row], r_rows: list[Row], bends: list[float]) -> list[float]:
    """The angle between each arc's end tangent and the next arc's base tangent (``kinematics.junction_angles``)."""
    out = []
    for k in range(len(p_rows) - 1):
        e0, e1, e2 = arc_end_tangent(p_rows[k], r_rows[k], bends[k])
        nxt = r_rows[k + 1]
        b0, b1, b2 = nxt[0], nxt[3], nxt[6]  # frame x of segment k + 1
        c0, c1, c2 = e1 * b2 - e2 * b1, e2 * b0 - e0 * b2, e0 * b1 - e1 * b0
        out.append(math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), e0 * b0 + e1 * b1 + e2 * b2))
    return out


def all_finite(rows: list[Row]) -> bool:
    """Whether every value is finite (a NaN or an infinity makes the sum non-finite)."""
    return math.isfinite(sum(map(sum, rows))) or all(math.isfinite(x) for row in rows for x in row)
