"""What keeps a process's main thread and its shutdown from hanging on a stuck callback or a stuck zenoh call:
NodeRuntime.call's lock timeout (bus_config/node/runtime.py) and Bus.undeclare's timeout
(bus_config/transport/bus.py), both with in-memory stand-ins (no session is opened)."""

from __future__ import annotations

import threading
from typing import Any

import pytest
from spawn import wait_until

from bus_config.node.core import CoreBase, Notify, Outputs, Publish, Subscribe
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

    def publisher(self, key: str, *, express: bool = False, drop: bool = False) -> Any:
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


class Declaring:
    """A bus that records each publisher declared: (key, express, drop), and each payload sent."""

    name = "t"

    def __init__(self) -> None:
        self.declared: list[tuple[str, bool, bool]] = []
        self.sent: list[tuple[str, bool, bytes]] = []

    def publisher(self, key: str, *, express: bool = False, drop: bool = False) -> Any:
        self.declared.append((key, express, drop))
        return lambda payload: self.sent.append((key, drop, payload))


class Switching(CoreBase):
    """A core that publishes a state and an event on each timer, in the mode it is set to."""

    def __init__(self, realtime: bool) -> None:
        self.realtime = realtime

    def on_timer(self, now: float) -> Outputs:
        return [Publish("concord/arm/seg/1/state", b"s"), Publish("concord/arm/event", b"e")]


def test_a_realtime_core_s_loop_messages_drop_under_congestion_and_a_lockstep_one_s_block() -> None:
    """docs/design.md, "Congestion": in realtime the loop's kinds go out with DROP, events never do; a core
    whose mode turns (an agent following its plant) has its loop publishers of the other kind declared to
    match, once each: turning back takes up the first again (an agent under two plants declares no more)."""
    bus = Declaring()
    core = Switching(realtime=False)
    runtime = NodeRuntime(bus, core, clock=lambda: 0.0)
    runtime.call("on_timer")
    assert bus.declared == [("concord/arm/seg/1/state", True, False), ("concord/arm/event", False, False)]
    core.realtime = True
    runtime.call("on_timer")
    assert bus.declared[2:] == [("concord/arm/seg/1/state", True, True)]  # the event's publisher stays
    assert bus.sent[2:] == [("concord/arm/seg/1/state", True, b"s"), ("concord/arm/event", False, b"e")]
    for flip in range(6):
        core.realtime = flip % 2 == 0
        runtime.call("on_timer")
        assert bus.sent[-2] == ("concord/arm/seg/1/state", core.realtime, b"s")
    assert len(bus.declared) == 3


def test_every_core_says_whether_its_run_is_realtime() -> None:
    """The plant from its mode, an agent from the mode its senses carry, the leader from --mode until a tip
    carries the plant's."""
    import numpy as np

    from bus_config.wire import codec
    from plant.core import PlantCore, PlantSettings
    from segment_agent.core import AgentCore
    from tip_leader.core import LeaderCore

    for mode in ("lockstep", "realtime"):
        assert PlantCore(PlantSettings(segments=2, mode=mode)).realtime is (mode == "realtime")
        assert LeaderCore(np.array([[1.0, 2.0, 0.0]]), 1.0, 0.01, mode=mode).realtime is (mode == "realtime")
        agent = AgentCore(1, mode)
        assert agent.realtime is (mode == "realtime")
    agent._follow_mode("lockstep")
    assert agent.realtime is False
    leader = LeaderCore(np.array([[1.0, 2.0, 0.0]]), 1.0, 0.01, mode="lockstep")
    leader.on_message(leader.k_tip, codec.encode_tip(0, 0, 0.0, [0.0, 0.0, 1.0], np.eye(3), 2, 2, True), 0.0)
    assert leader.realtime is True


class TimerFromMessage(CoreBase):
    """Sets its timer to the time a message names."""

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        self.timer = float(payload.decode())
        return []


class Nudges:
    """Stands in for the main thread's StopFlag: counts nudges."""

    def __init__(self) -> None:
        self.nudges = 0

    def __bool__(self) -> bool:
        return False

    def nudge(self) -> None:
        self.nudges += 1


def test_an_input_that_moves_the_timer_before_the_main_thread_s_wake_wakes_it() -> None:
    """A realtime plant's first period is set by the last agent's join, on a bus thread, while the main thread
    waits out a slice of up to 50 ms: that thread is woken when the new timer comes before its wait ends, and
    not for a timer after it (nor twice for one wait)."""
    core = TimerFromMessage()
    runtime = NodeRuntime(NoBus(), core, clock=lambda: 0.0)
    stop = Nudges()
    runtime._stop = stop  # type: ignore[assignment]
    runtime._wake_at = 0.05  # the main thread waits until then
    runtime.on_message("k", b"0.08")
    assert stop.nudges == 0  # after its wake: it will see the timer then
    runtime.on_message("k", b"0.01")
    assert stop.nudges == 1
    runtime.on_message("k", b"0.005")
    assert stop.nudges == 1  # woken already: it reads the timer before it waits again
    runtime._wake_at = 1.0
    runtime.on_message("k", b"0.5")
    assert stop.nudges == 2


class CollectsOnTimer(CoreBase):
    """A core whose one timer makes the cycle collector run, then ends the run."""

    timer = 0.0

    def on_timer(self, now: float) -> Outputs:
        import gc

        gc.collect()
        self.done, self.timer = True, None
        return []


def test_the_runtime_watches_the_collector_while_it_runs_and_only_then() -> None:
    """The pauses of a run (bus_config/node/gcwatch.py) are those of its run, on the runtime's clock, and its
    watch is gone from the collector's callbacks when the run ends."""
    import gc

    runtime = NodeRuntime(NoBus(), CollectsOnTimer(), clock=lambda: 7.0)
    gc.collect()  # before the run: not the run's
    assert runtime.gc.figures()["gc_collections"] == [0, 0, 0]
    runtime.run(Nudges(), started=True)  # type: ignore[arg-type]  # never asked to stop; its timer is due
    assert runtime.gc.figures()["gc_collections"][2] >= 1  # the core's own collection (perhaps others too)
    assert runtime.gc._on_gc not in gc.callbacks


class Oversleeps:
    """Stands in for the main thread's StopFlag on a fake clock: each wait takes what it asked for, and the wait
    that crosses ``late_at`` ``by`` s more."""

    def __init__(self, clock: list[float], late_at: float, by: float) -> None:
        self.clock, self.late_at, self.by = clock, late_at, by

    def __bool__(self) -> bool:
        return False

    def nudge(self) -> None:
        pass

    def wait(self, timeout: float) -> bool:
        end = self.clock[0] + timeout
        self.clock[0] = end + (self.by if self.clock[0] < self.late_at <= end else 0.0)
        return False


class TwoTimers(CoreBase):
    """Timers due at 1.0 and 2.0 s; notes when each fired, and ends after the second."""

    def __init__(self) -> None:
        self.timer: float | None = 1.0
        self.fired: list[tuple[float, float]] = []

    def on_timer(self, now: float) -> Outputs:
        self.fired.append((self.timer or 0.0, now))
        self.timer = 2.0 if self.timer == 1.0 else None
        self.done = self.timer is None
        return []


def test_a_wait_that_ends_late_is_told_from_a_tick_that_began_late() -> None:
    """The main thread asked to be woken when the timer was due; the OS woke it 4 ms after (the due 2.0 s), or on
    time (1.0 s): only the late wake is noted, and a late tick is put down to its wake only if its wait ended
    late (bus_config/node/runtime.py ``late_in_wake``)."""
    clock = [0.9]
    core = TwoTimers()
    runtime = NodeRuntime(NoBus(), core, clock=lambda: clock[0])
    runtime.late_wake_s = 0.001
    runtime.run(Oversleeps(clock, late_at=2.0, by=0.004), started=True)  # type: ignore[arg-type]
    assert core.fired == [(1.0, pytest.approx(1.0)), (2.0, pytest.approx(2.004))]
    assert runtime.late_wakes == [(2.0, pytest.approx(2.004))]
    assert runtime.late_in_wake([(2.0, 2.004)]) == 1
    assert runtime.late_in_wake([(1.0, 1.003)]) == 0  # late, but not in its wait: the process's own
    # the plant's figures: the late tick of 2.0 s after its late wait, one of 1.0 s in its own work
    assert runtime.miss_causes([(1.0, 1.003), (2.0, 2.004)]) == {"misses_noted": 2, "misses_in_gc": 0,
                                                                 "misses_in_wake": 1, "misses_in_work": 1}
    runtime.gc.pauses.append((2.003, 2.0035))  # a collection in the second: it is counted there, not twice
    assert runtime.miss_causes([(1.0, 1.003), (2.0, 2.004)]) == {"misses_noted": 2, "misses_in_gc": 1,
                                                                 "misses_in_wake": 0, "misses_in_work": 1}
    off = NodeRuntime(NoBus(), TwoTimers(), clock=lambda: clock[0])  # late_wake_s None: nothing noted
    clock[0] = 0.9
    off.run(Oversleeps(clock, late_at=2.0, by=0.004), started=True)  # type: ignore[arg-type]
    assert off.late_wakes == []



class MovesItsTimer(TwoTimers):
    """Its first timer moves from 1.0 to 1.5 s while the main thread waits for it."""


# ---------------------------------------------------------------------- the adapter's contract


class Entities:
    """A bus that records every declaration a runtime makes and every send, with publishers whose matching
    status a test sets."""

    name = "t"

    def __init__(self) -> None:
        self.declared: list[tuple[str, bool, bool]] = []
        self.sent: list[tuple[str, bytes]] = []
        self.subscribed: list[tuple[str, int]] = []
        self.pubs: dict[str, Any] = {}

    def publisher(self, key: str, *, express: bool = False, drop: bool = False) -> Any:
        self.declared.append((key, express, drop))
        bus = self

        class Pub:
            matching = False

            def __call__(self, payload: bytes) -> None:
                bus.sent.append((key, payload))

        pub = self.pubs[key] = Pub()
        return pub

    def subscribe(self, key: str, callback: Any, *, keep: int = 0) -> None:
        self.subscribed.append((key, keep))


class Outputting(CoreBase):
    """Returns, from each input, the outputs a test set beforehand (and notes what it was fed)."""

    def __init__(self, realtime: bool = False) -> None:
        self.realtime = realtime
        self.outs: list[Any] = []
        self.fed: list[str] = []

    def _give(self, what: str) -> Outputs:
        self.fed.append(what)
        outs, self.outs = self.outs, []
        return outs

    def start(self, now: float) -> Outputs:
        return self._give("start")

    def on_timer(self, now: float) -> Outputs:
        return self._give("timer")

    def on_query(self, key: str, payload: bytes | None, now: float) -> tuple[bytes | None, Outputs]:
        return b"reply", self._give("query")

    def on_matched(self, key: str, now: float) -> Outputs:
        return self._give(f"matched {key}")


def test_an_event_is_never_published_with_drop_even_when_its_publisher_is_declared_in_realtime() -> None:
    """docs/design.md, "Congestion": only the loop's kinds (sense, state, cmd, term, tip) drop; an event and a
    key of no kind at all go out express-free and blocking, whatever the run's mode."""
    bus = Entities()
    core = Outputting(realtime=True)
    runtime = NodeRuntime(bus, core, clock=lambda: 0.0)
    core.outs = [Publish("concord/arm/event", b"e"), Publish("concord/arm/seg/2/cmd", b"c"),
                 Publish("not/a/concord/key", b"x")]
    runtime.call("on_timer")
    assert bus.declared == [("concord/arm/event", False, False), ("concord/arm/seg/2/cmd", True, True),
                            ("not/a/concord/key", False, False)]


def test_a_publisher_declared_after_the_wrap_goes_through_it_too() -> None:
    """wrap_publishers routes every publication "now and later" (a delay fault applied before a key's first
    message must hold that message back as well)."""
    bus = Entities()
    core = Outputting()
    runtime = NodeRuntime(bus, core, clock=lambda: 0.0)
    held: list[tuple[str, bytes]] = []
    runtime.wrap_publishers(lambda send, key: lambda payload: held.append((key, payload)))
    core.outs = [Publish("concord/arm/seg/1/state", b"s")]
    runtime.call("on_timer")
    assert held == [("concord/arm/seg/1/state", b"s")] and bus.sent == []


def test_a_subscription_keeps_what_the_core_asked_for() -> None:
    """A ``Subscribe(keep=k)`` reaches the bus with its k (the agent keeps 1 sense: docs/design.md, "Cores")."""
    bus = Entities()
    core = Outputting()
    runtime = NodeRuntime(bus, core, clock=lambda: 0.0)
    core.outs = [Subscribe("concord/arm/seg/1/sense", keep=1), Subscribe("concord/arm/event")]
    runtime.call("start")
    assert bus.subscribed == [("concord/arm/seg/1/sense", 1), ("concord/arm/event", 0)]


def test_something_that_is_no_core_output_is_refused() -> None:
    """apply raises on a value that is none of the outputs: a core's bug is not silently a no-op."""
    core = Outputting()
    runtime = NodeRuntime(Entities(), core, clock=lambda: 0.0)
    core.outs = [("concord/arm/event", b"e")]
    with pytest.raises(TypeError, match="not a core output"):
        runtime.call("on_timer")


def test_a_query_s_outputs_are_carried_out_and_its_reply_returned() -> None:
    bus = Entities()
    core = Outputting()
    runtime = NodeRuntime(bus, core, clock=lambda: 0.0)
    core.outs = [Publish("concord/arm/event", b"claimed")]
    assert runtime.on_query("concord/arm/claim", None) == b"reply"
    assert bus.sent == [("concord/arm/event", b"claimed")]


def test_a_notify_declares_the_publisher_and_reports_its_first_subscriber_once() -> None:
    """``Notify(key)``: on_matched is called once a subscriber of ``key`` is known, not before it, and only
    once (the main thread checks the publisher's matching status: bus_config/node/runtime.py ``_check_matches``)."""
    bus = Entities()
    core = Outputting()
    runtime = NodeRuntime(bus, core, clock=lambda: 0.0)
    core.outs = [Notify("concord/arm/event")]
    runtime.call("start")
    assert [key for key, _e, _d in bus.declared] == ["concord/arm/event"]  # declared, so it can match
    runtime._check_matches()
    assert core.fed == ["start"]  # no subscriber yet
    bus.pubs["concord/arm/event"].matching = True
    runtime._check_matches()
    runtime._check_matches()
    assert core.fed == ["start", "matched concord/arm/event"]


class StopAfter:
    """Stands in for the main thread's StopFlag on a fake clock: set after ``after`` waits; each wait takes
    what it asked for and may run ``during`` (an input on a bus thread)."""

    def __init__(self, clock: list[float], after: int | None = None, during: Any = None) -> None:
        self.clock, self.after, self.during = clock, after, during
        self.waits = 0
        self.nudges = 0

    def __bool__(self) -> bool:
        return self.after is not None and self.waits >= self.after

    def nudge(self) -> None:
        self.nudges += 1

    def wait(self, timeout: float) -> bool:
        self.waits += 1
        assert self.waits < 1000, "the run never ended"
        if self.during is not None:
            self.during()
        self.clock[0] += timeout
        return bool(self)


class SlowStop(CoreBase):
    """Asked to stop, it ends at its next timer (the plant ends after the step it is in): counts on_stop."""

    def __init__(self) -> None:
        self.stops = 0
        self.starts = 0
        self.timer: float | None = None

    def start(self, now: float) -> Outputs:
        self.starts += 1
        return []

    def on_stop(self, now: float) -> Outputs:
        self.stops += 1
        assert self.stops < 100, "on_stop again and again"
        self.timer = now + 0.2
        return []

    def on_timer(self, now: float) -> Outputs:
        self.done = self.stops > 0
        self.timer = None
        return []


def test_a_stop_signal_reaches_on_stop_once_and_the_run_ends_when_the_core_is_done() -> None:
    """docs/design.md, "Processes": the main thread passes a stop on (``on_stop``), once, and runs on until the
    core is done; ``start`` is called unless the caller started the core itself."""
    clock = [0.0]
    core = SlowStop()
    runtime = NodeRuntime(NoBus(), core, clock=lambda: clock[0])
    runtime.run(StopAfter(clock, after=2))  # type: ignore[arg-type]
    assert (core.starts, core.stops, core.done) == (1, 1, True)
    assert clock[0] >= 0.2  # it waited for the core's last step, not a busy loop of on_stops
    started = SlowStop()
    NodeRuntime(NoBus(), started, clock=lambda: clock[0]).run(StopAfter(clock, after=0), started=True)  # type: ignore[arg-type]
    assert (started.starts, started.stops) == (0, 1)


def test_the_main_thread_watches_for_the_subscribers_a_core_waits_for() -> None:
    """A Notify is answered while the main thread runs: it checks the matching status between its waits."""
    clock = [0.0]
    bus = Entities()
    core = Outputting()
    core.outs = [Notify("concord/arm/event")]
    runtime = NodeRuntime(bus, core, clock=lambda: clock[0])

    def subscriber_comes() -> None:
        bus.pubs["concord/arm/event"].matching = True

    runtime.run(StopAfter(clock, after=3, during=subscriber_comes))  # type: ignore[arg-type]
    assert "matched concord/arm/event" in core.fed


def test_an_input_during_a_real_wait_that_moves_the_timer_earlier_nudges_the_main_thread() -> None:
    """The main thread's wait is what _timer_moved compares with: an input on a bus thread during that wait
    that sets a timer before its end wakes it (one nudge)."""
    clock = [0.0]
    core = TimerFromMessage()
    runtime = NodeRuntime(NoBus(), core, clock=lambda: clock[0])
    fired: list[bool] = []

    def input_arrives() -> None:
        if not fired:
            fired.append(True)
            runtime.on_message("k", b"0.01")  # before the end of the 50-ms slice it waits

    stop = StopAfter(clock, after=1, during=input_arrives)
    runtime.run(stop, started=True)  # type: ignore[arg-type]
    assert stop.nudges == 1


def test_a_timer_due_exactly_at_the_end_of_the_wait_needs_no_nudge() -> None:
    """Woken "when the new timer comes before its wait ends": one due at that very end is seen then."""
    core = TimerFromMessage()
    runtime = NodeRuntime(NoBus(), core, clock=lambda: 0.0)
    stop = Nudges()
    runtime._stop = stop  # type: ignore[assignment]
    runtime._wake_at = 0.5
    runtime.on_message("k", b"0.5")
    assert stop.nudges == 0


def test_a_wait_that_ended_late_after_its_timer_moved_later_is_not_noted() -> None:
    """The wait for 1.0 s ends 4 ms late, but an input moved the timer to 1.5 s during it: that wait was no longer
    for 1.0 s, so nothing is noted against it (``core.timer == due``)."""
    clock = [0.96]
    core = MovesItsTimer()
    runtime = NodeRuntime(NoBus(), core, clock=lambda: clock[0])
    runtime.late_wake_s = 0.001

    class Moving(Oversleeps):
        def wait(self, timeout: float) -> bool:
            if core.timer == 1.0:  # an input moves it later during the one wait that crosses 1.0 s
                core.timer = 1.5
            return super().wait(timeout)

    runtime.run(Moving(clock, late_at=1.0, by=0.004), started=True)  # type: ignore[arg-type]
    assert clock[0] > 1.0 and runtime.late_wakes == []
    assert core.fired[0][0] == 1.5


def test_a_wake_just_the_threshold_late_is_not_noted_and_the_notes_are_capped(monkeypatch: pytest.MonkeyPatch) -> None:
    """Noted: a wait that ended *more* than late_wake_s after its timer; at most LATE_NOTED of them."""
    from bus_config import defaults as D

    runtime = NodeRuntime(NoBus(), CoreBase(), clock=lambda: 0.0)
    runtime.late_wake_s = 0.5
    runtime._note_wake(2.0, 2.5)  # exactly the threshold
    assert runtime.late_wakes == []
    monkeypatch.setattr(D, "LATE_NOTED", 2)
    for due in (1.0, 2.0, 3.0):
        runtime._note_wake(due, due + 1.0)
    assert runtime.late_wakes == [(1.0, 2.0), (2.0, 3.0)]
