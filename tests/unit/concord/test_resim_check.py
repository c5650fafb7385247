"""``concord resim --check``: every recorded command is the agent's core on the recorded inputs, byte for byte.

Recordings are made in process (the cores on the loopback bus with a recorder, lockstep and realtime);
altered and hostile copies are written with the ``mcap`` package's own writer (tests/support/recordings.py).
A check that passes must also fail: one ulp in a command, a part in 1e9 in one input (a sense, a state or a
term) must show as mismatches of exactly the agents that used it; and messages the receivers refuse (NaN,
forged duplicates, absurd rates) must be counted as refused, never as mismatches.
"""

from __future__ import annotations

import json
import struct
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from recordings import Recorded, damaged_copy, record, records, rewrite, write

from bus_config import defaults as D
from bus_config.wire import codec
from bus_config.wire import concord_pb2 as pb
from bus_config.wire.keys import Keys
from concord.analysis import resim as resim_module
from concord.analysis.resim import (
    GAP_TICKS,
    REALTIME_AHEAD_TICKS,
    REALTIME_LAG_TICKS,
    START_SKEW_TICKS,
    Resim,
    _candidates,
    _gap,
    _stopped_at,
    around,
    format_report,
    resim_check,
)
from concord.analysis.runlog import read_run
from concord.cli.main import main
from concord.config import make_config
from concord.sim.loopback import LoopbackRun
from recorder.mcap_out import McapLog
from recorder.messages import parse
from segment_agent.core import AgentCore
from segment_agent.law import NeighbourMsg, segment_command

KEYS = Keys("arm")
N = 5
T = 100


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    """N = 5, 100 ticks, a 3D target (every input component matters), recorded in lockstep."""
    return record(tmp_path_factory.mktemp("lockstep") / "run.mcap", segments=N, duration=T * 0.01,
                  target=[-1.5, 3.0, 1.0])


@pytest.fixture(scope="module")
def realtime(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    """N = 3 in realtime at 100 Hz for 1 s on the loopback's virtual clock (1 ms latency per message)."""
    from concord.config import make_config
    from concord.sim.loopback import LoopbackRun

    path = tmp_path_factory.mktemp("realtime") / "run.mcap"
    cfg = make_config(None, {"segments": 3, "duration": 1.0, "mode": "realtime", "rate": 100.0})
    run = LoopbackRun(cfg, cfg.waypoints(), record=path, latency=0.001)
    return Recorded(path, cfg, cfg.waypoints(), run.run(), {})


def _logged(path: Path, recs: list[tuple[str, bytes]],
            keep: Callable[[str, bytes], bool] = lambda _key, _payload: True) -> Path:
    """An MCAP of the bus messages ``recs`` (key, payload) that ``keep`` keeps, the n-th logged at n + 1 ns."""
    log = McapLog(path)
    for n, (key, payload) in enumerate(recs):
        if keep(key, payload):
            log.write_topic(key, payload, log_time=n + 1)
    log.close()
    return path


def _cli(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, list[str], str]:
    code = main(["resim", *argv])
    out = capsys.readouterr()
    return code, out.out.strip().splitlines(), out.err


def _ulp(x: float) -> float:
    """The next float after ``x`` (one ulp away)."""
    return struct.unpack("<d", struct.pack("<Q", struct.unpack("<Q", struct.pack("<d", x))[0] ^ 1))[0]


# ---------------------------------------------------------------- a faithful recording checks out


def test_fifteen_segments_zero_mismatches(tmp_path: Path) -> None:
    """The paper's 15-segment ASU scenario, its first 10 s (200 ticks): every command of every agent checks."""
    run = record(tmp_path / "asu.mcap", segments=15, gain=0.25, gamma=0.01, dt=0.05, duration=10.0,
                 trajectory="asu", spacing=1.0)
    rep = resim_check(run.path)
    assert (rep["mode"], rep["runs"], rep["complete"], rep["exact"]) == ("lockstep", 1, True, True)
    assert [a["index"] for a in rep["agents"]] == list(range(1, 16))
    assert all(a["ticks_checked"] == 200 and a["commands_checked"] == 200 and a["mismatches"] == 0
               for a in rep["agents"])
    assert (rep["commands_checked"], rep["mismatches"], rep["unverifiable"], rep["refused"], rep["malformed"]) \
        == (15 * 200, 0, 0, 0, 0)


def test_realtime_recording_zero_mismatches(realtime: Recorded) -> None:
    rep = resim_check(realtime.path)
    assert rep["mode"] == "realtime" and not rep["exact"]
    assert rep["mismatches"] == 0 and rep["unverifiable"] == 0
    assert [a["commands_checked"] for a in rep["agents"]] == [100] * 3  # every tick of every agent



def test_a_realtime_recording_without_the_plants_start_event_is_checked_as_realtime(realtime: Recorded,
                                                                                    tmp_path: Path) -> None:
    """A recorder started after the plant (or restarted) has no start event: the mode is the one the plant's senses
    say, not lockstep's default, which had every realtime command a mismatch."""
    started_late = tmp_path / "no_start.mcap"

    def drop(topic: str, data: bytes) -> bytes | None:
        return None if topic == KEYS.event() and codec.decode("event", data).kind == "start" else data

    rewrite(realtime.path, started_late, drop)
    rep = resim_check(started_late)
    assert rep["mode"] == "realtime" and rep["mismatches"] == 0 and rep["unverifiable"] == 0
    assert [a["commands_checked"] for a in rep["agents"]] == [100] * 3


def test_realtime_commands_recorded_before_the_start_event_are_checked_too(realtime: Recorded, tmp_path: Path) -> None:
    """The start event (which names the mode) recorded after the first commands, as a real recorder may get it:
    those commands are checked against the inputs before them like every other, none left out of the count."""
    recs = records(realtime.path)
    kinds = [codec.decode("event", r[5]).kind if r[0] == KEYS.event() else "" for r in recs]
    start = kinds.index("start")
    first_cmds = [n for n, r in enumerate(recs) if r[0].endswith("/cmd")][:2]
    assert start < first_cmds[0]
    moved = recs[:start] + recs[start + 1:first_cmds[1]] + [recs[start]] + recs[first_cmds[1]:]
    late = tmp_path / "late_start.mcap"
    write(late, moved)
    rep = resim_check(late)
    assert rep["mode"] == "realtime" and rep["mismatches"] == 0 and rep["unverifiable"] == 0
    assert [a["commands_checked"] for a in rep["agents"]] == [100] * 3

def test_cli_report_and_exit_codes(lockstep: Recorded, capsys: pytest.CaptureFixture) -> None:
    code, lines, _err = _cli(capsys, str(lockstep.path), "--check", "--json")
    assert code == 0
    rep = json.loads(lines[-1])
    assert rep == resim_check(lockstep.path) | {"mcap": str(lockstep.path)}
    assert lines[:-1] == list(format_report(rep))
    assert lines[-2] == f"{N * T} commands checked, 0 mismatches: bit-exact"
    assert lines[0] == f"{lockstep.path}: lockstep run, {rep['messages']} messages"


def _without_settings(src: Path, dst: Path) -> int:
    """``src`` without the agents' join events and any launcher's config event (a run on the secure bus, where a
    segment may publish no event, started by hand); how many were dropped."""
    def drop(topic: str, data: bytes) -> bytes | None:
        return None if topic == KEYS.event() and codec.decode("event", data).kind in ("join", "config") else data

    return rewrite(src, dst, drop)


def test_agents_with_no_settings_on_file_are_replayed_with_an_agents_defaults(lockstep: Recorded, tmp_path: Path,
                                                                               capsys: pytest.CaptureFixture) -> None:
    """The recording's agents ran an agent's defaults (continuous shapes, k_s = D.SHAPE_GAIN): without their join
    events the check is still bit-exact, and it says whose settings it took as the defaults."""
    assert lockstep.cfg.shape == "continuous" and lockstep.cfg.shape_gain == D.SHAPE_GAIN > 0
    assert resim_check(lockstep.path)["defaulted"] == []  # the join events are on file
    bare = tmp_path / "bare.mcap"
    assert _without_settings(lockstep.path, bare) >= N
    code, lines, _ = _cli(capsys, str(bare), "--check")
    assert code == 0 and lines[-1] == f"{N * T} commands checked, 0 mismatches: bit-exact"
    assert f"  seg 1, 2, 3, 4, 5: no settings on file (no join or config event), replayed with an agent's defaults " \
           f"(k_s {D.SHAPE_GAIN:g}, base clamped)" in lines
    report = resim_check(bare)
    assert report["defaulted"] == list(range(1, N + 1)) and report["defaults"] == {
        "shape_gain": D.SHAPE_GAIN, "clamped_base": True, "realise": ""}


def test_agents_that_ran_otherwise_mismatch_and_the_report_says_why(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture) -> None:
    """Agents that ran k_s = 2 with no settings on file: replayed at the default k_s they mismatch (the shape term
    is in every command), and the report names the defaults it took."""
    run = record(tmp_path / "run.mcap", segments=3, duration=0.2, shape_gain=2.0)
    bare = tmp_path / "bare.mcap"
    _without_settings(run.path, bare)
    assert resim_check(run.path)["mismatches"] == 0
    code, lines, _ = _cli(capsys, str(bare), "--check")
    assert code == 1 and "MISMATCH" in lines[-1]
    assert any(line.startswith("  seg 1, 2, 3: no settings on file") for line in lines)


def _old_format(cfg: Any, path: Path) -> Path:
    """A PCC run recorded as a plant recorded it before its senses said its kind and realisation, and with no
    settings on file (no join or config event); the recording's path."""
    run = LoopbackRun(cfg, cfg.waypoints(), record=path)
    run.plant.PCC, run.plant.realise_said = None, None
    run.run()
    bare = path.with_name("bare.mcap")
    _without_settings(path, bare)
    sense = next(codec.decode("sense", r[5]) for r in records(bare) if r[0] == KEYS.sense(1))
    assert not sense.HasField("pcc") and not sense.HasField("realise")
    return bare


@pytest.mark.parametrize("realise_mode", ["exact", "late", "naive"])
def test_a_pcc_run_with_no_settings_on_file_is_replayed_with_the_realisation_its_senses_say(
        tmp_path: Path, realise_mode: str) -> None:
    """Every sense says the run's realisation, which every agent follows: with no settings on file (a run by hand on
    the secure bus) each command is replayed with it, naive too, and none is taken from a default."""
    run = record(tmp_path / "run.mcap", segments=3, duration=0.2, plant="pcc", realise=realise_mode)
    bare = tmp_path / "bare.mcap"
    _without_settings(run.path, bare)
    report = resim_check(bare)
    assert (report["mismatches"], report["commands_checked"], report["unverifiable"]) == (0, 3 * 20, 0)
    assert report["defaults"]["realise"] == "" and report["realise_shown"] == {}


@pytest.mark.parametrize("realise_mode", ["exact", "late"])
def test_an_old_pcc_recording_with_no_settings_is_replayed_with_the_realisation_its_states_show(
        tmp_path: Path, realise_mode: str) -> None:
    """Recorded before senses said it: an exact agent's states include ones marked relayed, a late agent's carry a
    frame rate unmarked; the replay takes the realisation they show (the end segment, which relays to nobody, the
    one the others show), and the report says so."""
    cfg = make_config(None, {"mode": "lockstep", "segments": 3, "duration": 0.2, "plant": "pcc",
                             "realise": realise_mode})
    report = resim_check(_old_format(cfg, tmp_path / "run.mcap"))
    assert (report["mismatches"], report["commands_checked"]) == (0, 3 * 20)
    assert report["defaulted"] == [1, 2, 3] and report["defaults"]["realise"] == ""
    assert report["realise_shown"] == {"1": realise_mode, "2": realise_mode, "3": realise_mode}
    assert any(line.endswith(f"(realise {realise_mode} as their recorded states show, no null-space turn)")
               for line in format_report(report))


def test_an_old_pcc_recording_whose_states_show_no_realisation_is_replayed_with_the_default(tmp_path: Path) -> None:
    """Naive agents relay nothing: with no settings on file the replay takes an agent's default (exact) and says so.
    The first segment, which ran naive (its frame's turn ignored), mismatches, as any agent started otherwise than
    the defaults does; the others wait for a relay the run never sent, so their commands are unverifiable."""
    cfg = make_config(None, {"mode": "lockstep", "segments": 3, "duration": 0.2, "plant": "pcc", "realise": "naive"})
    report = resim_check(_old_format(cfg, tmp_path / "run.mcap"))
    by_seg = {a["index"]: (a["commands_checked"], a["mismatches"], a["unverifiable"]) for a in report["agents"]}
    assert by_seg == {1: (20, 20, 0), 2: (0, 0, 20), 3: (0, 0, 20)}
    assert report["defaults"]["realise"] == D.REALISE and report["realise_shown"] == {}
    assert any(line.endswith(f"(realise {D.REALISE}, no null-space turn)") for line in format_report(report))


class _Followers(LoopbackRun):
    """Agents started without ``--plant pcc`` (as by hand), ``--realise`` the run's: they follow the plant's kind."""

    def agent(self, i: int) -> AgentCore:
        return AgentCore(i, self.cfg.mode, robot=self.robot, log=self.log, pcc_realise=self.cfg.realise)


@pytest.mark.parametrize("realise_mode", ["exact", "late"])
def test_agents_that_followed_a_pcc_plant_are_replayed_as_the_senses_say(tmp_path: Path, realise_mode: str) -> None:
    """The replay follows the plant's kind in each recorded sense as the agents did: bit-exact with their settings
    on file, and without them (with the realisation their recorded states show)."""
    cfg = make_config(None, {"mode": "lockstep", "segments": 3, "duration": 0.2, "plant": "pcc",
                             "realise": realise_mode})
    path = tmp_path / "run.mcap"
    run = _Followers(cfg, cfg.waypoints(), record=path)
    run.run()
    assert {a.realise for a in run.agents.values()} == {realise_mode}
    report = resim_check(path)
    assert (report["mismatches"], report["commands_checked"], report["defaulted"]) == (0, 3 * 20, [])
    bare = tmp_path / "bare.mcap"
    _without_settings(path, bare)
    report = resim_check(bare)
    assert report["defaulted"] == [1, 2, 3] and report["realise_shown"] == {}  # the senses say it
    assert (report["mismatches"], report["commands_checked"], report["unverifiable"]) == (0, 3 * 20, 0)


class _ByHand(LoopbackRun):
    """Agents started by hand (``plant``: the ``--plant`` each was given, ``--realise`` the run's, k_s the run's):
    no launcher's config event, so resim has only their join events."""

    started_for = "kinematic"

    def agent(self, i: int) -> AgentCore:
        realise = self.cfg.realise if self.started_for == "pcc" else ""
        return AgentCore(i, self.cfg.mode, robot=self.robot, log=self.log, realise=realise,
                         pcc_realise=self.cfg.realise, shape_gain=self.cfg.shape_gain)

    def announce_config(self) -> None:
        pass


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize(("plant", "started_for"), [("pcc", "kinematic"), ("kinematic", "pcc")])
def test_agents_started_by_hand_are_replayed_from_their_join_events(tmp_path: Path, plant: str, started_for: str,
                                                                    mode: str) -> None:
    """No config event: each agent's join event says the gain it runs on the paper's plant (not the 0 it runs on a
    PCC robot's) and the realisation it follows a PCC plant with (late here, not the default), so the replay, which
    follows each sense's kind as the agents did, is bit-exact with no agent defaulted and none inferred."""
    over = {"rate": 100.0, "duration": 0.3} if mode == "realtime" else {"duration": 0.2}
    cfg = make_config(None, {"mode": mode, "segments": 3, "plant": plant, "realise": "late", "shape_gain": 2.0,
                             **over})
    path = tmp_path / "run.mcap"
    run = _ByHand(cfg, cfg.waypoints(), record=path, latency=0.001)
    run.started_for = started_for
    run.run()
    assert {a.realise for a in run.agents.values()} == {"late" if plant == "pcc" else ""}
    report = resim_check(path)
    assert report["mismatches"] == 0 and report["commands_checked"] > 0 and report["unverifiable"] == 0
    assert report["defaulted"] == [] and report["realise_shown"] == {}


def test_a_pcc_run_whose_senses_do_not_say_the_plants_kind_is_told_by_its_commands(tmp_path: Path) -> None:
    """A recording made before senses said the plant's kind: with no settings on file, its agents are replayed as
    agents of a PCC plant because its commands carry PCC rates, with the realisation their states show."""
    cfg = make_config(None, {"mode": "lockstep", "segments": 3, "duration": 0.2, "plant": "pcc"})
    report = resim_check(_old_format(cfg, tmp_path / "run.mcap"))
    assert (report["mismatches"], report["commands_checked"]) == (0, 3 * 20)
    assert report["defaulted"] == [1, 2, 3] and set(report["realise_shown"].values()) == {D.REALISE}


def test_each_run_of_a_file_is_replayed_with_its_own_settings(tmp_path: Path) -> None:
    """A run with no settings on file, then a run whose agents joined with k_s = 2: the first run's commands
    are not replayed with the second run's settings, though its join events come before the first is checked."""
    by_hand = tmp_path / "by_hand.mcap"
    _without_settings(record(tmp_path / "a.mcap", segments=3, duration=0.3).path, by_hand)
    launched = record(tmp_path / "b.mcap", segments=3, duration=0.2, shape_gain=2.0)
    first, second = records(by_hand), records(launched.path)
    offset = first[-1][4] + 1_000_000_000
    both = tmp_path / "both.mcap"
    write(both, first + [(*r[:4], r[4] + offset, r[5]) for r in second])
    report = resim_check(both)
    assert (report["runs"], report["mismatches"], report["commands_checked"]) == (2, 0, 3 * (30 + 20))
    assert report["defaulted"] == [1, 2, 3]


# ---------------------------------------------------------------- an altered file fails


def _altered(src: Path, dst: Path, kind: str, index: int | None, tick: int, edit) -> None:
    """``src`` with the stage-0 message of ``kind`` (and ``index``) at ``tick`` re-encoded after ``edit(msg)``."""
    key = KEYS.term() if kind == "term" else KEYS.of(kind, index)

    def change(topic: str, data: bytes) -> bytes:
        if topic != key:
            return data
        msg = pb.LeaderTerm.FromString(data) if kind == "term" else type(codec.decode(kind, data))()
        msg.ParseFromString(data)
        if (msg.tick, msg.stage) != (tick, 0):
            return data
        edit(msg)
        return codec.encode(msg)

    assert rewrite(src, dst, change) == 1


def test_one_altered_command_is_reported(lockstep: Recorded, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """One ulp in one command's omega_z: one mismatch, at that agent and tick; --check exits 1."""
    bad = tmp_path / "altered.mcap"

    def edit(msg: pb.Cmd) -> None:
        msg.omega[2] = _ulp(msg.omega[2])

    _altered(lockstep.path, bad, "cmd", 3, 45, edit)
    code, lines, _ = _cli(capsys, str(bad), "--check", "--json")
    assert code == 1
    rep = json.loads(lines[-1])
    assert rep["mismatches"] == 1 and rep["commands_checked"] == N * T
    seg3 = rep["agents"][2]
    assert seg3["index"] == 3 and seg3["mismatches"] == 1 and seg3["first_mismatches"][0]["tick"] == 45
    assert lines[-2] == f"{N * T} commands checked, 1 mismatch: MISMATCH"
    assert _cli(capsys, str(bad))[0] == 0  # without --check the exit code is 0


def _nudge(values, k: int) -> None:
    """Change one float of a repeated field by a part in 1e9."""
    values[k] = values[k] * (1.0 + 1e-9) + 1e-12


@pytest.mark.parametrize(("kind", "index", "edit", "users"), [
    ("sense", 2, lambda m: _nudge(m.p, 0), [2]),  # an agent's own sense: its own command
    ("state", 3, lambda m: _nudge(m.p, 2), [2, 4]),  # a state: both neighbours' commands
    ("state", 1, lambda m: _nudge(m.p, 1), [2]),  # the first segment's: its one neighbour's
    ("term", None, lambda m: _nudge(m.u, 1), [N]),  # the leader's term: the end segment's
], ids=["sense", "state", "first-state", "term"])
def test_an_altered_input_is_reported(lockstep: Recorded, tmp_path: Path, kind: str, index: int | None, edit,
                                      users: list[int]) -> None:
    """One float of one recorded input changed: the commands made from it no longer follow, and only those."""
    bad = tmp_path / f"{kind}.mcap"
    _altered(lockstep.path, bad, kind, index, 40, edit)
    rep = resim_check(bad)
    assert rep["mismatches"] == len(users) and rep["refused"] == 0 and rep["unverifiable"] == 0
    for a in rep["agents"]:
        want = 1 if a["index"] in users else 0
        assert a["mismatches"] == want, a
        if want:
            assert [m["tick"] for m in a["first_mismatches"]] == [40]


def test_an_altered_input_is_reported_in_realtime(realtime: Recorded, tmp_path: Path) -> None:
    """Realtime: a command may come from any of the inputs of 32 ticks around; with one state altered, the
    commands that used it follow from no choice: mismatches, at both its neighbours (1 and 3: each sums over its
    neighbours' newest states, and 2's of tick 50 is the newest it holds for a period at least) and nowhere else."""
    bad = tmp_path / "state.mcap"
    _altered(realtime.path, bad, "state", 2, 50, lambda m: _nudge(m.p, 0))
    rep = resim_check(bad)
    assert rep["mode"] == "realtime" and rep["mismatches"] >= 2
    assert {a["index"] for a in rep["agents"] if a["mismatches"]} == {1, 3}
    ticks = [m["tick"] for a in rep["agents"] for m in a["first_mismatches"]]
    assert all(50 <= t <= 50 + REALTIME_AHEAD_TICKS for t in ticks), ticks


@pytest.mark.parametrize("kinds", [("state",), ("state", "cmd")], ids=["states", "states-and-commands"])
def test_a_realtime_input_the_recorder_missed_makes_commands_unverifiable_not_mismatches(
        realtime: Recorded, tmp_path: Path, kinds: tuple[str, ...]) -> None:
    """Realtime, a recorder may miss a message under congestion (docs/design.md, "Congestion"): segment 2's
    states of ticks 48-52 dropped from the file, with or without its commands of those ticks (a burst of loss
    on its link takes both; its senses of those ticks, from the plant, show it had states to send).  The
    commands its neighbours made from them follow from no recorded choice, yet they are not mismatches: they
    are unverifiable, and only at segments 1 and 3, near those ticks; every other command is still checked."""
    lost = range(48, 53)

    def drop(topic: str, data: bytes) -> bytes | None:
        for kind in kinds:
            if topic == getattr(KEYS, kind)(2) and codec.decode(kind, data).tick in lost:
                return None
        return data

    holed = tmp_path / "holed.mcap"
    assert rewrite(realtime.path, holed, drop) == len(lost) * len(kinds)
    rep = resim_check(holed)
    assert rep["mode"] == "realtime" and rep["mismatches"] == 0
    by_index = {a["index"]: a for a in rep["agents"]}
    assert rep["unverifiable"] >= 1 and by_index[2]["unverifiable"] == 0
    assert by_index[1]["unverifiable"] + by_index[3]["unverifiable"] == rep["unverifiable"]
    commands = 300 - (len(lost) if "cmd" in kinds else 0)
    assert sum(a["commands_checked"] for a in rep["agents"]) + rep["unverifiable"] == commands
    # only commands whose window holds a hole, and none where no choice is missing
    assert rep["unverifiable"] <= 2 * (len(lost) + GAP_TICKS + 1)


# ---------------------------------------------------------------- hostile messages are refused, not mismatches


def _hostile_records(src: Path) -> tuple[list, int]:
    """``src`` with a rogue peer's messages slipped in: NaN inputs before the genuine ones, a NaN command and
    one of absurd rates before the genuine one, and a forged second command of a round after it.  Returns the
    records and how many of them a receiver refuses."""
    recs = records(src)
    schema_of = {r[0]: r for r in recs}
    nan = float("nan")
    rel = np.eye(3)
    forged: dict[tuple[str, int], bytes] = {  # (topic, tick) -> payload, placed before that round's genuine one
        (KEYS.state(3), 40): codec.encode_state(40, 0, 3, [nan, 0.0, 0.0], rel),
        (KEYS.sense(2), 41): codec.encode_sense(41, 0, 2, 0.41, [1.0, nan, 0.0], rel, True, True),
        (KEYS.term(), 42): codec.encode_term(42, 0, N, [nan, 0.0, 0.0], 0, 1.0),
        (KEYS.cmd(4), 43): codec.encode_cmd(43, 0, 4, [nan, 0.0, 0.0], [0.0, 0.0, 0.0]),
        (KEYS.cmd(2), 44): codec.encode_cmd(44, 0, 2, [2 * D.MAX_CMD_RATE, 0.0, 0.0], [0.0, 0.0, 0.0]),
        (KEYS.tip(), 45): codec.encode_tip(45, 0, 0.45, [nan, nan, nan], rel, N),
    }
    after = {(KEYS.cmd(1), 46): codec.encode_cmd(46, 0, 1, [0.5, 0.5, 0.0], [0.0, 0.0, 0.1])}  # a second cmd
    out = []
    for rec in recs:
        topic, data = rec[0], rec[5]
        kind = topic.rsplit("/", 1)[-1]
        if kind in ("state", "sense", "term", "cmd", "tip"):
            tick = codec.decode(kind, data).tick
            if (topic, tick) in forged:
                out.append((*schema_of[topic][:4], rec[4], forged.pop((topic, tick))))
            out.append(rec)
            if (topic, tick) in after:
                out.append((*schema_of[topic][:4], rec[4], after.pop((topic, tick))))
        else:
            out.append(rec)
    assert not forged and not after
    return out, 6  # the tip is no input of resim's


def test_hostile_messages_are_refused_not_mismatches(lockstep: Recorded, tmp_path: Path) -> None:
    """A rogue peer's NaN inputs and commands, an absurd rate and a forged repeat of a round: every agent and
    the plant refuse them, so resim refuses them too; every genuine command still checks out."""
    bad = tmp_path / "hostile.mcap"
    recs, refused = _hostile_records(lockstep.path)
    write(bad, recs)
    rep = resim_check(bad)
    assert (rep["mismatches"], rep["unverifiable"], rep["refused"]) == (0, 0, refused)
    assert rep["commands_checked"] == N * T


def test_report_of_a_hostile_file_draws_without_numpy_warnings(lockstep: Recorded, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture) -> None:
    """``concord report`` on it: the refused messages are not read as the run (a NaN tip would be drawn)."""
    bad = tmp_path / "hostile.mcap"
    write(bad, _hostile_records(lockstep.path)[0])
    run, clean = read_run(bad), read_run(lockstep.path)
    assert np.array_equal(run.tips, clean.tips) and np.array_equal(run.p, clean.p)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy "invalid value" RuntimeWarning fails the test
        assert main(["report", str(bad), "--out", str(tmp_path / "figs")]) == 0
    out = capsys.readouterr()
    assert "invalid value" not in out.err and "RuntimeWarning" not in out.err
    assert {Path(p).name for p in out.out.split()} >= {"error.png", "lengths.png"}


# ---------------------------------------------------------------- damaged and cut files


def _with_a_death(src: Path, dst: Path, seg: int, death: int, lost: int, source: str = "plant") -> None:
    """``src`` with a ``death`` event of segment ``seg`` at tick ``death`` (after its state of that tick) and its
    state of tick ``lost`` gone from the file."""
    recs = records(src)
    event_schema = next(r for r in recs if r[0] == KEYS.event())
    dead = codec.encode_event("death", source, tick=death, segment=seg, detail={"detected_by": "liveliness"})
    out = []
    for rec in recs:
        topic, data = rec[0], rec[5]
        tick = codec.decode("state", data).tick if topic == KEYS.state(seg) else None
        if tick != lost:
            out.append(rec)
        if tick == death:
            out.append((*event_schema[:4], rec[4], dead))
    write(dst, out)


@pytest.mark.parametrize("lost, unverifiable", [(60, 2), (59, 2), (58, 0), (61, 0), (65, 0)])
def test_a_dying_neighbours_unrecorded_last_state_makes_commands_unverifiable(
        lockstep: Recorded, tmp_path: Path, lost: int, unverifiable: int) -> None:
    """A process killed just after a put can reach its neighbour and not the recorder: segment 3 dies at tick 60
    and the file lacks its state of tick 60 (or 59), which 2 and 4 summed over.  Their commands of that tick
    follow from no recorded input, and are unverifiable, not mismatches.  A state missing a tick before that or
    after the death is no such loss: the commands that summed over it are mismatches.  So is one beside a death
    event the plant did not send (anyone on the open bus may send an event)."""
    holed = tmp_path / "holed.mcap"
    _with_a_death(lockstep.path, holed, seg=3, death=60, lost=lost)
    rep = resim_check(holed)
    by_index = {a["index"]: a for a in rep["agents"]}
    assert rep["unverifiable"] == unverifiable == by_index[2]["unverifiable"] + by_index[4]["unverifiable"]
    assert rep["mismatches"] == 2 - unverifiable
    assert rep["commands_checked"] + rep["unverifiable"] == N * T
    forged = tmp_path / "forged.mcap"
    _with_a_death(lockstep.path, forged, seg=3, death=60, lost=lost, source="seg1")
    assert resim_check(forged)["mismatches"] == 2


def test_a_damaged_chunk_costs_checks_not_mismatches(lockstep: Recorded, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    bad, _bodies = damaged_copy(lockstep.path, tmp_path)
    code, lines, _ = _cli(capsys, str(bad), "--check", "--json")
    assert code == 0
    rep = json.loads(lines[-1])
    assert rep["bad_chunks"] == 1 and rep["complete"] and rep["mismatches"] == 0
    assert 0 < rep["commands_checked"] < N * T  # the damaged chunk's commands are not on file
    assert "1 damaged chunk skipped" in lines[0]


def test_bad_input_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    for target in (junk, tmp_path / "missing.mcap", tmp_path):
        code, lines, err = _cli(capsys, str(target))
        assert code == 2 and lines == [], target
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


# ---------------------------------------------------------------- realtime: which inputs a command may come from


def test_realtime_command_made_before_the_first_term_checks_out() -> None:
    """Realtime: the recorder got the leader's term of tick 0, the end agent had none yet at tick 1.

    Its command, the law without a term, is no mismatch; a command no choice explains is one."""
    p, rel = [0.9, 0.3, 0.0], np.eye(3)
    prev_p = [1.0, 0.1, 0.0]
    sense_bytes = codec.encode_sense(1, 0, 2, 0.01, p, rel, True, False, True, 1, 0, realtime=True)
    state_bytes = codec.encode_state(1, 0, 1, prev_p, rel)
    term_bytes = codec.encode_term(0, 0, 2, [0.5, -0.2, 0.0])
    v, w = segment_command(np.array(p), rel, NeighbourMsg(np.array(prev_p), rel), None, None)
    resim = Resim("unused.mcap")
    resim.shape[0] = (0.0, True)  # the run's settings, as a config event gives them: free shapes (the law alone)
    sense, state, term = parse("sense", sense_bytes, 2), parse("state", state_bytes, 1), parse("term", term_bytes)
    for msg, data in ((sense, sense_bytes), (state, state_bytes), (term, term_bytes)):
        resim.raw[id(msg)] = data
    for cmd_v, want in ((v, (1, 0)), (v * 2.0, (2, 1))):
        data = codec.encode_cmd(1, 0, 2, cmd_v, w)
        cmd = parse("cmd", data, 2)
        resim.raw[id(cmd)] = data
        resim._check(cmd, sense, _candidates((state,), ()), (None,), _candidates((term,), ()), realtime=True)
        assert (resim.agents[2].checked, resim.agents[2].mismatches) == want


def test_realtime_inputs_around_a_command_nearest_first_within_the_window() -> None:
    """An agent that fell behind answers an old sense with newer neighbour states in hand: the check
    tries the states of the ticks after the command's as well as before, nearest first."""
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
    along with newer ones (such commands were counted as mismatches in a loaded 200 Hz run)."""
    rel = np.eye(3)
    p2 = [0.92, 0.2, 0.0]
    prev_p, next_p = [1.0, 0.2, 0.0], [0.8, -0.1, 0.0]
    v, w = segment_command(np.array(p2), rel, NeighbourMsg(np.array(prev_p), rel), NeighbourMsg(np.array(next_p), rel),
                           None)
    recs = [(KEYS.event(), codec.encode_event("config", "launcher", detail={"shape": "free"})),  # the law alone
            (KEYS.event(), codec.encode_event("start", "plant", detail={"mode": "realtime"})),
            (KEYS.sense(2), codec.encode_sense(10, 0, 2, 0.1, p2, rel, True, True, False, 1, 3, realtime=True))]
    for t in range(0, 40):  # both neighbours well ahead; the one the agent used is among many newer ones
        recs.append((KEYS.state(1), codec.encode_state(t, 0, 1, prev_p if t == 27 else [1.0, 0.0, 0.1 * t], rel)))
        recs.append((KEYS.state(3), codec.encode_state(t, 0, 3, next_p if t == 18 else [0.7, 0.0, 0.1 * t], rel)))
    recs.append((KEYS.cmd(2), codec.encode_cmd(10, 0, 2, v, w)))
    path = _logged(tmp_path / "behind.mcap", recs)
    rep = Resim(path).run()
    assert rep["mode"] == "realtime" and rep["agents"][0]["index"] == 2
    assert (rep["commands_checked"], rep["mismatches"]) == (1, 0), rep
    # and with the one state it came from gone, no choice explains it
    _logged(path, recs, keep=lambda key, payload: not (key == KEYS.state(1)
                                                      and codec.decode("state", payload).tick == 27))
    assert Resim(path).run()["mismatches"] == 1


def _thawed(tmp_path: Path, before: int, used: tuple[int, int], tick: int = 150, newest: int = 150,
            then: tuple[int, int] | None = None) -> tuple[Path, list]:
    """Seg 2 in realtime: its command of tick ``before`` from its neighbours' states of that tick; then stopped, and
    thawed, when it answered its sense of ``tick`` (the newest, or the one it was stopped with) with the states of
    ticks ``used`` (prev, next) its threads had worked off so far; every sense and state up to ``newest`` recorded
    before that command, and on after it, as the plant and the neighbours went on; ``then``: the states its next
    command, of tick + 1, came from, logged right after it."""
    rel = np.eye(3)
    p2 = [0.92, 0.2, 0.0]

    def prev_p(t: int) -> list[float]:
        return [1.0, 0.1, 0.001 * t]

    def next_p(t: int) -> list[float]:  # no two pairs of ticks give the same sum (the law's consensus term)
        return [0.8, -0.1 + 1e-5 * t * t, 0.002 * t]

    def cmd(t: int, pt: int, nt: int) -> tuple[str, bytes]:
        v, w = segment_command(np.array(p2), rel, NeighbourMsg(np.array(prev_p(pt)), rel),
                               NeighbourMsg(np.array(next_p(nt)), rel), None)
        return KEYS.cmd(2), codec.encode_cmd(t, 0, 2, v, w)

    recs = [(KEYS.event(), codec.encode_event("config", "launcher", detail={"shape": "free"})),  # the law alone
            (KEYS.event(), codec.encode_event("start", "plant", detail={"mode": "realtime"}))]
    for t in range(newest + 20):  # and the run goes on after it
        recs.append((KEYS.sense(2), codec.encode_sense(t, 0, 2, 0.01 * t, p2, rel, True, True, False, 1, 3,
                                                       realtime=True)))
        recs.append((KEYS.state(1), codec.encode_state(t, 0, 1, prev_p(t), rel)))
        recs.append((KEYS.state(3), codec.encode_state(t, 0, 3, next_p(t), rel)))
        if t == before:
            recs.append(cmd(t, t, t))
        if t == newest:
            recs.append(cmd(tick, *used))
            if then is not None:
                recs.append(cmd(tick + 1, *then))
    return _logged(tmp_path / "thawed.mcap", recs), recs


def test_a_realtime_agent_thawed_after_a_stop_checks_out_on_its_backlog(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """An agent stopped for a second answers, thawed, the sense it holds (the newest, its one kept, or the one
    it was stopped with) with the neighbours' states its threads have worked off by then, in the order they came:
    far behind the sense, or far ahead of it (`concord up --mode realtime --fault stop:seg4@3s+1s` runs were
    reported mismatches for both). Held up so (a neighbour's states went on by more than the window between two
    of its commands), such a command checks out with states from those its last command checked used onward, up
    to the newest recorded before it, and no others: an agent never goes back to a state older than one it used,
    nor has one not sent yet; without the state it came from, it mismatches, and with no command checked before
    it, no state outside the window is tried. More choices than the check tries leave it unverifiable, said so."""
    path, recs = _thawed(tmp_path, before=50, used=(100, 95))
    assert 150 - 95 > REALTIME_LAG_TICKS  # both beyond the window of the ticks around its own
    rep = Resim(path).run()
    assert (rep["commands_checked"], rep["mismatches"], rep["unverifiable"]) == (2, 0, 0), rep
    # its command before altered: no state is known to be its lower bound, so none outside the window is tried
    cmd50 = next(k for k, (key, payload) in enumerate(recs) if key == KEYS.cmd(2))
    altered = recs[cmd50][1][:-1] + bytes([recs[cmd50][1][-1] ^ 1])
    _logged(path, [*recs[:cmd50], (KEYS.cmd(2), altered), *recs[cmd50 + 1:]])
    rep = Resim(path).run()
    assert (rep["commands_checked"], rep["mismatches"]) == (2, 2), rep
    _logged(path, recs, keep=lambda key, payload: not (key == KEYS.state(1)
                                                      and codec.decode("state", payload).tick == 100))
    assert Resim(path).run()["mismatches"] == 1
    path, _ = _thawed(tmp_path, before=110, used=(100, 95))  # its command before used the states of tick 110
    assert Resim(path).run()["mismatches"] == 1
    # stopped holding its sense of tick 60: thawed, it answers it with states far ahead of it (ticks 130 and 120,
    # beyond the window), newer ones recorded meanwhile; none newer than the newest recorded before the command
    path, recs = _thawed(tmp_path, before=50, used=(130, 120), tick=60, newest=150)
    assert 120 - 60 > REALTIME_AHEAD_TICKS
    rep = Resim(path).run()
    assert (rep["commands_checked"], rep["mismatches"], rep["unverifiable"]) == (2, 0, 0), rep
    path, _ = _thawed(tmp_path, before=50, used=(130, 120), tick=60, newest=120)  # 130 came after the command
    assert Resim(path).run()["mismatches"] == 1
    # its next command too, for the sense of tick 61, from the next states of its backlog: still far behind the
    # newest, so still searched from the states the one before used
    path, _ = _thawed(tmp_path, before=50, used=(130, 120), tick=60, newest=150, then=(131, 122))
    rep = Resim(path).run()
    assert (rep["commands_checked"], rep["mismatches"], rep["unverifiable"]) == (3, 0, 0), rep
    path, _ = _thawed(tmp_path, before=50, used=(130, 120), tick=60, newest=150, then=(129, 122))  # went back
    assert Resim(path).run()["mismatches"] == 1
    # a stop of 1.8 s: more pairs than the budget of replays, the near ticks among them found first
    path, _ = _thawed(tmp_path, before=20, used=(150, 145), tick=200, newest=200)
    rep = Resim(path).run()
    assert (rep["commands_checked"], rep["mismatches"], rep["unverifiable"]) == (2, 0, 0), rep
    assert (200 - 20) ** 2 > resim_module.BACKLOG_TRIES
    monkeypatch.setattr(resim_module, "BACKLOG_TRIES", 100)
    path, _ = _thawed(tmp_path, before=50, used=(100, 95))
    rep = Resim(path).run()
    assert (rep["commands_checked"], rep["mismatches"], rep["unverifiable"]) == (1, 0, 1), rep
    assert rep["agents"][0]["backlog_too_long"] == 1
    assert "(1 after it or a neighbour was held up, with a backlog too long to search in 100 replays)" in \
        "\n".join(format_report(rep))


def test_an_agent_is_held_up_when_its_neighbours_went_on_without_it_or_are_far_ahead_of_its_sense() -> None:
    """Whether resim looks for a command's inputs beyond the window: a neighbour's newest state went on by more
    than REALTIME_LAG_TICKS since the agent's command before, or is more than REALTIME_AHEAD_TICKS ahead of the
    sense it answers; at the window's edge, or with nothing heard before and the sense recent, it is not."""
    from concord.analysis.resim import held_up

    lag, ahead = REALTIME_LAG_TICKS, REALTIME_AHEAD_TICKS
    assert not held_up({1: 100 + lag, 3: 100}, {1: 100, 3: 100}, 100 + lag)
    assert held_up({1: 101 + lag, 3: 100}, {1: 100, 3: 100}, 101 + lag)
    assert not held_up({1: 100 + ahead}, {1: 100 + ahead - 1}, 100)
    assert held_up({1: 101 + ahead}, {1: 100 + ahead}, 100)
    assert not held_up({1: 500}, {}, 500) and not held_up({1: None, 3: None}, {1: 0, 3: 0}, 500)


def test_a_run_stopped_by_a_signal_is_known_by_its_last_tick() -> None:
    """resim allows an end agent's last rounds without a term only in a run a signal stopped."""
    assert _stopped_at('{"status":"stopped","ticks":2341}') == 2341
    assert _stopped_at('{"status":"ok","ticks":3000}') is None
    for hostile in ("", "[]", '{"status":"stopped"}', '{"status":"stopped","ticks":"x"}', "not json"):
        assert _stopped_at(hostile) is None, hostile


# ---------------------------------------------------------------- runs in one file


def _start_after_first_cmd(recs: list) -> list:
    """The plant's start event moved after the run's first command (the recorder may hear it late)."""
    start = next(r for r in recs if r[0].endswith("/event") and codec.decode("event", r[5]).kind == "start")
    rest = [r for r in recs if r is not start]
    first_cmd = next(k for k, r in enumerate(rest) if r[0].endswith("/cmd"))
    return [*rest[: first_cmd + 1], start, *rest[first_cmd + 1 :]]


def test_two_realtime_runs_in_one_file_have_every_command_checked(tmp_path: Path) -> None:
    """A realtime run's commands are taken only of newer ticks than each agent's last (as the plant takes them):
    the second run's, whose ticks start again at 0, are checked as that run's, none refused for the first's."""
    runs = []
    for name, bend in (("a", 0.1), ("b", 0.5)):
        cfg = make_config(None, {"segments": 3, "duration": 0.5, "mode": "realtime", "rate": 100.0,
                                 "init_bend": bend})
        LoopbackRun(cfg, cfg.waypoints(), record=tmp_path / f"{name}.mcap", latency=0.001).run()
        runs.append(records(tmp_path / f"{name}.mcap"))
    alone = [resim_check(tmp_path / f"{name}.mcap") for name in "ab"]
    offset = runs[0][-1][4] + 1_000_000_000
    write(tmp_path / "both.mcap", runs[0] + [(*r[:4], r[4] + offset, r[5]) for r in runs[1]])
    both = resim_check(tmp_path / "both.mcap")
    assert both["runs"] == 2 and both["mismatches"] == 0 and both["refused"] == 0, both
    assert both["commands_checked"] == sum(r["commands_checked"] for r in alone) > 0


def test_a_late_start_event_is_one_run_and_two_runs_are_two(tmp_path: Path) -> None:
    """A start event heard after the run's tick-0 messages is still one run; runs part where the plant's
    tick 0 comes again, in resim and in read_run alike."""
    a = record(tmp_path / "a.mcap", segments=3, duration=1.0)
    b = record(tmp_path / "b.mcap", segments=3, duration=0.5, init_bend=0.5)
    first, second = records(a.path), records(b.path)
    late = tmp_path / "late.mcap"
    write(late, _start_after_first_cmd(first))
    one = resim_check(late)
    assert (one["runs"], one["mismatches"], one["unverifiable"], one["commands_checked"]) == (1, 0, 0, 3 * 100)
    assert read_run(late).runs_in_file == 1
    offset = first[-1][4] + 1_000_000_000
    both = tmp_path / "both.mcap"
    write(both, first + _start_after_first_cmd([(*r[:4], r[4] + offset, r[5]) for r in second]))
    two = resim_check(both)
    assert (two["runs"], two["mismatches"], two["unverifiable"]) == (2, 0, 0)
    assert two["commands_checked"] == 3 * (100 + 50)
    run, alone = read_run(both), read_run(b.path)
    assert run.runs_in_file == 2 and np.array_equal(run.tips, alone.tips)
    assert [e.kind for e in run.events if e.kind == "start"] == ["start"]


def test_a_realtime_commands_repeat_of_its_tick_is_refused_not_checked(realtime: Recorded, tmp_path: Path) -> None:
    """The realtime plant takes each agent's commands of rising ticks only: a second command of a tick (a rogue
    peer's, after the genuine one) is refused, as the plant refuses it, and is no mismatch."""
    out = []
    for rec in records(realtime.path):
        out.append(rec)
        if rec[0] == KEYS.cmd(2) and codec.decode("cmd", rec[5]).tick == 50:
            out.append((*rec[:5], codec.encode_cmd(50, 0, 2, [0.5, 0.5, 0.0], [0.0, 0.0, 0.1])))
    assert len(out) == len(records(realtime.path)) + 1
    bad = tmp_path / "repeat.mcap"
    write(bad, out)
    rep = resim_check(bad)
    assert rep["mode"] == "realtime" and (rep["mismatches"], rep["unverifiable"], rep["refused"]) == (0, 0, 1)
    assert [a["commands_checked"] for a in rep["agents"]] == [100] * 3


def test_an_end_agent_may_lack_the_term_in_a_stopped_runs_last_two_rounds_only() -> None:
    """The leader may leave first in a run a signal stopped: from the round before its last one on; after a
    leader_lost event, anywhere."""
    resim = Resim("unread.mcap")
    assert not any(resim._may_lack_term(t) for t in range(100))
    resim.stopped_at = 50
    assert [t for t in range(45, 55) if resim._may_lack_term(t)] == list(range(49, 55))
    resim.stopped_at, resim.leader_lost = None, True
    assert resim._may_lack_term(0)


def test_a_realtime_gap_is_a_missing_input_from_gap_ticks_before_to_the_tick_after() -> None:
    """A sign that sender 2 had an input of tick t to send, and none on file: a gap for a command of tick k only
    when t lies in k - GAP_TICKS .. k + 1."""
    k = 40
    for t, want in ((k - GAP_TICKS - 1, False), (k - GAP_TICKS, True), (k, True), (k + 1, True), (k + 2, False)):
        assert _gap([({}, ({(2, (t, 0))},), 2)], k) is want, t
    assert not _gap([({(2, (k, 0)): "on file"}, ({(2, (k, 0))},), 2)], k)


def test_a_realtime_start_event_heard_some_ticks_late_is_this_runs(realtime: Recorded, tmp_path: Path) -> None:
    """A recorder may hear the plant's start event after a few ticks of the run: it names this run's mode (only
    one after more than START_SKEW_TICKS ticks opens the next run)."""
    recs = records(realtime.path)
    start = next(r for r in recs if r[0] == KEYS.event() and codec.decode("event", r[5]).kind == "start")
    rest = [r for r in recs if r is not start]
    late = START_SKEW_TICKS // 2
    at = next(k for k, r in enumerate(rest) if r[0] == KEYS.sense(1) and codec.decode("sense", r[5]).tick == late)
    moved = tmp_path / "late_start.mcap"
    write(moved, [*rest[:at], start, *rest[at:]])
    rep = resim_check(moved)
    assert (rep["mode"], rep["runs"], rep["mismatches"], rep["unverifiable"]) == ("realtime", 1, 0, 0)
    assert [a["commands_checked"] for a in rep["agents"]] == [100] * 3


def test_a_join_events_shape_gain_is_taken_only_as_a_number_not_below_0() -> None:
    """An agent's settings come from its join event; a gain that is no shape gain (negative, a flag) is not
    taken, and the agent is replayed with the run's or an agent's default."""
    for gain in (-1.0, True, "5"):
        resim = Resim("unread.mcap")
        resim._note_shape(pb.Event(kind="join", segment=2, detail=json.dumps({"shape_gain": gain})))
        assert 2 not in resim.shape, gain
    resim._note_shape(pb.Event(kind="join", segment=2, detail=json.dumps({"shape_gain": 5, "clamped_base": False})))
    assert resim.shape[2] == (5.0, False)


# ---------------------------------------------------------------- faults recorded on the loopback bus

FAULT_LATENCY = 1e-3  # s per hop: the virtual clock moves with every round, so a fault can fall inside one


def _fault_recording(path: Path, faults: Callable[[LoopbackRun], None], **settings: Any) -> tuple[Recorded, list]:
    """A lockstep run of ``settings`` recorded on the loopback bus, ``faults(run)`` set up on it first (delays,
    faults by tick); the recorded run and the events on file."""
    cfg = make_config(None, {"mode": "lockstep", **settings})
    run = LoopbackRun(cfg, cfg.waypoints(), record=path, latency=FAULT_LATENCY, timing={"cmd_timeout": 0.05})
    faults(run)
    result = run.run()
    events = [codec.decode("event", r[5]) for r in records(path) if r[0] == KEYS.event()]
    return Recorded(path, cfg, cfg.waypoints(), result, {}), events


def _killed_after_its_put(name: str, tick: int) -> Callable[[LoopbackRun], None]:
    """Node ``name``'s messages take 3 hops longer than the others' all along, and it is killed half a hop after
    the round of ``tick`` opens: its put of that round is out, and reaches the others after its token's loss."""
    def faults(run: LoopbackRun) -> None:
        run.bus.set_delay(name, 3 * FAULT_LATENCY)
        run.on_tick(tick, lambda: run.bus.at(run.bus.now + FAULT_LATENCY / 2, lambda: run.bus.kill(name)))

    return faults


def test_a_neighbour_killed_after_its_put_was_left_out_though_its_state_is_on_file(tmp_path: Path) -> None:
    """Segment 3 is killed just after it put its state of tick 5, which reaches 2, 4 and the recorder after its
    token's loss: 2 and 4 made their commands of that round without it (the law of a neighbour gone, its
    token's loss fed to the core), yet its state is on file.  Every command checks out: a dead neighbour's state
    on file may have gone unused."""
    kill = 5
    run, events = _fault_recording(tmp_path / "killed.mcap", _killed_after_its_put("seg3", kill), segments=5,
                                   duration=0.1)
    assert [(e.tick, e.segment) for e in events if e.kind == "death"] == [(kill, 3)]
    on_file = {codec.decode("state", r[5]).tick for r in records(run.path) if r[0] == KEYS.state(3)}
    assert on_file == set(range(kill + 1))  # its state of the round it died in is on file
    ticks = run.result["ticks"]
    rep = resim_check(run.path)
    assert (rep["mismatches"], rep["unverifiable"], rep["refused"]) == (0, 0, 0)
    # 3 made the commands of the rounds before its death; the others, one a tick
    assert {a["index"]: a["commands_checked"] for a in rep["agents"]} == {
        i: kill if i == 3 else ticks for i in range(1, 6)}


def test_an_end_agent_that_lost_the_leader_before_its_put_term_came_is_checked_without_it(tmp_path: Path) -> None:
    """The leader is killed just after it put its term of tick 5, which reaches the end segment and the recorder
    after its token's loss: the end made its command of that round without a term, yet the term is on file.
    After the leader_lost event the check allows a command without it: every command checks out."""
    kill = 5
    run, events = _fault_recording(tmp_path / "leader.mcap", _killed_after_its_put("leader", kill), segments=3,
                                   duration=0.1)
    assert [e.tick for e in events if e.kind == "leader_lost"] == [kill]
    terms = [codec.decode("term", r[5]) for r in records(run.path) if r[0] == KEYS.term()]
    assert [(t.tick, t.index) for t in terms] == [(k, 3) for k in range(kill + 1)]  # tick 5's is on file
    rep = resim_check(run.path)
    assert (rep["mismatches"], rep["unverifiable"], rep["refused"]) == (0, 0, 0)
    assert rep["commands_checked"] == 3 * run.result["ticks"]


def _frozen(name: str, tick: int, seconds: float) -> Callable[[LoopbackRun], None]:
    """Node ``name`` stopped (SIGSTOP) as the round of ``tick`` opens, for ``seconds``."""
    def faults(run: LoopbackRun) -> None:
        def stop() -> None:
            run.bus.freeze(name)
            run.bus.at(run.bus.now + seconds, lambda: run.bus.thaw(name))

        run.on_tick(tick, stop)

    return faults


def test_a_stale_neighbour_may_have_been_dropped_from_the_sum_as_a_dead_one(tmp_path: Path) -> None:
    """Segment 2 frozen at tick 5 longer than cmd_timeout: the plant's stale events name it (and 1 and 3, which
    waited for it); thawed, it rejoins.  The faithful file checks out.  With its state of a later round gone from
    the file, 1's and 3's commands of that round are checked against the law without it, as for a dead
    neighbour's (a stale one may have been dropped from the sum): they are mismatches, not unverifiable.  Without
    the stale events on file, 2 is a present neighbour whose state the recorder missed: unverifiable."""
    run, events = _fault_recording(tmp_path / "frozen.mcap", _frozen("seg2", 5, 0.08), segments=3, duration=0.3)
    stale = [e for e in events if e.kind == "stale"]
    assert {e.segment for e in stale} == {1, 2, 3} and not [e for e in events if e.kind == "death"]
    back = next(e.tick for e in events if e.kind == "rejoin" and e.segment == 2)
    lost = back + 5
    assert lost < run.result["ticks"]
    faithful = resim_check(run.path)
    assert (faithful["mismatches"], faithful["unverifiable"]) == (0, 0)

    def drop(topic: str, data: bytes) -> bytes | None:
        return None if topic == KEYS.state(2) and codec.decode("state", data).tick == lost else data

    holed = tmp_path / "holed.mcap"
    assert rewrite(run.path, holed, drop) == 1
    rep = resim_check(holed)
    assert {a["index"]: (a["mismatches"], a["unverifiable"]) for a in rep["agents"]} == {
        1: (1, 0), 2: (0, 0), 3: (1, 0)}
    assert [m["tick"] for a in rep["agents"] for m in a["first_mismatches"]] == [lost, lost]
    assert rep["commands_checked"] == faithful["commands_checked"]

    def no_stale(topic: str, data: bytes) -> bytes | None:
        return None if topic == KEYS.event() and codec.decode("event", data).kind == "stale" else data

    unmarked = tmp_path / "unmarked.mcap"
    assert rewrite(holed, unmarked, no_stale) == len(stale)
    rep = resim_check(unmarked)
    assert {a["index"]: (a["mismatches"], a["unverifiable"]) for a in rep["agents"]} == {
        1: (0, 1), 2: (0, 0), 3: (0, 1)}


# ---------------------------------------------------------------- runs in one file: where one ends


def _one_after_the_other(first: Path, second: Path, dst: Path) -> Path:
    """The records of ``first``, then those of ``second`` a second later: a recorder that outlived a plant
    recorded the next run on the bus too."""
    a, b = records(first), records(second)
    offset = a[-1][4] + 1_000_000_000
    write(dst, a + [(*r[:4], r[4] + offset, r[5]) for r in b])
    return dst


def test_a_run_with_no_settings_on_file_after_one_with_settings_is_replayed_with_an_agents_defaults(
        tmp_path: Path) -> None:
    """A launched run whose agents joined with k_s = 2, then a run started by hand with no settings on file (its
    agents ran an agent's defaults): the second run is not replayed with the first run's settings."""
    launched = record(tmp_path / "a.mcap", segments=3, duration=0.2, shape_gain=2.0)
    plain = record(tmp_path / "b.mcap", segments=3, duration=0.1)
    assert launched.cfg.shape_gain != plain.cfg.shape_gain == D.SHAPE_GAIN
    by_hand = tmp_path / "by_hand.mcap"
    _without_settings(plain.path, by_hand)
    report = resim_check(_one_after_the_other(launched.path, by_hand, tmp_path / "both.mcap"))
    assert (report["runs"], report["mismatches"], report["unverifiable"]) == (2, 0, 0)
    assert report["commands_checked"] == 3 * (launched.result["ticks"] + plain.result["ticks"])
    assert report["defaulted"] == [1, 2, 3]  # the second run's agents


def test_agents_that_outlive_a_plant_started_by_hand_keep_their_settings_into_its_next_run(tmp_path: Path) -> None:
    """Processes started by hand, agents with k_s = 2 (no config event): the plant is stopped and started again,
    the agents go on and do not join again, so the second run's settings are the first's: both runs bit-exact, no
    agent defaulted, and each run's ticks counted."""
    def by_hand(path: Path, duration: float) -> Any:
        cfg = make_config(None, {"mode": "lockstep", "segments": 3, "duration": duration, "shape_gain": 2.0})
        run = _ByHand(cfg, cfg.waypoints(), record=path)
        return run.run()

    first, second = by_hand(tmp_path / "a.mcap", 0.2), by_hand(tmp_path / "b.mcap", 0.1)
    again = tmp_path / "again.mcap"
    _without_settings(tmp_path / "b.mcap", again)  # the same agents: they joined in the first run only
    report = resim_check(_one_after_the_other(tmp_path / "a.mcap", again, tmp_path / "both.mcap"))
    assert (report["runs"], report["mismatches"], report["unverifiable"], report["defaulted"]) == (2, 0, 0, [])
    assert report["commands_checked"] == 3 * (first["ticks"] + second["ticks"])
    assert {a["ticks_checked"] for a in report["agents"]} == {first["ticks"] + second["ticks"]}


def test_a_launched_run_after_one_by_hand_takes_its_own_config_not_the_carried_settings(tmp_path: Path) -> None:
    """A by-hand run (k_s = 2, no config event), then a launched one (k_s the default) whose join events were lost:
    its config event says its settings, which the by-hand run's carried ones do not shadow."""
    cfg = make_config(None, {"mode": "lockstep", "segments": 3, "duration": 0.2, "shape_gain": 2.0})
    _ByHand(cfg, cfg.waypoints(), record=tmp_path / "a.mcap").run()
    launched = record(tmp_path / "b.mcap", segments=3, duration=0.1)
    assert launched.cfg.shape_gain == D.SHAPE_GAIN != 2.0
    joinless = tmp_path / "joinless.mcap"

    def drop(topic: str, data: bytes) -> bytes | None:
        return None if topic == KEYS.event() and codec.decode("event", data).kind == "join" else data

    rewrite(launched.path, joinless, drop)
    report = resim_check(_one_after_the_other(tmp_path / "a.mcap", joinless, tmp_path / "both.mcap"))
    assert (report["runs"], report["mismatches"], report["unverifiable"], report["defaulted"]) == (2, 0, 0, [])


def test_a_one_tick_run_is_a_run_of_its_own(tmp_path: Path) -> None:
    """A run of one tick (its senses: tick 0, and the final one of tick 1), then another run: the plant's tick 0
    again opens the second run, whose commands are checked against its own inputs, none refused as a repeat of
    the first run's rounds."""
    short = record(tmp_path / "a.mcap", segments=3, duration=0.01)
    ticks = sorted({codec.decode("sense", r[5]).tick for r in records(short.path) if r[0].endswith("/sense")})
    assert ticks == [0, 1] and short.result["ticks"] == 1
    after = record(tmp_path / "b.mcap", segments=3, duration=0.1, init_bend=0.5)
    report = resim_check(_one_after_the_other(short.path, after.path, tmp_path / "both.mcap"))
    assert (report["runs"], report["mismatches"], report["unverifiable"], report["refused"]) == (2, 0, 0, 0)
    assert report["commands_checked"] == 3 * (short.result["ticks"] + after.result["ticks"])


# ---------------------------------------------------------------- realtime on the PCC plant: the exact relay


def _turn_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_a_realtime_command_from_an_upstream_state_and_the_relay_of_the_round_before_checks_out(
        tmp_path: Path) -> None:
    """Realtime, PCC plant, exact relay: segment 1 puts its state of tick 10 and then, with its command, the
    state marked relayed; on a real bus segment 2's sense of tick 10 can come between the two (the loopback
    delivers them together).  Its command is then made from 1's state of tick 10 and the relay of tick 9 (the
    agent's core, fed in that order): the check tries the relay of the round before the upstream state's, and the
    command checks out.  With the relay of the state's own round, or with the state of tick 9, it follows from no
    choice (the two states and the two relays differ)."""
    p2, rel2 = [0.95, 0.25, 0.0], _turn_z(0.4)
    state1 = {t: codec.encode_state(t, 0, 1, [0.97, 0.1 + 0.01 * t, 0.0], _turn_z(0.05 * t)) for t in (9, 10)}
    relayed1 = {t: codec.encode_state(t, 0, 1, [0.97, 0.1 + 0.01 * t, 0.0], _turn_z(0.05 * t), relay=0.1 * t,
                                      relayed=True) for t in (9, 10)}
    state3 = codec.encode_state(10, 0, 3, [0.9, -0.2, 0.0], _turn_z(-0.3))
    sense2 = codec.encode_sense(10, 0, 2, 0.1, p2, rel2, True, True, False, 1, 3, realtime=True)
    agent = AgentCore(2, "realtime", realise="exact")
    agent.start(0.0)
    heard = [(KEYS.state(1), state1[9]), (KEYS.state(1), relayed1[9]), (KEYS.state(1), state1[10]),
             (KEYS.state(3), state3), (KEYS.sense(2), sense2)]  # 1's relayed state of tick 10 not in yet
    outs = [out for key, data in heard for out in agent.on_message(key, data, 0.0)]
    (cmd,) = [out.payload for out in outs if getattr(out, "key", None) == KEYS.cmd(2)]
    assert codec.decode("cmd", cmd).HasField("length_rate")  # a PCC command
    recs = [(KEYS.event(), codec.encode_event("config", "launcher", detail={"plant": "pcc", "realise": "exact"})),
            (KEYS.event(), codec.encode_event("start", "plant", detail={"mode": "realtime"})),
            *heard, (KEYS.cmd(2), cmd), (KEYS.state(1), relayed1[10])]
    rep = Resim(_logged(tmp_path / "relay.mcap", recs)).run()
    assert rep["mode"] == "realtime" and rep["defaulted"] == [] and rep["agents"][0]["index"] == 2
    assert (rep["commands_checked"], rep["mismatches"], rep["unverifiable"]) == (1, 0, 0), rep
