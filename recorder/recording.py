"""What a recorder writes: the MCAP (every payload verbatim), the derived Foxglove scene and the live Rerun view.

:class:`Recording` takes the :class:`recorder.core.Filed` messages of a
:class:`recorder.core.RecorderCore` and writes them: one MCAP channel per message key
(at most :data:`recorder.core.MAX_KEYS`; a key of no kind is dropped) with its kind's
protobuf schema (log_time = receive time, publish_time = sim time, sequence = per-channel count),
every ``scene_every``-th tick a ``foxglove.SceneUpdate`` on ``/scene``, and the entities of
:mod:`recorder.rerun_view` when a live stream is open.  A full disk stops the
file (the chunks written before stay readable) and a failing viewer stops the
stream; neither stops the other.  The recorder process and an in-process run
on the loopback bus (:class:`RecordingNode`) use it alike.
"""

from __future__ import annotations

import logging
import os
from typing import Any

from bus_config import defaults as D
from bus_config.node.core import Outputs
from bus_config.node.text import one_line
from recorder.core import Filed, RecorderCore, as_ns
from recorder.mcap_out import SCENE_TOPIC, ChannelInfo, McapLog
from recorder.scene import SCENE_SCHEMA, SceneBuilder, scene_schema_bytes

VIEW_KINDS = frozenset(("sense", "tip", "term", "event"))


class Recording:
    """An MCAP file, its scene channel and an optional live Rerun view, fed :class:`Filed` messages."""

    def __init__(self, out: str | os.PathLike[str] | None, *, scene_every: int = D.SCENE_EVERY,
                 chunk_size: int = D.CHUNK_SIZE, flush_interval: float = D.FLUSH_INTERVAL,
                 compression: str = D.COMPRESSION, library: str = "concord-recorder",
                 view: Any = None, log: logging.Logger | None = None, malformed: Any = None) -> None:
        self.out = out
        self.log = log or logging.getLogger("recorder")
        self.malformed = malformed  # where drawing failures are counted (the core's RejectCounter)
        self.mcap: McapLog | None = None
        if out is not None:
            self.mcap = McapLog(out, chunk_size=chunk_size, flush_interval=flush_interval, compression=compression,
                                library=library)
        self.scene: SceneBuilder | None = None
        self.scene_channel: ChannelInfo | None = None
        if self.mcap is not None and scene_every > 0:
            self.scene = SceneBuilder(scene_every)
            sid = self.mcap.foreign_schema_id(SCENE_SCHEMA, scene_schema_bytes())
            self.scene_channel = self.mcap.add_channel(SCENE_TOPIC, sid, {"derived": "recorder"})
        self.view = view
        self.channels: dict[str, ChannelInfo] = {}
        self.file_error: str | None = None  # why the MCAP stopped early (a full disk), for the run's summary
        self.rerun_error: str | None = None  # what went wrong with the live stream

    def _channel(self, filed: Filed) -> ChannelInfo:
        info = self.mcap.channel(filed.key) if self.mcap is not None else \
            ChannelInfo(len(self.channels) + 1, filed.key, filed.kind, filed.segment)
        self.channels[filed.key] = info
        return info

    def write(self, filed: Filed, now: float) -> None:
        """File one message: the MCAP, then the scene and the view (whose failures never stop the file).

        A message of no kind (a key that is no message key of this robot, counted by the core) is dropped:
        the channels, and the stats that list them, hold only the keys a robot can have.
        """
        if filed.kind is None:
            return
        info = self.channels.get(filed.key) or self._channel(filed)
        if self.mcap is not None:
            try:
                self.mcap.write(info, filed.payload, filed.log_time, filed.publish_time)
            except OSError as exc:  # (the sample is counted: write counts before it writes)
                self.file_failed(exc)
        else:
            info.count += 1
        if filed.msg is None or filed.kind not in VIEW_KINDS:
            return
        try:  # the drawings must never stop the recording, whatever a message holds
            if self.scene is not None:
                scene = self.scene.add(filed.kind, filed.msg)
                if scene is not None:
                    self._write_scene(scene, filed.log_time)
            if self.view is not None:
                self.view.add(filed.kind, filed.msg)
        except Exception as exc:
            if self.malformed is not None:
                self.malformed.reject("view", f"{filed.key}: {type(exc).__name__}: {exc}", now)

    def _write_scene(self, scene: tuple[int, float, bytes], log_time: int) -> None:
        _tick, sim_time, data = scene
        if self.mcap is None or self.scene_channel is None:  # the file failed meanwhile
            return
        try:
            self.mcap.write(self.scene_channel, data, log_time, as_ns(sim_time, log_time))
        except OSError as exc:
            self.file_failed(exc)

    def flush_due(self) -> None:
        """Close the open chunk once it is old enough (the loss bound of a SIGKILL)."""
        if self.mcap is not None:
            try:
                self.mcap.maybe_flush()
            except OSError as exc:
                self.file_failed(exc)

    def flush_view(self, final: bool = False) -> None:
        """Send the live Rerun batch."""
        if self.view is None:
            return
        try:
            self.view.flush(final=final)
        except Exception as exc:  # a viewer problem must never stop the recording
            self.rerun_failed("rerun streaming failed, continuing without it", exc)
            self.view = None

    def finish(self, log_time: int) -> None:
        """The last scene, the last Rerun batch, the MCAP summary."""
        if self.scene is not None and self.mcap is not None:
            scene = self.scene.finish()
            if scene is not None:
                self._write_scene(scene, log_time)
        self.flush_due()
        self.flush_view(final=True)
        if self.mcap is not None:  # the file first: a viewer problem must never cost the recording
            try:
                self.mcap.close()
            except OSError as exc:
                self.file_failed(exc)

    def file_failed(self, exc: OSError) -> None:
        """The MCAP cannot be written (a full disk): stop writing it, keep counting, say so once."""
        self.file_error = f"{self.out}: {exc.strerror or exc}"
        self.log.error("cannot write %s; the recording stops here (the file keeps the chunks written before)",
                       self.file_error)
        if self.mcap is not None:
            self.mcap.abandon()
            self.mcap = None

    def rerun_failed(self, what: str, exc: BaseException) -> None:
        """Log a live-stream failure and keep it, on one line, for the run's summary."""
        self.rerun_error = one_line(exc)
        self.log.warning("%s: %s", what, self.rerun_error)

    def stats(self) -> dict[str, Any]:
        counts = {key: info.count for key, info in sorted(self.channels.items())}
        out: dict[str, Any] = {"messages": sum(counts.values()), "channels": counts, "file_error": self.file_error,
                               "rerun_error": self.rerun_error}
        if self.mcap is not None:
            out["bytes"] = self.mcap.bytes_written
            out["chunk_flushes"] = self.mcap.flushes
        if self.scene is not None and self.scene_channel is not None:
            out["scenes"] = self.scene_channel.count
        return out


class RecordingNode(RecorderCore):
    """A recorder on the loopback bus: the same core and the same file as the recorder process.

    Its log times follow the messages' sim times, kept strictly increasing in the order of
    delivery, so the file reads in order and another tool's timeline is the run's.
    """

    def __init__(self, out: str | os.PathLike[str], *, robot: str = D.ROBOT, scene_every: int = D.SCENE_EVERY,
                 library: str = "concord-sim", log: logging.Logger | None = None) -> None:
        super().__init__(robot, log=log)
        self.recording = Recording(out, scene_every=scene_every, chunk_size=1024 * 1024, flush_interval=3600.0,
                                   library=library, log=self.log, malformed=self.malformed)
        self.last_ns = -1

    def on_message(self, key: str, payload: bytes, now: float) -> Outputs:
        filed = self.file(key, payload, 0, now)
        t = max(filed.publish_time, self.last_ns + 1)
        self.last_ns = t
        self.recording.write(filed._replace(log_time=t), now)
        return []

    def close(self) -> None:
        self.recording.finish(self.last_ns + 1)
        self.flush()
