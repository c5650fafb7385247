"""Helpers for tests that start real processes: run the CLI, find children, clean up by PID."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

CONCORD = [sys.executable, "-m", "concord"]


def pid_alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, IndexError, ProcessLookupError):
        return False


def read_pids(run_dir: Path) -> dict[str, int]:
    try:
        return json.loads((run_dir / "pids.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def kill_all(pids: dict[str, int] | list[int]) -> None:
    """SIGKILL every listed PID that is still alive (the test's own clean-up)."""
    for pid in pids.values() if isinstance(pids, dict) else pids:
        if pid_alive(pid):
            try:
                os.kill(pid, signal.SIGCONT)
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def last_json(stdout: str) -> dict:
    """The JSON object on the last line of stdout (the ``--json`` contract)."""
    return json.loads(stdout.strip().splitlines()[-1])


def run_dirs_of(args: list[str]) -> list[Path]:
    """The run directories a command line names: ``--run-dir DIR``, or each run under ``--run-root DIR``."""
    dirs: list[Path] = []
    for flag, value in itertools.pairwise(args):
        if flag == "--run-dir":
            dirs.append(Path(value))
        elif flag == "--run-root" and Path(value).is_dir():
            dirs.extend(d for d in Path(value).iterdir() if d.is_dir())
    return dirs


def run_cli(args: list[str], timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    """``concord ARGS`` to its end.  If it does not end (its timeout, an interrupt), it is killed and so is every
    process its runs listed in pids.json, by PID; a run that ended has reaped its own."""
    try:
        return subprocess.run([*CONCORD, *args], capture_output=True, text=True, timeout=timeout,
                              env={**os.environ, **(env or {})})
    except BaseException:
        for run_dir in run_dirs_of(args):
            kill_all(read_pids(run_dir))
        raise


class Up:
    """``concord up`` started in the background; stopped and cleaned up by PID on exit."""

    def __init__(self, args: list[str], run_dir: Path, *, own_group: bool = False) -> None:
        """``own_group``: in a process group of its own, as a shell runs a foreground job."""
        self.run_dir = run_dir
        self.proc = subprocess.Popen([*CONCORD, "up", *args, "--run-dir", str(run_dir)],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     process_group=0 if own_group else None)
        self.stdout = ""
        self.stderr = ""

    def wait_children(self, count: int, timeout: float = 60) -> dict[str, int]:
        """Wait until ``count`` children are listed and alive."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            pids = read_pids(self.run_dir)
            if len(pids) >= count and all(pid_alive(p) for p in pids.values()):
                return pids
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{count} children did not come up: {read_pids(self.run_dir)}")

    def wait_log(self, name: str, needle: str, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        path = self.run_dir / "logs" / f"{name}.log"
        while time.monotonic() < deadline:
            if path.exists() and needle in path.read_text(errors="replace"):
                return
            time.sleep(0.05)
        raise AssertionError(f"{needle!r} not in {path}")

    def wait(self, timeout: float = 600) -> int:
        self.stdout, self.stderr = self.proc.communicate(timeout=timeout)
        return self.proc.returncode

    def summary(self) -> dict:
        return last_json(self.stdout)

    def __enter__(self) -> Up:
        return self

    def __exit__(self, *_exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()
        kill_all(read_pids(self.run_dir))


def endpoint_of(run_dir: Path, timeout: float = 60.0) -> str:
    """The bus endpoint from ``<run_dir>/bus.json``, once the launcher has written it whole."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            return json.loads((run_dir / "bus.json").read_text())["endpoint"]
        except (OSError, ValueError, KeyError):
            time.sleep(0.05)
    raise AssertionError(f"no {run_dir}/bus.json within {timeout:g} s")


def wait_port(port: int, timeout: float = 60.0, host: str = "127.0.0.1") -> None:
    """Until something accepts TCP connections on ``port`` (a process's bus is open)."""
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on {host}:{port} after {timeout:g} s")


def require_tool(tool: str, why: str) -> str:
    """The path of ``tool``; a loud failure (not a skip) where it is missing: CI must not pass by skipping."""
    import shutil

    import pytest

    path = shutil.which(tool)
    if path is None:
        pytest.fail(f"{tool} is missing on this machine; {why} (install it: apt-get install {tool})")
    return path


def without_sys_nice() -> list[str]:
    """The command prefix that runs a child without CAP_SYS_NICE (dropped, and not to be regained) and with an
    RLIMIT_RTPRIO of 0: no way left to SCHED_FIFO."""
    prlimit = require_tool("prlimit", "the refused --rt-priority tests take RLIMIT_RTPRIO to 0 with it")
    setpriv = require_tool("setpriv", "the refused --rt-priority tests drop CAP_SYS_NICE with it")
    return [prlimit, "--rtprio=0", setpriv, "--inh-caps=-sys_nice", "--bounding-set=-sys_nice"]


def require_root(why: str) -> None:
    """Skip unless root (the prerequisite is absent, not broken); as root every tool must be there."""
    import pytest

    if os.geteuid() != 0:
        pytest.skip(f"not root: {why}")


class TipWatch:
    """A bus session that follows the plant's tip ticks (how far a run has come), for waiting on it."""

    def __init__(self, endpoint: str, profile: str = "peer", robot: str = "arm") -> None:
        from bus_config.transport.bus import Bus
        from bus_config.wire import codec

        self.tick = -1
        self.bus = Bus.open(profile, listen=[], connect=[endpoint], robot=robot, name="test-watch")

        def on_tip(_key: str, payload: bytes) -> None:
            try:
                msg = codec.decode("tip", payload)
            except codec.BadMessage:
                return
            self.tick = max(self.tick, msg.tick)

        self.bus.subscribe(self.bus.keys.tip(), on_tip)

    def wait_tick(self, tick: int, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while self.tick < tick:
            if time.monotonic() > deadline:
                raise AssertionError(f"the run did not reach tick {tick} within {timeout:g} s (at {self.tick})")
            time.sleep(0.02)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> TipWatch:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
