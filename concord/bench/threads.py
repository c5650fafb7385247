"""Where a run's CPU goes, thread by thread: ``concord bench realtime --threads``.

While a run goes, :class:`ThreadSampler` reads the run time of every thread of this process's
children twice (``/proc/PID/task/TID/schedstat``, nanoseconds on the CPU), with the times each thread
went to sleep of its own accord (``voluntary_ctxt_switches`` of its ``status``: each one a wake to
come), a window apart over the middle half of the run; :func:`thread_shares` sums each role's threads
by kind, in cores, and :func:`thread_wakes` their wakes a second:
the process's ``main`` thread, ``zenoh``'s own threads (named by zenoh's runtime) and the
other ``python`` threads (the subscriptions' pumps, zenoh-python's callbacks).  Roles are read
from each child's command line: ``plant``, ``agent``, ``leader`` (concord's, or the bare
loop's), else ``other`` (docs/bench_loop.md, "Beside the bare loop in realtime").
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable

PROC = "/proc"
START_S = 1.5  # s from a run's launch to its first tick, about (its processes' start and the mesh's)
Thread = tuple[str, str, int, int]  # a thread's role, kind, ns on the CPU and sleeps so far
Snapshot = dict[tuple[int, int], Thread]  # (pid, tid) -> the thread
ROLES = (("-m plant", "plant"), ("--role plant", "plant"), ("-m segment_agent", "agent"), ("--role agent", "agent"),
         ("-m tip_leader", "leader"), ("--role leader", "leader"))


def role_of(cmdline: str) -> str:
    """The role of a process by its command line (``plant``, ``agent``, ``leader`` or ``other``)."""
    for mark, role in ROLES:
        if mark in cmdline:
            return role
    return "other"


def kind_of(pid: int, tid: int, comm: str) -> str:
    """``main`` for the process's first thread, ``python`` for another Python thread, else ``zenoh``."""
    if tid == pid:
        return "main"
    return "python" if comm.startswith("python") or comm.startswith("Thread-") else "zenoh"


def _children(parent: int, proc: str) -> list[int]:
    """The PIDs of ``parent``'s living children."""
    pids = []
    for name in os.listdir(proc):
        if not name.isdigit():
            continue
        try:
            with open(f"{proc}/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == parent and fields[0] != "Z":  # a child not yet reaped runs no thread
            pids.append(int(name))
    return pids


def snapshot(parent: int, proc: str = PROC) -> Snapshot:
    """Every thread of ``parent``'s children now: its role, kind, run time and sleeps so far (threads that end
    while they are read are left out)."""
    out: Snapshot = {}
    for pid in _children(parent, proc):
        try:
            with open(f"{proc}/{pid}/cmdline", "rb") as f:
                role = role_of(f.read().replace(b"\0", b" ").decode(errors="replace"))
            tids = [int(t) for t in os.listdir(f"{proc}/{pid}/task")]
        except OSError:
            continue
        for tid in tids:
            try:
                with open(f"{proc}/{pid}/task/{tid}/comm") as f:
                    comm = f.read().strip()
                with open(f"{proc}/{pid}/task/{tid}/schedstat") as f:
                    ns = int(f.read().split()[0])
                with open(f"{proc}/{pid}/task/{tid}/status") as f:
                    sleeps = int(f.read().split("voluntary_ctxt_switches:", 1)[1].split()[0])
            except (OSError, ValueError, IndexError):
                continue
            out[(pid, tid)] = (role, kind_of(pid, tid, comm), ns, sleeps)
    return out


def _by_role(before: Snapshot, after: Snapshot, window: float, count: Callable[[Thread], int], unit: float
             ) -> dict[str, dict[str, float]]:
    """Each role's growth of a thread's ``count`` a second over ``window`` s (in ``unit``), by kind of thread
    (threads seen in both snapshots), and its sum as ``all``; roles with no thread in both are left out."""
    out: dict[str, dict[str, float]] = {}
    if window <= 0:
        return out
    for key, now in after.items():
        if key not in before:
            continue
        role_out = out.setdefault(now[0], {"main": 0.0, "python": 0.0, "zenoh": 0.0})
        role_out[now[1]] += (count(now) - count(before[key])) / unit / window
    for role_out in out.values():
        role_out["all"] = sum(role_out.values())
    return out


def thread_shares(before: Snapshot, after: Snapshot, window: float) -> dict[str, dict[str, float]]:
    """Each role's cores over ``window`` s by kind of thread, and their sum as ``all``."""
    return _by_role(before, after, window, lambda t: t[2], 1e9)


def thread_wakes(before: Snapshot, after: Snapshot, window: float) -> dict[str, dict[str, float]]:
    """Each role's wakes a second over ``window`` s (the times its threads went to sleep of their own accord: each
    waited for a message, a lock or a timer, and was woken for it) by kind of thread, and their sum as ``all``."""
    return _by_role(before, after, window, lambda t: t[3], 1.0)


class ThreadSampler:
    """Two snapshots of this process's children, ``after`` s and then ``window`` s later, on a thread of its own;
    :meth:`result` waits for it (an empty result if the run ended before the second)."""

    def __init__(self, after: float, window: float, take: Callable[[], Snapshot] | None = None,
                 wait: Callable[[float], bool] | None = None) -> None:
        self.after, self.window = after, window
        self._stop = threading.Event()
        self._take = take or (lambda: snapshot(os.getpid()))
        self._wait = wait or self._stop.wait
        self._shares: dict[str, dict[str, float]] = {}
        self._wakes: dict[str, dict[str, float]] = {}
        self._thread = threading.Thread(target=self._run, name="thread-sampler", daemon=True)

    def start(self) -> ThreadSampler:
        self._thread.start()
        return self

    def _run(self) -> None:
        if self._wait(self.after):
            return
        before = self._take()
        if self._wait(self.window):
            return
        after = self._take()
        self._shares = thread_shares(before, after, self.window)
        self._wakes = thread_wakes(before, after, self.window)

    def result(self) -> dict[str, dict[str, float]]:
        """The shares, once the run is over (the sampler is stopped if it is still waiting)."""
        self._stop.set()
        self._thread.join()
        return self._shares

    def wakes(self) -> dict[str, dict[str, float]]:
        """The wakes a second, once :meth:`result` has been had."""
        return self._wakes


def sampling_window(duration: float, start_s: float = START_S) -> tuple[float, float]:
    """When to sample a run of ``duration`` s, counted from its launch: the middle half of its ticks, from
    ``start_s`` (the processes' start) plus a quarter of the duration, for half of it."""
    return start_s + 0.25 * duration, 0.5 * duration
