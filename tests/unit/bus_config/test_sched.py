"""The plant's realtime scheduling (bus_config/node/sched.py): the probe touches no thread of its caller (the
threads a child starts, and a refusal, are tried in processes: tests/system/test_sched.py)."""

from __future__ import annotations

import os

import pytest

from bus_config.node.sched import fifo_refusal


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
