"""Hostile payloads for the fuzz tests: one mutator, three sources of randomness.

:func:`hostile` turns a valid encoding into something an attacker (or a broken
peer) could send: random bytes, flipped bytes, truncations, splices with other
kinds, trailing garbage, re-sent copies, and field-level edits of a parsed copy
(doubles set to NaN, inf, huge or subnormal values, wrong vector sizes, wrong
indices, future and past ticks, huge stages, flipped flags, over-long strings,
perturbed rotations).  The randomness comes from a :class:`Source`: Python's
``random`` (the live fuzzer), a hypothesis ``data`` object (the unit tests) or
an atheris ``FuzzedDataProvider`` (``tests/fuzz_atheris.py``).  :class:`Driver` feeds
one node core by hand and checks what it publishes.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from bus_config.node.core import Publish, Subscribe
from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from bus_config.wire.schema import MESSAGE_TYPES

KINDS: tuple[str, ...] = tuple(MESSAGE_TYPES)
SPECIAL_DOUBLES = (math.nan, -math.nan, math.inf, -math.inf, 1e308, -1e308, 1.7976931348623157e308, 5e-324, -0.0,
                   1e150, -1e200, 1e12, 3.0e6)


class Source(Protocol):
    def int(self, lo: int, hi: int) -> int: ...  # inclusive
    def bytes(self, n: int) -> bytes: ...


class RandomSource:
    """``random.Random`` as a :class:`Source`."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng

    def int(self, lo: int, hi: int) -> int:
        return self.rng.randint(lo, hi)

    def bytes(self, n: int) -> bytes:
        return self.rng.randbytes(n)


class HypothesisSource:
    """A hypothesis ``st.data()`` object as a :class:`Source`."""

    def __init__(self, data: Any) -> None:
        from hypothesis import strategies as st

        self.data, self.st = data, st

    def int(self, lo: int, hi: int) -> int:
        return self.data.draw(self.st.integers(lo, hi))

    def bytes(self, n: int) -> bytes:
        return self.data.draw(self.st.binary(min_size=n, max_size=n))


def choice(src: Source, seq: Sequence[Any]) -> Any:
    return seq[src.int(0, len(seq) - 1)]


def rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def valid(kind: str, *, tick: int = 10, stage: int = 0, index: int = 2, n: int = 3, **over: Any) -> bytes:
    """A valid encoding of ``kind`` for round (tick, stage) and segment ``index`` of ``n``."""
    r = rot_z(0.3)
    if kind == "sense":
        return codec.encode_sense(tick, stage, index, tick * 0.01, over.get("p", [0.9, 0.2, 0.0]), r,
                                  over.get("has_prev", index > 1), over.get("has_next", index < n),
                                  over.get("is_end", index == n), realtime=over.get("realtime", False),
                                  pcc=over.get("pcc", False))  # a plant says its kind in every sense
    if kind == "state":
        return codec.encode_state(tick, stage, index, over.get("p", [0.9, 0.2, 0.0]), r, over.get("waiting", False))
    if kind == "cmd":
        return codec.encode_cmd(tick, stage, index, over.get("v", [0.1, -0.2, 0.0]), over.get("w", [0.0, 0.0, 0.3]))
    if kind == "term":
        return codec.encode_term(tick, stage, index, over.get("u", [0.5, -0.5, 0.0]), 0, 1.5)
    if kind == "tip":
        return codec.encode_tip(tick, stage, tick * 0.01, over.get("tip", [0.5, 2.5, 0.0]), r, n, index)
    if kind == "target":
        return codec.encode_target(over.get("points", [[-1.5, 2.0, 0.0]]), over.get("gamma", 0.0))
    if kind == "event":
        return codec.encode_event("join", "seg2", tick=tick, segment=index, detail={"a": 1})
    if kind == "control":
        return codec.encode_control(over.get("command", "noop"))
    raise ValueError(kind)


def _double_fields(msg: Any) -> list[tuple[str, bool]]:
    """(name, repeated) of every double field of ``msg``."""
    out = []
    for f in msg.DESCRIPTOR.fields:
        if f.type == f.TYPE_DOUBLE:
            out.append((f.name, f.is_repeated))
    return out


#: protobuf integer field type -> (lowest, highest) value
_INT_RANGES = {3: (-(2**63), 2**63 - 1), 4: (0, 2**64 - 1), 5: (-(2**31), 2**31 - 1), 6: (0, 2**64 - 1),
               7: (0, 2**32 - 1), 13: (0, 2**32 - 1), 15: (-(2**31), 2**31 - 1), 16: (-(2**63), 2**63 - 1),
               17: (-(2**31), 2**31 - 1), 18: (-(2**63), 2**63 - 1)}


def _int_fields(msg: Any) -> list[str]:
    return [f.name for f in msg.DESCRIPTOR.fields if f.type in _INT_RANGES and not f.is_repeated]


def edit_fields(src: Source, kind: str, raw: bytes, *, tick: int, n: int) -> bytes:
    """Parse ``raw`` and change one to three fields hostilely; serialize again."""
    msg = MESSAGE_TYPES[kind].FromString(raw)
    for _ in range(src.int(1, 3)):
        what = src.int(0, 7)
        doubles = _double_fields(msg)
        ints = _int_fields(msg)
        if what <= 1 and doubles:  # a special double value
            name, repeated = choice(src, doubles)
            value = choice(src, SPECIAL_DOUBLES)
            field = getattr(msg, name)
            if repeated and len(field):
                field[src.int(0, len(field) - 1)] = value
            elif repeated:
                field.append(value)
            else:
                setattr(msg, name, value)
        elif what == 2 and doubles:  # a wrong vector size
            name, repeated = choice(src, [d for d in doubles if d[1]] or doubles)
            field = getattr(msg, name)
            if repeated:
                if len(field) and src.int(0, 1):
                    del field[src.int(0, len(field) - 1)]
                else:
                    for _ in range(src.int(1, 40)):
                        field.append(0.25)
        elif what == 3 and "tick" in ints:  # future and past ticks
            msg.tick = min(2**64 - 1, choice(src, [tick + 1, tick + 2, tick + 63, tick + 64, tick + 65, tick + 1000,
                                                   tick + 10**6, 2**32, 2**63, 2**64 - 1, 0, max(tick - 1, 0)]))
        elif what == 4 and ints:  # indices, stages, counts
            name = choice(src, ints)
            low, top = _INT_RANGES[msg.DESCRIPTOR.fields_by_name[name].type]
            setattr(msg, name, choice(src, [0, 1, 2, 3, 4, 15, 16, n, n + 1, n + 7, top, low, src.int(low, top)]))
        elif what == 5:  # flags
            for f in msg.DESCRIPTOR.fields:
                if f.type == f.TYPE_BOOL and src.int(0, 1):
                    setattr(msg, f.name, not getattr(msg, f.name))
        elif what == 6:  # strings: long, odd characters
            strings = [f.name for f in msg.DESCRIPTOR.fields if f.type == f.TYPE_STRING]
            if strings:
                text = choice(src, ["stop", "", "\x00" * 10, "é" * 3000, "x" * (codec.MAX_STRING + 1),
                                    "{" * 500, "stop\n", "STOP"])
                setattr(msg, choice(src, strings), text)
        elif what == 7 and kind in ("sense", "state") and len(msg.rel) == 9:  # a nearly orthonormal rotation
            k = src.int(0, 8)
            msg.rel[k] = msg.rel[k] + choice(src, [1e-9, 1e-7, 2e-6, 1e-3, -1.0])
    return msg.SerializeToString()


def hostile(src: Source, kind: str, raw: bytes, *, tick: int = 10, n: int = 3,
            others: Callable[[str], bytes] | None = None) -> bytes:
    """One hostile payload derived from the valid encoding ``raw`` of ``kind``."""
    op = src.int(0, 9)
    if op == 0:  # random bytes
        return src.bytes(src.int(0, 300))
    if op == 1:  # flipped bytes
        out = bytearray(raw)
        for _ in range(src.int(1, 8)):
            if out:
                out[src.int(0, len(out) - 1)] = src.int(0, 255)
        return bytes(out)
    if op == 2:  # truncated
        return raw[: src.int(0, max(len(raw) - 1, 0))]
    if op == 3:  # spliced with another kind's encoding
        other = (others or (lambda k: valid(k, tick=tick, n=n)))(choice(src, KINDS))
        return raw[: src.int(0, len(raw))] + other[src.int(0, len(other)) :]
    if op == 4:  # trailing garbage (unknown fields, wrong wire types)
        return raw + src.bytes(src.int(1, 40))
    if op == 5:  # a re-sent copy
        return raw
    return edit_fields(src, kind, raw, tick=tick, n=n)


class Driver:
    """One node core fed by hand, with no bus: what it publishes and declares is recorded.

    ``now`` is the core's clock; :meth:`message` and :meth:`liveliness` may advance it first.
    """

    def __init__(self, core: Any, now: float = 1000.0) -> None:
        self.core, self.now = core, now
        self.published: list[tuple[str, bytes]] = []
        self.subscriptions: list[str] = []
        self.declared: list[Any] = []
        self.apply(core.start(now))

    def apply(self, outs: list[Any]) -> list[Publish]:
        """Record a core's outputs; its publications, in order."""
        pubs = []
        for out in outs:
            if isinstance(out, Publish):
                self.published.append((out.key, bytes(out.payload)))
                pubs.append(out)
            else:
                self.declared.append(out)
                if isinstance(out, Subscribe):
                    self.subscriptions.append(out.key)
        return pubs

    def message(self, key: str, payload: bytes, after: float = 0.0) -> list[Publish]:
        """``after`` s from the last input, ``payload`` arrives on ``key``."""
        self.now += after
        return self.apply(self.core.on_message(key, payload, self.now))

    def liveliness(self, key: str, alive: bool, after: float = 0.0) -> list[Publish]:
        self.now += after
        return self.apply(self.core.on_liveliness(key, alive, self.now))

    def timer(self) -> list[Publish]:
        """The core's timer fires (the clock jumps to it, never back); nothing if it has none."""
        if self.core.timer is None:
            return []
        self.now = max(self.now, self.core.timer)
        return self.apply(self.core.on_timer(self.now))

    def sent(self, kind: str) -> list[Any]:
        """Every published message of ``kind``, decoded; a publication that does not decode fails the test."""
        return [msg for k, msg in self.decoded() if k == kind]

    def decoded(self, max_index: int | None = None) -> list[tuple[str, Any]]:
        """Every publication as ``(kind, message)``; AssertionError if one is not valid (NaN, inf, garbage)."""
        out = []
        for key, payload in self.published:
            try:
                kind, _i, msg = codec.decode_key(key, payload, max_index=max_index)
            except BadMessage as exc:
                raise AssertionError(f"{type(self.core).__name__} published an invalid {key}: {exc}") from None
            out.append((kind, msg))
        return out
