"""Recordings for tests: real MCAP files made in process, and copies of them rewritten, cut or damaged.

:func:`record` runs the cores of a distributed run on the loopback bus with a recorder
(:class:`concord.sim.loopback.LoopbackRun`): the same recorder core and file writer as the recorder
process, on the virtual clock.  The rest rewrite a file record by record with the ``mcap`` package's own
reader and writer (independent of ``recorder.mcap_read``), or at the byte level.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from concord.config import RunConfig, make_config
from concord.sim.loopback import LoopbackRun


@dataclass
class Recorded:
    """A recorded run: its file, its configuration, waypoints and the plant's result."""

    path: Path
    cfg: RunConfig
    waypoints: np.ndarray
    result: dict[str, Any]
    stats: dict[str, Any]  # the recorder's own figures (recording.stats() and the core's malformed counts)


def record(path: Path, *, waypoints: np.ndarray | None = None, **settings: Any) -> Recorded:
    """A lockstep run of ``settings`` (``segments``, ``duration``, ``target``, ``integrator`` ...) recorded to
    ``path`` by a recorder on the loopback bus."""
    cfg = make_config(None, {"mode": "lockstep", **settings})
    wps = cfg.waypoints() if waypoints is None else waypoints
    run = LoopbackRun(cfg, wps, record=path)
    result = run.run()
    return Recorded(path, cfg, wps, result, {**run.recorder.recording.stats(), **run.recorder.stats()})


# ---------------------------------------------------------------- record by record (the mcap package)

Record = tuple[str, Any, str, dict[str, str], int, bytes]  # topic, schema, encoding, metadata, log_time, data


def records(src: Path) -> list[Record]:
    """Every message of an MCAP as (topic, schema, encoding, metadata, log_time, data), in file order."""
    from mcap.reader import make_reader

    with open(src, "rb") as f:
        reader = make_reader(f)
        return [(c.topic, s, c.message_encoding, dict(c.metadata), m.log_time, m.data)
                for s, c, m in reader.iter_messages(log_time_order=False)]


def write(dst: Path, recs: Iterable[Record], chunk_size: int = 1024 * 1024) -> None:
    """One MCAP of the records, in the order given; one channel per topic; publish time = log time."""
    from mcap.writer import Writer

    with open(dst, "wb") as g:
        w = Writer(g, chunk_size=chunk_size)
        w.start(profile="concord", library="tests-rewrite")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for seq, (topic, schema, encoding, meta, log_time, data) in enumerate(recs, start=1):
            if topic not in channels:
                if schema.name not in schemas:
                    schemas[schema.name] = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[topic] = w.register_channel(topic, encoding, schemas[schema.name], meta)
            w.add_message(channels[topic], log_time, data, log_time, seq)
        w.finish()


def rewrite(src: Path, dst: Path, change: Callable[[str, bytes], bytes | None]) -> int:
    """Copy ``src`` record by record; ``change(topic, data)`` returns the new payload, or None to drop the
    record.  Returns how many payloads were changed or dropped."""
    changed = 0
    out = []
    for rec in records(src):
        data = change(rec[0], rec[5])
        changed += data != rec[5]
        if data is not None:
            out.append((*rec[:5], data))
    write(dst, out)
    return changed


# ---------------------------------------------------------------- at the byte level


def small_chunks(src: Path, dst: Path, chunk_size: int = 4096) -> int:
    """Rewrite a run as the recorder process writes it (small chunks); returns its message count."""
    from recorder.mcap_out import McapLog
    from recorder.mcap_read import McapFile

    with McapFile(src) as f, McapLog(dst, chunk_size=chunk_size) as out:
        n = 0
        for ch, log_time, pub, _seq, data in f.messages():
            if ch.kind is None:
                continue
            out.write_topic(ch.topic, data, log_time, pub)
            n += 1
    return n


def chunk_bodies(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of the body of every top-level chunk record of an MCAP file, in file order."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            out.append((pos + 9, pos + 9 + length))
        if op == 0x0F:  # data end
            break
        pos += 9 + length
    return out


def damaged_copy(src: Path, tmp: Path) -> tuple[Path, list[tuple[int, int]]]:
    """``src`` rewritten in small chunks with one byte flipped inside the middle chunk; and the chunk bodies."""
    small = tmp / "small.mcap"
    small_chunks(src, small)
    data = bytearray(small.read_bytes())
    bodies = chunk_bodies(data)
    assert len(bodies) > 4
    start, end = bodies[len(bodies) // 2]
    data[(start + end) // 2] ^= 0xFF
    bad = tmp / "bad.mcap"
    bad.write_bytes(bytes(data))
    return bad, bodies


def cut(src: Path, dst: Path, size: int) -> Path:
    """The first ``size`` bytes of ``src``: what a writer killed at that point leaves."""
    dst.write_bytes(src.read_bytes()[:size])
    return dst
