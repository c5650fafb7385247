"""``concord resim --check`` on recordings of real ``concord up`` runs (processes over zenoh).

Lockstep: every command of every RK4 stage equals the agent's core on its recorded inputs.  Realtime: every
command follows from some choice among the inputs recorded around it; and one recorded input altered must
show as mismatches of the agents that used it (the check can fail on a real realtime recording too).
The in-process checks are tests/unit/concord/test_resim_check.py.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
from proc_helpers import Up, run_cli
from recordings import records, rewrite

from bus_config.wire import codec
from bus_config.wire import concord_pb2 as pb
from bus_config.wire.keys import Keys

pytestmark = pytest.mark.slow
KEYS = Keys("arm")


def _report(r) -> dict:
    return json.loads(r.stdout.strip().splitlines()[-1])


def _recorded_run(flags: list[str], run_dir: Path) -> Path:
    with Up([*flags, "--json"], run_dir) as up:
        code = up.wait(timeout=300)
        assert code in (0, 1), up.stderr
        return Path(up.summary()["mcap"])


def _resim(mcap: Path, check: int = 0) -> dict:
    r = run_cli(["resim", str(mcap), "--check", "--json"])
    assert r.returncode == check, r.stdout + r.stderr
    return _report(r)


def test_real_distributed_rk4_run_zero_mismatches(tmp_path: Path) -> None:
    """A short RK4 ``concord up`` run over Zenoh: four stages per tick, every one checked."""
    mcap = _recorded_run(["--segments", "4", "--duration", "1", "--integrator", "rk4", "--target", "-1", "2.5", "0.5"],
                         tmp_path / "run")
    rep = _resim(mcap)
    assert rep["mode"] == "lockstep" and rep["mismatches"] == 0 and rep["unverifiable"] == 0
    assert [a["commands_checked"] for a in rep["agents"]] == [400] * 4


@pytest.fixture(scope="module")
def realtime_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _recorded_run(["--segments", "5", "--mode", "realtime", "--rate", "100", "--duration", "3"],
                         tmp_path_factory.mktemp("rt") / "run")


def test_realtime_distributed_run_zero_mismatches(realtime_mcap: Path) -> None:
    """Every command of a realtime run is the law on some of the inputs recorded around it: each recorded
    command is checked or, if an input of its window is missing from the file, unverifiable; with every state
    of the run on file, none is."""
    rep = _resim(realtime_mcap)
    assert rep["mode"] == "realtime" and rep["mismatches"] == 0
    count = Counter(topic for topic, *_ in records(realtime_mcap))
    by_index = {a["index"]: a for a in rep["agents"]}
    assert sorted(by_index) == [1, 2, 3, 4, 5]
    for i, a in by_index.items():
        assert a["commands_checked"] + a["unverifiable"] == count[KEYS.cmd(i)] > 0, (i, a)
        # a lost state makes only the few commands around it unverifiable: most of every agent's are checked
        assert a["commands_checked"] > count[KEYS.cmd(i)] // 2, (i, a)
    if all(count[KEYS.state(i)] == count[KEYS.cmd(i)] for i in by_index):  # the recorder lost none of them
        assert rep["unverifiable"] == 0, rep["agents"]


def test_realtime_recording_with_altered_states_is_reported(realtime_mcap: Path, tmp_path: Path) -> None:
    """Segment 3's recorded states of ten ticks, one float of each changed by a part in 1e9: the commands its
    neighbours made from them follow from no recorded choice: mismatches, of segments 2 and 4 only.  (In
    realtime an agent may skip a neighbour's state, so one altered state need not have been used; of ten
    consecutive ones, at 100 Hz, some are.)"""
    altered: list[int] = []

    def change(topic: str, data: bytes) -> bytes:
        if topic != KEYS.state(3) or len(altered) == 10:
            return data
        msg = pb.State.FromString(data)
        if msg.tick < 100 or msg.stage or msg.tick in altered:
            return data
        msg.p[0] = msg.p[0] * (1.0 + 1e-9) + 1e-12
        altered.append(msg.tick)
        return codec.encode(msg)

    bad = tmp_path / "altered.mcap"
    assert rewrite(realtime_mcap, bad, change) == 10
    rep = _resim(bad, check=1)
    assert rep["mode"] == "realtime" and rep["mismatches"] >= 1
    assert {a["index"] for a in rep["agents"] if a["mismatches"]} <= {2, 4}
