"""Encoding and validation of every payload (bus_config/wire/codec.py).

The validator is checked against a reference written here from the rules the schema and
``codec.decode`` document (sizes from concord.proto, every double finite, rotations orthonormal
with det +1 within ROTATION_TOL, computed exactly in rationals, the index rules, the limits):
``decode`` must raise exactly when the reference finds a broken rule, with one of the
reasons it names, and for random, mutated and hostile payloads it may raise nothing but
``BadMessage``.  Each rule also has its boundary tested on both sides.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

import numpy as np
import pytest
from fuzzing import KINDS, HypothesisSource, hostile, valid
from google.protobuf.message import Message
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_config import defaults as D
from bus_config.wire import codec
from bus_config.wire import concord_pb2 as pb
from bus_config.wire.codec import BadMessage
from bus_config.wire.schema import MESSAGE_TYPES

TOL = codec.ROTATION_TOL
# Field sizes as concord.proto states them (its comments), not as the codec's tables do.
SIZES: dict[str, dict[str, int]] = {
    "sense": {"p": 3, "rel": 9}, "state": {"p": 3, "rel": 9}, "cmd": {"v": 3, "omega": 3}, "term": {"u": 3},
    "tip": {"tip": 3, "r_end": 9},
}
ROTATIONS = {"sense": "rel", "state": "rel", "tip": "r_end"}
STRINGS = {"event": ("kind", "source"), "control": ("command", "sender"), "target": ("sender",)}
#: the float evaluation of R R^T and det R differs from the exact value by far less than this (|entries| <= ~1)
ROUND_OFF = 1e-12
FUZZ = settings(max_examples=300, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def bits(a: object) -> list[int]:
    """The uint64 bit patterns of a float64 array-like."""
    return np.asarray(a, dtype=np.float64).reshape(-1).view(np.uint64).tolist()


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


#: a rotation with no zero entry: every term of the check and of the determinant counts
GENERIC = rot_z(0.4) @ rot_x(1.1) @ rot_z(-0.7)


# ======================================================================= the reference rules


def rotation_deviation(r: list[float]) -> Fraction:
    """max(|R R^T - I|, |det R - 1|), computed exactly (the floats as rationals)."""
    m = [[Fraction(r[3 * i + j]) for j in range(3)] for i in range(3)]
    gram = max(abs(sum(m[i][k] * m[j][k] for k in range(3)) - (1 if i == j else 0))
               for i in range(3) for j in range(3))
    det = (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
           + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))
    return max(gram, abs(det - 1))


def broken_rules(kind: str, payload: Any, index: int | None = None,
                 max_index: int | None = None) -> tuple[set[str], bool]:
    """The reasons of every rule ``payload`` breaks (empty: valid), and whether a rotation sits within round-off
    of the tolerance (then either verdict is right)."""
    cls = MESSAGE_TYPES.get(kind)
    if cls is None:
        return {"kind"}, False
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        return {"parse"}, False
    if len(payload) > codec.MAX_PAYLOAD:
        return {"size"}, False
    try:
        msg = cls.FromString(bytes(payload))
    except Exception:
        return {"parse"}, False
    return message_rules(kind, msg, index, max_index)


def message_rules(kind: str, msg: Message, index: int | None, max_index: int | None) -> tuple[set[str], bool]:
    broken: set[str] = set()
    for name, n in SIZES.get(kind, {}).items():
        if len(getattr(msg, name)) != n:
            broken.add("size")
    if kind == "cmd" and len(msg.null_omega) not in (0, 3):  # the shape term: none, or a 3-vector
        broken.add("size")
    if kind == "cmd":  # a PCC plant's realisation: all four fields or none, the damping not negative
        have = [msg.HasField(name) for name in ("length_rate", "bend_rate", "frame_rate", "damping")]
        if any(have) and not all(have):
            broken.add("size")
        if msg.damping < 0:
            broken.add("value")
    for f in msg.DESCRIPTOR.fields:  # every double of every message
        if f.type == f.TYPE_DOUBLE:
            values = list(getattr(msg, f.name)) if f.is_repeated else [getattr(msg, f.name)]
            if not all(map(math.isfinite, values)):
                broken.add("nonfinite")
    borderline = False
    rot = ROTATIONS.get(kind)
    if rot is not None and len(getattr(msg, rot)) == 9 and all(map(math.isfinite, getattr(msg, rot))):
        dev = rotation_deviation(list(getattr(msg, rot)))
        borderline = abs(dev - Fraction(TOL)) <= ROUND_OFF
        if dev > Fraction(TOL):
            broken.add("rotation")
    if "index" in msg.DESCRIPTOR.fields_by_name:
        i = msg.index
        if i < 1 or (max_index is not None and i > max_index) or (index is not None and i != index):
            broken.add("index")
    if kind == "sense":
        prev, nxt = msg.prev_index, msg.next_index
        if (prev and prev >= msg.index) or (nxt and (nxt <= msg.index or (max_index is not None and nxt > max_index))):
            broken.add("index")
        if msg.HasField("realise") and msg.realise not in D.REALISATIONS:  # a PCC run's realisation, if said
            broken.add("value")
    if kind == "term" and msg.error < 0:
        broken.add("value")
    # magnitudes no genuine run sends: a chord past a target's reach and a segment, a term past the command limit,
    # a tip past a target's reach and every segment; a tip's count of segments and its end among them
    bounds = {"sense": ("p", D.MAX_POSITION), "state": ("p", D.MAX_POSITION), "term": ("u", D.MAX_CMD_RATE),
              "tip": ("tip", D.MAX_POSITION)}
    name, bound = bounds.get(kind, (None, 0.0))
    if name is not None and any(math.isfinite(x) and abs(x) > bound for x in getattr(msg, name)):
        broken.add("range")
    if kind == "tip" and not (1 <= msg.segments <= D.MAX_SEGMENTS and msg.end_index <= msg.segments):
        broken.add("index")
    if kind == "target":
        n = len(msg.points)
        if n == 0 or n % 3 or n > 3 * codec.MAX_TARGET_POINTS:
            broken.add("size")
        if msg.gamma < 0:
            broken.add("gamma")
    if kind == "event" and (msg.segment < 0 or (max_index is not None and msg.segment > max_index)):
        broken.add("index")
    for name in STRINGS.get(kind, ()):
        if len(getattr(msg, name)) > codec.MAX_STRING:
            broken.add("string")
    if kind == "event" and len(msg.detail) > D.MAX_DETAIL:
        broken.add("string")
    return broken, borderline


def assert_decode_follows_the_rules(kind: str, payload: Any, index: int | None = None,
                                    max_index: int | None = None) -> Any:
    """``decode`` raises exactly when a rule is broken, naming one of them; what it returns is finite."""
    broken, borderline = broken_rules(kind, payload, index, max_index)
    try:
        msg = codec.decode(kind, payload, index=index, max_index=max_index)
    except BadMessage as exc:
        assert exc.reason in broken or (borderline and exc.reason == "rotation"), (kind, exc, broken)
        return None
    assert not broken or (borderline and broken == {"rotation"}), (kind, broken)
    for f in msg.DESCRIPTOR.fields:
        if f.type == f.TYPE_DOUBLE:
            values = list(getattr(msg, f.name)) if f.is_repeated else [getattr(msg, f.name)]
            assert all(map(math.isfinite, values)), (kind, f.name)
    return msg


def reason(kind: str, payload: Any, **kw: Any) -> str:
    with pytest.raises(BadMessage) as info:
        codec.decode(kind, payload, **kw)
    return info.value.reason


# ======================================================================= encoders: every bit kept

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
ticks = st.integers(min_value=0, max_value=2**64 - 1)
stages = st.integers(min_value=0, max_value=2**32 - 1)
indices = st.integers(min_value=1, max_value=64)
chords = st.floats(min_value=-D.MAX_POSITION, max_value=D.MAX_POSITION, width=64)  # a sense's, a state's, a tip's
rates = st.floats(min_value=-D.MAX_CMD_RATE, max_value=D.MAX_CMD_RATE, width=64)  # a term's
tips = chords


def arrays(n: int, elements: st.SearchStrategy[float] = finite) -> st.SearchStrategy[np.ndarray]:
    return st.lists(elements, min_size=n, max_size=n).map(lambda v: np.array(v, dtype=np.float64))


@st.composite
def rotations(draw: st.DrawFn) -> np.ndarray:
    """A rotation from a random unit quaternion."""
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    n = np.linalg.norm(q)
    if n < 1e-3:
        return np.eye(3)
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@given(tick=ticks, stage=stages, index=indices, t=finite, p=arrays(3, chords), rel=rotations(), flags=st.lists(
    st.booleans(), min_size=5, max_size=5))
@settings(max_examples=150, deadline=None, database=None)
def test_sense_round_trip_bit_exact(tick: int, stage: int, index: int, t: float, p: np.ndarray, rel: np.ndarray,
                                    flags: list[bool]) -> None:
    prev, nxt, end, realtime, final = flags
    raw = codec.encode_sense(tick, stage, index, t, p, rel, prev, nxt, end, index - 1, index + 1, realtime, final)
    msg = codec.decode("sense", raw, index=index, max_index=65)
    assert (msg.tick, msg.stage, msg.index, msg.has_prev, msg.has_next, msg.is_end) == (tick, stage, index, prev, nxt,
                                                                                        end)
    assert (msg.prev_index, msg.next_index, msg.realtime, msg.final) == (index - 1, index + 1, realtime, final)
    assert bits([msg.sim_time]) == bits([t])
    assert bits(codec.vec3(msg.p)) == bits(p)
    assert bits(codec.mat3(msg.rel)) == bits(rel) and codec.mat3(msg.rel).shape == (3, 3)


@given(tick=ticks, stage=stages, index=indices, p=arrays(3, chords), rel=rotations(), v=arrays(3), w=arrays(3),
       u=arrays(3, rates), err=st.floats(min_value=0, allow_infinity=False), wp=stages, t=finite, tip=arrays(3, tips),
       segs=st.integers(min_value=64, max_value=D.MAX_SEGMENTS), waiting=st.booleans())
@settings(max_examples=150, deadline=None, database=None)
def test_other_round_trips_bit_exact(tick: int, stage: int, index: int, p: np.ndarray, rel: np.ndarray, v: np.ndarray,
                                     w: np.ndarray, u: np.ndarray, err: float, wp: int, t: float, tip: np.ndarray,
                                     segs: int, waiting: bool) -> None:
    m = codec.decode("state", codec.encode_state(tick, stage, index, p, rel, waiting), index=index)
    assert bits(m.p) == bits(p) and bits(m.rel) == bits(rel) and (m.tick, m.stage, m.waiting) == (tick, stage, waiting)
    m = codec.decode("cmd", codec.encode_cmd(tick, stage, index, v, w), max_index=64)
    assert bits(m.v) == bits(v) and bits(m.omega) == bits(w) and (m.tick, m.stage, m.index) == (tick, stage, index)
    m = codec.decode("term", codec.encode_term(tick, stage, index, u, wp, err), index=index)
    assert bits(m.u) == bits(u) and m.waypoint == wp and bits([m.error]) == bits([err])
    m = codec.decode("tip", codec.encode_tip(tick, stage, t, tip, rel, segs, index, waiting))
    assert bits(m.tip) == bits(tip) and bits(m.r_end) == bits(rel) and (m.segments, m.end_index) == (segs, index)
    assert m.realtime is waiting
    assert bits([m.sim_time]) == bits([t])


@given(pts=st.lists(finite, min_size=3, max_size=60).map(lambda v: v[: len(v) - len(v) % 3]),
       gamma=st.floats(min_value=0, allow_infinity=False))
@settings(max_examples=100, deadline=None, database=None)
def test_target_round_trip_bit_exact(pts: list[float], gamma: float) -> None:
    a = np.array(pts).reshape(-1, 3)
    m = codec.decode("target", codec.encode_target(a, gamma))
    assert bits(codec.points(m.points)) == bits(a)
    assert bits([m.gamma]) == bits([gamma])


@given(p=arrays(3, any_float), rel=arrays(9, any_float))
@settings(max_examples=100, deadline=None, database=None)
def test_encoders_preserve_any_float64_bits(p: np.ndarray, rel: np.ndarray) -> None:
    """A raw parse (no validation) gives back every bit, NaN and inf included: encoders check sizes, not values."""
    m = pb.State.FromString(codec.encode_state(1, 0, 1, p, rel))
    assert bits(m.p) == bits(p) and bits(m.rel) == bits(rel)


def test_encoders_accept_matrix_or_flat_and_check_sizes() -> None:
    r = rot_z(0.3)
    assert codec.encode_state(1, 0, 2, [1, 2, 3], r) == codec.encode_state(1, 0, 2, np.array([1.0, 2, 3]), r.ravel())
    assert codec.encode_state(1, 0, 2, [1.0, 2.0, 3.0], r.ravel().tolist()) == codec.encode_state(1, 0, 2, [1, 2, 3], r)
    for bad in (lambda: codec.encode_state(1, 0, 2, [1, 2], r), lambda: codec.encode_cmd(1, 0, 2, [1, 2, 3], [0] * 4),
                lambda: codec.encode_target(np.zeros(4)), lambda: codec.encode_target([]),
                lambda: codec.encode_tip(1, 0, 0.0, [0, 0, 1], np.eye(2), 3)):
        with pytest.raises(ValueError):
            bad()
    m = codec.decode("event", codec.encode_event("join", "seg3", tick=5, segment=3, detail={"b": 1, "a": 2}))
    assert (m.kind, m.source, m.tick, m.segment, m.detail) == ("join", "seg3", 5, 3, '{"a":2,"b":1}')
    assert codec.decode("control", codec.encode_control("stop")).command == "stop"
    assert codec.encode(pb.Control(command="stop")) == codec.encode_control("stop")


def test_array_helpers_check_their_shapes() -> None:
    assert codec.vec3([1, 2, 3]).tolist() == [1.0, 2.0, 3.0]
    assert codec.mat3(range(9)).tolist() == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    assert codec.points(range(6)).shape == (2, 3)
    for helper, values in ((codec.vec3, [1, 2]), (codec.mat3, range(8)), (codec.points, range(4))):
        with pytest.raises(BadMessage) as info:
            helper(values)
        assert info.value.reason == "size"


# ======================================================================= the rules, one by one


def sense(**over: Any) -> bytes:
    """A valid Sense of segment 2 (of 5), with fields replaced."""
    m = pb.Sense(tick=1, stage=0, index=2, sim_time=0.1, has_prev=True)
    m.p.extend([1.0, 2.0, 3.0])
    m.rel.extend(GENERIC.ravel().tolist())
    for k, v in over.items():
        field = getattr(m, k)
        if hasattr(field, "extend"):
            del field[:]
            field.extend(v)
        else:
            setattr(m, k, v)
    return m.SerializeToString()


def test_decode_accepts_valid_sense() -> None:
    m = codec.decode("sense", sense(), index=2, max_index=5)
    assert m.index == 2 and list(m.p) == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    ("over", "why"),
    [
        ({"p": [1.0, 2.0]}, "size"),
        ({"p": [1.0, 2.0, 3.0, 4.0]}, "size"),
        ({"p": []}, "size"),
        ({"rel": [1.0, 0, 0, 0, 1, 0, 0, 0]}, "size"),
        ({"rel": [1.0, 0, 0, 0, 1, 0, 0, 0, 1, 0]}, "size"),
        ({"p": [1.0, float("nan"), 3.0]}, "nonfinite"),
        ({"p": [1.0, float("inf"), 3.0]}, "nonfinite"),
        ({"p": [-float("inf"), 0.0, 3.0]}, "nonfinite"),
        ({"p": [float("inf"), -float("inf"), 3.0]}, "nonfinite"),  # inf - inf: the sum is NaN
        ({"sim_time": float("nan")}, "nonfinite"),
        ({"sim_time": -float("inf")}, "nonfinite"),
        ({"rel": [float("nan")] + [0.0] * 8}, "nonfinite"),
        ({"rel": (2.0 * np.eye(3)).ravel().tolist()}, "rotation"),
        ({"rel": np.diag([1.0, 1.0, -1.0]).ravel().tolist()}, "rotation"),  # a reflection: det -1
        ({"rel": (GENERIC @ np.diag([1.0, -1.0, 1.0])).ravel().tolist()}, "rotation"),
        ({"rel": (rot_z(0.2) + 1e-5).ravel().tolist()}, "rotation"),
        ({"rel": [0.0] * 9}, "rotation"),
        ({"index": 0}, "index"),
        ({"index": 6}, "index"),  # above max_index 5
        ({"index": 3}, "index"),  # not the expected index 2
        ({"prev_index": 2}, "index"),  # a predecessor that is not before it
        ({"prev_index": 3}, "index"),
        ({"next_index": 2}, "index"),  # a successor that is not after it
        ({"next_index": 1}, "index"),
        ({"next_index": 6}, "index"),  # beyond N
    ],
)
def test_decode_rejects_bad_sense(over: dict[str, Any], why: str) -> None:
    payload = sense(**over)
    assert reason("sense", payload, index=2, max_index=5) == why
    assert why in broken_rules("sense", payload, 2, 5)[0]  # the reference agrees


@pytest.mark.parametrize("over", [{"prev_index": 1}, {"next_index": 3}, {"next_index": 5},
                                  {"index": 5, "prev_index": 4},
                                  {"p": [D.MAX_POSITION, D.MAX_POSITION, -D.MAX_POSITION]}, {"sim_time": -1e300}])
def test_decode_accepts_sense_at_each_boundary(over: dict[str, Any]) -> None:
    """The other side of each rule: neighbours just before and after (up to N), the highest index, and a chord at
    the bound of every coordinate."""
    codec.decode("sense", sense(**over), max_index=5)
    assert broken_rules("sense", sense(**over), None, 5)[0] == set()


def test_without_a_bound_any_positive_index_and_neighbour_pass() -> None:
    assert codec.decode("sense", sense(index=2**32 - 1, next_index=0, prev_index=7)).index == 2**32 - 1
    assert codec.decode("sense", sense(next_index=2**32 - 1)).next_index == 2**32 - 1


@pytest.mark.parametrize(
    ("kind", "payload", "kw", "why"),
    [
        ("cmd", codec.encode_cmd(1, 0, 9, [0, 0, 0], [0, 0, 0]), {"max_index": 8}, "index"),
        ("cmd", codec.encode_cmd(1, 0, 8, [0, 0, 0], [0, 0, 0]), {"max_index": 8}, None),
        ("cmd", codec.encode_cmd(1, 0, 0, [0, 0, 0], [0, 0, 0]), {}, "index"),
        ("cmd", codec.encode_cmd(1, 0, 1, [0, 0, 0], [0, 0, 0]), {"index": 2}, "index"),
        ("cmd", codec.encode_cmd(1, 0, 1, [0, 0, float("inf")], [0, 0, 0]), {}, "nonfinite"),
        ("cmd", codec.encode_cmd(1, 0, 1, [0, 0, 0], [float("nan"), 0, 0]), {}, "nonfinite"),
        ("cmd", pb.Cmd(index=1, v=[0.0] * 3, omega=[0.0] * 2).SerializeToString(), {}, "size"),
        ("cmd", pb.Cmd(index=1, v=[0.0] * 4, omega=[0.0] * 3).SerializeToString(), {}, "size"),
        # the shape term's null-space turn: none or 3 values, each finite (the plant turns a frame by it)
        ("cmd", codec.encode_cmd(1, 0, 1, [0, 0, 0], [0, 0, 0], [0.5, -0.25, 0.0]), {}, None),
        ("cmd", codec.encode_cmd(1, 0, 1, [0, 0, 0], [0, 0, 0], [0.0, float("nan"), 0.0]), {}, "nonfinite"),
        ("cmd", codec.encode_cmd(1, 0, 1, [0, 0, 0], [0, 0, 0], [0.0, 0.0, float("-inf")]), {}, "nonfinite"),
        ("cmd", pb.Cmd(index=1, v=[0.0] * 3, omega=[0.0] * 3, null_omega=[0.0] * 2).SerializeToString(), {}, "size"),
        ("term", codec.encode_term(1, 0, 2, [0, 0, 0], 0, float("nan")), {}, "nonfinite"),
        ("term", codec.encode_term(1, 0, 2, [0, 0, float("-inf")], 0, 1.0), {}, "nonfinite"),
        ("term", codec.encode_term(1, 0, 2, [0, 0, 0], 0, -1.0), {}, "value"),
        ("term", codec.encode_term(1, 0, 2, [0, 0, 0], 0, -5e-324), {}, "value"),
        ("term", codec.encode_term(1, 0, 2, [0, 0, 0], 0, 0.0), {}, None),
        ("term", codec.encode_term(1, 0, 2, [0, 0, 0], 0, -0.0), {}, None),
        ("term", codec.encode_term(1, 0, 3, [0, 0, 0]), {"index": 2}, "index"),
        ("term", codec.encode_term(1, 0, 3, [0, 0, 0]), {"max_index": 2}, "index"),
        ("term", pb.LeaderTerm(index=1, u=[0.0] * 2).SerializeToString(), {}, "size"),
        ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, float("nan")], GENERIC, 3), {}, "nonfinite"),
        ("tip", codec.encode_tip(1, 0, float("inf"), [0, 0, 1], GENERIC, 3), {}, "nonfinite"),
        ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, 1], GENERIC * 1.001, 3), {}, "rotation"),
        ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, 1], -GENERIC, 3), {}, "rotation"),  # det -1
        ("tip", pb.Tip(tip=[0.0] * 3, r_end=[1.0, 0, 0, 0, 1, 0, 0, 0]).SerializeToString(), {}, "size"),
        ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, 1], GENERIC, D.MAX_SEGMENTS, D.MAX_SEGMENTS), {"max_index": 3},
         None),
        ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, 1], GENERIC, D.MAX_SEGMENTS + 1), {}, "index"),
        ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, 1], GENERIC, 0), {}, "index"),
        ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, 1], GENERIC, 3, 4), {}, "index"),  # its end beyond its segments
        ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, D.MAX_POSITION], GENERIC, 3), {}, None),
        ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, -np.nextafter(D.MAX_POSITION, np.inf)], GENERIC, 3), {}, "range"),
        ("state", codec.encode_state(1, 0, 2, [D.MAX_POSITION, -D.MAX_POSITION, 0], GENERIC), {}, None),
        ("state", codec.encode_state(1, 0, 2, [-D.MAX_POSITION, 0, 0], GENERIC), {}, None),  # inclusive either side
        ("sense", codec.encode_sense(1, 0, 2, 0.0, [-D.MAX_POSITION, 0, 0], GENERIC, True, True), {}, None),
        ("term", codec.encode_term(1, 0, 2, [-D.MAX_CMD_RATE, 0, 0], 0, 1.0), {}, None),
        ("term", codec.encode_term(1, 0, 2, [-np.nextafter(D.MAX_CMD_RATE, np.inf), 0, 0], 0, 1.0), {}, "range"),
        ("state", codec.encode_state(1, 0, 2, [0, np.nextafter(D.MAX_POSITION, np.inf), 0], GENERIC), {}, "range"),
        ("sense", codec.encode_sense(1, 0, 2, 0.0, [-1e200, 0, 0], GENERIC, True, True), {}, "range"),
        ("term", codec.encode_term(1, 0, 2, [0, 0, -D.MAX_CMD_RATE], 0, 1.0), {}, None),
        # a vector whose sum overflows although each value is finite (the plant bounds a command's rates itself)
        ("cmd", codec.encode_cmd(1, 0, 2, [1.7e308, 1.7e308, 0.0], [0, 0, 0]), {}, None),
        ("term", codec.encode_term(1, 0, 2, [0, 0, np.nextafter(D.MAX_CMD_RATE, np.inf)], 0, 1.0), {}, "range"),
        ("state", codec.encode_state(1, 0, 4, [0, 0, 0], GENERIC), {"index": 3}, "index"),
        ("state", codec.encode_state(1, 0, 4, [0, 0, 0], GENERIC), {"max_index": 3}, "index"),
        ("state", codec.encode_state(1, 0, 0, [0, 0, 0], GENERIC), {}, "index"),
        ("state", codec.encode_state(1, 0, 4, [0, 0, 0], GENERIC.T), {"index": 4, "max_index": 4}, None),
        ("state", codec.encode_state(1, 0, 4, [0, 0, 0], GENERIC @ np.diag([-1.0, 1.0, 1.0])), {}, "rotation"),
        ("target", codec.encode_target([0, 0, 1], -0.5), {}, "gamma"),
        ("target", codec.encode_target([0, 0, 1], -5e-324), {}, "gamma"),
        ("target", codec.encode_target([0, 0, 1], 0.0), {}, None),
        ("target", codec.encode_target([0, 0, 1], float("nan")), {}, "nonfinite"),
        ("target", codec.encode_target([0, 0, 1], float("inf")), {}, "nonfinite"),
        ("target", codec.encode_target([0, float("nan"), 1]), {}, "nonfinite"),
        ("target", codec.encode_target([[0, 0, 1], [0, float("-inf"), 1]]), {}, "nonfinite"),
        ("target", pb.Target(points=[1.0, 2.0]).SerializeToString(), {}, "size"),
        ("target", pb.Target(points=[1.0] * 4).SerializeToString(), {}, "size"),
        ("target", pb.Target().SerializeToString(), {}, "size"),
        ("target", pb.Target(points=[0.0] * (3 * codec.MAX_TARGET_POINTS + 3)).SerializeToString(), {}, "size"),
        ("target", pb.Target(points=[0.0] * (3 * codec.MAX_TARGET_POINTS)).SerializeToString(), {}, None),
        ("event", codec.encode_event("x", "plant", segment=-1), {}, "index"),
        ("event", codec.encode_event("x", "plant", segment=9), {"max_index": 8}, "index"),
        ("event", codec.encode_event("x", "plant", segment=8), {"max_index": 8}, None),
        ("event", codec.encode_event("x", "plant", segment=0), {"max_index": 8}, None),
        ("event", codec.encode_event("x", "plant", sim_time=float("nan")), {}, "nonfinite"),
        ("control", codec.encode_control("x" * codec.MAX_STRING), {}, None),
        ("control", codec.encode_control("x" * (codec.MAX_STRING + 1)), {}, "string"),
        ("control", codec.encode_control("é" * codec.MAX_STRING), {}, None),  # characters, not bytes
        ("sense", b"\xff\xff\xff", {}, "parse"),
        ("sense", "text", {}, "parse"),
        ("sense", None, {}, "parse"),
        ("alive", b"", {}, "kind"),
        ("nope", b"", {}, "kind"),
        (None, b"", {}, "kind"),
    ],
)
def test_each_rule_and_its_boundary(kind: Any, payload: Any, kw: dict[str, Any], why: str | None) -> None:
    if why is None:
        assert codec.decode(kind, payload, **kw) is not None
    else:
        assert reason(kind, payload, **kw) == why
    assert_decode_follows_the_rules(kind, payload, kw.get("index"), kw.get("max_index"))


@pytest.mark.parametrize("name, longest", [("kind", D.MAX_STRING), ("source", D.MAX_STRING),
                                           ("detail", D.MAX_DETAIL)])
def test_each_event_string_is_bounded(name: str, longest: int) -> None:
    """An event's kind and source are short strings; its detail may be a run's whole configuration."""
    fields = {"kind": "x", "source": "plant", "detail": ""}
    assert codec.decode("event", codec.encode_event(**{**fields, name: "y" * longest}))
    assert reason("event", codec.encode_event(**{**fields, name: "y" * (longest + 1)})) == "string"


def test_the_longest_event_of_every_string_fits_a_payload() -> None:
    """An event with every string at its longest is still within the payload bound: that bound never refuses an
    event the string bounds allow."""
    longest = codec.encode_event("k" * D.MAX_STRING, "s" * D.MAX_STRING, tick=2**63 - 1, sim_time=-1e300,
                                 segment=D.MAX_SEGMENTS, detail="d" * D.MAX_DETAIL)
    assert len(longest) <= D.MAX_PAYLOAD and codec.decode("event", longest).detail == "d" * D.MAX_DETAIL


def varint(n: int) -> bytes:
    out = b""
    while True:
        out += bytes([(n & 0x7F) | (0x80 if n > 0x7F else 0)])
        n >>= 7
        if not n:
            return out


def padded(raw: bytes, total: int) -> bytes:
    """``raw`` with an unknown length-delimited field (number 15, tag 0x7a) appended: ``total`` bytes in all."""
    for n in range(total - len(raw), 0, -1):
        if len(raw) + 1 + len(varint(n)) + n == total:
            return raw + b"\x7a" + varint(n) + bytes(n)
    raise AssertionError("no padding fits")


def test_the_payload_size_limit_is_checked_before_parsing() -> None:
    raw = codec.encode_target([[0, 0, 1]])
    at_limit = padded(raw, codec.MAX_PAYLOAD)
    assert len(codec.decode("target", at_limit).points) == 3  # unknown fields are ignored
    assert reason("target", padded(raw, codec.MAX_PAYLOAD + 1)) == "size"


def test_vectors_whose_sum_overflows_are_finite_and_pass() -> None:
    """The finiteness check adds a field up first; a sum that overflows is looked at value by value."""
    big = [1.7e308, 1.7e308, 0.0]
    assert list(codec.decode("cmd", codec.encode_cmd(1, 0, 1, big, [-1.7e308, -1.7e308, 0])).v) == big
    assert reason("cmd", codec.encode_cmd(1, 0, 1, [1.7e308, 1.7e308, float("nan")], [0, 0, 0])) == "nonfinite"


# ======================================================================= rotations


def rows_off(a: int, b: int, eps: float) -> np.ndarray:
    """Unit rows, rows a and b at dot product eps (det 1 - O(eps^2)), right-multiplied by a rotation."""
    m = np.eye(3)
    m[b] = np.sqrt(1.0 - eps * eps) * np.eye(3)[b] + eps * np.eye(3)[a]
    return m @ GENERIC  # a rotation on the right keeps every row norm, row dot product and the det


@pytest.mark.parametrize(("a", "b"), [(0, 1), (0, 2), (1, 2)])
@pytest.mark.parametrize("factor", [0.5, 2.0])
def test_rotation_check_sees_each_pair_of_rows(a: int, b: int, factor: float) -> None:
    """Only rows a and b not orthogonal: rejected iff their dot product exceeds the tolerance."""
    payload = codec.encode_state(1, 0, 2, [0.1, 0.0, 0.0], rows_off(a, b, factor * TOL))
    if factor < 1.0:
        assert codec.decode("state", payload).index == 2
    else:
        assert reason("state", payload) == "rotation"


@pytest.mark.parametrize(("a", "b"), [(0, 1), (0, 2), (1, 2)])
def test_a_dot_product_exactly_at_the_tolerance_is_within_it(a: int, b: int) -> None:
    """Rows a = e_a and b = sqrt(1 - tol^2) e_b + tol e_a: their dot product is tol exactly in floats (1 * tol
    plus zeros), the norms and the det are 1 within round-off.  "Within ROTATION_TOL" includes tol itself."""
    m = np.eye(3)
    m[b] = np.sqrt(1.0 - TOL * TOL) * np.eye(3)[b] + TOL * np.eye(3)[a]
    assert float(m[a] @ m[b]) == TOL
    assert codec.decode("state", codec.encode_state(1, 0, 2, [0.1, 0.0, 0.0], m)).index == 2
    m[b] = np.sqrt(1.0 - 4 * TOL * TOL) * np.eye(3)[b] + 2 * TOL * np.eye(3)[a]
    assert reason("state", codec.encode_state(1, 0, 2, [0.1, 0.0, 0.0], m)) == "rotation"


@pytest.mark.parametrize("row", [0, 1, 2])
@pytest.mark.parametrize("factor", [0.5, 1.5])
def test_rotation_check_sees_each_row_norm(row: int, factor: float) -> None:
    """Row ``row``'s squared norm off by factor*tol, the next row's by -factor*tol/2 (within the tolerance): the
    determinant stays within it too, so only that row's norm check can see it."""
    scale = np.ones(3)
    scale[row] = np.sqrt(1.0 + factor * TOL)
    scale[(row + 1) % 3] = np.sqrt(1.0 - factor * TOL / 2)
    r = np.diag(scale) @ GENERIC
    assert abs(np.linalg.det(r) - 1.0) < TOL
    payload = codec.encode_state(1, 0, 2, [0.1, 0.0, 0.0], r)
    if factor < 1.0:
        assert codec.decode("state", payload).index == 2
    else:
        assert reason("state", payload) == "rotation"


@settings(max_examples=300, deadline=None, database=None)
@given(rotations(), st.lists(st.floats(-1.0, 1.0), min_size=9, max_size=9),
       st.sampled_from([0.0, 1e-9, 1e-8, 1e-7, 3e-7, 1e-6, 3e-6, 1e-5]), st.booleans())
def test_rotation_check_matches_its_definition(r: np.ndarray, noise: list[float], scale: float, flip: bool) -> None:
    """Rotations (and reflections) perturbed around the tolerance: accepted exactly when the exact deviation
    max(|R R^T - I|, |det R - 1|) is within it (a deviation within round-off of the tolerance may go either way)."""
    if flip:
        r = r @ np.diag([1.0, 1.0, -1.0])
    flat = r.ravel() + scale * np.array(noise)
    assert_decode_follows_the_rules("state", codec.encode_state(1, 0, 2, [0.1, 0.0, 0.0], flat))


@given(r=rotations())
@settings(max_examples=200, deadline=None, database=None)
def test_every_rotation_passes(r: np.ndarray) -> None:
    for kind, payload in (("sense", codec.encode_sense(1, 0, 1, 0.0, [0, 0, 1], r, False, False)),
                          ("state", codec.encode_state(1, 0, 1, [0, 0, 1], r)),
                          ("tip", codec.encode_tip(1, 0, 0.0, [0, 0, 1], r, 1))):
        assert codec.decode(kind, payload) is not None


# ======================================================================= by key


def test_decode_key_takes_kind_and_index_from_the_key() -> None:
    raw = codec.encode_state(1, 0, 4, [0, 0, 0], GENERIC)
    kind, idx, m = codec.decode_key("concord/arm/seg/4/state", raw)
    assert (kind, idx, m.index) == ("state", 4, 4)
    assert codec.decode_key("concord/arm/tip", valid("tip"))[:2] == ("tip", None)
    failures = [
        (("concord/arm/seg/3/state", raw), {}, "index"),  # the key says 3, the message 4
        (("concord/arm/seg/4/state", raw), {"max_index": 3}, "index"),
        (("foreign/key", b""), {}, "key"),
        (("concord/arm/seg/4/alive", b""), {}, "key"),  # a liveliness token carries no message
        (("concord/arm/seg/4/state", raw), {"robot": "other"}, "key"),
        ((None, raw), {}, "key"),
        (("concord/arm/seg/4/cmd", raw), {}, "size"),  # a state's bytes read as a command
    ]
    for (key, payload), kw, why in failures:
        with pytest.raises(BadMessage) as info:
            codec.decode_key(key, payload, **kw)
        assert info.value.reason == why, (key, kw)
    assert codec.decode_key("concord/arm/seg/4/state", raw, robot="arm", max_index=4)[2].index == 4


# ======================================================================= random, mutated and hostile payloads

_VALID = {kind: valid(kind, tick=7, stage=1, index=2, n=3) for kind in KINDS}


@given(kind=st.sampled_from(KINDS), data=st.binary(max_size=300), idx=st.none() | st.integers(0, 10),
       mx=st.none() | st.integers(0, 10))
@FUZZ
def test_random_bytes_follow_the_rules(kind: str, data: bytes, idx: int | None, mx: int | None) -> None:
    assert_decode_follows_the_rules(kind, data, idx, mx)


@given(kind=st.sampled_from(KINDS), data=st.data())
@FUZZ
def test_mutated_valid_payloads_follow_the_rules(kind: str, data: st.DataObject) -> None:
    raw = bytearray(_VALID[kind])
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(raw) - 1))
        raw[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    assert_decode_follows_the_rules(kind, bytes(raw[:cut]), None, data.draw(st.none() | st.integers(0, 5)))


@given(kind=st.sampled_from(KINDS), data=st.data())
@FUZZ
def test_hostile_payloads_follow_the_rules(kind: str, data: st.DataObject) -> None:
    """fuzzing.hostile's field edits (NaN, inf, sizes, indices, strings, near-rotations) and byte mutations."""
    raw = hostile(HypothesisSource(data), kind, _VALID[kind], tick=7, n=3)
    for idx, mx in ((None, None), (2, 3), (None, 3)):
        assert_decode_follows_the_rules(kind, raw, idx, mx)


def test_the_reference_sees_what_hostile_payloads_break() -> None:
    """The reference is no rubber stamp: it names the broken rule of known-bad payloads."""
    assert broken_rules("cmd", codec.encode_cmd(1, 0, 1, [math.nan, 0, 0], [0, 0, 0]))[0] == {"nonfinite"}
    assert broken_rules("state", codec.encode_state(1, 0, 1, [0, 0, 0], 1.01 * GENERIC))[0] == {"rotation"}
    assert broken_rules("sense", sense(next_index=2), None, None)[0] == {"index"}
    assert broken_rules("target", pb.Target(points=[1.0]).SerializeToString())[0] == {"size"}
    assert broken_rules("event", codec.encode_event("x" * (codec.MAX_STRING + 1), "y"))[0] == {"string"}
    assert broken_rules("sense", b"\xff")[0] == {"parse"}
    assert broken_rules("sense", valid("sense"), None, None)[0] == set()
