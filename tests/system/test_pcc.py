"""``concord up --plant pcc``: the PCC plant and its agents as real processes over real zenoh (docs/design.md,
"PCC plant").  A lockstep run equals ``concord sim --plant pcc`` bit for bit, its recording re-simulates with
no mismatch, the agents still load no numpy and subscribe only to their own and their neighbours' keys (the
relay rides on the states they hear already).  The in-process checks are tests/unit/concord/test_pcc_*.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from proc_helpers import Up, last_json, run_cli
from spawn import Procs

from bus_config.transport.session import free_port

pytestmark = pytest.mark.slow
CONTRACT = ("final_error", "final_lengths", "final_p_global", "final_tip", "initial_error", "final_arc_lengths",
            "final_bends", "max_bend", "length_range", "arrival_ticks", "max_damping", "damped_commands", "stops_held",
            "min_clearance", "clearance_at")


def _agent_stats(run_dir: Path, i: int) -> dict:
    log = run_dir / "logs" / f"seg{i}.log"
    line = [x for x in log.read_text().splitlines() if x.startswith("STATS ")][-1]
    return json.loads(line[6:])


@pytest.mark.parametrize("realise", ["exact", "late"])
def test_lockstep_pcc_equals_the_simulation_and_resimulates(tmp_path: Path, realise: str) -> None:
    n = 5
    flags = ["--plant", "pcc", "--realise", realise, "--segments", str(n), "--target", "-1.5", "3.5",
             "--duration", "3", "--json"]
    sim = run_cli(["sim", *flags])
    assert sim.returncode in (0, 1), sim.stderr
    ref = last_json(sim.stdout)
    run_dir = tmp_path / "run"
    with Up([*flags, "--cmd-timeout", "30"], run_dir) as up:
        assert up.wait(timeout=600) in (0, 1), up.stderr[-3000:]
        dist = up.summary()
    assert dist["plant"] == "pcc" and dist["realise"] == realise and dist["ticks"] == ref["ticks"] == 300
    for key in CONTRACT:
        assert dist[key] == ref[key], key  # bit for bit
    assert dist["stale_rounds"] == 0 and dist["rejected_messages"] == 0
    for i in range(1, n + 1):
        stats = _agent_stats(run_dir, i)
        assert stats["numpy_loaded"] is False and stats["realise"] == realise, i
        expected = {f"concord/arm/seg/{i}/sense"}
        if i < n:  # the launcher starts segment N as the end (--end): it listens for no segment after it
            expected.add(f"concord/arm/seg/{i + 1}/state")
        if i > 1:
            expected.add(f"concord/arm/seg/{i - 1}/state")
        if i == n:
            expected.add("concord/arm/leader/term")
        assert set(stats["subscriptions"]) == expected, i
    check = run_cli(["resim", dist["mcap"], "--check", "--json"])
    assert check.returncode == 0, check.stdout + check.stderr
    rep = last_json(check.stdout)
    assert rep["mismatches"] == 0 and rep["unverifiable"] == 0 and rep["commands_checked"] == n * 300


def test_agents_started_by_hand_without_plant_pcc_follow_the_pcc_plant(procs: Procs, tmp_path: Path) -> None:
    """A PCC plant (``--realise late``), its agents and the leader started by hand, the agents without ``--plant
    pcc`` or with another ``--realise``: each follows the plant's kind and the run's realisation from its senses (a
    warning in its log), so no command is refused, no round is stale, and the run ends at ``concord sim --plant pcc
    --realise late``'s tip bit for bit.  Before, the plant refused every command and the run crawled at one tick a
    ``--cmd-timeout``; agents started with different realisations stalled (lockstep) or went astray (realtime)."""
    n, endpoint, result = 3, f"tcp/127.0.0.1:{free_port()}", tmp_path / "result.json"
    plant = procs.module("plant", "plant", "--plant", "pcc", "--realise", "late", "--segments", str(n), "--duration",
                         "0.5", "--cmd-timeout", "30", "--start-timeout", "120", "--listen", endpoint, "--result",
                         str(result))
    own = {1: [], 2: ["--realise", "exact"], 3: ["--plant", "pcc", "--realise", "naive"]}
    for i in range(1, n + 1):
        procs.module(f"seg{i}", "segment_agent", "--index", str(i), "--connect", endpoint, *own[i])
    procs.module("leader", "tip_leader", "--connect", endpoint, "--target", "-1", "2")
    assert plant.wait(timeout=300) == 0, procs.logs()
    saved = json.loads(result.read_text())
    assert saved["status"] == "ok" and saved["ticks"] == 50, saved["status"]
    assert saved["rejected"] == 0 and saved["stale_rounds"] == 0, saved["rejected_by_reason"]
    assert saved["realise"] == "late"
    for i in range(1, n + 1):
        assert "the plant is a PCC robot's, realising the law late; this agent follows it" in procs.log(f"seg{i}")
    sim = run_cli(["sim", "--plant", "pcc", "--realise", "late", "--segments", str(n), "--duration", "0.5",
                   "--target", "-1", "2", "--json"])
    assert sim.returncode in (0, 1), sim.stderr
    assert saved["tips"][-1] == last_json(sim.stdout)["final_tip"]


def test_a_spatial_target_on_the_pcc_plant_is_refused_before_anything_starts(tmp_path: Path) -> None:
    r = run_cli(["up", "--plant", "pcc", "--target", "1", "2", "1", "--run-dir", str(tmp_path / "run")])
    assert r.returncode == 2 and "planar" in r.stderr
    assert not (tmp_path / "run" / "pids.json").exists()


def test_the_plant_process_refuses_rk4_on_the_pcc_plant() -> None:
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "plant", "--plant", "pcc", "--integrator", "rk4"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "euler" in r.stderr


def test_concord_domain_draws_the_maps_and_prints_their_tables(tmp_path: Path) -> None:
    r = run_cli(["domain", "--quick", "--out", str(tmp_path / "maps")], timeout=900)
    assert r.returncode == 0, r.stderr
    assert "| realisation | N | success |" in r.stdout and "asu, N = 15" in r.stdout
    for name in ("pcc_regulation.png", "pcc_asu.png"):
        assert (tmp_path / "maps" / name).stat().st_size > 10_000, name
