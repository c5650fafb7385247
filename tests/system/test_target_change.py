"""A target sent over the bus moves the robot: the summary measures the error against the target in force at the
end and lists the change (it used to measure against the scenario's target and call the run unconverged)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from proc_helpers import TipWatch, Up, endpoint_of

from bus_config.wire import codec

GAIN, DT = 4.0, 0.01  # fast: |E| shrinks as e^{-K t} (RK4), to gamma in well under a second of sim time


def test_the_summary_is_of_the_target_in_force(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    new = [0.8, 3.9, 0.0]
    with Up(["--duration", "4", "--gain", repr(GAIN), "--integrator", "rk4", "--json"], run_dir) as up:
        with TipWatch(endpoint_of(run_dir)) as watch:
            watch.wait_tick(100)
            pub = watch.bus.publisher(watch.bus.keys.target())
            pub.wait_matching(10.0)
            pub(codec.encode_target([new]))
            assert up.wait(timeout=300) == 0, up.stderr[-2000:]
    summary = up.summary()
    (change,) = summary["target_changes"]
    assert change["waypoints"] == [new] and change["tick"] >= 100
    assert summary["final_target"] == new and summary["scenario_target"] == [-1.5, 3.5, 0.0]
    tips = np.array(json.loads((run_dir / "plant_result.json").read_text())["tips"])
    assert summary["final_error"] == float(np.linalg.norm(tips[-1] - new))
    # from the change on, the tip obeys Edot = -K E toward the new target (RK4: e^{-K t} to well under 1 %): the
    # target reaches the leader within two ticks of the one its event names
    k = len(tips) - 1 - change["tick"]
    e0 = float(np.linalg.norm(tips[change["tick"]] - new))
    assert summary["final_error"] <= 1.01 * e0 * math.exp(-GAIN * DT * (k - 2))
    assert summary["final_error"] >= 0.99 * e0 * math.exp(-GAIN * DT * (k + 1))  # and no faster than the law allows
    assert summary["converged"] and math.isfinite(summary["final_error"])
    assert "target changed over the bus" in up.stdout
