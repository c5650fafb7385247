"""Index claiming (``--index auto``): the pure slot rule, the plant's book, and real processes on loopback."""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path

import pytest
from spawn import Procs, wait_until

from bus_config.transport.bus import Bus
from bus_config.transport.claim import (
    ClaimBook,
    Reservation,
    Slot,
    choose_slot,
    claimer_id,
    decode_claim,
    decode_claim_reply,
    encode_claim,
    encode_claim_reply,
)
from bus_config.transport.session import free_port
from bus_config.wire import codec, keys
from bus_config.wire.codec import BadMessage

# ======================================================================= the pure rule


def test_choose_slot_lowest_free() -> None:
    assert choose_slot(3, set(), {}, "a", 0.0) == 1
    assert choose_slot(3, {1}, {}, "a", 0.0) == 2
    assert choose_slot(3, {1, 3}, {}, "a", 0.0) == 2
    assert choose_slot(3, {1, 2, 3}, {}, "a", 0.0) == 0


def test_choose_slot_respects_other_claimers_reservations_until_they_expire() -> None:
    res = {1: Reservation("b", until=10.0)}
    assert choose_slot(3, set(), res, "a", 5.0) == 2
    assert choose_slot(1, set(), res, "a", 5.0) == 0
    assert choose_slot(1, set(), res, "a", 10.0) == 1  # expired


def test_choose_slot_is_idempotent_for_the_same_claimer() -> None:
    res = {2: Reservation("a", until=10.0)}
    assert choose_slot(3, set(), res, "a", 1.0) == 2
    # ...unless the slot got held by a token meanwhile (someone else's): then a fresh one.
    assert choose_slot(3, {2}, res, "a", 1.0) == 1


def test_choose_slot_ignores_reservations_outside_1_to_n() -> None:
    assert choose_slot(2, set(), {7: Reservation("a", 10.0)}, "a", 0.0) == 1


# ======================================================================= the plant's book


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_book_reserves_then_token_holds_then_death_frees() -> None:
    clock = FakeClock()
    book = ClaimBook(3, hold=5.0, clock=clock)
    assert book.claim("a") == Slot(1, False)
    assert book.claim("a") == Slot(1, False)  # a retried query
    assert book.claim("b") == Slot(2, False)
    assert book.claim("c") == Slot(3, True)
    assert book.claim("d") is None
    for i in (1, 2, 3):
        book.token(i, True)
    assert book.snapshot() == {"held": [1, 2, 3], "reserved": {}, "free": []}
    clock.t += 60  # tokens hold slots for ever, reservations do not matter any more
    assert book.claim("d") is None
    book.token(2, False)  # agent 2 died: its slot is free for the replacement
    assert book.claim("d") == Slot(2, False)
    assert book.claim("e") is None


def test_book_reservation_expires_without_a_token() -> None:
    clock = FakeClock()
    book = ClaimBook(1, hold=5.0, clock=clock)
    assert book.claim("a") == Slot(1, True)
    clock.t += 4.9
    assert book.claim("b") is None
    assert book.snapshot()["reserved"] == {1: "a"}
    clock.t += 0.2  # a never declared its token
    assert book.claim("b") == Slot(1, True)


def test_book_ignores_tokens_outside_1_to_n() -> None:
    book = ClaimBook(2)
    book.token(5, True)
    book.token(0, True)
    assert book.snapshot()["held"] == []


def test_racing_claimers_never_share_a_slot() -> None:
    book = ClaimBook(5, hold=60.0)
    got: list[Slot | None] = []
    lock = threading.Lock()
    barrier = threading.Barrier(40)

    def claimer(k: int) -> None:
        barrier.wait()
        slot = book.claim(f"c{k}")
        with lock:
            got.append(slot)

    threads = [threading.Thread(target=claimer, args=(k,)) for k in range(40)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    slots = sorted(s.index for s in got if s is not None)
    assert slots == [1, 2, 3, 4, 5]
    assert sum(s is None for s in got) == 35


# ======================================================================= wire


def test_claim_messages_round_trip_and_reject_garbage() -> None:
    cid = claimer_id()
    assert len(cid) <= 256 and str(__import__("os").getpid()) in cid
    assert cid != claimer_id()
    assert decode_claim(encode_claim(cid)) == cid
    assert decode_claim_reply(encode_claim_reply(cid, Slot(4, True), 5.0), cid) == Slot(4, True)
    assert decode_claim_reply(encode_claim_reply(cid, None, 5.0), cid) is None
    with pytest.raises(BadMessage):
        decode_claim_reply(encode_claim_reply("other", Slot(1, False), 5.0), cid)
    for bad in (None, b"\xff\xff\xff", b"", b"\x0a" + b"\x7f" * 5000):
        with pytest.raises(BadMessage):
            decode_claim(bad)
    with pytest.raises(BadMessage):
        encode_claim("")
    assert keys.claim("r2") == "concord/r2/claim"
    assert keys.Keys("arm").claim() == "concord/arm/claim"


def test_agent_index_argument() -> None:
    from segment_agent.process import build_parser, main

    assert build_parser().parse_args(["--index", "auto"]).index == "auto"
    assert build_parser().parse_args(["--index", "3"]).index == 3
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--index", "0"])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--index", "x"])
    assert main(["--connect", "tcp/127.0.0.1:1"]) == 2  # no index anywhere


def test_agent_index_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    from segment_agent.process import build_parser

    monkeypatch.setenv("SEGMENT_INDEX", "auto")
    assert build_parser().parse_args([]).index == "auto"
    monkeypatch.setenv("SEGMENT_INDEX", "3")
    assert build_parser().parse_args([]).index == 3


# ======================================================================= real processes




class Observer:
    """A peer on the plant's endpoint that records liveliness tokens and events."""

    def __init__(self, endpoint: str) -> None:
        self.bus = Bus.open("peer", connect=[endpoint], name="observer")
        self.alive: set[int] = set()
        self.events: list = []
        self._lock = threading.Lock()
        self.bus.watch_liveliness(keys.alive_all(), self._on_token)
        self.bus.subscribe(keys.event(), self._on_event)

    def _on_token(self, key: str, alive: bool) -> None:
        i = keys.parse(key)[2]
        with self._lock:
            (self.alive.add if alive else self.alive.discard)(i)

    def _on_event(self, _key: str, payload: bytes) -> None:
        with self._lock:
            self.events.append(codec.decode("event", payload))

    def held(self) -> set[int]:
        with self._lock:
            return set(self.alive)

    def kinds(self, source: str = "plant") -> list[str]:
        with self._lock:
            return [e.kind for e in self.events if e.source == source]

    def close(self) -> None:
        self.bus.close()


def claimed_slot(procs: Procs, name: str) -> int | None:
    for line in procs.log(name).splitlines():
        if "claimed slot" in line:
            return int(line.split("claimed slot")[1].split()[0])
    return None


def plant_args(endpoint: str, segments: int, *extra: str) -> list[str]:
    return ["--segments", str(segments), "--mode", "realtime", "--duration", "600", "--start-timeout", "60",
            "--listen", endpoint, *extra]


@pytest.mark.slow
def test_auto_agents_claim_distinct_slots_and_replacements_reclaim_freed_ones(procs: Procs) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    agent = ["--index", "auto", "--mode", "realtime", "--connect", endpoint]
    # The agents start first: they must keep asking until the plant is up.
    for k in (1, 2, 3):
        procs.module(f"a{k}", "segment_agent", *agent)
    assert procs.wait_log("a1", "no plant answers"), procs.logs()
    procs.module("plant", "plant", *plant_args(endpoint, 3))
    observer = Observer(endpoint)
    try:
        procs.module("leader", "tip_leader", "--connect", endpoint, "--target", "-1", "2", "0")
        assert wait_until(lambda: observer.held() == {1, 2, 3}, 30), procs.logs()
        slots = {name: claimed_slot(procs, name) for name in ("a1", "a2", "a3")}
        assert sorted(slots.values()) == [1, 2, 3], slots
        assert procs.wait_log("plant", "end)"), procs.logs()  # slot 3 was told it is the end
        end = next(name for name, i in slots.items() if i == 3)
        assert "(the end segment)" in procs.log(end)
        assert wait_until(lambda: "start" in observer.kinds(), 20), procs.logs()
        assert "start_incomplete" not in observer.kinds()

        # A fourth agent finds every slot taken and keeps asking.
        procs.module("spare", "segment_agent", *agent)
        assert procs.wait_log("spare", "every slot is taken"), procs.logs()
        victim = next(name for name, i in slots.items() if i == 2)
        procs.kill(victim)  # SIGKILL: its token vanishes, slot 2 is free
        assert wait_until(lambda: claimed_slot(procs, "spare") == 2, 20), procs.logs()
        assert wait_until(lambda: observer.held() == {1, 2, 3}, 10)

        # Kill the end segment, start a fresh agent: it gets slot 3 (and is the end).
        procs.kill(end)
        assert wait_until(lambda: observer.held() == {1, 2}, 10)
        procs.module("fresh", "segment_agent", *agent)
        assert wait_until(lambda: claimed_slot(procs, "fresh") == 3, 20), procs.logs()
        assert "(the end segment)" in procs.log("fresh")
        assert wait_until(lambda: observer.held() == {1, 2, 3}, 10)
        assert observer.kinds().count("death") == 2
        assert observer.kinds().count("claim") >= 2  # the spare's and the fresh one's, at least
    finally:
        observer.close()


@pytest.mark.slow
def test_plant_waits_for_every_slot_and_reports_the_missing_ones(procs: Procs, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result = tmp_path / "result.json"
    procs.module("plant", "plant", "--segments", "4", "--mode", "realtime", "--duration", "0.5",
                 "--start-timeout", "6", "--listen", endpoint, "--result", str(result))
    observer = Observer(endpoint)
    try:
        # A fixed index from the environment still works and holds its slot.
        procs.module("fixed", "segment_agent", "--connect", endpoint, "--mode", "realtime",
                     env={"SEGMENT_INDEX": "3"})
        assert wait_until(lambda: observer.held() == {3}, 20), procs.logs()
        for k in (1, 2):
            procs.module(f"a{k}", "segment_agent", "--index", "auto", "--connect", endpoint, "--mode", "realtime")
        procs.module("leader", "tip_leader", "--connect", endpoint)
        assert wait_until(lambda: observer.held() == {1, 2, 3}, 20), procs.logs()
        assert sorted(claimed_slot(procs, n) for n in ("a1", "a2")) == [1, 2]
        assert wait_until(lambda: "start" in observer.kinds(), 20), procs.logs()
        kinds = observer.kinds()
        assert kinds.index("start_incomplete") < kinds.index("start")  # it waited for slot 4 until the timeout
        incomplete = next(e for e in observer.events if e.kind == "start_incomplete")
        detail = json.loads(incomplete.detail)
        assert detail["missing"] == [4] and detail["leader"] is True
        assert "starting without segments [4]" in procs.log("plant")
        assert wait_until(lambda: procs.procs["plant"].poll() is not None, 30)
        assert procs.procs["plant"].returncode == 0
        assert json.loads(result.read_text())["status"] == "ok"
    finally:
        observer.close()


@pytest.mark.slow
def test_agent_stopped_while_claiming_exits_cleanly(procs: Procs) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = procs.module("a", "segment_agent", "--index", "auto", "--connect", endpoint)
    assert procs.wait_log("a", "no plant answers"), procs.logs()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
    timed = procs.module("b", "segment_agent", "--index", "auto", "--connect", endpoint, "--claim-timeout", "0.5")
    assert timed.wait(timeout=20) == 1
    assert "no slot claimed" in procs.log("b")
