"""The launcher's pure helpers (concord/launch/launcher.py): a child's error line from its log, a child's exit as
the docs give it, the refusal of a child at the start. No process is started (found by a mutation campaign)."""

from __future__ import annotations

import json
import signal
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bus_config import defaults as D
from concord.config import RunConfig
from concord.launch.launcher import (
    Child,
    Launch,
    Launcher,
    StartRefusedError,
    _error_line,
    _last_line,
    bus_stops,
    exit_text,
    leader_gone,
    target_changes,
    with_target_changes,
)

# ---------------------------------------------------------------- found by a mutation campaign


def test_the_error_line_is_the_text_after_the_prefix_on_the_last_line_that_has_it(tmp_path: Path) -> None:
    """Of several lines with the prefix the last is the one said (the recorder's newest error), split at the first
    prefix only (the text may repeat it), stripped; no such line, or no log, is None."""
    log = tmp_path / "recorder.log"
    log.write_text("recorder: error: first\nnoise\n 12:00 recorder: error:  --out x: recorder: error: again \nend\n")
    assert _error_line(log, "recorder: error: ") == "--out x: recorder: error: again"
    log.write_text("recorder: error: only\n")
    assert _error_line(log, "recorder: error: ") == "only"
    log.write_text("no error here\n")
    assert _error_line(log, "recorder: error: ") is None
    assert _error_line(tmp_path / "missing.log", "recorder: error: ") is None


def test_the_last_line_of_a_log_is_its_last_non_empty_line_cut_at_300_characters(tmp_path: Path) -> None:
    """Trailing blank lines are skipped; a long line is cut to 300 characters; an empty or missing log is None."""
    log = tmp_path / "agent.log"
    log.write_text("first\n  the refusal  \n\n   \n")
    assert _last_line(log) == "the refusal"
    log.write_text("x" * 500 + "\n")
    assert _last_line(log) == "x" * 300
    log.write_text("\n \n")
    assert _last_line(log) is None
    assert _last_line(tmp_path / "missing.log") is None


def test_exit_text_of_a_running_child_and_of_a_signal_without_a_name() -> None:
    """A child not ended (returncode None) says so; a signal with no name in ``signal.Signals`` is named by its
    number, the exit still 128 + the signal."""
    assert exit_text(None) == "not ended"
    named = {s.value for s in signal.Signals}
    n = next(k for k in range(1, 128) if k not in named)
    assert exit_text(-n) == f"exit {D.EXIT_SIGNAL + n}, killed by signal {n}"


def test_a_child_that_exits_2_before_the_plant_starts_stops_the_start_with_its_last_line(tmp_path: Path) -> None:
    """docs/design.md: a child that exits 2 while the run starts refused its input; the start stops at once
    naming it, its log's last line and the log. The plant's own exit 2, a child still running, one that exited
    otherwise, or any exit once the plant has started, is no such refusal."""
    launcher = Launcher(RunConfig(segments=2, duration=0.02), np.zeros((1, 3)), Launch(run_dir=tmp_path / "run"))

    def child(name: str, code: int | None, last: str = "") -> Child:
        log = tmp_path / f"{name}.log"
        log.write_text(f"starting\n{last}\n")
        return Child(name, [], SimpleNamespace(poll=lambda: code, returncode=code, pid=1), log)  # type: ignore

    launcher.children = {"plant": child("plant", 2, "plant refusal"), "seg1": child("seg1", None),
                         "seg2": child("seg2", 1, "exit 1")}
    launcher.check_refusals()  # nothing refused
    launcher.children["leader"] = child("leader", 2, "leader: error: wrong password")
    with pytest.raises(StartRefusedError) as refused:
        launcher.check_refusals()
    assert str(refused.value) == (f"leader refused its input at the start (exit 2): leader: error: wrong password; "
                                  f"see {tmp_path / 'leader.log'}")
    launcher._plant_started = True
    launcher.check_refusals()


def _ev(kind: str, tick: int, source: str = "leader", detail: dict | None = None) -> SimpleNamespace:
    return SimpleNamespace(kind=kind, tick=tick, sim_time=tick * 0.01, source=source, segment=0,
                           detail=json.dumps(detail or {}))


def _part(points: list[list[float]], repeated: bool = False) -> dict:
    """One ``waypoints`` event's detail announcing the whole list ``points`` (bus_config/wire/waypoints.py)."""
    return {"waypoints": points, "start": 0, "total": len(points), **({"repeated": True} if repeated else {})}


def test_target_changes_are_the_leaders_in_the_order_heard_each_with_its_own_announced_list() -> None:
    """Events are taken in the order the monitor heard them (the first item), not the list's; only the leader's
    count (an operator's ``target`` event is no change the leader took); the leader's repeat of a list for a late
    recorder is no part of the change's list; a change whose list never came is left out."""
    events = [
        (6, _ev("waypoints", 100, detail=_part([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]))),
        (5, _ev("target", 100, detail={"sender": "operator-ana"})),
        (5.5, _ev("target", 100, source="operator", detail={"sender": "mallory"})),
        (7, _ev("waypoints", 120, detail=_part([[9.0, 9.0, 9.0]], repeated=True))),
        (9, _ev("target", 200, detail={"sender": "operator-bo"})),  # its list never came
    ]
    assert target_changes(events) == [{"tick": 100, "sim_time": 1.0, "sender": "operator-ana",
                                       "waypoints": [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]}]


def test_bus_stops_are_the_plants_control_events_in_the_order_heard() -> None:
    events = [(3, _ev("control", 300, source="plant", detail={"sender": "op-b"})),
              (1, _ev("control", 100, source="plant", detail={"sender": "op-a"})),
              (2, _ev("control", 200, source="operator", detail={"sender": "op-x"}))]
    assert bus_stops(events) == [{"tick": 100, "sim_time": 1.0, "sender": "op-a"},
                                 {"tick": 300, "sim_time": 3.0, "sender": "op-b"}]


def test_a_leader_lost_twice_without_coming_back_is_gone_from_the_first_loss() -> None:
    """The plant held the robot still from its first ``leader_lost`` on when no ``leader_back`` followed."""
    events = [(2, _ev("leader_lost", 300, source="plant")), (1, _ev("leader_lost", 200, source="plant"))]
    assert leader_gone(events) == {"tick": 200, "sim_time": 2.0}


def test_a_run_whose_target_changed_is_measured_against_the_last_point_of_the_last_change() -> None:
    """The target in force at the end is the last waypoint of the newest change's list; converged only within
    gamma and for a run that ended ``ok`` (or has no status); the scenario's own target kept beside it."""
    changes = [{"tick": 10, "sim_time": 0.1, "sender": "a", "waypoints": [[0.0, 0.0, 9.0]]},
               {"tick": 20, "sim_time": 0.2, "sender": "b", "waypoints": [[5.0, 5.0, 5.0], [1.0, 2.0, 2.0]]}]
    tips = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 2.005]])
    got = with_target_changes({"status": "ok", "final_target": [7.0, 7.0, 7.0]}, changes, tips, 0.01)
    assert got["final_target"] == [1.0, 2.0, 2.0] and got["scenario_target"] == [7.0, 7.0, 7.0]
    assert got["final_error"] == pytest.approx(0.005) and got["converged"] is True
    assert got["target_changes"] == changes
    cut = with_target_changes({"status": "cut_short", "final_target": [7.0, 7.0, 7.0]}, changes, tips, 0.01)
    assert cut["converged"] is False
    assert with_target_changes({"x": 1}, [], tips, 0.01) == {"x": 1}


def test_an_agents_command_line_names_its_index_the_end_and_the_runs_settings(tmp_path: Path) -> None:
    """Agent i of N: ``--end`` for i = N only; ``--free-base`` only without a clamped base; the shape gain as
    the float itself (repr: no digit lost); its bus arguments as seg<i> (its own socket with --link unix)."""
    cfg = RunConfig(segments=3, duration=0.02, shape_gain=0.123456789012, clamped_base=False)
    launcher = Launcher(cfg, np.zeros((1, 3)), Launch(run_dir=tmp_path / "run", link="unix"))
    launcher.sockets = tmp_path / "s"
    args = {i: launcher.agent_args(i) for i in (1, 2, 3)}
    assert ["--end" in a for a in args.values()] == [False, False, True]
    assert all("--free-base" in a for a in args.values())
    a2 = args[2]
    assert a2[:8] == ["--index", "2", "--mode", cfg.mode, "--shape", cfg.shape, "--shape-gain", repr(0.123456789012)]
    assert a2[a2.index("--listen") + 1] == f"unixsock-stream/{tmp_path / 's'}/seg2.sock"
    clamped = Launcher(RunConfig(segments=3, duration=0.02), np.zeros((1, 3)), Launch(run_dir=tmp_path / "run2"))
    assert "--free-base" not in clamped.agent_args(1)


def test_a_childs_bus_arguments_connect_to_the_endpoint_with_its_profile_in_the_router_topology(
        tmp_path: Path) -> None:
    """Peers: no profile (the default), the launcher's own sessions ``peer``. Router: each child's profile by
    name, ``client`` when none is given; the launcher's sessions take the ``operator`` profile, else ``client``.
    A session listens on a socket of its own only with --link unix and only when it has a name."""
    cfg = RunConfig(segments=2, duration=0.02)
    peer = Launcher(cfg, np.zeros((1, 3)), Launch(run_dir=tmp_path / "p"))
    assert peer.bus_args("seg1") == ["--robot", peer.opts.robot, "--connect", peer.endpoint]
    assert peer.monitor_profile == "peer"
    router = Launcher(cfg, np.zeros((1, 3)), Launch(run_dir=tmp_path / "r", topology="router",
                                                    profiles={"plant": "plant-p"}))
    assert router.bus_args("plant")[-2:] == ["--profile", "plant-p"]
    assert router.bus_args("seg1")[-2:] == ["--profile", "client"]
    assert router.monitor_profile == "client"
    router.opts.profiles["operator"] = "op"
    assert router.monitor_profile == "op"
    unix = Launcher(cfg, np.zeros((1, 3)), Launch(run_dir=tmp_path / "u", link="unix"))
    unix.sockets = tmp_path / "s"
    assert "--listen" in unix.bus_args("seg1") and "--listen" not in unix.bus_args("")


def _child(tmp_path: Path, name: str, code: int | None, stats: dict | None = None, grace: bool = False) -> Child:
    """A child that ended with ``code`` (Popen's: -9 for SIGKILL), its log holding ``stats`` as its STATS line."""
    log = tmp_path / f"{name}-{code}.log"
    log.write_text("started\n" + (f"STATS {json.dumps(stats)}\n" if stats is not None else ""))
    popen = SimpleNamespace(returncode=code, poll=lambda: code, pid=1000 + len(name))
    return Child(name, [], popen, log, killed_after_grace=grace)  # type: ignore[arg-type]


def _result(cfg: RunConfig, **more: object) -> dict:
    from plant.kinematics import initial_state

    p, R = initial_state(cfg.segments, np.ones(cfg.segments), cfg.init_bend)
    return {"status": "ok", "wall": 0.1, "ticks_per_s": 30.0, "deadline_misses": 0, "stale_rounds": 0,
            "achieved_rate_hz": 10.0, "dt": cfg.dt, "tips": [[0.5, 2.5, 0.0]] * 4, "p": p.tolist(),
            "R": R.tolist(), **more}


def test_a_realtime_runs_summary_counts_every_childs_figures_and_exits_as_a_shell_gives_them(
        tmp_path: Path) -> None:
    """The summary sums each child's rejected messages, gives what each dropped unread, every exit as a shell
    gives it (-9: 137, also of a process a restart replaced), those killed after their grace, the realtime
    staleness limit as the plant applies it (never under STALE_PERIODS periods), the SCHED_FIFO priority with
    the plant's ``[threads on it, threads]``, a start without the leader, and the plant's stops over the bus; a
    realtime run has no command timeout."""
    cfg = RunConfig(segments=2, duration=0.03, mode="realtime", rate=10.0)
    launcher = Launcher(cfg, np.zeros((1, 3)), Launch(run_dir=tmp_path / "run", stale=0.01, rt_priority=5))
    launcher.children.update({
        "plant": _child(tmp_path, "plant", 0, {"rejected": 2, "fifo_threads": 3, "threads": 7}),
        "seg1": _child(tmp_path, "seg1", 0, {"rejected": 3, "superseded": 4}),
        "seg2": _child(tmp_path, "seg2", -9, grace=True),
    })
    launcher.replaced = [_child(tmp_path, "seg1", -9)]
    launcher.events = [(1, SimpleNamespace(kind="control", tick=2, sim_time=0.2, source="plant", segment=0,
                                           detail=json.dumps({"sender": "op"})))]
    s = launcher.summary(_result(cfg, start_without_leader=True))
    assert s["rejected_messages"] == 5 and s["rejected_by_process"] == {"plant": 2, "seg1": 3}
    assert s["superseded_by_process"] == {"seg1": 4}
    assert s["exit_codes"] == {"plant": 0, "seg1": 0, "seg2": 128 + 9} and s["killed_after_grace"] == ["seg2"]
    assert [(r["name"], r["exit_code"]) for r in s["replaced_processes"]] == [("seg1", 137)]
    assert s["stale_s"] == max(0.01, D.STALE_PERIODS / 10.0) and "cmd_timeout" not in s
    assert s["rt_priority"] == 5 and s["plant_fifo_threads"] == [3, 7]
    assert s["start_missing"] == [] and s["start_without_leader"] is True
    assert s["bus_stops"] == [{"tick": 2, "sim_time": 0.2, "sender": "op"}]
    lockstep = Launcher(RunConfig(segments=2, duration=0.03), np.zeros((1, 3)),
                        Launch(run_dir=tmp_path / "l", cmd_timeout=2.5))
    s = lockstep.summary(_result(lockstep.cfg))
    assert s["cmd_timeout"] == 2.5 and "start_missing" not in s and "bus_stops" not in s


def test_a_cut_short_run_is_summarised_from_its_recording_to_its_last_configuration(tmp_path: Path) -> None:
    """The plant died: the summary is the recording's (status ``cut_short``, no wall time), its final chords those
    of the last tick read."""
    from recordings import record

    from concord.analysis.runlog import read_run

    rec = record(tmp_path / "run.mcap", segments=2, duration=0.05)
    launcher = Launcher(rec.cfg, rec.waypoints, Launch(run_dir=tmp_path / "run", record=rec.path))
    s = launcher.cut_short_summary()
    assert s is not None and s["status"] == "cut_short" and s["wall_time"] is None
    from concord.analysis.metrics import chord_lengths

    run = read_run(rec.path)
    assert s["final_lengths"] == chord_lengths(run.p[-1]).tolist()
    assert s["final_tip"] == run.tips[-1].tolist()
    assert Launcher(rec.cfg, rec.waypoints, Launch(run_dir=tmp_path / "n")).cut_short_summary() is None


@pytest.mark.parametrize("topology", ["peer", "router"])
def test_the_plant_is_given_the_robots_keys_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 topology: str) -> None:
    """Through a router the bus's flags carry ``--robot``; the plant's own list does not repeat it."""
    from concord.config import make_config
    from concord.launch.launcher import Launch, Launcher

    class SpawnedError(Exception):
        pass

    argv: list[str] = []

    def spawn(_self: Launcher, name: str, _module: str, args: list[str]) -> None:
        argv.extend(args)
        raise SpawnedError(name)

    monkeypatch.setattr(Launcher, "spawn", spawn)
    monkeypatch.setattr(Launcher, "start_router", lambda _self: None)
    cfg = make_config(None, {"segments": 2})
    launcher = Launcher(cfg, cfg.waypoints(), Launch(run_dir=tmp_path, robot="arm2", topology=topology))
    with pytest.raises(SpawnedError, match="plant"):
        launcher.start()
    assert argv.count("--robot") == 1 and argv[argv.index("--robot") + 1] == "arm2", argv


def test_a_plant_given_a_robot_description_is_not_given_a_segment_length(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The description sets each arc's start length, and the plant says it leaves a --segment-length out."""
    from concord.config import make_config
    from concord.launch.launcher import Launch, Launcher

    class SpawnedError(Exception):
        pass

    argvs: list[list[str]] = []

    def spawn(_self: Launcher, _name: str, _module: str, args: list[str]) -> None:
        argvs.append(args)
        raise SpawnedError

    monkeypatch.setattr(Launcher, "spawn", spawn)
    root = Path(__file__).resolve().parents[3]
    for overrides in ({"segments": 2}, {"robot": str(root / "robots" / "soft5.toml")}):
        cfg = make_config(None, overrides)
        with pytest.raises(SpawnedError):
            Launcher(cfg, cfg.waypoints(), Launch(run_dir=tmp_path / str(len(argvs)), robot="arm")).start()
    assert ["--segment-length" in argv for argv in argvs] == [True, False]
    assert "--robot-file" in argvs[1]
