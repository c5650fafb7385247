"""Gain bounds from the closed form of the global chords (docs/design.md, "Gain bounds").

Summed over a segment's neighbours, the law (eq. 3-5) moves the global chords ``Gp_i = R_i p_i`` as
a linear system, whatever the frames do:

    d(Gp)/dt = -(L (x) I) Gp - e_N K E,        dE/dt = -K E,

with L the path Laplacian of the chain and e_N the end segment.  So over a regulation, and over
each waypoint of a tracking run (each lasting its dwell, eq. 37), every chord follows from the
matrix exponential of L, with no simulation:

    Gp(t) = sum_m v_m [ e^{-lambda_m t} (v_m . Gp(0)) - K v_m(N) E(0) phi(lambda_m, K, t) ],
    phi(lambda, K, t) = (e^{-K t} - e^{-lambda t}) / (lambda - K)      (t e^{-K t} when lambda = K),

``lambda_m = 2 - 2 cos(m pi / N)``, ``v_m(i) ~ cos(m pi (i - 1/2) / N)``.  :func:`gain_bound` finds
the largest K that keeps every chord's length inside ``[L_min, L_max]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Array = np.ndarray
SAMPLES = 4000  # time samples per waypoint (the chords are smooth sums of exponentials)


def laplacian_modes(n: int) -> tuple[Array, Array]:
    """Eigenvalues ``lambda_m = 2 - 2 cos(m pi / n)`` and orthonormal eigenvectors (columns) of the path
    Laplacian of ``n`` nodes."""
    m = np.arange(n)
    lam = 2.0 - 2.0 * np.cos(m * np.pi / n)
    i = np.arange(1, n + 1)
    v = np.cos(np.outer(i - 0.5, m) * np.pi / n)
    v /= np.linalg.norm(v, axis=0)
    return lam, v


def _phi(lam: Array, gain: float, t: Array) -> Array:
    """``(e^{-K t} - e^{-lambda t}) / (lambda - K)``, ``t e^{-K t}`` where ``lambda = K``; shape (T, M)."""
    tt, ll = t[:, None], lam[None, :]
    diff = ll - gain
    near = np.abs(diff) < 1e-9
    safe = np.where(near, 1.0, diff)
    out = (np.exp(-gain * tt) - np.exp(-ll * tt)) / safe
    return np.where(near, tt * np.exp(-gain * tt), out)


def chords(gp0: Array, error0: Array, gain: float, t: Array) -> Array:
    """The global chords at times ``t`` from ``Gp(0)`` (N, 3) and ``E(0)`` (3,): shape (T, N, 3)."""
    n = gp0.shape[0]
    lam, v = laplacian_modes(n)
    coeff = v.T @ gp0  # (M, 3)
    free = np.exp(-np.outer(t, lam))[:, :, None] * coeff[None, :, :]  # (T, M, 3)
    forced = -gain * v[n - 1][None, :, None] * _phi(lam, gain, t)[:, :, None] * error0[None, None, :]
    return np.einsum("im,tmk->tik", v, free + forced)


def dwell(gain: float, gamma: float, error: float) -> float:
    """Eq. 37: ``T_l = -(1/K) log(gamma / |E_l|)`` (0 once within gamma)."""
    return 0.0 if error <= gamma else math.log(error / gamma) / gain


@dataclass
class ChordEnvelope:
    """The chord lengths a run goes through: per segment the least and the most, and per waypoint the dwell."""

    lo: Array  # (N,)
    hi: Array  # (N,)
    dwells: list[float]


def envelope(gp0: Array, waypoints: Array, gain: float, gamma: float, duration: float | None = None) -> ChordEnvelope:
    """Chord lengths from ``Gp(0)`` through every waypoint in turn (each for its dwell; the last until
    ``duration`` in all, or until ``|E| < 1e-9 |E_0|``)."""
    gp = np.asarray(gp0, dtype=float)
    lo = np.linalg.norm(gp, axis=1)
    hi = lo.copy()
    dwells: list[float] = []
    elapsed = 0.0
    for k, target in enumerate(np.asarray(waypoints, dtype=float)):
        error0 = gp.sum(axis=0) - target
        e = float(np.linalg.norm(error0))
        last = k == len(waypoints) - 1
        span = dwell(gain, gamma, e)
        dwells.append(span)
        if last:  # the run's rest, or until |E| is 1e-9 of its start and consensus is 20 time constants in
            lam2 = laplacian_modes(gp.shape[0])[0][1] if gp.shape[0] > 1 else gain
            span = max(duration - elapsed, 0.0) if duration is not None else math.log(1e9) / gain + 20.0 / lam2
        if span <= 0.0:
            continue
        t = np.linspace(0.0, span, SAMPLES)
        path = chords(gp, error0, gain, t)
        lengths = np.linalg.norm(path, axis=2)
        lo, hi = np.minimum(lo, lengths.min(axis=0)), np.maximum(hi, lengths.max(axis=0))
        gp = path[-1]
        elapsed += span
    return ChordEnvelope(lo, hi, dwells)


@dataclass
class GainBound:
    """The largest gain whose chords stay inside the limits, or why none does."""

    gain: float | None  # None: no gain keeps the chords inside
    dwells: list[float]  # at that gain, eq. 37 per waypoint
    binding: dict  # which segment and which limit bind (or are broken at any gain)

    def no_gain(self) -> str:
        """Why no gain keeps the chords inside (``gain`` None): the segment and the limit it breaks at any gain."""
        b = self.binding
        return (f"no gain keeps every chord inside its limits: segment {b['segment']} breaks its {b['limit']} "
                f"{b['where']} (length {b['length']:.4g} cm)")


def violation(env: ChordEnvelope, limits: tuple[Array, Array]) -> tuple[int, str, float] | None:
    """The worst limit broken, ``(segment 1..N, "min"|"max", length)``, or None."""
    lmin, lmax = limits
    over = env.hi - lmax
    under = lmin - env.lo
    i_over, i_under = int(np.argmax(over)), int(np.argmax(under))
    if over[i_over] <= 0 and under[i_under] <= 0:
        return None
    if over[i_over] >= under[i_under]:
        return i_over + 1, "max", float(env.hi[i_over])
    return i_under + 1, "min", float(env.lo[i_under])


def gain_bound(gp0: Array, waypoints: Array, gamma: float, limits: tuple[Array, Array], *, k_max: float,
               duration: float | None = None, rel_tol: float = 1e-4) -> GainBound:
    """The largest K in (0, ``k_max``] whose chords stay within ``limits`` = (L_min, L_max) per segment."""
    lmin, lmax = (np.broadcast_to(np.asarray(x, dtype=float), (gp0.shape[0],)) for x in limits)
    final = np.asarray(waypoints, dtype=float)[-1] / gp0.shape[0]  # eq. 33: every chord ends at p_d / N
    end = float(np.linalg.norm(final))
    start = np.linalg.norm(gp0, axis=1)
    for i in range(gp0.shape[0]):
        for what, outside in (("min", min(start[i], end) < lmin[i]), ("max", max(start[i], end) > lmax[i])):
            if outside:
                at = "at the start" if (start[i] < lmin[i] or start[i] > lmax[i]) else "at consensus (|p_d|/N)"
                return GainBound(None, [], {"segment": i + 1, "limit": what, "where": at,
                                            "length": float(start[i] if at == "at the start" else end)})

    def broken(k: float) -> tuple[int, str, float] | None:
        return violation(envelope(gp0, waypoints, k, gamma, duration), (lmin, lmax))

    grid = np.geomspace(k_max * 1e-6, k_max, 61)
    ok = None
    for k in grid:
        if broken(float(k)) is not None:
            break
        ok = float(k)
    else:  # every gain up to k_max keeps the chords inside
        env = envelope(gp0, waypoints, k_max, gamma, duration)
        return GainBound(k_max, env.dwells, {"segment": None, "limit": "stability (k_max)"})
    bad = float(k)
    if ok is None:
        i, what, length = broken(bad)  # type: ignore[misc]
        return GainBound(None, [], {"segment": i, "limit": what, "where": "at any gain", "length": length})
    while bad - ok > rel_tol * ok:
        mid = 0.5 * (ok + bad)
        ok, bad = (mid, bad) if broken(mid) is None else (ok, mid)
    i, what, length = broken(bad)  # type: ignore[misc]
    env = envelope(gp0, waypoints, ok, gamma, duration)
    return GainBound(ok, env.dwells, {"segment": i, "limit": what, "length_above_bound": length})
