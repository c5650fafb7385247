"""Fault injection: the shipped suite (real multi-process runs), read back from each run's MCAP."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from proc_helpers import Up, kill_all, last_json, pid_alive, read_pids, run_cli

from bus_config.wire import codec
from concord.config import ConfigError
from concord.faults.inject import parse_fault
from concord.analysis.runlog import read_run
from recorder.mcap_read import read_messages

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
GAMMA = 0.01


@pytest.fixture(scope="module")
def suite(tmp_path_factory) -> dict[str, dict]:
    """``concord faults scenarios/faults --json``, once, rows by scenario name."""
    root = tmp_path_factory.mktemp("faults")
    r = subprocess.run([sys.executable, "-m", "concord", "faults", str(ROOT / "scenarios" / "faults"),
                        "--run-root", str(root), "--json"], capture_output=True, text=True, timeout=1800, cwd=ROOT)
    assert r.returncode in (0, 1), r.stderr[-2000:]
    result = last_json(r.stdout)
    assert result["run_root"] == str(root)  # and the table says where the runs are
    assert f"runs (logs and MCAP of each) in {root}" in r.stdout.splitlines()[-2]
    return {row["scenario"]: row for row in result["runs"]}


def _events(row: dict) -> list:
    out = []
    for _c, log_time, _p, _s, data in read_messages(Path(row["run_dir"]) / "run.mcap", ["event"]):
        out.append((log_time, codec.decode("event", data)))
    return out


def test_detection_is_of_the_faulted_process_within_the_fault() -> None:
    """A walk saw "detect 10680 ms" for a 50 ms delay nothing detects: the first stale event of any
    segment, long after the fault, had been taken for its detection."""
    from types import SimpleNamespace as Ev

    from concord.faults.suite import DETECTION_SLACK_NS, first_detection_ms

    ms = 1_000_000

    def fault(kind: str, spec: str, target: str, segment: int) -> Ev:
        return Ev(kind=kind, segment=segment, detail=json.dumps({"spec": spec, "target": target}))

    delay = [(1000 * ms, fault("fault", "delay:seg3@1s+2s=50ms", "seg3", 3)),
             (3000 * ms, fault("fault_end", "delay:seg3@1s+2s=50ms", "seg3", 3)),
             (2000 * ms, Ev(kind="stale", segment=1, detail="")),  # another segment, under load
             (3000 * ms + DETECTION_SLACK_NS + 1, Ev(kind="stale", segment=3, detail=""))]  # after it ended
    assert first_detection_ms(delay) is None
    delay.append((2500 * ms, Ev(kind="stale", segment=3, detail="")))
    assert first_detection_ms(delay) == 1500.0
    kill = [(5000 * ms, fault("fault", "kill:seg4@5s", "seg4", 4)), (4000 * ms, Ev(kind="death", segment=4, detail="")),
            (5040 * ms, Ev(kind="death", segment=4, detail=""))]  # a kill has no end
    assert first_detection_ms(kill) == 40.0
    leader = [(1000 * ms, fault("fault", "kill:leader@1s", "leader", 0)),
              (1100 * ms, Ev(kind="death", segment=2, detail="")), (1900 * ms, Ev(kind="leader_lost", segment=0,
                                                                                  detail=""))]
    assert first_detection_ms(leader) == 900.0
    assert first_detection_ms([(0, Ev(kind="stale", segment=1, detail=""))]) is None  # no fault at all


def test_kill_a_middle_agent(suite) -> None:
    row = suite["kill_middle"]
    assert row["converged"] and row["final_error"] < 10 * GAMMA
    assert row["detection_ms"] is not None and row["detection_ms"] < 100.0
    # The dead segment stays frozen: its sensor reports the same global chord from the death on,
    # and the plant ends with that chord.
    run = read_run(Path(row["run_dir"]) / "run.mcap")
    death = next(e for _t, e in _events(row) if e.kind == "death" and e.segment == 4)
    gp4 = np.einsum("kij,kj->ki", run.R[death.tick + 1 :, 3], run.p[death.tick + 1 :, 3])
    assert len(gp4) > 100
    assert np.abs(gp4 - gp4[0]).max() < 1e-12
    summary = json.loads((Path(row["run_dir"]) / "plant_result.json").read_text())
    gp_final = np.array(summary["R"])[3] @ np.array(summary["p"])[3]
    assert np.abs(gp_final - gp4[0]).max() < 1e-12


def test_bridge_repairs_the_chain(suite) -> None:
    split, bridged = suite["kill_middle"], suite["kill_middle_bridge"]
    assert split["converged"] and bridged["converged"]
    live = [0, 1, 2, 4, 5, 6]
    bl = np.array(bridged["final_lengths"])[live]
    sl = np.array(split["final_lengths"])[live]
    # Bridged: one connected chain, every live chord agrees; split: two groups that differ.
    assert np.ptp(bl) < 1e-3 * bl.mean()
    assert np.ptp(sl) > 10 * np.ptp(bl)


def test_freeze_and_resume(suite) -> None:
    row = suite["freeze"]
    events = _events(row)
    kinds = [(e.kind, e.segment) for _t, e in events]
    assert ("stale", 3) in kinds, "the freeze was not detected"
    assert ("rejoin", 3) in kinds, "the agent did not rejoin"
    assert kinds.index(("stale", 3)) < kinds.index(("rejoin", 3))
    # Once back, the agent stays: one stale and one rejoin (its neighbours' states, which jumped
    # ahead while it was stopped, are taken at once, not refused as forged for seconds).
    assert kinds.count(("stale", 3)) == 1 and kinds.count(("rejoin", 3)) == 1, kinds
    # "+2sw": the SIGSTOP lasts 2 s of wall time (the launcher's fault events carry the wall clock).
    start = next(json.loads(e.detail) for _t, e in events if e.kind == "fault")
    end = next(json.loads(e.detail) for _t, e in events if e.kind == "fault_end")
    assert 2.0 <= end["wall"] - start["wall"] < 3.0, (start, end)
    # From the round after the rejoin every segment follows the law again: |E| only shrinks.
    rejoin = next(e.tick for _t, e in events if (e.kind, e.segment) == ("rejoin", 3))
    # stale_rounds counts every tick seg3 was held still, from its stale round to its rejoin round.
    stale = next(e.tick for _t, e in events if (e.kind, e.segment) == ("stale", 3))
    assert rejoin - stale > 10  # 2 s of wall time frozen, 0.5 s of timeout: many ticks without it
    assert rejoin - stale + 1 <= row["stale_rounds"] <= rejoin + 1, (row["stale_rounds"], stale, rejoin)
    run = read_run(Path(row["run_dir"]) / "run.mcap")
    errors = np.linalg.norm(run.tips[rejoin + 1 :] - np.array([-1.5, 3.5, 0.0]), axis=1)
    assert np.all(np.diff(errors) <= 1e-12), np.diff(errors).max()
    assert row["converged"]


def test_every_lockstep_run_of_the_suite_resimulates_bit_exact(suite) -> None:
    """resim on faulted runs: kills, a freeze, a leader that died and came back (its end agent acts
    without a term while the leader's token is gone, though the new leader's term may be on file)."""
    from concord.analysis.resim import resim_check

    for name, row in suite.items():
        if row.get("mode") == "realtime" or "run_dir" not in row:
            continue
        report = resim_check(Path(row["run_dir"]) / "run.mcap")
        assert report["commands_checked"] > 1000, (name, report["commands_checked"])
        assert report["mismatches"] == 0, (name, [a["first_mismatches"] for a in report["agents"]])


def test_kill_and_restart_rejoins_to_consensus(suite) -> None:
    row = suite["kill_restart"]
    kinds = [(e.kind, e.segment) for _t, e in _events(row)]
    assert ("death", 3) in kinds
    joins = [i for i, k in enumerate(kinds) if k == ("join", 3)]
    assert joins and joins[-1] > kinds.index(("death", 3)), "no join after the death"
    # the summary still names the killed process the restart replaced, and how it ended
    assert [(p["name"], p["exit_code"]) for p in row["replaced_processes"]] == [("seg3", -9)], row
    assert row["converged"]
    lengths = np.array(row["final_lengths"])
    assert np.ptp(lengths) < 1e-4 * lengths.mean()


def test_kill_the_end_segment_fails_over(suite) -> None:
    row = suite["kill_end"]
    assert row["converged"]
    run_dir = Path(row["run_dir"])
    death = next(e for _t, e in _events(row) if e.kind == "death" and e.segment == 5)
    after = [codec.decode("term", d).index for _c, _l, _p, _s, d in read_messages(run_dir / "run.mcap", ["term"])
             if codec.decode("term", d).tick > death.tick + 1]
    assert after and set(after) == {4}, set(after)


def test_leader_dies_the_tip_holds_then_converges(suite) -> None:
    row = suite["leader_restart"]
    events = [e for _t, e in _events(row)]
    lost = next(e for e in events if e.kind == "leader_lost")
    back = next(e for e in events if e.kind == "leader_back")
    run = read_run(Path(row["run_dir"]) / "run.mcap")
    held = run.tips[lost.tick + 1 : back.tick + 1]
    assert len(held) > 10
    assert np.max(np.linalg.norm(held - held[0], axis=1)) < 1e-6
    assert row["converged"]


def test_delay_in_realtime_converges(suite) -> None:
    row = suite["delay_realtime"]
    assert row["mode"] == "realtime" and row["converged"]


def test_kill_the_recorder_keeps_the_mcap_readable(suite, tmp_path: Path) -> None:
    row = suite["kill_recorder"]
    assert row["converged"]
    mcap = Path(row["run_dir"]) / "run.mcap"
    r = run_cli(["replay", str(mcap), "--save", str(tmp_path / "out.rrd")])
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out.rrd").stat().st_size > 0


def test_every_fault_and_detection_is_an_event_in_mcap_and_rrd(suite, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    row = suite["kill_restart"]
    kinds = {e.kind for _t, e in _events(row)}
    assert {"fault", "death", "join"} <= kinds
    out = tmp_path / "events.rrd"
    r = run_cli(["replay", str(Path(row["run_dir"]) / "run.mcap"), "--save", str(out)])
    assert r.returncode == 0, r.stderr
    text = []
    for chunk in RrdReader(str(out)).stream().to_chunks():
        if chunk.entity_path.startswith("/events") or chunk.entity_path.startswith("events"):
            text.append(str(chunk.to_record_batch().to_pydict()))
    blob = " ".join(text)
    for kind in ("fault", "death", "join"):
        assert kind in blob, kind


def test_fault_specs_parse_and_reject() -> None:
    f = parse_fault("delay:seg3=50ms@5s+10s", 5)
    assert (f.action, f.segment, f.amount, f.at, f.duration, f.wall) == ("delay", 3, 0.05, 5.0, 10.0, False)
    assert not f.duration_wall
    assert parse_fault("stop:leader@2sw+1s").wall
    frozen = parse_fault("stop:seg3@3s+2sw", 5)
    assert (frozen.wall, frozen.duration, frozen.duration_wall) == (False, 2.0, True)
    assert parse_fault("stop:plant@3s+500msw").duration_wall
    for bad in ("kill:seg9@1s", "explode:seg1@1s", "stop:seg1@1s", "delay:seg1@1s+1s", "kill:seg1",
                "restart:plant@1s", "kill:robot@1s",
                "kill:seg3@1s+2s", "term:seg3@1s+2s", "restart:seg3@1s+2s",  # a duration means nothing there
                "kill:seg3@5", "stop:seg3@5s+2",  # times need a unit
                "stop:plant@3s+2s"):  # sim time stops with the plant: its SIGCONT would never come
        with pytest.raises(ConfigError):
            parse_fault(bad, 5)
    # found by a walk through the faults: each of these says what is wrong, not just the grammar
    for bad, words in (("stop:seg3@3s+-2s", "negative"), ("delay:seg3=-50ms@1s+1s", "negative"),
                       ("kill:seg3@-1s", "negative"), ("stop:seg3@3s+0s", "no duration")):
        with pytest.raises(ConfigError, match=words):
            parse_fault(bad, 5)
    from concord.faults.inject import parse_faults

    with pytest.raises(ConfigError, match="at 30 s of sim time, but the run ends at 8 s"):
        parse_faults(["kill:seg2@1s", "kill:seg3@30s"], 5, duration=8.0)
    assert len(parse_faults(["kill:seg3@30sw"], 5, duration=8.0)) == 1  # wall time: it may still come


def test_a_fault_that_ends_the_recorder_says_the_recording_ends_there(tmp_path: Path) -> None:
    """``term:recorder`` cut the recording short with every exit code 0 and nothing on stderr."""
    with Up(["--segments", "3", "--duration", "3", "--json", "--fault", "term:recorder@1s"], tmp_path / "run") as up:
        assert up.wait(timeout=300) in (0, 1), up.stderr[-2000:]
    assert "fault term:recorder@1s ended the recorder at sim 1." in up.stderr
    assert "the recording ends there" in up.stderr


def test_the_suite_table_names_a_fault_that_did_not_happen_and_the_run_status() -> None:
    from concord.faults.suite import format_suite

    row = {"scenario": "late", "faults": "stop:seg3@7s+5sw", "detection_ms": None, "converged": True,
           "reconverge_s": None, "final_error": 1e-3, "max_error_after_fault": None, "lost_ticks": 0,
           "status": "ok", "not_fired": ["stop:seg3@7s+5sw (end): the run ended first"]}
    lines = format_suite({"runs": [row, {**row, "scenario": "cut", "not_fired": [], "status": "cut_short",
                                         "max_error_after_fault": 4.8}]}).splitlines()
    assert lines[1].split()[-4:] == ["1.00e-03", "-", "0", "ok"]
    assert lines[2] == "  late: fault stop:seg3@7s+5sw (end): the run ended first did not happen"
    assert lines[3].split()[-3:] == ["4.800", "0", "cut_short"]
    assert lines[-1].startswith("detect ms: from the first fault to a death or stale event of its own target")


def test_faults_fire_on_time_without_a_recorder_and_a_missed_one_is_reported(tmp_path: Path) -> None:
    """--no-record: no recorder to wait for, and the kill still fires at its sim time; a fault
    timed after the run's end is reported (summary and stderr), not dropped in silence."""
    with Up(["--segments", "5", "--duration", "20", "--no-record", "--json",
             "--fault", "kill:seg3@2s", "--fault", "kill:seg2@500sw"], tmp_path / "run") as up:
        code = up.wait(timeout=300)
        assert code == 0, up.stderr[-2000:]
        summary = up.summary()
    fired = [f for f in summary["faults"] if f["phase"] == "start"]
    assert [f["spec"] for f in fired] == ["kill:seg3@2s"]
    assert 2.0 <= fired[0]["sim_time"] < 2.5, fired
    assert summary["exit_codes"]["seg3"] == -9 and summary["exit_codes"]["seg2"] == 0
    assert summary["faults_not_fired"] == [{"spec": "kill:seg2@500sw", "phase": "start",
                                            "reason": "the run ended first"}]
    assert "fault kill:seg2@500sw (start) did not happen: the run ended first" in up.stderr


def test_ctrl_c_stops_the_whole_fault_suite(tmp_path: Path) -> None:
    """One SIGINT ends `concord faults`: the current run stops, no later one starts, exit 130."""
    root = tmp_path / "suite"
    proc = subprocess.Popen([sys.executable, "-m", "concord", "faults", str(ROOT / "scenarios" / "faults"),
                             "--run-root", str(root), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)
    seen: dict[str, int] = {}
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(seen) < 5:  # the first run's plant, recorder, agents
            for run_dir in root.glob("*"):
                seen.update(read_pids(run_dir))
            time.sleep(0.1)
        assert len(seen) >= 5, seen
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for run_dir in root.glob("*"):
            seen.update(read_pids(run_dir))
        kill_all(seen)
    assert proc.returncode == 128 + signal.SIGINT, (proc.returncode, err[-2000:])
    assert [p.name for p in root.iterdir()] == ["01_kill_middle"]  # no later scenario was started
    assert "interrupted (exit 130)" in err and "interrupted (exit 130)" in out  # the partial table is printed
    partial = json.loads(out.strip().splitlines()[-1])  # and, with --json, the runs so far as the last line
    assert partial["interrupted"] and [r["run_dir"] for r in partial["runs"]] == [str(root / "01_kill_middle")]
    assert not any(pid_alive(pid) for pid in seen.values())


def test_bad_fault_flag_exits_2() -> None:
    r = run_cli(["up", "--fault", "kill:seg9@1s"])
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_delay_margin_against_consensus_theory(tmp_path: Path) -> None:
    from concord.faults.suite import delay_margin, delay_margin_theory

    assert delay_margin_theory(5) == pytest.approx(np.pi / (2 * (2 + 2 * np.cos(np.pi / 5))))
    result = delay_margin(steps=2, run_root=tmp_path)
    runs = result["runs"]
    assert runs[0]["converged"] and not runs[-1]["converged"], runs
    lo, hi = result["bracket_sim_s"]
    assert lo < result["measured_margin_sim_s"] < hi
    # Our loop delays the neighbours' states and the commands, not the own chord: the boundary
    # need not equal tau*, but it is of its order.
    assert result["theory_tau_star_s"] / 3 < result["measured_margin_sim_s"] < 3 * result["theory_tau_star_s"]



def test_every_agent_frozen_the_clock_waits_and_all_rejoin(tmp_path: Path) -> None:
    """Lockstep with every agent stopped at once: the plant (the clock) waits a --cmd-timeout per round
    for an answer instead of running out the sim time with nobody, so all three rejoin and it converges."""
    run_dir = tmp_path / "run"
    with Up(["--segments", "3", "--duration", "10", "--no-record", "--json",
             *[a for i in (1, 2, 3) for a in ("--fault", f"stop:seg{i}@1s+3sw")]], run_dir) as up:
        code = up.wait(timeout=300)
        assert code == 0, up.stderr[-2000:]
        summary = up.summary()
    assert summary["converged"]
    plant_log = (run_dir / "logs" / "plant.log").read_text()
    for i in (1, 2, 3):
        assert f"segment {i} is back" in plant_log, plant_log[-2000:]
    ends = [f for f in summary["faults"] if f["phase"] == "end"]
    assert len(ends) == 3 and all(f["sim_time"] < 5.0 for f in ends), ends  # sim time waited for them


def test_realtime_at_a_rate_below_one_over_stale_still_moves(tmp_path: Path) -> None:
    """5 Hz with the default --stale 0.1 s: each command is held a 0.2 s period, and still counts."""
    run_dir = tmp_path / "run"
    with Up(["--segments", "3", "--duration", "4", "--mode", "realtime", "--rate", "5", "--no-record", "--json"],
            run_dir) as up:
        code = up.wait(timeout=300)
        summary = up.summary()
    assert code in (0, 1), up.stderr[-2000:]
    plant_log = (run_dir / "logs" / "plant.log").read_text()
    assert "holding it still" not in plant_log, plant_log[-2000:]  # no segment was taken for stale
    # 20 ticks of 0.2 s: |E| falls about as (1 - K dt)^20 = 0.04 would; held still it would not fall at all.
    assert summary["final_error"] < 0.2 * summary["initial_error"], summary["final_error"]


def test_a_plant_started_again_runs_with_the_same_agents_and_leader(procs, tmp_path: Path) -> None:
    """Compose keeps agents and leader up between plant runs: a second plant on the same endpoint right
    after the first is a new run for them (round 0 after a pause), not a stale message, and gives the
    same result bit for bit."""
    from bus_config.transport.session import free_port
    from concord.analysis.runlog import read_run
    from concord.analysis.resim import resim_check

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    plant_args = ["--segments", "3", "--listen", endpoint, "--start-timeout", "30", "--wait-recorder"]
    procs.module("plant1", "plant", *plant_args, "--duration", "1.0", "--result", str(tmp_path / "r1.json"))
    for i in (1, 2, 3):
        procs.module(f"seg{i}", "segment_agent", "--index", str(i), "--connect", endpoint)
    procs.module("leader", "tip_leader", "--connect", endpoint)
    mcap = tmp_path / "both.mcap"
    procs.module("recorder", "recorder", "--out", str(mcap), "--connect", endpoint)
    assert procs.procs["plant1"].wait(timeout=120) == 0, procs.logs()
    procs.module("plant2", "plant", *plant_args, "--duration", "0.5", "--result", str(tmp_path / "r2.json"))
    assert procs.procs["plant2"].wait(timeout=120) == 0, procs.logs()
    first, second = (json.loads((tmp_path / f"r{k}.json").read_text()) for k in (1, 2))
    assert second["rejected"] == 0 and second["stale_rounds"] == 0, procs.log("plant2")
    # the same run again, bit for bit (for the half as long)
    assert len(second["tips"]) == 51 and second["tips"] == first["tips"][:51]
    assert second["tips"][-1] != second["tips"][0]  # and the robot moved
    assert "a new run" in procs.log("leader") and "a new run" in procs.log("seg2"), procs.logs()
    # The recorder heard both runs in one file: read as the last one, and re-simulated run by run.
    procs.kill("recorder", signal.SIGINT)
    assert procs.procs["recorder"].wait(timeout=60) == 0, procs.log("recorder")
    run = read_run(mcap)
    assert run.runs_in_file == 2 and run.tips.tolist() == second["tips"]
    check = resim_check(mcap)
    assert check["runs"] == 2 and check["mismatches"] == 0, check
    assert check["commands_checked"] == 3 * (100 + 50), check


def test_a_delay_waits_for_the_hook_of_a_process_that_just_started(tmp_path: Path) -> None:
    """SIGUSR1's default action ends a process: a delay sent to an agent restarted a moment ago killed it.
    The injector now signals only once the process handles SIGUSR1 (and the recorder takes no delay)."""
    from concord.faults.inject import _signal_when_caught, catches

    with pytest.raises(ConfigError, match="recorder publishes nothing"):
        parse_fault("delay:recorder=20ms@1s+1s")
    late_hook = ("import signal, sys, time\n"
                 "time.sleep(0.5)\n"
                 "got = []\n"
                 "signal.signal(signal.SIGUSR1, lambda *a: got.append(1))\n"
                 "print('hooked', flush=True)\n"
                 "deadline = time.monotonic() + 20\n"
                 "while not got and time.monotonic() < deadline:\n"
                 "    time.sleep(0.01)\n"
                 "sys.exit(0 if got else 5)\n")
    proc = subprocess.Popen([sys.executable, "-c", late_hook], stdout=subprocess.PIPE, text=True)
    try:
        assert not catches(proc.pid, signal.SIGUSR1)  # not yet: a signal now would end it
        _signal_when_caught(proc.pid, signal.SIGUSR1, "late", wait=15.0)
        assert proc.wait(timeout=30) == 0  # it lived, and its handler ran
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    never = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        with pytest.raises(RuntimeError, match="did not install its delay hook"):
            _signal_when_caught(never.pid, signal.SIGUSR1, "never", wait=0.5)
        assert never.poll() is None  # and it was not signalled
    finally:
        never.kill()
        never.wait()


def test_a_frozen_plant_changes_nothing_in_lockstep(tmp_path: Path) -> None:
    """The plant is the clock: while it is stopped nobody is late, so on SIGCONT it must not hold agents
    still for a silence that was its own (it did, and the run drifted from the simulation)."""
    flags = ["--segments", "3", "--duration", "3"]
    sim = last_json(run_cli(["sim", *flags, "--json"]).stdout)
    run_dir = tmp_path / "run"
    done = run_cli(["up", *flags, "--json", "--no-record", "--cmd-timeout", "0.5", "--fault", "stop:plant@1s+1.5sw",
                    "--run-dir", str(run_dir)])
    assert done.returncode == (0 if sim["converged"] else 1), done.stderr[-2000:]
    up = last_json(done.stdout)
    assert [f["phase"] for f in up["faults"]] == ["start", "end"]  # it was frozen, and for longer than the timeout
    assert up["stale_rounds"] == 0, (run_dir / "logs" / "plant.log").read_text()[-2000:]
    assert up["final_p_global"] == sim["final_p_global"] and up["final_error"] == sim["final_error"]


def test_realtime_counts_the_ticks_a_frozen_agent_is_held_still(tmp_path: Path) -> None:
    """stale_rounds counted only lockstep rounds; a realtime freeze of 1 s at 50 Hz holds seg2 for tens of ticks."""
    done = run_cli(["up", "--segments", "3", "--mode", "realtime", "--rate", "50", "--duration", "4", "--no-record",
                    "--json", "--fault", "stop:seg2@1s+1sw", "--run-dir", str(tmp_path / "run")])
    assert done.returncode in (0, 1), done.stderr[-2000:]
    up = last_json(done.stdout)
    assert [f["phase"] for f in up["faults"]] == ["start", "end"]
    held = up["stale_rounds"]
    assert 10 <= held <= up["ticks"], (held, up["ticks"])  # about 1 s of 50 Hz ticks, less the stale limit


def test_a_killed_plant_without_a_recording_ends_cut_short(tmp_path: Path) -> None:
    """The plant dies and nothing was recorded: exit 3 and a last line that says the run was cut short
    (ended_early is for a run someone stopped)."""
    done = run_cli(["up", "--segments", "3", "--duration", "60", "--no-record", "--json",
                    "--fault", "kill:plant@1s", "--run-dir", str(tmp_path / "run")])
    assert done.returncode == 3, done.stderr[-2000:]
    assert last_json(done.stdout)["status"] == "cut_short", done.stdout[-500:]
    assert "the plant died" in done.stderr


def test_an_agent_beyond_a_shorter_robot_joins_the_next_longer_run_cleanly(procs, tmp_path: Path) -> None:
    """A walk: agents 1-3 up, a 2-segment plant run of 100 ticks, then a 3-segment one. Agent 3 had heard
    agent 2's whole first run and took its tick 0 of the second for stale: every round of the second run
    waited out the command timeout. Its first round now forgets what it heard before."""
    from bus_config.transport.session import free_port
    from concord.config import make_config
    from concord.sim.vectorised import simulate

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--listen", endpoint, "--start-timeout", "30", "--cmd-timeout", "1.0"]
    procs.module("plant1", "plant", "--segments", "2", "--duration", "1.0", *common,
                 "--result", str(tmp_path / "r1.json"))
    for i in (1, 2, 3):
        procs.module(f"seg{i}", "segment_agent", "--index", str(i), "--connect", endpoint)
    procs.module("leader", "tip_leader", "--connect", endpoint)
    assert procs.procs["plant1"].wait(timeout=120) == 0, procs.logs()
    procs.module("plant2", "plant", "--segments", "3", "--duration", "0.5", *common,
                 "--result", str(tmp_path / "r2.json"))
    assert procs.procs["plant2"].wait(timeout=120) == 0, procs.logs()
    second = json.loads((tmp_path / "r2.json").read_text())
    assert second["stale_rounds"] == 0 and second["rejected"] == 0, procs.log("plant2")[-2000:]
    cfg = make_config(None, {"segments": 3, "duration": 0.5})
    want = simulate(cfg, cfg.waypoints())
    assert np.array_equal(np.array(second["tips"]), want.tips), "the second run is not the in-process one"
