"""Rerun view of a concord run, built from decoded bus messages (live or from an MCAP).

Entities (timelines ``tick`` and ``sim_time``; stage-0 samples only):

==========================  =====================================================
``robot/arcs``              LineStrips3D: the soft arc of every segment (eq. 1), in the warning
                            colour while it breaks a limit of the robot (length or bend)
``robot/links``             LineStrips3D: the RPR links, i.e. the global chords
``robot/tip``               Points3D: the tip, one point per tick (its trail)
``robot/target``            Points3D: the active waypoint, when it changes
``robot/waypoints``         Points3D: the leader's waypoint list
``plots/error``             Scalars: |E| as the leader computed it (``term.error``)
``plots/length/<i>``        Scalars: prismatic length ``|p_i|`` of segment i
``events``                  TextLog: every ``event`` message (a ``limit`` broken at WARN level)
==========================  =====================================================

Frames are chained from the segments' ``rel_i``; a segment without a sense in
a tick keeps its last one.  :class:`RerunView` batches everything into
columns (``send_columns``), so it keeps up with a live lockstep run and
replays an MCAP at hundreds of thousands of messages per second.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
from collections import Counter
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import rerun as rr

from bus_config import defaults as D
from bus_config.node.text import apart, one_line
from bus_config.wire.codec import BadMessage
from bus_config.wire.keys import MAX_SEGMENTS
from bus_config.wire.waypoints import Announcements, Part
from plant.kinematics import (
    arc_points,
    chord_lengths,
    chord_to_arc,
    global_chords,
    rotations_from_relative,
    segment_bases,
)
from recorder import rerun_save_path
from recorder.scene import drawable_chord, drawable_point

APP_ID = "concord"
ARCS = "robot/arcs"
LINKS = "robot/links"
TIP = "robot/tip"
TARGET = "robot/target"
WAYPOINTS = "robot/waypoints"
ERROR = "plots/error"
LENGTH = "plots/length"
EVENTS = "events"
#: Event kinds logged at WARN level.
WARN_KINDS = frozenset(("fault", "death", "stale", "deadline_miss", "start_incomplete", "timeout", "rejected",
                        "limit"))
ARC_COLOR = (31, 120, 180)
WARN_COLOR = (230, 30, 30)  # an arc that breaks a limit of the robot
#: Ticks per batch when arcs are computed (bounds memory on long replays).
BLOCK = 2048


def _viewer_on_path() -> None:
    """``spawn`` looks the ``rerun`` viewer up on PATH: put this interpreter's scripts directory there too,
    so that ``.venv/bin/concord up --rerun spawn`` finds ``.venv/bin/rerun`` without an activated venv."""
    scripts = os.path.dirname(sys.executable)
    paths = os.environ.get("PATH", "").split(os.pathsep)
    if scripts not in paths:
        os.environ["PATH"] = os.pathsep.join([*paths, scripts]) if paths != [""] else scripts


def served_ports(target: str) -> tuple[int, int] | None:
    """``serve:WEB_PORT:GRPC_PORT`` (what a launcher passes the recorder, in the order ``concord up --rerun``
    takes them) as ``(web, grpc)``; None otherwise."""
    parts = target.split(":")
    if parts[0] != "serve" or len(parts) != 3 or not all(x.isdigit() for x in parts[1:]):
        return None
    return int(parts[1]), int(parts[2])


def viewer_url(grpc_url: str, web_port: int, host: str = "127.0.0.1") -> str:
    """The web viewer's page, already pointed at the stream: ``http://HOST:WEB/?url=rerun%2Bhttp://...``."""
    return f"http://{host}:{web_port}/?url={quote(grpc_url, safe=':/')}"


def open_stream(target: str, application_id: str = APP_ID, recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream to ``spawn`` (a viewer), ``save:PATH`` / ``PATH.rrd``, a ``rerun+http://`` URL, or
    ``serve:WEB_PORT:GRPC_PORT``: a gRPC server in this process that keeps what was logged for viewers that come
    later, and Rerun's web viewer served over HTTP (its page: :func:`viewer_url`; ``rec.served_url``)."""
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    ports = served_ports(target)
    if ports is not None:
        web, grpc = ports
        grpc_url = rec.serve_grpc(grpc_port=grpc)
        rr.serve_web_viewer(web_port=web, open_browser=False, connect_to=grpc_url)
        rec.served_url = viewer_url(grpc_url, web)  # type: ignore[attr-defined]
    elif target == "spawn":
        _viewer_on_path()
        rec.spawn()
    elif (path := rerun_save_path(target)) is not None:
        if not path:
            raise ValueError("--rerun save:PATH needs a path")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        rec.save(path)
    elif target.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        rec.connect_grpc(target)
    else:
        raise ValueError(f"rerun target {target!r}: use spawn, serve, save:PATH or a rerun+http://HOST:PORT/proxy URL")
    return rec


class StreamNotClosedError(RuntimeError):
    """The stream's sink did not take its last data in time (a viewer or server that stopped reading)."""


def close_stream(rec: rr.RecordingStream, timeout: float = D.RERUN_CLOSE_TIMEOUT) -> None:
    """Flush and disconnect (an .rrd sink writes its footer), in at most about ``timeout`` s.

    A gRPC peer that accepts the connection but never reads would hold a plain ``flush()``
    forever; the close runs on a daemon thread instead, and StreamNotClosedError says it did not end
    (the process's exit ends the thread).
    """
    done = threading.Event()
    failed: list[BaseException] = []

    def close() -> None:
        try:
            rec.flush(timeout_sec=timeout)
        except Exception as exc:  # the flush timed out, or the sink failed
            failed.append(exc)
        try:
            rec.disconnect()
        except Exception as exc:
            failed.append(exc)
        done.set()

    threading.Thread(target=close, name="rerun close", daemon=True).start()
    if not done.wait(timeout + 2.0):
        raise StreamNotClosedError(f"the Rerun stream did not close within {timeout + 2.0:g} s")
    if failed:
        raise StreamNotClosedError(f"the Rerun stream did not take its last data: {one_line(failed[0])}")


def _event_text(msg: Any, part: Part | None = None) -> str:
    """The event's line in the log; ``part``: a waypoints event's part as taken (its JSON is not parsed again)."""
    detail = msg.detail
    if msg.kind == "limit":
        try:
            d = json.loads(detail)
            unit = "rad" if d["limit"] == "bend" else "cm"
            side = "below" if d["limit"] == "length_min" else "above"
            value, bound = apart(float(d["value"]), float(d["bound"]))
            detail = f"{d['limit']} {value} {unit}, {side} its limit {bound} {unit}"
        except (ValueError, KeyError, TypeError):
            pass
    if part is not None:
        detail = f"{len(part.points)} waypoint(s)" + (f" from {part.start}" if part.start else "")
    seg = f" seg{msg.segment}" if msg.segment else ""
    return f"[{msg.source}] {msg.kind}{seg}: {detail}" if detail else f"[{msg.source}] {msg.kind}{seg}"


MAX_TIMELINE_S = 9.0e9  # s: the sim_time timeline is int64 nanoseconds (2**63 ns is 9.22e9 s)


def _nanoseconds(seconds: list[float] | np.ndarray) -> np.ndarray:
    """Sim times as whole nanoseconds, rounded as the MCAP's publish times are (``round(t * 1e9)``).

    Float seconds would be truncated (8.19 s became 8189999999 ns).
    """
    return np.round(np.asarray(seconds, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")


class _Series:
    """Column buffers of one entity: ticks, sim times and values."""

    __slots__ = ("ticks", "times", "values")

    def __init__(self) -> None:
        self.ticks: list[int] = []
        self.times: list[float] = []
        self.values: list[Any] = []

    def add(self, tick: int, time: float, value: Any) -> None:
        self.ticks.append(tick)
        self.times.append(time)
        self.values.append(value)

    def take(self) -> tuple[list[int], list[float], list[Any]]:
        out = (self.ticks, self.times, self.values)
        self.ticks, self.times, self.values = [], [], []
        return out


def _drawable(msg: Any) -> bool:
    """A tick Rerun's int64 timeline holds and a sim time a duration holds (hostile messages have others)."""
    sim_time = getattr(msg, "sim_time", 0.0)
    return 0 <= getattr(msg, "tick", 0) < 2**62 and 0.0 <= sim_time < MAX_TIMELINE_S


class RerunView:
    """Turns decoded concord messages into Rerun columns.

    Call :meth:`add` for every message (any order within a tick), and
    :meth:`flush` now and then; ``flush(final=True)`` at the end.  Arcs and
    links are logged every ``every``-th tick.
    """

    def __init__(self, rec: rr.RecordingStream, *, samples: int = 16, every: int = 1) -> None:
        self.rec = rec
        self.samples = samples
        self.every = max(1, int(every))
        self.segments = 0
        self.time_of: dict[int, float] = {}
        self.dt: float | None = None
        self._tip = _Series()
        self._error = _Series()
        self._target = _Series()
        self._waypoint_rows = _Series()
        self._lengths: dict[int, _Series] = {}
        self._events = _Series()
        self._levels: list[str] = []
        self._frames: dict[int, dict[int, tuple[list[float], list[float]]]] = {}
        self._newest_frame = -1
        self._fill_p: dict[int, list[float]] = {}
        self._fill_rel: dict[int, list[float]] = {}
        self._announced = Announcements()  # the waypoints events' list, put together in place
        self._waypoints: list[list[float]] | None = None  # the list drawn (the announced one, not a copy)
        self.waypoints_refused: Counter[str] = Counter()  # waypoints parts refused, per reason
        self._active: int | None = None
        self._pending_terms: list[tuple[int, float, int]] = []
        self._static_done = False
        self._newest: dict[tuple[str, int], int] = {}
        self.duplicates = 0
        self.messages = 0
        self.logged_ticks = 0
        self.limits = RobotLimits()

    # ---------------------------------------------------------------- input

    def _time(self, tick: int) -> float:
        """The sim time of ``tick``: as a sense or tip gave it, else ``tick * dt`` if that is a duration."""
        t = self.time_of.get(tick)
        if t is not None:
            return t
        t = tick * self.dt if self.dt is not None else 0.0
        return t if 0.0 <= t < MAX_TIMELINE_S else 0.0  # hostile ticks and times would overflow the timeline

    def _note_time(self, tick: int, sim_time: float) -> None:
        if tick not in self.time_of:
            self.time_of[tick] = sim_time
            if self.dt is None and tick > 0 and sim_time > 0:
                self.dt = sim_time / tick

    def _fresh(self, kind: str, index: int, tick: int) -> bool:
        """Stage-0 samples only, each (kind, index) with rising ticks: re-sent copies are dropped."""
        key = (kind, index)
        if tick <= self._newest.get(key, -1):
            self.duplicates += 1
            return False
        self._newest[key] = tick
        return True

    def add(self, kind: str, msg: Any) -> None:
        """Feed one decoded message of ``kind`` (``sense``, ``tip``, ``term``, ``event``; others are ignored)."""
        self.messages += 1
        if not _drawable(msg):
            self.duplicates += 1  # counted with the re-sent copies: nothing to draw
            return
        if kind == "sense":
            if (msg.stage or not 1 <= msg.index <= MAX_SEGMENTS or not drawable_chord(msg.p, msg.rel)
                    or not self._fresh(kind, msg.index, msg.tick)):
                return
            tick, i = msg.tick, msg.index
            self._note_time(tick, msg.sim_time)
            p = list(msg.p)
            frame = self._frames.get(tick)
            if frame is None:
                frame = self._frames[tick] = {}
                if tick > self._newest_frame:
                    self._newest_frame = tick
            frame[i] = (p, list(msg.rel))
            series = self._lengths.get(i)
            if series is None:
                series = self._lengths[i] = _Series()
            series.add(tick, msg.sim_time, p)
            if i > self.segments:
                self.segments = i
        elif kind == "tip":
            if msg.stage or not drawable_point(msg.tip) or not self._fresh(kind, 0, msg.tick):
                return
            self._note_time(msg.tick, msg.sim_time)
            self._tip.add(msg.tick, msg.sim_time, list(msg.tip))
            if MAX_SEGMENTS >= msg.segments > self.segments:
                self.segments = msg.segments
        elif kind == "term":
            if msg.stage or not (math.isfinite(msg.error) and msg.error >= 0.0) or not self._fresh(kind, 0, msg.tick):
                return  # a term its receiver refuses (a NaN error) is not drawn
            t = self._time(msg.tick)
            self._error.add(msg.tick, t, msg.error)
            self._pending_terms.append((msg.tick, t, msg.waypoint))
            self._resolve_targets()
        elif kind == "event":
            if msg.sim_time:
                self._note_time(msg.tick, msg.sim_time)
            t = msg.sim_time or self._time(msg.tick)
            part = self._take_waypoints(msg.tick, t, msg.detail) if msg.kind == "waypoints" else None
            self._events.add(msg.tick, t, _event_text(msg, part))
            self._levels.append("WARN" if msg.kind in WARN_KINDS else "INFO")
            self.limits.note(msg)

    def _take_waypoints(self, tick: int, t: float, detail: str) -> Part | None:
        """A waypoints event's part into the announced list; the list is drawn unless the part is the leader's
        repeat of what is drawn already (for a recorder that came late).  The list's row is the announced list
        itself, one row while its parts come (sent as it then is at the next flush): no copy per part."""
        try:
            taken = self._announced.take(detail)
        except BadMessage as exc:
            self.waypoints_refused[exc.reason] += 1
            return None
        if taken.part.repeated and taken.same:
            return taken.part
        points = self._announced.points
        rows = self._waypoint_rows
        if not (rows.values and rows.values[-1] is points):
            rows.add(tick, t, points)
        self._waypoints = points
        self._active = None  # a new list: log the target again
        self._resolve_targets()
        return taken.part

    def _resolve_targets(self) -> None:
        wps = self._waypoints
        if not wps:
            return
        for tick, t, k in self._pending_terms:
            if k != self._active:
                self._active = k
                self._target.add(tick, t, wps[min(k, len(wps) - 1)])
        self._pending_terms.clear()

    # ---------------------------------------------------------------- output

    def _index(self, ticks: list[int] | np.ndarray, times: list[float] | np.ndarray) -> list[rr.TimeColumn]:
        return [
            rr.TimeColumn("tick", sequence=np.asarray(ticks, dtype=np.int64)),
            rr.TimeColumn("sim_time", duration=_nanoseconds(times)),
        ]

    def _static(self) -> None:
        if self._static_done:
            return
        self._static_done = True
        log = self.rec.log
        log("robot", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log(TIP, rr.Points3D.from_fields(radii=0.03, colors=[220, 30, 30]), static=True)
        log(TARGET, rr.Points3D.from_fields(radii=0.08, colors=[30, 180, 60]), static=True)
        log(WAYPOINTS, rr.Points3D.from_fields(radii=0.03, colors=[140, 140, 140]), static=True)
        log(ARCS, rr.LineStrips3D.from_fields(radii=0.04, colors=[31, 120, 180]), static=True)
        log(LINKS, rr.LineStrips3D.from_fields(radii=0.015, colors=[255, 127, 14]), static=True)

    def flush(self, final: bool = False) -> None:
        """Log everything complete so far (every tick before the newest one; all of it when ``final``)."""
        self._static()
        send = self.rec.send_columns
        ticks, times, tips = self._tip.take()
        if ticks:
            send(TIP, indexes=self._index(ticks, times), columns=rr.Points3D.columns(positions=np.array(tips)))
        ticks, times, errs = self._error.take()
        if ticks:
            send(ERROR, indexes=self._index(ticks, times), columns=rr.Scalars.columns(scalars=np.array(errs)))
        ticks, times, targets = self._target.take()
        if ticks:
            send(TARGET, indexes=self._index(ticks, times), columns=rr.Points3D.columns(positions=np.array(targets)))
        ticks, times, rows = self._waypoint_rows.take()
        if ticks:
            flat = np.array([w for row in rows for w in row], dtype=float).reshape(-1, 3)
            send(WAYPOINTS, indexes=self._index(ticks, times),
                 columns=rr.Points3D.columns(positions=flat).partition([len(r) for r in rows]))
        for i, series in sorted(self._lengths.items()):
            ticks, times, ps = series.take()
            if ticks:
                lengths = chord_lengths(np.array(ps, dtype=float).reshape(-1, 3))
                send(f"{LENGTH}/{i}", indexes=self._index(ticks, times), columns=rr.Scalars.columns(scalars=lengths))
        ticks, times, texts = self._events.take()
        if ticks:
            levels, self._levels = self._levels, []
            send(EVENTS, indexes=self._index(ticks, times), columns=rr.TextLog.columns(text=texts, level=levels))
        self._flush_frames(final)

    def _flush_frames(self, final: bool) -> None:
        if not self._frames:
            return
        limit = self._newest_frame + 1 if final else self._newest_frame
        ready = sorted(t for t in self._frames if t < limit)
        if not ready:
            return
        n = self.segments
        every = self.every
        zero, eye = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        fill_p, fill_rel = self._fill_p, self._fill_rel
        for start in range(0, len(ready), BLOCK):
            keep: list[int] = []
            rows_p: list[list[list[float]]] = []
            rows_rel: list[list[list[float]]] = []
            for t in ready[start : start + BLOCK]:
                for i, (p, rel) in self._frames.pop(t).items():
                    if i <= n:
                        fill_p[i], fill_rel[i] = p, rel
                if t % every:
                    continue
                keep.append(t)
                rows_p.append([fill_p.get(i, zero) for i in range(1, n + 1)])
                rows_rel.append([fill_rel.get(i, eye) for i in range(1, n + 1)])
            if keep:
                P = np.array(rows_p, dtype=float).reshape(len(keep), n, 3)
                REL = np.array(rows_rel, dtype=float).reshape(len(keep), n, 3, 3)
                self._log_frames(keep, P, REL)

    def _log_frames(self, ticks: list[int], P: np.ndarray, REL: np.ndarray) -> None:
        T, n = P.shape[0], P.shape[1]
        arcs, links = chain_frames(P, REL, self.samples)
        index = self._index(ticks, [self._time(t) for t in ticks])
        parts = [n] * T
        breaking = self.limits.broken(P)
        colors = None if breaking is None else np.where(breaking.reshape(T * n, 1), WARN_COLOR, ARC_COLOR)
        arc_cols = rr.LineStrips3D.columns(strips=arcs.reshape(T * n, self.samples, 3),
                                           colors=None if colors is None else colors.astype(np.uint8)).partition(parts)
        link_cols = rr.LineStrips3D.columns(strips=links.reshape(T * n, 2, 3)).partition(parts)
        self.rec.send_columns(ARCS, indexes=index, columns=arc_cols)
        self.rec.send_columns(LINKS, indexes=index, columns=link_cols)
        self.logged_ticks += T


class RobotLimits:
    """The robot's limits as the run told them: its ``config`` event (``length_limits``, ``bend_limit``), and
    each ``limit`` event's bound for its segment."""

    def __init__(self) -> None:
        self.lo: dict[int, float] = {}
        self.hi: dict[int, float] = {}
        self.bend: dict[int, float] = {}  # per segment; 0: every segment
        self.known = False

    def note(self, msg: Any) -> None:
        """Take the limits an event tells (others are ignored, and so is anything malformed)."""
        if msg.kind not in ("config", "limit"):
            return
        try:
            d = json.loads(msg.detail)
            if msg.kind == "config":
                for i, (lo, hi) in enumerate(d.get("length_limits") or [], start=1):
                    self._set(self.lo, i, lo)
                    self._set(self.hi, i, hi)
                if d.get("bend_limit") is not None:
                    self._set(self.bend, 0, d["bend_limit"])
            elif 1 <= msg.segment <= MAX_SEGMENTS:
                where = {"length_min": self.lo, "length_max": self.hi, "bend": self.bend}[d["limit"]]
                if msg.segment not in where:
                    self._set(where, msg.segment, d["bound"])
        except (ValueError, KeyError, TypeError, AttributeError):
            return

    def _set(self, where: dict[int, float], i: int, value: Any) -> None:
        x = float(value)
        if np.isfinite(x) and 0 <= i <= MAX_SEGMENTS:
            where[i] = x
            self.known = True

    def broken(self, P: np.ndarray) -> np.ndarray | None:
        """``(T, N)`` bool: which arc of each configuration breaks a limit; None while no limit is known."""
        if not self.known:
            return None
        n = P.shape[1]
        index = range(1, n + 1)
        lo = np.array([self.lo.get(i, -np.inf) for i in index])
        hi = np.array([self.hi.get(i, np.inf) for i in index])
        bend = np.array([self.bend.get(i, self.bend.get(0, np.inf)) for i in index])
        lengths = chord_lengths(P)
        return (lengths < lo) | (lengths > hi) | (np.abs(chord_to_arc(P)[1]) > bend)


def chain_frames(P: np.ndarray, REL: np.ndarray, samples: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Arcs ``(T, N, samples, 3)`` and links ``(T, N, 2, 3)`` exactly as :class:`RerunView` draws them."""
    R = rotations_from_relative(REL)
    bases = segment_bases(P, R)
    return arc_points(P, R, samples), np.stack((bases, bases + global_chords(P, R)), axis=-2)
