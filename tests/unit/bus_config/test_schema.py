"""The protobuf schema (bus_config/wire/schema.py) and the generated module's check (bus_config/wire/gen.py).

``python -m bus_config.wire.gen --check`` as a process is in tests/system/test_tools.py; here ``gen.check``
runs in this process (protoc is a library call).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2
from grpc_tools import protoc

from bus_config.wire import concord_pb2 as pb
from bus_config.wire import gen, keys, schema


def protoc_descriptor_set(tmp_path: Path) -> descriptor_pb2.FileDescriptorSet:
    """concord.proto compiled by protoc itself, without the generated module: an independent descriptor.

    protoc fills ``json_name``, which the runtime descriptor leaves out; it carries no wire meaning.
    """
    out = tmp_path / "concord.fds"
    assert protoc.main(["protoc", f"-I{gen.HERE}", f"--descriptor_set_out={out}", gen.PROTO.name]) == 0
    fds = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    for message in fds.file[0].message_type:
        for field in message.field:
            field.ClearField("json_name")
    return fds


def test_the_descriptor_set_is_concord_proto_as_protoc_compiles_it(tmp_path: Path) -> None:
    """What the recorder writes into every MCAP as the schema equals protoc's own compilation of the .proto, byte
    for byte (deterministic serialisation), so a reader decodes what the processes encode."""
    reference = protoc_descriptor_set(tmp_path)
    assert schema.file_descriptor_set_bytes() == reference.SerializeToString(deterministic=True)
    parsed = descriptor_pb2.FileDescriptorSet.FromString(schema.file_descriptor_set_bytes())
    assert [f.name for f in parsed.file] == ["concord.proto"]
    assert parsed.file[0].package == schema.PACKAGE == "concord.v1"
    assert list(parsed.file[0].dependency) == []  # it imports no other file: the set is complete


def test_message_types_by_kind() -> None:
    names = {m.name for m in schema.file_descriptor_set().file[0].message_type}
    # Claim and ClaimReply are a query and its reply, not the message of a key kind
    assert names == {cls.DESCRIPTOR.name for cls in schema.MESSAGE_TYPES.values()} | {"Claim", "ClaimReply"}
    assert set(schema.MESSAGE_TYPES) == set(keys.KINDS) - {"alive"}
    assert schema.MESSAGE_TYPES["term"] is pb.LeaderTerm and schema.MESSAGE_TYPES["sense"] is pb.Sense
    for kind, cls in schema.MESSAGE_TYPES.items():
        assert schema.schema_name(kind) == f"concord.v1.{cls.DESCRIPTOR.name}"


def test_the_committed_module_is_current() -> None:
    assert gen.check() is True


def test_gen_check_detects_a_stale_module_and_regenerates_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    stale = tmp_path / "concord_pb2.py"
    stale.write_bytes(gen.MODULE.read_bytes() + b"# edited by hand\n")
    stub = tmp_path / "concord_pb2.pyi"
    stub.write_bytes(gen.STUB.read_bytes())
    monkeypatch.setattr(gen, "MODULE", stale)
    monkeypatch.setattr(gen, "STUB", stub)
    assert gen.check() is False
    assert "-# edited by hand" in capsys.readouterr().err  # the diff shows the committed line that differs
    assert gen.main(["--check"]) == 1
    assert "stale" in capsys.readouterr().err
    assert gen.main([]) == 0  # rewrites the (patched) module path
    assert gen.check() is True
    stale.unlink()
    assert gen.check() is False  # a missing module is stale too


def test_gen_check_detects_a_stale_stub_and_regenerates_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """The type stub concord_pb2.pyi (what mypy reads for the generated classes) is held current like the module."""
    module = tmp_path / "concord_pb2.py"
    module.write_bytes(gen.MODULE.read_bytes())
    stale = tmp_path / "concord_pb2.pyi"
    stale.write_bytes(gen.STUB.read_bytes() + b"# edited by hand\n")
    monkeypatch.setattr(gen, "MODULE", module)
    monkeypatch.setattr(gen, "STUB", stale)
    assert gen.check() is False
    assert "-# edited by hand" in capsys.readouterr().err
    assert gen.main([]) == 0
    assert gen.check() is True
    assert b"class Sense(" in stale.read_bytes()
    stale.unlink()
    assert gen.check() is False  # a missing stub is stale too
