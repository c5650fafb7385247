"""A planar PCC robot that could be built: two rates per segment, frames chained by the bends
(docs/design.md, "PCC plant").

Segment i's state is its bend ``a_i`` and arc length ``L_i``; its frame is not its own, it turns with
every bend before it: ``theta_1 = 0`` (a clamped base) and ``theta_{i+1} = theta_i + a_i``.  Its chord
in its base frame is eq. 1, ``p_i = L_i [sin a_i / a_i, (1 - cos a_i) / a_i, 0]``, and what it can sense
is that chord and its relative rotation ``rel_i = R_{i-1}^T R_i = Rz(a_{i-1})``.  It actuates
``(L_i', a_i')``; its chord then moves in its frame by the Jacobian ``J_f = d p / d(L, a)``, and its
frame turns at ``psi_i' = sum_{j < i} a_j'``.  Every function works on arrays of any leading shape
(a batch of runs, then the segments), with the same operations whatever that shape, but the clearance's, which
take one robot.
"""

from __future__ import annotations

import functools

import numpy as np

from bus_config.defaults import (
    CLEARANCE_CHUNK,  # pairs of arcs measured at a time
    CLEARANCE_POINTS,  # points along each arc for the clearance between arcs
    SERIES_BEND,  # |a| below this: J_f from its series (the agent's realisation's too)
)
from plant.kinematics import arc_to_chord, rotz


def integrator_problem(integrator: str) -> str | None:
    """Why the PCC plant cannot take ``integrator``, or None: it integrates with euler (its stops hold a step, not
    a stage); the run's settings, the plant's flags and the core itself ask here."""
    return None if integrator == "euler" else f"the PCC plant integrates with euler, not {integrator}"


def base_problem(clamped_base: bool) -> str | None:
    """Why the PCC plant cannot drive a robot of this base, or None: its base is clamped."""
    return None if clamped_base else "the PCC plant's base is clamped; this robot's is free"


Array = np.ndarray

#: an arc's stops without a description's length limits: no arc is shorter than nothing
NO_LENGTH_LIMITS = (0.0, np.inf)


def frame_angles(bends: Array, base: float = 0.0) -> Array:
    """``theta_i = base + a_1 + ... + a_{i-1}``, summed in that order (``(..., N)``)."""
    a = np.asarray(bends, dtype=float)
    theta = np.empty_like(a)
    theta[..., 0] = base
    if a.shape[-1] > 1:
        np.cumsum(a[..., :-1], axis=-1, out=theta[..., 1:])
        if base != 0.0:
            theta[..., 1:] += base
    return theta


def chords(lengths: Array, bends: Array) -> Array:
    """Eq. 1 for every segment: ``(..., N, 3)``."""
    return arc_to_chord(lengths, bends)


def chord_jacobian(lengths: Array, bends: Array) -> Array:
    """``J_f = d(p_x, p_y) / d(L, a)``, ``(..., N, 2, 2)`` (columns: the length rate, the bend rate).

    ``dp/dL = [sin a / a, (1 - cos a) / a]`` and ``dp/da = L [(a cos a - sin a) / a^2,
    (a sin a - 1 + cos a) / a^2]``, with their series below ``SERIES_BEND``.  ``det J_f =
    L (1 - cos a) / a^2``: singular at ``L = 0`` and at ``a = +-2 pi, +-4 pi, ...`` (the chord vanishes).
    """
    L = np.asarray(lengths, dtype=float)
    a = np.asarray(bends, dtype=float)
    small = np.abs(a) < SERIES_BEND
    s = np.where(small, 1.0, a)
    sin, cos = np.sin(s), np.cos(s)
    a2 = a * a
    dx_dl = np.where(small, 1.0 - a2 / 6.0 + a2 * a2 / 120.0, sin / s)
    dy_dl = np.where(small, a * (0.5 - a2 / 24.0 + a2 * a2 / 720.0), (1.0 - cos) / s)
    dx_da = np.where(small, a * (-1.0 / 3.0 + a2 / 30.0 - a2 * a2 / 840.0), (s * cos - sin) / (s * s))
    dy_da = np.where(small, 0.5 - a2 / 8.0 + a2 * a2 / 144.0, (s * sin - 1.0 + cos) / (s * s))
    return np.stack((np.stack((dx_dl, L * dx_da), axis=-1), np.stack((dy_dl, L * dy_da), axis=-1)), axis=-2)


def relative_angles(bends: Array, base: float = 0.0) -> Array:
    """The angle of ``rel_i``: ``base`` for the first segment, else ``a_{i-1}`` (``(..., N)``)."""
    a = np.asarray(bends, dtype=float)
    turn = np.empty_like(a)
    turn[..., 0] = base
    turn[..., 1:] = a[..., :-1]
    return turn


def senses(lengths: Array, bends: Array, base: float = 0.0) -> tuple[Array, Array]:
    """What every segment senses: its chord ``p_i`` and ``rel_i`` (``Rz(theta_1)`` for the first, else
    ``Rz(a_{i-1})``): ``(..., N, 3)`` and ``(..., N, 3, 3)``."""
    return chords(lengths, bends), rotz(relative_angles(bends, base))


def frames(bends: Array, base: float = 0.0) -> Array:
    """``R_i = Rz(theta_i)``: ``(..., N, 3, 3)``."""
    return rotz(frame_angles(bends, base))


def rotate(p: Array, theta: Array) -> Array:
    """``Rz(theta_i) p_i`` for planar chords ``(..., N, 3)``: the global chords."""
    c, s = np.cos(theta), np.sin(theta)
    gx = c * p[..., 0] - s * p[..., 1]
    gy = s * p[..., 0] + c * p[..., 1]
    return np.stack((gx, gy, np.zeros_like(gx)), axis=-1)


def global_chords(lengths: Array, bends: Array, base: float = 0.0) -> Array:
    """``Gp_i = Rz(theta_i) p_i``, ``(..., N, 3)`` (planar: z is zero)."""
    return rotate(chords(lengths, bends), frame_angles(bends, base))


def chain_sum(g: Array) -> Array:
    """The sum over the segments of ``(..., N, 3)``, in segment order whatever the leading shape."""
    return np.cumsum(g, axis=-2)[..., -1, :]


def tip(lengths: Array, bends: Array, base: float = 0.0) -> Array:
    """Eq. 21 on the PCC state: the sum of the global chords, in segment order, ``(..., 3)``."""
    return chain_sum(global_chords(lengths, bends, base))


def step(lengths: Array, bends: Array, dt: float | Array, length_rates: Array, bend_rates: Array,
         limits: tuple[float, float] | tuple[Array, Array] | None = None, bend_limit: float | None = None
         ) -> tuple[Array, Array]:
    """One Euler step of the two rates, held at the robot's limits (a real segment's stops).

    ``dt``: one step, or one per run (``concord.sim.pcc``'s batch); ``limits``: ``(L_min, L_max)``, for every arc
    alike or per arc (:class:`Arm`'s arrays)."""
    L = lengths + dt * length_rates
    a = bends + dt * bend_rates
    if limits is not None:
        L = np.clip(L, limits[0], limits[1])
    if bend_limit is not None:
        a = np.clip(a, -bend_limit, bend_limit)
    return L, a


# ------------------------------------------------------------------ clearance: arcs that are not neighbours apart


def arc_bases(lengths: Array, bends: Array, base: float = 0.0) -> Array:
    """Where each arc begins: the sum of the global chords before it, in segment order (``(N, 2)``; the base's 0)."""
    return _placed(np.asarray(lengths, dtype=float), np.asarray(bends, dtype=float), base)[2]


def _placed(L: Array, a: Array, base: float, frames: tuple[Array, Array] | None = None
            ) -> tuple[Array, Array, Array]:
    """Each arc's frame angle, global chord (``(N, 2)``) and base (``(N, 2)``); ``frames``: the chords ``p_i``
    (eq. 1) and frame angles, when computed already."""
    p, theta = frames if frames is not None else (chords(L, a), frame_angles(a, base))
    c, s = np.cos(theta), np.sin(theta)
    g = np.empty((len(L), 2))
    g[:, 0] = c * p[:, 0] - s * p[:, 1]
    g[:, 1] = s * p[:, 0] + c * p[:, 1]
    bases = np.zeros_like(g)
    if len(g) > 1:
        np.cumsum(g[:-1], axis=0, out=bases[1:])
    return theta, g, bases


def arc_polylines(lengths: Array, bends: Array, base: float = 0.0, points: int = CLEARANCE_POINTS) -> Array:
    """``points`` points along each arc at equal arc length, base to end (``(N, points, 2)``): point k of arc i is
    its base plus ``Rz(theta_i)`` of eq. 1 of the part of the arc up to ``s = k / (points - 1)`` (length ``s L_i``,
    bend ``s a_i``).  The polyline through them lies within :func:`polyline_sagitta` of the arc."""
    L, a = np.asarray(lengths, dtype=float), np.asarray(bends, dtype=float)
    return _polylines(L, a, *_placed(L, a, base)[::2], points)


def _polylines(L: Array, a: Array, theta: Array, bases: Array, points: int) -> Array:
    s = np.linspace(0.0, 1.0, points)
    return rotate(chords(L[:, None] * s, a[:, None] * s), theta[:, None])[..., :2] + bases[:, None, :]


def polyline_sagitta(lengths: Array, bends: Array, points: int = CLEARANCE_POINTS) -> Array:
    """How far each arc's polyline (:func:`arc_polylines`) lies from the arc at most: a piece bent ``phi = |a| /
    (points - 1)`` on a circle of radius ``L / |a|`` is ``(L / |a|) (1 - cos(phi / 2))`` from its chord (0 when
    straight)."""
    L, a = np.asarray(lengths, dtype=float), np.abs(np.asarray(bends, dtype=float))
    half = a / (2.0 * (points - 1))
    safe = np.where(a > 0.0, a, 1.0)
    return np.where(a > 0.0, L / safe * 2.0 * np.sin(half / 2.0) ** 2, 0.0)  # 1 - cos x = 2 sin^2(x / 2)


def point_segment_distance(x: Array, y: Array, ax: Array, ay: Array, bx: Array, by: Array) -> Array:
    """The distance from point ``(x, y)`` to the segment from ``(ax, ay)`` to ``(bx, by)`` (arrays, broadcast)."""
    dx, dy = bx - ax, by - ay
    dd = dx * dx + dy * dy
    t = np.clip(((x - ax) * dx + (y - ay) * dy) / np.where(dd > 0.0, dd, 1.0), 0.0, 1.0)
    ox, oy = ax + t * dx - x, ay + t * dy - y
    return np.sqrt(ox * ox + oy * oy)


def _side(ax: Array, ay: Array, bx: Array, by: Array, cx: Array, cy: Array) -> Array:
    """The z of ``(b - a) x (c - a)``: which side of the line through a and b point c is on (0: on it)."""
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


def polyline_distance(p: Array, q: Array) -> Array:
    """The distance between polylines ``p`` and ``q`` (``(..., m, 2)`` and ``(..., n, 2)``): 0 where a piece of one
    crosses a piece of the other, else the least distance from a vertex of either to a piece of the other (two
    pieces that do not cross are nearest at an end of one of them)."""
    px, py, qx, qy = p[..., 0], p[..., 1], q[..., 0], q[..., 1]
    ax, bx = px[..., :-1, None], px[..., 1:, None]  # p's pieces down, q's across
    ay, by = py[..., :-1, None], py[..., 1:, None]
    cx, dx = qx[..., None, :-1], qx[..., None, 1:]
    cy, dy = qy[..., None, :-1], qy[..., None, 1:]
    to_p = point_segment_distance(qx[..., None, :], qy[..., None, :], ax, ay, bx, by).min(axis=(-2, -1))
    to_q = point_segment_distance(px[..., :, None], py[..., :, None], cx, cy, dx, dy).min(axis=(-2, -1))
    crossed = ((_side(ax, ay, bx, by, cx, cy) * _side(ax, ay, bx, by, dx, dy) < 0.0)
               & (_side(cx, cy, dx, dy, ax, ay) * _side(cx, cy, dx, dy, bx, by) < 0.0)).any(axis=(-2, -1))
    return np.where(crossed, 0.0, np.minimum(to_p, to_q))


def arc_discs(lengths: Array, bends: Array, base: float = 0.0) -> tuple[Array, Array]:
    """A disc about each arc that holds it (centres ``(N, 2)``, radii ``(N,)``): an arc of ``|a| <= pi`` lies in the
    disc on its chord (its points see the chord at a right angle or more), a longer one on its own circle."""
    L, a = np.asarray(lengths, dtype=float), np.asarray(bends, dtype=float)
    return _discs(L, a, *_placed(L, a, base))


def _discs(L: Array, a: Array, theta: Array, g: Array, bases: Array) -> tuple[Array, Array]:
    centres = bases + g / 2.0
    radii = np.hypot(g[:, 0], g[:, 1]) / 2.0
    if np.abs(a).max() > np.pi:  # an arc bent more than half a turn: on its own circle, whose centre is L / a to
        wide = np.abs(a) > np.pi  # the left of its base tangent
        r = L[wide] / a[wide]
        centres[wide] = bases[wide] + np.stack((-np.sin(theta[wide]), np.cos(theta[wide])), axis=-1) * r[:, None]
        radii[wide] = np.abs(r)
    return centres, radii


@functools.lru_cache(maxsize=2)
def _pairs(n: int) -> tuple[Array, Array]:
    """Every pair of arcs that are not neighbours, ``i < j - 1`` (0-based)."""
    return np.triu_indices(n, 2)


def arc_clearance(lengths: Array, bends: Array, base: float = 0.0, points: int = CLEARANCE_POINTS,
                  below: float = np.inf, frames: tuple[Array, Array] | None = None) -> tuple[float, int, int]:
    """The least distance between two arcs that are not neighbours (``|i - j| >= 2``; neighbours meet at their
    junction) of one robot (``(N,)`` lengths and bends), and the two (1-based, ``i < j``): 0 where they cross, and
    ``(inf, 0, 0)`` for fewer than three arcs.

    It is the distance of their polylines (:func:`arc_polylines`), within the two arcs' :func:`polyline_sagitta` of
    theirs.  ``below``: only a pair that may come nearer than it is measured, and ``(inf, 0, 0)`` if none may.  No
    answer is farther than the shortest chord between two arcs (arcs k - 1 and k + 1 are its ends); a pair is passed
    over if its discs (:func:`arc_discs`) are farther apart than that or ``below``, or if its nearest vertices less
    half of each polyline's longest piece (every point of a piece is within half of it of one of its ends) are
    farther than the nearest vertices of any pair; the rest are measured piece by piece (:func:`polyline_distance`),
    ``CLEARANCE_CHUNK`` pairs at a time, so the answer is that of measuring every pair.  ``frames``: the chords and
    frame angles, if computed already."""
    L, a = np.asarray(lengths, dtype=float), np.asarray(bends, dtype=float)
    if L.ndim != 1 or a.shape != L.shape:
        raise ValueError(f"arc_clearance takes one robot's lengths and bends, (N,) each: got {L.shape}, {a.shape}")
    n = len(L)
    if n < 3 or below <= 0.0:  # nothing is nearer than 0
        return np.inf, 0, 0
    placed = _placed(L, a, base, frames)
    chords_ = np.hypot(placed[1][1:-1, 0], placed[1][1:-1, 1])
    bound = min(below, float(chords_.min()) * (1.0 + 1e-9) + 1e-12)  # an answer is no farther (round-off aside)
    i, j = _pairs(n)
    centres, radii = _discs(L, a, *placed)
    dx, dy, reach = centres[i, 0] - centres[j, 0], centres[i, 1] - centres[j, 1], radii[i] + radii[j] + bound
    near = (dx * dx + dy * dy < reach * reach) & (reach > 0.0)  # the discs nearer than the bound
    if not near.any():
        return np.inf, 0, 0
    i, j = i[near], j[near]
    lines = _polylines(L, a, placed[0], placed[2], points)
    piece = np.sqrt((np.diff(lines, axis=1) ** 2).sum(axis=-1)).max(axis=1)  # each polyline's longest piece
    vertices = np.concatenate([_nearest_vertices(lines, i[k:k + CLEARANCE_CHUNK], j[k:k + CLEARANCE_CHUNK])
                               for k in range(0, len(i), CLEARANCE_CHUNK)])
    least = vertices - (piece[i] + piece[j]) / 2.0  # no nearer than this, and no farther than its vertices
    maybe = (least <= vertices.min()) & (least < bound)
    if not maybe.any():
        return np.inf, 0, 0
    i, j = i[maybe], j[maybe]
    dist = np.concatenate([polyline_distance(lines[i[k:k + CLEARANCE_CHUNK]], lines[j[k:k + CLEARANCE_CHUNK]])
                           for k in range(0, len(i), CLEARANCE_CHUNK)])
    k = int(np.argmin(dist))
    if dist[k] >= below:
        return np.inf, 0, 0
    return float(dist[k]), int(i[k]) + 1, int(j[k]) + 1


def _nearest_vertices(lines: Array, i: Array, j: Array) -> Array:
    """For each pair (``i``, ``j``), the distance of the nearest two vertices of polylines i and j."""
    dx = lines[i, :, None, 0] - lines[j, None, :, 0]
    dy = lines[i, :, None, 1] - lines[j, None, :, 1]
    return np.sqrt(dx * dx + dy * dy).min(axis=(-2, -1))


# ------------------------------------------------------------------ the plant of a run (plant/pcc_core.py, concord sim)


class Arm:
    """One PCC robot's true state ``(L_i, a_i)`` and its stops, as the PCC plant core and ``concord sim --plant
    pcc`` hold it: both call these methods, so their bits are the same (docs/design.md, "PCC plant").

    ``low``/``high``: each arc's length stops (cm; None: the arc's own, :data:`NO_LENGTH_LIMITS`), ``bend_limit``:
    the bend stops at ``+-bend_limit`` (rad; None: the robot has none).
    """

    def __init__(self, lengths: Array, bends: Array, low: Array | None = None, high: Array | None = None,
                 bend_limit: float | None = None) -> None:
        self.L = np.array(lengths, dtype=float)
        self.a = np.array(bends, dtype=float)
        if low is None or high is None:
            low, high = np.full(self.a.shape, NO_LENGTH_LIMITS[0]), np.full(self.a.shape, NO_LENGTH_LIMITS[1])
        self.limits = (np.asarray(low, float), np.asarray(high, float))
        self.bend_limit = bend_limit
        self.held: list[tuple[int, str, float, float]] = []  # this step's stops: (segment, what, asked, bound)

    @property
    def n(self) -> int:
        return len(self.L)

    def chords(self) -> Array:
        """``p_i`` (eq. 1), ``(N, 3)``."""
        return chords(self.L, self.a)

    def frame_angles(self) -> Array:
        return frame_angles(self.a)

    def tip(self, p: Array, theta: Array) -> Array:
        """Eq. 21: the global chords summed in segment order."""
        return chain_sum(rotate(p, theta))

    def rel_angles(self, theta: Array, prev: dict[int, int] | None = None) -> Array:
        """The angle of each ``rel_i``: ``a_{i-1}`` (0 for the first), or ``theta_i - theta_j`` for a segment
        whose announced predecessor ``j = prev[i]`` is not ``i - 1`` (a bridged gap)."""
        turn = relative_angles(self.a)
        for i, j in (prev or {}).items():
            if j and j != i - 1:
                turn[i - 1] = theta[i - 1] - theta[j - 1]
        return turn

    def step(self, dt: float, length_rates: Array, bend_rates: Array) -> bool:
        """Euler on the two rates, held at the stops; notes every stop that held (``held``).
        A step to a non-finite state is not taken (False)."""
        free_L, free_a = step(self.L, self.a, dt, length_rates, bend_rates)
        L, a = step(self.L, self.a, dt, length_rates, bend_rates, self.limits, self.bend_limit)
        self.held = []
        for k in np.flatnonzero(L != free_L):
            what = "length_min" if free_L[k] < L[k] else "length_max"
            self.held.append((int(k) + 1, what, float(free_L[k]), float(L[k])))
        if self.bend_limit is not None:
            for k in np.flatnonzero(a != free_a):
                self.held.append((int(k) + 1, "bend", float(free_a[k]), float(a[k])))
        if not (np.isfinite(L).all() and np.isfinite(a).all()):
            return False
        self.L, self.a = L, a
        return True

    def frames(self) -> Array:
        return frames(self.a)
