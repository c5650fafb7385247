"""Writing concord MCAP files: bus payloads verbatim, one channel per key, protobuf schemas.

:class:`McapLog` wraps the low-level :class:`mcap.writer.Writer`.  It registers
one schema per message type (name ``concord.v1.Sense`` ..., data = the
FileDescriptorSet of ``concord.proto``) and one channel per key the first time
that key is written, and keeps a sequence number per channel.

Crash safety: the file is written without a user-space buffer, chunks are
small (``chunk_size``) and :meth:`McapLog.maybe_flush` closes the open chunk
once it is ``flush_interval`` s old.  After a SIGKILL everything but the last
chunk is on disk, and :mod:`recorder.mcap_read` reads it back.  :meth:`close`
writes the summary (statistics, chunk and message indexes).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from bus_config import defaults as D
from bus_config.node.files import hold_lock
from bus_config.wire import keys as _keys
from bus_config.wire.schema import MESSAGE_TYPES, file_descriptor_set_bytes, schema_name

#: Topic of the derived Foxglove scene.
SCENE_TOPIC = "/scene"
#: MCAP profile string of concord files.
PROFILE = "concord"


class FileInUseError(OSError):
    """The MCAP path is locked by another process writing it."""


class _Sink:
    """An unbuffered, append-only file with ``tell``: what the mcap Writer writes is in the OS at once.

    Deliberately not an ``io.RawIOBase``: the Writer would wrap one in a BufferedWriter.
    """

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
        try:  # held while it is written: another writer refuses the path (bus_config.node.files.in_use)
            hold_lock(self._fd)
        except BlockingIOError:
            os.close(self._fd)
            raise FileInUseError(f"{path}: another recorder is writing it") from None
        except OSError:
            pass  # a file system without locks still records
        os.ftruncate(self._fd, 0)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._pos += total
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Nothing is buffered here."""

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


@dataclass
class ChannelInfo:
    """One MCAP channel: its id, the concord kind and segment index of its key, its message count."""

    id: int
    topic: str
    kind: str | None
    index: int | None
    count: int = 0


class McapLog:
    """A concord MCAP file being written (thread-unsafe: use it from one thread)."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = D.CHUNK_SIZE,
        flush_interval: float = D.FLUSH_INTERVAL,
        compression: str = D.COMPRESSION,
        library: str = "concord-recorder",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression must be one of {', '.join(comp)}, got {compression!r}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._sink = _Sink(self.path)
        self._writer = Writer(self._sink, chunk_size=chunk_size, compression=comp[compression])  # type: ignore[arg-type]
        self._writer.start(profile=PROFILE, library=library)
        self._fds = file_descriptor_set_bytes()
        self._schemas: dict[str, int] = {}
        self.channels: dict[str, ChannelInfo] = {}
        self.flush_interval = flush_interval
        self._clock = clock
        self._pending = 0
        self._chunk_opened = clock()
        self.messages = 0
        self.flushes = 0
        self.closed = False

    # ---------------------------------------------------------------- registration

    def schema_id(self, kind: str) -> int:
        """The schema of message kind ``kind`` (registered on first use)."""
        sid = self._schemas.get(kind)
        if sid is None:
            sid = self._writer.register_schema(schema_name(kind), "protobuf", self._fds)
            self._schemas[kind] = sid
        return sid

    def foreign_schema_id(self, name: str, data: bytes) -> int:
        """Register (once) a protobuf schema that is not concord's, e.g. ``foxglove.SceneUpdate``."""
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name, "protobuf", data)
            self._schemas[name] = sid
        return sid

    def channel(self, topic: str) -> ChannelInfo:
        """The channel of ``topic``; a concord key gets its kind's protobuf schema."""
        info = self.channels.get(topic)
        if info is not None:
            return info
        kind: str | None = None
        index: int | None = None
        try:
            _robot, kind, index = _keys.parse(topic)
        except ValueError:
            kind = None
        if kind is not None and kind in MESSAGE_TYPES:
            meta = {"kind": kind} if index is None else {"kind": kind, "index": str(index)}
            cid = self._writer.register_channel(topic, "protobuf", self.schema_id(kind), meta)
        else:
            kind, index = None, None
            cid = self._writer.register_channel(topic, "application/octet-stream", 0, {})
        info = ChannelInfo(cid, topic, kind, index)
        self.channels[topic] = info
        return info

    def add_channel(self, topic: str, schema_id: int, metadata: dict[str, str] | None = None) -> ChannelInfo:
        """Register a protobuf channel with a given schema (derived channels such as ``/scene``)."""
        info = self.channels.get(topic)
        if info is None:
            cid = self._writer.register_channel(topic, "protobuf", schema_id, metadata or {})
            info = ChannelInfo(cid, topic, None, None)
            self.channels[topic] = info
        return info

    # ---------------------------------------------------------------- writing

    def write(self, channel: ChannelInfo, data: bytes, log_time: int, publish_time: int) -> None:
        """Append one message verbatim; the sequence number is the channel's running count (from 1)."""
        channel.count += 1
        if self._pending == 0:
            self._chunk_opened = self._clock()
        self._writer.add_message(channel.id, log_time, data, publish_time, channel.count)
        self._pending += 1
        self.messages += 1

    def write_topic(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None) -> ChannelInfo:
        """:meth:`write` on the channel of ``topic``."""
        info = self.channel(topic)
        self.write(info, data, log_time, log_time if publish_time is None else publish_time)
        return info

    def maybe_flush(self) -> bool:
        """Close and write the open chunk if it is older than ``flush_interval``; True if it did."""
        if self._pending and self._clock() - self._chunk_opened >= self.flush_interval:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Close the open chunk now and hand it to the OS."""
        self._writer.flush()
        self._pending = 0
        self.flushes += 1

    @property
    def bytes_written(self) -> int:
        """Bytes in the file so far."""
        return self._sink.tell()

    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        return {topic: info.count for topic, info in self.channels.items()}

    def close(self) -> None:
        """Write the summary section and close the file (idempotent)."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
        finally:
            self._sink.close()

    def abandon(self) -> None:
        """Close the file as it stands, writing nothing more (after a failed write: a full disk)."""
        self.closed = True
        self._sink.close()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
