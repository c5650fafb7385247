"""The stop flag's waits (bus_config/node/proc.py): the timeout the kernel is asked for, and a flag set before.

That a signal wakes a wait is tests/system/test_bus.py's (2 000 signals into waits).
"""

from __future__ import annotations

import select
import signal
from collections.abc import Iterator
from typing import Any

import pytest

from bus_config.node import proc
from bus_config.node.proc import StopFlag


@pytest.fixture
def flag() -> Iterator[StopFlag]:
    """A flag without a backstop; the signal handlers it installs are put back after."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    stop = StopFlag(grace=None)
    yield stop
    stop.close()
    for sig, handler in saved.items():
        signal.signal(sig, handler)


class Recorded:
    """Stands in for a select call: what it was asked, and nothing ready."""

    def __init__(self) -> None:
        self.calls: list[tuple[Any, ...]] = []

    def select(self, r: list[int], w: list[int], x: list[int], timeout: float) -> tuple[list, list, list]:
        self.calls.append((tuple(r), timeout))
        return [], [], []

    def poller(self) -> Poller:
        return Poller(self.calls)


class Poller:
    """Stands in for ``select.poll()``."""

    def __init__(self, calls: list[tuple[Any, ...]]) -> None:
        self.calls = calls

    def register(self, fd: int, _events: int) -> None:
        self.calls.append(("register", fd))

    def poll(self, timeout: int) -> list:
        self.calls.append(("poll", timeout))
        return []


def test_a_wait_asks_for_its_timeout_to_the_microsecond(flag: StopFlag, monkeypatch: pytest.MonkeyPatch) -> None:
    """1.5 ms is 1.5 ms, not the 2 ms that poll's whole milliseconds make of it (a 500-Hz period's late fire)."""
    rec = Recorded()
    monkeypatch.setattr(proc.select, "select", rec.select)
    assert flag.wait(0.0015) is False
    assert flag.wait(-0.2) is False  # a due time already past: no wait at all
    fds = (flag._wake_r, flag._nudge_r)
    assert rec.calls == [(fds, 0.0015), (fds, 0.0)]


def test_a_descriptor_beyond_select_s_range_waits_in_whole_milliseconds(flag: StopFlag,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    rec = Recorded()
    monkeypatch.setattr(proc, "SELECT_FD_LIMIT", 0)
    monkeypatch.setattr(proc.select, "select", rec.select)
    monkeypatch.setattr(proc.select, "poll", rec.poller)
    assert flag.wait(0.0015) is False
    assert rec.calls == [("register", flag._wake_r), ("register", flag._nudge_r), ("poll", 2)]  # never early


def test_a_set_flag_returns_at_once(flag: StopFlag, monkeypatch: pytest.MonkeyPatch) -> None:
    flag.set()
    rec = Recorded()
    monkeypatch.setattr(proc.select, "select", rec.select)
    assert flag.wait(600.0) is True and rec.calls == []


def _readable(fd: int) -> bool:
    return bool(select.select([fd], [], [], 0.0)[0])


def test_a_nudge_ends_one_wait_and_stops_nothing(flag: StopFlag) -> None:
    """A nudge makes the wait's descriptor ready (the wait returns at once) and is spent by that wait; the flag
    stays unset, and the next wait waits again."""
    flag.nudge()
    flag.nudge()
    assert _readable(flag._nudge_r)
    assert flag.wait(30.0) is False
    assert not _readable(flag._nudge_r) and not flag


def test_stats_lines_are_strict_json(capsys: pytest.CaptureFixture[str]) -> None:
    """A non-finite figure goes out as null: strict parsers (``parse_constant`` refusing) read the line."""
    import json

    import numpy as np

    proc.emit_stats({"wall": float("inf"), "range": [[float("inf"), 0.0]], "rate": np.float64("nan"), "ok": 1.5})
    line = capsys.readouterr().err.strip()
    assert "Infinity" not in line and "NaN" not in line
    got = json.loads(line[len(proc.STATS_PREFIX):], parse_constant=lambda c: pytest.fail(f"non-strict {c}"))
    assert (got["wall"], got["range"], got["rate"], got["ok"]) == (None, [[None, 0.0]], None, 1.5)
