"""Start concord processes one by one for a test and end them by PID afterwards."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def wait_until(pred: Callable[[], object], timeout: float = 10.0, poll: float = 0.02) -> bool:
    """Poll ``pred`` until it is truthy or ``timeout`` s pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll)
    return bool(pred())


class Procs:
    """Processes started by one test; each one's stderr+stdout goes to ``<dir>/<name>.log``."""

    def __init__(self, log_dir: Path) -> None:
        self.dir = log_dir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: Sequence[str], env: dict[str, str] | None = None,
              prefix: Sequence[str] = ()) -> subprocess.Popen:
        """Start ``[*prefix, python, *argv]`` (``prefix`` e.g. ``ip netns exec NS``)."""
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT), **(env or {})}
        with open(self.dir / f"{name}.log", "wb") as log:
            proc = subprocess.Popen([*prefix, sys.executable, *argv], stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, env=full_env, cwd=ROOT)
        self.procs[name] = proc
        return proc

    def module(self, name: str, module: str, *args: str, env: dict[str, str] | None = None,
               prefix: Sequence[str] = ()) -> subprocess.Popen:
        return self.start(name, ["-m", module, *args], env=env, prefix=prefix)

    def log(self, name: str) -> str:
        path = self.dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def wait_log(self, name: str, needle: str, timeout: float = 20.0) -> bool:
        return wait_until(lambda: needle in self.log(name), timeout)

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(sig)
        proc.wait(timeout=10)

    def logs(self) -> str:
        """Every log, for an assertion message."""
        return "\n".join(f"--- {name}\n{self.log(name)[-3000:]}" for name in self.procs)

    def stop_all(self, grace: float = 5.0) -> None:
        """SIGTERM each live process by its PID, SIGKILL what is left after ``grace`` s."""
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
