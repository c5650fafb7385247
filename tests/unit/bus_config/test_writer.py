"""The loop's messages written with struct (bus_config/wire/writer.py) are protobuf's own bytes.

Every writer is compared with ``SerializeToString`` of the message protobuf builds from the same
values, over random values that include the cases where proto3 leaves a field out or keeps it:
zero, ``-0.0``, NaN and infinities, integers at their field's bounds, and the optional PCC doubles
at ``0.0`` (written, since they were set).  What protobuf refuses (a float for an integer, an
integer out of its field's range, a string among the doubles) the writers refuse too.
"""

from __future__ import annotations

import inspect
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_config.wire import concord_pb2 as pb
from bus_config.wire import writer

SETTINGS = settings(max_examples=400, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])

doubles = st.one_of(st.sampled_from([0.0, -0.0, 1.0, -1.0, math.inf, -math.inf, math.nan, 5e-324, 1.7e308]),
                    st.floats(allow_nan=True, allow_infinity=True))
u32 = st.one_of(st.sampled_from([0, 1, 127, 128, 16383, 16384, 2**32 - 1]), st.integers(0, 2**32 - 1))
u64 = st.one_of(st.sampled_from([0, 1, 127, 128, 2**32, 2**63, 2**64 - 1]), st.integers(0, 2**64 - 1))
flags = st.booleans()


def vec(n: int) -> st.SearchStrategy[list[float]]:
    return st.lists(doubles, min_size=n, max_size=n)


def same_bytes(ours: bytes, message: object) -> None:
    theirs = message.SerializeToString()  # type: ignore[attr-defined]
    assert ours == theirs, (ours.hex(), theirs.hex())
    assert type(message).FromString(ours) is not None  # type: ignore[attr-defined]


@SETTINGS
@given(u64, u32, u32, doubles, vec(3), vec(9), flags, flags, flags, u32, u32, flags, flags)
def test_sense_is_protobufs(tick, stage, index, t, p, rel, has_prev, has_next, is_end, prev, nxt, realtime, final):
    same_bytes(writer.sense(tick, stage, index, t, p, rel, has_prev, has_next, is_end, prev, nxt, realtime, final),
               pb.Sense(tick=tick, stage=stage, index=index, sim_time=t, p=p, rel=rel, has_prev=has_prev,
                        has_next=has_next, is_end=is_end, prev_index=prev, next_index=nxt, realtime=realtime,
                        final=final))


@SETTINGS
@given(u64, u32, u32, vec(3), vec(9), flags, doubles, flags)
def test_state_is_protobufs(tick, stage, index, p, rel, waiting, relay, relayed):
    same_bytes(writer.state(tick, stage, index, p, rel, waiting, relay, relayed),
               pb.State(tick=tick, stage=stage, index=index, p=p, rel=rel, waiting=waiting, relay=relay,
                        relayed=relayed))


@SETTINGS
@given(u64, u32, u32, vec(3), vec(3), st.none() | vec(3), st.none() | vec(4), flags)
def test_cmd_is_protobufs(tick, stage, index, v, omega, null_omega, pcc, with_term):
    msg = pb.Cmd(tick=tick, stage=stage, index=index, v=v, omega=omega, with_term=with_term)
    if null_omega is not None:
        msg.null_omega.extend(null_omega)
    if pcc is not None:
        msg.length_rate, msg.bend_rate, msg.frame_rate, msg.damping = pcc
    same_bytes(writer.cmd(tick, stage, index, v, omega, null_omega, pcc, with_term), msg)


def test_a_pcc_command_of_zeros_keeps_its_four_fields():
    """Optional doubles set to 0.0 are written (protobuf's explicit presence), so the plant sees a PCC command."""
    raw = writer.cmd(1, 0, 2, [0.0] * 3, [0.0] * 3, None, (0.0, 0.0, 0.0, 0.0), False)
    msg = pb.Cmd.FromString(raw)
    assert all(msg.HasField(name) for name in ("length_rate", "bend_rate", "frame_rate", "damping"))
    assert not pb.Cmd.FromString(writer.cmd(1, 0, 2, [0.0] * 3, [0.0] * 3, None, None, False)).HasField("damping")


@SETTINGS
@given(u64, u32, u32, vec(3), u32, doubles)
def test_term_is_protobufs(tick, stage, index, u, waypoint, error):
    same_bytes(writer.term(tick, stage, index, u, waypoint, error),
               pb.LeaderTerm(tick=tick, stage=stage, index=index, u=u, waypoint=waypoint, error=error))


@SETTINGS
@given(u64, u32, doubles, vec(3), vec(9), u32, u32, flags)
def test_tip_is_protobufs(tick, stage, t, tip, r_end, segments, end, realtime):
    same_bytes(writer.tip(tick, stage, t, tip, r_end, segments, end, realtime),
               pb.Tip(tick=tick, stage=stage, sim_time=t, tip=tip, r_end=r_end, segments=segments, end_index=end,
                      realtime=realtime))


@pytest.mark.parametrize("n", [0, 1, 127, 128, 300, 2**14, 2**21 - 1, 2**35, 2**64 - 1])
def test_varint_reads_back(n):
    msg = pb.Sense.FromString(b"\x08" + writer.varint(n))
    assert msg.tick == n


@pytest.mark.parametrize(("field", "value", "error"), [
    ("stage", 2**32, ValueError), ("stage", -1, ValueError), ("tick", 2**64, ValueError), ("index", 1.0, TypeError),
])
def test_what_protobuf_refuses_the_writer_refuses(field, value, error):
    kw = {"tick": 1, "stage": 0, "index": 2, field: value}
    with pytest.raises(error):
        pb.State(**kw)
    with pytest.raises(error):
        writer.state(kw["tick"], kw["stage"], kw["index"], [0.0] * 3, [0.0] * 9, False, 0.0, False)


def test_a_string_among_the_doubles_is_a_type_error():
    with pytest.raises(TypeError):
        writer.term(1, 0, 1, [0.0, "x", 0.0], 0, 0.0)  # type: ignore[list-item]


#: what stands for a field among a writer's parameters, where it is not the field's own name
PARAMETER_OF = {"tip": "tip_", "length_rate": "pcc", "bend_rate": "pcc", "frame_rate": "pcc", "damping": "pcc"}


@pytest.mark.parametrize(("write", "message"), [(writer.sense, pb.Sense), (writer.state, pb.State),
                                                (writer.cmd, pb.Cmd), (writer.term, pb.LeaderTerm),
                                                (writer.tip, pb.Tip)])
def test_every_field_of_the_schema_has_its_parameter(write, message):
    """A field added to concord.proto is one the writer must write: the writer would leave it out unseen."""
    fields = {PARAMETER_OF.get(f.name, f.name) for f in message.DESCRIPTOR.fields}
    assert fields == set(inspect.signature(write).parameters)
