"""Slot claims on the wire (bus_config/wire/codec.py) and the agent's end of the protocol
(bus_config/transport/claim.py ``claim_slot``), here against a plant core on the loopback bus.

The plant's book is tests/unit/plant/test_claims.py; real processes claiming are tests/system/test_claim.py.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus_config.transport.claim import claim_slot, claimer_id
from bus_config.transport.loopback import Loopback
from bus_config.wire import concord_pb2 as pb
from bus_config.wire.codec import (
    MAX_CLAIM_PAYLOAD,
    MAX_CLAIMER,
    BadMessage,
    Slot,
    decode_claim,
    decode_claim_reply,
    encode_claim,
    encode_claim_reply,
)
from bus_config.wire.keys import Keys
from plant.core import PlantCore, PlantSettings

QUIET = logging.getLogger("test.claim")
QUIET.setLevel(logging.CRITICAL)


def reason_of(fn: Any, *args: Any) -> str:
    with pytest.raises(BadMessage) as info:
        fn(*args)
    return info.value.reason


def test_claim_messages_round_trip() -> None:
    cid = claimer_id()
    assert decode_claim(encode_claim(cid)) == cid
    assert decode_claim_reply(encode_claim_reply(cid, Slot(4, True), 5.0), cid) == Slot(4, True)
    assert decode_claim_reply(encode_claim_reply(cid, Slot(1, False), 5.0), cid) == Slot(1, False)
    assert decode_claim_reply(encode_claim_reply(cid, None, 5.0), cid) is None  # index 0: none free
    reply = pb.ClaimReply.FromString(encode_claim_reply(cid, Slot(2, False), 7.5))
    assert (reply.claimer, reply.index, reply.is_end, reply.hold) == (cid, 2, False, 7.5)


def test_claimer_ids_are_unique_per_call_and_name_the_process() -> None:
    ids = {claimer_id() for _ in range(50)}
    assert len(ids) == 50
    for cid in ids:
        host, pid, token = cid.rsplit("-", 2)
        assert pid == str(os.getpid()) and len(token) == 8 and int(token, 16) >= 0
        assert 1 <= len(cid) <= MAX_CLAIMER and all(c.isalnum() or c in "-_." for c in host)


@pytest.mark.parametrize(("payload", "why"), [
    (None, "parse"), ("text", "parse"), (b"\xff\xff\xff", "parse"), (b"", "claimer"),
    (pb.Claim(claimer="x" * (MAX_CLAIMER + 1)).SerializeToString(), "claimer"),
    (b"\x0a" + b"\x7f" * (MAX_CLAIM_PAYLOAD + 1), "size"),
])
def test_bad_claims_are_rejected_with_their_reason(payload: Any, why: str) -> None:
    assert reason_of(decode_claim, payload) == why


def test_claim_limits_at_their_boundary() -> None:
    longest = "x" * MAX_CLAIMER
    assert decode_claim(encode_claim(longest)) == longest
    assert reason_of(encode_claim, "") == "claimer"
    assert reason_of(encode_claim, longest + "x") == "claimer"
    assert reason_of(decode_claim_reply, encode_claim_reply("other", Slot(1, False), 5.0), "me") == "claimer"
    assert reason_of(decode_claim_reply, None, "me") == "parse"


def reference_claim(payload: Any) -> tuple[str, str | None]:
    """What a claim query should give: ``("ok", claimer)`` or ``("bad", reason)``, from the documented rules."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        return "bad", "parse"
    if len(payload) > MAX_CLAIM_PAYLOAD:
        return "bad", "size"
    try:
        claimer = pb.Claim.FromString(bytes(payload)).claimer
    except Exception:
        return "bad", "parse"
    if not 1 <= len(claimer) <= MAX_CLAIMER:
        return "bad", "claimer"
    return "ok", claimer


def reference_reply(payload: bytes, claimer: str) -> tuple[str, Any]:
    if len(payload) > MAX_CLAIM_PAYLOAD:
        return "bad", "size"
    try:
        msg = pb.ClaimReply.FromString(payload)
    except Exception:
        return "bad", "parse"
    if msg.claimer != claimer:
        return "bad", "claimer"
    return "ok", None if msg.index == 0 else Slot(msg.index, msg.is_end)


def outcome(fn: Any, *args: Any) -> tuple[str, Any]:
    try:
        return "ok", fn(*args)
    except BadMessage as exc:
        return "bad", exc.reason


@given(data=st.binary(max_size=300), claimer=st.text(min_size=1, max_size=20))
@settings(max_examples=300, deadline=None, database=None)
def test_claim_decoders_on_random_and_cut_payloads_follow_the_rules(data: bytes, claimer: str) -> None:
    """Random bytes, a claim with garbage after it, a cut reply: each decodes to what the rules give, or is
    rejected with the rule's reason; nothing but BadMessage escapes."""
    for raw in (data, encode_claim("abc") + data, encode_claim_reply(claimer, Slot(3, True), 1.0)[: len(data)]):
        assert outcome(decode_claim, raw) == reference_claim(raw)
        assert outcome(decode_claim_reply, raw, claimer) == reference_reply(raw, claimer)


# ======================================================================= claim_slot against a plant core


class LoopbackClient:
    """What claim_slot uses of a Bus (``keys``, ``get``), answered by the cores on a loopback bus."""

    def __init__(self, bus: Loopback, robot: str = "arm") -> None:
        self.bus, self.keys, self.queries = bus, Keys(robot), 0

    def get(self, key: str, payload: bytes | None = None, timeout: float = 1.0) -> list[tuple[str, bytes]]:
        self.queries += 1
        return self.bus.query(key, payload)


class Waits:
    """A stop flag that records each wait claim_slot makes and moves a clock on by it; ``then`` acts on wait k."""

    def __init__(self, then: dict[int, Any] | None = None, stop_after: int | None = None) -> None:
        self.waits: list[float] = []
        self.t = 0.0
        self.then = then or {}
        self.stop_after = stop_after

    def wait(self, timeout: float) -> bool:
        self.waits.append(timeout)
        self.t += timeout
        action = self.then.get(len(self.waits))
        if action is not None:
            action()
        return self.stop_after is not None and len(self.waits) >= self.stop_after

    def __bool__(self) -> bool:
        return False

    def clock(self) -> float:
        return self.t


def plant(n: int) -> PlantCore:
    return PlantCore(PlantSettings(segments=n, start_timeout=60.0), log=QUIET)


def test_an_agent_asks_until_the_plant_is_up_then_gets_the_lowest_slot() -> None:
    bus = Loopback()
    client = LoopbackClient(bus)
    waits = Waits(then={3: lambda: bus.add("plant", plant(2))})  # the plant comes up during the 3rd wait
    figures: dict = {}
    slot = claim_slot(client, "a", stop=waits, log=QUIET, figures=figures)
    assert slot == Slot(1, False)
    assert client.queries == 4 and waits.waits == [0.1, 0.2, 0.4]  # the wait doubles while nobody answers
    assert figures == {"queries": 4, "replies": 1, "rejected": {}}  # for the agent's STATS line
    assert claim_slot(client, "a", stop=Waits(), log=QUIET) == Slot(1, False)  # a retry: the same slot
    assert claim_slot(client, "b", stop=Waits(), log=QUIET) == Slot(2, True)  # the last slot is the end


def test_with_every_slot_taken_an_agent_keeps_asking_and_gets_a_freed_slot() -> None:
    bus = Loopback()
    core = plant(1)
    bus.add("plant", core)
    assert claim_slot(LoopbackClient(bus), "first", stop=Waits(), log=QUIET) == Slot(1, True)

    def token(alive: bool) -> None:
        core.on_liveliness(core.keys.alive(1), alive, bus.now)

    waits = Waits(then={1: lambda: token(True), 7: lambda: token(False)})  # its token appears; later it dies
    slot = claim_slot(LoopbackClient(bus), "second", stop=waits, log=QUIET)
    assert slot == Slot(1, True)
    assert waits.waits == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0, 1.0]  # doubling up to retry[1]


def test_claim_slot_gives_up_after_its_timeout_or_on_stop() -> None:
    bus = Loopback()  # no plant at all
    waits = Waits()
    assert claim_slot(LoopbackClient(bus), "a", stop=waits, timeout=2.0, log=QUIET, clock=waits.clock) is None
    assert sum(waits.waits[:-1]) < 2.0 <= sum(waits.waits)  # it asked until the deadline had passed, not longer
    stopped = Waits(stop_after=2)
    assert claim_slot(LoopbackClient(bus), "a", stop=stopped, log=QUIET) is None and len(stopped.waits) == 2


def test_replies_meant_for_someone_else_or_garbled_are_ignored() -> None:
    class Noisy(LoopbackClient):
        def get(self, key: str, payload: bytes | None = None, timeout: float = 1.0) -> list[tuple[str, bytes]]:
            return [(key, b"\xff\xff"), (key, encode_claim_reply("someone-else", Slot(1, False), 5.0)),
                    *super().get(key, payload, timeout)]

    bus = Loopback()
    bus.add("plant", plant(3))
    assert claim_slot(Noisy(bus), "me", stop=Waits(), log=QUIET) == Slot(1, False)


# ----------------------------------------------------------------------------- found by a mutation campaign


@pytest.mark.parametrize(("hostname", "host"), [("seg-3.local_a", "seg-3.local_a"), ("a b/c:d", "a_b_c_d"),
                                                ("", "host")])
def test_a_claimer_id_names_its_host_in_the_characters_a_claim_allows(
        monkeypatch: pytest.MonkeyPatch, hostname: str, host: str) -> None:
    """``<hostname>-<pid>-<random hex>`` (bus_config/transport/claim.py): a hostname's letters, digits, '-', '_'
    and '.' as they are, any other character as '_', "host" for an empty one; a valid claim either way."""
    import socket

    monkeypatch.setattr(socket, "gethostname", lambda: hostname)
    cid = claimer_id()
    assert cid.startswith(f"{host}-{os.getpid()}-") and cid.rsplit("-", 1)[1].isalnum()
    assert decode_claim(encode_claim(cid)) == cid


def test_a_claimer_id_of_an_overlong_hostname_is_still_a_valid_claim(monkeypatch: pytest.MonkeyPatch) -> None:
    import socket

    monkeypatch.setattr(socket, "gethostname", lambda: "x" * (2 * MAX_CLAIMER))
    cid = claimer_id()
    assert cid.startswith("xxxx") and len(cid) <= MAX_CLAIMER
    assert decode_claim(encode_claim(cid)) == cid


def test_without_a_stop_flag_claim_slot_sleeps_the_doubling_delays(monkeypatch: pytest.MonkeyPatch) -> None:
    """No ``stop``: the waits between queries are ``time.sleep`` of the same doubling delays, up to the
    deadline (here on a clock the sleeps move on)."""
    import time

    slept: list[float] = []

    def sleep(delay: float) -> None:
        assert len(slept) < 100, "the sleeps do not bring the deadline"
        slept.append(delay)

    monkeypatch.setattr(time, "sleep", sleep)
    client = LoopbackClient(Loopback())  # no plant
    assert claim_slot(client, "a", timeout=2.0, log=QUIET, clock=lambda: sum(slept)) is None
    assert slept[:5] == [0.1, 0.2, 0.4, 0.8, 1.0] and sum(slept[:-1]) < 2.0 <= sum(slept)
    assert client.queries == len(slept) + 1


def test_claim_slot_passes_its_retry_delays_and_query_window_on() -> None:
    class Timed(LoopbackClient):
        windows: list[float]

        def get(self, key: str, payload: bytes | None = None, timeout: float = 1.0) -> list[tuple[str, bytes]]:
            self.windows.append(timeout)
            return super().get(key, payload, timeout)

    client = Timed(Loopback())
    client.windows = []
    waits = Waits()
    assert claim_slot(client, "a", stop=waits, timeout=1.0, retry=(0.05, 0.3), query_timeout=0.25, log=QUIET,
                      clock=waits.clock) is None
    assert waits.waits[:5] == [0.05, 0.1, 0.2, 0.3, 0.3]
    assert client.windows and set(client.windows) == {0.25}


def test_every_rejected_reply_is_reported_by_the_end_of_the_claim(caplog: pytest.LogCaptureFixture) -> None:
    """Rejections are logged at most once a second per reason; those not yet logged when the claim ends are
    logged then (flushed), so the counts in the log lines add up to the claim's rejected replies."""
    class Noisy(LoopbackClient):
        def get(self, key: str, payload: bytes | None = None, timeout: float = 1.0) -> list[tuple[str, bytes]]:
            return [(key, b"\xff\xff"), (key, b"\xff\xfe"), (key, b"\xff\xfd"), *super().get(key, payload, timeout)]

    log = logging.getLogger("test_claim_rejects")
    caplog.set_level(logging.INFO, logger=log.name)
    bus = Loopback()
    bus.add("plant", plant(3))
    figures: dict = {}
    waits = Waits()  # the reject counter's interval on the waits' clock, not the machine's
    assert claim_slot(Noisy(bus), "me", stop=waits, log=log, figures=figures, clock=waits.clock) == Slot(1, False)
    lines = [r.getMessage() for r in caplog.records if r.name == log.name]
    counts = [int(ln.split("rejected ")[1].split(" ")[0]) for ln in lines if "rejected" in ln]
    assert sum(figures["rejected"].values()) == 3 and sum(counts) == 3 and len(counts) == 2
