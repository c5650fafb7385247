"""The loopback bus (bus_config/transport/loopback.py): the bus semantics the cores rely on, on a virtual clock.

Each test drives small probe cores whose every input is noted with the virtual time it came at.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest

from bus_config.node.core import CoreBase, Notify, Outputs, Publish, Serve, Subscribe, Token, Watch
from bus_config.transport.loopback import Loopback, key_matches

Seen = tuple[str, str, object, float]  # (input, key, payload or alive, now)


class Probe(CoreBase):
    """A core that declares ``outs`` at start and notes every input; ``reply`` maps a message to outputs."""

    def __init__(self, *outs: object, reply: Callable[[str, bytes, float], Outputs] | None = None,
                 answer: bytes | None = None) -> None:
        self.outs = list(outs)
        self.reply = reply
        self.answer = answer
        self.seen: list[Seen] = []
        self.timers: list[float] = []
        self.then: list[float] = []  # the timers to want, one after another

    def start(self, now: float) -> Outputs:
        self._next_timer()
        return list(self.outs)  # type: ignore[arg-type]

    def _next_timer(self) -> None:
        self.timer = self.then.pop(0) if self.then else None

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        self.seen.append(("msg", key, payload, now))
        return self.reply(key, payload, now) if self.reply else []

    def on_liveliness(self, key: str, alive: bool, now: float) -> Outputs:
        self.seen.append(("live", key, alive, now))
        return []

    def on_query(self, key: str, payload: bytes | None, now: float) -> tuple[bytes | None, Outputs]:
        self.seen.append(("query", key, payload, now))
        return self.answer, []

    def on_matched(self, key: str, now: float) -> Outputs:
        self.seen.append(("matched", key, None, now))
        return []

    def on_timer(self, now: float) -> Outputs:
        self.timers.append(now)
        self._next_timer()
        return []

    def messages(self) -> list[tuple[str, bytes, float]]:
        return [(key, payload, now) for what, key, payload, now in self.seen if what == "msg"]  # type: ignore[misc]

    def liveliness(self) -> list[tuple[str, object, float]]:
        return [(key, alive, now) for what, key, alive, now in self.seen if what == "live"]


def probe_with_timers(*times: float, outs: tuple = ()) -> Probe:
    probe = Probe(*outs)
    probe.then = list(times)
    return probe


# ------------------------------------------------------------------ key expressions


@pytest.mark.parametrize(("expr", "key", "hit"), [
    ("a/b/c", "a/b/c", True),
    ("a/b/c", "a/b/d", False),
    ("a/b", "a/b/c", False),  # a key expression is not a prefix
    ("a/b/c", "a/b", False),
    ("a/*/c", "a/b/c", True),
    ("a/*/c", "a/b/x/c", False),  # * is exactly one chunk
    ("a/*", "a", False),
    ("a/**", "a", True),  # ** is any number of chunks, none included
    ("a/**", "a/b/c/d", True),
    ("a/**/d", "a/d", True),
    ("a/**/d", "a/b/c/d", True),
    ("a/**/d", "a/b/c/e", False),
    ("**", "x/y", True),
    ("concord/arm/seg/*/cmd", "concord/arm/seg/12/cmd", True),
    ("concord/arm/seg/*/cmd", "concord/arm/seg/12/state", False),
    ("concord/arm/**", "concord/other/tip", False),
])
def test_key_matching(expr: str, key: str, hit: bool) -> None:
    assert key_matches(expr, key) is hit


# ------------------------------------------------------------------ delivery


def test_delivery_is_in_order_of_publication_and_reaches_the_sender_too() -> None:
    bus = Loopback()
    a = bus.add("a", Probe(Subscribe("t/**")))
    b = bus.add("b", Probe(Subscribe("t/x")))
    for k in range(5):
        bus.publish("t/x" if k % 2 == 0 else "t/y", bytes([k]))
    bus.run()
    assert [p for _k, p, _t in a.core.messages()] == [bytes([k]) for k in range(5)]
    assert [p for _k, p, _t in b.core.messages()] == [bytes([0]), bytes([2]), bytes([4])]

    echo = Probe(Subscribe("e"), reply=lambda key, payload, now: [] if payload == b"2" else [Publish("e", b"2")])
    bus.add("echo", echo)
    bus.publish("e", b"1")
    bus.run()
    assert [p for _k, p, _t in echo.messages()] == [b"1", b"2"]  # its own publication came back to it


def test_each_matching_subscription_gets_its_own_copy() -> None:
    bus = Loopback()
    node = bus.add("n", Probe(Subscribe("k/*"), Subscribe("k/a"), Subscribe("other")))
    bus.publish("k/a", b"x")
    bus.publish("k/b", b"y")
    bus.run()
    assert [(k, p) for k, p, _t in node.core.messages()] == [("k/a", b"x"), ("k/a", b"x"), ("k/b", b"y")]
    assert node.received == 3 and bus.delivered == 2


def test_latency_delays_every_delivery_by_that_much() -> None:
    bus = Loopback(latency=0.25, start=10.0)
    relay = Probe(Subscribe("in"), reply=lambda key, payload, now: [Publish("out", payload)])
    sink = Probe(Subscribe("out"))
    bus.add("relay", relay)
    bus.add("sink", sink)
    bus.publish("in", b"m")
    bus.run()
    assert relay.messages() == [("in", b"m", 10.25)]
    assert sink.messages() == [("out", b"m", 10.5)]


def test_taps_see_every_publication_once_with_its_sender() -> None:
    bus = Loopback()
    seen: list[tuple[float, str, str, bytes]] = []
    bus.taps.append(lambda t, sender, key, payload: seen.append((t, sender, key, payload)))
    bus.add("relay", Probe(Subscribe("in"), Subscribe("in"), reply=lambda k, p, now: [Publish("out", p)]))
    bus.publish("in", b"m", sender="op")
    bus.run()
    assert seen == [(0.0, "op", "in", b"m"), (0.0, "relay", "out", b"m"), (0.0, "relay", "out", b"m")]


def test_a_run_is_deterministic() -> None:
    def one_run() -> list[tuple[float, str, str, bytes]]:
        bus = Loopback(latency=0.01)
        seen: list[tuple[float, str, str, bytes]] = []
        bus.taps.append(lambda t, s, k, p: seen.append((t, s, k, p)))
        for name in "abc":
            bus.add(name, Probe(Subscribe("x/*"),
                                reply=lambda key, p, now, name=name: [Publish(f"x/{name}", p[:-1])] if p else []))
        bus.publish("x/start", b"12345")
        bus.run()
        return seen

    first = one_run()
    assert len(first) > 10 and one_run() == first


# ------------------------------------------------------------------ liveliness


def test_a_late_watcher_learns_the_tokens_alive_now_and_every_later_change() -> None:
    bus = Loopback()
    bus.add("one", Probe(Token("live/1")))
    bus.add("two", Probe(Token("live/2")))
    bus.add("other", Probe(Token("elsewhere/3")))
    bus.run()
    bus.kill("two")  # gone before the watcher comes: not part of its history
    bus.run()
    watcher = bus.add("w", Probe(Watch("live/*")))
    bus.run()
    assert watcher.core.liveliness() == [("live/1", True, 0.0)]
    bus.add("three", Probe(Token("live/3")))
    bus.run(until=2.0)
    bus.kill("one")
    bus.run()
    assert watcher.core.liveliness() == [("live/1", True, 0.0), ("live/3", True, 0.0), ("live/1", False, 2.0)]


def test_a_token_declared_twice_is_announced_once() -> None:
    bus = Loopback()
    watcher = bus.add("w", Probe(Watch("**")))
    bus.add("n", Probe(Token("t"), Token("t")))
    bus.run()
    assert watcher.core.liveliness() == [("t", True, 0.0)]


# ------------------------------------------------------------------ kill, freeze, delay


def test_kill_drops_tokens_inputs_and_timers() -> None:
    bus = Loopback()
    watcher = bus.add("w", Probe(Watch("**")))
    victim = probe_with_timers(1.0, 2.0, outs=(Subscribe("m"), Token("tok/a"), Token("tok/b")))
    bus.add("v", victim)
    bus.run(until=1.5)
    assert victim.timers == [1.0]
    bus.kill("v")
    bus.publish("m", b"after")
    bus.run(until=5.0)
    assert victim.timers == [1.0] and victim.messages() == []  # it hears nothing and its timer never fires
    assert watcher.core.liveliness() == [("tok/a", True, 0.0), ("tok/b", True, 0.0),
                                          ("tok/a", False, 1.5), ("tok/b", False, 1.5)]
    with pytest.raises(ValueError, match="on the bus already"):
        bus.add("w", Probe())
    again = bus.add("v", Probe(Token("tok/a")))  # a restart under the same name
    bus.run()
    assert again.alive and watcher.core.liveliness()[-1] == ("tok/a", True, 5.0)


def test_a_frozen_node_handles_what_arrived_in_order_at_the_thaw_then_its_timers_go_on() -> None:
    bus = Loopback()
    node = probe_with_timers(0.5, 1.0, 3.0, outs=(Subscribe("m"), Watch("tok")))
    bus.add("n", node)
    bus.run(until=0.2)
    bus.freeze("n")
    bus.at(0.3, lambda: bus.publish("m", b"1"))
    bus.at(0.4, lambda: bus.add("t", Probe(Token("tok"))))
    bus.at(0.6, lambda: bus.publish("m", b"2"))
    bus.at(2.0, lambda: bus.thaw("n"))
    bus.run(until=10.0)
    assert node.seen == [("msg", "m", b"1", 2.0), ("live", "tok", True, 2.0), ("msg", "m", b"2", 2.0)]
    # the timer due at 0.5 waited for the thaw, the one due at 1.0 (overdue then) came right after it,
    # and the one at 3.0 came on time
    assert node.timers == [2.0, 2.0, 3.0]


def test_a_timer_that_came_due_while_frozen_fires_once_at_the_thaw() -> None:
    bus = Loopback()
    node = probe_with_timers(0.5, 4.0)
    bus.add("n", node)
    bus.freeze("n")
    bus.at(2.0, lambda: bus.thaw("n"))
    bus.run(until=10.0)
    assert node.timers == [2.0, 4.0]


def test_set_delay_holds_back_a_nodes_later_publications_in_order() -> None:
    bus = Loopback()
    sink = bus.add("sink", Probe(Subscribe("**")))
    relay = Probe(Subscribe("in"), reply=lambda k, p, now: [Publish("out", p)])
    bus.add("relay", relay)
    bus.publish("in", b"a")
    bus.run()
    bus.set_delay("relay", 0.5)
    bus.publish("in", b"b")
    bus.publish("in", b"c")
    bus.run()
    outs = [(p, t) for k, p, t in sink.core.messages() if k == "out"]
    assert outs == [(b"a", 0.0), (b"b", 0.5), (b"c", 0.5)]
    assert [k for k, _p, t in sink.core.messages() if t == 0.0] == ["in", "out", "in", "in"]


# ------------------------------------------------------------------ at, query, notify, timers, run


def test_at_calls_an_action_at_its_time_or_at_once_for_a_past_time() -> None:
    bus = Loopback()
    calls: list[tuple[str, float]] = []
    bus.at(3.0, lambda: calls.append(("late", bus.now)))
    bus.at(1.0, lambda: calls.append(("early", bus.now)))
    bus.run(until=2.0)
    bus.at(0.5, lambda: calls.append(("past", bus.now)))
    bus.run()
    assert calls == [("early", 1.0), ("past", 2.0), ("late", 3.0)]


def test_query_asks_every_serving_node_that_can_answer() -> None:
    bus = Loopback()
    yes = bus.add("yes", Probe(Serve("q/*"), answer=b"y"))
    silent = bus.add("silent", Probe(Serve("q/a"), answer=None))
    frozen = bus.add("frozen", Probe(Serve("q/a"), answer=b"f"))
    dead = bus.add("dead", Probe(Serve("q/a"), answer=b"d"))
    bus.add("elsewhere", Probe(Serve("r"), answer=b"r"))
    bus.freeze("frozen")
    bus.kill("dead")
    assert bus.query("q/a", b"ask") == [("q/a", b"y")]
    assert yes.core.seen == [("query", "q/a", b"ask", 0.0)] and silent.core.seen == [("query", "q/a", b"ask", 0.0)]
    assert frozen.core.seen == [] and dead.core.seen == []


def test_notify_waits_for_a_subscriber_of_the_key() -> None:
    bus = Loopback()
    node = bus.add("n", Probe(Notify("ev")))
    assert node.core.seen == []
    bus.add("other", Probe(Subscribe("x")))
    assert node.core.seen == []
    bus.run(until=1.0)
    bus.add("rec", Probe(Subscribe("**")))
    assert node.core.seen == [("matched", "ev", None, 1.0)]
    bus.add("rec2", Probe(Subscribe("ev")))
    assert len(node.core.seen) == 1  # once


def test_timers_fire_at_their_time_and_a_replaced_timer_not_at_all() -> None:
    bus = Loopback()

    class Rearm(Probe):
        def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
            self.timer = float(payload.decode())  # replace the pending timer
            return super().on_message(key, payload, now)

    node = Rearm(Subscribe("set"))
    node.then = [5.0]
    bus.add("n", node)
    bus.at(1.0, lambda: bus.publish("set", b"2.5"))
    bus.run()
    assert node.timers == [2.5]  # never at 5.0
    assert bus.now == 2.5 and bus.idle()


def test_run_stops_at_until_at_done_or_after_max_events() -> None:
    bus = Loopback()
    node = probe_with_timers(*[float(k) for k in range(1, 11)])
    bus.add("n", node)
    assert bus.run(until=3.5) == 3 and bus.now == 3.5
    bus.run(done=lambda: len(node.timers) >= 5)
    assert node.timers == [1.0, 2.0, 3.0, 4.0, 5.0] and bus.now == 5.0
    assert bus.run(max_events=2) == 2 and node.timers[-1] == 7.0
    bus.run()
    assert node.timers == [float(k) for k in range(1, 11)] and bus.idle()


def test_a_core_output_that_is_none_of_the_kinds_is_refused() -> None:
    bus = Loopback()
    with pytest.raises(TypeError, match="not a core output"):
        bus.add("n", Probe(("concord/arm/tip", b"")))
