"""A node core on a zenoh bus: the thin adapter every process runs (docs/design.md, "Processes").

:class:`NodeRuntime` declares what the core asks for (subscriptions, liveliness
watches and tokens, queryables), feeds it every input with the time on the
process's monotonic clock, and publishes what it returns.  Inputs arrive on
zenoh's and the subscriptions' threads; one lock makes the core see one input
at a time, and the thread that delivered an input publishes the core's answer
at once (a lockstep round costs no hand-off to another thread).  The main
thread fires the core's timer, checks for subscribers a core waits to know of
(:class:`~bus_config.node.core.Notify`), and passes a stop signal on.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from bus_config import defaults as D
from bus_config.node.core import Notify, Outputs, Publish, Serve, Subscribe, Token, Watch
from bus_config.node.gcwatch import GcWatch
from bus_config.node.proc import StopFlag
from bus_config.wire.keys import parse

SLICE = D.NODE_SLICE  # s: the main thread looks at the timer, matches and the stop flag at least this often
#: kinds published with zenoh's express flag (no batching): the control loop's messages; in a realtime run
#: (:attr:`~bus_config.node.core.CoreBase.realtime`) they also go out with congestion control DROP
EXPRESS = frozenset(("sense", "state", "cmd", "term", "tip"))

Send = Callable[[bytes], Any]


def _express(key: str) -> bool:
    try:
        return parse(key)[1] in EXPRESS
    except ValueError:
        return False


class NodeRuntime:
    """Runs ``core`` on ``bus`` (a :class:`bus_config.transport.bus.Bus`) until the core is done or stopped."""

    def __init__(self, bus: Any, core: Any, log: logging.Logger | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus, self.core, self.clock = bus, core, clock
        self.log = log or logging.getLogger(bus.name or "node")
        self.lock = threading.Lock()
        self.pubs: dict[str, Send] = {}
        self._raw: dict[str, Any] = {}  # key -> the bus's own publisher (its matching status)
        self._declared: dict[tuple[str, bool], Any] = {}  # (key, drop) -> its publisher, kept across mode flips
        self._wrap: Callable[[Send, str], Send] | None = None
        self.notify: set[str] = set()
        self.realtime = bool(core.realtime)  # what the publishers were declared for
        self._stop: StopFlag | None = None  # the main thread's, while it runs
        self._wake_at = -math.inf  # when the main thread's wait ends (-inf: not waiting, or woken already)
        self.gc = GcWatch(clock)  # the cycle collector's pauses while :meth:`run` runs, on the same clock
        #: with a time in s: every wait for the core's timer that ended more than this after the timer was due,
        #: as ``(due, woke)`` (the first LATE_NOTED), so that a late tick can be told from a late wake
        self.late_wake_s: float | None = None
        self.late_wakes: list[tuple[float, float]] = []

    # ------------------------------------------------------------------ outputs

    def _publisher(self, key: str) -> Send:
        loop = _express(key)
        drop = loop and self.realtime
        pub = self._declared.get((key, drop))
        if pub is None:  # a mode flipping back takes up the publisher declared before: none piles up
            pub = self._declared[(key, drop)] = self.bus.publisher(key, express=loop, drop=drop)
        self._raw[key] = pub
        send: Send = pub if self._wrap is None else self._wrap(pub, key)
        self.pubs[key] = send
        return send

    def wrap_publishers(self, wrap: Callable[[Send, str], Send]) -> None:
        """Route every publication, now and later, through ``wrap(send, key)`` (a fault run's delay)."""
        with self.lock:
            self._wrap = wrap
            for key, pub in self._raw.items():
                self.pubs[key] = wrap(pub, key)

    def _follow_mode(self) -> None:
        """The core's run turned realtime or lockstep: the loop's publishers of the other congestion control
        (declared once each; a publisher left behind stays declared, for sends a delay fault still holds)."""
        self.realtime = bool(self.core.realtime)
        for key in [key for key in self._raw if _express(key)]:
            self._publisher(key)

    def apply(self, outs: Outputs) -> None:
        """Carry out a core's outputs (the caller holds :attr:`lock`)."""
        if self.core.realtime != self.realtime:
            self._follow_mode()
        pubs = self.pubs
        for out in outs:
            if type(out) is Publish:
                send = pubs.get(out.key)
                (send or self._publisher(out.key))(out.payload)
            elif type(out) is Subscribe:
                self.bus.subscribe(out.key, self.on_message, keep=out.keep)
            elif type(out) is Watch:
                self.bus.watch_liveliness(out.key, self.on_liveliness)
            elif type(out) is Token:
                self.bus.declare_token(out.key)
            elif type(out) is Serve:
                self.bus.queryable(out.key, self.on_query)
            elif type(out) is Notify:
                if out.key not in self.pubs:
                    self._publisher(out.key)
                self.notify.add(out.key)
            else:
                raise TypeError(f"not a core output: {out!r}")

    # ------------------------------------------------------------------ inputs (bus threads)

    def on_message(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.apply(self.core.on_message(key, payload, self.clock()))
            self._timer_moved()

    def on_liveliness(self, key: str, alive: bool) -> None:
        with self.lock:
            self.apply(self.core.on_liveliness(key, alive, self.clock()))
            self._timer_moved()

    def on_query(self, key: str, payload: bytes | None) -> bytes | None:
        with self.lock:
            reply, outs = self.core.on_query(key, payload, self.clock())
            self.apply(outs)
            self._timer_moved()
        return reply

    def _timer_moved(self) -> None:
        """An input (on a bus thread, under the lock) set the core's timer before the end of the main thread's
        wait: wake it (a realtime run's first period, set when the last agent joins, would otherwise wait out
        the slice the main thread was in, tens of ms: a deadline miss)."""
        due = self.core.timer
        if due is not None and due < self._wake_at and self._stop is not None:
            self._wake_at = -math.inf  # one nudge per wait: the main thread reads the timer before the next
            self._stop.nudge()

    # ------------------------------------------------------------------ the main thread

    def call(self, method: str, timeout: float | None = None) -> bool:
        """Feed the core ``method`` (``start``, ``on_timer``, ``on_stop``) under the lock; False if the lock
        could not be had within ``timeout`` s (a callback stuck in zenoh must not keep the main thread
        from a stop signal)."""
        if not self.lock.acquire(timeout=-1 if timeout is None else timeout):
            return False
        try:
            self.apply(getattr(self.core, method)(self.clock()))
        finally:
            self.lock.release()
        return True

    def run(self, stop: StopFlag, *, started: bool = False) -> None:
        """Start the core (unless ``started``), then fire its timers until it is done; a stop signal goes
        to its ``on_stop``.  The cycle collector's pauses meanwhile are in :attr:`gc`."""
        self._stop = stop
        self.gc.install()
        try:
            self._run(stop, started)
        finally:
            self.gc.remove()

    def _run(self, stop: StopFlag, started: bool) -> None:
        if not started:
            self.call("start")
        stopping = False
        core = self.core
        while not core.done:
            if stop and not stopping:
                stopping = self.call("on_stop", SLICE)
                continue
            now = self.clock()
            due = core.timer
            if due is not None and now >= due:
                self.call("on_timer", SLICE)
                continue
            if self.notify:
                self._check_matches()
            if not self.lock.acquire(timeout=SLICE):
                continue
            try:  # the timer as it is now, and the end of the wait, under the lock the inputs take (_timer_moved)
                now = self.clock()
                due = core.timer
                wait = SLICE if due is None else min(SLICE, due - now)
                self._wake_at = now + wait if wait > 0 else -math.inf
            finally:
                self.lock.release()
            if wait > 0:
                stop.wait(wait)
                self._wake_at = -math.inf
                if self.late_wake_s is not None and due is not None and core.timer == due:  # not moved meanwhile
                    self._note_wake(due, self.clock())

    def _note_wake(self, due: float, woke: float) -> None:
        """A wait for the timer due at ``due`` ended at ``woke``: noted if that was more than :attr:`late_wake_s`
        after it (the OS woke the thread late: it asked for the right time)."""
        if woke - due > self.late_wake_s and len(self.late_wakes) < D.LATE_NOTED:  # type: ignore[operator]
            self.late_wakes.append((due, woke))

    def late_in_wake(self, late_ticks: list[tuple[float, float]]) -> int:
        """How many of a core's late ticks ``(due, begun)`` began late because the wait for them ended late,
        those in one of the cycle collector's pauses (:attr:`gc`) left out: the two counts are apart."""
        dues = {due for due, _woke in self.late_wakes}
        return sum(1 for tick in late_ticks if tick[0] in dues and not self.gc.in_pause(tick))

    def miss_causes(self, late_ticks: list[tuple[float, float]]) -> dict[str, int]:
        """Of a realtime core's late ticks ``(due, begun)`` (the first ``LATE_NOTED``, all it keeps): how many
        fell in a collection, how many others began when a wait that ended late ended, and how many others began
        late in the process's own work; the three add up to ``misses_noted``."""
        in_gc = self.gc.overlapping(late_ticks)
        in_wake = self.late_in_wake(late_ticks)
        return {"misses_noted": len(late_ticks), "misses_in_gc": in_gc, "misses_in_wake": in_wake,
                "misses_in_work": len(late_ticks) - in_gc - in_wake}

    def _check_matches(self) -> None:
        for key in sorted(self.notify):
            pub = self._raw.get(key)
            if pub is not None and pub.matching and self.lock.acquire(timeout=SLICE):
                try:
                    self.notify.discard(key)
                    self.apply(self.core.on_matched(key, self.clock()))
                finally:
                    self.lock.release()
