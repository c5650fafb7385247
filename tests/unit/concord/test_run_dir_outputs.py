"""A run directory (concord/launch/run_dir.py) and the output checks before a run (concord/cli/outputs.py):
docs/design.md, "Command line": no command writes over an earlier run, and a check leaves nothing behind."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import pytest

from concord.cli import outputs as O
from concord.config import ConfigError
from concord.launch.run_dir import claim_run_dir, default_run_dir, holds_a_run


def test_any_file_of_a_run_marks_a_directory_as_holding_one(tmp_path: Path) -> None:
    """docs/design.md: a run directory holds pids.json, plant_result.json, bus.json, waypoints.json and, when
    used, robot.json; any one of them is an earlier run that ``--run-dir`` must not write over."""
    assert not holds_a_run(tmp_path)
    for name in ("pids.json", "plant_result.json", "waypoints.json", "bus.json", "robot.json"):
        d = tmp_path / name.replace(".", "_")
        d.mkdir()
        (d / name).write_text("{}")
        assert holds_a_run(d), name
    (tmp_path / "run.mcap").write_text("")  # a recording alone is kept, renamed: no run's files to write over
    assert not holds_a_run(tmp_path)


def test_only_one_claim_of_a_run_directory_succeeds(tmp_path: Path) -> None:
    """Two ``concord up`` with one ``--run-dir``: the PID file is created exclusively, so the second fails and the
    first's file is not written over."""
    assert claim_run_dir(tmp_path) is True
    assert (tmp_path / "pids.json").read_text() == "{}" and holds_a_run(tmp_path)
    (tmp_path / "pids.json").write_text('{"plant": 1}')
    assert claim_run_dir(tmp_path) is False
    assert (tmp_path / "pids.json").read_text() == '{"plant": 1}'


def test_an_empty_path_is_refused() -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        O.path_arg("  ")
    assert O.path_arg("x.rrd") == "x.rrd"


def test_the_writable_file_check_leaves_nothing_it_made_and_keeps_what_was_there(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "out.rrd"
    assert O.writable_file("--out", target) == target
    assert not (tmp_path / "a").exists()  # neither the file nor its new directories are left
    old = tmp_path / "old.rrd"
    old.write_bytes(b"earlier run")
    O.writable_file("--out", old)
    assert old.read_bytes() == b"earlier run"  # an earlier file is neither removed nor truncated
    with pytest.raises(ConfigError, match=r"^--out: .* is a directory$"):
        O.writable_file("--out", tmp_path)
    (tmp_path / "f").write_text("")
    with pytest.raises(ConfigError, match=r"^--out: cannot write .*a directory on its way is a file"):
        O.writable_file("--out", tmp_path / "f" / "x.rrd")


def test_a_writable_directory_is_made_and_a_file_in_its_place_refused(tmp_path: Path) -> None:
    made = tmp_path / "runs" / "r1"
    assert O.writable_dir("--run-dir", made) == made and made.is_dir() and list(made.iterdir()) == []
    (tmp_path / "plain").write_text("")
    with pytest.raises(ConfigError, match=r"^--run-dir: .* exists and is not a directory$"):
        O.writable_dir("--run-dir", tmp_path / "plain")


def test_a_fifo_or_a_directory_is_no_regular_file(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    assert O.kind_of(fifo) == "a FIFO (named pipe)" and O.kind_of(tmp_path) == "a directory"
    with pytest.raises(ConfigError, match=r"^run: .* is a FIFO"):
        O.regular_file("run", fifo)
    with pytest.raises(ConfigError, match="no such file"):
        O.regular_file("run", tmp_path / "none")
    (tmp_path / "ok").write_text("")
    assert O.regular_file("run", tmp_path / "ok") == tmp_path / "ok" and O.kind_of(tmp_path / "ok") is None


def test_a_display_is_any_of_x11_or_wayland_and_only_linux_needs_one() -> None:
    for env in ({"DISPLAY": ":0"}, {"WAYLAND_DISPLAY": "w"}, {"WAYLAND_SOCKET": "3"}):
        O.check_display("--rerun spawn", env, "linux")
    O.check_display("--rerun spawn", {}, "darwin")
    with pytest.raises(ConfigError, match=r"^--rerun spawn: no display here"):
        O.check_display("--rerun spawn", {}, "linux")


def test_a_rerun_target_of_no_known_form_is_refused_naming_the_flag() -> None:
    with pytest.raises(ConfigError, match=r"^--rerun: 'viewer'"):
        O.check_rerun_target("viewer")
    with pytest.raises(ConfigError, match="ends in /proxy"):
        O.check_rerun_target("rerun+http://127.0.0.1:9876/other")


def test_a_robot_file_whose_name_is_no_run_name_leaves_the_default(tmp_path: Path) -> None:
    """Runs are named for the robot description's file only when that name is a run name (no space)."""
    import shutil

    from concord.config import make_config

    robot = tmp_path / "my soft.toml"
    shutil.copy(Path(__file__).resolve().parents[3] / "robots" / "soft5.toml", robot)
    assert default_run_dir(make_config(None, {"robot": str(robot)})).name.startswith("default-")
