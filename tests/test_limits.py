"""Size and value limits of scenario and waypoint files: refused with one line and exit 2, never attempted."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from proc_helpers import run_cli

ROOT = Path(__file__).resolve().parents[1]


def _refused(done: subprocess.CompletedProcess, *words: str) -> None:
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr[-2000:]
    for word in words:
        assert word in lines[0], (word, lines[0])


@pytest.fixture()
def huge(tmp_path: Path) -> Path:
    """A sparse 10 GB waypoint file: nothing is ever read from it."""
    path = tmp_path / "huge.csv"
    with open(path, "wb") as f:
        f.truncate(10 * 1024**3)
    return path


@pytest.mark.parametrize("command", ["sim", "up"])
def test_a_10_gb_waypoint_file_is_refused_at_once(huge: Path, command: str, tmp_path: Path) -> None:
    t0 = time.monotonic()
    done = run_cli([command, "--trajectory", str(huge), "--run-dir", str(tmp_path / "r")] if command == "up"
                   else [command, "--trajectory", str(huge)], timeout=60)
    _refused(done, str(huge), "10737418240 bytes", "limit")
    assert time.monotonic() - t0 < 20
    assert not (tmp_path / "r").exists()  # not attempted: no process was started


def test_the_leader_refuses_it_too(huge: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "tip_leader", "--trajectory", str(huge)], capture_output=True,
                          text=True, timeout=60, cwd=ROOT)
    _refused(done, "limit")


def test_a_10_gb_scenario_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "huge.toml"
    with open(path, "wb") as f:
        f.truncate(10 * 1024**3)
    _refused(run_cli(["sim", str(path)]), "scenario", "limit")


@pytest.mark.parametrize("where", ["flag", "scenario"])
def test_a_billion_segments_are_refused(where: str, tmp_path: Path) -> None:
    if where == "flag":
        done = run_cli(["up", "--segments", "1000000000", "--run-dir", str(tmp_path / "r")])
    else:
        (tmp_path / "s.toml").write_text("segments = 1000000000\n")
        done = run_cli(["sim", str(tmp_path / "s.toml")])
    _refused(done, "segments", "100000")
    assert not (tmp_path / "r").exists()
    plant = subprocess.run([sys.executable, "-m", "plant", "--segments", "1000000000"], capture_output=True,
                           text=True, timeout=60, cwd=ROOT)
    _refused(plant, "--segments")
    creds = run_cli(["creds", "--segments", "1000000000", "--out", str(tmp_path / "c")])
    _refused(creds, "--segments")


def test_devices_fifos_and_deep_nesting_are_refused(tmp_path: Path) -> None:
    zero = tmp_path / "zero.csv"
    zero.symlink_to("/dev/zero")
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    deep_json = tmp_path / "deep.json"
    deep_json.write_text("[" * 200_000)
    deep_toml = tmp_path / "deep.toml"
    deep_toml.write_text("target = " + "[" * 100_000)
    many = tmp_path / "many.csv"
    many.write_text("0,1\n" * 100_001)
    for args, words in ((["--trajectory", str(zero)], ["not a regular file"]),
                        (["--trajectory", str(fifo)], ["not a regular file"]),
                        (["--trajectory", str(deep_json)], ["nested too deeply"]),
                        ([str(deep_toml)], ["nested too deeply"]),
                        ([str(fifo.with_suffix(".toml"))], ["cannot read"]),
                        (["--trajectory", str(many)], ["100000 waypoints"]),
                        (["--target", "1e300", "0"], ["1e+06 cm from the base"])):
        _refused(run_cli(["sim", *args], timeout=60), *words)


def test_values_in_scenarios_are_bounded(tmp_path: Path) -> None:
    for line, field in (("duration = 1e300", "duration"), ("dt = 0.0", "dt"), ("gain = 1e9", "gain"),
                        ('integrator = "leapfrog"', "integrator"), ("init_bend = 7.0", "init_bend"),
                        ("segment_length = nan", "segment_length")):
        (tmp_path / "s.toml").write_text(line + "\n")
        _refused(run_cli(["sim", str(tmp_path / "s.toml")]), field)
