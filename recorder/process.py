"""``python -m recorder``: every bus message of one robot into MCAP, optionally live to Rerun.

The bookkeeping is :class:`recorder.core.RecorderCore` (what it subscribes to,
when it declares ``concord/<robot>/recorder/alive``, how each message is
filed), the writing :class:`recorder.recording.Recording`.  The zenoh
callback only stamps the receive time and queues the sample; the main thread
files and writes.  Chunks close every ``--flush-interval`` s, so a SIGKILL
loses at most that much; SIGTERM drains the queue and writes the summary.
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

from bus_config import defaults as D
from bus_config.node.args import ProcessArgumentParser
from bus_config.node.core import Outputs, Subscribe, Token, Watch
from bus_config.node.files import keep_earlier
from bus_config.node.logs import setup_logging
from bus_config.node.proc import StopFlag, emit_stats
from bus_config.transport.bus import Bus
from bus_config.transport.session import add_bus_arguments
from recorder import MCAP_SUFFIX, RRD_SUFFIX, misnamed, rerun_save_path
from recorder.core import RecorderCore
from recorder.recording import Recording


class Recorder:
    """The queue on the zenoh thread; filing, the MCAP, the scene and Rerun on the main thread."""

    def __init__(self, args: argparse.Namespace, core: RecorderCore, log: Any) -> None:
        self.args, self.core, self.log = args, core, log
        self.queue: deque[tuple[int, str, bytes]] = deque()
        if args.out:
            kept = keep_earlier(args.out)
            if kept:
                log.warning("%s held an earlier recording: kept as %s", args.out, kept)
        view = stream = None
        if args.rerun:
            from recorder.rerun_view import RerunView, open_stream

            stream = open_stream(args.rerun)
            view = RerunView(stream, every=args.rerun_every)
            served = getattr(stream, "served_url", None)
            if served:
                log.info("serving the Rerun web viewer: %s", served)
                if args.url_file:
                    Path(args.url_file).write_text(served + "\n")
        self.rerun_stream = stream
        self.recording = Recording(args.out, scene_every=args.scene_every, chunk_size=args.chunk_size,
                                   flush_interval=args.flush_interval, compression=args.compression, view=view,
                                   log=log, malformed=core.malformed)
        self.lock = threading.Lock()  # the core's liveliness input (zenoh thread) against its timer (main thread)
        self.max_backlog = 0
        self.last_rx = time.monotonic()
        self.bus: Bus | None = None
        self._next_view = time.monotonic() + D.VIEW_INTERVAL

    def attach(self, bus: Bus) -> None:
        """Subscribe to the robot's keys and watch for the peers the core expects (its token follows)."""
        self.bus = bus
        with self.lock:
            self._apply(self.core.start(time.monotonic()))

    def _apply(self, outs: Outputs) -> None:
        assert self.bus is not None
        append, now_ns = self.queue.append, time.time_ns
        for out in outs:
            if type(out) is Subscribe:
                self.bus.subscribe(out.key, lambda key, payload: append((now_ns(), key, payload)))
            elif type(out) is Watch:
                self.bus.watch_liveliness(out.key, self._on_token)
            elif type(out) is Token:
                self.bus.declare_token(out.key)
                self.log.info("token declared: %s", out.key)

    def _on_token(self, key: str, alive: bool) -> None:
        with self.lock:
            self._apply(self.core.on_liveliness(key, alive, time.monotonic()))

    def _timer(self) -> None:
        due = self.core.timer
        if due is not None and time.monotonic() >= due:
            with self.lock:
                self._apply(self.core.on_timer(time.monotonic()))

    def drain(self, limit: int = 20000) -> int:
        """File and write up to ``limit`` queued samples; returns how many."""
        q = self.queue
        backlog = len(q)
        if backlog > self.max_backlog:
            self.max_backlog = backlog
        n = 0
        pop, file, write = q.popleft, self.core.file, self.recording.write
        now = time.monotonic()
        while n < limit:
            try:
                log_time, key, payload = pop()
            except IndexError:
                break
            write(file(key, payload, log_time, now), now)
            n += 1
        if n:
            self.last_rx = time.monotonic()
        return n

    def housekeeping(self) -> None:
        """Close old chunks; send the live Rerun batch; the core's timer."""
        self.recording.flush_due()
        if self.recording.view is not None and time.monotonic() >= self._next_view:
            self._next_view = time.monotonic() + D.VIEW_INTERVAL
            self.recording.flush_view()
        self._timer()

    def run(self, stop: StopFlag) -> None:
        """Write until SIGTERM/SIGINT, then settle, unsubscribe and drain."""
        while not stop:
            if not self.drain():
                stop.wait(0.002)
            self.housekeeping()
        deadline = time.monotonic() + D.RECORDER_MAX_SETTLE
        while time.monotonic() < deadline and time.monotonic() - self.last_rx < D.RECORDER_SETTLE:
            if not self.drain():
                time.sleep(0.005)
        if self.bus is not None:
            self.bus.undeclare(timeout=D.RECORDER_UNDECLARE_TIMEOUT)  # the file must be finished even if zenoh hangs
        while self.drain():
            pass

    def finish(self) -> None:
        """The last scene, the last Rerun batch, the MCAP summary; then the stream."""
        self.recording.finish(time.time_ns())
        if self.rerun_stream is not None:
            from recorder.rerun_view import close_stream

            try:
                close_stream(self.rerun_stream)
            except Exception as exc:
                self.recording.rerun_failed("closing the rerun stream failed", exc)

    def stats(self, wall: float) -> dict[str, Any]:
        return {"process": "recorder", "out": str(self.args.out) if self.args.out else None,
                **self.recording.stats(), **self.core.stats(), "max_backlog": self.max_backlog, "wall": wall,
                "rerun": self.args.rerun}


def build_parser() -> argparse.ArgumentParser:
    parser = ProcessArgumentParser(prog="python -m recorder", description=__doc__.splitlines()[0], name="recorder")
    parser.add_argument("--out", help="MCAP file to write (RUN.mcap)")
    parser.add_argument("--rerun", help="stream live to Rerun: spawn, save:OUT.rrd or rerun+http://HOST:PORT/proxy")
    parser.add_argument("--rerun-every", type=int, default=D.RERUN_EVERY, help="draw arcs every k-th tick in Rerun")
    parser.add_argument("--scene-every", type=int, default=D.SCENE_EVERY,
                        help="write a foxglove.SceneUpdate on /scene every k-th tick (0: none)")
    parser.add_argument("--flush-interval", type=float, default=D.FLUSH_INTERVAL,
                        help="close the open MCAP chunk after this many s (crash loss bound)")
    parser.add_argument("--chunk-size", type=int, default=D.CHUNK_SIZE, help="uncompressed MCAP chunk size, bytes")
    parser.add_argument("--compression", choices=D.COMPRESSIONS, default=D.COMPRESSION)
    parser.add_argument("--validate", choices=("parse", "full"), default="parse",
                        help="malformed = does not parse / wrong sizes (parse), or fails codec.decode (full)")
    parser.add_argument("--ready-file", help="create this file once subscribed (for launchers)")
    parser.add_argument("--url-file", help="--rerun serve:...: write the web viewer's URL here (for launchers)")
    parser.add_argument("--ignore-sigint", action="store_true",
                        help="stop on SIGTERM only (a launcher stops the recorder last, after a Ctrl-C)")
    parser.add_argument("--expect-segments", type=int, default=0,
                        help="declare the recorder token only after seeing the tokens of agents 1..N")
    parser.add_argument("--expect-leader", action="store_true", help="... and the leader's token")
    parser.add_argument("--expect-timeout", type=float, default=D.START_TIMEOUT,
                        help="s to wait for the expected tokens (then the token is declared all the same)")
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
    if not 0 <= args.expect_segments <= D.MAX_SEGMENTS:  # as many as a plant started by hand may have
        return f"--expect-segments: must be between 0 and {D.MAX_SEGMENTS}, got {args.expect_segments}"
    if not 0 <= args.expect_timeout <= D.MAX_START_TIMEOUT:  # NaN fails both
        return f"--expect-timeout: must be between 0 and {D.MAX_START_TIMEOUT:g} s, got {args.expect_timeout:g}"
    if args.out and (Path(args.out).is_dir() or args.out.endswith(os.sep)):
        return f"--out: {args.out} is a directory"
    if args.out and (problem := misnamed(args.out, MCAP_SUFFIX)):
        return f"--out: {problem}"
    saves = rerun_save_path(args.rerun) if args.rerun else None
    if saves is not None and not saves:
        return "--rerun: save:PATH needs a path"
    if saves and (problem := misnamed(saves, RRD_SUFFIX)):
        return f"--rerun: {problem}"
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    problem = _check(args)
    if problem:
        print(f"recorder: error: {problem}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    log = setup_logging("recorder")
    stop = StopFlag(grace=D.RECORDER_STOP_GRACE)
    if args.ignore_sigint:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.setswitchinterval(0.0005)  # hand the GIL to the zenoh callback thread quickly
    core = RecorderCore(args.robot, expect_segments=args.expect_segments, expect_leader=args.expect_leader,
                        expect_timeout=args.expect_timeout, validate=args.validate, log=log)
    try:  # the file first: a path another recorder writes is refused before any bus is opened
        rec = Recorder(args, core, log)
    except (OSError, ValueError) as exc:
        where = f"{exc.filename}: " if isinstance(exc, OSError) and exc.filename else ""
        what = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        print(f"recorder: error: {where}{what}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    try:
        bus = Bus.from_args(args, name="recorder")
    except ValueError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    t0 = time.monotonic()
    try:
        rec.attach(bus)
        log.info("subscribed: recording %s to %s", bus.keys.all(), args.out or "(no file)")
        if args.ready_file:
            Path(args.ready_file).write_text(str(os.getpid()))
        rec.run(stop)
    finally:
        # no sample after this; the session closes once the files are out
        bus.undeclare(timeout=D.RECORDER_UNDECLARE_TIMEOUT)
        try:
            rec.finish()
        finally:
            core.flush()
            emit_stats(rec.stats(time.monotonic() - t0))
            bus.close()
    return D.EXIT_RUN_FAILED if rec.recording.file_error else D.EXIT_OK
