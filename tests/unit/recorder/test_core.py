"""The recorder's bookkeeping (recorder/core.py): when it declares its token, and how :meth:`RecorderCore.file`
classifies, parses and times each message."""

from __future__ import annotations

import logging
import math

import pytest
from fuzzing import rot_z

from bus_config.node.core import CoreBase, Outputs, Subscribe, Token, Watch
from bus_config.transport.loopback import Loopback
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from bus_config.wire.schema import MESSAGE_TYPES
from recorder.core import MAX_NS, TICK_MEMORY, RecorderCore, as_ns

K = Keys("arm")
LOG_NS = 123_456_789  # the receive time a message without a usable time of its own is filed at
R = rot_z(0.2)


def recorder(**kw: object) -> RecorderCore:
    return RecorderCore("arm", log=logging.getLogger("test.recorder"), **kw)  # type: ignore[arg-type]


# ------------------------------------------------------------------ the token


def test_without_expectations_the_token_is_declared_at_once() -> None:
    core = recorder()
    assert core.start(0.0) == [Subscribe(K.all()), Token(K.recorder_alive())]
    assert core.declared and core.timer is None


def test_the_token_waits_for_every_expected_token() -> None:
    core = recorder(expect_segments=2, expect_leader=True, expect_timeout=30.0)
    assert core.start(1.0) == [Subscribe(K.all()), Watch(f"{K.root}/**")]
    assert core.timer == 31.0
    assert core.on_liveliness(K.alive(1), True, 2.0) == []
    assert core.on_liveliness(K.leader_alive(), True, 2.0) == []
    assert core.on_liveliness(K.alive(3), True, 2.0) == []  # not one it waits for
    assert core.on_liveliness(K.alive(1), False, 3.0) == []  # gone again: it counts no more
    assert core.on_liveliness(K.alive(2), True, 4.0) == []
    assert core.missing == [K.alive(1)]
    assert core.on_liveliness(K.alive(1), True, 5.0) == [Token(K.recorder_alive())]
    assert core.declared and core.timer is None and core.missing == []
    assert core.on_liveliness(K.alive(2), True, 6.0) == []  # declared once


def test_the_token_is_declared_at_the_timeout_with_what_is_missing_logged(caplog: pytest.LogCaptureFixture) -> None:
    core = recorder(expect_segments=2, expect_timeout=10.0)
    core.start(0.0)
    core.on_liveliness(K.alive(2), True, 1.0)
    with caplog.at_level(logging.WARNING, logger="test.recorder"):
        assert core.on_timer(10.0) == [Token(K.recorder_alive())]
    assert core.missing == [K.alive(1)] and K.alive(1) in caplog.text
    assert core.on_timer(11.0) == [] and core.on_liveliness(K.alive(1), True, 12.0) == []


def test_on_the_loopback_the_token_follows_the_last_expected_token(caplog: pytest.LogCaptureFixture) -> None:
    bus = Loopback()
    core = recorder(expect_segments=1, expect_leader=True, expect_timeout=60.0)
    node = bus.add("rec", core)

    class Holder(CoreBase):  # a node holding one token
        def __init__(self, key: str) -> None:
            self.key = key

        def start(self, now: float) -> Outputs:
            return [Token(self.key)]

    bus.add("seg1", Holder(K.alive(1)))
    bus.at(7.0, lambda: bus.add("leader", Holder(K.leader_alive())))
    bus.run(until=6.9)
    assert not core.declared
    with caplog.at_level(logging.WARNING, logger="test.recorder"):
        bus.run(until=100.0)
    assert core.declared and K.recorder_alive() in node.tokens and core.missing == []
    assert core.timer is None and "without having seen" not in caplog.text  # the timeout never came


def test_on_the_loopback_the_timeout_declares_the_token() -> None:
    bus = Loopback()
    core = recorder(expect_segments=3, expect_timeout=5.0)
    node = bus.add("rec", core)
    bus.run(until=4.9)
    assert not core.declared
    bus.run(until=5.0)
    assert core.declared and K.recorder_alive() in node.tokens


# ------------------------------------------------------------------ filing


def sense(tick: int, sim_time: float, index: int = 1) -> bytes:
    return codec.encode_sense(tick, 0, index, sim_time, [0.5, 0.1, 0.9], R, False, True)


def tip(tick: int, sim_time: float) -> bytes:
    return codec.encode_tip(tick, 0, sim_time, [0.1, 0.2, 3.0], R, 3, 3)


def test_sim_timed_messages_are_filed_at_their_sim_time() -> None:
    core = recorder()
    filed = core.file(K.sense(2), sense(7, 0.07, 2), LOG_NS, 1.0)
    assert (filed.kind, filed.segment, filed.msg.tick) == ("sense", 2, 7)
    assert filed.publish_time == round(0.07 * 1e9) and filed.log_time == LOG_NS
    assert core.file(K.tip(), tip(8, 0.08), LOG_NS, 1.0).publish_time == round(0.08 * 1e9)


def test_tick_timed_messages_take_their_ticks_stamped_time() -> None:
    core = recorder()
    core.file(K.sense(1), sense(5, 0.05), LOG_NS, 1.0)  # tick 5 stamped at 0.05 s: dt = 0.01
    state = codec.encode_state(5, 0, 2, [0.5, 0.1, 0.9], R)
    cmd = codec.encode_cmd(5, 1, 2, [0.0, 0.0, 0.1], [0.0, 0.0, 0.0])
    term = codec.encode_term(5, 0, 3, [0.1, 0.0, 0.0])
    stamped = round(0.05 * 1e9)
    assert core.file(K.state(2), state, LOG_NS, 1.0).publish_time == stamped
    assert core.file(K.cmd(2), cmd, LOG_NS, 1.0).publish_time == stamped
    assert core.file(K.term(), term, LOG_NS, 1.0).publish_time == stamped
    # a tick never stamped: tick * dt, dt from the first stamped tick after 0
    later = codec.encode_state(40, 0, 2, [0.5, 0.1, 0.9], R)
    assert core.dt == 0.05 / 5
    assert core.file(K.state(2), later, LOG_NS, 1.0).publish_time == round(40 * (0.05 / 5) * 1e9)
    assert core.file(K.state(2), codec.encode_state(0, 0, 2, [0.5, 0.1, 0.9], R), LOG_NS, 1.0).publish_time == 0


def test_before_any_stamped_tick_a_tick_timed_message_is_filed_at_its_receive_time() -> None:
    core = recorder()
    state = codec.encode_state(9, 0, 2, [0.5, 0.1, 0.9], R)
    assert core.file(K.state(2), state, LOG_NS, 1.0).publish_time == LOG_NS
    core.file(K.sense(1), sense(0, 0.0), LOG_NS, 1.0)  # tick 0 gives no dt
    assert core.dt is None and core.file(K.state(2), state, LOG_NS, 1.0).publish_time == LOG_NS


def test_events_take_their_sim_time_or_their_ticks() -> None:
    core = recorder()
    core.file(K.tip(), tip(3, 0.3), LOG_NS, 1.0)
    timed = codec.encode_event("stale", "plant", tick=9, sim_time=0.9, segment=2)
    ticked = codec.encode_event("join", "seg2", tick=3)
    untimed = codec.encode_event("config", "sim")
    assert core.file(K.event(), timed, LOG_NS, 1.0).publish_time == round(0.9 * 1e9)
    assert core.file(K.event(), ticked, LOG_NS, 1.0).publish_time == round(0.3 * 1e9)
    assert core.file(K.event(), untimed, LOG_NS, 1.0).publish_time == 0  # tick 0, sim time 0


@pytest.mark.parametrize("hostile", [math.nan, math.inf, -math.inf, -1.0, 1e300, MAX_NS / 1e9 * 2])
def test_a_hostile_sim_time_falls_back_to_the_receive_time(hostile: float) -> None:
    core = recorder()
    assert core.file(K.tip(), tip(4, hostile), LOG_NS, 1.0).publish_time == LOG_NS
    event = codec.encode_event("stale", "plant", tick=4, sim_time=hostile)
    assert core.file(K.event(), event, LOG_NS, 1.0).publish_time == LOG_NS
    assert core.dt is None  # no dt from a time that is none


def test_as_ns_bounds() -> None:
    assert as_ns(0.0, 7) == 0 and as_ns(1.5, 7) == 1_500_000_000
    assert as_ns(9e9, 7) == 9_000_000_000_000_000_000 and as_ns(9.3e9, 7) == 7  # 2^63 ns is about 9.22e9 s
    assert as_ns(-1e-9, 7) == 7 and as_ns(math.nan, 7) == 7


def test_a_malformed_message_is_counted_and_still_filed() -> None:
    core = recorder()
    good = codec.encode_state(5, 0, 2, [0.5, 0.1, 0.9], R)
    short = MESSAGE_TYPES["tip"](tick=1, tip=[0.1, 0.2], r_end=R.reshape(-1).tolist()).SerializeToString()  # 2 of 3
    cases = ((K.state(3), b"\xff\xff\xff", "parse"), (K.state(3), good, "index"), (K.tip(), short, "size"))
    for key, payload, reason in cases:  # (a state on seg/3's key that says 2: index)
        filed = core.file(key, payload, LOG_NS, 1.0)
        assert filed.payload == payload and filed.msg is None and filed.publish_time == LOG_NS
        assert (filed.kind, filed.segment) == (("state", 3) if key == K.state(3) else ("tip", None))
        assert core.malformed.by_reason.get(reason) == 1, reason
    assert core.stats()["malformed"] == 3


def test_full_validation_also_checks_values() -> None:
    nan_state = codec.encode_state(5, 0, 2, [math.nan, 0.1, 0.9], R)
    assert recorder().file(K.state(2), nan_state, LOG_NS, 1.0).msg is not None  # it parses: filed as is
    strict = recorder(validate="full")
    assert strict.file(K.state(2), nan_state, LOG_NS, 1.0).msg is None and strict.malformed.total == 1


def test_a_key_of_no_concord_message_is_filed_without_a_kind() -> None:
    core = recorder()
    for key in (f"{K.root}/something/else", K.alive(2)):
        filed = core.file(key, b"raw", LOG_NS, 1.0)
        assert (filed.kind, filed.segment, filed.msg, filed.publish_time) == (None, None, None, LOG_NS)
    assert core.stats() == {"malformed": 0, "malformed_by_reason": {}, "unknown_keys": 2}


class Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_hostile_keys_are_counted_and_dropped_without_a_cache_entry_a_channel_or_a_log_line_each() -> None:
    """Junk keys, malformed keys, another robot's and indices past the segment limit: counted, one log line
    (rate-limited, the same ``now``), nothing cached, no channel opened, nothing listed in the stats."""
    from bus_config.defaults import MAX_SEGMENTS
    from recorder.recording import Recording

    log = logging.getLogger("test.recorder.hostile_keys")
    lines = Lines()
    log.addHandler(lines)
    log.propagate = False
    try:
        core = RecorderCore("arm", log=log)
        rec = Recording(None, log=log, malformed=core.malformed)
        n = 2000
        hostile = [k for i in range(n) for k in (f"{K.root}/junk/{i}", f"{K.root}/seg/0{i}/sense",
                                                  f"{K.root}/seg/{MAX_SEGMENTS + 1 + i}/cmd",
                                                  f"concord/other/seg/{i + 1}/state")]
        for key in hostile:
            filed = core.file(key, b"\xff", LOG_NS, 5.0)
            assert filed.kind is None
            rec.write(filed, 5.0)
        assert core.stats()["unknown_keys"] == len(hostile) and core.dropped.by_reason == {"key": len(hostile)}
        assert core.kinds == {} and rec.channels == {} and rec.stats()["channels"] == {}
        assert len(lines.lines) == 1  # the first; the rest wait for the next report
        core.flush()
        assert len(lines.lines) == 2 and f"rejected {len(hostile) - 1} message(s) [key]" in lines.lines[1]
        for key in (K.sense(MAX_SEGMENTS), K.tip(), K.sense(MAX_SEGMENTS)):  # the limit itself is a robot's key
            rec.write(core.file(key, b"\xff", LOG_NS, 6.0), 6.0)
        assert set(core.kinds) == set(rec.channels) == {K.sense(MAX_SEGMENTS), K.tip()}
        assert rec.stats()["channels"] == {K.sense(MAX_SEGMENTS): 2, K.tip(): 1}
        assert core.dropped.total == len(hostile)
    finally:
        log.removeHandler(lines)


def test_the_tick_memory_keeps_the_newest_half_when_full() -> None:
    core = recorder()
    for t in range(TICK_MEMORY + 1):
        core.file(K.tip(), tip(t, t * 0.01), LOG_NS, 1.0)
    assert len(core.tick_ns) == TICK_MEMORY // 2 and min(core.tick_ns) == TICK_MEMORY + 1 - TICK_MEMORY // 2
    state = codec.encode_state(3, 0, 2, [0.5, 0.1, 0.9], R)  # a forgotten tick: tick * dt
    assert core.file(K.state(2), state, LOG_NS, 1.0).publish_time == round(3 * 0.01 * 1e9)


def test_tick_0_is_sim_time_0_before_any_stamped_tick() -> None:
    core = recorder()
    state = codec.encode_state(0, 0, 2, [0.5, 0.1, 0.9], R)
    assert core.dt is None and core.file(K.state(2), state, LOG_NS, 1.0).publish_time == 0


def test_a_ticks_first_stamp_holds_against_a_later_message_of_the_tick() -> None:
    """Every sense and the tip of a tick carry its sim time: the first one filed stamps it, and a later one saying
    otherwise (or nothing a time can be) does not move the tick's other messages."""
    core = recorder()
    core.file(K.tip(), tip(5, 0.05), LOG_NS, 1.0)
    core.file(K.sense(1), sense(5, 7.0), LOG_NS, 1.0)
    core.file(K.sense(2), sense(5, math.nan, 2), LOG_NS, 1.0)
    state = codec.encode_state(5, 0, 2, [0.5, 0.1, 0.9], R)
    assert core.file(K.state(2), state, LOG_NS, 1.0).publish_time == round(0.05 * 1e9)


# ------------------------------------------------------------------ found by a mutation campaign (recorder/core.py)


def test_as_ns_rounds_to_the_nearest_nanosecond() -> None:
    """MCAP times are whole ns, the sim time's nearest: 2.6 ns is 3 ns, not the 2 a truncation gives, and a
    time a hair below a whole ns (8.19 s is 8189999999.999999 ns in floating point) is that whole ns."""
    assert as_ns(2.6e-9, 7) == 3 and as_ns(2.4e-9, 7) == 2
    assert 8.19 * 1e9 < 8_190_000_000 and as_ns(8.19, 7) == 8_190_000_000


def test_dt_is_taken_from_the_first_stamped_tick_after_0_and_kept() -> None:
    """``tick * dt`` for an unstamped tick uses the dt of the first stamped tick after 0 (as tick_time says): a
    later stamp that implies another step does not change it."""
    core = recorder()
    core.file(K.tip(), tip(5, 0.05), LOG_NS, 1.0)  # dt = 0.01
    core.file(K.tip(), tip(10, 0.2), LOG_NS, 1.0)  # would say 0.02
    assert core.dt == 0.05 / 5
    state = codec.encode_state(40, 0, 2, [0.5, 0.1, 0.9], R)
    assert core.file(K.state(2), state, LOG_NS, 1.0).publish_time == round(40 * (0.05 / 5) * 1e9)
