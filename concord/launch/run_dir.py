"""A run directory of ``concord up``: its name, whether it holds a run, and taking it for one (docs/design.md,
"Command line").  Apart from the launcher so that a command that only asks (``concord sim --out``) loads no bus."""

from __future__ import annotations

import os
import time
from pathlib import Path

from concord.config import RUN_NAME, RunConfig

PIDS_FILE = "pids.json"  # every child's PID, written at the start of a run and kept after it


#: the files of a run directory that a new run would write over (its recording is kept, renamed, instead)
RUN_FILES = (PIDS_FILE, "plant_result.json", "waypoints.json", "bus.json", "robot.json")
#: ... and for ``concord up``, the series of ``concord sim --out``, whose directory a run's files would mix with
UP_REFUSES = (*RUN_FILES, "series.npz")


#: the files only a run of ``concord up`` (its PID file) or of compose (its result) writes: what tells another run's
#: directory from one that holds a user's own waypoints.json or robot.json
RUN_MARKS = (PIDS_FILE, "plant_result.json")


def run_files_in(run_dir: Path, names: tuple[str, ...] = RUN_FILES) -> list[str]:
    """The files of a run's (:data:`RUN_FILES`, or ``names``: :data:`RUN_MARKS`) that ``run_dir`` holds."""
    return [name for name in names if (run_dir / name).exists()]


def holds_a_run(run_dir: Path) -> bool:
    """Whether ``run_dir`` already holds a run (its PID file, or another file of a run's, such as a compose run's
    result): a new one would write over its files."""
    return bool(run_files_in(run_dir))


def its_run_files(names: list[str]) -> str:
    """``its pids.json``, ``its bus.json and robot.json``: the files (:func:`run_files_in`) that make a directory
    a run's, for a refusal."""
    return f"its {' and '.join(names) if len(names) <= 2 else ', '.join(names[:-1]) + ' and ' + names[-1]}"


def claim_run_dir(run_dir: Path) -> bool:
    """Take ``run_dir`` for a run by creating its PID file, atomically; False if a run holds it already.

    Two ``concord up`` started at once with one ``--run-dir`` both passed :func:`holds_a_run` and
    then shared its logs and results; only one of them can create the file.
    """
    try:
        fd = os.open(run_dir / PIDS_FILE, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write("{}")
    return True


def run_name(cfg: RunConfig) -> str:
    """What a run's directory is named for: its scenario's ``name`` (or file), else its robot description's file,
    else ``default``."""
    if cfg.name == RunConfig.name and isinstance(cfg.robot, str) and RUN_NAME.fullmatch(Path(cfg.robot).stem):
        return Path(cfg.robot).stem
    return cfg.name


def default_run_dir(cfg: RunConfig) -> Path:
    return Path("runs") / f"{run_name(cfg)}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
