"""The CLI contract (DESIGN section 4): bad input gets exit 2 and one line naming the field; good input runs."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
EXIT_BAD_INPUT = 2

CONTRACT = (
    "segments", "gain", "dt", "ticks", "sim_time", "initial_error", "final_error", "converged",
    "waypoints", "waypoints_reached", "rmse", "rmse_pct_length", "initial_length",
    "final_lengths", "final_p_global", "mcap",
)


def _cli() -> list[str]:
    script = Path(sys.executable).with_name("concord")
    return [str(script)] if script.exists() else [sys.executable, "-m", "concord"]


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([*_cli(), *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def _last_json(proc: subprocess.CompletedProcess) -> dict:
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert lines, proc.stderr
    return json.loads(lines[-1])


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def _make_files(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        _write(path, text)


def _one_error_line(proc: subprocess.CompletedProcess, words: list[str]) -> str:
    """Exit 2 with exactly one stderr line, no traceback, naming every word; the line."""
    assert proc.returncode == EXIT_BAD_INPUT, (proc.returncode, proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


def _wrote_nothing(root: Path, files: dict[str, str]) -> bool:
    """Only the test's own input files are in ``root``."""
    return sorted(p.name for p in root.iterdir()) == sorted({Path(n).parts[0] for n in files})


# Each case: (id, files to create {name: text}, argv after "sim", words that must appear in the stderr line)
BAD_CASES = [
    ("segments-zero", {}, ["--segments", "0"], ["segments"]),
    ("gain-negative", {}, ["--gain", "-1"], ["gain"]),
    ("dt-zero", {}, ["--dt", "0"], ["dt"]),
    ("gamma-zero", {}, ["--gamma", "0"], ["gamma"]),
    ("target-nan", {}, ["--target", "nan", "1"], ["target"]),
    ("trajectory-unknown", {}, ["--trajectory", "nosuch"], ["trajectory", "nosuch"]),
    ("csv-malformed", {"bad.csv": "x,y\n1,2\n3,abc\n"}, ["--trajectory", "bad.csv"], ["bad.csv", "line 3"]),
    ("csv-two-headers", {"h.csv": "# wp\nx,y\nfoo,bar\n1,2\n"}, ["--trajectory", "h.csv"], ["h.csv", "line 3"]),
    ("csv-empty", {"empty.csv": ""}, ["--trajectory", "empty.csv"], ["empty.csv", "empty"]),
    ("json-string-coord", {"str.json": '[[1.0, 2.0], [1.5, "2"]]'}, ["--trajectory", "str.json"],
     ["str.json", "waypoint 1"]),
    ("scenario-unknown-key", {"s.toml": "segments = 5\nsegmants = 6\n"}, ["s.toml"], ["segmants"]),
    ("scenario-wrong-type", {"s.toml": 'segments = "five"\n'}, ["s.toml"], ["segments"]),
    ("scenario-not-toml", {"s.toml": "segments = 5\nthis is [ not toml\n"}, ["s.toml"], ["s.toml", "TOML"]),
    ("scenario-missing", {}, ["nosuch.toml"], ["nosuch.toml"]),
    ("segments-huge", {}, ["--segments", "1000000000"], ["segments"]),
    # found while writing these tests
    ("scenario-is-directory", {"dir.toml/keep": ""}, ["dir.toml"], ["dir.toml"]),
    ("duration-over-dt-overflows", {}, ["--dt", "1e-300", "--duration", "1e10"], ["duration"]),
    ("scenario-dt-zero", {"s.toml": "dt = 0.0\n"}, ["s.toml"], ["dt"]),
    ("segments-not-int", {}, ["--segments", "5.5"], ["segments"]),
    ("target-one-coordinate", {}, ["--target", "1"], ["target"]),
    # found by a new user's walk through the README
    ("scenario-target-and-trajectory", {"s.toml": 'target = [1.0, 2.0]\ntrajectory = "asu"\n'}, ["s.toml"],
     ["s.toml", "target and trajectory"]),
    ("scenario-mode-unknown", {"s.toml": 'mode = "fast"\n'}, ["s.toml"], ["s.toml", "mode", "fast"]),
    ("scenario-fault-malformed", {"s.toml": '[[faults]]\nspec = "kill:seg3@"\n'}, ["s.toml"], ["kill:seg3@"]),
    ("scenario-fault-no-such-segment", {"s.toml": '[[faults]]\nspec = "kill:seg9@1s"\n'}, ["s.toml"],
     ["segment 9"]),
    # found by a walk through the scenario and waypoint inputs
    ("asu-spacing-tiny", {}, ["--trajectory", "asu", "--spacing", "1e-300"], ["asu", "spacing", "limit"]),
    ("asu-spacing-too-many", {}, ["--trajectory", "asu", "--spacing", "1e-4"], ["asu", "100000"]),
    ("scenario-gain-400-digits", {"s.toml": f"gain = {'9' * 400}\n"}, ["s.toml"], ["gain", "finite"]),
    ("scenario-target-400-digits", {"s.toml": f"target = [{'9' * 400}, 1]\n"}, ["s.toml"], ["target"]),
    ("scenario-integer-5000-digits", {"s.toml": f"dt = {'9' * 5000}\n"}, ["s.toml"], ["s.toml", "TOML"]),
    ("json-coordinate-400-digits", {"w.json": f"[[1{'0' * 400}, 2]]"}, ["--trajectory", "w.json"],
     ["w.json", "waypoint 0"]),
    ("json-integer-5000-digits", {"w.json": f"[[1{'0' * 5000}, 2]]"}, ["--trajectory", "w.json"],
     ["w.json", "JSON"]),
    ("csv-typo-in-first-row", {"t.csv": "l.5,3\n-1,3\n"}, ["--trajectory", "t.csv"], ["t.csv", "line 1"]),
    ("scenario-name-a-path", {"s.toml": 'name = "../escaped"\n'}, ["s.toml"], ["name", "../escaped"]),
    ("scenario-name-nul", {"s.toml": 'name = "a\\u0000b"\n'}, ["s.toml"], ["name"]),
    ("scenario-name-empty", {"s.toml": 'name = ""\n'}, ["s.toml"], ["name"]),
    ("out-is-a-file", {"afile": ""}, ["--out", "afile"], ["--out", "afile"]),
    ("record-under-a-file", {"afile": ""}, ["--record", "afile/run.mcap"], ["--record", "afile"]),
    ("out-series-too-large", {}, ["--segments", "100000", "--duration", "40", "--out", "series"],
     ["--out", "100000 segments"]),
    # found by a walk through recording and replay
    ("record-empty-path", {}, ["--record", ""], ["--record", "empty"]),
    ("out-empty-path", {}, ["--out", ""], ["--out", "empty"]),
    ("record-trailing-slash", {}, ["--record", "newdir/"], ["--record", "newdir/", "directory"]),
    ("record-under-a-file-says-so", {"afile": ""}, ["--record", "afile/x/run.mcap"], ["--record", "is a file"]),
    # found by a walk through the CLI's edges: the discrete law must be stable (it ran to NaN, then a traceback)
    ("gain-times-dt-diverges", {}, ["--gain", "1000"], ["gain K = 1000", "10", "diverge"]),
    ("dt-too-large-for-the-consensus", {}, ["--dt", "0.6", "--duration", "10"], ["lambda_max", "diverge"]),
    ("rk4-has-a-wider-bound", {}, ["--gain", "300", "--integrator", "rk4"], ["2.785", "rk4"]),
    # found by a walk through realtime: sim ran what up refuses, and the fix named a dt realtime does not take
    ("realtime-scenario-rk4", {"s.toml": 'mode = "realtime"\nintegrator = "rk4"\n'}, ["s.toml"],
     ["integrator", "euler"]),
    ("realtime-step-unstable", {"s.toml": 'mode = "realtime"\nrate = 10\ngain = 30\n'}, ["s.toml"],
     ["dt = 0.1 s", "raise rate, lower time_scale"]),
    # found by a walk through spatial runs: a first row of no numbers was taken for a header and dropped
    ("csv-first-row-other-delimiter", {"d.csv": "2;2;2\n1,1,1\n"}, ["--trajectory", "d.csv"], ["d.csv", "line 1"]),
    ("csv-space-separated", {"s.csv": "2 2 2\n"}, ["--trajectory", "s.csv"], ["s.csv", "line 1"]),
    ("csv-rows-mix-widths", {"m.csv": "x,y\n1,2\n1,2,3\n"}, ["--trajectory", "m.csv"], ["m.csv", "line 3"]),
    ("json-rows-mix-widths", {"m.json": "[[1, 2], [1, 2, 3]]"}, ["--trajectory", "m.json"], ["m.json", "waypoint 1"]),
    ("target-farther-than-the-limit", {}, ["--target", "900000", "900000", "900000"],
     ["target", "1e+06 cm from the base"]),
    ("csv-waypoint-farther-than-the-limit", {"f.csv": "1,1\n800000,800000\n"}, ["--trajectory", "f.csv"],
     ["f.csv", "waypoint 1", "from the base"]),
]


@pytest.mark.parametrize(("files", "argv", "words"), [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES])
def test_bad_input_exit_2_one_line(tmp_path: Path, files: dict, argv: list[str], words: list[str]) -> None:
    _make_files(tmp_path, files)
    proc = _run(["sim", *argv, "--duration", "0.05"] if "--duration" not in argv else ["sim", *argv], tmp_path)
    line = _one_error_line(proc, words)
    assert proc.stderr.strip() == line
    assert len(line) < 400, line  # a 5000-digit input is not echoed back whole
    assert proc.stdout.strip() == ""  # nothing ran
    assert _wrote_nothing(tmp_path, files)  # nor wrote


# `concord up` cases that must stop before any process starts or any run directory is made
UP_BAD_CASES = [
    ("run-dir-is-a-file", {"afile": ""}, ["--run-dir", "afile"], ["--run-dir", "afile"]),
    ("record-under-a-file", {"afile": ""}, ["--record", "afile/run.mcap"], ["--record", "afile"]),
    ("rerun-save-to-a-directory", {"adir/keep": ""}, ["--rerun", "save:adir"], ["--rerun", "adir"]),
    ("centralized-controller", {"s.toml": 'controller = "centralized"\n'}, ["s.toml"], ["controller", "sim"]),
    ("scenario-name-absolute", {"s.toml": 'name = "/tmp/elsewhere"\n'}, ["s.toml"], ["name"]),
    ("asu-spacing-tiny", {}, ["--trajectory", "asu", "--spacing", "1e-300"], ["asu", "spacing"]),
    # found by a walk through recording and replay
    ("rerun-save-onto-the-recording", {}, ["--record", "rec.mcap", "--rerun", "save:./rec.mcap"],
     ["--rerun", "the MCAP the recorder writes"]),
    ("rerun-save-onto-the-default-recording", {}, ["--run-dir", "r", "--rerun", "save:r/run.mcap"],
     ["--rerun", "r/run.mcap"]),
    ("rerun-save-trailing-slash", {}, ["--rerun", "save:newdir/"], ["--rerun", "directory"]),
    ("rerun-url-without-proxy", {}, ["--rerun", "rerun+http://127.0.0.1:9876"], ["--rerun", "ends in /proxy"]),
    ("rerun-url-nobody-answers", {}, ["--rerun", "rerun+http://127.0.0.1:1/proxy"],
     ["--rerun", "nothing answers at 127.0.0.1:1"]),
    ("run-dir-holds-an-earlier-run", {"old/pids.json": "{}", "old/run.mcap": "an earlier run"},
     ["--run-dir", "old"], ["--run-dir", "holds a run, earlier or still going"]),
    ("run-dir-empty-path", {}, ["--run-dir", ""], ["--run-dir", "empty"]),
    # found by a walk through the documentation
    ("secure-on-the-peer-topology", {}, ["--secure", "--topology", "peer"], ["--topology peer", "router"]),
    ("realtime-step-too-long", {}, ["--mode", "realtime", "--rate", "0.1"], ["dt = 10 s", "diverge"]),
    ("realtime-rate-beyond-a-bus-round", {}, ["--mode", "realtime", "--rate", "100000", "--duration", "1"],
     ["rate", "at most 1000 Hz", "100000"]),
    ("realtime-dt-that-would-be-ignored", {}, ["--mode", "realtime", "--rate", "100", "--time-scale", "2", "--dt",
                                               "0.01"], ["dt", "time_scale / rate = 0.02"]),
    ("scenario-fault-spec-names-the-file", {"s.toml": 'faults = ["explode:seg3@1s"]\n'}, ["s.toml"],
     ["scenario", "s.toml", "explode"]),
    ("realtime-rate-so-low-the-step-is-huge", {}, ["--mode", "realtime", "--rate", "1e-9"],
     ["rate", "1e-09 Hz", "at most 10 s"]),
]


@pytest.mark.parametrize(("files", "argv", "words"), [c[1:] for c in UP_BAD_CASES],
                         ids=[c[0] for c in UP_BAD_CASES])
def test_up_refuses_bad_input_before_anything_starts(tmp_path: Path, files: dict, argv: list[str],
                                                     words: list[str]) -> None:
    _make_files(tmp_path, files)
    proc = _run(["up", *argv, "--duration", "0.05"], tmp_path)
    _one_error_line(proc, words)
    assert not (tmp_path / "runs").exists()  # no run directory was made, so no process was started
    assert _wrote_nothing(tmp_path, files)


def _foreign_mcap(path: Path, messages: int) -> Path:
    """An MCAP another tool wrote: one JSON channel ``/imu`` (no messages when ``messages`` is 0)."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("imu", "jsonschema", b"{}")
        channel = writer.register_channel("/imu", "json", schema)
        for k in range(messages):
            writer.add_message(channel, log_time=k, publish_time=k, data=b'{"ax": 0.1}')
        writer.finish()
    return path


@pytest.mark.parametrize("messages", [0, 100], ids=["empty", "foreign"])
def test_replay_resim_and_report_refuse_an_mcap_that_holds_no_concord_run(tmp_path: Path, messages: int) -> None:
    """Exit 2, one line, and an existing output left as it was (no stub, no partial file)."""
    mcap = _foreign_mcap(tmp_path / "other.mcap", messages)
    (tmp_path / "out.rrd").write_bytes(b"an earlier replay")
    files = {"other.mcap": "", "out.rrd": ""}
    _one_error_line(_run(["replay", "other.mcap", "--save", "out.rrd"], tmp_path), ["other.mcap", "not a concord run"])
    assert (tmp_path / "out.rrd").read_bytes() == b"an earlier replay"
    _one_error_line(_run(["replay", "other.mcap"], tmp_path), ["not a concord run"])  # would be other.rrd
    _one_error_line(_run(["resim", "other.mcap", "--check"], tmp_path), ["other.mcap", "not a concord run"])
    _one_error_line(_run(["report", "other.mcap", "--out", "figs"], tmp_path), ["other.mcap", "not a concord run"])
    assert mcap.stat().st_size > 0 and _wrote_nothing(tmp_path, files)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """The bytes of a small recorded in-process run."""
    path = tmp_path_factory.mktemp("small") / "run.mcap"
    done = _run(["sim", "--segments", "3", "--duration", "0.2", "--record", str(path)], path.parent)
    assert done.returncode in (0, 1), done.stderr
    return path.read_bytes()


@pytest.mark.parametrize(("name", "argv", "words"), [
    ("run.mcap", ["--save", "run.mcap"], ["--save", "run.mcap", "being replayed"]),
    ("run.mcap", ["--save", "./run.mcap"], ["--save", "being replayed"]),
    ("run.rrd", [], ["--save", "run.rrd", "being replayed", "name another file with --save"]),
    ("run.mcap", ["--save", "newdir/"], ["--save", "newdir/", "directory"]),
    ("run.mcap", ["--save", ""], ["--save", "empty"]),
    ("run.mcap", ["--connect", "rerun+http://127.0.0.1:1/proxy"], ["--connect", "nothing answers at 127.0.0.1:1"]),
    ("run.mcap", ["--connect", "http://x"], ["--connect", "http://x"]),
], ids=["save-onto-input", "save-onto-input-relative", "default-onto-input", "save-trailing-slash",
        "save-empty", "connect-nobody-answers", "connect-not-a-rerun-url"])
def test_replay_refuses_an_output_it_cannot_or_must_not_write(tmp_path: Path, small_run: bytes, name: str,
                                                              argv: list[str], words: list[str]) -> None:
    (tmp_path / name).write_bytes(small_run)
    _one_error_line(_run(["replay", name, *argv], tmp_path), words)
    assert (tmp_path / name).read_bytes() == small_run  # the recording is untouched
    assert _wrote_nothing(tmp_path, {name: ""})


def test_resim_and_replay_take_a_run_directory_as_report_does(tmp_path: Path, small_run: bytes) -> None:
    """``concord resim runs/X`` used to say "no such MCAP file" of a directory that holds one."""
    (tmp_path / "run1").mkdir()
    (tmp_path / "run1" / "run.mcap").write_bytes(small_run)
    (tmp_path / "empty_run").mkdir()
    checked = _run(["resim", "run1", "--check", "--json"], tmp_path)
    assert checked.returncode == 0, checked.stderr
    assert json.loads(checked.stdout.splitlines()[-1])["mcap"] == str(Path("run1") / "run.mcap")
    replayed = _run(["replay", "run1"], tmp_path)
    assert replayed.returncode == 0 and (tmp_path / "run1" / "run.rrd").stat().st_size > 0, replayed.stderr
    for command in ("resim", "replay"):
        _one_error_line(_run([command, "empty_run"], tmp_path), ["empty_run", "no run.mcap"])


def test_report_names_its_out_flag_and_a_run_dir_without_a_run(tmp_path: Path, small_run: bytes) -> None:
    (tmp_path / "run.mcap").write_bytes(small_run)
    (tmp_path / "afile").write_text("")
    (tmp_path / "empty_run").mkdir()
    _one_error_line(_run(["report", "run.mcap", "--out", "afile"], tmp_path), ["--out", "afile", "not a directory"])
    _one_error_line(_run(["report", "empty_run", "--out", "figs"], tmp_path),
                    ["empty_run", "neither series.npz", "nor run.mcap"])
    np_file = tmp_path / "other.npz"
    import numpy as np

    np.savez(np_file, something=np.arange(3))
    _one_error_line(_run(["report", "other.npz", "--out", "figs"], tmp_path),
                    ["other.npz", "not a series.npz"])
    assert not (tmp_path / "figs").exists()


def test_sim_says_it_injects_no_faults(tmp_path: Path) -> None:
    _write(tmp_path / "s.toml", 'duration = 0.05\n[[faults]]\nspec = "kill:seg3@0.02s"\n')
    proc = _run(["sim", "s.toml", "--json"], tmp_path)
    assert proc.returncode in (0, 1), proc.stderr
    assert "sim injects no faults (1 in the scenario)" in proc.stderr
    assert _last_json(proc)["ticks"] == 5
    _write(tmp_path / "late.toml", 'duration = 0.05\n[[faults]]\nspec = "kill:seg3@1s"\n')  # as up would
    _one_error_line(_run(["sim", "late.toml"], tmp_path), ["kill:seg3@1s", "the run ends at 0.05 s"])


def test_bad_flag_in_json_mode_still_one_line(tmp_path: Path) -> None:
    proc = _run(["sim", "--gamma", "-0.5", "--json"], tmp_path)
    assert proc.returncode == EXIT_BAD_INPUT
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "gamma" in lines[0]
    assert proc.stdout.strip() == ""


def _near(a: list[float], b: list[float], tol: float) -> bool:
    return math.dist(a, b) < tol


WAYPOINTS = [[-1.5, 3.5], [-1.0, 3.7], [-0.6, 3.3]]


def _assert_converged_on(summary: dict, waypoints: list[list[float]]) -> None:
    assert summary["converged"] is True
    assert summary["waypoints"] == len(waypoints)
    assert summary["waypoints_reached"] == len(waypoints)
    assert summary["final_error"] < 0.01
    last = [*waypoints[-1], 0.0][:3]
    tip = [sum(c[k] for c in summary["final_p_global"]) for k in range(3)]
    assert _near(tip, last, 0.01)


def test_valid_csv_waypoints_run_and_converge(tmp_path: Path) -> None:
    text = "# a comment\nx,y\n" + "\n".join(f"{x},{y}" for x, y in WAYPOINTS) + "\n"
    _write(tmp_path / "wp.csv", text)
    proc = _run(["sim", "--trajectory", "wp.csv", "--duration", "20", "--json"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    _assert_converged_on(_last_json(proc), WAYPOINTS)


def test_valid_json_waypoints_run_and_converge(tmp_path: Path) -> None:
    wps3 = [[x, y, 0.1 * k] for k, (x, y) in enumerate(WAYPOINTS)]
    _write(tmp_path / "wp.json", json.dumps({"waypoints": wps3}))
    proc = _run(["sim", "--trajectory", "wp.json", "--duration", "20", "--json"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    _assert_converged_on(_last_json(proc), wps3)


def test_flag_overrides_scenario_key(tmp_path: Path) -> None:
    scen = str(SCENARIOS / "paper_regulation_k0.764.toml")
    base = _last_json(_run(["sim", scen, "--duration", "0.5", "--json"], tmp_path))
    over = _last_json(_run(["sim", scen, "--duration", "0.5", "--gain", "1.5", "--segments", "4", "--json"], tmp_path))
    assert base["gain"] == 0.764 and base["segments"] == 5
    assert over["gain"] == 1.5 and over["segments"] == 4
    assert len(over["final_lengths"]) == 4
    assert base["ticks"] == over["ticks"] == 50  # the scenario's dt (0.01) still applies
    # the larger gain shrinks the error faster: |E| = |E0| e^{-K t}
    assert over["final_error"] < base["final_error"]


def test_json_summary_carries_the_contract(tmp_path: Path) -> None:
    proc = _run(["sim", "--segments", "3", "--target", "1.0", "2.0", "--duration", "15", "--dt", "0.02", "--json"],
                tmp_path)
    assert proc.returncode == 0, proc.stderr
    s = _last_json(proc)
    missing = [k for k in CONTRACT if k not in s]
    assert not missing, missing
    assert s["segments"] == 3 and s["gain"] == 0.764 and s["dt"] == 0.02
    assert s["ticks"] == 750 and s["sim_time"] == pytest.approx(15.0, rel=1e-12)
    assert s["converged"] is True and s["waypoints"] == 1 and s["waypoints_reached"] == 1
    assert s["initial_length"] == 3.0
    assert len(s["final_lengths"]) == 3
    assert len(s["final_p_global"]) == 3 and all(len(r) == 3 for r in s["final_p_global"])
    assert s["mcap"] is None or isinstance(s["mcap"], str)
    assert s["final_error"] < s["initial_error"]
    assert isinstance(s["rmse"], float) and s["rmse_pct_length"] == pytest.approx(100 * s["rmse"] / 3.0)


def test_human_summary_of_a_distributed_run_names_timing_status_faults_and_files() -> None:
    from concord.cli.main import _run_lines

    summary = {"mode": "realtime", "achieved_rate_hz": 99.94, "rate_hz": 100.0, "deadline_misses": 3,
               "status": "cut_short", "run_dir": "runs/r", "mcap": "runs/r/run.mcap",
               "faults": [{"spec": "kill:seg3@5s", "phase": "start", "sim_time": 5.004},
                          {"spec": "stop:seg2@1s+2s", "phase": "end", "sim_time": 3.0}]}
    assert _run_lines(summary) == [
        "realtime 99.9 Hz of 100 Hz, 3 deadline misses",
        "status cut_short",
        "faults kill:seg3@5s (sim 5.00 s)",
        "run runs/r  recorded runs/r/run.mcap",
    ]
    assert _run_lines({"mode": "lockstep", "status": "ok", "faults": [], "mcap": None}) == []
    assert _run_lines({**summary, "stale_rounds": 32, "faults": [], "status": "ok", "mcap": None})[0] == \
        "realtime 99.9 Hz of 100 Hz, 3 deadline misses, 32 ticks with a segment held still (stale)"
    assert _run_lines({"secure": {"creds": "runs/r/creds", "tls": True}}) == [
        "secure bus: router with passwords and access control, TLS (credentials in runs/r/creds)"]


@pytest.mark.parametrize(("module", "env", "words"), [
    ("tip_leader", {"CONCORD_TARGET": "foo"}, ["CONCORD_TARGET", "foo"]),
    ("tip_leader", {"CONCORD_GAIN": "abc"}, ["--gain", "abc"]),
    ("plant", {"CONCORD_DURATION": "x"}, ["--duration", "'x'"]),
    ("plant", {"CONCORD_MODE": "fast"}, ["--mode", "fast"]),
    ("plant", {"CONCORD_SEGMENTS": "5.5"}, ["--segments", "5.5"]),
    ("segment_agent", {"CONCORD_MODE": "fast", "SEGMENT_INDEX": "1"}, ["--mode", "fast"]),
    ("recorder", {}, ["--out"]),
    # found by a walk through the processes started by hand
    ("plant", {"CONCORD_RESULT": "/nonexistent/result.json"}, ["--result", "/nonexistent/result.json"]),
    ("plant", {"CONCORD_REPAIR": "brdge"}, ["CONCORD_REPAIR", "brdge"]),
    ("plant", {"CONCORD_LISTEN": "tcp/127.0.0.1:notaport"}, ["CONCORD_LISTEN", "port must be a number"]),
    # found by a walk through the processes by hand: zenoh took a bad port to connect to, and retried it forever
    ("plant", {"CONCORD_CONNECT": "tcp/127.0.0.1:99999"}, ["CONCORD_CONNECT", "99999", "0 to 65535"]),
    ("tip_leader", {"CONCORD_CONNECT": "tcp/127.0.0.1"}, ["CONCORD_CONNECT", "port"]),
    ("segment_agent", {"SEGMENT_INDEX": "4294967296"}, ["--index", "4294967296"]),
    # the line names the variable the bad value came from, not only the flag behind it
    ("tip_leader", {"CONCORD_GAIN": "-1"}, ["CONCORD_GAIN='-1'", "--gain", "> 0"]),
    ("plant", {"CONCORD_DT": "nan"}, ["CONCORD_DT='nan'", "--dt", "> 0"]),
    ("plant", {"CONCORD_SEGMENTS": "0"}, ["CONCORD_SEGMENTS='0'", "--segments"]),
    ("plant", {"CONCORD_INTEGRATOR": "rk5"}, ["CONCORD_INTEGRATOR='rk5'", "--integrator", "rk4"]),
    ("segment_agent", {"SEGMENT_INDEX": "0"}, ["SEGMENT_INDEX='0'", "--index"]),
    ("segment_agent", {"SEGMENT_INDEX": "1", "CONCORD_CLAIM_TIMEOUT": "-1"}, ["CONCORD_CLAIM_TIMEOUT='-1'"]),
    ("recorder", {"CONCORD_ROBOT": "a/b"}, ["CONCORD_ROBOT='a/b'", "--robot"]),
    ("plant", {"CONCORD_CONNECT": "garbage"}, ["CONCORD_CONNECT", "garbage"]),
])
def test_a_process_with_a_bad_setting_in_its_environment_exits_2_in_one_line(
        tmp_path: Path, module: str, env: dict, words: list[str]) -> None:
    """As compose starts them: settings come from the environment, and a bad one is bad input, not a traceback."""
    import os

    proc = subprocess.run([sys.executable, "-m", module], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                          env={**os.environ, **env})
    _one_error_line(proc, words)


def test_a_reader_that_leaves_early_ends_the_output_without_a_traceback(tmp_path: Path) -> None:
    """``concord sim | head -2`` sometimes ended in a BrokenPipeError traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "concord", "sim", "--duration", "0.5", "--json"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader is gone before the summary is printed
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and "Traceback" not in err, err


def test_a_flag_on_the_command_line_is_named_even_when_its_variable_is_set(tmp_path: Path) -> None:
    """The command line wins over the environment, and so does its name in the error."""
    import os

    proc = subprocess.run([sys.executable, "-m", "plant", "--dt=0"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=60, env={**os.environ, "CONCORD_DT": "abc"})
    line = _one_error_line(proc, ["--dt", "> 0"])
    assert "CONCORD_DT" not in line


def test_a_process_that_cannot_reach_its_router_says_so_in_one_line(tmp_path: Path) -> None:
    """A client with no router to connect to: one line naming the bus, exit 2, not zenoh's traceback."""
    from bus_config.transport.session import free_port

    port = free_port()  # nobody listens on it
    proc = subprocess.run([sys.executable, "-m", "segment_agent", "--index", "1", "--profile", "client",
                           "--connect", f"tcp/127.0.0.1:{port}"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    line = _one_error_line(proc, ["cannot open the bus", str(port)])
    assert ".rs:" not in line  # zenoh's Rust source location is left out


def test_a_plant_nobody_joins_runs_nothing_and_says_why(tmp_path: Path) -> None:
    """A plant alone on its bus (the others not pointed at it): no run, exit 3, and the line names the fix.
    It used to run every tick with nobody in control and report ``ok``."""
    from bus_config.transport.session import free_port

    result = tmp_path / "result.json"
    done = subprocess.run([sys.executable, "-m", "plant", "--segments", "2", "--start-timeout", "1", "--listen",
                           f"tcp/127.0.0.1:{free_port()}", "--result", str(result)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 3, done.stderr
    assert "no segment agent joined within 1 s" in done.stderr and "--connect" in done.stderr, done.stderr
    assert "start:" not in done.stderr and "Traceback" not in done.stderr
    saved = json.loads(result.read_text())
    assert saved["status"] == "no_agents" and saved["ticks"] == 0 and saved["tips"] == []


def test_a_plant_that_starts_without_some_agents_says_which(tmp_path: Path) -> None:
    """Agent 1 of 2 and no leader: the plant starts after --start-timeout with segment 2 held still, and its
    result names what was missing (``concord up`` printed ``ok`` and nothing about it)."""
    from bus_config.transport.session import free_port
    from concord.cli.main import _run_lines

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result = tmp_path / "result.json"
    plant = subprocess.Popen([sys.executable, "-m", "plant", "--segments", "2", "--start-timeout", "2", "--duration",
                              "0.05", "--cmd-timeout", "0.2", "--listen", endpoint, "--result", str(result)], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    agent = subprocess.Popen([sys.executable, "-m", "segment_agent", "--index", "1", "--connect", endpoint], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _out, err = plant.communicate(timeout=120)
    finally:
        for p in (plant, agent):
            p.kill()
            p.wait()
    assert plant.returncode == 0, err
    assert "starting without segments [2] and the leader" in err, err
    saved = json.loads(result.read_text())
    assert saved["start_missing"] == [2] and saved["start_without_leader"] is True and saved["ticks"] == 5
    lines = _run_lines({"mode": "lockstep", "ticks": 5, "stale_rounds": 0, "start_missing": [2],
                        "start_without_leader": True, "start_timeout": 60.0})
    assert "started without segments [2] and the leader: not up within --start-timeout 60 s" in lines, lines


def test_a_lockstep_summary_says_when_rounds_held_a_silent_segment() -> None:
    from concord.cli.main import _run_lines

    lines = _run_lines({"mode": "lockstep", "ticks": 300, "stale_rounds": 199, "cmd_timeout": 0.003})
    assert any(ln.startswith("199 of 300 ticks held a silent segment still") and "differs from 'concord sim'" in ln
               and ln.endswith("raise --cmd-timeout") for ln in lines), lines
    faulted = _run_lines({"mode": "lockstep", "ticks": 300, "stale_rounds": 199, "cmd_timeout": 1.0,
                          "faults": [{"spec": "stop:seg2@1s+2sw", "phase": "start", "sim_time": 1.0}]})
    held = [ln for ln in faulted if "held a silent segment" in ln]
    assert held and "raise --cmd-timeout" not in held[0], faulted  # a freeze someone asked for: no advice
    assert not any("held" in ln for ln in _run_lines({"mode": "lockstep", "ticks": 300, "stale_rounds": 0}))


def test_a_plant_asked_to_stop_exits_128_plus_the_signal_not_the_failed_run_code(tmp_path: Path) -> None:
    """``docker-compose down`` stops the plant with SIGTERM: that is no failed run (exit 3), as it showed."""
    import signal
    import time

    from bus_config.transport.session import free_port

    plant = subprocess.Popen([sys.executable, "-m", "plant", "--segments", "2", "--listen",
                              f"tcp/127.0.0.1:{free_port()}", "--result", str(tmp_path / "r.json")], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(3.0)  # its bus is open, it waits for agents
        plant.send_signal(signal.SIGTERM)
        _out, err = plant.communicate(timeout=60)
    finally:
        plant.kill()
    assert plant.returncode == 128 + signal.SIGTERM, err
    assert json.loads((tmp_path / "r.json").read_text())["status"] == "stopped"


def test_a_realtime_scenario_steps_time_scale_over_rate_in_sim_as_in_up(tmp_path: Path) -> None:
    """The realtime step is one period of simulated time; sim used the default dt and ran twice the ticks."""
    _write(tmp_path / "rt.toml", 'mode = "realtime"\nrate = 50.0\nduration = 4.0\n')
    s = _last_json(_run(["sim", "rt.toml", "--json"], tmp_path))
    assert s["dt"] == 0.02 and s["ticks"] == 200


def test_the_json_summary_has_null_for_a_number_that_is_not_finite() -> None:
    from concord.cli.main import _nonfinite_as_null

    assert _nonfinite_as_null({"e": float("nan"), "l": [1.0, float("inf")], "n": 3}) == {"e": None, "l": [1.0, None],
                                                                                           "n": 3}


@pytest.mark.parametrize(("files", "argv", "words"), [
    ({"afile": ""}, ["suite.toml", "--run-root", "afile"], ["--run-root", "afile"]),
    ({}, ["suite.toml", "--run-root", ""], ["--run-root", "empty"]),
    ({"c.toml": 'controller = "centralized"\n[[faults]]\nspec = "kill:seg3@1s"\n'}, ["c.toml"],
     ["c.toml", "controller", "sim"]),
    ({"r.toml": 'mode = "realtime"\nintegrator = "rk4"\n[[faults]]\nspec = "kill:seg3@1s"\n'}, ["r.toml"],
     ["r.toml", "integrator", "euler"]),
    ({"s.toml": '[[faults]]\nspec = "kill:seg3@1s"\n', "root/s/pids.json": "{}"}, ["s.toml", "--run-root", "root"],
     ["--run-root", "earlier run"]),
], ids=["run-root-a-file", "run-root-empty", "centralized", "realtime-rk4", "run-root-holds-a-run"])
def test_faults_refuses_what_up_refuses(tmp_path: Path, files: dict, argv: list[str], words: list[str]) -> None:
    _make_files(tmp_path, files)
    if argv[0] == "suite.toml" and not (tmp_path / "suite.toml").exists():
        _write(tmp_path / "suite.toml", '[[faults]]\nspec = "kill:seg3@1s"\n')
    _one_error_line(_run(["faults", *argv], tmp_path), words)


def test_a_duration_that_is_no_whole_number_of_steps_is_noted(tmp_path: Path) -> None:
    """``--duration 0.006`` ran one tick of 0.01 s without a word."""
    proc = _run(["sim", "--duration", "0.006", "--json"], tmp_path)
    assert proc.returncode in (0, 1), proc.stderr
    assert "concord: note: duration 0.006 s is 0.6 steps of 0.01 s; the run takes 1 (0.01 s)" in proc.stderr
    assert json.loads(proc.stdout.splitlines()[-1])["ticks"] == 1
    whole = _run(["sim", "--duration", "0.3", "--json"], tmp_path)  # 0.3 / 0.01 is 29.999...: no note
    assert "note: duration" not in whole.stderr, whole.stderr


def test_a_realtime_scenario_is_checked_at_its_own_step(tmp_path: Path) -> None:
    """K = 300 is unstable at the default dt = 0.01 s but not at a 1 kHz realtime step (0.001 s): the
    check used to run first at the dt the realtime run never takes."""
    _write(tmp_path / "s.toml", 'mode = "realtime"\nrate = 1000\ngain = 300\n')
    proc = _run(["sim", "s.toml", "--duration", "0.05", "--json"], tmp_path)
    assert proc.returncode in (0, 1), proc.stderr
    assert json.loads(proc.stdout.splitlines()[-1])["dt"] == 0.001


@pytest.mark.parametrize("command", ["sim", "up"])
def test_a_scenario_key_of_the_other_timing_mode_is_noted_like_its_flag(tmp_path: Path, command: str) -> None:
    """``rate = 50`` in a lockstep scenario was dropped without a word (the flag got a note)."""
    from concord.cli.main import build_parser, config_from_args

    _write(tmp_path / "s.toml", 'mode = "lockstep"\nrate = 50\ntime_scale = 2\n')
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        config_from_args(build_parser().parse_args([command, str(tmp_path / "s.toml")]))
        config_from_args(build_parser().parse_args([command, str(tmp_path / "s.toml"), "--rate", "60"]
                                                   if command == "up" else [command, str(tmp_path / "s.toml")]))
    lines = err.getvalue().strip().splitlines()
    s_toml = tmp_path / "s.toml"
    assert lines[0] == (f"concord: note: rate ({s_toml}), time_scale ({s_toml}) only apply in realtime mode; "
                        "this run is lockstep")
    if command == "up":  # a flag that overrides the key is named as the flag
        assert lines[1] == (f"concord: note: --rate, time_scale ({s_toml}) only apply in realtime mode; "
                            "this run is lockstep")


def test_up_notes_flags_that_its_timing_mode_does_not_use(capsys: pytest.CaptureFixture) -> None:
    """--rate in lockstep, or --cmd-timeout in realtime, used to be dropped without a word."""
    from concord.cli.main import _note_settings_of_the_other_mode, build_parser

    def note(argv: list[str], mode: str) -> str:
        _note_settings_of_the_other_mode(build_parser().parse_args(["up", *argv]), mode)
        return capsys.readouterr().err.strip()

    assert note(["--rate", "50", "--time-scale", "2"], "lockstep") == \
        "concord: note: --rate, --time-scale only apply in realtime mode; this run is lockstep"
    assert note(["--cmd-timeout", "3"], "realtime") == \
        "concord: note: --cmd-timeout only applies in lockstep mode; this run is realtime"
    assert note(["--cmd-timeout", "3", "--segments", "3"], "lockstep") == ""


def test_a_stop_signal_before_the_launcher_takes_over_is_an_orderly_exit(monkeypatch, capsys) -> None:
    """Ctrl-C while the CLI imported printed a traceback, and SIGTERM ended it silently: concord.cli.entry turns
    both into EarlyStop, and an interrupted ``up --json`` still ends with its ``ended_early`` line."""
    import signal

    from concord.cli import main as cli
    from concord.cli.entry import EarlyStop, _raise_early_stop

    with pytest.raises(EarlyStop) as raised:
        _raise_early_stop(signal.SIGTERM, None)
    assert raised.value.signum == signal.SIGTERM and isinstance(raised.value, KeyboardInterrupt)

    def stopped(_args):
        raise EarlyStop(signal.SIGTERM)

    monkeypatch.setitem(cli.COMMANDS, "up", stopped)
    assert cli.main(["up", "--json"]) == 128 + signal.SIGTERM
    out, err = capsys.readouterr()
    assert json.loads(out.strip().splitlines()[-1]) == {"status": "ended_early", "exit": 143, "run_dir": None}
    assert err.strip() == "concord: interrupted"
    monkeypatch.setitem(cli.COMMANDS, "sim", lambda _a: (_ for _ in ()).throw(KeyboardInterrupt()))
    assert cli.main(["sim"]) == 128 + signal.SIGINT  # a plain Ctrl-C: no JSON line outside up
    assert capsys.readouterr().out == ""


def test_up_takes_the_router_topology_above_the_peer_limit() -> None:
    """A full mesh of N + 2 zenoh peers stalled at N = 100 here: above PEER_MAX_SEGMENTS, up starts a router."""
    from concord.launch.launcher import PEER_MAX_SEGMENTS, default_topology

    assert default_topology(1) == default_topology(PEER_MAX_SEGMENTS) == "peer"
    assert default_topology(PEER_MAX_SEGMENTS + 1) == default_topology(200) == "router"
    readme = (ROOT / "README.md").read_text()
    assert f"Up to {PEER_MAX_SEGMENTS} segments" in readme and f"above {PEER_MAX_SEGMENTS} it starts a router" in readme


def test_a_run_dir_on_a_read_only_mount_says_so(tmp_path: Path) -> None:
    """It said 'permission denied', which sends a user after the wrong fix (as root even that is false)."""
    import os

    if os.geteuid() != 0:
        pytest.skip("a read-only bind mount needs root")
    src, mnt = tmp_path / "src", tmp_path / "mnt"
    src.mkdir()
    mnt.mkdir()
    if subprocess.run(["mount", "--bind", str(src), str(mnt)], capture_output=True).returncode != 0:
        pytest.skip("no bind mounts here")
    try:
        if subprocess.run(["mount", "-o", "remount,bind,ro", str(mnt)], capture_output=True).returncode != 0:
            pytest.skip("no read-only remount here")
        r = _run(["up", "--run-dir", str(mnt), "--duration", "0.1"], tmp_path)
        _one_error_line(r, ["--run-dir", "read-only file system"])
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
