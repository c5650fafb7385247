"""Tangent continuity through each segment's null space, on plain floats (docs/design.md, "Shape").

``G_i = [I, -hat(p_i)]`` has the null space ``{(v, omega): v = p_i x omega}``: rotating
segment i's frame by ``omega`` while counter-rotating its local chord leaves its global
chord ``R_i p_i`` unchanged.  Applied as an exact rotation (frame by ``exp(omega dt)``,
chord by its inverse), it leaves every global chord, the tip (``Edot = -K E``) and the
consensus (eq. 33) untouched, and each segment uses it to restore tangent continuity from
data it already has:

* the end frame of arc i is ``H_i R_i D`` with ``H_i = 2 c c^T - I`` (the half-turn about the
  global chord direction c) and ``D = diag(1, -1, -1)``, so the junction mismatch between
  arc i's end frame and frame i+1 is ``delta_i = log(D (2 q q^T - I) rel_{i+1})`` with
  ``q = p_i / |p_i|``: segment i knows ``p_i`` and hears ``rel_{i+1}``; segment i+1 knows
  ``rel_{i+1}`` and hears ``p_i``;
* a clamped base adds ``delta_0 = log(rel_1)`` (the base frame is the identity);
* a null motion ``omega_i`` of every segment moves the mismatches as ``delta_0' = omega_1``,
  ``delta_j' = omega_{j+1} - D omega_j``, i.e. ``delta' = M omega`` with M block lower
  bidiagonal and invertible, and the rule ``omega = -k_s M^T delta``, which is local,
  ``omega_i = -k_s (delta_{i-1} - D delta_i)``, makes ``delta' = -k_s M M^T delta`` (plus the
  law's own drift): every mismatch decays, and an Euler step is stable for
  ``dt k_s lambda_max(M M^T) < 2`` with ``lambda_max < 4``.  In the plane the z components are
  ``delta_j = angle(rel_{j+1}) - 2 phi_j`` and ``omega_i = -k_s (delta_{i-1} + delta_i)``.

These functions are what the agent process runs and what the in-process simulation runs,
segment by segment, so the two agree bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Floats = Sequence[float]
#: a chord shorter than this has no direction: its arc's bend is undefined and it takes no part
MIN_CHORD = 1e-12
_NEAR_PI = 1e-6  # sin(theta) below this: a half-turn, whose axis comes from the symmetric part


def rotation_log(m: Floats) -> list[float]:
    """The rotation vector ``theta a`` of the rotation matrix ``m`` (nine floats, row-major), theta in [0, pi]."""
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = m
    c = max(-1.0, min(1.0, 0.5 * (m0 + m4 + m8 - 1.0)))
    w0, w1, w2 = m7 - m5, m2 - m6, m3 - m1  # 2 sin(theta) a
    s = 0.5 * math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    theta = math.atan2(s, c)
    if s >= _NEAR_PI or c > 0.0:
        k = 0.5 if theta < 1e-12 else theta / (2.0 * s)
        return [k * w0, k * w1, k * w2]
    # theta near pi: (m + m^T)/2 = c I + (1 - c) a a^T; the largest diagonal gives a well-conditioned axis
    d = 1.0 - c
    b = [(m0 - c) / d, (m4 - c) / d, (m8 - c) / d]
    k = max(range(3), key=lambda j: b[j])
    ak = math.sqrt(max(b[k], 0.0))
    sym = ((m1 + m3) * 0.5 / d, (m2 + m6) * 0.5 / d, (m5 + m7) * 0.5 / d)  # a0 a1, a0 a2, a1 a2
    if k == 0:
        a = [ak, sym[0] / ak, sym[1] / ak]
    elif k == 1:
        a = [sym[0] / ak, ak, sym[2] / ak]
    else:
        a = [sym[1] / ak, sym[2] / ak, ak]
    if a[0] * w0 + a[1] * w1 + a[2] * w2 < 0.0:
        a = [-a[0], -a[1], -a[2]]
    return [theta * a[0], theta * a[1], theta * a[2]]


def junction_mismatch(p: Floats, rel_next: Floats) -> list[float] | None:
    """``delta_i``: the rotation from arc i's end frame to frame i+1, ``log(D (2 q q^T - I) rel_{i+1})``.

    ``p``: segment i's chord (3 floats); ``rel_next``: ``rel_{i+1} = R_i^T R_{i+1}`` (nine, row-major).
    None for a chord too short to have a direction.
    """
    n = math.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2])
    if not n > MIN_CHORD:
        return None
    q0, q1, q2 = p[0] / n, p[1] / n, p[2] / n
    h = (2.0 * q0 * q0 - 1.0, 2.0 * q0 * q1, 2.0 * q0 * q2,
         2.0 * q1 * q0, 2.0 * q1 * q1 - 1.0, 2.0 * q1 * q2,
         2.0 * q2 * q0, 2.0 * q2 * q1, 2.0 * q2 * q2 - 1.0)
    h0, h1, h2, h3, h4, h5, h6, h7, h8 = h
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = rel_next
    return rotation_log([  # D (2 q q^T - I) rel: rows 2 and 3 negated; each entry summed in the order i0, i1, i2
        h0 * r0 + h1 * r3 + h2 * r6, h0 * r1 + h1 * r4 + h2 * r7, h0 * r2 + h1 * r5 + h2 * r8,
        -(h3 * r0 + h4 * r3 + h5 * r6), -(h3 * r1 + h4 * r4 + h5 * r7), -(h3 * r2 + h4 * r5 + h5 * r8),
        -(h6 * r0 + h7 * r3 + h8 * r6), -(h6 * r1 + h7 * r4 + h8 * r7), -(h6 * r2 + h7 * r5 + h8 * r8)])


def base_mismatch(rel_first: Floats) -> list[float]:
    """``delta_0 = log(R_1)``: how far segment 1's frame is from the clamped base frame (the identity)."""
    return rotation_log(rel_first)


def null_rate(k_s: float, before: Floats | None, after: Floats | None) -> list[float]:
    """``omega_i = -k_s (delta_{i-1} - D delta_i)``, a mismatch that is not there (None) counting as zero."""
    b0, b1, b2 = before if before is not None else (0.0, 0.0, 0.0)
    a0, a1, a2 = after if after is not None else (0.0, 0.0, 0.0)
    return [-k_s * (b0 - a0), -k_s * (b1 + a1), -k_s * (b2 + a2)]


def null_stability_bound(segments: int, clamped: bool) -> float:
    """``lambda_max(M M^T)`` for a chain of ``segments`` (with ``clamped``: a base row): the rule is stable
    for ``dt k_s lambda_max < 2``.  ``M M^T`` is tridiagonal (1 or 2 on the diagonal, 1 beside it), so its
    spectrum is bounded by Gershgorin's discs (under 4); this computes it by bisection on Sturm counts."""
    n = segments if clamped else segments - 1
    if n <= 0:
        return 0.0
    diag = [1.0 if (clamped and k == 0) else 2.0 for k in range(n)]

    def below(x: float) -> int:  # eigenvalues below x (Sturm sequence of the tridiagonal matrix, off-diagonals 1)
        count, d = 0, 1.0
        for k in range(n):
            d = diag[k] - x - (1.0 / d if k else 0.0)
            if d == 0.0:
                d = -1e-300
            count += d < 0.0
        return count

    lo, hi = 0.0, 4.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if below(mid) < n else (lo, mid)
    return hi


def chain_null_turns(p_rows: Sequence[Floats], rel_rows: Sequence[Floats], k_s: float, clamped: bool
                     ) -> list[list[float] | None]:
    """Every segment's null-space turn of an intact chain, as each agent computes its own (``None``: none)."""
    n = len(p_rows)
    out: list[list[float] | None] = []
    for k in range(n):
        before = (base_mismatch(rel_rows[0]) if clamped else None) if k == 0 else \
            junction_mismatch(p_rows[k - 1], rel_rows[k])
        after = junction_mismatch(p_rows[k], rel_rows[k + 1]) if k + 1 < n else None
        if before is None and after is None:
            out.append(None)
            continue
        turn = null_rate(k_s, before, after)
        out.append(turn if all(map(math.isfinite, turn)) else None)
    return out
