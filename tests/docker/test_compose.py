"""docker-compose on a real Docker engine: N segment containers claim their slots, the run converges,
a container kill keeps it going, a replacement reclaims the slot.  See tests/docker/run_compose_test.py.

Skipped, with its reason, when no Docker engine answers; it installs and starts nothing (.ci/run
provisions the engine with .ci/provision-docker).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import run_compose_test as rct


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
    # The term answers the tip of the tick before: the tip's own root is the larger root of z^2 - z + K dt = 0
    # (concord.faults.margin, lags of an undelayed realtime loop), a little faster than Euler's 1 - K dt.
    fastest = -math.log((1.0 + math.sqrt(1.0 - 4.0 * rct.GAIN * step)) / 2.0) / step
    for phase in ("first", "second_with_one_killed", "third_after_reclaim"):
        r = res[phase]
        # |E| reaches gamma no sooner than the tip's own root allows, to a sample; the live segments' stale
        # commands and the hold can only make it later
        assert r["time_to_converge"] >= math.log(r["initial_error"] / rct.TOL) / fastest - 2 * step, (phase, r)
    assert res["leftover_containers"] == 0 and res["leftover_networks"] == 0
    end = res["plant_end"]
    assert end["status"] == "stopped" and end["final_target"] == list(rct.TARGETS[2])
    assert end["final_error"] == end["tip_error"] and end["converged"] is (end["tip_error"] < rct.TOL)
    assert end["converged"], end  # the third target was reached and held before the stop
    assert end["progress_lines"] >= 1 and "final_error" in end["end_line"] and "converged True" in end["end_line"]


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
