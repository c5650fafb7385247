"""The benchmarks' own machinery as real processes (figures are not asserted: speed and latency are what
``concord bench`` reports, docs/bench_loop.md and docs/bench_sim.md).

The bare loop of ``concord bench loop`` is a real run of its processes that ends cleanly, and
``concord bench sim --quick`` produces every figure it promises.  Their bad arguments:
tests/unit/concord/test_cli_input.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from proc_helpers import require_root

import concord.bench.bare as bench_bare
import concord.launch.launcher as launcher_module
from concord.bench.ab import concord_loop
from concord.bench.threads import ThreadSampler, snapshot
from concord.bench.variants import VARIANTS

pytestmark = pytest.mark.slow
#: every way of moving messages that concord adopts or the A/B bench compares, except the lowlatency transport's:
#: with direct callbacks it deadlocks (a put written from zenoh's receive thread), and with the others a run
#: now and then never completes tick 0 (an agent's links never come up); the A/B bench reports such a trial
#: as failed (docs/bench_loop.md)
WORKING = [name for name in VARIANTS if not VARIANTS[name].lowlatency]


@pytest.fixture
def started(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[tuple[subprocess.Popen, dict]]]:
    """Every process a benchmark starts (the bare loop's, a wake run's), with its environment (None: this
    process's); any still running at the end is killed and reaped, by its PID."""
    procs: list[tuple[subprocess.Popen, dict]] = []
    real_popen = subprocess.Popen

    def recording_popen(*args, **kwargs):
        proc = real_popen(*args, **kwargs)
        procs.append((proc, kwargs.get("env")))
        return proc

    monkeypatch.setattr(bench_bare.subprocess, "Popen", recording_popen)
    yield procs
    for proc, _env in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("name", WORKING)
def test_bare_loop_runs_every_tick_and_every_process_leaves(monkeypatch: pytest.MonkeyPatch, name: str,
                                                            started: list[tuple[subprocess.Popen, dict]]) -> None:
    monkeypatch.setenv("ZENOH_RUNTIME", "(app: (worker_threads: 2))")  # the caller's value never leaks in
    monkeypatch.setenv("CONCORD_SUBSCRIBE", "callback")
    variant = VARIANTS[name]
    result = bench_bare.bare_loop(3, 80, timeout=600.0, variant=variant)
    envs = [env for _proc, env in started]
    switches = ("ZENOH_RUNTIME", "CONCORD_SUBSCRIBE", "CONCORD_LOWLATENCY", "CONCORD_QOS", "CONCORD_PLANT_WAIT")
    assert [{k: env[k] for k in switches if k in env} for env in envs] == [variant.env({})] * 5
    assert result["segments"] == 3 and result["ticks"] == 80
    assert result["seconds"] > 0 and result["ticks_per_s"] == pytest.approx(80 / result["seconds"], rel=1e-12)
    assert len(started) == 3 + 2  # plant, 3 agents, leader
    # Every process ended on its own (the agents and the leader on the plant's quit message), exit 0.
    assert [proc.returncode for proc, _env in started] == [0] * 5
    # the link: unix sockets, the plant's and one more for each other process (its own), removed after
    sockets = [arg for proc, _env in started for arg in proc.args if str(arg).startswith("unixsock-stream/")]
    assert len(sockets) == (5 + 4 if variant.link == "unix" else 0) and len(set(sockets)) == (5 if sockets else 0)
    assert not any(Path(s.removeprefix("unixsock-stream/")).parent.exists() for s in sockets)


@pytest.mark.parametrize("link", ["tcp", "unix"])
def test_the_bus_floor_runs_on_either_link_and_leaves_nothing(link: str,
                                                             started: list[tuple[subprocess.Popen, dict]]) -> None:
    from concord.bench.bus import bus_floor

    result = bus_floor(300, VARIANTS[link])
    assert result["variant"] == link and result["round_trips"] == 300
    assert result["rtt_us"] > 0 and result["cpu_per_message_us"] == pytest.approx(result["cpu_per_round_trip_us"] / 2)
    endpoints = [arg for proc, _env in started for arg in proc.args if str(arg).startswith(("tcp/", "unixsock"))]
    assert len(endpoints) == 2 and endpoints[0] == endpoints[1]  # pong listens where ping connects
    assert endpoints[0].startswith("unixsock-stream//tmp/concord-" if link == "unix" else "tcp/127.0.0.1:")
    assert [proc.returncode for proc, _env in started] == [0, 0]
    assert not Path(endpoints[0].removeprefix("unixsock-stream/")).parent.exists() or link == "tcp"


def test_a_bare_plant_whose_port_is_taken_is_started_again_on_another(
        monkeypatch: pytest.MonkeyPatch, started: list[tuple[subprocess.Popen, dict]]) -> None:
    """Any process may take a free port between the check and the plant's bind: the plant then says so (its own
    exit code) and the set starts again on a new port, its first processes reaped."""
    import socket

    from bus_config.transport import session

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        ports = iter([held.getsockname()[1], session.free_port()])
        monkeypatch.setattr(session, "free_port", lambda host="127.0.0.1": next(ports))
        result = bench_bare.bare_loop(2, 30, timeout=300.0, variant=VARIANTS["tcp"])  # a port to take
    assert result["ticks"] == 30
    plants = [proc for proc, _env in started if "plant" in proc.args]
    assert [proc.returncode for proc in plants] == [bench_bare.EXIT_NO_BUS, 0]
    assert len(started) == 2 * (2 + 2) and all(proc.poll() is not None for proc, _env in started)


def _once_every_role_runs(stop: threading.Event) -> Callable[[float], bool]:
    """A :class:`ThreadSampler` wait whose first wait lasts until this process's children run every role's
    zenoh threads (the run's processes are up, however long the machine takes to start them); then each
    lasts its seconds.  Like the sampler's own, it returns True once ``stop`` is set."""
    first = [True]

    def wait(seconds: float) -> bool:
        if not first[0]:
            return stop.wait(seconds)
        first[0] = False
        while not stop.wait(0.05):
            roles = {role for role, kind, *_counts in snapshot(os.getpid()).values() if kind == "zenoh"}
            if {"plant", "agent", "leader"} <= roles:
                return False
        return True

    return wait


@pytest.mark.parametrize("rt_priority", [0, 6])
def test_the_bare_loop_in_realtime_runs_every_period_and_every_process_leaves(
        rt_priority: int, started: list[tuple[subprocess.Popen, dict]]) -> None:
    """The realtime bare loop: every period's tick published, every agent's answers counted, the set's CPU taken
    from the reaped children (at most the machine's cores over the wall time), the plant on SCHED_FIFO if asked."""
    if rt_priority:
        require_root("SCHED_FIFO needs root (or CAP_SYS_NICE)")
    stop = threading.Event()
    sampler = ThreadSampler(0.0, 1.0, wait=_once_every_role_runs(stop)).start()  # --threads, over a second of it
    result = bench_bare.bare_realtime(3, 50.0, 3.0, rt_priority)
    stop.set()
    shares, wakes = sampler.result(), sampler.wakes()
    assert len(started) == 3 + 2 and [proc.returncode for proc, _env in started] == [0] * 5
    assert (result["loop"], result["status"], result["ticks"]) == ("bare", "ok", 150)
    assert result["achieved_rate_hz"] == pytest.approx(150 / result["seconds"], rel=1e-12)
    # every role's threads were found and ran; zenoh's own threads are apart from Python's (another child of the
    # test process, if one is left from an earlier test, counts as "other")
    assert {"plant", "agent", "leader"} <= set(shares) <= {"plant", "agent", "leader", "other"}, shares
    for role in (shares[name] for name in ("plant", "agent", "leader")):
        assert role["zenoh"] > 0 and role["python"] + role["main"] > 0
        assert role["all"] == pytest.approx(role["main"] + role["python"] + role["zenoh"])
        assert role["all"] <= (os.cpu_count() or 1)
    # the bare plant's main thread sleeps until each period is due (50 Hz): at least one wake a period of the
    # window, but for one at each end and a period it began late; every role's zenoh threads wake for its messages
    assert wakes["plant"]["main"] >= 0.5 * 50.0, wakes
    assert all(wakes[name]["zenoh"] > 0 for name in ("plant", "agent", "leader")), wakes
    assert result["sense_to_cmd_p50_ms"] is not None and result["sense_to_cmd_p50_ms"] <= result["sense_to_cmd_p99_ms"]
    assert 0 < result["plant_cpu_s"] < result["cpu_s"]  # the set's CPU holds the plant's and the others'
    assert 0 < result["cores_busy"] <= (os.cpu_count() or 1)
    assert (result["worst_miss_ms"] is None) == (result["deadline_misses"] == 0)
    assert result["worst_miss_ms"] is None or result["worst_miss_ms"] > 0.5 * 1e3 / 50.0
    if rt_priority:
        assert result["plant_threads"] > 0 and result["plant_fifo_threads"] == result["plant_threads"]
    else:
        assert result["plant_fifo_threads"] is None


def test_a_concord_trial_past_its_limit_is_stopped_and_leaves_no_process(monkeypatch: pytest.MonkeyPatch) -> None:
    # A run of 10^6 ticks cannot end within 12 s: the A/B bench stops it there and counts the trial failed
    # (a variant whose every round waits out the command timeout would otherwise hold the bench for hours).
    started: list[subprocess.Popen] = []
    real_popen = subprocess.Popen

    def recording_popen(*args, **kwargs):
        proc = real_popen(*args, **kwargs)
        started.append(proc)
        return proc

    monkeypatch.setattr(launcher_module.subprocess, "Popen", recording_popen)
    try:
        with pytest.raises(RuntimeError, match="stopped after 12 s"):
            concord_loop(3, 1_000_000, VARIANTS["default"], limit=12.0)
        alive = [proc.args for proc in started if proc.poll() is None]
    finally:
        for proc in started:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert len(started) == 3 + 2  # plant, 3 agents, leader
    assert alive == []


def test_bench_sim_quick_reports_every_figure() -> None:
    out = subprocess.run([sys.executable, "-m", "concord", "bench", "sim", "--quick", "--json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert [r["segments"] for r in result["sim"]] == [15, 1_000, 10_000]
    assert {r["shape"] for r in result["sim"]} == {"free"}  # the target is the paper's law alone
    continuous = [(r["segments"], r["shape"]) for r in result["sim_continuous"]]
    assert continuous == [(15, "continuous"), (1_000, "continuous")]
    # The agent round harness raises unless every round produced exactly one command.
    for key in ("segment_command_us", "segment_command_floats_us", "agent_round_us"):
        assert result[key] > 0, key
    ways = ("encode", "decode")
    assert set(result["codec_us"]) == {f"{way} {kind}" for way in ways for kind in ("sense", "state", "cmd")}
    assert all(us > 0 for us in result["codec_us"].values())
    assert set(result["targets"]) == {"sim_segment_steps_per_s_at_10000", "law_per_segment_cost_flat"}


def test_bench_record_quick_records_every_trial_and_replays_a_recorded_run() -> None:
    """Every trial published and recorded messages, and the replay input, a 2 000-tick N = 15 run recorded through
    the cores on the loopback bus, holds at least its 47 messages a tick, all replayed into a Rerun file."""
    out = subprocess.run([sys.executable, "-m", "concord", "bench", "record", "--quick", "--json"],
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert [t["name"] for t in result["trials"]] == ["x1", "x4", "flat_out"]
    said = [line for line in out.stderr.splitlines() if line.startswith("concord bench: ")]  # what runs, as it begins
    assert [line.split(":")[1].strip() for line in said if ": trial " in line] == ["trial x1", "trial x4",
                                                                                  "trial flat_out"], said
    assert all(t["published"] > 0 and 0 < t["recorded"] <= t["published"] for t in result["trials"])
    replay = result["replay"]
    assert "error" not in replay, replay
    assert replay["messages"] >= 2000 * (3 * 15 + 2) and replay["rrd_bytes"] > 0


@pytest.mark.parametrize(("beside", "rt_priority"), [("none", 0), ("idle", 0), ("busy", 0), ("none", 6)])
def test_a_wake_run_times_every_period_and_ends_every_process_it_starts(
        beside: str, rt_priority: int, started: list[tuple[subprocess.Popen, dict]]) -> None:
    """``concord bench wake``'s run: one process that sleeps until each period, beside a spinner per core; its
    figures hold together, and the run's process and every spinner have ended and been reaped by their PIDs."""
    import concord.bench.wake as bench_wake

    if rt_priority:
        require_root("SCHED_FIFO needs root (or CAP_SYS_NICE)")
    r = bench_wake.wake_run(200.0, 1.0, rt_priority, beside)
    ended = [proc.returncode for proc, _env in started]  # before the fixture's clean-up: wake_run's doing
    spinners = 0 if beside == "none" else (os.cpu_count() or 1)
    assert len(started) == 1 + spinners and r["spinners"] == spinners
    assert ended[:spinners] == [-9] * spinners  # killed by wake_run, and reaped (a returncode is set)
    assert ended[-1] == 0  # the run itself ended on its own
    assert (r["wakes"], r["rt_priority"], r["beside"]) == (200, rt_priority, beside)
    assert 0 <= r["deadline_misses"] <= r["wakes"]
    assert r["late_p50_us"] <= r["late_p99_us"] <= r["late_max_ms"] * 1e3


def _in_session(sid: int) -> list[int]:
    """Every live process of session ``sid`` (``/proc/PID/stat``'s sixth field)."""
    from proc_helpers import pid_alive

    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(") ", 1)[1].split()
            except (FileNotFoundError, IndexError, ProcessLookupError):
                continue
            if int(fields[3]) == sid and pid_alive(int(entry)):
                found.append(int(entry))
    return found


def test_a_stop_signal_ends_a_realtime_benchmark_with_what_it_had_measured() -> None:
    """SIGINT to the bench's own PID (not its processes') in its second run: it ends at once with 130, prints the
    first run's figures and an interrupted JSON line, and leaves no process of its session (it had counted the
    stopped run as failed and run the third)."""
    import signal
    import time

    from proc_helpers import kill_all

    argv = [sys.executable, "-m", "concord", "bench", "realtime", "--segments", "2", "--rate", "50", "--duration",
            "8", "--repeats", "3", "--json"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True)  # type: ignore[arg-type]
    reader.start()
    try:
        deadline = time.monotonic() + 240
        while not any("run 2 of 3" in line for line in err) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert any("run 2 of 3" in line for line in err), "".join(err)[-2000:]
        time.sleep(3.0)  # inside the second run
        proc.send_signal(signal.SIGINT)
        out = proc.stdout.read()  # type: ignore[union-attr]
        code = proc.wait(timeout=60)
        reader.join(timeout=10)
        left = _in_session(proc.pid)
    finally:
        kill_all(_in_session(proc.pid))
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == 128 + signal.SIGINT, "".join(err)[-2000:]
    assert not any("run 3 of 3" in line for line in err)
    assert out.startswith("interrupted: what realtime measured before the stop")
    partial = json.loads(out.strip().splitlines()[-1])
    assert partial["interrupted"] is True and len(partial["runs"]) == 1 and "error" not in partial["runs"][0]
    assert err[-1].strip() == "concord: interrupted" and left == []
