"""The law's command on a segment that actuates only its length and its bend, on plain floats
(docs/design.md, "PCC plant").

The law (eq. 3-4) asks segment i for the local chord rate ``v_i`` and the frame rate ``omega_i``, so
that its global chord moves as ``R_i u_i``.  A planar PCC segment moves its chord only through
``(L', a')``, by ``J_f``, and its frame turns with the bends before it, at ``psi_i'``:
``d(R_i p_i)/dt = R_i (J_f (L', a') + psi_i' z x p_i)``.  So it realises the same global chord rate by
solving

    J_f (L', a') = v_i + (omega_i - psi_i') z x p_i,

``psi_i'`` relayed down the chain (its upstream neighbour's ``psi'`` plus that neighbour's ``a'``).
``naive`` realises ``v_i`` alone and ignores the frame (it does not converge).  Near a singular ``J_f`` (a
bend near +-2 pi, where the chord vanishes, or a length near 0) the solve is damped least squares,
and the damping is returned.

``concord.sim.pcc`` runs the same operations in the same order on arrays (a batch of runs), so the
two give the same bits wherever numpy's sin, cos and atan2 are the C library's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from bus_config import defaults as D
from segment_agent.local_law import Num

Floats = Sequence[float]
SERIES_HALF = 1e-4  # |a/2| below this: L/|p| from its series (no cancellation above: sin is accurate)


def arc_of_chord(p: Floats) -> tuple[float, float]:
    """``(L, a)`` of a planar chord (the inverse of eq. 1): ``a = 2 atan2(p_y, p_x)``,
    ``L = |p| (a/2) / sin(a/2)``."""
    a = 2.0 * math.atan2(p[1], p[0])
    half = 0.5 * a
    ratio = 1.0 + half * half / 6.0 if abs(half) < SERIES_HALF else half / math.sin(half)
    return math.sqrt(p[0] * p[0] + p[1] * p[1]) * ratio, a


def chord_jacobian(length: float, bend: float) -> tuple[float, float, float, float]:
    """``J_f`` row-major: ``(dpx/dL, dpx/da, dpy/dL, dpy/da)`` (``plant.pcc.chord_jacobian`` on one segment)."""
    a = bend
    a2 = a * a
    if abs(a) < D.SERIES_BEND:  # the plant's series (plant.pcc)
        return (1.0 - a2 / 6.0 + a2 * a2 / 120.0,
                length * (a * (-1.0 / 3.0 + a2 / 30.0 - a2 * a2 / 840.0)),
                a * (0.5 - a2 / 24.0 + a2 * a2 / 720.0),
                length * (0.5 - a2 / 8.0 + a2 * a2 / 144.0))
    s, c = math.sin(a), math.cos(a)
    return s / a, length * ((a * c - s) / (a * a)), (1.0 - c) / a, length * ((a * s - 1.0 + c) / (a * a))


def damping(smallest: float) -> float:
    """``mu``: 0 while ``J_f``'s smallest singular value is at least ``D.SIGMA_DAMP``, rising to ``D.MAX_DAMPING``
    as it falls to 0."""
    if smallest >= D.SIGMA_DAMP:
        return 0.0
    r = smallest / D.SIGMA_DAMP
    return D.MAX_DAMPING * math.sqrt(1.0 - r * r)


def solve_damped(j: tuple[float, float, float, float], t0: float, t1: float) -> tuple[float, float, float]:
    """``x = J^T (J J^T + mu^2 I)^{-1} t`` for the 2x2 ``J``, ``mu`` growing from 0 as ``J``'s smallest singular
    value falls below ``D.SIGMA_DAMP``; returns ``(x0, x1, mu)``.  With ``mu = 0`` it is ``J^{-1} t``.  Where the
    normal matrix's determinant rounds to 0 (entries beyond ~1e20: a diverged run) ``x`` is NaN, never an
    exception."""
    j00, j01, j10, j11 = j
    a, b, d = j00 * j00 + j01 * j01, j00 * j10 + j01 * j11, j10 * j10 + j11 * j11  # J J^T = [[a, b], [b, d]]
    half_trace, det = 0.5 * (a + d), a * d - b * b
    smallest = math.sqrt(max(half_trace - math.sqrt(max(half_trace * half_trace - det, 0.0)), 0.0))
    mu = damping(smallest)
    m2 = mu * mu
    a, d = a + m2, d + m2
    det = a * d - b * b
    if not det > 0.0:  # positive in exact arithmetic; 0 or NaN only where J's entries overflow (a length ~1e20)
        return math.nan, math.nan, mu
    y0, y1 = (d * t0 - b * t1) / det, (a * t1 - b * t0) / det
    return j00 * y0 + j10 * y1, j01 * y0 + j11 * y1, mu


def frame_turn(omega: Floats, psi_rate: float, naive: bool = False) -> float:
    """The rate at which the chord must turn in the segment's frame: ``omega_z - psi'`` (0 when naive)."""
    return 0.0 if naive else omega[2] - psi_rate


def realise(p: Floats, v: Floats, omega: Floats, psi_rate: float, naive: bool = False
            ) -> tuple[float, float, float]:
    """``(L', a', damping)`` that moves segment i's global chord as the law's ``(v_i, omega_i)`` would, its
    frame turning at ``psi_rate``; ``naive``: ``v_i`` alone in the segment's frame."""
    length, bend = arc_of_chord(p)
    turn = frame_turn(omega, psi_rate, naive)
    t0 = v[0] - turn * p[1]  # v + turn z x p
    t1 = v[1] + turn * p[0]
    return solve_damped(chord_jacobian(length, bend), t0, t1)


def relay(psi_rate: Num, bend_rate: Num) -> Num:
    """What segment i passes down the chain: the rate of the next frame, ``psi_i' + a_i'`` (floats, or arrays:
    ``concord.sim.pcc``)."""
    return psi_rate + bend_rate
