"""The decentralized consensus law (eq. 3-4), from one segment's local data only.

Each function works on a single segment (arrays of shape ``(3,)``) and on a
whole chain (shape ``(N, 3)``) with the same floating-point operations, so the
per-process agent and the vectorised simulation agree bit for bit.  The agent
process itself runs ``segment_agent.local_law``, the same operations on plain
floats (no numpy in its process).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bus_config import defaults as D

Array = np.ndarray

# Chains of at least this many segments take the component-major path: every
# component is one contiguous run over the chain (results are (N, 3) views of
# (3, N) buffers).  The elementwise operations and their order are those of the
# per-segment functions, so the bits are the same (tests/unit/segment_agent/test_law.py).
COMPONENT_MIN = D.COMPONENT_MIN


def _chain_len(p: Array, *others: Array) -> int:
    """N if ``p`` is a float64 (N, 3) chain, N >= COMPONENT_MIN, and ``others`` float64 (N, 3) or (N, 3, 3)."""
    n = p.shape[0] if p.ndim == 2 else 0
    if n < COMPONENT_MIN or p.shape != (n, 3) or p.dtype != np.float64:
        return 0
    for a in others:
        if a.shape not in ((n, 3), (n, 3, 3)) or a.dtype != np.float64:
            return 0
    return n


def _aligned(lead: tuple[int, ...], n: int) -> Array:
    """An empty float64 array ``lead + (n,)`` whose length-n rows each start on a 64-byte line."""
    width = -(-n // 8) * 8
    count = width * math.prod(lead)
    raw = np.empty(count + 8)
    start = (-raw.ctypes.data % 64) // 8
    return raw[start : start + count].reshape(*lead, width)[..., :n]


def _sum3(out: Array, x0: Array, y0: Array, x1: Array, y1: Array, x2: Array, y2: Array, tmp: Array) -> None:
    """``out = (x0 y0 + x1 y1) + x2 y2`` elementwise, the order of ``_matvec``/``_matTvec``/``_dot``."""
    np.multiply(x0, y0, out=out)
    np.multiply(x1, y1, out=tmp)
    np.add(out, tmp, out=out)
    np.multiply(x2, y2, out=tmp)
    np.add(out, tmp, out=out)


def _matvec(m: Array, v: Array) -> Array:
    return m[..., :, 0] * v[..., None, 0] + m[..., :, 1] * v[..., None, 1] + m[..., :, 2] * v[..., None, 2]


def _matTvec(m: Array, v: Array) -> Array:
    return m[..., 0, :] * v[..., 0, None] + m[..., 1, :] * v[..., 1, None] + m[..., 2, :] * v[..., 2, None]


def _dot(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _cross(a: Array, b: Array) -> Array:
    return np.stack(
        (
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ),
        axis=-1,
    )


@dataclass(frozen=True)
class NeighbourMsg:
    """What a neighbour j publishes on ``seg/<j>/state``: its ``p_j`` and ``rel_j``."""

    p: Array
    rel: Array


def from_prev(p_prev: Array, rel_self: Array) -> Array:
    """The predecessor's chord in my frame: ``iR_{i-1} p_{i-1} = rel_i^T p_{i-1}``."""
    return _matTvec(rel_self, p_prev)


def from_next(p_next: Array, rel_next: Array) -> Array:
    """The successor's chord in my frame: ``iR_{i+1} p_{i+1} = rel_{i+1} p_{i+1}``."""
    return _matvec(rel_next, p_next)


def consensus_input(
    p: Array,
    rel: Array,
    prev: NeighbourMsg | None,
    next_: NeighbourMsg | None,
    leader_term: Array | None = None,
) -> Array:
    """Eq. 3: ``u_i = -sum_j (p_i - iR_j p_j) = sum_j (iR_j p_j - p_i)`` plus the leader term at the end.

    ``prev`` and ``next_`` are the live neighbours' messages (``None`` when
    absent or dead); ``leader_term`` is ``-R_N^T K E`` already in my frame.
    Summation order: the predecessor's term, then the successor's, then the leader's.
    """
    terms = []
    if prev is not None:
        terms.append(from_prev(prev.p, rel) - p)
    if next_ is not None:
        terms.append(from_next(next_.p, next_.rel) - p)
    u = terms[0] + terms[1] if len(terms) == 2 else terms[0] if terms else np.zeros(3)
    if leader_term is not None:
        u = u + leader_term
    return u


def pinv_rates(p: Array, u: Array) -> tuple[Array, Array]:
    """Eq. 4: ``qdot = G^+ u`` with ``G = [I, -hat(p)]``, in closed form.

    ``G G^T = (1 + |p|^2) I - p p^T``, whose inverse is ``(I + p p^T)/(1 + |p|^2)``, so
    ``v = (u + p (p.u)) / (1 + |p|^2)`` and ``omega = (p x u) / (1 + |p|^2)``.
    """
    n = _chain_len(p, u) if np.shape(u) == p.shape else 0
    if n:
        return _pinv_rates_chain(p, u, n)
    scale = 1.0 / (1.0 + _dot(p, p))
    v = (u + p * _dot(p, u)[..., None]) * scale[..., None]
    omega = _cross(p, u) * scale[..., None]
    return v, omega


def _pinv_rates_chain(p: Array, u: Array, n: int) -> tuple[Array, Array]:
    """Eq. 4 for a chain, three components per pass, in ``pinv_rates``' order."""
    scale, pu, tmp = _aligned((3,), n)
    _sum3(scale, p[:, 0], p[:, 0], p[:, 1], p[:, 1], p[:, 2], p[:, 2], tmp)
    np.add(1.0, scale, out=scale)
    np.divide(1.0, scale, out=scale)
    _sum3(pu, p[:, 0], u[:, 0], p[:, 1], u[:, 1], p[:, 2], u[:, 2], tmp)
    v, w = _aligned((3,), n), _aligned((3,), n)  # (3, N): the transposes of the results
    np.multiply(p.T, pu, out=v)
    np.add(u.T, v, out=v)
    v *= scale
    for c, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):
        np.multiply(p[:, i], u[:, j], out=w[c])
        np.multiply(p[:, j], u[:, i], out=tmp)
        w[c] -= tmp
    w *= scale
    return v.T, w.T


def segment_command(
    p: Array,
    rel: Array,
    prev: NeighbourMsg | None,
    next_: NeighbourMsg | None,
    leader_term: Array | None = None,
) -> tuple[Array, Array]:
    """Eq. 3-4 for one segment: its local data in, its rates ``(v_i, omega_i)`` out."""
    return pinv_rates(p, consensus_input(p, rel, prev, next_, leader_term))


def chain_inputs(
    p: Array,
    rel: Array,
    leader_term: Array | None,
    live: Array | None = None,
    term_index: int | None = None,
) -> Array:
    """Eq. 3 for a whole chain at once, bit-identical to ``consensus_input`` per segment.

    ``live`` (bool, shape ``(N,)``) drops dead segments from their neighbours'
    sums; a dead segment's own input is zero.  The leader term goes to
    ``term_index`` (default: the last segment).
    """
    n = p.shape[0]
    k = n - 1 if term_index is None else term_index
    if _chain_len(p, rel) and rel.ndim == 3 and (live is None or live.shape == (n,)):
        return _chain_inputs_chain(p, rel, leader_term, live, k)
    live = np.ones(n, dtype=bool) if live is None else live
    link = (live[1:] & live[:-1])[:, None]  # link i joins rows i and i+1
    from_left = from_prev(p[:-1], rel[1:]) - p[1:]  # rows 1..N-1
    from_right = from_next(p[1:], rel[1:]) - p[:-1]  # rows 0..N-2
    u = np.zeros_like(p)
    u[1:] = np.where(link, from_left, u[1:])
    has_left = np.concatenate(([[False]], link[:-1]))  # rows 0..N-2
    u[:-1] = np.where(link & has_left, u[:-1] + from_right, np.where(link, from_right, u[:-1]))
    if leader_term is not None:
        u[k] = u[k] + leader_term
    return np.where(live[:, None], u, 0.0)


def _chain_inputs_chain(p: Array, rel: Array, leader_term: Array | None, live: Array | None, k: int) -> Array:
    """``chain_inputs`` three components per pass: ``u_i = from_left_i + from_right_i`` (+ leader term).

    ``from_left_i = rel_i^T p_{i-1} - p_i`` (``from_prev``), ``from_right_i = rel_{i+1} p_{i+1} - p_i`` (``from_next``).
    """
    n = p.shape[0]
    r = rel[1:].transpose(1, 2, 0)  # r[a, b] is entry (a, b) of rel_2..rel_N
    from_left, from_right, tmp = _aligned((3, 3), n - 1)  # (3, N-1) each: component c in row c
    _sum3(from_left, r[0], p[:-1, 0], r[1], p[:-1, 1], r[2], p[:-1, 2], tmp)
    np.subtract(from_left, p[1:].T, out=from_left)
    _sum3(from_right, r[:, 0], p[1:, 0], r[:, 1], p[1:, 1], r[:, 2], p[1:, 2], tmp)
    np.subtract(from_right, p[:-1].T, out=from_right)
    acc = _aligned((3,), n)
    if live is None:
        acc[:, 0] = from_right[:, 0]
        np.add(from_left[:, :-1], from_right[:, 1:], out=acc[:, 1:-1])
        acc[:, -1] = from_left[:, -1]
    else:
        link = live[1:] & live[:-1]
        has_left = np.concatenate(([False], link[:-1]))
        acc[:] = 0.0
        np.copyto(acc[:, 1:], from_left, where=link)
        np.copyto(acc[:, :-1], from_right, where=link & ~has_left)
        np.add(acc[:, :-1], from_right, out=acc[:, :-1], where=link & has_left)
    u = acc.T
    if leader_term is not None:
        u[k] = u[k] + leader_term
    if live is not None:
        np.copyto(u, 0.0, where=~live[:, None])
    return u


def chain_rates(
    p: Array,
    rel: Array,
    leader_term: Array | None,
    live: Array | None = None,
    term_index: int | None = None,
) -> tuple[Array, Array]:
    """Eq. 3-4 for every segment of a chain: rates ``(v, omega)``, shape ``(N, 3)`` each."""
    v, w = pinv_rates(p, chain_inputs(p, rel, leader_term, live, term_index))
    if live is not None:
        v = np.where(live[:, None], v, 0.0)
        w = np.where(live[:, None], w, 0.0)
    return v, w


def pinv_matrix(p: Array) -> Array:
    """``G^+`` as a 6x3 matrix from the closed form (for checks, not the hot path)."""
    scale = 1.0 / (1.0 + _dot(p, p))
    top = (np.eye(3) + np.outer(p, p)) * scale
    px = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
    return np.vstack((top, px * scale))


def g_matrix(p: Array) -> Array:
    """``G_i = [I, -hat(p_i)]``, the map from ``(v, omega)`` to ``d(p_i)/dt`` seen in frame i."""
    px = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
    return np.hstack((np.eye(3), -px))
