"""Trajectories for the leader: a point, a waypoint file (CSV or JSON), or the built-in ASU letters."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import stat
from pathlib import Path

import numpy as np

from bus_config.defaults import MAX_COORD, MAX_WAYPOINTS  # the one limit of both, the bus's too (cm; points)

Array = np.ndarray

MAX_FILE_BYTES = 16 * 1024 * 1024

BUILTIN = ("asu",)


class WaypointError(ValueError):
    """A waypoint list or file that cannot be used; the message is one line."""


def read_text_limited(path: str | Path, limit: int) -> str:
    """The UTF-8 text of ``path``, a regular file of at most ``limit`` bytes; else ValueError (one line).

    Never reads more than ``limit + 1`` bytes: a FIFO, a device (``/dev/zero``) or a
    sparse 10 GB file is refused, not attempted.
    """
    path = Path(path)
    try:
        info = path.stat()
    except OSError as exc:
        raise ValueError(f"cannot read ({exc.strerror or type(exc).__name__})") from None
    if not stat.S_ISREG(info.st_mode):
        raise ValueError("cannot read (not a regular file)")
    if info.st_size > limit:
        raise ValueError(f"{info.st_size} bytes exceeds the limit of {limit} bytes")
    try:
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except OSError as exc:
        raise ValueError(f"cannot read ({exc.strerror or type(exc).__name__})") from None
    if len(data) > limit:
        raise ValueError(f"more than the limit of {limit} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError("cannot read as UTF-8 text") from None


def validate_waypoints(points: Array, source: str = "waypoints") -> Array:
    """Check shape ``(m, 3)``, 1 <= m <= MAX_WAYPOINTS, finite and bounded; return float64."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise WaypointError(f"{source}: expected rows of 2 or 3 coordinates")
    if pts.shape[0] == 0:
        raise WaypointError(f"{source}: no waypoints")
    if pts.shape[0] > MAX_WAYPOINTS:
        raise WaypointError(f"{source}: {pts.shape[0]} waypoints exceeds the limit of {MAX_WAYPOINTS}")
    if not np.all(np.isfinite(pts)):
        raise WaypointError(f"{source}: coordinates must be finite numbers")
    big = np.abs(pts) > MAX_COORD  # far whatever the rest; and it keeps the norm below from overflowing
    far = np.flatnonzero(big.any(axis=1) | (np.linalg.norm(np.where(big, 0.0, pts), axis=1) > MAX_COORD))
    if len(far):
        where = f"waypoint {far[0]}" if pts.shape[0] > 1 else "the point"
        raise WaypointError(f"{source}: {where} lies farther than {MAX_COORD:g} cm from the base")
    if pts.shape[1] == 2:
        pts = np.hstack((pts, np.zeros((pts.shape[0], 1))))
    return np.ascontiguousarray(pts)


def _number_or_none(cell: str) -> float | None:
    try:
        return float(cell)
    except ValueError:
        return None


def is_header_cell(cell: str) -> bool:
    """A column name such as ``x`` or ``y_cm``: it begins with a letter or ``_`` (``2;2;2`` does not)."""
    return cell[:1].isalpha() or cell[:1] == "_"


def _rows_from_csv(text: str, source: str) -> list[list[float]]:
    rows: list[list[float]] = []
    header_allowed = True  # one header line, before any data (comments and blank lines may precede it)
    for lineno, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        cells = [c.strip() for c in row]
        if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
            continue
        values = [_number_or_none(c) for c in cells]
        if None in values:
            if not rows and header_allowed and all(map(is_header_cell, cells)):  # a header line such as "x,y,z"
                header_allowed = False
                continue
            raise WaypointError(f"{source}: line {lineno}: not a number in {row!r}")
        rows.append(values)
        if len(rows[-1]) not in (2, 3):
            raise WaypointError(f"{source}: line {lineno}: expected 2 or 3 values, got {len(rows[-1])}")
        if len(rows[-1]) != len(rows[0]):
            raise WaypointError(f"{source}: line {lineno}: {len(rows[-1])} values where the first row has "
                                f"{len(rows[0])}")
        if len(rows) > MAX_WAYPOINTS:
            raise WaypointError(f"{source}: more than {MAX_WAYPOINTS} waypoints")
    return rows


def _rows_from_json(text: str, source: str) -> list:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise WaypointError(f"{source}: invalid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise WaypointError(f"{source}: invalid JSON (nested too deeply)") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise WaypointError(f"{source}: invalid JSON ({exc})") from None
    if isinstance(data, dict):
        if set(data) - {"waypoints"} or "waypoints" not in data:
            raise WaypointError(f"{source}: expected a list or an object with only a 'waypoints' key")
        data = data["waypoints"]
    if not isinstance(data, list):
        raise WaypointError(f"{source}: expected a list of [x, y] or [x, y, z] points")
    rows = []
    for k, item in enumerate(data):
        if isinstance(item, dict):
            try:
                item = [item["x"], item["y"], item.get("z", 0.0)]
            except KeyError as exc:
                raise WaypointError(f"{source}: waypoint {k}: missing {exc.args[0]!r}") from None
        if not isinstance(item, list) or len(item) not in (2, 3):
            raise WaypointError(f"{source}: waypoint {k}: expected 2 or 3 numbers")
        if rows and len(item) != len(rows[0]):
            raise WaypointError(f"{source}: waypoint {k}: {len(item)} coordinates where waypoint 0 has "
                                f"{len(rows[0])}")
        if not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in item):
            raise WaypointError(f"{source}: waypoint {k}: coordinates must be numbers")
        try:
            rows.append([float(c) for c in item])
        except OverflowError:  # an integer too large for a float
            raise WaypointError(f"{source}: waypoint {k} lies farther than {MAX_COORD:g} cm from the base") from None
    return rows


def load_waypoints(path: str | Path) -> Array:
    """Read waypoints from a ``.csv`` (x,y[,z] per line, optional header) or ``.json`` file."""
    path = Path(path)
    source = str(path)
    try:
        text = read_text_limited(path, MAX_FILE_BYTES)
    except ValueError as exc:
        raise WaypointError(f"{source}: {exc}") from None
    if not text.strip():
        raise WaypointError(f"{source}: the file is empty")
    rows = _rows_from_json(text, source) if path.suffix.lower() == ".json" else _rows_from_csv(text, source)
    if not rows:
        raise WaypointError(f"{source}: no waypoints")
    return validate_waypoints(np.array(rows, dtype=float), source)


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


def resolve_trajectory(name_or_path: str, robot_length: float, spacing: float) -> Array:
    """A built-in trajectory name, or a waypoint file path."""
    if name_or_path in BUILTIN:
        return validate_waypoints(asu(robot_length, spacing), f"trajectory {name_or_path}")
    path = Path(name_or_path)
    if path.suffix.lower() not in (".csv", ".json"):
        raise WaypointError(
            f"trajectory: unknown name {name_or_path!r} (built in: {', '.join(BUILTIN)}; or a .csv/.json file)"
        )
    return load_waypoints(path)
