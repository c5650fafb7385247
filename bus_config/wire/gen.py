"""Regenerate ``bus_config/wire/concord_pb2.py`` and its type stub ``concord_pb2.pyi`` from ``concord.proto``.

    python -m bus_config.wire.gen           # rewrite the committed module and stub
    python -m bus_config.wire.gen --check   # exit 1 if the committed module or stub is stale

protoc always runs with ``-I <bus_config dir>`` on the bare file name
``concord.proto``, so no absolute path leaks into the output and the bytes
depend only on the .proto and the grpcio-tools (protoc) version.
"""

from __future__ import annotations

import difflib
import sys
import tempfile
from pathlib import Path

from bus_config.node.args import ProcessArgumentParser

HERE = Path(__file__).resolve().parent
PROTO = HERE / "concord.proto"
MODULE = HERE / "concord_pb2.py"
STUB = HERE / "concord_pb2.pyi"


def generate(out_dir: Path) -> Path:
    """Run protoc (python_out and pyi_out) into ``out_dir``; return the generated module (its stub is beside it)."""
    try:
        from grpc_tools import protoc
    except ImportError as exc:  # pragma: no cover - depends on the env
        raise SystemExit(f"grpcio-tools is needed to generate code: {exc}") from None
    import importlib.resources

    well_known = importlib.resources.files("grpc_tools") / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{HERE}",
        f"-I{well_known}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        PROTO.name,
    ]
    rc = protoc.main(args)
    if rc != 0:
        raise SystemExit(f"protoc failed with exit code {rc}")
    return Path(out_dir) / "concord_pb2.py"


def _fresh() -> tuple[bytes, bytes]:
    """A fresh generation's module and stub bytes."""
    with tempfile.TemporaryDirectory() as tmp:
        module = generate(Path(tmp))
        return module.read_bytes(), module.with_suffix(".pyi").read_bytes()


def check() -> bool:
    """True if the committed module and stub equal a fresh generation (prints a diff otherwise)."""
    current = True
    for committed, fresh in zip((MODULE, STUB), _fresh(), strict=True):
        now = committed.read_bytes() if committed.exists() else b""
        if fresh == now:
            continue
        current = False
        diff = difflib.unified_diff(
            now.decode(errors="replace").splitlines(),
            fresh.decode(errors="replace").splitlines(),
            f"committed/{committed.name}",
            f"fresh/{committed.name}",
            lineterm="",
        )
        print("\n".join(list(diff)[:60]), file=sys.stderr)
    return current


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = ProcessArgumentParser(prog="python -m bus_config.wire.gen", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only verify that concord_pb2.py(i) are current")
    args = parser.parse_args(argv)
    if args.check:
        if check():
            print("bus_config/wire/concord_pb2.py and concord_pb2.pyi are current")
            return 0
        print("bus_config/wire/concord_pb2.py(i) is stale: run python -m bus_config.wire.gen", file=sys.stderr)
        return 1
    module, stub = _fresh()
    MODULE.write_bytes(module)
    STUB.write_bytes(stub)
    print(f"wrote {MODULE} and {STUB}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
