"""The layout's rules: dependencies point one way, and a node core is a plain state machine (docs/design.md).

Every core module imports no zenoh, reads no clock, starts no thread and reads or writes no file, and neither
does any project module it imports (nor the packages around them, whose ``__init__`` an import runs); a loader
(plant/robot_file.py, tip_leader/trajectory_file.py, recorder/mcap_messages.py) lives apart from the model
it fills, for the process adapter to call.  ``ruff`` runs in tests/system/test_tools.py (a subprocess).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("plant", "segment_agent", "tip_leader", "bus_config", "recorder", "concord")
# What each package may import from the project (docs/design.md, "Layout").
ALLOWED = {
    "plant": {"plant", "bus_config"},
    "segment_agent": {"segment_agent", "bus_config"},
    "tip_leader": {"tip_leader", "bus_config"},
    "bus_config": {"bus_config"},
    "recorder": {"recorder", "bus_config", "plant", "tip_leader"},
    "concord": set(PACKAGES),
}
#: the sans-IO cores and what they are made of: messages and the time in, messages and timers out
CORES = ("plant/core.py", "plant/pcc_core.py", "plant/goal.py", "plant/claims.py",
         "segment_agent/core.py", "tip_leader/core.py", "recorder/core.py",
         "bus_config/node/core.py", "bus_config/node/guards.py", "bus_config/node/claim.py",
         "bus_config/transport/loopback.py")
#: modules that give a clock, a thread or another process; a core imports none of them
IO_MODULES = {"zenoh", "time", "datetime", "asyncio", "concurrent", "multiprocessing", "subprocess", "socket",
              "selectors", "signal", "sched"}
#: calls that read a clock or start a thread (``threading.local``, a buffer pool's, is neither)
FORBIDDEN_CALLS = {"monotonic", "monotonic_ns", "perf_counter", "perf_counter_ns", "time_ns", "process_time", "now",
                   "utcnow", "sleep", "Thread", "Timer", "start_new_thread"}
#: modules that read or write files or look at the file system; a core imports none of them (its process
#: adapter reads the robot description, the waypoint file or the MCAP and hands the core what it read)
FILE_MODULES = {"os", "io", "pathlib", "tomllib", "shutil", "tempfile", "glob", "fileinput", "mmap", "fcntl", "stat",
                "builtins", "codecs", "gzip", "bz2", "lzma", "zipfile", "tarfile", "sqlite3", "shelve", "dbm"}
#: names that open, read or write a file (``open`` itself, a ``Path``'s, numpy's): a core neither calls nor
#: passes on any of them
FILE_NAMES = {"open", "fdopen", "read_text", "read_bytes", "write_text", "write_bytes", "loadtxt", "savetxt",
              "genfromtxt", "fromfile", "tofile", "savez", "savez_compressed", "memmap", "FileHandler"}


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports (absolute names; the module of a ``from`` import and its names)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def _module_file(name: str) -> Path | None:
    """The project file of module ``name`` (None: not the project's, or not a module)."""
    if name.split(".")[0] not in PACKAGES:
        return None
    base = ROOT.joinpath(*name.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _closure(path: Path) -> set[Path]:
    """``path`` and every project module it imports, transitively, with the packages around each (importing
    ``a.b.c`` runs ``a/__init__.py`` and ``a/b/__init__.py`` first)."""
    seen, todo = set(), [path]
    while todo:
        here = todo.pop()
        if here in seen:
            continue
        seen.add(here)
        todo += [f for name in _imports(here) if (f := _module_file(name)) is not None]
        todo += [d / "__init__.py" for d in here.parents if d != ROOT and ROOT in d.parents
                 and (d / "__init__.py").is_file()]
    return seen


def _file_io(path: Path) -> list[str]:
    """What of file IO ``path`` imports or names (empty: none)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    modules = {n.split(".")[0] for n in _imports(path)} & FILE_MODULES
    names = ({n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
             | {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}) & FILE_NAMES
    return [f"imports {sorted(modules)}"] * bool(modules) + [f"names {sorted(names)}"] * bool(names)


def _project_packages(path: Path) -> set[str]:
    return {n.split(".")[0] for n in _imports(path) if n.split(".")[0] in PACKAGES}


@pytest.mark.parametrize("package", PACKAGES)
def test_dependencies_point_one_way(package: str) -> None:
    for path in sorted((ROOT / package).rglob("*.py")):
        bad = _project_packages(path) - ALLOWED[package]
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_bus_config_imports_no_math() -> None:
    for path in sorted((ROOT / "bus_config").rglob("*.py")):
        assert not _project_packages(path) - {"bus_config"}, path


@pytest.mark.parametrize("core", CORES)
def test_a_core_imports_no_zenoh_reads_no_clock_and_starts_no_thread(core: str) -> None:
    """``grep -L zenoh`` of every core module; neither it nor any project module it imports imports zenoh, a
    clock, a thread or a process, or calls a clock."""
    assert "zenoh" not in (ROOT / core).read_text(), f"{core} names zenoh"
    for path in sorted(_closure(ROOT / core)):
        where = path.relative_to(ROOT)
        io = {n.split(".")[0] for n in _imports(path)} & IO_MODULES
        assert not io, f"{where} (imported by {core}) imports {sorted(io)}"
        calls = {node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
                 for node in ast.walk(ast.parse(path.read_text())) if isinstance(node, ast.Call)}
        assert not calls & FORBIDDEN_CALLS, f"{where} (imported by {core}) calls {sorted(calls & FORBIDDEN_CALLS)}"


@pytest.mark.parametrize("core", CORES)
def test_a_core_reads_and_writes_no_file(core: str) -> None:
    """Neither a core nor any project module it imports imports a file or file-system module (``os``, ``io``,
    ``pathlib``, ``tomllib``, ...) or names ``open`` or another reader or writer of files."""
    for path in sorted(_closure(ROOT / core)):
        found = _file_io(path)
        assert not found, f"{path.relative_to(ROOT)} (imported by {core}) {' and '.join(found)}"


@pytest.mark.parametrize("loader", ["plant/robot_file.py", "tip_leader/trajectory_file.py",
                                    "recorder/mcap_messages.py", "plant/process.py"])
def test_the_file_rule_finds_a_loader(loader: str) -> None:
    """The check can fail: a loader (and a process adapter, which imports one) breaks it."""
    assert any(_file_io(p) for p in _closure(ROOT / loader)), loader


def test_the_rule_above_finds_a_clock() -> None:
    """The check can fail: a process adapter, which reads the monotonic clock and opens zenoh, breaks it."""
    adapter = _closure(ROOT / "plant/process.py")
    assert any("zenoh" in p.read_text() for p in adapter)
    assert any({n.split(".")[0] for n in _imports(p)} & IO_MODULES for p in adapter)


def _prints_json_dumps(source: str) -> list[int]:
    """The lines of ``source`` that print ``json.dumps(...)``: JSON a user's strict parser may refuse (NaN)."""
    return [node.lineno for node in ast.walk(ast.parse(source))
            if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "print" and node.args
            and isinstance(call := node.args[0], ast.Call) and isinstance(call.func, ast.Attribute)
            and call.func.attr == "dumps" and getattr(call.func.value, "id", "") == "json"]


def test_a_command_prints_strict_json() -> None:
    """Every ``--json`` line of the CLI and the analysis tools goes through ``strict_json`` (a non-finite figure
    as null; docs/design.md, "Command line"), never a bare ``json.dumps``, which writes NaN and Infinity."""
    for path in sorted([*(ROOT / "concord" / "cli").glob("*.py"), *(ROOT / "concord" / "analysis").glob("*.py")]):
        assert not _prints_json_dumps(path.read_text()), f"{path.relative_to(ROOT)} prints json.dumps"


def test_the_json_rule_finds_a_print() -> None:
    """The check can fail: a bare ``print(json.dumps(x))`` breaks it."""
    assert _prints_json_dumps("import json\nprint(1)\nprint(json.dumps({'a': float('nan')}))\n") == [3]
