"""Encoding and validation of every bus payload.

``decode`` is the only way an incoming payload should become a message: for
any bytes it either returns a validated protobuf message or raises
:class:`BadMessage` (never anything else).  Encoders take numpy arrays (or
sequences) and keep float64 bits exactly; they check sizes, not values.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

from google.protobuf.message import Message

from bus_config.defaults import (
    MAX_CMD_RATE,
    MAX_DETAIL,
    MAX_PAYLOAD,
    MAX_POSITION,
    MAX_SEGMENTS,
    MAX_SENDER,
    MAX_STRING,
    MAX_WAYPOINTS,
    REALISATIONS,
    ROTATION_TOL,
)
from bus_config.wire import concord_pb2 as pb
from bus_config.wire import keys as _keys
from bus_config.wire.schema import MESSAGE_TYPES

if TYPE_CHECKING:  # numpy is imported where arrays are used: an agent's process never loads it (RSS)
    import numpy as np

    ArrayLike = Sequence[float] | np.ndarray

MAX_TARGET_POINTS = MAX_WAYPOINTS  # the most waypoints a Target may carry


class BadMessage(ValueError):  # noqa: N818 - the name is part of the API
    """An incoming payload was rejected; ``reason`` is a short stable category."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


# --------------------------------------------------------------------------- decode

_STRINGS: dict[str, tuple[str, ...]] = {"event": ("kind", "source"), "control": ("command", "sender"),
                                        "target": ("sender",)}
#: a PCC command's realisation (docs/design.md, "PCC plant"): all four fields, or none
PCC_FIELDS = ("length_rate", "bend_rate", "frame_rate", "damping")
_isfinite = math.isfinite


def check_rotation(kind: str, name: str, r: Sequence[float]) -> None:
    """Orthonormal rows and det +1 within ROTATION_TOL (pure Python: 9 numbers, written out).

    Raises :class:`BadMessage`; the caller checks finiteness first (a NaN passes every comparison).
    """
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
    tol = ROTATION_TOL
    if (abs(r0 * r0 + r1 * r1 + r2 * r2 - 1.0) > tol or abs(r0 * r3 + r1 * r4 + r2 * r5) > tol
            or abs(r0 * r6 + r1 * r7 + r2 * r8) > tol or abs(r3 * r3 + r4 * r4 + r5 * r5 - 1.0) > tol
            or abs(r3 * r6 + r4 * r7 + r5 * r8) > tol or abs(r6 * r6 + r7 * r7 + r8 * r8 - 1.0) > tol):
        raise BadMessage("rotation", f"{kind}.{name} is not orthonormal")
    det = r0 * (r4 * r8 - r5 * r7) - r1 * (r3 * r8 - r5 * r6) + r2 * (r3 * r7 - r4 * r6)
    if abs(det - 1.0) > tol:
        raise BadMessage("rotation", f"{kind}.{name} has det {det:.9g}, not +1")


def _floats(kind: str, name: str, field: list[float], n: int) -> list[float]:
    """``field`` (a list copied out of a repeated double) if it holds ``n`` finite values; else BadMessage."""
    if len(field) != n:
        raise BadMessage("size", f"{kind}.{name} has {len(field)} values, expected {n}")
    if not _isfinite(sum(field)):  # a NaN or an inf among them, or a sum that overflows: look closer
        for x in field:
            if not _isfinite(x):
                raise BadMessage("nonfinite", f"{kind}.{name} holds {x!r}")
    return field


def _bounded(kind: str, name: str, field: list[float], bound: float) -> None:
    """Each value of the 3-vector ``field`` (finite already) within ``bound`` in magnitude; else BadMessage range."""
    x, y, z = field
    if not (-bound <= x <= bound and -bound <= y <= bound and -bound <= z <= bound):
        raise BadMessage("range", f"{kind}.{name} beyond +-{bound:g}: {max(map(abs, field))!r}")


def _finite(kind: str, name: str, x: float) -> None:
    if not _isfinite(x):
        raise BadMessage("nonfinite", f"{kind}.{name} is {x!r}")


def _check_index(kind: str, i: int, index: int | None, max_index: int | None) -> None:
    """A segment index in 1..max_index, equal to ``index`` (the key's) when given."""
    if i < 1 or (max_index is not None and i > max_index):
        raise BadMessage("index", f"{kind}.index {i} outside 1..{max_index if max_index is not None else 'N'}")
    if index is not None and i != index:
        raise BadMessage("index", f"{kind}.index {i} but expected {index}")


def _validate_sense(msg: Any, index: int | None, max_index: int | None) -> None:
    _bounded("sense", "p", _floats("sense", "p", msg.p[:], 3), MAX_POSITION)
    rel = _floats("sense", "rel", msg.rel[:], 9)
    _finite("sense", "sim_time", msg.sim_time)
    check_rotation("sense", "rel", rel)
    i = msg.index
    _check_index("sense", i, index, max_index)
    prev, nxt = msg.prev_index, msg.next_index
    too_far = max_index is not None and nxt > max_index
    if (prev and not prev < i) or (nxt and (nxt <= i or too_far)):
        raise BadMessage("index", f"sense {i}: neighbours {prev}/{nxt} out of order")
    if msg.HasField("realise") and msg.realise not in REALISATIONS:
        raise BadMessage("value", f"sense {i}: realise {msg.realise[:20]!r} is none of {', '.join(REALISATIONS)}")


def _validate_state(msg: Any, index: int | None, max_index: int | None) -> None:
    _bounded("state", "p", _floats("state", "p", msg.p[:], 3), MAX_POSITION)
    rel = _floats("state", "rel", msg.rel[:], 9)
    _finite("state", "relay", msg.relay)
    check_rotation("state", "rel", rel)
    _check_index("state", msg.index, index, max_index)


def _validate_cmd(msg: Any, index: int | None, max_index: int | None) -> None:
    _floats("cmd", "v", msg.v[:], 3)
    _floats("cmd", "omega", msg.omega[:], 3)
    _check_index("cmd", msg.index, index, max_index)
    turn = msg.null_omega[:]
    if turn:
        if len(turn) != 3:
            raise BadMessage("size", f"cmd.null_omega has {len(turn)} values, expected 0 or 3")
        if not all(map(_isfinite, turn)):
            raise BadMessage("nonfinite", "cmd.null_omega holds NaN or inf")
    if any(map(msg.HasField, PCC_FIELDS)):
        _check_pcc(msg)


def _validate_term(msg: Any, index: int | None, max_index: int | None) -> None:
    _bounded("term", "u", _floats("term", "u", msg.u[:], 3), MAX_CMD_RATE)
    _finite("term", "error", msg.error)
    _check_index("term", msg.index, index, max_index)
    if msg.error < 0.0:
        raise BadMessage("value", f"term.error {msg.error!r} is negative")


def _validate_tip(msg: Any, index: int | None, max_index: int | None) -> None:
    tip = _floats("tip", "tip", msg.tip[:], 3)
    r_end = _floats("tip", "r_end", msg.r_end[:], 9)
    _finite("tip", "sim_time", msg.sim_time)
    check_rotation("tip", "r_end", r_end)
    n = msg.segments
    if not 1 <= n <= MAX_SEGMENTS or msg.end_index > n:
        raise BadMessage("index", f"tip: end segment {msg.end_index} of {n} segments (1..{MAX_SEGMENTS})")
    _bounded("tip", "tip", tip, MAX_POSITION)


def _validate_target(msg: Any, index: int | None, max_index: int | None) -> None:
    _finite("target", "gamma", msg.gamma)
    n = len(msg.points)
    if n == 0 or n % 3 or n > 3 * MAX_TARGET_POINTS:
        raise BadMessage("size", f"target.points has {n} values, expected 3*k with 1 <= k <= {MAX_TARGET_POINTS}")
    if not all(map(_isfinite, msg.points)):
        raise BadMessage("nonfinite", "target.points holds NaN or inf")
    if msg.gamma < 0.0:
        raise BadMessage("gamma", f"target.gamma {msg.gamma!r} is negative")
    _check_strings("target", msg)


def _validate_event(msg: Any, index: int | None, max_index: int | None) -> None:
    _finite("event", "sim_time", msg.sim_time)
    seg = msg.segment
    if seg < 0 or (max_index is not None and seg > max_index):
        raise BadMessage("index", f"event.segment {seg} outside 0..{max_index if max_index is not None else 'N'}")
    _check_strings("event", msg)
    if len(msg.detail) > MAX_DETAIL:  # a run's config event is the longest a run sends
        raise BadMessage("string", f"event.detail longer than {MAX_DETAIL} characters")


def _validate_control(msg: Any, index: int | None, max_index: int | None) -> None:
    _check_strings("control", msg)


def _check_strings(kind: str, msg: Any) -> None:
    for name in _STRINGS[kind]:
        if len(getattr(msg, name)) > MAX_STRING:
            raise BadMessage("string", f"{kind}.{name} longer than {MAX_STRING} characters")


#: kind -> its validator, each rule written out (a generic walk over the fields cost a third more per message)
_VALIDATORS = {"sense": _validate_sense, "state": _validate_state, "cmd": _validate_cmd, "term": _validate_term,
               "tip": _validate_tip, "target": _validate_target, "event": _validate_event,
               "control": _validate_control}


def _check_pcc(msg: Any) -> None:
    """A PCC command: ``length_rate``, ``bend_rate``, ``frame_rate`` and ``damping`` all there, finite, the damping
    not negative."""
    missing = [name for name in PCC_FIELDS if not msg.HasField(name)]
    if missing:
        raise BadMessage("size", f"cmd: a PCC command without {', '.join(missing)} (it carries all four or none)")
    for name in PCC_FIELDS:
        if not _isfinite(getattr(msg, name)):
            raise BadMessage("nonfinite", f"cmd.{name} is {getattr(msg, name)!r}")
    if msg.damping < 0.0:
        raise BadMessage("value", f"cmd.damping {msg.damping!r} is negative")


def decode(
    kind: str,
    payload: bytes | bytearray | memoryview,
    *,
    index: int | None = None,
    max_index: int | None = None,
) -> Any:
    """Parse and validate a payload of ``kind`` (``sense``, ``state``, ``cmd``, ``term``,
    ``tip``, ``target``, ``event``, ``control``).

    ``index``: the segment index the message must carry (e.g. taken from its key);
    ``max_index``: N, the upper bound of indices (and of Event.segment).
    Raises :class:`BadMessage` and nothing else for any payload.
    """
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise BadMessage("kind", f"no message travels on kind {kind!r}")
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise BadMessage("parse", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > MAX_PAYLOAD:
        raise BadMessage("size", f"payload of {len(payload)} bytes is too large")
    try:
        msg = cls.FromString(payload if type(payload) is bytes else bytes(payload))
    except Exception as exc:  # DecodeError, RuntimeError, ...: all mean "does not parse"
        raise BadMessage("parse", f"{kind}: {type(exc).__name__}") from None
    try:
        _VALIDATORS[kind](msg, index, max_index)
    except BadMessage:
        raise
    except Exception as exc:  # defensive: validation must never leak another type
        raise BadMessage("invalid", f"{kind}: {type(exc).__name__}: {exc}") from None
    return msg


def decode_key(
    key: str,
    payload: bytes | bytearray | memoryview,
    *,
    max_index: int | None = None,
    robot: str | None = None,
) -> tuple[str, int | None, Any]:
    """Decode a payload by the key it arrived on: ``(kind, index, message)``.

    The key's segment index must equal the message's index; with ``robot`` the
    key must belong to that robot.  Raises only :class:`BadMessage`.
    """
    try:
        key_robot, kind, index = _keys.parse(str(key))
    except ValueError as exc:
        raise BadMessage("key", str(exc)) from None
    if robot is not None and key_robot != robot:
        raise BadMessage("key", f"key {key!r} belongs to robot {key_robot!r}, not {robot!r}")
    if kind == "alive":
        raise BadMessage("key", f"liveliness key {key!r} carries no message")
    return kind, index, decode(kind, payload, index=index, max_index=max_index)


# --------------------------------------------------------------------------- numpy helpers


def vec3(field: Iterable[float]) -> np.ndarray:
    """A repeated double field of 3 values as a float64 array of shape (3,)."""
    import numpy as np

    a = np.array(field, dtype=np.float64)
    if a.shape != (3,):
        raise BadMessage("size", f"expected 3 values, got shape {a.shape}")
    return a


def mat3(field: Iterable[float]) -> np.ndarray:
    """A repeated double field of 9 row-major values as a float64 (3, 3) array."""
    import numpy as np

    a = np.array(field, dtype=np.float64)
    if a.shape != (9,):
        raise BadMessage("size", f"expected 9 values, got shape {a.shape}")
    return a.reshape(3, 3)


def points(field: Iterable[float]) -> np.ndarray:
    """Target.points as a float64 array of shape (M, 3)."""
    import numpy as np

    a = np.array(field, dtype=np.float64)
    if a.ndim != 1 or a.size % 3:
        raise BadMessage("size", f"expected 3*M values, got shape {a.shape}")
    return a.reshape(-1, 3)


# --------------------------------------------------------------------------- encoders


def _flat(value: ArrayLike, n: int, what: str) -> list[float]:
    if type(value) is list and len(value) == n:
        return value  # n numbers (e.g. from ndarray.tolist()); the protobuf field rejects non-numbers
    import numpy as np

    a = np.asarray(value, dtype=np.float64)
    if a.size != n:
        raise ValueError(f"{what} needs {n} values, got shape {a.shape}")
    return a.reshape(-1).tolist()  # C order = row-major; tolist keeps every bit


def encode_sense(
    tick: int,
    stage: int,
    index: int,
    sim_time: float,
    p: ArrayLike,
    rel: ArrayLike,
    has_prev: bool,
    has_next: bool,
    is_end: bool = False,
    prev_index: int = 0,
    next_index: int = 0,
    realtime: bool = False,
    final: bool = False,
    pcc: bool | None = None,
    realise: str | None = None,
) -> bytes:
    """Sense (plant -> agent ``index``); ``rel`` is (3, 3) or 9 row-major values; ``pcc``: the plant's kind (None:
    not said, as a plant said before the field existed); ``realise``: a PCC run's realisation (None: not said)."""
    msg = pb.Sense(tick=tick, stage=stage, index=index, sim_time=float(sim_time),
                   has_prev=bool(has_prev), has_next=bool(has_next), is_end=bool(is_end),
                   prev_index=prev_index, next_index=next_index, realtime=bool(realtime), final=bool(final))
    if pcc is not None:
        msg.pcc = bool(pcc)
    if realise is not None:
        msg.realise = realise
    msg.p.extend(_flat(p, 3, "p"))
    msg.rel.extend(_flat(rel, 9, "rel"))
    return msg.SerializeToString()


def encode_state(tick: int, stage: int, index: int, p: ArrayLike, rel: ArrayLike, waiting: bool = False,
                 relay: float = 0.0, relayed: bool = False) -> bytes:
    """State (agent ``index`` -> neighbours); ``waiting`` marks a re-send of a round the sender is stuck in;
    ``relay``: the PCC frame rate it passes down the chain (0: none), of this round if ``relayed``, else of the
    round before."""
    msg = pb.State(tick=tick, stage=stage, index=index, waiting=waiting, relay=relay, relayed=relayed)
    msg.p.extend(_flat(p, 3, "p"))
    msg.rel.extend(_flat(rel, 9, "rel"))
    return msg.SerializeToString()


def encode_cmd(tick: int, stage: int, index: int, v: ArrayLike, omega: ArrayLike,
               null_omega: ArrayLike | None = None, pcc: Sequence[float] | None = None,
               with_term: bool = False) -> bytes:
    """Cmd (agent ``index`` -> plant); ``null_omega``: the shape term's null-space turn, or None; ``pcc``: the
    realisation on a PCC plant, ``(L', a', psi', damping)``, or None; ``with_term``: the live end's command
    holds the leader's term."""
    msg = pb.Cmd(tick=tick, stage=stage, index=index, with_term=with_term)
    msg.v.extend(_flat(v, 3, "v"))
    msg.omega.extend(_flat(omega, 3, "omega"))
    if null_omega is not None:
        msg.null_omega.extend(_flat(null_omega, 3, "null_omega"))
    if pcc is not None:
        msg.length_rate, msg.bend_rate, msg.frame_rate, msg.damping = pcc
    return msg.SerializeToString()


def encode_term(
    tick: int, stage: int, index: int, u: ArrayLike, waypoint: int = 0, error: float = 0.0
) -> bytes:
    """LeaderTerm (leader -> end segment ``index``)."""
    msg = pb.LeaderTerm(tick=tick, stage=stage, index=index, waypoint=waypoint, error=float(error))
    msg.u.extend(_flat(u, 3, "u"))
    return msg.SerializeToString()


def encode_tip(
    tick: int, stage: int, sim_time: float, tip: ArrayLike, r_end: ArrayLike, segments: int, end_index: int = 0,
    realtime: bool = False,
) -> bytes:
    """Tip (plant -> leader, viewers); ``r_end`` is the frame of the live end segment ``end_index``;
    ``realtime``: the plant's mode, which the leader follows."""
    msg = pb.Tip(tick=tick, stage=stage, sim_time=float(sim_time), segments=segments, end_index=end_index,
                 realtime=realtime)
    msg.tip.extend(_flat(tip, 3, "tip"))
    msg.r_end.extend(_flat(r_end, 9, "r_end"))
    return msg.SerializeToString()


def encode_target(points: ArrayLike, gamma: float = 0.0, sender: str = "") -> bytes:
    """Target: one point (3,) or waypoints (M, 3); ``gamma`` 0 keeps the leader's; ``sender`` names who sends it."""
    import numpy as np

    a = np.asarray(points, dtype=np.float64)
    if a.size == 0 or a.size % 3 or a.size > 3 * MAX_TARGET_POINTS:
        raise ValueError(f"points needs 3*M values (1 <= M <= {MAX_TARGET_POINTS}), got shape {a.shape}")
    msg = pb.Target(gamma=float(gamma), sender=sender)
    msg.points.extend(a.reshape(-1).tolist())
    return msg.SerializeToString()


def detail_text(detail: Mapping[str, Any]) -> str:
    """An event's mapping ``detail`` as the event carries it: compact JSON (at most ``MAX_DETAIL`` characters)."""
    return json.dumps(detail, separators=(",", ":"), sort_keys=True, default=str)


def encode_event(
    kind: str,
    source: str,
    *,
    tick: int = 0,
    sim_time: float = 0.0,
    segment: int = 0,
    detail: str | Mapping[str, Any] = "",
) -> bytes:
    """Event; a mapping ``detail`` is sent as compact JSON (:func:`detail_text`)."""
    if not isinstance(detail, str):
        detail = detail_text(detail)
    msg = pb.Event(tick=tick, sim_time=float(sim_time), kind=kind, source=source,
                   segment=segment, detail=detail)
    return msg.SerializeToString()


def encode_control(command: str, sender: str = "") -> bytes:
    """Control (launcher/operator -> plant), e.g. ``"stop"``; ``sender`` names who sends it."""
    return pb.Control(command=command, sender=sender).SerializeToString()


def sender_name(sender: str) -> str:
    """A target's or control's ``sender`` as logs and events carry it: its first ``MAX_SENDER`` characters, each
    unprintable one as ``?`` (the field is any string up to ``MAX_STRING``; an event must stay valid)."""
    return "".join(c if c.isprintable() else "?" for c in sender[:MAX_SENDER])


def encode(msg: Message) -> bytes:
    """Serialize any concord message."""
    return msg.SerializeToString()


# --------------------------------------------------------------------------- claims (queries, not publications)

#: Longest accepted claimer id, in characters.
MAX_CLAIMER = 256
MAX_CLAIM_PAYLOAD = 4096


@dataclass(frozen=True)
class Slot:
    """What a claimer is told: its index and whether it is the end segment."""

    index: int
    is_end: bool


def _check_claimer(claimer: str) -> str:
    if not claimer or len(claimer) > MAX_CLAIMER:
        raise BadMessage("claimer", f"claimer id must be 1-{MAX_CLAIMER} characters")
    return claimer


_Claims = TypeVar("_Claims", pb.Claim, pb.ClaimReply)


def _parse(cls: type[_Claims], payload: bytes | bytearray | memoryview | None, what: str) -> _Claims:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise BadMessage("parse", f"{what}: no payload")
    if len(payload) > MAX_CLAIM_PAYLOAD:
        raise BadMessage("size", f"{what} of {len(payload)} bytes is too large")
    try:
        msg = cls.FromString(payload if type(payload) is bytes else bytes(payload))
    except Exception as exc:  # any parse failure means "bad message"
        raise BadMessage("parse", f"{what}: {type(exc).__name__}") from None
    return msg


def encode_claim(claimer: str) -> bytes:
    """The query payload of a claim."""
    return pb.Claim(claimer=_check_claimer(claimer)).SerializeToString()


def decode_claim(payload: bytes | bytearray | memoryview | None) -> str:
    """The claimer id of a claim query; raises :class:`BadMessage` only."""
    return _check_claimer(_parse(pb.Claim, payload, "claim").claimer)


def encode_claim_reply(claimer: str, slot: Slot | None, hold: float) -> bytes:
    """The plant's reply: the reserved slot, or index 0 when none is free."""
    return pb.ClaimReply(claimer=claimer, index=slot.index if slot else 0,
                         is_end=bool(slot and slot.is_end), hold=hold).SerializeToString()


def decode_claim_reply(payload: bytes | bytearray | memoryview, claimer: str) -> Slot | None:
    """The slot in a reply meant for ``claimer`` (None: none free); raises :class:`BadMessage` only."""
    msg = _parse(pb.ClaimReply, payload, "claim reply")
    if msg.claimer != claimer:
        raise BadMessage("claimer", f"reply for {msg.claimer!r}, not {claimer!r}")
    if msg.index == 0:
        return None
    return Slot(int(msg.index), bool(msg.is_end))
