"""``concord up --rerun serve``: a headless live view, Rerun's web viewer served from this machine until Ctrl-C.

The page is fetched over HTTP and the served stream is read back with the ``rerun`` CLI (it connects to the
gRPC server the recorder holds and saves what it receives), then checked for the run's entities.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import urllib.request
import warnings
from pathlib import Path
from urllib.parse import unquote

from proc_helpers import Up, pid_alive, read_pids


def _rerun() -> list[str]:
    return [str(Path(sys.executable).parent / "rerun")]


def test_serve_gives_a_page_and_a_stream_until_ctrl_c(tmp_path: Path, rerun_env: dict[str, str]) -> None:
    run_dir = tmp_path / "run"
    with Up(["--duration", "3", "--gain", "4", "--rerun", "serve"], run_dir) as up:  # converges: exit 0
        url_file = run_dir / "rerun.url"
        deadline = time.monotonic() + 120
        while not (url_file.exists() and url_file.read_text().strip()) and time.monotonic() < deadline:
            assert up.proc.poll() is None, up.proc.communicate()
            time.sleep(0.1)
        url = url_file.read_text().strip()
        assert url.startswith("http://127.0.0.1:") and "?url=rerun%2Bhttp://" in url, url
        page = urllib.request.urlopen(url.split("?")[0], timeout=30).read().decode(errors="replace")
        assert "<html" in page.lower() and "rerun" in page.lower()
        # the run ends; the recorder goes on serving (its viewer is still up) until the stop signal
        deadline = time.monotonic() + 120
        while not (run_dir / "plant_result.json").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        recorder = read_pids(run_dir)["recorder"]
        assert up.proc.poll() is None and pid_alive(recorder)
        back = tmp_path / "back.rrd"
        reader = subprocess.Popen([*_rerun(), unquote(url.split("url=", 1)[1]), "--save", str(back),
                                   "--port", "auto"], env=rerun_env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, process_group=0)
        try:  # the server keeps the whole run for a late viewer: wait until the saved file stops growing
            deadline, size, still = time.monotonic() + 90, -1, 0
            while time.monotonic() < deadline and still < 10:
                now = back.stat().st_size if back.exists() else 0
                still = still + 1 if now == size and now > 0 else 0
                size = now
                time.sleep(0.3)
        finally:
            os.killpg(reader.pid, signal.SIGTERM)
            reader.wait(timeout=30)
        from rerun.chunk import RrdReader

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a saved stream that was stopped has no footer
            entities = {c.entity_path for c in RrdReader(str(back)).stream().to_chunks()}
        assert {"/robot/arcs", "/plots/error", "/plots/length/1", "/events"} <= entities, entities
        up.proc.send_signal(signal.SIGINT)  # Ctrl-C: the serving ends, the recorder finishes its MCAP
        assert up.wait(timeout=120) == 0, up.stderr[-2000:]
        assert "serving the run in Rerun's web viewer at" in up.stdout
        assert not pid_alive(recorder)
    from concord.analysis.resim import resim_check

    report = resim_check(run_dir / "run.mcap")
    assert report["complete"] and report["mismatches"] == 0 and report["commands_checked"] > 0
