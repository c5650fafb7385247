"""What a hostile hour found, each a one-line refusal with exit 2 or a named outcome (in process, no process started):
a run directory where no file can be made, a FIFO where a recording should be, a recording written over, a gamma
the size of the robot, a one-chunk recording cut or damaged."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from bus_config import defaults as D
from bus_config.wire import codec
from concord.cli.main import main
from tip_leader.core import LeaderCore


def _run(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, list[str]]:
    code = main(argv)
    return code, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize("where", ["/proc", "/sys/kernel"])
def test_a_run_directory_no_file_can_be_made_in_is_one_line(where: str, capsys: pytest.CaptureFixture) -> None:
    code, err = _run(["up", "--no-record", "--duration", "1", "--run-dir", where], capsys)
    assert code == 2 and len(err) == 1 and err[0].startswith("concord: error: --run-dir:"), err
    assert "Traceback" not in "".join(err)


@pytest.mark.parametrize("command", [["report", "FIFO", "--out", "OUT"], ["replay", "FIFO"], ["resim", "FIFO"]])
def test_a_fifo_is_named_not_read(command: list[str], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A reader opening a FIFO blocks until something writes it: it is refused by what it is, at once."""
    fifo = tmp_path / "f.mcap"
    os.mkfifo(fifo)
    for target in (fifo, tmp_path):  # the file, and a run directory whose run.mcap is one
        if target == tmp_path:
            os.replace(fifo, tmp_path / "run.mcap")
        argv = [str(target) if a == "FIFO" else str(tmp_path / "out") if a == "OUT" else a for a in command]
        code, err = _run(argv, capsys)
        assert code == 2 and len(err) == 1 and "is a FIFO (named pipe)" in err[0], err


def test_sim_keeps_an_earlier_recording_and_series(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    record, out = tmp_path / "x.mcap", tmp_path / "out"
    argv = ["sim", "--duration", "0.3", "--segments", "3", "--record", str(record), "--out", str(out)]
    main(argv)
    first = {p.name: p.read_bytes() for p in (record, out / "summary.json", out / "series.npz")}
    main(argv)
    capsys.readouterr()
    kept = {p.name for p in tmp_path.iterdir()} | {p.name for p in out.iterdir()}
    for name, data in first.items():
        stem, ext = os.path.splitext(name)
        earlier = [k for k in kept if k.startswith(f"{stem}.") and k.endswith(ext) and k != name]
        assert len(earlier) == 1, (name, kept)
        where = tmp_path if name == "x.mcap" else out
        assert (where / earlier[0]).read_bytes() == data  # the earlier run's file, as it was


def test_a_gamma_the_size_of_the_robot_is_refused(capsys: pytest.CaptureFixture) -> None:
    code, err = _run(["sim", "--gamma", "1e308"], capsys)
    assert code == 2 and len(err) == 1 and err[0].startswith("concord: error: gamma:"), err
    length = D.SEGMENTS * D.SEGMENT_LENGTH
    assert main(["sim", "--duration", "0.1", "--gamma", repr(D.MAX_GAMMA_FRACTION * length)]) in (0, 1)
    capsys.readouterr()


def test_a_gamma_sent_over_the_bus_is_bounded_by_the_robot_too() -> None:
    leader = LeaderCore(np.array([[1.0, 2.0, 0.0]]), 0.764, 0.01, robot_length=5.0)
    leader.start(0.0)
    too_big = codec.encode_target([[0.5, 3.0, 0.0]], gamma=1e300)
    assert leader.on_message(leader.k_target, too_big, 0.0) == []
    assert leader.rejects.by_reason == {"gamma": 1} and leader.switcher.gamma == 0.01
    fine = codec.encode_target([[0.5, 3.0, 0.0]], gamma=1.25)  # exactly a quarter of 5 cm
    assert leader.on_message(leader.k_target, fine, 0.0)  # the target and waypoints events
    assert leader.switcher.gamma == 1.25 and leader.switcher.waypoints.tolist() == [[0.5, 3.0, 0.0]]


@pytest.mark.parametrize("damage", ["half", "flip"])
def test_a_one_chunk_recording_cut_or_damaged_says_so(damage: str, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    whole = tmp_path / "one.mcap"
    main(["sim", "--duration", "0.5", "--segments", "3", "--record", str(whole)])
    data = bytearray(whole.read_bytes())
    if damage == "half":
        data = data[: len(data) // 2]
    else:
        for k in range(64):
            data[len(data) // 4 + k] ^= 0xFF
    bad = tmp_path / f"{damage}.mcap"
    bad.write_bytes(bytes(data))
    capsys.readouterr()
    want = "truncated file" if damage == "half" else "1 damaged chunk skipped"
    for argv in (["report", str(bad), "--out", str(tmp_path / "o")], ["resim", str(bad)],
                 ["replay", str(bad), "--save", str(tmp_path / "o.rrd")]):
        code, err = _run(argv, capsys)
        assert code == 2 and len(err) == 1 and want in err[0] and "not a concord run" not in err[0], (argv, err)
