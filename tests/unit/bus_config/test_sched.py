"""The plant's realtime scheduling (bus_config/node/sched.py): the probe touches no thread of its caller (the
threads a child starts, and a refusal, are tried in processes: tests/system/test_sched.py)."""

from __future__ import annotations

import os
import threading
import types

import pytest

from bus_config.node import sched as sched_mod
from bus_config.node.sched import fifo_refusal, fifo_threads, refused, run_on_fifo


def test_the_probe_changes_no_thread_of_its_caller() -> None:
    if os.geteuid() != 0:
        pytest.skip("not root: SCHED_FIFO needs root (or CAP_SYS_NICE)")
    # the caller's threads as they were before the probe (its own thread may linger after; and some may be on
    # SCHED_FIFO already: zenoh's shared-memory watchdogs put themselves on it at priority 1)
    mine = [int(tid) for tid in os.listdir("/proc/self/task")]
    before = {tid: (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority) for tid in mine}
    assert fifo_refusal(3) is None
    after = {tid: (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority) for tid in mine}
    assert after == before and (os.SCHED_FIFO, 3) not in after.values()


# ---------------------------------------------------------------- found by a mutation campaign


class _FakeOs:
    """The few os calls bus_config.node.sched makes, on a made-up process: thread ids ``tids`` with their
    ``(policy, priority)`` in ``sched``; ``ended`` threads raise ProcessLookupError; ``refuse`` (an OSError)
    is raised by every sched_setscheduler.  Each sched_setscheduler is recorded with the calling thread."""

    SCHED_OTHER, SCHED_FIFO, SCHED_RR = 0, 1, 2

    def __init__(self, sched: dict[int, tuple[int, int]], ended: frozenset[int] = frozenset(),
                 refuse: OSError | None = None) -> None:
        self.sched, self.ended, self.refuse = dict(sched), ended, refuse
        self.calls: list[tuple[int, int, int, int]] = []  # (tid, policy, priority, caller's thread ident)
        self.path = types.SimpleNamespace(isdir=lambda p: p == sched_mod.TASKS)

    @staticmethod
    def sched_param(priority: int) -> types.SimpleNamespace:
        return types.SimpleNamespace(sched_priority=priority)

    def listdir(self, path: str) -> list[str]:
        assert path == sched_mod.TASKS
        return [str(t) for t in sorted(self.sched)]

    def sched_setscheduler(self, tid: int, policy: int, param: types.SimpleNamespace) -> None:
        self.calls.append((tid, policy, param.sched_priority, threading.get_ident()))
        if self.refuse is not None:
            raise self.refuse
        if tid in self.ended:
            raise ProcessLookupError(3, "No such process")
        self.sched[tid] = (policy, param.sched_priority)

    def sched_getscheduler(self, tid: int) -> int:
        if tid in self.ended:
            raise ProcessLookupError(3, "No such process")
        return self.sched[tid][0]

    def sched_getparam(self, tid: int) -> types.SimpleNamespace:
        if tid in self.ended:
            raise ProcessLookupError(3, "No such process")
        return types.SimpleNamespace(sched_priority=self.sched[tid][1])


def test_a_refusal_is_one_line_naming_the_priority_the_error_and_what_it_needs(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/design.md ("Realtime scheduling"): SCHED_FIFO needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least
    P: the probe's refusal names P, the OS's error (its strerror; the exception's type when it has none) and that;
    the probe asks for SCHED_FIFO at P, on a thread other than its caller's."""
    fake = _FakeOs({1: (0, 0)}, refuse=PermissionError(1, "Operation not permitted"))
    monkeypatch.setattr(sched_mod, "os", fake)
    line = fifo_refusal(7)
    assert line == ("the OS refused SCHED_FIFO at priority 7 (Operation not permitted): it needs root, CAP_SYS_NICE "
                    "or an RLIMIT_RTPRIO of at least 7")
    assert len(fake.calls) == 1 and fake.calls[0][:3] == (0, fake.SCHED_FIFO, 7)
    assert fake.calls[0][3] != threading.get_ident()  # tried on a thread of its own
    fake.refuse = OSError()  # no strerror: the exception's type instead
    assert fifo_refusal(7) == refused(7, "OSError") and "(OSError)" in refused(7, "OSError")


def test_a_probe_the_os_allows_is_no_refusal_and_changes_none_of_the_callers_threads(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Allowed: None; the only thread set is the probe's (tid 0: the calling thread, which is the probe)."""
    fake = _FakeOs({11: (0, 0), 12: (0, 0)})
    monkeypatch.setattr(sched_mod, "os", fake)
    assert fifo_refusal(5) is None
    assert [c[0] for c in fake.calls] == [0] and fake.calls[0][3] != threading.get_ident()
    assert fake.sched[11] == fake.sched[12] == (0, 0)


def test_an_os_without_sched_fifo_or_per_thread_tasks_is_refused_without_a_probe(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Either lack (no os.SCHED_FIFO, or no /proc/self/task) is the one "Linux only" line, and nothing is tried."""
    for lacks in ("SCHED_FIFO", "tasks"):
        fake = _FakeOs({1: (0, 0)})
        if lacks == "SCHED_FIFO":
            monkeypatch.delattr(_FakeOs, "SCHED_FIFO")
        else:
            fake.path = types.SimpleNamespace(isdir=lambda _p: False)
        monkeypatch.setattr(sched_mod, "os", fake)
        assert fifo_refusal(3) == "this OS offers no SCHED_FIFO for threads (Linux only)", lacks
        assert fake.calls == []
        monkeypatch.undo()


def test_run_on_fifo_puts_every_thread_on_fifo_skips_ended_ones_and_raises_a_refusal(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every thread listed gets SCHED_FIFO at P; one that ended meanwhile is skipped (the others still set); a
    refusal (PermissionError) is raised to the caller, not swallowed."""
    fake = _FakeOs({21: (0, 0), 22: (0, 0), 23: (0, 0)}, ended=frozenset({22}))
    monkeypatch.setattr(sched_mod, "os", fake)
    run_on_fifo(9)
    assert [c[:3] for c in fake.calls] == [(21, 1, 9), (22, 1, 9), (23, 1, 9)]
    assert fake.sched[21] == fake.sched[23] == (fake.SCHED_FIFO, 9) and fake.sched[22] == (0, 0)
    fake.refuse = PermissionError(1, "Operation not permitted")
    with pytest.raises(PermissionError):
        run_on_fifo(9)


def test_fifo_threads_counts_the_threads_on_fifo_at_exactly_that_priority_among_those_still_there(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``(on, total)``: on counts SCHED_FIFO at P only (not another priority, not SCHED_RR at P, not the default
    scheduler); total counts the threads read, without one that ended meanwhile."""
    fake = _FakeOs({1: (1, 4), 2: (1, 5), 3: (2, 4), 4: (0, 0), 5: (1, 4), 6: (1, 4)}, ended=frozenset({6}))
    monkeypatch.setattr(sched_mod, "os", fake)
    assert fifo_threads(4) == (2, 5)
    assert fifo_threads(5) == (1, 5)
    assert fifo_threads(99) == (0, 5)
