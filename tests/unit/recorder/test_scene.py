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


# ---------------------------------------------------------------- found by a mutation campaign


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _sense_with(tick: int, index: int, n: int, p: Any, rel: Any, sim_time: float | None = None,
                stage: int = 0) -> Any:
    """Segment ``index`` of ``n``'s stage-``stage`` sense with the chord ``p`` and relative rotation ``rel`` given
    (parsed as the recorder parses it: no check of the values, so a hostile peer's may hold anything)."""
    t = tick * 0.01 if sim_time is None else sim_time
    return parse("sense", codec.encode_sense(tick, stage, index, t, p, rel, index > 1, index < n, index == n), index)


def _tip_with(tick: int, xyz: Any, segments: int = 2, stage: int = 0) -> Any:
    return parse("tip", codec.encode_tip(tick, stage, tick * 0.01, xyz, np.eye(3), segments, segments))


def test_the_arcs_chain_each_frame_onto_the_one_before_and_end_at_the_chords_ends_in_metres() -> None:
    """Frames are chained from the relative rotations (``R_i = R_{i-1} rel_i``): arc i starts where arc i-1 ends
    and ends at the sum of the global chords ``R_j p_j`` up to it, in metres. Straight 1 cm chords, segment 2
    turned a quarter about z relative to segment 1: segment 3 (``rel_3 = I``) points the way segment 2 does."""
    scenes = SceneBuilder(every=1)
    rels = [np.eye(3), _rot_z(np.pi / 2), np.eye(3)]
    for i, rel in enumerate(rels, start=1):
        got = scenes.add("sense", _sense_with(0, i, 3, [1.0, 0.0, 0.0], rel))
    assert got is not None
    lines = decoded(got).lines
    ends_cm = [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 2.0, 0.0]]  # cumulative R_i p_i: x, then y, then y again
    starts_cm = [[0.0, 0.0, 0.0], *ends_cm[:-1]]
    assert len(lines) == 3
    for line, start, end in zip(lines, starts_cm, ends_cm, strict=True):
        first, last = line.points[0], line.points[-1]
        np.testing.assert_allclose([first.x, first.y, first.z], np.array(start) * CM, rtol=0, atol=1e-12)
        np.testing.assert_allclose([last.x, last.y, last.z], np.array(end) * CM, rtol=0, atol=1e-12)


def test_the_arcs_are_line_strips_and_the_spheres_are_sized_in_metres() -> None:
    """The soft arcs are drawn as line strips (a polyline through the samples, not pairs of points); the scene is in
    metres, so the spheres marking the tip, the target and the waypoints are smaller than a 1 cm segment."""
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive

    scenes = SceneBuilder(every=1)
    scenes.add("event", waypoints())
    scenes.add("tip", tip(0))
    scenes.add("sense", sense(0, 1, 2))
    got = scenes.add("sense", sense(0, 2, 2))
    assert got is not None
    entity = decoded(got)
    assert [line.type for line in entity.lines] == [LinePrimitive.LINE_STRIP] * 2
    assert len(entity.spheres) == len(WAYPOINTS) + 2
    for s in entity.spheres:
        assert 0.0 < s.size.x == s.size.y == s.size.z < 1.0 * CM


def test_a_single_waypoint_is_the_target_sphere() -> None:
    """A regulation announces one waypoint: it is also the target the leader tracks, drawn as the target sphere
    (waypoint, target, tip)."""
    scenes = SceneBuilder(every=1)
    one = [[-1.5, 3.0, 1.0]]
    scenes.add("event", parse("event", codec.encode_event("waypoints", "leader", detail={"waypoints": one})))
    scenes.add("tip", tip(0))
    scenes.add("term", term(0, 0))
    scenes.add("sense", sense(0, 1, 2))
    got = scenes.add("sense", sense(0, 2, 2))
    assert got is not None
    np.testing.assert_allclose(centres(decoded(got)), [one[0], one[0], TIP], rtol=0, atol=1e-12)


def test_no_waypoints_heard_is_none() -> None:
    """``waypoints`` is None until a waypoints event is heard (not an empty list)."""
    assert SceneBuilder().waypoints is None


def test_a_ticks_scene_comes_with_the_next_ticks_first_sense_when_its_end_sense_was_lost() -> None:
    """The end segment's sense of tick 0 lost: the scene of tick 0 (its last known chords) is due as soon as a sense
    of tick 1 shows that tick 0 is over, not never."""
    scenes = SceneBuilder(every=1)
    assert scenes.add("sense", sense(0, 1, 2)) is None  # segment 2's sense of tick 0 never came
    got = scenes.add("sense", sense(1, 1, 2))
    assert got is not None and got[0] == 0 and got[1] == 0.0
    got = scenes.add("sense", sense(1, 2, 2))
    assert got is not None and got[0] == 1


def test_a_due_ticks_scene_is_not_lost_when_the_next_ticks_first_sense_is_its_end_sense() -> None:
    """Every 2nd tick: tick 0's end sense lost, and the first sense of tick 1 (not due) is the end segment's. That
    sense both closes tick 0 (whose scene is due) and ends tick 1 (whose is not): tick 0's scene is returned."""
    scenes = SceneBuilder(every=2)
    assert scenes.add("sense", sense(0, 1, 2)) is None
    got = scenes.add("sense", sense(1, 2, 2))
    assert got is not None and got[0] == 0


def test_a_sense_of_index_0_is_not_drawn() -> None:
    """Segments are numbered from 1: a sense of index 0 (a hostile peer's) would stand for no segment and, drawn,
    overwrite the last segment's chord (index ``0 - 1``)."""
    scenes = SceneBuilder(every=1)
    assert scenes.add("sense", _sense_with(0, 0, 2, [5.0, 5.0, 5.0], np.eye(3))) is None
    assert scenes.p == {} and scenes.tick is None


def test_the_largest_robot_a_scene_draws_has_max_segments() -> None:
    """Only indices and segment counts *above* MAX_SEGMENTS are refused (docs/secure.md): segment MAX_SEGMENTS's sense
    and a tip of MAX_SEGMENTS segments are the robot's (nothing is drawn yet: no end sense)."""
    from bus_config.wire.keys import MAX_SEGMENTS

    scenes = SceneBuilder(every=1)
    assert scenes.add("sense", sense(0, MAX_SEGMENTS, MAX_SEGMENTS + 1)) is None
    assert list(scenes.p) == [MAX_SEGMENTS]
    scenes.add("tip", tip(0, segments=MAX_SEGMENTS))
    assert scenes.segments == MAX_SEGMENTS
    scenes.add("tip", tip(0, segments=MAX_SEGMENTS + 1))
    assert scenes.segments == MAX_SEGMENTS


def test_a_sense_whose_chord_or_frame_is_no_robots_is_not_drawn() -> None:
    """A sense is drawn only if its chord is finite and within reach and its ``rel`` a rotation (drawable_chord): a
    NaN chord, a huge one, a NaN frame, a scaled one or a reflection (a hostile peer's) is no part of any scene."""
    from recorder.scene import MAX_COORDINATE

    reflection = np.diag([1.0, 1.0, -1.0])
    bad = [([np.nan, 0.0, 0.0], np.eye(3)), ([2 * MAX_COORDINATE, 0.0, 0.0], np.eye(3)),
           ([1.0, 0.0, 0.0], np.full((3, 3), np.nan)), ([1.0, 0.0, 0.0], 2 * np.eye(3)), ([1.0, 0.0, 0.0], reflection)]
    for p, rel in bad:
        scenes = SceneBuilder(every=1)
        assert scenes.add("sense", _sense_with(0, 1, 1, p, rel)) is None, (p, rel)
        assert scenes.p == {} and scenes.tick is None and scenes.finish() is None, (p, rel)


def test_a_sense_at_an_absurd_sim_time_is_not_drawn() -> None:
    """A sim time past MAX_SIM_TIME (a hostile peer's) would overflow the scene's timestamp: it is not drawn."""
    from recorder.scene import MAX_SIM_TIME

    scenes = SceneBuilder(every=1)
    assert scenes.add("sense", sense(0, 1, 1, sim_time=10 * MAX_SIM_TIME)) is None
    assert scenes.p == {} and scenes.tick is None


def test_the_tip_drawn_is_the_last_stage_0_tip_that_is_a_point_in_reach() -> None:
    """The tip sphere is the stage-0 tip: a tip of a later RK4 stage (a trial point) is not the robot's, and a
    non-finite or out-of-reach one (a hostile peer's) is not drawn; the last good tip stays."""
    from recorder.scene import MAX_COORDINATE

    scenes = SceneBuilder(every=1)
    scenes.add("tip", tip(0))
    scenes.add("tip", _tip_with(0, [7.0, 7.0, 7.0], stage=1))
    scenes.add("tip", _tip_with(0, [np.nan, 0.0, 0.0]))
    scenes.add("tip", _tip_with(0, [0.0, 0.0, 2 * MAX_COORDINATE]))
    scenes.add("sense", sense(0, 1, 2))
    got = scenes.add("sense", sense(0, 2, 2))
    assert got is not None
    np.testing.assert_allclose(centres(decoded(got)), [TIP], rtol=0, atol=1e-12)


def test_the_scene_schema_holds_each_file_once_after_its_dependencies() -> None:
    """The ``/scene`` channel's schema is a FileDescriptorSet of foxglove.SceneUpdate's file and every file it
    imports, each once and after the files it imports (as a reader builds its descriptor pool)."""
    from google.protobuf import descriptor_pb2, descriptor_pool

    from recorder.scene import SCENE_SCHEMA, scene_schema_bytes

    fds = descriptor_pb2.FileDescriptorSet.FromString(scene_schema_bytes())
    names = [f.name for f in fds.file]
    assert len(names) == len(set(names))
    for k, f in enumerate(fds.file):
        assert set(f.dependency) <= set(names[:k]), f.name
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    assert pool.FindMessageTypeByName(SCENE_SCHEMA).full_name == "foxglove.SceneUpdate"


def test_a_sense_that_closes_a_due_tick_and_ends_the_next_loses_neither_scene() -> None:
    """Every tick due (``every=1``), segment 2's sense of tick 0 lost, and segment 2's of tick 1 the first of that
    tick: it closes tick 0, whose scene comes back at once, and ends tick 1, whose scene used to replace it and
    was then never sent. Tick 1's comes with the next tick's first sense, or from ``finish``."""
    for then_more in (True, False):
        s = SceneBuilder(every=1)
        assert s.add("sense", sense(0, 1, 2)) is None  # tick 0 waits for its end sense, which was lost
        first = s.add("sense", sense(1, 2, 2))
        assert first is not None and first[0] == 0
        if then_more:
            later = s.add("sense", sense(2, 1, 2))
            assert later is not None and later[0] == 1
        else:
            last = s.finish()
            assert last is not None and last[0] == 1
