"""A slow receiver cannot hold up a realtime loop (docs/design.md, "Congestion").

A subscriber to every key of the robot that takes 50 ms over each message joins a realtime run in the
router topology.  Its queues fill within seconds.  Were the loop's messages published with congestion
control BLOCK, the router would wait for room on that subscriber's link before it forwarded anything else
from the same publisher: the plant's senses and the agents' commands would queue behind it, every command
would reach the plant too old, and the plant would hold every segment still (measured with BLOCK: every
segment held from 17.7 s on, for 16 s).  With DROP only the slow subscriber's own copies are dropped, and
no segment is held still for long.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from proc_helpers import Up, endpoint_of

from concord.analysis.runlog import read_run

RATE = 100  # Hz, the default realtime rate
DURATION = 40  # s: a loop held up by a full queue is held from about 20 s on
# What tells a held-up loop from a loaded machine's moments, with room for both: held up, every segment is held
# from when the queues fill to the run's end (with BLOCK: from tick 1772 for 1603 ticks, 40 % of the run's ticks);
# a loaded machine may hold a segment still for a moment, never for a quarter of the run
LONGEST_HOLD_S = DURATION / 4
MOST_STALE = 0.25  # of the run's ticks

SLOW_SUBSCRIBER = """
import sys, time
from bus_config.transport.bus import Bus
bus = Bus.open("peer", listen=[], connect=[sys.argv[1]], name="slow")
got = 0
def slow(key, payload):
    global got
    got += 1
    time.sleep(0.05)
bus.subscribe("concord/arm/**", slow)
print("subscribed", flush=True)
while True:
    time.sleep(0.5)
    print("got", got, flush=True)
"""


def held_intervals(events: list, segments: int, end_tick: int) -> list[tuple[int, int, int]]:
    """(segment, first held tick, tick it was back) for every hold the plant's events record."""
    out = []
    for i in range(1, segments + 1):
        starts = [e.tick for e in events if (e.kind, e.segment) == ("stale", i)]
        ends = [e.tick for e in events if (e.kind, e.segment) == ("rejoin", i)] + [end_tick]
        out += [(i, s, b) for s, b in zip(starts, ends, strict=False)]
    return out


@pytest.mark.slow
def test_a_slow_subscriber_does_not_hold_up_a_realtime_loop(tmp_path: Path, procs) -> None:
    run_dir = tmp_path / "run"
    args = ["--mode", "realtime", "--rate", str(RATE), "--topology", "router", "--segments", "5",
            "--duration", str(DURATION), "--target", "-1.5", "3.5", "--json"]
    with Up(args, run_dir) as up:
        procs.start("slow", ["-c", SLOW_SUBSCRIBER, endpoint_of(run_dir)])
        assert procs.wait_log("slow", "subscribed", timeout=60), procs.logs()
        code = up.wait(timeout=600)
        assert code in (0, 1), up.stderr[-3000:]
        summary = up.summary()
    got = [int(line.split()[1]) for line in procs.log("slow").splitlines() if line.startswith("got ")]
    recorded = summary["recorder"]["messages"]
    # the subscriber was congested (it handles 20 a second at most, by its sleep): it handled a small part of
    # what the run sent, so its queues were full for most of the run
    assert got and got[-1] < recorded / 5, (got[-1:], recorded)
    events = read_run(run_dir / "run.mcap").events
    holds = held_intervals(events, 5, summary["ticks"] + 1)
    longest = max((b - s for _, s, b in holds), default=0)
    assert longest < LONGEST_HOLD_S * RATE, (longest, holds, summary["stale_rounds"])
    assert summary["stale_rounds"] < MOST_STALE * summary["ticks"], summary["stale_rounds"]
