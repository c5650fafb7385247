"""Robot descriptions (plant/robot.py, docs/design.md "Robot description") and the watch over a run's shape.

* the shipped descriptions load and round-trip; unequal lengths drive the start shape (the tip is the sum of
  the arcs, computed here from the circle, in the simulation and on the plant);
* ``ShapeWatch`` keeps the extremes an independent computation finds (lengths as norms, bends as twice the
  chord's angle to the tangent, junction angles from the half-turn about the chord) and reports each limit
  broken once per excursion; its history keeps evenly spaced rows of what it saw;
* the plant publishes each excursion as a ``limit`` event, with the segment, value and bound the per-tick
  chords of the (bit-for-bit equal) simulation give;
* a bad description is bad input: exit 2, one line naming the field.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bus_config.wire import codec
from concord.cli.main import main
from concord.config import make_config
from concord.sim.loopback import LoopbackRun
from concord.sim.vectorised import simulate
from plant.robot import Robot, ShapeHistory, ShapeWatch, as_mapping, from_mapping
from plant.robot_file import load

Array = np.ndarray
EPS = np.finfo(float).eps
ROOT = Path(__file__).resolve().parents[3]
ROBOTS = sorted((ROOT / "robots").glob("*.toml"))
LIMITED = {"segments": 5, "length": 1.0, "length_limits": [0.5, 1.5]}


@pytest.mark.parametrize("path", ROBOTS, ids=[p.stem for p in ROBOTS])
def test_a_shipped_description_loads_and_round_trips(path: Path) -> None:
    robot = load(path)
    assert robot.name == path.stem and robot.segments >= 1
    assert from_mapping(as_mapping(robot)) == robot
    if robot.length_limits is not None:
        assert all(lo <= length <= hi for length, (lo, hi) in zip(robot.lengths, robot.length_limits, strict=True))


def test_a_descriptions_name_has_at_most_64_characters() -> None:
    """A name rides in the run's config event with every other setting: one of 64 characters is taken, one more
    refused on one line naming the field."""
    from plant.robot import MAX_NAME

    assert from_mapping({"name": "a" * MAX_NAME, "segments": 2}).name == "a" * MAX_NAME
    with pytest.raises(ValueError, match=r"name: at most 64 characters, got 65"):
        from_mapping({"name": "a" * (MAX_NAME + 1), "segments": 2})


def test_the_tapered_robot_is_fifteen_centimetres() -> None:
    robot = load(ROOT / "robots" / "tapered15.toml")
    assert robot.segments == 15 and sum(robot.lengths) == pytest.approx(15.0, abs=1e-9)
    assert list(robot.lengths) == sorted(robot.lengths, reverse=True)


def _tip_of_arcs(lengths: list[float], bend: float) -> Array:
    """The end of a chain of planar arcs, each bending by ``bend``, headings adding up: the circle's chord of
    arc i from heading theta_i is ``(L_i / a) [sin(theta_i + a) - sin theta_i, cos theta_i - cos(theta_i + a)]``."""
    tip, theta = np.zeros(3), 0.0
    for length in lengths:
        r = length / bend
        tip += [r * (math.sin(theta + bend) - math.sin(theta)), r * (math.cos(theta) - math.cos(theta + bend)), 0.0]
        theta += bend
    return tip


def test_unequal_lengths_drive_the_start_shape() -> None:
    """The tapered robot starts as its fifteen arcs of 0.3 rad laid end to end, in the simulation and on the
    plant of a distributed run (the loopback)."""
    cfg = make_config(None, {"robot": str(ROOT / "robots" / "tapered15.toml"), "duration": 0.01, "mode": "lockstep"})
    want = _tip_of_arcs(list(cfg.start_lengths()), cfg.init_bend)
    assert cfg.initial_length == pytest.approx(15.0, abs=1e-9)
    res = simulate(cfg, cfg.waypoints())
    np.testing.assert_allclose(res.tips[0], want, rtol=0, atol=64 * EPS * 15)
    plant = LoopbackRun(cfg, cfg.waypoints()).run()
    assert np.array_equal(np.array(plant["tips"][0]), res.tips[0])  # the plant's start is the simulation's
    equal = make_config(None, {"segments": 15, "duration": 0.01})
    assert np.abs(simulate(equal, equal.waypoints()).tips[0] - want).max() > 0.1  # equal arcs end elsewhere


# ---------------------------------------------------------------- the watch


def _independent_shape(p: Array, R: Array) -> tuple[Array, Array, Array]:
    """Lengths, |bends| and junction angles from their definitions: the bend is twice the chord's angle to the
    frame's x axis; arc i ends along the half-turn about its chord of its start tangent."""
    lengths = np.linalg.norm(p, axis=1)
    ex = np.array([1.0, 0.0, 0.0])
    bends = 2.0 * np.arctan2(np.linalg.norm(np.cross(ex, p), axis=1), p[:, 0])
    junctions = []
    for i in range(len(p) - 1):
        c = R[i] @ p[i] / lengths[i]
        end = (2.0 * np.outer(c, c) - np.eye(3)) @ R[i][:, 0]
        start = R[i + 1][:, 0]
        junctions.append(math.atan2(np.linalg.norm(np.cross(end, start)), end @ start))
    return lengths, bends, np.array(junctions)


def _random_rotations(rng: np.random.Generator, n: int) -> Array:
    out = []
    for _ in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r))
        out.append(q if np.linalg.det(q) > 0 else -q)
    return np.array(out)


def _observe(watch: ShapeWatch, p: Array, R: Array, tick: int, form: str) -> list:
    """The watch fed the state as arrays (the simulation) or as float rows (the plant's lockstep path)."""
    if form == "rows":
        return watch.observe_rows(p.tolist(), np.asarray(R).reshape(len(p), 9).tolist(), tick)
    return watch.observe(p, R, tick)


@pytest.mark.parametrize("form", ["arrays", "rows"])
def test_the_watch_keeps_the_extremes_of_an_independent_computation(form: str) -> None:
    rng = np.random.default_rng(11)
    n, ticks = 4, 30
    watch = ShapeWatch(Robot((1.0,) * n))
    seen = []
    for k in range(ticks):
        p, R = rng.normal(size=(n, 3)), _random_rotations(rng, n)
        assert _observe(watch, p, R, k, form) == []  # a robot without limits breaks none
        seen.append(_independent_shape(p, R))
    lengths = np.array([s[0] for s in seen])
    summary = watch.summary()
    np.testing.assert_allclose(np.array(summary["length_range"]), np.stack((lengths.min(0), lengths.max(0)), 1),
                               rtol=4 * EPS)
    assert summary["max_bend"] == pytest.approx(max(s[1].max() for s in seen), rel=64 * EPS)
    assert summary["max_junction_angle"] == pytest.approx(max(s[2].max() for s in seen), rel=1e-12)
    assert summary["limit_violations"] == 0 and summary["first_violation"] is None
    ticks_kept, bends, junctions = summary.history.arrays()
    assert ticks_kept.tolist() == list(range(ticks))
    np.testing.assert_allclose(np.abs(bends), [s[1] for s in seen], rtol=64 * EPS)
    np.testing.assert_allclose(junctions, [s[2] for s in seen], rtol=1e-12, atol=1e-14)
    assert dict(summary) == {**summary} and "history" not in summary  # the JSON summary holds no series


def _planar(length: float, bend: float) -> Array:
    return np.array([length * math.cos(bend / 2), length * math.sin(bend / 2), 0.0])


@pytest.mark.parametrize("form", ["arrays", "rows"])
def test_each_limit_is_reported_once_per_excursion(form: str) -> None:
    """Segment 2's chord goes above 1.5 cm twice and segment 1's bend beyond 2 rad once: three reports, each
    when it leaves, with the value and the bound, none while it stays out."""
    watch = ShapeWatch(Robot((1.0, 1.0), ((0.5, 1.5), (0.5, 1.5)), 2.0))
    R = np.broadcast_to(np.eye(3), (2, 3, 3))
    script = [(1.0, 0.3, 1.0), (1.0, 0.3, 1.6), (1.0, 2.5, 1.7), (1.0, 2.6, 1.2), (0.4, 0.3, 1.55), (1.0, 0.3, 1.0)]
    got = []
    for k, (len1, bend1, len2) in enumerate(script):
        p = np.stack((_planar(len1, bend1), _planar(len2, 0.2)))
        got += [(k, *b) for b in _observe(watch, p, R, k, form)]
    assert [g[:3] for g in got] == [(1, 2, "length_max"), (2, 1, "bend"), (4, 1, "length_min"),
                                    (4, 2, "length_max")]
    values = {(g[0], g[1]): (g[3], g[4]) for g in got}
    assert values[(1, 2)] == (pytest.approx(1.6, rel=4 * EPS), 1.5)
    assert values[(2, 1)] == (pytest.approx(2.5, rel=16 * EPS), 2.0)
    assert values[(4, 1)] == (pytest.approx(0.4, rel=4 * EPS), 0.5)
    summary = watch.summary()
    assert summary["limit_violations"] == 4
    assert summary["first_violation"] == {"tick": 1, "segment": 2, "limit": "length_max",
                                          "value": pytest.approx(1.6, rel=4 * EPS), "bound": 1.5}


def test_the_history_thins_to_evenly_spaced_rows() -> None:
    """A cap of 8 rows: from tick 8 on every other row goes and the stride doubles; whatever the length, the
    rows kept are the ticks that are multiples of the stride, and each holds what that tick gave."""
    history = ShapeHistory(3, cap=8)
    for k in range(100):
        history.add(k, np.array([k, -k, 2.0 * k]), np.array([0.5 * k, 0.25 * k]))
        ticks, bends, junctions = history.arrays()
        assert 1 <= len(ticks) < 8 and np.all(ticks % history.stride == 0)
        assert np.all(np.diff(ticks) == history.stride)
        np.testing.assert_array_equal(bends[:, 0], ticks)
        np.testing.assert_array_equal(junctions[:, 1], 0.25 * ticks)
    assert history.stride == 16 and len(ticks) >= 4


# ---------------------------------------------------------------- limit events on the plant


def test_the_plant_publishes_each_excursion_as_a_limit_event() -> None:
    """Regulation at K = 0.764 with chords limited to [0.5, 1.5] cm stretches segment 5 beyond 1.5 cm (the gain
    bound is about 0.52, test_gains.py): the plant on the loopback says so once, at the tick, with the length
    and the bound that the simulation's per-tick chords give."""
    cfg = make_config(None, {"robot": LIMITED, "duration": 3.0, "mode": "lockstep"})
    run = LoopbackRun(cfg, cfg.waypoints())
    events: list = []

    def tap(_t: float, _sender: str, key: str, payload: bytes) -> None:
        if key == run.keys.event() and (ev := codec.decode("event", payload)).kind == "limit":
            events.append(ev)

    run.bus.taps.append(tap)
    result = run.run()
    lengths = np.linalg.norm(simulate(cfg, cfg.waypoints()).p_global, axis=2)  # (T+1, N)
    lo, hi = 0.5, 1.5
    want = []
    for i in range(cfg.segments):
        for what, out, bound in (("length_min", lengths[:, i] < lo, lo), ("length_max", lengths[:, i] > hi, hi)):
            starts = np.flatnonzero(out & ~np.concatenate(([False], out[:-1])))
            want += [(int(k), i + 1, what, float(lengths[k, i]), bound) for k in starts]
    assert want, "the run must break a limit"
    got = [(ev.tick, ev.segment, *_detail(ev)) for ev in events]
    assert [(*g[:3], g[4]) for g in got] == [(*w[:3], w[4]) for w in sorted(want)]
    for g, w in zip(got, sorted(want), strict=True):
        assert g[3] == pytest.approx(w[3], rel=8 * EPS)
    assert result["limit_violations"] == len(want) and result["first_violation"]["tick"] == min(w[0] for w in want)


def _detail(ev: object) -> tuple[str, float, float]:
    import json

    d = json.loads(ev.detail)  # type: ignore[attr-defined]
    return d["limit"], d["value"], d["bound"]


# ---------------------------------------------------------------- bad input


BAD = [
    ("segments = 5\nlength_limits = [1.5, 0.5]\n", ["length_limits[0]", "L_min < L_max"]),
    ("segments = 5\nlength_limits = [1.0, 1.0]\n", ["length_limits[0]", "L_min < L_max"]),
    ("segments = 5\nbend_limit = 0\n", ["bend_limit", "(0, 2 pi)"]),
    ("segments = 5\nbend_limit = -0.5\n", ["bend_limit", "(0, 2 pi)"]),
    # --segments 5 against the file: the flag disagrees, and the description sets N (not the file's fault)
    ("segments = 4\nlength = 1.0\n", ["--segments 5 disagrees with the description's segments = 4",
                                       "the description sets N"]),
    ("lengths = [1.0, 1.0, 1.0]\n", ["--segments 5 disagrees with the description's 3 lengths",
                                     "the description sets N"]),
    ("segments = 5\nstiffness = 3.0\n", ["unknown key 'stiffness'"]),
    ("segments = 5\nlength_limits = [0.5, 0.9]\n", ["length_limits[0]", "start length 1 lies outside"]),
    # found by a walk: both of length and lengths was lengths alone; a count beyond the limit did not name the
    # file; a string showed as the number it spells
    ("length = 2\nlengths = [1, 1, 1, 1, 1]\n", ["give one of length and lengths, not both"]),
    ("segments = 300000\n", ["segments: must be between 1 and 100000, got 300000"]),
    ("segments = 5\nbend_limit = \"3\"\n", ["bend_limit: expected a finite number, got '3'"]),
    ("lengths = [1, \"1\", 1, 1, 1]\n", ["lengths[1]: expected a finite number, got '1'"]),
    ("segments = 5\nlengths = [1, 1, 1, 1]\n", ["lengths: 4 lengths for the description's segments = 5"]),
    # found by the fourth walk: a start length beyond --segment-length's bound ran, to inf, NaN or a traceback
    ("segments = 5\nlength = 1e300\n", ["length: must be <= 10000, got 1e+300"]),
    ("lengths = [1, 1, 20000, 1, 1]\n", ["lengths[2]: must be <= 10000, got 20000"]),
    ("lengths = [1, 1, 0, 1, 1]\n", ["lengths[2]: must be a finite number > 0, got 0"]),
    ("segments = 5\nlength_limits = [0.5, 1e300]\n", ["length_limits[0]", "L_max <= 10000"]),
    # found by the fifth walk: a typo got no hint, where a scenario's does
    ("lenght = 2\n", ["unknown key 'lenght' (did you mean 'length' or 'lengths'?"]),
]


@pytest.mark.parametrize(("text", "words"), BAD)
def test_a_bad_description_is_one_line_naming_the_field(text: str, words: list[str], tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    robot = tmp_path / "bad.toml"
    robot.write_text(text)
    assert main(["sim", "--segments", "5", "--robot-file", str(robot), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"concord: error: robot {robot}: "), err
    assert all(w in err[0] for w in words), err


def test_a_bad_robot_table_in_a_scenario_names_the_field(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text("segments = 5\nduration = 0.1\n[robot]\nsegments = 5\nbend_limit = 7.0\n")
    assert main(["sim", str(scenario)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"concord: error: scenario {scenario}: robot.bend_limit: must lie in (0, 2 pi) rad, got 7"], err


def test_a_scenarios_count_against_a_description_names_the_scenario(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture) -> None:
    """The scenario's segments, not the description, is what disagrees (the description sets N); without a
    count the description's four segments run."""
    (tmp_path / "r.toml").write_text("lengths = [1, 1, 1, 1]\n")
    scenario = tmp_path / "s.toml"
    scenario.write_text('segments = 5\nrobot = "r.toml"\nduration = 0.05\n')
    assert main(["sim", str(scenario)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the scenario's segments = 5 disagrees with the description's 4 lengths" in err[0], err
    assert "the description sets N" in err[0], err
    assert from_mapping({"lengths": [1.0] * 4}).segments == 4


def test_a_run_count_beyond_the_limit_is_refused_before_a_robot_is_built() -> None:
    """``length`` with the run's count: a count of a billion is one line, not a list of a billion lengths."""
    with pytest.raises(ValueError, match="--segments 1000000000: must be between 1 and 100000"):
        from_mapping({"length": 1.0}, 10**9, "robot r.toml:", "--segments 1000000000")
    assert from_mapping({"length": 2.0}, 3).lengths == (2.0, 2.0, 2.0)


# ---------------------------------------------------------------- found by a mutation campaign (plant/robot.py)


PAIR = [0.5, 1.5]
BAD_TABLES = [
    ({"segments": 5, "length_limits": [-0.5, 1.5]}, "length_limits[0]: needs 0 <= L_min < L_max"),
    ({"segments": 2, "length_limits": [0.5, 1.5, 2.0]}, "length_limits: expected [L_min, L_max] or one such pair"),
    ({"segments": 2, "length_limits": [PAIR, [0.5, 1.5, 2.0]]}, "length_limits: expected [L_min, L_max] or one such"),
    ({"segments": 3, "length_limits": [PAIR, PAIR]}, "length_limits: expected [L_min, L_max] or one such pair per"),
    ({"segments": 3, "length_limits": [PAIR] * 4}, "length_limits: expected [L_min, L_max] or one such pair per"),
    ({"lengths": [1.0, 1.0, 1.0], "length_limits": [PAIR, PAIR, [1.5, 0.5]]}, "length_limits[2]: needs 0 <= L_min"),
    ({"lengths": [1.0, 1.0, 2.0], "length_limits": [PAIR, PAIR, PAIR]}, "length_limits[2]: the start length 2 lies"),
    ({"segments": 5, "bend_limit": 2 * math.pi}, "bend_limit: must lie in (0, 2 pi) rad, got 6.28319"),
    ({"segments": 5, "length": True}, "length: expected a finite number, got True"),
    ({"segments": 5, "bend_limit": True}, "bend_limit: expected a finite number, got True"),
    ({"segments": 5, "length_limits": [False, 1.5]}, "length_limits: expected a finite number, got False"),
    ({"segments": 5, "base": "floating"}, "base: must be clamped or free, got 'floating'"),
    ({"segments": 5, "name": 3}, "name: expected a string"),
    ({"lengths": []}, "lengths: expected a list of numbers"),
    ({"segments": 2, "length_limits": [10**400, 1.5]}, "length_limits: expected a finite number, got 1000"),
]


@pytest.mark.parametrize(("data", "words"), BAD_TABLES, ids=[w.split(":")[0] + f"-{k}" for k, (_d, w) in
                                                              enumerate(BAD_TABLES)])
def test_a_bad_table_is_one_line_naming_the_field_and_index(data: dict, words: str) -> None:
    """docs/design.md, "Robot description": ``0 <= L_min < L_max``, one pair or one per segment, each start
    length inside its own pair, ``bend_limit`` in the open ``(0, 2 pi)``, ``base`` clamped or free, a string
    ``name``, at least one length; a bool is no number (TOML's ``true`` is not 1), nor an integer too large for
    a float (a JSON description's)."""
    with pytest.raises(ValueError) as info:
        from_mapping(data, None, "robot r.toml:")
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"robot r.toml: {words}"), message


def test_the_limits_just_inside_the_documented_bounds_are_taken() -> None:
    """The other side of the bounds above: L_min = 0, start lengths on their limits (inside is closed), the
    largest bend below 2 pi, a free base, and exactly MAX_SEGMENTS lengths (one more is refused); a per-segment
    pair list is kept in segment order."""
    from bus_config.defaults import MAX_SEGMENTS

    below = math.nextafter(2 * math.pi, 0.0)
    robot = from_mapping({"lengths": [1.5, 1.0], "length_limits": [[0.0, 1.5], [1.0, 3.0]], "bend_limit": below,
                          "base": "free", "name": "r"})
    assert robot == Robot((1.5, 1.0), ((0.0, 1.5), (1.0, 3.0)), below, False, "r")
    assert from_mapping({"lengths": [1.0] * MAX_SEGMENTS}).segments == MAX_SEGMENTS
    with pytest.raises(ValueError, match=f"lengths: {MAX_SEGMENTS + 1} lengths, more than {MAX_SEGMENTS} segments"):
        from_mapping({"lengths": [1.0] * (MAX_SEGMENTS + 1)})
