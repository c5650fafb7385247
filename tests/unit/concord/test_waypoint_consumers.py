"""Every consumer of the leader's ``waypoints`` events (the recorder's scene and Rerun view, the launcher's
target changes, a run log read back) takes them through the one accumulator, bus_config/wire/waypoints.py:
a long list announced in parts is the list, bit for bit, with no copy per part; a forged part is refused."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from bus_config.node.core import Publish
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from concord.analysis.runlog import read_run
from concord.launch.launcher import target_changes
from recorder.mcap_out import McapLog
from recorder.messages import parse
from recorder.rerun_view import RerunView, close_stream, open_stream
from recorder.scene import SceneBuilder
from tip_leader.core import LeaderCore

K = Keys("arm")
M = 3000  # waypoints: some sixty parts of an event each
FORGED = codec.encode_event("waypoints", "leader", detail={"waypoints": [[9.0, 9.0, 9.0]] * 40, "start": 10**6})


def announced(m: int = M) -> tuple[np.ndarray, LeaderCore, list[bytes]]:
    """A target of ``m`` awkward points (a signed zero, a subnormal) and the leader's announcement of it."""
    pts = np.random.default_rng(3).uniform(-20.0, 20.0, (m, 3))
    pts[1, 1], pts[2, 2] = -0.0, 5e-324
    leader = LeaderCore(pts, 0.764, 0.01, log=logging.getLogger("test.leader"))
    leader.start(0.0)
    outs = leader.on_message(K.tip(), codec.encode_tip(0, 0, 0.0, [0.0, 0.0, 50.0], np.eye(3), 5, 5), 0.0)
    return pts, leader, waypoints_events(outs)


def waypoints_events(outs: Any) -> list[bytes]:
    payloads = [o.payload for o in outs if type(o) is Publish and o.key == K.event()]
    return [p for p in payloads if codec.decode("event", p).kind == "waypoints"]


def test_the_rerun_view_draws_a_long_announcement_as_one_row_of_the_list_itself(tmp_path: Path) -> None:
    """It kept a full copy of the list per part: memory quadratic in the points."""
    pts, leader, payloads = announced()
    assert len(payloads) > 50
    rec = open_stream("save:" + str(tmp_path / "w.rrd"))
    view = RerunView(rec)
    for payload in [*payloads, FORGED]:
        view.add("event", parse("event", payload))
    rows = view._waypoint_rows.values
    assert len(rows) == 1 and rows[0] is view._announced.points and rows[0] is view._waypoints  # no copy
    assert np.array(rows[0]).tobytes() == pts.tobytes() and view.waypoints_refused == {"size": 1}
    assert len(view._events.values) == len(payloads) + 1  # each event still in the log, its part's size said
    view.flush()
    again = waypoints_events(leader.on_liveliness(K.recorder_alive(), True, 0.01))  # for a late recorder
    assert len(again) == len(payloads) and json.loads(codec.decode("event", again[0]).detail)["repeated"]
    for payload in again:
        view.add("event", parse("event", payload))
    assert view._waypoint_rows.values == []  # the same list again: not drawn again
    view.flush(final=True)
    close_stream(rec)


def test_the_scene_holds_the_announced_list_and_counts_a_forged_part() -> None:
    pts, _leader, payloads = announced()
    scene = SceneBuilder()
    for payload in [*payloads, FORGED]:  # the forged part last: it added its points to the list
        scene.add("event", parse("event", payload))
    assert np.array(scene.waypoints).tobytes() == pts.tobytes() and scene.refused == {"size": 1}
    assert scene.waypoints is scene.announced.points


def test_a_target_change_has_the_list_its_parts_announced() -> None:
    _pts, leader, first = announced()
    new = np.random.default_rng(4).uniform(-20.0, 20.0, (M, 3))
    outs = leader.on_message(K.target(), codec.encode_target(new, sender="operator-ana"), 0.5)
    target = [codec.decode("event", o.payload) for o in outs if type(o) is Publish and o.key == K.event()]
    (change,) = [e for e in target if e.kind == "target"]
    parts = [codec.decode("event", p) for p in waypoints_events(outs)]
    assert len(parts) > 50
    forged = codec.decode("event", FORGED)
    events = [(0, codec.decode("event", p)) for p in first] + [(1, change)] + [(2, p) for p in parts]
    events.append((3, forged))  # the forged part last: it added its points to the list
    (got,) = target_changes(events)
    assert got["sender"] == "operator-ana" and np.array(got["waypoints"]).tobytes() == new.tobytes()


def test_a_run_log_reads_the_announced_list_and_the_leaders_gain_and_gamma(tmp_path: Path) -> None:
    pts, _leader, payloads = announced()
    mcap = tmp_path / "run.mcap"
    with McapLog(mcap) as log:
        for k, payload in enumerate([*payloads, FORGED]):  # the forged part last: it added its points
            log.write_topic(K.event(), payload, k)
        for k in range(2):
            log.write_topic(K.tip(), codec.encode_tip(k, 0, 0.01 * k, [0.0, 0.0, 50.0], np.eye(3), 1, 1), 10**4 + k)
    run = read_run(mcap)
    assert run.waypoints.tobytes() == pts.tobytes() and (run.gain, run.gamma) == (0.764, 0.01)
