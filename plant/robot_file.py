"""A robot description read from a file (the model it gives is plant/robot.py, which reads no file).

A scenario names one with ``robot = "robots/NAME.toml"``; a run directory keeps the one a run used as
JSON.  A process or ``concord`` reads it here and hands the core the :class:`~plant.robot.Robot`.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from bus_config.defaults import MAX_ROBOT_FILE_BYTES
from bus_config.node.files import read_text_limited
from plant.robot import Robot, from_mapping


def load(path: str | Path, segments: int | None = None, segments_from: str | None = None) -> Robot:
    """A robot description from a file: TOML (``robots/NAME.toml``) or JSON (as a run directory keeps one);
    ValueError naming the file and the field.  ``segments``: the run's count, if it was given, which the file
    must match; ``segments_from``: who gave it, for the message (``--segments 5``)."""
    path = Path(path)
    try:
        text = read_text_limited(path, MAX_ROBOT_FILE_BYTES)  # a regular file, not too long, UTF-8
    except ValueError as exc:
        raise ValueError(f"robot {path}: {exc}") from None
    kind = "JSON" if path.suffix == ".json" else "TOML"  # by its name: a .json file, else a description's TOML
    try:
        data = json.loads(text) if kind == "JSON" else tomllib.loads(text)
    except RecursionError:
        raise ValueError(f"robot {path}: not valid {kind} (nested too deeply)") from None
    except ValueError as exc:  # the parser's reason, or an integer of more than 4300 digits
        raise ValueError(f"robot {path}: not valid {kind} ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"robot {path}: expected a table of keys")
    return from_mapping(data, segments, f"robot {path}:", segments_from)
