"""Size limits as real processes see them: a 10 GB waypoint file is refused in one line, exit 2, before any
process starts (the limits themselves run in process: tests/unit/concord/test_limits.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def refused(argv: list[str], cwd: Path, *words: str) -> None:
    done = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=120, cwd=cwd,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr[-2000:]
    for word in words:
        assert word in lines[0], (word, lines[0])


def test_a_10_gb_waypoint_file_is_refused_by_up_and_the_leader(tmp_path: Path) -> None:
    huge = tmp_path / "huge.csv"
    with open(huge, "wb") as f:
        f.truncate(10 * 1024**3)  # sparse: nothing is ever read from it
    refused(["-m", "concord", "up", "--trajectory", str(huge), "--run-dir", str(tmp_path / "r")], tmp_path,
            str(huge), "10737418240 bytes", "limit")
    assert not (tmp_path / "r").exists()  # no run directory: no process was started
    refused(["-m", "tip_leader", "--trajectory", str(huge)], tmp_path, "limit")
