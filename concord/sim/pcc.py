"""The consensus law on a buildable planar PCC robot, in one process, over a batch of runs
(docs/design.md, "PCC plant").

Each tick, for every run of the batch (arrays ``(B, N)``):

1. the plant (``plant.pcc``) turns the state ``(L, a)`` into what each segment senses, ``p_i`` and
   ``rel_i = Rz(a_{i-1})``, and what the leader needs, the tip and ``R_N``;
2. the leader switches waypoints (eq. 7-9) and forms its term ``-R_N^T K E`` (eq. 5-6);
3. every segment runs the law, ``segment_agent.local_law.segment_command_floats`` itself on arrays
   (eq. 3-4): ``(v_i, omega_i)``;
4. every segment realises it through its two rates, the operations of ``segment_agent.realise`` on
   arrays: ``J_f (L', a') = v_i + (omega_i - psi_i') z x p_i``, ``psi_i'`` relayed down the chain one
   tick late (``late``: the state message of round k carries ``r_j(k) = psi_j'(k-1) + a_j'(k-1)``),
   within the tick (``exact``: a sweep down the chain) or not at all (``naive``: ``v_i`` alone);
5. the plant steps ``(L, a)`` by Euler, held at the robot's stops (bend and length limits).

``kinematic`` runs the same law on the paper's plant instead (three independent rates per segment:
``p_i += v_i dt``, ``theta_i += omega_i dt``), the planar case of ``concord.sim.vectorised``, for
comparison.

:func:`simulate_reference` runs one PCC run segment by segment on plain floats through
``segment_agent.realise`` and ``tip_leader.law.Switcher``, as the agents and the leader will; the batch
equals it bit for bit wherever numpy's sin, cos and atan2 round as the C library's do
(tests/unit/concord/test_pcc_sim.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bus_config import defaults as D
from concord.config import RunConfig
from concord.sim.vectorised import SimResult
from plant import pcc
from plant.kinematics import rotz
from plant.pcc_core import PccWatch
from segment_agent.local_law import FloatMsg, segment_command_floats
from segment_agent.realise import SERIES_HALF, realise, relay
from tip_leader.law import Switcher, error_norm_floats, leader_term_floats, tip_error_floats

Array = np.ndarray
Parts = tuple[Array, ...]
#: how the law's three rates reach the plant: PCC relays, PCC naive, or the paper's three-rate plant
MODES = ("late", "exact", "naive", "kinematic")


@dataclass(frozen=True)
class PccSettings:
    """How a batch runs: the step, the realisation, the robot's stops and when a run counts as diverged."""

    dt: float = D.DT
    mode: str = "late"
    gamma: float = D.GAMMA
    bend_limit: float | None = None  # rad: the stops at +-bend_limit
    length_limits: tuple[float, float] | None = None  # cm
    blowup: float = 1.0e6  # cm: a length or |E| beyond this (or not finite) stops the run as diverged
    floor: float = 1.0e-6  # ``deviation`` compares |E| with |E_l| e^{-K t} while |E| > floor |E_l|
    record_tips: bool = True
    stop_when_done: bool = False  # end once every run has reached its last waypoint or diverged

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not self.dt > 0:
            raise ValueError(f"dt: must be > 0, got {self.dt!r}")


@dataclass
class PccBatch:
    """A batch's outcome: ``|E|`` (and the tips) per tick, and figures per run (``(B,)``)."""

    settings: PccSettings
    gains: Array  # (B,)
    dts: Array  # (B,)
    waypoints: Array  # (B, m, 3)
    errors: Array  # (T+1, B): |E| against the waypoint active at that tick (after switching)
    tips: Array | None  # (T+1, B, 3)
    lengths: Array  # (B, N) at the end (the arcs of the chords for ``kinematic``)
    bends: Array  # (B, N)
    arrivals: Array  # (B, m): the tick each waypoint's gamma ball was entered, -1 if never
    diverged_at: Array  # (B,): the tick a run diverged at, -1 if it did not
    deviation: Array  # (B,): max | |E| / (|E_l| e^{-K (t - t_l)}) - 1 | while |E| > floor |E_l|
    deviation_gamma: Array  # (B,): the same while |E| >= gamma (before each arrival)
    deviation_euler: Array  # (B,): the same against Euler's ``|E_l| (1 - K dt)^(k - k_l)`` while |E| >= gamma
    bend_peak: Array  # (B,): the largest |a| of any segment at any tick
    length_low: Array  # (B,)
    length_high: Array  # (B,)
    sigma_low: Array  # (B,): the smallest singular value of any J_f at any tick (cm)
    damped: Array  # (B,): segment-ticks solved with damping
    bend_clamps: Array  # (B,): segment-ticks the bend stops held
    length_clamps: Array  # (B,): segment-ticks the length stops held

    @property
    def ticks(self) -> int:
        return len(self.errors) - 1

    @property
    def diverged(self) -> Array:
        return self.diverged_at >= 0

    @property
    def reached(self) -> Array:
        """``(B,)``: how many waypoints each run reached."""
        return (self.arrivals >= 0).sum(axis=1)

    def arrival_list(self, run: int | np.integer) -> list[int]:
        """The arrival ticks of run ``run``, as ``concord.analysis.metrics.path_rmse`` takes them."""
        a = self.arrivals[run]
        return a[a >= 0].tolist()


# ------------------------------------------------------------------ what the plants publish


@dataclass
class PlantView:
    """One tick's messages: every segment's sense and the leader's tip and ``R_N``."""

    p: Parts  # 3 arrays (..., N): the chord in the segment's frame
    rel: Parts  # 9 arrays (..., N): rel_i row-major (rotz's entries)
    tip: Parts  # 3 arrays (...,)
    r_end: Parts  # 9 arrays (...,): R_N row-major


def rotz_entries(angle: Array) -> Parts:
    """``plant.kinematics.rotz(angle)``'s nine entries, row-major (the same values)."""
    c, s = np.cos(angle), np.sin(angle)
    z, o = np.zeros_like(c), np.ones_like(c)
    return c, -s, z, s, c, z, z, z, o


def _view(p: Array, theta: Array, turn: Array) -> PlantView:
    tip = pcc.chain_sum(pcc.rotate(p, theta))
    return PlantView((p[..., 0], p[..., 1], p[..., 2]), rotz_entries(turn), (tip[..., 0], tip[..., 1], tip[..., 2]),
                     rotz_entries(theta[..., -1]))


def plant_view(lengths: Array, bends: Array) -> PlantView:
    """``plant.pcc`` on the state ``(..., N)``: the senses, the tip and the end frame."""
    return _view(pcc.chords(lengths, bends), pcc.frame_angles(bends), pcc.relative_angles(bends))


def kinematic_view(p: Array, theta: Array) -> PlantView:
    """The paper's plant, planar: local chords ``(..., N, 3)`` and frame angles ``(..., N)``."""
    turn = np.empty_like(theta)
    turn[..., 0] = theta[..., 0]
    turn[..., 1:] = theta[..., 1:] - theta[..., :-1]
    return _view(p, theta, turn)


# ------------------------------------------------------------------ the law, every segment at once


def _cols(parts: Parts, cols: slice | int) -> Parts:
    return tuple(x[..., cols] for x in parts)


def chain_command(view: PlantView, term: Parts) -> tuple[Parts, Parts]:
    """Eq. 3-4 for every segment: ``segment_command_floats`` itself on arrays, the first, inner and last
    rows apart (their neighbours differ).  Returns ``(v, omega)``, three arrays ``(..., N)`` each."""
    n = view.p[0].shape[-1]
    p, rel = view.p, view.rel
    if n == 1:
        v1, w1 = segment_command_floats(p, rel, None, None, [t[..., None] for t in term])
        return tuple(v1), tuple(w1)
    groups = [segment_command_floats(_cols(p, 0), _cols(rel, 0), None, (_cols(p, 1), _cols(rel, 1)))]
    if n > 2:
        inner = slice(1, n - 1)
        prev = (_cols(p, slice(0, n - 2)), _cols(rel, slice(0, n - 2)))
        nxt = (_cols(p, slice(2, n)), _cols(rel, slice(2, n)))
        groups.append(segment_command_floats(_cols(p, inner), _cols(rel, inner), prev, nxt))
    last = n - 1
    groups.append(segment_command_floats(_cols(p, last), _cols(rel, last), (_cols(p, last - 1), _cols(rel, last - 1)),
                                         None, term))
    v = tuple(_join([np.asarray(g[0][c]) for g in groups]) for c in range(3))
    w = tuple(_join([np.asarray(g[1][c]) for g in groups]) for c in range(3))
    return v, w


def _join(blocks: list[Array]) -> Array:
    """Row blocks (the first ``(...,)``, the inner ``(..., N-2)``, the last ``(...,)``) side by side: ``(..., N)``."""
    return np.concatenate([blocks[0][..., None], *blocks[1:-1], blocks[-1][..., None]], axis=-1)


def chain_command_global(lengths: Array, bends: Array, targets: Array, gains: Array) -> tuple[Array, Array]:
    """The law from global chords: ``u_i = R_i^T sum_j (Gp_j - Gp_i) + [i = N] (-R_N^T K E)``, then eq. 4.

    Equal to eq. 3 (``chain_command``) to round-off: ``R_i^T Gp_j = R_i^T R_j p_j = iR_j p_j``.  For the
    tests; ``(v, omega)`` as ``(..., N, 3)`` arrays.
    """
    g = pcc.global_chords(lengths, bends)
    R = pcc.frames(bends)
    diff = np.zeros_like(g)
    diff[..., 1:, :] += g[..., :-1, :] - g[..., 1:, :]
    diff[..., :-1, :] += g[..., 1:, :] - g[..., :-1, :]
    error = pcc.tip(lengths, bends) - targets
    diff[..., -1, :] -= np.asarray(gains)[..., None] * error
    u = np.einsum("...ji,...j->...i", R, diff)
    p = pcc.chords(lengths, bends)
    scale = 1.0 / (1.0 + np.sum(p * p, axis=-1))
    v = (u + p * np.sum(p * u, axis=-1)[..., None]) * scale[..., None]
    return v, np.cross(p, u) * scale[..., None]


# ------------------------------------------------------------------ the realisation, every segment at once


@dataclass
class Solver:
    """``segment_agent.realise.solve_damped``'s parts that do not depend on the target, ``(..., N)`` each."""

    j00: Array
    j01: Array
    j10: Array
    j11: Array
    a: Array  # J J^T + mu^2 I = [[a, b], [b, d]]
    b: Array
    d: Array
    det: Array
    smallest: Array  # J's smallest singular value
    mu: Array

    def solve(self, t0: Array, t1: Array) -> tuple[Array, Array]:
        """``x = J^T (J J^T + mu^2 I)^{-1} t``."""
        y0, y1 = (self.d * t0 - self.b * t1) / self.det, (self.a * t1 - self.b * t0) / self.det
        return self.j00 * y0 + self.j10 * y1, self.j01 * y0 + self.j11 * y1


def arcs_of_chords(p0: Array, p1: Array) -> tuple[Array, Array]:
    """``segment_agent.realise.arc_of_chord`` on arrays."""
    a = 2.0 * np.arctan2(p1, p0)
    half = 0.5 * a
    small = np.abs(half) < SERIES_HALF
    safe = np.where(small, 1.0, half)
    ratio = np.where(small, 1.0 + half * half / 6.0, safe / np.sin(safe))
    return np.sqrt(p0 * p0 + p1 * p1) * ratio, a


def solver(lengths: Array, bends: Array) -> Solver:
    """``J_f`` (``plant.pcc.chord_jacobian``: the agent's bits) and its damped normal matrix."""
    j = pcc.chord_jacobian(lengths, bends)
    j00, j01, j10, j11 = j[..., 0, 0], j[..., 0, 1], j[..., 1, 0], j[..., 1, 1]
    a, b, d = j00 * j00 + j01 * j01, j00 * j10 + j01 * j11, j10 * j10 + j11 * j11
    half_trace, det = 0.5 * (a + d), a * d - b * b
    smallest = np.sqrt(np.maximum(half_trace - np.sqrt(np.maximum(half_trace * half_trace - det, 0.0)), 0.0))
    r = smallest / D.SIGMA_DAMP
    mu = np.where(smallest >= D.SIGMA_DAMP, 0.0, D.MAX_DAMPING * np.sqrt(np.maximum(1.0 - r * r, 0.0)))
    m2 = mu * mu
    a, d = a + m2, d + m2
    return Solver(j00, j01, j10, j11, a, b, d, a * d - b * b, smallest, mu)


def realise_chain(p: Parts, v: Parts, w: Parts, psi_late: Array, mode: str) -> tuple[Array, Array, Array, Solver]:
    """``(L', a', psi')`` of every segment, ``(..., N)``: ``segment_agent.realise.realise`` on arrays.

    ``psi_late``: the frame rates relayed one tick late (``late``); ``exact`` sweeps down the chain within
    the tick; ``naive`` ignores the frame.
    """
    s = solver(*arcs_of_chords(p[0], p[1]))
    if mode == "exact":
        return (*_sweep(p, v, w, s), s)
    if mode == "naive":
        psi = np.zeros_like(p[0])
        turn: Array | float = 0.0
    else:
        psi = psi_late
        turn = w[2] - psi
    x0, x1 = s.solve(v[0] - turn * p[1], v[1] + turn * p[0])
    return x0, x1, psi, s


def _sweep(p: Parts, v: Parts, w: Parts, s: Solver) -> tuple[Array, Array, Array]:
    """The exact relay: segment i takes ``psi_i' = relay(psi_{i-1}', a_{i-1}')`` of this tick, in chain order."""
    x0, x1, psi = np.empty_like(p[0]), np.empty_like(p[0]), np.empty_like(p[0])
    here = np.zeros_like(p[0][..., 0])
    for i in range(p[0].shape[-1]):
        psi[..., i] = here
        turn = w[2][..., i] - here
        t0 = v[0][..., i] - turn * p[1][..., i]
        t1 = v[1][..., i] + turn * p[0][..., i]
        y0 = (s.d[..., i] * t0 - s.b[..., i] * t1) / s.det[..., i]
        y1 = (s.a[..., i] * t1 - s.b[..., i] * t0) / s.det[..., i]
        x0[..., i] = s.j00[..., i] * y0 + s.j10[..., i] * y1
        x1[..., i] = s.j01[..., i] * y0 + s.j11[..., i] * y1
        here = relay(here, x1[..., i])
    return x0, x1, psi


def late_relay(psi: Array, bend_rates: Array) -> Array:
    """The next tick's ``psi'``: segment i hears ``r_{i-1} = psi_{i-1}' + a_{i-1}'`` of this tick; the base 0."""
    out = np.zeros_like(psi)
    out[..., 1:] = relay(psi[..., :-1], bend_rates[..., :-1])
    return out


# ------------------------------------------------------------------ the leader's books, every run at once


def initial_arcs(batch: int, segments: int, length: float = D.SEGMENT_LENGTH,
                 bend: float = D.INIT_BEND) -> tuple[Array, Array]:
    """The project's initial shape (``plant.kinematics.initial_state``) as PCC states: ``(B, N)`` each."""
    return np.full((batch, segments), float(length)), np.full((batch, segments), float(bend))


class _Books:
    """Per run: the switching rule's state (``tip_leader.law.Switcher``), arrivals, deviation, divergence."""

    def __init__(self, batch: int, m: int) -> None:
        self.batch, self.m = batch, m
        self.active, self.reached = np.zeros(batch, dtype=int), np.zeros(batch, dtype=int)
        self.arrivals = np.full((batch, m), -1)
        self.e_switch, self.k_switch = np.full(batch, np.nan), np.zeros(batch, dtype=int)
        self.deviation, self.deviation_gamma, self.deviation_euler = np.zeros(batch), np.zeros(batch), np.zeros(batch)
        self.diverged_at = np.full(batch, -1)

    def switch(self, waypoints: Array, tip: Parts, gamma: float, k: int) -> tuple[Parts, Array]:
        """Eq. 7-9 for every run; returns the active targets and ``|E|`` against them."""
        rows = np.arange(self.batch)
        target = waypoints[rows, self.active]
        norm = _norm(tip, target)
        hit = (self.reached < self.m) & (norm < gamma)
        self.arrivals[rows[hit], self.reached[hit]] = k
        self.reached += hit
        move = hit & (self.active + 1 < self.m)
        self.active += move
        if move.any():
            target = waypoints[rows, self.active]
            norm = np.where(move, _norm(tip, target), norm)
        fresh = move | (k == 0)
        self.e_switch = np.where(fresh, norm, self.e_switch)
        self.k_switch = np.where(fresh, k, self.k_switch)
        return (target[:, 0], target[:, 1], target[:, 2]), norm

    def track(self, norm: Array, gains: Array, dts: Array, k: int, floor: float, gamma: float) -> None:
        """The largest ``| |E| / (|E_l| e^{-K (t - t_l)}) - 1 |`` so far, over the two windows."""
        expected = self.e_switch * np.exp(-gains * ((k - self.k_switch) * dts))
        live = self.diverged_at < 0
        dev = np.abs(norm / expected - 1.0)
        wide = live & (norm > floor * self.e_switch)
        self.deviation = np.where(wide, np.maximum(self.deviation, dev), self.deviation)
        narrow = live & (norm >= gamma) & (self.reached < self.m)
        self.deviation_gamma = np.where(narrow, np.maximum(self.deviation_gamma, dev), self.deviation_gamma)
        euler = self.e_switch * np.abs(1.0 - gains * dts) ** (k - self.k_switch)
        dev_euler = np.abs(norm / euler - 1.0)
        self.deviation_euler = np.where(narrow, np.maximum(self.deviation_euler, dev_euler), self.deviation_euler)

    def mark_diverged(self, finite: Array, size: Array, norm: Array, blowup: float, k: int) -> None:
        bad = ~(finite & np.isfinite(norm)) | (size > blowup) | (norm > blowup)
        self.diverged_at = np.where(bad & (self.diverged_at < 0), k, self.diverged_at)

    @property
    def done(self) -> bool:
        return bool(np.all((self.reached >= self.m) | (self.diverged_at >= 0)))


def _norm(tip: Parts, target: Array) -> Array:
    """``error_norm_floats(tip_error_floats(tip, target))`` on arrays."""
    e0, e1, e2 = tip[0] - target[:, 0], tip[1] - target[:, 1], tip[2] - target[:, 2]
    return np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


class _Stats:
    """Extremes and counts over a batch's ticks."""

    def __init__(self, batch: int) -> None:
        self.bend_peak, self.length_low, self.length_high = np.zeros(batch), np.full(batch, np.inf), np.full(batch,
                                                                                                         -np.inf)
        self.sigma_low = np.full(batch, np.inf)
        self.damped, self.bend_clamps, self.length_clamps = (np.zeros(batch, dtype=int) for _ in range(3))

    def observe(self, L: Array, a: Array) -> None:
        bends_ok, lengths_ok = np.isfinite(a).all(axis=1), ~np.isnan(L).any(axis=1)  # an infinite L counts
        self.bend_peak = np.where(bends_ok, np.maximum(self.bend_peak, np.abs(a).max(axis=1)), self.bend_peak)
        self.length_low = np.where(lengths_ok, np.minimum(self.length_low, L.min(axis=1)), self.length_low)
        self.length_high = np.where(lengths_ok, np.maximum(self.length_high, L.max(axis=1)), self.length_high)

    def observe_solver(self, s: Solver, live: Array) -> None:
        low = np.where(live, s.smallest.min(axis=1), np.inf)
        self.sigma_low = np.minimum(self.sigma_low, np.where(np.isfinite(low), low, np.inf))
        self.damped += ((s.mu > 0.0).sum(axis=1) * live).astype(int)


# ------------------------------------------------------------------ the plants' steps


@dataclass
class Stops:
    """The robot's stops per run: ``|a| <= bend`` and ``low <= L <= high`` (``(B, 1)`` each; inf: none; without
    length limits ``0 <= L``, :data:`plant.pcc.NO_LENGTH_LIMITS`)."""

    bend: Array
    low: Array
    high: Array

    @classmethod
    def of(cls, settings: PccSettings, batch: int, bend_limits: Array | None = None,
           length_limits: Array | None = None) -> Stops:
        """The settings' stops for every run, or per run (``bend_limits (B,)``, ``length_limits (B, 2)``)."""
        bend = settings.bend_limit if bend_limits is None else bend_limits
        lengths = settings.length_limits if length_limits is None else length_limits
        bend_col = np.broadcast_to(np.asarray(np.inf if bend is None else bend, dtype=float), (batch,))[:, None]
        pair = np.broadcast_to(np.asarray(pcc.NO_LENGTH_LIMITS if lengths is None else lengths, dtype=float),
                               (batch, 2))
        return cls(bend_col.copy(), pair[:, :1].copy(), pair[:, 1:].copy())

    def hold(self, L: Array, a: Array) -> tuple[Array, Array]:
        """``plant.pcc.step``'s clamps, per run."""
        return np.clip(L, self.low, self.high), np.clip(a, -self.bend, self.bend)


class _PccPlant:
    """The state ``(L, a)``; Euler on the two rates, held at the stops."""

    def __init__(self, settings: PccSettings, lengths: Array, bends: Array, stops: Stops) -> None:
        self.mode = settings.mode
        self.L, self.a = np.array(lengths, dtype=float), np.array(bends, dtype=float)
        self.psi_late = np.zeros_like(self.L)
        self.stops = stops

    def view(self) -> PlantView:
        return plant_view(self.L, self.a)

    def arcs(self) -> tuple[Array, Array]:
        return self.L, self.a

    def size(self) -> tuple[Array, Array]:
        return np.isfinite(self.L).all(axis=1) & np.isfinite(self.a).all(axis=1), np.abs(self.L).max(axis=1)

    def step(self, view: PlantView, v: Parts, w: Parts, hold: Array, dts: Array, stats: _Stats) -> None:
        l_rate, a_rate, psi, s = realise_chain(view.p, v, w, self.psi_late, self.mode)
        stats.observe_solver(s, ~hold[:, 0])
        l_rate, a_rate = np.where(hold, 0.0, l_rate), np.where(hold, 0.0, a_rate)
        self.psi_late = late_relay(psi, a_rate)
        free_L, free_a = pcc.step(self.L, self.a, dts, l_rate, a_rate)
        self.L, self.a = self.stops.hold(free_L, free_a)
        stats.length_clamps += (self.L != free_L).sum(axis=1)
        stats.bend_clamps += (self.a != free_a).sum(axis=1)


class _KinematicPlant:
    """The paper's plant, planar: ``p_i += v_i dt``, ``theta_i += omega_i dt`` (no stops).

    Its ``arcs`` are the PCC state with the same global chords (:func:`implied_arcs`): what a PCC robot
    must bend to follow it.
    """

    def __init__(self, lengths: Array, bends: Array) -> None:
        self.p = pcc.chords(lengths, bends)
        self.theta = pcc.frame_angles(bends)
        self.beta = self.theta + 0.5 * np.asarray(bends, dtype=float)  # global chord angles, unwrapped in time

    def view(self) -> PlantView:
        return kinematic_view(self.p, self.theta)

    def arcs(self) -> tuple[Array, Array]:
        return implied_arcs(np.hypot(self.p[..., 0], self.p[..., 1]), self.beta)

    def size(self) -> tuple[Array, Array]:
        return np.isfinite(self.p).all(axis=(1, 2)), np.abs(self.p).max(axis=(1, 2))

    def step(self, view: PlantView, v: Parts, w: Parts, hold: Array, dts: Array, stats: _Stats) -> None:
        rates = np.where(hold[..., None], 0.0, np.stack(v, axis=-1))
        self.p = self.p + dts[..., None] * rates
        self.theta = self.theta + dts * np.where(hold, 0.0, w[2])
        g = pcc.rotate(self.p, self.theta)
        turn = np.arctan2(g[..., 1], g[..., 0]) - self.beta
        self.beta = self.beta + (turn - 2.0 * np.pi * np.round(turn / (2.0 * np.pi)))


def implied_arcs(chord_lengths: Array, chord_angles: Array) -> tuple[Array, Array]:
    """The PCC state whose global chords have these lengths and (unwrapped) angles ``beta_i``: the base
    clamped, ``a_i = 2 (beta_i - theta_i)`` and ``theta_{i+1} = theta_i + a_i``, so ``a_i = 2 beta_i - 4 beta_{i-1}
    + 4 beta_{i-2} - ...``; ``L_i = |Gp_i| (a_i/2) / sin(a_i/2)``, infinite where ``|a_i| >= 2 pi`` (no arc)."""
    a = np.empty_like(chord_angles)
    theta = np.zeros_like(chord_angles[..., 0])
    for i in range(chord_angles.shape[-1]):
        a[..., i] = 2.0 * (chord_angles[..., i] - theta)
        theta = theta + a[..., i]
    half = 0.5 * a
    small = np.abs(half) < SERIES_HALF
    safe = np.where(small, 1.0, half)
    ratio = np.where(small, 1.0 + half * half / 6.0, safe / np.sin(safe))
    return np.where(np.abs(a) < 2.0 * np.pi, chord_lengths * ratio, np.inf), a


def simulate_batch(settings: PccSettings, gains: Array | float, waypoints: Array, lengths: Array, bends: Array,
                   ticks: int, dts: Array | None = None, bend_limits: Array | None = None,
                   length_limits: Array | None = None) -> PccBatch:
    """Run the batch ``ticks`` steps from ``(lengths, bends)`` (``(B, N)``).

    ``gains``: K per run or one; ``waypoints``: ``(m, 3)`` for every run or ``(B, m, 3)``; ``dts``,
    ``bend_limits`` (``(B,)``, inf: none) and ``length_limits`` (``(B, 2)``): per run, in place of the
    settings'.  A diverged run is held where it stopped.
    """
    L = np.asarray(lengths, dtype=float)
    batch = L.shape[0]
    gains = np.broadcast_to(np.asarray(gains, dtype=float), (batch,)).copy()
    steps = np.full(batch, settings.dt) if dts is None else np.broadcast_to(np.asarray(dts, float), (batch,)).copy()
    wps = _as_batch_waypoints(waypoints, batch)
    if settings.mode == "kinematic":
        plant: _PccPlant | _KinematicPlant = _KinematicPlant(L, bends)
    else:
        plant = _PccPlant(settings, L, bends, Stops.of(settings, batch, bend_limits, length_limits))
    books, stats = _Books(batch, wps.shape[1]), _Stats(batch)
    errors = np.empty((ticks + 1, batch))
    tips = np.empty((ticks + 1, batch, 3)) if settings.record_tips else None
    last = ticks
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for k in range(ticks + 1):
            view = plant.view()
            target, norm = books.switch(wps, view.tip, settings.gamma, k)
            errors[k] = norm
            if tips is not None:
                tips[k] = np.stack(view.tip, axis=-1)
            books.track(norm, gains, steps, k, settings.floor, settings.gamma)
            arc_L, arc_a = plant.arcs()
            stats.observe(arc_L, arc_a)
            books.mark_diverged(*plant.size(), norm, settings.blowup, k)
            if k == ticks or (settings.stop_when_done and books.done):
                last = k
                break
            term = leader_term_floats(view.r_end, tip_error_floats(view.tip, target), gains)
            v, w = chain_command(view, tuple(term))
            plant.step(view, v, w, (books.diverged_at >= 0)[:, None], steps[:, None], stats)
    end_L, end_a = plant.arcs()
    return PccBatch(
        settings=settings, gains=gains, dts=steps, waypoints=wps, errors=errors[: last + 1],
        tips=None if tips is None else tips[: last + 1], lengths=end_L, bends=end_a, arrivals=books.arrivals,
        diverged_at=books.diverged_at, deviation=books.deviation, deviation_gamma=books.deviation_gamma,
        deviation_euler=books.deviation_euler,
        bend_peak=stats.bend_peak, length_low=stats.length_low, length_high=stats.length_high,
        sigma_low=stats.sigma_low, damped=stats.damped, bend_clamps=stats.bend_clamps,
        length_clamps=stats.length_clamps,
    )


def _as_batch_waypoints(waypoints: Array, batch: int) -> Array:
    w = np.asarray(waypoints, dtype=float)
    if w.ndim == 2:
        w = np.broadcast_to(w, (batch, *w.shape))
    if w.ndim != 3 or w.shape[0] != batch or w.shape[2] != 3 or w.shape[1] == 0:
        raise ValueError(f"waypoints: expected (m, 3) or ({batch}, m, 3), got {np.shape(waypoints)}")
    return np.ascontiguousarray(w)


def run_ticks(duration: float, dt: float) -> int:
    """The ticks of ``duration`` s at ``dt`` (at least one)."""
    return max(1, math.ceil(duration / dt - 1e-9))


# ------------------------------------------------------------------ one run, as the agents will run it


@dataclass
class ReferenceRun:
    """One run of :func:`simulate_reference`: per tick the tip, ``|E|`` and every segment's rates; the end state."""

    tips: Array  # (T+1, 3)
    errors: Array  # (T+1,)
    lengths: Array  # (N,)
    bends: Array  # (N,)
    length_rates: list[list[float]] = field(default_factory=list)  # per tick, per segment
    bend_rates: list[list[float]] = field(default_factory=list)
    relayed: list[list[float]] = field(default_factory=list)  # per tick: the psi' each segment used


def simulate_reference(settings: PccSettings, gain: float, waypoints: Array, lengths: Array, bends: Array,
                       ticks: int) -> ReferenceRun:
    """One PCC run: every agent's command on plain floats (``segment_agent.local_law``, ``segment_agent.realise``),
    the leader's (``tip_leader.law``), the plant on ``plant.pcc``; the relay as the protocol carries it."""
    if settings.mode == "kinematic":
        raise ValueError("simulate_reference runs the PCC plant (late, exact or naive)")
    L = np.array(lengths, dtype=float)[None, :]
    a = np.array(bends, dtype=float)[None, :]
    n = L.shape[1]
    switcher = Switcher(np.asarray(waypoints, dtype=float), settings.gamma)
    sent = [0.0] * n  # r_i of the last round: psi_i' + a_i'
    out = ReferenceRun(np.empty((ticks + 1, 3)), np.empty(ticks + 1), L[0], a[0])
    for k in range(ticks + 1):
        view = plant_view(L, a)
        tip = [float(t[0]) for t in view.tip]
        switcher.update(tip)
        error = tip_error_floats(tip, switcher.target_floats)
        out.tips[k], out.errors[k] = tip, error_norm_floats(error)
        if k == ticks:
            break
        term = leader_term_floats([float(r[0]) for r in view.r_end], error, gain)
        l_rates, a_rates, psis, sent = _agents_round(settings.mode, view, term, sent)
        out.length_rates.append(l_rates)
        out.bend_rates.append(a_rates)
        out.relayed.append(psis)
        L, a = pcc.step(L, a, settings.dt, np.array([l_rates]), np.array([a_rates]),
                        settings.length_limits or pcc.NO_LENGTH_LIMITS, settings.bend_limit)
    out.lengths, out.bends = L[0], a[0]
    return out


def _agents_round(mode: str, view: PlantView, term: list[float], heard: list[float]
                  ) -> tuple[list[float], list[float], list[float], list[float]]:
    """Every agent's command of one round, in chain order: ``(L', a', psi' used, relays sent on)``.

    ``late``: segment i uses what segment i-1 sent last round; ``exact``: what it sent this round.
    """
    n = view.p[0].shape[-1]
    p = [[float(c[0, i]) for c in view.p] for i in range(n)]
    rel = [[float(c[0, i]) for c in view.rel] for i in range(n)]
    l_rates: list[float] = []
    a_rates: list[float] = []
    psis: list[float] = []
    sent: list[float] = []
    for i in range(n):
        prev = (p[i - 1], rel[i - 1]) if i > 0 else None
        nxt = (p[i + 1], rel[i + 1]) if i + 1 < n else None
        v, w = segment_command_floats(p[i], rel[i], prev, nxt, term if i == n - 1 else None)
        psi = 0.0 if i == 0 or mode == "naive" else (heard[i - 1] if mode == "late" else sent[i - 1])
        l_rate, a_rate, _mu = realise(p[i], v, w, psi, naive=mode == "naive")
        l_rates.append(l_rate)
        a_rates.append(a_rate)
        psis.append(psi)
        sent.append(relay(psi, a_rate))
    return l_rates, a_rates, psis, sent


# ---------------------------------------------------------- one run of a configuration (concord sim --plant pcc)


def arm_of(cfg: RunConfig) -> pcc.Arm:
    """The PCC robot of run ``cfg`` at its start: its description's lengths, stops and the start bend."""
    robot = cfg.robot_model()
    low, high = robot.limits_arrays()  # without a description's limits, an arc's own: 0 <= L
    return pcc.Arm(np.array(robot.lengths), np.full(cfg.segments, float(cfg.init_bend)), low, high, robot.bend_limit)


@dataclass
class _Agent:
    """One agent's part of a round, as ``segment_agent.core.AgentCore`` plays it (its nonfinite guards too)."""

    sent: float = 0.0  # r_i of its last command
    damped: int = 0
    max_damping: float = 0.0

    def command(self, realise_mode: str, p: list[float], rel: list[float], prev: FloatMsg | None,
                nxt: FloatMsg | None, term: list[float] | None, psi: float) -> tuple[float, float]:
        v, w = segment_command_floats(p, rel, prev, nxt, term)
        if not all(map(math.isfinite, v + w)):
            v, w = [0.0] * 3, [0.0] * 3
        l_rate, a_rate, mu = realise(p, v, w, psi, naive=realise_mode == "naive")
        if not (math.isfinite(l_rate) and math.isfinite(a_rate)):
            l_rate = a_rate = mu = 0.0
        self.sent = relay(psi, a_rate)
        self.max_damping = max(self.max_damping, mu)
        self.damped += mu > 0.0
        return l_rate, a_rate


def simulate_config(cfg: RunConfig, waypoints: Array, *, record_chords: bool = False, snapshots: int = 8
                    ) -> SimResult:
    """``concord sim --plant pcc``: the run ``cfg`` on the PCC plant, in one process, tick by tick.

    The plant's half is ``plant.pcc.Arm`` (the PCC plant core's own), every agent's half its core's float
    code in chain order (``segment_agent.local_law``, ``segment_agent.realise``), the leader's
    ``tip_leader.law``; the relay as the protocol carries it (``late``: the state of round k carries what
    the agent realised in round k-1; ``exact``: this round's command).  A lockstep run on the bus equals it
    bit for bit (tests/unit/concord/test_pcc_loopback.py).
    """
    if cfg.plant != "pcc":
        raise ValueError("simulate_config runs the PCC plant (plant = pcc)")
    arm = arm_of(cfg)
    n, ticks, mode = arm.n, cfg.ticks, cfg.realise
    watch = PccWatch(cfg.robot_model())
    switcher = Switcher(np.asarray(waypoints, dtype=float), cfg.gamma)
    agents = [_Agent() for _ in range(n)]
    tips = np.empty((ticks + 1, 3))
    chords = np.empty((ticks + 1, n, 3)) if record_chords else None
    arcs = np.empty((ticks + 1, n)) if record_chords else None
    snap_at = set(np.linspace(0, ticks, max(snapshots, 2)).round().astype(int).tolist())
    snaps: list[tuple[int, Array, Array]] = []
    max_rates = [0.0, 0.0]
    for k in range(ticks + 1):
        p, theta = arm.chords(), arm.frame_angles()
        tip = arm.tip(p, theta).tolist()
        tips[k] = tip
        watch.observe(arm, p, theta, k)
        if chords is not None and arcs is not None:
            chords[k], arcs[k] = pcc.rotate(p, theta), arm.L
        if k in snap_at:
            snaps.append((k, p.copy(), rotz(theta)))
        if k == ticks:
            break
        switcher.update(tip)
        term = leader_term_floats(rotz(theta[n - 1]).reshape(9).tolist(), tip_error_floats(tip, switcher.target_floats),
                                  cfg.gain)
        p_rows, rel_rows = p.tolist(), rotz(arm.rel_angles(theta)).reshape(n, 9).tolist()
        heard = [a.sent for a in agents]  # late: what each state of this round carries
        l_rates, a_rates = [], []
        for i in range(n):
            prev = (p_rows[i - 1], rel_rows[i - 1]) if i > 0 else None
            nxt = (p_rows[i + 1], rel_rows[i + 1]) if i + 1 < n else None
            psi = 0.0 if i == 0 or mode == "naive" else (heard[i - 1] if mode == "late" else agents[i - 1].sent)
            l_rate, a_rate = agents[i].command(mode, p_rows[i], rel_rows[i], prev, nxt, term if i == n - 1 else None,
                                               psi)
            l_rates.append(l_rate)
            a_rates.append(a_rate)
        lr, ar = np.array(l_rates), np.array(a_rates)
        max_rates = [max(max_rates[0], float(np.abs(lr).max())), max(max_rates[1], float(np.abs(ar).max()))]
        arm.step(cfg.dt, lr, ar)
        watch.held(arm, k + 1)
    p, R = arm.chords(), arm.frames()
    shape = {**watch.summary(), **pcc_summary(arm, mode, max(a.max_damping for a in agents),
                                              sum(a.damped for a in agents), max_rates)}
    return SimResult(cfg, np.asarray(waypoints, dtype=float), tips, p, R, chords, snaps, shape, arc_lengths=arcs)


#: what a PCC run's summary adds (``concord sim`` and the plant's result alike)
PCC_SUMMARY_FIELDS = ("plant", "realise", "shape", "final_arc_lengths", "final_bends", "stops_held", "first_stop",
                      "min_clearance", "clearance_at",
                      "max_damping", "damped_commands", "max_length_rate", "max_bend_rate")


def pcc_summary(arm: pcc.Arm, mode: str, max_damping: float, damped: int, max_rates: list[float]) -> dict:
    """The PCC fields of a summary: the arcs' true end state (not the chords' implied one), the stops and damping."""
    return {"plant": "pcc", "realise": mode, "shape": "continuous",  # a PCC robot's arcs are, by their kinematics
            "final_arc_lengths": arm.L.tolist(), "final_bends": arm.a.tolist(),
            "max_damping": max_damping, "damped_commands": damped, "max_length_rate": max_rates[0],
            "max_bend_rate": max_rates[1]}


def pcc_fields(cfg: RunConfig, result: dict) -> dict:
    """The PCC fields of a distributed run's summary, from the plant's result (none for the paper's plant)."""
    if result.get("plant") != "pcc":
        return {}
    return {"plant": "pcc", "realise": cfg.realise, "shape": "continuous", "final_arc_lengths": result["lengths"],
            "final_bends": result["bends"],
            **{k: result[k] for k in PCC_SUMMARY_FIELDS if k in result and k not in ("plant", "realise", "shape")}}
