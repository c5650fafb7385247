"""A process's closing figures are its own: the peak RSS a child reports does not include the launcher's
memory (Linux carries a forked parent's peak into ``ru_maxrss`` across exec)."""

from __future__ import annotations

import json
import subprocess
import sys

CHILD = "import json; from bus_config.node.proc import resource_usage; print(json.dumps(resource_usage()))"


def test_a_child_of_a_big_parent_reports_its_own_peak_rss() -> None:
    ballast = bytearray(300 * 1024 * 1024)  # 300 MB resident in this process when it forks
    ballast[:: 4096] = b"x" * len(ballast[:: 4096])  # touch every page
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True)
    try:
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    del ballast
    usage = json.loads(out)
    assert proc.returncode == 0
    assert 5.0 < usage["max_rss_mb"] < 150.0, usage  # a Python that imported little, not the 300 MB parent
