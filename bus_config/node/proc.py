"""Process plumbing: stop signals, exit figures, a clean exit."""

from __future__ import annotations

import json
import math
import os
import select
import signal
import sys
from collections.abc import Callable
from typing import Any, NoReturn

from bus_config import defaults as D
from bus_config.node.text import strict_json

SELECT_FD_LIMIT = 1024  # FD_SETSIZE: select() takes descriptors below this


def wake_pipe() -> tuple[int, int]:
    """A pipe through which a signal handler wakes a waiter without taking a lock: (read end, write end), the
    write end non-blocking (see :func:`wake`)."""
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    return read_fd, write_fd


def wake(write_fd: int) -> None:
    """One byte into a wake pipe: a pipe full of bytes not yet read (its waiter is woken already) or a closed one
    changes nothing."""
    try:
        os.write(write_fd, b"!")
    except OSError:
        pass


class StopFlag:
    """Set by SIGTERM or SIGINT; the main loop checks it and shuts down cleanly.

    The first signal also arms a backstop: ``grace`` s later the kernel ends the
    process with SIGALRM's default action, even if a native call (a zenoh close)
    never returns.  A child whose launcher died gets SIGTERM (:func:`die_with_parent`)
    and so cannot outlive it by more than ``grace``.  ``grace=None``: no backstop.

    The handler runs on the main thread between two bytecodes, wherever that thread is, so it takes no
    lock: it sets a plain flag and writes a byte to a pipe that :meth:`wait` polls.  (It used to set a
    ``threading.Event``; caught inside ``Event.wait`` while the main thread held the Event's lock, it waited
    for that lock for good.)
    """

    def __init__(self, on_stop: Callable[[], None] | None = None, grace: float | None = D.NODE_STOP_GRACE) -> None:
        self._set = False
        self._wake_r, self._wake_w = wake_pipe()
        self._nudge_r, self._nudge_w = wake_pipe()  # ends one wait early, stops nothing (:meth:`nudge`)
        os.set_blocking(self._nudge_r, False)
        self.signal: int | None = None
        self._on_stop = on_stop
        self._grace = grace
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._handle)

    def _handle(self, signum: int, _frame: object) -> None:
        if self.signal is None and self._grace is not None:
            signal.signal(signal.SIGALRM, signal.SIG_DFL)
            signal.alarm(max(1, math.ceil(self._grace)))
        self.signal = signum
        self.set()
        if self._on_stop is not None:
            self._on_stop()

    def set(self) -> None:
        """Stop (from any thread, or the handler): the flag, and a byte that wakes every :meth:`wait`."""
        if not self._set:
            self._set = True
            wake(self._wake_w)  # never read: the pipe stays readable

    def nudge(self) -> None:
        """End the current or next :meth:`wait` early without stopping (another thread moved a timer earlier)."""
        wake(self._nudge_w)

    def __bool__(self) -> bool:
        return self._set

    def wait(self, timeout: float) -> bool:
        """Until stopped, nudged or ``timeout`` s have passed; whether stopped.

        To the microsecond (``select``): poll's whole milliseconds would fire a realtime plant's 2-ms period up
        to a millisecond late, half its period, which counts as a deadline miss.  A descriptor beyond
        ``select``'s range waits in poll's milliseconds, rounded up.
        """
        if not self._set:
            fds = [self._wake_r, self._nudge_r]
            if max(fds) < SELECT_FD_LIMIT:
                select.select(fds, [], [], max(0.0, timeout))
            else:
                poller = select.poll()
                for fd in fds:
                    poller.register(fd, select.POLLIN)
                poller.poll(max(0, math.ceil(timeout * 1000.0)))
            try:
                os.read(self._nudge_r, 4096)  # the nudges so far are spent
            except OSError:  # none (BlockingIOError), or closed
                pass
        return self._set

    def close(self) -> None:
        """Close the pipe (a process's one flag lives as long as the process; a test's many do not)."""
        for fd in (self._wake_r, self._wake_w, self._nudge_r, self._nudge_w):
            try:
                os.close(fd)
            except OSError:
                pass


def resource_usage() -> dict[str, float]:
    """CPU seconds used so far and peak resident memory of this process (its own image's)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"cpu_s": ru.ru_utime + ru.ru_stime, "max_rss_mb": peak_rss_mb(ru.ru_maxrss / 1024.0)}


def peak_rss_mb(fallback: float) -> float:
    """This image's peak resident memory, MB: ``VmHWM`` of /proc/self/status.

    ``ru_maxrss`` is no measure of a process started by another: Linux carries the peak of the
    forked copy of its parent into it at exec (a launcher of 60 MB made every child report 60 MB).
    ``fallback`` where /proc has no such line.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return fallback

def emit_stats(stats: dict[str, Any]) -> None:
    """Print the process's closing figures, with its CPU and peak RSS, as one ``STATS {json}`` line."""
    stats = {**stats, **resource_usage()}
    print(STATS_PREFIX + strict_json(stats, sort_keys=True, default=str), file=sys.stderr, flush=True)

def parse_stats(text: str) -> dict[str, Any] | None:
    """The last ``STATS`` line of a process's stderr, if any."""
    for line in reversed(text.splitlines()):
        if line.startswith(STATS_PREFIX):
            try:
                return json.loads(line[len(STATS_PREFIX):])
            except json.JSONDecodeError:
                return None
    return None

STATS_PREFIX = "STATS "

def exit_process(code: int) -> NoReturn:
    """Leave with ``code`` once the process's sessions are closed and its output is written.

    Skips the interpreter's teardown, which can abort (SIGABRT, "exception not
    rethrown") when it meets the zenoh binding's native threads, and so hide the
    exit code.  Use it only at the end of a ``__main__``: atexit hooks do not run.
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:  # None: started with that descriptor closed
                stream.flush()
        except (OSError, ValueError):  # a closed pipe (``concord ... | head``) or a closed stream
            pass
    os._exit(code)
