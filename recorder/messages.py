"""Cheap structural decoding of concord payloads, for the recorder's hot path and for readers.

:func:`parse` checks what a recorder must know to file a message: that it
parses as its kind's protobuf type, that its fixed-size vectors have their
sizes, and that a segment index agrees with the key.  The full semantic check
(finite values, orthonormal rotations) is :func:`bus_config.wire.codec.decode`;
``validate="full"`` selects it.  This module reads no file (the recorder's core imports it): the
messages of an MCAP file are :func:`recorder.mcap_messages.decoded`.
"""

from __future__ import annotations

from typing import Any

from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from bus_config.wire.schema import MESSAGE_TYPES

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
