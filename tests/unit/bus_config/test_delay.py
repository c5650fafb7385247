"""The delay fault (bus_config/transport/delay.py) and the loopback bus's delay, deterministically.

The Delayer's ordering and timing run on a clock of the test's own (no thread: ``send_due``); with
its thread it is checked on the monotonic clock only for what load cannot change (nothing early,
order kept, everything sent).  The signal hook is driven through a NodeRuntime on an in-memory bus.
tests/system/test_bus.py has the one check over real zenoh and a real process.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from spawn import wait_until

from bus_config.node.core import CoreBase, Outputs, Publish, Subscribe
from bus_config.node.runtime import NodeRuntime
from bus_config.transport.delay import MAX_DELAY, Delayer, install_delay_hook
from bus_config.transport.loopback import Loopback


class Clock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Sink:
    """A send function that records (payload, time on ``clock``)."""

    def __init__(self, clock: Any = time.monotonic) -> None:
        self.got: list[tuple[bytes, float]] = []
        self.clock = clock

    def __call__(self, payload: bytes) -> None:
        self.got.append((bytes(payload), self.clock()))

    @property
    def payloads(self) -> list[bytes]:
        return [p for p, _ in self.got]


def never(_what: str, exc: BaseException) -> None:
    raise AssertionError(f"a send failed: {exc}")


def test_a_delayed_send_goes_out_when_it_is_due_not_before() -> None:
    clock = Clock(100.0)  # binary fractions throughout: due times are exact
    sink = Sink(clock)
    d = Delayer(0.125, never, clock=clock, threaded=False)
    d.submit(sink, b"a")  # due 100.125
    clock.t = 100.0625
    d.submit(sink, b"b")  # due 100.1875
    assert d.send_due() == 100.125 and sink.got == [] and d.pending() == 2
    clock.t = 100.125 - 2**-40
    assert d.send_due() == 100.125 and sink.got == []
    clock.t = 100.125
    assert d.send_due() == 100.1875 and sink.payloads == [b"a"]
    clock.t = 101.0
    assert d.send_due() is None and sink.got == [(b"a", 100.125), (b"b", 101.0)] and d.pending() == 0


def test_a_shorter_delay_never_lets_a_later_send_overtake() -> None:
    clock = Clock(0.0)
    sink = Sink(clock)
    d = Delayer(1.0, never, clock=clock, threaded=False)
    d.submit(sink, b"1")  # due 1.0
    clock.t = 0.25
    d.set_delay(0.125)
    d.submit(sink, b"2")  # would be due 0.375, but never before 1
    d.set_delay(0.0)
    d.submit(sink, b"3")  # no delay any more, but a backlog: it queues behind it
    assert d.pending() == 3
    clock.t = 0.5
    assert d.send_due() == 1.0 and sink.got == []
    clock.t = 1.0
    assert d.send_due() is None and sink.got == [(b"1", 1.0), (b"2", 1.0), (b"3", 1.0)]
    d.submit(sink, b"4")  # delay 0 and an empty queue: straight through
    assert sink.got[-1] == (b"4", 1.0) and d.pending() == 0


def test_close_sends_the_backlog_in_order_and_then_sends_directly() -> None:
    clock = Clock(0.0)
    sink = Sink(clock)
    d = Delayer(10.0, never, clock=clock, threaded=False)
    for k in range(5):
        d.submit(sink, bytes([k]))
    d.close()
    assert sink.payloads == [bytes([k]) for k in range(5)] and d.pending() == 0
    d.submit(sink, b"late")  # closed: no queue, no delay
    assert sink.payloads[-1] == b"late"


def test_a_failing_send_is_reported_and_the_rest_still_go() -> None:
    clock = Clock(0.0)
    sink = Sink(clock)
    errors: list[str] = []

    def broken(_payload: bytes) -> None:
        raise RuntimeError("session closed")

    d = Delayer(0.5, lambda what, exc: errors.append(f"{what}: {exc}"), clock=clock, threaded=False)
    d.submit(broken, b"x")
    d.submit(sink, b"y")
    clock.t = 0.5
    d.send_due()
    assert errors == ["delayed put: session closed"] and sink.payloads == [b"y"]


def test_the_thread_sends_in_order_and_never_early() -> None:
    """On the monotonic clock: what load can delay (the thread waking late) is not asserted, only what it
    cannot: every payload goes out, in order, none before its submit time plus the delay."""
    delay = 0.05
    sink = Sink()
    d = Delayer(delay, never)
    submitted = []
    try:
        for k in range(20):
            submitted.append(time.monotonic())
            d.submit(sink, bytes([k]))
        assert wait_until(lambda: len(sink.got) == 20, timeout=60.0), sink.got
    finally:
        d.close()
    assert sink.payloads == [bytes([k]) for k in range(20)]
    assert all(sent >= at + delay for (_, sent), at in zip(sink.got, submitted, strict=True))


def test_close_wakes_the_thread_and_ends_it() -> None:
    d = Delayer(MAX_DELAY - 1, never)
    sink = Sink()
    d.submit(sink, b"held")
    d.close()
    assert sink.payloads == [b"held"]
    assert d._thread is not None and not d._thread.is_alive()


# ======================================================================= the signal hook on a runtime


class FakeBus:
    """What NodeRuntime uses of a Bus, in memory."""

    def __init__(self) -> None:
        self.name = "seg1"
        self.sent: list[tuple[str, bytes]] = []
        self.before_undeclare: list[Any] = []

    def publisher(self, key: str, *, express: bool = False, drop: bool = False) -> Any:
        def put(payload: bytes) -> None:
            self.sent.append((key, bytes(payload)))

        return put

    def subscribe(self, key: str, callback: Any, keep: int = 0) -> None:
        pass

    def undeclare(self) -> None:
        for hook in self.before_undeclare:
            hook()


class Echo(CoreBase):
    """Publishes every message it hears on ``out``."""

    def start(self, now: float) -> Outputs:
        return [Subscribe("in")]

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        return [Publish("concord/arm/event", payload)]


@pytest.fixture
def usr1() -> Iterator[None]:
    """Restore SIGUSR1's handler after the test."""
    old = signal.getsignal(signal.SIGUSR1)
    yield
    signal.signal(signal.SIGUSR1, old)


def fire(delay: str | None, fault_dir: Path) -> None:
    """Write ``<dir>/seg1.delay`` and deliver SIGUSR1 to this process, as ``concord up --fault delay`` does."""
    if delay is not None:
        (fault_dir / "seg1.delay").write_text(delay)
    os.kill(os.getpid(), signal.SIGUSR1)


def test_without_a_fault_directory_nothing_is_installed(monkeypatch: pytest.MonkeyPatch, usr1: None) -> None:
    monkeypatch.delenv("CONCORD_FAULT_DIR", raising=False)
    before = signal.getsignal(signal.SIGUSR1)
    install_delay_hook(NodeRuntime(FakeBus(), Echo()), "seg1")
    assert signal.getsignal(signal.SIGUSR1) is before


def hooked(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, log: logging.Logger) -> tuple[FakeBus, NodeRuntime]:
    """A started runtime on a fake bus with the delay hook installed, its fault directory ``tmp_path``."""
    monkeypatch.setenv("CONCORD_FAULT_DIR", str(tmp_path))
    bus = FakeBus()
    runtime = NodeRuntime(bus, Echo())
    runtime.call("start")
    install_delay_hook(runtime, "seg1", log)
    return bus, runtime


def test_sigusr1_holds_the_runtime_s_publications_back(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                       usr1: None, caplog: pytest.LogCaptureFixture) -> None:
    bus, runtime = hooked(monkeypatch, tmp_path, logging.getLogger("test.delay"))
    runtime.on_message("in", b"before")
    assert bus.sent == [("concord/arm/event", b"before")]  # no fault yet: a plain put
    with caplog.at_level(logging.WARNING, logger="test.delay"):
        for bad in ("-1", "nan", "inf", str(MAX_DELAY), "soon"):
            fire(bad, tmp_path)
            assert wait_until(lambda: len(caplog.records) == 1, 30.0), caplog.records
            assert "refused" in caplog.records[0].getMessage() or "cannot read" in caplog.records[0].getMessage()
            caplog.clear()
        assert runtime._wrap is None and bus.before_undeclare == []  # nothing installed
        fire(str(MAX_DELAY - 1), tmp_path)  # held back for longer than any test: order only, no timing
        assert wait_until(lambda: any("held back" in r.getMessage() for r in caplog.records), 30.0)
    runtime.on_message("in", b"held 1")
    runtime.on_message("in", b"held 2")
    assert bus.sent == [("concord/arm/event", b"before")]
    runtime.bus.undeclare()  # the backlog goes out first, in order, when the bus is undeclared
    assert bus.sent[1:] == [("concord/arm/event", b"held 1"), ("concord/arm/event", b"held 2")]


def test_the_signal_may_come_while_the_runtime_lock_is_held(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                            usr1: None) -> None:
    """SIGUSR1 runs its handler on the main thread, which holds the runtime's lock while it fires a timer:
    wrapping the publishers there deadlocked the process.  The handler returns at once; the wrap follows."""
    monkeypatch.setenv("CONCORD_FAULT_DIR", str(tmp_path))
    (tmp_path / "seg1.delay").write_text("1000")
    runtime = NodeRuntime(FakeBus(), Echo())
    install_delay_hook(runtime, "seg1")
    handler = signal.getsignal(signal.SIGUSR1)
    assert callable(handler)
    returned = threading.Event()

    def main_thread_firing_a_timer() -> None:
        with runtime.lock:
            handler(signal.SIGUSR1, None)
            returned.set()

    worker = threading.Thread(target=main_thread_firing_a_timer, daemon=True)
    worker.start()
    worker.join(30.0)
    assert returned.is_set(), "the handler waited for the lock its own thread holds"
    assert wait_until(lambda: runtime._wrap is not None, 30.0)
    runtime.bus.undeclare()


# ======================================================================= the loopback bus's delay


class Ticker(CoreBase):
    """Publishes ``k`` on ``x/tick`` at each time in ``times``."""

    def __init__(self, times: list[float]) -> None:
        self.times = list(times)
        self.k = 0

    def start(self, now: float) -> Outputs:
        self.timer = self.times[0]
        return []

    def on_timer(self, now: float) -> Outputs:
        out = Publish("x/tick", bytes([self.k]))
        self.k += 1
        self.timer = self.times[self.k] if self.k < len(self.times) else None
        return [out]


class Listener(CoreBase):
    def __init__(self) -> None:
        self.got: list[tuple[int, float]] = []

    def start(self, now: float) -> Outputs:
        return [Subscribe("x/*")]

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        self.got.append((payload[0], now))
        return []


def test_the_loopback_delay_holds_a_node_s_messages_back_on_the_virtual_clock() -> None:
    bus = Loopback()
    listener = Listener()
    bus.add("sink", listener)
    bus.add("src", Ticker([0.0, 1.0, 2.0, 3.0]))
    bus.run(until=0.5)
    bus.set_delay("src", 0.75)
    bus.run()
    assert listener.got == [(0, 0.0), (1, 1.75), (2, 2.75), (3, 3.75)]


def test_the_loopback_delay_keeps_the_order_when_it_shrinks() -> None:
    """Its docstring promises "order kept", as the process's Delayer keeps it: a message sent after the delay
    shrank does not overtake one still held back."""
    bus = Loopback()
    listener = Listener()
    bus.add("sink", listener)
    bus.add("src", Ticker([0.0, 0.5]))
    bus.set_delay("src", 1.0)
    bus.at(0.25, lambda: bus.set_delay("src", 0.0))
    bus.run()
    assert [k for k, _ in listener.got] == [0, 1], listener.got
    assert listener.got[0] == (0, 1.0)


# ======================================================================= edges


def test_close_wakes_a_thread_that_waits_with_nothing_queued() -> None:
    """close() notifies the condition: a sender thread waiting for a first send (no timeout) ends at once
    rather than outliving the close (its join would give up after THREAD_JOIN_WAIT)."""
    d = Delayer(0.5, never)
    assert d._thread is not None
    assert wait_until(lambda: len(d._cond._waiters) == 1, 30.0)  # type: ignore[attr-defined]  # in wait(None)
    d.close()
    assert not d._thread.is_alive()


def test_a_zero_delay_installs_nothing_and_ends_a_running_delay(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                                usr1: None, caplog: pytest.LogCaptureFixture) -> None:
    """``0`` is a valid delay (the end of a delay fault): as the first signal it wraps nothing; after a delay
    it sets the delayer's delay to 0, so that later sends (with no backlog) go straight out."""
    bus, runtime = hooked(monkeypatch, tmp_path, logging.getLogger("test.delay.zero"))
    with caplog.at_level(logging.WARNING, logger="test.delay.zero"):
        fire("0", tmp_path)
        assert wait_until(lambda: len(caplog.records) == 1, 30.0), caplog.records
        assert "held back 0.000 s" in caplog.records[0].getMessage()
        assert runtime._wrap is None and bus.before_undeclare == []
        caplog.clear()
        fire("0.25", tmp_path)
        assert wait_until(lambda: len(caplog.records) == 1, 30.0)
        caplog.clear()
        fire("0", tmp_path)
        assert wait_until(lambda: len(caplog.records) == 1, 30.0)
    delayer = bus.before_undeclare[0].__self__
    assert delayer.delay == 0.0
    runtime.on_message("in", b"now")
    assert bus.sent == [("concord/arm/event", b"now")]  # no delay, no backlog: a plain put at once
    runtime.bus.undeclare()


def test_a_failure_to_apply_a_delay_leaves_the_hook_serving(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                            usr1: None, caplog: pytest.LogCaptureFixture) -> None:
    """The one thread that serves SIGUSR1 must not die of an error while applying a delay (any exception):
    the failure is logged and the next signal is served, wrapping the publishers then (a delayer kept from the
    failed wrap used to make it only log "held back" and delay nothing)."""
    monkeypatch.setenv("CONCORD_FAULT_DIR", str(tmp_path))
    bus = FakeBus()
    runtime = NodeRuntime(bus, Echo())
    real_wrap = runtime.wrap_publishers
    calls: list[int] = []

    def flaky_wrap(wrap: Any) -> None:
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("session gone")
        real_wrap(wrap)

    runtime.wrap_publishers = flaky_wrap  # type: ignore[method-assign]
    log = logging.getLogger("test.delay.flaky")
    install_delay_hook(runtime, "seg1", log)
    with caplog.at_level(logging.WARNING, logger="test.delay.flaky"):
        fire("0.25", tmp_path)
        assert wait_until(lambda: any("could not be applied" in r.getMessage() for r in caplog.records), 30.0)
        caplog.clear()
        fire("0.5", tmp_path)  # served by the same thread
        assert wait_until(lambda: any("held back 0.500 s" in r.getMessage() for r in caplog.records), 30.0)
    assert len(calls) == 2  # the second signal wrapped them
