"""``concord up``: the plant, N segment agents and the leader, each its own OS process.

The plant listens on a free loopback port; every other process connects to
it (the embedded default bus: zenoh peers, no router to install).  Every
child's stderr goes to ``<run-dir>/logs/<name>.log``; their PIDs are in
``<run-dir>/pids.json`` while the run lasts.  Ctrl-C or SIGTERM stops every
child; children also get SIGTERM if the launcher itself dies.
"""

from __future__ import annotations

import json
import math
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bus_config import defaults as D
from bus_config.defaults import (
    CMD_TIMEOUT,
    EXIT_BAD_INPUT,
    EXIT_RUN_FAILED,
    PEER_MAX_SEGMENTS,
    START_TIMEOUT,
    realtime_stale,
)
from bus_config.node.files import write_atomically
from bus_config.node.logs import ENV_LOG
from bus_config.node.proc import parse_stats
from bus_config.node.text import brief_list
from bus_config.transport.bus import ENV_DELIVERY
from bus_config.transport.session import ENV_LOWLATENCY, ENV_QOS, free_port, listening, socket_dir, unix_endpoint
from concord.analysis.metrics import SHAPE_FIELDS, build_summary
from concord.analysis.runlog import event_detail
from concord.config import RunConfig, config_event_detail
from concord.launch.run_dir import PIDS_FILE
from concord.sim.pcc import pcc_fields

if TYPE_CHECKING:
    from bus_config.transport.bus import Bus
    from concord.faults.inject import Injector


@dataclass
class Child:
    """One started process, by name and PID."""

    name: str
    argv: list[str]
    popen: subprocess.Popen
    log_path: Path
    killed_after_grace: bool = False  # it did not leave after SIGTERM: stop_all killed it

    @property
    def pid(self) -> int:
        return self.popen.pid


START_RELAY_EVERY = D.START_REPORT_EVERY  # s between the plant's "waiting ... for" lines passed on while it starts


class StartRefusedError(Exception):
    """A child refused its input while the run started (it exited 2): the run is bad input, exit 2."""


class RecordPathInUseError(StartRefusedError):
    """The recorder refused its MCAP path: another recorder writes it (bad input, exit 2)."""


def _error_line(log_path: Path, prefix: str) -> str | None:
    """The text after ``prefix`` on the last line of a child's log that has it."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    found = [ln.split(prefix, 1)[1] for ln in lines if prefix in ln]
    return found[-1].strip() if found else None


def _last_line(log_path: Path) -> str | None:
    """A child log's last non-empty line (its one-line error, when it refused its input)."""
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return None
    return lines[-1][:300] if lines else None


def default_topology(segments: int) -> str:
    """``peer`` up to PEER_MAX_SEGMENTS segments, ``router`` above."""
    return "peer" if segments <= PEER_MAX_SEGMENTS else "router"


@dataclass
class Launch:
    """What ``concord up`` needs beyond the run configuration."""

    run_dir: Path
    robot: str = D.ROBOT
    cmd_timeout: float = CMD_TIMEOUT
    stale: float = D.STALE
    start_timeout: float = START_TIMEOUT
    rt_priority: int = D.RT_PRIORITY  # the plant's SCHED_FIFO priority (0: the OS's default scheduling)
    progress: bool = False
    #: the launcher's own monitor session (progress, events for the summary); a benchmark runs without it, so
    #: that only the control loop's processes are on the bus
    monitor: bool = True
    children: dict[str, Child] = field(default_factory=dict)
    record: Path | None = None  # the MCAP the recorder writes (None: no file)
    faults: list = field(default_factory=list)  # concord.faults.Fault, fired during the run
    bridge: bool = False  # repair: the neighbours of a dead segment sum over each other
    rerun: str | None = None  # the recorder's --rerun target (spawn, save:PATH, rerun+http://...)
    # Bus topology. "peer": the plant listens, everyone connects to it (zenoh peers).
    # "router": a router process (bus_config.transport.router with router_profile) listens, every
    # process connects to it as a client, with the profile of its identity in ``profiles``
    # (child name -> profile; "operator" for the launcher's own sessions; missing: "client").
    topology: str = "peer"
    router_profile: str = "router"
    profiles: dict[str, str] = field(default_factory=dict)
    scheme: str = "tcp"  # link protocol of the endpoint: tcp, or tls (the profiles carry the certificates)
    link: str = D.LINK  # peers: over tcp, or unix sockets (bus_config.defaults.LINKS)

    def __post_init__(self) -> None:
        if self.link not in D.LINKS:
            raise ValueError(f"--link {self.link!r}: use one of {', '.join(D.LINKS)}")
        if self.link == "unix" and (self.topology != "peer" or self.scheme != "tcp"):
            raise ValueError("--link unix is for the open peer bus: not with --topology router, --secure or --tls")

    @property
    def serving(self) -> bool:
        """``--rerun serve``: the recorder serves a web viewer, and goes on until a stop signal after the run."""
        from recorder import rerun_serves

        return rerun_serves(self.rerun)

    @property
    def recording(self) -> bool:
        """Whether a recorder process takes part (an MCAP file or a live Rerun stream)."""
        return self.record is not None or self.rerun is not None


#: CONCORD_* variables a child may inherit: logging and the delivery switches, never a run or bus setting
INHERITED_SETTINGS = frozenset((ENV_LOG, ENV_DELIVERY, ENV_LOWLATENCY, ENV_QOS))


def bus_switches(environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """The bus switches set in ``environ`` that a launched process inherits (``ZENOH_RUNTIME`` too): what a run's
    first line names, since they change how every message moves (docs/design.md, "Zenoh's threads")."""
    names = sorted((INHERITED_SETTINGS - {ENV_LOG}) | {"ZENOH_RUNTIME"})
    return {name: environ[name] for name in names if environ.get(name)}


def child_environment() -> dict[str, str]:
    """The launcher's environment without the CONCORD_* settings a process would take as defaults:
    every setting of a launched run comes from the run's flags, not from the shell (a
    CONCORD_PROFILE=client exported for remote agents broke the local run)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("CONCORD_") or k in INHERITED_SETTINGS}


def _wait_listening(endpoint: str, proc: subprocess.Popen, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        if listening(endpoint):
            return True
        time.sleep(0.02)
    return False


class Launcher:
    """Starts, watches and stops the processes of one distributed run."""

    def __init__(self, cfg: RunConfig, waypoints: np.ndarray, opts: Launch) -> None:
        self.cfg, self.waypoints, self.opts = cfg, waypoints, opts
        self.run_dir = opts.run_dir
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.sockets: Path | None = None  # --link unix: the run's socket directory, made by start, removed by run
        self.endpoint = "" if opts.link == "unix" else f"{opts.scheme}/127.0.0.1:{free_port()}"
        self.children = opts.children
        self.replaced: list[Child] = []  # children a restart fault replaced (their log goes on in the same file)
        self.interrupted: int | None = None
        self.signalled: int | None = None  # the first stop signal this process took (interrupted may be a time limit's)
        self.fault_dir = self.run_dir / "faults"
        self.monitor: Bus | None = None  # the fault session (start_faults)
        self.reached: dict | None = None  # where the run had got, by the progress view, once it is over (run)
        self.injector: Injector | None = None
        self._drawn = 0.0
        self.respawns: queue.SimpleQueue = queue.SimpleQueue()  # names to start again, on the main thread
        self.bus_lost = False  # the router died during the run
        self._plant_started = False  # its log says "start:" (relay_start_wait)
        self._relay_next = time.monotonic() + START_RELAY_EVERY
        self._relayed = ""
        self.hurry = False  # a second stop signal: kill what is left instead of waiting out its grace
        #: the stop signals' earlier handlers while a recorder serves after the run (``--rerun serve``): the
        #: launcher keeps the signals from its run until :meth:`end_serving`, so that no Ctrl-C falls between
        self._held: dict[signal.Signals, Any] = {}
        self.closed_by: int | None = None  # the stop signal that came before the run's children were stopped
        self._first_signal_at = -math.inf  # when the first stop signal came (monotonic s)
        self.events: list[tuple[int, object]] = []  # every event heard during the run (Progress): (receive ns, event)
        self.served_ports: tuple[int, int] | None = None  # --rerun serve: the web page's port and the data's

    # ------------------------------------------------------------------ processes

    def spawn(self, name: str, module: str, args: list[str]) -> Child:
        argv = [sys.executable, "-m", module, *args]
        log_path = self.run_dir / "logs" / f"{name}.log"
        env = {**child_environment(), "PYTHONUNBUFFERED": "1", "CONCORD_FAULT_DIR": str(self.fault_dir),
               "CONCORD_PARENT_PID": str(os.getpid())}
        with open(log_path, "ab") as log:  # a group of its own: a terminal's Ctrl-C reaches the launcher only,
            popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                     env=env, process_group=0)  # which stops the children in order (stop_all)
        child = Child(name, argv, popen, log_path)
        if name in self.children:  # a restart: the summary still names the process it replaced
            self.replaced.append(self.children[name])
        self.children[name] = child
        self.write_pids()
        return child

    def write_pids(self) -> None:
        """Every child started so far, name -> PID (restarted children keep their newest PID)."""
        write_atomically(self.run_dir / PIDS_FILE, json.dumps({name: c.pid for name, c in self.children.items()}))

    def own_listen(self, name: str) -> list[str]:
        """What session ``name`` listens on: with --link unix a socket of its own, whose endpoint gossip gives
        the others (so every link of the mesh is a unix socket); else nothing (zenoh's default)."""
        return [unix_endpoint(self.sockets, name)] if self.sockets is not None else []

    def bus_args(self, name: str = "") -> list[str]:
        own = ["--listen", *self.own_listen(name)] if self.sockets is not None and name else []
        return ["--robot", self.opts.robot, "--connect", self.endpoint, *own, *self.profile_args(name)]

    def profile_args(self, name: str) -> list[str]:
        """``--profile`` of child ``name`` in the router topology (none with peers: the default profile)."""
        if self.opts.topology != "router":
            return []
        return ["--profile", self.opts.profiles.get(name, "client")]

    @property
    def monitor_profile(self) -> str:
        """The profile of the launcher's own sessions (config event, progress bar, fault monitor)."""
        return self.opts.profiles.get("operator", "client") if self.opts.topology == "router" else "peer"

    def start_router(self) -> Child:
        """The router topology's router (first up, last down); every process connects to it."""
        router = self.spawn("router", "bus_config.transport.router", ["--profile", self.opts.router_profile,
                                                            "--listen", self.endpoint])
        if not _wait_listening(self.endpoint, router.popen, D.LAUNCH_WAIT):
            raise RuntimeError(f"the router did not start listening on {self.endpoint}; see {router.log_path}")
        return router

    def agent_args(self, i: int) -> list[str]:
        cfg = self.cfg
        return ["--index", str(i), "--mode", cfg.mode, "--shape", cfg.shape, "--shape-gain", repr(cfg.shape_gain),
                *([] if cfg.clamped_base else ["--free-base"]), *(["--end"] if i == cfg.segments else []),
                *(["--plant", "pcc", "--realise", cfg.realise] if cfg.plant == "pcc" else []),
                *self.bus_args(f"seg{i}")]

    def start(self) -> None:
        cfg = self.cfg
        if self.opts.link == "unix":
            self.sockets = socket_dir()
            self.endpoint = unix_endpoint(self.sockets, "plant")
        self.result_path = self.run_dir / "plant_result.json"
        router = self.opts.topology == "router"
        if router:
            self.start_router()
        plant = self.spawn("plant", "plant", [
            "--segments", str(cfg.segments),
            *(["--segment-length", repr(cfg.segment_length)] if cfg.robot is None else []),  # else the description's
            "--init-bend", repr(cfg.init_bend), "--dt", repr(cfg.dt), "--duration", repr(cfg.duration),
            "--integrator", cfg.integrator, "--mode", cfg.mode, "--rate", repr(cfg.rate),
            "--time-scale", repr(cfg.time_scale), "--cmd-timeout", repr(self.opts.cmd_timeout),
            "--stale", repr(self.opts.stale), "--start-timeout", repr(self.opts.start_timeout),
            "--result", str(self.result_path), *([] if router else ["--robot", self.opts.robot]),  # bus_args has it
            *(["--plant", "pcc", "--realise", cfg.realise] if cfg.plant == "pcc" else []),
            *(["--rt-priority", str(self.opts.rt_priority)] if self.opts.rt_priority else []),
            *(self.bus_args("plant") if router else ["--listen", self.endpoint]),
            *(["--wait-recorder"] if self.opts.recording else []),
            *(["--bridge"] if self.opts.bridge else []),
            *(["--robot-file", str(self.write_robot())] if cfg.robot is not None else []),
        ])
        if not router and not _wait_listening(self.endpoint, plant.popen, D.LAUNCH_WAIT):
            if plant.popen.poll() is not None and self.result_path.exists():
                return  # it listened and ended before we looked (a start timeout shorter than a poll): see its result
            raise RuntimeError(f"the plant did not start listening on {self.endpoint}; see {plant.log_path}")
        write_atomically(self.run_dir / "bus.json", json.dumps({"endpoint": self.endpoint, "robot": self.opts.robot}))
        if self.opts.recording:
            self.start_recorder()
        wp_path = self.run_dir / "waypoints.json"
        wp_path.write_text(json.dumps({"waypoints": self.waypoints.tolist()}))
        self.spawn("leader", "tip_leader", [
            "--gain", repr(cfg.gain), "--gamma", repr(cfg.gamma), "--mode", cfg.mode, "--trajectory", str(wp_path),
            "--robot-length", repr(cfg.initial_length),
            *self.bus_args("leader"),
        ])
        for i in range(1, cfg.segments + 1):
            self.spawn(f"seg{i}", "segment_agent", self.agent_args(i))

    def write_robot(self) -> Path:
        """The run's robot description, as the plant reads it (``<run-dir>/robot.json``)."""
        from plant.robot import as_mapping

        path = self.run_dir / "robot.json"
        write_atomically(path, json.dumps(as_mapping(self.cfg.robot_model())))
        return path

    def start_recorder(self, timeout: float = D.LAUNCH_WAIT) -> Child:
        """The recorder, first after the plant: wait until it has subscribed, then announce the config."""
        ready = self.run_dir / "recorder.ready"
        ready.unlink(missing_ok=True)
        args = ["--ready-file", str(ready), "--ignore-sigint", "--expect-segments", str(self.cfg.segments),
                "--expect-leader", "--expect-timeout", repr(self.opts.start_timeout), *self.bus_args("recorder")]
        if self.opts.record is not None:
            args += ["--out", str(self.opts.record)]
        if self.opts.serving:  # a web viewer served from this machine: its ports picked here, its URL in a file
            from concord.cli.outputs import serve_ports

            web, grpc = serve_ports("--rerun", self.opts.rerun or "serve")
            web = web or free_port()
            while grpc is None or grpc == web:  # a port picked may be the one given, free but not yet taken
                grpc = free_port()
            self.url_file = self.run_dir / "rerun.url"
            self.served_ports = (web, grpc)
            args += ["--rerun", f"serve:{web}:{grpc}", "--url-file", str(self.url_file)]
        elif self.opts.rerun is not None:
            args += ["--rerun", self.opts.rerun]
        rec = self.spawn("recorder", "recorder", args)
        deadline = time.monotonic() + timeout
        while not ready.exists():
            if rec.popen.poll() is not None or time.monotonic() > deadline:
                why = _error_line(rec.log_path, "recorder: error: ")
                if why and "another process is writing it" in why:  # a run that started at the same moment
                    raise RecordPathInUseError(f"--record: {why}; give another path")
                raise RuntimeError(f"the recorder did not start{': ' + why if why else ''}; see {rec.log_path}")
            time.sleep(0.02)
        self.announce_config()
        if self.opts.serving:  # to watch the run live, the URL is wanted now, not after the run
            url = self.served_url(timeout=D.LAUNCH_URL_WAIT)
            self._print_served("watch the run live in Rerun's web viewer at {url}", url)
        return rec

    def _print_served(self, line: str, url: str | None) -> None:
        """``line`` with the served viewer's ``url`` (None: not written yet), and the tunnel to it."""
        if url is None:
            url = f"the URL the recorder writes to {getattr(self, 'url_file', 'rerun.url')} (not there yet)"
        print(f"concord: {line.format(url=url)}", flush=True)
        if self.served_ports is not None:
            from concord.cli.outputs import tunnel_line

            print(f"concord: {tunnel_line(*self.served_ports)}", flush=True)

    def config_detail(self) -> dict:
        """The detail of the run's ``config`` event (``concord.config.config_event_detail``)."""
        return config_event_detail(self.cfg, robot=self.opts.robot, cmd_timeout=self.opts.cmd_timeout,
                                   stale=self.opts.stale, record=self.opts.record, source="concord up")

    def announce_config(self) -> None:
        """Publish the run configuration as an ``event`` of kind ``config`` (the recorder files it)."""
        from bus_config.transport.bus import Bus
        from bus_config.wire import codec

        detail = self.config_detail()
        with Bus.open(self.monitor_profile, listen=self.own_listen("launcher-config"), connect=[self.endpoint],
                      robot=self.opts.robot, name="launcher") as bus:
            pub = bus.publisher(bus.keys.event())
            if self.opts.topology == "peer":
                # The plant subscribes to events too, so a match alone may be the plant's: wait for the link to
                # the recorder as well (peers route peer to peer; its subscription comes over that link).
                deadline = time.monotonic() + D.CONFIG_LINK_WAIT
                while len(bus.session.info.peers_zid()) < 2 and time.monotonic() < deadline:
                    time.sleep(0.01)
                time.sleep(D.CONFIG_SETTLE)  # the declarations sent as the link opened
            pub.wait_matching(D.LAUNCH_MATCH_WAIT)
            pub(codec.encode_event("config", "launcher", detail=detail))

    def request_respawn(self, name: str) -> threading.Event:
        """From the fault thread: have the main thread start ``name`` again; set when done.

        Children are spawned from the main thread only: the kernel's parent-death
        signal follows the thread that forked, and forking a threaded process is
        safest there.
        """
        done = threading.Event()
        self.respawns.put((name, done))
        return done

    def respawn(self, name: str) -> Child:
        """Start a child again with its argv (a restarted leader resumes at the nearest waypoint)."""
        old = self.children[name]
        args = old.argv[3:]
        if name == "leader" and "--resume" not in args:
            args = [*args, "--resume"]
        return self.spawn(name, old.argv[2], args)

    def start_faults(self) -> None:
        """The monitor session (sim time from the tip, fault events) and the fault thread."""
        from bus_config.transport.bus import Bus
        from bus_config.wire import codec
        from concord.faults.inject import Injector

        bus = Bus.open(self.monitor_profile, listen=self.own_listen("launcher"), connect=[self.endpoint],
                       robot=self.opts.robot, name="launcher")
        self.monitor = bus
        self.injector = Injector(self, self.opts.faults, self.cfg.dt)  # realtime: time_scale / rate (make_config)
        self.pub_event = bus.publisher(bus.keys.event())
        injector = self.injector

        def on_tip(_key: str, payload: bytes) -> None:
            try:
                msg = codec.decode("tip", payload)
            except codec.BadMessage:
                return
            if msg.stage == 0:
                injector.on_tip(msg.tick)

        bus.subscribe(bus.keys.tip(), on_tip)
        if self.opts.recording:  # the recorder is up (start_recorder waited): let it see the first fault
            self.pub_event.wait_matching(D.LAUNCH_MATCH_WAIT)
        injector.start()

    def log_event(self, kind: str, segment: int, detail: dict) -> None:
        """Publish a launcher event (faults), so it lands in the MCAP and in Rerun."""
        from bus_config.wire import codec

        if self.monitor is not None:
            assert self.injector is not None  # start_faults made both, and only the injector calls this
            tick = round(max(self.injector.sim_time, 0.0) / self.injector.dt)
            self.pub_event(codec.encode_event(kind, "launcher", tick=tick, sim_time=max(self.injector.sim_time, 0.0),
                                              segment=segment, detail=detail))

    def served_url(self, timeout: float = D.LAUNCH_WAIT) -> str | None:
        """The URL of the web viewer the recorder serves (``--rerun serve``), once it has written it."""
        deadline = time.monotonic() + timeout
        path = getattr(self, "url_file", None)
        while path is not None and time.monotonic() < deadline:
            if path.exists() and path.read_text().strip():
                return path.read_text().strip()
            rec = self.children.get("recorder")
            if rec is None or rec.popen.poll() is not None:
                return None
            time.sleep(0.05)
        return None

    def serve_until_stopped(self) -> int:
        """``--rerun serve``: after the run, the recorder keeps serving its viewer until Ctrl-C or SIGTERM;
        then it finishes its MCAP (:meth:`end_serving`).  Returns the signal (or 0 if the recorder ended first).

        A stop signal that came since the run ended (the launcher kept the signals) ends the serving at once."""
        rec = self.children.get("recorder")
        if not self._held:  # the handlers go in before the line that invites a Ctrl-C: one right after it
            self._held = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            url = self.served_url()
            if rec is None or rec.popen.poll() is not None or self.interrupted is not None:
                return self.interrupted or 0
            self._print_served("serving the run in Rerun's web viewer at {url}; Ctrl-C to stop", url)
            while self.interrupted is None and rec.popen.poll() is None:
                time.sleep(0.1)
        finally:
            self.end_serving()
        return self.interrupted or 0

    def end_serving(self) -> None:
        """A recorder still serving is stopped (SIGTERM: it finishes its MCAP; SIGKILL after its grace, or at a
        second stop signal), and the stop signals go back to their earlier handlers.  Idempotent."""
        rec = self.children.get("recorder")
        try:
            if self.opts.serving and rec is not None and rec.popen.poll() is None:
                self._stop({"recorder": rec}, D.LAUNCH_RECORDER_GRACE)
        finally:
            for s, h in self._held.items():
                signal.signal(s, h)
            self._held = {}

    def recorder_killed(self) -> bool:
        """Whether the recorder was killed before it finished its MCAP (it did not leave after SIGTERM)."""
        rec = self.children.get("recorder")
        return rec is not None and rec.killed_after_grace

    def stop_all(self, grace: float = D.LAUNCH_STOP_GRACE) -> None:
        """SIGTERM every live child, then SIGKILL what is left after ``grace`` s; reap all.

        The plant goes first, so that no agent or leader is gone while it still steps (a segment it
        would hold still for its last step); the recorder goes last, once everyone else is gone, so
        that it files their last messages; a router (router topology) after it.
        """
        plant, recorder, router = (self.children.get(name) for name in ("plant", "recorder", "router"))
        if plant is not None:
            self._stop({"plant": plant}, grace)
        others = {name: c for name, c in self.children.items() if c not in (plant, recorder, router)}
        self._stop(others, grace)
        if recorder is not None and not (self.opts.serving and self.interrupted is None):  # a serving one goes on
            self._stop({"recorder": recorder}, max(grace, D.LAUNCH_RECORDER_GRACE))  # (serve_until_stopped)
        if router is not None:
            self._stop({"router": router}, grace)
        try:
            self.write_pids()
        except OSError:  # a full disk: the children are gone all the same, and the run says why it failed
            pass

    def _stop(self, children: dict[str, Child], grace: float) -> None:
        """SIGTERM each, then SIGKILL any left after ``grace`` s, or at once on a second stop signal."""
        for c in children.values():
            if c.popen.poll() is None:
                try:
                    c.popen.send_signal(signal.SIGCONT)
                    c.popen.terminate()
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace
        for c in children.values():
            while c.popen.poll() is None and not self.hurry and time.monotonic() < deadline:
                time.sleep(0.02)
            if c.popen.poll() is None:
                c.killed_after_grace = True
                c.popen.kill()
                c.popen.wait()

    def _on_signal(self, signum: int, _frame: object) -> None:
        """The first stop signal ends the run in order; one more kills whatever is still closing (one within
        ``SAME_STOP_S`` of the first is the same stop: ``timeout -s INT`` signals the process, then its group)."""
        now = time.monotonic()
        if self.signalled is None:
            self.signalled = signum
        if self.interrupted is not None and now - self._first_signal_at >= D.SAME_STOP_S:
            self.hurry = True
        if self.interrupted is None:
            self.interrupted, self._first_signal_at = signum, now

    def relay_start_wait(self) -> None:
        """Until the plant starts, pass on its 'waiting ... for' lines (every 5 s): a large N takes a while."""
        now = time.monotonic()
        if self._plant_started or now < self._relay_next:
            return
        self._relay_next = now + START_RELAY_EVERY
        try:
            text = self.children["plant"].log_path.read_text(errors="replace")
        except OSError:
            return
        if "INFO start:" in text:
            self._plant_started = True
            return
        waiting = [ln for ln in text.splitlines() if ": INFO waiting " in ln]
        if waiting and waiting[-1] != self._relayed:
            self._relayed = waiting[-1]
            print(f"concord: plant {waiting[-1].split(': INFO ', 1)[1]}", file=sys.stderr, flush=True)

    def check_refusals(self) -> None:
        """Before the plant starts, a child that exits 2 refused its input (a profile zenoh rejects, a wrong
        password): stop the start at once (the plant would wait --start-timeout for it) and say why."""
        if self._plant_started:
            return
        for name, child in self.children.items():
            if name != "plant" and child.popen.poll() == EXIT_BAD_INPUT:
                why = _last_line(child.log_path)
                raise StartRefusedError(f"{name} refused its input at the start (exit 2){': ' + why if why else ''}; "
                                        f"see {child.log_path}")

    def wait_plant(self, progress=None) -> int | None:
        """Wait for the plant to end the run; None if interrupted."""
        plant = self.children["plant"].popen
        router = self.children.get("router")
        while True:
            if self.interrupted is not None:
                return None
            if router is not None and not self.bus_lost and router.popen.poll() is not None:
                self.bus_lost = True  # every process talks through it: stop the plant, the run is over
                plant.terminate()
            try:
                code = plant.wait(timeout=0.02)
            except subprocess.TimeoutExpired:
                code = None
            if code is not None:
                if router is not None and router.popen.poll() is not None:
                    self.bus_lost = True  # the plant ended on the router's death before we saw it die
                return code
            while not self.respawns.empty():
                name, done = self.respawns.get()
                self.respawn(name)
                done.set()
            self.relay_start_wait()
            self.check_refusals()
            if progress is not None and time.monotonic() - self._drawn > 0.2:
                self._drawn = time.monotonic()
                progress()

    # ------------------------------------------------------------------ run

    def run(self) -> tuple[dict | None, int]:
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        bar = None
        try:
            self.start()
            running = self.children["plant"].popen.poll() is None  # no bus to join once it has ended
            if self.opts.faults and running:
                self.start_faults()
            if running and self.opts.monitor:
                bar = Progress(self.endpoint, self.opts.robot, self.cfg, self.monitor_profile, tty=self.opts.progress,
                               listen=self.own_listen("progress"), events=self.events,
                               waypoints=len(self.waypoints), plant_log=str(self.children["plant"].log_path),
                               start_timeout=self.opts.start_timeout)
            code = self.wait_plant(bar.draw if bar else None)
        finally:
            if bar is not None:
                with bar.lock:
                    self.reached = bar.view.reached()
                bar.close()
            if self.injector is not None:
                self.injector.stop()
            if self.monitor is not None:
                self.monitor.close()
            try:
                self.stop_all()
            finally:
                if self.sockets is not None:
                    shutil.rmtree(self.sockets, ignore_errors=True)
            self.closed_by = self.interrupted  # a stop from here on, while a recorder serves, ends only the serving
            rec = self.children.get("recorder")
            if self.opts.serving and rec is not None and rec.popen.poll() is None:
                self._held = old  # it serves on: the signals stay the launcher's until end_serving
            else:
                for s, h in old.items():
                    signal.signal(s, h)
        if code is None:
            return None, D.EXIT_SIGNAL + (self.interrupted or signal.SIGINT)
        if code >= D.EXIT_SIGNAL:  # the plant was stopped by a signal (a fault): the run is cut short
            code = EXIT_RUN_FAILED
        if not self.result_path.exists():
            summary = self.cut_short_summary()
            if summary is not None:
                by = self._faulted("plant")
                print(f"concord: the plant died at sim {summary['sim_time']:.2f} s{f' ({by})' if by else ''}, before "
                      "the run was done: the summary is of the recording up to there", file=sys.stderr)
            return summary, EXIT_RUN_FAILED
        result = json.loads(self.result_path.read_text())
        if not result.get("tips"):  # no agent came: the plant ran nothing
            why = (f"no segment agent joined within --start-timeout {self.opts.start_timeout:g} s"
                   if result.get("status") == "no_agents" else f"status {result.get('status')}")
            raise RuntimeError(f"the plant ran no tick: {why}; see {self.children['plant'].log_path}")
        summary = self.summary(result)
        if self.closed_by is not None:  # while the run closed: the result stands, the exit says it was stopped
            code = D.EXIT_SIGNAL + self.closed_by
        if self.bus_lost:  # the router died: the run did not happen as the plant reports it
            summary["status"], summary["router_died"] = "cut_short", True
            print("concord: the router died before the plant was done: the run is cut short", file=sys.stderr)
            return summary, EXIT_RUN_FAILED
        return summary, code

    def recorder_fields(self, stats: dict[str, dict]) -> dict[str, Any]:
        """The summary's ``recorder`` (its closing counts) and ``recording_error`` (its file failed), from the
        processes' ``stats``, with the warnings they call for; while it still serves, the URL it serves."""
        extra: dict[str, Any] = {}
        if "recorder" in stats:
            rs = stats["recorder"]
            extra["recorder"] = {k: rs.get(k) for k in ("messages", "channels", "malformed", "bytes", "max_backlog",
                                                        "rerun_error", "file_error")}
            if rs.get("file_error"):
                extra["recording_error"] = rs["file_error"]
            if rs.get("rerun_error"):
                kept = "; the MCAP is whole (concord replay draws it)" if self.opts.record else ""
                print(f"concord: warning: the live Rerun stream ({self.opts.rerun}) failed: {rs['rerun_error']}"
                      f"{kept}", file=sys.stderr)
        elif self.opts.serving and self.children.get("recorder") and self.children["recorder"].popen.poll() is None:
            # still serving: its figures come at its end (served_summary)
            extra["recorder"] = {"serving": self.served_url(timeout=D.LAUNCH_URL_WAIT)}
        elif "recorder" in self.children and not self._faulted("recorder"):  # (a fault's: its note, in summary)
            code = self.children["recorder"].popen.returncode
            print(f"concord: warning: the recorder ended without its closing counts ({exit_text(code)}); the "
                  f"recording may be incomplete; see {self.children['recorder'].log_path}", file=sys.stderr)
        return extra

    def served_summary(self, summary: dict) -> None:
        """A served run's ``summary`` once its recorder has ended (:meth:`end_serving`): the recorder's closing
        counts and any error of its file (none if it left none: the command says how it ended), its exit code,
        and whether it was killed."""
        stats = self.process_stats()
        summary["recorder"] = {}  # no closing counts: the command says how it ended (cmd_up)
        if "recorder" in stats:
            summary.update(self.recorder_fields(stats))
        rec = self.children.get("recorder")
        if rec is not None:
            summary.setdefault("exit_codes", {})["recorder"] = shell_exit(rec.popen.returncode)
            killed = summary.setdefault("killed_after_grace", [])
            if rec.killed_after_grace and "recorder" not in killed:
                killed.append("recorder")

    def _fault_of(self, target: str) -> dict | None:
        """The fault that killed or stopped ``target``, as fired (its spec, sim time, ...)."""
        for f in self.injector.fired if self.injector is not None else []:
            if f.get("target") == target and f.get("action") in ("kill", "term") and f.get("phase") == "start":
                return f
        return None

    def _faulted(self, target: str) -> str | None:
        """The spec of a fault that killed or stopped ``target`` (the recorder's: its missing counts are no
        failure; the plant's: why the run was cut short)."""
        fault = self._fault_of(target)
        return None if fault is None else fault.get("spec")

    def process_stats(self) -> dict[str, dict]:
        out = {}
        for name, c in self.children.items():
            stats = parse_stats(c.log_path.read_text(errors="replace"))
            if stats is not None:
                out[name] = stats
        return out

    def cut_short_summary(self) -> dict | None:
        """The plant died: summarise what the recording holds, with status ``cut_short``."""
        path = self.opts.record
        if path is None or not Path(path).exists():
            return None
        from concord.analysis.runlog import read_run

        try:
            run = read_run(path)
        except Exception:
            return None
        if len(run.tips) == 0:
            return None
        result = {"status": "cut_short", "wall": float("nan"), "ticks_per_s": None, "deadline_misses": None,
                  "stale_rounds": None, "achieved_rate_hz": None, "dt": run.dt, "tips": run.tips.tolist(),
                  "p": run.p[-1].tolist(), "R": run.R[-1].tolist()}
        summary = self.summary(result)
        summary["wall_time"] = None
        return summary

    def summary(self, result: dict) -> dict:
        cfg = self.cfg
        stats = self.process_stats()
        rejected = {name: s.get("rejected", 0) for name, s in stats.items()}
        extra = {
            **{k: result[k] for k in SHAPE_FIELDS if k in result},  # the shape's extremes and limits (the plant's)
            "mode": cfg.mode,
            "shape": cfg.shape,
            "controller": "consensus",
            "integrator": cfg.integrator,
            "status": result["status"],
            "wall_time": result["wall"],
            "ticks_per_s": result["ticks_per_s"],
            "deadline_misses": result["deadline_misses"],
            "worst_miss_ms": result.get("worst_miss_ms"),
            # why the realtime plant's misses came late (docs/design.md, "The cycle collector"); None in lockstep
            **{key: stats.get("plant", {}).get(key) for key in ("misses_noted", "misses_in_gc", "misses_in_wake",
                                                                 "misses_in_work")},
            "stale_rounds": result["stale_rounds"],
            "rejected_messages": sum(rejected.values()),
            "rejected_by_process": rejected,
            # inputs a process dropped unread, newer ones waiting (docs/design.md, "Cores": keep)
            "superseded_by_process": {name: s["superseded"] for name, s in stats.items() if "superseded" in s},
            "run_dir": str(self.run_dir),
            "processes": {name: c.pid for name, c in self.children.items()},
            "exit_codes": {name: shell_exit(c.popen.returncode) for name, c in self.children.items()},
            "killed_after_grace": [name for name, c in self.children.items() if c.killed_after_grace],
            # processes a restart fault replaced: name, PID and how each ended (137: SIGKILL, as a shell says it)
            "replaced_processes": [{"name": c.name, "pid": c.pid, "exit_code": shell_exit(c.popen.poll())}
                                   for c in self.replaced],
            "faults": self.injector.fired if self.injector is not None else [],
            "faults_not_fired": self.injector.unfired if self.injector is not None else [],
            **pcc_fields(cfg, result),  # the PCC plant's arcs, stops and damping (none for the paper's plant)
        }
        if self.injector is not None and self.injector.fired:
            from concord.faults.suite import fault_outcomes

            extra["fault_outcomes"] = fault_outcomes(self.events, self.injector.fired, np.array(result["tips"]),
                                                     self.waypoints, cfg.gamma, result["dt"])
        if cfg.mode == "lockstep":
            extra["cmd_timeout"] = self.opts.cmd_timeout
        if result.get("start_missing") or result.get("start_without_leader"):
            extra["start_missing"] = list(result.get("start_missing") or [])  # held still from the start
            extra["start_without_leader"] = bool(result.get("start_without_leader"))
            extra["start_timeout"] = self.opts.start_timeout
        if cfg.mode == "realtime":
            extra["achieved_rate_hz"] = result["achieved_rate_hz"]
            extra["rate_hz"] = cfg.rate
            extra["time_scale"] = cfg.time_scale
            extra["stale_s"] = realtime_stale(self.opts.stale, cfg.rate)  # as the plant applies it
        if self.opts.rt_priority:  # the scheduling asked for, and what the plant's threads held at its end
            plant = stats.get("plant", {})
            extra["rt_priority"] = self.opts.rt_priority
            extra["plant_fifo_threads"] = [plant.get("fifo_threads"), plant.get("threads")]
        extra.update(self.recorder_fields(stats))
        ended = self._fault_of("recorder")
        if ended is not None and "recorder" in self.children:  # one note, with its counts or without them
            print(f"concord: note: fault {ended.get('spec')} ended the recorder at sim {ended.get('sim_time', 0.0):.2f}"
                  f" s ({exit_text(self.children['recorder'].popen.returncode)}): the recording ends there",
                  file=sys.stderr)
        summary = build_summary(
            segments=cfg.segments, gain=cfg.gain, dt=result["dt"], gamma=cfg.gamma,
            tips=np.array(result["tips"], dtype=float), waypoints=self.waypoints,
            p_final=np.array(result["p"], dtype=float), R_final=np.array(result["R"], dtype=float),
            initial_length=cfg.initial_length, mcap=str(self.opts.record) if self.opts.record else None,
            extra=extra,
        )
        stops = bus_stops(self.events)
        if stops:
            summary["bus_stops"] = stops
        gone = leader_gone(self.events)
        if gone is not None:  # the plant held the robot still from there to the end, for want of a leader
            summary["leader_gone"] = gone
        return with_target_changes(summary, target_changes(self.events), np.array(result["tips"]), cfg.gamma)


def shell_exit(code: int | None) -> int | None:
    """A child's exit code as a shell gives it (docs/design.md, "Defaults"): Popen's ``-9`` is 137, 128 + the
    signal that ended it."""
    return D.EXIT_SIGNAL - code if code is not None and code < 0 else code


def exit_text(code: int | None) -> str:
    """A child's exit as docs/design.md gives it: ``exit 137, killed by SIGKILL`` for one a signal ended (Popen's
    ``-9``: 128 + the signal), ``exit N`` otherwise."""
    if code is None:
        return "not ended"
    if code >= 0:
        return f"exit {code}"
    try:
        name = signal.Signals(-code).name
    except ValueError:
        name = f"signal {-code}"
    return f"exit {D.EXIT_SIGNAL - code}, killed by {name}"


def target_changes(events: list[tuple[int, object]]) -> list[dict]:
    """The targets the leader took over the bus during the run, each as its ``target`` event and the waypoint
    list its next ``waypoints`` events carried: ``{"tick", "sim_time", "waypoints": [[x, y, z], ...]}``.
    Each change's list is put together in place (bus_config/wire/waypoints.py); a part it refuses is left out."""
    from bus_config.wire.codec import BadMessage
    from bus_config.wire.waypoints import Announcements

    changes: list[tuple[dict, Announcements]] = []
    for _t, ev in sorted(events, key=lambda item: item[0]):
        if ev.source != "leader":  # type: ignore[attr-defined]
            continue
        if ev.kind == "target":  # type: ignore[attr-defined]
            changes.append(({"tick": ev.tick, "sim_time": ev.sim_time, "waypoints": None,  # type: ignore[attr-defined]
                             "sender": event_detail(ev).get("sender", "")}, Announcements()))
        elif ev.kind == "waypoints" and changes and '"repeated"' not in ev.detail:  # type: ignore[attr-defined]
            try:
                changes[-1][1].take(ev.detail)  # type: ignore[attr-defined]
            except BadMessage:
                pass
    for change, announced in changes:
        change["waypoints"] = announced.points or None
    return [change for change, _announced in changes if change["waypoints"]]




def bus_stops(events: list[tuple[int, object]]) -> list[dict]:
    """Every stop the plant took over the bus (``control`` events): ``{"tick", "sim_time", "sender"}``."""
    return [{"tick": ev.tick, "sim_time": ev.sim_time, "sender": event_detail(ev).get("sender", "")}  # type: ignore
            for _t, ev in sorted(events, key=lambda item: item[0])
            if ev.source == "plant" and ev.kind == "control"]  # type: ignore[attr-defined]


def leader_gone(events: list[tuple[int, object]]) -> dict | None:
    """The plant's last ``leader_lost`` with no ``leader_back`` after it, ``{"tick", "sim_time"}``: from there to
    the end the plant held the robot still (no term, no goal); None if the leader was there at the end."""
    gone = None
    for _t, ev in sorted(events, key=lambda item: item[0]):
        if ev.source != "plant":  # type: ignore[attr-defined]
            continue
        if ev.kind == "leader_lost" and gone is None:  # type: ignore[attr-defined]
            gone = {"tick": ev.tick, "sim_time": ev.sim_time}  # type: ignore[attr-defined]
        elif ev.kind == "leader_back":  # type: ignore[attr-defined]
            gone = None
    return gone


def with_target_changes(summary: dict, changes: list[dict], tips: np.ndarray, gamma: float) -> dict:
    """A run whose target changed over the bus is measured against the target in force at its end, and lists
    the changes (an operator's, or anyone's on an open bus: docs/secure.md)."""
    if not changes:
        return summary
    final = np.array(changes[-1]["waypoints"][-1], dtype=float)
    error = float(np.linalg.norm(tips[-1] - final))
    summary.update(target_changes=changes, final_target=final.tolist(), final_error=error, heading_for=None,
                   converged=bool(error < gamma and summary.get("status") in (None, "ok")),
                   scenario_target=summary.get("final_target"))
    return summary


def stop_if_interrupted(launcher: Launcher) -> None:
    """A run a stop signal came in (Ctrl-C, SIGTERM: the launcher took it and stopped its processes): the stop, raised
    again for the command that ran it (a benchmark then ends too, rather than count the run as one that failed),
    whatever else stopped the run or became of it."""
    from concord.cli.entry import EarlyStop

    if launcher.signalled is not None:  # a signal's, not a caller's own stop (bench ab's time limit)
        raise EarlyStop(launcher.signalled)


class ProgressView:
    """What the progress line says, from what the monitor session hears: the plant's tips (its tick, over the
    monitor's own link to the plant), the leader's terms (``|E|`` and the waypoint) and the plant's events: a
    ``stale`` segment is held still (no command within the timeout) until its ``rejoin``, ``join`` or ``death``.
    A segment back since a hold within the last ``D.HELD_WINDOW`` s is named as held lately, so that one held
    at every round and back at the next (a pair of agents whose link never came up) shows.  No bus, no clock and
    no lock: ``now`` is passed in, and :class:`Progress` feeds it one input at a time."""

    def __init__(self, dt: float, duration: float, waypoints: int = 1, plant_log: str = "the plant's log",
                 segments: int = 0, start_timeout: float = START_TIMEOUT, mode: str = "lockstep") -> None:
        self.dt, self.duration, self.waypoints, self.plant_log = dt, duration, waypoints, plant_log
        self.segments, self.start_timeout, self.mode = segments, start_timeout, mode
        self.tick, self.error, self.waypoint, self.term_heard = -1, float("nan"), 0, False
        self.dead: dict[int, float] = {}  # segment -> when its death event came (gone until it joins again)
        self.silent: set[int] = set()  # held still now, by the plant's events
        self.held: dict[int, float] = {}  # segment -> when the newest stale event named it
        self.why: dict[int, str] = {}  # segment -> why its first hold may not be its own (the stale event's detail)
        self.faulted: dict[int, str] = {}  # segment -> the spec of the launcher's fault acting on it now
        self._noted: set[int] = set()  # segments whose first hold has had its note

    def on_tip(self, tick: int) -> None:
        self.tick = max(self.tick, tick)

    def on_term(self, tick: int, error: float, waypoint: int) -> None:
        self.tick = max(self.tick, tick)
        self.error, self.waypoint, self.term_heard = error, waypoint, True

    def on_event(self, kind: str, segment: int, now: float, detail: dict | None = None) -> None:
        if segment <= 0:
            return
        if kind == "stale":
            self.silent.add(segment)
            self.held[segment] = now
            if segment not in self.why:  # its own fault first: its neighbours are silent because it is
                spec = self.faulted.get(segment)
                self.why[segment] = f"the fault {spec} acts on it" if spec else hold_reason(detail or {})
        elif kind in ("fault", "fault_end"):  # the launcher's: a segment's own fault explains its hold
            spec = (detail or {}).get("spec")
            if kind == "fault" and isinstance(spec, str):
                self.faulted[segment] = spec[:80]
            else:
                self.faulted.pop(segment, None)
        elif kind in ("rejoin", "join", "death"):
            self.silent.discard(segment)
            if kind != "rejoin":  # a new process, or none: a kill's fault (which has no end) acts on it no more
                self.faulted.pop(segment, None)
            if kind == "death":
                self.dead[segment] = now
            else:
                self.dead.pop(segment, None)

    def fraction(self) -> float:
        """How much of the run's sim time has passed, 0..1."""
        return min(1.0, max(self.tick, 0) * self.dt / self.duration) if self.duration > 0 else 1.0

    def held_now(self, now: float) -> tuple[list[int], list[int]]:
        """The segments held still now, and those back since a hold within the last ``D.HELD_WINDOW`` s."""
        lately = {i for i, at in self.held.items() if now - at <= D.HELD_WINDOW} - self.silent
        return sorted(self.silent), sorted(lately)

    def reached(self) -> dict | None:
        """Where the run had got, as last heard: its tick, sim time and, once the leader's term came, ``|E|`` and
        the waypoint (1-based) of its last term; None before the plant's first tick."""
        if self.tick < 0:
            return None
        out: dict = {"tick": self.tick, "sim_time": round(self.tick * self.dt, 9)}  # 0.3, not 0.30000000000000004
        if self.term_heard:
            out.update(error=self.error, waypoint=self.waypoint + 1)
        return out

    def line(self, now: float) -> str:
        """``tick 1200  t 12.00/40 s  held still: segment 3  |E| 1.2e-01 cm  waypoint 3/50`` (what matters
        first: a terminal's bar is cut at its width); a segment back since a hold of the last ``HELD_WINDOW`` s
        as ``held lately: segment 4``, a dead one as ``dead: segment 3``."""
        t = max(self.tick, 0) * self.dt
        still = "".join(f"  {what}: segment{'s' if len(which) > 1 else ''} {brief_list(which)[1:-1]}"
                        for what, which in zip(("held still", "held lately", "dead"),
                                               (*self.held_now(now), sorted(self.dead)), strict=True)
                        if which)  # a dead segment is held still by the plant until it joins again
        if self.tick < 0:
            started = "waiting for the plant's first tick"
        elif not self.term_heard:
            started = "no term heard from the leader yet"
        else:
            started = f"|E| {self.error:.3e} cm"
        where = f"  waypoint {self.waypoint + 1}/{self.waypoints}" if self.waypoints > 1 and self.term_heard else ""
        if self.segments and len(self.dead) >= self.segments:  # every agent gone
            if self.mode == "lockstep":  # the plant waits for one, then ends the run (plant/core.py _time_out)
                left = max(0.0, self.start_timeout - (now - max(self.dead.values())))
                still = (f"  no segment agent live: the run ends if none is back within {left:.0f} s "
                         f"(--start-timeout {self.start_timeout:g})")
            else:  # realtime: the ticks go on
                still = "  no segment agent live: the robot is held still until one joins"
        return f"tick {max(self.tick, 0)}  t {t:.2f}/{self.duration:g} s{still}  {started}{where}"

    def notes(self) -> list[str]:
        """Once for each segment the plant holds still for the first time: why, and where to read more."""
        new = sorted(set(self.held) - self._noted)
        self._noted.update(new)
        return [f"segment {i} held still: no command within the timeout ({self.why.get(i) or ''}"
                f"{'; ' if self.why.get(i) else ''}see {self.plant_log})" for i in new]


def hold_reason(detail: dict) -> str:
    """Why a segment the plant held still (its ``stale`` event's detail) may not be silent of itself: a neighbour
    silent too, whose state it may be waiting for (``neighbours_silent``), or the live end waiting for the leader's
    term (``waits_for_term``); "" when the detail says neither."""
    why = []
    given = detail.get("neighbours_silent")
    silent = [j for j in given if isinstance(j, int) and not isinstance(j, bool)] if isinstance(given, list) else []
    if silent:
        names = " and ".join(str(j) for j in silent)
        many = len(silent) > 1
        why.append(f"its neighbour{'s' if many else ''} {names} {'are' if many else 'is'} silent too: it may be "
                   f"waiting for {'their' if many else 'its'} state")
    if detail.get("waits_for_term") is True:
        why.append("the live end: it may be waiting for the leader's term")
    return "; ".join(why)


class Progress:
    """How the run goes (:class:`ProgressView`), fed by a monitor session on the bus.

    On a terminal a one-line bar redrawn in place (stdout); otherwise a line every ``D.PROGRESS_EVERY`` s
    on stderr, so that a log or a pipe shows the run moving and ``--json``'s last stdout line stays JSON. A
    segment's first hold is a note of its own line, at once. The view is fed on the subscriptions' threads and
    read on the main thread, under one lock.
    """

    def __init__(self, endpoint: str, robot: str, cfg: RunConfig, profile: str = "peer", tty: bool = True,
                 events: list | None = None, listen: list[str] | None = None, waypoints: int = 1,
                 plant_log: str = "the plant's log", start_timeout: float = START_TIMEOUT) -> None:
        from bus_config.transport.bus import Bus
        from bus_config.wire import codec

        self.tty = tty
        self.view = ProgressView(cfg.dt, cfg.duration, waypoints, plant_log, segments=cfg.segments,
                                 start_timeout=start_timeout, mode=cfg.mode)
        self.lock = threading.Lock()
        self.events = events if events is not None else []  # every event of the run: (receive ns, event)
        self.next_line = time.monotonic() + D.PROGRESS_EVERY
        self.bus = Bus.open(profile, listen=listen or [], connect=[endpoint], robot=robot, name="progress")
        view, lock = self.view, self.lock

        def on_tip(_key: str, payload: bytes) -> None:
            try:
                tick = codec.decode("tip", payload).tick
            except codec.BadMessage:
                return
            with lock:
                view.on_tip(tick)

        def on_term(_key: str, payload: bytes) -> None:
            try:
                msg = codec.decode("term", payload)
            except codec.BadMessage:
                return
            with lock:
                view.on_term(msg.tick, msg.error, msg.waypoint)

        def on_event(_key: str, payload: bytes) -> None:
            try:
                msg = codec.decode("event", payload)
            except codec.BadMessage:
                return
            with lock:
                self.events.append((time.time_ns(), msg))
                view.on_event(msg.kind, msg.segment, time.monotonic(),
                              event_detail(msg) if msg.kind in ("stale", "fault", "fault_end") else None)

        self.bus.subscribe(self.bus.keys.tip(), on_tip)
        self.bus.subscribe(self.bus.keys.term(), on_term)
        self.bus.subscribe(self.bus.keys.event(), on_event)

    def draw(self) -> None:
        with self.lock:
            notes, line, fraction = self.view.notes(), self.view.line(time.monotonic()), self.view.fraction()
        if self.tty:
            filled = int(D.PROGRESS_BAR * fraction)
            bar = f"[{'#' * filled}{'.' * (D.PROGRESS_BAR - filled)}] {line}"
            width = shutil.get_terminal_size().columns - 1  # a wrapped line would not be redrawn in place
            for note in notes:  # on a line of its own, above the bar
                sys.stdout.write(f"\r\x1b[Kconcord: {note}\n")
            sys.stdout.write(f"\r{bar[:width]}\x1b[K")  # cleared to the end: a shorter line leaves no tail
            sys.stdout.flush()
            return
        for note in notes:
            print(f"concord: {note}", file=sys.stderr, flush=True)
        if time.monotonic() >= self.next_line:
            self.next_line = time.monotonic() + D.PROGRESS_EVERY
            print(f"concord: {line}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.tty:
            self.draw()
            sys.stdout.write("\n")
        self.bus.close()
