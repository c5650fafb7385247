"""The docker-compose test, end to end, on a real Docker engine on this machine.

    python tests/docker/run_compose_test.py [--segments 5] [--keep-runs DIR]

(``tests/test_compose.py`` runs the same :func:`run`.)  Steps:

1. Docker: an engine must answer ``docker info``; the test installs and starts nothing
   (``.ci/provision-docker start`` provisions one; without it the test is skipped, saying so).
2. Images: the base ``concord-base:bookworm`` from Debian packages with debootstrap
   (only when that image does not exist yet: it is cached between runs); a wheelhouse
   of the core dependencies built on the host (cached under /var/cache/concord by a
   hash of the dependency list, copied to ./wheels); then ``docker-compose build``
   with ``BASE_IMAGE`` and ``WHEELHOUSE`` (no registry is reachable from a build here).
3. ``docker-compose up -d --scale segment=N`` in realtime mode with a point target.
4. Convergence is read from the recorder's MCAP in the mounted runs directory while
   it is being written (an incremental non-seeking read that stops at the torn last
   chunk), the tip channel decoded with ``bus_config.wire.codec``.
5. One segment container is killed (``docker kill``: SIGKILL, like a process kill).
   A second target is then sent to ``concord/<robot>/target`` from the host through
   the router's published port, and the remaining N-1 agents must bring the tip
   there: the kill is meaningful only because the tip has to move again afterwards.
   The killed container is started again, reclaims the freed slot, and a third
   target is reached with all N.
6. ``docker-compose down -v`` and the runs directory are removed in a ``finally``.

:func:`run_pcc` runs compose once more, in lockstep on the PCC plant (``CONCORD_PLANT=pcc`` to the plant and
every agent) with a robot description handed to the plant (``CONCORD_ROBOT_FILE``): the run ends by itself,
and its result and the agents' commands are what ``test_compose.py`` compares with ``concord sim``.

Why realtime: the plant's clock is the wall clock, so a container kill lands in a
run that keeps going at a fixed rate, the dead segment's command goes stale and is
held at zero, and "converged" means "within gamma and staying there" in wall time.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

BASE_IMAGE = "concord-base:bookworm"
IMAGE = "concord:compose-test"
CACHE = Path(os.environ.get("CONCORD_DOCKER_CACHE", "/var/cache/concord"))
TARGETS = ((-1.5, 3.5, 0.0), (-1.0, 3.8, 0.0), (-2.0, 3.0, 0.0))
RUN = "compose-test"  # the run directory under the mounted runs directory (CONCORD_RUN)
TOL = 0.01  # cm: the leader's gamma; "converged" = every tip sample of the last HOLD s within it
GAIN = 0.764  # the compose default K: |E(t)| = |E0| exp(-K t) (eq. 26)
HOLD = 1.0  # s
ROBOT = "arm"
PCC_RUN = "compose-pcc"
#: a robot description the PCC run takes from the runs directory (/runs in the plant's container): arcs that
#: taper, so that a run that ignored it (equal arcs of 1 cm) ends elsewhere
PCC_ROBOT = 'name = "taper5"\nlengths = [1.2, 1.1, 1.0, 0.9, 0.8]\nbase = "clamped"\n'
PCC_DURATION = 10.0  # sim s: 1 000 lockstep ticks

Log = Callable[[str], None]
T = TypeVar("T")


class Skip(Exception):  # noqa: N818 - a test outcome, not an error
    """The test cannot run on this machine (not root, or apt cannot install Docker)."""


def _log(msg: str) -> None:
    print(f"[compose-test {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def sh(cmd: list[str], *, check: bool = True, timeout: float = 1800, env: dict | None = None,
       input: bytes | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``cmd``; on failure raise with its output."""
    proc = subprocess.run(cmd, capture_output=True, timeout=timeout, env=env, input=input, cwd=cwd)
    if check and proc.returncode != 0:
        out = (proc.stdout + proc.stderr).decode(errors="replace")[-4000:]
        raise RuntimeError(f"{' '.join(cmd)} failed with exit code {proc.returncode}:\n{out}")
    return proc


# ============================================================================ 1. the engine


def require_engine() -> None:
    """The test uses an engine and never installs one: without it, the reason to skip, in one line."""
    if shutil.which("docker") is None or shutil.which("docker-compose") is None:
        raise Skip("no docker / docker-compose on PATH (.ci/provision-docker start installs and starts them)")
    if not docker_ok():
        raise Skip("no Docker engine answers `docker info` (.ci/provision-docker start starts one)")


def docker_ok() -> bool:
    try:
        return sh(["docker", "info"], check=False, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


# ============================================================================ 2. images


def image_exists(name: str) -> bool:
    return sh(["docker", "image", "inspect", name], check=False, timeout=60).returncode == 0


def ensure_base_image(log: Log = _log) -> float:
    """``concord-base:bookworm`` from debootstrap, unless it exists; returns seconds spent."""
    if image_exists(BASE_IMAGE):
        return 0.0
    if shutil.which("debootstrap") is None:
        raise Skip(f"no {BASE_IMAGE} image and no debootstrap to build it (.ci/provision-docker start builds it)")
    t0 = time.monotonic()
    rootfs = Path(tempfile.mkdtemp(prefix="concord-rootfs-", dir="/var/tmp"))
    try:
        log(f"debootstrap bookworm into {rootfs} (cached afterwards as {BASE_IMAGE})")
        sh(["debootstrap", "--variant=minbase", "--include=python3,python3-venv,python3-pip", "bookworm",
            str(rootfs), "http://deb.debian.org/debian"], timeout=3600)
        shutil.rmtree(rootfs / "var/cache/apt/archives", ignore_errors=True)
        (rootfs / "var/cache/apt/archives/partial").mkdir(parents=True, exist_ok=True)
        shutil.rmtree(rootfs / "var/lib/apt/lists", ignore_errors=True)
        (rootfs / "var/lib/apt/lists").mkdir(parents=True, exist_ok=True)
        log(f"docker import {BASE_IMAGE}")
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        imp = subprocess.run(["docker", "import", "-", BASE_IMAGE], stdin=tar.stdout, capture_output=True,
                             timeout=1800)
        tar.stdout.close()  # type: ignore[union-attr]
        if tar.wait() != 0 or imp.returncode != 0:
            raise RuntimeError(f"docker import failed: {imp.stderr.decode(errors='replace')[-2000:]}")
    finally:
        shutil.rmtree(rootfs, ignore_errors=True)
    return time.monotonic() - t0


def core_requirements() -> list[str]:
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return ["setuptools>=68", *project["dependencies"]]


def ensure_wheelhouse(log: Log = _log) -> float:
    """Wheels of the core dependencies, built on the host, in ./wheels; returns seconds spent."""
    if sys.version_info[:2] != (3, 11):
        raise RuntimeError(f"the wheelhouse is built with the host's Python, which must be 3.11 like the "
                           f"image's Debian python3; this is {sys.version.split()[0]}")
    t0 = time.monotonic()
    reqs = core_requirements()
    key = hashlib.sha256("\n".join([sys.version.split()[0], *reqs]).encode()).hexdigest()[:16]
    cached = CACHE / f"wheelhouse-{key}"
    if not (cached / "DONE").exists():
        log(f"pip wheel of the core dependencies into {cached}")
        tmp = Path(tempfile.mkdtemp(prefix="wheelhouse-", dir=CACHE if CACHE.exists() else None))
        CACHE.mkdir(parents=True, exist_ok=True)
        sh([sys.executable, "-m", "pip", "wheel", "--quiet", "--wheel-dir", str(tmp), *reqs], timeout=1800)
        (tmp / "DONE").write_text("\n".join(reqs))
        for old in CACHE.glob("wheelhouse-*"):  # other dependency lists: stale (not the one just built)
            if old != tmp:
                shutil.rmtree(old, ignore_errors=True)
        shutil.move(str(tmp), str(cached))
    target = ROOT / "wheels"
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(cached, target, ignore=shutil.ignore_patterns("DONE"))
    return time.monotonic() - t0


# ============================================================================ 4. reading the recording


class McapTail:
    """Reads an MCAP file that is still being written, a little more on every :meth:`poll`.

    mcap's non-seeking StreamReader runs over the bytes after the last complete
    record read so far; a torn record at the end (the open chunk) ends the poll
    and is read again next time.  Complete files are read the same way.
    """

    MAGIC = b"\x89MCAP0\r\n"

    def __init__(self, path: Path) -> None:
        self.path = path
        self.pos = 0
        self.channels: dict[int, str] = {}
        self.messages = 0

    def poll(self) -> list[tuple[str, int, bytes]]:
        """New ``(topic, log_time_ns, data)`` since the last poll."""
        from mcap.records import Channel, Message
        from mcap.stream_reader import StreamReader

        try:
            with open(self.path, "rb") as f:
                f.seek(self.pos)
                data = f.read()
        except FileNotFoundError:
            return []
        base = self.pos
        if base == 0:
            if len(data) < len(self.MAGIC):
                return []
            if not data.startswith(self.MAGIC):
                raise ValueError(f"{self.path} is not an MCAP file")
            data, base = data[len(self.MAGIC):], len(self.MAGIC)
            self.pos = base
        bio = io.BytesIO(data)
        out: list[tuple[str, int, bytes]] = []
        try:
            for record in StreamReader(bio, skip_magic=True).records:
                if isinstance(record, Channel):
                    self.channels[record.id] = record.topic
                elif isinstance(record, Message):
                    out.append((self.channels.get(record.channel_id, "?"), record.log_time, record.data))
                self.pos = base + bio.tell()
        except Exception:  # the torn end of a file still being written (EndOfFile, struct.error, ...)
            pass
        self.messages += len(out)
        return out


class Recording:
    """Tip samples and events of one robot from a :class:`McapTail`."""

    def __init__(self, path: Path, robot: str = ROBOT) -> None:
        from bus_config.wire import keys

        self.tail = McapTail(path)
        self.tip_topic = keys.Keys(robot).tip()
        self.event_topic = keys.Keys(robot).event()
        self.tips: list[tuple[int, tuple[float, float, float]]] = []  # (log_time ns, tip)
        self.sim_times: list[float] = []  # the plant's sim time of each tip sample
        self.events: list[tuple[int, object]] = []  # (log_time ns, Event)

    def poll(self) -> None:
        from bus_config.wire import codec

        for topic, log_time, data in self.tail.poll():
            try:
                if topic == self.tip_topic:
                    msg = codec.decode("tip", data)
                    if msg.stage == 0:
                        self.tips.append((log_time, tuple(msg.tip)))
                        self.sim_times.append(msg.sim_time)
                elif topic == self.event_topic:
                    self.events.append((log_time, codec.decode("event", data)))
            except codec.BadMessage:
                continue

    def event(self, kind: str, after: int = 0, segment: int | None = None, source: str | None = None):
        for t, e in self.events:
            if t >= after and e.kind == kind and (segment is None or e.segment == segment) \
                    and (source is None or e.source == source):
                return t, e
        return None

    def errors_since(self, t0: int, target: tuple[float, float, float]) -> list[tuple[int, float, float]]:
        """``(log_time ns, |tip - target|, sim_time)`` of the tip samples received from ``t0`` on."""
        return [(t, math.dist(tip, target), st) for (t, tip), st in zip(self.tips, self.sim_times, strict=True)
                if t >= t0]

    def holds(self, t0: int, t1: int) -> int:
        """How many times, between log times ``t0`` and ``t1``, the plant held a segment still: a command gone
        stale (a loaded machine's late agent), or the leader lost."""
        return sum(1 for t, e in self.events if t0 <= t <= t1 and e.source == "plant"
                   and e.kind in ("stale", "leader_lost"))

    def wait_event(self, kind: str, timeout: float, **kw) -> tuple[int, object]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            found = self.event(kind, **kw)
            if found is not None:
                return found
            time.sleep(0.2)
        raise AssertionError(f"no {kind!r} event {kw} in {self.tail.path} within {timeout:.0f}s "
                             f"({len(self.events)} events, {len(self.tips)} tips read)")

    def wait_converged(self, target: tuple[float, float, float], since: int, timeout: float,
                       tol: float = TOL, hold: float = HOLD) -> dict:
        """Wait until every tip sample of the last ``hold`` wall s (after ``since``) is within ``tol`` of ``target``.

        ``time_to_converge`` is in the plant's sim time (a loaded machine slows the
        realtime plant's clock, not the law), from the first sample after ``since``
        to the one from which on every sample is within ``tol``.
        """
        t_start = time.monotonic()
        hold_ns = int(hold * 1e9)
        while time.monotonic() - t_start < timeout:
            self.poll()
            errs = self.errors_since(since, target)
            if errs and errs[-1][0] - errs[0][0] >= hold_ns:
                last = errs[-1][0]
                window = [e for t, e, _ in errs if t >= last - hold_ns]
                if max(window) < tol:
                    k = len(errs)
                    while k > 0 and errs[k - 1][1] < tol:
                        k -= 1
                    first_in = errs[k][2]  # from here on every sample is within tol
                    return {"initial_error": errs[0][1], "final_error": errs[-1][1],
                            "time_to_converge": first_in - errs[0][2], "samples": len(errs),
                            "wall_time": (errs[k][0] - errs[0][0]) / 1e9,
                            "eq26_time": math.log(errs[0][1] / tol) / GAIN,
                            "holds": self.holds(errs[0][0], errs[k][0])}
            time.sleep(0.3)
        errs = self.errors_since(since, target)
        tail = [e for t, e, _ in errs if errs and t >= errs[-1][0] - hold_ns]
        raise AssertionError(f"no convergence to {target} within {timeout:.0f}s: {len(errs)} samples, "
                             f"last error {errs[-1][1] if errs else None}, worst of the last {hold:g} s "
                             f"{max(tail) if tail else None}, below tol first at "
                             f"{next((st for _t, e, st in errs if e < tol), None)} s sim, "
                             f"{self.holds(errs[0][0], errs[-1][0]) if errs else 0} holds")


# ============================================================================ 3, 5, 6. compose


def mcap_complete(path: Path) -> bool:
    """Whether ``path`` is a finished MCAP file: the seeking reader finds its summary."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:
        return False
    return summary is not None and bool(summary.statistics and summary.statistics.message_count)


def compose_command() -> list[str]:
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return ["docker", "compose"]


class Compose:
    """One compose project (its own name, runs directory, router port)."""

    def __init__(self, segments: int, runs: Path, port: int, log: Log = _log,
                 settings: dict[str, str] | None = None) -> None:
        self.segments = segments
        self.runs = runs
        self.port = port
        self.log = log
        self.project = f"concordtest{os.getpid()}"
        self.env_file = runs.parent / "compose.env"
        self.env_file.write_text("")  # no user .env leaks into the test
        self.env = {
            **os.environ,
            "CONCORD_IMAGE": IMAGE, "CONCORD_BASE_IMAGE": BASE_IMAGE, "CONCORD_WHEELHOUSE": "wheels",
            "CONCORD_SEGMENTS": str(segments), "CONCORD_MODE": "realtime", "CONCORD_DURATION": "3600",
            "CONCORD_TARGET": ",".join(map(str, TARGETS[0])), "CONCORD_RUNS": str(runs),
            "CONCORD_ROUTER_PORT": str(port), "CONCORD_ROUTER_BIND": "127.0.0.1", "CONCORD_ROBOT": ROBOT,
            "CONCORD_RUN": RUN,
            # the paper's law, whose realtime loop has the closed-form bound test_compose.py asserts
            "CONCORD_SHAPE": "free",
            **(settings or {}),
        }

    def __call__(self, *args: str, timeout: float = 1800, check: bool = True) -> subprocess.CompletedProcess:
        cmd = [*compose_command(), "--project-name", self.project, "--project-directory", str(ROOT),
               "--file", str(ROOT / "docker-compose.yml"), "--env-file", str(self.env_file), *args]
        return sh(cmd, env=self.env, timeout=timeout, check=check, cwd=ROOT)

    def containers(self, service: str) -> list[str]:
        out = self("ps", "-q", service).stdout.decode().split()
        return [c for c in out if c]

    def logs(self, container: str, since_ns: int | None = None) -> str:
        """The container's output (``since_ns``: only what it wrote from that Unix time on, in ns)."""
        since = [] if since_ns is None else ["--since", f"{since_ns / 1e9:.3f}"]
        proc = sh(["docker", "logs", *since, container], check=False, timeout=60)
        return (proc.stdout + proc.stderr).decode(errors="replace")

    def slot_of(self, container: str, since_ns: int | None = None) -> int | None:
        """The slot the container's agent last claimed (``since_ns``: in what it wrote from then on)."""
        for line in reversed(self.logs(container, since_ns).splitlines()):
            if "claimed slot" in line:
                return int(line.split("claimed slot")[1].split()[0])
        return None

    def wait_slots(self, timeout: float) -> dict[str, int]:
        deadline = time.monotonic() + timeout
        slots: dict[str, int | None] = {}
        while time.monotonic() < deadline:
            slots = {c: self.slot_of(c) for c in self.containers("segment")}
            if len(slots) == self.segments and all(slots.values()):
                return slots  # type: ignore[return-value]
            time.sleep(0.5)
        raise AssertionError(f"the segment containers did not all claim a slot: {slots}")

    def tail_logs(self) -> str:
        proc = self("logs", "--no-color", "--tail", "40", check=False, timeout=120)
        return (proc.stdout + proc.stderr).decode(errors="replace")[-12000:]

    def down(self) -> None:
        self("down", "-v", "--remove-orphans", "--timeout", "5", check=False, timeout=300)


def send_target(port: int, target: tuple[float, float, float], taken: Callable[[], T], robot: str = ROBOT) -> T:
    """Publish a point target on ``concord/<robot>/target`` through the router's published port, and keep the
    session open until ``taken()`` (which waits for the leader's word that it took the target) returns."""
    from bus_config.transport.bus import Bus
    from bus_config.wire import codec, keys

    bus = Bus.open("client", connect=[f"tcp/127.0.0.1:{port}"], robot=robot, name="compose-test")
    try:
        pub = bus.publisher(keys.Keys(robot).target())
        if not pub.wait_matching(10.0):
            raise AssertionError("no subscriber of the target key (the leader) is reachable through the router")
        pub(codec.encode_target([target], sender="compose-test"))
        return taken()
    finally:
        bus.close()


def run(segments: int = 5, log: Log = _log, keep_runs: Path | None = None) -> dict:
    """The whole test; returns timings and results (raises AssertionError on failure, Skip if it cannot run)."""
    timings: dict[str, float] = {}
    results: dict[str, object] = {"segments": segments}
    t_all = time.monotonic()
    require_engine()
    timings["base_image"] = ensure_base_image(log)
    timings["wheelhouse"] = ensure_wheelhouse(log)
    _compose_run(segments, log, keep_runs, timings, results)
    timings["total"] = time.monotonic() - t_all
    assert results["leftover_containers"] == 0 and results["leftover_networks"] == 0, results
    assert results["mcap_complete"], ("the recorder did not finish its MCAP on SIGTERM; its log:\n"
                                      f"{results.get('recorder_log')}")
    for phase in ("first", "second_with_one_killed", "third_after_reclaim"):
        r = results[phase]
        # In sim time the tip error decays like eq. 26 with the compose default gain: measured within
        # 0.1 s of ln(|E0|/gamma)/K when every command was fresh. A segment held still (its command older
        # than CONCORD_STALE, as on a loaded machine) moves nothing for that while, and no bound on the time
        # holds then: the phase is checked only for convergence and the lower bound of test_compose.py.
        if r["holds"] == 0:
            assert r["time_to_converge"] < 1.5 * r["eq26_time"] + 2, (phase, r)
        else:
            log(f"{phase}: the plant held a segment still {r['holds']} times; the time to converge is not bounded")
    return {"timings": timings, "results": results}


def _compose_run(segments: int, log: Log, keep_runs: Path | None, timings: dict, results: dict) -> None:
    """Steps 2 (the compose build) to 6 on an answering engine; fills ``timings`` and ``results``."""
    from bus_config.transport.session import free_port

    work = Path(tempfile.mkdtemp(prefix="concord-compose-"))
    runs = work / "runs"
    runs.mkdir()
    compose = Compose(segments, runs, free_port(), log)
    try:
        t0 = time.monotonic()
        log(f"docker-compose build ({IMAGE} from {BASE_IMAGE} and ./wheels)")
        compose("build", "router")
        timings["image_build"] = time.monotonic() - t0

        t0 = time.monotonic()
        log(f"docker-compose up -d --scale segment={segments} (project {compose.project}, runs in {runs})")
        compose("up", "-d", "--no-build", "--scale", f"segment={segments}", timeout=600)
        rec = Recording(runs / RUN / "run.mcap")
        start_t, _ = rec.wait_event("start", timeout=120, source="plant")
        timings["up_to_start"] = time.monotonic() - t0
        incomplete = rec.event("start_incomplete")
        assert incomplete is None, f"the plant started without every slot: {incomplete[1].detail}"
        slots = compose.wait_slots(60)
        assert sorted(slots.values()) == list(range(1, segments + 1)), slots
        results["slots"] = sorted(slots.values())

        t0 = time.monotonic()
        first = rec.wait_converged(TARGETS[0], start_t, timeout=120)
        timings["converge_first_target"] = time.monotonic() - t0
        results["first"] = first
        log(f"converged to {TARGETS[0]}: {first}")

        victim_slot = (segments + 1) // 2  # the middle one: both neighbours must drop it
        victim = next(c for c, i in slots.items() if i == victim_slot)
        t0 = time.monotonic()
        log(f"docker kill {victim[:12]} (slot {victim_slot})")
        sh(["docker", "kill", victim], timeout=60)
        kill_ns = time.time_ns()
        rec.wait_event("death", timeout=30, after=kill_ns - 2_000_000_000, segment=victim_slot, source="plant")
        target_t, _ = send_target(compose.port, TARGETS[1], lambda: rec.wait_event(
            "target", timeout=30, after=kill_ns - 2_000_000_000, source="leader"))
        second = rec.wait_converged(TARGETS[1], target_t, timeout=120)
        timings["kill_and_converge_second_target"] = time.monotonic() - t0
        results["second_with_one_killed"] = second
        log(f"with slot {victim_slot} killed, converged to {TARGETS[1]}: {second}")

        t0 = time.monotonic()
        log(f"docker start {victim[:12]}: it must reclaim slot {victim_slot}")
        restart_ns = time.time_ns()
        sh(["docker", "start", victim], timeout=60)
        rec.wait_event("join", timeout=60, after=restart_ns - 1_000_000_000, segment=victim_slot, source="plant")
        # claimed by the restarted process: only its own output counts (the killed one's said the same slot)
        assert compose.slot_of(victim, since_ns=restart_ns) == victim_slot
        target_t, _ = send_target(compose.port, TARGETS[2], lambda: rec.wait_event(
            "target", timeout=30, after=restart_ns, source="leader"))
        third = rec.wait_converged(TARGETS[2], target_t, timeout=120)
        timings["reclaim_and_converge_third_target"] = time.monotonic() - t0
        results["third_after_reclaim"] = third
        log(f"slot {victim_slot} reclaimed, converged to {TARGETS[2]}: {third}")
        results["mcap_messages_read"] = rec.tail.messages

        # The plant ends its run on SIGTERM: its log has shown progress, its last line and its result say
        # how the run ended, measured against the leader's last target (the plant heard its waypoints).
        compose("stop", "--timeout", "20", "plant", timeout=120)
        plant_log = compose.logs(compose.containers("plant")[0])
        result = json.loads((runs / RUN / "plant_result.json").read_text())
        results["plant_end"] = {k: result.get(k) for k in ("status", "final_target", "final_error", "converged")}
        results["plant_end"]["tip_error"] = math.dist(result["tips"][-1], TARGETS[2])
        results["plant_end"]["progress_lines"] = sum("to the last waypoint" in ln for ln in plant_log.splitlines())
        results["plant_end"]["end_line"] = next((ln for ln in plant_log.splitlines() if "run end:" in ln), None)
        # The recorder finishes its MCAP on SIGTERM (as docker-compose down sends it)
        recorder = compose.containers("recorder")
        compose("stop", "--timeout", "20", "recorder", timeout=120)
        results["recorder_log"] = compose.logs(recorder[0])[-3000:] if recorder else "(no recorder container)"
    except BaseException:
        log("FAILED; the last container logs:\n" + compose.tail_logs())
        raise
    finally:
        t0 = time.monotonic()
        compose.down()
        timings["down"] = time.monotonic() - t0
        results["mcap_complete"] = mcap_complete(runs / RUN / "run.mcap")
        if keep_runs is not None:
            shutil.copytree(runs, keep_runs, dirs_exist_ok=True)
        shutil.rmtree(work, ignore_errors=True)
        leftovers = sh(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={compose.project}"],
                       check=False, timeout=60).stdout.decode().split()
        networks = sh(["docker", "network", "ls", "-q", "--filter", f"name={compose.project}"],
                      check=False, timeout=60).stdout.decode().split()
        results["leftover_containers"] = len(leftovers)
        results["leftover_networks"] = len(networks)
        # each build of the test image leaves the one it replaced untagged (some 500 MB a run)
        sh(["docker", "image", "prune", "-f"], check=False, timeout=300)


def run_pcc(segments: int = 5, log: Log = _log) -> dict:
    """Compose in lockstep on the PCC plant, a robot description given to the plant: the plant's result (its
    status, stale rounds, last tip) and how many of the recorded commands carry the PCC arc's rates."""
    from bus_config.transport.session import free_port
    from bus_config.wire import codec
    from recorder.mcap_read import read_messages

    require_engine()
    ensure_base_image(log)
    ensure_wheelhouse(log)
    work = Path(tempfile.mkdtemp(prefix="concord-compose-pcc-"))
    runs = work / "runs"
    runs.mkdir()
    (runs / "taper5.toml").write_text(PCC_ROBOT)
    settings = {"CONCORD_PLANT": "pcc", "CONCORD_MODE": "lockstep", "CONCORD_DURATION": f"{PCC_DURATION:g}",
                "CONCORD_ROBOT_FILE": "/runs/taper5.toml", "CONCORD_RUN": PCC_RUN,
                "CONCORD_CMD_TIMEOUT": "30"}  # no round held for a slow container: the run is the simulation's
    compose = Compose(segments, runs, free_port(), log, settings)
    results: dict[str, object] = {}
    try:
        compose("build", "router")
        log(f"docker-compose up -d --scale segment={segments}: the PCC plant in lockstep for {PCC_DURATION:g} s")
        compose("up", "-d", "--no-build", "--scale", f"segment={segments}", timeout=600)
        (plant,) = compose.containers("plant")
        sh(["docker", "wait", plant], timeout=600)  # the lockstep run ends by itself, its result written
        result = json.loads((runs / PCC_RUN / "plant_result.json").read_text())
        results.update({k: result.get(k) for k in ("status", "stale_rounds", "final_error", "converged")})
        results["ticks"], results["last_tip"] = len(result["tips"]) - 1, result["tips"][-1]
        compose("stop", "--timeout", "20", "recorder", timeout=120)
        cmds = pcc = 0
        for channel, *_times, data in read_messages(runs / PCC_RUN / "run.mcap", kinds=("cmd",)):
            msg = codec.decode("cmd", data, index=channel.index)
            cmds += 1
            pcc += msg.HasField("length_rate")
        results["cmds"], results["pcc_cmds"] = cmds, pcc
    except BaseException:
        log("FAILED; the last container logs:\n" + compose.tail_logs())
        raise
    finally:
        compose.down()
        shutil.rmtree(work, ignore_errors=True)
        leftovers = sh(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={compose.project}"],
                       check=False, timeout=60).stdout.decode().split()
        results["leftover_containers"] = len(leftovers)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=5)
    parser.add_argument("--keep-runs", type=Path, help="copy the runs directory (run.mcap, plant_result.json) here")
    args = parser.parse_args(argv)
    try:
        out = run(args.segments, keep_runs=args.keep_runs)
    except Skip as exc:
        print(f"SKIPPED: {exc}")
        return 0
    print(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
