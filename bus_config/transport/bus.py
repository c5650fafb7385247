"""``Bus``: the thin wrapper around one zenoh session that every concord process uses."""

from __future__ import annotations

import argparse
import logging
import math
import os
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from bus_config.node.guards import RejectCounter
from bus_config.transport.session import open_session, session_from_args
from bus_config.wire.keys import DEFAULT_ROBOT, Keys, validate_robot

Payload = bytes | bytearray | memoryview
SampleCallback = Callable[[str, bytes], Any]
LivelinessCallback = Callable[[str, bool], Any]
QueryHandler = Callable[[str, "bytes | None"], "bytes | tuple[str, bytes] | None"]

_BLOCK = zenoh.CongestionControl.BLOCK
_RELIABLE = zenoh.Reliability.RELIABLE
_PUT = zenoh.SampleKind.PUT
PUMPED = os.environ.get("CONCORD_SUBSCRIBE", "thread") != "callback"
PUMP_CAPACITY = 4096


class BusPublisher:
    """A declared publisher (reliable, congestion control BLOCK); call it with the payload."""

    __slots__ = ("_bus", "_pub", "_put", "key")

    def __init__(self, bus: Bus, publisher: zenoh.Publisher, key: str) -> None:
        self._bus = bus
        self._pub = publisher
        self._put = publisher.put
        self.key = key

    def __call__(self, payload: Payload) -> None:
        """Publish ``payload`` (held back when the bus has an outgoing delay)."""
        if self._bus._delayer is None:
            self._put(payload)
        else:
            self._bus._delayer.submit(self._put, payload)

    def __repr__(self) -> str:
        return f"BusPublisher({self.key!r})"

    @property
    def matching(self) -> bool:
        """Whether a subscriber matching this key is currently known."""
        return bool(self._pub.matching_status.matching)

    def wait_matching(self, timeout: float = 5.0, poll: float = 0.001) -> bool:
        """Wait until a matching subscriber is known (the gossip mesh forms after open)."""
        deadline = time.monotonic() + timeout
        while not self.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll)
        return True


class _Delayer:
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
            if self._closed:  # the delay was switched off meanwhile: flushed already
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


class Bus:
    """One process's view of the bus: publishers, subscriptions, liveliness, queries.

    Callbacks run on zenoh threads; exceptions raised by them are caught,
    counted in :attr:`callback_errors` (a RejectCounter keyed by key expression)
    and logged at most once per second per key.  Once :meth:`undeclare` has
    begun, a callback that fails (it published on an entity going away) is only
    counted, in :attr:`shutdown_callback_errors`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot: str = DEFAULT_ROBOT,
        name: str = "",
        *,
        logger: logging.Logger | None = None,
    ) -> None:
        self.session = session
        self.robot = validate_robot(robot)
        self.name = name
        self.keys = Keys(self.robot)
        self.log = logger if logger is not None else logging.getLogger(f"concord.bus.{name or 'process'}")
        #: Every key expression passed to :meth:`subscribe`, in order.
        self.declared_subscriptions: list[str] = []
        self.declared_publishers: list[str] = []
        self.declared_tokens: list[str] = []
        self.declared_liveliness_watches: list[str] = []
        self.declared_queryables: list[str] = []
        self.callback_errors = RejectCounter(self.log, name=f"{name or 'bus'} callback errors")
        self.shutdown_callback_errors = 0
        self._entities: list[Any] = []
        self._delayer: _Delayer | None = None
        self._delay = 0.0
        self._delay_lock = threading.Lock()
        self._undeclared = False
        self._closed = False

    # ------------------------------------------------------------ construction helpers

    @classmethod
    def open(
        cls,
        profile: str | None = None,
        listen: str | list[str] | None = None,
        connect: str | list[str] | None = None,
        *,
        robot: str = DEFAULT_ROBOT,
        name: str = "",
        extra: Mapping[str, Any] | None = None,
    ) -> Bus:
        """Open a session (:func:`bus_config.transport.session.open_session`) and wrap it."""
        return cls(open_session(profile, listen, connect, extra), robot, name)

    @classmethod
    def from_args(cls, args: argparse.Namespace, name: str = "", extra: Mapping[str, Any] | None = None) -> Bus:
        """Open the session given by :func:`bus_config.transport.session.add_bus_arguments` arguments."""
        return cls(session_from_args(args, extra), getattr(args, "robot", DEFAULT_ROBOT), name)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Bus(robot={self.robot!r}, name={self.name!r}, closed={self._closed})"

    # ------------------------------------------------------------ errors

    def _callback_failed(self, key: str, exc: BaseException) -> None:
        if self._undeclared:  # shutting down: publishers and the session are going away under the callback
            self.shutdown_callback_errors += 1
            return
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" at {tb[-1].filename}:{tb[-1].lineno}" if tb else ""
        try:
            self.callback_errors.reject(f"callback {key}", f"{type(exc).__name__}: {exc}{where}")
        except Exception:  # logging must not raise into zenoh either
            pass

    # ------------------------------------------------------------ publishing

    def publisher(self, key: str, *, express: bool = False) -> BusPublisher:
        """Declare a reliable, blocking publisher on ``key``; returns a callable(bytes)."""
        pub = self.session.declare_publisher(
            key, congestion_control=_BLOCK, reliability=_RELIABLE, express=express
        )
        self._entities.append(pub)
        self.declared_publishers.append(str(key))
        return BusPublisher(self, pub, str(key))

    def put(self, key: str, payload: Payload) -> None:
        """One-off put on ``key`` (congestion control BLOCK); subject to the outgoing delay."""
        if self._delayer is None:
            self.session.put(key, payload, congestion_control=_BLOCK)
        else:
            session = self.session
            self._delayer.submit(lambda p: session.put(key, p, congestion_control=_BLOCK), payload)

    # ------------------------------------------------------------ subscribing

    def subscribe(self, key: str, callback: SampleCallback, *, pumped: bool | None = None) -> zenoh.Subscriber:
        """Call ``callback(key, payload)`` for every PUT on ``key`` (DELETEs are ignored).

        ``pumped`` (default: the ``CONCORD_SUBSCRIBE`` setting, ``thread``) delivers from a
        Python thread blocked on the subscriber's FIFO instead of a zenoh callback: a call
        into Python from zenoh's own threads costs several times more CPU per message.
        """
        key = str(key)
        failed = self._callback_failed
        if PUMPED if pumped is None else pumped:
            sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(PUMP_CAPACITY))
            thread = threading.Thread(target=self._pump, args=(sub, key, callback), name=f"sub {key}", daemon=True)
            thread.start()
            self._entities.append(sub)
            self.declared_subscriptions.append(key)
            return sub

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind == _PUT:
                    callback(str(sample.key_expr), sample.payload.to_bytes())
            except BaseException as exc:
                failed(key, exc)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        self.declared_subscriptions.append(key)
        return sub

    def _pump(self, sub: zenoh.Subscriber, key: str, callback: SampleCallback) -> None:
        """Deliver a pumped subscription's samples until it is undeclared."""
        try:
            for sample in sub:
                try:
                    if sample.kind == _PUT:
                        callback(str(sample.key_expr), sample.payload.to_bytes())
                except Exception as exc:
                    self._callback_failed(key, exc)
        except Exception:  # the subscriber or session went away
            return

    # ------------------------------------------------------------ liveliness

    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token on ``key`` (gone when undeclared, closed or killed)."""
        token = self.session.liveliness().declare_token(key)
        self._entities.append(token)
        self.declared_tokens.append(str(key))
        return token

    def watch_liveliness(self, keyexpr: str, on_change: LivelinessCallback) -> zenoh.Subscriber:
        """Call ``on_change(key, alive)`` for tokens on ``keyexpr``, current ones included."""
        keyexpr = str(keyexpr)
        failed = self._callback_failed

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                on_change(str(sample.key_expr), sample.kind == _PUT)
            except BaseException as exc:
                failed(keyexpr, exc)

        sub = self.session.liveliness().declare_subscriber(keyexpr, on_sample, history=True)
        self._entities.append(sub)
        self.declared_liveliness_watches.append(keyexpr)
        return sub

    # ------------------------------------------------------------ queries

    def get(self, key: str, payload: Payload | None = None, timeout: float = 1.0) -> list[tuple[str, bytes]]:
        """Query ``key``; returns the ``(key, payload)`` of every OK reply (blocks up to ``timeout`` s)."""
        replies = self.session.get(key, payload=None if payload is None else bytes(payload), timeout=timeout)
        out: list[tuple[str, bytes]] = []
        for reply in replies:
            ok = reply.ok
            if ok is not None:
                out.append((str(ok.key_expr), ok.payload.to_bytes()))
            else:
                err = reply.err
                self.log.debug("query %s: error reply %r", key, err.payload.to_bytes() if err else None)
        return out

    def queryable(self, key: str, handler: QueryHandler) -> zenoh.Queryable:
        """Serve queries on ``key`` with ``handler(query_key, payload or None)``.

        The handler returns None (no reply), bytes (replied on ``key``, or on the
        query's key when ``key`` has wildcards) or ``(reply_key, bytes)``.
        """
        key = str(key)
        wildcard = "*" in key
        failed = self._callback_failed

        def on_query(query: zenoh.Query) -> None:
            try:
                qkey = str(query.key_expr)
                payload = query.payload.to_bytes() if query.payload is not None else None
                result = handler(qkey, payload)
                if result is None:
                    return
                if isinstance(result, tuple):
                    reply_key, data = result
                else:
                    reply_key, data = (qkey if wildcard else key), result
                query.reply(reply_key, bytes(data))
            except BaseException as exc:
                failed(key, exc)

        queryable = self.session.declare_queryable(key, on_query)
        self._entities.append(queryable)
        self.declared_queryables.append(key)
        return queryable

    # ------------------------------------------------------------ fault injection

    @property
    def delay(self) -> float:
        """The current outgoing delay in seconds (0 = none)."""
        return self._delay

    def set_delay(self, seconds: float) -> None:
        """Hold every outgoing put back ``seconds`` (order kept); 0 flushes the queue in order.

        With 0 (the default) puts go straight to zenoh: no queue, no thread.
        """
        seconds = float(seconds)
        if not math.isfinite(seconds) or seconds < 0:
            raise ValueError(f"delay must be a finite number >= 0, got {seconds!r}")
        with self._delay_lock:
            delayer = self._delayer
            if seconds > 0:
                if delayer is None:
                    self._delayer = _Delayer(seconds, self._callback_failed)
                else:
                    delayer.set_delay(seconds)
            elif delayer is not None:
                delayer.close()  # sends the backlog in order before direct puts resume
                self._delayer = None
            self._delay = seconds

    def pending_delayed(self) -> int:
        """Puts currently held back by the delay."""
        delayer = self._delayer
        return 0 if delayer is None else delayer.pending()

    # ------------------------------------------------------------ shutdown

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` ran."""
        return self._closed

    def undeclare(self, timeout: float | None = None) -> bool:
        """Flush delayed puts and undeclare every subscriber, publisher, token and queryable (idempotent).

        The session stays open, so a process can finish its files before :meth:`close` ends it.
        With ``timeout``, give up waiting after that many s (the undeclaring goes on in the
        background) and return False: a process with files to finish must not hang on zenoh.
        """
        if self._undeclared:
            return True
        self._undeclared = True
        if timeout is None:
            self._undeclare_all()
            return True
        worker = threading.Thread(target=self._undeclare_all, name="concord-bus-undeclare", daemon=True)
        worker.start()
        worker.join(timeout)
        if worker.is_alive():
            self.log.warning("undeclaring the bus entities took over %g s; going on without waiting", timeout)
            return False
        return True

    def _undeclare_all(self) -> None:
        try:
            self.set_delay(0)
        except Exception as exc:
            self.log.warning("flushing delayed puts failed: %s", exc)
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except Exception:  # already undeclared, or the session is gone
                pass
        self._entities.clear()

    def close(self) -> None:
        """:meth:`undeclare`, then close the session (idempotent)."""
        self.undeclare()
        if self._closed:
            return
        self._closed = True
        try:
            self.session.close()
        except Exception as exc:
            self.log.warning("closing the zenoh session failed: %s", exc)
        self.callback_errors.flush()
