"""The delay margin of the realtime loop: its characteristic equation, solved in-process (docs/design.md, "Faults").

``concord faults --delay-margin`` holds back every agent's outgoing messages by the same wall delay ``d``
(``delay:segN=d``): a segment's state to its neighbours and its command to the plant.  Its own sense
(plant to agent) and the leader's term (leader to the end agent) are not delayed.  The realtime plant
steps every period ``P = 1 / rate`` by ``h = time_scale / rate`` of sim time with the newest command it
holds (a zero-order hold).  For ``n P < d < (n + 1) P`` that gives, in ticks (:func:`loop_lags`):

* the command sent on the sense of tick ``k`` steps the plant from tick ``k + n`` (lag ``n``);
* the neighbours' states at hand on the sense of tick ``k`` are those of tick ``k - n - 1`` (lag ``n + 1``:
  a state of the same tick is still on its way when the sense is answered);
* the term at hand is that of tick ``k - 1`` (the leader answers tick k's tip while the end agent answers
  its sense);
* the own chord is that of tick ``k``.

Linearised about the converged robot (every global chord ``x_i = p_d / N =: xbar``), eq. 3-6 in global
coordinates, with ``U_m`` the global input of the command sent at tick m::

    x_{m+1} = x_m + h U_{m - n}
    U_m,i   = sum_{j = i +- 1} (x_{m-n-1, j} - x_{m, i}) - [i = N] K (sum_j x_{m-1, j} - p_d) + rotation terms

The rotation terms are the frames' drift while a state is on its way: a segment turns its frame at
``R omega = xbar x U / (1 + |xbar|^2)`` (eq. 4), and a neighbour's chord, sent in one frame and read in
the frame of a later tick, is off by that turn crossed with ``xbar``.  Along ``xbar`` they vanish; across
it they add ``Phi_{m,j} - Phi_{m-n-1,j}`` (j = i - 1 and, below the end, j = i) with
``Phi_{m+1} = Phi_m + h c U_{m-n}``, ``c = |xbar|^2 / (1 + |xbar|^2)``.  Each component is one scalar
chain, and its z-transform gives the characteristic equation

    det( (z - 1) z^n I - h (I - g(z) S)^{-1} M(z) ) = 0,
    M(z) = -Deg + z^{-n-1} Adj - K z^{-1} e_N 1^T,   g(z) = h c z^{-n} sum_{l=1}^{n+1} z^{-l}

(``S`` adds segment i-1's and i's drift to i's input; ``g = 0`` along ``xbar``).  The loop is stable while
every root lies inside the unit circle, and the margin is the smallest delay at which one leaves it: ``n* P``
wall s for the first unstable lag ``n*`` (:func:`model_margin`).  The roots are counted by the argument
principle on ``det Q`` (:func:`roots_outside`); they are also the eigenvalues of the one-tick map on the
history ``(x_m .. x_{m-L}, U_{m-1} .. U_{m-L'})`` (:func:`loop_matrix`, :func:`spectral_radius`), the same
equation solved the other way.

The consensus theory's ``tau* = pi / (2 lambda_max)`` is the margin of ``xdot = -L x(t - tau)``, every
term delayed alike; with ``h -> 0`` the uniform lag of :func:`uniform_lags` tends to it (the discrete
uniform loop ``x_{m+1} = x_m - h A x_{m-D}`` is stable iff ``h lambda < 2 cos(D pi / (2 D + 1))`` for every
eigenvalue of ``A``).  Our loop's own chord is undelayed and its neighbours' states are twice delayed
(the state, then the command), so its margin differs from ``tau*``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

MAX_LAG = 2000  # ticks: a margin search gives up beyond this (no root found)


@dataclass(frozen=True)
class Lags:
    """How many ticks old each input of a command is when the command steps the plant."""

    cmd: int  # the command steps the plant this many ticks after the sense it answers
    state: int  # the neighbours' states at hand are this many ticks older than that sense
    term: int  # the leader's term at hand, likewise
    own: int = 0  # the segment's own chord (0: its own sense)


def loop_lags(wall_delay: float, rate: float) -> Lags:
    """The lags of the realtime loop with every agent's messages held back ``wall_delay`` s (module docstring)."""
    n = math.floor(wall_delay * rate)
    return Lags(cmd=n, state=n + 1, term=1)


def uniform_lags(n: int) -> Lags:
    """Every term of the law ``n`` ticks old, as in ``xdot = -L x(t - tau)`` (the theory's ``tau*``)."""
    return Lags(cmd=0, state=n, term=n, own=n)


def rotation_coupling(target: np.ndarray, segments: int) -> float:
    """``c = |xbar|^2 / (1 + |xbar|^2)`` of the converged chord ``xbar = p_d / N``."""
    r2 = float(np.dot(target, target)) / segments**2
    return r2 / (1.0 + r2)


def loop_matrix(segments: int, h: float, gain: float, lags: Lags, coupling: float = 0.0) -> np.ndarray:
    """The one-tick map of one component of the linearised delayed loop, on its history (module docstring).

    ``coupling``: ``c`` across ``xbar`` (the frames' drift), 0 along it.
    """
    n = segments
    lx = max(lags.own, lags.state, lags.term)
    lu = max(lags.cmd + (lags.state if coupling else 0), 1)
    nx = n * (lx + 1)
    dim = nx + n * lu
    basis = np.eye(dim)
    X = basis[:nx].reshape(lx + 1, n, dim)  # X[l]: x_{m-l}, each entry a row of the map
    Uh = basis[nx:].reshape(lu, n, dim)  # Uh[l]: U_{m-1-l}

    def u_ago(lag: int) -> np.ndarray:  # U_{m-lag}, lag >= 1
        return Uh[lag - 1]

    own, nb = X[lags.own], X[lags.state]
    U = np.zeros((n, dim))
    U[1:] += nb[:-1] - own[1:]  # the predecessor's chord
    U[:-1] += nb[1:] - own[:-1]  # the successor's
    U[-1] -= gain * X[lags.term].sum(axis=0)  # the leader's term at the end
    if coupling and lags.state:
        turned = sum(u_ago(lags.cmd + k) for k in range(1, lags.state + 1))
        assert isinstance(turned, np.ndarray)  # a sum of lags.state >= 1 arrays, never the empty sum's 0
        drift = h * coupling * turned
        U[1:] += drift[:-1]  # the predecessor's frame turned while its state was on its way
        U[:-1] += drift[:-1]  # and my own, since the successor's state was sent
    applied = U if lags.cmd == 0 else u_ago(lags.cmd)
    x_next = X[0] + h * applied
    return np.concatenate([x_next, X[:-1].reshape(-1, dim), U, Uh[:-1].reshape(-1, dim)])


def characteristic_matrix(z: np.ndarray, segments: int, h: float, gain: float, lags: Lags,
                          coupling: float = 0.0) -> np.ndarray:
    """``Q(z) = (z - 1) z^n (I - g(z) S) - h M(z)`` at each point of ``z``: ``det Q(z) = 0`` is the characteristic
    equation of one component (module docstring; ``n`` the command lag), shape ``z.shape + (N, N)``.

    ``M(z) = -Deg z^-own + Adj z^-state - K z^-term e_N 1^T``; ``S`` adds the drift of segment i-1's frame and
    (below the end) of i's own to i's input.
    """
    n = segments
    z = np.asarray(z, dtype=complex).ravel()
    zi = 1.0 / z
    step = (z - 1.0) * z**lags.cmd  # (z - 1) z^n
    g = h * coupling * zi**lags.cmd * sum(zi**k for k in range(1, lags.state + 1)) if coupling else np.zeros_like(z)
    nb = h * zi**lags.state  # a neighbour's chord, state-lag old
    Q = np.zeros((len(z), n, n), dtype=complex)
    rows = np.arange(n)
    degree = np.array([int(i > 0) + int(i < n - 1) for i in range(n)], dtype=float)
    Q[:, rows, rows] = step[:, None] + h * degree[None, :] * (zi**lags.own)[:, None]
    Q[:, rows[:-1], rows[:-1]] -= (step * g)[:, None]  # my own frame's drift (segments below the end)
    Q[:, rows[1:], rows[:-1]] = -(step * g + nb)[:, None]  # the predecessor: its chord and its frame's drift
    Q[:, rows[:-1], rows[1:]] = -nb[:, None]  # the successor
    Q[:, n - 1, :] += (h * gain * zi**lags.term)[:, None]  # the leader's term on the end segment
    return Q


WIND_SAMPLES = 1024  # points on the circle, refined wherever the phase turns faster than MAX_TURN between two
MAX_TURN = math.pi / 4


def roots_outside(radius: float, segments: int, h: float, gain: float, lags: Lags, coupling: float = 0.0) -> int:
    """How many roots of the characteristic equation lie outside the circle ``|z| = radius`` (argument principle);
    with a root on the circle, all ``N (n + 1)`` of them (not a count: a mark of "not inside", which is all that
    :func:`stable` and :func:`root_radius` ask).

    ``det Q`` grows as ``z^(N (n + 1))`` at infinity and has no pole but at 0, so the roots outside number
    ``N (n + 1)`` less its winding number about 0 along the circle.  The circle is sampled until the phase
    turns less than MAX_TURN between neighbouring points (a root close to it turns it fast there).
    """
    theta = np.linspace(0.0, 2.0 * math.pi, WIND_SAMPLES, endpoint=False)
    for _ in range(60):
        det = np.linalg.det(characteristic_matrix(radius * np.exp(1j * theta), segments, h, gain, lags, coupling))
        if not np.all(np.abs(det) > 0):
            return segments * (lags.cmd + 1)  # a root on the circle: count it outside (not stable)
        turn = np.angle(np.roll(det, -1) / det)
        fast = np.nonzero(np.abs(turn) > MAX_TURN)[0]
        if len(fast) == 0:
            return segments * (lags.cmd + 1) - round(float(turn.sum()) / (2.0 * math.pi))
        ends = np.append(theta[1:], 2.0 * math.pi)[fast]
        middles = 0.5 * (theta[fast] + ends)
        middles = middles[(middles > theta[fast]) & (middles < ends)]
        if len(middles) == 0:  # the phase jumps between neighbouring floats: a root on the circle between two
            break
        theta = np.sort(np.concatenate([theta, middles]))
    # a root on the circle between sample points (an exact bound: h K = 1 with no lag, e^(+-i pi/3)): counted
    # outside, as one on a point is
    return segments * (lags.cmd + 1)


def stable(segments: int, h: float, gain: float, lags: Lags, coupling: float = 0.0) -> bool:
    """Every root of both components (along and across ``xbar``) inside the unit circle."""
    return all(roots_outside(1.0, segments, h, gain, lags, c) == 0 for c in {0.0, coupling})


def root_radius(segments: int, h: float, gain: float, lags: Lags, coupling: float = 0.0, tol: float = 1e-6) -> float:
    """The largest root modulus of both components, bisected on circles to ``tol`` (from the root count)."""

    def outside(r: float) -> bool:
        return any(roots_outside(r, segments, h, gain, lags, c) for c in {0.0, coupling})

    lo, hi = 0.0, 2.0
    while outside(hi):
        lo, hi = hi, 2.0 * hi
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if outside(mid) else (lo, mid)
    return 0.5 * (lo + hi)


def spectral_radius(segments: int, h: float, gain: float, lags: Lags, coupling: float = 0.0) -> float:
    """The largest eigenvalue modulus of the one-tick map (:func:`loop_matrix`), over both components: the
    characteristic equation's roots, computed the other way."""
    comps = (0.0, coupling) if coupling else (0.0,)
    return max(float(np.max(np.abs(np.linalg.eigvals(loop_matrix(segments, h, gain, lags, c))))) for c in comps)


def first_unstable(segments: int, h: float, gain: float, lags_of: Callable[[int], Lags],
                   coupling: float = 0.0) -> int:
    """The smallest lag ``n`` whose loop has a root on or outside the unit circle."""
    for n in range(MAX_LAG + 1):
        if not stable(segments, h, gain, lags_of(n), coupling):
            return n
    raise ValueError(f"no unstable lag up to {MAX_LAG} ticks")


def process_lags(n: int) -> Lags:
    """:func:`loop_lags` of a delay of ``n`` to ``n + 1`` periods."""
    return Lags(cmd=n, state=n + 1, term=1)


def model_margin(segments: int, rate: float, time_scale: float, gain: float, target: np.ndarray) -> dict:
    """The delay margin of the loop of :func:`loop_lags`: every wall delay below ``wall_s`` converges, one just
    above it does not; with the largest root modulus just below it and at it."""
    return dict(_model_margin(segments, rate, time_scale, gain, tuple(float(x) for x in target)))


@functools.lru_cache(maxsize=32)
def _model_margin(segments: int, rate: float, time_scale: float, gain: float, target: tuple[float, ...]) -> dict:
    h = time_scale / rate
    c = rotation_coupling(np.array(target), segments)
    n = first_unstable(segments, h, gain, process_lags, c)
    below = root_radius(segments, h, gain, process_lags(n - 1), c) if n else math.nan
    at = root_radius(segments, h, gain, process_lags(n), c)
    return {"ticks": n, "wall_s": n / rate, "sim_s": n * h, "radius_below": below, "radius_at": at,
            "rotation_coupling": c}


def levin_may_bound(lag: int) -> float:
    """``x_{m+1} = x_m - q x_{m-lag}`` is asymptotically stable iff ``0 < q < 2 cos(lag pi / (2 lag + 1))``."""
    return 2.0 * math.cos(lag * math.pi / (2 * lag + 1))
