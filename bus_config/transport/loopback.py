"""The loopback bus: every node core of a run in one process, on a virtual clock (docs/design.md, "Loopback").

It stands in for the real bus with the semantics the cores rely on: a publication
reaches every subscription whose key expression matches (``*`` one chunk,
``**`` any number), the sender's own included; liveliness watchers learn of
the tokens that exist when they start watching and of every later change; a
node that ends (``kill``) loses its tokens at once.  Delivery is in order of
publication, ``latency`` s after it (0 by default: a lockstep round settles at
one instant), so a run is deterministic: the same cores and inputs give the
same messages in the same order.

The clock is virtual: it jumps to the next delivery or the next core timer.
Faults act on it as on processes: :meth:`Loopback.kill` (SIGKILL),
:meth:`Loopback.freeze` / :meth:`Loopback.thaw` (SIGSTOP / SIGCONT: what
arrives meanwhile waits, in order) and :meth:`Loopback.set_delay` (every
outgoing message of a node held back).
"""

from __future__ import annotations

import heapq
import itertools
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from bus_config.node.core import Notify, Outputs, Publish, Serve, Subscribe, Token, Watch


def key_matches(expr: str, key: str) -> bool:
    """Whether the concrete ``key`` matches the key expression ``expr`` (``*``: one chunk, ``**``: any)."""
    return _match(expr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    head = e[0]
    if head == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    return (head == "*" or head == k[0]) and _match(e[1:], k[1:])


@dataclass(eq=False)
class Node:
    """One core on the loopback bus, with the entities it declared."""

    name: str
    core: Any
    subs: list[str] = field(default_factory=list)
    watches: list[str] = field(default_factory=list)
    tokens: set[str] = field(default_factory=set)
    served: list[str] = field(default_factory=list)
    notify: set[str] = field(default_factory=set)
    alive: bool = True
    frozen: bool = False
    delay: float = 0.0
    token_lag: float = 0.0  # s liveliness changes take to reach this node (its links come up late)
    subscribe_lag: float = 0.0  # s its subscriptions take to reach the publishers after it declares them
    last_due: float = -1.0  # the due time of its latest publication: a later one never overtakes it
    backlog: deque = field(default_factory=deque)  # inputs that arrived while frozen, in order
    timer_at: float | None = None
    published: int = 0
    received: int = 0


class Loopback:
    """In-process publish/subscribe, liveliness and queries for node cores, on a virtual clock."""

    def __init__(self, *, latency: float = 0.0, start: float = 0.0) -> None:
        self.now = start
        self.latency = latency
        self.nodes: dict[str, Node] = {}
        self._heap: list[tuple[float, int, str, tuple]] = []
        self._seq = itertools.count()
        self._matches: dict[tuple[str, str], bool] = {}
        self._routes: dict[str, list[Node]] = {}  # key -> the nodes whose subscriptions match, once per match
        #: every publication as it is delivered: ``tap(time, sender, key, payload)``
        self.taps: list[Callable[[float, str, str, bytes], None]] = []
        self.delivered = 0

    # ------------------------------------------------------------------ nodes

    def add(self, name: str, core: Any, *, subscribe_lag: float = 0.0) -> Node:
        """Attach ``core`` as node ``name`` and apply its :meth:`start` outputs; ``subscribe_lag``: each of its
        subscriptions takes hold that many s after it declares it (its tokens at once), as a process's
        declarations can reach a publisher after its token has."""
        if name in self.nodes and self.nodes[name].alive:
            raise ValueError(f"a node named {name!r} is on the bus already")
        node = Node(name, core, subscribe_lag=subscribe_lag)
        self.nodes[name] = node
        self._routes.clear()
        self._apply(node, core.start(self.now))
        self._schedule_timer(node)  # a timer set by start (a plant's start wait, a recorder's expect timeout)
        return node

    def kill(self, name: str) -> None:
        """End node ``name`` at once (SIGKILL): it hears nothing more and its tokens vanish."""
        node = self.nodes[name]
        if not node.alive:
            return
        node.alive = False
        self._routes.clear()
        node.timer_at = None
        node.backlog.clear()
        for token in sorted(node.tokens):
            self._liveliness(token, False)
        node.tokens.clear()

    def freeze(self, name: str) -> None:
        """Stop node ``name`` (SIGSTOP): its inputs and timers wait until :meth:`thaw`."""
        self.nodes[name].frozen = True

    def thaw(self, name: str) -> None:
        """Resume node ``name`` (SIGCONT): what arrived meanwhile is handled now, in order; then its timer."""
        node = self.nodes[name]
        if not node.frozen:
            return
        node.frozen = False
        while node.backlog and node.alive and not node.frozen:
            method, args = node.backlog.popleft()
            self._call(node, method, *args)
        self._schedule_timer(node)

    def set_delay(self, name: str, seconds: float) -> None:
        """Hold every later publication of node ``name`` back ``seconds`` (order kept)."""
        self.nodes[name].delay = seconds

    def set_token_lag(self, name: str, seconds: float) -> None:
        """Every later liveliness change reaches node ``name`` ``seconds`` after it reaches the others."""
        self.nodes[name].token_lag = seconds

    # ------------------------------------------------------------------ from outside

    def publish(self, key: str, payload: bytes, sender: str = "") -> None:
        """Publish from outside any node (an operator's target, a launcher's event)."""
        self._push(self.now + self.latency, "msg", (sender, key, payload))

    def query(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        """Ask every node serving a key that matches ``key``; their replies, at once."""
        replies = []
        for node in list(self.nodes.values()):
            if node.alive and not node.frozen and any(self._matching(expr, key) for expr in node.served):
                reply, outs = node.core.on_query(key, payload, self.now)
                self._apply(node, outs)
                self._schedule_timer(node)
                if reply is not None:
                    replies.append((key, reply))
        return replies

    def at(self, t: float, action: Callable[[], None]) -> None:
        """Call ``action()`` when the clock reaches ``t`` (a fault's moment, a thaw)."""
        self._push(max(t, self.now), "call", (action,))

    def stop(self, name: str) -> None:
        """Ask node ``name`` to stop (SIGTERM): its core's :meth:`on_stop`."""
        node = self.nodes[name]
        if node.alive:
            self._call(node, "on_stop")

    # ------------------------------------------------------------------ running

    def run(self, until: float | None = None, *, done: Callable[[], bool] | None = None,
            max_events: int | None = None) -> int:
        """Deliver and fire timers in time order until nothing is left, the clock would pass ``until``,
        ``done()`` holds or ``max_events`` were handled; returns how many were handled."""
        handled = 0
        heap = self._heap
        while heap:
            if done is not None and done():
                break
            if max_events is not None and handled >= max_events:
                break
            t = heap[0][0]
            if until is not None and t > until:
                break
            _t, _seq, what, args = heapq.heappop(heap)
            if what == "timer" and args[0].timer_at != args[1]:
                continue  # replaced since: no event, and the clock does not move for it
            if t > self.now:
                self.now = t
            handled += 1
            if what == "msg":
                self._deliver(*args)
            elif what == "live":
                self._deliver_liveliness(*args)
            elif what == "call":
                args[0]()
            else:  # a timer
                node = args[0]
                if node.frozen:  # it comes due while the node is stopped: thaw schedules it again
                    node.timer_at = None
                elif node.alive:
                    node.timer_at = None
                    self._call(node, "on_timer")
        if until is not None and (not heap or heap[0][0] > until) and until > self.now:
            self.now = until
        return handled

    def idle(self) -> bool:
        """Whether nothing is queued: no delivery, no timer."""
        return not self._heap

    # ------------------------------------------------------------------ internals

    def _push(self, t: float, what: str, args: tuple) -> None:
        heapq.heappush(self._heap, (t, next(self._seq), what, args))

    def _matching(self, expr: str, key: str) -> bool:
        hit = self._matches.get((expr, key))
        if hit is None:
            hit = self._matches[(expr, key)] = key_matches(expr, key)
        return hit

    def _call(self, node: Node, method: str, *args: Any) -> None:
        """Feed ``node``'s core one input (or queue it while the node is frozen)."""
        if not node.alive:
            return
        if node.frozen:
            node.backlog.append((method, args))
            return
        outs = getattr(node.core, method)(*args, self.now)
        self._apply(node, outs)
        self._schedule_timer(node)

    def _schedule_timer(self, node: Node) -> None:
        at = node.core.timer
        if at is not None and node.alive and not node.frozen and at != node.timer_at:
            node.timer_at = at
            self._push(max(at, self.now), "timer", (node, at))

    def _apply(self, node: Node, outs: Outputs) -> None:
        for out in outs:
            if type(out) is Publish:
                node.published += 1
                due = max(self.now + self.latency + node.delay, node.last_due)
                node.last_due = due
                self._push(due, "msg", (node.name, out.key, out.payload))
            elif type(out) is Subscribe:
                if node.subscribe_lag > 0:
                    self._push(self.now + node.subscribe_lag, "call", (partial(self._subscribe, node, out.key),))
                else:
                    self._subscribe(node, out.key)
            elif type(out) is Watch:
                node.watches.append(out.key)
                for other in self.nodes.values():
                    for token in sorted(other.tokens):
                        if self._matching(out.key, token):
                            self._push(self.now + self.latency + node.token_lag, "live", (token, True, node))
            elif type(out) is Token:
                if out.key not in node.tokens:
                    node.tokens.add(out.key)
                    self._liveliness(out.key, True)
            elif type(out) is Serve:
                node.served.append(out.key)
            elif type(out) is Notify:
                node.notify.add(out.key)
                self._notify_matching(None)
            else:
                raise TypeError(f"{node.name}: not a core output: {out!r}")

    def _subscribe(self, node: Node, key: str) -> None:
        if node.alive:
            node.subs.append(key)
            self._routes.clear()
            self._notify_matching(key)

    def _notify_matching(self, new_sub: str | None) -> None:
        """Tell every node waiting on a key (:class:`Notify`) that has a subscriber now."""
        for node in list(self.nodes.values()):
            for key in sorted(node.notify):
                if any(self._matching(expr, key) for n in self.nodes.values() if n.alive for expr in n.subs):
                    node.notify.discard(key)
                    self._call(node, "on_matched", key)

    def _liveliness(self, token: str, alive: bool) -> None:
        self._push(self.now + self.latency, "live", (token, alive, None))

    def _route(self, key: str) -> list[Node]:
        """The nodes a publication on ``key`` reaches, once per matching subscription (as the real bus delivers it)."""
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = [node for node in self.nodes.values() for expr in node.subs
                                         if key_matches(expr, key)]
        return route

    def _deliver(self, sender: str, key: str, payload: bytes) -> None:
        self.delivered += 1
        for tap in self.taps:
            tap(self.now, sender, key, payload)
        now = self.now
        for node in self._route(key):
            if not node.alive:
                continue
            node.received += 1
            if node.frozen:
                node.backlog.append(("on_message", (key, payload)))
                continue
            core = node.core
            self._apply(node, core.on_message(key, payload, now))
            at = core.timer
            if at is not None and at != node.timer_at:
                self._schedule_timer(node)

    def _deliver_liveliness(self, token: str, alive: bool, only: Node | None) -> None:
        targets: Iterable[Node] = (only,) if only is not None else list(self.nodes.values())
        for node in targets:
            if only is None and node.token_lag > 0:
                self._push(self.now + node.token_lag, "live", (token, alive, node))
            elif node.alive:
                for expr in node.watches:
                    if self._matching(expr, token):
                        self._call(node, "on_liveliness", token, alive)
