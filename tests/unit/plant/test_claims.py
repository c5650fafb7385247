"""The plant's slot book for ``--index auto`` agents (plant/claims.py) and the plant core serving it on the
loopback bus, on the virtual clock: who gets which slot, for how long, and what the start reports."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus_config.transport.loopback import Loopback
from bus_config.wire import codec
from bus_config.wire.codec import Slot, decode_claim_reply, encode_claim
from bus_config.wire.keys import Keys
from plant.claims import ClaimBook, Reservation, choose_slot
from plant.core import PlantCore, PlantSettings
from segment_agent.core import AgentCore
from tip_leader.core import LeaderCore

QUIET = logging.getLogger("test.claims")
QUIET.setLevel(logging.CRITICAL)
K = Keys("arm")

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
    assert choose_slot(1, set(), res, "a", 9.999) == 0
    assert choose_slot(1, set(), res, "a", 10.0) == 1  # expired: a reservation holds until, not at, its end


def test_choose_slot_is_idempotent_for_the_same_claimer() -> None:
    res = {2: Reservation("a", until=10.0)}
    assert choose_slot(3, set(), res, "a", 1.0) == 2
    assert choose_slot(3, set(), res, "a", 10.0) == 1  # its own reservation ran out: the lowest free one
    # ...unless the slot got held by a token meanwhile (someone else's): then a fresh one.
    assert choose_slot(3, {2}, res, "a", 1.0) == 1


def test_choose_slot_ignores_reservations_outside_1_to_n() -> None:
    assert choose_slot(2, set(), {7: Reservation("a", 10.0)}, "a", 0.0) == 1
    assert choose_slot(2, set(), {0: Reservation("a", 10.0)}, "a", 0.0) == 1


# ======================================================================= the book, with the time passed in


def test_book_reserves_then_token_holds_then_death_frees() -> None:
    book = ClaimBook(3, hold=5.0)
    t = 100.0
    assert book.claim("a", t) == Slot(1, False)
    assert book.claim("a", t) == Slot(1, False)  # a retried query
    assert book.claim("b", t) == Slot(2, False)
    assert book.claim("c", t) == Slot(3, True)  # slot N is the end segment
    assert book.claim("d", t) is None
    for i in (1, 2, 3):
        book.token(i, True)
    assert book.snapshot(t) == {"held": [1, 2, 3], "reserved": {}, "free": []}
    t += 60  # tokens hold slots for ever, reservations do not matter any more
    assert book.claim("d", t) is None
    book.token(2, False)  # agent 2 died: its slot is free for the replacement
    assert book.snapshot(t) == {"held": [1, 3], "reserved": {}, "free": [2]}
    assert book.claim("d", t) == Slot(2, False)
    assert book.claim("e", t) is None


def test_book_reservation_expires_without_a_token() -> None:
    book = ClaimBook(1, hold=5.0)
    assert book.claim("a", 100.0) == Slot(1, True)
    assert book.claim("b", 104.9) is None
    assert book.snapshot(104.9)["reserved"] == {1: "a"}
    assert book.snapshot(105.0) == {"held": [], "reserved": {}, "free": [1]}  # a never declared its token
    assert book.claim("b", 105.0) == Slot(1, True)


def test_book_ignores_tokens_outside_1_to_n_and_needs_a_slot() -> None:
    book = ClaimBook(2)
    book.token(5, True)
    book.token(0, True)
    assert book.snapshot(0.0)["held"] == []
    with pytest.raises(ValueError):
        ClaimBook(0)


ops = st.lists(st.tuples(st.sampled_from(["claim", "up", "down", "wait"]), st.integers(0, 6),
                         st.floats(0.0, 3.0)), max_size=60)


@given(n=st.integers(1, 5), script=ops)
@settings(max_examples=300, deadline=None, database=None)
def test_no_two_claimers_ever_share_a_slot(n: int, script: list[tuple[str, int, float]]) -> None:
    """Any interleaving of claims by 7 claimers, tokens appearing and vanishing, and time passing: a slot goes to
    one claimer at a time, never while a token holds it, a retry within the hold gets the same slot, and a claim
    is refused only when every slot is held or reserved by another claimer."""
    hold = 2.0
    book = ClaimBook(n, hold=hold)
    now = 0.0
    held: set[int] = set()
    owner: dict[int, tuple[str, float]] = {}  # slot -> (claimer, until), the test's own account
    for op, k, dt in script:
        if op == "wait":
            now += dt
        elif op in ("up", "down"):
            i = k % (n + 2)  # slots 0 and n+1 are out of range: ignored
            book.token(i, op == "up")
            if 1 <= i <= n and op == "up":
                held.add(i)
                owner.pop(i, None)  # the token holds the slot now: the reservation is dropped
            elif 1 <= i <= n:
                held.discard(i)
        else:
            claimer = f"c{k}"
            live = {i: c for i, (c, until) in owner.items() if until > now and i not in held}
            mine = [i for i, c in live.items() if c == claimer]
            slot = book.claim(claimer, now)
            if mine:
                assert slot == Slot(mine[0], mine[0] == n)  # a retry: the same slot
            elif slot is None:
                assert set(range(1, n + 1)) <= held | set(live)  # nothing free
            else:
                assert slot.index not in held and slot.index not in live, (slot, held, live)
                assert slot.index == min(set(range(1, n + 1)) - held - set(live))  # the lowest free one
                assert slot.is_end == (slot.index == n)
            if slot is not None:
                owner[slot.index] = (claimer, now + hold)
        snap = book.snapshot(now)
        assert snap["held"] == sorted(held)
        assert set(snap["reserved"]) & held == set()
        assert sorted(snap["held"] + list(snap["reserved"]) + snap["free"]) == list(range(1, n + 1))


# ======================================================================= the plant core serving claims


def claim(bus: Loopback, claimer: str) -> Slot | None:
    """One claim query on the loopback bus, as an agent's claim_slot makes it; the one reply it gets."""
    replies = bus.query(K.claim(), encode_claim(claimer))
    assert len(replies) == 1
    return decode_claim_reply(replies[0][1], claimer)


class Events:
    """Every event on the bus, decoded."""

    def __init__(self, bus: Loopback) -> None:
        self.all: list = []
        bus.taps.append(self.tap)

    def tap(self, _t: float, _sender: str, key: str, payload: bytes) -> None:
        if key == K.event():
            self.all.append(codec.decode("event", payload))

    def kinds(self, source: str = "plant") -> list[str]:
        return [e.kind for e in self.all if e.source == source]

    def of(self, kind: str) -> list:
        return [e for e in self.all if e.kind == kind]


def plant_bus(n: int, start_timeout: float = 10.0, claim_hold: float = 5.0) -> tuple[Loopback, PlantCore, Events]:
    bus = Loopback()
    events = Events(bus)
    core = PlantCore(PlantSettings(segments=n, duration=0.05, start_timeout=start_timeout, claim_hold=claim_hold),
                     log=QUIET)
    bus.add("plant", core)
    return bus, core, events


def add_agent(bus: Loopback, slot: Slot) -> AgentCore:
    agent = AgentCore(slot.index, end=slot.is_end, log=QUIET)
    bus.add(f"seg{slot.index}", agent)
    return agent


def test_claimed_slots_become_agents_and_a_killed_agent_s_slot_goes_to_its_replacement() -> None:
    bus, core, events = plant_bus(3, start_timeout=60.0)
    slots = [claim(bus, f"a{k}") for k in range(3)]
    assert slots == [Slot(1, False), Slot(2, False), Slot(3, True)]
    assert claim(bus, "spare") is None  # every slot reserved
    bus.run(until=0.0)
    assert [(e.segment, json.loads(e.detail)) for e in events.of("claim")] == [
        (1, {"claimer": "a0", "is_end": False}), (2, {"claimer": "a1", "is_end": False}),
        (3, {"claimer": "a2", "is_end": True})]
    for slot in slots:
        assert slot is not None
        add_agent(bus, slot)
    bus.run(until=1.0)
    assert core.claims.snapshot(bus.now) == {"held": [1, 2, 3], "reserved": {}, "free": []}
    bus.run(until=100.0)  # far past every reservation's hold: the tokens keep the slots
    assert claim(bus, "spare") is None
    bus.kill("seg2")
    bus.run(until=bus.now + 1.0)
    assert claim(bus, "spare") == Slot(2, False)
    assert events.kinds().count("death") == 1


def test_malformed_claims_get_no_reply_and_are_counted() -> None:
    bus, core, _events = plant_bus(2)
    for payload in (None, b"\xff\xff", encode_claim("x")[:1], b"", b"\x0a\x02\xff\xfe"):
        assert bus.query(K.claim(), payload) == []
    # a cut claim and a claimer that is not UTF-8 do not parse; b"" names nobody
    assert core.rejects.by_reason == {"parse": 4, "claimer": 1}
    assert claim(bus, "good") == Slot(1, False)


def test_a_plant_starts_without_a_slot_nobody_took_after_its_start_timeout() -> None:
    """Three of four slots claimed and held, the leader up: the start waits for slot 4 until start_timeout on
    the virtual clock, then reports it missing (and a reservation whose token is still pending) and runs."""
    bus, core, events = plant_bus(4, start_timeout=6.0, claim_hold=10.0)
    for k in range(3):
        slot = claim(bus, f"a{k}")
        assert slot is not None
        add_agent(bus, slot)
    assert claim(bus, "slow") == Slot(4, True)  # reserved, but its agent never comes
    bus.add("leader", LeaderCore(np.array([[0.0, 3.0, 0.0]]), 0.764, 0.01, log=QUIET))
    bus.run(until=5.999)
    assert core.phase == "waiting" and "start_incomplete" not in events.kinds()
    assert "1 of 4 segments [4] ([4] claimed, token pending)" in core.waiting_line(5.999, bus.now)
    bus.run(until=6.0)
    kinds = events.kinds()
    assert kinds.index("start_incomplete") + 1 == kinds.index("start")
    detail = json.loads(events.of("start_incomplete")[0].detail)
    assert detail == {"missing": [4], "leader": True, "claimed": [4]}
    assert core.done and core.status == "ok" and core.t_start == 6.0  # the run itself settles at that instant
    assert core.stats()["start_missing"] == [4] and len(core.tips) == core.ticks + 1


def test_a_plant_with_every_slot_held_starts_at_once() -> None:
    bus, core, events = plant_bus(2, start_timeout=6.0)
    for k in range(2):
        slot = claim(bus, f"a{k}")
        assert slot is not None
        add_agent(bus, slot)
    bus.add("leader", LeaderCore(np.array([[0.0, 2.0, 0.0]]), 0.764, 0.01, log=QUIET))
    bus.run(until=0.0)  # latency 0: the whole lockstep run settles at the instant it starts
    assert core.done and core.status == "ok" and "start_incomplete" not in events.kinds()
    assert core.t_start == 0.0 and len(core.tips) == core.ticks + 1


# ----------------------------------------------------------------------------- found by a mutation campaign


def test_the_plant_counts_a_tip_as_converged_strictly_inside_gamma() -> None:
    """plant/goal.py: converged is |tip - final waypoint| < gamma, the leader's switching rule (eq. 7-9): a tip
    on the gamma sphere is not, one just inside it is (3-4-5: the distance is exact)."""
    from plant.goal import GoalWatch

    goal = GoalWatch()
    assert goal.converged([3.0, 4.0, 0.0]) is None  # nothing announced yet
    event = codec.decode("event", codec.encode_event("waypoints", "leader", detail={
        "waypoints": [[9.0, 9.0, 0.0], [0.0, 0.0, 0.0]], "gamma": 5.0, "gain": 1.0}))
    assert goal.on_event(event) is True
    assert goal.error([3.0, 4.0, 0.0]) == 5.0
    assert goal.converged([3.0, 4.0, 0.0]) is False
    assert goal.converged([3.0, 3.999, 0.0]) is True
    assert goal.result([3.0, 4.0, 0.0]) == {"final_target": [0.0, 0.0, 0.0], "final_error": 5.0, "converged": False}
