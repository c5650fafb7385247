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

import numpy as np

Array = np.ndarray

_SMALL_ANGLE = 1e-6

# Chains of at least this many segments take the component-major path: results are
# written into buffers laid out (3, N) or (3, 3, N) and returned as (N, 3) or
# (N, 3, 3) views, so every component is one contiguous run over the chain and
# each step is a handful of SIMD loops.  The elementwise operations and their
# order are exactly those of the broadcasting path, so both give the same bits.
COMPONENT_MIN = 128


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
    pools = getattr(_pools, "by_size", None)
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


def matTvec(m: Array, v: Array) -> Array:
    """``m.T @ v`` over leading batch dims, in a fixed summation order."""
    n = _chain_len((m, v), (_MAT, _VEC))
    if not n:
        return m[..., 0, :] * v[..., 0, None] + m[..., 1, :] * v[..., 1, None] + m[..., 2, :] * v[..., 2, None]
    M, out = _rows(m), vec_buffer(n)
    _sum3(out.T, M[0], v[:, 0], M[1], v[:, 1], M[2], v[:, 2], aligned((3,), n))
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


def exp_so3(w: Array) -> Array:
    """SO(3) exponential map ``exp(hat(w))`` (Rodrigues), safe at ``w = 0``."""
    n = _chain_len((w,), (_VEC,))
    if n:
        return _exp_so3_chain(w, n)
    theta2 = dot(w, w)
    theta = np.sqrt(theta2)
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = hat(w)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * matmul(k, k)


def _exp_so3_chain(w: Array, n: int) -> Array:
    """``exp_so3`` for a chain, bit-identical to the general path entry by entry.

    With ``K = hat(w)`` the general path forms ``(I + a K) + b K^2`` with ``K^2``
    from ``matmul``; its zero entries only add signed zeros, so, with
    ``s_k = w_k^2`` and ``q_jk = w_j w_k``: ``K^2_00 = (0 - s_2) - s_1``,
    ``K^2_11 = (0 - s_2) - s_0``, ``K^2_22 = (0 - s_1) - s_0``, ``K^2_jk = q_jk``
    off the diagonal; ``E_ii = 1 + b K^2_ii``; ``E_jk = (0 +- a w_l) + b q_jk``.
    The leading ``0 +`` keeps the sign of every zero as the general path has it.
    """
    w0, w1, w2 = w[:, 0], w[:, 1], w[:, 2]
    work = aligned((8,), n)  # rows are reused as soon as they are free: the step stays in cache
    a, b, theta2, theta, tmp = work[:5]
    S = work[5:]
    s0, s1, s2 = S
    np.multiply(w.T, w.T, out=S)
    np.add(s0, s1, out=theta2)
    theta2 += s2  # == dot(w, w)
    np.sqrt(theta2, out=theta)
    small = theta < _SMALL_ANGLE
    if not small.any():  # np.where(small, 1.0, theta) is theta itself
        np.sin(theta, out=a)
        a /= theta
        np.cos(theta, out=b)
        np.subtract(1.0, b, out=b)
        np.multiply(theta, theta, out=tmp)
        b /= tmp
    elif small.all():
        np.divide(theta2, 6.0, out=a)
        np.subtract(1.0, a, out=a)
        np.divide(theta2, 24.0, out=b)
        np.subtract(0.5, b, out=b)
    else:
        safe = np.where(small, 1.0, theta)
        a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
        b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    out = mat_buffer(n)
    # Diagonal: E_ii = 1 + b K^2_ii.
    np.subtract(0.0, s2, out=tmp)
    np.subtract(tmp, s1, out=out[:, 0, 0])
    np.subtract(tmp, s0, out=out[:, 1, 1])
    np.subtract(0.0, s1, out=out[:, 2, 2])
    np.subtract(out[:, 2, 2], s0, out=out[:, 2, 2])
    for i in range(3):
        e = out[:, i, i]
        e *= b
        e += 1.0
    # Off the diagonal: b q_jk (rows 2-4, free now) and a w_l (rows 5-7).
    Q = work[2:5]
    q01, q02, q12 = Q
    np.multiply(w0, w1, out=q01)
    np.multiply(w0, w2, out=q02)
    np.multiply(w1, w2, out=q12)
    Q *= b
    aw = S
    np.multiply(a, w.T, out=aw)
    for i, j, sign, k, bq in (  # (row, col, sign of a w_l, l, q_jk)
        (0, 1, -1, 2, q01), (1, 0, 1, 2, q01),
        (0, 2, 1, 1, q02), (2, 0, -1, 1, q02),
        (1, 2, -1, 0, q12), (2, 1, 1, 0, q12),
    ):
        e = out[:, i, j]
        (np.subtract if sign < 0 else np.add)(0.0, aw[k], out=e)
        e += bq
    return out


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


def initial_state(segments: int, segment_length: float, init_bend: float) -> tuple[Array, Array]:
    """Tangent-continuous PCC start: every arc ``(L, a0)``, ``theta_{i+1} = theta_i + a0``."""
    theta = init_bend * np.arange(segments, dtype=float)
    p = arc_to_chord(np.full(segments, segment_length), np.full(segments, init_bend))
    return p, rotz(theta)


def global_chords(p: Array, R: Array) -> Array:
    """``Gp_i = R_i p_i`` for every segment."""
    return matvec(R, p)


def tip_position(p: Array, R: Array) -> Array:
    """Eq. 21: the tip is the sum of the global chords, base at the origin."""
    return np.cumsum(global_chords(p, R), axis=-2)[..., -1, :]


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
