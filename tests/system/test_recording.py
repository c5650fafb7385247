"""The recorder as a process: real processes over real zenoh on loopback, MCAP files read back independently.

What the recorder's core and file writer do is checked in process (tests/unit/recorder/test_mcap.py); here
is what needs the processes: the token the plant waits for, the re-sent messages of a real bus, receive
times, a live Rerun server, a recorder killed with SIGKILL, a recorder that joins a running system.
Bounds on time hold on a loaded machine: runs are waited for by their ticks on the bus, not by seconds.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from proc_helpers import TipWatch, Up, endpoint_of, kill_all, pid_alive, read_pids, run_cli, wait_port
from spawn import wait_until

from bus_config import defaults as D
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from bus_config.wire.schema import MESSAGE_TYPES, file_descriptor_set_bytes
from concord.config import RunConfig
from concord.sim.vectorised import simulate

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
N = 5
T = 200
KEYS = Keys("arm")
SCHEMA_OF = {"sense": "concord.v1.Sense", "state": "concord.v1.State", "cmd": "concord.v1.Cmd",
             "term": "concord.v1.LeaderTerm", "tip": "concord.v1.Tip", "event": "concord.v1.Event"}


def _kind(topic: str) -> str:
    from bus_config.wire.keys import parse

    return parse(topic)[1]


def _stats(log: Path) -> dict:
    from bus_config.node.proc import parse_stats

    return parse_stats(log.read_text(errors="replace")) or {}


@pytest.fixture(scope="module")
def euler_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A lockstep ``concord up`` run of N = 5 segments for T = 200 ticks, recorded by default."""
    run_dir = tmp_path_factory.mktemp("euler") / "run"
    with Up(["--segments", str(N), "--duration", str(T * 0.01), "--json"], run_dir) as up:
        code = up.wait(timeout=300)
        assert code in (0, 1), up.stderr
        summary = up.summary()
    return {"summary": summary, "run_dir": run_dir, "mcap": Path(summary["mcap"])}


# ================================================================================ a recorded run


def test_mcap_path_is_in_the_summary_and_default(euler_run: dict) -> None:
    assert euler_run["mcap"] == euler_run["run_dir"] / "run.mcap"
    assert euler_run["mcap"].stat().st_size > 0
    assert euler_run["summary"]["ticks"] == T


def test_the_recording_is_the_run_bit_for_bit(euler_run: dict) -> None:
    """Lockstep over zenoh equals ``concord sim``: the recorded tips are the simulation's, byte for byte, and the
    leader's recorded |E| of the last tick is |tip_T - target| of them."""
    from recorder.mcap_read import McapFile

    cfg = RunConfig(segments=N, duration=T * 0.01)
    sim = simulate(cfg, cfg.waypoints(), record_chords=False)
    tips, errors = {}, {}
    with McapFile(euler_run["mcap"]) as mf:
        for ch, _l, _p, _s, data in mf.messages(("tip", "term")):
            msg = codec.decode(ch.kind, data)
            (tips if ch.kind == "tip" else errors).setdefault(msg.tick, msg.tip if ch.kind == "tip" else msg.error)
    assert np.array([tips[k] for k in range(T + 1)]).tobytes() == sim.tips.tobytes()
    assert errors[T] == pytest.approx(np.linalg.norm(sim.tips[T] - cfg.target), rel=4 * np.finfo(float).eps)


def test_every_agent_s_own_join_is_recorded_with_its_keys(euler_run: dict) -> None:
    """Each agent announces its join (its pid and subscriptions) once the recorder can hear it: sent at
    once, some were lost (the mesh had not reached the recorder yet)."""
    from recorder.mcap_read import McapFile

    joins = {}
    with McapFile(euler_run["mcap"]) as mf:
        for _ch, _lt, _pt, _seq, data in mf.messages(("event",)):
            event = codec.decode("event", data)
            if event.kind == "join" and event.source.startswith("seg"):
                joins[event.source] = json.loads(event.detail)
    assert sorted(joins) == sorted(f"seg{i}" for i in range(1, N + 1))
    assert all(KEYS.sense(i) in joins[f"seg{i}"]["keys"] for i in range(1, N + 1))
    assert joins["seg1"]["pid"] == euler_run["summary"]["processes"]["seg1"]


def test_per_channel_counts_with_the_resends_of_a_real_bus(euler_run: dict) -> None:
    """Every round of every kind is on file; a channel has more only by the re-sends its sender counted (a
    state re-sent when a round stalls, the leader's last term re-sent while no tip comes), and a re-sent copy
    is the same bytes."""
    from mcap.reader import make_reader

    from recorder.mcap_read import McapFile

    path = euler_run["mcap"]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    fds = file_descriptor_set_bytes()
    for ch in summary.channels.values():
        if ch.topic == "/scene":
            assert summary.schemas[ch.schema_id].name == "foxglove.SceneUpdate"
            continue
        schema = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "protobuf", ch.topic
        assert (schema.encoding, schema.name, schema.data) == ("protobuf", SCHEMA_OF[_kind(ch.topic)], fds), ch.topic

    rounds: dict[str, Counter] = {}
    payloads: dict[tuple[str, tuple], set[bytes]] = {}
    last_seq: dict[str, int] = {}
    with McapFile(path) as mf:
        for ch, _lt, _pt, seq, data in mf.messages():
            assert seq == last_seq.get(ch.topic, 0) + 1, ch.topic  # sequence numbers run 1, 2, ... per channel
            last_seq[ch.topic] = seq
            if ch.kind in ("sense", "state", "cmd", "term", "tip"):
                msg = codec.decode(ch.kind, data, index=ch.index)
                key = (msg.tick, msg.stage)
                rounds.setdefault(ch.topic, Counter())[key] += 1
                payloads.setdefault((ch.topic, key), set()).add(data)
        assert mf.complete
    assert last_seq == counts, "our reader and the summary agree"
    for i in range(1, N + 1):
        # a sense for every tick, the last (tick T, marked final) included; a command for every tick but the
        # last: the agents do not answer the final sense
        for kind, ticks in (("sense", T + 1), ("cmd", T)):
            topic = KEYS.of(kind, i)
            assert counts[topic] == ticks and set(rounds[topic]) == {(k, 0) for k in range(ticks)}, topic
        topic = KEYS.state(i)
        assert set(rounds[topic]) == {(k, 0) for k in range(T)}, topic
        stats = _stats(euler_run["run_dir"] / "logs" / f"seg{i}.log")
        assert "state_resends" in stats, (f"seg{i} left no closing figures", euler_run["summary"]["exit_codes"])
        assert counts[topic] == T + stats["state_resends"] + stats["state_answers"], topic
    assert counts[KEYS.tip()] == T + 1 and set(rounds[KEYS.tip()]) == {(k, 0) for k in range(T + 1)}
    term = KEYS.term()
    assert set(rounds[term]) == {(k, 0) for k in range(T + 1)}
    # the leader re-sends its last term while no new tip comes, at most LEADER_MAX_RESENDS times, the same bytes
    assert max(rounds[term].values()) <= 1 + D.LEADER_MAX_RESENDS
    assert all(len(payloads[(term, key)]) == 1 for key in rounds[term])

    rec_stats = _stats(euler_run["run_dir"] / "logs" / "recorder.log")
    assert rec_stats["channels"] == {t: c for t, c in counts.items() if t != "/scene"}
    assert rec_stats["malformed"] == 0
    assert counts["/scene"] == rec_stats["scenes"] == len(range(0, T + 1, 10))  # every 10th tick, 0..T


def test_times_are_receive_times_and_sim_times(euler_run: dict) -> None:
    """log_time is when the recorder got the message (ns since the epoch, during the run); publish_time the
    message's sim time."""
    from recorder.mcap_read import McapFile

    started = euler_run["mcap"].stat().st_mtime_ns - 600 * 10**9  # the run took less than 10 minutes
    with McapFile(euler_run["mcap"]) as mf:
        for ch, log_time, pub_time, _seq, data in mf.messages(("sense", "tip")):
            msg = codec.decode(ch.kind, data)
            assert pub_time == round(msg.sim_time * 1e9)
            assert started < log_time <= euler_run["mcap"].stat().st_mtime_ns
    with McapFile(euler_run["mcap"]) as mf:
        events = [codec.decode("event", d) for _c, _l, _p, _s, d in mf.messages(("event",))]
    assert {"config", "start", "waypoints", "run_end"} <= {e.kind for e in events}
    config = json.loads(next(e.detail for e in events if e.kind == "config"))
    assert (config["segments"], config["gain"], config["dt"]) == (N, 0.764, 0.01)
    wp = json.loads(next(e.detail for e in events if e.kind == "waypoints"))
    assert wp["waypoints"] == [[-1.5, 3.5, 0.0]] and wp["gain"] == 0.764


def test_bench_message_count_is_that_of_a_recorded_run(euler_run: dict) -> None:
    """``concord bench loop``'s CPU ceiling counts (7N + 2) / 2 messages per tick: check the count.

    Puts of one round come from the recording (each put is recorded once); deliveries follow from the keys
    each agent reports it subscribed to (its stats line), the plant's ``seg/*/cmd`` and the leader's ``tip``.
    """
    from concord.bench.bus import messages_per_tick
    from recorder.mcap_read import McapFile

    k = T // 2
    puts: Counter = Counter()
    with McapFile(euler_run["mcap"]) as mf:
        for ch, _l, _p, _s, data in mf.messages(("sense", "state", "cmd", "term", "tip")):
            msg = codec.decode(ch.kind, data)
            if (msg.tick, msg.stage) == (k, 0):
                puts[ch.topic] = 1  # a re-sent copy is not part of the round
    agent_keys = {i: _stats(euler_run["run_dir"] / "logs" / f"seg{i}.log")["subscriptions"] for i in range(1, N + 1)}
    assert agent_keys[N][-1] == KEYS.term() and len(agent_keys[1]) == 2
    deliveries = sum(puts[key] for keys in agent_keys.values() for key in keys)  # senses, states, the term
    deliveries += sum(puts[KEYS.cmd(i)] for i in range(1, N + 1))  # the plant's seg/*/cmd
    deliveries += puts[KEYS.tip()]  # the leader
    assert sum(puts.values()) == 3 * N + 2
    assert deliveries == 4 * N
    assert messages_per_tick(N) == (sum(puts.values()) + deliveries) / 2


def test_the_recorder_waits_for_its_token_before_tick_zero(euler_run: dict) -> None:
    """Every process's first round is on file: the plant waited for the recorder's token."""
    from recorder.mcap_read import McapFile

    first: dict[str, int] = {}
    with McapFile(euler_run["mcap"]) as mf:
        for ch, _lt, _pt, _seq, data in mf.messages(("sense", "state", "cmd", "tip", "term")):
            if ch.topic not in first:
                first[ch.topic] = codec.decode(ch.kind, data).tick
    assert set(first.values()) == {0}
    assert len(first) == 3 * N + 2
    assert "start:" in (euler_run["run_dir"] / "logs" / "plant.log").read_text()


# ================================================================================ a live Rerun server


@pytest.fixture(scope="module")
def rk4_live_run(tmp_path_factory: pytest.TempPathFactory, rerun_env: dict[str, str]) -> dict:
    """An RK4 lockstep run streamed live to a headless ``rerun --port P --save`` server."""
    from bus_config.transport.session import free_port

    base = tmp_path_factory.mktemp("rk4")
    port = free_port()
    live = base / "live.rrd"
    server = subprocess.Popen([sys.executable, "-m", "rerun", "--port", str(port), "--save", str(live)],
                              env=rerun_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        wait_port(port, timeout=60)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        with Up(["--segments", str(N), "--duration", "2", "--integrator", "rk4", "--rerun", url, "--json",
                 "--cmd-timeout", "30"], base / "run") as up:
            code = up.wait(timeout=300)
            assert code in (0, 1), up.stderr
            summary = up.summary()
        # The recorder flushed its stream and disconnected before it exited (recorder.rerun_view.close_stream):
        # the server has all of it. Read its file until every per-tick entity holds every stage-0 round, 0..T.
        rounds = summary["ticks"] + 1
        assert wait_until(lambda: _has_rows(live, rounds), 120, poll=0.5), (rounds, _read_entities(live))
    finally:
        try:
            os.killpg(server.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        server.wait(timeout=30)
    return {"summary": summary, "mcap": Path(summary["mcap"]), "live": live, "base": base}


def test_tips_decoded_generically_are_the_rk4_simulation(rk4_live_run: dict) -> None:
    """The tip channel decoded by mcap_protobuf from the file's own FileDescriptorSet, not our classes: the
    RK4 simulation's tips bit for bit (whose |E| is |E0| e^{-Kt} to RK4's order: tests/unit/concord)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(rk4_live_run["mcap"], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        tips = {}
        for schema, _ch, _m, msg in reader.iter_decoded_messages(topics=[KEYS.tip()]):
            assert schema.name == "concord.v1.Tip"
            assert type(msg) is not MESSAGE_TYPES["tip"]
            if msg.stage == 0:
                tips[msg.tick] = list(msg.tip)
    cfg = RunConfig(segments=N, duration=2.0, integrator="rk4")
    sim = simulate(cfg, cfg.waypoints(), record_chords=False)
    assert sorted(tips) == list(range(201))
    assert np.array([tips[k] for k in range(201)]).tobytes() == sim.tips.tobytes()


def _entities(rrd: Path) -> dict[str, int]:
    from rerun.chunk import RrdReader

    out: Counter = Counter()
    for chunk in RrdReader(rrd).stream().to_chunks():
        out[chunk.entity_path] += 0 if chunk.is_static else chunk.num_rows
    return dict(out)


#: the per-tick entities of a live stream, one row per stage-0 round (the last configuration drawn with the
#: final tip)
PER_TICK = ("/robot/arcs", "/robot/links", "/plots/length/3", "/robot/tip", "/plots/error")


def _read_entities(rrd: Path) -> dict[str, int] | None:
    """:func:`_entities` of a file a server is still writing; None while it is not there or ends torn."""
    import warnings

    if not rrd.exists():
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # no footer yet
            return _entities(rrd)
    except Exception:  # a record half written: read again later
        return None


def _has_rows(rrd: Path, rounds: int) -> bool:
    got = _read_entities(rrd)
    return got is not None and all(got.get(e, 0) >= rounds for e in PER_TICK)


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server was killed, as a viewer would be
def test_live_stream_has_the_entities_of_replay(rk4_live_run: dict, rerun_env: dict[str, str]) -> None:
    replayed = rk4_live_run["base"] / "replay.rrd"
    r = run_cli(["replay", str(rk4_live_run["mcap"]), "--save", str(replayed)], env=rerun_env)
    assert r.returncode == 0, r.stderr
    live, rep = _entities(rk4_live_run["live"]), _entities(replayed)
    wanted = {"/robot/arcs", "/robot/links", "/robot/tip", "/robot/target", "/robot/waypoints", "/plots/error",
              "/events", *(f"/plots/length/{i}" for i in range(1, N + 1))}
    assert wanted <= set(rep)
    assert {e for e in live if not e.startswith("/__")} == {e for e in rep if not e.startswith("/__")}
    for e in PER_TICK:  # stage-0 rounds 0..200: the last configuration is drawn with the final tip
        assert live[e] == rep[e] == 201, (e, live[e], rep[e])


# ================================================================================ crash safety


def _unrecorded(seen: list[tuple[float, bytes]], recorded: list[bytes]) -> tuple[list[float], float | None] | None:
    """The receive times of the messages of one channel an observer saw that are not on file, and the observer's
    receive time of the last one on file it saw (None: it saw none); or None if the file is no prefix of the
    channel: the file holds the channel from its first message, the observer (which may have joined late) an
    unbroken stretch of it, in the same order (one publisher, reliable); the file's messages must be the same
    bytes as the observer's where the two overlap, and what is not on file is what follows the file's last."""
    payloads = [p for _t, p in seen]
    for skip in range(len(recorded) + 1):  # how many of the channel's first messages came before the observer
        overlap = recorded[skip:][: len(payloads)]  # (the file may go on past what the observer saw by the kill)
        if payloads[: len(overlap)] == overlap:
            return [t for t, _p in seen[len(overlap):]], seen[len(overlap) - 1][0] if overlap else None
    return None


def test_sigkill_of_the_recorder_loses_at_most_the_open_chunk(tmp_path: Path, rerun_env: dict[str, str]) -> None:
    """A recorder SIGKILLed mid-run keeps every closed chunk: each channel on file is a prefix of what an
    observer on the bus saw (same bytes, no gap), and what is missing is what came after the file's last
    message, on every channel: the recorder files its one queue in order, so nothing lost reached the observer
    before the newest message on file did (all by the observer's own clock, however far the recorder lagged;
    less FLUSH_INTERVAL for two publishers' messages reaching two subscribers in a slightly different order).
    The recorder closes its chunk once it is FLUSH_INTERVAL old, so what it may lose is that open chunk and the
    queue behind it: a bound of 5 FLUSH_INTERVAL before the kill holds the flush to its interval (a recorder that
    closed chunks a second apart would fail it) with room for a loaded machine."""
    from bus_config.defaults import FLUSH_INTERVAL
    from bus_config.transport.bus import Bus
    from recorder.mcap_read import McapFile

    run_dir = tmp_path / "run"
    seen: dict[str, list[tuple[float, bytes]]] = {}
    lock = threading.Lock()

    def note(key: str, payload: bytes) -> None:
        with lock:
            seen.setdefault(key, []).append((time.monotonic(), payload))

    with Up(["--segments", str(N), "--duration", "600", "--json"], run_dir) as up:
        observer = Bus.open("peer", listen=[], connect=[endpoint_of(run_dir)], name="observer")
        try:
            observer.subscribe("concord/arm/**", note, delivery="thread")  # one FIFO: the observer's order
            with TipWatch(endpoint_of(run_dir)) as watch:
                watch.wait_tick(400, timeout=240)  # the run is going, chunks have been closed
            pids = read_pids(run_dir)
            with lock:
                os.kill(pids["recorder"], signal.SIGKILL)
                killed = time.monotonic()
                before = {k: list(v) for k, v in seen.items()}
            with TipWatch(endpoint_of(run_dir)) as watch:
                at = watch.tick
                watch.wait_tick(at + 50, timeout=120)  # the run goes on without its recorder
            assert up.proc.poll() is None and pid_alive(pids["plant"])
            up.proc.send_signal(signal.SIGTERM)
            code = up.wait(timeout=120)
        finally:
            observer.close()
        assert code == 128 + signal.SIGTERM, up.stderr
    assert not pid_alive(pids["recorder"])
    path = run_dir / "run.mcap"
    recorded: dict[str, list[bytes]] = {}
    with McapFile(path) as mf:
        for ch, _l, _p, _s, data in mf.messages():
            recorded.setdefault(ch.topic, []).append(data)
        assert not mf.complete
    # mcap's own stream reader agrees on what survived (it raises at the torn end, or at the missing footer)
    from mcap.reader import NonSeekingReader

    theirs: Counter = Counter()
    with open(path, "rb") as f:
        try:
            for _s, ch, _m in NonSeekingReader(f).iter_messages(log_time_order=False):
                theirs[ch.topic] += 1
        except Exception:
            pass
    assert theirs == Counter({k: len(v) for k, v in recorded.items()})
    keys = [k for k in before if not k.endswith("/event")]  # events have several publishers: no one order
    rounds = {KEYS.of(kind, i) for kind in ("sense", "state", "cmd") for i in range(1, N + 1)} | {KEYS.term(),
                                                                                                  KEYS.tip()}
    assert rounds <= set(keys) and all(recorded.get(k) for k in keys), (sorted(keys), sorted(recorded))
    lost: dict[str, list[float]] = {}
    newest_filed = 0.0  # the observer's time of the newest message on file it saw, over every channel
    for k in keys:
        found = _unrecorded(before[k], recorded[k])
        assert found is not None, f"{k}: the file is not the start of what the observer saw"
        lost[k], last = found
        newest_filed = max(newest_filed, last if last is not None else 0.0)
    assert newest_filed > 0.0  # the observer saw what was filed (it subscribed before tick 400)
    filed = newest_filed - FLUSH_INTERVAL
    early = {k: (len(old), round(filed - old[0], 3)) for k, ts in lost.items() if (old := [t for t in ts if t < filed])}
    assert not early, ("lost, though received before the newest message on file (how many, how much earlier s)",
                       early)
    late = killed - 5 * FLUSH_INTERVAL
    early = {k: (len(old), round(killed - old[0], 3)) for k, ts in lost.items() if (old := [t for t in ts if t < late])}
    assert not early, ("lost, though received over 5 flush intervals before the kill (how many, the oldest s)", early)
    # the tools work on what is left
    rrd = tmp_path / "cut.rrd"
    r = run_cli(["replay", str(path), "--save", str(rrd), "--json"], env=rerun_env)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["complete"] is False
    v = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], env=rerun_env,
                       capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stdout + v.stderr
    r = run_cli(["report", str(path), "--out", str(tmp_path / "fig")], env=rerun_env)
    assert r.returncode == 0, r.stderr
    assert [p for p in r.stdout.split() if p.endswith(".png")]
    r = run_cli(["resim", str(path), "--check"])
    assert r.returncode == 0, r.stdout + r.stderr


# ================================================================================ the recorder process alone


def test_malformed_payloads_are_recorded_verbatim_and_counted(tmp_path: Path) -> None:
    from bus_config.transport.bus import Bus
    from bus_config.transport.session import free_port
    from recorder.mcap_read import McapFile

    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "bad.mcap"
    log = tmp_path / "recorder.log"
    with open(log, "wb") as f:
        rec = subprocess.Popen([sys.executable, "-m", "recorder", "--out", str(out), "--robot", "bad", "--listen", ep],
                               stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        bus = Bus.open("peer", listen=[], connect=[ep], robot="bad", name="test")
        try:
            seen = []
            bus.watch_liveliness("concord/bad/recorder/alive", lambda _k, a: seen.append(a))
            good = codec.encode_sense(3, 0, 2, 0.03, [1.0, 0.0, 0.0], np.eye(3), True, True)
            garbage = [b"\xff\xff\xff", codec.encode_state(1, 0, 1, [1, 2, 3], np.eye(3))]  # bad bytes; index 1 != 2
            pub_sense = bus.publisher(bus.keys.sense(2))
            pub_state = bus.publisher(bus.keys.state(2))
            deadline = time.monotonic() + 60
            while not (seen and pub_sense.wait_matching(0.0) and pub_state.wait_matching(0.0)):
                assert time.monotonic() < deadline, "the recorder never matched"
                time.sleep(0.01)
            pub_sense(good)
            pub_state(garbage[0])
            pub_state(garbage[1])

            def filed() -> bool:  # the recorder closes a chunk once it is FLUSH_INTERVAL old: then it is on disk
                with McapFile(out) as mf:
                    return sum(1 for _ in mf.messages()) == 3

            assert wait_until(filed, timeout=60), "the recorder did not file the three messages"
        finally:
            bus.close()
        rec.send_signal(signal.SIGTERM)
        assert rec.wait(timeout=60) == 0
    finally:
        kill_all([rec.pid])
    stats = _stats(log)
    assert stats["malformed"] == 2 and set(stats["malformed_by_reason"]) == {"parse", "index"}
    with McapFile(out) as mf:
        got = [(ch.topic, data) for ch, _l, _p, _s, data in mf.messages()]
        assert mf.complete
    assert got == [("concord/bad/seg/2/sense", good), ("concord/bad/seg/2/state", garbage[0]),
                   ("concord/bad/seg/2/state", garbage[1])]


def test_a_recorder_that_joins_a_running_system_learns_gain_gamma_and_waypoints(procs, tmp_path: Path) -> None:
    """Processes started by hand, the recorder last (after tick 0): the leader announces its K, gamma and
    waypoints again when the recorder's token appears, and the plant its set-up, so the file holds them
    and ``concord report`` draws the run."""
    from bus_config.transport.session import free_port
    from concord.analysis.runlog import read_run
    from recorder.mcap_read import read_messages

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mcap = tmp_path / "late.mcap"
    procs.module("plant", "plant", "--segments", "2", "--duration", "40", "--listen", endpoint)
    for i in (1, 2):
        procs.module(f"seg{i}", "segment_agent", "--index", str(i), "--connect", endpoint)
    procs.module("leader", "tip_leader", "--connect", endpoint, "--gain", "0.5", "--gamma", "0.02",
                 "--target", "-1", "1.5")
    assert procs.wait_log("plant", "start:", timeout=60), procs.logs()
    with TipWatch(endpoint) as watch:
        watch.wait_tick(10, timeout=120)  # the run is past tick 0 before the recorder starts
    procs.module("recorder", "recorder", "--connect", endpoint, "--out", str(mcap))
    assert procs.procs["plant"].wait(timeout=300) == 0, procs.logs()
    procs.kill("recorder", signal.SIGTERM)
    first_tip = min(codec.decode("tip", m[4]).tick for m in read_messages(mcap, ("tip",)))
    assert first_tip > 0, "the recorder was meant to join after tick 0"
    starts = [json.loads(e.detail) for e in (codec.decode("event", m[4]) for m in read_messages(mcap, ("event",)))
              if e.kind == "start"]
    assert len(starts) == 1 and starts[0]["repeated"] and starts[0]["dt"] == 0.01  # the plant told it too
    run = read_run(mcap)
    assert (run.gain, run.gamma) == (0.5, 0.02) and run.dt == 0.01 and run.mode == "lockstep"
    np.testing.assert_array_equal(run.waypoints, [[-1.0, 1.5, 0.0]])
    figs = run_cli(["report", str(mcap), "--out", str(tmp_path / "figs")])
    assert figs.returncode == 0, figs.stderr
    assert {p.name for p in (tmp_path / "figs").iterdir()} >= {"error.png", "lengths.png"}
