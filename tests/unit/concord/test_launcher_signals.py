"""The launcher's stop signals: one stop, however many copies of it arrive at once (concord/launch/launcher.py)."""

from __future__ import annotations

import signal
import time
import types
from pathlib import Path

import numpy as np
import pytest
from fake_clock import FakeClock

from bus_config import defaults as D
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
