"""The plant's realtime scheduling (bus_config/node/sched.py) in a child process: every thread, the ones started
later included, on SCHED_FIFO at the priority asked; a refusal is one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from proc_helpers import require_root, without_sys_nice

ROOT = Path(__file__).resolve().parents[2]

CHILD = """
import json, threading
from bus_config.node.sched import fifo_threads, run_on_fifo
go = threading.Event()
before = threading.Thread(target=go.wait); before.start()
run_on_fifo(3)
after = threading.Thread(target=go.wait); after.start()
seen = [*fifo_threads(3), fifo_threads(4)[0]]
go.set(); before.join(); after.join()
print(json.dumps(seen))
"""


def _child(code: str, prefix: list[str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*(prefix or []), sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_every_thread_and_each_one_started_later_runs_on_fifo_at_the_priority() -> None:
    require_root("SCHED_FIFO needs root (or CAP_SYS_NICE)")
    done = _child(CHILD)
    assert done.returncode == 0, done.stderr
    on, total, at_other_priority = json.loads(done.stdout)
    assert on == total >= 3 and at_other_priority == 0  # the main thread, the one before, the one after


def test_a_refusal_is_one_line_naming_what_it_needs() -> None:
    require_root("dropping a capability needs it first")
    code = "from bus_config.node.sched import fifo_refusal; print(fifo_refusal(12))"
    done = _child(code, without_sys_nice())
    assert done.returncode == 0, done.stderr
    line = done.stdout.strip()
    assert "\n" not in line and line.startswith("the OS refused SCHED_FIFO at priority 12 (Operation not permitted)")
    assert "RLIMIT_RTPRIO of at least 12" in line
