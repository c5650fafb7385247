"""The protocol guards (bus_config/node/guards.py), with the time passed in: tick order per source and
rejections counted and logged at most once per interval per reason."""

from __future__ import annotations

import logging

import pytest

from bus_config.node.guards import RejectCounter, TickGuard
from bus_config.wire.codec import BadMessage


def why(guard: TickGuard, source: str, tick: int, stage: int, now: float, vouched: bool = False) -> str:
    with pytest.raises(BadMessage) as info:
        guard.check(source, tick, stage, now, vouched)
    return info.value.reason


def test_ticks_must_rise_per_source() -> None:
    g = TickGuard()
    g.check("seg1", 5, 0, 0.0)
    g.check("seg1", 5, 1, 0.0)  # a later stage of the same tick
    g.check("seg2", 1, 0, 0.0)  # sources are independent
    assert why(g, "seg1", 5, 1, 0.0) == "duplicate"
    assert why(g, "seg1", 5, 0, 0.0) == "stale"
    assert why(g, "seg1", 4, 3, 0.0) == "stale"  # an older tick, whatever its stage
    assert not g.accept("seg1", 4, 3, 0.0)
    assert g.accept("seg1", 6, 0, 0.0)
    assert g.accept("seg1", 10**12, 0, 0.0)  # the default guard has no window
    assert g.newest("seg1") == (10**12, 0) and g.newest("seg2") == (1, 0) and g.newest("seg3") is None
    g.reset("seg1")
    assert g.accept("seg1", 1, 0, 0.0)
    g.reset()
    assert g.newest("seg1") is None and g.newest("seg2") is None


def test_the_window_against_forged_far_future_ticks() -> None:
    g = TickGuard(max_ahead=64, max_stage=3)
    g.check("p", 10, 0, 0.0)
    assert why(g, "p", 75, 0, 0.0) == "future"  # 65 past the newest
    g.check("p", 74, 0, 0.0)  # 64 past: inside the window
    assert why(g, "p", 74 + 65, 0, 0.0) == "future"
    g.check("p", 74 + 65, 0, 0.0, vouched=True)  # bounded by the caller's own clock: a genuine jump
    assert g.newest("p") == (139, 0)
    assert why(g, "p", 140, 4, 0.0) == "range"
    g.check("p", 140, 3, 0.0)
    fresh = TickGuard(max_ahead=64)
    fresh.check("q", 2**64 - 1, 0, 0.0)  # a source's first message sets where it is: nothing to be ahead of


def test_a_far_jump_followed_in_order_is_the_source_moving_on_and_one_forged_tick_is_not() -> None:
    """A receiver handed only the newest of its backlog (``keep``) sees its source jump far ahead: the first such
    message is refused, the next one that follows it within the window is taken.  A lone forged far-future tick
    leaves the genuine ones after it untouched, and a later jump needs two messages of its own again."""
    g = TickGuard(max_ahead=64, resync_after=3.0)
    g.check("plant", 541, 0, 0.0)
    assert why(g, "plant", 620, 0, 0.01) == "future"  # 79 past: on its own it could be forged
    g.check("plant", 653, 0, 0.02)  # 33 past that one, in order: the source is there
    assert g.newest("plant") == (653, 0)
    assert why(g, "plant", 653 + 65, 0, 0.03) == "future"
    assert why(g, "plant", 653 + 65, 0, 0.04) == "future"  # the same tick again does not follow it
    assert why(g, "plant", 653 + 65 + 65, 0, 0.05) == "future"  # nor one beyond the window past it
    assert g.newest("plant") == (653, 0)
    g.check("plant", 654, 0, 0.06)  # the genuine next tick: the lone far ones changed nothing
    assert why(g, "plant", 2**64 - 1, 0, 0.07) == "future"  # forged
    g.check("plant", 655, 0, 0.08)
    assert why(g, "plant", 2**64 - 2, 0, 0.09) == "future"  # a second forged one, but after a genuine one
    assert g.newest("plant") == (655, 0)
    assert why(g, "plant", 654 + 65 + 1, 3, 0.1) == "future"
    g.reset("plant")
    g.check("plant", 10, 0, 0.11)  # a reset source starts afresh, no jump remembered
    assert why(g, "plant", 10 + 65, 0, 0.12) == "future"


def test_two_forged_far_ticks_in_order_hold_the_genuine_ones_up_for_one_message() -> None:
    g = TickGuard(max_ahead=64, resync_after=3.0)
    g.check("plant", 100, 0, 0.0)
    assert why(g, "plant", 2**64 - 2, 0, 0.01) == "future"
    g.check("plant", 2**64 - 1, 0, 0.02)  # forged, in order: taken for a jump
    g.check("plant", 101, 0, 0.03)  # the genuine next tick goes on from before the jump: back on that line
    assert g.newest("plant") == (101, 0)
    assert why(g, "plant", 101, 0, 0.04) == "duplicate" and why(g, "plant", 100, 0, 0.04) == "stale"
    g.check("plant", 102, 0, 0.05)
    # a genuine jump: the ticks from before it never come again, and a forged one from then is one message
    assert why(g, "plant", 300, 0, 0.06) == "future"
    g.check("plant", 301, 0, 0.07)
    assert why(g, "plant", 250, 0, 0.08) == "stale"  # before the old line's window: not from it
    g.check("plant", 150, 0, 0.09)  # forged on the old line, within its window: taken...
    assert why(g, "plant", 302, 0, 0.10) == "future"  # ...so the genuine next one is held up
    g.check("plant", 303, 0, 0.11)  # for that one message
    assert g.newest("plant") == (303, 0)


def test_a_refused_far_tick_is_followed_within_max_ahead_of_it_and_not_one_tick_more() -> None:
    """Far-future ticks (more than ``max_ahead`` past the newest) are refused unless the source's message before was
    refused so too and this one follows it within ``max_ahead`` (docs/design.md, "Agent"; ``TickGuard``): exactly
    ``max_ahead`` past the refused tick is within the window and taken, one tick more is not and is refused."""
    window = 64
    g = TickGuard(max_ahead=window, resync_after=3.0)
    g.check("plant", 100, 0, 0.0)
    refused = 100 + window + 1
    assert why(g, "plant", refused, 0, 0.01) == "future"
    g.check("plant", refused + window, 0, 0.02)  # exactly the window past the refused one: the source moved on
    assert g.newest("plant") == (refused + window, 0)
    g = TickGuard(max_ahead=window, resync_after=3.0)
    g.check("plant", 100, 0, 0.0)
    assert why(g, "plant", refused, 0, 0.01) == "future"
    assert why(g, "plant", refused + window + 1, 0, 0.02) == "future"  # one tick beyond it: could be forged
    assert g.newest("plant") == (100, 0)


def test_back_from_a_jump_within_max_ahead_of_where_the_source_was_and_not_one_tick_more() -> None:
    """After a jump taken, the next message that goes on in order from where the source was before it, within
    ``max_ahead``, is taken and puts the source back on that line (the jump was two forged ticks; ``TickGuard``,
    docs/design.md "Agent"): exactly ``max_ahead`` past where it was is within the window, one tick more is stale."""
    window = 64
    g = TickGuard(max_ahead=window, resync_after=3.0)
    g.check("plant", 100, 0, 0.0)
    assert why(g, "plant", 2**64 - 2, 0, 0.01) == "future"
    g.check("plant", 2**64 - 1, 0, 0.02)  # forged, in order: taken for a jump from (100, 0)
    assert why(g, "plant", 100 + window + 1, 0, 0.03) == "stale"  # one tick beyond the window: not from that line
    g.check("plant", 100 + window, 0, 0.04)  # exactly the window past where it was: back on the old line
    assert g.newest("plant") == (100 + window, 0)


def test_resync_after_a_quiet_spell_but_duplicates_stay_duplicates() -> None:
    g = TickGuard(max_ahead=64, max_stage=3, resync_after=3.0)
    g.check("p", 10, 0, 1000.0)
    g.check("p", 74, 0, 1000.0)  # a forged tick inside the window: accepted...
    assert not g.accept("p", 11, 0, 1002.0)  # ...so genuine ones look stale for a while,
    assert not g.accept("p", 12, 0, 1003.0)  # (3 s since the last accepted one: not more than 3 s)
    assert g.accept("p", 12, 0, 1003.5)  # but not for good: after 3 s without an accepted message, resync
    assert g.newest("p") == (12, 0)
    assert why(g, "p", 12, 0, 1010.0) == "duplicate"  # a duplicate stays a duplicate, however late
    assert g.accept("p", 10**9, 0, 1020.0)  # quiet long enough: any tick, the window too
    assert why(g, "p", 10**9 + 1, 4, 1100.0) == "range"  # a stage out of range never passes


def test_round_zero_after_a_short_pause_starts_a_new_run() -> None:
    g = TickGuard(max_ahead=64, resync_after=3.0, restart_after=0.125)  # binary fractions: exact differences
    g.check("plant", 299, 0, 0.0)
    assert why(g, "plant", 0, 0, 0.0625) == "stale"  # too soon: a running source does not start over
    assert why(g, "plant", 0, 0, 0.125) == "stale"  # 0.125 s quiet is not more than 0.125 s
    assert why(g, "plant", 1, 0, 0.25) == "stale"  # after the pause only round (0, 0) starts a new run
    assert why(g, "plant", 0, 1, 0.25) == "stale"
    g.check("plant", 0, 0, 0.25)
    assert g.newest("plant") == (0, 0)
    g.check("plant", 1, 0, 0.25)
    assert why(g, "plant", 500, 0, 0.25) == "future"
    g.check("plant", 500, 0, 0.25, vouched=True)
    assert g.newest("plant") == (500, 0)


def test_reject_counter_counts_everything_and_logs_each_reason_once_per_interval(
        caplog: pytest.LogCaptureFixture) -> None:
    logger = logging.getLogger("test.reject")
    rc = RejectCounter(logger, interval=1.0, name="seg2 rejected")
    with caplog.at_level(logging.WARNING, logger="test.reject"):
        for _ in range(5):
            rc.reject("size", "p has 2 values", 100.0)
        rc.reject(BadMessage("nonfinite", "p holds nan"), "", 100.0)
        assert [r.getMessage() for r in caplog.records] == [
            "seg2 rejected: rejected 1 message(s) [size] since last report; last: p has 2 values",
            "seg2 rejected: rejected 1 message(s) [nonfinite] since last report; last: nonfinite: p holds nan"]
        rc.reject("size", "x", 100.5)
        assert len(caplog.records) == 2  # within the interval: counted, not logged
        rc.reject("size", "last one", 101.0)  # an interval after the last line: logged, with the count since
        assert len(caplog.records) == 3
        assert "rejected 6 message(s) [size]" in caplog.records[-1].getMessage()
        assert caplog.records[-1].getMessage().endswith("last: last one")
        rc.reject("size", "pending", 101.2)
        rc.reject(ValueError("odd"), "", 101.2)  # another exception: named by its type
        assert len(caplog.records) == 4
        rc.flush()
        assert "rejected 1 message(s) [size]" in caplog.records[-1].getMessage()
        assert caplog.records[-1].getMessage().endswith("last: pending")
        rc.flush()
        assert len(caplog.records) == 5  # nothing pending: nothing more
    assert rc.total == 10
    assert rc.by_reason == {"size": 8, "nonfinite": 1, "ValueError": 1}
    rc.by_reason["size"] = 0  # a copy
    assert rc.counts["size"] == 8


def test_after_a_jump_taken_no_tick_from_before_it_is_taken_again() -> None:
    """Back from a forged jump, the source goes on from where it was: a replay of where it was, or of a tick it
    has passed since, is stale, as it would be without the jump."""
    g = TickGuard(max_ahead=64, resync_after=3.0)
    g.check("plant", 100, 0, 0.0)
    assert why(g, "plant", 2**64 - 2, 0, 0.01) == "future"
    g.check("plant", 2**64 - 1, 0, 0.02)  # forged, in order: taken for a jump from (100, 0)
    assert why(g, "plant", 100, 0, 0.03) == "stale"  # where it was before the jump: no message after it
    assert why(g, "plant", 99, 3, 0.03) == "stale"
    g.check("plant", 101, 0, 0.04)  # the genuine next one: back on the old line
    g.check("plant", 110, 0, 0.05)
    assert why(g, "plant", 105, 0, 0.06) == "stale"  # passed since: the jump is over
    assert why(g, "plant", 101, 2, 0.06) == "stale"


def test_a_reset_source_forgets_its_jump_too() -> None:
    g = TickGuard(max_ahead=64, resync_after=3.0)
    g.check("seg3", 100, 0, 0.0)
    assert why(g, "seg3", 2**64 - 2, 0, 0.01) == "future"
    g.check("seg3", 2**64 - 1, 0, 0.02)  # a jump from (100, 0) taken
    g.reset("seg3")  # a restarted neighbour: its ticks afresh
    g.check("seg3", 200, 0, 0.03)
    assert why(g, "seg3", 150, 0, 0.04) == "stale"  # no old line to go back to
    g.reset()
    g.check("seg3", 2**64 - 1, 0, 0.05)
    assert why(g, "seg3", 150, 0, 0.06) == "stale"
