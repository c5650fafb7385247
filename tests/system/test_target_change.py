"""A target sent over the bus moves the robot: the summary measures the error against the target in force at the
end and lists the change (it used to measure against the scenario's target and call the run unconverged)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from proc_helpers import TipWatch, Up, endpoint_of

from bus_config.wire import codec
from recorder.mcap_read import read_messages

GAIN, DT = 4.0, 0.01  # fast: |E| shrinks as e^{-K t} (RK4), to gamma in well under a second of sim time


def test_the_summary_is_of_the_target_in_force(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    new = [0.8, 3.9, 0.0]
    with Up(["--duration", "4", "--gain", repr(GAIN), "--integrator", "rk4", "--json"], run_dir) as up:
        with TipWatch(endpoint_of(run_dir)) as watch:
            watch.wait_tick(100)
            pub = watch.bus.publisher(watch.bus.keys.target())
            pub.wait_matching(10.0)
            pub(codec.encode_target([new], sender="operator-ana"))
            assert up.wait(timeout=300) == 0, up.stderr[-2000:]
    summary = up.summary()
    (change,) = summary["target_changes"]
    assert change["waypoints"] == [new] and change["tick"] >= 100 and change["sender"] == "operator-ana"
    assert summary["final_target"] == new and summary["scenario_target"] == [-1.5, 3.5, 0.0]
    tips = np.array(json.loads((run_dir / "plant_result.json").read_text())["tips"])
    assert summary["final_error"] == float(np.linalg.norm(tips[-1] - new))
    # From the first tick whose recorded term is of the new target on (it reaches the leader within a tick or two
    # of the one its event names, maybe between two stages of a tick), the tip obeys Edot = -K E toward it: RK4
    # at K dt = 0.04 follows e^{-K t} to a few parts in 1e6 over these ticks (the in-process run of the same
    # gain, step and integrator from the default start: 2.4e-6 at most over 300 ticks), so 1e-4 is a margin.
    terms = {}
    for _c, _log, _pub, _seq, data in read_messages(run_dir / "run.mcap", ["term"]):
        msg = codec.decode("term", data)
        if msg.stage == 0:
            terms[msg.tick] = msg.error
    k0 = next(k for k in sorted(terms) if k >= change["tick"]
              and abs(terms[k] - np.linalg.norm(tips[k] - new)) <= 1e-12 * np.linalg.norm(tips[k] - new))
    assert k0 <= change["tick"] + 2, (k0, change)
    e0, k = float(np.linalg.norm(tips[k0] - new)), len(tips) - 1 - k0
    assert abs(summary["final_error"] / (e0 * math.exp(-GAIN * DT * k)) - 1.0) < 1e-4, (summary["final_error"], e0, k)
    assert summary["converged"] and math.isfinite(summary["final_error"])
    assert "target changed over the bus at sim" in up.stdout and "by operator-ana" in up.stdout
    assert "new target over the bus from operator-ana" in (run_dir / "logs" / "leader.log").read_text()


def test_a_stop_over_the_bus_is_logged_recorded_and_summarised_with_its_sender(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    run_dir = tmp_path / "run"
    with Up(["--duration", "400", "--json"], run_dir) as up:
        with TipWatch(endpoint_of(run_dir)) as watch:
            watch.wait_tick(50)
            pub = watch.bus.publisher(watch.bus.keys.control())
            pub.wait_matching(10.0)
            for _ in range(20):  # a flood: the first stop ends the run, the others are counted, not recorded
                pub(codec.encode_control("stop", "mallory"))
            code = up.wait(timeout=300)
    assert code == 3, up.stderr[-2000:]  # the plant did not finish its run: exit 3, with a summary of it
    summary = up.summary()
    (stop,) = summary["bus_stops"]
    assert stop["sender"] == "mallory" and stop["tick"] >= 50 and summary["status"] == "stopped"
    assert summary["ticks"] < 40_000
    assert "stopped over the bus at sim" in up.stdout and "by mallory" in up.stdout
    plant_log = (run_dir / "logs" / "plant.log").read_text()
    assert plant_log.count("stop asked over the bus by mallory") == 1 and plant_log.count("stop asked again") <= 1
    assert 0 <= json.loads((run_dir / "plant_result.json").read_text())["stops_after"] <= 19
    with open(run_dir / "run.mcap", "rb") as f:  # read back by the mcap library, as any other tool would
        recorded = [codec.decode("event", m.data) for _s, ch, m in make_reader(f).iter_messages()
                    if ch.topic.endswith("/event")]
    (control,) = [e for e in recorded if e.kind == "control"]
    assert json.loads(control.detail) == {"command": "stop", "sender": "mallory"} and control.source == "plant"
