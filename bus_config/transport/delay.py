"""The delay fault: a node's outgoing messages held back, installed only in a fault run (docs/design.md, "Faults").

This kernel has no netem, so ``concord up --fault delay:segN=50ms@...`` delays in
the node itself: a launched child with ``CONCORD_FAULT_DIR`` set installs
:func:`install_delay_hook`; on SIGUSR1 it reads ``<dir>/<name>.delay`` and from
then on every publication of its runtime goes through a :class:`Delayer`, which
sends each payload that many seconds late, in order.  Without a fault run none
of this is installed, and a publication is a plain zenoh put.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from bus_config import defaults as D
from bus_config.defaults import MAX_DELAY
from bus_config.node.proc import wake, wake_pipe

Payload = bytes | bytearray | memoryview
Send = Callable[[Payload], Any]



class Delayer:
    """Sends queued payloads ``delay`` seconds late, in order: from a background thread, or by :meth:`send_due`.

    ``clock``: the time :meth:`submit` stamps and :meth:`send_due` compares against (monotonic s).
    ``threaded=False`` starts no thread: the caller calls :meth:`send_due` (a test on its own clock).
    """

    def __init__(self, delay: float, on_error: Callable[[str, BaseException], None], *,
                 clock: Callable[[], float] = time.monotonic, threaded: bool = True) -> None:
        self.delay = delay
        self._on_error = on_error
        self._clock = clock
        self._cond = threading.Condition()
        self._queue: deque[tuple[float, Callable[[Payload], Any], Payload]] = deque()
        self._last_due = -math.inf
        self._closed = False
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="concord-bus-delay", daemon=True)
            self._thread.start()

    def _send(self, send: Callable[[Payload], Any], payload: Payload) -> None:
        try:
            send(payload)
        except Exception as exc:  # a closed session must not kill the thread
            self._on_error("delayed put", exc)

    def submit(self, send: Callable[[Payload], Any], payload: Payload) -> None:
        """Queue one send, due ``delay`` from now but never before an earlier one."""
        with self._cond:
            if self._closed or (self.delay == 0.0 and not self._queue):  # no delay (any more): send now
                self._send(send, payload)
                return
            due = max(self._clock() + self.delay, self._last_due)
            self._last_due = due
            self._queue.append((due, send, payload))
            if len(self._queue) == 1:
                self._cond.notify()

    def set_delay(self, delay: float) -> None:
        """Change the delay of later sends (queued ones keep their due time)."""
        with self._cond:
            self.delay = delay

    def pending(self) -> int:
        """Number of queued sends."""
        with self._cond:
            return len(self._queue)

    def send_due(self) -> float | None:
        """Send every queued payload whose time has come, in order; the due time of the next (None: none queued)."""
        with self._cond:
            return self._send_due_locked()

    def _send_due_locked(self) -> float | None:
        queue = self._queue
        while queue:
            due = queue[0][0]
            if due > self._clock():
                return due
            _, send, payload = queue.popleft()
            self._send(send, payload)  # under the lock: order is kept against close()
        return None

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                due = self._send_due_locked()
                self._cond.wait(None if due is None else max(due - self._clock(), 0.0))

    def close(self) -> None:
        """Send everything still queued, in order, now; stop the thread."""
        with self._cond:
            self._closed = True
            while self._queue:
                _, send, payload = self._queue.popleft()
                self._send(send, payload)
            self._cond.notify_all()
        if self._thread is not None and threading.current_thread() is not self._thread:
            self._thread.join(timeout=D.THREAD_JOIN_WAIT)


class Delayed:
    """A publisher whose payloads go through ``delayer`` while it delays (directly once it is closed)."""

    __slots__ = ("_delayer", "_send", "key")

    def __init__(self, send: Send, key: str, delayer: Delayer) -> None:
        self._send, self.key, self._delayer = send, key, delayer

    def __call__(self, payload: Payload) -> None:
        self._delayer.submit(self._send, payload)


def install_delay_hook(runtime: Any, name: str, log: logging.Logger | None = None) -> None:
    """Fault injection: on SIGUSR1, hold ``runtime``'s publications back by ``$CONCORD_FAULT_DIR/<name>.delay`` s.

    ``runtime`` is a :class:`bus_config.node.runtime.NodeRuntime`.  With no fault directory nothing is installed.
    """
    fault_dir = os.environ.get("CONCORD_FAULT_DIR")
    if not fault_dir:
        return
    log = log or logging.getLogger(name)
    state: dict[str, Delayer] = {}
    busy = threading.Lock()  # one change at a time

    def apply() -> None:
        with busy:
            try:
                with open(os.path.join(fault_dir, f"{name}.delay")) as f:
                    seconds = float(f.read())
            except (OSError, ValueError) as exc:
                log.warning("delay fault: cannot read the delay (%s)", exc)
                return
            if not (seconds >= 0.0 and seconds < MAX_DELAY):
                log.warning("delay fault: %r s refused", seconds)
                return
            delayer = state.get("delayer")
            if seconds > 0 and delayer is None:
                fresh = Delayer(seconds, lambda what, exc: log.warning("%s failed: %s", what, exc))
                try:
                    runtime.wrap_publishers(lambda send, key: Delayed(send, key, fresh))
                except BaseException:  # kept only once it delays: the next signal tries the wrap again
                    fresh.close()
                    raise
                state["delayer"] = fresh
                runtime.bus.before_undeclare.append(fresh.close)
            elif delayer is not None:
                delayer.set_delay(seconds)
            log.warning("delay fault: outgoing messages held back %.3f s", seconds)

    # The handler runs on the main thread between two bytecodes, which may hold the runtime's lock (a timer
    # being fired) or a lock of threading's own: it takes none, and only wakes a thread started here, which
    # reads the delay and wraps the publishers (bus_config/node/proc.py, StopFlag, for the same reason).
    wake_r, wake_w = wake_pipe()

    def serve() -> None:
        while True:
            try:
                if not os.read(wake_r, 64):
                    return
            except OSError:
                return
            try:
                apply()
            except Exception as exc:  # the one thread serves every later signal too: it must not die
                log.warning("delay fault: the delay could not be applied (%s: %s)", type(exc).__name__, exc)

    def on_usr1(_signum: int, _frame: object) -> None:
        wake(wake_w)  # a pipe full of signals not yet served: this one changes nothing

    threading.Thread(target=serve, name="concord-delay-fault", daemon=True).start()
    signal.signal(signal.SIGUSR1, on_usr1)
