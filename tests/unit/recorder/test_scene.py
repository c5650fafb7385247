"""The derived ``/scene`` (recorder/scene.py) fed decoded messages directly: when a scene is due, which target it
shows and how its timestamp is written."""

from __future__ import annotations

from typing import Any

import numpy as np
from chain_messages import TIP, sense, term, tip
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from bus_config.wire import codec
from recorder.messages import parse
from recorder.scene import CM, SceneBuilder

WAYPOINTS = [[1.0, 2.0, 0.0], [0.0, 3.0, 0.5], [-1.0, 2.5, 1.0]]


def waypoints() -> Any:
    return parse("event", codec.encode_event("waypoints", "leader", detail={"waypoints": WAYPOINTS, "gain": 1.0}))


def decoded(scene: tuple[int, float, bytes]) -> Any:
    update = SceneUpdate()
    update.ParseFromString(scene[2])
    (entity,) = update.entities
    return entity


def centres(entity: Any) -> list[list[float]]:
    """The spheres' centres in cm (the scene is in metres)."""
    return [[s.pose.position.x / CM, s.pose.position.y / CM, s.pose.position.z / CM] for s in entity.spheres]


def test_a_scene_is_due_at_the_end_segments_sense_of_a_due_tick() -> None:
    """Every ``every``-th tick's scene comes with that tick's end sense (``is_end``), not a tick later; the
    other ticks draw none, and a sense of the tick after it adds no second scene of that tick."""
    scenes = SceneBuilder(every=2)
    assert scenes.add("sense", sense(0, 1, 2)) is None
    got = scenes.add("sense", sense(0, 2, 2))
    assert got is not None and got[0] == 0
    assert scenes.add("sense", sense(1, 1, 2)) is None and scenes.add("sense", sense(1, 2, 2)) is None  # odd tick
    assert scenes.add("sense", sense(2, 1, 2)) is None
    got = scenes.add("sense", sense(2, 2, 2))
    assert got is not None and got[0] == 2 and got[1] == 2 * 0.01
    assert scenes.finish() is None  # the last tick's scene was sent


def test_the_target_sphere_is_the_waypoint_the_leaders_term_tracks() -> None:
    """The spheres are the waypoints, then the target, then the tip: the target is the waypoint a stage-0 term
    names (a term of a later RK4 stage is no tracked waypoint), an index past the list meaning its last."""
    scenes = SceneBuilder(every=1)
    scenes.add("event", waypoints())
    scenes.add("tip", tip(0))
    scenes.add("term", term(0, 1))
    scenes.add("term", term(0, 2, stage=1))  # not the leader's tracked waypoint
    scenes.add("sense", sense(0, 1, 2))
    got = scenes.add("sense", sense(0, 2, 2))
    assert got is not None
    np.testing.assert_allclose(centres(decoded(got)), [*WAYPOINTS, WAYPOINTS[1], TIP], rtol=0, atol=1e-12)
    scenes.add("term", term(1, 7))  # past the end of the list
    scenes.add("sense", sense(1, 1, 2))
    got = scenes.add("sense", sense(1, 2, 2))
    assert got is not None
    np.testing.assert_allclose(centres(decoded(got))[3], WAYPOINTS[-1], rtol=0, atol=1e-12)


def test_a_scenes_timestamp_is_a_valid_one_just_below_a_whole_second() -> None:
    """A sim time a hair below a whole second rounds to 1e9 ns: the timestamp stays a valid one (nanos below
    1e9), the last nanosecond of that second, not a second of 1e9 nanos."""
    scenes = SceneBuilder(every=1)
    got = scenes.add("sense", sense(3, 1, 1, sim_time=2.0 - 1e-10))
    assert got is not None
    stamp = decoded(got).timestamp
    assert (stamp.seconds, stamp.nanos) == (1, 999_999_999)


def test_neighbouring_arcs_are_told_apart_by_colour() -> None:
    """Arcs alternate between two colours, so that the joint between two segments shows."""
    scenes = SceneBuilder(every=1)
    for i in range(1, 4):
        got = scenes.add("sense", sense(0, i, 3))
    assert got is not None
    colours = [(line.color.r, line.color.g, line.color.b) for line in decoded(got).lines]
    assert len(colours) == 3 and colours[0] != colours[1] and colours[1] != colours[2] and colours[0] == colours[2]


def test_the_senses_of_later_rk4_stages_are_not_the_robot() -> None:
    """Only stage-0 senses are the robot's state: a sense of a later stage (an RK4 trial point) neither completes
    a tick nor starts the next."""
    scenes = SceneBuilder(every=1)
    assert scenes.add("sense", sense(0, 1, 2)) is None
    assert scenes.add("sense", sense(0, 2, 2, stage=1)) is None  # the end segment's, of stage 1
    got = scenes.add("sense", sense(0, 2, 2))
    assert got is not None
    scenes.add("sense", sense(1, 1, 2, stage=2))
    assert scenes.tick == 0


def test_a_sense_at_a_negative_sim_time_is_not_drawn() -> None:
    """A scene's timestamp is a time since the run's start: a sense claiming a time before it (a hostile peer's)
    is no part of any scene."""
    scenes = SceneBuilder(every=1)
    assert scenes.add("sense", sense(0, 1, 1, sim_time=-0.5)) is None
    assert scenes.tick is None and scenes.p == {} and scenes.finish() is None


def test_a_sense_of_a_segment_no_robot_has_is_not_drawn() -> None:
    """An index past MAX_SEGMENTS (a hostile peer's) would make a scene of that many arcs: it is not drawn."""
    from bus_config.wire.keys import MAX_SEGMENTS

    scenes = SceneBuilder(every=1)
    big = MAX_SEGMENTS + 1
    assert scenes.add("sense", sense(0, big, big)) is None
    assert scenes.p == {} and scenes.finish() is None
