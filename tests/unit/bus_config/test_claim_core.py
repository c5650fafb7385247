"""The agent's end of the slot claim as a core (bus_config/node/claim.py ``ClaimCore``), on a fake clock.

Its adapter against a plant core on the loopback bus is tests/unit/bus_config/test_claim_wire.py.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus_config import defaults as D
from bus_config.node.claim import ClaimCore, Claimed, GiveUp, Query, Step, Wait
from bus_config.wire import concord_pb2 as pb
from bus_config.wire.codec import Slot, decode_claim, decode_claim_reply

QUIET = logging.getLogger("test.claim_core")
QUIET.setLevel(logging.CRITICAL)
RETRY = (0.1, 1.0)


def reply(index: int, is_end: bool = False, claimer: str = "me") -> bytes:
    return pb.ClaimReply(claimer=claimer, index=index, is_end=is_end, hold=5.0).SerializeToString()


def run(core: ClaimCore, answers: Callable[[int, float], list[bytes]], *, query_time: float = 0.0,
        limit: int = 100) -> tuple[Step, list[float], list[float]]:
    """Drive ``core`` as its adapter does, on a fake clock from 0: query k (from 0) at time t gets
    ``answers(k, t)``, which takes ``query_time`` s; each Wait moves the clock to its ``until``.

    The final step, the waits asked for, and the times of the queries."""
    now = 0.0
    waits: list[float] = []
    queried: list[float] = []
    step = core.start(now)
    for _ in range(limit):
        if isinstance(step, Claimed | GiveUp):
            return step, waits, queried
        if isinstance(step, Query):
            assert decode_claim(step.payload) == core.claimer
            queried.append(now)
            payloads = answers(len(queried) - 1, now)
            now += query_time
            claimed = None
            for payload in payloads:
                claimed = core.on_reply(payload, now)
                if claimed is not None:
                    break
            step = claimed if claimed is not None else core.on_query_end(now)
        else:
            assert step.until == pytest.approx(now + step.delay) and core.timer == step.until
            waits.append(step.delay)
            now = step.until
            step = core.on_timer(now)
    raise AssertionError(f"no end after {limit} steps")


def silent(k: int, t: float) -> list[bytes]:
    return []


def test_the_wait_doubles_up_to_its_cap_while_no_plant_answers_then_a_good_reply_is_claimed() -> None:
    core = ClaimCore("me", retry=RETRY, log=QUIET)
    step, waits, queried = run(core, lambda k, t: [reply(2, True)] if k == 7 else [])
    assert step == Claimed(Slot(2, True)) and core.slot == Slot(2, True) and core.done and core.timer is None
    assert waits == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0, 1.0]
    assert queried == pytest.approx([0.0, 0.1, 0.3, 0.7, 1.5, 2.5, 3.5, 4.5])
    assert core.stats() == {"queries": 8, "replies": 1, "rejected": {}}


def test_every_slot_taken_is_asked_again_with_the_same_backoff() -> None:
    core = ClaimCore("me", retry=(0.5, 2.0), log=QUIET)
    step, waits, _ = run(core, lambda k, t: [reply(0)] if k < 4 else [reply(1)])  # index 0: none free
    assert step == Claimed(Slot(1, False))
    assert waits == [0.5, 1.0, 2.0, 2.0]


def test_the_deadline_gives_up_once_a_query_ends_past_it_and_not_before() -> None:
    core = ClaimCore("me", timeout=2.0, retry=RETRY, log=QUIET)
    step, waits, queried = run(core, silent)
    assert isinstance(step, GiveUp) and "none within 2s" in step.reason and "no plant answers" in step.reason
    assert queried[-2] < 2.0 <= queried[-1]  # the last query began after the deadline, the one before it ahead
    assert waits == [0.1, 0.2, 0.4, 0.8, 1.0] and core.done and core.timer is None
    # a query's own time counts: with 1 s per query, the deadline has passed when the 2nd ends
    slow = ClaimCore("me", timeout=2.0, retry=RETRY, log=QUIET)
    step, waits, _ = run(slow, silent, query_time=1.0)
    assert isinstance(step, GiveUp) and waits == [0.1]
    # no timeout: it never gives up by itself
    forever = ClaimCore("me", retry=RETRY, log=QUIET)
    with pytest.raises(AssertionError, match="no end"):
        run(forever, silent, limit=1000)
    assert forever.queries == 501 and not forever.done  # the first, and one per two steps


def test_a_malformed_reply_is_counted_and_the_claim_goes_on() -> None:
    core = ClaimCore("me", retry=RETRY, log=QUIET)
    garbage = [b"\xff\xff", reply(1, claimer="someone-else"), b"\x08"]  # garbled, not mine, cut
    step, waits, _ = run(core, lambda k, t: garbage if k < 2 else [*garbage, reply(3)])
    assert step == Claimed(Slot(3, False)) and waits == [0.1, 0.2]
    assert core.rejects.by_reason == {"parse": 6, "claimer": 3} and core.rejects.total == 9
    assert core.stats()["replies"] == 3 * 3 + 1


@pytest.mark.parametrize("index", [D.MAX_SEGMENTS + 1, 2**32 - 1])
def test_an_index_outside_the_segment_range_is_refused(index: int) -> None:
    core = ClaimCore("me", retry=RETRY, log=QUIET)
    step = core.start(0.0)
    assert core.on_reply(reply(index), 0.0) is None and core.rejects.by_reason == {"range": 1}
    assert core.on_reply(reply(D.MAX_SEGMENTS, True), 0.0) == Claimed(Slot(D.MAX_SEGMENTS, True))  # the edge
    assert isinstance(step, Query)


def test_an_out_of_range_reply_alone_is_no_slot_and_the_claim_goes_on() -> None:
    core = ClaimCore("me", retry=RETRY, log=QUIET)
    step, waits, _ = run(core, lambda k, t: [reply(D.MAX_SEGMENTS + 1)] if k == 0 else [reply(1)])
    assert step == Claimed(Slot(1, False)) and waits == [0.1] and core.rejects.by_reason == {"range": 1}


def test_the_first_good_reply_wins_and_later_inputs_change_nothing() -> None:
    core = ClaimCore("me", retry=RETRY, log=QUIET)
    core.start(0.0)
    assert core.on_reply(reply(2), 0.0) == Claimed(Slot(2, False))
    assert core.on_reply(reply(5), 0.1) is None  # a second plant's answer: the claim is over
    assert core.on_query_end(0.1) == core.on_timer(0.2) == core.on_stop(0.3) == Claimed(Slot(2, False))
    assert core.queries == 1


def test_stop_gives_up_and_stays_given_up() -> None:
    core = ClaimCore("me", retry=RETRY, log=QUIET)
    core.start(0.0)
    assert isinstance(core.on_query_end(0.0), Wait)
    assert core.on_stop(0.05) == GiveUp("stopped") and core.done and core.timer is None
    assert core.on_timer(0.1) == GiveUp("stopped") and core.on_reply(reply(1), 0.1) is None


def test_a_changed_reason_is_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("test.claim_core.reasons")
    core = ClaimCore("me", retry=RETRY, log=log)
    with caplog.at_level(logging.INFO, logger=log.name):
        run(core, lambda k, t: [] if k < 3 else [reply(0)] if k < 6 else [reply(1)])
    lines = [r.getMessage() for r in caplog.records if "asking again" in r.getMessage()]
    assert lines == ["claim me: no plant answers; asking again", "claim me: every slot is taken; asking again"]


def test_bad_settings_are_refused() -> None:
    for retry in ((0.0, 1.0), (2.0, 1.0), (-1.0, 1.0)):
        with pytest.raises(ValueError, match="retry"):
            ClaimCore("me", retry=retry)
    with pytest.raises(ValueError, match="timeout"):
        ClaimCore("me", timeout=-1.0, retry=RETRY)


@given(payloads=st.lists(st.one_of(st.binary(max_size=40),
                                   st.builds(reply, st.integers(0, 2**32 - 1), st.booleans(),
                                             st.sampled_from(["me", "you", ""]))), max_size=8))
@settings(max_examples=200, deadline=None)
def test_whatever_the_replies_a_claimed_slot_is_mine_and_in_range(payloads: list[bytes]) -> None:
    core = ClaimCore("me", timeout=1.0, retry=RETRY, log=QUIET)
    core.start(0.0)
    claimed = None
    for payload in payloads:
        claimed = core.on_reply(payload, 0.5)
        if claimed is not None:
            break
    if claimed is not None:
        assert 1 <= claimed.slot.index <= D.MAX_SEGMENTS
        assert claimed.slot == decode_claim_reply(payload, "me")  # the reply it broke off at
    else:
        assert core.on_query_end(0.5) == Wait(0.6, 0.1)
        assert core.on_timer(0.6) == Query(core.request)
        assert isinstance(core.on_query_end(1.0), GiveUp)
