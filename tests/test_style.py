"""Style and layout rules: ruff clean, and the design's one-way dependencies between packages."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("plant", "segment_agent", "tip_leader", "bus_config", "recorder", "concord")
# What each package may import from the project (DESIGN section 3).
ALLOWED = {
    "plant": {"plant", "bus_config"},
    "segment_agent": {"segment_agent", "bus_config"},
    "tip_leader": {"tip_leader", "bus_config"},
    "bus_config": {"bus_config"},
    "recorder": {"recorder", "bus_config", "plant", "tip_leader"},
    "concord": set(PACKAGES),
}


def _project_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found |= {n.split(".")[0] for n in names if n.split(".")[0] in PACKAGES}
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_dependencies_point_one_way(package: str) -> None:
    for path in sorted((ROOT / package).rglob("*.py")):
        bad = _project_imports(path) - ALLOWED[package]
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_bus_config_imports_no_math() -> None:
    for path in sorted((ROOT / "bus_config").rglob("*.py")):
        assert not _project_imports(path) - {"bus_config"}, path


def test_ruff_clean() -> None:
    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed (pip install -e '.[dev]')")
    result = subprocess.run([ruff, "check", str(ROOT)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
