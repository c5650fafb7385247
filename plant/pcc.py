"""A planar PCC robot that could be built: two rates per segment, frames chained by the bends
(docs/design.md, "PCC plant").

Segment i's state is its bend ``a_i`` and arc length ``L_i``; its frame is not its own, it turns with
every bend before it: ``theta_1 = 0`` (a clamped base) and ``theta_{i+1} = theta_i + a_i``.  Its chord
in its base frame is eq. 1, ``p_i = L_i [sin a_i / a_i, (1 - cos a_i) / a_i, 0]``, and what it can sense
is that chord and its relative rotation ``rel_i = R_{i-1}^T R_i = Rz(a_{i-1})``.  It actuates
``(L_i', a_i')``; its chord then moves in its frame by the Jacobian ``J_f = d p / d(L, a)``, and its
frame turns at ``psi_i' = sum_{j < i} a_j'``.  Every function works on arrays of any leading shape
(a batch of runs, then the segments), with the same operations whatever that shape.
"""

from __future__ import annotations

import numpy as np

from bus_config.defaults import SERIES_BEND  # |a| below this: J_f from its series (the agent's realisation's too)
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
