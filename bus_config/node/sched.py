"""A node's threads on realtime scheduling (Linux SCHED_FIFO), so that a realtime plant's period starts on time.

On the default scheduler a plant that wakes for its period can wait behind the agents it
drives, which share the cores; on SCHED_FIFO it runs as soon as it is runnable
(docs/design.md, "Realtime scheduling"; the A/B in docs/bench_loop.md).  Threads started
after :func:`run_on_fifo` (zenoh's, the runtime's) inherit the policy.
"""

from __future__ import annotations

import os
import threading

TASKS = "/proc/self/task"  # one entry per thread of this process (Linux)


def _threads() -> list[int]:
    """The thread ids of this process."""
    return [int(tid) for tid in os.listdir(TASKS)]


def fifo_refusal(priority: int) -> str | None:
    """Why this process may not run a thread on SCHED_FIFO at ``priority`` (None: it may), as one line.

    Tried on a thread started for it alone, which then ends: the caller's own threads keep their scheduling.
    """
    if not hasattr(os, "SCHED_FIFO") or not os.path.isdir(TASKS):
        return "this OS offers no SCHED_FIFO for threads (Linux only)"
    why: list[str] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:
            why.append(exc.strerror or type(exc).__name__)

    probe = threading.Thread(target=attempt, name="fifo-probe", daemon=True)
    probe.start()
    probe.join()
    return refused(priority, why[0]) if why else None


def refused(priority: int, why: str) -> str:
    """The one line that says the OS refused SCHED_FIFO at ``priority`` (``why``: its error) and what it needs."""
    return (f"the OS refused SCHED_FIFO at priority {priority} ({why}): it needs root, CAP_SYS_NICE or an "
            f"RLIMIT_RTPRIO of at least {priority}")


def run_on_fifo(priority: int) -> None:
    """Every thread of this process on SCHED_FIFO at ``priority``; the threads it starts later inherit it.

    Raises OSError when the OS refuses (see :func:`fifo_refusal`).
    """
    param = os.sched_param(priority)
    for tid in _threads():
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        except ProcessLookupError:  # the thread ended meanwhile
            continue


def fifo_threads(priority: int) -> tuple[int, int]:
    """``(threads on SCHED_FIFO at priority, threads)`` of this process now."""
    on = total = 0
    for tid in _threads():
        try:
            fifo = os.sched_getscheduler(tid) == os.SCHED_FIFO and os.sched_getparam(tid).sched_priority == priority
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        total += 1
        on += fifo
    return on, total
