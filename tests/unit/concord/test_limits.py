"""Size and value limits of scenario and waypoint files, in process: refused with one line and exit 2, never
attempted (a 10 GB file is never opened, a FIFO never read).  One real process: tests/system/test_limits.py."""

from __future__ import annotations

import builtins
import io
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from concord.cli.main import main as concord_main
from plant.process import main as plant_main
from segment_agent.process import main as agent_main
from tip_leader.process import main as leader_main


def refused(entry: Callable[[list[str]], int | None], argv: list[str], capsys: pytest.CaptureFixture[str],
            *words: str) -> str:
    """``entry(argv)`` exits 2 with one stderr line naming every word (no traceback); the line."""
    capsys.readouterr()
    try:
        code = entry(argv)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, (code, err[-2000:])
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err[-2000:]
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


@pytest.fixture
def opened(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """Every path ``open`` is asked for during the test."""
    seen: list[str] = []
    real_open = builtins.open

    def watching(file: object, *args: object, **kwargs: object) -> object:
        seen.append(os.fspath(file) if isinstance(file, (str, os.PathLike)) else repr(file))
        return real_open(file, *args, **kwargs)  # type: ignore[call-overload]

    monkeypatch.setattr(builtins, "open", watching)
    monkeypatch.setattr(io, "open", watching)  # pathlib's
    yield seen


@pytest.fixture
def huge(tmp_path: Path) -> Path:
    """A sparse 10 GB waypoint file: nothing is ever read from it."""
    path = tmp_path / "huge.csv"
    with open(path, "wb") as f:
        f.truncate(10 * 1024**3)
    return path


@pytest.mark.parametrize("command", ["sim", "up"])
def test_a_10_gb_waypoint_file_is_refused_unopened(huge: Path, command: str, tmp_path: Path, opened: list[str],
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    argv = [command, "--trajectory", str(huge)] + (["--run-dir", str(tmp_path / "r")] if command == "up" else [])
    refused(concord_main, argv, capsys, str(huge), "10737418240 bytes", "limit")
    assert str(huge) not in opened  # its size refused it: not one byte was read
    small = tmp_path / "small.csv"
    small.write_text("1,2\n")
    refused(concord_main, [command, "--trajectory", str(small), "--segments", "0"], capsys, "segments")
    assert str(small) in opened  # the watch sees a waypoint file read
    assert not (tmp_path / "r").exists()  # not attempted: no run directory


def test_the_leader_refuses_it_too(huge: Path, opened: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    refused(leader_main, ["--trajectory", str(huge)], capsys, "limit")
    assert str(huge) not in opened


def test_a_10_gb_scenario_file_is_refused(tmp_path: Path, opened: list[str], capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "huge.toml"
    with open(path, "wb") as f:
        f.truncate(10 * 1024**3)
    refused(concord_main, ["sim", str(path)], capsys, "scenario", "limit")
    assert str(path) not in opened[1:]  # opened only to make it, above
    small = tmp_path / "small.toml"
    small.write_text("duration = 0.01\n")
    assert concord_main(["sim", str(small)]) in (0, 1) and str(small) in opened  # the watch sees a scenario read


@pytest.mark.parametrize("where", ["flag", "scenario"])
def test_a_billion_segments_are_refused(where: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if where == "flag":
        refused(concord_main, ["up", "--segments", "1000000000", "--run-dir", str(tmp_path / "r")], capsys,
                "segments", "100000")
    else:
        (tmp_path / "s.toml").write_text("segments = 1000000000\n")
        refused(concord_main, ["sim", str(tmp_path / "s.toml")], capsys, "segments", "100000")
    assert not (tmp_path / "r").exists()
    refused(plant_main, ["--segments", "1000000000"], capsys, "--segments")
    refused(concord_main, ["creds", "--segments", "1000000000", "--out", str(tmp_path / "c")], capsys, "--segments")
    assert not (tmp_path / "c").exists()


def test_devices_fifos_and_deep_nesting_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    zero = tmp_path / "zero.csv"
    zero.symlink_to("/dev/zero")
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)  # reading it would block this test for good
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
        refused(concord_main, ["sim", *args], capsys, *words)


@pytest.mark.parametrize(("line", "field"), [
    ("duration = 1e300", "duration"), ("dt = 0.0", "dt"), ("gain = 1e9", "gain"),
    ('integrator = "leapfrog"', "integrator"), ("init_bend = 7.0", "init_bend"),
    ("segment_length = nan", "segment_length"), ("rate = 1e6", "rate"), ("time_scale = 0", "time_scale"),
    ('shape = "free"\nshape_gain = 1e7', "shape_gain"),  # (free: no step to make it unstable, only its bound)
])
def test_values_in_scenarios_are_bounded(tmp_path: Path, capsys: pytest.CaptureFixture[str], line: str,
                                         field: str) -> None:
    (tmp_path / "s.toml").write_text(line + "\n")
    refused(concord_main, ["sim", str(tmp_path / "s.toml")], capsys, field)


@pytest.mark.parametrize(("flags", "field", "words"), [
    (["--duration", "1e308"], "duration", ["exceeds the limit of 100000000 steps"]),
    (["--dt", "1e-300", "--duration", "10"], "duration", ["exceeds the limit"]),
    (["--dt", "0.1", "--duration", "0.04"], "duration", ["shorter than one step"]),
    (["--mode", "realtime", "--rate", "1e-300"], "rate", ["at most 10 s"]),
    (["--mode", "realtime", "--rate", "1000", "--duration", "1e6"], "duration", ["exceeds the limit"]),
])
def test_a_plant_started_by_hand_refuses_a_run_concord_refuses(flags: list[str], field: str, words: list[str],
                                                               tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """The step count and the realtime step bound two values together (bus_config/defaults.py
    ``run_length_problem``, ``realtime_step_problem``): the plant process refuses them by the same rule, and
    for the same reason, as ``concord up`` does, on one line with exit 2 naming the flag (it was a traceback,
    or a run of 1e301 ticks)."""
    by_hand = refused(plant_main, flags, capsys, f"plant: error: --{field}: ", *words)
    launched = refused(concord_main, ["up", *flags, "--run-dir", str(tmp_path / "r")], capsys,
                       f"concord: error: {field}: ")
    assert by_hand.split(f"--{field}: ", 1)[1] == launched.split(f"{field}: ", 1)[1]
    assert not (tmp_path / "r").exists()


def test_an_agent_started_by_hand_refuses_a_shape_gain_beyond_its_bound(capsys: pytest.CaptureFixture[str]) -> None:
    """k_s has an upper bound of its own (``MAX_SHAPE_GAIN``): an agent knows no step to check ``dt k_s
    lambda_max < 2`` against, so a k_s no step keeps stable is refused by the one rule a scenario has too."""
    from bus_config import defaults as D

    refused(agent_main, ["--index", "1", "--shape-gain", "1e308"], capsys, "--shape-gain", f"{D.MAX_SHAPE_GAIN:g}")
    assert D.param_problem("shape_gain", D.MAX_SHAPE_GAIN) is None
