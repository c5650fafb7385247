"""``concord up --rerun serve``: a headless live view, Rerun's web viewer served from this machine until Ctrl-C.

The page is fetched over HTTP and the served stream is read back with the ``rerun`` CLI (it connects to the
gRPC server the recorder holds and saves what it receives), then checked for the run's entities.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
import warnings
from pathlib import Path
from typing import Any
from urllib.parse import unquote

from proc_helpers import Up, pid_alive, read_pids


def _rerun() -> list[str]:
    return [str(Path(sys.executable).parent / "rerun")]


def _per_round(rounds: int) -> dict[str, int]:
    """The rows a viewer gets of a finished run the recorder still serves: one per stage-0 round of each series,
    and of the robot's configuration every round but the newest, which the view draws when it is told the
    stream ends (recorder.rerun_view.RerunView.flush), at the stop."""
    return {"/plots/error": rounds, "/plots/length/1": rounds, "/robot/tip": rounds,
            "/robot/arcs": rounds - 1, "/robot/links": rounds - 1}


def _whole(path: Path) -> bool:
    """The plant's result is written (and whole: it may be read while it is being written)."""
    try:
        return "tips" in json.loads(path.read_text())
    except (OSError, ValueError):
        return False


def _rows(rrd: Path) -> dict[str, int] | None:
    """Rows per entity of an .rrd the viewer is still saving; None while it is not there or ends torn."""
    from rerun.chunk import RrdReader

    if not rrd.exists():
        return None
    rows: dict[str, int] = {}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a stream being saved has no footer
            for c in RrdReader(str(rrd)).stream().to_chunks():
                rows[c.entity_path] = rows.get(c.entity_path, 0) + (0 if c.is_static else c.num_rows)
    except Exception:  # a record half written: read again later
        return None
    return rows


def _every_round(rows: dict[str, int] | None, rounds: int) -> bool:
    return rows is not None and all(rows.get(e, 0) >= n for e, n in _per_round(rounds).items())


def _read_lines(stream: Any, needle: str) -> tuple[list[str], threading.Event, threading.Thread]:
    """Every line of ``stream``, read on a thread as it comes, an event set once a line holds ``needle``, and the
    thread (it ends at the stream's end)."""
    lines: list[str] = []
    seen = threading.Event()

    def read() -> None:
        for line in stream:
            lines.append(line)
            if needle in line:
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    return lines, seen, reader


def test_serve_gives_a_page_and_a_stream_until_ctrl_c(tmp_path: Path, rerun_env: dict[str, str]) -> None:
    run_dir = tmp_path / "run"
    with Up(["--duration", "3", "--gain", "4", "--rerun", "serve", "--json"], run_dir) as up:  # converges: exit 0
        lines, serving, read_out = _read_lines(up.proc.stdout, "serving the run in Rerun's web viewer at")
        url_file = run_dir / "rerun.url"
        deadline = time.monotonic() + 120
        while not (url_file.exists() and url_file.read_text().strip()) and time.monotonic() < deadline:
            assert up.proc.poll() is None, up.proc.communicate()
            time.sleep(0.1)
        url = url_file.read_text().strip()
        assert url.startswith("http://127.0.0.1:") and "?url=rerun%2Bhttp://" in url, url
        page = urllib.request.urlopen(url.split("?")[0], timeout=30).read().decode(errors="replace")
        assert "<html" in page.lower() and "rerun" in page.lower()
        # the run ends; the recorder goes on serving (its viewer is still up) until the stop signal: a viewer that
        # connects after the end is given the whole run
        deadline = time.monotonic() + 120
        result = run_dir / "plant_result.json"
        while not _whole(result) and time.monotonic() < deadline:
            assert up.proc.poll() is None, up.proc.communicate()
            time.sleep(0.1)
        rounds = len(json.loads(result.read_text())["tips"])  # stage-0 rounds 0..T
        recorder = read_pids(run_dir)["recorder"]
        back = tmp_path / "back.rrd"
        reader = subprocess.Popen([*_rerun(), unquote(url.split("url=", 1)[1]), "--save", str(back),
                                   "--port", "auto"], env=rerun_env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, process_group=0)
        try:  # until the late viewer has saved every round of the run (a positive read: the server is serving)
            deadline, rows = time.monotonic() + 120, None
            while time.monotonic() < deadline and not _every_round(rows := _rows(back), rounds):
                assert reader.poll() is None, f"the viewer ended ({reader.returncode})"
                time.sleep(0.2)
        finally:
            os.killpg(reader.pid, signal.SIGTERM)
            reader.wait(timeout=30)
        assert rows is not None and {e: rows.get(e) for e in _per_round(rounds)} == _per_round(rounds), (rounds, rows)
        assert "/events" in rows, rows
        assert up.proc.poll() is None and pid_alive(recorder)  # and it goes on serving after that read
        # Ctrl-C once the launcher says it serves until one: the serving ends, the recorder finishes its MCAP (a
        # Ctrl-C before that line, while the launcher still closes the run, is the run's and exits 130)
        assert serving.wait(timeout=120), "".join(lines)[-2000:]
        served = list(lines)  # what it said while serving: the summary's figures, not yet its next steps
        up.proc.send_signal(signal.SIGINT)
        code = up.proc.wait(timeout=120)
        assert code == 0, (up.proc.stderr.read() if up.proc.stderr else "")[-2000:]
        read_out.join(timeout=60)  # every line it wrote
        err = up.proc.stderr.read() if up.proc.stderr else ""
        assert f"concord: the serving ended; {run_dir / 'run.mcap'} is finished" in err, err[-2000:]
        assert any("waypoints reached" in ln for ln in served), served
        assert not [ln for ln in served if ln.startswith("next: ") or ln.startswith("{")], served
        out = "".join(lines)
        # once the serving ends the recording is whole: then the next steps, and the JSON line last
        steps = [re.search(r" concord (report|replay|resim) ", ln) for ln in lines if ln.startswith("next: ")]
        assert [m.group(1) if m else None for m in steps] == ["report", "replay", "resim"], out
        summary = json.loads(lines[-1])
        assert summary["converged"] and len(summary["next"]) == 3, summary
        # the URL came as the run started too, before the summary (a viewer can watch it live)
        live = out.find("watch the run live in Rerun's web viewer at http://")
        assert 0 <= live < out.index("waypoints reached"), out[:2000]
        assert not pid_alive(recorder)
    from concord.analysis.resim import resim_check

    report = resim_check(run_dir / "run.mcap")
    assert report["complete"] and report["mismatches"] == 0 and report["commands_checked"] > 0
