"""The sans-IO contract of a node core (docs/design.md, "Cores").

A core is a plain state machine.  Its inputs are a message (the key it came
on and its bytes), a liveliness change, a query, a timer, or a stop request,
each with the current time passed in; its outputs are a list of
:data:`Output` values: messages to publish and the bus entities to declare.
Its next timer is :attr:`CoreBase.timer` (absolute, on the caller's clock, or
None).  A core imports no bus library, reads no clock and starts no thread:
a process adapter (:mod:`bus_config.node.runtime`) feeds it from the real
bus, and :mod:`bus_config.transport.loopback` feeds every core of a run
in one process on a virtual clock.
"""

from __future__ import annotations

from typing import NamedTuple


class Publish(NamedTuple):
    """Put ``payload`` on ``key``."""

    key: str
    payload: bytes


class Subscribe(NamedTuple):
    """Deliver every message on the key expression ``key`` to :meth:`CoreBase.on_message`.

    ``keep``: 0, every message waits its turn; k > 0, only the k newest wait, an older one is dropped when
    a newer arrives (a stream whose newest readings are all that matter), so a core that falls behind
    answers the newest, not a backlog.  A core that keeps up loses nothing; on the loopback bus a core takes
    no time and nothing ever waits.
    """

    key: str
    keep: int = 0


class Watch(NamedTuple):
    """Deliver every liveliness token on the key expression ``key``, those alive now included, to
    :meth:`CoreBase.on_liveliness`."""

    key: str


class Token(NamedTuple):
    """Declare the liveliness token ``key`` (it vanishes when the node ends, however it ends)."""

    key: str


class Serve(NamedTuple):
    """Answer queries on ``key`` with :meth:`CoreBase.on_query`."""

    key: str


class Notify(NamedTuple):
    """Call :meth:`CoreBase.on_matched` once a subscriber of ``key`` is known."""

    key: str


Output = Publish | Subscribe | Watch | Token | Serve | Notify
Outputs = list[Output]


class CoreBase:
    """What every core has: no-op handlers, the next timer, and whether its run is over."""

    #: the absolute time of the next :meth:`on_timer` call this core wants, or None
    timer: float | None = None
    #: the core has ended its run: its process may exit
    done: bool = False
    #: the run is realtime: the control loop's messages go out with congestion control DROP, so that a
    #: slow receiver (a recorder on a loaded machine) cannot hold the loop up (docs/design.md, "Congestion")
    realtime: bool = False

    def start(self, now: float) -> Outputs:
        """The declarations (subscriptions, tokens) and first messages; called once, first."""
        return []

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        """A message arrived on ``key``."""
        return []

    def on_liveliness(self, key: str, alive: bool, now: float) -> Outputs:
        """A liveliness token on ``key`` appeared (``alive``) or vanished."""
        return []

    def on_query(self, key: str, payload: bytes | None, now: float) -> tuple[bytes | None, Outputs]:
        """A query on ``key``: the reply (None: none) and the outputs."""
        return None, []

    def on_matched(self, key: str, now: float) -> Outputs:
        """A subscriber of ``key`` (a :class:`Notify`) is known."""
        return []

    def on_timer(self, now: float) -> Outputs:
        """The time :attr:`timer` named has come (or passed)."""
        return []

    def on_stop(self, now: float) -> Outputs:
        """The process was asked to stop (a signal): end the run at the next whole step."""
        self.done = True
        return []

    def stats(self) -> dict:
        """The core's closing figures (counts), for the process's ``STATS`` line."""
        return {}
