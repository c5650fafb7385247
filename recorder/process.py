"""The recorder process: every bus message of one robot into MCAP, optionally live to Rerun.

It subscribes to ``concord/<robot>/**`` and then declares the liveliness
token ``concord/<robot>/recorder/alive`` (with ``--expect-segments N
--expect-leader``: once it has seen the tokens of agents 1..N and the leader,
i.e. once every publisher knows of its subscription).  A plant started with
``--wait-recorder`` waits for that token before tick 0.  The zenoh callback
only stamps the receive time and queues the sample; the main thread writes:

* every payload verbatim, one MCAP channel per key, protobuf schema of its kind;
  log_time = receive time, publish_time = the message's sim time (or its
  tick's), sequence = per-channel count;
* every ``--scene-every``-th tick a ``foxglove.SceneUpdate`` on ``/scene``;
* with ``--rerun``, the entities of :mod:`recorder.rerun_view`.

Chunks close every ``--flush-interval`` s, so a SIGKILL loses at most that
much; SIGTERM drains the queue and writes the summary.  A malformed payload is
recorded all the same, and counted.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from bus_config.node.args import ProcessArgumentParser
from bus_config.node.files import keep_earlier
from bus_config.node.guards import RejectCounter
from bus_config.node.logs import setup_logging
from bus_config.node.proc import StopFlag, emit_stats
from bus_config.transport.bus import Bus
from bus_config.transport.session import add_bus_arguments
from bus_config.wire.codec import BadMessage
from recorder import RERUN_MISSING, rerun_missing
from recorder.mcap_out import CHUNK_SIZE, FLUSH_INTERVAL, SCENE_TOPIC, ChannelInfo, McapLog
from recorder.messages import parse
from recorder.scene import SCENE_SCHEMA, SceneBuilder, scene_schema_bytes

RECORDER_ALIVE = "recorder/alive"
VIEW_KINDS = frozenset(("sense", "tip", "term", "event"))
SIM_TIMED = frozenset(("sense", "tip"))
TICK_TIMED = frozenset(("state", "cmd", "term"))
VIEW_INTERVAL = 0.1  # s between live Rerun batches
SETTLE = 0.1  # s of silence awaited after SIGTERM before the session closes
MAX_SETTLE = 1.0
# s; a stuck undeclare once cost a run its MCAP summary and the recorder's figures. Short: docker-compose
# down stops the router beside the recorder and gives each container 5 s before SIGKILL (the compose test
# once found the MCAP unfinished), and settling takes up to MAX_SETTLE before it.
UNDECLARE_TIMEOUT = 1.0
TICK_MEMORY = 4096  # ticks whose sim time is remembered for the tick-only messages
STOP_GRACE_S = 120.0  # after SIGTERM, room to finish a long MCAP (the launcher waits 60 s) before the backstop
MAX_NS = 2**63 - 1  # MCAP times are uint64 ns; a hostile sim time (NaN, inf, negative, huge) falls back


def _ns(seconds: float, fallback: int) -> int:
    """``seconds`` as integer ns, or ``fallback`` when that is not a time an MCAP can hold."""
    t = seconds * 1e9
    return round(t) if 0.0 <= t <= MAX_NS else fallback  # NaN fails both comparisons


def recorder_token(robot: str) -> str:
    """``concord/<robot>/recorder/alive``."""
    return f"concord/{robot}/{RECORDER_ALIVE}"


class Recorder:
    """Queue on the zenoh thread, MCAP / scene / Rerun on the main thread."""

    def __init__(self, args: argparse.Namespace, log: Any) -> None:
        self.args, self.log = args, log
        self.queue: deque[tuple[int, str, bytes]] = deque()
        self.mcap: McapLog | None = None
        if args.out:
            kept = keep_earlier(args.out)
            if kept:
                log.warning("%s held an earlier recording: kept as %s", args.out, kept)
            self.mcap = McapLog(args.out, chunk_size=args.chunk_size, flush_interval=args.flush_interval,
                                compression=args.compression)
        self.scene: SceneBuilder | None = None
        self.scene_channel: ChannelInfo | None = None
        if self.mcap is not None and args.scene_every > 0:
            self.scene = SceneBuilder(args.scene_every)
            sid = self.mcap.foreign_schema_id(SCENE_SCHEMA, scene_schema_bytes())
            self.scene_channel = self.mcap.add_channel(SCENE_TOPIC, sid, {"derived": "recorder"})
        self.view: Any = None
        self.rerun_stream: Any = None
        self.rerun_error: str | None = None  # what went wrong with the live stream, for the run's summary
        self.file_error: str | None = None  # why the MCAP stopped early (a full disk), for the run's summary
        if args.rerun:
            from recorder.rerun_view import RerunView, open_stream

            self.rerun_stream = open_stream(args.rerun)
            self.view = RerunView(self.rerun_stream, every=args.rerun_every)
        self.channels: dict[str, ChannelInfo] = {}
        self.counts: dict[str, int] = {}
        self.malformed = RejectCounter(log, name="recorder: malformed (recorded anyway)")
        self.unknown = 0
        self.tick_ns: dict[int, int] = {}
        self.dt: float | None = None
        self.max_backlog = 0
        self.last_rx = time.monotonic()
        self.received = 0
        self.bus: Bus | None = None
        self._next_view = time.monotonic() + VIEW_INTERVAL

    # ------------------------------------------------------------------ zenoh thread

    def attach(self, bus: Bus) -> None:
        """Subscribe to the robot's keys (the token follows in :meth:`await_peers`)."""
        self.bus = bus
        append, now = self.queue.append, time.time_ns

        def on_sample(key: str, payload: bytes) -> None:
            append((now(), key, payload))

        bus.subscribe(bus.keys.all(), on_sample)

    def await_peers(self, segments: int, leader: bool, timeout: float, stop: StopFlag) -> list[str]:
        """Declare the token once the liveliness tokens of agents 1..``segments`` (and the leader) are seen.

        Peers route peer to peer: a token seen here came over a link to its owner, and that link carried
        this recorder's subscription to the owner too.  So a plant that waits for this token starts
        tick 0 only when every publisher knows the recorder.  Returns what was still missing at the timeout.
        """
        assert self.bus is not None
        seen: set[str] = set()
        lock = threading.Lock()

        def on_token(key: str, alive: bool) -> None:
            with lock:
                (seen.add if alive else seen.discard)(key)

        want = {self.bus.keys.alive(i) for i in range(1, segments + 1)}
        if leader:
            want.add(f"concord/{self.bus.robot}/leader/alive")
        if want:
            self.bus.watch_liveliness(f"concord/{self.bus.robot}/**", on_token)
        deadline = time.monotonic() + timeout
        missing: set[str] = set()
        while not stop:
            with lock:
                missing = want - seen
            if not missing or time.monotonic() > deadline:
                break
            if not self.drain():
                stop.wait(0.005)
            self.housekeeping()
        if missing:
            self.log.warning("declaring the recorder token without having seen %s", sorted(missing))
        self.bus.declare_token(recorder_token(self.bus.robot))
        return sorted(missing)

    # ------------------------------------------------------------------ main thread

    def _channel(self, key: str) -> ChannelInfo:
        if self.mcap is not None:
            info = self.mcap.channel(key)
        else:
            from bus_config.wire.keys import parse as parse_key

            try:
                _r, kind, index = parse_key(key)
            except ValueError:
                kind, index = None, None
            info = ChannelInfo(len(self.channels) + 1, key, kind, index)
        if info.kind is None:
            self.log.warning("recording %s without a schema: not a concord message key", key)
        self.channels[key] = info
        return info

    def handle(self, log_time: int, key: str, payload: bytes) -> None:
        """File one received sample."""
        info = self.channels.get(key) or self._channel(key)
        kind = info.kind
        pub = log_time
        msg = None
        if kind is None:
            self.unknown += 1
        else:
            try:
                msg = parse(kind, payload, info.index, self.args.validate)
            except BadMessage as exc:
                self.malformed.reject(exc.reason, f"{key}: {exc}")
            if msg is not None:
                if kind in SIM_TIMED:
                    pub = _ns(msg.sim_time, log_time)
                    if msg.tick not in self.tick_ns:
                        self.tick_ns[msg.tick] = pub
                        if self.dt is None and msg.tick > 0 and 0.0 < msg.sim_time / msg.tick < 1e9:
                            self.dt = msg.sim_time / msg.tick
                        if len(self.tick_ns) > TICK_MEMORY:
                            self._forget_ticks()
                elif kind in TICK_TIMED:
                    pub = self._tick_time(msg.tick, log_time)
                elif kind == "event":
                    pub = _ns(msg.sim_time, log_time) if msg.sim_time else self._tick_time(msg.tick, log_time)
        if self.mcap is not None:
            try:
                self.mcap.write(info, payload, log_time, pub)
            except OSError as exc:  # (the sample is counted: write counts before it writes)
                self._file_failed(exc)
        else:
            info.count += 1
        if msg is not None and kind in VIEW_KINDS:
            try:  # the drawings must never stop the recording, whatever a message holds
                if self.scene is not None:
                    scene = self.scene.add(kind, msg)
                    if scene is not None:
                        self._write_scene(scene, log_time)
                if self.view is not None:
                    self.view.add(kind, msg)
            except Exception as exc:
                self.malformed.reject("view", f"{key}: {type(exc).__name__}: {exc}")

    def _tick_time(self, tick: int, log_time: int) -> int:
        """The sim time of ``tick`` in ns: as the plant stamped it, else ``tick * dt``, else ``log_time``."""
        t = self.tick_ns.get(tick)
        if t is not None:
            return t
        if tick == 0:
            return 0
        return _ns(tick * self.dt, log_time) if self.dt is not None else log_time

    def _forget_ticks(self) -> None:
        keep = sorted(self.tick_ns)[-TICK_MEMORY // 2 :]
        self.tick_ns = {t: self.tick_ns[t] for t in keep}

    def _write_scene(self, scene: tuple[int, float, bytes], log_time: int) -> None:
        _tick, sim_time, data = scene
        if self.mcap is None or self.scene_channel is None:  # the file failed meanwhile
            return
        try:
            self.mcap.write(self.scene_channel, data, log_time, _ns(sim_time, log_time))
        except OSError as exc:
            self._file_failed(exc)

    def drain(self, limit: int = 20000) -> int:
        """Handle up to ``limit`` queued samples; returns how many."""
        q = self.queue
        backlog = len(q)
        if backlog > self.max_backlog:
            self.max_backlog = backlog
        n = 0
        pop, handle = q.popleft, self.handle
        while n < limit:
            try:
                item = pop()
            except IndexError:
                break
            handle(*item)
            n += 1
        if n:
            self.received += n
            self.last_rx = time.monotonic()
        return n

    def housekeeping(self, final: bool = False) -> None:
        """Close old chunks; send the live Rerun batch."""
        if self.mcap is not None:
            try:
                self.mcap.maybe_flush()
            except OSError as exc:
                self._file_failed(exc)
        if self.view is not None and (final or time.monotonic() >= self._next_view):
            self._next_view = time.monotonic() + VIEW_INTERVAL
            try:
                self.view.flush(final=final)
            except Exception as exc:  # a viewer problem must never stop the recording
                self._rerun_failed("rerun streaming failed, continuing without it", exc)
                self.view = None

    def run(self, stop: StopFlag) -> None:
        """Write until SIGTERM/SIGINT, then settle, unsubscribe and drain."""
        while not stop:
            if not self.drain():
                stop.wait(0.002)
            self.housekeeping()
        deadline = time.monotonic() + MAX_SETTLE
        while time.monotonic() < deadline and time.monotonic() - self.last_rx < SETTLE:
            if not self.drain():
                time.sleep(0.005)
        if self.bus is not None:
            self.bus.undeclare(timeout=UNDECLARE_TIMEOUT)  # the file must be finished even if zenoh hangs
        while self.drain():
            pass

    def finish(self) -> None:
        """Last scene, last Rerun batch, MCAP summary."""
        if self.scene is not None and self.mcap is not None:
            scene = self.scene.finish()
            if scene is not None:
                self._write_scene(scene, time.time_ns())
        self.housekeeping(final=True)
        if self.mcap is not None:  # the file first: a viewer problem must never cost the recording
            try:
                self.mcap.close()
            except OSError as exc:
                self._file_failed(exc)
        if self.rerun_stream is not None:
            from recorder.rerun_view import close_stream

            try:
                close_stream(self.rerun_stream)
            except Exception as exc:
                self._rerun_failed("closing the rerun stream failed", exc)

    def _file_failed(self, exc: OSError) -> None:
        """The MCAP cannot be written (a full disk): stop writing it, keep counting, say so once."""
        self.file_error = f"{self.args.out}: {exc.strerror or exc}"
        self.log.error("cannot write %s; the recording stops here (the file keeps the chunks written before)",
                       self.file_error)
        if self.mcap is not None:
            self.mcap.abandon()
            self.mcap = None

    def _rerun_failed(self, what: str, exc: BaseException) -> None:
        """Log a live-stream failure and keep it, on one line, for the run's summary."""
        self.rerun_error = " ".join(str(exc).split())
        self.log.warning("%s: %s", what, self.rerun_error)

    def stats(self, wall: float) -> dict[str, Any]:
        counts = {key: info.count for key, info in sorted(self.channels.items())}
        out: dict[str, Any] = {
            "process": "recorder", "out": str(self.args.out) if self.args.out else None,
            "messages": sum(counts.values()), "channels": counts,
            "malformed": self.malformed.total, "malformed_by_reason": self.malformed.by_reason,
            "unknown_keys": self.unknown, "max_backlog": self.max_backlog, "wall": wall,
            "rerun": self.args.rerun, "rerun_error": self.rerun_error, "file_error": self.file_error,
        }
        if self.mcap is not None:
            out["bytes"] = self.mcap.bytes_written
            out["chunk_flushes"] = self.mcap.flushes
        if self.scene is not None and self.scene_channel is not None:
            out["scenes"] = self.scene_channel.count
        return out


def build_parser() -> argparse.ArgumentParser:
    parser = ProcessArgumentParser(prog="python -m recorder", description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="MCAP file to write (RUN.mcap)")
    parser.add_argument("--rerun", help="stream live to Rerun: spawn, save:PATH or rerun+http://HOST:PORT/proxy")
    parser.add_argument("--rerun-every", type=int, default=1, help="draw arcs every k-th tick in Rerun")
    parser.add_argument("--scene-every", type=int, default=10,
                        help="write a foxglove.SceneUpdate on /scene every k-th tick (0: none)")
    parser.add_argument("--flush-interval", type=float, default=FLUSH_INTERVAL,
                        help="close the open MCAP chunk after this many s (crash loss bound)")
    parser.add_argument("--chunk-size", type=int, default=CHUNK_SIZE, help="uncompressed MCAP chunk size, bytes")
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    parser.add_argument("--validate", choices=("parse", "full"), default="parse",
                        help="malformed = does not parse / wrong sizes (parse), or fails codec.decode (full)")
    parser.add_argument("--ready-file", help="create this file once subscribed (for launchers)")
    parser.add_argument("--ignore-sigint", action="store_true",
                        help="stop on SIGTERM only (a launcher stops the recorder last, after a Ctrl-C)")
    parser.add_argument("--expect-segments", type=int, default=0,
                        help="declare the recorder token only after seeing the tokens of agents 1..N")
    parser.add_argument("--expect-leader", action="store_true", help="... and the leader's token")
    parser.add_argument("--expect-timeout", type=float, default=60.0, help="s to wait for the expected tokens")
    add_bus_arguments(parser)
    return parser


def _check(args: argparse.Namespace) -> str | None:
    if not args.out and not args.rerun:
        return "--out: give an MCAP path (or --rerun)"
    if not (args.flush_interval > 0 and args.flush_interval <= 60):
        return "--flush-interval: must be in (0, 60] s"
    if args.chunk_size < 1024:
        return "--chunk-size: must be at least 1024 bytes"
    if args.scene_every < 0 or args.rerun_every < 1:
        return "--scene-every must be >= 0 and --rerun-every >= 1"
    if args.out and Path(args.out).is_dir():
        return f"--out: {args.out} is a directory"
    if args.rerun and rerun_missing():
        return f"--rerun: {RERUN_MISSING}"
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    problem = _check(args)
    if problem:
        print(f"recorder: error: {problem}", file=sys.stderr)
        return 2
    log = setup_logging("recorder")
    stop = StopFlag(grace=STOP_GRACE_S)
    if args.ignore_sigint:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.setswitchinterval(0.0005)  # hand the GIL to the zenoh callback thread quickly
    try:
        rec = Recorder(args, log)
    except OSError as exc:
        print(f"recorder: error: {exc.filename + ': ' if exc.filename else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr)
        return 2
    try:
        bus = Bus.from_args(args, name="recorder")
    except ValueError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    try:
        rec.attach(bus)
        log.info("subscribed: recording %s to %s", bus.keys.all(), args.out or "(no file)")
        if args.ready_file:
            Path(args.ready_file).write_text(str(os.getpid()))
        rec.await_peers(args.expect_segments, args.expect_leader, args.expect_timeout, stop)
        log.info("token declared: %s", recorder_token(bus.robot))
        rec.run(stop)
    finally:
        bus.undeclare(timeout=UNDECLARE_TIMEOUT)  # no sample after this; the session closes once the files are out
        try:
            rec.finish()
        finally:
            rec.malformed.flush()
            emit_stats(rec.stats(time.monotonic() - t0))
            bus.close()
    return 3 if rec.file_error else 0
