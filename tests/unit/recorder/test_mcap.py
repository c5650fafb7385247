"""The recording: what the recorder's core and ``recorder/recording.py`` write, read back independently.

The runs are recorded in process (the cores on the loopback bus with a :class:`RecordingNode`, the same
core and file writer as the recorder process); the files are read with the ``mcap`` package's own readers
and ``mcap_protobuf``'s generic decoder (built from the file's FileDescriptorSet) as well as with
``recorder.mcap_read``.  Cut and damaged copies stand for a recorder killed mid-chunk and a bad disk.
"""

from __future__ import annotations

import itertools
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from chain_messages import sense_bytes
from recordings import Recorded, chunk_bodies, cut, damaged_copy, record, small_chunks

from bus_config.transport.loopback import Loopback
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from bus_config.wire.schema import MESSAGE_TYPES, file_descriptor_set_bytes
from concord.config import RunConfig
from concord.sim.vectorised import simulate
from recorder.mcap_read import MAGIC, McapFile, McapReadError, is_mcap
from recorder.recording import RecordingNode

N = 5
T = 150
TARGET = [-1.5, 3.0, 1.0]
SCHEMA_OF = {"sense": "concord.v1.Sense", "state": "concord.v1.State", "cmd": "concord.v1.Cmd",
             "term": "concord.v1.LeaderTerm", "tip": "concord.v1.Tip", "event": "concord.v1.Event"}
KEYS = Keys("arm")


@pytest.fixture(scope="module")
def euler_run(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    """A lockstep run of N = 5 segments for T = 150 ticks (Euler, dt 0.01), 3D target, recorded."""
    return record(tmp_path_factory.mktemp("euler") / "run.mcap", segments=N, duration=T * 0.01, target=TARGET)


def _summary(path: Path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return make_reader(f).get_summary()


# ---------------------------------------------------------------- what is on file


def test_per_channel_counts_schemas_and_sequences(euler_run: Recorded) -> None:
    """One channel per key with its kind's protobuf schema; every round of every kind once; sequence
    numbers 1, 2, ... per channel; the summary's statistics, our reader and the recorder's counts agree."""
    summary = _summary(euler_run.path)
    assert summary is not None and summary.statistics is not None
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    fds = file_descriptor_set_bytes()
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        if ch.topic == "/scene":
            assert schema.name == "foxglove.SceneUpdate"
            continue
        kind = ch.topic.rsplit("/", 1)[-1] if "/seg/" in ch.topic else {"concord/arm/tip": "tip",
                                                                         "concord/arm/leader/term": "term",
                                                                         "concord/arm/event": "event"}[ch.topic]
        assert ch.message_encoding == "protobuf", ch.topic
        assert (schema.encoding, schema.name, schema.data) == ("protobuf", SCHEMA_OF[kind], fds), ch.topic

    rounds: dict[str, Counter] = {}
    last_seq: dict[str, int] = {}
    with McapFile(euler_run.path) as mf:
        for ch, _lt, _pt, seq, data in mf.messages():
            assert seq == last_seq.get(ch.topic, 0) + 1, ch.topic
            last_seq[ch.topic] = seq
            if ch.kind in ("sense", "state", "cmd", "term", "tip"):
                msg = codec.decode(ch.kind, data, index=ch.index)
                rounds.setdefault(ch.topic, Counter())[(msg.tick, msg.stage)] += 1
        assert mf.complete and mf.bad_chunks == 0
    assert last_seq == counts  # our reader and the summary agree
    # the plant senses ticks 0..T (T marked final); the agents answer 0..T-1 with a state and a command; the
    # leader answers every tip 0..T with a term.  On the loopback nothing is lost, so nothing is re-sent.
    want = {"sense": T + 1, "state": T, "cmd": T}
    for i in range(1, N + 1):
        for kind, ticks in want.items():
            topic = KEYS.of(kind, i)
            assert rounds[topic] == Counter({(k, 0): 1 for k in range(ticks)}), topic
    assert rounds[KEYS.tip()] == Counter({(k, 0): 1 for k in range(T + 1)})
    assert rounds[KEYS.term()] == Counter({(k, 0): 1 for k in range(T + 1)})
    assert len(counts) == 3 * N + 4  # senses, states, commands, tip, term, events and the scene
    stats = euler_run.stats
    assert stats["malformed"] == 0 and stats["file_error"] is None
    assert stats["channels"] == {t: c for t, c in counts.items() if t != "/scene"}
    # a scene every 10th tick, from tick 0 to T (T = 150 is one of them)
    assert counts["/scene"] == stats["scenes"] == len(range(0, T + 1, 10))


def test_the_recording_is_the_simulation(euler_run: Recorded) -> None:
    """Lockstep on the loopback equals ``concord sim``: the recorded tips are the simulation's, bit for bit."""
    cfg = RunConfig(segments=N, duration=T * 0.01, target=TARGET)
    sim = simulate(cfg, cfg.waypoints(), record_chords=False)
    tips = {}
    with McapFile(euler_run.path) as mf:
        for _ch, _lt, _pt, _seq, data in mf.messages(("tip",)):
            msg = codec.decode("tip", data)
            tips[msg.tick] = list(msg.tip)
    assert np.array([tips[k] for k in range(T + 1)]).tobytes() == sim.tips.tobytes()


def test_publish_times_are_sim_times_and_log_times_increase(euler_run: Recorded) -> None:
    last = -1
    with McapFile(euler_run.path) as mf:
        for ch, log_time, pub_time, _seq, data in mf.messages():
            if ch.topic == "/scene":  # drawn from the sense just filed, at its time
                assert log_time == last
                continue
            assert log_time > last  # the loopback recorder keeps its log times strictly increasing
            last = log_time
            if ch.kind in ("sense", "tip"):
                msg = codec.decode(ch.kind, data)
                assert pub_time == round(msg.sim_time * 1e9) == round(msg.tick * 0.01 * 1e9)
            elif ch.kind in ("state", "cmd", "term"):  # no sim time of their own: their tick's
                msg = codec.decode(ch.kind, data)
                assert pub_time == round(msg.tick * 0.01 * 1e9)


def test_events_announce_the_run(euler_run: Recorded) -> None:
    with McapFile(euler_run.path) as mf:
        events = [codec.decode("event", d) for _c, _l, _p, _s, d in mf.messages(("event",))]
    kinds = [e.kind for e in events]
    assert {"config", "start", "waypoints", "run_end"} <= set(kinds) and kinds[-1] == "run_end"
    config = json.loads(next(e.detail for e in events if e.kind == "config"))
    assert (config["segments"], config["gain"], config["dt"], config["ticks"]) == (N, 0.764, 0.01, T)
    wp = json.loads(next(e.detail for e in events if e.kind == "waypoints"))
    assert wp["waypoints"] == [TARGET] and (wp["gain"], wp["gamma"]) == (0.764, 0.01)
    start = json.loads(next(e.detail for e in events if e.kind == "start"))
    assert (start["dt"], start["integrator"], start["mode"]) == (0.01, "euler", "lockstep")
    assert json.loads(events[-1].detail) == {"status": "ok", "ticks": T}
    joins = {e.source: json.loads(e.detail) for e in events if e.kind == "join" and e.source.startswith("seg")}
    assert sorted(joins) == [f"seg{i}" for i in range(1, N + 1)]
    assert all(KEYS.sense(i) in joins[f"seg{i}"]["keys"] for i in range(1, N + 1))


def test_tips_decoded_generically_follow_the_law(euler_run: Recorded) -> None:
    """The tip channel decoded by ``mcap_protobuf`` (classes built from the file's own descriptors): the
    leader's recorded |E| is |tip - target| of those tips, and Euler's |E_k| = |E0| (1 - K dt)^k holds to
    first order in dt (the run at dt/2, not recorded, halves the deviation)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from concord.analysis.theory import discrete_rate_deviation

    tips, errors = {}, {}
    with open(euler_run.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, _ch, _m, msg in reader.iter_decoded_messages(topics=[KEYS.tip(), KEYS.term()]):
            assert type(msg) not in MESSAGE_TYPES.values()
            if schema.name == "concord.v1.Tip":
                tips[msg.tick] = np.array(msg.tip)
            else:
                errors[msg.tick] = msg.error
    assert sorted(tips) == sorted(errors) == list(range(T + 1))
    E = np.array([np.linalg.norm(tips[k] - TARGET) for k in range(T + 1)])
    np.testing.assert_allclose([errors[k] for k in range(T + 1)], E, rtol=4 * np.finfo(float).eps)
    dev = discrete_rate_deviation(E, 0.764, 0.01)
    half = simulate(RunConfig(segments=N, duration=T * 0.01, dt=0.005, target=TARGET), np.array([TARGET]))
    dev_half = discrete_rate_deviation(np.linalg.norm(half.tips - TARGET, axis=1), 0.764, 0.005)
    assert 2 ** 0.5 < dev / dev_half < 2 ** 1.5  # first order: an observed order within 1/2 of 1


def test_scene_channel_is_a_foxglove_scene_of_the_robot(euler_run: Recorded) -> None:
    """Every 10th tick a SceneUpdate (metres): N arcs of 16 points chained base to tip, the waypoint,
    target and tip spheres; the last arc ends at the recorded tip (eq. 21), the first starts at the base."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with McapFile(euler_run.path) as mf:
        tips = {m.tick: np.array(m.tip) for m in (codec.decode("tip", r[4]) for r in mf.messages(("tip",)))}
    with open(euler_run.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        scenes = [m for _s, _c, _m, m in reader.iter_decoded_messages(topics=["/scene"])]
    assert len(scenes) == len(range(0, T + 1, 10))
    for scene in scenes[1:]:  # from tick 10 on the leader's waypoints are known
        entity = scene.entities[0]
        tick = round((entity.timestamp.seconds + entity.timestamp.nanos * 1e-9) / 0.01)
        assert len(entity.lines) == N and all(len(line.points) == 16 for line in entity.lines)
        pts = [np.array([[q.x, q.y, q.z] for q in line.points]) / 0.01 for line in entity.lines]
        np.testing.assert_allclose(pts[0][0], 0.0, atol=1e-12)
        for a, b in itertools.pairwise(pts):
            np.testing.assert_allclose(a[-1], b[0], atol=1e-12)  # one arc starts where the one before ends
        np.testing.assert_allclose(pts[-1][-1], tips[tick], atol=1e-12)
        assert len(entity.spheres) == 3  # waypoint, target, tip
        positions = [np.array([s.pose.position.x, s.pose.position.y, s.pose.position.z]) / 0.01
                     for s in entity.spheres]
        np.testing.assert_allclose(positions[0], TARGET, atol=1e-12)
        np.testing.assert_allclose(positions[1], TARGET, atol=1e-12)
        np.testing.assert_allclose(positions[2], tips[tick], atol=1e-12)


# ---------------------------------------------------------------- malformed payloads


def test_malformed_payloads_are_recorded_verbatim_and_counted(tmp_path: Path) -> None:
    """A recorder files what it hears, byte for byte, and counts what does not parse or names another index."""
    out = tmp_path / "bad.mcap"
    bus = Loopback()
    node = RecordingNode(out, robot="bad")
    bus.add("recorder", node)
    keys = Keys("bad")
    good = codec.encode_sense(3, 0, 2, 0.03, [1.0, 0.0, 0.0], np.eye(3), True, True)
    garbage = [b"\xff\xff\xff", codec.encode_state(1, 0, 1, [1, 2, 3], np.eye(3))]  # bad bytes; index 1 on seg 2
    for key, payload in ((keys.sense(2), good), (keys.state(2), garbage[0]), (keys.state(2), garbage[1])):
        bus.publish(key, payload, sender="test")
    bus.run(until=1.0)
    node.close()
    assert node.malformed.total == 2 and set(node.malformed.by_reason) == {"parse", "index"}
    with McapFile(out) as mf:
        got = [(ch.topic, data) for ch, _l, _p, _s, data in mf.messages()]
        assert mf.complete
    assert got == [(keys.sense(2), good), (keys.state(2), garbage[0]), (keys.state(2), garbage[1])]


# ---------------------------------------------------------------- what survives a killed or damaged file


def _theirs(path: Path) -> Counter:
    """Messages per topic as mcap's own stream reader reads them (it raises at a torn end or no footer)."""
    from mcap.reader import NonSeekingReader

    out: Counter = Counter()
    with open(path, "rb") as f:
        try:
            for _s, ch, _m in NonSeekingReader(f).iter_messages(log_time_order=False):
                out[ch.topic] += 1
        except Exception:
            pass
    return out


def test_a_cut_file_keeps_every_whole_chunk(euler_run: Recorded, tmp_path: Path) -> None:
    """Cut a recorder-style file (small chunks) anywhere: the reader yields every message of the chunks
    that are whole, as mcap's own reader does, and says the file is not complete."""
    small = tmp_path / "small.mcap"
    total = small_chunks(euler_run.path, small)
    data = small.read_bytes()
    bodies = chunk_bodies(data)
    seen = []
    for fraction in (0.3, 0.5, 0.7):
        part = cut(small, tmp_path / f"cut{fraction}.mcap", int(fraction * len(data)))
        with McapFile(part) as mf:
            ours = Counter(ch.topic for ch, *_ in mf.messages())
            assert not mf.complete and mf.truncated_bytes > 0
            whole = sum(1 for _s, end in bodies if end <= int(fraction * len(data)))
            assert mf.chunks == whole
        assert ours == _theirs(part)
        seen.append(sum(ours.values()))
    assert 0 < seen[0] < seen[1] < seen[2] < total


def test_a_damaged_chunk_is_skipped_and_counted(euler_run: Recorded, tmp_path: Path) -> None:
    """One flipped byte inside a middle chunk (its CRC fails): the chunks after it are still read."""
    bad, bodies = damaged_copy(euler_run.path, tmp_path)
    with McapFile(bad) as mf:
        tip_ticks = {codec.decode("tip", m[4]).tick for m in mf.messages(("tip",))}
        assert mf.complete and mf.bad_chunks == 1 and mf.chunks == len(bodies) - 1
    assert 0 in tip_ticks and T in tip_ticks  # the first and the last chunks are read
    assert len(tip_ticks) < T + 1  # the damaged one's ticks are not


def test_is_mcap_reads_the_magic_of_a_regular_file_only(tmp_path: Path) -> None:
    import os

    (tmp_path / "a.mcap").write_bytes(MAGIC + b"rest")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap at all")
    os.mkfifo(tmp_path / "fifo.mcap")  # not opened: that would wait for a writer
    assert is_mcap(tmp_path / "a.mcap")
    assert not any(is_mcap(tmp_path / name) for name in ("junk.mcap", "fifo.mcap", "missing.mcap", "."))


def test_not_an_mcap_file_is_named(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    with pytest.raises(McapReadError, match="not an MCAP file"):
        McapFile(junk)
    with pytest.raises(McapReadError, match="cannot read"):
        McapFile(tmp_path / "missing.mcap")


# ---------------------------------------------------------------- found by a mutation campaign


def _data_end(data: bytes) -> int:
    """Where the data-end record of an MCAP file ends (the summary section follows it)."""
    import struct

    pos = len(MAGIC)
    while True:
        op, length = struct.unpack_from("<BQ", data, pos)
        pos += 9 + length
        if op == 0x0F:
            return pos


def test_a_file_cut_after_its_data_end_is_complete(euler_run: Recorded, tmp_path: Path) -> None:
    """A writer killed while it wrote the summary section left every message: the data-end record is where a
    complete data section ends, the rest (summary, footer) is no data."""
    small = tmp_path / "small.mcap"
    total = small_chunks(euler_run.path, small)
    data = small.read_bytes()
    end = _data_end(data)
    assert end < len(data)  # a summary section follows
    part = cut(small, tmp_path / "no_summary.mcap", end)
    with McapFile(part) as mf:
        assert sum(1 for _ in mf.messages()) == total
        assert mf.complete and mf.truncated_bytes == 0 and mf.bad_chunks == 0


def test_a_second_pass_counts_what_the_first_did(euler_run: Recorded) -> None:
    with McapFile(euler_run.path) as mf:
        first = sum(1 for _ in mf.messages())
        seen = mf.seen
        assert seen == first  # every message's channel is known: all of them yielded
        assert sum(1 for _ in mf.messages(("tip",))) == T + 1
        assert mf.seen == seen  # not the two passes added


def test_a_chunk_whose_uncompressed_size_is_wrong_is_skipped(euler_run: Recorded, tmp_path: Path) -> None:
    """The chunk's records and CRC are intact, its uncompressed-size field (after start and end time) one too
    large: the chunk does not say what it holds, so it is counted damaged and reading goes on after it."""
    import struct

    small = tmp_path / "small.mcap"
    small_chunks(euler_run.path, small)
    data = bytearray(small.read_bytes())
    bodies = chunk_bodies(bytes(data))
    start, _end = bodies[len(bodies) // 2]
    (usize,) = struct.unpack_from("<Q", data, start + 16)
    struct.pack_into("<Q", data, start + 16, usize + 1)
    bad = tmp_path / "usize.mcap"
    bad.write_bytes(bytes(data))
    with McapFile(bad) as mf:
        list(mf.messages())
        assert mf.complete and mf.bad_chunks == 1 and mf.chunks == len(bodies) - 1


# ---------------------------------------------------------------- the writer itself (recorder/mcap_out.py)


def _tip(tick: int) -> bytes:
    return codec.encode_tip(tick, 0, tick * 0.01, [0.1, 0.2, 3.0], np.eye(3), 3, 3)


def test_the_open_chunk_is_written_once_it_is_flush_interval_old(tmp_path: Path) -> None:
    """The SIGKILL loss bound: ``maybe_flush`` closes the open chunk once the chunk's *first* message is
    ``flush_interval`` s old (a steady stream does not keep postponing it), never an empty one, and what it
    wrote reads back from the file before it is closed."""
    from fake_clock import FakeClock

    from recorder.mcap_out import McapLog

    clock = FakeClock(10.0)
    path = tmp_path / "flush.mcap"
    log = McapLog(path, chunk_size=1 << 20, flush_interval=1.0, clock=clock)
    try:
        clock.now = 20.0
        assert not log.maybe_flush() and log.flushes == 0  # nothing pending: no chunk to close
        log.write_topic(KEYS.tip(), _tip(0), 1)  # the chunk opens at 20.0
        clock.now = 20.6
        log.write_topic(KEYS.tip(), _tip(1), 2)  # a later message does not reopen it
        assert not log.maybe_flush()
        clock.now = 21.0  # exactly flush_interval after its first message
        assert log.maybe_flush() and log.flushes == 1
        assert not log.maybe_flush() and log.flushes == 1  # nothing left pending
        with McapFile(path) as mf:  # on disk now, though the file is still open
            assert [seq for _c, _l, _p, seq, _d in mf.messages()] == [1, 2] and not mf.complete
        clock.now = 30.0
        log.write_topic(KEYS.tip(), _tip(2), 3)  # a new chunk opens at 30.0
        clock.now = 30.9
        assert not log.maybe_flush()
        clock.now = 31.0
        assert log.maybe_flush() and log.flushes == 2
    finally:
        log.close()


def test_one_schema_per_message_kind_however_many_channels(tmp_path: Path) -> None:
    """Every channel of a kind shares its kind's schema: N sense channels and a tip channel make two schemas,
    and each channel carries its kind and segment index as metadata."""
    from recorder.mcap_out import McapLog

    path = tmp_path / "schemas.mcap"
    with McapLog(path) as log:
        for i in range(1, 4):
            log.write_topic(KEYS.sense(i), codec.encode_sense(0, 0, i, 0.0, [1.0, 0.0, 0.0], np.eye(3), i > 1,
                                                              i < 3, i == 3), i)
        log.write_topic(KEYS.tip(), _tip(0), 9)
    summary = _summary(path)
    assert summary is not None
    assert sorted(s.name for s in summary.schemas.values()) == [SCHEMA_OF["sense"], SCHEMA_OF["tip"]]
    meta = {ch.topic: dict(ch.metadata) for ch in summary.channels.values()}
    assert meta == {**{KEYS.sense(i): {"kind": "sense", "index": str(i)} for i in range(1, 4)},
                    KEYS.tip(): {"kind": "tip"}}


def test_a_new_recording_replaces_a_longer_file_at_its_path(tmp_path: Path) -> None:
    """Whatever a path held before (a longer file) is gone: the file is exactly what the writer wrote, and it
    reads back complete."""
    from recorder.mcap_out import McapLog

    path = tmp_path / "old.mcap"
    path.write_bytes(b"\xaa" * 100_000)
    with McapLog(path) as log:
        log.write_topic(KEYS.tip(), _tip(0), 1)
    assert path.stat().st_size == log.bytes_written < 100_000
    with McapFile(path) as mf:
        assert sum(1 for _ in mf.messages()) == 1 and mf.complete and mf.truncated_bytes == 0


# ---------------------------------------------------------------- the recording (recorder/recording.py)


def test_a_scene_carries_its_sim_time_and_the_last_due_one_is_written_at_finish(tmp_path: Path) -> None:
    """A scene's publish time is the sim time of its tick (its log time the receive time of the sense it was
    drawn at); a due scene the run's last senses never completed (the end segment's sense of tick 10 lost) is
    written by ``finish``, at the finish's log time."""
    from recorder.core import RecorderCore
    from recorder.recording import Recording

    out = tmp_path / "scene.mcap"
    core = RecorderCore("arm")
    rec = Recording(out, scene_every=10, malformed=core.malformed)
    t0, t1, t_end = 5_000_000_000, 6_000_000_000, 7_000_000_000
    rec.write(core.file(KEYS.sense(1), sense_bytes(0, 1, 2), t0 - 1, 0.0), 0.0)
    rec.write(core.file(KEYS.sense(2), sense_bytes(0, 2, 2), t0, 0.0), 0.0)  # the end segment's: tick 0 drawn
    rec.write(core.file(KEYS.sense(1), sense_bytes(10, 1, 2), t1, 0.0), 0.0)  # tick 10 without its end sense
    assert rec.stats()["scenes"] == 1
    rec.finish(t_end)
    with McapFile(out) as mf:
        scenes = [(log_time, pub) for ch, log_time, pub, _s, _d in mf.messages() if ch.topic == "/scene"]
        assert mf.complete
    assert scenes == [(t0, 0), (t_end, round(10 * 0.01 * 1e9))]


def test_a_write_that_fails_once_ends_the_file_there_and_says_why(tmp_path: Path) -> None:
    """A full disk that frees again: the write that failed ends the file (nothing is written after it, lest
    the file hold a hole), the failure is the one named, and every message is still counted."""
    import errno

    from recorder.core import RecorderCore
    from recorder.recording import Recording

    out = tmp_path / "once.mcap"
    core = RecorderCore("arm")
    rec = Recording(out, chunk_size=1, malformed=core.malformed)  # every message its own chunk, written at once
    assert rec.mcap is not None
    sink = rec.mcap._sink
    real_write, calls = sink.write, []

    def fail_once(data: bytes) -> int:
        calls.append(len(data))
        if len(calls) == 8:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(data)

    sink.write = fail_once  # type: ignore[method-assign]
    sizes, failed_at = [], None
    for tick in range(50):
        rec.write(core.file(KEYS.tip(), _tip(tick), 1_000 + tick, 0.0), 0.0)
        sizes.append(out.stat().st_size)
        if rec.file_error is not None and failed_at is None:
            failed_at = tick
    assert failed_at is not None and rec.file_error == f"{out}: No space left on device"
    assert set(sizes[failed_at:]) == {sizes[failed_at]} and rec.mcap is None  # the file grew no more
    rec.finish(10_000)
    stats = rec.stats()
    assert stats["file_error"] == f"{out}: No space left on device" and stats["channels"] == {KEYS.tip(): 50}
    with McapFile(out) as mf:
        ticks = [codec.decode("tip", m[4]).tick for m in mf.messages(("tip",))]
        assert not mf.complete
    assert ticks == list(range(len(ticks))) and 0 < len(ticks) < 50


class _View:
    """A live view that fails as told: ``add`` on its second message, ``flush`` always."""

    def __init__(self) -> None:
        self.added: list[str] = []
        self.flushes = 0

    def add(self, kind: str, msg: object) -> None:
        self.added.append(kind)
        if len(self.added) == 2:
            raise ValueError("cannot draw this")

    def flush(self, final: bool = False) -> None:
        self.flushes += 1
        raise ConnectionError("viewer gone")


def test_a_failing_view_is_counted_and_dropped_and_never_costs_the_file(tmp_path: Path) -> None:
    """The view is fed every parsed message of a drawn kind; a message it cannot draw is counted as a ``view``
    rejection, a failing stream is dropped (said once, in the stats) and the file is written whole all the same."""
    from recorder.core import RecorderCore
    from recorder.recording import Recording

    out = tmp_path / "view.mcap"
    core = RecorderCore("arm")
    view = _View()
    rec = Recording(out, view=view, malformed=core.malformed)
    for tick in range(3):
        rec.write(core.file(KEYS.tip(), _tip(tick), 1_000 + tick, 0.0), 0.0)
    assert view.added == ["tip"] * 3 and core.malformed.by_reason == {"view": 1}
    rec.flush_view()
    assert rec.view is None and rec.rerun_error is not None and "viewer gone" in rec.rerun_error
    rec.write(core.file(KEYS.tip(), _tip(3), 1_003, 0.0), 0.0)
    rec.finish(2_000)
    assert view.added == ["tip"] * 3 and view.flushes == 1  # not fed, not flushed again
    stats = rec.stats()
    assert stats["channels"] == {KEYS.tip(): 4} and stats["messages"] == 4 and stats["file_error"] is None
    with McapFile(out) as mf:
        assert [codec.decode("tip", m[4]).tick for m in mf.messages(("tip",))] == [0, 1, 2, 3] and mf.complete


def test_scene_every_0_writes_no_scene(tmp_path: Path) -> None:
    """``--scene-every 0`` means no scene: no /scene channel, no scene count, only the messages heard."""
    from recorder.core import RecorderCore
    from recorder.recording import Recording

    out = tmp_path / "noscene.mcap"
    core = RecorderCore("arm")
    rec = Recording(out, scene_every=0, malformed=core.malformed)
    for tick in range(3):
        rec.write(core.file(KEYS.sense(1), sense_bytes(tick, 1, 1), 1_000 + tick, 0.0), 0.0)
    rec.finish(2_000)
    assert "scenes" not in rec.stats() and rec.scene is None
    with McapFile(out) as mf:
        assert [ch.topic for ch, *_ in mf.messages()] == [KEYS.sense(1)] * 3


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_offered_compression_reads_back(tmp_path: Path, compression: str) -> None:
    from recorder.mcap_out import McapLog

    path = tmp_path / f"{compression}.mcap"
    with McapLog(path, compression=compression) as log:
        log.write_topic(KEYS.tip(), _tip(0), 1)
    with McapFile(path) as mf:
        assert sum(1 for _ in mf.messages()) == 1 and mf.complete


def test_an_unknown_compression_is_refused_before_the_file_is_touched(tmp_path: Path) -> None:
    from recorder.mcap_out import McapLog

    path = tmp_path / "gz.mcap"
    with pytest.raises(ValueError, match="compression must be one of zstd, lz4, none"):
        McapLog(path, compression="gzip")
    assert not path.exists()


def test_a_topic_of_no_message_kind_is_a_raw_channel_without_a_schema(tmp_path: Path) -> None:
    """A liveliness key (a concord key of no message kind) and a foreign topic are written as raw bytes:
    ``application/octet-stream``, schema 0, no kind metadata; only the concord message gets a schema.  Every
    message is counted, per topic and in all."""
    from recorder.mcap_out import McapLog

    path = tmp_path / "raw.mcap"
    with McapLog(path) as log:
        assert log.write_topic(KEYS.alive(1), b"\x01", 1).kind is None
        assert log.write_topic("/other/topic", b"\x02\x03", 2).kind is None
        log.write_topic(KEYS.tip(), _tip(0), 3)
        log.write_topic(KEYS.tip(), _tip(1), 4, 10_000_000)
        assert log.messages == 4 and log.counts() == {KEYS.alive(1): 1, "/other/topic": 1, KEYS.tip(): 2}
    summary = _summary(path)
    assert summary is not None
    got = {ch.topic: (ch.message_encoding, ch.schema_id, dict(ch.metadata)) for ch in summary.channels.values()}
    assert got[KEYS.alive(1)] == got["/other/topic"] == ("application/octet-stream", 0, {})
    assert [s.name for s in summary.schemas.values()] == [SCHEMA_OF["tip"]]
    with McapFile(path) as mf:
        assert [(ch.topic, data) for ch, _l, _p, _s, data in mf.messages()][:2] == [(KEYS.alive(1), b"\x01"),
                                                                                    ("/other/topic", b"\x02\x03")]
        # without a publish time of its own a message is published when it is logged
        assert [(log_time, pub) for _c, log_time, pub, _s, _d in mf.messages()] == [(1, 1), (2, 2), (3, 3),
                                                                                    (4, 10_000_000)]


def test_closing_twice_writes_the_summary_once(tmp_path: Path) -> None:
    """``close`` is idempotent: a second one (the ``with`` block's exit after an explicit close) neither fails
    nor changes the file."""
    from recorder.mcap_out import McapLog

    path = tmp_path / "twice.mcap"
    with McapLog(path) as log:
        log.write_topic(KEYS.tip(), _tip(0), 1)
        log.close()
        size = path.stat().st_size
    assert path.stat().st_size == size == log.bytes_written and log.closed
    with McapFile(path) as mf:
        assert sum(1 for _ in mf.messages()) == 1 and mf.complete
