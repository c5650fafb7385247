"""Trajectories for the leader: a waypoint list checked, or the built-in ASU letters.

This module reads no file (the leader's core imports it): a waypoint file (CSV or JSON) is read by
:mod:`tip_leader.trajectory_file`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from bus_config.defaults import MAX_COORD, MAX_WAYPOINTS  # the one limit of both, the bus's too (cm; points)

Array = np.ndarray

BUILTIN = ("asu",)


class WaypointError(ValueError):
    """A waypoint list or file that cannot be used; the message is one line."""


def validate_waypoints(points: Array, source: str = "waypoints", lines: Sequence[int] | None = None) -> Array:
    """Check shape ``(m, 3)``, 1 <= m <= MAX_WAYPOINTS, finite and bounded; return float64.  A bad point is named
    by its number from 1 (``waypoint 3``), by ``lines[k]`` when given (a CSV file's: ``line 7``), or as ``the point``
    when it is the only one."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise WaypointError(f"{source}: expected rows of 2 or 3 coordinates")
    if pts.shape[0] == 0:
        raise WaypointError(f"{source}: no waypoints")
    if pts.shape[0] > MAX_WAYPOINTS:
        raise WaypointError(f"{source}: {pts.shape[0]} waypoints exceeds the limit of {MAX_WAYPOINTS}")
    def named(k: int) -> str:
        if lines is not None:
            return f"line {lines[k]}"
        return f"waypoint {k + 1}" if pts.shape[0] > 1 else "the point"  # counted from 1, as a file's

    bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
    if len(bad):
        raise WaypointError(f"{source}: {named(int(bad[0]))}: coordinates must be finite numbers")
    big = np.abs(pts) > MAX_COORD  # far whatever the rest; and it keeps the norm below from overflowing
    far = np.flatnonzero(big.any(axis=1) | (np.linalg.norm(np.where(big, 0.0, pts), axis=1) > MAX_COORD))
    if len(far):
        where = named(int(far[0])) + (": the point" if lines is not None else "")
        raise WaypointError(f"{source}: {where} lies farther than {MAX_COORD:g} cm from the base")
    if pts.shape[1] == 2:
        pts = np.hstack((pts, np.zeros((pts.shape[0], 1))))
    return np.ascontiguousarray(pts)


def densify(corners: Array, spacing: float, source: str = "trajectory") -> Array:
    """Split every edge of a polyline into equal pieces no longer than ``spacing``.

    The count is checked against MAX_WAYPOINTS before any point is made, so a tiny
    spacing is an error, not a hang.
    """
    edges = list(itertools.pairwise(corners))
    ratios = [float(np.linalg.norm(b - a)) / spacing for a, b in edges]
    total = 1.0 + sum(max(1.0, r) for r in ratios)
    if not total <= MAX_WAYPOINTS:  # also inf, from a spacing of 1e-320
        raise WaypointError(
            f"{source}: spacing {spacing:g} cm gives {total:.3g} waypoints, more than the limit of {MAX_WAYPOINTS}"
        )
    counts = [max(1, math.ceil(r - 1e-9)) for r in ratios]
    out = [corners[0]]
    for (a, b), pieces in zip(edges, counts, strict=True):
        for k in range(1, pieces + 1):
            out.append(a + (b - a) * (k / pieces))
    return np.array(out)


def asu_corners(robot_length: float) -> Array:
    """Corner points of the letters A, S, U traced in one stroke, in the x-y plane.

    The letters are 0.25 of the robot's length high and 0.18 wide, 0.07 apart,
    centred on x = 0 with their baseline at y = 0.42 of the length: all within
    reach, about 0.751 of the length from the base at the farthest.
    """
    h, w, gap = 0.25 * robot_length, 0.18 * robot_length, 0.07 * robot_length
    x0 = -(3 * w + 2 * gap) / 2.0
    y0 = 0.42 * robot_length
    letter_a = [(0, 0), (w / 2, h), (w, 0), (0.75 * w, h / 2), (0.25 * w, h / 2)]
    letter_s = [(w, h), (0, h), (0, h / 2), (w, h / 2), (w, 0), (0, 0)]
    letter_u = [(0, h), (0, 0), (w, 0), (w, h)]
    pts = []
    for k, letter in enumerate((letter_a, letter_s, letter_u)):
        dx = x0 + k * (w + gap)
        pts += [(dx + x, y0 + y, 0.0) for x, y in letter]
    return np.array(pts, dtype=float)


def asu(robot_length: float, spacing: float = 1.0) -> Array:
    """The built-in "ASU" trajectory: its corners, densified to ``spacing`` cm."""
    return densify(asu_corners(robot_length), spacing, "trajectory asu")
