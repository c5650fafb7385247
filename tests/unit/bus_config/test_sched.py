"""The plant's realtime scheduling (bus_config/node/sched.py): the probe touches no thread of its caller (the
threads a child starts, and a refusal, are tried in processes: tests/system/test_sched.py)."""

from __future__ import annotations

import os

import pytest

from bus_config.node.sched import fifo_refusal, fifo_threads


def test_the_probe_changes_no_thread_of_its_caller() -> None:
    if os.geteuid() != 0:
        pytest.skip("not root: SCHED_FIFO needs root (or CAP_SYS_NICE)")
    assert fifo_refusal(3) is None
    assert os.sched_getscheduler(0) == os.SCHED_OTHER and fifo_threads(3)[0] == 0
