"""The leader's waypoints announcements put together (bus_config/wire/waypoints.py): in place, within the one
limit, each part parsed once; a part that neither restarts nor continues the list is refused with a reason."""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np
import pytest

from bus_config import defaults as D
from bus_config.node.core import Publish
from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from bus_config.wire.keys import Keys
from bus_config.wire.waypoints import Announcements, parse_part
from plant.core import PlantCore, PlantSettings
from tip_leader import trajectories
from tip_leader.core import LeaderCore

K = Keys("arm")
A, B, C, E = [1.0, 2.0, 0.0], [3.0, 4.0, 0.0], [0.0, 4.0, 0.0], [5.0, 5.0, 5.0]


def part(points: list, start: int = 0, **extra: Any) -> str:
    return json.dumps({"waypoints": points, "start": start, **extra})


@pytest.fixture(scope="module")
def long_target() -> tuple[np.ndarray, list[bytes], list[str]]:
    """A 100,000-point target (the most a Target carries) and the leader's ``waypoints`` events of it (payloads
    and details)."""
    pts = np.random.default_rng(7).uniform(-50.0, 50.0, (D.MAX_WAYPOINTS, 3))
    pts[1, 2], pts[2, 0] = -0.0, 5e-324  # a signed zero and a subnormal, bit for bit
    leader = LeaderCore(pts, 0.764, 0.01, log=logging.getLogger("test.leader"))
    leader.start(0.0)
    outs = leader.on_message(K.tip(), codec.encode_tip(0, 0, 0.0, [0.0, 0.0, 5.0], np.eye(3), 5, 5), 0.0)
    events = [(o.payload, codec.decode("event", o.payload)) for o in outs if type(o) is Publish and o.key == K.event()]
    events = [(payload, e) for payload, e in events if e.kind == "waypoints"]
    assert len(events) > 2000  # the review's 2085 events, less the first waypoint's switch
    return pts, [payload for payload, _e in events], [e.detail for _p, e in events]


def parses(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count every ``json.loads`` from now on (one element per call)."""
    calls: list[int] = []
    loads = json.loads

    def counted(*args: Any, **kw: Any) -> Any:
        calls.append(1)
        return loads(*args, **kw)

    monkeypatch.setattr(json, "loads", counted)
    return calls


def test_a_100000_point_announcement_is_put_together_in_place_in_work_linear_in_its_points(
        long_target: tuple[np.ndarray, list[bytes], list[str]], monkeypatch: pytest.MonkeyPatch) -> None:
    pts, _payloads, details = long_target
    calls = parses(monkeypatch)
    acc = Announcements()
    held: list | None = None
    for k, detail in enumerate(details):
        taken = acc.take(detail)
        if held is None:
            held = acc.points
        # the one list, extended in place, holding the very point lists each part parsed (no copy of either)
        assert acc.points is held and taken.restart is (k == 0)
        first, last = taken.part.points[0], taken.part.points[-1]
        assert acc.points[taken.part.start] is first and acc.points[-1] is last
        assert taken.complete is (k == len(details) - 1) and taken.new is taken.complete
    assert len(calls) == len(details) and acc.compared == 0  # each part parsed once; nothing to compare with
    assert np.array(acc.points).tobytes() == pts.tobytes() and acc.complete is acc.points
    # the leader's repeat (for a late recorder): each point compared once with the list, no new list announced
    repeat = [d[:-1] + ',"repeated":true}' for d in details]
    calls.clear()
    taken_all = [acc.take(d) for d in repeat]
    assert len(calls) == len(repeat) and acc.compared == D.MAX_WAYPOINTS
    assert all(t.same for t in taken_all) and not any(t.new for t in taken_all) and taken_all[-1].complete


def test_a_restart_at_start_0_replaces_the_list_and_leaves_the_old_one_alone() -> None:
    acc = Announcements()
    assert acc.take(part([A, B], total=3)).new is False  # a first part: not complete yet
    assert acc.take(part([C], start=2, total=3)).new is True
    old = acc.points
    taken = acc.take(part([E]))  # no total: the part is the whole list
    assert taken.restart and taken.complete and taken.new and acc.points == [E] and acc.complete == [E]
    assert old == [A, B, C]  # a consumer that held the old list still has it, unchanged
    assert acc.take(part([E])).new is False  # the same list again
    assert acc.take(part([E, A])).new is True and acc.take(part([E])).new is True  # longer, then shorter: new


def test_a_part_starting_anywhere_but_0_or_the_end_of_the_list_is_refused_and_changes_nothing() -> None:
    acc = Announcements()
    with pytest.raises(BadMessage) as no_list:
        acc.take(part([A], start=1))  # continues a list not heard
    assert no_list.value.reason == "order" and acc.points == []
    acc.take(part([A, B, C], total=4))
    held = acc.points
    for start in (1, 2, 4, 10**9 - 1):  # inside the list, or beyond its end
        with pytest.raises(BadMessage) as exc:
            acc.take(part([E], start=start))
        assert exc.value.reason in ("order", "size")
        assert acc.points is held and acc.points == [A, B, C]
    with pytest.raises(BadMessage, match="starts at 4, the list holds 3"):
        acc.take(part([E], start=4))
    acc.take(part([E], start=3, total=4))  # the end of the list: taken
    assert acc.points == [A, B, C, E] and acc.complete is acc.points


def test_an_ended_announcement_takes_no_more_parts() -> None:
    """The leader names every part's total: once it is reached the list is complete, and what consumers hold as
    complete is never extended (a forged continuation would have changed their list under them)."""
    acc = Announcements()
    acc.take(part([A, B], total=2))
    done = acc.complete
    with pytest.raises(BadMessage, match="after the announcement of 2 ended") as exc:
        acc.take(part([C], start=2, total=3))
    assert exc.value.reason == "order" and done == [A, B] and acc.complete is done
    acc.take(part([C]))  # a new list, from 0
    assert acc.complete == [C] and done == [A, B]


def test_the_list_is_kept_within_the_one_limit() -> None:
    assert Announcements().limit == D.MAX_WAYPOINTS == trajectories.MAX_WAYPOINTS == codec.MAX_TARGET_POINTS
    acc = Announcements(limit=4)
    acc.take(part([A, B], total=4))
    acc.take(part([C, E], start=2, total=4))  # exactly the limit
    for detail in (part([A], start=4), part([A, B, C, E, A]), part([A], total=5), part([A], start=10**9)):
        with pytest.raises(BadMessage) as exc:
            acc.take(detail)
        assert exc.value.reason == "size"
    assert acc.points == [A, B, C, E]
    with pytest.raises(BadMessage, match=f"more than the limit of {D.MAX_WAYPOINTS} waypoints"):
        Announcements().take(part([A], total=D.MAX_WAYPOINTS + 1))


@pytest.mark.parametrize(("detail", "reason"), [
    ("not json", "parse"),
    ("[" * 5000, "parse"),  # deeper than the JSON parser goes (it raised RecursionError)
    ('{"waypoints": [[1' + "0" * 400 + ", 0, 0]]}", "nonfinite"),  # an integer no float holds (OverflowError)
    ('{"waypoints": [[NaN, 0, 0]], "gamma": 0.1}', "nonfinite"),
    ('{"waypoints": [["1", 0, 0]]}', "nonfinite"),
    ('{"waypoints": [[true, 0, 0]]}', "nonfinite"),
    ('{"waypoints": [[1e7, 0, 0]]}', "range"),
    ('{"waypoints": [[0.5, 1.0, 2.0], [-1.0000001e6, 0.0, 0.0]]}', "range"),  # floats all: the quick check
    ('{"waypoints": [[0.5, 1.0, 2.0], [Infinity, 0.0, 0.0]]}', "nonfinite"),
    ('{"waypoints": [[0.5, 1.0, 2.0], [NaN, 0.0, 0.0]]}', "nonfinite"),
    ('{"waypoints": [[1, 0]]}', "size"),
    ('{"waypoints": [1, 2, 3]}', "size"),
    ('{"waypoints": []}', "size"),
    ('{"points": [[1, 2, 3]]}', "parse"),
    ('[[1, 2, 3]]', "parse"),
    ('{"waypoints": [[1, 2, 3]], "start": -1}', "value"),
    ('{"waypoints": [[1, 2, 3]], "start": true}', "value"),
    ('{"waypoints": [[1, 2, 3]], "start": 0.0}', "value"),
    ('{"waypoints": [[1, 2, 3]], "total": "3"}', "value"),
])
def test_a_malformed_part_is_refused_with_a_reason_and_changes_nothing(detail: str, reason: str) -> None:
    acc = Announcements()
    acc.take(part([A], gamma=0.5, gain=2.0))
    with pytest.raises(BadMessage) as exc:
        acc.take(detail)
    assert exc.value.reason == reason and acc.points == [A] and (acc.gamma, acc.gain) == (0.5, 2.0)


def test_a_part_says_its_gain_gamma_and_whether_it_is_a_repeat() -> None:
    p = parse_part(part([A], start=0, total=1, gain=0.764, gamma=0.01, repeated=True))
    assert (p.points, p.start, p.total, p.gain, p.gamma, p.repeated, p.end) == ([A], 0, 1, 0.764, 0.01, True, 1)
    q = parse_part(part([A], gain="fast", gamma=-1.0))  # no number, no radius: not known
    assert (q.total, q.gain, q.gamma, q.repeated) == (None, None, None, False)


@pytest.mark.parametrize("gamma", [0.0, -0.0])
def test_a_gamma_of_zero_is_no_radius_and_keeps_the_one_held(gamma: float) -> None:
    """Only a positive gamma is a radius: a ball of radius 0 no tip reaches would hold the run at a waypoint."""
    assert parse_part(part([A], gamma=gamma)).gamma is None
    acc = Announcements()
    acc.take(part([A], gamma=0.5))
    acc.take(part([B], gamma=gamma))
    assert acc.points == [B] and acc.gamma == 0.5


@pytest.mark.parametrize("flag", [1, "true", "yes", [True], {"repeated": True}])
def test_only_a_json_true_marks_a_part_repeated(flag: object) -> None:
    assert parse_part(part([A], repeated=flag)).repeated is False


def test_the_plant_takes_a_100000_point_announcement_parsing_each_part_once_and_holds_its_bits(
        long_target: tuple[np.ndarray, list[bytes], list[str]], monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    pts, payloads, _details = long_target
    plant = PlantCore(PlantSettings(segments=3, dt=0.01, duration=0.05), log=logging.getLogger("test.plant"))
    plant.start(0.0)
    calls = parses(monkeypatch)
    with caplog.at_level(logging.INFO, logger="test.plant"):
        for payload in payloads:
            assert plant.on_message(K.event(), payload, 0.0) == []
    assert len(calls) == len(payloads) and plant.rejects.total == 0
    assert plant.goal.waypoints is plant.goal.announced.points  # the plant's goal is the list put together
    assert np.array(plant.goal.waypoints).tobytes() == pts.tobytes() and plant.goal.gamma == 0.01
    assert plant.goal.final == pts[-1].tolist()
    goal_lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("goal:")]
    assert len(goal_lines) == 1 and goal_lines[0].startswith(f"goal: {D.MAX_WAYPOINTS} waypoint(s)")


# ----------------------------------------------------------------------------- found by a mutation campaign


@pytest.mark.parametrize("c", [D.MAX_COORD, -D.MAX_COORD, int(D.MAX_COORD)], ids=["float", "negative", "int"])
def test_a_coordinate_of_exactly_max_coord_is_within_it(c: float) -> None:
    """docs/design.md: coordinates within MAX_COORD are taken; the bound itself is within (floats take the
    fast path, an integer the checked one)."""
    assert parse_part(part([[c, 0.0, 0.0]])).points == [[float(c), 0.0, 0.0]]
    assert parse_part(part([[0.5, 0.5, 0.5], [0.0, c, 0.0]])).points[1] == [0.0, float(c), 0.0]


def test_a_part_without_a_gain_keeps_the_one_held() -> None:
    """As with gamma: a part that names no gain (or no number) leaves the gain the list was announced with."""
    acc = Announcements()
    acc.take(part([A], gain=0.764, gamma=0.5))
    acc.take(part([A, B]))
    assert acc.gain == 0.764 and acc.gamma == 0.5
    acc.take(part([C], gain="fast"))
    assert acc.gain == 0.764
    acc.take(part([C], gain=2.0))
    assert acc.gain == 2.0
