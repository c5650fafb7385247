"""The CLI and the processes as real processes: bad input is one line on stderr and exit 2 with no traceback, for
one case of each command family (the cases themselves run in process: tests/unit/concord/test_cli_input.py);
and what only a process shows: a broken pipe, a bus nobody answers, a plant alone, a stop signal, a read-only
mount."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from proc_helpers import require_root, require_tool, wait_port, without_sys_nice

from bus_config.transport.session import free_port

ROOT = Path(__file__).resolve().parents[2]
EXIT_BAD_INPUT = 2


def run(argv: list[str], cwd: Path, env: dict[str, str] | None = None,
        timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})})


def one_error_line(proc: subprocess.CompletedProcess, words: list[str]) -> str:
    assert proc.returncode == EXIT_BAD_INPUT, (proc.returncode, proc.stderr[-2000:])
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


@pytest.mark.parametrize(("argv", "env", "words"), [
    (["-m", "concord", "sim", "--gamma", "-0.5", "--json"], {}, ["gamma"]),
    (["-m", "concord", "up", "--segments", "0"], {}, ["segments"]),
    (["-m", "concord", "faults", "--run-root", ""], {}, ["--run-root", "empty"]),
    (["-m", "concord", "replay", "nosuch.mcap"], {}, ["nosuch.mcap"]),
    (["-m", "concord", "resim", "nosuch.mcap"], {}, ["nosuch.mcap"]),
    (["-m", "concord", "report", "nosuch.mcap", "--out", "figs"], {}, ["nosuch.mcap"]),
    (["-m", "concord", "creds", "--segments", "0", "--out", "c"], {}, ["--segments"]),
    (["-m", "concord", "bench", "loop", "--ticks", "0"], {}, ["--ticks"]),
    (["-m", "concord", "sim", "--no-such-flag"], {}, ["--no-such-flag"]),
    (["-m", "plant"], {"CONCORD_DT": "nan"}, ["CONCORD_DT='nan'", "--dt"]),
    (["-m", "segment_agent", "--index", "0"], {}, ["--index"]),
    (["-m", "tip_leader", "--gain", "-1"], {}, ["--gain"]),
    (["-m", "recorder"], {}, ["--out"]),
    (["-m", "bus_config.transport.router", "--listen", "tcp/127.0.0.1:notaport"], {}, ["port"]),
    (["-m", "concord.bench.bare", "--role", "plant", "--endpoint", "tcp/127.0.0.1:1", "--segments", "3",
      "--ticks", "0"], {}, ["--ticks"]),
], ids=["sim", "up", "faults", "replay", "resim", "report", "creds", "bench", "unknown-flag", "plant", "segment_agent",
        "tip_leader", "recorder", "router", "bench-bare"])
def test_bad_input_is_one_line_and_exit_2_in_a_real_process(tmp_path: Path, argv: list[str], env: dict,
                                                            words: list[str]) -> None:
    proc = run(argv, tmp_path, env)
    one_error_line(proc, words)
    assert proc.stdout.strip() == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written


def test_a_reader_that_leaves_early_ends_the_output_without_a_traceback(tmp_path: Path) -> None:
    """``concord sim | head -2`` sometimes ended in a BrokenPipeError traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "concord", "sim", "--duration", "0.5", "--json"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert proc.stdout is not None
        proc.stdout.close()  # the reader is gone before the summary is printed
        _out, err_bytes = proc.communicate(timeout=120)
        err = err_bytes.decode()
        assert proc.returncode == 141 and "Traceback" not in err, err
    finally:  # by its PID, whatever failed above
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def test_the_console_script_imports_nothing_of_concords_before_its_stop_handlers(tmp_path: Path) -> None:
    """Until ``entry`` installs its handlers, a Ctrl-C ends in the interpreter's traceback: the module the console
    script imports first loads nothing beyond the interpreter's own (no bus_config, numpy, zenoh or protobuf)."""
    probe = ("import sys; before = set(sys.modules); import concord.cli.entry; "
             "print(' '.join(sorted(set(sys.modules) - before)))")
    done = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr
    loaded = set(done.stdout.split())
    assert "concord.cli.entry" in loaded
    assert not {m for m in loaded if m.split(".")[0] in ("bus_config", "numpy", "zenoh", "google")}, loaded


def _sim_whose_stdout_fails(cwd: Path, **stdout: Any) -> list[str]:
    """``concord sim --json`` with its stdout given as ``stdout`` (subprocess.run's ``stdout`` or ``preexec_fn``):
    exit 3 with no traceback, asserted; its stderr's lines."""
    done = subprocess.run([sys.executable, "-m", "concord", "sim", "--duration", "0.5", "--json"], cwd=cwd,
                          stderr=subprocess.PIPE, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)},
                          **stdout)
    assert done.returncode == 3 and "Traceback" not in done.stderr, done.stderr
    return [ln for ln in done.stderr.splitlines() if ln.strip()]


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full, a file every write to fails")
def test_an_output_that_cannot_be_written_is_one_line_and_exit_3_not_a_traceback(tmp_path: Path) -> None:
    """``concord sim > file`` on a full disk: the run goes on to its end and says in one line that its output is
    lost, exit 3 (an output failed), where it ended in an OSError traceback with exit 1, the code of a run that
    did not converge."""
    with open("/dev/full", "w") as full:
        lines = _sim_whose_stdout_fails(tmp_path, stdout=full)
    assert lines == ["concord: error: cannot write to stdout (No space left on device); what this command printed "
                     "after that is lost"], lines


def test_a_command_started_with_its_stdout_closed_says_so_in_one_line(tmp_path: Path) -> None:
    """``concord sim >&-``: Python starts with no ``sys.stdout``; the command runs, says in one line that its output
    went nowhere, and exits 3, where it ended in an AttributeError traceback (and ``up`` left its run directory
    claimed)."""
    lines = _sim_whose_stdout_fails(tmp_path, preexec_fn=lambda: os.close(1))
    assert lines == ["concord: error: cannot write to stdout (it is closed); what this command printed after that "
                     "is lost"], lines


def test_a_process_that_cannot_reach_its_router_says_so_in_one_line(tmp_path: Path) -> None:
    """A client with no router to connect to: one line naming the bus, exit 2, not zenoh's traceback."""
    port = free_port()  # nobody listens on it
    proc = run(["-m", "segment_agent", "--index", "1", "--profile", "client", "--connect", f"tcp/127.0.0.1:{port}"],
               tmp_path)
    line = one_error_line(proc, ["cannot open the bus", str(port)])
    assert ".rs:" not in line  # zenoh's Rust source location is left out


def test_a_plant_nobody_joins_runs_nothing_and_says_why(tmp_path: Path) -> None:
    """A plant alone on its bus (the others not pointed at it): no run, exit 3, and the line names the fix.
    It used to run every tick with nobody in control and report ``ok``."""
    result = tmp_path / "result.json"
    done = run(["-m", "plant", "--segments", "2", "--start-timeout", "1", "--listen", f"tcp/127.0.0.1:{free_port()}",
                "--result", str(result)], ROOT)
    assert done.returncode == 3, done.stderr
    assert "no segment agent joined within 1 s" in done.stderr and "--connect" in done.stderr, done.stderr
    assert "start:" not in done.stderr and "Traceback" not in done.stderr
    saved = json.loads(result.read_text())
    assert saved["status"] == "no_agents" and saved["ticks"] == 0 and saved["tips"] == []


def test_a_plant_given_a_segment_length_beside_a_robot_description_says_it_is_left_out(tmp_path: Path) -> None:
    """``concord sim`` notes it; the plant started by hand said nothing and took the description's lengths."""
    done = run(["-m", "plant", "--robot-file", str(ROOT / "robots" / "soft5.toml"), "--segment-length", "2",
                "--start-timeout", "1", "--listen", f"tcp/127.0.0.1:{free_port()}"], ROOT)
    assert done.returncode == 3, done.stderr  # no agent joined: the run did not happen, as above
    assert "--segment-length: left out: the robot description" in done.stderr, done.stderr


def test_a_plant_that_starts_without_some_agents_says_which(procs, tmp_path: Path) -> None:
    """Agent 1 of 2 and no leader: the plant starts after --start-timeout with segment 2 held still, and its
    result names what was missing (``concord up`` printed ``ok`` and nothing about it).  The timeout leaves
    agent 1 room to join on a loaded machine: it starts first, and keeps trying the plant's endpoint until the
    plant listens, so the start timeout is not a race with a Python start."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result = tmp_path / "result.json"
    procs.module("seg1", "segment_agent", "--index", "1", "--connect", endpoint)
    assert procs.wait_log("seg1", "up:", 120), procs.logs()
    plant = procs.module("plant", "plant", "--segments", "2", "--start-timeout", "15", "--duration", "0.05",
                         "--cmd-timeout", "0.2", "--listen", endpoint, "--result", str(result))
    assert plant.wait(timeout=120) == 0, procs.logs()
    assert "starting without segments [2] and the leader" in procs.log("plant"), procs.logs()
    saved = json.loads(result.read_text())
    assert saved["start_missing"] == [2] and saved["start_without_leader"] is True and saved["ticks"] == 5


def test_a_plant_asked_to_stop_exits_128_plus_the_signal_not_the_failed_run_code(procs, tmp_path: Path) -> None:
    """``docker-compose down`` stops the plant with SIGTERM: that is no failed run (exit 3), as it showed.
    The signal goes once its bus listens (its stop handler is in place before the bus opens)."""
    port = free_port()
    plant = procs.module("plant", "plant", "--segments", "2", "--listen", f"tcp/127.0.0.1:{port}", "--result",
                         str(tmp_path / "r.json"))
    wait_port(port)  # its bus is open: it waits for agents
    plant.send_signal(signal.SIGTERM)
    assert plant.wait(timeout=60) == 128 + signal.SIGTERM, procs.log("plant")
    assert json.loads((tmp_path / "r.json").read_text())["status"] == "stopped"


def test_a_run_dir_on_a_read_only_mount_says_so(tmp_path: Path) -> None:
    """It said 'permission denied', which sends a user after the wrong fix (as root even that is false)."""
    require_root("a read-only bind mount needs root")
    mount = require_tool("mount", "the read-only run directory test makes a bind mount")
    src, mnt = tmp_path / "src", tmp_path / "mnt"
    src.mkdir()
    mnt.mkdir()
    bind = subprocess.run([mount, "--bind", str(src), str(mnt)], capture_output=True, text=True)
    assert bind.returncode == 0, f"root, but mount --bind failed: {bind.stderr.strip()}"
    try:
        ro = subprocess.run([mount, "-o", "remount,bind,ro", str(mnt)], capture_output=True, text=True)
        assert ro.returncode == 0, f"root, but the read-only remount failed: {ro.stderr.strip()}"
        one_error_line(run(["-m", "concord", "up", "--run-dir", str(mnt), "--duration", "0.1"], tmp_path),
                       ["--run-dir", "read-only file system"])
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_rt_priority_the_os_refuses_is_one_line_and_exit_2_with_nothing_made(tmp_path: Path) -> None:
    """Without CAP_SYS_NICE (dropped from the process and what it may regain) SCHED_FIFO is refused: concord up says
    so on one line before anything starts, makes no run directory, and the plant alone refuses the same way."""
    require_root("dropping a capability needs it first")
    drop = [*without_sys_nice(), sys.executable]
    run_dir = tmp_path / "run"
    for argv, who in ((["-m", "concord", "up", "--mode", "realtime", "--rt-priority", "10", "--run-dir",
                        str(run_dir)], "concord: error: --rt-priority 10"),
                      (["-m", "plant", "--rt-priority", "10"], "plant: error: --rt-priority")):
        proc = subprocess.run([*drop, *argv], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
        line = one_error_line(proc, ["SCHED_FIFO", "Operation not permitted", "CAP_SYS_NICE"])
        assert line.startswith(who), line
    assert not run_dir.exists()
