"""Tests of bus_config: schema, keys, codec, profiles/sessions and the Bus (real zenoh on loopback)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from spawn import wait_until

from bus_config.node.guards import RejectCounter, TickGuard
from bus_config.transport.bus import Bus
from bus_config.transport.session import (
    add_bus_arguments,
    build_config,
    free_port,
    open_session,
    robot_from_env,
    session_from_args,
)
from bus_config.wire import codec, keys, schema
from bus_config.wire import concord_pb2 as pb
from bus_config.wire.codec import BadMessage

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("sense", "state", "cmd", "term", "tip", "target", "event", "control")


def bits(a: object) -> list[int]:
    """The uint64 bit patterns of a float64 array-like."""
    return np.asarray(a, dtype=np.float64).reshape(-1).view(np.uint64).tolist()


# ======================================================================= schema / generated code


def test_generated_module_is_current() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "bus_config.wire.gen", "--check"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_gen_check_detects_a_stale_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from bus_config.wire import gen

    stale = tmp_path / "concord_pb2.py"
    stale.write_bytes(gen.MODULE.read_bytes() + b"# edited by hand\n")
    monkeypatch.setattr(gen, "MODULE", stale)
    assert gen.check() is False
    assert gen.main(["--check"]) == 1
    assert gen.main([]) == 0  # regenerates the (patched) module path
    assert gen.check() is True


def test_schema_descriptor_set_and_message_types() -> None:
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.file_descriptor_set_bytes())
    assert [f.name for f in fds.file] == ["concord.proto"]
    assert fds.file[0].package == "concord.v1"
    names = {m.name for m in fds.file[0].message_type}
    assert names == {"Sense", "State", "Cmd", "LeaderTerm", "Tip", "Target", "Event", "Control",
                     "Claim", "ClaimReply"}  # the last two are a query and its reply, not a key kind
    assert schema.file_descriptor_set_bytes() == schema.file_descriptor_set_bytes()
    assert set(schema.MESSAGE_TYPES) == set(KINDS)
    assert schema.MESSAGE_TYPES["term"] is pb.LeaderTerm
    assert schema.schema_name("sense") == "concord.v1.Sense"


def test_bus_config_imports_no_project_math_packages() -> None:
    code = (
        "import sys, bus_config.transport.bus, bus_config.wire.codec, bus_config.transport.session\n"
        "import bus_config.wire.schema\n"
        "bad = [m for m in ('plant', 'segment_agent', 'tip_leader', 'concord', 'recorder') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60)


# ======================================================================= keys


def test_key_construction() -> None:
    assert keys.sense("arm", 3) == "concord/arm/seg/3/sense"
    assert keys.sense(3) == "concord/arm/seg/3/sense"
    assert keys.state("r2", 1) == "concord/r2/seg/1/state"
    assert keys.cmd("arm", 12) == "concord/arm/seg/12/cmd"
    assert keys.alive("arm", 2) == "concord/arm/seg/2/alive"
    assert keys.term() == "concord/arm/leader/term"
    assert keys.tip("b") == "concord/b/tip"
    assert keys.target() == "concord/arm/target"
    assert keys.event() == "concord/arm/event"
    assert keys.control() == "concord/arm/control"
    assert keys.all() == "concord/arm/**"
    assert keys.cmd_all() == "concord/arm/seg/*/cmd"
    assert keys.alive_all("x") == "concord/x/seg/*/alive"
    k = keys.Keys("left-arm_2")
    assert k.sense(4) == "concord/left-arm_2/seg/4/sense"
    assert k.term() == "concord/left-arm_2/leader/term"
    assert k.state_all() == "concord/left-arm_2/seg/*/state"


@pytest.mark.parametrize("robot", ["", "a/b", "a b", "*", "**", "é", "a" * 65, "x$"])
def test_bad_robot_names(robot: str) -> None:
    with pytest.raises(ValueError):
        keys.tip(robot)
    with pytest.raises(ValueError):
        keys.sense(robot, 1)


@pytest.mark.parametrize("index", [0, -1, True, 1.0, "1"])
def test_bad_indices(index: object) -> None:
    with pytest.raises((ValueError, TypeError)):
        keys.sense("arm", index)  # type: ignore[arg-type]


@given(
    robot=st.text(alphabet="abcXYZ019_-", min_size=1, max_size=20),
    index=st.integers(min_value=1, max_value=10**6),
)
@settings(max_examples=100, deadline=None, database=None)
def test_key_round_trip(robot: str, index: int) -> None:
    for kind in keys.SEGMENT_KINDS:
        key = keys.key_for(kind, robot, index)
        assert keys.parse(key) == (robot, kind, index)
    for kind in keys.ROBOT_KINDS:
        assert keys.parse(keys.key_for(kind, robot)) == (robot, kind, None)


@pytest.mark.parametrize(
    "key",
    [
        "other/arm/tip",
        "concord/arm",
        "concord/arm/",
        "concord/arm/seg/0/sense",
        "concord/arm/seg/03/sense",
        "concord/arm/seg/x/sense",
        "concord/arm/seg/*/cmd",
        "concord/arm/seg/1/bogus",
        "concord/arm/**",
        "concord/arm/leader",
        "concord/arm/tip/extra",
        "concord/a b/tip",
        "",
    ],
)
def test_parse_rejects_foreign_keys(key: str) -> None:
    with pytest.raises(ValueError):
        keys.parse(key)


def test_kind_of_message() -> None:
    expected = {
        "sense": pb.Sense, "state": pb.State, "cmd": pb.Cmd, "term": pb.LeaderTerm,
        "tip": pb.Tip, "target": pb.Target, "event": pb.Event, "control": pb.Control,
    }
    for kind, cls in expected.items():
        assert keys.kind_of_message(kind) is cls
    with pytest.raises(ValueError):
        keys.kind_of_message("alive")


# ======================================================================= codec

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


def arrays(n: int, elements: st.SearchStrategy[float] = finite) -> st.SearchStrategy[np.ndarray]:
    return st.lists(elements, min_size=n, max_size=n).map(lambda v: np.array(v, dtype=np.float64))


@st.composite
def rotations(draw: st.DrawFn) -> np.ndarray:
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    n = np.linalg.norm(q)
    if n < 1e-3:
        return np.eye(3)
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


ticks = st.integers(min_value=0, max_value=2**64 - 1)
stages = st.integers(min_value=0, max_value=2**32 - 1)
indices = st.integers(min_value=1, max_value=64)


@given(tick=ticks, stage=stages, index=indices, t=finite, p=arrays(3), rel=rotations(),
       prev=st.booleans(), nxt=st.booleans())
@settings(max_examples=150, deadline=None, database=None)
def test_sense_round_trip_bit_exact(tick, stage, index, t, p, rel, prev, nxt) -> None:
    raw = codec.encode_sense(tick, stage, index, t, p, rel, prev, nxt)
    msg = codec.decode("sense", raw, index=index, max_index=64)
    assert (msg.tick, msg.stage, msg.index, msg.has_prev, msg.has_next) == (tick, stage, index, prev, nxt)
    assert bits([msg.sim_time]) == bits([t])
    assert bits(codec.vec3(msg.p)) == bits(p)
    assert bits(codec.mat3(msg.rel)) == bits(rel)
    assert codec.mat3(msg.rel).shape == (3, 3)


@given(tick=ticks, stage=stages, index=indices, p=arrays(3), rel=rotations(), v=arrays(3), w=arrays(3),
       u=arrays(3), err=st.floats(min_value=0, allow_infinity=False), wp=stages, t=finite,
       tip=arrays(3), segs=stages)
@settings(max_examples=150, deadline=None, database=None)
def test_other_round_trips_bit_exact(tick, stage, index, p, rel, v, w, u, err, wp, t, tip, segs) -> None:
    m = codec.decode("state", codec.encode_state(tick, stage, index, p, rel), index=index)
    assert bits(m.p) == bits(p) and bits(m.rel) == bits(rel) and m.tick == tick
    m = codec.decode("cmd", codec.encode_cmd(tick, stage, index, v, w), max_index=64)
    assert bits(m.v) == bits(v) and bits(m.omega) == bits(w) and m.stage == stage
    m = codec.decode("term", codec.encode_term(tick, stage, index, u, wp, err), index=index)
    assert bits(m.u) == bits(u) and m.waypoint == wp and bits([m.error]) == bits([err])
    m = codec.decode("tip", codec.encode_tip(tick, stage, t, tip, rel, segs))
    assert bits(m.tip) == bits(tip) and bits(m.r_end) == bits(rel) and m.segments == segs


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
    """Raw parse (no validation) gives back every bit, NaN and inf included."""
    m = pb.State.FromString(codec.encode_state(1, 0, 1, p, rel))
    assert bits(m.p) == bits(p)
    assert bits(m.rel) == bits(rel)


def test_encoders_accept_matrix_or_flat_and_check_sizes() -> None:
    r = rot_z(0.3)
    assert codec.encode_state(1, 0, 2, [1, 2, 3], r) == codec.encode_state(1, 0, 2, np.array([1.0, 2, 3]), r.ravel())
    with pytest.raises(ValueError):
        codec.encode_state(1, 0, 2, [1, 2], r)
    with pytest.raises(ValueError):
        codec.encode_cmd(1, 0, 2, [1, 2, 3], np.zeros(4))
    with pytest.raises(ValueError):
        codec.encode_target(np.zeros(4))
    m = codec.decode("event", codec.encode_event("join", "seg3", tick=5, segment=3, detail={"b": 1, "a": 2}))
    assert (m.kind, m.source, m.tick, m.segment, m.detail) == ("join", "seg3", 5, 3, '{"a":2,"b":1}')
    assert codec.decode("control", codec.encode_control("stop")).command == "stop"


def _valid_sense(**over: object) -> pb.Sense:
    m = pb.Sense(tick=1, stage=0, index=2, sim_time=0.1, has_prev=True)
    m.p.extend([1.0, 2.0, 3.0])
    m.rel.extend(rot_z(0.5).ravel().tolist())
    for k, v in over.items():
        field = getattr(m, k)
        if hasattr(field, "extend"):
            del field[:]
            field.extend(v)  # type: ignore[arg-type]
        else:
            setattr(m, k, v)
    return m


def reason(kind: str, payload: bytes, **kw: object) -> str:
    with pytest.raises(BadMessage) as info:
        codec.decode(kind, payload, **kw)  # type: ignore[arg-type]
    return info.value.reason


def test_decode_accepts_valid_sense() -> None:
    m = codec.decode("sense", _valid_sense().SerializeToString(), index=2, max_index=5)
    assert m.index == 2 and list(m.p) == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    ("over", "why"),
    [
        ({"p": [1.0, 2.0]}, "size"),
        ({"p": [1.0, 2.0, 3.0, 4.0]}, "size"),
        ({"p": []}, "size"),
        ({"rel": [1.0, 0, 0, 0, 1, 0, 0, 0]}, "size"),
        ({"p": [1.0, float("nan"), 3.0]}, "nonfinite"),
        ({"p": [1.0, float("inf"), 3.0]}, "nonfinite"),
        ({"p": [-float("inf"), 0.0, 3.0]}, "nonfinite"),
        ({"sim_time": float("nan")}, "nonfinite"),
        ({"rel": [float("nan")] + [0.0] * 8}, "nonfinite"),
        ({"rel": (2.0 * np.eye(3)).ravel().tolist()}, "rotation"),
        ({"rel": np.diag([1.0, 1.0, -1.0]).ravel().tolist()}, "rotation"),  # reflection, det -1
        ({"rel": (rot_z(0.2) + 1e-5).ravel().tolist()}, "rotation"),
        ({"rel": [0.0] * 9}, "rotation"),
        ({"index": 0}, "index"),
        ({"index": 6}, "index"),
        ({"index": 3}, "index"),  # differs from the expected index 2
    ],
)
def test_decode_rejects_bad_sense(over: dict[str, object], why: str) -> None:
    assert reason("sense", _valid_sense(**over).SerializeToString(), index=2, max_index=5) == why


def test_decode_rotation_tolerance() -> None:
    r = rot_z(0.7).ravel()
    ok = _valid_sense(rel=(r + 1e-8).tolist()).SerializeToString()
    assert codec.decode("sense", ok).index == 2
    assert reason("tip", codec.encode_tip(1, 0, 0.0, [0, 0, 1], rot_z(0.1) * 1.001, 3)) == "rotation"


def _is_rotation_reference(r: np.ndarray, tol: float) -> bool:
    """The rule the codec checks, in numpy: R R^T = I entry by entry and det R = 1, each within tol."""
    m = r.reshape(3, 3)
    return bool(np.abs(m @ m.T - np.eye(3)).max() <= tol and abs(np.linalg.det(m) - 1.0) <= tol)


@settings(max_examples=300, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi),
       st.lists(st.floats(-1.0, 1.0), min_size=9, max_size=9), st.sampled_from([0.0, 1e-8, 1e-7, 3e-7, 1e-6, 1e-5]),
       st.booleans())
def test_rotation_check_matches_its_definition(a, b, c, noise, scale, flip) -> None:
    """Rotations perturbed around the tolerance: accepted exactly when the numpy reference accepts them."""
    r = rot_z(a) @ np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]]) @ rot_z(c)
    if flip:
        r = r @ np.diag([1.0, 1.0, -1.0])  # a reflection: det -1
    r = r.ravel() + scale * np.array(noise)
    try:
        codec.decode("state", codec.encode_state(1, 0, 2, [0.1, 0.0, 0.0], r))
        accepted = True
    except BadMessage as exc:
        assert exc.reason == "rotation"
        accepted = False
    assert accepted == _is_rotation_reference(r, codec.ROTATION_TOL)


@pytest.mark.parametrize("a, b", [(0, 1), (0, 2), (1, 2)])
@pytest.mark.parametrize("factor", [0.5, 2.0])
def test_rotation_check_sees_each_pair_of_rows(a: int, b: int, factor: float) -> None:
    """Unit rows, det 1 - O(eps^2), and only rows a and b not orthogonal (dot = eps): rejected iff eps > tol."""
    eps = factor * codec.ROTATION_TOL
    m = np.eye(3)
    m[b] = np.sqrt(1.0 - eps * eps) * np.eye(3)[b] + eps * np.eye(3)[a]
    q = rot_z(0.4) @ np.array([[1, 0, 0], [0, np.cos(1.1), -np.sin(1.1)], [0, np.sin(1.1), np.cos(1.1)]])
    r = m @ q  # right-multiplying by a rotation keeps every row norm, row dot product and the det
    payload = codec.encode_state(1, 0, 2, [0.1, 0.0, 0.0], r)
    if factor < 1.0:
        assert codec.decode("state", payload).index == 2
    else:
        assert reason("state", payload) == "rotation"


def test_decode_rejects_other_kinds() -> None:
    r = rot_z(0.1)
    assert reason("cmd", codec.encode_cmd(1, 0, 9, [0, 0, 0], [0, 0, 0]), max_index=8) == "index"
    assert reason("cmd", codec.encode_cmd(1, 0, 0, [0, 0, 0], [0, 0, 0])) == "index"
    assert reason("cmd", codec.encode_cmd(1, 0, 1, [0, 0, float("inf")], [0, 0, 0])) == "nonfinite"
    assert reason("term", codec.encode_term(1, 0, 2, [0, 0, 0], 0, float("nan"))) == "nonfinite"
    assert reason("term", codec.encode_term(1, 0, 2, [0, 0, 0], 0, -1.0)) == "value"
    assert reason("tip", codec.encode_tip(1, 0, 0.0, [0, 0, float("nan")], r, 3)) == "nonfinite"
    assert reason("state", codec.encode_state(1, 0, 4, [0, 0, 0], r), index=3) == "index"
    assert reason("target", codec.encode_target([0, 0, 1], -0.5)) == "gamma"
    assert reason("target", codec.encode_target([0, 0, 1], float("nan"))) == "nonfinite"
    assert reason("target", codec.encode_target([0, 0, 1], float("inf"))) == "nonfinite"
    assert reason("target", codec.encode_target([0, float("nan"), 1])) == "nonfinite"
    assert reason("target", pb.Target(points=[1.0, 2.0]).SerializeToString()) == "size"
    assert reason("target", pb.Target().SerializeToString()) == "size"
    too_many = pb.Target(points=[0.0] * (3 * codec.MAX_TARGET_POINTS + 3)).SerializeToString()
    assert reason("target", too_many) == "size"
    ok_max = pb.Target(points=[0.0] * (3 * codec.MAX_TARGET_POINTS)).SerializeToString()
    assert len(codec.decode("target", ok_max).points) == 3 * codec.MAX_TARGET_POINTS
    long = "x" * (codec.MAX_STRING + 1)
    assert reason("event", codec.encode_event("fault", "plant", detail=long)) == "string"
    assert reason("event", codec.encode_event(long, "plant")) == "string"
    assert reason("event", codec.encode_event("x", "plant", segment=-1)) == "index"
    assert reason("event", codec.encode_event("x", "plant", segment=9), max_index=8) == "index"
    assert codec.decode("event", codec.encode_event("x", "y" * codec.MAX_STRING)).source == "y" * codec.MAX_STRING
    assert reason("control", codec.encode_control(long)) == "string"
    assert reason("sense", b"\xff\xff\xff") == "parse"
    assert reason("sense", "text") == "parse"  # type: ignore[arg-type]
    assert reason("alive", b"") == "kind"
    assert reason("nope", b"") == "kind"
    with pytest.raises(BadMessage):
        codec.decode_key("concord/arm/seg/3/state", codec.encode_state(1, 0, 4, [0, 0, 0], r))
    with pytest.raises(BadMessage):
        codec.decode_key("foreign/key", b"")
    kind, idx, m = codec.decode_key("concord/arm/seg/4/state", codec.encode_state(1, 0, 4, [0, 0, 0], r))
    assert (kind, idx, m.index) == ("state", 4, 4)


@given(kind=st.sampled_from(KINDS), data=st.binary(max_size=300), idx=st.none() | st.integers(0, 10),
       mx=st.none() | st.integers(0, 10))
@settings(max_examples=400, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
def test_random_bytes_only_raise_bad_message(kind: str, data: bytes, idx: int | None, mx: int | None) -> None:
    try:
        codec.decode(kind, data, index=idx, max_index=mx)
    except BadMessage:
        pass


_VALID = {
    "sense": codec.encode_sense(7, 1, 2, 0.5, [1, 2, 3], rot_z(0.4), True, False),
    "state": codec.encode_state(7, 1, 2, [1, 2, 3], rot_z(0.4)),
    "cmd": codec.encode_cmd(7, 1, 2, [1, 2, 3], [0.1, 0.2, 0.3]),
    "term": codec.encode_term(7, 1, 2, [1, 2, 3], 1, 0.5),
    "tip": codec.encode_tip(7, 1, 0.5, [1, 2, 3], rot_z(0.4), 5),
    "target": codec.encode_target([[0, 0, 10], [1, 1, 10]], 0.5),
    "event": codec.encode_event("join", "seg2", segment=2, detail="ok"),
    "control": codec.encode_control("stop"),
}


@given(kind=st.sampled_from(KINDS), data=st.data())
@settings(max_examples=300, deadline=None, database=None)
def test_mutated_valid_payloads_only_raise_bad_message(kind: str, data: st.DataObject) -> None:
    raw = bytearray(_VALID[kind])
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(raw) - 1))
        raw[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    try:
        codec.decode(kind, bytes(raw[:cut]), max_index=data.draw(st.none() | st.integers(0, 5)))
    except BadMessage:
        pass


# ======================================================================= guards


def test_tick_guard() -> None:
    g = TickGuard()
    g.check("seg1", 5, 0)
    g.check("seg1", 5, 1)
    g.check("seg2", 1, 0)  # sources are independent
    with pytest.raises(BadMessage) as dup:
        g.check("seg1", 5, 1)
    assert dup.value.reason == "duplicate"
    with pytest.raises(BadMessage) as old:
        g.check("seg1", 5, 0)
    assert old.value.reason == "stale"
    assert not g.accept("seg1", 4, 3)
    assert g.accept("seg1", 6, 0)
    assert g.newest("seg1") == (6, 0)
    g.reset("seg1")
    assert g.accept("seg1", 1, 0)
    g.reset()
    assert g.newest("seg2") is None


def test_tick_guard_takes_round_zero_after_a_pause_as_a_new_run_and_vouched_jumps() -> None:
    now = [0.0]
    g = TickGuard(max_ahead=64, resync_after=3.0, restart_after=0.1, clock=lambda: now[0])
    g.check("plant", 299, 0)
    now[0] += 0.05
    with pytest.raises(BadMessage):  # too soon: a running source does not start over
        g.check("plant", 0, 0)
    now[0] += 0.2
    with pytest.raises(BadMessage):  # after the pause only round (0, 0) starts a new run
        g.check("plant", 1, 0)
    g.check("plant", 0, 0)
    assert g.newest("plant") == (0, 0)
    g.check("plant", 1, 0)
    with pytest.raises(BadMessage) as far:
        g.check("plant", 500, 0)
    assert far.value.reason == "future"
    g.check("plant", 500, 0, vouched=True)  # bounded by the caller's own clock: a genuine jump
    assert g.newest("plant") == (500, 0)


def test_reject_counter_rate_limits(caplog: pytest.LogCaptureFixture) -> None:
    now = [100.0]
    logger = logging.getLogger("test.reject")
    rc = RejectCounter(logger, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="test.reject"):
        for _ in range(5):
            rc.reject("size")
        rc.reject(BadMessage("nonfinite", "p holds nan"))
        assert len(caplog.records) == 2  # first of each reason is logged at once
        now[0] += 0.5
        rc.reject("size")
        assert len(caplog.records) == 2
        now[0] += 0.6
        rc.reject("size")
        assert len(caplog.records) == 3
        assert "rejected 6 message(s) [size]" in caplog.records[-1].getMessage()
        rc.reject("size")
        rc.flush()
        assert "rejected 1 message(s) [size]" in caplog.records[-1].getMessage()
    assert rc.total == 9
    assert rc.by_reason == {"size": 8, "nonfinite": 1}


# ======================================================================= profiles and sessions


@pytest.fixture
def closer() -> Iterator[list]:
    """Objects (Bus or zenoh.Session) closed at teardown, newest first."""
    opened: list = []
    yield opened
    for obj in reversed(opened):
        obj.close()


@pytest.fixture
def plant(closer: list) -> tuple[Bus, str]:
    """A peer that listens on a free loopback port (the plant's role)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(open_session("peer", listen=[endpoint], connect=[]), name="plant")
    closer.append(bus)
    return bus, endpoint


def peer(closer: list, endpoint: str, name: str) -> Bus:
    bus = Bus(open_session("peer", listen=[], connect=[endpoint]), name=name)
    closer.append(bus)
    return bus


def test_bad_profiles(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown zenoh profile"):
        open_session("bogus")
    with pytest.raises(ValueError, match="not found"):
        open_session(str(tmp_path / "missing.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'nonsense' }")
    with pytest.raises(ValueError, match="bad zenoh profile") as info:
        open_session(str(bad))
    assert "\n" not in str(info.value)
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ValueError):
        build_config(str(broken))
    with pytest.raises(ValueError, match="connect endpoint"):
        build_config("client", connect=[])
    with pytest.raises(ValueError, match="bad zenoh endpoint"):
        build_config("peer", connect=["127.0.0.1:7447"])


def test_profiles_content_and_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import json

    cfg = build_config("peer", listen=[], connect=[])
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is True
    assert json.loads(build_config("router", listen=["tcp/127.0.0.1:1"]).get_json("mode")) == "router"
    monkeypatch.setenv("CONCORD_PROFILE", "client")
    monkeypatch.setenv("CONCORD_CONNECT", "tcp/127.0.0.1:7001, tcp/127.0.0.1:7002")
    monkeypatch.setenv("CONCORD_ROBOT", "r7")
    cfg = build_config()
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]
    assert robot_from_env() == "r7"
    parser = add_bus_arguments(argparse.ArgumentParser())
    args = parser.parse_args(["--listen", "tcp/127.0.0.1:7003", "--connect", "tcp/127.0.0.1:7004,tcp/127.0.0.1:7005"])
    assert (args.profile, args.robot) == ("client", "r7")
    assert args.connect == [["tcp/127.0.0.1:7004", "tcp/127.0.0.1:7005"]]
    monkeypatch.setenv("CONCORD_ROBOT", "bad/robot")
    with pytest.raises(ValueError):
        robot_from_env()


def test_session_from_args_opens_peer_pair(closer: list) -> None:
    port = free_port()
    parser = add_bus_arguments(argparse.ArgumentParser())
    a = parser.parse_args(["--profile", "peer", "--listen", f"tcp/127.0.0.1:{port}", "--robot", "r1"])
    b = parser.parse_args(["--profile", "peer", "--connect", f"tcp/127.0.0.1:{port}", "--robot", "r1"])
    sa = session_from_args(a)
    closer.append(sa)
    sb = session_from_args(b)
    closer.append(sb)
    assert wait_until(lambda: list(sb.info.peers_zid()))
    assert str(sa.zid()) in [str(z) for z in sb.info.peers_zid()]


# ======================================================================= Bus over real zenoh


def test_two_peers_exchange_through_plant_endpoint(plant: tuple[Bus, str], closer: list) -> None:
    _, endpoint = plant
    a = peer(closer, endpoint, "seg1")
    b = peer(closer, endpoint, "seg2")
    got: list[tuple[str, int]] = []
    b.subscribe(keys.state_all(), lambda k, p: got.append((k, codec.decode_key(k, p)[2].index)))
    b.subscribe(keys.term(), lambda k, p: None)
    assert b.declared_subscriptions == ["concord/arm/seg/*/state", "concord/arm/leader/term"]
    pub = a.publisher(keys.state(1))
    assert a.declared_publishers == ["concord/arm/seg/1/state"]
    assert pub.wait_matching(5.0), "gossip never connected the two peers"
    pub(codec.encode_state(1, 0, 1, [0, 0, 1], np.eye(3)))
    a.put(keys.state(1), codec.encode_state(2, 0, 1, [0, 0, 1], np.eye(3)))
    assert wait_until(lambda: len(got) == 2)
    assert got == [("concord/arm/seg/1/state", 1)] * 2


def test_callback_errors_are_caught_and_counted(plant: tuple[Bus, str], closer: list) -> None:
    _, endpoint = plant
    a = peer(closer, endpoint, "a")
    b = peer(closer, endpoint, "b")
    good: list[bytes] = []

    def explode(key: str, payload: bytes) -> None:
        raise RuntimeError("boom")

    b.subscribe(keys.event(), explode)
    b.subscribe(keys.event(), lambda k, p: good.append(p))
    pub = a.publisher(keys.event())
    assert pub.wait_matching()
    for i in range(3):
        pub(codec.encode_event("x", "a", tick=i))
    assert wait_until(lambda: len(good) == 3 and b.callback_errors.total == 3)
    assert b.callback_errors.by_reason == {"callback concord/arm/event": 3}


def test_a_callback_failing_in_the_shutdown_is_counted_not_logged(plant: tuple[Bus, str], closer: list) -> None:
    """A callback still running when undeclare begins publishes on an undeclared publisher: shutdown noise."""
    _, endpoint = plant
    a = peer(closer, endpoint, "a")
    b = peer(closer, endpoint, "b")
    entered, release, done = threading.Event(), threading.Event(), threading.Event()
    out = b.publisher(keys.tip())

    def on_event(_key: str, _payload: bytes) -> None:
        entered.set()
        release.wait(10.0)
        try:
            out(b"late")  # undeclared by now: zenoh raises
        finally:
            done.set()

    b.subscribe(keys.event(), on_event)
    pub = a.publisher(keys.event())
    assert pub.wait_matching()
    pub(codec.encode_event("x", "a"))
    assert entered.wait(10.0)
    b.undeclare()
    release.set()
    assert done.wait(10.0)
    assert wait_until(lambda: b.shutdown_callback_errors == 1)
    assert b.callback_errors.total == 0


def test_query_and_queryable(plant: tuple[Bus, str], closer: list) -> None:
    bus, endpoint = plant
    client = peer(closer, endpoint, "claimer")
    bus.queryable("concord/arm/claim/*", lambda k, p: b"granted:" + (p or b""))
    assert bus.declared_queryables == ["concord/arm/claim/*"]
    replies: list[tuple[str, bytes]] = []
    assert wait_until(lambda: replies.extend(client.get("concord/arm/claim/3", b"seg3", timeout=1.0)) or replies)
    assert replies[0] == ("concord/arm/claim/3", b"granted:seg3")


def test_liveliness_token_put_and_delete_on_close(plant: tuple[Bus, str], closer: list) -> None:
    _, endpoint = plant
    watcher = peer(closer, endpoint, "watcher")
    owner = Bus(open_session("peer", listen=[], connect=[endpoint]), name="seg4")
    closer.append(owner)
    owner.declare_token(keys.alive(4))
    changes: list[tuple[str, bool]] = []
    watcher.watch_liveliness(keys.alive_all(), lambda k, alive: changes.append((k, alive)))
    assert watcher.declared_liveliness_watches == ["concord/arm/seg/*/alive"]
    assert wait_until(lambda: ("concord/arm/seg/4/alive", True) in changes)  # history=True: existing token
    owner.close()
    assert wait_until(lambda: ("concord/arm/seg/4/alive", False) in changes, timeout=3.0)


CHILD = textwrap.dedent(
    """
    import sys, time
    from bus_config.wire import codec, keys
    from bus_config.transport.bus import Bus
    bus = Bus.open("peer", listen=[], connect=[sys.argv[1]], name="child")
    bus.declare_token(keys.alive(7))
    pub = bus.publisher(keys.event())
    if not pub.wait_matching(10.0):
        sys.exit(3)
    pub(codec.encode_event("join", "seg7", segment=7))
    print("ready", flush=True)
    time.sleep(60)
    """
)


def test_subprocess_message_and_liveliness_delete_after_sigkill(plant: tuple[Bus, str], closer: list) -> None:
    """A (child process) and B (this process) both only connect to the plant's endpoint."""
    _, endpoint = plant
    b = peer(closer, endpoint, "observer")
    events: list[pb.Event] = []
    changes: list[tuple[str, bool]] = []
    b.subscribe(keys.event(), lambda k, p: events.append(codec.decode("event", p, max_index=8)))
    b.watch_liveliness(keys.alive_all(), lambda k, alive: changes.append((k, alive)))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen([sys.executable, "-c", CHILD, endpoint], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert wait_until(lambda: events and ("concord/arm/seg/7/alive", True) in changes, timeout=15.0), (
            child.poll(), changes)
        assert (events[0].kind, events[0].source, events[0].segment) == ("join", "seg7", 7)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=5)
        assert wait_until(lambda: ("concord/arm/seg/7/alive", False) in changes, timeout=3.0)
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=5)
        child.stdout.close()  # type: ignore[union-attr]
        child.stderr.close()  # type: ignore[union-attr]


def test_delay_injection_holds_back_and_keeps_order(plant: tuple[Bus, str], closer: list) -> None:
    _, endpoint = plant
    a = peer(closer, endpoint, "slow")
    b = peer(closer, endpoint, "sink")
    got: list[tuple[int, float]] = []
    b.subscribe(keys.cmd_all(), lambda k, p: got.append((codec.decode("cmd", p).tick, time.monotonic())))
    pub = a.publisher(keys.cmd(2))
    assert pub.wait_matching()

    def send(tick: int, via_put: bool = False) -> None:
        raw = codec.encode_cmd(tick, 0, 2, [0, 0, 0], [0, 0, 0])
        a.put(keys.cmd(2), raw) if via_put else pub(raw)

    # zero delay: no queue, no thread, immediate delivery
    threads_before = threading.active_count()
    assert a.delay == 0 and a._delayer is None
    t0 = time.monotonic()
    send(0)
    assert wait_until(lambda: len(got) == 1)
    assert got[0][1] - t0 < 0.1  # loopback latency is ~0.1 ms; generous for loaded CI
    assert threading.active_count() == threads_before

    delay = 0.15
    a.set_delay(delay)
    t0 = time.monotonic()
    for tick in range(1, 21):
        send(tick, via_put=tick % 2 == 0)
    time.sleep(delay * 0.5)
    assert len(got) == 1, "a delayed message arrived early"
    assert a.pending_delayed() == 20
    assert wait_until(lambda: len(got) == 21, timeout=2.0)
    assert [t for t, _ in got] == list(range(21))
    first = got[1][1] - t0
    assert delay * 0.9 <= first < delay + 0.1, first

    # switching back to 0 flushes the backlog in order, before direct puts
    a.set_delay(1.0)
    for tick in range(21, 26):
        send(tick)
    time.sleep(0.05)
    assert len(got) == 21
    a.set_delay(0)
    send(26)
    assert wait_until(lambda: len(got) == 27, timeout=1.0)
    assert [t for t, _ in got] == list(range(27))
    assert a._delayer is None
    with pytest.raises(ValueError):
        a.set_delay(-1)


def test_router_with_two_clients(closer: list) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session("router", listen=[endpoint], connect=[])
    closer.append(router)
    a = Bus(open_session("client", listen=[], connect=[endpoint]), name="a")
    closer.append(a)
    b = Bus(open_session("client", listen=[], connect=[endpoint]), name="b")
    closer.append(b)
    got: list[bytes] = []
    b.subscribe(keys.tip(), lambda k, p: got.append(p))
    pub = a.publisher(keys.tip())
    assert pub.wait_matching()
    raw = codec.encode_tip(3, 0, 0.1, [0, 0, 30], np.eye(3), 3)
    pub(raw)
    assert wait_until(lambda: got == [raw])
    # the clients talk only to the router
    assert [str(z) for z in a.session.info.routers_zid()] == [str(router.zid())]
    assert list(a.session.info.peers_zid()) == []


def test_start_order_does_not_matter(closer: list) -> None:
    """A peer started before the plant, and a client started before its router, both get through."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    early = Bus(open_session("peer", listen=[], connect=[endpoint]), name="early")
    closer.append(early)
    late_plant = Bus(open_session("peer", listen=[endpoint], connect=[]), name="plant")
    closer.append(late_plant)
    assert wait_until(lambda: list(early.session.info.peers_zid()), timeout=5.0)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    routers: list = []

    def start_router() -> None:
        time.sleep(0.3)
        routers.append(open_session("router", listen=[endpoint], connect=[]))

    starter = threading.Thread(target=start_router)
    starter.start()
    try:
        client = open_session("client", listen=[], connect=[endpoint])  # waits for the router
        closer.append(client)
    finally:
        starter.join()
        closer.extend(routers)
    assert [str(z) for z in client.info.routers_zid()] == [str(routers[0].zid())]


def test_bus_close_is_idempotent_and_closes_session(plant: tuple[Bus, str]) -> None:
    _, endpoint = plant
    bus = Bus(open_session("peer", listen=[], connect=[endpoint]), name="x")
    bus.subscribe(keys.tip(), lambda k, p: None)
    bus.declare_token(keys.alive(1))
    bus.set_delay(0.5)
    bus.close()
    bus.close()
    assert bus.closed and bus.session.is_closed()


def test_undeclare_ends_delivery_but_keeps_the_session(plant: tuple[Bus, str]) -> None:
    """After undeclare() no sample arrives and the token is gone, yet the session is open until close()."""
    sender, endpoint = plant
    bus = Bus(open_session("peer", listen=[], connect=[endpoint]), name="x")
    got: list[bytes] = []
    bus.subscribe(keys.tip(), lambda k, p: got.append(p))
    bus.declare_token(keys.alive(1))
    alive: list[bool] = []
    sender.watch_liveliness(keys.alive(1), lambda k, a: alive.append(a))
    pub = sender.publisher(keys.tip())
    assert pub.wait_matching(5.0)
    pub(b"before")
    assert wait_until(lambda: got == [b"before"], 5.0)
    bus.undeclare()
    assert not bus.closed and not bus.session.is_closed()
    assert wait_until(lambda: not pub.matching, 5.0)
    assert wait_until(lambda: alive[-1:] == [False], 5.0)
    pub(b"after")
    time.sleep(0.3)
    assert got == [b"before"]
    bus.close()
    assert bus.closed and bus.session.is_closed()



def test_undeclare_with_a_timeout_does_not_wait_for_a_stuck_entity() -> None:
    """A recorder must finish its MCAP even if zenoh never returns from an undeclare (a CI run lost a
    recording's summary that way): undeclare(timeout) gives up waiting, and the rest still happens."""
    release = threading.Event()
    undeclared: list[str] = []

    class Entity:
        def __init__(self, name: str, stuck: bool) -> None:
            self.name, self.stuck = name, stuck

        def undeclare(self) -> None:
            if self.stuck:
                release.wait(30.0)
            undeclared.append(self.name)

    bus = Bus(session=None, name="t")  # type: ignore[arg-type]  # undeclare never touches the session
    bus._entities.extend([Entity("first", False), Entity("stuck", True)])  # undeclared last to first
    t0 = time.monotonic()
    assert bus.undeclare(timeout=0.2) is False
    assert time.monotonic() - t0 < 5.0 and undeclared == []
    assert bus.undeclare(timeout=0.2) is True  # idempotent: the first call owns the undeclaring
    release.set()
    assert wait_until(lambda: undeclared == ["stuck", "first"], 5.0)
    fast = Bus(session=None, name="u")  # type: ignore[arg-type]
    fast._entities.append(Entity("one", False))
    assert fast.undeclare(timeout=5.0) is True and undeclared[-1] == "one"


_HUNG_SHUTDOWN = textwrap.dedent("""
    import sys, threading
    from bus_config.node.proc import StopFlag, exit_process
    stop = StopFlag(grace=float(sys.argv[1]))
    print("ready", flush=True)
    stop.wait(60.0)
    if sys.argv[2] == "hang":  # a shutdown stuck for good, as on a lock a dead callback holds
        lock = threading.Lock()
        lock.acquire()
        lock.acquire()
    exit_process(7)
""")


@pytest.mark.parametrize("shutdown", ["hang", "clean"])
def test_a_shutdown_that_hangs_is_ended_after_the_grace(shutdown: str) -> None:
    """After SIGTERM a shutdown stuck for good ends by SIGALRM once the grace is over; a clean one keeps its code."""
    child = subprocess.Popen([sys.executable, "-c", _HUNG_SHUTDOWN, "1.0", shutdown], stdout=subprocess.PIPE,
                             text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        signalled = time.monotonic()
        child.send_signal(signal.SIGTERM)
        code = child.wait(timeout=60)
        after = time.monotonic() - signalled
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    if shutdown == "hang":
        assert code == -signal.SIGALRM
        assert after >= 0.9  # not before the grace
    else:
        assert code == 7


def test_exit_process_keeps_the_code_and_the_output(plant: tuple[Bus, str]) -> None:
    """A process that still has zenoh threads leaves with its own code and all of its output."""
    _, endpoint = plant
    script = textwrap.dedent(f"""
        import sys
        from bus_config.transport.bus import Bus
        from bus_config.node.proc import exit_process
        from bus_config.transport.session import open_session
        bus = Bus(open_session("peer", listen=[], connect=["{endpoint}"]), name="x")
        bus.subscribe("concord/arm/tip", lambda k, p: None)
        bus.close()
        print("out", end="")
        print("err", end="", file=sys.stderr)
        exit_process(3)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout, done.stderr) == (3, "out", "err")


def test_the_router_takes_a_profile_file_from_the_environment_and_says_whether_it_is_secure(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """CONCORD_PROFILE=DIR/router.json5 used to be ignored: the router came up open, and said nothing."""
    from bus_config.transport.router import describe_security, router_profile_from_env
    from bus_config.transport.secure import access_control, dump_profile, router_profile
    from bus_config.transport.session import build_config

    monkeypatch.delenv("CONCORD_PROFILE", raising=False)
    assert router_profile_from_env() == "router"
    monkeypatch.setenv("CONCORD_PROFILE", "client")  # compose's setting for everyone else
    assert router_profile_from_env() == "router"
    secure = tmp_path / "router.json5"
    (tmp_path / "dictionary.txt").write_text("seg1:pw\n")
    secure.write_text(dump_profile(router_profile(str(tmp_path / "dictionary.txt"), access_control("arm", 2)), "x"))
    monkeypatch.setenv("CONCORD_PROFILE", str(secure))
    assert router_profile_from_env() == str(secure)
    assert describe_security(build_config(str(secure), listen=[], connect=[])) == \
        "authentication on, access control on"
    assert describe_security(build_config("router", listen=[], connect=[])) == \
        "authentication off, access control off"


def test_a_profile_with_credentials_that_does_not_parse_is_not_quoted(tmp_path: Path) -> None:
    from bus_config.transport.session import build_config

    broken = tmp_path / "seg1.json5"
    broken.write_text('{\n  mode: "client",\n  transport: {auth: {usrpwd: {user: "seg1", password: "s3cretpw}}}\n}\n')
    with pytest.raises(ValueError) as info:
        build_config(str(broken), listen=[], connect=["tcp/127.0.0.1:7447"])
    assert "s3cretpw" not in str(info.value) and "holds credentials" in str(info.value)
    plain = tmp_path / "plain.json5"
    plain.write_text('{ mode: "peer", oops }\n')
    with pytest.raises(ValueError, match="bad zenoh profile"):
        build_config(str(plain))


def test_a_launched_run_takes_no_setting_from_the_shell(monkeypatch: pytest.MonkeyPatch) -> None:
    """CONCORD_PROFILE=client exported for remote agents broke a local `concord up`; CONCORD_REPAIR bridged."""
    from concord.launch.launcher import child_environment

    for name, value in (("CONCORD_PROFILE", "client"), ("CONCORD_REPAIR", "bridge"), ("CONCORD_LOG", "DEBUG"),
                        ("CONCORD_LISTEN", "tcp/127.0.0.1:1"), ("PATH_KEEP_ME", "1")):
        monkeypatch.setenv(name, value)
    env = child_environment()
    assert "CONCORD_PROFILE" not in env and "CONCORD_REPAIR" not in env and "CONCORD_LISTEN" not in env
    assert env["CONCORD_LOG"] == "DEBUG" and env["PATH_KEEP_ME"] == "1"


def test_a_main_thread_chore_does_not_wait_forever_for_a_stuck_callback() -> None:
    """An agent's main thread took the inbox lock every 50 ms; a callback stuck in zenoh with the lock held
    kept it from seeing SIGTERM (killed after 10 s, no figures). Serial.run_if_free gives up instead."""
    from bus_config.node.proc import Serial

    inbox = Serial(lambda kind, item: None)
    ran: list[int] = []
    assert inbox.run_if_free(lambda: ran.append(1), 0.1) and ran == [1]
    inbox.lock.acquire()  # a callback holds it
    try:
        t0 = time.monotonic()
        assert inbox.run_if_free(lambda: ran.append(2), 0.1) is False
        assert time.monotonic() - t0 < 5.0 and ran == [1]
    finally:
        inbox.lock.release()


def test_an_earlier_run_s_file_is_kept_aside_not_written_over(tmp_path: Path) -> None:
    """A second ``docker-compose up`` on the same runs directory replaced the first run's recording."""
    import os
    import time

    from bus_config.node.files import keep_earlier

    run = tmp_path / "run.mcap"
    assert keep_earlier(run) is None  # nothing there
    run.write_bytes(b"")
    assert keep_earlier(run) is None and run.exists()  # an empty file holds no run
    run.write_bytes(b"first run")
    stamp = time.mktime((2026, 12, 14, 1, 2, 3, 0, 0, -1))
    os.utime(run, (stamp, stamp))
    first = keep_earlier(run)
    assert first == str(tmp_path / "run.20261214-010203.mcap") and not run.exists()
    run.write_bytes(b"second run")
    os.utime(run, (stamp, stamp))
    assert keep_earlier(run) == str(tmp_path / "run.20261214-010203-2.mcap")
    assert sorted(p.read_bytes() for p in tmp_path.iterdir()) == [b"first run", b"second run"]
