"""Kinematics of the multi-segment PCC robot: frames, chords, tip, soft arcs.

Every function is pure and works on numpy arrays with any leading batch
shape, so one segment (shape ``(3,)``) and a whole robot (shape ``(N, 3)``)
go through the same floating-point operations.  That sameness is what makes
the distributed lockstep run equal the in-process simulation bit for bit.

Conventions: segments 1..N are rows 0..N-1; ``p`` is the chord of each
segment in its own frame (the paper's ``ip_i``); ``R`` is the global
orientation of each frame; lengths are cm, angles rad.
"""

from __future__ import annotations

import math
import sys
import threading
from typing import Any

import numpy as np

from bus_config import defaults as D

Array = np.ndarray

_SMALL_ANGLE = 1e-6

# Chains of at least this many segments take the component-major path: results are
# written into buffers laid out (3, N) or (3, 3, N) and returned as (N, 3) or
# (N, 3, 3) views, so every component is one contiguous run over the chain and
# each step is a handful of SIMD loops.  The elementwise operations and their
# order are exactly those of the broadcasting path, so both give the same bits.
COMPONENT_MIN = D.COMPONENT_MIN


_VEC, _MAT = (3,), (3, 3)


def _chain_len(arrays: tuple[Array, ...], tails: tuple[tuple[int, ...], ...]) -> int:
    """N if the arrays are float64 chains of shapes ``(N, *tail)`` with N >= COMPONENT_MIN, else 0."""
    n = arrays[0].shape[0] if arrays[0].ndim else 0
    if n < COMPONENT_MIN:
        return 0
    for a, tail in zip(arrays, tails, strict=True):
        if a.shape != (n, *tail) or a.dtype != np.float64:
            return 0
    return n


_pools = threading.local()
_POOL_DEPTH = 8
#: A pooled buffer, mutable: [raw array, its aligned run, raw's reference count when only the pool holds it].
_PoolEntry = list[Any]


def aligned(lead: tuple[int, ...], n: int) -> Array:
    """An empty float64 array ``lead + (n,)`` whose length-n rows each start on a 64-byte line.

    SIMD loops store about twice as fast into aligned rows.  The memory is
    recycled: a buffer handed out before is reused once no array refers to
    it any more (CPython reference counts), which spares the page faults of
    fresh large arrays on every step.
    """
    width = -(-n // 8) * 8
    count = width * math.prod(lead)
    return _recycled(count)[:count].reshape(*lead, width)[..., :n]


def _recycled(count: int) -> Array:
    """A 64-byte aligned float64 run of ``count`` that nobody else references (this thread's pool)."""
    pools: dict[int, list[_PoolEntry]] | None = getattr(_pools, "by_size", None)
    if pools is None:
        pools = _pools.by_size = {}
    pool = pools.get(count)
    if pool is None:
        if len(pools) >= 32:
            pools.clear()
        pool = pools[count] = []
    for entry in pool:
        if sys.getrefcount(entry[0]) == entry[2]:
            return entry[1]
    raw = np.empty(count + 8)
    start = (-raw.ctypes.data % 64) // 8
    run = raw[start : start + count]
    if len(pool) < _POOL_DEPTH:
        entry = [raw, run, 0]
        pool.append(entry)
        del raw
        entry[2] = sys.getrefcount(entry[0])  # the count when only the pool refers to it
    return run


def vec_buffer(n: int) -> Array:
    """An empty (N, 3) array whose three components are each contiguous."""
    return aligned((3,), n).T


def mat_buffer(n: int) -> Array:
    """An empty (N, 3, 3) array whose nine entries are each contiguous."""
    return aligned((3, 3), n).transpose(2, 0, 1)


def _sum3(out: Array, x0: Array, y0: Array, x1: Array, y1: Array, x2: Array, y2: Array, tmp: Array) -> None:
    """``out = (x0 y0 + x1 y1) + x2 y2`` elementwise, the order of every product below."""
    np.multiply(x0, y0, out=out)
    np.multiply(x1, y1, out=tmp)
    np.add(out, tmp, out=out)
    np.multiply(x2, y2, out=tmp)
    np.add(out, tmp, out=out)


def _rows(m: Array) -> Array:
    """``(N, 3, 3)`` as ``(3, 3, N)``: entry ``[i, j]`` is the run over the chain (a view)."""
    return m.transpose(1, 2, 0)


def _matmul_into(out: Array, a: Array, b: Array, transpose_a: bool) -> None:
    """``out = a @ b`` (or ``a.T @ b``) for chains, one output row (three entries) per pass."""
    A = _rows(a).transpose(1, 0, 2) if transpose_a else _rows(a)
    B, C = _rows(b), _rows(out)
    tmp = aligned((3,), out.shape[0])
    for i in range(3):
        _sum3(C[i], A[i, 0], B[0], A[i, 1], B[1], A[i, 2], B[2], tmp)


def matvec(m: Array, v: Array) -> Array:
    """``m @ v`` over leading batch dims, in a fixed summation order."""
    n = _chain_len((m, v), (_MAT, _VEC))
    if not n:
        return m[..., :, 0] * v[..., None, 0] + m[..., :, 1] * v[..., None, 1] + m[..., :, 2] * v[..., None, 2]
    M, out = _rows(m), vec_buffer(n)
    _sum3(out.T, M[:, 0], v[:, 0], M[:, 1], v[:, 1], M[:, 2], v[:, 2], aligned((3,), n))
    return out


def matmul(a: Array, b: Array) -> Array:
    """``a @ b`` for stacks of 3x3 matrices, in a fixed summation order."""
    n = _chain_len((a, b), (_MAT, _MAT))
    if not n:
        return (
            a[..., :, 0, None] * b[..., None, 0, :]
            + a[..., :, 1, None] * b[..., None, 1, :]
            + a[..., :, 2, None] * b[..., None, 2, :]
        )
    out = mat_buffer(n)
    _matmul_into(out, a, b, transpose_a=False)
    return out


def matTmul(a: Array, b: Array) -> Array:
    """``a.T @ b`` for stacks of 3x3 matrices, in a fixed summation order."""
    n = _chain_len((a, b), (_MAT, _MAT))
    if not n:
        return (
            a[..., 0, :, None] * b[..., None, 0, :]
            + a[..., 1, :, None] * b[..., None, 1, :]
            + a[..., 2, :, None] * b[..., None, 2, :]
        )
    out = mat_buffer(n)
    _matmul_into(out, a, b, transpose_a=True)
    return out


def dot(a: Array, b: Array) -> Array:
    """Row-wise dot product in a fixed order."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def cross(a: Array, b: Array) -> Array:
    """Row-wise cross product."""
    n = _chain_len((a, b), (_VEC, _VEC))
    if n:
        out = vec_buffer(n)
        np.subtract(a[:, 1] * b[:, 2], a[:, 2] * b[:, 1], out=out[:, 0])
        np.subtract(a[:, 2] * b[:, 0], a[:, 0] * b[:, 2], out=out[:, 1])
        np.subtract(a[:, 0] * b[:, 1], a[:, 1] * b[:, 0], out=out[:, 2])
        return out
    return np.stack(
        (
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ),
        axis=-1,
    )


def hat(w: Array) -> Array:
    """Skew matrix with ``hat(w) @ x == cross(w, x)``."""
    z = np.zeros_like(w[..., 0])
    return np.stack(
        (
            np.stack((z, -w[..., 2], w[..., 1]), axis=-1),
            np.stack((w[..., 2], z, -w[..., 0]), axis=-1),
            np.stack((-w[..., 1], w[..., 0], z), axis=-1),
        ),
        axis=-2,
    )


# exp_so3 evaluates a = sin(t)/t and b = (1 - cos t)/t^2 by their Taylor series while
# t^2 < _SERIES_THETA2 (t < 0.1): the first omitted terms are below 3e-18, under half an
# ulp of a and b, and the series has no cancellation near t = 0.  Beyond, the trig forms.
_SERIES_THETA2 = 0.01
_SIN_SERIES = (1.0, -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0)  # sin(t)/t in t^2
_COS_SERIES = (0.5, -1.0 / 24.0, 1.0 / 720.0, -1.0 / 40320.0, 1.0 / 3628800.0)  # (1 - cos t)/t^2 in t^2


def _horner(out: Array, t2: Array, coeffs: tuple[float, ...]) -> None:
    """``out = c0 + t2 (c1 + t2 (c2 + ...))`` elementwise."""
    np.multiply(t2, coeffs[-1], out=out)
    for c in coeffs[-2:0:-1]:
        out += c
        out *= t2
    out += coeffs[0]


def exp_so3(w: Array) -> Array:
    """SO(3) exponential map ``exp(hat(w)) = I + a K + b K^2`` (Rodrigues), safe at ``w = 0``.

    One set of elementwise formulas for any batch shape; a chain of at least
    ``COMPONENT_MIN`` rotations is laid out component-major (see ``mat_buffer``).
    """
    n = _chain_len((w,), (_VEC,))
    if n:
        out, work = mat_buffer(n), aligned((8,), n)
    else:
        batch = np.shape(w)[:-1]
        out, work = np.empty((*batch, 3, 3)), np.empty((8, *batch))
    _rodrigues_into(out, w[..., 0], w[..., 1], w[..., 2], [work[i, ...] for i in range(8)])
    return out


def _rodrigues_into(out: Array, w0: Array, w1: Array, w2: Array, work: list[Array]) -> None:
    """Entries of ``I + a K + b K^2`` with ``K = hat(w)`` and ``K^2 = w w^T - |w|^2 I``."""
    s0, s1, s2, t2, a, b, q, aw = work
    np.multiply(w0, w0, out=s0)
    np.multiply(w1, w1, out=s1)
    np.multiply(w2, w2, out=s2)
    np.add(s0, s1, out=t2)
    t2 += s2
    small = t2 < _SERIES_THETA2
    _horner(a, t2, _SIN_SERIES)
    _horner(b, t2, _COS_SERIES)
    if not small.all():
        with np.errstate(divide="ignore", invalid="ignore"):
            theta = np.sqrt(t2)
            half = 0.5 * theta
            sinc_half = np.sin(half) / half
            np.copyto(a, np.sin(theta) / theta, where=~small)
            np.copyto(b, 0.5 * (sinc_half * sinc_half), where=~small)
    for i, (x, y) in enumerate(((s1, s2), (s0, s2), (s0, s1))):  # E_ii = 1 - b (|w|^2 - w_i^2)
        np.add(x, y, out=q)
        q *= b
        np.subtract(1.0, q, out=out[..., i, i])
    for i, j, w_l, a_sign in ((0, 1, w2, -1), (0, 2, w1, 1), (1, 2, w0, -1)):  # b w_i w_j +- a w_l
        np.multiply((w0, w1)[i], (w1, w2)[j - 1], out=q)
        q *= b
        np.multiply(a, w_l, out=aw)
        upper, lower = (np.add, np.subtract) if a_sign > 0 else (np.subtract, np.add)
        upper(q, aw, out=out[..., i, j])
        lower(q, aw, out=out[..., j, i])


def rotz(theta: Array | float) -> Array:
    """Rotation about z by ``theta`` (the planar frames ``R_i = Rz(theta_i)``)."""
    t = np.asarray(theta, dtype=float)
    c, s = np.cos(t), np.sin(t)
    z, o = np.zeros_like(t), np.ones_like(t)
    return np.stack(
        (np.stack((c, -s, z), axis=-1), np.stack((s, c, z), axis=-1), np.stack((z, z, o), axis=-1)),
        axis=-2,
    )


def arc_to_chord(length: Array | float, bend: Array | float) -> Array:
    """Eq. 1: chord of a planar constant-curvature arc in its base frame.

    ``p = L [sin a / a, (1 - cos a) / a, 0]``, with the series at ``a -> 0``.
    """
    L = np.asarray(length, dtype=float)
    a = np.asarray(bend, dtype=float)
    small = np.abs(a) < _SMALL_ANGLE
    safe = np.where(small, 1.0, a)
    sx = np.where(small, 1.0 - a * a / 6.0, np.sin(safe) / safe)
    sy = np.where(small, a / 2.0 - a**3 / 24.0, 2.0 * np.sin(safe / 2.0) ** 2 / safe)  # = (1 - cos a)/a
    L, sx, sy = np.broadcast_arrays(L, sx, sy)
    return np.stack((L * sx, L * sy, np.zeros_like(L)), axis=-1)


def chord_to_arc(p: Array) -> tuple[Array, Array]:
    """Inverse of eq. 1: arc length ``L`` and bend ``a`` from a chord.

    ``a = 2 atan2(p_y, p_x)`` and ``L = |p| (a/2) / sin(a/2)``; the ratio
    tends to 1 as ``a -> 0``.  A chord out of the frame's xy plane bends in
    the plane of frame x and ``p`` (see ``arc_points``); ``p_y`` is then
    replaced by the chord's distance from frame x.
    """
    a = 2.0 * np.arctan2(_bend_offset(p), p[..., 0])
    half = a / 2.0
    small = np.abs(half) < _SMALL_ANGLE
    safe = np.where(small, 1.0, half)
    ratio = np.where(small, 1.0 + half * half / 6.0, safe / np.where(small, 1.0, np.sin(safe)))
    return np.sqrt(dot(p, p)) * ratio, a


def _bend_offset(p: Array) -> Array:
    """Signed distance of the chord end from frame x: ``p_y`` in the planar case."""
    return np.where(p[..., 2] == 0.0, p[..., 1], np.hypot(p[..., 1], p[..., 2]))


def initial_state(segments: int, segment_length: float | Array, init_bend: float) -> tuple[Array, Array]:
    """Tangent-continuous PCC start: every arc ``(L_i, a0)`` (one length, or one per segment),
    ``theta_{i+1} = theta_i + a0``."""
    theta = init_bend * np.arange(segments, dtype=float)
    lengths = np.broadcast_to(np.asarray(segment_length, dtype=float), (segments,))
    p = arc_to_chord(np.array(lengths), np.full(segments, init_bend))
    return p, rotz(theta)


def global_chords(p: Array, R: Array) -> Array:
    """``Gp_i = R_i p_i`` for every segment."""
    return matvec(R, p)


def tip_position(p: Array, R: Array) -> Array:
    """Eq. 21: the tip is the sum of the global chords, base at the origin.

    Each component is one ``add.reduce`` over the chain (numpy's pairwise
    summation), whose order depends on N only, not on the memory layout.
    """
    chords = global_chords(p, R)
    return np.stack([np.add.reduce(chords[..., c], axis=-1) for c in range(3)], axis=-1)


def segment_bases(p: Array, R: Array) -> Array:
    """Global base point of every segment, shape ``(N, 3)``; row 0 is the origin."""
    ends = np.cumsum(global_chords(p, R), axis=-2)
    return np.concatenate((np.zeros_like(ends[..., :1, :]), ends[..., :-1, :]), axis=-2)


def relative_rotations(R: Array) -> Array:
    """``rel_i = R_{i-1}^T R_i``; ``rel_1 = R_1`` (relative to the fixed base)."""
    n = _chain_len((R,), (_MAT,))
    if n:
        rel = mat_buffer(n)
        rel[0] = R[0]
        _matmul_into(rel[1:], R[:-1], R[1:], transpose_a=True)
        return rel
    rel = np.empty_like(R)
    rel[..., 0, :, :] = R[..., 0, :, :]
    rel[..., 1:, :, :] = matTmul(R[..., :-1, :, :], R[..., 1:, :, :])
    return rel


def rotations_from_relative(rel: Array) -> Array:
    """Chain the relative rotations back into global frames."""
    R = np.empty_like(rel)
    R[..., 0, :, :] = rel[..., 0, :, :]
    for i in range(1, rel.shape[-3]):
        R[..., i, :, :] = matmul(R[..., i - 1, :, :], rel[..., i, :, :])
    return R


def chord_lengths(p: Array) -> Array:
    """Prismatic length of each RPR link, ``|p_i|``."""
    return np.sqrt(dot(p, p))


def arc_end_tangent(p: Array, R: Array) -> Array:
    """Global unit tangent at the end of each soft arc (frame x rotated by the bend)."""
    _, a = chord_to_arc(p)
    local = np.stack((np.cos(a), np.sin(a), np.zeros_like(a)), axis=-1)
    return matvec(R, matvec(_tilt_to_chord(p), local))


def junction_angles(p: Array, R: Array) -> Array:
    """Angle between arc i's end tangent and arc i+1's base tangent, shape ``(N-1,)``.

    The controller moves frames and chords independently, so the soft curve
    may lose tangent continuity at the junctions; this is the diagnostic.
    """
    end_t = arc_end_tangent(p, R)[..., :-1, :]
    base_t = R[..., 1:, :, 0]
    sin_part = np.sqrt(dot(cross(end_t, base_t), cross(end_t, base_t)))
    return np.arctan2(sin_part, dot(end_t, base_t))


def arc_points(p: Array, R: Array, samples: int = 16) -> Array:
    """Points along each soft arc for drawing, shape ``(N, samples, 3)``.

    The arc of segment i lies in the plane of frame i's x-y axes, starts at
    the segment base tangent to frame x and ends at the chord's end.
    """
    L, a = chord_to_arc(p)
    s = np.linspace(0.0, 1.0, samples)
    local = arc_to_chord(L[..., None] * s, a[..., None] * s)
    tilt = _tilt_to_chord(p)
    world = matvec(R[..., None, :, :], matvec(tilt[..., None, :, :], local))
    return world + segment_bases(p, R)[..., None, :]


def _tilt_to_chord(p: Array) -> Array:
    """Rotation about frame x that carries the xy plane onto the plane of x and ``p``."""
    phi = np.where(p[..., 2] == 0.0, 0.0, np.arctan2(p[..., 2], p[..., 1]))
    c, s = np.cos(phi), np.sin(phi)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack(
        (np.stack((o, z, z), axis=-1), np.stack((z, c, -s), axis=-1), np.stack((z, s, c), axis=-1)),
        axis=-2,
    )


def null_turn(p: Array, R: Array, turns: Array, dt: float) -> tuple[Array, Array]:
    """Shape continuity's null-space motion, exactly: frame i turned by ``exp(hat(w_i dt))`` and its chord by
    the inverse, so that every global chord ``R_i p_i`` is unchanged (segment_agent/shape.py)."""
    step = turns * dt
    return matvec(exp_so3(-step), p), matmul(R, exp_so3(step))
