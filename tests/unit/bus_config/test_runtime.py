"""What keeps a process's main thread and its shutdown from hanging on a stuck callback or a stuck zenoh call:
NodeRuntime.call's lock timeout (bus_config/node/runtime.py), its queue for a node's own put delivered inside
the put, and Bus.undeclare's timeout (bus_config/transport/bus.py), all with in-memory stand-ins (no session
is opened)."""

from __future__ import annotations

import threading
from typing import Any

from spawn import wait_until

from bus_config.node.core import CoreBase, Outputs, Publish, Subscribe
from bus_config.node.runtime import NodeRuntime
from bus_config.transport.bus import Bus


class Counting(CoreBase):
    def __init__(self) -> None:
        self.timers = 0

    def on_timer(self, now: float) -> Outputs:
        self.timers += 1
        return []


class NoBus:
    name = "t"

    def publisher(self, key: str, *, express: bool = False) -> Any:
        raise AssertionError("nothing is published here")


def test_a_main_thread_chore_does_not_wait_forever_for_a_stuck_callback() -> None:
    """An agent's main thread took the inbox lock every 50 ms; a callback stuck in zenoh with the lock held
    kept it from seeing SIGTERM (killed after 10 s, no figures). NodeRuntime.call gives up instead."""
    core = Counting()
    runtime = NodeRuntime(NoBus(), core, clock=lambda: 0.0)
    assert runtime.call("on_timer", 0.1) is True and core.timers == 1
    runtime.lock.acquire()  # a callback holds it
    try:
        assert runtime.call("on_timer", 0.1) is False
        assert core.timers == 1  # the core was not fed
    finally:
        runtime.lock.release()
    assert runtime.call("on_timer", 0.1) is True and core.timers == 2


class InlineBus:
    """Delivers a put to this node's own subscriptions inside the put, on the putting thread, as zenoh does
    for a direct (``indirect=False``) subscriber of the same session."""

    name = "inline"

    def __init__(self) -> None:
        self.subs: list[tuple[str, Any]] = []
        self.puts: list[tuple[str, bytes]] = []

    def subscribe(self, key: str, callback: Any, keep: int = 0) -> None:
        self.subs.append((key, callback))

    def publisher(self, key: str, *, express: bool = False) -> Any:
        def put(payload: bytes) -> None:
            self.puts.append((key, payload))
            for sub_key, callback in list(self.subs):
                if sub_key == key:
                    callback(key, payload)
        return put


class Echo(CoreBase):
    """Hears its own key; each message it hears it answers with the next, up to three, then one more key."""

    def __init__(self) -> None:
        self.heard: list[tuple[bytes, bool]] = []  # (payload, whether the core was mid-input when it came)
        self.busy = False

    def start(self, now: float) -> Outputs:
        return [Subscribe("k"), Publish("k", b"0")]

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        self.heard.append((payload, self.busy))
        self.busy = True
        try:
            n = int(payload)
            return [Publish("k", str(n + 1).encode()), Publish("other", payload)] if n < 3 else []
        finally:
            self.busy = False


def test_a_put_delivered_to_its_own_node_inside_the_put_is_queued_not_deadlocked() -> None:
    """With direct callbacks zenoh delivers a node's put to its own subscriber on the putting thread, which holds
    the node's lock: every concord run with CONCORD_SUBSCRIBE=direct stalled at its start. The message now
    waits until the input being answered is done, and the outputs keep their order."""
    bus, core = InlineBus(), Echo()
    runtime = NodeRuntime(bus, core, clock=lambda: 0.0)
    worker = threading.Thread(target=runtime.call, args=("start",), daemon=True)
    worker.start()
    worker.join(10.0)
    assert not worker.is_alive(), "the runtime deadlocked on its own delivery"
    assert core.heard == [(b"0", False), (b"1", False), (b"2", False), (b"3", False)]  # one input at a time
    # each answer's outputs all went out before the next message reached the core
    assert bus.puts == [("k", b"0"), ("k", b"1"), ("other", b"0"), ("k", b"2"), ("other", b"1"),
                        ("k", b"3"), ("other", b"2")]
    assert runtime.lock.acquire(timeout=0.1)  # released
    runtime.lock.release()


def test_undeclare_with_a_timeout_does_not_wait_for_a_stuck_entity() -> None:
    """A recorder must finish its MCAP even if zenoh never returns from an undeclare (a CI run lost a
    recording's summary that way): undeclare(timeout) gives up waiting, and the rest still happens."""
    release = threading.Event()
    undeclared: list[str] = []
    hooks: list[str] = []

    class Entity:
        def __init__(self, name: str, stuck: bool) -> None:
            self.name, self.stuck = name, stuck

        def undeclare(self) -> None:
            if self.stuck:
                release.wait(60.0)
            undeclared.append(self.name)

    bus = Bus(session=None, name="t")  # type: ignore[arg-type]  # undeclare never touches the session
    bus.before_undeclare.append(lambda: hooks.append("delay backlog sent"))
    bus._entities.extend([Entity("first", False), Entity("stuck", True)])  # undeclared last to first
    try:
        assert bus.undeclare(timeout=0.2) is False
        assert undeclared == [] and hooks == ["delay backlog sent"]  # the hooks ran first
        assert bus.undeclare(timeout=0.2) is True  # idempotent: the first call owns the undeclaring
    finally:
        release.set()
    assert wait_until(lambda: undeclared == ["stuck", "first"], 30.0)
    fast = Bus(session=None, name="u")  # type: ignore[arg-type]
    fast._entities.append(Entity("one", False))
    assert fast.undeclare(timeout=30.0) is True and undeclared[-1] == "one"


def test_a_failing_hook_or_entity_does_not_stop_the_undeclaring() -> None:
    done: list[str] = []

    class Broken:
        def undeclare(self) -> None:
            raise RuntimeError("already undeclared")

    class Fine:
        def undeclare(self) -> None:
            done.append("fine")

    def bad_hook() -> None:
        raise OSError("disk")

    bus = Bus(session=None, name="v")  # type: ignore[arg-type]
    bus.before_undeclare.extend([bad_hook, lambda: done.append("hook")])
    bus._entities.extend([Fine(), Broken()])
    assert bus.undeclare() is True
    assert done == ["hook", "fine"] and bus._entities == []


def test_a_failing_callback_is_counted_and_once_shutting_down_only_counted() -> None:
    """The count is what a process's figures report (it once stayed 0: the counter's call raised, unseen)."""
    bus = Bus(session=None, name="w")  # type: ignore[arg-type]
    for _ in range(3):
        try:
            raise RuntimeError("boom")
        except RuntimeError as exc:
            bus._callback_failed("concord/arm/event", exc)
    assert bus.callback_errors.by_reason == {"callback concord/arm/event": 3}
    assert bus.undeclare() is True
    bus._callback_failed("concord/arm/event", RuntimeError("late"))
    assert bus.callback_errors.total == 3 and bus.shutdown_callback_errors == 1
