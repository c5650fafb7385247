"""The proto3 wire format of the loop's messages, written with :mod:`struct` (bus_config/wire/concord.proto).

Sense, State, Cmd, LeaderTerm and Tip travel once per segment and round, and protobuf's Python
binding spends most of an encode turning each float of a repeated field into its own (about
0.2 µs a value).  These writers give the same bytes as ``SerializeToString`` of the same message
(fields in field-number order; a scalar at its default left out, ``-0.0`` kept; repeated doubles
packed; an ``optional`` field written whenever set), which tests/unit/bus_config/test_writer.py
checks against protobuf field by field.  Decoding stays protobuf's (``codec.decode``).

Integers are taken as protobuf takes them (``operator.index``: a float is a TypeError) and checked
against their field's range (ValueError); a repeated field's values must be numbers (TypeError).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from operator import index as _int

_D = struct.Struct("<d")
_D3 = struct.Struct("<3d")
_D9 = struct.Struct("<9d")
U32 = 2**32
U64 = 2**64


_ONE_BYTE = [bytes((n,)) for n in range(0x80)]


def varint(n: int) -> bytes:
    """``n`` (0 <= n < 2**64) as a base-128 varint."""
    if n < 0x80:
        return _ONE_BYTE[n]
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _uint(tag: bytes, value: object, limit: int, name: str) -> bytes:
    """A varint field (uint32/uint64/bool): nothing at 0."""
    n = _int(value)  # type: ignore[arg-type]
    if 0 < n < 0x80:
        return tag + _ONE_BYTE[n]
    if not 0 <= n < limit:
        raise ValueError(f"{name}={n} outside 0..{limit - 1}")
    return tag + varint(n) if n else b""


def _double(tag: bytes, value: float) -> bytes:
    """An implicit-presence double: nothing at +0.0 (any other bit pattern, -0.0 too, is written)."""
    raw = _D.pack(value)
    return b"" if raw == b"\0\0\0\0\0\0\0\0" else tag + raw


def _packed(tag_and_length: bytes, form: struct.Struct, values: Sequence[float], name: str) -> bytes:
    try:
        return tag_and_length + form.pack(*values)
    except struct.error:
        raise TypeError(f"{name} needs numbers") from None


def _bool(tag: bytes, value: object) -> bytes:
    return tag + b"\x01" if value else b""


def sense(tick: int, stage: int, index: int, sim_time: float, p: Sequence[float], rel: Sequence[float],
          has_prev: bool, has_next: bool, is_end: bool, prev_index: int, next_index: int, realtime: bool,
          final: bool) -> bytes:
    """Sense: ``p`` 3 values, ``rel`` 9."""
    return b"".join((
        _uint(b"\x08", tick, U64, "tick"), _uint(b"\x10", stage, U32, "stage"), _uint(b"\x18", index, U32, "index"),
        _double(b"\x21", sim_time), _packed(b"\x2a\x18", _D3, p, "p"), _packed(b"\x32\x48", _D9, rel, "rel"),
        _bool(b"\x38", has_prev), _bool(b"\x40", has_next), _bool(b"\x48", is_end),
        _uint(b"\x50", prev_index, U32, "prev_index"), _uint(b"\x58", next_index, U32, "next_index"),
        _bool(b"\x60", realtime), _bool(b"\x68", final)))


def state(tick: int, stage: int, index: int, p: Sequence[float], rel: Sequence[float], waiting: bool, relay: float,
          relayed: bool) -> bytes:
    """State: ``p`` 3 values, ``rel`` 9."""
    return b"".join((
        _uint(b"\x08", tick, U64, "tick"), _uint(b"\x10", stage, U32, "stage"), _uint(b"\x18", index, U32, "index"),
        _packed(b"\x22\x18", _D3, p, "p"), _packed(b"\x2a\x48", _D9, rel, "rel"), _bool(b"\x30", waiting),
        _double(b"\x39", relay), _bool(b"\x40", relayed)))


def cmd(tick: int, stage: int, index: int, v: Sequence[float], omega: Sequence[float],
        null_omega: Sequence[float] | None, pcc: Sequence[float] | None, with_term: bool) -> bytes:
    """Cmd: ``v``, ``omega`` and ``null_omega`` (or None) 3 values each; ``pcc`` the four optional doubles, or
    None."""
    parts = [_uint(b"\x08", tick, U64, "tick"), _uint(b"\x10", stage, U32, "stage"),
             _uint(b"\x18", index, U32, "index"), _packed(b"\x22\x18", _D3, v, "v"),
             _packed(b"\x2a\x18", _D3, omega, "omega")]
    if null_omega is not None:
        parts.append(_packed(b"\x32\x18", _D3, null_omega, "null_omega"))
    if pcc is not None:
        length_rate, bend_rate, frame_rate, damping = pcc
        parts += [b"\x39", _D.pack(length_rate), b"\x41", _D.pack(bend_rate), b"\x49", _D.pack(frame_rate),
                  b"\x51", _D.pack(damping)]
    parts.append(_bool(b"\x58", with_term))
    return b"".join(parts)


def term(tick: int, stage: int, index: int, u: Sequence[float], waypoint: int, error: float) -> bytes:
    """LeaderTerm: ``u`` 3 values."""
    return b"".join((
        _uint(b"\x08", tick, U64, "tick"), _uint(b"\x10", stage, U32, "stage"), _uint(b"\x18", index, U32, "index"),
        _packed(b"\x22\x18", _D3, u, "u"), _uint(b"\x28", waypoint, U32, "waypoint"), _double(b"\x31", error)))


def tip(tick: int, stage: int, sim_time: float, tip_: Sequence[float], r_end: Sequence[float], segments: int,
        end_index: int, realtime: bool) -> bytes:
    """Tip: ``tip_`` 3 values, ``r_end`` 9."""
    return b"".join((
        _uint(b"\x08", tick, U64, "tick"), _uint(b"\x10", stage, U32, "stage"), _double(b"\x19", sim_time),
        _packed(b"\x22\x18", _D3, tip_, "tip"), _packed(b"\x2a\x48", _D9, r_end, "r_end"),
        _uint(b"\x30", segments, U32, "segments"), _uint(b"\x38", end_index, U32, "end_index"),
        _bool(b"\x40", realtime)))
