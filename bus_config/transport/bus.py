"""``Bus``: the thin wrapper around one zenoh session that every concord process uses."""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from bus_config import defaults as D
from bus_config.node.guards import RejectCounter
from bus_config.transport.session import open_session, session_from_args
from bus_config.wire.keys import Keys, validate_robot

Payload = bytes | bytearray | memoryview
SampleCallback = Callable[[str, bytes], Any]
LivelinessCallback = Callable[[str, bool], Any]
QueryHandler = Callable[[str, "bytes | None"], "bytes | tuple[str, bytes] | None"]

_BLOCK = zenoh.CongestionControl.BLOCK
_DROP = zenoh.CongestionControl.DROP
_RELIABLE = zenoh.Reliability.RELIABLE
_PUT = zenoh.SampleKind.PUT
#: How a subscription's samples reach its callback (``CONCORD_SUBSCRIBE``; docs/design.md, "Timing"):
#: ``thread``, a Python thread blocked on the subscription's FIFO; ``callback``, zenoh-python's own
#: Python thread fed by a queue; ``direct``, zenoh's receive thread itself, with no hand-off.
DELIVERIES = ("thread", "callback", "direct")
DEFAULT_DELIVERY = "thread"
ENV_DELIVERY = "CONCORD_SUBSCRIBE"
PUMP_CAPACITY = 4096


def delivery_from_env(environ: Mapping[str, str] = os.environ) -> str:
    """The ``CONCORD_SUBSCRIBE`` delivery, or the default; ValueError for an unknown one."""
    value = environ.get(ENV_DELIVERY) or DEFAULT_DELIVERY
    if value not in DELIVERIES:
        raise ValueError(f"{ENV_DELIVERY}={value!r}: use one of {', '.join(DELIVERIES)}")
    return value


class BusPublisher:
    """A declared publisher (reliable; congestion control BLOCK, or DROP); call it with the payload."""

    __slots__ = ("_pub", "_put", "key")

    def __init__(self, publisher: zenoh.Publisher, key: str) -> None:
        self._pub = publisher
        self._put = publisher.put
        self.key = key

    def __call__(self, payload: Payload) -> None:
        """Publish ``payload``."""
        self._put(payload)

    def __repr__(self) -> str:
        return f"BusPublisher({self.key!r})"

    @property
    def matching(self) -> bool:
        """Whether a subscriber matching this key is currently known."""
        # zenoh's stub says matching_status is a bool; at runtime it is a MatchingStatus with .matching
        return bool(self._pub.matching_status.matching)  # type: ignore[attr-defined]

    def wait_matching(self, timeout: float = 5.0, poll: float = 0.001) -> bool:
        """Wait until a matching subscriber is known (the gossip mesh forms after open)."""
        deadline = time.monotonic() + timeout
        while not self.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll)
        return True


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
        robot: str = D.ROBOT,
        name: str = "",
        *,
        logger: logging.Logger | None = None,
    ) -> None:
        self.session = session
        self.robot = validate_robot(robot)
        self.name = name
        self.keys = Keys(self.robot)
        #: the default delivery of :meth:`subscribe`
        self.delivery = delivery_from_env()
        self.log = logger if logger is not None else logging.getLogger(f"concord.bus.{name or 'process'}")
        #: Every key expression passed to :meth:`subscribe`, in order.
        self.declared_subscriptions: list[str] = []
        self.declared_publishers: list[str] = []
        self.declared_tokens: list[str] = []
        self.declared_liveliness_watches: list[str] = []
        self.declared_queryables: list[str] = []
        self.callback_errors = RejectCounter(self.log, name=f"{name or 'bus'} callback errors")
        self.shutdown_callback_errors = 0
        #: samples a subscription with ``keep`` dropped unread because newer ones were waiting
        self.superseded = 0
        self._entities: list[Any] = []
        self._undeclared = False
        self._closed = False
        #: called (in order) before the entities are undeclared
        self.before_undeclare: list[Callable[[], Any]] = []

    # ------------------------------------------------------------ construction helpers

    @classmethod
    def open(
        cls,
        profile: str | None = None,
        listen: str | list[str] | None = None,
        connect: str | list[str] | None = None,
        *,
        robot: str = D.ROBOT,
        name: str = "",
        extra: Mapping[str, Any] | None = None,
    ) -> Bus:
        """Open a session (:func:`bus_config.transport.session.open_session`) and wrap it."""
        return cls(open_session(profile, listen, connect, extra), robot, name)

    @classmethod
    def from_args(cls, args: argparse.Namespace, name: str = "", extra: Mapping[str, Any] | None = None) -> Bus:
        """Open the session given by :func:`bus_config.transport.session.add_bus_arguments` arguments."""
        return cls(session_from_args(args, extra), getattr(args, "robot", D.ROBOT), name)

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
            self.callback_errors.reject(f"callback {key}", f"{type(exc).__name__}: {exc}{where}", time.monotonic())
        except Exception:  # logging must not raise into zenoh either
            pass

    # ------------------------------------------------------------ publishing

    def publisher(self, key: str, *, express: bool = False, drop: bool = False) -> BusPublisher:
        """Declare a reliable publisher on ``key``; returns a callable(bytes).

        Congestion control BLOCK (the default): a put waits while a link on its way has no room, so
        nothing is lost, but one slow receiver holds up every message that shares a link or a router with
        it.  ``drop``: congestion control DROP, a message is dropped on a link that has no room (only
        there), and no receiver can hold up another (docs/design.md, "Congestion").
        """
        pub = self.session.declare_publisher(
            key, congestion_control=_DROP if drop else _BLOCK, reliability=_RELIABLE, express=express
        )
        self._entities.append(pub)
        self.declared_publishers.append(str(key))
        return BusPublisher(pub, str(key))

    def put(self, key: str, payload: Payload) -> None:
        """One-off put on ``key`` (congestion control BLOCK)."""
        self.session.put(key, payload, congestion_control=_BLOCK)

    # ------------------------------------------------------------ subscribing

    def subscribe(self, key: str, callback: SampleCallback, *, delivery: str | None = None,
                  keep: int = 0) -> zenoh.Subscriber:
        """Call ``callback(key, payload)`` for every PUT on ``key`` (DELETEs are ignored).

        ``delivery`` (one of :data:`DELIVERIES`; default: the bus's, from ``CONCORD_SUBSCRIBE``)
        says which thread runs the callback.  ``keep`` > 0: of the samples waiting when a pumped
        subscription's callback returns, only the ``keep`` newest are delivered, so a callback that falls
        behind gets the newest, not a backlog; the others are counted in :attr:`superseded`.  The other
        deliveries have no queue of their own to trim.
        """
        key = str(key)
        failed = self._callback_failed
        delivery = delivery or self.delivery
        if delivery not in DELIVERIES:
            raise ValueError(f"unknown delivery {delivery!r}: use one of {', '.join(DELIVERIES)}")
        if delivery == "thread":
            sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(PUMP_CAPACITY))
            thread = threading.Thread(target=self._pump, args=(sub, key, callback, keep), name=f"sub {key}",
                                      daemon=True)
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

        handler = zenoh.handlers.Callback(on_sample, indirect=False) if delivery == "direct" else on_sample
        background = self.session.declare_subscriber(key, handler)  # a Subscriber[None]: no handler of its own
        self._entities.append(background)
        self.declared_subscriptions.append(key)
        return background

    def channel(self, key: str, capacity: int = PUMP_CAPACITY) -> zenoh.Subscriber:
        """A subscription whose samples wait in a FIFO for the caller's own thread (``recv``, ``try_recv``)."""
        sub = self.session.declare_subscriber(str(key), zenoh.handlers.FifoChannel(capacity))
        self._entities.append(sub)
        self.declared_subscriptions.append(str(key))
        return sub

    def _pump(self, sub: zenoh.Subscriber, key: str, callback: SampleCallback, keep: int = 0) -> None:
        """Deliver a pumped subscription's samples until it is undeclared (with ``keep``: the newest of those
        waiting, the rest counted as superseded)."""
        try:
            for sample in sub:
                batch = [sample]
                if keep > 0:
                    while (more := sub.try_recv()) is not None:
                        batch.append(more)
                    if len(batch) > keep:
                        self.superseded += len(batch) - keep
                        batch = batch[-keep:]
                for s in batch:
                    try:
                        if s.kind == _PUT:
                            callback(str(s.key_expr), s.payload.to_bytes())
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

    # ------------------------------------------------------------ shutdown

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` ran."""
        return self._closed

    def undeclare(self, timeout: float | None = None) -> bool:
        """Run the ``before_undeclare`` hooks, then undeclare every entity (subscribers, publishers, tokens, ...).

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
        for hook in self.before_undeclare:  # e.g. a delay fault's queue, sent first
            try:
                hook()
            except Exception as exc:
                self.log.warning("before undeclaring: %s", exc)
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
