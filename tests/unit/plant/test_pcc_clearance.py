"""How near two arcs of a PCC robot that are not neighbours come (plant/pcc.py ``arc_clearance``; docs/design.md,
"PCC plant"): against closed forms (a straight chain, arcs on one circle, a chain folded back on itself, one that
crosses itself) and invariants (a turned base, a scaled robot, the pruning, the polylines' sagitta)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_config.defaults import CLEARANCE_POINTS
from plant import pcc
from plant.pcc_core import PccWatch
from plant.robot import Robot


def test_a_straight_chain_is_as_far_from_itself_as_its_shortest_inner_arc() -> None:
    """Straight arcs on one line: arcs i and i + 2 are the length of arc i + 1 apart, and any farther pair more."""
    L = np.array([1.0, 0.5, 2.0, 0.7, 1.2])
    assert pcc.arc_clearance(L, np.zeros(5)) == pytest.approx((0.5, 1, 3), abs=1e-12)
    L[1] = 3.0  # now arc 4 (0.7) is the shortest inner arc: arcs 3 and 5
    assert pcc.arc_clearance(L, np.zeros(5)) == pytest.approx((0.7, 3, 5), abs=1e-12)


def test_arcs_on_one_circle_are_the_chord_of_the_arc_between_apart() -> None:
    """Equal arcs of bend a on one circle of radius L / a, less than half of it in all: arcs i and i + 2 are
    nearest at their ends, the chord of arc i + 1 apart, ``2 (L / a) sin(a / 2)``."""
    L, a = 1.0, 0.5
    near, i, j = pcc.arc_clearance(np.full(4, L), np.full(4, a))
    assert near == pytest.approx(2 * (L / a) * math.sin(a / 2), abs=1e-12) and j - i == 2


def _folded(third_bend: float, third_length: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Arc 1 straight along x (1 cm), arc 2 a half turn of radius 0.25, arc 3 back along -x 0.5 above arc 1,
    bent ``third_bend`` (positive: toward arc 1)."""
    return np.array([1.0, math.pi * 0.25, third_length]), np.array([0.0, math.pi, third_bend])


def test_a_chain_folded_back_is_the_half_turns_diameter_from_itself() -> None:
    near, i, j = pcc.arc_clearance(*_folded(0.0))
    assert (i, j) == (1, 3) and near == pytest.approx(0.5, abs=1e-12)


def test_a_chain_that_crosses_itself_has_no_clearance() -> None:
    """Folded back, arc 3 bent on a circle of radius 0.5 about (1, 0): a quarter turn ends on arc 1 at (0.5, 0),
    and more crosses it (a fifth of a turn more, or the whole 2 rad)."""
    quarter = math.pi / 4  # the arc length of a quarter turn of radius 0.5
    assert pcc.arc_clearance(*_folded(math.pi / 2, quarter))[0] == pytest.approx(0.0, abs=1e-12)
    assert pcc.arc_clearance(*_folded(2.0, 1.0)) == (0.0, 1, 3)
    assert pcc.arc_clearance(*_folded(math.pi / 2 - 0.2, quarter - 0.1))[0] > 0.0  # short of it: clear


def test_neighbours_are_not_measured() -> None:
    """Two arcs meet at their junction: no pair to measure; three arcs have one, the first and the last."""
    assert pcc.arc_clearance(np.ones(2), np.full(2, 3.0)) == (math.inf, 0, 0)
    assert pcc.arc_clearance(np.ones(3), np.zeros(3))[1:] == (1, 3)


def _random_arms(count: int, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(rng.uniform(0.3, 2.0, n), rng.uniform(-4.4, 4.4, n)) for _ in range(count)]


def test_turning_the_base_or_scaling_the_robot_moves_the_clearance_as_it_moves_the_robot() -> None:
    """A rigid turn of the whole robot leaves every distance; scaling every length by c scales every distance."""
    for L, a in _random_arms(20, 7, seed=1):
        near, i, j = pcc.arc_clearance(L, a)
        turned = pcc.arc_clearance(L, a, base=1.234)
        assert turned[0] == pytest.approx(near, abs=1e-12) and turned[1:] == (i, j)
        assert pcc.arc_clearance(2.5 * L, a)[0] == pytest.approx(2.5 * near, abs=1e-12)


def test_below_measures_only_what_may_come_nearer_and_gives_the_same_answer() -> None:
    """``below`` passes over pairs that cannot come nearer than it: the answer is the unpruned one when that is
    nearer, and none when it is not."""
    for L, a in _random_arms(30, 9, seed=2):
        full = pcc.arc_clearance(L, a)
        assert pcc.arc_clearance(L, a, below=full[0] + 1e-9) == full
        assert pcc.arc_clearance(L, a, below=full[0]) == (math.inf, 0, 0)


def test_the_polylines_distance_is_the_arcs_within_their_sagittas() -> None:
    """The coarse polylines' distance against polylines forty times finer (whose own sagitta is 1600 times
    smaller): apart by no more than the two arcs' sagittas of the coarse ones."""
    for L, a in _random_arms(30, 6, seed=3):
        near = pcc.arc_clearance(L, a)[0]
        fine = pcc.arc_clearance(L, a, points=(CLEARANCE_POINTS - 1) * 40 + 1)
        sag = pcc.polyline_sagitta(L, a)
        worst = sag.max() * 2 * (1 + 1 / 1600)
        assert abs(near - fine[0]) <= worst + 1e-12


def test_every_arc_lies_in_its_disc() -> None:
    """The discs the pruning trusts hold their arcs, bent less or more than half a turn."""
    for L, a in _random_arms(30, 8, seed=4):
        centres, radii = pcc.arc_discs(L, a)
        pts = pcc.arc_polylines(L, a, points=401)
        far = np.sqrt(((pts - centres[:, None, :]) ** 2).sum(axis=-1)).max(axis=1)
        assert np.all(far <= radii + 1e-12)


def test_the_polylines_run_along_the_arcs_from_base_to_end() -> None:
    """Each polyline starts at its arc's base and ends at the next one's, every point on the arc's circle."""
    L, a = np.array([1.0, 1.5, 0.8]), np.array([0.7, -2.0, 3.5])
    pts = pcc.arc_polylines(L, a)
    bases = pcc.arc_bases(L, a)
    np.testing.assert_allclose(pts[:, 0], bases, atol=1e-15)
    np.testing.assert_allclose(pts[:-1, -1], bases[1:], atol=1e-14)
    np.testing.assert_allclose(pts[-1, -1], pcc.tip(L, a)[:2], atol=1e-14)
    centres, radii = pcc.arc_discs(L, a)
    wide = np.abs(a) > math.pi  # arc 3's disc is its own circle
    assert wide.tolist() == [False, False, True]
    r = np.sqrt(((pts[2] - centres[2]) ** 2).sum(axis=-1))
    np.testing.assert_allclose(r, L[2] / a[2], atol=1e-14)
    assert radii[2] == pytest.approx(L[2] / a[2], abs=1e-15)


def test_the_watch_keeps_the_runs_nearest_pair_and_where_it_was_first_reached() -> None:
    """Over a random walk of the arcs, the watch (which measures only what may come nearer) keeps the least of
    every tick's unpruned clearance, and the tick it was first reached."""
    rng = np.random.default_rng(5)
    watch = PccWatch(Robot((1.0,) * 6))
    L, a = np.ones(6), np.full(6, 0.5)
    every = []
    for tick in range(60):
        arm = pcc.Arm(L, a)
        watch.observe(arm, arm.chords(), arm.frame_angles(), tick)
        every.append(pcc.arc_clearance(L, a))
        L = np.clip(L + rng.normal(0, 0.05, 6), 0.3, 2.0)
        a = a + rng.normal(0, 0.15, 6)
    best = min(range(60), key=lambda k: (every[k][0], k))
    summary = watch.summary()
    assert summary["min_clearance"] == every[best][0]
    at = summary["clearance_at"]
    assert {"tick": at["tick"], "arcs": at["arcs"]} == {"tick": best, "arcs": list(every[best][1:])}
    assert at["within"] > 0  # the pair's two sagittas (bent arcs)


def test_a_watch_of_two_arcs_says_nothing_of_clearance() -> None:
    watch = PccWatch(Robot((1.0, 1.0)))
    arm = pcc.Arm(np.ones(2), np.full(2, 3.0))
    watch.observe(arm, arm.chords(), arm.frame_angles(), 0)
    assert watch.summary()["min_clearance"] is None and watch.summary()["clearance_at"] is None


def _every_pair(L: np.ndarray, a: np.ndarray) -> tuple[float, int, int]:
    """The reference: every pair of arcs that are not neighbours measured piece by piece, the first nearest kept."""
    lines = pcc.arc_polylines(L, a)
    best = (math.inf, 0, 0)
    for i in range(len(L)):
        for j in range(i + 2, len(L)):
            d = float(pcc.polyline_distance(lines[i], lines[j]))
            if d < best[0]:
                best = (d, i + 1, j + 1)
    return best


def test_the_answer_is_that_of_measuring_every_pair_on_hard_robots() -> None:
    """Bends past a whole turn, arcs held at L = 0, straight arcs, equal arcs (ties): the pruned answer, value and
    pair, is the every-pair one."""
    rng = np.random.default_rng(6)
    robots = [(np.ones(6), np.zeros(6)), (np.ones(7), np.full(7, 0.9)), (np.array([1.0, 0.0, 1.0, 0.0, 1.0]),
                                                                         np.array([0.0, math.pi, 0.0, 1.0, 2.0]))]
    for _ in range(40):
        n = int(rng.integers(3, 10))
        L = rng.uniform(0.0, 2.0, n) * (rng.uniform(size=n) > 0.15)  # some arcs at L = 0
        a = rng.uniform(-9.0, 9.0, n) * (rng.uniform(size=n) > 0.15)  # some straight, some past 2 pi
        robots.append((L, a))
    for L, a in robots:
        assert pcc.arc_clearance(L, a) == _every_pair(L, a), (L.tolist(), a.tolist())


def test_nothing_is_nearer_than_nothing_and_one_robot_is_measured_at_a_time() -> None:
    assert pcc.arc_clearance(np.ones(5), np.full(5, 1.5), below=0.0) == (math.inf, 0, 0)
    with pytest.raises(ValueError, match="one robot"):
        pcc.arc_clearance(np.ones((2, 4)), np.zeros((2, 4)))


def test_pairs_measured_a_few_at_a_time_give_the_same_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    """``CLEARANCE_CHUNK`` pairs at a time: one, three or all at once, the same answer as measuring every pair."""
    rng = np.random.default_rng(7)
    robots = [(rng.uniform(0.2, 2.0, 9), rng.uniform(-6.0, 6.0, 9)) for _ in range(15)]
    for chunk in (1, 3):
        monkeypatch.setattr(pcc, "CLEARANCE_CHUNK", chunk)
        for L, a in robots:
            assert pcc.arc_clearance(L, a) == _every_pair(L, a)
