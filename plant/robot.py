"""A robot description: what a soft robot's segments can do (docs/design.md, "Robot description").

Per segment its arc length at the start (segments need not be equal), the limits of its chord's
length ``[L_min, L_max]`` (what the prismatic joint of its RPR link, or the arc, can stretch to), the
largest bend ``|a_i|`` its arc can take, and whether the base is clamped (segment 1's frame fixed to
the base frame, so its tangent continuity is enforced too).  A scenario names one with
``robot = "robots/NAME.toml"`` or carries a ``[robot]`` table; ``concord.config`` reads and checks it.
This module reads no file (a core imports it): :mod:`plant.robot_file` loads one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from bus_config.defaults import MAX_SEGMENT_LENGTH, MAX_SEGMENTS, param_problem
from bus_config.node.text import brief, unknown_key
from plant import rows
from plant.kinematics import chord_lengths, chord_to_arc, junction_angles

MAX_NAME = 64  # characters of a description's name (as of a run's name)
KEYS = ("name", "description", "segments", "lengths", "length", "length_limits", "bend_limit", "base")


@dataclass(frozen=True)
class Robot:
    """The segments' start lengths and limits; ``None`` for a limit the robot does not have."""

    lengths: tuple[float, ...]
    length_limits: tuple[tuple[float, float], ...] | None = None  # per segment (L_min, L_max), cm
    bend_limit: float | None = None  # rad, |a_i| <= bend_limit
    clamped_base: bool = True
    name: str = ""

    @property
    def segments(self) -> int:
        return len(self.lengths)

    def limits_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(L_min, L_max)`` per segment (0 and inf where the robot has none)."""
        if self.length_limits is None:
            return np.zeros(self.segments), np.full(self.segments, np.inf)
        lo, hi = zip(*self.length_limits, strict=True)
        return np.array(lo, dtype=float), np.array(hi, dtype=float)


def uniform(segments: int, length: float) -> Robot:
    """A robot of ``segments`` equal arcs with no limits (what a run without a description drives)."""
    return Robot(tuple([float(length)] * segments), None, None, True, "")


def _shown(value: Any) -> str:
    """``value`` for an error message, as written (``'3'`` for a string), in at most 40 characters."""
    return brief(repr(value))


def _number(where: str, value: Any) -> float:
    try:
        x = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan
    except OverflowError:  # an integer too large for a float (a JSON description's)
        x = math.inf
    if not math.isfinite(x):
        raise ValueError(f"{where}: expected a finite number, got {_shown(value)}")
    return x


def _count_problem(n: Any) -> str | None:
    """What is wrong with a segment count (the run parameter's rule, ``param_problem``), with the value."""
    problem = param_problem("segments", n)
    return None if problem is None else f"{problem}, got {_shown(n)}"


def from_mapping(data: Mapping[str, Any], segments: int | None = None, where: str = "robot",
                 segments_from: str | None = None) -> Robot:
    """A :class:`Robot` from a TOML table; ValueError naming the field for anything wrong.

    ``segments``: the run's count (a scenario's or a flag's), which the description must match (the description
    sets N); ``segments_from``: who gave it, for the message (``--segments 5``; default ``the run's segments =
    5``); ``where``: what the table is, ``robot`` (a scenario's ``[robot]``: fields ``robot.lengths`` ...) or
    ``robot FILE:`` (a file: fields ``robot FILE: lengths`` ...).
    """
    def at(name: str) -> str:
        return f"{where} {name}" if where.endswith(":") else f"{where}.{name}"

    whole = where.rstrip(":")
    given = segments_from or f"the run's segments = {_shown(segments)}"
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        raise ValueError(f"{whole}: {unknown_key(unknown[0], KEYS)}")
    if "length" in data and "lengths" in data:
        raise ValueError(f"{whole}: give one of length and lengths, not both")
    own = data.get("segments")  # the description's own count
    if own is not None and (problem := _count_problem(own)):
        raise ValueError(f"{at('segments')}: {problem}")
    if "lengths" in data:
        raw = data["lengths"]
        if not isinstance(raw, list) or not raw:
            raise ValueError(f"{at('lengths')}: expected a list of numbers")
        if len(raw) > MAX_SEGMENTS:
            raise ValueError(f"{at('lengths')}: {len(raw)} lengths, more than {MAX_SEGMENTS} segments")
        lengths = [_number(f"{at('lengths')}[{k}]", x) for k, x in enumerate(raw)]
        if own is not None and len(lengths) != own:
            raise ValueError(f"{at('lengths')}: {len(lengths)} lengths for the description's segments = {own}")
        counted = f"{len(lengths)} lengths"
    else:
        n = own if own is not None else segments
        if n is None:
            raise ValueError(f"{whole}: give segments with length, or lengths")
        if own is None and (problem := _count_problem(n)):  # the run's count, which sizes the robot here
            raise ValueError(f"{whole}: {given}: {problem}")
        lengths = [_number(at('length'), data.get("length", 1.0))] * n
        counted = f"segments = {n}"
    n = len(lengths)
    if segments is not None and n != segments:
        raise ValueError(f"{whole}: {given} disagrees with the description's {counted}: the description sets N "
                         f"(leave that count out, or make it {n})")
    for k, x in enumerate(lengths):  # each arc's start length by the rule of --segment-length's
        if problem := param_problem("segment_length", x):
            where = at('lengths') + f"[{k}]" if "lengths" in data else at('length')
            raise ValueError(f"{where}: {problem}, got {x:g}")
    limits = None
    if "length_limits" in data:
        raw = data["length_limits"]
        pairs = (raw if raw and isinstance(raw[0], list) else [raw] * n) if isinstance(raw, list) else []
        if len(pairs) != n or not all(isinstance(q, list) and len(q) == 2 for q in pairs):
            raise ValueError(f"{at('length_limits')}: expected [L_min, L_max] or one such pair per segment")
        limits = []
        for k, (lo, hi) in enumerate(pairs):
            lo, hi = _number(at('length_limits'), lo), _number(at('length_limits'), hi)
            if not 0 <= lo < hi <= MAX_SEGMENT_LENGTH:
                raise ValueError(f"{at('length_limits')}[{k}]: needs 0 <= L_min < L_max <= {MAX_SEGMENT_LENGTH:g}, "
                                 f"got [{lo:g}, {hi:g}]")
            if not lo <= lengths[k] <= hi:
                raise ValueError(f"{at('length_limits')}[{k}]: the start length {lengths[k]:g} lies outside "
                                 f"[{lo:g}, {hi:g}]")
            limits.append((lo, hi))
    bend = None
    if "bend_limit" in data:
        bend = _number(at('bend_limit'), data["bend_limit"])
        if not 0 < bend < 2 * math.pi:
            raise ValueError(f"{at('bend_limit')}: must lie in (0, 2 pi) rad, got {bend:g}")
    base = data.get("base", "clamped")
    if base not in ("clamped", "free"):
        raise ValueError(f"{at('base')}: must be clamped or free, got {str(base)[:20]!r}")
    name = data.get("name", "")
    if not isinstance(name, str):
        raise ValueError(f"{at('name')}: expected a string")
    if len(name) > MAX_NAME:  # it goes into the run's config event, with every other setting
        raise ValueError(f"{at('name')}: at most {MAX_NAME} characters, got {len(name)}")
    return Robot(tuple(lengths), tuple(limits) if limits else None, bend, base == "clamped", name)


def as_mapping(robot: Robot) -> dict[str, Any]:
    """The description as :func:`from_mapping` takes it (what a run directory keeps, as JSON)."""
    out: dict[str, Any] = {"name": robot.name, "lengths": list(robot.lengths),
                           "base": "clamped" if robot.clamped_base else "free"}
    if robot.length_limits is not None:
        out["length_limits"] = [list(pair) for pair in robot.length_limits]
    if robot.bend_limit is not None:
        out["bend_limit"] = robot.bend_limit
    return out


class ShapeHistory:
    """Every tick's signed bends ``a_i`` (N,) and junction angles (N-1,), thinned to a bounded size.

    Rows are kept for the ticks that are multiples of ``stride``; when ``cap`` rows are held, every other one
    is dropped and the stride doubles, so a run of any length keeps between ``cap / 2`` and ``cap`` rows, evenly
    spaced (all of them for a run shorter than ``cap`` ticks).  What the figures draw over time
    (recorder/figures.py); the limits broken are :class:`ShapeWatch`'s own, exact, per tick.
    """

    MAX_VALUES = 4_000_000  # floats held at most (bends and junction angles of every row together)

    def __init__(self, segments: int, cap: int | None = None) -> None:
        width = max(2 * segments - 1, 1)
        self.cap = cap if cap is not None else max(64, min(8192, self.MAX_VALUES // width))
        self.stride = 1
        self.ticks: list[int] = []
        self.bends: list[np.ndarray] = []
        self.junctions: list[np.ndarray] = []

    def add(self, tick: int, bends: np.ndarray, junctions: np.ndarray) -> None:
        if tick % self.stride:
            return
        self.ticks.append(tick)
        self.bends.append(np.array(bends, dtype=float))
        self.junctions.append(np.array(junctions, dtype=float))
        if len(self.ticks) >= self.cap:
            self.stride *= 2
            keep = [k for k, t in enumerate(self.ticks) if t % self.stride == 0]
            self.ticks = [self.ticks[k] for k in keep]
            self.bends = [self.bends[k] for k in keep]
            self.junctions = [self.junctions[k] for k in keep]

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ticks (S,), bends (S, N), junctions (S, N-1))``."""
        n = len(self.bends[0]) if self.bends else 0
        return (np.array(self.ticks, dtype=int), np.array(self.bends, dtype=float).reshape(-1, n),
                np.array(self.junctions, dtype=float).reshape(-1, max(n - 1, 0)))


class ShapeSummary(dict):
    """:meth:`ShapeWatch.summary`'s dict (what goes into a run's JSON summary), with the run's
    :class:`ShapeHistory` beside its keys as ``.history`` (a copy of the dict, ``{**summary}``, drops it)."""

    history: ShapeHistory | None = None


class ShapeWatch:
    """The extremes a run goes through, and each limit of the robot it breaks (once per excursion).

    :meth:`observe` takes every tick's state; a segment that leaves its length limits or its bend limit
    is reported then (``(segment, "length_min" | "length_max" | "bend", value, limit)``), and again only
    after it came back inside.  ``history``: the bends and junction angles over time (:class:`ShapeHistory`).
    """

    def __init__(self, robot: Robot, history: bool = True) -> None:
        self.robot = robot
        n = robot.segments
        self.lo, self.hi = robot.limits_arrays()
        self._lo, self._hi = self.lo.tolist(), self.hi.tolist()
        self._limited = robot.length_limits is not None or robot.bend_limit is not None
        self.length_min = np.full(n, np.inf)
        self.length_max = np.zeros(n)
        self.max_bend = 0.0
        self.max_junction = 0.0
        self.observed = False  # a tick was observed: the extremes above mean something
        self.outside: set[tuple[int, str]] = set()
        self.violations = 0
        self.first: dict | None = None  # the first limit broken: {"tick", "segment", "limit", "value", "bound"}
        #: the bends and junction angles over time, for the figures (None: not kept, as by the plant process)
        self.history = ShapeHistory(n) if history else None

    def observe(self, p: np.ndarray, R: np.ndarray, tick: int) -> list[tuple[int, str, float, float]]:
        """One tick's state as arrays ``p (N, 3)``, ``R (N, 3, 3)``; the limits broken at it."""
        self.observed = True
        lengths = chord_lengths(p)
        signed = chord_to_arc(p)[1]
        bends = np.abs(signed)
        np.minimum(self.length_min, lengths, out=self.length_min)
        np.maximum(self.length_max, lengths, out=self.length_max)
        self.max_bend = max(self.max_bend, float(bends.max()))
        junctions = junction_angles(p, R) if len(p) > 1 else np.zeros(0)
        if len(p) > 1:
            self.max_junction = max(self.max_junction, float(junctions.max()))
        if self.history is not None:
            self.history.add(tick, signed, junctions)
        if not self._limited:
            return []
        return self._limits(lengths.tolist(), bends.tolist(), tick)

    def observe_rows(self, p_rows: list[list[float]], r_rows: list[list[float]], tick: int
                     ) -> list[tuple[int, str, float, float]]:
        """:meth:`observe` of a state kept as float rows (``plant.rows``), without numpy: the same figures to a
        few ulps (math's atan2 and hypot need not round as numpy's)."""
        self.observed = True
        lengths = [rows.chord_length(p) for p in p_rows]
        signed = [rows.bend(p) for p in p_rows]
        bends = [abs(a) for a in signed]
        lo, hi = self.length_min, self.length_max
        for k, x in enumerate(lengths):
            if x < lo[k]:
                lo[k] = x
            if x > hi[k]:
                hi[k] = x
        self.max_bend = max(self.max_bend, max(bends))
        junctions = rows.junction_angles(p_rows, r_rows, signed)
        if junctions:
            self.max_junction = max(self.max_junction, max(junctions))
        if self.history is not None:
            self.history.add(tick, np.array(signed), np.array(junctions))
        if not self._limited:
            return []
        return self._limits(lengths, bends, tick)

    def _limits(self, lengths: list[float], bends: list[float], tick: int) -> list[tuple[int, str, float, float]]:
        """Each limit a segment breaks now that it was inside of before (once per excursion)."""
        lo, hi, bend_limit = self._lo, self._hi, self.robot.bend_limit
        inside = all(lo[k] <= x <= hi[k] for k, x in enumerate(lengths)) and (
            bend_limit is None or max(bends) <= bend_limit)
        if inside and not self.outside:
            return []
        broken = []
        checks = [("length_min", lengths, lo, lambda x, b: x < b), ("length_max", lengths, hi, lambda x, b: x > b)]
        if bend_limit is not None:
            checks.append(("bend", bends, [bend_limit] * len(bends), lambda x, b: x > b))
        for what, values, bounds, beyond in checks:
            for k, (value, bound) in enumerate(zip(values, bounds, strict=True)):
                key = (k + 1, what)
                if beyond(value, bound):
                    if key not in self.outside:
                        self.outside.add(key)
                        self.violations += 1
                        broken.append((k + 1, what, float(value), float(bound)))
                        if self.first is None:
                            self.first = {"tick": tick, "segment": k + 1, "limit": what, "value": float(value),
                                          "bound": float(bound)}
                else:
                    self.outside.discard(key)
        return broken

    def summary(self) -> ShapeSummary:
        """``length_range`` per segment, ``max_bend``, ``max_junction_angle``, ``limit_violations``
        (and ``.history``, not a key).  Before any tick the extremes are None (a summary is strict JSON)."""
        seen = self.observed
        out = ShapeSummary(
            length_range=[[float(a), float(b)] for a, b in zip(self.length_min, self.length_max, strict=True)]
            if seen else None,
            max_bend=self.max_bend if seen else None, max_junction_angle=self.max_junction if seen else None,
            limit_violations=self.violations, first_violation=self.first)
        out.history = self.history
        return out
