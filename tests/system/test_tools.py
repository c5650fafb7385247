"""The repository's tools as a user runs them: the generated module's check, ruff, mypy, the bus layer's imports,
and ``concord up`` refusing a recording path another run is writing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from fuzzing import valid

from bus_config.wire.keys import Keys

ROOT = Path(__file__).resolve().parents[2]


def run(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_the_generated_module_is_current() -> None:
    done = run("-m", "bus_config.wire.gen", "--check")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "concord_pb2.py and concord_pb2.pyi are current" in done.stdout


def test_ruff_finds_nothing_in_the_repository() -> None:
    done = run("-m", "ruff", "check", "--no-cache", str(ROOT))
    assert done.returncode == 0, done.stdout[-5000:] + done.stderr[-2000:]


def test_mypy_finds_nothing_in_the_packages(tmp_path: Path) -> None:
    """The packages type-check (pyproject.toml ``[tool.mypy]``), the protobuf module by its generated stub."""
    done = run("-m", "mypy", "--cache-dir", str(tmp_path / "mypy"))
    assert done.returncode == 0 and "Success: no issues found" in done.stdout, done.stdout[-5000:] + done.stderr[-2000:]


def test_the_bus_layer_loads_no_project_math_package() -> None:
    """A segment agent's process loads the bus, not the plant's or the analysis's numpy-heavy modules."""
    code = (
        "import sys, bus_config.transport.bus, bus_config.wire.codec, bus_config.transport.session\n"
        "import bus_config.wire.schema, bus_config.node.runtime, bus_config.transport.claim\n"
        "project = ('plant', 'segment_agent', 'tip_leader', 'concord', 'recorder', 'numpy')\n"
        "bad = [m for m in project if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    done = run("-c", code)
    assert done.returncode == 0, done.stderr


def test_concord_up_refuses_a_recording_path_another_run_is_writing(tmp_path: Path) -> None:
    """A second run with the same --record path renamed the first run's live file: now it stops at once, in one
    line, before it starts anything (tests/unit/bus_config/test_files.py has the lock itself)."""
    from recorder.mcap_out import McapLog

    path = tmp_path / "shared.mcap"
    live = McapLog(path)
    try:
        live.write_topic(Keys("arm").tip(), valid("tip", tick=0), 1)
        live.flush()
        size = path.stat().st_size
        done = run("-m", "concord", "up", "--record", str(path), "--run-dir", str(tmp_path / "run"), timeout=300)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "another recorder is writing it" in lines[0], done.stderr
        assert not (tmp_path / "run").exists() and path.stat().st_size == size
    finally:
        live.close()
