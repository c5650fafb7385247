"""Helpers for tests that start real processes: run the CLI, find children, clean up by PID."""

from __future__ import annotations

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


def run_cli(args: list[str], timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CONCORD, *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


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
