"""The CLI contract (docs/design.md, "Command line"), in process: bad input gets exit 2 and one line naming the
field, before anything runs or is written; good input runs and its summary carries the theory's numbers.

Each command is ``concord.cli.main.main(argv)`` (the processes' ``main`` for their flags) with the output
captured; nothing here starts a process or opens a bus (tests/unit/conftest.py), so a bad ``up`` that got as
far as starting one fails loudly.  One real process per command family: tests/system/test_cli_input.py.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from bus_config import defaults as D
from bus_config.node.text import apart, strict_json
from concord.cli import main as cli
from concord.config import ConfigError, config_event_detail

ROOT = Path(__file__).resolve().parents[3]
SCENARIOS = ROOT / "scenarios"
EXIT_BAD_INPUT = 2
GAMMA, GAIN = 0.01, 0.764
RK4_REL = 1e-8  # RK4's global relative error of |E| = |E0| e^{-K t} at dt <= 0.02 s over these runs (O(dt^4))

CONTRACT = (
    "segments", "gain", "dt", "ticks", "sim_time", "initial_error", "final_error", "converged",
    "waypoints", "waypoints_reached", "rmse", "rmse_pct_length", "initial_length",
    "final_lengths", "final_p_global", "mcap",
)


class Ran(SimpleNamespace):
    code: int
    out: str
    err: str


def run_main(argv: list[str], capsys: pytest.CaptureFixture[str],
             entry: Callable[[list[str]], int | None] = cli.main) -> Ran:
    """``entry(argv)``: its exit code (returned, or raised as SystemExit) and what it printed."""
    capsys.readouterr()
    try:
        code = entry(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return Ran(code=code, out=out, err=err)


def last_json(ran: Ran) -> dict:
    lines = [ln for ln in ran.out.splitlines() if ln.strip()]
    assert lines, ran.err
    return json.loads(lines[-1])


def one_error_line(ran: Ran, words: list[str]) -> str:
    """Exit 2 with exactly one stderr line, no traceback, naming every word; the line."""
    assert ran.code == EXIT_BAD_INPUT, (ran.code, ran.err)
    lines = [ln for ln in ran.err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in ran.err, ran.err
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


def make_files(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")


def wrote_nothing(root: Path, files: dict[str, str]) -> bool:
    """Only the test's own input files are in ``root``."""
    return sorted(p.name for p in root.iterdir()) == sorted({Path(n).parts[0] for n in files})


@pytest.fixture
def here(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A fresh working directory, as a shell's."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


# Each case: (id, files to create {name: text}, argv after "sim", words that must appear in the stderr line)
BAD_CASES = [
    ("segments-zero", {}, ["--segments", "0"], ["segments"]),
    ("scenario-value-names-its-file", {"s.toml": "gain = nan\n"}, ["s.toml"], ["scenario s.toml: gain", "finite"]),
    ("scenario-value-among-keys", {"s.toml": "segments = 3\ngamma = -1.0\n"}, ["s.toml"],
     ["scenario s.toml: gamma"]),
    ("gain-negative", {}, ["--gain", "-1"], ["gain"]),
    ("dt-zero", {}, ["--dt", "0"], ["dt"]),
    ("gamma-zero", {}, ["--gamma", "0"], ["gamma"]),
    ("target-nan", {}, ["--target", "nan", "1"], ["target"]),
    ("trajectory-unknown", {}, ["--trajectory", "nosuch"], ["trajectory", "nosuch"]),
    ("csv-malformed", {"bad.csv": "x,y\n1,2\n3,abc\n"}, ["--trajectory", "bad.csv"], ["bad.csv", "line 3"]),
    ("csv-two-headers", {"h.csv": "# wp\nx,y\nfoo,bar\n1,2\n"}, ["--trajectory", "h.csv"], ["h.csv", "line 3"]),
    ("csv-empty", {"empty.csv": ""}, ["--trajectory", "empty.csv"], ["empty.csv", "empty"]),
    ("json-string-coord", {"str.json": '[[1.0, 2.0], [1.5, "2"]]'}, ["--trajectory", "str.json"],
     ["str.json", "waypoint 2"]),  # counted from 1, as a CSV's lines
    ("scenario-unknown-key", {"s.toml": "segments = 5\nsegmants = 6\n"}, ["s.toml"], ["segmants"]),
    ("scenario-wrong-type", {"s.toml": 'segments = "five"\n'}, ["s.toml"], ["segments"]),
    ("scenario-not-toml", {"s.toml": "segments = 5\nthis is [ not toml\n"}, ["s.toml"], ["s.toml", "TOML"]),
    ("scenario-missing", {}, ["nosuch.toml"], ["nosuch.toml"]),
    ("segments-huge", {}, ["--segments", "1000000000"], ["segments"]),
    ("scenario-is-directory", {"dir.toml/keep": ""}, ["dir.toml"], ["dir.toml"]),
    ("duration-over-dt-overflows", {}, ["--dt", "1e-300", "--duration", "1e10"], ["duration"]),
    ("scenario-dt-zero", {"s.toml": "dt = 0.0\n"}, ["s.toml"], ["dt"]),
    ("segments-not-int", {}, ["--segments", "5.5"], ["segments"]),
    ("target-one-coordinate", {}, ["--target", "1"], ["target"]),
    ("scenario-target-and-trajectory", {"s.toml": 'target = [1.0, 2.0]\ntrajectory = "asu"\n'}, ["s.toml"],
     ["s.toml", "target and trajectory"]),
    ("scenario-mode-unknown", {"s.toml": 'mode = "fast"\n'}, ["s.toml"], ["s.toml", "mode", "fast"]),
    ("scenario-fault-malformed", {"s.toml": '[[faults]]\nspec = "kill:seg3@"\n'}, ["s.toml"], ["kill:seg3@"]),
    ("scenario-fault-no-such-segment", {"s.toml": '[[faults]]\nspec = "kill:seg9@1s"\n'}, ["s.toml"],
     ["segment 9"]),
    ("asu-spacing-tiny", {}, ["--trajectory", "asu", "--spacing", "1e-300"], ["asu", "spacing", "limit"]),
    ("asu-spacing-too-many", {}, ["--trajectory", "asu", "--spacing", "1e-4"], ["asu", "100000"]),
    ("scenario-gain-400-digits", {"s.toml": f"gain = {'9' * 400}\n"}, ["s.toml"], ["gain", "finite"]),
    ("scenario-target-400-digits", {"s.toml": f"target = [{'9' * 400}, 1]\n"}, ["s.toml"], ["target"]),
    ("scenario-integer-5000-digits", {"s.toml": f"dt = {'9' * 5000}\n"}, ["s.toml"], ["s.toml", "TOML"]),
    ("json-coordinate-400-digits", {"w.json": f"[[1{'0' * 400}, 2]]"}, ["--trajectory", "w.json"],
     ["w.json", "waypoint 1 lies"]),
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
    ("record-empty-path", {}, ["--record", ""], ["--record", "empty"]),
    ("out-empty-path", {}, ["--out", ""], ["--out", "empty"]),
    ("record-trailing-slash", {}, ["--record", "newdir/"], ["--record", "newdir/", "directory"]),
    ("record-under-a-file-says-so", {"afile": ""}, ["--record", "afile/x/run.mcap"], ["--record", "is a file"]),
    ("record-named-as-rerun", {}, ["--record", "run.rrd"], ["--record", "run.rrd", "a Rerun recording", "*.mcap"]),
    ("record-named-as-neither", {}, ["--record", "run"], ["--record", "run", "*.mcap"]),
    ("scenario-a-robot-description", {"r.toml": 'segments = 5\nlength = 1.0\nbase = "clamped"\n'}, ["r.toml"],
     ["r.toml", "a robot description, not a scenario", "(its keys base, length)", "--robot-file r.toml"]),
    ("robot-file-a-scenario", {"s.toml": 'duration = 5.0\ntarget = [-1.0, 2.0]\n[[faults]]\nspec = "kill:seg3@1s"\n'},
     ["--robot-file", "s.toml"], ["robot s.toml: a scenario, not a robot description",
                                  "(its keys duration, faults, target)", "concord up s.toml"]),
    ("record-the-centralized-baseline", {}, ["--controller", "centralized", "--record", "run.mcap"],
     ["--record", "centralized", "no bus"]),
    ("gain-times-dt-diverges", {}, ["--gain", "1000"], ["gain and dt: gain K = 1000", "10", "diverge"]),
    ("dt-too-large-for-the-consensus", {}, ["--dt", "0.6", "--duration", "10"], ["lambda_max", "diverge"]),
    ("rk4-has-a-wider-bound", {}, ["--gain", "300", "--integrator", "rk4"], ["2.785", "rk4"]),
    ("realtime-scenario-rk4", {"s.toml": 'mode = "realtime"\nintegrator = "rk4"\n'}, ["s.toml"],
     ["integrator", "euler"]),
    ("realtime-step-unstable", {"s.toml": 'mode = "realtime"\nrate = 10\ngain = 30\n'}, ["s.toml"],
     ["dt = 0.1 s", "give a rate above 15 Hz or a time_scale below 0.6666", "a gain below 20"]),
    ("csv-first-row-other-delimiter", {"d.csv": "2;2;2\n1,1,1\n"}, ["--trajectory", "d.csv"], ["d.csv", "line 1"]),
    ("csv-space-separated", {"s.csv": "2 2 2\n"}, ["--trajectory", "s.csv"], ["s.csv", "line 1"]),
    ("csv-rows-mix-widths", {"m.csv": "x,y\n1,2\n1,2,3\n"}, ["--trajectory", "m.csv"], ["m.csv", "line 3"]),
    ("json-rows-mix-widths", {"m.json": "[[1, 2], [1, 2, 3]]"}, ["--trajectory", "m.json"],
     ["m.json", "waypoint 2: 3 coordinates where waypoint 1 has 2"]),
    ("target-farther-than-the-limit", {}, ["--target", "900000", "900000", "900000"],
     ["target", "1e+06 cm from the base"]),
    ("csv-waypoint-farther-than-the-limit", {"f.csv": "1,1\n800000,800000\n"}, ["--trajectory", "f.csv"],
     ["f.csv", "line 2: the point", "from the base"]),
    ("gamma-negative-with-json", {}, ["--gamma", "-0.5", "--json"], ["gamma"]),
    ("record-into-another-runs-directory", {"old/pids.json": "{}", "old/run.mcap": "an earlier run's"},
     ["--record", "old/run.mcap"], ["--record: old holds another 'concord up' run (its pids.json)"]),
    ("gain-neither-a-number-nor-auto", {}, ["--gain", "abc"], ["--gain: neither a number nor auto: 'abc'"]),
    ("robot-file-read-as-toml", {"r.yaml": "segments: 5\n"}, ["--robot-file", "r.yaml"],
     ["robot r.yaml: not valid TOML (", "line 1"]),
    ("robot-file-json-broken", {"r.json": '{"segments": 5,'}, ["--robot-file", "r.json"],
     ["robot r.json: not valid JSON ("]),
    ("record-of-a-configuration-too-long-for-its-event",  # its config event would be refused by every reader
     {"r.toml": "segments = 60000\nlength = 1.2345678901234567\nlength_limits = [0.1234567890123456, 2.3456789]\n"},
     ["--robot-file", "r.toml", "--record", "x.mcap"],
     ["robot: the run's configuration takes", "config event", f"more than the {D.MAX_DETAIL}", "60000 arcs"]),
]


@pytest.mark.parametrize(("files", "argv", "words"), [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES])
def test_sim_refuses_bad_input_with_exit_2_and_one_line(here: Path, capsys: pytest.CaptureFixture[str], files: dict,
                                                        argv: list[str], words: list[str]) -> None:
    make_files(here, files)
    ran = run_main(["sim", *argv] if "--duration" in argv else ["sim", *argv, "--duration", "0.05"], capsys)
    line = one_error_line(ran, words)
    assert ran.err.strip() == line
    assert len(line) < 400, line  # a 5000-digit input is not echoed back whole
    assert ran.out.strip() == ""  # nothing ran
    assert wrote_nothing(here, files)  # nor wrote


# `concord up` cases that must stop before any process starts or any run directory is made
UP_BAD_CASES = [
    ("segments-zero", {}, ["--segments", "0"], ["--segments", "between 1 and 200"]),
    ("scenario-value-names-its-file", {"s.toml": "gain = nan\n"}, ["s.toml"], ["scenario s.toml: gain", "finite"]),
    ("scenario-value-among-keys", {"s.toml": "segments = 3\ngamma = -1.0\n"}, ["s.toml"],
     ["scenario s.toml: gamma"]),
    ("mode-unknown", {}, ["--mode", "warp"], ["--mode", "warp"]),
    ("rate-negative", {}, ["--rate", "-5"], ["rate"]),
    ("segments-beyond-one-process-each", {}, ["--segments", "500"], ["--segments", "between 1 and 200", "500"]),
    ("stale-nan-in-lockstep", {}, ["--stale", "nan"], ["--stale", "finite"]),  # one line: no note on the mode first
    ("fault-no-such-segment", {}, ["--fault", "kill:seg9@1s"], ["kill:seg9@1s", "segment 9"]),
    ("run-dir-is-a-file", {"afile": ""}, ["--run-dir", "afile"], ["--run-dir", "afile"]),
    ("record-under-a-file", {"afile": ""}, ["--record", "afile/run.mcap"], ["--record", "afile"]),
    ("rerun-save-to-a-directory", {"adir/keep": ""}, ["--rerun", "save:adir"], ["--rerun", "adir"]),
    ("centralized-controller", {"s.toml": 'controller = "centralized"\n'}, ["s.toml"], ["controller", "sim"]),
    ("scenario-name-absolute", {"s.toml": 'name = "/tmp/elsewhere"\n'}, ["s.toml"], ["name"]),
    ("asu-spacing-tiny", {}, ["--trajectory", "asu", "--spacing", "1e-300"], ["asu", "spacing"]),
    ("rerun-save-onto-the-recording", {}, ["--record", "rec.mcap", "--rerun", "save:./rec.mcap"],
     ["--rerun", "rec.mcap", "an MCAP recording", "*.rrd"]),
    ("rerun-save-onto-the-default-recording", {}, ["--run-dir", "r", "--rerun", "save:r/run.mcap"],
     ["--rerun", "r/run.mcap"]),
    ("record-named-as-rerun", {}, ["--record", "run.rrd"], ["--record", "run.rrd", "a Rerun recording", "*.mcap"]),
    ("record-named-as-neither", {}, ["--record", "run.txt"], ["--record", "run.txt", "*.mcap"]),
    ("run-dir-with-a-runs-files", {"r/bus.json": "{}", "r/robot.json": "{}"}, ["--run-dir", "r"],
     ["--run-dir", "holds a run", "(its bus.json and robot.json)"]),
    ("robot-a-description-file", {}, ["--robot", "robots/soft5.toml"], ["--robot", "robots/soft5.toml",
                                                                         "a robot description is --robot-file"]),
    ("rerun-save-named-as-neither", {}, ["--rerun", "save:view.txt"], ["--rerun", "view.txt", "*.rrd"]),
    ("rerun-save-trailing-slash", {}, ["--rerun", "save:newdir/"], ["--rerun", "directory"]),
    ("rerun-url-without-proxy", {}, ["--rerun", "rerun+http://127.0.0.1:9876"], ["--rerun", "ends in /proxy"]),
    ("rerun-save-misspelt", {}, ["--rerun", "sav:x.rrd"], ["--rerun", "sav: is none of its forms",
                                                          "did you mean save:x.rrd?", "./sav:x.rrd"]),
    ("rerun-save-misspelt-into-a-directory", {}, ["--rerun", "sav:my/y.rrd"], ["did you mean save:my/y.rrd?"]),
    ("rerun-url-nobody-answers", {}, ["--rerun", "rerun+http://127.0.0.1:1/proxy"],
     ["--rerun", "nothing answers at 127.0.0.1:1"]),
    ("run-dir-holds-an-earlier-run", {"old/pids.json": "{}", "old/run.mcap": "an earlier run"},
     ["--run-dir", "old"], ["--run-dir", "holds a run, earlier or still going"]),
    ("run-dir-holds-a-compose-run", {"old/plant_result.json": "{}", "old/waypoints.json": "[[0, 3]]"},
     ["--run-dir", "old"], ["--run-dir", "holds a run"]),
    ("run-dir-empty-path", {}, ["--run-dir", ""], ["--run-dir", "empty"]),
    ("secure-on-the-peer-topology", {}, ["--secure", "--topology", "peer"], ["--topology peer", "router"]),
    ("secure-beside-a-served-viewer", {}, ["--secure", "--rerun", "serve"], ["--rerun serve", "unauthenticated"]),
    ("unix-link-on-the-secure-bus", {}, ["--secure", "--link", "unix"], ["--link unix", "not with --secure"]),
    ("unix-link-on-the-router", {}, ["--topology", "router", "--link", "unix"], ["--link unix", "--topology router"]),
    ("unix-link-above-the-peer-limit", {}, ["--segments", "61", "--link", "unix"],
     ["--link unix", "the router topology, which 61 segments take (above 60; --topology peer to insist)"]),
    ("unknown-link", {}, ["--link", "pigeon"], ["--link", "pigeon"]),
    ("realtime-step-too-long", {}, ["--mode", "realtime", "--rate", "0.1"], ["dt = 10 s", "diverge"]),
    ("realtime-rate-beyond-a-bus-round", {}, ["--mode", "realtime", "--rate", "100000", "--duration", "1"],
     ["rate", "at most 1000 Hz", "100000"]),
    ("realtime-dt-that-would-be-ignored", {}, ["--mode", "realtime", "--rate", "100", "--time-scale", "2", "--dt",
                                               "0.01"], ["dt", "time_scale / rate = 0.02"]),
    ("scenario-fault-spec-names-the-file", {"s.toml": 'faults = ["explode:seg3@1s"]\n'}, ["s.toml"],
     ["scenario", "s.toml", "explode"]),
    ("realtime-rate-so-low-the-step-is-huge", {}, ["--mode", "realtime", "--rate", "1e-9"],
     ["rate", "1e-09 Hz", "at most 10 s"]),
    ("start-timeout-zero", {}, ["--start-timeout", "0"], ["--start-timeout", "> 0"]),
    ("start-timeout-huge", {}, ["--start-timeout", "1e300"], ["--start-timeout", f"<= {D.MAX_START_TIMEOUT:g}"]),
    ("cmd-timeout-huge", {}, ["--cmd-timeout", "1e300"], ["--cmd-timeout", f"<= {D.MAX_CMD_TIMEOUT:g}"]),
    ("cmd-timeout-just-beyond", {}, ["--cmd-timeout", "3600.5"], ["--cmd-timeout", "<= 3600", "3600.5"]),
    ("stale-huge", {}, ["--mode", "realtime", "--stale", "1e300"], ["--stale", f"<= {D.MAX_STALE:g}"]),
    ("record-and-no-record", {}, ["--record", "a.mcap", "--no-record"], ["--record and --no-record"]),
    ("record-into-another-runs-directory", {"old/pids.json": "{}", "old/run.mcap": "an earlier run's"},
     ["--record", "old/run.mcap"], ["--record: old holds another 'concord up' run (its pids.json)"]),
    ("scenario-a-runs-directory", {"old/pids.json": "{}", "old/run.mcap": ""}, ["old"],
     ["scenario old", "not a regular file", "a run's directory: concord report|replay|resim old"]),
    ("scenario-a-suite", {"suite/a.toml": "", "suite/b.toml": ""}, ["suite"],
     ["scenario suite", "a directory of scenarios: give one of them", "(concord faults suite)"]),
    ("scenario-a-directory-of-robots", {"robots/r.toml": 'segments = 5\nlength = 1.0\n'}, ["robots"],
     ["scenario robots", "a directory of robot descriptions", "--robot-file FILE"]),
    ("scenario-an-mcap", {"run.mcap": "\x89MCAP0\r\n not toml"}, ["run.mcap"],
     ["scenario run.mcap", "it is an MCAP recording, not a scenario: concord report|replay|resim run.mcap"]),
    ("run-dir-holds-a-sim-series", {"old/series.npz": "", "old/summary.json": "{}"}, ["--run-dir", "old"],
     ["--run-dir", "holds a run", "series.npz"]),
    ("creds-not-there", {}, ["--secure", "--creds", "cr_nope"], ["--creds", "cr_nope: no such directory",
                                                                 "concord creds --segments N --out cr_nope"]),
    ("description-too-long-for-the-config-event",  # two bytes in the file, six characters in the event's JSON
     {"s.toml": 'description = "' + "\u00e9" * (D.MAX_SCENARIO_BYTES // 2 - 40) + '"\n'}, ["s.toml"],
     ["description: the run's configuration takes", "config event", "give a shorter one"]),
]


@pytest.mark.parametrize(("files", "argv", "words"), [c[1:] for c in UP_BAD_CASES],
                         ids=[c[0] for c in UP_BAD_CASES])
def test_up_refuses_bad_input_before_anything_starts(here: Path, capsys: pytest.CaptureFixture[str], files: dict,
                                                     argv: list[str], words: list[str]) -> None:
    """A process started here would raise (the unit lane's guard): every refusal comes before any."""
    make_files(here, files)
    one_error_line(run_main(["up", *argv] if "--duration" in argv else ["up", *argv, "--duration", "0.05"], capsys),
                   words)
    assert not (here / "runs").exists()  # no run directory was made
    assert wrote_nothing(here, files)


@pytest.mark.parametrize(("argv", "target"), [(["--record", "rec.mcap"], "rec.mcap"),
                                              (["--run-dir", "r"], "r/run.mcap")],
                         ids=["the-given-recording", "the-default-recording-not-there-yet"])
def test_up_refuses_a_rerun_file_that_links_to_the_recording(here: Path, capsys: pytest.CaptureFixture[str],
                                                             argv: list[str], target: str) -> None:
    """A name that ends rightly can be a link to a file of the other kind (here the recording, there or not yet):
    what the link's target is named decides, and the link stays as it was, its target unmade."""
    if target == "rec.mcap":
        (here / "rec.mcap").write_bytes(b"an earlier recording")
    (here / "view.rrd").symlink_to(target)
    one_error_line(run_main(["up", *argv, "--rerun", "save:view.rrd", "--duration", "0.05"], capsys),
                   ["--rerun", "view.rrd is a link", "run.mcap" if target != "rec.mcap" else "rec.mcap",
                    "an MCAP recording", "*.rrd"])
    assert os.readlink(here / "view.rrd") == target and not (here / "runs").exists()
    assert sorted(p.name for p in here.iterdir()) == sorted({"view.rrd", Path(target).parts[0]} - {"r"})
    if target == "rec.mcap":
        assert (here / "rec.mcap").read_bytes() == b"an earlier recording"


def test_up_notes_a_robot_name_that_looks_meant_as_a_robot_description(here: Path) -> None:
    """``--robot`` names the bus's keys; the scenario's ``robot`` key is a robot description (the same word): a
    name with a description of that name in robots/, or the run's own description's name, gets a note; the default
    and any other name none."""
    from concord.config import make_config

    make_files(here, {"robots/soft5.toml": "segments = 5\n"})
    plain = make_config(None, {})
    (note,) = cli.robot_name_notes("soft5", plain)
    assert "--robot soft5 names the bus's keys (concord/soft5/...)" in note and "--robot-file robots/soft5.toml" in note
    described = replace(plain, robot="robots/tapered15.toml")
    (note,) = cli.robot_name_notes("tapered15", described)
    assert note.endswith("not the robot the run drives, which is robots/tapered15.toml")
    table = replace(plain, robot={"name": "pcc15", "segments": 15})
    (note,) = cli.robot_name_notes("pcc15", table)
    assert note.endswith("which is the scenario's [robot] table pcc15")
    for name, cfg in (("arm2", plain), ("arm2", described), ("arm2", table), (D.ROBOT, described)):
        assert cli.robot_name_notes(name, cfg) == [], name  # a bus of its own beside a description: as given


def test_writing_through_a_dangling_link_is_checked_and_leaves_the_link(here: Path) -> None:
    """The check writes where the writer would (the link's target, its directory made) and takes all of it back."""
    from concord.cli.outputs import writable_file

    (here / "x.mcap").symlink_to("sub/dir/target.mcap")
    assert writable_file("--record", "x.mcap", ".mcap") == Path("x.mcap")
    assert os.readlink(here / "x.mcap") == "sub/dir/target.mcap" and not (here / "sub").exists()
    assert [p.name for p in here.iterdir()] == ["x.mcap"]


@pytest.mark.parametrize("command", [["up"], ["faults", "suite.toml"], ["bench", "loop", "--quick"],
                                     ["bench", "realtime", "--quick"]])
@pytest.mark.parametrize(("var", "value"), [("CONCORD_QOS", "off"), ("CONCORD_LOWLATENCY", "yes"),
                                            ("CONCORD_SUBSCRIBE", "telepathy"), ("CONCORD_LOG", "bogus")])
def test_a_bus_switch_the_processes_would_refuse_is_refused_before_any_starts(
        here: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], command: list[str], var: str,
        value: str) -> None:
    """A launched process inherits the bus switches (concord/launch/launcher.py INHERITED_SETTINGS): a bad one is
    the command's bad input, one line and exit 2, not a plant that never listens (or, of the log level, processes
    that each say so only in their own log)."""
    monkeypatch.setenv(var, value)
    one_error_line(run_main(command, capsys), [f"{var}={value!r}"])
    assert not (here / "runs").exists()


@pytest.mark.parametrize("command", [["bench", "ab", "--quick", "--concord"], ["bench", "record", "--quick"]])
def test_a_log_level_that_is_none_is_refused_by_every_bench_that_starts_concords_processes(
        here: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], command: list[str]) -> None:
    """bench ab's concord runs and bench record's recorder log at the environment's CONCORD_LOG, as up's processes
    do: one that is no level is refused before any starts."""
    monkeypatch.setenv("CONCORD_LOG", "chatty")
    one_error_line(run_main(command, capsys), ["CONCORD_LOG='chatty'", "DEBUG"])


@pytest.mark.parametrize("command", [["up", "--segments", "0"], ["faults", "missing.toml"],
                                     ["bench", "loop", "--segments", "0"], ["bench", "realtime", "--segments", "0"]])
def test_bad_input_beside_the_lowlatency_switch_is_still_one_line(
        here: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], command: list[str]) -> None:
    """The warning of CONCORD_LOWLATENCY=1 comes once the input is checked, just before the processes start: a
    refusal is the one line it always is, and no process starts here."""
    monkeypatch.setenv("CONCORD_LOWLATENCY", "1")
    line = one_error_line(run_main(command, capsys), [])
    assert "LOWLATENCY" not in line
    assert not (here / "runs").exists()


@pytest.mark.parametrize(("value", "warned"), [("1", True), ("0", False)])
@pytest.mark.parametrize("command", [["up"], ["faults", "s.toml"], ["bench", "loop"], ["bench", "realtime"]])
def test_the_lowlatency_switch_is_warned_of_once_by_every_command_that_launches_concord(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], command: list[str], value: str,
        warned: bool) -> None:
    """Concord's processes can deadlock on zenoh's lowlatency transport (docs/bench_loop.md): each command that
    starts them has the warning to give (``_warn_of_switches``, called where it launches), one line on stderr,
    and on CONCORD_LOWLATENCY=0 none."""
    monkeypatch.setenv("CONCORD_LOWLATENCY", value)

    def launches(args: object) -> int:
        cli._warn_of_switches(args)  # type: ignore[arg-type]
        return 0

    monkeypatch.setitem(cli.COMMANDS, command[0], launches)
    ran = run_main(command, capsys)
    assert ran.code == 0
    lines = [ln for ln in ran.err.splitlines() if ln.strip()]
    if warned:
        assert len(lines) == 1 and lines[0].startswith("concord: warning: CONCORD_LOWLATENCY=1 is a benchmark switch")
        assert "deadlock" in lines[0] and "docs/bench_loop.md" in lines[0]
    else:
        assert lines == []


@pytest.mark.parametrize(("files", "argv", "words"), [
    ({"afile": ""}, ["suite.toml", "--run-root", "afile"], ["--run-root", "afile"]),
    ({}, ["suite.toml", "--run-root", ""], ["--run-root", "empty"]),
    ({"c.toml": 'controller = "centralized"\n[[faults]]\nspec = "kill:seg3@1s"\n'}, ["c.toml"],
     ["c.toml", "controller", "sim"]),
    ({"r.toml": 'mode = "realtime"\nintegrator = "rk4"\n[[faults]]\nspec = "kill:seg3@1s"\n'}, ["r.toml"],
     ["r.toml", "integrator", "euler"]),
    ({"s.toml": '[[faults]]\nspec = "kill:seg3@1s"\n', "root/s/pids.json": "{}"}, ["s.toml", "--run-root", "root"],
     ["--run-root", "earlier run"]),
    ({"up/pids.json": "{}", "up/run.mcap": ""}, ["suite.toml", "--run-root", "up"],
     ["--run-root", "up", "the directory of a run", "pids.json"]),
    ({"up/plant_result.json": "{}"}, ["--delay-margin", "--run-root", "up"], ["--run-root", "plant_result.json"]),
    ({}, ["suite.toml", "--steps", "2"], ["--steps", "only with --delay-margin"]),
    ({}, ["--delay-margin", "--steps", "-1"], ["--steps: must be between 0 and 12, got -1"]),
    ({}, ["--delay-margin", "suite.toml"], ["--delay-margin", "no suite"]),
    ({}, [], ["give a suite file or directory, or --delay-margin"]),
], ids=["run-root-a-file", "run-root-empty", "centralized", "realtime-rk4", "run-root-holds-a-run",
        "run-root-is-a-run", "margin-run-root-is-a-run", "steps-without-margin", "steps-negative", "margin-and-suite",
        "nothing-to-run"])
def test_faults_refuses_what_up_refuses(here: Path, capsys: pytest.CaptureFixture[str], files: dict,
                                        argv: list[str], words: list[str]) -> None:
    make_files(here, {"suite.toml": '[[faults]]\nspec = "kill:seg3@1s"\n', **files})
    one_error_line(run_main(["faults", *argv], capsys), words)
    assert not (here / "runs").exists()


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
def test_replay_resim_and_report_refuse_an_mcap_that_holds_no_concord_run(here: Path, capsys: pytest.CaptureFixture,
                                                                          messages: int) -> None:
    """Exit 2, one line, and an existing output left as it was (no stub, no partial file)."""
    mcap = _foreign_mcap(here / "other.mcap", messages)
    (here / "out.rrd").write_bytes(b"an earlier replay")
    one_error_line(run_main(["replay", "other.mcap", "--save", "out.rrd"], capsys), ["other.mcap", "not a concord run"])
    assert (here / "out.rrd").read_bytes() == b"an earlier replay"
    one_error_line(run_main(["replay", "other.mcap"], capsys), ["not a concord run"])  # would be other.rrd
    one_error_line(run_main(["resim", "other.mcap", "--check"], capsys), ["other.mcap", "not a concord run"])
    one_error_line(run_main(["report", "other.mcap", "--out", "figs"], capsys), ["other.mcap", "not a concord run"])
    assert mcap.stat().st_size > 0 and wrote_nothing(here, {"other.mcap": "", "out.rrd": ""})


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """The bytes of a small recorded in-process run (``concord sim --record``, the cores on the loopback)."""
    path = tmp_path_factory.mktemp("small") / "run.mcap"
    assert cli.main(["sim", "--segments", "3", "--duration", "0.2", "--record", str(path)]) in (0, 1)
    return path.read_bytes()


def test_a_viewer_to_spawn_needs_a_display_on_linux(here: Path, capsys: pytest.CaptureFixture,
                                                    monkeypatch: pytest.MonkeyPatch, small_run: bytes) -> None:
    """With no display, ``--rerun spawn`` and ``replay --spawn`` say so at once and point to serve and save
    (the viewer would fail some 10 s in, in lines of its own logs); with one, or off Linux, nothing is said."""
    from concord.cli.outputs import check_display

    check_display("--spawn", {"DISPLAY": ":0"}, "linux")
    check_display("--spawn", {"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    check_display("--spawn", {}, "darwin")
    with pytest.raises(ConfigError, match="no display"):
        check_display("--spawn", {"DISPLAY": ""}, "linux")
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    (here / "run.mcap").write_bytes(small_run)
    one_error_line(run_main(["up", "--rerun", "spawn"], capsys), ["spawn", "no display", "--rerun serve", "save:"])
    line = one_error_line(run_main(["replay", "run.mcap", "--spawn"], capsys), ["spawn", "no display", "--save"])
    assert "serve" not in line  # replay has no serve
    assert sorted(p.name for p in here.iterdir()) == ["run.mcap"]  # nothing ran, nothing written


def test_up_keeps_an_earlier_file_at_its_record_and_rerun_paths(here: Path, capsys: pytest.CaptureFixture,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """``up --record F --rerun save:G`` on files already there: each is renamed with its time before the run
    starts (the launcher, here one that starts nothing), and a note names where it went."""
    import concord.launch.launcher as launcher_module

    class StartedError(Exception):
        pass

    def no_launch(*_args: object, **_kwargs: object) -> None:
        raise StartedError

    monkeypatch.setattr(launcher_module, "Launcher", no_launch)
    (here / "old.mcap").write_bytes(b"an earlier recording")
    (here / "old.rrd").write_bytes(b"an earlier stream")
    with pytest.raises(StartedError):
        cli.main(["up", "--segments", "2", "--record", "old.mcap", "--rerun", "save:old.rrd", "--run-dir", "r"])
    err = capsys.readouterr().err
    for name, ext, data in (("old", ".mcap", b"an earlier recording"), ("old", ".rrd", b"an earlier stream")):
        (kept,) = here.glob(f"{name}.*{ext}")
        assert kept.read_bytes() == data and not (here / f"{name}{ext}").exists()
        assert f"{name}{ext} held an earlier file: kept as {kept.name}" in err, err


def test_up_records_the_fault_flags_in_the_runs_configuration(here: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--fault`` adds to the scenario's ``[[faults]]``: the configuration the launcher gets (and its config event
    records) has both, the scenario's first, so a recording says what the run ran."""
    import concord.launch.launcher as launcher_module

    class StartedError(Exception):
        pass

    got: list[Any] = []

    def no_launch(cfg: Any, *_args: object, **_kwargs: object) -> None:
        got.append(cfg)
        raise StartedError

    monkeypatch.setattr(launcher_module, "Launcher", no_launch)
    (here / "s.toml").write_text('segments = 4\nduration = 5.0\n[[faults]]\nspec = "kill:seg2@1s"\n')
    with pytest.raises(StartedError):
        cli.main(["up", "s.toml", "--fault", "stop:seg3@2s+1s", "--fault", "delay:seg1=50ms@1s+1s", "--run-dir", "r"])
    assert got[0].faults == ["kill:seg2@1s", "stop:seg3@2s+1s", "delay:seg1=50ms@1s+1s"]
    assert config_event_detail(got[0], robot="arm", cmd_timeout=1.0, stale=0.1, record=None, source="up")[
        "faults"] == got[0].faults


def test_replay_and_resim_of_a_sims_series_say_it_has_no_recording(here: Path, capsys: pytest.CaptureFixture) -> None:
    """``concord sim --out DIR`` keeps the series, not an MCAP: replay and resim say so, and what makes one."""
    make_files(here, {"series/series.npz": "", "series/summary.json": "{}"})
    for argv in (["replay", "series"], ["resim", "series", "--check"]):
        one_error_line(run_main(argv, capsys), ["series", "concord sim --out", "no recording", "concord report",
                                                "--record FILE"])
    assert sorted(p.name for p in (here / "series").iterdir()) == ["series.npz", "summary.json"]


@pytest.mark.parametrize(("name", "argv", "words"), [
    ("run.mcap", ["--save", "run.mcap"], ["--save", "run.mcap", "an MCAP recording", "*.rrd"]),
    ("run.rrd", ["--save", "./run.rrd"], ["--save", "being replayed"]),
    ("run.mcap", ["--save", "view.txt"], ["--save", "view.txt", "*.rrd"]),
    ("run.rrd", [], ["--save", "run.rrd", "being replayed", "name another file with --save"]),
    ("run.mcap", ["--save", "newdir/"], ["--save", "newdir/", "directory"]),
    ("run.mcap", ["--save", ""], ["--save", "empty"]),
    ("run.mcap", ["--connect", "rerun+http://127.0.0.1:1/proxy"], ["--connect", "nothing answers at 127.0.0.1:1"]),
    ("run.mcap", ["--connect", "http://x"], ["--connect", "http://x"]),
    ("run.mcap", ["--every", "0"], ["--every", ">= 1"]),
], ids=["save-named-as-the-input", "save-onto-input-relative", "save-named-as-neither", "default-onto-input",
        "save-trailing-slash",
        "save-empty", "connect-nobody-answers", "connect-not-a-rerun-url", "every-zero"])
def test_replay_refuses_an_output_it_cannot_or_must_not_write(here: Path, capsys: pytest.CaptureFixture,
                                                              small_run: bytes, name: str, argv: list[str],
                                                              words: list[str]) -> None:
    (here / name).write_bytes(small_run)
    one_error_line(run_main(["replay", name, *argv], capsys), words)
    assert (here / name).read_bytes() == small_run  # the recording is untouched
    assert wrote_nothing(here, {name: ""})


def test_resim_and_replay_take_a_run_directory_as_report_does(here: Path, capsys: pytest.CaptureFixture,
                                                              small_run: bytes) -> None:
    """``concord resim runs/X`` used to say "no such MCAP file" of a directory that holds one."""
    (here / "run1").mkdir()
    (here / "run1" / "run.mcap").write_bytes(small_run)
    (here / "empty_run").mkdir()
    checked = run_main(["resim", "run1", "--check", "--json"], capsys)
    assert checked.code == 0, checked.err
    report = last_json(checked)
    assert report["mcap"] == str(Path("run1") / "run.mcap")
    assert report["mismatches"] == 0 and report["commands_checked"] == 3 * 20  # 3 agents, 20 ticks of 0.01 s
    replayed = run_main(["replay", "run1"], capsys)
    assert replayed.code == 0 and (here / "run1" / "run.rrd").stat().st_size > 0, replayed.err
    for command in ("resim", "replay"):
        one_error_line(run_main([command, "empty_run"], capsys), ["empty_run", "no run.mcap"])


def test_a_second_replay_and_report_keep_the_first_ones_files(here: Path, capsys: pytest.CaptureFixture,
                                                             small_run: bytes) -> None:
    """Nothing is written over: an .rrd or a figure already there is renamed with its time (as ``sim --out`` and
    ``up`` keep an earlier run's files), and the note says where it went."""
    (here / "run1").mkdir()
    (here / "run1" / "run.mcap").write_bytes(small_run)
    (here / "live.rrd").write_bytes(b"a stream saved live")
    replayed = run_main(["replay", "run1", "--save", "live.rrd"], capsys)
    assert replayed.code == 0, replayed.err
    kept = list(here.glob("live.*.rrd"))
    assert len(kept) == 1 and kept[0].read_bytes() == b"a stream saved live"
    assert f"kept as {kept[0].name}" in replayed.err and (here / "live.rrd").stat().st_size > 100
    first = run_main(["report", "run1", "--out", "figs"], capsys)
    assert first.code == 0, first.err
    before = {p.name: p.read_bytes() for p in (here / "figs").iterdir()}
    assert {"error.png", "error.pdf", "tip.png"} <= set(before)
    second = run_main(["report", "run1", "--out", "figs"], capsys)
    assert second.code == 0, second.err
    after = sorted(p.name for p in (here / "figs").iterdir())
    assert len(after) == 2 * len(before)  # every figure twice: the new one and the earlier one, renamed
    stamps = set()
    for name, data in before.items():
        stem, suffix = name.rsplit(".", 1)
        earlier = list((here / "figs").glob(f"{stem}.*.{suffix}"))
        assert len(earlier) == 1 and earlier[0].read_bytes() == data, name
        stamps.add(earlier[0].name.split(".")[1])
    # the earlier set was one report: kept under one time (the newest of its files), said in one note
    newest = max(os.path.getmtime(here / "figs" / n) for n in after if n.count(".") == 2)
    assert stamps == {time.strftime("%Y%m%d-%H%M%S", time.localtime(newest))}
    notes = [ln for ln in second.err.splitlines() if "earlier" in ln]
    stamp = stamps.pop()
    shown = sorted(n for n in after if f".{stamp}." in n)
    assert len(notes) == 1 and notes[0].startswith(f"concord: note: figs held {len(before)} earlier files: each kept "
                                                   f"as NAME.{stamp}.EXT (")
    listed = notes[0].split("(", 1)[1].removesuffix(")").split(", ")
    assert listed[-1] == "..." and len(listed) == 4 and set(listed[:3]) <= set(shown)


def test_a_report_that_fails_midway_leaves_its_out_directory_as_it_was(
        here: Path, capsys: pytest.CaptureFixture, small_run: bytes, monkeypatch: pytest.MonkeyPatch) -> None:
    import recorder.figures

    (here / "run.mcap").write_bytes(small_run)
    (here / "figs").mkdir()
    (here / "figs" / "error.png").write_bytes(b"an earlier report's")

    def half_written(series: object, out: Path) -> list[Path]:
        (out / "error.png").write_bytes(b"half")
        raise ValueError("the drawing failed")

    monkeypatch.setattr(recorder.figures, "write_figures", half_written)
    one_error_line(run_main(["report", "run.mcap", "--out", "figs"], capsys), ["cannot make the report",
                                                                                "the drawing failed"])
    assert [p.name for p in (here / "figs").iterdir()] == ["error.png"]  # no partial directory left either
    assert (here / "figs" / "error.png").read_bytes() == b"an earlier report's"


def test_a_recording_beside_a_users_own_files_is_taken_and_one_linked_into_a_run_is_not(
        here: Path, capsys: pytest.CaptureFixture) -> None:
    """A run's directory is known by its marks (pids.json, plant_result.json), not by a waypoints.json or
    robot.json of the user's own; a link is judged by the directory it points into."""
    make_files(here, {"waypoints.json": "[[1, 1], [2, 2]]", "robot.json": '{"segments": 5}'})
    ran = run_main(["sim", "--trajectory", "waypoints.json", "--record", "x.mcap", "--duration", "0.05"], capsys)
    assert ran.code in (0, 1) and (here / "x.mcap").is_file(), ran.err
    make_files(here, {"old/pids.json": "{}"})
    (here / "link.mcap").symlink_to("old/run.mcap")
    one_error_line(run_main(["sim", "--record", "link.mcap", "--duration", "0.05"], capsys),
                   ["--record:", "old holds another 'concord up' run (its pids.json)"])
    assert not (here / "old" / "run.mcap").exists() and (here / "link.mcap").is_symlink()


def test_report_of_a_cut_recording_names_it_once(here: Path, capsys: pytest.CaptureFixture) -> None:
    """The reader's reason begins with the file, which the report's line names already: once, then the reason."""
    (here / "tiny.mcap").write_bytes(b"\x89MCAP0\r\n")  # the magic alone: no tip survived
    line = one_error_line(run_main(["report", "tiny.mcap", "--out", "figs"], capsys),
                          ["tiny.mcap: cannot make the report: truncated file"])
    assert line.count("tiny.mcap") == 1, line
    assert not (here / "figs").exists()


def test_report_names_its_out_flag_and_a_run_dir_without_a_run(here: Path, capsys: pytest.CaptureFixture,
                                                               small_run: bytes) -> None:
    (here / "run.mcap").write_bytes(small_run)
    (here / "afile").write_text("")
    (here / "empty_run").mkdir()
    one_error_line(run_main(["report", "run.mcap", "--out", "afile"], capsys), ["--out", "afile", "not a directory"])
    one_error_line(run_main(["report", "empty_run", "--out", "figs"], capsys),
                   ["empty_run", "neither series.npz", "nor run.mcap"])
    np.savez(here / "other.npz", something=np.arange(3))
    one_error_line(run_main(["report", "other.npz", "--out", "figs"], capsys), ["other.npz", "not a series.npz"])
    assert not (here / "figs").exists()


def test_a_directory_of_runs_is_named_with_the_runs_it_holds(here: Path, capsys: pytest.CaptureFixture,
                                                              small_run: bytes) -> None:
    """A fault suite's --run-root holds a run directory per scenario: report, replay and resim name them."""
    for name in ("b_kill", "a_stop"):
        (here / "suite" / name).mkdir(parents=True)
        (here / "suite" / name / "run.mcap").write_bytes(small_run)
    (here / "suite" / "notes").mkdir()  # no run in it: not named
    one_error_line(run_main(["report", "suite", "--out", "figs"], capsys),
                   ["suite: holds neither", "it holds 2 run directories (a_stop, b_kill): give one"])
    for argv in (["replay", "suite", "--save", "x.rrd"], ["resim", "suite", "--check"]):
        one_error_line(run_main(argv, capsys),
                       ["suite: a directory with no run.mcap in it; it holds 2 run directories (a_stop, b_kill)"])
    (here / "suite" / "b_kill" / "run.mcap").unlink()
    one_error_line(run_main(["replay", "suite", "--save", "x.rrd"], capsys),
                   ["it holds the run directory a_stop: give that"])
    assert not (here / "figs").exists() and not (here / "x.rrd").exists()
    (here / "unrecorded").mkdir()
    (here / "unrecorded" / "pids.json").write_text("{}")  # a run of up --no-record
    for argv in (["replay", "unrecorded", "--save", "x.rrd"], ["resim", "unrecorded", "--check"]):
        one_error_line(run_main(argv, capsys), ["unrecorded: a run's directory with no run.mcap in it",
                                                "--no-record keeps none", "--record FILE keeps it there"])


def test_sim_says_it_injects_no_faults(here: Path, capsys: pytest.CaptureFixture) -> None:
    (here / "s.toml").write_text('duration = 0.05\n[[faults]]\nspec = "kill:seg3@0.02s"\n')
    ran = run_main(["sim", "s.toml", "--json"], capsys)
    assert ran.code in (0, 1), ran.err
    assert "sim injects no faults (1 in the scenario)" in ran.err
    assert last_json(ran)["ticks"] == 5
    (here / "late.toml").write_text('duration = 0.05\n[[faults]]\nspec = "kill:seg3@1s"\n')  # as up would
    one_error_line(run_main(["sim", "late.toml"], capsys), ["kill:seg3@1s", "the run ends at 0.05 s"])


# ----------------------------------------------------------------------------- good input, with the theory's numbers

WAYPOINTS = [[-1.5, 3.5], [-1.0, 3.7], [-0.6, 3.3]]
RK4_RUN = ["--duration", "20", "--dt", "0.02", "--integrator", "rk4", "--json"]


def assert_reached_and_decayed_since(summary: dict, waypoints: list[list[float]]) -> None:
    """Every waypoint reached, and the last one's error decayed as ``|E| = |E_a| e^{-K t}`` (eq. 24, RK4) since its
    arrival tick a: ``|E_a|`` is below gamma and above gamma e^{-K dt} (the tick before was not below it)."""
    assert summary["converged"] is True
    assert summary["waypoints"] == summary["waypoints_reached"] == len(waypoints)
    dt, ticks, arrival = summary["dt"], summary["ticks"], summary["arrival_ticks"][-1]
    hi = GAMMA * math.exp(-GAIN * dt * (ticks - arrival)) * (1 + RK4_REL)
    lo = GAMMA * math.exp(-GAIN * dt * (ticks - arrival + 1)) * (1 - RK4_REL)
    assert lo <= summary["final_error"] <= hi, (lo, summary["final_error"], hi)
    # the tip is the sum of the global chords: the summary's chords and its error agree to round-off
    tip = np.sum(summary["final_p_global"], axis=0)
    last = np.array([*waypoints[-1], 0.0][:3])
    assert abs(np.linalg.norm(tip - last) - summary["final_error"]) < 1e-12


def test_valid_csv_waypoints_run_and_converge(here: Path, capsys: pytest.CaptureFixture) -> None:
    text = "# a comment\nx,y\n" + "\n".join(f"{x},{y}" for x, y in WAYPOINTS) + "\n"
    (here / "wp.csv").write_text(text)
    ran = run_main(["sim", "--trajectory", "wp.csv", *RK4_RUN], capsys)
    assert ran.code == 0, ran.err
    assert_reached_and_decayed_since(last_json(ran), WAYPOINTS)


def test_valid_json_waypoints_run_and_converge(here: Path, capsys: pytest.CaptureFixture) -> None:
    wps3 = [[x, y, 0.1 * k] for k, (x, y) in enumerate(WAYPOINTS)]
    (here / "wp.json").write_text(json.dumps({"waypoints": wps3}))
    ran = run_main(["sim", "--trajectory", "wp.json", *RK4_RUN], capsys)
    assert ran.code == 0, ran.err
    assert_reached_and_decayed_since(last_json(ran), wps3)


def test_flag_overrides_scenario_key(here: Path, capsys: pytest.CaptureFixture) -> None:
    scen = str(SCENARIOS / "paper_regulation_k0.764.toml")
    flags = ["--duration", "0.5", "--integrator", "rk4", "--json"]
    base = last_json(run_main(["sim", scen, *flags], capsys))
    over = last_json(run_main(["sim", scen, *flags, "--gain", "1.5", "--segments", "4"], capsys))
    assert base["gain"] == 0.764 and base["segments"] == 5
    assert over["gain"] == 1.5 and over["segments"] == 4
    assert len(over["final_lengths"]) == 4
    assert base["ticks"] == over["ticks"] == 50  # the scenario's dt (0.01) still applies
    for s in (base, over):  # |E| = |E0| e^{-K t}, each with its own gain
        assert s["final_error"] == pytest.approx(s["initial_error"] * math.exp(-s["gain"] * 0.5), rel=RK4_REL)


def test_json_summary_carries_the_contract(here: Path, capsys: pytest.CaptureFixture) -> None:
    ran = run_main(["sim", "--segments", "3", "--target", "1.0", "2.0", "--duration", "15", "--dt", "0.02",
                    "--integrator", "rk4", "--json"], capsys)
    assert ran.code == 0, ran.err
    s = last_json(ran)
    missing = [k for k in CONTRACT if k not in s]
    assert not missing, missing
    assert s["segments"] == 3 and s["gain"] == 0.764 and s["dt"] == 0.02
    assert s["ticks"] == 750 and s["sim_time"] == pytest.approx(15.0, rel=1e-12)
    assert s["converged"] is True and s["waypoints"] == 1 and s["waypoints_reached"] == 1
    assert s["initial_length"] == 3.0
    assert len(s["final_lengths"]) == 3
    assert len(s["final_p_global"]) == 3 and all(len(r) == 3 for r in s["final_p_global"])
    assert s["mcap"] is None
    assert s["final_error"] == pytest.approx(s["initial_error"] * math.exp(-GAIN * 15.0), rel=RK4_REL)
    assert isinstance(s["rmse"], float) and s["rmse_pct_length"] == pytest.approx(100 * s["rmse"] / 3.0)


def test_a_realtime_scenario_steps_time_scale_over_rate_in_sim_as_in_up(here: Path, capsys) -> None:
    """The realtime step is one period of simulated time; sim used the default dt and ran twice the ticks."""
    (here / "rt.toml").write_text('mode = "realtime"\nrate = 50.0\nduration = 4.0\n')
    s = last_json(run_main(["sim", "rt.toml", "--json"], capsys))
    assert s["dt"] == 0.02 and s["ticks"] == 200


def test_a_duration_that_is_no_whole_number_of_steps_is_noted(here: Path, capsys: pytest.CaptureFixture) -> None:
    """``--duration 0.006`` ran one tick of 0.01 s without a word."""
    ran = run_main(["sim", "--duration", "0.006", "--json"], capsys)
    assert ran.code in (0, 1), ran.err
    assert "concord: note: duration 0.006 s is 0.6 steps of 0.01 s; the run takes 1 (0.01 s)" in ran.err
    assert last_json(ran)["ticks"] == 1
    whole = run_main(["sim", "--duration", "0.3", "--json"], capsys)  # 0.3 / 0.01 is 29.999...: no note
    assert "note: duration" not in whole.err, whole.err


def test_a_realtime_scenario_is_checked_at_its_own_step(here: Path, capsys: pytest.CaptureFixture) -> None:
    """K = 300 is unstable at the default dt = 0.01 s but not at a 1 kHz realtime step (0.001 s): the
    check used to run first at the dt the realtime run never takes."""
    (here / "s.toml").write_text('mode = "realtime"\nrate = 1000\ngain = 300\n')
    ran = run_main(["sim", "s.toml", "--duration", "0.05", "--json"], capsys)
    assert ran.code in (0, 1), ran.err
    assert last_json(ran)["dt"] == 0.001


@pytest.mark.parametrize("command", ["sim", "up"])
def test_a_scenario_key_of_the_other_timing_mode_is_noted_like_its_flag(tmp_path: Path, capsys, command: str) -> None:
    """``rate = 50`` in a lockstep scenario was dropped without a word (the flag got a note)."""
    s_toml = tmp_path / "s.toml"
    s_toml.write_text('mode = "lockstep"\nrate = 50\ntime_scale = 2\n')
    lines = []
    for argv in ([command, str(s_toml)], [command, str(s_toml), "--rate", "60"] if command == "up" else None):
        if argv is not None:
            args = cli.build_parser().parse_args(argv)
            cli.config_from_args(args)
            lines += args.config_notes
    assert lines[0] == f"rate ({s_toml}), time_scale ({s_toml}) only apply in realtime mode; this run is lockstep"
    if command == "up":  # a flag that overrides the key is named as the flag
        assert lines[1] == f"--rate, time_scale ({s_toml}) only apply in realtime mode; this run is lockstep"


def test_up_notes_flags_that_its_timing_mode_does_not_use(capsys: pytest.CaptureFixture) -> None:
    """--rate in lockstep, or --cmd-timeout in realtime, used to be dropped without a word."""

    def note(argv: list[str], mode: str) -> list[str]:
        return cli.settings_of_the_other_mode(cli.build_parser().parse_args(["up", *argv]), mode)

    assert note(["--rate", "50", "--time-scale", "2"], "lockstep") == [
        "--rate, --time-scale only apply in realtime mode; this run is lockstep"]
    assert note(["--cmd-timeout", "3"], "realtime") == [
        "--cmd-timeout only applies in lockstep mode; this run is realtime"]
    assert note(["--cmd-timeout", "3", "--segments", "3"], "lockstep") == []


def test_a_stop_signal_before_the_launcher_takes_over_is_an_orderly_exit(monkeypatch, capsys) -> None:
    """Ctrl-C while the CLI imported printed a traceback, and SIGTERM ended it silently: concord.cli.entry turns
    both into EarlyStop, and an interrupted ``up --json`` still ends with its ``ended_early`` line."""
    from concord.cli.entry import EarlyStop, _raise_early_stop

    with pytest.raises(EarlyStop) as raised:
        _raise_early_stop(signal.SIGTERM, None)
    assert raised.value.signum == signal.SIGTERM and isinstance(raised.value, KeyboardInterrupt)

    def stopped(_args: object) -> int:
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
    design = " ".join((ROOT / "docs" / "design.md").read_text().split())
    assert f"`PEER_MAX_SEGMENTS` ({PEER_MAX_SEGMENTS}) segments `concord up` runs them so, above it a router" in design


# ----------------------------------------------------------------------------- the human summary of a distributed run


def test_human_summary_of_a_distributed_run_names_timing_status_faults_and_files() -> None:
    summary = {"mode": "realtime", "achieved_rate_hz": 99.94, "rate_hz": 100.0, "deadline_misses": 3,
               "status": "cut_short", "run_dir": "runs/r", "mcap": "runs/r/run.mcap",
               "faults": [{"spec": "kill:seg3@5s", "phase": "start", "sim_time": 5.004},
                          {"spec": "stop:seg2@1s+2s", "phase": "end", "sim_time": 3.0}]}
    assert cli._run_lines(summary) == [
        "realtime 99.9 Hz of 100 Hz, 3 deadline misses",
        "status cut_short",
        "faults kill:seg3@5s (sim 5.00 s)",
        "run runs/r  recorded runs/r/run.mcap",
    ]
    assert cli._run_lines({"mode": "lockstep", "status": "ok", "faults": [], "mcap": None}) == []
    assert cli._run_lines({**summary, "stale_rounds": 32, "faults": [], "status": "ok", "mcap": None})[0] == \
        "realtime 99.9 Hz of 100 Hz, 3 deadline misses, 32 ticks with a segment held still (stale)"
    late = {**summary, "worst_miss_ms": 7.25, "misses_noted": 3, "misses_in_gc": 0, "misses_in_wake": 3,
            "misses_in_work": 0, "status": "ok", "faults": [], "mcap": None}
    assert cli._run_lines(late)[0] == ("realtime 99.9 Hz of 100 Hz, 3 deadline misses (the worst 7.25 ms late; 3 after"
                                       " a wait that ended late, 0 in a garbage collection, 0 in the plant's own work)")
    assert cli._run_lines({"secure": {"creds": "runs/r/creds", "tls": True}}) == [
        "secure bus: router with passwords and access control, TLS (credentials in runs/r/creds)"]
    assert cli._run_lines({"topology": "router"}) == [
        "bus: router topology (a router process, every other process its client)"]
    other = next(link for link in D.LINKS if link != D.LINK)  # the default link goes without saying
    assert cli._run_lines({"topology": "peer", "link": D.LINK}) == []
    assert cli._run_lines({"topology": "peer", "link": other}) == [f"bus: peers over {cli.LINK_NAMES[other]} "
                                                                   f"(--link {other})"]
    assert set(cli.LINK_NAMES) == set(D.LINKS)


def test_the_summary_says_which_scheduling_the_plant_held() -> None:
    assert cli._run_lines({"rt_priority": 10, "plant_fifo_threads": [11, 11]}) == [
        "the plant on SCHED_FIFO at priority 10 (11 of 11 threads)"]
    assert cli._run_lines({"rt_priority": 10, "plant_fifo_threads": [None, None]}) == [
        "the plant on SCHED_FIFO at priority 10 (its threads' count unknown: no closing figures)"]
    assert cli._run_lines({"rt_priority": 0, "status": "ok"}) == []


def test_an_rt_priority_the_os_refuses_is_one_line_before_anything_starts(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The probe meets the OS's refusal (here a stand-in that refuses every thread): concord up and the realtime
    benchmark say so on one line, exit 2, and make no run directory."""
    def refuse(*_args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    run_dir = tmp_path / "run"
    says = ["--rt-priority 9: the OS refused SCHED_FIFO at priority 9 (Operation not permitted)", "CAP_SYS_NICE"]
    one_error_line(run_main(["up", "--mode", "realtime", "--rt-priority", "9", "--run-dir", str(run_dir)], capsys),
                   says)
    one_error_line(run_main(["bench", "realtime", "--rt-priority", "0", "9"], capsys), says)
    assert not run_dir.exists()


def test_a_lockstep_summary_says_when_rounds_held_a_silent_segment() -> None:
    lines = cli._run_lines({"mode": "lockstep", "ticks": 300, "stale_rounds": 199, "cmd_timeout": 0.003})
    assert any(ln.startswith("199 of 300 ticks held a silent segment still") and "differs from 'concord sim'" in ln
               and ln.endswith("raise --cmd-timeout") for ln in lines), lines
    faulted = cli._run_lines({"mode": "lockstep", "ticks": 300, "stale_rounds": 199, "cmd_timeout": 1.0,
                              "faults": [{"spec": "stop:seg2@1s+2sw", "phase": "start", "sim_time": 1.0}]})
    held = [ln for ln in faulted if "held a silent segment" in ln]
    assert held and "raise --cmd-timeout" not in held[0], faulted  # a freeze someone asked for: no advice
    assert held[0].endswith("as its faults make them") and "differs from 'concord sim'" not in held[0], held
    killed = cli._run_lines({"mode": "lockstep", "ticks": 300, "stale_rounds": 5, "cmd_timeout": 1.0,
                             "faults": [{"spec": "kill:seg2@1s", "action": "kill", "phase": "start", "sim_time": 1.0},
                                        {"spec": "term:seg4@2s", "action": "term", "phase": "start", "sim_time": 2.0}]})
    (slow,) = [ln for ln in killed if "held a silent segment" in ln]  # a killed segment is left out, not held:
    assert slow.endswith("raise --cmd-timeout"), slow  # these holds are the machine's
    assert not any("held" in ln for ln in cli._run_lines({"mode": "lockstep", "ticks": 300, "stale_rounds": 0}))


def test_a_summary_names_what_the_run_started_without() -> None:
    lines = cli._run_lines({"mode": "lockstep", "ticks": 5, "stale_rounds": 0, "start_missing": [2],
                            "start_without_leader": True, "start_timeout": 60.0})
    assert "started without segments [2] and the leader: not up within --start-timeout 60 s" in lines, lines


def test_the_json_summary_has_null_for_a_number_that_is_not_finite() -> None:
    summary = {"e": float("nan"), "l": [1.0, float("inf")], "a": np.array([-np.inf, 2.0]), "n": 3}
    assert json.loads(strict_json(summary)) == {"e": None, "l": [1.0, None], "a": [None, 2.0], "n": 3}


def test_the_suite_table_names_a_fault_that_did_not_happen_and_the_run_status() -> None:
    from concord.faults.suite import format_suite

    row = {"scenario": "late", "faults": "stop:seg3@7s+5sw", "detection_ms": None, "converged": True,
           "reconverge_s": None, "final_error": 1e-3, "max_error_after_fault": None, "lost_ticks": 0,
           "status": "ok", "not_fired": ["stop:seg3@7s+5sw (end): the run ended first"]}
    lines = format_suite({"runs": [row, {**row, "scenario": "cut", "not_fired": [], "status": "cut_short",
                                         "max_error_after_fault": 4.8}]}).splitlines()
    assert lines[1].split()[-4:] == ["1.00e-03", "-", "0", "ok"]
    assert lines[2] == "  late: fault stop:seg3@7s+5sw (end): the run ended first did not happen"
    assert lines[3].split()[-3:] == ["4.800", "0", "cut_short"]
    assert lines[-2].startswith("detect ms: from the first fault to a death or stale event of its own target")
    bridged = format_suite({"runs": [{**row, "faults": "kill:seg4@3s", "repair": "bridge", "not_fired": []},
                                     {**row, "faults": "kill:seg4@3s", "repair": D.REPAIR, "not_fired": []}]})
    assert [ln.split()[1:4] for ln in bridged.splitlines()[1:3]] == [["kill:seg4@3s,", "repair", "bridge"],
                                                                      ["kill:seg4@3s", "-", "yes"]]
    assert lines[-1].startswith("every run's command timeout is")


@pytest.mark.parametrize("faults", ["kill:seg4@3s", "kill:seg4@3s,stop:seg2@4s+1sw,delay:seg3@5s+2sw:20ms"])
@pytest.mark.parametrize("repair", ["bridge", D.REPAIR])
def test_the_suite_tables_fault_column_keeps_the_repair_of_a_long_list(faults: str, repair: str) -> None:
    from concord.faults.suite import fault_cell

    cell = fault_cell(faults, repair)
    assert len(cell) <= 34
    assert cell.endswith(", repair bridge") == (repair == "bridge")
    listed = cell.removesuffix(", repair bridge")
    assert listed == faults if len(faults) + len(cell) - len(listed) <= 34 else (
        listed.endswith("...") and faults.startswith(listed[:-3]))
    from concord.faults.suite import format_suite

    row = {"scenario": "s", "faults": faults, "repair": repair, "detection_ms": 1.0, "converged": True,
           "reconverge_s": 1.0, "final_error": 1e-3, "max_error_after_fault": 0.1, "lost_ticks": 0, "status": "ok"}
    failed = {"scenario": "f", "faults": faults, "repair": repair, "status": "failed (exit 3)"}
    table = format_suite({"runs": [row, failed]}).splitlines()
    assert [ln[27:27 + 34].rstrip() for ln in table[1:3]] == [cell, cell]  # the table's column is the cell


def test_detection_is_of_the_faulted_process_within_the_fault() -> None:
    """A walk saw "detect 10680 ms" for a 50 ms delay nothing detects: the first stale event of any
    segment, long after the fault, had been taken for its detection."""
    from concord.faults.suite import DETECTION_SLACK_NS, first_detection_ms

    ms = 1_000_000

    def fault(kind: str, spec: str, target: str, segment: int) -> SimpleNamespace:
        return SimpleNamespace(kind=kind, segment=segment, detail=json.dumps({"spec": spec, "target": target}))

    def ev(kind: str, segment: int) -> SimpleNamespace:
        return SimpleNamespace(kind=kind, segment=segment, detail="")

    delay = [(1000 * ms, fault("fault", "delay:seg3@1s+2s=50ms", "seg3", 3)),
             (3000 * ms, fault("fault_end", "delay:seg3@1s+2s=50ms", "seg3", 3)),
             (2000 * ms, ev("stale", 1)),  # another segment, under load
             (3000 * ms + DETECTION_SLACK_NS + 1, ev("stale", 3))]  # after it ended
    assert first_detection_ms(delay) is None
    delay.append((2500 * ms, ev("stale", 3)))
    assert first_detection_ms(delay) == 1500.0
    kill = [(5000 * ms, fault("fault", "kill:seg4@5s", "seg4", 4)), (4000 * ms, ev("death", 4)),
            (5040 * ms, ev("death", 4))]  # a kill has no end
    assert first_detection_ms(kill) == 40.0
    leader = [(1000 * ms, fault("fault", "kill:leader@1s", "leader", 0)), (1100 * ms, ev("death", 2)),
              (1900 * ms, ev("leader_lost", 0))]
    assert first_detection_ms(leader) == 900.0
    # a frozen leader keeps its token: the live end's stale, waiting for the term, is its detection; another
    # segment's stale is not
    frozen = [(1000 * ms, fault("fault", "stop:leader@1s+3sw", "leader", 0)),
              (4000 * ms, fault("fault_end", "stop:leader@1s+3sw", "leader", 0)), (1500 * ms, ev("stale", 4))]
    assert first_detection_ms(frozen) is None
    frozen.append((2100 * ms, SimpleNamespace(kind="stale", segment=5, detail=json.dumps({"waits_for_term": True}))))
    assert first_detection_ms(frozen) == 1100.0
    assert first_detection_ms([(0, ev("stale", 1))]) is None  # no fault at all


def test_the_delay_margin_lines_name_the_bracket_the_model_and_tau_star() -> None:
    from concord.faults.suite import format_delay_margin

    row = {"sim_delay_s": 0.1, "converged": True, "envelope_ratio": 0.3, "final_error": 1e-4}
    result = {"runs": [row, {**row, "sim_delay_s": 0.6, "converged": False, "envelope_ratio": 4.0}],
              "bracket_sim_s": [0.3375, 0.35], "theory_tau_star_s": 0.4342,
              "model": {"sim_s": 0.34, "ticks": 17, "radius_below": 0.99950, "radius_at": 1.00085}}
    lines = format_delay_margin(result)
    assert lines[0].startswith("delay 0.1000 s (sim)  converges") and "DIVERGES" in lines[1]
    assert lines[2] == "measured margin (sim): between 0.3375 and 0.3500 s"
    assert lines[3].startswith("characteristic equation: 0.3400 s (first unstable at 17 ticks")
    assert lines[4] == "theory tau* = pi / (2 lambda_max) = 0.4342 s (every term delayed alike)"
    assert format_delay_margin({**result, "bracket_sim_s": None})[2].startswith("measured margin (sim): none")
    assert len(lines) == 5 and format_delay_margin({**result, "run_root": "/tmp/concord-delay-x"})[5] == \
        "the runs: /tmp/concord-delay-x"  # where the runs' directories are, when there are any


# ----------------------------------------------------------------------------- the processes' flags, in process


def _process_main(module: str) -> Callable[[list[str]], int | None]:
    import importlib

    return importlib.import_module(f"{module}.process").main


@pytest.mark.parametrize(("module", "env", "words"), [
    ("tip_leader", {"CONCORD_TARGET": "foo"}, ["CONCORD_TARGET", "foo"]),
    ("tip_leader", {"CONCORD_GAIN": "abc"}, ["--gain", "abc"]),
    ("plant", {"CONCORD_DURATION": "x"}, ["--duration", "'x'"]),
    ("plant", {"CONCORD_MODE": "fast"}, ["--mode", "fast"]),
    ("plant", {"CONCORD_SEGMENTS": "5.5"}, ["--segments", "5.5"]),
    ("segment_agent", {"CONCORD_MODE": "fast", "SEGMENT_INDEX": "1"}, ["--mode", "fast"]),
    ("recorder", {}, ["--out"]),
    ("plant", {"CONCORD_RESULT": "/nonexistent/result.json"}, ["--result", "/nonexistent/result.json"]),
    ("plant", {"CONCORD_REPAIR": "brdge"}, ["CONCORD_REPAIR", "brdge"]),
    ("plant", {"CONCORD_LISTEN": "tcp/127.0.0.1:notaport"}, ["CONCORD_LISTEN", "port must be a number"]),
    ("plant", {"CONCORD_CONNECT": "tcp/127.0.0.1:99999"}, ["CONCORD_CONNECT", "99999", "0 to 65535"]),
    ("tip_leader", {"CONCORD_CONNECT": "tcp/127.0.0.1"}, ["CONCORD_CONNECT", "port"]),
    ("segment_agent", {"SEGMENT_INDEX": "4294967296"}, ["--index", "4294967296"]),
    ("tip_leader", {"CONCORD_GAIN": "-1"}, ["CONCORD_GAIN='-1'", "--gain", "> 0"]),
    ("plant", {"CONCORD_DT": "nan"}, ["CONCORD_DT='nan'", "--dt", "must be a finite number"]),
    ("plant", {"CONCORD_SEGMENTS": "0"}, ["CONCORD_SEGMENTS='0'", "--segments"]),
    ("plant", {"CONCORD_INTEGRATOR": "rk5"}, ["CONCORD_INTEGRATOR='rk5'", "--integrator", "rk4"]),
    ("segment_agent", {"SEGMENT_INDEX": "0"}, ["SEGMENT_INDEX='0'", "--index"]),
    ("segment_agent", {"SEGMENT_INDEX": "1", "CONCORD_CLAIM_TIMEOUT": "-1"}, ["CONCORD_CLAIM_TIMEOUT='-1'"]),
    ("recorder", {"CONCORD_ROBOT": "a/b"}, ["CONCORD_ROBOT='a/b'", "--robot"]),
    ("plant", {"CONCORD_CONNECT": "garbage"}, ["CONCORD_CONNECT", "garbage"]),
    ("segment_agent", {"SEGMENT_INDEX": "1", "CONCORD_QOS": "2"}, ["CONCORD_QOS='2'", "use 1 or 0"]),
    ("plant", {"CONCORD_CLAIM_HOLD": "1e300"}, ["CONCORD_CLAIM_HOLD='1e300'", "--claim-hold", "<= 3600"]),
    ("plant", {"CONCORD_START_TIMEOUT": "1e300"}, ["CONCORD_START_TIMEOUT='1e300'", "--start-timeout", "<= 86400"]),
    ("plant", {"CONCORD_CMD_TIMEOUT": "1e300"}, ["--cmd-timeout", "<= 3600"]),
    ("plant", {"CONCORD_STALE": "1e300"}, ["CONCORD_STALE='1e300'", "--stale", "<= 3600"]),
])
def test_a_process_with_a_bad_setting_in_its_environment_exits_2_in_one_line(
        here: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, module: str, env: dict,
        words: list[str]) -> None:
    """As compose starts them: settings come from the environment, and a bad one is bad input, not a traceback
    (and refused before the process opens its bus: the unit lane would refuse that)."""
    for var, value in env.items():
        monkeypatch.setenv(var, value)
    one_error_line(run_main([], capsys, _process_main(module)), words)


@pytest.mark.parametrize(("argv", "words"), [
    (["--out", "x.mcap", "--expect-timeout", "nan"], ["--expect-timeout", "nan"]),
    (["--out", "x.mcap", "--expect-timeout", "-1"], ["--expect-timeout", "between 0 and 86400"]),
    (["--out", "x.mcap", "--expect-segments", "-1"], ["--expect-segments", "-1"]),
    (["--out", "x.mcap", "--expect-segments", "100001"], ["--expect-segments", "between 0 and 100000"]),
    (["--out", "x.rrd"], ["--out", "x.rrd", "*.mcap"]),
    (["--out", "x.mcap", "--rerun", "save:x.mcap"], ["--rerun", "x.mcap", "*.rrd"]),
    (["--rerun", "save:x.txt"], ["--rerun", "x.txt", "*.rrd"]),
    (["--rerun", "save:"], ["--rerun", "save:PATH needs a path"]),
    (["--out", "x.mcap/"], ["--out", "x.mcap/", "is a directory"]),
])
def test_the_recorder_refuses_a_bad_wait_for_its_peers_or_a_misnamed_file(here: Path, capsys: pytest.CaptureFixture,
                                                                         argv: list[str], words: list[str]) -> None:
    """How long and for whom the recorder waits before its token: a NaN or negative wait, or a count of agents
    no run has, is bad input (one line, exit 2), as is a file named as another kind; and no file is written."""
    one_error_line(run_main(argv, capsys, _process_main("recorder")), words)
    assert not any(here.iterdir())


def test_a_flag_on_the_command_line_is_named_even_when_its_variable_is_set(here: Path, monkeypatch, capsys) -> None:
    """The command line wins over the environment, and so does its name in the error."""
    monkeypatch.setenv("CONCORD_DT", "abc")
    line = one_error_line(run_main(["--dt=0"], capsys, _process_main("plant")), ["--dt", "> 0"])
    assert "CONCORD_DT" not in line


@pytest.mark.parametrize("argv", [
    ["--role", "agent", "--endpoint", "tcp/127.0.0.1:1", "--segments", "0"],
    ["--role", "agent", "--endpoint", "tcp/127.0.0.1:1", "--segments", "3", "--index", "4"],
    ["--role", "plant", "--endpoint", "tcp/127.0.0.1:1", "--segments", "3", "--ticks", "0"],
])
def test_the_bare_loops_processes_refuse_bad_arguments(argv: list[str], capsys: pytest.CaptureFixture) -> None:
    import concord.bench.bare as bench_bare

    ran = run_main(argv, capsys, bench_bare.main)
    assert ran.code == EXIT_BAD_INPUT and ran.err.count("\n") == 1, ran.err


@pytest.mark.parametrize(("argv", "says"), [
    (["loop", "--ticks", "0"], "--ticks must be >= 1, got 0"),
    (["loop", "--ticks", "10000000000000000000000"], "--ticks: at most 100000000, got 1"),
    (["loop", "--segments", "5", "15", "5"], "--segments: 5 given twice"),
    (["ab", "--variants", "default", "zenoh", "zenoh"], "--variants: zenoh given twice"),
    (["loop", "--segments", "5", "0"], "--segments: must be between 1 and 200 for a distributed run (one process "
                                       "each), got 0"),
    (["loop", "--segments", "201"], "--segments: must be between 1 and 200 for a distributed run (one process each), "
                                    "got 201"),
    (["ab", "--repeats", "0"], "--repeats must be >= 1, got 0"),
    (["loop", "--mode", "realtime"], "--mode realtime: bench loop measures the lockstep loop's speed"),
    (["realtime", "--threads", "--duration", "0.5"], "--threads: needs a --duration of at least 4 s, got 0.5"),
    (["realtime", "--segments", "-5"], "--segments: must be between 1 and 200 for a distributed run (one process "
                                       "each), got -5"),
])
def test_bench_loop_refuses_sizes_it_cannot_run(argv: list[str], says: str, capsys: pytest.CaptureFixture) -> None:
    """The line names the flag given wrong, and no other."""
    ran = run_main(["bench", *argv], capsys)
    one_error_line(ran, [says])
    flags = {"--ticks", "--repeats", "--segments"} - {says.split()[0].rstrip(":")}
    assert not any(flag in ran.err for flag in flags), ran.err


@pytest.mark.parametrize(("argv", "says"), [
    (["realtime", "--rate", "0"], "--rate must be in (0, 1000] Hz"),
    (["realtime", "--rate", "1500"], "--rate must be in (0, 1000] Hz"),
    (["realtime", "--duration", "nan"], "--duration must be a number of s"),
    (["realtime", "--duration", "-1"], "--duration must be a number of s"),
    (["ab", "--variants", "default", "warp"], "--variants: unknown variant 'warp'"),
    (["realtime", "--rt-priority", "0", "100"], "--rt-priority: must be between 0 and 99, got 100"),
    (["realtime", "--rt-priority", "-1"], "--rt-priority: must be between 0 and 99, got -1"),
    (["loop", "--ceiling", "--rt-priority", "5", "6"], "--rt-priority: loop takes one priority"),
    (["loop", "--rt-priority", "5"], "--rt-priority: bench loop's lockstep runs have no realtime plant; it takes a "
     "priority only for its realtime ceilings (--ceiling)"),
    (["ab", "--rt-priority", "5"], "--rt-priority: bench ab runs no realtime plant"),
    (["sim", "--rt-priority", "5"], "--rt-priority: bench sim runs no realtime plant"),
    (["realtime", "--rt-priority", "0", "7", "0"], "--rt-priority: give each priority once"),
    (["loop", "--bare"], "--bare: only bench realtime takes it, not bench loop (bench loop always runs the bare loop,"),
    (["ab", "--bare"], "--bare: only bench realtime takes it, not bench ab"),
    (["sim", "--bare"], "--bare: only bench realtime takes it, not bench sim"),
    (["loop", "--threads"], "--threads: only bench realtime takes it, not bench loop"),
    (["record", "--threads"], "--threads: only bench realtime takes it, not bench record"),
    (["wake", "--threads"], "--threads: only bench realtime takes it, not bench wake"),
    (["wake", "--segments", "5"], "--segments: bench wake runs no loop"),
    (["wake", "--ticks", "5"], "--ticks: bench wake runs no loop"),
    (["wake", "--variants", "default"], "--variants: bench wake runs no loop"),
    (["wake", "--concord"], "--concord: bench wake runs no loop"),
    (["wake", "--ceiling"], "--ceiling: bench wake runs no loop"),
    (["wake", "--mode", "realtime"], "--mode: bench wake runs no loop"),
    (["wake", "--rate", "1", "--duration", "0.5"], "--duration 0.5 s holds no period of 1 s"),
    (["wake", "--rate", "1e-300", "--duration", "1"], "--duration 1 s holds no period"),
    (["wake", "--rate", "0"], "--rate must be in (0, 1000] Hz"),
    (["wake", "--duration", "-1"], "--duration must be a number of s"),
    (["wake", "--repeats", "0"], "--repeats must be >= 1"),
    (["wake", "--rt-priority", "100"], "--rt-priority: must be between 0 and 99, got 100"),
    (["wake", "--beside", "none", "none"], "--beside: give each once"),
    (["realtime", "--beside", "idle"], "--beside: only bench wake takes it, not bench realtime"),
    (["sim", "--segments", "3"], "--segments: only bench loop, ab and realtime take it, not bench sim"),
    (["record", "--ticks", "5"], "--ticks: only bench loop and ab take it, not bench record"),
    (["loop", "--variants", "zenoh"], "--variants: only bench ab takes it, not bench loop"),
    (["realtime", "--ticks", "5"], "--ticks: only bench loop and ab take it, not bench realtime"),
    (["ab", "--rate", "100"], "--rate: only bench realtime and wake take it, not bench ab"),
    (["ab", "--mode", "realtime"], "--mode: only bench loop takes it, not bench ab"),
    (["sim", "--repeats", "2"], "--repeats: only bench loop, ab, realtime and wake take it, not bench sim"),
    (["loop", "--duration", "5"], "--duration: bench loop takes it for its realtime ceilings (--ceiling)"),
])
def test_bench_distributed_refuses_bad_flags_before_any_run(argv: list[str], says: str,
                                                            capsys: pytest.CaptureFixture) -> None:
    one_error_line(run_main(["bench", *argv], capsys), [says])


def test_a_broken_limit_reads_apart_from_its_bound(capsys: pytest.CaptureFixture[str]) -> None:
    """K = 0.53 is just above the largest gain the soft robot's length limits allow (``concord gains``): its
    chord of 1.5005 cm broke the 1.5-cm limit, and the line must not read ``1.5 (limit 1.5)``."""
    root = Path(__file__).resolve().parents[3]
    code = cli.main(["sim", str(root / "scenarios/paper_regulation_k0.764.toml"), "--robot-file",
                 str(root / "robots/soft5.toml"), "--gain", "0.53", "--json"])
    out = capsys.readouterr().out.splitlines()
    first = json.loads(out[-1])["first_violation"]
    assert code in (0, 1) and first is not None and first["value"] > first["bound"]
    line = next(line for line in out if line.startswith("past the robot's limits"))
    shown, limit = line.rsplit(" (limit ", 1)
    assert float(shown.rsplit(" ", 1)[1]) > float(limit.rstrip(")")) == first["bound"]


def test_a_suite_scenario_without_faults_is_noted(here: Path, capsys: pytest.CaptureFixture[str],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    import concord.faults.suite as suite

    monkeypatch.setattr(suite, "run_suite", lambda *_a: {"runs": []})  # no processes: the note comes before them
    (here / "plain.toml").write_text("segments = 3\n")
    (here / "killed.toml").write_text('segments = 3\n[[faults]]\nspec = "kill:seg2@1s"\n')
    ran = run_main(["faults", str(here)], capsys)
    assert "concord: note: plain.toml: no [[faults]]; runs without a fault" in ran.err, ran.err
    assert "killed.toml" not in ran.err


def test_a_suite_with_no_fault_to_inject_is_refused_before_any_run(here: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """One scenario without [[faults]], or a directory of them: exit 2 and one line that names concord up, before a
    run directory is made (it had run them all, minutes, to a table of no fault)."""
    (here / "plain.toml").write_text("segments = 3\n")
    ran = run_main(["faults", "plain.toml"], capsys)
    assert ran.code == EXIT_BAD_INPUT and len(ran.err.strip().splitlines()) == 1, ran.err
    assert "plain.toml has no [[faults]]: nothing to inject; concord up plain.toml runs it as it is" in ran.err
    (here / "suite").mkdir()
    (here / "suite" / "a.toml").write_text("segments = 3\n")
    (here / "suite" / "b.toml").write_text("segments = 4\n")
    ran = run_main(["faults", "suite"], capsys)
    assert ran.code == EXIT_BAD_INPUT and "no scenario of suite has [[faults]]" in ran.err, ran.err
    assert sorted(p.name for p in here.iterdir()) == ["plain.toml", "suite"]  # no runs/ made


def test_a_suite_directory_may_hold_the_robot_description_its_scenarios_name(
        here: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """A robot description among a suite's *.toml is not run as a scenario (it was refused, the whole suite
    with it): the scenario naming it, a neighbour file, drives it, and a note says it was left out."""
    import concord.faults.suite as suite

    ran_with: list = []
    monkeypatch.setattr(suite, "run_suite", lambda _path, _root, runs: ran_with.extend(runs) or {"runs": []})
    robots = Path(__file__).resolve().parents[3] / "robots"
    (here / "arm.toml").write_text((robots / "soft5.toml").read_text())
    (here / "killed.toml").write_text('robot = "arm.toml"\n[[faults]]\nspec = "kill:seg2@1s"\n')
    ran = run_main(["faults", str(here)], capsys)
    assert [file.name for file, _cfg in ran_with] == ["killed.toml"]
    assert ran_with[0][1].robot_name == "soft5" and ran_with[0][1].length_limits == [[0.5, 1.5]] * 5
    assert "concord: note: arm.toml: a robot description, not a scenario: not run" in ran.err, ran.err
    (here / "killed.toml").unlink()
    one_error_line(run_main(["faults", str(here)], capsys), ["no .toml scenario", "only robot descriptions: arm.toml"])


def test_waypoint_files_in_every_form_the_design_names(here: Path) -> None:
    """docs/design.md's waypoint files: a CSV with a header (and a spreadsheet's byte-order mark), a JSON list of
    lists or of {x, y} objects, bare or as {"waypoints": ...}: each the same points."""
    from tip_leader.trajectory_file import load_waypoints

    want = [[-1.0, 3.0, 0.0], [-1.5, 3.5, 0.0], [-2.0, 3.0, 0.0]]
    files = {
        "plain.csv": "x,y\n-1,3\n-1.5,3.5\n-2,3\n",
        "bom.csv": "\ufeffx,y\n-1,3\n-1.5,3.5\n-2,3\n",
        "lists.json": "[[-1, 3], [-1.5, 3.5], [-2, 3]]",
        "mixed.json": '{"waypoints": [[-1, 3], [-1.5, 3.5], {"x": -2, "y": 3}]}',
        "objects.json": '[{"x": -1, "y": 3, "z": 0}, {"x": -1.5, "y": 3.5, "z": 0}, {"x": -2, "y": 3, "z": 0}]',
    }
    for name, text in files.items():
        (here / name).write_text(text, encoding="utf-8")
        got = load_waypoints(here / name).tolist()
        assert got == want, (name, got)


def test_the_next_commands_run_concord_as_this_one_was(tmp_path: Path) -> None:
    """After the README's install the venv is not activated: the next commands name .venv/bin/concord, as typed;
    ``concord`` when that is the one on the PATH; ``python -m concord`` as run."""
    venv = tmp_path / ".venv" / "bin"
    venv.mkdir(parents=True)
    (venv / "concord").write_text("")
    assert cli.command_as_run(".venv/bin/concord", lambda _name: None) == ".venv/bin/concord"
    assert cli.command_as_run(str(venv / "concord"), lambda _name: str(venv / "concord")) == "concord"
    assert cli.command_as_run(str(venv / "concord"), lambda _name: "/usr/bin/concord") == str(venv / "concord")
    assert cli.command_as_run("/x/concord/__main__.py", lambda _name: None) == f"{sys.executable} -m concord"


def test_version_is_the_projects(capsys: pytest.CaptureFixture[str]) -> None:
    import tomllib

    root = Path(__file__).resolve().parents[3]
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    ran = run_main(["--version"], capsys)
    assert (ran.code, ran.out.strip()) == (0, f"concord {project['version']}")


def test_settings_the_plant_makes_nothing_of_are_noted() -> None:
    assert cli.plant_notes("kinematic", {}) == [] and cli.plant_notes("pcc", {"realise": "late", "gain": 0.5}) == []
    (realise,) = cli.plant_notes("kinematic", {"realise": "late", "shape": "free"})
    assert realise.startswith("--realise only applies on the PCC plant")
    (shape,) = cli.plant_notes("pcc", {"shape": "free", "shape_gain": 2.0, "gain": "auto"})
    assert shape.startswith("--shape and --shape-gain: ") and "no null-space turn" in shape
    assert cli.plant_notes("kinematic", {"shape_gain": 5.0}, shape="free") == [
        "--shape-gain only applies with --shape continuous; this run's shapes are free"]
    assert cli.plant_notes("kinematic", {"shape_gain": 5.0}, shape="continuous") == []


def test_settings_a_robot_description_or_the_waypoints_make_nothing_of_are_noted(
        capsys: pytest.CaptureFixture[str]) -> None:
    """A walk: --segment-length beside a robot description of its own lengths, and --spacing with no built-in
    trajectory to densify, changed nothing and said nothing.  Each is a note now; with a built-in trajectory, or
    no description, none."""
    root = Path(__file__).resolve().parents[3]
    taper = ["--robot-file", str(root / "robots/tapered15.toml")]
    ran = run_main(["sim", *taper, "--segment-length", "2", "--spacing", "0.5", "--duration", "0.02",
                    "--target", "8", "8"], capsys)  # every chord at 0.75 cm at its end: inside every limit
    notes = [ln for ln in ran.err.splitlines() if ln.startswith("concord: note:")]
    assert notes == ["concord: note: --segment-length: the robot description sets each arc's start length "
                     "(0.6 to 1.4 cm)",
                     "concord: note: --spacing: only a built-in trajectory (asu) is densified; this run's waypoints "
                     "are taken as given"], ran.err
    quiet = run_main(["sim", "--segment-length", "2", "--trajectory", "asu", "--spacing", "0.5", "--duration",
                      "0.02"], capsys)
    assert "note:" not in quiet.err, quiet.err


def test_gains_and_gain_auto_on_the_pcc_plant_are_refused_for_they_bound_chords(
        here: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The bound keeps the paper's plant's chords inside their length limits; a PCC robot's limits bound its arcs
    (longer than their chords, and shorter chords when bent), which its stops hold: the bound is neither needed nor
    enough there, and said "no gain" where the default gain converged.  Refused, in one line, naming concord domain."""
    soft = str(ROOT / "robots" / "soft5.toml")
    (here / "s.toml").write_text('gain = "auto"\nduration = 0.05\n')
    for argv in (["gains", "--plant", "pcc", "--robot-file", soft],
                 ["sim", "--plant", "pcc", "--gain", "auto", "--robot-file", soft, "--duration", "0.05"],
                 ["sim", "s.toml", "--plant", "pcc", "--robot-file", soft]):
        one_error_line(run_main(argv, capsys), ["gain", "a PCC robot's limits bound its arcs", "concord domain"])


def test_a_pcc_run_held_at_its_stops_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    """The soft robot at the paper's gain on the PCC plant: its arcs reach their length stops and are held there,
    which is why the tip need not converge; the summary names the stops, as the JSON counts them."""
    root = Path(__file__).resolve().parents[3]
    code = cli.main(["sim", "--plant", "pcc", "--robot-file", str(root / "robots/soft5.toml"), "--duration", "3",
                     "--json"])
    out = capsys.readouterr().out.splitlines()
    summary = json.loads(out[-1])
    stop = summary["first_stop"]
    assert code in (0, 1) and summary["stops_held"] > 0 and stop is not None
    line = next(line for line in out if line.startswith("held at its stops"))
    assert line.startswith(f"held at its stops {summary['stops_held']} segment-tick(s); first at tick {stop['tick']}: "
                           f"segment {stop['segment']} {stop['limit']} asked ")


@pytest.mark.parametrize(("value", "bound", "shown"), [
    (1.50050, 1.5, ("1.5005", "1.5")), (2.25, 1.5, ("2.25", "1.5")), (1.5, 1.5, ("1.5", "1.5")),
    (1.5000000000000002, 1.5, ("1.5000000000000002", "1.5")), (-0.123456789, -0.1234567, ("-0.1234568", "-0.1234567")),
])
def test_apart_gives_the_fewest_digits_that_tell_two_numbers_apart(value: float, bound: float,
                                                                   shown: tuple[str, str]) -> None:
    assert apart(value, bound) == shown


def test_a_scenario_with_no_name_names_its_runs_for_its_file(tmp_path: Path) -> None:
    """A scenario's run directories are ``runs/<name>-...``: with no ``name``, its file's name, not ``default``;
    a file whose name is no run name (a space in it) leaves the default, and a ``name`` given wins."""
    from concord.config import load_scenario, make_config
    from concord.launch.run_dir import default_run_dir

    for file, text, name in (("arm_test.toml", "segments = 3\n", "arm_test"),
                             ("my arm.toml", "segments = 3\n", "default"),
                             ("arm_test2.toml", 'name = "given"\nsegments = 3\n', "given")):
        (tmp_path / file).write_text(text)
        cfg = make_config(load_scenario(tmp_path / file)[0], {})
        assert cfg.name == name
        assert default_run_dir(cfg).name.startswith(f"{name}-")


def test_a_run_with_no_scenario_names_its_runs_for_its_robot_description() -> None:
    """No scenario: ``runs/<robot file's name>-...`` with a robot description, ``default-...`` without one; a
    scenario's name wins over the robot's."""
    from concord.config import make_config
    from concord.launch.run_dir import default_run_dir

    soft = str(ROOT / "robots" / "soft5.toml")
    assert default_run_dir(make_config(None, {"robot": soft})).name.startswith("soft5-")
    assert default_run_dir(make_config(None, {})).name.startswith("default-")
    assert default_run_dir(make_config({"name": "mine"}, {"robot": soft})).name.startswith("mine-")


def test_serve_takes_the_web_port_and_the_data_port_and_says_how_to_reach_both() -> None:
    """``--rerun serve[:WEB[:GRPC]]``: the page's port and the port it reads the run from, free ones when not
    given; the line printed beside the URL tunnels both from another machine."""
    import socket

    from concord.cli.outputs import check_rerun_target, serve_ports, tunnel_line

    with socket.socket() as a, socket.socket() as b:
        a.bind(("0.0.0.0", 0))
        b.bind(("0.0.0.0", 0))
        web, grpc = a.getsockname()[1], b.getsockname()[1]
    assert serve_ports("--rerun", "serve") == (None, None)
    assert serve_ports("--rerun", f"serve:{web}") == (web, None)
    assert serve_ports("--rerun", f"serve:{web}:{grpc}") == (web, grpc)
    assert check_rerun_target(f"serve:{web}:{grpc}") is None
    for bad, says in ((f"serve:{web}:{web}", "two different ports"), ("serve:1:2:3", "serve:WEB[:GRPC]"),
                      ("serve:80:x", "serve:WEB[:GRPC]"), ("serve:0", "ports 1-65535")):
        with pytest.raises(ConfigError, match=re.escape(says)):
            serve_ports("--rerun", bad)
    with socket.socket() as taken:
        taken.bind(("0.0.0.0", 0))
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=f"port {port} is taken"):
            serve_ports("--rerun", f"serve:{web}:{port}")
    line = tunnel_line(8080, 9877, "robot-lab")
    assert "ssh -L 8080:127.0.0.1:8080 -L 9877:127.0.0.1:9877 robot-lab" in line and "--rerun serve:8080:9877" in line


def test_sim_out_refuses_a_directory_that_holds_a_concord_up_run(here: Path, capsys: pytest.CaptureFixture) -> None:
    """Its series.npz would stand beside the run's run.mcap, and the report of that directory be the sim's."""
    files = {"run1/pids.json": "{}", "run1/run.mcap": "a run's recording"}
    make_files(here, files)
    one_error_line(run_main(["sim", "--duration", "0.05", "--out", "run1"], capsys),
                   ["--out", "run1", "holds a 'concord up' run"])
    assert sorted(p.name for p in (here / "run1").iterdir()) == ["pids.json", "run.mcap"]


def test_report_says_which_file_it_read_and_of_two_the_newer(here: Path, capsys: pytest.CaptureFixture,
                                                             small_run: bytes) -> None:
    (here / "run1").mkdir()
    (here / "run1" / "run.mcap").write_bytes(small_run)
    ran = run_main(["report", "run1", "--out", "figs"], capsys)
    assert ran.code == 0, ran.err
    assert f"concord: report of {Path('run1') / 'run.mcap'}\n" in ran.err
    named = run_main(["report", "run1/run.mcap", "--out", "figs"], capsys)  # the file named is the one read
    assert named.code == 0 and "report of" not in named.err, named.err
    assert run_main(["sim", "--segments", "3", "--duration", "0.2", "--out", "sim1"], capsys).code in (0, 1)
    ran = run_main(["report", "sim1", "--out", "figs"], capsys)
    assert ran.code == 0 and f"concord: report of {Path('sim1') / 'series.npz'}\n" in ran.err, ran.err
    os.replace(here / "sim1" / "series.npz", here / "run1" / "series.npz")
    mcap, series = here / "run1" / "run.mcap", here / "run1" / "series.npz"
    for newer, other in ((mcap, series), (series, mcap)):
        os.utime(other, (1e9, 1e9))
        os.utime(newer, (2e9, 2e9))
        ran = run_main(["report", "run1", "--out", "figs"], capsys)
        assert ran.code == 0, ran.err
        said = [ln for ln in ran.err.splitlines() if ln.startswith("concord: report of")]
        assert said == [f"concord: report of {Path('run1') / newer.name}: run1 holds both series.npz and run.mcap, "
                        f"and this is the newer (give {Path('run1') / other.name} for the other)"], ran.err


# ----------------------------------------------------------------------------- a new user's walk (config.py)


def test_a_scenarios_missing_trajectory_names_the_scenario_and_where_it_looked(here: Path,
                                                                                capsys: pytest.CaptureFixture) -> None:
    """A relative trajectory is read beside the scenario, else from the current directory: both are named."""
    make_files(here, {"sub/s.toml": 'trajectory = "nosuch.csv"\n', "here.toml": 'trajectory = "nosuch.csv"\n'})
    line = one_error_line(run_main(["sim", "sub/s.toml", "--duration", "0.05"], capsys), [
        f"scenario {Path('sub/s.toml')}: trajectory nosuch.csv: no such file beside the scenario "
        f"({here / 'sub' / 'nosuch.csv'}) nor in the current directory ({here / 'nosuch.csv'})"])
    assert "cannot read" not in line
    one_error_line(run_main(["sim", "here.toml", "--duration", "0.05"], capsys), [
        f"scenario here.toml: trajectory nosuch.csv: no such file in the scenario's directory, which is the "
        f"current one ({here / 'nosuch.csv'})"])
    make_files(here, {"nosuch.csv": "x,y\n-1,3\n"})  # from the current directory, when it is not beside
    assert run_main(["sim", "sub/s.toml", "--duration", "0.05"], capsys).code in (0, 1)


def test_gain_auto_in_a_scenario_is_the_flags(here: Path, capsys: pytest.CaptureFixture) -> None:
    """``gain = "auto"`` was refused ("expected float, got str") though ``--gain auto`` works."""
    robot = str(ROOT / "robots" / "soft5.toml")  # length limits [0.5, 1.5]
    make_files(here, {"s.toml": f'gain = "auto"\nrobot = "{robot}"\nduration = 0.05\n',
                      "upper.toml": f'gain = "Auto"\nrobot = "{robot}"\nduration = 0.05\n'})
    flag = last_json(run_main(["sim", "--gain", "auto", "--robot-file", robot, "--duration", "0.05", "--json"],
                              capsys))["gain"]
    assert flag != GAIN and flag > 0
    for name in ("s.toml", "upper.toml"):
        ran = run_main(["sim", name, "--json"], capsys)
        assert last_json(ran)["gain"] == flag, ran.err
    make_files(here, {"fast.toml": 'gain = "fast"\n', "nolimits.toml": 'gain = "auto"\n'})
    one_error_line(run_main(["sim", "fast.toml"], capsys), ['scenario fast.toml: gain: expected float or "auto"'])
    one_error_line(run_main(["sim", "nolimits.toml"], capsys), ["scenario nolimits.toml: gain", "length limits"])


def test_an_unknown_scenario_key_lists_the_known_ones(here: Path, capsys: pytest.CaptureFixture) -> None:
    make_files(here, {"s.toml": "segmets = 5\n"})
    line = one_error_line(run_main(["sim", "s.toml"], capsys), [
        "scenario s.toml: unknown key 'segmets' (did you mean 'segments'? known: name, description, segments,",
        "gain", "trajectory", "faults", "robot", "realise)"])
    assert "lengths" not in line and "clamped_base" not in line  # a robot description's, not a scenario's


def test_a_process_setting_in_a_scenario_names_its_flag(here: Path, capsys: pytest.CaptureFixture) -> None:
    """Every run parameter that is no scenario key (the command timeout, the staleness limit, ...) is a flag: of
    ``concord up``, which a scenario that sets it is told (and that flag is in ``concord up --help``), or of the
    plant process alone; not the list of keys."""
    from concord.config import SCENARIO_KEYS

    flags_only = [p for name, p in D.RUN_PARAMS.items() if name not in SCENARIO_KEYS]
    assert {p.name for p in flags_only} >= {"cmd_timeout", "stale", "start_timeout", "rt_priority"}
    up_help = run_main(["up", "--help"], capsys).out
    for param in flags_only:
        make_files(here, {"s.toml": f"{param.name} = 1\n"})
        line = one_error_line(run_main(["sim", "s.toml"], capsys), [
            f"scenario s.toml: {param.name} is no scenario key", param.flag])
        assert "known:" not in line
        if param.name in D.PLANT_ONLY_PARAMS:
            assert "python -m plant" in line and param.flag not in up_help, line
        else:
            assert f"a flag of concord up ({param.flag})" in line and param.flag in up_help, line


def test_the_centralized_baseline_notes_that_it_runs_free(here: Path, capsys: pytest.CaptureFixture) -> None:
    """It has no null-space term: a continuous shape, given or the default, is noted and the summary says free."""
    for argv, named in ((["--controller", "centralized"], f"shape {D.SHAPE} (the default)"),
                        (["--controller", "centralized", "--shape", "continuous", "--shape-gain", "2"],
                         "--shape and --shape-gain")):
        ran = run_main(["sim", *argv, "--duration", "0.05", "--json"], capsys)
        assert ran.code in (0, 1), ran.err
        assert f"concord: note: {named}: the centralized baseline has no shape continuity; the run is free" in ran.err
        assert last_json(ran)["shape"] == "free" and "shape free: " in ran.out
    ran = run_main(["sim", "--controller", "centralized", "--shape", "free", "--duration", "0.05"], capsys)
    assert ran.code in (0, 1) and "centralized" not in ran.err, ran.err
    consensus = run_main(["sim", "--duration", "0.05", "--json"], capsys)  # the law's own shape term: no note
    assert "note" not in consensus.err and last_json(consensus)["shape"] == D.SHAPE


def test_a_scenario_setting_the_plant_makes_nothing_of_is_named_by_its_file(here: Path,
                                                                           capsys: pytest.CaptureFixture) -> None:
    (here / "s.toml").write_text('shape = "free"\nduration = 0.05\n')
    soft = str(ROOT / "robots" / "soft5.toml")
    ran = run_main(["sim", "s.toml", "--plant", "pcc", "--robot-file", soft], capsys)
    assert ran.code in (0, 1), ran.err
    assert 'concord: note: shape = "free" (s.toml): a PCC robot\'s arcs are joined tangentially' in ran.err
    assert "--shape" not in ran.err  # not given on the command line
    flagged = run_main(["sim", "s.toml", "--plant", "pcc", "--robot-file", soft, "--shape", "free"], capsys)
    assert "concord: note: --shape: a PCC robot's arcs" in flagged.err, flagged.err


def test_gains_and_gain_auto_say_the_bound_does_not_cover_bends(here: Path, capsys: pytest.CaptureFixture) -> None:
    from plant.robot_file import load

    soft = ROOT / "robots" / "soft5.toml"
    bend = load(soft).bend_limit
    assert bend is not None
    says = f"keeps the chords' lengths in, not the bends: the run may still break bend_limit {bend:g} rad"
    ran = run_main(["gains", "--robot-file", str(soft)], capsys)
    assert ran.code == 0 and f"concord: note: this gain bound {says}" in ran.err, ran.err
    assert run_main(["sim", "--gain", "auto", "--robot-file", str(soft), "--duration", "0.05"],
                    capsys).err.count(f"concord: note: --gain auto {says}") == 1
    (here / "r.toml").write_text("segments = 5\nlength = 1.0\nlength_limits = [0.5, 1.5]\n")  # no bend_limit
    assert "bend" not in run_main(["gains", "--robot-file", "r.toml"], capsys).err
    bound = last_json(run_main(["gains", "--robot-file", "r.toml", "--json"], capsys))["gain_bound"]
    for gain in ("5", "199", "auto", f"{bound / 2!r}"):  # a gain sim would take (K dt = 1.99 at dt 0.01) is set
        given = run_main(["gains", "--robot-file", "r.toml", "--gain", gain, "--json"], capsys)  # beside the bound
        assert given.code == 0 and given.err == "", given.err
        if gain == "auto":  # the gain auto takes is the line before
            assert "run_gain" not in last_json(given) and "the gain given" not in given.out
        else:
            assert last_json(given)["run_gain"] == float(gain)
            where = "above the bound" if float(gain) > bound else "within the bound"
            assert f"the gain given, K = {float(gain):.6g} 1/s, is {where}" in given.out, given.out
    for gain in ("-1", "0", "nan", "inf", "1e9", "200", "1000"):  # one sim refuses (K dt >= 2 from 200 on), gains
        # refuses with sim's line
        refused = run_main(["gains", "--robot-file", "r.toml", "--gain", gain], capsys)
        sims = run_main(["sim", "--robot-file", "r.toml", "--gain", gain, "--duration", "0.05"], capsys)
        assert refused.code == sims.code == 2 and refused.out == ""
        assert refused.err.splitlines() == sims.err.splitlines() and len(refused.err.splitlines()) == 1, refused.err
        assert refused.err.startswith(("concord: error: gain: must be ", "concord: error: gain and dt: ")), refused.err
    assert cli.gain_bound_note("kinematic", None, "x") is None


def _help(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    ran = run_main([*argv, "--help"], capsys)
    assert ran.code == 0, ran.err
    return " ".join(ran.out.split())  # argparse wraps its lines


def _flag_helps(command: str) -> dict[str, str]:
    """Each flag of ``concord COMMAND`` and its help text, as the parser holds them."""
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    return {flag: action.help or "" for action in sub._actions for flag in action.option_strings}


@pytest.mark.parametrize("command", ["sim", "up"])
def test_the_help_of_sim_and_up_gives_every_run_parameters_default(command: str,
                                                                   capsys: pytest.CaptureFixture) -> None:
    text, helps = _help([command], capsys), _flag_helps(command)
    names = ["segments", "segment_length", "init_bend", "gain", "gamma", "dt", "duration", "spacing", "integrator",
             "shape", "shape_gain", *(["mode", "rate", "time_scale"] if command == "up" else [])]
    for name in names:
        flag, value = D.RUN_PARAMS[name].flag, D.RUN_PARAMS[name].default
        shown = f"{value:g}" if isinstance(value, float) else str(value)
        assert f"(default {shown})" in helps[flag], (flag, helps[flag])
        assert f"(default {shown})" in text
    assert f"(default {' '.join(f'{c:g}' for c in D.TARGET)})" in helps["--target"]
    others = {"--plant": D.PLANT, "--realise": D.REALISE,
              **({"--controller": D.CONTROLLER} if command == "sim" else {"--repair": D.REPAIR, "--robot": D.ROBOT})}
    for flag, value in others.items():
        assert f"(default {value})" in helps[flag], (flag, helps[flag])
    if command == "up":
        for flag in ("--creds", "--tls"):
            assert "implies --secure" in helps[flag], flag


def test_faults_says_its_runs_take_a_shorter_command_timeout(capsys: pytest.CaptureFixture) -> None:
    text = _help(["faults"], capsys)
    assert f"command timeout is {D.FAULT_CMD_TIMEOUT:g} s, not concord up's {D.CMD_TIMEOUT:g} s" in text
    row = {"scenario": "s", "faults": "kill:seg3@1s", "detection_ms": 10.0, "converged": True, "reconverge_s": 1.0,
           "final_error": 1e-3, "max_error_after_fault": 0.5, "lost_ticks": 0, "status": "ok", "not_fired": []}
    from concord.faults.suite import format_suite

    lines = format_suite({"runs": [row], "run_root": "runs/x"}).splitlines()
    legend = next(k for k, line in enumerate(lines) if line.startswith("detect ms:"))
    assert "the live end's stale waiting for its term" in lines[legend]  # how a frozen leader is detected
    assert lines[legend + 1] == (f"every run's command timeout is {D.FAULT_CMD_TIMEOUT:g} s, not concord up's "
                                 f"{D.CMD_TIMEOUT:g} s (--cmd-timeout's default), so that a stopped or frozen agent "
                                 "is held still and detected sooner")
    assert lines[-1] == "runs (logs and MCAP of each) in runs/x"


def test_a_leader_lost_and_not_back_is_a_summary_line() -> None:
    from concord.launch.launcher import leader_gone

    def ev(kind: str, tick: int, source: str = "plant") -> SimpleNamespace:
        return SimpleNamespace(kind=kind, tick=tick, sim_time=tick * 0.01, source=source, segment=0, detail="{}")

    assert leader_gone([]) is None
    assert leader_gone([(1, ev("leader_lost", 200)), (2, ev("leader_back", 260))]) is None  # a restarted leader
    back_and_lost = [(3, ev("leader_lost", 300)), (1, ev("leader_lost", 200)), (2, ev("leader_back", 260)),
                     (4, ev("leader_lost", 310, source="launcher"))]
    assert leader_gone(back_and_lost) == {"tick": 300, "sim_time": 3.0}
    lines = cli._run_lines({"mode": "lockstep", "ticks": 400, "leader_gone": {"tick": 300, "sim_time": 3.0}})
    assert ("no leader from sim 3.00 s to the end (leader_lost, no leader_back): the plant held the robot still from "
            "there (100 ticks), for want of the leader's term") in lines, lines
    assert not any("leader" in ln for ln in cli._run_lines({"mode": "lockstep", "ticks": 400}))


def test_a_recorder_a_fault_ended_is_one_note_with_its_exit_as_the_docs_give_it(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from concord.config import RunConfig
    from concord.launch.launcher import Child, Launch, Launcher, exit_text
    from plant.kinematics import initial_state

    assert exit_text(-signal.SIGKILL) == "exit 137, killed by SIGKILL" and exit_text(0) == "exit 0"
    assert exit_text(-signal.SIGTERM) == f"exit {D.EXIT_SIGNAL + signal.SIGTERM}, killed by SIGTERM"
    from concord.launch.launcher import shell_exit

    assert shell_exit(-signal.SIGKILL) == 137 and shell_exit(3) == 3 and shell_exit(None) is None
    cfg = RunConfig(segments=3, duration=0.03)
    waypoints = cfg.waypoints()
    launcher = Launcher(cfg, waypoints, Launch(run_dir=tmp_path, record=tmp_path / "run.mcap"))
    log = tmp_path / "logs" / "recorder.log"
    log.write_text("")  # killed: no closing counts
    popen = SimpleNamespace(returncode=-signal.SIGKILL, poll=lambda: -signal.SIGKILL, pid=123)
    launcher.children["recorder"] = Child("recorder", [], popen, log)  # type: ignore[arg-type]
    fired = [{"spec": "kill:recorder@0.01s", "target": "recorder", "action": "kill", "phase": "start",
              "sim_time": 0.01}]
    launcher.injector = SimpleNamespace(fired=fired, unfired=[])  # type: ignore[assignment]
    p, R = initial_state(3, np.ones(3), cfg.init_bend)
    result = {"status": "ok", "wall": 0.1, "ticks_per_s": 30.0, "deadline_misses": 0, "stale_rounds": 0,
              "dt": 0.01, "tips": [[0.5, 2.5, 0.0]] * 4, "p": p.tolist(), "R": R.tolist()}
    capsys.readouterr()
    launcher.summary(result)
    notes = [ln for ln in capsys.readouterr().err.splitlines() if "recorder" in ln]
    assert notes == ["concord: note: fault kill:recorder@0.01s ended the recorder at sim 0.01 s (exit 137, killed "
                     "by SIGKILL): the recording ends there"], notes


@pytest.mark.parametrize(("flags", "words"), [
    (["--dt", "1", "--duration", "5"], ["dt:", "lambda_max", "not below 2"]),
    (["--dt", "0"], ["dt:", "> 0"]),
    (["--dt", "inf"], ["dt:", "finite"]),
])
def test_gain_auto_checks_the_step_before_it_bounds_the_gain(here: Path, capsys: pytest.CaptureFixture[str],
                                                             flags: list[str], words: list[str]) -> None:
    """--gain auto (or gain = "auto") bounds the gain on the run's step: a step no gain makes stable, or no
    step at all, is bad input on one line (it was a TypeError or a ZeroDivisionError), named as the step's."""
    robot = str(Path(__file__).resolve().parents[3] / "robots" / "soft5.toml")
    one_error_line(run_main(["sim", "--gain", "auto", "--robot-file", robot, *flags], capsys), words)
    (here / "s.toml").write_text(f'gain = "auto"\nrobot = "{robot}"\ndt = {flags[1] if flags[1] != "inf" else 1e400}\n')
    one_error_line(run_main(["sim", "s.toml"], capsys), words[:1])


def test_the_plant_takes_its_segment_count_from_a_robot_description_unless_one_is_given(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """A review: ``python -m plant --robot-file`` of 15 arcs was refused for a count of 5 nobody gave (the flag's
    default), so compose's CONCORD_ROBOT_FILE could only take 5 arcs.  With no --segments and no
    CONCORD_SEGMENTS the description sets N; a count given by either that disagrees is named as given."""
    from bus_config.node.args import ProcessArgumentParser
    from plant.process import build_parser

    robot = str(Path(__file__).resolve().parents[3] / "robots" / "tapered15.toml")
    monkeypatch.delenv("CONCORD_SEGMENTS", raising=False)
    parser = build_parser()
    parser.parse_args(["--robot-file", robot])
    assert not parser.given("--segments")
    one_error_line(run_main(["--robot-file", robot, "--segments", "5"], capsys, _process_main("plant")),
                   ["--segments 5 disagrees with the description's 15 lengths"])
    monkeypatch.setenv("CONCORD_SEGMENTS", "4")
    again = ProcessArgumentParser(prog="p")
    again.add_params("segments")
    again.parse_args([])
    assert again.given("--segments")
    one_error_line(run_main(["--robot-file", robot], capsys, _process_main("plant")),
                   ["CONCORD_SEGMENTS='4' (environment, for --segments) disagrees", "15 lengths"])


@pytest.mark.parametrize("command", ["sim", "up"])
@pytest.mark.parametrize(("text", "says"), [
    ('faults = ["kill:seg9@1s"]\n', "scenario s.toml: faults: fault 'kill:seg9@1s': there is no segment 9 in a robot "
                                    "of 5"),
    ("[robot]\nsegments = 5\nlength = 1.0\nbend_limit = 9\n", "scenario s.toml: robot.bend_limit: must lie in"),
])
def test_a_scenarios_faults_and_robot_table_name_the_file(here: Path, command: str, text: str, says: str,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    (here / "s.toml").write_text("segments = 5\n" + text)
    one_error_line(run_main([command, "s.toml", "--duration", "0.05"], capsys), [f"concord: error: {says}"])


def test_a_scenarios_robot_file_found_nowhere_names_where_it_was_looked_for(here: Path,
                                                                           capsys: pytest.CaptureFixture[str]) -> None:
    (here / "sub").mkdir()
    (here / "sub" / "s.toml").write_text('segments = 5\nrobot = "soft5.toml"\n')
    line = one_error_line(run_main(["sim", "sub/s.toml"], capsys), ["concord: error: scenario sub/s.toml: robot: "])
    assert line.endswith(f"soft5.toml: no such file beside the scenario ({here / 'sub' / 'soft5.toml'}) nor in the "
                         f"current directory ({here / 'soft5.toml'})"), line
    flag = one_error_line(run_main(["sim", "sub/s.toml", "--robot-file", "nope.toml"], capsys), ["nope.toml"])
    assert "beside the scenario" not in flag and "scenario sub/s.toml" not in flag, flag  # the flag's, not the file's
    (here / "soft5.toml").write_text((ROOT / "robots" / "soft5.toml").read_text())  # the current directory's
    assert run_main(["sim", "sub/s.toml", "--duration", "0.05"], capsys).code in (0, 1)


def test_shape_lines_of_a_summary_whose_figures_went_non_finite() -> None:
    """A distributed run's summary comes as strict JSON, a non-finite figure as null: the summary says n/a for it,
    not a TypeError (a walk's robot of 1e300-cm arcs ended so before such lengths were refused)."""
    summary = {"length_range": [[None, None], [0.5, 1.5]], "max_junction_angle": None, "max_bend": 0.25,
               "shape": "continuous"}
    assert cli._shape_lines(summary) == [
        "shape continuous: largest junction angle n/a rad, bends up to 0.25 rad, chords 0.5 to 1.5 cm"]
    summary["length_range"] = [[None, None]]
    assert cli._shape_lines(summary)[0].endswith("chords n/a to n/a cm")


def test_shape_lines_of_a_pcc_run_say_how_near_its_arcs_came_and_whether_they_crossed() -> None:
    """The run's nearest arcs that are not neighbours from the sim itself (a five-arc robot curled by a bend of 1.5
    rad each, whose last arc crosses its first), then one that stays clear."""
    from concord.config import make_config
    from concord.sim.pcc import simulate_config

    cfg = make_config(None, {"plant": "pcc", "segments": 5, "init_bend": 1.5, "duration": 0.05})
    summary = simulate_config(cfg, cfg.waypoints()).summary()
    assert summary["min_clearance"] == 0 and summary["clearance_at"]["tick"] == 0
    assert summary["clearance_at"]["arcs"] == [1, 5] and summary["clearance_at"]["within"] > 0
    assert "arcs 1 and 5 cross or touch at tick 0: no robot's body can" in cli._shape_lines(summary)
    cfg = make_config(None, {"plant": "pcc", "segments": 5, "init_bend": 0.3, "duration": 0.05})
    summary = simulate_config(cfg, cfg.waypoints()).summary()
    clear = [line for line in cli._shape_lines(summary) if "not neighbours" in line]
    at = summary["clearance_at"]
    assert summary["min_clearance"] > 0.9 and clear == [
        f"arcs that are not neighbours {summary['min_clearance']:.3g} cm apart at the nearest (arcs {at['arcs'][0]} "
        f"and {at['arcs'][1]}, at tick {at['tick']}; measured as polylines, within {at['within']:.2g} cm of the arcs' "
        "distance)"]


# ---------------------------------------------------------------- outputs that are no regular file, outputs that fail


def test_an_output_path_that_is_a_fifo_is_refused_and_left_as_it_was(here: Path, capsys: pytest.CaptureFixture,
                                                                     small_run: bytes) -> None:
    """``replay --save``, ``sim --record`` and ``up --record`` on a FIFO (or a device): one line, exit 2, the node
    still there (the file was renamed into its place, or its writer would block on it)."""
    import stat

    (here / "run.mcap").write_bytes(small_run)
    os.mkfifo(here / "pipe.rrd")
    for argv in (["replay", "run.mcap", "--save", "pipe.rrd"], ["sim", "--duration", "0.05", "--record", "pipe.rrd"],
                 ["up", "--duration", "0.05", "--record", "pipe.rrd"]):
        flag = argv[-2]
        one_error_line(run_main(argv, capsys), [flag, "pipe.rrd", "FIFO", "not a file"])
        assert stat.S_ISFIFO((here / "pipe.rrd").stat().st_mode), argv
    assert sorted(p.name for p in here.iterdir()) == ["pipe.rrd", "run.mcap"]


def test_sim_out_over_a_directory_where_its_summary_goes_is_refused_before_the_run(
        here: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    """A directory named ``summary.json`` in ``--out``: told before the run (none runs), not a traceback after it."""
    import concord.sim.vectorised as vectorised

    (here / "out" / "summary.json").mkdir(parents=True)
    monkeypatch.setattr(vectorised, "simulate", lambda *a, **k: pytest.fail("the run began"))
    one_error_line(run_main(["sim", "--duration", "0.05", "--out", "out"], capsys),
                   ["--out", "summary.json", "is a directory"])
    assert [p.name for p in (here / "out").iterdir()] == ["summary.json"]


def test_sim_out_that_cannot_be_written_is_one_line_exit_3_and_leaves_no_half(
        here: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    """A full disk while the series is written: one line, exit 3 (an output failed), and ``--out`` as it was, an
    earlier run's summary.json in place and no series.npz without its summary."""
    import errno

    import concord.analysis.series as series

    (here / "out").mkdir()
    (here / "out" / "summary.json").write_text("an earlier run's")
    real = series.write_series

    def full(out: Path, result: object, summary: dict) -> None:
        real(out, result, summary)  # both written, in the hidden directory ...
        raise OSError(errno.ENOSPC, "No space left on device")  # ... and then the disk is full

    monkeypatch.setattr(series, "write_series", full)
    ran = run_main(["sim", "--duration", "0.05", "--out", "out"], capsys)
    lines = [ln for ln in ran.err.splitlines() if ln.strip()]
    assert ran.code == 3 and "Traceback" not in ran.err, (ran.code, ran.err)
    assert len(lines) == 1 and "--out" in lines[0] and "No space left on device" in lines[0], ran.err
    assert [p.name for p in (here / "out").iterdir()] == ["summary.json"]
    assert (here / "out" / "summary.json").read_text() == "an earlier run's"


def test_a_report_whose_figure_name_is_taken_by_a_directory_moves_no_figure(
        here: Path, capsys: pytest.CaptureFixture, small_run: bytes) -> None:
    """``error.png`` a directory in ``--out``: one line naming it, exit 2, and no figure moved in (all or none);
    the hidden directory the figures were drawn in is not named, and gone."""
    (here / "run.mcap").write_bytes(small_run)
    (here / "figs" / "error.png").mkdir(parents=True)
    line = one_error_line(run_main(["report", "run.mcap", "--out", "figs"], capsys),
                          ["--out", "error.png", "is a directory"])
    assert line.startswith("concord: error: --out:") and ".partial" not in line  # about --out, not the run
    assert [p.name for p in (here / "figs").iterdir()] == ["error.png"]


def test_a_report_that_cannot_be_written_is_exit_3_and_leaves_out_as_it_was(
        here: Path, capsys: pytest.CaptureFixture, small_run: bytes, monkeypatch: pytest.MonkeyPatch) -> None:
    """A full disk while the figures are drawn: one line, exit 3 (an output failed, not bad input), nothing in
    ``--out``, and the directory it made for them gone again."""
    import errno

    import recorder.figures

    (here / "run.mcap").write_bytes(small_run)

    def full(series: object, out: Path) -> list[Path]:
        (out / "error.png").write_bytes(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recorder.figures, "write_figures", full)
    ran = run_main(["report", "run.mcap", "--out", "figs"], capsys)
    lines = [ln for ln in ran.err.splitlines() if ln.strip()]
    assert ran.code == 3 and len(lines) == 1 and "No space left on device" in lines[0], (ran.code, ran.err)
    assert ".partial" not in lines[0] and not (here / "figs").exists()


def test_gains_gives_the_dwell_at_the_bound_in_text_too(capsys: pytest.CaptureFixture[str]) -> None:
    """docs/design.md, "Gain bounds": the bound, its binding segment and the dwell per waypoint (eq. 37,
    ``T = -(1/K) ln(gamma / |E0|)``), which the text gave only for more than one waypoint; the dwell from the
    bound and the start's error (the sim's initial error of the same run)."""
    soft = str(Path(__file__).resolve().parents[3] / "robots/soft5.toml")
    data = last_json(run_main(["gains", "--robot-file", soft, "--json"], capsys))
    start = last_json(run_main(["sim", "--robot-file", soft, "--duration", "0.01", "--json"], capsys))
    want = -math.log(start["gamma"] / start["initial_error"]) / data["gain_bound"]
    assert data["dwells"] == [pytest.approx(want, rel=1e-12)]
    text = run_main(["gains", "--robot-file", soft], capsys).out
    assert f"dwell at the target (eq. 37) at the bound: {want:.3g} s" in text, text


def test_domain_out_over_a_directory_where_a_map_goes_is_refused_before_the_maps(
        here: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    """The maps take minutes: a map's name taken by a directory is told at once, exit 2, and none is made."""
    import concord.analysis.domain as domain

    (here / "maps" / "pcc_regulation.png").mkdir(parents=True)
    monkeypatch.setattr(domain, "run", lambda *a, **k: pytest.fail("the maps began"))
    one_error_line(run_main(["domain", "--quick", "--out", "maps"], capsys),
                   ["--out", "pcc_regulation.png", "is a directory", "map"])
    assert [p.name for p in (here / "maps").iterdir()] == ["pcc_regulation.png"]


def test_the_next_steps_name_rerun_as_concord_was_typed(here: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """After ``.venv/bin/concord up --rerun save:...`` every next step is typed the same way: the viewer is
    ``.venv/bin/rerun``, beside concord as typed (it was the absolute path beside the interpreter), if it is
    there; ``concord`` on the PATH gives ``rerun``."""
    (here / "run").mkdir()
    (here / "run" / "run.mcap").write_bytes(b"x")
    (here / "live.rrd").write_bytes(b"x")
    (here / ".venv" / "bin").mkdir(parents=True)
    (here / ".venv" / "bin" / "rerun").write_bytes(b"")
    elsewhere = str(Path(sys.executable).with_name("rerun"))  # no rerun beside the concord typed: this Python's
    for me, viewer in ((".venv/bin/concord", ".venv/bin/rerun"), ("./.venv/bin/concord", "./.venv/bin/rerun"),
                       ("concord", "rerun"), ("/nowhere/bin/concord", elsewhere)):
        monkeypatch.setattr(cli, "command_as_run", lambda me=me: me)
        steps = cli._next_steps(Path("run"), Path("run/run.mcap"), Path("live.rrd"))
        assert [s.split()[0] for s in steps] == [me, me, me, viewer], steps
        assert steps[1].endswith(f"; open it with {viewer}"), steps  # the replay's file, the same viewer


@pytest.mark.parametrize(("argv", "says"), [
    ([], "give a command: sim, up, gains, domain, faults, creds, report, replay, resim, bench (concord COMMAND"),
    (["rport", "x"], "'rport' is no command (did you mean report?); the commands: sim, up,"),
    (["zzz"], "'zzz' is no command; the commands: sim, up,"),
])
def test_no_command_or_a_misspelt_one_lists_the_commands(argv: list[str], says: str,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    ran = run_main(argv, capsys)
    assert ran.code == EXIT_BAD_INPUT and ran.err.startswith(f"concord: error: {says}"), ran.err
    assert len(ran.err.strip().splitlines()) == 1


def test_outputs_moved_in_are_all_put_back_when_one_move_fails(here: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """All or none: the second of two files fails to move in (a full disk, say): the first is taken out again,
    the earlier file it replaced is back under its name, and no note says one was kept."""
    import errno

    (here / "out").mkdir()
    (here / "out" / "a.txt").write_text("earlier a")

    def write(partial: Path) -> list[Path]:
        for name in ("a.txt", "b.txt"):
            (partial / name).write_text(f"new {name}")
        return [partial / "a.txt", partial / "b.txt"]

    real, calls = os.replace, []

    def flaky(src: object, dst: object) -> None:
        calls.append(dst)
        if Path(str(dst)).name == "b.txt":
            raise OSError(errno.ENOSPC, "No space left on device")
        real(src, dst)  # type: ignore[arg-type]

    monkeypatch.setattr(cli.os, "replace", flaky)
    with pytest.raises(OSError):
        cli._write_beside(here / "out", write)
    assert sorted(p.name for p in (here / "out").iterdir()) == ["a.txt"]
    assert (here / "out" / "a.txt").read_text() == "earlier a"


def test_domain_maps_that_cannot_be_written_are_one_line_and_exit_3(
        here: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    """A full disk while the maps are drawn: one line naming --out, exit 3, no traceback."""
    import errno

    import concord.analysis.domain as domain

    def full(*_a: object, **_k: object) -> int:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(domain, "run", full)
    ran = run_main(["domain", "--quick", "--out", "maps"], capsys)
    lines = [ln for ln in ran.err.splitlines() if ln.strip()]
    assert ran.code == 3 and len(lines) == 1 and "Traceback" not in ran.err, (ran.code, ran.err)
    assert lines[0].startswith("concord: error: --out:") and "No space left on device" in lines[0]


def test_a_run_stopped_before_its_first_tip_is_told_so_and_offered_no_reading_of_its_recording(
        tmp_path: Path) -> None:
    """``concord up`` stopped in its start offers report, replay and resim of its recording only once the recording
    holds a tip (a tick those can read): a file of events alone, a file that is no MCAP and no file at all do not."""
    from bus_config.wire import codec
    from bus_config.wire.keys import Keys
    from recorder.core import RecorderCore
    from recorder.recording import Recording

    keys = Keys("arm")
    core = RecorderCore("arm")
    events_only, ticked = tmp_path / "events.mcap", tmp_path / "ticked.mcap"
    for path, with_tip in ((events_only, False), (ticked, True)):
        rec = Recording(path, malformed=core.malformed)
        rec.write(core.file(keys.event(), codec.encode_event("start", "plant", detail="5 segments"), 1_000, 0.0), 0.0)
        if with_tip:
            rec.write(core.file(keys.tip(), codec.encode_tip(0, 0, 0.0, [0.1, 0.2, 1.9], np.eye(3), 2, 2), 2_000,
                                0.0), 0.0)
        rec.finish(3_000)
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap at all")
    assert cli.recorded_a_tick(ticked)
    assert not cli.recorded_a_tick(events_only)
    assert not cli.recorded_a_tick(garbage)
    assert not cli.recorded_a_tick(tmp_path / "missing.mcap")


@pytest.mark.parametrize("argv", [["faults", "s.toml"], ["faults", "--delay-margin", "--steps", "0"]])
def test_a_fault_suite_whose_default_run_root_cannot_be_made_is_refused_before_any_run(
        here: Path, capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    """With no ``--run-root``, the suite's and the delay margin's runs go under ``runs/``: where that cannot be
    made (a file of that name here), the command says so in one line with exit 2 before any process starts, as
    ``concord up`` does of its default run directory, not in a traceback from the first run's launch."""
    make_files(here, {"s.toml": '[[faults]]\nspec = "kill:seg3@1s"\n', "runs": "a file, not a directory"})
    line = one_error_line(run_main(argv, capsys), ["--run-root", "runs"])
    assert "not a directory" in line.lower()
    assert (here / "runs").read_text() == "a file, not a directory"


class _FullAfter:
    """A text stream that takes ``room`` characters and then fails every write and flush as a full disk does (or
    as a reader that left, with ``error``), counting what it took."""

    def __init__(self, room: int, error: OSError | None = None) -> None:
        import errno

        self.room, self.taken = room, ""
        self.error = error or OSError(errno.ENOSPC, "No space left on device")

    def write(self, text: str) -> int:
        if len(self.taken) + len(text) > self.room:
            raise self.error
        self.taken += text
        return len(text)

    def flush(self) -> None:
        if len(self.taken) >= self.room:
            raise self.error

    def isatty(self) -> bool:
        return False


@pytest.mark.parametrize(("code", "expected"), [(0, 3), (1, 3), (2, 2), (130, 130)])
def test_a_stdout_that_fails_loses_the_rest_of_the_output_not_the_command(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], code: int, expected: int) -> None:
    """The first failed write is kept and the rest dropped, so the command runs to its end (a run reaches its
    files); then one line on stderr, and exit 3 for a command that would have ended 0 or 1 (the output failed),
    its own code for one that failed or was stopped already. The stream is put back afterwards."""
    stream = _FullAfter(room=10)
    monkeypatch.setattr(sys, "stdout", stream)
    ran_to_its_end: list[bool] = []

    def command() -> int:
        print("0123456789")  # ten characters fit; its newline is the first write that does not
        print("after the failure", flush=True)
        assert sys.stdout.isatty() is False  # the stream's own answers pass through
        ran_to_its_end.append(True)
        return code

    capsys.readouterr()
    assert cli.run_with_kept_stdout_failure(command) == expected
    assert ran_to_its_end == [True] and sys.stdout is stream and stream.taken == "0123456789"  # nothing after
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == ["concord: error: cannot write to stdout (No space left on device); what this command printed "
                   "after that is lost"]


def test_a_reader_that_left_still_ends_the_command_quietly_with_141(monkeypatch: pytest.MonkeyPatch,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """A closed pipe is no failed output: the command ends there, exit 141 (128 + SIGPIPE), nothing on stderr."""
    import errno

    monkeypatch.setattr(sys, "stdout", _FullAfter(room=0, error=BrokenPipeError(errno.EPIPE, "Broken pipe")))
    after: list[str] = []

    def command() -> int:
        print("the summary")
        after.append("went on")
        return 0

    capsys.readouterr()
    assert cli.run_with_kept_stdout_failure(command) == D.EXIT_BROKEN_PIPE
    assert after == [] and capsys.readouterr().err == ""


def test_a_stdout_that_takes_everything_changes_nothing(monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    stream = _FullAfter(room=10_000)
    monkeypatch.setattr(sys, "stdout", stream)
    capsys.readouterr()
    assert cli.run_with_kept_stdout_failure(lambda: print("a line") or 1) == 1
    assert stream.taken == "a line\n" and capsys.readouterr().err == ""


@pytest.mark.parametrize("argv", [["sim", ""], ["up", ""], ["gains", ""], ["faults", ""], ["report", "", "--out", "o"],
                                  ["replay", ""], ["resim", ""]])
def test_an_empty_path_where_a_command_takes_its_file_is_refused_not_taken_for_none(
        here: Path, capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    """``concord sim ""`` ran the defaults as if no scenario were given, and ``resim ""`` named an empty path: an
    empty scenario, suite or run is one line and exit 2, as an empty ``--out`` is."""
    one_error_line(run_main(argv, capsys), ["needs a path, got an empty one"])
    assert sorted(p.name for p in here.iterdir()) == []


def test_an_out_directory_the_command_made_goes_again_when_nothing_lands_in_it(
        here: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """``sim --out`` stopped during its run, or whose write failed (a full disk), left the directory it had just
    made, empty; it goes now. One that was there before stays, and so does one that holds the output."""
    import errno

    import concord.sim.vectorised as vectorised

    def stopped(*_a: object, **_k: object) -> None:
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(vectorised, "simulate", stopped)
        assert run_main(["sim", "--duration", "0.05", "--out", "new"], capsys).code == 128 + signal.SIGINT
        assert not (here / "new").exists()
        (here / "there").mkdir()
        assert run_main(["sim", "--duration", "0.05", "--out", "there"], capsys).code == 128 + signal.SIGINT
        assert (here / "there").is_dir()  # not this command's to take away

    def full(*_a: object) -> list[Path]:
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(cli, "_write_beside", full)
        ran = run_main(["sim", "--duration", "0.05", "--out", "full"], capsys)
        assert ran.code == 3 and "No space left on device" in ran.err
        assert not (here / "full").exists()
    assert run_main(["sim", "--duration", "0.05", "--out", "done"], capsys).code in (0, 1)
    assert sorted(p.name for p in (here / "done").iterdir()) == ["series.npz", "summary.json"]
    assert run_main(["report", "done", "--out", "figs"], capsys).code == 0
    with monkeypatch.context() as m:
        m.setattr(cli, "_write_beside", full)
        assert run_main(["report", "done", "--out", "figs2"], capsys).code == 3
        assert not (here / "figs2").exists() and any((here / "figs").iterdir())


def test_the_parents_an_out_directory_needed_go_too_and_domain_out_is_kept_alike(
        here: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--out a/b/c`` makes ``a`` and ``a/b`` too: a command refused after making them (here a ``--record`` it
    cannot write, checked after ``--out``) takes away every one it made and none that was there; ``domain --out``
    refused for its robot file leaves nothing either."""
    (here / "kept").mkdir()
    ran = run_main(["sim", "--duration", "0.05", "--out", "kept/a/b/c", "--record", "/proc/nope/x.mcap"], capsys)
    one_error_line(ran, ["--record"])
    assert sorted(p.name for p in here.iterdir()) == ["kept"] and list((here / "kept").iterdir()) == []
    (here / "bad.toml").write_text("garbage = [\n")
    ran = run_main(["domain", "--quick", "--out", "d/new", "--robot-file", "bad.toml"], capsys)
    assert ran.code == EXIT_BAD_INPUT
    assert sorted(p.name for p in here.iterdir()) == ["bad.toml", "kept"]


def test_missing_dirs_are_what_mkdir_with_parents_would_make(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    assert cli.missing_dirs(tmp_path / "a" / "b" / "c") == [tmp_path / "a" / "b" / "c", tmp_path / "a" / "b"]
    assert cli.missing_dirs(tmp_path / "a") == []


def test_up_whose_stdout_reader_left_mid_run_ends_with_141_not_a_failed_run(
        here: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """``concord up --rerun serve | head -1``: the launcher's own print (the served URL) meets a reader that left.
    That is the quiet exit 141 of every command, not "cannot write runs/...: Broken pipe" with exit 3."""
    import errno

    from concord.launch.launcher import Launcher

    def reader_left(_self: object) -> None:
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")

    monkeypatch.setattr(Launcher, "run", reader_left)
    capsys.readouterr()
    code = cli.run_with_kept_stdout_failure(lambda: cli.main(["up", "--duration", "0.05", "--no-record"]))
    assert code == D.EXIT_BROKEN_PIPE
    assert "Broken pipe" not in capsys.readouterr().err


def test_a_run_stopped_in_its_first_rounds_is_offered_resim_only_once_resim_has_a_command_to_check(
        tmp_path: Path) -> None:
    """``resim --check`` exits 1 when no command has its inputs on file, so ``concord up`` stopped early offers it
    only for a recording that holds a command and tick 2's tip (``resim_has_work``): a recording of tick 0's tip and
    a command alone has nothing to check, and is offered report and replay; a recording of a few ticks, by the same
    recorder core and loopback bus as a distributed run's, is offered resim too, and resim does find commands."""
    from bus_config.wire import codec
    from bus_config.wire.keys import Keys
    from concord.analysis.resim import resim_check
    from recorder.core import RecorderCore
    from recorder.recording import Recording

    keys = Keys("arm")
    core = RecorderCore("arm")
    first_round = tmp_path / "first.mcap"
    rec = Recording(first_round, malformed=core.malformed)
    rec.write(core.file(keys.tip(), codec.encode_tip(0, 0, 0.0, [0.1, 0.2, 1.9], np.eye(3), 2, 2), 1_000, 0.0), 0.0)
    rec.write(core.file(keys.cmd(1), codec.encode_cmd(0, 0, 1, [0.1, 0.0, 0.0], [0.0, 0.0, 0.1]), 2_000, 0.0), 0.0)
    rec.finish(3_000)
    few = tmp_path / "few.mcap"
    assert cli.main(["sim", "--segments", "3", "--duration", "0.05", "--record", str(few)]) in (0, 1)
    assert cli.recorded_a_tick(first_round, "cmd") and not cli.resim_has_work(first_round)
    assert resim_check(first_round)["commands_checked"] == 0
    assert cli.resim_has_work(few) and resim_check(few)["commands_checked"] > 0
    assert not cli.resim_has_work(tmp_path / "missing.mcap")
    for resim in (False, True):
        steps = cli._next_steps(tmp_path, first_round, None, resim=resim)
        said = [step.split("concord ", 1)[1].split()[0] for step in steps]  # the subcommand after concord
        assert said == ["report", "replay"] + (["resim"] if resim else []), steps


@pytest.mark.parametrize(("name", "text", "noted"), [("my run!.toml", "segments = 3\n", True),
                                                     ("ok.toml", "segments = 3\n", False),
                                                     ("my run!.toml", 'segments = 3\nname = "mine"\n', False)])
def test_up_notes_a_scenario_whose_file_name_cannot_name_its_run(
        here: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], name: str, text: str,
        noted: bool) -> None:
    """A run directory is named for its scenario's file, unless that is no run name (docs/design.md): then the run
    is ``default-...``, and up says why in a note, before it starts anything (here the call after its notes stops
    it) and only once nothing can refuse the run (a refusal is one line)."""

    class StartedError(Exception):
        pass

    def stop(_args: object) -> None:
        raise StartedError

    make_files(here, {name: text})
    monkeypatch.setattr(cli, "_warn_of_switches", stop)
    capsys.readouterr()
    with pytest.raises(StartedError):
        cli.main(["up", name])
    notes = [ln for ln in capsys.readouterr().err.splitlines() if "is no run name" in ln]
    assert len(notes) == noted
    if noted:
        assert "'my run!'" in notes[0] and "named default" in notes[0]
    from concord.launch import run_dir

    # refused: one line, and no note before it
    monkeypatch.setattr(run_dir, "run_files_in", lambda _d, *_names: ["pids.json"])
    ran = run_main(["up", name], capsys)
    assert ran.code == EXIT_BAD_INPUT and len(ran.err.strip().splitlines()) == 1 and "holds a run" in ran.err


@pytest.mark.parametrize("argv", [["sim", "--duration", "0.015", "--out", "afile"],
                                  ["sim", "--duration", "0.015", "--record", "run.txt"],
                                  ["up", "--rate", "50", "--run-dir", "afile"],
                                  ["up", "--duration", "0.015", "--record", "x.rrd"]])
def test_a_refused_run_is_one_line_with_no_note_before_it(here: Path, capsys: pytest.CaptureFixture[str],
                                                          argv: list[str]) -> None:
    """A setting the run makes nothing of (a duration of no whole number of steps, --rate in lockstep) is a note;
    a run refused later says only why."""
    make_files(here, {"afile": ""})
    ran = run_main(argv, capsys)
    assert ran.code == EXIT_BAD_INPUT and len(ran.err.strip().splitlines()) == 1, ran.err
    assert "note" not in ran.err and wrote_nothing(here, {"afile": ""})


def test_sim_notes_that_it_steps_a_realtime_scenario_in_lockstep(here: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    make_files(here, {"rt.toml": 'mode = "realtime"\nrate = 50\ntime_scale = 2\n'})
    ran = run_main(["sim", "rt.toml", "--duration", "0.2"], capsys)
    assert ran.code in (0, 1)
    notes = [ln for ln in ran.err.splitlines() if "lockstep" in ln]
    assert notes == ["concord: note: mode realtime: sim steps the run in lockstep at time_scale / rate = 0.04 s; "
                     "concord up runs it in realtime"]


def test_a_segment_length_the_robot_description_agrees_with_gets_no_note() -> None:
    """The README's gains example gives --segment-length 1 beside robots/soft5.toml, whose arcs are 1 cm: nothing
    the run makes nothing of; a length other than the description's is noted."""
    from concord.config import make_config

    root = Path(__file__).resolve().parents[3]
    cfg = make_config(None, {"robot": str(root / "robots" / "soft5.toml")})
    assert cli.description_notes(cfg, {"segment_length": 1.0}, lambda n: "--segment-length") == []
    (note,) = cli.description_notes(cfg, {"segment_length": 2.0}, lambda n: "--segment-length")
    assert note == "--segment-length: the robot description sets each arc's start length (1 cm)"


def test_a_set_of_earlier_files_is_kept_under_one_time_free_for_every_one(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture) -> None:
    """Two earlier files, and a third already kept under their time for one of them: both go under the next
    free one, together, and the note names it."""
    out = tmp_path / "out"
    out.mkdir()
    for name in ("series.npz", "summary.json"):
        (out / name).write_text(f"earlier {name}")
        os.utime(out / name, (1_600_000_000, 1_600_000_000))
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(1_600_000_000))
    (out / f"series.{stamp}.npz").write_text("kept long ago")

    def write(partial: Path) -> list[Path]:
        for name in ("series.npz", "summary.json"):
            (partial / name).write_text(f"new {name}")
        return [partial / "series.npz", partial / "summary.json"]

    capsys.readouterr()
    cli._write_beside(out, write)
    assert (out / f"series.{stamp}-2.npz").read_text() == "earlier series.npz"
    assert (out / f"summary.{stamp}-2.json").read_text() == "earlier summary.json"
    assert (out / f"series.{stamp}.npz").read_text() == "kept long ago"
    assert capsys.readouterr().err.strip() == (f"concord: note: {out} held 2 earlier files: each kept as "
                                               f"NAME.{stamp}-2.EXT (series.{stamp}-2.npz, summary.{stamp}-2.json)")


@pytest.mark.parametrize(("files", "argv"), [
    ({}, ["gains", "--gain", "1", "--segments", "3"]),  # no limits to bound a gain by
    ({"suite/a.toml": "segments = 3\n", "afile": ""}, ["faults", "suite", "--run-root", "afile"]),
    ({"suite/a.toml": "segments = 3\n", "suite/b.toml": 'segments = 3\n[[faults]]\nspec = "kill:seg2@1s"\n',
      "root/a/pids.json": "{}"}, ["faults", "suite", "--run-root", "root"]),
])
def test_gains_and_faults_say_no_note_before_a_refusal(here: Path, capsys: pytest.CaptureFixture[str], files: dict,
                                                       argv: list[str]) -> None:
    """``--gain`` given to gains, a suite's scenario with no [[faults]]: notes, said only once nothing refuses."""
    make_files(here, files)
    ran = run_main(argv, capsys)
    assert ran.code == EXIT_BAD_INPUT and len(ran.err.strip().splitlines()) == 1 and "note" not in ran.err, ran.err


@pytest.mark.parametrize(("argv", "near"), [
    (["up", "--segmnets", "5"], "--segments"),
    (["sim", "--duraton", "1"], "--duration"),
    (["bench", "loop", "--tiks", "5"], "--ticks"),  # the subcommand's own flags
    (["bench", "wake", "--rates", "5"], "--rate"),
    (["bench", "--mode", "realtime", "loop", "--tiks", "5"], "--ticks"),  # realtime: a flag's value, not bench's
    (["bench", "--mo", "realtime", "loop", "--tiks", "5"], "--ticks"),  # the flag abbreviated, as argparse takes it
    (["bench", "realtime", "--segmnts", "5"], "--segments"),
    (["report", "run.mcap", "--ot", "report"], "--out"),  # argparse says --out is missing: the word typed for it
])
def test_a_misspelt_flag_gets_the_flag_it_is_near(capsys: pytest.CaptureFixture[str], argv: list[str],
                                                  near: str) -> None:
    line = one_error_line(run_main(argv, capsys), [])
    assert line.endswith(f"did you mean {near}?)"), line


@pytest.mark.parametrize("argv", [["bench", "wake", "--tiks", "5"], ["bench", "sim", "--segmnts", "5"],
                                  ["bench", "wake", "--duration", "1", "--tiks", "5"]])
def test_a_benchmark_is_offered_no_flag_only_others_take(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    """bench is one parser, but a hint names only a flag the benchmark chosen takes (cli.BENCH_FLAGS): wake
    and sim take neither --ticks nor --segments, so a word near them gets no hint."""
    line = one_error_line(run_main(argv, capsys), ["unrecognized arguments"])
    assert "did you mean" not in line, line


def test_gains_says_whether_the_runs_own_gain_is_within_the_bound(here: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The bound beside the gain the run would take (the scenario's, or the default): above it, the run's
    chords leave their length limits, as a run of it shows, and below it they stay inside."""
    soft = str(Path(__file__).resolve().parents[3] / "robots/soft5.toml")
    bound = last_json(run_main(["gains", "--robot-file", soft, "--json"], capsys))["gain_bound"]
    for gain in (0.9 * bound, 1.2 * bound):
        (here / "s.toml").write_text(f"gain = {gain!r}\n")
        ran = run_main(["gains", "s.toml", "--robot-file", soft, "--json"], capsys)
        above = gain > bound
        assert last_json(ran)["run_gain"] == gain
        assert (f"the run gain (without --gain), K = {gain:.6g} 1/s, is {'above' if above else 'within'} the bound"
                in ran.out), ran.out
        run = last_json(run_main(["sim", "s.toml", "--robot-file", soft, "--json"], capsys))
        inside = all(lo >= 0.5 and hi <= 1.5 for lo, hi in run["length_range"])  # soft5's length limits
        assert inside != above, run["length_range"]  # (the bound is of the chords' lengths, not the bends)


def test_the_next_steps_paste_as_shell_lines(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each next step is a line a shell runs as printed: its paths quoted (a space in them too), its note a
    comment; the Rerun viewer named is the one beside the concord that was run."""
    import shlex

    bin_dir = tmp_path / "my venv" / "bin"
    bin_dir.mkdir(parents=True)
    for name in ("concord", "rerun"):
        (bin_dir / name).write_text("")
    run_dir = tmp_path / "runs here" / "run"
    run_dir.mkdir(parents=True)
    (run_dir / "run.mcap").write_bytes(b"x")
    (run_dir / "live.rrd").write_bytes(b"x")
    monkeypatch.setattr(sys, "argv", [str(bin_dir / "concord"), "up"])
    monkeypatch.setattr(cli.shutil, "which", lambda _name: None)
    steps = [shlex.split(step, comments=True) for step in
             cli._next_steps(run_dir, run_dir / "run.mcap", run_dir / "live.rrd")]
    me = str(bin_dir / "concord")
    assert steps == [[me, "report", str(run_dir), "--out", str(run_dir / "figures")],
                     [me, "replay", str(run_dir)],
                     [me, "resim", str(run_dir), "--check"],
                     [str(bin_dir / "rerun"), str(run_dir / "live.rrd")]]
    assert [shlex.split(s, comments=True) for s in cli._next_steps(run_dir, run_dir / "run.mcap", None,
                                                                   resim=False)] == steps[:2]


def test_a_delay_margin_run_that_fails_is_one_line_and_exit_3(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    import concord.faults.suite as suite

    def failed(**_kw: object) -> dict:
        raise RuntimeError("delay run failed (exit 3)")

    monkeypatch.setattr(suite, "delay_margin", failed)
    ran = run_main(["faults", "--delay-margin", "--run-root", str(tmp_path / "runs")], capsys)
    assert ran.code == 3 and ran.out == ""
    assert ran.err == f"concord: error: faults --delay-margin: delay run failed (exit 3); its runs are in " \
                      f"{tmp_path / 'runs'}\n", ran.err


@pytest.mark.parametrize(("what", "module", "name"), [("loop", "concord.bench.loop", "bench_loop"),
                                                      ("realtime", "concord.bench.realtime", "bench_realtime"),
                                                      ("wake", "concord.bench.wake", "bench_wake"),
                                                      ("sim", "concord.bench.sim", "bench_sim")])
def test_a_benchmark_whose_run_fails_is_one_line_and_exit_3(monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str], what: str,
                                                            module: str, name: str) -> None:
    import importlib

    def failed(*_a: object, **_kw: object) -> dict:
        raise RuntimeError("the benchmark run failed (exit 3)")

    monkeypatch.setattr(importlib.import_module(module), name, failed)
    ran = run_main(["bench", what, *(["--segments", "2"] if what in ("loop", "realtime") else [])], capsys)
    assert (ran.code, ran.out) == (3, "")
    assert ran.err == f"concord: error: bench {what}: the benchmark run failed (exit 3)\n", ran.err


# ---------------------------------------------------------------- waypoint files: hints and notes (a new-user walk)


def test_a_file_given_to_the_wrong_argument_says_which_takes_it(here: Path, capsys: pytest.CaptureFixture) -> None:
    """A waypoint file as the scenario or the robot description, a robot description or a scenario as the
    trajectory: one line, exit 2, naming the flag or command that takes it; nothing written."""
    (here / "w.csv").write_text("0,3.5\n1,3\n")
    (here / "w.json").write_text("[[0, 3.5], [1, 3]]")
    (here / "s.toml").write_text("segments = 3\n")
    (here / "soft5.toml").write_text((ROOT / "robots" / "soft5.toml").read_text())
    cases = [(["w.csv"], "it is a waypoint file, not a scenario: --trajectory w.csv"),
             (["--robot-file", "w.json"], "it is a waypoint file, not a robot description: --trajectory w.json"),
             (["--trajectory", "soft5.toml"], "a TOML file, not waypoints (a .csv or .json); it is a robot "
                                              "description: --robot-file soft5.toml"),
             (["--trajectory", "s.toml"], "it is a scenario: concord sim|up s.toml")]
    for argv, hint in cases:
        ran = run_main(["sim", *argv, "--duration", "0.05"], capsys)
        assert ran.code == 2 and hint in ran.err and len(ran.err.strip().splitlines()) == 1, (argv, ran.err)
    assert sorted(p.name for p in here.iterdir()) == ["s.toml", "soft5.toml", "w.csv", "w.json"]
    (here / "robot.json").write_text('{"segments": 2, "length": 1.0, "length_limits": [0.5, "x"]}')
    ran = run_main(["sim", "--robot-file", "robot.json", "--duration", "0.05"], capsys)  # a robot's JSON, with an error
    assert ran.code == 2 and "length_limits" in ran.err and "waypoint file" not in ran.err, ran.err


def test_every_waypoint_file_error_is_named_as_the_trajectorys(here: Path, capsys: pytest.CaptureFixture) -> None:
    """Missing, a bad row, an empty column, off the PCC plant's plane: each line begins ``trajectory FILE:`` and
    names the line or the waypoint (counted from 1)."""
    (here / "comma.csv").write_text("0,3.5\n1,3,\n")
    (here / "gap.csv").write_text("0,,3.5\n")
    (here / "word.csv").write_text("0,3.5\n1,x\n")
    (here / "lead.csv").write_text(",0,3.5\n")
    (here / "trajectory.csv").write_text("0,y\n")  # a file whose name begins with the prefix
    (here / "z.csv").write_text("0,3.5,0\n0.5,3.5,0\n0,4,-0.5\n1,4,0.25\n")
    cases = [(["--trajectory", "none.csv"], "trajectory none.csv: no such file"),
             (["--trajectory", "comma.csv"], "trajectory comma.csv: line 2: ends in a comma (an empty column)"),
             (["--trajectory", "gap.csv"], "trajectory gap.csv: line 1: has two commas together (an empty column)"),
             (["--trajectory", "lead.csv"], "trajectory lead.csv: line 1: begins with a comma (an empty column)"),
             (["--trajectory", "trajectory.csv"], "trajectory trajectory.csv: line 1: not a number"),
             (["--trajectory", "word.csv"], "trajectory word.csv: line 2: not a number in"),
             (["--trajectory", "z.csv", "--plant", "pcc"],
              "trajectory z.csv: the PCC plant is planar, a point off its plane z = 0 it cannot reach (waypoint 3 "
              "(and 1 more), z = -0.5)")]
    for argv, line in cases:
        ran = run_main(["sim", *argv, "--duration", "0.05"], capsys)
        assert ran.code == 2 and f"concord: error: {line}" in ran.err, (argv, ran.err)


def test_a_trajectory_out_of_reach_is_counted_and_one_at_the_base_is_noted(here: Path,
                                                                            capsys: pytest.CaptureFixture) -> None:
    """Of six waypoints, 2-3 and 5 lie beyond the 4 cm of four straight arcs: the note names the farthest and
    counts them; a trajectory within 1 % of the robot's length of the base (metres read as cm) gets a note."""
    (here / "far.csv").write_text("0,3\n0,4.5\n0,5\n0,2\n4.2,0\n1,1\n")
    ran = run_main(["sim", "--trajectory", "far.csv", "--segments", "4", "--duration", "0.05"], capsys)
    assert "waypoint 3 of trajectory far.csv lies 5 cm from the base (the farthest of 3 of its 6 waypoints out of " \
           "reach: 2-3 and 5), beyond the 4 cm" in ran.err, ran.err
    (here / "metres.csv").write_text("0,0.035\n0.01,0.03\n")
    ran = run_main(["sim", "--trajectory", "metres.csv", "--duration", "0.05"], capsys)
    assert "every waypoint of trajectory metres.csv lies within 0.035 cm of the base, under 1% of the robot's 5 cm" \
           in ran.err, ran.err
    ran = run_main(["sim", "--trajectory", "far.csv", "--duration", "0.05"], capsys)
    assert "of the base" not in ran.err and "out of reach" not in ran.err  # five arcs reach all of it


def test_a_gain_bound_without_length_limits_says_whether_a_description_was_given(here: Path,
                                                                                 capsys: pytest.CaptureFixture) -> None:
    free = ROOT / "robots" / "free_base5.toml"  # a description with no length_limits
    ran = run_main(["gains", "--robot-file", str(free)], capsys)
    assert ran.code == EXIT_BAD_INPUT and "and the robot description free_base5 has no length_limits" in ran.err
    ran = run_main(["gains"], capsys)
    assert ran.code == EXIT_BAD_INPUT and "and the run has no robot description" in ran.err
    ran = run_main(["gains", "--robot-file", str(ROOT / "robots" / "soft5.toml")], capsys)
    assert ran.code == 0 and "the bound is the continuous-time law's; a run's Euler steps of dt = 0.01 s" in ran.out
