"""The launcher's stop signals: one stop, however many copies of it arrive at once (concord/launch/launcher.py)."""

from __future__ import annotations

import signal
import time
import types
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from fake_clock import FakeClock

from bus_config import defaults as D
from concord.cli.entry import EarlyStop
from concord.config import RunConfig
from concord.launch import launcher as launch_mod
from concord.launch.launcher import Launch, Launcher


@pytest.fixture
def clocked(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> tuple[Launcher, FakeClock]:
    clock = FakeClock(100.0)
    real = {name: getattr(time, name) for name in dir(time) if not name.startswith("_")}
    monkeypatch.setattr(launch_mod, "time", types.SimpleNamespace(**{**real, "monotonic": clock.monotonic}))
    return Launcher(RunConfig(), np.zeros((1, 3)), Launch(run_dir=tmp_path / "run")), clock


def test_a_copy_of_the_first_stop_signal_is_the_same_stop(clocked: tuple[Launcher, FakeClock]) -> None:
    """``timeout -s INT`` signals the launcher and then its process group: two SIGINTs at once are one Ctrl-C."""
    launcher, clock = clocked
    launcher._on_signal(signal.SIGINT, None)
    clock.now += 0.9 * D.SAME_STOP_S
    launcher._on_signal(signal.SIGINT, None)
    assert launcher.interrupted == signal.SIGINT and not launcher.hurry


def test_a_later_stop_signal_kills_what_is_still_closing(clocked: tuple[Launcher, FakeClock]) -> None:
    launcher, clock = clocked
    launcher._on_signal(signal.SIGTERM, None)
    clock.now += D.SAME_STOP_S
    launcher._on_signal(signal.SIGINT, None)
    assert launcher.hurry and launcher.interrupted == signal.SIGTERM  # the first one names the stop


class _Serving:
    """A recorder that serves until it is sent SIGTERM (the Popen surface ``Launcher._stop`` uses)."""

    def __init__(self) -> None:
        self.code: int | None = None
        self.signals: list[int] = []
        self.polls = 0

    def poll(self) -> int | None:
        self.polls += 1
        if self.polls > 100 and self.code is None:  # a launcher that would serve on for ever: it ends, and the
            self.code = 1  # test fails on what it asserts, not by hanging
        return self.code

    def send_signal(self, signum: int) -> None:
        self.signals.append(signum)

    def terminate(self) -> None:
        self.signals.append(signal.SIGTERM)
        self.code = -signal.SIGTERM

    def kill(self) -> None:
        self.code = -signal.SIGKILL

    def wait(self) -> int | None:
        return self.code


def test_a_ctrl_c_right_after_the_serving_line_ends_the_serving(monkeypatch: pytest.MonkeyPatch,
                                                                tmp_path: Path) -> None:
    """The line that invites the Ctrl-C comes once the handler that ends the serving is in: a Ctrl-C at once is
    that stop (the recorder is sent SIGTERM and the launcher returns the signal), not an interrupted run."""
    launcher = Launcher(RunConfig(), np.zeros((1, 3)), Launch(run_dir=tmp_path / "run", rerun="serve"))
    recorder = _Serving()
    launcher.children["recorder"] = types.SimpleNamespace(popen=recorder, killed_after_grace=False)
    monkeypatch.setattr(launcher, "served_url", lambda timeout=0.0: "http://127.0.0.1:9090/?url=x")
    said: list[str] = []

    def ctrl_c_as_it_is_said(line: str, url: str | None) -> None:
        said.append(line)
        signal.raise_signal(signal.SIGINT)  # the user's Ctrl-C, the moment the line is read

    monkeypatch.setattr(launcher, "_print_served", ctrl_c_as_it_is_said)
    before = signal.getsignal(signal.SIGINT)
    assert launcher.serve_until_stopped() == signal.SIGINT
    assert said and "Ctrl-C to stop" in said[0]
    assert signal.SIGTERM in recorder.signals and recorder.poll() is not None
    assert signal.getsignal(signal.SIGINT) is before  # the run's own handler is back



def _serving_launcher(tmp_path: Path) -> tuple[Launcher, _Serving]:
    launcher = Launcher(RunConfig(), np.zeros((1, 3)), Launch(run_dir=tmp_path / "run", rerun="serve"))
    recorder = _Serving()
    launcher.children["recorder"] = types.SimpleNamespace(popen=recorder, killed_after_grace=False, pid=2)
    return launcher, recorder


def test_the_run_keeps_the_stop_signals_while_its_recorder_serves_on(monkeypatch: pytest.MonkeyPatch,
                                                                     tmp_path: Path) -> None:
    """The run ends with its recorder serving: the launcher keeps SIGINT and SIGTERM (no Ctrl-C between the run
    and the serving goes to the command's earlier handler) until end_serving, which stops the recorder."""
    launcher, recorder = _serving_launcher(tmp_path)
    plant = _Serving()
    plant.code = 0  # it has ended the run
    launcher.children["plant"] = types.SimpleNamespace(popen=plant, killed_after_grace=False, pid=1)
    monkeypatch.setattr(launcher, "start", lambda: None)
    monkeypatch.setattr(launcher, "wait_plant", lambda progress=None: None)
    before = signal.getsignal(signal.SIGINT)
    launcher.run()
    assert signal.getsignal(signal.SIGINT) == launcher._on_signal and recorder.poll() is None  # it serves on
    signal.raise_signal(signal.SIGINT)  # a Ctrl-C now is the launcher's: it ends the serving
    assert launcher.interrupted == signal.SIGINT
    assert launcher.serve_until_stopped() == signal.SIGINT
    assert signal.SIGTERM in recorder.signals and signal.getsignal(signal.SIGINT) is before
    launcher.end_serving()  # again: nothing more to do
    assert signal.getsignal(signal.SIGINT) is before


def test_a_ctrl_c_as_a_served_runs_summary_is_made_keeps_the_runs_exit(monkeypatch: pytest.MonkeyPatch,
                                                                     tmp_path: Path) -> None:
    """The run is over (its children stopped, the recorder serving): a Ctrl-C while its summary is made ends the
    serving to come, and the exit is the run's own, not 128 + the signal."""
    import json

    launcher, recorder = _serving_launcher(tmp_path)
    plant = _Serving()
    plant.code = 0
    launcher.children["plant"] = types.SimpleNamespace(popen=plant, killed_after_grace=False, pid=1)
    launcher.result_path = tmp_path / "run" / "plant_result.json"  # (start() names it)
    launcher.result_path.write_text(json.dumps({"tips": [[0.0, 0.0, 0.0]]}))
    monkeypatch.setattr(launcher, "start", lambda: None)
    monkeypatch.setattr(launcher, "wait_plant", lambda progress=None: 0)

    def summary_with_a_ctrl_c(result: dict) -> dict:
        signal.raise_signal(signal.SIGINT)
        return {"converged": True}

    monkeypatch.setattr(launcher, "summary", summary_with_a_ctrl_c)
    try:
        assert launcher.run() == ({"converged": True}, 0)
        assert launcher.interrupted == signal.SIGINT and recorder.poll() is None  # for the serving: it ends it
        assert launcher.serve_until_stopped() == signal.SIGINT and signal.SIGTERM in recorder.signals
    finally:
        launcher.end_serving()


def test_a_stop_before_the_serving_line_ends_the_serving_without_it(monkeypatch: pytest.MonkeyPatch,
                                                                    tmp_path: Path) -> None:
    launcher, recorder = _serving_launcher(tmp_path)
    monkeypatch.setattr(launcher, "served_url", lambda timeout=0.0: "http://127.0.0.1:9090/?url=x")
    said: list[str] = []
    monkeypatch.setattr(launcher, "_print_served", lambda line, url: said.append(line))
    launcher.interrupted = signal.SIGTERM  # while the summary was printed
    assert launcher.serve_until_stopped() == signal.SIGTERM
    assert said == [] and signal.SIGTERM in recorder.signals


def test_end_serving_stops_a_recorder_still_serving(tmp_path: Path) -> None:
    """Every way out of concord up (cmd_up's finally) ends a serving recorder: it never outlives the command."""
    launcher, recorder = _serving_launcher(tmp_path)
    launcher.end_serving()
    assert recorder.signals == [signal.SIGCONT, signal.SIGTERM] and recorder.poll() is not None


class _SuiteRun:
    """A fault suite's launcher that runs nothing: each run's summary, and the stop it saw (``interrupted``)."""

    made: ClassVar[list[str]] = []
    stop_at_close: ClassVar[dict[str, int]] = {}
    failing: ClassVar[set[str]] = set()
    raising: ClassVar[set[str]] = set()

    def __init__(self, cfg: RunConfig, _waypoints: object, opts: Launch) -> None:
        self.name, self.opts, self.interrupted = cfg.name, opts, None
        _SuiteRun.made.append(cfg.name)

    def run(self) -> tuple[dict | None, int]:
        if self.name in _SuiteRun.raising:
            raise RuntimeError("the plant ran no tick: no segment agent joined within --start-timeout 30 s")
        self.interrupted = _SuiteRun.stop_at_close.get(self.name)
        return (None, 3) if self.name in _SuiteRun.failing else ({"final_error": 0.0}, 0)


@pytest.fixture
def three_runs(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> list[tuple[Path, RunConfig]]:
    from concord.faults import suite

    _SuiteRun.made, _SuiteRun.stop_at_close, _SuiteRun.failing, _SuiteRun.raising = [], {}, set(), set()
    monkeypatch.setattr(suite, "Launcher", _SuiteRun)
    monkeypatch.setattr(suite, "_tips_of", lambda launcher: np.zeros((1, 3)))
    monkeypatch.setattr(suite, "analyse", lambda cfg, *a: {"scenario": cfg.name, "faults": "", "status": "ok"})
    return [(tmp_path / f"{name}.toml", RunConfig(name=name)) for name in ("one", "two", "three")]


def _suite_stopped(tmp_path: Path, runs: list) -> Any:
    """The SuiteInterruptedError that ends the suite of ``runs`` (a failure, not pytest's own stop, if the
    KeyboardInterrupt escapes it)."""
    from concord.faults import suite

    try:
        suite.run_suite(tmp_path, tmp_path / "runs", suite=runs)
    except suite.SuiteInterruptedError as exc:
        return exc
    except KeyboardInterrupt:
        pytest.fail("the stop signal escaped the suite: no table of the runs so far")
    pytest.fail("the suite went on after the stop")


def test_a_ctrl_c_while_a_run_is_analysed_ends_the_suite_there(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                               three_runs: list) -> None:
    """Between two runs the launcher's handlers are not in: a Ctrl-C then (here as the second run is analysed) is
    the early handler's KeyboardInterrupt, and it still ends the suite with the runs so far, that run's row saying
    it was interrupted, and starts no more."""
    from concord.faults import suite

    def ctrl_c_in_two(cfg: RunConfig, *_a: object) -> dict:
        if cfg.name == "two":
            raise EarlyStop(signal.SIGINT)  # what concord's early handler raises at a Ctrl-C (concord/cli/entry.py)
        return {"scenario": cfg.name, "faults": "", "status": "ok"}

    monkeypatch.setattr(suite, "analyse", ctrl_c_in_two)
    stopped = _suite_stopped(tmp_path, three_runs)
    assert stopped.code == 128 + signal.SIGINT and _SuiteRun.made == ["one", "two"]
    assert stopped.partial is not None
    runs = stopped.partial["runs"]
    assert [(r["scenario"], r["status"]) for r in runs] == [("one", "ok"), ("two", "interrupted (exit 130)")]
    assert runs[1]["run_dir"] == str(tmp_path / "runs" / "two") and runs[1]["repair"] == D.REPAIR


def test_a_ctrl_c_as_the_next_run_is_set_up_gives_it_no_row(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                            three_runs: list) -> None:
    """A run that never started has no row: the table is of the runs that did."""
    from concord.faults import suite

    calls: list[int] = []

    def ctrl_c_at_the_second(specs: list[str], *_a: object) -> list:
        calls.append(1)
        if len(calls) == 2:
            raise EarlyStop(signal.SIGINT)
        return []

    monkeypatch.setattr(suite, "parse_faults", ctrl_c_at_the_second)
    stopped = _suite_stopped(tmp_path, three_runs)
    assert _SuiteRun.made == ["one"] and stopped.partial is not None
    assert [(r["scenario"], r["status"]) for r in stopped.partial["runs"]] == [("one", "ok")]


def test_a_stop_that_came_as_a_run_closed_ends_the_suite_after_that_run(tmp_path: Path, three_runs: list) -> None:
    """The run was whole (it has its summary and its row), but the stop was the user's: no later run starts."""

    _SuiteRun.stop_at_close = {"one": signal.SIGTERM}
    stopped = _suite_stopped(tmp_path, three_runs)
    assert stopped.code == 128 + signal.SIGTERM and _SuiteRun.made == ["one"]
    assert stopped.partial is not None
    assert [(r["scenario"], r["status"]) for r in stopped.partial["runs"]] == [("one", "ok")]


def test_a_suite_with_no_stop_runs_every_scenario(tmp_path: Path, three_runs: list) -> None:
    from concord.faults import suite

    result = suite.run_suite(tmp_path, tmp_path / "runs", suite=three_runs)
    assert _SuiteRun.made == ["one", "two", "three"] and [r["scenario"] for r in result["runs"]] == _SuiteRun.made


def test_a_failed_run_has_its_row_with_its_repair(tmp_path: Path, three_runs: list) -> None:
    """A run with no figures (it failed) keeps its place in the table, and the table names its repair."""
    from concord.faults import suite

    _SuiteRun.failing = {"two"}
    three_runs[1] = (three_runs[1][0], RunConfig(name="two", repair="bridge", faults=["kill:seg3@1s"]))
    result = suite.run_suite(tmp_path, tmp_path / "runs", suite=three_runs)
    failed = result["runs"][1]
    assert (failed["scenario"], failed["status"], failed["repair"]) == ("two", "failed (exit 3)", "bridge")
    assert "kill:seg3@1s, repair bridge" in suite.format_suite(result).splitlines()[2]


def test_a_run_that_cannot_be_made_is_a_failed_row_and_the_suite_goes_on(tmp_path: Path, three_runs: list,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """A run the launcher gives up on (its plant ran no tick) is one line and a failed row, not a traceback that
    loses the table; the runs after it are made."""
    from concord.faults import suite

    _SuiteRun.raising = {"two"}
    result = suite.run_suite(tmp_path, tmp_path / "runs", suite=three_runs)
    assert [(r["scenario"], r["status"]) for r in result["runs"]] == [
        ("one", "ok"), ("two", "failed (exit 3)"), ("three", "ok")]
    assert capsys.readouterr().err == ("concord: faults: two: the plant ran no tick: no segment agent joined within "
                                       "--start-timeout 30 s\n")
