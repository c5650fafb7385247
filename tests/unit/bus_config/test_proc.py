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


# ---------------------------------------------------------------------- edges


def test_a_wake_into_a_full_or_closed_pipe_changes_nothing() -> None:
    """A signal handler must never block nor raise: a pipe full of bytes not yet read (its waiter is woken
    already) takes no more, and one with no reader left is ignored (bus_config/node/proc.py ``wake``)."""
    import os

    r, w = proc.wake_pipe()
    try:
        for _ in range(70_000):  # more than a Linux pipe's 64 KiB
            proc.wake(w)
        assert _readable(r)
    finally:
        os.close(r)
        os.close(w)
    r, w = proc.wake_pipe()
    os.close(r)  # no reader left: the write fails (EPIPE), which the handler must swallow
    try:
        proc.wake(w)
    finally:
        os.close(w)


def test_the_first_stop_signal_arms_the_backstop_once_and_every_signal_stops(monkeypatch: pytest.MonkeyPatch) -> None:
    """StopFlag's handler: the first signal arms SIGALRM ``grace`` s later (whole seconds, at least 1), a second
    does not re-arm it; the flag is set, the signal is named and ``on_stop`` runs."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    alarms: list[int] = []
    monkeypatch.setattr(proc.signal, "alarm", alarms.append)
    monkeypatch.setattr(proc.signal, "signal", lambda sig, handler: None)  # no handler is really installed
    called: list[bool] = []
    stop = StopFlag(on_stop=lambda: called.append(True), grace=0.2)
    try:
        stop._handle(signal.SIGTERM, None)
        stop._handle(signal.SIGINT, None)
        assert alarms == [1] and bool(stop) and stop.signal == signal.SIGINT and called == [True, True]
        assert _readable(stop._wake_r)
    finally:
        stop.close()
        for sig, handler in saved.items():
            signal.signal(sig, handler)


def test_setting_the_flag_twice_writes_one_byte(flag: StopFlag) -> None:
    """The wake pipe is never read: one byte keeps it readable for every wait, so a second set adds none."""
    import os

    flag.set()
    flag.set()
    assert os.read(flag._wake_r, 64) == b"!"


def test_a_descriptor_at_select_s_limit_is_beyond_its_range(flag: StopFlag, monkeypatch: pytest.MonkeyPatch) -> None:
    """select() takes descriptors *below* FD_SETSIZE: one equal to it waits in poll's milliseconds, rounded up."""
    rec = Recorded()
    monkeypatch.setattr(proc, "SELECT_FD_LIMIT", max(flag._wake_r, flag._nudge_r))
    monkeypatch.setattr(proc.select, "select", rec.select)
    monkeypatch.setattr(proc.select, "poll", rec.poller)
    assert flag.wait(0.0012) is False
    assert rec.calls[-1] == ("poll", 2)  # 1.2 ms is 2 whole ms, never 1: a wait never ends early


def test_peak_rss_is_vmhwm_in_mb_or_the_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    import io

    monkeypatch.setattr(proc, "open", lambda *a, **k: io.StringIO("Name:\tx\nVmHWM:\t  2048 kB\n"), raising=False)
    assert proc.peak_rss_mb(7.0) == 2.0
    monkeypatch.setattr(proc, "open", lambda *a, **k: io.StringIO("Name:\tx\n"), raising=False)
    assert proc.peak_rss_mb(7.0) == 7.0


def test_cpu_seconds_are_user_and_system_time(monkeypatch: pytest.MonkeyPatch) -> None:
    import resource
    from types import SimpleNamespace

    monkeypatch.setattr(resource, "getrusage", lambda who: SimpleNamespace(ru_utime=1.25, ru_stime=0.5, ru_maxrss=0))
    assert proc.resource_usage()["cpu_s"] == 1.75


def test_parse_stats_takes_the_last_stats_line_and_a_garbled_one_is_none() -> None:
    """A process writes one STATS line on exit; a restarted one's log holds two: the last is its figures."""
    text = 'log\nSTATS {"n": 1}\nmore\nSTATS {"n": 2}\nend\n'
    assert proc.parse_stats(text) == {"n": 2}
    assert proc.parse_stats('STATS {"n": 1}\nSTATS {garbled\n') is None  # not the earlier run's
    assert proc.parse_stats("no figures\n") is None


def test_a_zero_grace_still_arms_a_one_second_backstop(monkeypatch: pytest.MonkeyPatch) -> None:
    """alarm(0) would cancel the alarm: a grace of 0 s arms the shortest backstop there is, 1 s."""
    alarms: list[int] = []
    monkeypatch.setattr(proc.signal, "alarm", alarms.append)
    monkeypatch.setattr(proc.signal, "signal", lambda sig, handler: None)
    stop = StopFlag(grace=0.0)
    try:
        stop._handle(signal.SIGTERM, None)
    finally:
        stop.close()
    assert alarms == [1]
