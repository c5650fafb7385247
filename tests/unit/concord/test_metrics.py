"""The path metric of every summary (``concord.analysis.metrics``) against geometry worked out by hand.

* ``point_to_polyline``: a point whose perpendicular foot falls on a segment is at its perpendicular distance;
  one beyond a segment's end (or before its start) is at its distance to that end point; the nearest of several
  segments counts; a repeated waypoint (a zero-length segment) is a point, with no 0/0; in 3D as in the plane.
* ``path_rmse`` (docs/design.md, "Trajectory tracking"): the RMS distance of every tip sample to the waypoint
  polyline from the first waypoint's arrival to the last's, both ends counted; a run that misses a waypoint is
  counted to its end; a single target (regulation) from its arrival to the end.  A tip held a constant ``c`` off a
  straight path gives exactly ``c``; a regulation under the Euler discrete law ``E_k = E_a (1 - K dt)^(k - a)``
  gives the geometric sum ``|E_a| sqrt((1 - r^(2n)) / (n (1 - r^2)))`` over its ``n`` samples.
* ``build_summary``: the same RMSE, in cm and as a percentage of the initial length.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from concord.analysis.metrics import build_summary, path_rmse, point_to_polyline, replay_switching
from plant.kinematics import initial_state

EPS = np.finfo(float).eps


def _pts(*rows: tuple[float, ...]) -> np.ndarray:
    return np.array([list(r) + [0.0] * (3 - len(r)) for r in rows], dtype=float)


# ---------------------------------------------------------------- point_to_polyline


def test_a_point_beside_a_segment_is_at_its_perpendicular_distance() -> None:
    seg = _pts((0, 0), (2, 0))
    d = point_to_polyline(_pts((0.5, 3), (1.5, -4), (2, 0.25), (0, 1), (1, 0)), seg)
    np.testing.assert_allclose(d, [3.0, 4.0, 0.25, 1.0, 0.0], rtol=0, atol=4 * EPS)


def test_a_point_beyond_an_end_is_at_its_distance_to_that_end() -> None:
    """3-4-5 triangles off both ends: the perpendicular distance to the line (4) would be wrong."""
    seg = _pts((0, 0), (2, 0))
    d = point_to_polyline(_pts((5, 4), (-3, -4), (2 + 3, -4), (-3, 4)), seg)
    np.testing.assert_allclose(d, [5.0, 5.0, 5.0, 5.0], rtol=0, atol=8 * EPS)


def test_the_nearest_segment_counts() -> None:
    """An L: (0,0) -> (2,0) -> (2,2).  (1, 0.5) is 0.5 from the first leg and 1 from the second; (1.5, 1) is 1 and
    0.5; (3, 3) is beyond the L's end (2, 2), sqrt(2); (3, -1) is beyond the corner of both legs, sqrt(2); (1, -1)
    is 1 below the first leg; (2, 1) lies on the second."""
    ell = _pts((0, 0), (2, 0), (2, 2))
    d = point_to_polyline(_pts((1, 0.5), (1.5, 1), (3, 3), (3, -1), (1, -1), (2, 1)), ell)
    np.testing.assert_allclose(d, [0.5, 0.5, math.sqrt(2), math.sqrt(2), 1.0, 0.0], rtol=0, atol=8 * EPS)


def test_a_repeated_waypoint_is_a_point_and_divides_nothing_by_zero() -> None:
    """A zero-length segment has no direction: its distance is to the point, finite, with no floating-point
    warning (every error is raised here); a polyline of one repeated point is that point."""
    q = _pts((3, 4), (0, 0), (-1, 0), (1, 0.5))
    with np.errstate(all="raise"):
        alone = point_to_polyline(q, _pts((0, 0), (0, 0)))
        single = point_to_polyline(q, _pts((0, 0)))
        doubled = point_to_polyline(q, _pts((0, 0), (0, 0), (2, 0), (2, 0)))
    np.testing.assert_allclose(alone, [5.0, 0.0, 1.0, math.sqrt(1.25)], rtol=0, atol=4 * EPS)
    np.testing.assert_array_equal(single, alone)
    np.testing.assert_allclose(doubled, [math.sqrt(1 + 16), 0.0, 1.0, 0.5], rtol=0, atol=4 * EPS)
    assert np.all(np.isfinite(alone)) and np.all(np.isfinite(doubled))


def test_points_in_3d() -> None:
    """A segment along z from (1, 1, 0) to (1, 1, 2): beside it at (1 + 3, 1 + 4, 1) it is 5 off; above its end
    at (1, 1, 2 + 2) it is 2; beyond the end at (1 + 2, 1 + 2, 2 + 1) it is 3 (2^2 + 2^2 + 1^2 = 9)."""
    seg = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 2.0]])
    q = np.array([[4.0, 5.0, 1.0], [1.0, 1.0, 4.0], [3.0, 3.0, 3.0], [1.0, 1.0, -0.5]])
    np.testing.assert_allclose(point_to_polyline(q, seg), [5.0, 2.0, 3.0, 0.5], rtol=0, atol=8 * EPS)


def test_many_points_are_each_measured() -> None:
    """More points than one block of the bounded-memory loop: every one measured, none left at its initial value.
    Points at a distance ``c_k`` off the segment (0,0,0)-(1,0,0), around it in y and z."""
    n = 10_007
    x = np.linspace(0.0, 1.0, n)
    c = 0.1 + 0.9 * np.arange(n) / n
    phi = np.arange(n) * 0.7
    q = np.column_stack([x, c * np.cos(phi), c * np.sin(phi)])
    np.testing.assert_allclose(point_to_polyline(q, _pts((0, 0), (1, 0))), c, rtol=4 * EPS, atol=0)


# ---------------------------------------------------------------- path_rmse and its window


def _offset_walk(c: float, *, before: float, after: float, per_leg: int = 4) -> tuple[np.ndarray, np.ndarray,
                                                                                        list[int]]:
    """Waypoints at x = 0..5 on the x axis; the tip far off (``before``) for 3 ticks, then walking along y = c
    through every waypoint's x (there it arrives: ``c`` is inside gamma), then off again (``after``) for 3 ticks."""
    wps = _pts(*[(float(j), 0.0) for j in range(6)])
    head = [(0.0, before)] * 3
    walk = [(j / per_leg, c) for j in range(5 * per_leg + 1)]
    tail = [(5.0, after)] * 3
    tips = _pts(*head, *walk, *tail)
    arrivals = [3 + j * per_leg for j in range(6)]
    return tips, wps, arrivals


def test_a_tip_a_constant_distance_off_a_straight_path_has_that_rmse() -> None:
    c = 0.004
    tips, wps, arrivals = _offset_walk(c, before=7.0, after=-3.0)
    assert replay_switching(tips, wps, gamma=0.01).arrivals == arrivals
    assert path_rmse(tips, wps, arrivals) == pytest.approx(c, rel=4 * EPS, abs=0)


def test_the_window_is_first_arrival_to_last_arrival_both_counted() -> None:
    """Distances 100 before the window and 50 after it (never counted); inside, 3 at the first arrival, 4 at the
    last and 0 between: sqrt((9 + 16) / 4) = 2.5.  Dropping either end, or counting one more sample, differs."""
    wps = _pts((0, 0), (1, 0), (2, 0))
    tips = _pts((0, 100), (0, 3), (0.5, 0), (1.5, 0), (2, 4), (2, 50), (2, 50))
    assert path_rmse(tips, wps, [1, 2, 4]) == pytest.approx(2.5, rel=4 * EPS, abs=0)
    # the same samples with the last waypoint never reached: counted to the end of the run
    expected = math.sqrt((9 + 16 + 2 * 2500) / 6)
    assert path_rmse(tips, wps, [1, 2]) == pytest.approx(expected, rel=4 * EPS, abs=0)


def test_no_arrival_no_rmse() -> None:
    wps = _pts((0, 0), (1, 0))
    assert path_rmse(_pts((0, 5), (0, 4)), wps, []) is None


def test_regulation_rmse_is_the_euler_laws_geometric_sum_from_arrival_to_the_end() -> None:
    """A single target, a tip error ``E_k = E_0 r^k`` (``r = 1 - K dt``, the Euler discrete law) along a 3D
    direction.  It arrives at the first k with ``|E_0| r^k < gamma``, ``a = ceil(log(gamma / |E_0|) / log r)``,
    and from there the RMSE over the ``n = T - a + 1`` samples to the end is
    ``sqrt(sum_{j<n} (|E_a| r^j)^2 / n) = |E_a| sqrt((1 - r^(2n)) / (n (1 - r^2)))``."""
    K, dt, gamma, e0, T = 0.764, 0.01, 0.01, 4.842, 2000
    r = 1.0 - K * dt
    target = np.array([-1.5, 3.5, 0.5])
    u = np.array([2.0, -1.0, 2.0]) / 3.0
    E = e0 * r ** np.arange(T + 1)
    tips = target + E[:, None] * u
    a = math.ceil(math.log(gamma / e0) / math.log(r))
    assert e0 * r ** (a - 1) >= gamma > e0 * r**a  # a is the first tick inside gamma
    hist = replay_switching(tips, target[None, :], gamma)
    assert hist.arrivals == [a]
    n = T - a + 1
    e_a = e0 * r**a
    expected = e_a * math.sqrt((1.0 - r ** (2 * n)) / (n * (1.0 - r * r)))
    # round-off: a few ulps of |target| in each distance, which an RMS does not amplify, and the sum's n ulps
    tol = 4 * EPS * float(np.abs(target).max()) + n * EPS * expected
    assert path_rmse(tips, target[None, :], hist.arrivals) == pytest.approx(expected, rel=0, abs=tol)


# ---------------------------------------------------------------- the summary's headline figure


def test_the_summary_reports_the_rmse_in_cm_and_as_a_percentage_of_the_initial_length() -> None:
    c, length, gamma = 0.004, 12.5, 0.01
    tips, wps, arrivals = _offset_walk(c, before=7.0, after=-3.0)
    p, R = initial_state(3, 1.0, 0.3)
    s = build_summary(segments=3, gain=0.25, dt=0.05, gamma=gamma, tips=tips, waypoints=wps, p_final=p, R_final=R,
                      initial_length=length, mcap=None)
    assert s["arrival_ticks"] == arrivals and s["waypoints_reached"] == s["waypoints"] == 6
    assert s["rmse"] == pytest.approx(c, rel=4 * EPS, abs=0)
    assert s["rmse_pct_length"] == pytest.approx(100.0 * c / length, rel=8 * EPS, abs=0)
    assert s["final_error"] == pytest.approx(3.0, rel=4 * EPS)  # held 3 off the last waypoint at the end


def test_the_summarys_figures_are_those_of_the_state_and_the_run_it_is_given() -> None:
    """The PCC start of three arcs ``(L, a0)`` (tangent-continuous), its last frame turned about z by t with its
    chord turned back (the same global chord): the summary's global chords are ``R_i p_i`` and sum to eq. 21's
    tip, one arc ``(3 L, 3 a0)``; the arcs are ``(L, a0)`` but the last, whose chord now lies at ``a0/2 - t`` in its
    frame, bend ``a0 - 2 t`` and length ``|p| (a/2) / sin(a/2)``; the largest junction angle is t, at the one
    junction opened.  Of the run: T ticks of dt, the error at tick 0, and converged only if the tip ends inside
    gamma of the last waypoint having reached every one (this one reached all, and left)."""
    L, a0, t, dt, gamma = 1.0, 0.3, 0.2, 0.05, 0.01
    p, R = initial_state(3, L, a0)
    turn = np.array([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])
    R[2] = R[2] @ turn
    p[2] = turn.T @ p[2]
    tips, wps, _ = _offset_walk(0.004, before=7.0, after=-3.0)
    tips[0] = [0.0, 9.0, 0.0]  # tick 0 alone farther off
    s = build_summary(segments=3, gain=0.25, dt=dt, gamma=gamma, tips=tips, waypoints=wps, p_final=p, R_final=R,
                      initial_length=3 * L, mcap=None)
    gp = np.array(s["final_p_global"])
    np.testing.assert_allclose(gp, [R[i] @ p[i] for i in range(3)], rtol=0, atol=8 * EPS)
    chord = 2.0 * math.sin(a0 / 2.0) / a0  # |p| of an arc (1, a0)
    whole = 3 * L * np.array([math.sin(3 * a0), 2.0 * math.sin(1.5 * a0) ** 2, 0.0]) / (3 * a0)  # eq. 1 of (3L, 3a0)
    np.testing.assert_allclose(gp.sum(axis=0), whole, rtol=0, atol=32 * EPS)
    bend = a0 - 2.0 * t
    np.testing.assert_allclose(s["final_bends"], [a0, a0, bend], rtol=0, atol=16 * EPS)
    np.testing.assert_allclose(s["final_arc_lengths"], [L, L, chord * L * (bend / 2) / math.sin(bend / 2)], rtol=0,
                               atol=16 * EPS)
    np.testing.assert_allclose(s["final_lengths"], [chord * L] * 3, rtol=0, atol=8 * EPS)
    assert s["final_junction_angle"] == pytest.approx(t, rel=0, abs=64 * EPS)
    assert s["ticks"] == len(tips) - 1 and s["sim_time"] == pytest.approx((len(tips) - 1) * dt, rel=4 * EPS)
    assert s["initial_error"] == pytest.approx(9.0, rel=4 * EPS)  # (0, 9) off the first waypoint (0, 0)
    assert s["waypoints_reached"] == 6 and s["final_error"] == pytest.approx(3.0, rel=4 * EPS)
    assert s["converged"] is False


# ---------------------------------------------------------------- found by a mutation campaign


def _summary(tips: np.ndarray, wps: np.ndarray, gamma: float, **extra: object) -> dict:
    p, R = initial_state(2, 1.0, 0.3)
    return build_summary(segments=2, gain=0.5, dt=0.1, gamma=gamma, tips=tips, waypoints=wps, p_final=p,
                         R_final=R, initial_length=2.0, mcap="run.mcap", extra=dict(extra) or None)


def test_a_run_that_ends_inside_gamma_without_reaching_every_waypoint_has_not_converged() -> None:
    """Two waypoints 0.005 apart, gamma 0.01: the tip enters the first one's ball at the last tick, the leader
    switches to the second (eq. 8), and the error to it, 0.003, is below gamma; but one waypoint of two was
    reached, so the run has not converged (converged: every waypoint reached and the final error below gamma)."""
    gamma = 0.01
    wps = _pts((0.0, 0.0), (0.005, 0.0))
    tips = _pts((0.0, 4.0), (0.0, 2.0), (0.002, 0.0))
    s = _summary(tips, wps, gamma)
    assert s["waypoints_reached"] == 1 and s["arrival_ticks"] == [2]
    assert s["final_error"] == pytest.approx(0.003, rel=8 * EPS) and s["final_error"] < gamma
    assert s["converged"] is False


def test_the_summary_ends_with_the_last_tip_the_last_waypoint_and_what_it_is_told() -> None:
    """``final_tip`` is the run's last sample and ``final_target`` the trajectory's last waypoint (not the first,
    not the active one); the file and any extra keys are passed through."""
    wps = _pts((0.0, 0.0), (1.0, 0.0), (2.0, 1.0))
    tips = _pts((0.0, 3.0), (0.5, 0.5), (0.7, 0.1))
    s = _summary(tips, wps, 0.01, integrator="rk4")
    assert s["final_tip"] == tips[-1].tolist() and s["final_target"] == wps[-1].tolist()
    assert s["mcap"] == "run.mcap" and s["integrator"] == "rk4"
    assert s["waypoints"] == 3 and s["waypoints_reached"] == 0 and s["rmse"] is None


def test_switch_errors_are_the_errors_right_after_each_switch_only() -> None:
    """The E_l of eq. 37: one per switch (none for the last waypoint, which is held), each the distance from the
    tip that switched to the next waypoint; the arrivals are every waypoint's, the last one's included."""
    wps = _pts((0.0, 0.0), (3.0, 0.0), (3.0, 4.0))
    tips = _pts((0.0, 1.0), (0.0, 0.001), (1.0, 0.0), (3.0, 0.002), (3.0, 2.0), (3.0, 3.999), (3.0, 4.0))
    hist = replay_switching(tips, wps, gamma=0.01)
    assert hist.arrivals == [1, 3, 5] and hist.active.tolist() == [0, 1, 1, 2, 2, 2, 2]
    assert hist.switch_errors == pytest.approx([math.hypot(3.0, 0.001), 4.0 - 0.002], rel=4 * EPS)


# ----------------------------------------------------------------------------- found by a mutation campaign


def test_a_run_that_ends_exactly_on_the_gamma_sphere_has_not_converged() -> None:
    """Converged: every waypoint reached and the final error below gamma, strictly (the leader's rule, eq. 7-9):
    a tip that entered the ball and ends on its sphere (3-4-5: the distance is exact) has not."""
    tips = _pts((0.0, 10.0), (0.0, 1.0), (3.0, 4.0))
    s = _summary(tips, _pts((0.0, 0.0)), 5.0)
    assert s["waypoints_reached"] == 1 and s["final_error"] == 5.0
    assert s["converged"] is False
    assert _summary(tips[:2], _pts((0.0, 0.0)), 5.0)["converged"] is True


def test_a_one_segment_summary_has_no_junction_and_a_junction_angle_of_zero() -> None:
    p, R = initial_state(1, 1.0, 0.3)
    tips = _pts((0.0, 2.0), (0.0, 1.0))
    s = build_summary(segments=1, gain=0.5, dt=0.1, gamma=0.01, tips=tips, waypoints=_pts((0.0, 1.0)), p_final=p,
                      R_final=R, initial_length=1.0, mcap=None)
    assert s["final_junction_angle"] == 0.0 and len(s["final_lengths"]) == 1


def test_the_final_error_is_to_the_final_target_and_a_run_cut_short_says_where_it_was_heading() -> None:
    """A trajectory the run ended before: ``final_error`` is the tip's distance to ``final_target``, the last
    waypoint, as the plant's result has it (it had been the error to the waypoint the leader was heading for), and
    ``heading_for`` names that waypoint (1-based), the tip's distance to it and the time of the last arrival."""
    wps = _pts((0.0, 0.0), (3.0, 0.0), (3.0, 4.0))
    tips = _pts((0.0, 1.0), (0.0, 0.001), (1.0, 0.0), (2.0, 0.0))  # reached the first at tick 1, heading for the second
    s = _summary(tips, wps, 0.01)
    assert s["final_target"] == [3.0, 4.0, 0.0] and s["final_error"] == math.hypot(1.0, 4.0)
    assert s["heading_for"] == {"waypoint": 2, "error": 1.0, "last_arrival_s": 1 * s["dt"]}
    assert s["converged"] is False and s["waypoints_reached"] == 1
    done = _summary(_pts(*tips[:2, :2], (3.0, 0.0), (3.0, 4.0)), wps, 0.01)
    assert done["heading_for"] is None and done["final_error"] == 0.0 and done["converged"] is True


def test_the_summary_of_a_run_cut_short_says_so_and_what_the_rest_would_take() -> None:
    """The human summary names the waypoint, and the whole trajectory's time at the pace of the waypoints reached
    (the last arrival's time over their number, times all of them)."""
    from concord.cli import main as cli

    wps = _pts((0.0, 0.0), (3.0, 0.0), (3.0, 4.0), (0.0, 4.0))
    tips = _pts((0.0, 1.0), (0.0, 0.001), (1.0, 0.0), (3.0, 0.001), (3.0, 2.0))
    s = _summary(tips, wps, 0.01)
    pace = 3 * s["dt"] / 2  # two reached, the second at tick 3
    assert cli._cut_short_line(s, s["heading_for"]) == (
        f"the run ended heading for waypoint 3 of 4, 2 cm from it; at the pace so far ({pace:.3g} s a waypoint) all 4 "
        f"take about {4 * pace:.3g} s: give a longer --duration")
