"""Test set-up for both lanes: the helpers in tests/support are importable; HOME is private for Rerun.

``tests/unit``: the unit lane, every core in one process on the loopback bus, no process started
(tests/unit/conftest.py enforces it).  ``tests/system``: spawned processes on real zenoh.
``tests/docker``: docker-compose on a real engine.  ``python -m pytest`` runs all three.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "support"))
os.environ.setdefault("CONCORD_LOG", "INFO")

from spawn import Procs


@pytest.fixture(autouse=True)
def stop_signals_put_back() -> Iterator[None]:
    """Each test finds the stop signals as pytest set them, and leaves them so: a process's main run in the test
    process (its StopFlag) or a launcher installs handlers for SIGINT and SIGTERM, and StopFlag's first signal
    arms SIGALRM; one left behind would take a later test's signal, or end the whole session by SIGALRM."""
    signals = (signal.SIGINT, signal.SIGTERM, signal.SIGALRM)
    saved = {sig: signal.getsignal(sig) for sig in signals}
    yield
    signal.alarm(0)
    for sig, handler in saved.items():
        signal.signal(sig, handler)


@pytest.fixture(scope="session")
def rerun_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """A private HOME for the rerun CLI, with analytics off."""
    home = tmp_path_factory.mktemp("rerun-home")
    env = {**os.environ, "HOME": str(home), "XDG_CONFIG_HOME": str(home / ".config"),
           "XDG_DATA_HOME": str(home / ".local"), "XDG_CACHE_HOME": str(home / ".cache")}
    subprocess.run([sys.executable, "-m", "rerun", "analytics", "disable"], env=env, capture_output=True, timeout=60)
    return env


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    """Processes a test starts, stopped (by PID) at its end."""
    p = Procs(tmp_path / "logs")
    try:
        yield p
    finally:
        p.stop_all()
