"""Cheap structural decoding of concord payloads, for the recorder's hot path and for readers.

:func:`parse` checks what a recorder must know to file a message: that it
parses as its kind's protobuf type, that its fixed-size vectors have their
sizes, and that a segment index agrees with the key.  The full semantic check
(finite values, orthonormal rotations) is :func:`bus_config.wire.codec.decode`;
``validate="full"`` selects it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from typing import Any

from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from bus_config.wire.schema import MESSAGE_TYPES
from recorder.mcap_read import McapChannel, McapFile

_SIZES: dict[str, tuple[tuple[str, int], ...]] = {
    "sense": (("p", 3), ("rel", 9)),
    "state": (("p", 3), ("rel", 9)),
    "cmd": (("v", 3), ("omega", 3)),
    "term": (("u", 3),),
    "tip": (("tip", 3), ("r_end", 9)),
}
_INDEXED = frozenset(("sense", "state", "cmd"))
_FROM = {kind: cls.FromString for kind, cls in MESSAGE_TYPES.items()}


def parse(kind: str, data: bytes, index: int | None = None, validate: str = "parse") -> Any:
    """The message of ``kind`` in ``data``; raises :class:`BadMessage` if it is malformed.

    ``validate="full"`` applies :func:`bus_config.wire.codec.decode` instead.
    """
    if validate == "full":
        return codec.decode(kind, data, index=index)
    from_string = _FROM.get(kind)
    if from_string is None:
        raise BadMessage("kind", f"no message travels on kind {kind!r}")
    try:
        msg = from_string(data)
    except Exception as exc:  # DecodeError and friends
        raise BadMessage("parse", f"{kind}: {type(exc).__name__}") from None
    for name, n in _SIZES.get(kind, ()):
        if len(getattr(msg, name)) != n:
            raise BadMessage("size", f"{kind}.{name} has {len(getattr(msg, name))} values, expected {n}")
    if index is not None and kind in _INDEXED and msg.index != index:
        raise BadMessage("index", f"{kind}.index {msg.index} but the key says {index}")
    return msg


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
                if kind is None or kind not in _FROM:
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
