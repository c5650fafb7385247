"""Process plumbing shared by every concord process: logging, signals, serial handling, exit stats."""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import json
import logging
import math
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

STATS_PREFIX = "STATS "


def setup_logging(name: str, level: str | None = None) -> logging.Logger:
    """Log to stderr as ``<name>: LEVEL message``; level from CONCORD_LOG (default INFO)."""
    die_with_parent()
    level = (level or os.environ.get("CONCORD_LOG", "INFO")).upper()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"{name}: %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    known = level in LOG_LEVELS
    root.setLevel(getattr(logging, level) if known else logging.INFO)
    log = logging.getLogger(name)
    if not known:
        log.warning("CONCORD_LOG=%s is not a level (%s); logging at INFO", level[:20], ", ".join(LOG_LEVELS))
    return log


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


class ProcessArgumentParser(argparse.ArgumentParser):
    """A process's flags: bad input, on the command line or in the environment variable behind a
    default, is one line on stderr and exit 2 (no usage dump, no traceback).

    Defaults are given as strings (:meth:`env`), so argparse converts them with the flag's
    ``type`` like a command-line value; their ``choices`` are checked here too.  An error in a
    value that came from the environment names the variable (:meth:`origin`), not only the flag.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.env_of: dict[str, str] = {}  # flag -> the environment variable behind its default
        self._given: list[str] = []  # the command line's option words, as typed (maybe abbreviated)

    def env(self, flag: str, var: str, default: str | None = None) -> str | None:
        """The default of ``flag``: ``$var`` if set and not empty, else ``default``."""
        self.env_of[flag] = var
        return os.environ.get(var) or default

    def origin(self, flag: str) -> str:
        """How an error names ``flag``'s value: the flag, or the variable it came from."""
        var = self.env_of.get(flag)
        typed = any(flag.startswith(word) for word in self._given)
        if var is None or typed or not os.environ.get(var):
            return flag
        return f"{var}={os.environ[var][:40]!r} (environment, for {flag})"

    def error(self, message: str) -> NoReturn:
        named = re.match(r"argument ([-\w/]+): ", message)  # argparse names a flag as "-x/--xx"
        for flag in named.group(1).split("/") if named else ():
            if self.origin(flag) != flag:  # the bad value came from the environment
                message = f"{self.origin(flag)}: {message[named.end():]}"
                break
        self.exit(2, f"{self.prog}: error: {message}\n")

    def parse_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                   namespace: argparse.Namespace | None = None) -> argparse.Namespace:
        words = list(sys.argv[1:] if args is None else args)
        self._given = [w.split("=", 1)[0] for w in words if w.startswith("--") and len(w) > 2]
        parsed = super().parse_args(words, namespace)
        for action in self._actions:
            value = getattr(parsed, action.dest, None)
            if action.choices is not None and value is not None and value not in action.choices:
                self.error(f"argument {'/'.join(action.option_strings)}: invalid choice: {value!r} "
                           f"(choose from {', '.join(map(str, action.choices))})")
        return parsed


def keep_earlier(path: str | os.PathLike[str]) -> str | None:
    """A file of an earlier run at ``path`` is moved aside, not written over; returns where it went.

    ``run.mcap`` becomes ``run.<its mtime, YYYYmmdd-HHMMSS>.mcap`` (with ``-2``, ``-3``, ... if taken):
    a second ``docker-compose up`` on the same runs directory used to replace the first run's files.
    """
    if not os.path.isfile(path) or os.path.getsize(path) == 0:
        return None
    if in_use(path):  # a live run's file: moving it would leave that run writing under another name
        raise OSError(errno.EBUSY, "another process is writing it", os.fspath(path))
    stem, ext = os.path.splitext(os.fspath(path))
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(os.path.getmtime(path)))
    target, n = f"{stem}.{stamp}{ext}", 1
    while os.path.exists(target):
        n += 1
        target = f"{stem}.{stamp}-{n}{ext}"
    os.rename(path, target)
    return target


def hold_lock(fd: int) -> None:
    """Hold an exclusive advisory lock on the open file ``fd`` until it is closed (see :func:`in_use`)."""
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


def in_use(path: str | os.PathLike[str]) -> bool:
    """Whether another process holds :func:`hold_lock` on the file at ``path`` (a recorder writing it)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)
    return False


def write_atomically(path: str | os.PathLike[str], text: str) -> None:
    """``path`` holds ``text`` whole or is as it was: written beside it, then renamed over it.

    Raises OSError (a full disk, say) with nothing half-written left behind.
    """
    tmp = f"{os.fspath(path)}.tmp-{os.getpid()}"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


STOP_GRACE_S = 30.0  # after a stop signal, the kernel ends a process whose shutdown hangs this long


class StopFlag:
    """Set by SIGTERM or SIGINT; the main loop checks it and shuts down cleanly.

    The first signal also arms a backstop: ``grace`` s later the kernel ends the
    process with SIGALRM's default action, even if a native call (a zenoh close)
    never returns.  A child whose launcher died gets SIGTERM (:func:`die_with_parent`)
    and so cannot outlive it by more than ``grace``.  ``grace=None``: no backstop.
    """

    def __init__(self, on_stop: Callable[[], None] | None = None, grace: float | None = STOP_GRACE_S) -> None:
        self._event = threading.Event()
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
        self._event.set()
        if self._on_stop is not None:
            self._on_stop()

    def set(self) -> None:
        self._event.set()

    def __bool__(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)


class Serial:
    """Run bus callbacks one at a time, right on the zenoh thread that delivered them.

    The hot path of a lockstep round then costs no thread hand-off; the lock
    keeps the process logic single-threaded all the same.
    """

    def __init__(self, handle: Callable[[str, Any], None], wakes: Callable[[str], bool] | None = None) -> None:
        self._handle = handle
        self._wakes = wakes
        self.lock = threading.Lock()
        #: With ``wakes``: notified after each handled item of a kind that ``wakes(kind)`` approves;
        #: wait on it with ``lock`` held.  Without, nobody waits and nothing is notified.
        self.wake = threading.Condition(self.lock)

    def put(self, kind: str, item: Any) -> None:
        with self.lock:
            self._handle(kind, item)
            if self._wakes is not None and self._wakes(kind):
                self.wake.notify_all()

    def run_if_free(self, fn: Callable[[], Any], timeout: float) -> bool:
        """Run ``fn`` under the lock if it can be had within ``timeout`` s; False if not.

        A main thread's periodic chore uses this, so that a callback stuck in zenoh while it holds
        the lock cannot keep the main thread from seeing a stop signal and leaving cleanly.
        """
        if not self.lock.acquire(timeout=timeout):
            return False
        try:
            fn()
        finally:
            self.lock.release()
        return True

    def feeder(self, kind: str) -> Callable[[str, bytes], None]:
        """A bus callback that handles ``(key, payload)`` as ``kind``."""
        lock, handle, wake, wakes = self.lock, self._handle, self.wake, self._wakes

        def feed(key: str, payload: bytes) -> None:
            with lock:
                handle(kind, (key, payload))
                if wakes is not None and wakes(kind):
                    wake.notify_all()

        return feed


def install_delay_hook(bus: Any, name: str) -> None:
    """Fault injection: on SIGUSR1, set the bus's outgoing delay from ``$CONCORD_FAULT_DIR/<name>.delay``.

    With no fault the hook is never called and publishing pays nothing.
    """
    fault_dir = os.environ.get("CONCORD_FAULT_DIR")
    if not fault_dir:
        return
    log = logging.getLogger(name)

    def on_usr1(_signum: int, _frame: object) -> None:
        try:
            seconds = float(open(os.path.join(fault_dir, f"{name}.delay")).read())
        except (OSError, ValueError) as exc:
            log.warning("delay fault: cannot read the delay (%s)", exc)
            return
        if not (seconds >= 0.0 and seconds < 3600.0):
            log.warning("delay fault: %r s refused", seconds)
            return
        bus.set_delay(seconds)
        log.warning("delay fault: outgoing messages held back %.3f s", seconds)

    signal.signal(signal.SIGUSR1, on_usr1)


def resource_usage() -> dict[str, float]:
    """CPU seconds used so far and peak resident memory of this process."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"cpu_s": ru.ru_utime + ru.ru_stime, "max_rss_mb": ru.ru_maxrss / 1024.0}


def emit_stats(stats: dict[str, Any]) -> None:
    """Print the process's closing figures, with its CPU and peak RSS, as one ``STATS {json}`` line."""
    stats = {**stats, **resource_usage()}
    print(STATS_PREFIX + json.dumps(stats, sort_keys=True, default=str), file=sys.stderr, flush=True)


def parse_stats(text: str) -> dict[str, Any] | None:
    """The last ``STATS`` line of a process's stderr, if any."""
    for line in reversed(text.splitlines()):
        if line.startswith(STATS_PREFIX):
            try:
                return json.loads(line[len(STATS_PREFIX):])
            except json.JSONDecodeError:
                return None
    return None


def exit_process(code: int) -> NoReturn:
    """Leave with ``code`` once the process's sessions are closed and its output is written.

    Skips the interpreter's teardown, which can abort (SIGABRT, "exception not
    rethrown") when it meets the zenoh binding's native threads, and so hide the
    exit code.  Use it only at the end of a ``__main__``: atexit hooks do not run.
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (``concord ... | head``) or a closed stream
            pass
    os._exit(code)


def die_with_parent() -> None:
    """Started by a launcher (``CONCORD_PARENT_PID``): get SIGTERM when it dies, so no orphan survives.

    Called by the child itself at start-up (Linux ``PR_SET_PDEATHSIG``); a launcher
    that is already gone makes the child exit at once.
    """
    parent = os.environ.get("CONCORD_PARENT_PID")
    if not parent:
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):
        sys.exit(0)
