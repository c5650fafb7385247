"""Reading concord MCAP files fast, and reading what is left of one whose writer was killed.

:class:`McapFile` walks the file record by record (schemas, channels, chunks
and loose messages), decompresses each chunk, checks its CRC and yields the
messages in file order.  It stops at the data-end record of a complete file,
or at the first torn or unreadable record of a truncated one (a recorder
killed with SIGKILL), so every complete chunk is read and the unfinished one
is dropped.  ``complete`` tells which case it was.  A whole chunk record whose
contents are damaged (bad CRC, does not decompress) is skipped and counted in
``bad_chunks``; reading goes on after it.

Messages come out as ``(channel, log_time, publish_time, sequence, data)``
tuples; the ``kinds`` filter skips other channels without copying their data.
"""

from __future__ import annotations

import mmap
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from bus_config.wire import keys as _keys

MAGIC = b"\x89MCAP0\r\n"

OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_DATA_END = 0x0F

_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")

RawMessage = tuple["McapChannel", int, int, int, bytes]


class McapReadError(ValueError):
    """The file is not an MCAP file (bad magic) or cannot be opened."""


def is_mcap(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a regular file that begins as an MCAP file does (False when it cannot be read; a FIFO
    is not opened, which would wait for a writer)."""
    if not os.path.isfile(path):
        return False
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


@dataclass
class McapChannel:
    """A channel of the file, with the concord kind and segment index of its topic (None if foreign)."""

    id: int
    topic: str
    message_encoding: str
    schema_id: int
    schema_name: str = ""
    schema_encoding: str = ""
    metadata: dict[str, str] = field(default_factory=dict)
    kind: str | None = None
    index: int | None = None
    robot: str | None = None


@dataclass
class McapSchema:
    """A schema record."""

    id: int
    name: str
    encoding: str
    data: bytes


def _string(buf: bytes | memoryview, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    return bytes(buf[pos : pos + n]).decode("utf-8"), pos + n


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise McapReadError(f"unsupported chunk compression {compression!r}")


class McapFile:
    """One MCAP file, read sequentially; tolerant of a missing tail.

    After a full pass over :meth:`messages`, ``complete`` is True when the
    data section ended properly, ``truncated_bytes`` counts what was left
    unread at the end, and ``chunks`` the chunks read.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        """Map ``path``; raises :class:`McapReadError` if it is unreadable or not MCAP."""
        self.path = Path(path)
        try:
            with open(self.path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                if size == 0:
                    self._buf: bytes | mmap.mmap = b""
                else:
                    self._buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except OSError as exc:
            raise McapReadError(f"{path}: cannot read ({exc.strerror})") from None
        if self._buf[: len(MAGIC)] != MAGIC:
            raise McapReadError(f"{path}: not an MCAP file")
        self.size = len(self._buf)
        self.schemas: dict[int, McapSchema] = {}
        self.channels: dict[int, McapChannel] = {}
        self.complete = False
        self.truncated_bytes = 0
        self.chunks = 0
        self.bad_chunks = 0
        self.seen = 0

    # ---------------------------------------------------------------- records

    def _schema(self, body: bytes | memoryview) -> None:
        (sid,) = _U16.unpack_from(body, 0)
        name, pos = _string(body, 2)
        encoding, pos = _string(body, pos)
        (n,) = _U32.unpack_from(body, pos)
        self.schemas[sid] = McapSchema(sid, name, encoding, bytes(body[pos + 4 : pos + 4 + n]))

    def _channel(self, body: bytes | memoryview) -> McapChannel:
        cid, sid = struct.unpack_from("<HH", body, 0)
        topic, pos = _string(body, 4)
        encoding, pos = _string(body, pos)
        (mlen,) = _U32.unpack_from(body, pos)
        pos += 4
        end = pos + mlen
        meta: dict[str, str] = {}
        while pos < end:
            k, pos = _string(body, pos)
            v, pos = _string(body, pos)
            meta[k] = v
        schema = self.schemas.get(sid)
        ch = McapChannel(cid, topic, encoding, sid, schema.name if schema else "", schema.encoding if schema else "",
                         meta)
        try:
            ch.robot, ch.kind, ch.index = _keys.parse(topic)
        except ValueError:
            ch.kind = "scene" if topic == "/scene" else None
        self.channels[cid] = ch
        return ch

    def _chunk_records(self, body: memoryview) -> bytes | None:
        """The uncompressed records of a chunk, or None if it is torn or its CRC is wrong."""
        try:
            _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
            compression, pos = _string(body, _CHUNK_HEAD.size)
            (n,) = _U64.unpack_from(body, pos)
            pos += 8
            if pos + n > len(body):
                return None
            records = _decompress(compression, bytes(body[pos : pos + n]), usize)
        except Exception:  # a torn chunk: zstd/lz4 errors, struct.error, bad utf-8
            return None
        if len(records) != usize or (crc and zlib.crc32(records) != crc):
            return None
        return records

    # ---------------------------------------------------------------- messages

    def messages(self, kinds: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Every message in file order, optionally only those whose channel kind is in ``kinds``."""
        want = None if kinds is None else frozenset(kinds)
        buf = self._buf
        view = memoryview(buf)
        size = self.size
        pos = len(MAGIC)
        self.complete = False
        self.seen = 0
        rec, msg = _REC.unpack_from, _MSG.unpack_from
        channels = self.channels
        try:
            while pos + 9 <= size:
                op, length = rec(buf, pos)
                body_at = pos + 9
                end = body_at + length
                if end > size:
                    break  # torn record at the end
                if op == OP_CHUNK:
                    records = self._chunk_records(view[body_at:end])
                    if records is None:  # damaged inside; its length still says where the next record is
                        self.bad_chunks += 1
                        pos = end
                        continue
                    self.chunks += 1
                    p, n = 0, len(records)
                    while p + 9 <= n:
                        iop, ilen = rec(records, p)
                        ib = p + 9
                        ie = ib + ilen
                        if iop == OP_MESSAGE:
                            self.seen += 1
                            cid, seq, log_time, pub_time = msg(records, ib)
                            ch = channels.get(cid)
                            if ch is not None and (want is None or ch.kind in want):
                                yield ch, log_time, pub_time, seq, records[ib + 22 : ie]
                        elif iop == OP_CHANNEL:
                            self._channel(memoryview(records)[ib:ie])
                        elif iop == OP_SCHEMA:
                            self._schema(memoryview(records)[ib:ie])
                        p = ie
                elif op == OP_MESSAGE:
                    self.seen += 1
                    cid, seq, log_time, pub_time = msg(buf, body_at)
                    ch = channels.get(cid)
                    if ch is not None and (want is None or ch.kind in want):
                        yield ch, log_time, pub_time, seq, bytes(buf[body_at + 22 : end])
                elif op == OP_CHANNEL:
                    self._channel(view[body_at:end])
                elif op == OP_SCHEMA:
                    self._schema(view[body_at:end])
                elif op in (OP_DATA_END, OP_FOOTER):
                    self.complete = True
                    pos = size
                    break
                pos = end
        except (struct.error, UnicodeDecodeError):
            pass  # an unreadable tail: stop at the last good record
        del view
        self.truncated_bytes = max(0, size - pos)

    def counts(self) -> dict[str, int]:
        """Messages per topic, by reading the whole file."""
        out: dict[str, int] = {}
        for ch, *_ in self.messages():
            out[ch.topic] = out.get(ch.topic, 0) + 1
        return out

    def close(self) -> None:
        """Release the file mapping."""
        if isinstance(self._buf, mmap.mmap):
            try:
                self._buf.close()
            except BufferError:  # a consumer still holds a slice; the GC will close it
                pass

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def damage_note(complete: bool, bad_chunks: int) -> str:
    """What a reader should know of a file it did not read whole ("" for a sound one)."""
    parts = [] if complete else ["truncated file"]
    if bad_chunks:
        parts.append(f"{bad_chunks} damaged chunk{'s' if bad_chunks > 1 else ''} skipped")
    return ", ".join(parts)


def nothing_read(records: int, complete: bool, bad_chunks: int, what: str = "concord messages") -> str:
    """Why a file gave no run: damage that left nothing ("truncated file: no chunk complete, ...") or
    a file with no concord run in it."""
    note = damage_note(complete, bad_chunks)
    if note:
        return (f"{note}: no {what} survived (a recorder stopped before its first chunk closed, or the chunk "
                f"that held them damaged); nothing to read")
    return f"not a concord run (no {what} in its {records} records)"


def read_messages(path: str | os.PathLike[str], kinds: Iterable[str] | None = None) -> Iterator[RawMessage]:
    """Shorthand: the messages of ``path`` (see :meth:`McapFile.messages`)."""
    with McapFile(path) as f:
        yield from f.messages(kinds)
