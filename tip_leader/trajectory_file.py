"""A trajectory by name or from a waypoint file (CSV or JSON): what the leader's process and ``concord`` read.

The pure part (the waypoint check, the built-in letters) is :mod:`tip_leader.trajectories`, which reads no
file; this module does.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from bus_config.defaults import MAX_COORD, MAX_WAYPOINT_FILE_BYTES, MAX_WAYPOINTS
from bus_config.node.files import read_text_limited
from tip_leader.trajectories import BUILTIN, Array, WaypointError, asu, validate_waypoints


def _number_or_none(cell: str) -> float | None:
    try:
        return float(cell)
    except ValueError:
        return None


def is_header_cell(cell: str) -> bool:
    """A column name such as ``x`` or ``y_cm``: it begins with a letter or ``_`` (``2;2;2`` does not)."""
    return cell[:1].isalpha() or cell[:1] == "_"


#: the headers a waypoint CSV may have: its columns are read in this order, whatever a header says
HEADERS = (("x", "y"), ("x", "y", "z"))
POINT_KEYS = ("x", "y", "z")  # the keys of a JSON point object


def _header_problem(row: list[str]) -> str | None:
    """What is wrong with a CSV header line (None: it is ``x,y`` or ``x,y,z``, any case, spaces allowed)."""
    names = tuple(c.strip().lower() for c in row)
    if names in HEADERS:
        return None
    shown = ",".join(row)[:40]
    if len(names) > 1 and names[-1] == "" and names[:-1] in HEADERS:
        return f"the header {shown!r} ends in a comma (an empty column): give x,y or x,y,z"
    return f"the header must be x,y or x,y,z (the columns are read in that order), got {shown!r}"


def _rows_from_csv(text: str, source: str, lines: list[int] | None = None) -> list[list[float]]:
    """The points of a CSV waypoint file; ``lines`` gets each point's line number (from 1)."""
    rows: list[list[float]] = []
    width: int | None = None  # the header's columns, or the first row's
    first = True  # the first line that is not blank or a comment: a header (not numbers) or the first row
    for lineno, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        cells = [c.strip() for c in row]
        if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
            continue
        values = [_number_or_none(c) for c in cells]
        if first and all(v is None for v in values) and any(map(is_header_cell, cells)):  # a header line
            first = False
            problem = _header_problem(row)
            if problem:
                raise WaypointError(f"{source}: line {lineno}: {problem}")
            width = len(cells)
            continue
        first = False
        if None in values:
            if "" in cells and all(v is not None or c == "" for v, c in zip(values, cells, strict=True)):
                where = "ends in a comma" if cells[-1] == "" else "begins with a comma" if cells[0] == "" else \
                    "has two commas together"
                raise WaypointError(f"{source}: line {lineno}: {where} (an empty column) in {row!r}: give x,y or x,y,z")
            raise WaypointError(f"{source}: line {lineno}: not a number in {row!r}")
        if len(values) not in (2, 3):
            raise WaypointError(f"{source}: line {lineno}: expected 2 or 3 values, got {len(values)}")
        if width is None:
            width = len(values)
        elif len(values) != width:
            what = "the header names" if not rows else "the first row has"
            raise WaypointError(f"{source}: line {lineno}: {len(values)} values where {what} {width}")
        rows.append(values)  # type: ignore[arg-type]  # no None among them
        if lines is not None:
            lines.append(lineno)
        if len(rows) > MAX_WAYPOINTS:
            raise WaypointError(f"{source}: more than {MAX_WAYPOINTS} waypoints")
    return rows


def _rows_from_json(text: str, source: str) -> list:
    """The points of a JSON waypoint file; errors count the points from 1, as the CSV's count its lines."""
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
    rows: list[list[float]] = []
    for k, item in enumerate(data, start=1):
        if isinstance(item, dict):
            unknown = [key for key in item if key not in POINT_KEYS]
            if unknown:
                raise WaypointError(f"{source}: waypoint {k}: unknown key {str(unknown[0])[:40]!r} "
                                    f"(allowed: {', '.join(POINT_KEYS)})")
            try:
                item = [item["x"], item["y"], *([item["z"]] if "z" in item else [])]
            except KeyError as exc:
                raise WaypointError(f"{source}: waypoint {k}: missing {exc.args[0]!r}") from None
        if not isinstance(item, list) or len(item) not in (2, 3):
            raise WaypointError(f"{source}: waypoint {k}: expected 2 or 3 numbers")
        if rows and len(item) != len(rows[0]):
            raise WaypointError(f"{source}: waypoint {k}: {len(item)} coordinates where waypoint 1 has "
                                f"{len(rows[0])}")
        if not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in item):
            raise WaypointError(f"{source}: waypoint {k}: coordinates must be numbers")
        try:
            rows.append([float(c) for c in item])
        except OverflowError:  # an integer too large for a float
            raise WaypointError(f"{source}: waypoint {k} lies farther than {MAX_COORD:g} cm from the base") from None
    return rows


def load_waypoints(path: str | Path) -> Array:
    """Read waypoints from a ``.csv`` (x,y[,z] per line, optional header ``x,y`` or ``x,y,z``) or ``.json`` file."""
    path = Path(path)
    source = str(path)
    try:
        text = read_text_limited(path, MAX_WAYPOINT_FILE_BYTES)
    except ValueError as exc:
        raise WaypointError(f"{source}: {exc}") from None
    if not text.strip():
        raise WaypointError(f"{source}: the file is empty")
    lines: list[int] | None = None if path.suffix.lower() == ".json" else []
    rows = _rows_from_json(text, source) if lines is None else _rows_from_csv(text, source, lines)
    if not rows:
        raise WaypointError(f"{source}: no waypoints")
    return validate_waypoints(np.array(rows, dtype=float), source, lines)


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
