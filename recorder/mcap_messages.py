"""The concord messages of an MCAP file, parsed as the recorder reads them (:mod:`recorder.messages`).

The reading is :mod:`recorder.mcap_read`; the parsing, which reads no file, is :mod:`recorder.messages`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from typing import Any

from bus_config.wire.codec import BadMessage
from bus_config.wire.schema import MESSAGE_TYPES
from recorder.mcap_read import McapChannel, McapFile
from recorder.messages import parse


def decoded(
    path: str | os.PathLike[str],
    kinds: Iterable[str] | None = None,
    *,
    stats: dict[str, Any] | None = None,
    validate: str = "parse",
) -> Iterator[tuple[McapChannel, int, Any]]:
    """``(channel, log_time, message)`` for every well-formed concord message of ``path``.

    Malformed payloads are skipped and counted in ``stats["malformed"]``; with ``validate="full"`` so is
    every message its receiver would refuse (NaN, a rotation that is none: :func:`bus_config.wire.codec.decode`).
    ``stats`` also receives ``messages`` (all records seen), ``complete``, ``chunks`` and ``bad_chunks``.
    """
    with McapFile(path) as f:
        bad = 0
        try:
            for ch, log_time, _pub, _seq, data in f.messages(kinds):
                kind = ch.kind
                if kind is None or kind not in MESSAGE_TYPES:
                    continue
                try:
                    msg = parse(kind, data, ch.index, validate)
                except BadMessage:
                    bad += 1
                    continue
                yield ch, log_time, msg
        finally:
            if stats is not None:
                stats.update(messages=f.seen, malformed=bad, complete=f.complete, chunks=f.chunks,
                             bad_chunks=f.bad_chunks, truncated_bytes=f.truncated_bytes)
