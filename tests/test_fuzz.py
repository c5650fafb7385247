"""Hostile input: every decoder and every process's message handler, fed random and mutated payloads.

The handlers are the real classes (``segment_agent.process.Agent``, ``plant.process.Plant``,
``tip_leader.process.Leader``, ``recorder.process.Recorder``) on an in-memory stand-in for
``bus_config.transport.bus.Bus``.  The properties:

* no exception escapes a decoder (only ``BadMessage``) or a handler;
* whatever a process publishes decodes as valid: no NaN or infinity leaves it;
* the plant's state stays finite (and its frames orthonormal) whatever commands arrive;
* no poisoning: after a burst of hostile messages, genuine rounds are served again
  (a forged far-future tick, a huge stage or an out-of-order neighbour cannot stall
  a process for good), and a process's subscriptions stay bounded.

``tests/fuzz_atheris.py`` drives the same handlers from atheris (coverage-guided) when it is
installed; ``tests/test_secure.py`` fuzzes a running system over the bus.
"""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from fuzzing import KINDS, FakeBus, HypothesisSource, hostile, valid
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_config.node.guards import TickGuard
from bus_config.transport.claim import decode_claim, decode_claim_reply, encode_claim, encode_claim_reply
from bus_config.wire import codec, keys
from bus_config.wire.codec import BadMessage

ROOT = Path(__file__).resolve().parents[1]
LOG = logging.getLogger("fuzz")
LOG.setLevel(logging.ERROR)  # rejections are counted; their log lines would only slow the examples down
K = keys.Keys("arm")
FUZZ = settings(max_examples=150, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def assert_published_valid(bus: FakeBus) -> None:
    for key, payload in bus.published:
        codec.decode_key(key, payload)  # BadMessage here: the process sent NaN, inf or garbage


# ======================================================================= decoders


@given(kind=st.sampled_from(KINDS), data=st.data())
@FUZZ
def test_decoders_raise_only_bad_message_and_return_only_valid(kind: str, data: st.DataObject) -> None:
    src = HypothesisSource(data)
    raw = hostile(src, kind, valid(kind), tick=10, n=3)
    for idx, mx in ((None, None), (2, 3), (None, 3)):
        try:
            msg = codec.decode(kind, raw, index=idx, max_index=mx)
        except BadMessage:
            continue
        for f in msg.DESCRIPTOR.fields:  # whatever passes is finite
            if f.type == f.TYPE_DOUBLE:
                values = list(getattr(msg, f.name)) if f.is_repeated else [getattr(msg, f.name)]
                assert all(math.isfinite(x) for x in values), (kind, f.name)
    key = K.sense(2) if kind == "sense" else None
    if key is not None:
        try:
            codec.decode_key(key, raw, max_index=3, robot="arm")
        except BadMessage:
            pass


@given(data=st.binary(max_size=300), claimer=st.text(max_size=20))
@settings(max_examples=200, deadline=None, database=None)
def test_claim_decoders_raise_only_bad_message(data: bytes, claimer: str) -> None:
    for raw in (data, encode_claim("abc") + data, encode_claim_reply("abc", None, 1.0)[: len(data)]):
        for fn in (decode_claim, lambda p: decode_claim_reply(p, claimer or "abc")):
            try:
                fn(raw)
            except BadMessage:
                pass


def test_tick_guard_window_and_resync() -> None:
    clock = Clock()
    g = TickGuard(max_ahead=64, max_stage=3, resync_after=3.0, clock=clock)
    g.check("p", 10)
    for bad, why in ((75, "future"), (10, "duplicate"), (9, "stale")):
        with pytest.raises(BadMessage) as err:
            g.check("p", bad)
        assert err.value.reason == why
    with pytest.raises(BadMessage) as err:
        g.check("p", 11, 4)
    assert err.value.reason == "range"
    g.check("p", 74)  # inside the window: accepted...
    clock.t += 2.0
    assert not g.accept("p", 11)  # ...so genuine ones look stale for a while,
    clock.t += 1.5
    assert g.accept("p", 12)  # but not for good: after 3 s without an accepted message, resync
    assert g.newest("p") == (12, 0)
    clock.t += 10.0
    with pytest.raises(BadMessage):
        g.check("p", 12)  # a duplicate stays a duplicate
    g.reset("p")
    g.check("p", 10**9)  # a forgotten source starts anywhere


# ======================================================================= segment agent


def make_agent(i: int, n: int = 3):
    from segment_agent.process import Agent

    bus = FakeBus(f"seg{i}")
    agent = Agent(bus, i, "lockstep", LOG)
    clock = Clock()
    agent.guard.clock = clock
    return agent, bus, clock


def agent_round(agent, i: int, n: int, tick: int) -> None:
    agent.handle("sense", (K.sense(i), valid("sense", tick=tick, index=i, n=n)))
    for j in (i - 1, i + 1):
        if 1 <= j <= n:
            agent.handle("state", (K.state(j), valid("state", tick=tick, index=j, n=n)))
    if i == n:
        agent.handle("term", (K.term(), valid("term", tick=tick, index=i, n=n)))


@pytest.mark.parametrize("i", [1, 2, 3])
@given(data=st.data())
@FUZZ
def test_agent_survives_hostile_input_and_is_not_poisoned(i: int, data: st.DataObject) -> None:
    n = 3
    agent, bus, clock = make_agent(i, n)
    agent_round(agent, i, n, 10)
    assert [m.tick for m in bus.sent("cmd")] == [10]
    src = HypothesisSource(data)
    targets = [("sense", K.sense(i), i), ("state", K.state(min(i + 1, n + 1)), min(i + 1, n + 1)),
               ("state", K.state(max(i - 1, 1)), max(i - 1, 1)), ("term", K.term(), n)]
    for _ in range(data.draw(st.integers(1, 12))):
        kind, key, idx = data.draw(st.sampled_from(targets))
        raw = hostile(src, kind, valid(kind, tick=data.draw(st.sampled_from([10, 11, 12])), index=idx, n=n),
                      tick=11, n=n)
        agent.handle(kind, (key, raw))  # nothing may escape
    assert_published_valid(bus)
    served = []
    for tick in range(11, 11 + 50):  # genuine rounds, 0.1 s apart: a stalled source resyncs after 3 s
        clock.t += 0.1
        before = len(bus.sent("cmd"))
        agent_round(agent, i, n, tick)
        if len(bus.sent("cmd")) > before and bus.sent("cmd")[-1].tick == tick:
            served.append(tick)
    assert served[-10:] == list(range(51, 61)), served[-12:]
    assert len(bus.declared_subscriptions) <= 8, bus.declared_subscriptions
    assert_published_valid(bus)


def test_agent_rejects_far_future_ticks_and_huge_inputs() -> None:
    agent, bus, _clock = make_agent(3)
    agent_round(agent, 3, 3, 10)
    agent.handle("sense", (K.sense(3), valid("sense", tick=10 + 10**6, index=3)))
    agent.handle("state", (K.state(2), valid("state", tick=10 + 10**6, index=2)))
    agent.handle("term", (K.term(), valid("term", tick=2**63, index=3)))
    assert agent.rejects.by_reason.get("future", 0) == 3
    agent_round(agent, 3, 3, 11)
    assert [m.tick for m in bus.sent("cmd")] == [10, 11]
    # a neighbour state so large that the law overflows: no NaN leaves the agent
    agent.handle("sense", (K.sense(3), valid("sense", tick=12, index=3)))
    agent.handle("state", (K.state(2), valid("state", tick=12, index=2, p=[1.7e308, 1.7e308, 0.0])))
    agent.handle("term", (K.term(), valid("term", tick=12, index=3)))
    assert_published_valid(bus)
    assert agent.rejects.by_reason.get("nonfinite", 0) >= 1


# ======================================================================= tip leader


def make_leader():
    from tip_leader.process import Leader

    bus = FakeBus("leader")
    leader = Leader(bus, np.array([[-1.5, 2.0, 0.0]]), 0.764, 0.01, LOG)
    clock = Clock()
    leader.guard.clock = clock
    return leader, bus, clock


@given(data=st.data())
@FUZZ
def test_leader_survives_hostile_input_and_is_not_poisoned(data: st.DataObject) -> None:
    leader, bus, clock = make_leader()
    leader.handle("tip", (K.tip(), valid("tip", tick=10)))
    src = HypothesisSource(data)
    for _ in range(data.draw(st.integers(1, 12))):
        kind = data.draw(st.sampled_from(["tip", "tip", "target"]))
        base = valid(kind, tick=data.draw(st.sampled_from([10, 11])), index=3,
                     points=[[-1.5, 2.0, 0.0], [1.0, 2.0, 0.0]])
        leader.handle(kind, (K.tip() if kind == "tip" else K.target(), hostile(src, kind, base, tick=11)))
    assert_published_valid(bus)
    served = []
    for tick in range(11, 11 + 50):
        clock.t += 0.1
        before = len(bus.sent("term"))
        leader.handle("tip", (K.tip(), valid("tip", tick=tick)))
        if len(bus.sent("term")) > before and bus.sent("term")[-1].tick == tick:
            served.append(tick)
    assert served[-10:] == list(range(51, 61)), served[-12:]


def test_leader_rejects_a_tip_whose_term_would_overflow() -> None:
    leader, bus, _clock = make_leader()
    leader.handle("tip", (K.tip(), valid("tip", tick=10, tip=[1e300, 1e300, 0.0])))
    leader.handle("tip", (K.tip(), valid("tip", tick=11, tip=[1e308, -1e308, 1e308])))
    assert_published_valid(bus)
    assert bus.sent("term") == [] or all(math.isfinite(m.error) for m in bus.sent("term"))
    leader.handle("tip", (K.tip(), valid("tip", tick=12)))
    assert bus.sent("term")[-1].tick == 12


# ======================================================================= plant


def make_plant(mode: str = "lockstep", n: int = 3, extra: tuple[str, ...] = ()):
    from plant.process import Plant, build_parser

    args = build_parser().parse_args(["--segments", str(n), "--mode", mode, "--cmd-timeout", "0.05",
                                      "--duration", "0.2", *extra])
    bus = FakeBus("plant")
    plant = Plant(bus, args, LOG)
    for i in range(1, n + 1):
        bus.watches[K.alive_all()](K.alive(i), True)
    bus.watches["concord/arm/leader/alive"]("concord/arm/leader/alive", True)
    return plant, bus


class _Go:
    def __bool__(self) -> bool:
        return False


@given(data=st.data())
@settings(max_examples=40, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
def test_plant_state_stays_finite_under_hostile_commands(data: st.DataObject) -> None:
    n = 3
    plant, bus = make_plant(n=n)
    feed = bus.subs[K.cmd_all()]
    src = HypothesisSource(data)
    burst = data.draw(st.integers(0, 6))

    def on_publish(key: str, payload: bytes) -> None:
        if not key.endswith("/sense"):
            return
        msg = codec.decode("sense", payload)
        i = msg.index
        for _ in range(burst):  # hostile commands first, for this very round
            feed(K.cmd(i), hostile(src, "cmd", valid("cmd", tick=msg.tick, stage=msg.stage, index=i), tick=msg.tick))
        feed(K.cmd(i), valid("cmd", tick=msg.tick, stage=msg.stage, index=i))

    bus.on_publish = on_publish
    plant.run_lockstep(20, _Go())
    assert len(plant.tips) == 21
    assert np.isfinite(plant.p).all() and np.isfinite(plant.R).all()
    for R in plant.R:
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert_published_valid(bus)


@given(data=st.data())
@FUZZ
def test_plant_handler_realtime_keeps_only_sane_commands(data: st.DataObject) -> None:
    from plant.process import MAX_RATE

    plant, _bus = make_plant("realtime")
    plant.tick = 50
    src = HypothesisSource(data)
    for _ in range(data.draw(st.integers(1, 20))):
        i = data.draw(st.integers(1, 3))
        kind = data.draw(st.sampled_from(["cmd", "cmd", "control"]))
        key = K.cmd(i) if kind == "cmd" else K.control()
        plant.handle(kind, (key, hostile(src, kind, valid(kind, tick=data.draw(st.sampled_from([49, 50, 51])),
                                                          index=i), tick=50)))
    for v, w, _t in plant.latest_cmds.values():
        assert np.isfinite(v).all() and np.isfinite(w).all()
        assert np.abs(v).max() <= MAX_RATE and np.abs(w).max() <= MAX_RATE


def test_plant_realtime_rejects_future_and_reordered_commands() -> None:
    plant, _bus = make_plant("realtime")
    plant.tick = 50
    plant.handle("cmd", (K.cmd(1), valid("cmd", tick=51, index=1)))
    assert 1 not in plant.latest_cmds and plant.rejects.by_reason == {"future": 1}
    plant.handle("cmd", (K.cmd(1), valid("cmd", tick=50, index=1)))
    plant.handle("cmd", (K.cmd(1), valid("cmd", tick=48, index=1, v=[9.0, 9.0, 9.0])))
    assert list(plant.latest_cmds[1][0]) == [0.1, -0.2, 0.0]
    assert plant.rejects.by_reason.get("stale") == 1


def test_plant_lockstep_holds_dead_segments_still_whatever_they_are_sent() -> None:
    plant, bus = make_plant()
    feed = bus.subs[K.cmd_all()]
    bus.watches[K.alive_all()](K.alive(2), False)
    p2, r2 = plant.p[1].copy(), plant.R[1].copy()

    def on_publish(key: str, payload: bytes) -> None:
        if key.endswith("/sense"):
            msg = codec.decode("sense", payload)
            for i in (1, 2, 3):  # a command for the dead segment 2 too, for the very round
                feed(K.cmd(i), valid("cmd", tick=msg.tick, stage=msg.stage, index=i, v=[5.0, 5.0, 0.0]))

    bus.on_publish = on_publish
    plant.run_lockstep(5, _Go())
    assert np.array_equal(plant.p[1], p2) and np.array_equal(plant.R[1], r2)
    assert not np.array_equal(plant.p[0], initial_p(0))


def initial_p(i: int) -> np.ndarray:
    from plant.kinematics import initial_state

    return initial_state(3, 1.0, 0.3)[0][i]


# ======================================================================= recorder


def test_scenes_draw_only_chords_that_are_a_robot() -> None:
    from recorder.scene import MAX_COORDINATE, drawable_chord, drawable_point

    eye = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    turn = [math.cos(0.3), -math.sin(0.3), 0, math.sin(0.3), math.cos(0.3), 0, 0, 0, 1.0]
    assert drawable_chord([1.0, 2.0, 0.0], eye) and drawable_chord([-MAX_COORDINATE, 0.0, 0.0], turn)
    assert not drawable_chord([2 * MAX_COORDINATE, 0.0, 0.0], eye)
    assert not drawable_chord([1.0, math.nan, 0.0], eye)
    assert not drawable_chord([1.0, 2.0, 0.0], [math.nan] * 9)  # NaN passes every comparison: checked first
    assert not drawable_chord([1.0, 2.0, 0.0], [2.0, 0, 0, 0, 2.0, 0, 0, 0, 2.0])
    assert not drawable_chord([1.0, 2.0, 0.0], [1.0, 0, 0, 0, 1.0, 0, 0, 0, -1.0])  # a reflection
    assert drawable_point([0.0, 1e9, -1e9]) and not drawable_point([0.0, math.inf, 0.0])


@given(data=st.data())
@settings(max_examples=60, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
def test_recorder_files_anything_and_survives(data: st.DataObject, tmp_path_factory: pytest.TempPathFactory) -> None:
    from recorder.process import Recorder, build_parser

    out = tmp_path_factory.mktemp("rec") / "r.mcap"
    rec = Recorder(build_parser().parse_args(["--out", str(out), "--scene-every", "1"]), LOG)
    src = HypothesisSource(data)
    keyed = {"sense": K.sense(2), "state": K.state(2), "cmd": K.cmd(2), "term": K.term(), "tip": K.tip(),
             "target": K.target(), "event": K.event(), "control": K.control()}
    with np.errstate(over="raise", invalid="raise"):  # an overflow or a NaN while drawing raises ("view")
        for tick in range(3):
            for kind, key in keyed.items():
                rec.handle(1_000_000 + tick, key, valid(kind, tick=tick, index=2))
                rec.handle(1_000_000 + tick, key, hostile(src, kind, valid(kind, tick=tick, index=2), tick=tick))
        big = 2**32 - 1  # the largest index a Sense can carry, and a tip claiming that many segments
        rec.handle(1, K.sense(big), valid("sense", tick=5, index=big, n=big))
        rec.handle(1, K.tip(), codec.encode_tip(5, 0, 0.05, [0, 1, 0], np.eye(3), big, big))
        rec.handle(1, K.sense(2), valid("sense", tick=6, index=2))
        rec.handle(1, "concord/arm/not/a/key", b"\xff")
        rec.finish()
    assert out.stat().st_size > 0
    assert rec.malformed.by_reason.get("view", 0) == 0  # the scene copes by itself, the catch-all stays idle
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        scenes = [m for _s, _c, _m, m in reader.iter_decoded_messages(topics=["/scene"])]
    assert scenes  # the genuine ticks were drawn
    for scene in scenes:
        for entity in scene.entities:
            xyz = [(q.x, q.y, q.z) for line in entity.lines for q in line.points]
            xyz += [(s.pose.position.x, s.pose.position.y, s.pose.position.z) for s in entity.spheres]
            assert np.isfinite(xyz).all()


# ======================================================================= atheris


def test_atheris_harness_runs() -> None:
    pytest.importorskip("atheris")
    done = subprocess.run([sys.executable, str(ROOT / "tests" / "fuzz_atheris.py"), "-runs=3000", "-seed=1"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]


def test_rerun_view_keeps_an_extrapolated_time_on_its_timeline(tmp_path: Path) -> None:
    """A sense at tick 1 and 1e9 s makes dt 1e9; a term at tick 2**61 would sit at 2.3e27 s, beyond the
    int64-nanosecond timeline: it is drawn at 0 s instead of making Rerun drop the whole batch."""
    pytest.importorskip("rerun")
    from recorder.messages import parse
    from recorder.rerun_view import RerunView, close_stream, open_stream

    rec = open_stream("save:" + str(tmp_path / "v.rrd"))
    view = RerunView(rec, every=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        view.add("sense", parse("sense", codec.encode_sense(1, 0, 2, 1.0e9, [1.0, 0.0, 0.0], np.eye(3),
                                                            True, False, True), 2))
        view.add("term", parse("term", codec.encode_term(2**61, 0, 2, [0.1, 0.0, 0.0]), None))
        view.flush(final=True)
    close_stream(rec)
    assert view._time(2**61) == 0.0 and view._time(3) == 3.0e9


@pytest.mark.filterwarnings("error::RuntimeWarning", "error:send_columns")
@given(data=st.data())
@settings(max_examples=25, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
def test_rerun_view_draws_anything_it_is_fed(data: st.DataObject, tmp_path_factory: pytest.TempPathFactory) -> None:
    """The live Rerun view (also ``concord replay`` of a hostile MCAP) copes with every message that parses."""
    pytest.importorskip("rerun")
    from recorder.messages import parse
    from recorder.rerun_view import RerunView, close_stream, open_stream

    rec = open_stream("save:" + str(tmp_path_factory.mktemp("rrd") / "v.rrd"))
    view = RerunView(rec, every=1)
    src = HypothesisSource(data)
    for tick in range(4):
        for kind in ("sense", "tip", "term", "event"):
            good = valid(kind, tick=tick, index=2)
            for raw in (good, hostile(src, kind, good, tick=tick)):
                try:
                    msg = parse(kind, raw, 2 if kind == "sense" else None)
                except BadMessage:
                    continue
                view.add(kind, msg)
        view.flush()
    view.flush(final=True)
    close_stream(rec)


def test_a_recorder_whose_disk_fills_keeps_what_it_wrote_and_says_why(tmp_path: Path) -> None:
    """ENOSPC in mid-run: the recorder crashed with a traceback and ``concord up`` said ``recorded``. Now it
    stops writing, keeps counting, names the failure in its stats (the launcher then exits 3), and the
    chunks written before read back."""
    import errno

    from recorder.mcap_read import McapFile
    from recorder.process import Recorder, build_parser

    out = tmp_path / "r.mcap"
    rec = Recorder(build_parser().parse_args(["--out", str(out), "--chunk-size", "2048"]), LOG)
    assert rec.mcap is not None
    sink, written = rec.mcap._sink, []
    real_write = sink.write

    def write_until_full(data) -> int:
        if len(written) >= 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        written.append(len(data))
        return real_write(data)

    sink.write = write_until_full
    for tick in range(200):
        rec.handle(1_000_000 + tick, K.tip(), valid("tip", tick=tick))
        rec.housekeeping()
    rec.finish()  # no exception: the summary section cannot be written, the file is closed as it stands
    stats = rec.stats(1.0)
    assert stats["file_error"] == f"{out}: No space left on device", stats
    assert stats["channels"][K.tip()] == 200  # every sample still counted
    with McapFile(out) as mf:
        ticks = [codec.decode("tip", m[4]).tick for m in mf.messages(("tip",))]
        assert not mf.complete
    assert ticks and ticks == list(range(len(ticks))) and len(ticks) < 200


def test_an_mcap_being_written_is_neither_truncated_nor_moved_by_another_run(tmp_path: Path) -> None:
    """A second run with the same --record path renamed the first run's live file (which it kept writing
    under the new name) and the first run's summary named a file that held the other run."""
    import errno

    from bus_config.node.files import in_use, keep_earlier
    from recorder.mcap_out import FileInUseError, McapLog

    path = tmp_path / "shared.mcap"
    live = McapLog(path)
    live.write_topic(K.tip(), valid("tip", tick=0), 1)
    live.flush()
    size = path.stat().st_size
    try:
        assert in_use(path)
        with pytest.raises(FileInUseError):
            McapLog(path)
        with pytest.raises(OSError) as moved:
            keep_earlier(path)
        assert moved.value.errno == errno.EBUSY
        assert path.stat().st_size == size  # not truncated by the refused writer
        done = subprocess.run([sys.executable, "-m", "concord", "up", "--record", str(path), "--run-dir",
                               str(tmp_path / "run")], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "another recorder is writing it" in lines[0], done.stderr
        assert not (tmp_path / "run").exists()
    finally:
        live.close()
    assert not in_use(path)
    assert keep_earlier(path) is not None  # a finished recording is kept aside as before
