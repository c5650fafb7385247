"""docker-compose on a real Docker engine: N segment containers claim their slots, the run converges,
a container kill keeps it going, a replacement reclaims the slot.  See tests/docker/run_compose_test.py.

Skipped, with its reason, when no Docker engine answers; it installs and starts nothing (.ci/run
provisions the engine with .ci/provision-docker).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import run_compose_test as rct

from bus_config import defaults as D

EPS = float(np.finfo(float).eps)

def max_lag(step: float) -> int:
    """The most ticks old the tip's term may be when it steps the realtime plant (plant/core.py): one (the
    leader answers the tip of the tick before; assumed to keep up), plus the ticks a command may be old when
    the plant takes it (``max_cmd_lag``, ``STALE`` in ticks), plus the ticks it then holds it (``STALE`` of wall
    time after it came).  A loaded machine's late commands are anywhere within that."""
    stale_ticks = math.ceil(D.realtime_stale(D.STALE, 1.0 / step) / step - 1e-9)
    return 1 + 2 * stale_ticks


def fastest_tip_rate(gain: float, step: float, lag: int) -> float:
    """The decay rate, 1/s, of ``E_{m+1} = E_m - K h E_{m-lag}``: its largest real root of
    ``z^(lag+1) - z^lag + K h = 0`` (lag 1: ``z^2 - z + K h``, a little faster than Euler's ``1 - K h``).
    A longer lag has a faster such root, so the largest lag bounds the time to converge from below."""
    if lag < 1:
        raise ValueError(f"lag must be at least 1 tick, got {lag}")
    roots = np.roots([1.0, -1.0, *([0.0] * (lag - 1)), gain * step])
    z = max(r.real for r in roots if abs(r.imag) < 1e-9 and r.real > 0)
    return -math.log(z) / step


def test_the_fastest_tip_root_grows_with_the_lag_and_is_eulers_without_one() -> None:
    """lag 1 is the closed form ``(1 + sqrt(1 - 4 K h)) / 2``; every longer lag decays faster; each is a root
    of its characteristic polynomial, and ``1 - K h - lag (K h)^2`` to second order."""
    gain, step = rct.GAIN, 0.01
    a = gain * step
    assert fastest_tip_rate(gain, step, 1) == pytest.approx(-math.log((1 + math.sqrt(1 - 4 * a)) / 2) / step,
                                                          rel=1e-12)
    rates = [fastest_tip_rate(gain, step, lag) for lag in range(1, 22)]
    assert all(b > r for r, b in itertools.pairwise(rates))
    for lag, rate in zip(range(1, 22), rates, strict=True):
        z = math.exp(-rate * step)
        assert abs(z ** (lag + 1) - z ** lag + a) < 1e-12
        second_order = -math.log(1 - a - lag * a * a) / step  # z = 1 - a - lag a^2 + O(lag^2 a^3)
        assert abs(rate / second_order - 1) < 4 * (lag * a) ** 2, (lag, rate, second_order)
    assert max_lag(step) == 21  # STALE 0.1 s at 100 Hz: 10 ticks late on arrival, 10 held, and the term's one


@pytest.mark.docker
@pytest.mark.slow
def test_compose_scale_kill_and_reclaim() -> None:
    try:
        out = rct.run(segments=5)
    except rct.Skip as exc:
        pytest.skip(str(exc))
    print(json.dumps(out, indent=2, default=str))
    res = out["results"]
    assert res["slots"] == [1, 2, 3, 4, 5]
    step = 1.0 / 100  # the compose default: realtime at 100 Hz, time scale 1 (docs/compose.md)
    fastest = fastest_tip_rate(rct.GAIN, step, max_lag(step))
    for phase in ("first", "second_with_one_killed", "third_after_reclaim"):
        r = res[phase]
        # |E| reaches gamma no sooner than the fastest tip root the plant's staleness limit allows, to a sample
        assert r["time_to_converge"] >= math.log(r["initial_error"] / rct.TOL) / fastest - 2 * step, (phase, r)
    assert res["leftover_containers"] == 0 and res["leftover_networks"] == 0
    end = res["plant_end"]
    assert end["status"] == "stopped" and end["final_target"] == list(rct.TARGETS[2])
    # the plant's final_error is its last tip's distance to the target: math.dist (the harness's) rounds its own
    # way, within a few ulps of the plant's sqrt of the summed squares
    assert abs(end["final_error"] - end["tip_error"]) <= 4 * EPS * end["tip_error"], end
    assert end["converged"] is (end["final_error"] < rct.TOL)
    assert end["converged"], end  # the third target was reached and held before the stop
    assert end["progress_lines"] >= 1 and "final_error" in end["end_line"] and "converged True" in end["end_line"]


def _sim_pcc(robot_file: Path | None) -> dict:
    """``concord sim`` of the compose PCC run's settings (the compose defaults: 5 segments, the default
    target, K, gamma and dt), on the robot description or on equal arcs."""
    from concord.cli.main import main

    flags = ["sim", "--plant", "pcc", "--duration", f"{rct.PCC_DURATION:g}", "--json"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        main([*flags, *(["--robot-file", str(robot_file)] if robot_file else [])])
    return json.loads(out.getvalue().strip().splitlines()[-1])


@pytest.mark.docker
@pytest.mark.slow
def test_compose_runs_the_pcc_plant_on_a_robot_description(tmp_path: Path) -> None:
    """docker-compose hands CONCORD_PLANT to the plant and every agent and CONCORD_ROBOT_FILE to the plant: in
    lockstep the run is the simulation of that robot, bit for bit, and every command is a PCC arc's."""
    try:
        res = rct.run_pcc(segments=5)
    except rct.Skip as exc:
        pytest.skip(str(exc))
    print(json.dumps(res, indent=2, default=str))
    robot = tmp_path / "taper5.toml"
    robot.write_text(rct.PCC_ROBOT)
    sim, equal_arcs = _sim_pcc(robot), _sim_pcc(None)
    assert res["leftover_containers"] == 0
    assert res["stale_rounds"] == 0 and res["ticks"] == sim["ticks"] == round(rct.PCC_DURATION / D.DT), res
    assert res["last_tip"] == sim["final_tip"], (res, sim["final_tip"])  # bit for bit
    assert sim["final_tip"] != equal_arcs["final_tip"]  # the description made a difference, and compose passed it
    assert res["cmds"] >= 5 * res["ticks"] and res["pcc_cmds"] == res["cmds"], res  # every agent on the PCC plant
    assert res["converged"] is sim["converged"] is True


def test_mcap_tail_reads_a_file_being_written(tmp_path: Path) -> None:
    """The incremental reader returns every complete chunk and picks up the rest once it is written."""
    from mcap.writer import CompressionType, Writer

    from bus_config.wire import codec, keys

    path = tmp_path / "live.mcap"
    f = open(path, "wb")  # kept open across the checks
    w = Writer(f, chunk_size=512, compression=CompressionType.ZSTD)
    w.start()
    sid = w.register_schema("concord.v1.Tip", "protobuf", b"")
    cid = w.register_channel(keys.Keys().tip(), "protobuf", sid)

    def put(k: int) -> None:
        tip = codec.encode_tip(k, 0, k * 0.01, [k, 0, 0], np.eye(3), 5, 5)
        w.add_message(cid, log_time=k, publish_time=k, data=tip)

    for k in range(200):
        put(k)
    f.flush()
    rec = rct.Recording(path)
    rec.poll()
    first = len(rec.tips)
    assert 0 < first < 200  # the open chunk is not on disk yet
    for k in range(200, 300):
        put(k)
    w.finish()
    f.close()
    rec.poll()
    assert [t for t, _ in rec.tips] == list(range(300))
    assert rec.tips[-1][1] == (299.0, 0.0, 0.0)
