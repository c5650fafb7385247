"""The coverage-guided fuzzer (tests/fuzz_atheris.py) as a bounded run: a fixed number of inputs and a fixed
seed, in a process of its own (libFuzzer owns the process it runs in).

atheris is in the ``dev`` extra (a wheel for Linux); on Linux a missing atheris fails here, it is not skipped.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
HARNESS = ROOT / "tests" / "fuzz_atheris.py"
RUNS = 20_000

if not sys.platform.startswith("linux"):
    pytest.skip("atheris ships wheels for Linux only (the dev extra installs it there)", allow_module_level=True)


def fuzz(tmp_path: Path, *flags: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run the harness with ``flags``; crash files go to ``tmp_path``."""
    return subprocess.run([sys.executable, str(HARNESS), "-seed=1", "-max_len=512", f"-artifact_prefix={tmp_path}/",
                           *flags], cwd=tmp_path, capture_output=True, text=True, timeout=900,
                          env={**os.environ, **(env or {})})


def test_atheris_is_installed() -> None:
    assert importlib.util.find_spec("atheris") is not None, "atheris is missing: pip install -e '.[dev]'"


def test_a_bounded_fuzz_run_finds_nothing(tmp_path: Path) -> None:
    done = fuzz(tmp_path, f"-runs={RUNS}")
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-4000:]
    assert f"Done {RUNS} runs" in out, out[-2000:]
    assert not list(tmp_path.glob("crash-*")) and "Uncaught Python exception" not in out
    coverage = [int(c) for c in re.findall(r"cov: (\d+)", out)]
    assert coverage and max(coverage) > coverage[0]  # the inputs reached new code as it ran: it is guided


def test_the_fuzzer_reports_a_core_that_publishes_a_nan(tmp_path: Path) -> None:
    """The harness's checks have teeth: a planted agent that sends a NaN state is a crash, with its input kept."""
    done = fuzz(tmp_path, f"-runs={RUNS}", env={"CONCORD_FUZZ_SELF_TEST": "1"})
    out = done.stdout + done.stderr
    assert done.returncode != 0
    assert "PoisonedAgent published an invalid concord/arm/seg/" in out and "state.p holds nan" in out, out[-3000:]
    assert len(list(tmp_path.glob("crash-*"))) == 1
