"""The derived ``/scene`` channel: a ``foxglove.SceneUpdate`` of the robot, for Foxglove.

:class:`SceneBuilder` takes decoded concord messages (stage-0 ``sense``,
``tip``, ``term`` and the leader's ``waypoints`` events) and, every
``every``-th tick, returns a SceneUpdate: the soft arcs as line strips, the
tip, the active target and the waypoints as spheres.  Frames are chained from
the segments' relative rotations (``rel_i``); a segment without a fresh sense
keeps its last one.  Positions are in metres (concord works in cm).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from google.protobuf import descriptor_pb2

from bus_config import defaults as D
from bus_config.wire.codec import BadMessage, check_rotation
from bus_config.wire.keys import (
    MAX_SEGMENTS,  # scenes (and the Rerun view) draw no more: a message claiming more is hostile
)
from bus_config.wire.waypoints import Announcements
from plant.kinematics import arc_points, rotations_from_relative

#: Scenes draw only sim times a scene's timestamp can hold (s; about 3000 years).
MAX_SIM_TIME = 1e11
#: ... and only chords and tips within this reach (cm): the arcs of larger ones overflow.
MAX_COORDINATE = 1e9

SCENE_SCHEMA = SceneUpdate.DESCRIPTOR.full_name
FRAME_ID = "concord_base"
CM = 0.01  # metres per cm
_COLORS = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05))


def scene_schema_bytes() -> bytes:
    """The FileDescriptorSet of foxglove.SceneUpdate and everything it imports."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(SceneUpdate.DESCRIPTOR.file)
    return fds.SerializeToString(deterministic=True)


def drawable_point(xyz: Sequence[float]) -> bool:
    """Finite and within MAX_COORDINATE (a hostile message may carry anything that parses)."""
    return all(math.isfinite(x) and abs(x) <= MAX_COORDINATE for x in xyz)


def drawable_chord(p: Sequence[float], rel: Sequence[float]) -> bool:
    """A chord :func:`drawable_point` accepts and a finite rotation ``rel`` (codec.check_rotation)."""
    if not (drawable_point(p) and all(map(math.isfinite, rel))):
        return False
    try:
        check_rotation("sense", "rel", rel)
    except BadMessage:
        return False
    return True


def _point(out: Any, xyz: np.ndarray) -> None:
    out.x, out.y, out.z = float(xyz[0]) * CM, float(xyz[1]) * CM, float(xyz[2]) * CM


def _color(out: Any, rgb: tuple[float, float, float], a: float = 1.0) -> None:
    out.r, out.g, out.b, out.a = rgb[0], rgb[1], rgb[2], a


def build_scene(
    p: np.ndarray,
    rel: np.ndarray,
    sim_time: float,
    tip: np.ndarray | None = None,
    target: np.ndarray | None = None,
    waypoints: np.ndarray | None = None,
    samples: int = 16,
) -> bytes:
    """One SceneUpdate from the chords ``p`` (N, 3) and relative rotations ``rel`` (N, 3, 3)."""
    R = rotations_from_relative(rel)
    arcs = arc_points(p, R, samples)
    entity = SceneEntity(id="robot", frame_id=FRAME_ID, frame_locked=True)
    sec = int(np.floor(sim_time))
    entity.timestamp.seconds, entity.timestamp.nanos = sec, min(round((sim_time - sec) * 1e9), 999_999_999)
    for i, arc in enumerate(arcs):
        line = entity.lines.add(type=LinePrimitive.LINE_STRIP, thickness=3.0, scale_invariant=True)
        line.pose.orientation.w = 1.0
        _color(line.color, _COLORS[i % 2])
        for q in arc:
            _point(line.points.add(), q)

    def sphere(xyz: np.ndarray, size_cm: float, rgb: tuple[float, float, float], a: float = 1.0) -> None:
        s: SpherePrimitive = entity.spheres.add()
        _point(s.pose.position, xyz)
        s.pose.orientation.w = 1.0
        s.size.x = s.size.y = s.size.z = size_cm * CM
        _color(s.color, rgb, a)

    if waypoints is not None:
        for w in waypoints:
            sphere(w, 0.08, (0.5, 0.5, 0.5), 0.6)
    if target is not None:
        sphere(target, 0.2, (0.1, 0.7, 0.2))
    if tip is not None:
        sphere(tip, 0.15, (0.85, 0.1, 0.1))
    update = SceneUpdate()
    update.entities.append(entity)
    return update.SerializeToString()


class SceneBuilder:
    """Assembles scenes from a stream of decoded messages; :meth:`add` returns one when it is due."""

    def __init__(self, every: int = D.SCENE_EVERY, samples: int = 16) -> None:
        self.every = max(1, int(every))
        self.samples = samples
        self.p: dict[int, np.ndarray] = {}
        self.rel: dict[int, np.ndarray] = {}
        self.segments = 0
        self.tick: int | None = None
        self.sim_time = 0.0
        self.emitted: int | None = None
        self.tip: np.ndarray | None = None
        self.active = 0
        self.announced = Announcements()  # the waypoints events' list, put together in place
        self.refused: Counter[str] = Counter()  # waypoints parts refused, per reason

    @property
    def waypoints(self) -> list[list[float]] | None:
        """The announced waypoint list as received so far (None: none heard)."""
        return self.announced.points or None

    def add(self, kind: str, msg: Any) -> tuple[int, float, bytes] | None:
        """Feed one message; returns ``(tick, sim_time, SceneUpdate bytes)`` when a scene is due."""
        if kind == "sense":
            if (msg.stage != 0 or not 1 <= msg.index <= MAX_SEGMENTS or not 0.0 <= msg.sim_time < MAX_SIM_TIME
                    or not drawable_chord(msg.p, msg.rel)):
                return None
            out = None
            if self.tick is not None and msg.tick != self.tick:
                out = self._emit()
            self.tick, self.sim_time = msg.tick, msg.sim_time
            i = msg.index
            self.p[i] = np.array(msg.p, dtype=float)
            self.rel[i] = np.array(msg.rel, dtype=float).reshape(3, 3)
            if msg.is_end and out is None:  # a scene just sent for the tick before: this one's waits for the
                out = self._emit()  # next tick's first sense, or finish (add gives one scene at a time)
            return out
        if kind == "tip":
            if msg.stage == 0 and msg.segments <= MAX_SEGMENTS and drawable_point(msg.tip):
                self.tip = np.array(msg.tip, dtype=float)
                self.segments = max(self.segments, int(msg.segments))
        elif kind == "term":
            if msg.stage == 0:
                self.active = int(msg.waypoint)
        elif kind == "event" and msg.kind == "waypoints":
            try:
                self.announced.take(msg.detail)
            except BadMessage as exc:
                self.refused[exc.reason] += 1
        return None

    def _emit(self) -> tuple[int, float, bytes] | None:
        tick = self.tick
        if tick is None or tick == self.emitted or tick % self.every:
            return None
        self.emitted = tick
        n = max(self.segments, max(self.p, default=0))
        if n == 0:
            return None
        p = np.zeros((n, 3))
        rel = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        for i, v in self.p.items():
            if i <= n:
                p[i - 1], rel[i - 1] = v, self.rel[i]
        wps = np.array(self.waypoints, dtype=float) if self.waypoints else None
        target = wps[min(self.active, len(wps) - 1)] if wps is not None and len(wps) else None
        return tick, self.sim_time, build_scene(p, rel, self.sim_time, self.tip, target, wps, self.samples)

    def finish(self) -> tuple[int, float, bytes] | None:
        """The scene of the last tick, if it is due and not sent yet."""
        return self._emit()
