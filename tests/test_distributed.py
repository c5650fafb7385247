"""The distributed runtime: plant, N agents and the leader as real processes over real Zenoh on loopback."""

from __future__ import annotations

import json
import os
import random
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from proc_helpers import Up, last_json, pid_alive, run_cli

pytestmark = pytest.mark.slow

CONTRACT = ("final_error", "final_lengths", "final_p_global")


def _rel_equal(a, b, tol=1e-12) -> bool:
    if isinstance(a, list):
        return len(a) == len(b) and all(_rel_equal(x, y, tol) for x, y in zip(a, b, strict=True))
    return abs(a - b) <= tol * max(abs(a), abs(b), 1e-300)


def test_lockstep_equals_in_process_simulation(tmp_path: Path) -> None:
    flags = ["--segments", "5", "--target", "-2", "2.5", "--duration", "6", "--json"]
    sim = run_cli(["sim", *flags])
    assert sim.returncode in (0, 1), sim.stderr
    with Up([*flags, "--cmd-timeout", "30"], tmp_path / "run") as up:
        code = up.wait(timeout=300)
        assert code in (0, 1), up.stderr
        dist = up.summary()
    ref = last_json(sim.stdout)
    assert dist["ticks"] == ref["ticks"] == 600
    for key in CONTRACT:
        assert _rel_equal(dist[key], ref[key]), key
    assert dist["stale_rounds"] == 0
    assert dist["rejected_messages"] == 0


def test_asu_fifteen_agents_matches_simulation(tmp_path: Path) -> None:
    scenario = "scenarios/paper_asu.toml"
    sim = last_json(run_cli(["sim", scenario, "--json"]).stdout)
    with Up([scenario, "--json", "--cmd-timeout", "30"], tmp_path / "run") as up:
        assert up.wait(timeout=1800) == 0, up.stderr
        dist = up.summary()
    assert dist["segments"] == 15
    assert dist["waypoints_reached"] == dist["waypoints"] == sim["waypoints"]
    assert dist["rmse"] == pytest.approx(sim["rmse"], rel=1e-12)
    assert dist["arrival_ticks"] == sim["arrival_ticks"]


def test_process_count_and_no_orphans(tmp_path: Path) -> None:
    n = 4
    with Up(["--segments", str(n), "--duration", "30", "--json", "--no-record"], tmp_path / "run") as up:
        pids = up.wait_children(n + 2)
        assert set(pids) == {"plant", "leader", *(f"seg{i}" for i in range(1, n + 1))}
        assert all(pid_alive(p) for p in pids.values())
        for name, pid in pids.items():
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            module = {"plant": b"plant", "leader": b"tip_leader"}.get(name, b"segment_agent")
            assert module in cmdline, (name, cmdline)
        assert up.wait(timeout=300) in (0, 1)
    time.sleep(0.2)
    assert not [name for name, pid in pids.items() if pid_alive(pid)]


def test_sigterm_stops_every_child(tmp_path: Path) -> None:
    with Up(["--segments", "3", "--duration", "600", "--json"], tmp_path / "run") as up:
        pids = up.wait_children(5)
        up.wait_log("plant", "start")
        up.proc.send_signal(signal.SIGTERM)
        code = up.wait(timeout=60)
    assert code == 128 + signal.SIGTERM
    assert not [name for name, pid in pids.items() if pid_alive(pid)]
    assert up.summary() == {"status": "ended_early", "exit": code, "run_dir": str(tmp_path / "run")}  # --json


def test_ctrl_c_in_a_terminal_stops_the_plant_before_any_agent(tmp_path: Path) -> None:
    """A terminal's Ctrl-C signals the whole foreground process group. The children were in it: agents
    died while the plant still stepped, which held their segments still and bent the tip away at the end
    of the record. Now each child has its own group; the launcher stops the plant first."""
    from concord.analysis.runlog import read_run

    with Up(["--segments", "5", "--duration", "600", "--json"], tmp_path / "run", own_group=True) as up:
        pids = up.wait_children(7)  # with the recorder
        up.wait_log("plant", "start")
        assert {os.getpgid(p) for p in pids.values()}.isdisjoint({up.proc.pid})
        time.sleep(2.0)
        os.killpg(up.proc.pid, signal.SIGINT)  # what the terminal does on Ctrl-C
        code = up.wait(timeout=120)
    assert code == 128 + signal.SIGINT, up.stderr
    assert not [name for name, pid in pids.items() if pid_alive(pid)]
    run = read_run(tmp_path / "run" / "run.mcap")
    assert len(run.ticks) > 100
    assert not [e for e in run.events if e.kind == "death"]  # the plant never held a segment
    errors = run.errors[np.isfinite(run.errors)]
    assert (np.diff(errors[-20:]) < 0).all(), errors[-20:]  # |E| fell every tick to the last one


def test_no_child_outlives_a_killed_launcher(tmp_path: Path) -> None:
    """SIGKILL of ``concord up`` itself: the kernel sends every child SIGTERM, and each one leaves."""
    with Up(["--segments", "3", "--duration", "600"], tmp_path / "run") as up:
        pids = up.wait_children(6)  # with the recorder
        up.wait_log("plant", "start")
        up.proc.kill()
        up.wait(timeout=60)
        deadline = time.monotonic() + 150  # beyond the recorder's backstop (bus_config.node.proc.StopFlag)
        while time.monotonic() < deadline and any(pid_alive(p) for p in pids.values()):
            time.sleep(0.1)
        assert not [name for name, pid in pids.items() if pid_alive(pid)]
    plant_log = (tmp_path / "run" / "logs" / "plant.log").read_text()
    assert "STATS " in plant_log  # it stopped on the signal and closed, not by the backstop


def test_a_frozen_agent_does_not_outlive_a_killed_launcher(tmp_path: Path) -> None:
    """A stopped (SIGSTOP) agent cannot act on the SIGTERM its launcher's death sends: it stayed, stopped, as
    long as the caller's shell. In a process group of its own it is orphaned when the launcher dies, and the
    kernel then sends it SIGHUP and SIGCONT."""
    with Up(["--segments", "3", "--duration", "600", "--no-record", "--fault", "stop:seg2@0.3s+600sw"],
            tmp_path / "run") as up:
        pids = up.wait_children(5)
        up.wait_log("plant", "start")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and "T" not in Path(f"/proc/{pids['seg2']}/stat").read_text().split()[2]:
            time.sleep(0.05)
        assert Path(f"/proc/{pids['seg2']}/stat").read_text().split()[2] == "T"  # frozen
        up.proc.kill()
        up.wait(timeout=60)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and any(pid_alive(p) for p in pids.values()):
            time.sleep(0.1)
        assert not [name for name, pid in pids.items() if pid_alive(pid)]


def test_agents_subscribe_only_to_local_keys(tmp_path: Path) -> None:
    n = 5
    with Up(["--segments", str(n), "--duration", "1", "--json"], tmp_path / "run") as up:
        up.wait(timeout=300)
    for i in range(1, n + 1):
        stats = _stats(tmp_path / "run" / "logs" / f"seg{i}.log")
        expected = {f"concord/arm/seg/{i}/sense", f"concord/arm/seg/{i + 1}/state"}
        if i > 1:
            expected.add(f"concord/arm/seg/{i - 1}/state")
        if i == n:
            expected.add("concord/arm/leader/term")
        assert set(stats["subscriptions"]) == expected, i
        assert stats["numpy_loaded"] is False, i  # the agent runs on plain floats (its RSS stays small)


def _stats(log: Path) -> dict:
    line = [x for x in log.read_text().splitlines() if x.startswith("STATS ")][-1]
    return json.loads(line[6:])


def test_realtime_converges_and_reports_rate(tmp_path: Path) -> None:
    with Up(["--mode", "realtime", "--rate", "100", "--duration", "15", "--json"], tmp_path / "run") as up:
        assert up.wait(timeout=300) == 0, up.stderr
        s = up.summary()
    assert s["converged"], s["final_error"]
    assert s["mode"] == "realtime"
    assert 80 <= s["achieved_rate_hz"] <= 101
    assert isinstance(s["deadline_misses"], int)
    assert (s["rate_hz"], s["time_scale"], s["stale_s"], s["dt"]) == (100.0, 1.0, 0.1, 0.01)  # what the run used


def test_sigkill_of_an_agent_does_not_hang_the_run(tmp_path: Path) -> None:
    with Up(["--segments", "5", "--duration", "15", "--json"], tmp_path / "run") as up:
        pids = up.wait_children(7)
        up.wait_log("plant", "start")
        time.sleep(1.0)
        os.kill(pids["seg3"], signal.SIGKILL)
        code = up.wait(timeout=300)
        s = up.summary()
    assert code in (0, 1)
    assert s["status"] == "ok" and s["ticks"] == 1500
    plant_log = (tmp_path / "run" / "logs" / "plant.log").read_text()
    assert "segment 3 died" in plant_log
    # no injected fault killed it: the launcher says so on stderr, and only of seg3
    warnings = [ln for ln in up.stderr.splitlines() if ln.startswith("concord: warning:")]
    assert warnings == [f"concord: warning: seg3 exited with code -9 (not by an injected fault); "
                        f"see {tmp_path / 'run'}/logs/seg3.log"], up.stderr
    assert s["converged"], s["final_error"]


def test_garbage_on_every_key_is_counted_and_dropped(tmp_path: Path) -> None:
    from bus_config.transport.session import open_session

    n = 4
    run_dir = tmp_path / "run"
    with Up(["--segments", str(n), "--duration", "20", "--json"], run_dir) as up:
        pids = up.wait_children(n + 2)
        up.wait_log("plant", "start")
        bus = json.loads((run_dir / "bus.json").read_text())
        keys = [f"concord/arm/seg/{i}/{k}" for i in range(1, n + 1) for k in ("sense", "state", "cmd")]
        keys += [f"concord/arm/{k}" for k in ("leader/term", "tip", "target", "event", "control")]
        session = open_session("peer", listen=[], connect=[bus["endpoint"]])
        try:
            time.sleep(0.5)
            rng = random.Random(7)
            pubs = [session.declare_publisher(k) for k in keys]
            for _ in range(1000):
                for pub in pubs:
                    pub.put(bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 120))))
            time.sleep(0.5)
            assert all(pid_alive(p) for p in pids.values()), "a process died of garbage"
        finally:
            session.close()
        code = up.wait(timeout=300)
        s = up.summary()
    assert code == 0 and s["converged"], s["final_error"]
    rejected = s["rejected_by_process"]
    assert rejected["plant"] >= 0.99 * 1000 * n  # every cmd key
    assert rejected["leader"] >= 0.99 * 1000 * 2  # tip and target
    for i in range(1, n + 1):
        assert rejected[f"seg{i}"] >= 0.99 * 1000 * 2, i  # own sense and at least one neighbour state


def test_bad_up_flags_exit_2_with_one_line() -> None:
    for flags in (["--segments", "0"], ["--mode", "warp"], ["--rate", "-5"], ["--segments", "500"]):
        r = run_cli(["up", *flags])
        assert r.returncode == 2, flags
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def test_two_runs_started_at_once_on_one_run_dir_do_not_share_it(tmp_path: Path) -> None:
    """Both passed the 'holds an earlier run' check and then wrote into one directory. The PID file is now
    created exclusively: one run takes the directory, the other is refused (exit 2, one line)."""
    from concord.launch.launcher import claim_run_dir

    assert claim_run_dir(tmp_path) and not claim_run_dir(tmp_path)
    run_dir = tmp_path / "shared"
    ups = [Up(["--segments", "2", "--duration", "0.2", "--no-record"], run_dir) for _ in range(2)]
    try:
        codes = sorted(up.wait(timeout=180) for up in ups)
    finally:
        for up in ups:
            up.__exit__(None, None, None)
    assert codes[0] in (0, 1) and codes[1] == 2, codes
    refused = next(up for up in ups if up.proc.returncode == 2)
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 1 and "--run-dir" in lines[0] and "Traceback" not in refused.stderr, refused.stderr


def test_a_router_that_dies_mid_run_cuts_the_run_short(tmp_path: Path) -> None:
    """Every process talks through the router: when it dies the run is over (exit 3, cut_short). The plant
    used to run out its ticks alone and report ok, and the summary could even say converged."""
    run_dir = tmp_path / "run"
    with Up(["--topology", "router", "--segments", "3", "--duration", "600", "--no-record", "--json"], run_dir) as up:
        pids = up.wait_children(6)  # the router, the plant, three agents and the leader
        up.wait_log("plant", "start")
        os.kill(pids["router"], signal.SIGKILL)
        code = up.wait(timeout=120)
    assert code == 3, up.stderr[-2000:]
    summary = up.summary()
    assert summary["status"] == "cut_short" and summary["router_died"] and summary["ticks"] < 60_000
    assert "the router died" in up.stderr
    assert not [name for name, pid in pids.items() if pid_alive(pid)]


def test_a_second_stop_signal_kills_what_is_still_closing(tmp_path: Path) -> None:
    """The first signal ends the run in order, with each child's grace; a second one does not wait it out."""
    import subprocess
    import sys

    from concord.config import RunConfig
    from concord.launch.launcher import Child, Launch, Launcher

    launcher = Launcher(RunConfig(), np.zeros((1, 3)), Launch(run_dir=tmp_path / "run"))
    stubborn = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); " \
               "time.sleep(120)"

    def start(name: str) -> Child:
        popen = subprocess.Popen([sys.executable, "-c", stubborn], stdout=subprocess.PIPE, text=True)
        assert popen.stdout is not None and popen.stdout.readline() == "up\n"  # its SIGTERM is ignored now
        return Child(name, [], popen, tmp_path / f"{name}.log")

    first, second = start("a"), start("b")
    try:
        launcher._on_signal(signal.SIGINT, None)
        assert launcher.interrupted == signal.SIGINT and not launcher.hurry
        t0 = time.monotonic()
        launcher._stop({"a": first}, grace=0.5)  # the first signal: its grace, then SIGKILL
        assert 0.4 < time.monotonic() - t0 < 30 and first.killed_after_grace and first.popen.returncode == -9
        launcher._on_signal(signal.SIGINT, None)  # a second Ctrl-C
        assert launcher.hurry
        t0 = time.monotonic()
        launcher._stop({"b": second}, grace=60.0)
        assert time.monotonic() - t0 < 30 and second.killed_after_grace
    finally:
        for c in (first, second):
            c.popen.kill()
            c.popen.wait()


def test_a_run_that_cannot_happen_ends_json_with_a_failed_line(tmp_path: Path) -> None:
    """No agent can start within 1 ms: the plant runs no tick. One line on stderr, exit 3, and under --json a
    last stdout line that says so (stdout was empty; the summary used to crash on the empty result)."""
    from concord.launch.launcher import _error_line

    with Up(["--segments", "3", "--start-timeout", "0.001", "--json", "--no-record"], tmp_path / "run") as up:
        code = up.wait(timeout=120)
    assert code == 3, up.stderr
    assert up.summary() == {"status": "failed", "exit": 3, "run_dir": str(tmp_path / "run")}
    lines = up.stderr.strip().splitlines()
    assert len(lines) == 1 and "no segment agent joined within --start-timeout 0.001 s" in lines[0], up.stderr
    log = tmp_path / "r.log"
    log.write_text("recorder: INFO x\nrecorder: error: /a/b.mcap: another process is writing it\n")
    assert _error_line(log, "recorder: error: ") == "/a/b.mcap: another process is writing it"
    assert _error_line(tmp_path / "missing.log", "recorder: error: ") is None
