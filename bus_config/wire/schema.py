"""The protobuf schema of the bus: message classes by kind and the FileDescriptorSet."""

from __future__ import annotations

from google.protobuf import descriptor_pb2
from google.protobuf.message import Message

from bus_config.wire import concord_pb2

#: Proto package of every concord message.
PACKAGE = "concord.v1"

#: Key kind (see :mod:`bus_config.wire.keys`) -> protobuf message class.
MESSAGE_TYPES: dict[str, type[Message]] = {
    "sense": concord_pb2.Sense,
    "state": concord_pb2.State,
    "cmd": concord_pb2.Cmd,
    "term": concord_pb2.LeaderTerm,
    "tip": concord_pb2.Tip,
    "target": concord_pb2.Target,
    "event": concord_pb2.Event,
    "control": concord_pb2.Control,
}


def schema_name(kind: str) -> str:
    """Fully qualified message name of ``kind``, e.g. ``concord.v1.Sense`` (MCAP schema name)."""
    return MESSAGE_TYPES[kind].DESCRIPTOR.full_name


def file_descriptor_set() -> descriptor_pb2.FileDescriptorSet:
    """A FileDescriptorSet holding concord.proto (it imports no other file)."""
    fds = descriptor_pb2.FileDescriptorSet()
    concord_pb2.DESCRIPTOR.CopyToProto(fds.file.add())
    return fds


def file_descriptor_set_bytes() -> bytes:
    """The serialized FileDescriptorSet of concord.proto (deterministic bytes)."""
    return file_descriptor_set().SerializeToString(deterministic=True)
