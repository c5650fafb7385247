"""``concord replay`` and Rerun's own tools as processes: ``rerun rrd verify``, Rerun's MCAP importer, a hung viewer.

The .rrd contents and the geometry are checked in process (tests/unit/recorder/test_rerun_replay.py).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from proc_helpers import run_cli
from recordings import Recorded, record

from bus_config.wire import codec
from recorder.mcap_read import McapFile

pytestmark = pytest.mark.slow

N = 5
T = 150


@pytest.fixture(scope="module")
def sim_mcap(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    """A recorded lockstep run with a 3D target."""
    return record(tmp_path_factory.mktemp("sim") / "run.mcap", segments=N, duration=T * 0.01, target=[-1.5, 3, 1])


def _verify(rrd: Path, env: dict[str, str]) -> None:
    v = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], env=env, capture_output=True,
                       text=True, timeout=120)
    assert v.returncode == 0, v.stdout + v.stderr


def test_replay_writes_an_rrd_rerun_verifies(sim_mcap: Recorded, tmp_path: Path, rerun_env: dict[str, str]) -> None:
    rrd = tmp_path / "replay.rrd"
    r = run_cli(["replay", str(sim_mcap.path), "--save", str(rrd), "--json"], env=rerun_env)
    assert r.returncode == 0, r.stderr
    stats = json.loads(r.stdout.strip().splitlines()[-1])
    assert stats["complete"] and stats["ticks"] == T + 1
    _verify(rrd, rerun_env)


def test_rerun_cli_decodes_our_mcap_natively(sim_mcap: Recorded, tmp_path: Path, rerun_env: dict[str, str]) -> None:
    """``rerun RUN.mcap --save x.rrd``: Rerun's own MCAP importer reads our protobuf channels field by field,
    and its tips are the recorded ones."""
    from rerun.chunk import RrdReader

    from bus_config.transport.session import free_port

    rrd = tmp_path / "native.rrd"
    r = subprocess.run([sys.executable, "-m", "rerun", str(sim_mcap.path), "--port", str(free_port()), "--save",
                        str(rrd)], env=rerun_env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    _verify(rrd, rerun_env)
    tips = {}
    entities = set()
    for chunk in RrdReader(rrd).stream().to_chunks():
        entities.add(chunk.entity_path)
        rb = chunk.to_record_batch()
        if chunk.entity_path == "/concord/arm/tip" and "concord.v1.Tip:message" in rb.schema.names:
            for row in rb.column("concord.v1.Tip:message").to_pylist():
                for m in row:  # one decoded protobuf message per row, as a struct
                    tips[(m.get("tick") or 0, m.get("stage") or 0)] = m["tip"]
    assert {f"/concord/arm/seg/{i}/{k}" for i in range(1, N + 1) for k in ("sense", "state", "cmd")} <= entities
    assert {"/concord/arm/tip", "/concord/arm/leader/term", "/concord/arm/event", "/scene"} <= entities
    with McapFile(sim_mcap.path) as mf:
        ref = {m.tick: list(m.tip) for m in (codec.decode("tip", r[4]) for r in mf.messages(("tip",)))}
    assert {k: v for (k, s), v in tips.items() if s == 0} == ref


@pytest.fixture
def mute_server() -> Iterator[str]:
    """A Rerun URL whose port accepts connections and never reads or answers (a hung viewer)."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(16)
    held: list[socket.socket] = []

    def accept() -> None:
        while True:
            try:
                held.append(listener.accept()[0])
            except OSError:  # closed at the end of the test
                return

    threading.Thread(target=accept, daemon=True).start()
    try:
        yield f"rerun+http://127.0.0.1:{listener.getsockname()[1]}/proxy"
    finally:
        listener.close()
        for conn in held:
            conn.close()


def test_a_hung_viewer_costs_neither_the_recording_nor_the_run(tmp_path: Path, mute_server: str,
                                                               rerun_env: dict[str, str]) -> None:
    """The recorder closes its live stream after its MCAP, within a time limit: against a viewer that
    accepts and never reads, the file is whole, the run says the stream failed, and replay gives up in
    bounded time (exit 3)."""
    run_dir = tmp_path / "run"
    up = run_cli(["up", "--segments", "3", "--duration", "1", "--run-dir", str(run_dir), "--rerun", mute_server],
                 timeout=180, env=rerun_env)
    assert up.returncode in (0, 1), up.stderr[-2000:]
    assert f"the live Rerun stream ({mute_server}) failed" in up.stderr and "the MCAP is whole" in up.stderr
    with McapFile(run_dir / "run.mcap") as f:
        assert sum(1 for _ in f.messages(("tip",))) == 101
        assert f.complete
    replayed = run_cli(["replay", str(run_dir), "--connect", mute_server], timeout=120, env=rerun_env)
    assert replayed.returncode == 3, replayed.stderr[-2000:]
    assert f"concord: error: --connect {mute_server}: the Rerun stream did not" in replayed.stderr
