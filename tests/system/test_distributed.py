"""The distributed runtime: plant, N agents and the leader as real processes over real zenoh on loopback.

Every bound on time here holds on a loaded machine: a run waits for ticks on the bus, not for seconds; rates are
checked against what the plant's clock implies (it never runs ahead of its period), not against a figure.
"""

from __future__ import annotations

import json
import os
import random
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from proc_helpers import TipWatch, Up, endpoint_of, last_json, pid_alive, require_root, run_cli

from bus_config import defaults as D
from bus_config.wire import codec
from bus_config.wire.keys import Keys

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]

CONTRACT = ("final_error", "final_lengths", "final_p_global", "final_tip", "initial_error")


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
        assert dist[key] == ref[key], key  # bit for bit
    assert dist["stale_rounds"] == 0
    assert dist["rejected_messages"] == 0


def established_links(pid: int) -> tuple[int, int]:
    """How many of process ``pid``'s sockets are established TCP connections, and how many unix sockets."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    tcp = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            tcp |= {row.split()[9] for row in f.readlines()[1:] if row.split()[3] == "01"}  # 01: ESTABLISHED
    with open("/proc/net/unix") as f:
        unix = {row.split()[6] for row in f.readlines()[1:] if len(row.split()) > 6}
    return len(inodes & tcp), len(inodes & unix)


@pytest.mark.parametrize("link", D.LINKS)
def test_a_run_on_either_link_equals_the_simulation_and_uses_that_link_alone(tmp_path: Path, link: str) -> None:
    """``--link unix``: every process listens on a socket of its own, so the whole mesh (the recorder's and the
    launcher's links too) runs without one TCP connection, and its socket directory is gone after the run;
    ``--link tcp``: every link is TCP.  Either run is the simulation's bit for bit."""
    flags = ["--segments", "5", "--target", "-2", "2.5", "--duration", "30", "--json"]
    ref = last_json(run_cli(["sim", *flags]).stdout)
    run_dir = tmp_path / "run"
    with Up([*flags, "--link", link, "--cmd-timeout", "30"], run_dir) as up:
        pids = up.wait_children(8)
        up.wait_log("plant", "start:")
        links = {name: established_links(pid) for name, pid in pids.items() if pid_alive(pid)}
        endpoint = endpoint_of(run_dir)
        assert up.wait(timeout=600) in (0, 1), up.stderr[-2000:]
        dist = up.summary()
    assert len(links) == 8, links
    if link == "unix":
        assert endpoint.startswith("unixsock-stream//tmp/concord-") and endpoint.endswith("/plant.sock")
        assert all(tcp == 0 and unix >= 7 for tcp, unix in links.values()), links  # 7 peers each
        assert not Path(endpoint.removeprefix("unixsock-stream/")).parent.exists()
    else:
        assert endpoint.startswith("tcp/127.0.0.1:")
        assert all(tcp >= 7 for tcp, _unix in links.values()), links
    assert dist["link"] == link and dist["ticks"] == ref["ticks"] == 3000
    for key in CONTRACT:
        assert dist[key] == ref[key], key  # bit for bit
    assert dist["stale_rounds"] == 0 and dist["rejected_messages"] == 0


def test_asu_fifteen_agents_match_the_simulation(tmp_path: Path) -> None:
    """The paper's 15-segment ASU scenario, its first 100 s (the first waypoints; the whole 920 s is
    ``concord up scenarios/paper_asu.toml``): the same arrivals, RMSE and final state, bit for bit."""
    flags = [str(ROOT / "scenarios" / "paper_asu.toml"), "--duration", "100", "--json"]
    sim = last_json(run_cli(["sim", *flags]).stdout)
    with Up([*flags, "--cmd-timeout", "30", "--no-record"], tmp_path / "run") as up:
        assert up.wait(timeout=900) in (0, 1), up.stderr[-3000:]
        dist = up.summary()
    assert dist["segments"] == 15 and dist["ticks"] == sim["ticks"] == 2000
    assert dist["waypoints_reached"] == sim["waypoints_reached"] > 1
    assert dist["arrival_ticks"] == sim["arrival_ticks"]
    assert dist["rmse"] == sim["rmse"]
    for key in CONTRACT:
        assert dist[key] == sim[key], key
    assert dist["stale_rounds"] == 0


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
    # the launcher has reaped every child before it exits: none is left, not even as a zombie
    assert not [name for name, pid in pids.items() if pid_alive(pid)]


def test_sigterm_stops_every_child(tmp_path: Path) -> None:
    with Up(["--segments", "3", "--duration", "600", "--json"], tmp_path / "run") as up:
        pids = up.wait_children(5)
        up.wait_log("plant", "start")
        up.proc.send_signal(signal.SIGTERM)
        code = up.wait(timeout=60)
    assert code == 128 + signal.SIGTERM
    assert not [name for name, pid in pids.items() if pid_alive(pid)]
    summary = up.summary()  # --json: how it ended, and where it had got if its progress view heard a tick
    reached = summary.pop("reached", None)
    assert summary == {"status": "ended_early", "exit": code, "run_dir": str(tmp_path / "run")}
    if reached is not None:
        assert reached["tick"] >= 0 and reached["sim_time"] == pytest.approx(reached["tick"] * 0.01)
        assert f"the run ended early (exit {code}), at tick {reached['tick']} " in up.stderr, up.stderr


def test_ctrl_c_in_a_terminal_stops_the_plant_before_any_agent(tmp_path: Path) -> None:
    """A terminal's Ctrl-C signals the whole foreground process group. The children were in it: agents
    died while the plant still stepped, which held their segments still and bent the tip away at the end
    of the record. Now each child has its own group; the launcher stops the plant first."""
    from concord.analysis.runlog import read_run

    run_dir = tmp_path / "run"
    with Up(["--segments", "5", "--duration", "600", "--json"], run_dir, own_group=True) as up:
        pids = up.wait_children(7)  # with the recorder
        assert {os.getpgid(p) for p in pids.values()}.isdisjoint({up.proc.pid})
        with TipWatch(endpoint_of(run_dir)) as watch:
            watch.wait_tick(300)  # well into the run (not a wall time: a loaded machine runs slowly)
        os.killpg(up.proc.pid, signal.SIGINT)  # what the terminal does on Ctrl-C
        code = up.wait(timeout=120)
    assert code == 128 + signal.SIGINT, up.stderr
    assert not [name for name, pid in pids.items() if pid_alive(pid)]
    # the run's recording is there to read: the next steps name it, and the last line says how the run ended
    lines = up.stdout.strip().splitlines()
    steps = [ln for ln in lines if ln.startswith("next: ")]
    named = [re.search(r" (report|replay|resim) (\S+)", ln) for ln in steps]
    assert [m.groups() if m else None for m in named] == [("report", str(run_dir)), ("replay", str(run_dir)),
                                                          ("resim", str(run_dir))], up.stdout
    end = json.loads(lines[-1])
    assert end["status"] == "ended_early"
    run = read_run(run_dir / "run.mcap")
    assert len(run.ticks) > 300
    # where it had got: past the tick the watch saw, no later than the recording's last, with the leader's |E|
    reached = end["reached"]
    assert 300 <= reached["tick"] <= len(run.ticks) + 1 and reached["waypoint"] == 1, reached
    assert 0 < reached["error"] <= float(np.nanmax(run.errors)), reached
    assert f"the run ended early (exit {code}), at tick {reached['tick']} " in up.stderr, up.stderr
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
        stat = Path(f"/proc/{pids['seg2']}/stat")
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and stat.read_text().rsplit(")", 1)[1].split()[0] != "T":
            time.sleep(0.05)
        assert stat.read_text().rsplit(")", 1)[1].split()[0] == "T"  # frozen
        up.proc.kill()
        up.wait(timeout=60)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and any(pid_alive(p) for p in pids.values()):
            time.sleep(0.1)
        assert not [name for name, pid in pids.items() if pid_alive(pid)]


def _stats(log: Path) -> dict:
    line = [x for x in log.read_text().splitlines() if x.startswith("STATS ")][-1]
    return json.loads(line[6:])


def test_agents_subscribe_only_to_local_keys(tmp_path: Path) -> None:
    n = 5
    with Up(["--segments", str(n), "--duration", "1", "--json"], tmp_path / "run") as up:
        up.wait(timeout=300)
    for i in range(1, n + 1):
        stats = _stats(tmp_path / "run" / "logs" / f"seg{i}.log")
        expected = {f"concord/arm/seg/{i}/sense"}
        if i > 1:
            expected.add(f"concord/arm/seg/{i - 1}/state")
        if i < n:
            expected.add(f"concord/arm/seg/{i + 1}/state")
        else:  # the end segment has no successor to hear, and takes the leader's term
            expected.add("concord/arm/leader/term")
        assert set(stats["subscriptions"]) == expected, i
        assert stats["numpy_loaded"] is False, i  # the agent runs on plain floats (its RSS stays small)


def test_realtime_converges_and_reports_the_rate_its_clock_allows(tmp_path: Path) -> None:
    """The plant steps when its period is due, never before: the achieved rate is at most the requested one;
    with no deadline miss every tick came within half a period of its time, so the run took its ticks' periods
    and half a period at most."""
    with Up(["--mode", "realtime", "--rate", "100", "--duration", "15", "--json"], tmp_path / "run") as up:
        assert up.wait(timeout=300) == 0, up.stderr
        s = up.summary()
    assert s["converged"], s["final_error"]
    assert s["mode"] == "realtime" and s["ticks"] == 1500
    assert (s["rate_hz"], s["time_scale"], s["stale_s"], s["dt"]) == (100.0, 1.0, 0.1, 0.01)  # what the run used
    assert 0 < s["achieved_rate_hz"] <= s["rate_hz"]
    if s["deadline_misses"] == 0:
        assert s["achieved_rate_hz"] >= s["rate_hz"] * s["ticks"] / (s["ticks"] + 0.5), s["achieved_rate_hz"]
    # the worst miss is more than half a period late; the plant's process says how many fell in its collector's
    assert (s["worst_miss_ms"] is None) == (s["deadline_misses"] == 0)
    assert s["worst_miss_ms"] is None or s["worst_miss_ms"] > 0.5 * 1e3 / s["rate_hz"]
    causes = [s["misses_in_gc"], s["misses_in_wake"], s["misses_in_work"]]
    assert min(causes) >= 0 and sum(causes) == s["misses_noted"] == min(s["deadline_misses"], D.LATE_NOTED)


STOP_S = 0.4  # s of wall time the realtime plant is stopped for


def test_a_realtime_plant_stopped_for_stop_s_counts_its_misses(tmp_path: Path) -> None:
    """100 Hz with the plant stopped (SIGSTOP) for STOP_S of wall time at sim 1 s: the tick due while it was
    stopped begins at least STOP_S - 10 ms late (a whole stop less the 10-ms period it may have fallen into), more
    than half a period, so it is a deadline miss; a machine's load can only make it later, which is why the stop
    must be long beside the machine's own stalls (50 ms was not: a run with the stop a no-op missed by 22 ms).
    Each miss is told apart by its cause, and the causes add up."""
    with Up(["--mode", "realtime", "--rate", "100", "--segments", "5", "--duration", "3", "--json", "--no-record",
             "--fault", f"stop:plant@1s+{STOP_S}sw"], tmp_path / "run") as up:
        assert up.wait(timeout=300) in (0, 1), up.stderr[-2000:]
        s = up.summary()
    assert s["ticks"] == 300 and s["status"] == "ok"
    # the stop happened, to the plant, for its wall time (without this a loaded machine's own misses pass the rest)
    assert [(f["phase"], f["pid"]) for f in s["faults"]] == [("start", s["processes"]["plant"]),
                                                              ("end", s["processes"]["plant"])], s["faults"]
    assert s["faults"][1]["wall"] - s["faults"][0]["wall"] >= STOP_S and not s["faults_not_fired"]
    assert s["deadline_misses"] >= 1
    # a whole stop less the period it may have fallen into: ten times what this loaded 2-core VM's own stalls gave a
    # 3 s run with the stop a no-op (a 22 ms worst miss), so the figure is the stop's, not the machine's
    assert s["worst_miss_ms"] >= (STOP_S - 0.01) * 1e3 - 1e-6
    causes = [s["misses_in_gc"], s["misses_in_wake"], s["misses_in_work"]]
    assert min(causes) >= 0 and sum(causes) == s["misses_noted"] == min(s["deadline_misses"], D.LATE_NOTED)


def test_sigkill_of_an_agent_does_not_hang_the_run(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    with Up(["--segments", "5", "--duration", "15", "--json", "--no-record"], run_dir) as up:
        pids = up.wait_children(7)
        with TipWatch(endpoint_of(run_dir)) as watch:
            watch.wait_tick(100)
        os.kill(pids["seg3"], signal.SIGKILL)
        code = up.wait(timeout=300)
        s = up.summary()
    assert code in (0, 1)
    assert s["status"] == "ok" and s["ticks"] == 1500
    plant_log = (run_dir / "logs" / "plant.log").read_text()
    assert "segment 3 died" in plant_log
    # no injected fault killed it: the launcher says so on stderr, and only of seg3
    warnings = [ln for ln in up.stderr.splitlines() if ln.startswith("concord: warning:")]
    assert warnings == [f"concord: warning: seg3 ended (exit 137), not by an injected fault; "
                        f"see {run_dir}/logs/seg3.log"], up.stderr
    assert s["converged"], s["final_error"]


def test_garbage_on_every_key_is_counted_and_dropped(tmp_path: Path) -> None:
    """1000 random payloads on every key of the robot, each publisher matched first (reliable, blocking: every
    one is delivered).  Each payload the codec cannot decode is one its receiver rejects, or, on a key whose
    newest inputs alone matter (sense, term, tip, cmd: docs/design.md, "Cores"), one it dropped unread as
    superseded while it was busy; the rest (a garbage tick of a valid message) it may reject too."""
    from bus_config.transport.bus import Bus

    n, per_key = 4, 1000
    k = Keys("arm")
    run_dir = tmp_path / "run"
    rng = random.Random(7)
    kinds = {k.sense(i): "sense" for i in range(1, n + 1)} | {k.state(i): "state" for i in range(1, n + 1)} | \
        {k.cmd(i): "cmd" for i in range(1, n + 1)} | {k.term(): "term", k.tip(): "tip", k.target(): "target"}
    garbage = {key: [bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 120))) for _ in range(per_key)]
               for key in kinds}

    def undecodable(key: str) -> int:
        bad = 0
        for payload in garbage[key]:
            try:
                codec.decode(kinds[key], payload)
            except codec.BadMessage:
                bad += 1
        return bad

    with Up(["--segments", str(n), "--duration", "20", "--json", "--no-record"], run_dir) as up:
        pids = up.wait_children(n + 2)
        up.wait_log("plant", "start")
        bus = Bus.open("peer", listen=[], connect=[endpoint_of(run_dir)], robot="arm", name="garbage")
        try:
            pubs = {key: bus.publisher(key) for key in garbage}
            assert all(pub.wait_matching(30.0) for pub in pubs.values()), [key for key, p in pubs.items()
                                                                          if not p.matching]
            for round_ in range(per_key):
                for key, pub in pubs.items():
                    pub(garbage[key][round_])
            assert all(pid_alive(p) for p in pids.values()), "a process died of garbage"
        finally:
            bus.close()
        code = up.wait(timeout=300)
        s = up.summary()
    assert code == 0 and s["converged"], s["final_error"]
    rejected, superseded = s["rejected_by_process"], s["superseded_by_process"]
    assert set(superseded) == set(rejected) - {"recorder"}  # every node says how many it dropped unread
    # only the plant hears cmd, the leader tip and target (target keeps every message), agent i its sense
    assert rejected["plant"] + superseded["plant"] >= sum(undecodable(k.cmd(i)) for i in range(1, n + 1))
    assert rejected["leader"] + superseded["leader"] >= undecodable(k.tip()) + undecodable(k.target())
    assert rejected["leader"] >= undecodable(k.target())
    for i in range(1, n + 1):
        assert rejected[f"seg{i}"] + superseded[f"seg{i}"] >= undecodable(k.sense(i)), i
    # every state key is heard by at least one neighbour (the matched one), the term by the end agent
    assert sum(rejected[f"seg{i}"] + superseded[f"seg{i}"] for i in range(1, n + 1)) >= sum(
        undecodable(k.sense(i)) + undecodable(k.state(i)) for i in range(1, n + 1)) + undecodable(k.term())
    assert sum(rejected[f"seg{i}"] for i in range(1, n + 1)) >= sum(undecodable(k.state(i)) for i in range(1, n + 1))
    assert min(undecodable(key) for key in garbage) > 0.9 * per_key  # the garbage is garbage


def test_two_runs_started_at_once_on_one_run_dir_do_not_share_it(tmp_path: Path) -> None:
    """Both passed the 'holds an earlier run' check and then wrote into one directory. The PID file is now
    created exclusively: one run takes the directory, the other is refused (exit 2, one line)."""
    from concord.launch.run_dir import claim_run_dir

    assert claim_run_dir(tmp_path) and not claim_run_dir(tmp_path)
    run_dir = tmp_path / "shared"
    ups: list[Up] = []
    try:
        for _ in range(2):
            ups.append(Up(["--segments", "2", "--duration", "0.2", "--no-record"], run_dir))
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


def test_a_router_topology_run_above_the_peer_limit_equals_the_simulation(tmp_path: Path) -> None:
    """61 segments: concord up takes the router topology (a peer mesh of 64 processes stalls), and a short
    lockstep run through it equals the in-process simulation bit for bit."""
    flags = ["--segments", "61", "--duration", "0.05", "--json"]
    sim = last_json(run_cli(["sim", *flags]).stdout)
    with Up([*flags, "--no-record", "--cmd-timeout", "60", "--start-timeout", "600"], tmp_path / "run") as up:
        assert up.wait(timeout=900) in (0, 1), up.stderr[-3000:]
        dist = up.summary()
    assert "61 segments: the router topology" in up.stderr
    assert dist["topology"] == "router" and "router" in dist["processes"] and len(dist["processes"]) == 61 + 3
    assert dist["ticks"] == sim["ticks"] == 5 and dist["stale_rounds"] == 0 and not dist.get("start_missing")
    for key in CONTRACT:
        assert dist[key] == sim[key], key


def test_a_second_stop_signal_kills_what_is_still_closing(tmp_path: Path) -> None:
    """The first signal ends the run in order, with each child's grace; a second one does not wait it out."""
    from concord.config import RunConfig
    from concord.launch.launcher import Child, Launch, Launcher

    launcher = Launcher(RunConfig(), np.zeros((1, 3)), Launch(run_dir=tmp_path / "run"))
    stubborn = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); " \
               "time.sleep(120)"

    started: list[subprocess.Popen] = []  # killed by PID at the end, whatever fails first

    def start(name: str) -> Child:
        popen = subprocess.Popen([sys.executable, "-c", stubborn], stdout=subprocess.PIPE, text=True)
        started.append(popen)
        assert popen.stdout is not None
        ready, _, _ = select.select([popen.stdout], [], [], 60.0)  # a backstop: a child that never says "up"
        assert ready and popen.stdout.readline() == "up\n"  # its SIGTERM is ignored now
        return Child(name, [], popen, tmp_path / f"{name}.log")

    try:
        first, second = start("a"), start("b")
        launcher._on_signal(signal.SIGINT, None)
        assert launcher.interrupted == signal.SIGINT and not launcher.hurry
        t0 = time.monotonic()
        launcher._stop({"a": first}, grace=0.5)  # the first signal: its grace, then SIGKILL
        assert time.monotonic() - t0 >= 0.5 and first.killed_after_grace and first.popen.returncode == -9
        launcher._on_signal(signal.SIGINT, None)  # a second Ctrl-C
        assert launcher.hurry
        t0 = time.monotonic()
        launcher._stop({"b": second}, grace=600.0)
        assert time.monotonic() - t0 < 300 and second.killed_after_grace  # not its 600 s grace
    finally:
        for popen in started:
            popen.kill()
            popen.wait()


def test_a_run_that_cannot_happen_ends_json_with_a_failed_line(tmp_path: Path) -> None:
    """No agent can start within 1 ms: the plant runs no tick. One line on stderr, exit 3, and under --json a
    last stdout line that says so (stdout was empty; the summary used to crash on the empty result)."""
    from concord.launch.launcher import _error_line

    # a target three segments reach (the default one, 3.8 cm away, is beyond them: a note of its own)
    with Up(["--segments", "3", "--target", "-1", "2", "--start-timeout", "0.001", "--json", "--no-record"],
            tmp_path / "run") as up:
        code = up.wait(timeout=120)
    assert code == 3, up.stderr
    assert up.summary() == {"status": "failed", "exit": 3, "run_dir": str(tmp_path / "run")}
    lines = up.stderr.strip().splitlines()
    assert len(lines) == 1 and "no segment agent joined within --start-timeout 0.001 s" in lines[0], up.stderr
    log = tmp_path / "r.log"
    log.write_text("recorder: INFO x\nrecorder: error: /a/b.mcap: another process is writing it\n")
    assert _error_line(log, "recorder: error: ") == "/a/b.mcap: another process is writing it"
    assert _error_line(tmp_path / "missing.log", "recorder: error: ") is None


def _policy(tid: int) -> tuple[int, int] | None:
    """A thread's scheduling policy and priority, read from outside its process (None: it ended)."""
    try:
        return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority
    except ProcessLookupError:
        return None


def _threads(pid: int) -> list[int]:
    return [int(t) for t in os.listdir(f"/proc/{pid}/task")]


def test_rt_priority_puts_every_plant_thread_and_no_other_process_on_sched_fifo(tmp_path: Path) -> None:
    """--rt-priority 7: each thread of the plant, zenoh's started after the flag took effect included, runs on
    SCHED_FIFO at 7, seen from outside the process while the run goes; the agents and the leader keep the OS's
    scheduling; the plant's own count at its end agrees, and the run converges as any realtime run."""
    require_root("SCHED_FIFO needs root (or CAP_SYS_NICE)")
    run_dir = tmp_path / "run"
    with Up(["--mode", "realtime", "--rate", "100", "--duration", "12", "--rt-priority", "7", "--json",
             "--no-record"], run_dir) as up:
        pids = up.wait_children(7)
        up.wait_log("plant", "start: ")
        plant = [_policy(t) for t in _threads(pids["plant"])]
        others = [_policy(t) for name, pid in pids.items() if name != "plant" for t in _threads(pid)]
        assert up.wait(timeout=300) == 0, up.stderr[-2000:]
        s = up.summary()
    plant = [p for p in plant if p is not None]
    assert len(plant) >= 2 and set(plant) == {(os.SCHED_FIFO, 7)}, plant
    assert others and all(p is None or p[0] == os.SCHED_OTHER for p in others), others
    assert s["rt_priority"] == 7 and s["plant_fifo_threads"][0] == s["plant_fifo_threads"][1] >= 2, s
    assert s["converged"], s["final_error"]
    assert "the plant on SCHED_FIFO at priority 7" in up.stdout
