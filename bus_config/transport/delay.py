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
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

Payload = bytes | bytearray | memoryview
Send = Callable[[Payload], Any]
MAX_DELAY = 3600.0  # s


class Delayer:
    """One background thread that sends queued payloads ``delay`` seconds late, in order."""

    def __init__(self, delay: float, on_error: Callable[[str, BaseException], None]) -> None:
        self.delay = delay
        self._on_error = on_error
        self._cond = threading.Condition()
        self._queue: deque[tuple[float, Callable[[Payload], Any], Payload]] = deque()
        self._last_due = 0.0
        self._closed = False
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
            due = max(time.monotonic() + self.delay, self._last_due)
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

    def _run(self) -> None:
        with self._cond:
            while True:
                if self._closed:
                    return
                if not self._queue:
                    self._cond.wait()
                    continue
                due, send, payload = self._queue[0]
                wait = due - time.monotonic()
                if wait > 0:
                    self._cond.wait(wait)
                    continue
                self._queue.popleft()
                self._send(send, payload)  # under the lock: order is kept against close()

    def close(self) -> None:
        """Send everything still queued, in order, now; stop the thread."""
        with self._cond:
            self._closed = True
            while self._queue:
                _, send, payload = self._queue.popleft()
                self._send(send, payload)
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)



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

    def on_usr1(_signum: int, _frame: object) -> None:
        try:
            seconds = float(open(os.path.join(fault_dir, f"{name}.delay")).read())
        except (OSError, ValueError) as exc:
            log.warning("delay fault: cannot read the delay (%s)", exc)
            return
        if not (seconds >= 0.0 and seconds < MAX_DELAY):
            log.warning("delay fault: %r s refused", seconds)
            return
        delayer = state.get("delayer")
        if seconds > 0 and delayer is None:
            delayer = state["delayer"] = Delayer(seconds, lambda what, exc: log.warning("%s failed: %s", what, exc))
            runtime.wrap_publishers(lambda send, key: Delayed(send, key, delayer))
            runtime.bus.before_undeclare.append(delayer.close)
        elif delayer is not None:
            delayer.set_delay(seconds)
        log.warning("delay fault: outgoing messages held back %.3f s", seconds)

    signal.signal(signal.SIGUSR1, on_usr1)
