"""Regenerate ``bus_config/wire/concord_pb2.py`` from ``concord.proto``.

    python -m bus_config.wire.gen           # rewrite the committed module
    python -m bus_config.wire.gen --check   # exit 1 if the committed module is stale

protoc always runs with ``-I <bus_config dir>`` on the bare file name
``concord.proto``, so no absolute path leaks into the output and the bytes
depend only on the .proto and the grpcio-tools (protoc) version.
"""

from __future__ import annotations

import argparse
import difflib
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO = HERE / "concord.proto"
MODULE = HERE / "concord_pb2.py"


def generate(out_dir: Path) -> Path:
    """Run protoc (python_out only) into ``out_dir``; return the generated file."""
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
        PROTO.name,
    ]
    rc = protoc.main(args)
    if rc != 0:
        raise SystemExit(f"protoc failed with exit code {rc}")
    return Path(out_dir) / "concord_pb2.py"


def check() -> bool:
    """True if the committed module equals a fresh generation (prints a diff otherwise)."""
    with tempfile.TemporaryDirectory() as tmp:
        fresh = generate(Path(tmp)).read_bytes()
    current = MODULE.read_bytes() if MODULE.exists() else b""
    if fresh == current:
        return True
    diff = difflib.unified_diff(
        current.decode(errors="replace").splitlines(),
        fresh.decode(errors="replace").splitlines(),
        "committed/concord_pb2.py",
        "fresh/concord_pb2.py",
        lineterm="",
    )
    print("\n".join(list(diff)[:60]), file=sys.stderr)
    return False


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(prog="python -m bus_config.wire.gen", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only verify that concord_pb2.py is current")
    args = parser.parse_args(argv)
    if args.check:
        if check():
            print("bus_config/wire/concord_pb2.py is current")
            return 0
        print("bus_config/wire/concord_pb2.py is stale: run python -m bus_config.wire.gen", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        fresh = generate(Path(tmp)).read_bytes()
    MODULE.write_bytes(fresh)
    print(f"wrote {MODULE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
