"""``concord resim --check``: every recorded command equals the law on the recorded inputs, bit for bit."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
from proc_helpers import Up, run_cli

from bus_config.wire import codec
from bus_config.wire import concord_pb2 as pb


def _report(r) -> dict:
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def asu_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper's 15-segment ASU scenario, recorded from the in-process simulation (first 60 s)."""
    path = tmp_path_factory.mktemp("asu") / "asu.mcap"
    r = run_cli(["sim", "scenarios/paper_asu.toml", "--duration", "60", "--record", str(path), "--json"])
    assert r.returncode in (0, 1), r.stderr
    return path


def test_asu_fifteen_segments_zero_mismatches(asu_mcap: Path) -> None:
    r = run_cli(["resim", str(asu_mcap), "--check", "--json"])
    assert r.returncode == 0, r.stdout + r.stderr
    rep = _report(r)
    assert rep["mismatches"] == 0 and rep["mode"] == "lockstep"
    assert [a["index"] for a in rep["agents"]] == list(range(1, 16))
    assert all(a["ticks_checked"] == 1200 and a["mismatches"] == 0 for a in rep["agents"])
    assert rep["commands_checked"] == 15 * 1200


def _rewrite(src: Path, dst: Path, change) -> int:
    """Copy an MCAP record for record with the low-level writer; ``change(topic, data)`` may alter a payload."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    changed = 0
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g)
        w.start(profile="concord", library="test-rewrite")
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], dict(c.metadata))
                for cid, c in summary.channels.items()}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            data = change(channel.topic, message.data)
            changed += data != message.data
            w.add_message(cids[channel.id], message.log_time, data, message.publish_time, message.sequence)
        w.finish()
    return changed


def test_one_altered_command_is_reported(asu_mcap: Path, tmp_path: Path) -> None:
    target = ("concord/arm/seg/7/cmd", 345)

    def change(topic: str, data: bytes) -> bytes:
        if topic != target[0]:
            return data
        msg = pb.Cmd.FromString(data)
        if msg.tick != target[1]:
            return data
        bits = struct.unpack("<Q", struct.pack("<d", msg.omega[2]))[0] ^ 1  # one ulp
        msg.omega[2] = struct.unpack("<d", struct.pack("<Q", bits))[0]
        return codec.encode(msg)

    bad = tmp_path / "altered.mcap"
    assert _rewrite(asu_mcap, bad, change) == 1
    r = run_cli(["resim", str(bad), "--check", "--json"])
    assert r.returncode == 1, r.stdout + r.stderr
    rep = _report(r)
    assert rep["mismatches"] == 1
    seg7 = rep["agents"][6]
    assert seg7["index"] == 7 and seg7["mismatches"] == 1
    assert seg7["first_mismatches"][0]["tick"] == target[1]
    assert sum(a["mismatches"] for a in rep["agents"]) == 1
    # without --check the report is the same but the exit code is 0
    assert run_cli(["resim", str(bad)]).returncode == 0


def _resim_of_run(flags: list[str], run_dir: Path) -> dict:
    """``concord up FLAGS``, then ``concord resim --check`` of its MCAP (which must pass): the report."""
    with Up([*flags, "--json"], run_dir) as up:
        code = up.wait(timeout=300)
        assert code in (0, 1), up.stderr
        mcap = up.summary()["mcap"]
    r = run_cli(["resim", mcap, "--check", "--json"])
    assert r.returncode == 0, r.stdout + r.stderr
    return _report(r)


@pytest.mark.slow
def test_real_distributed_run_zero_mismatches(tmp_path: Path) -> None:
    """A short RK4 ``concord up`` run over Zenoh: four stages per tick, every one checked."""
    rep = _resim_of_run(["--segments", "4", "--duration", "1", "--integrator", "rk4", "--target", "-1", "2.5", "0.5"],
                        tmp_path / "run")
    assert rep["mismatches"] == 0
    assert [a["commands_checked"] for a in rep["agents"]] == [400] * 4


def test_realtime_command_made_before_the_first_term_checks_out() -> None:
    """Realtime: the recorder got the leader's term of tick 0, the end agent had none yet at tick 1.

    Its command, the law without a term, is no mismatch (before the fix it was: None was tried
    only while no recorded term was older than the command).
    """
    import numpy as np

    from concord.analysis.resim import Resim, _candidates
    from recorder.messages import parse
    from segment_agent.law import NeighbourMsg, segment_command

    p, rel = [0.9, 0.3, 0.0], np.eye(3)
    prev_p = [1.0, 0.1, 0.0]
    sense = parse("sense", codec.encode_sense(1, 0, 2, 0.01, p, rel, True, False, True, 1, 0), 2)
    state = parse("state", codec.encode_state(1, 0, 1, prev_p, rel), 1)
    term = parse("term", codec.encode_term(0, 0, 2, [0.5, -0.2, 0.0]), None)
    v, w = segment_command(np.array(p), rel, NeighbourMsg(np.array(prev_p), rel), None, None)
    cmd = parse("cmd", codec.encode_cmd(1, 0, 2, v, w), 2)
    resim = Resim("unused.mcap")
    resim._check(cmd, sense, _candidates((state,), ()), (None,), _candidates((term,), ()), realtime=True)
    assert (resim.agents[2].checked, resim.agents[2].mismatches) == (1, 0)
    wrong = parse("cmd", codec.encode_cmd(1, 0, 2, v * 2.0, w), 2)  # and a command no choice explains
    resim._check(wrong, sense, _candidates((state,), ()), (None,), _candidates((term,), ()), realtime=True)
    assert (resim.agents[2].checked, resim.agents[2].mismatches) == (2, 1)


def test_realtime_inputs_around_a_command_nearest_first_within_the_window() -> None:
    """An agent that fell behind answers an old sense with newer neighbour states in hand: the check
    tries the states of the ticks after the command's as well as before, nearest first."""
    from concord.analysis.resim import REALTIME_AHEAD_TICKS, REALTIME_LAG_TICKS, around

    by_round = {(3, (t, 0)): f"state {t}" for t in range(0, 200)}
    by_round[(4, (100, 0))] = "another segment's"
    got = around(by_round, 3, 100)
    assert got[:5] == ("state 100", "state 99", "state 101", "state 98", "state 102")
    assert set(got) == {f"state {t}" for t in range(100 - REALTIME_LAG_TICKS, 100 + REALTIME_AHEAD_TICKS + 1)}
    assert len(got) == REALTIME_LAG_TICKS + REALTIME_AHEAD_TICKS + 1
    assert around(by_round, 3, 2)[:3] == ("state 2", "state 1", "state 3")  # nothing before tick 0 on file
    assert around(by_round, 5, 100) == ()


def test_realtime_command_from_newer_neighbour_states_checks_out(tmp_path: Path) -> None:
    """Seg 2's command of tick 10 came from its neighbours' states of ticks 27 and 18, recorded before it
    along with newer ones (a walk found such commands counted as mismatches in a loaded 200 Hz run)."""
    import numpy as np

    from bus_config.wire import keys
    from concord.analysis.resim import Resim
    from recorder.mcap_out import McapLog
    from segment_agent.law import NeighbourMsg, segment_command

    rel = np.eye(3)
    p_of = {j: [0.9 + 0.01 * j, 0.1 * j, 0.0] for j in (1, 2, 3)}
    ticks_p, ticks_n = 27, 18
    prev_p, next_p = [1.0, 0.2, 0.0], [0.8, -0.1, 0.0]
    v, w = segment_command(np.array(p_of[2]), rel, NeighbourMsg(np.array(prev_p), rel),
                           NeighbourMsg(np.array(next_p), rel), None)
    records = [(keys.event(), codec.encode_event("start", "plant", detail={"mode": "realtime"})),
               (keys.sense("arm", 2), codec.encode_sense(10, 0, 2, 0.1, p_of[2], rel, True, True, False, 1, 3))]
    for t in range(0, 40):  # both neighbours well ahead; the one the agent used is among many newer ones
        records.append((keys.state("arm", 1), codec.encode_state(t, 0, 1, prev_p if t == ticks_p else
                                                                 [1.0, 0.0, 0.1 * t], rel)))
        records.append((keys.state("arm", 3), codec.encode_state(t, 0, 3, next_p if t == ticks_n else
                                                                 [0.7, 0.0, 0.1 * t], rel)))
    records.append((keys.cmd("arm", 2), codec.encode_cmd(10, 0, 2, v, w)))
    path = tmp_path / "behind.mcap"
    log = McapLog(path)
    for n, (key, payload) in enumerate(records):
        log.write_topic(key, payload, log_time=n + 1)
    log.close()
    rep = Resim(path).run()
    assert rep["mode"] == "realtime" and rep["agents"][0]["index"] == 2
    assert (rep["commands_checked"], rep["mismatches"]) == (1, 0), rep


@pytest.mark.slow
def test_realtime_distributed_run_zero_mismatches(tmp_path: Path) -> None:
    """A realtime ``concord up`` run: every command is the law on some of the newest recorded inputs."""
    rep = _resim_of_run(["--segments", "5", "--mode", "realtime", "--rate", "100", "--duration", "3"], tmp_path / "run")
    assert rep["mode"] == "realtime" and rep["mismatches"] == 0
    assert all(a["commands_checked"] > 200 for a in rep["agents"]), rep["agents"]


def test_a_run_stopped_by_a_signal_is_known_by_its_last_tick() -> None:
    """resim allows an end agent's last rounds without a term only in a run a signal stopped."""
    from concord.analysis.resim import _stopped_at

    assert _stopped_at('{"status":"stopped","ticks":2341}') == 2341
    assert _stopped_at('{"status":"ok","ticks":3000}') is None
    for hostile in ("", "[]", '{"status":"stopped"}', '{"status":"stopped","ticks":"x"}', "not json"):
        assert _stopped_at(hostile) is None, hostile


def _records(src: Path) -> list:
    """Every record of an MCAP as (topic, schema, encoding, metadata, log_time, data), in file order."""
    from mcap.reader import make_reader

    with open(src, "rb") as f:
        reader = make_reader(f)
        out = [(c.topic, s, c.message_encoding, dict(c.metadata), m.log_time, m.data)
               for s, c, m in reader.iter_messages(log_time_order=False)]
    return out


def _write(dst: Path, records: list) -> None:
    """One MCAP of the records, in the order given; channels by topic."""
    from mcap.writer import Writer

    with open(dst, "wb") as g:
        w = Writer(g)
        w.start(profile="concord", library="test-rewrite")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for seq, (topic, schema, encoding, meta, log_time, data) in enumerate(records):
            if topic not in channels:
                if schema.name not in schemas:
                    schemas[schema.name] = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[topic] = w.register_channel(topic, encoding, schemas[schema.name], meta)
            w.add_message(channels[topic], log_time, data, log_time, seq)
        w.finish()


def _start_after_first_cmd(records: list) -> list:
    """The plant's start event moved after the run's first command (the recorder may hear it late)."""
    start = next(r for r in records if r[0].endswith("/event") and codec.decode("event", r[5]).kind == "start")
    rest = [r for r in records if r is not start]
    first_cmd = next(k for k, r in enumerate(rest) if r[0].endswith("/cmd"))
    return [*rest[: first_cmd + 1], start, *rest[first_cmd + 1 :]]


def test_a_late_start_event_is_one_run_and_two_runs_are_two(tmp_path: Path) -> None:
    """A walk saw resim call one run two: its tick-0 term, state and command reached the file before the
    plant's start event. Runs part where the plant's tick 0 comes again, in resim and in read_run alike."""
    from concord.analysis.runlog import read_run
    from concord.analysis.resim import resim_check

    for name, extra in (("a", ["--duration", "1"]), ("b", ["--duration", "0.5", "--init-bend", "0.5"])):
        r = run_cli(["sim", "--segments", "3", *extra, "--record", str(tmp_path / f"{name}.mcap")])
        assert r.returncode in (0, 1), r.stderr
    first, second = (_records(tmp_path / f"{name}.mcap") for name in "ab")
    late = tmp_path / "late.mcap"
    _write(late, _start_after_first_cmd(first))
    one = resim_check(late)
    assert one["runs"] == 1 and one["mismatches"] == 0 and one["unverifiable"] == 0, one
    assert read_run(late).runs_in_file == 1
    offset = first[-1][4] + 1_000_000_000
    both = tmp_path / "both.mcap"
    _write(both, first + _start_after_first_cmd([(*r[:4], r[4] + offset, r[5]) for r in second]))
    two = resim_check(both)
    assert two["runs"] == 2 and two["mismatches"] == 0 and two["unverifiable"] == 0, two
    assert two["commands_checked"] == 3 * (100 + 50)
    run, alone = read_run(both), read_run(tmp_path / "b.mcap")
    assert run.runs_in_file == 2 and run.tips.tolist() == alone.tips.tolist()
    assert [e.kind for e in run.events if e.kind == "start"] == ["start"]
