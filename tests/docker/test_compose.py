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
    fastest = -math.log(1.0 - rct.GAIN * step) / step  # Euler's (1 - K dt)^k: no delay or hold decays faster
    for phase in ("first", "second_with_one_killed", "third_after_reclaim"):
        r = res[phase]
        # |E| reaches gamma no sooner than the undelayed discrete law allows (eq. 26 stepped with Euler), to a
        # sample; the live segments' stale commands and the hold can only make it later
        assert r["time_to_converge"] >= math.log(r["initial_error"] / rct.TOL) / fastest - 2 * step, (phase, r)
    assert res["leftover_containers"] == 0 and res["leftover_networks"] == 0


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
