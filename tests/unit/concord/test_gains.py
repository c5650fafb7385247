"""Gain bounds (concord/analysis/gains.py, ``concord gains``, ``--gain auto``) against the simulation.

The closed form of the global chords, ``d(Gp)/dt = -(L (x) I) Gp - e_N K E`` solved through the path
Laplacian's modes, is checked against an RK4 run (its error falls as dt^4) and numpy's eigen-decomposition;
the bound it gives is tight from both sides in ``concord sim``: at 0.98 of it no chord leaves its limits, at
1.05 of it the binding one does (a regulation and a tracking run of five segments whose chords may stretch
from 0.5 to 1.5 cm).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from concord.analysis.gains import chords, laplacian_modes
from concord.cli.main import main
from concord.config import load_scenario, make_config
from concord.sim.vectorised import simulate

Array = np.ndarray
EPS = np.finfo(float).eps
ROOT = Path(__file__).resolve().parents[3]
REGULATION = ROOT / "scenarios" / "paper_regulation_k0.764.toml"
LENGTHS_ONLY = "# five segments of 1 cm whose chords stretch from 0.5 to 1.5 cm\nsegments = 5\nlength = 1.0\n" \
               "length_limits = [0.5, 1.5]\n"
WAYPOINTS = "x,y,z\n-1.5,3.5,0\n-2.5,2.5,0.5\n-1.5,2.5,1.0\n"  # a 3-D path inside the robot's reach


def _path_laplacian(n: int) -> Array:
    """Degree minus adjacency of the path 1 - 2 - ... - n."""
    adjacency = np.eye(n, k=1) + np.eye(n, k=-1)
    return np.diag(adjacency.sum(axis=1)) - adjacency


@pytest.mark.parametrize("n", [1, 2, 5, 15])
def test_the_laplacian_modes_diagonalise_the_path_laplacian(n: int) -> None:
    lam, v = laplacian_modes(n)
    np.testing.assert_allclose(v.T @ v, np.eye(n), rtol=0, atol=16 * n * EPS)
    np.testing.assert_allclose(v @ np.diag(lam) @ v.T, _path_laplacian(n), rtol=0, atol=16 * n * EPS)
    np.testing.assert_allclose(lam, np.linalg.eigvalsh(_path_laplacian(n)), rtol=0, atol=16 * n * EPS)


def test_the_closed_form_is_an_rk4_runs_chords_to_fourth_order() -> None:
    """The global chords of ``concord sim`` (RK4, a 3-D target) against :func:`chords` at every tick: the
    deviation is RK4's, falling by 2^4 when dt halves (an observed order within 1/2 of 4)."""
    devs = []
    for dt in (0.1, 0.05):
        cfg = make_config(None, {"integrator": "rk4", "dt": dt, "duration": 10.0, "target": [-1.5, 3.0, 1.0],
                                 "shape": "continuous"})
        res = simulate(cfg, cfg.waypoints())
        t = np.arange(cfg.ticks + 1) * dt
        closed = chords(res.p_global[0], res.tips[0] - np.array(cfg.target), cfg.gain, t)
        assert closed.shape == res.p_global.shape
        devs.append(float(np.abs(res.p_global - closed).max()))
    assert abs(math.log2(devs[0] / devs[1]) - 4.0) < 0.5, devs
    assert devs[1] < 1e-5


def test_the_closed_form_is_continuous_where_the_gain_meets_a_mode() -> None:
    """``phi(lambda, K, t)`` takes its limit ``t e^{-K t}`` at K = lambda_m: no jump there."""
    lam = laplacian_modes(5)[0]
    gp0 = np.random.default_rng(7).normal(size=(5, 3))
    e0, t = np.array([0.3, -0.2, 0.5]), np.linspace(0.0, 20.0, 201)
    at = chords(gp0, e0, float(lam[2]), t)
    beside = chords(gp0, e0, float(lam[2]) * (1 + 1e-7), t)
    assert np.abs(at - beside).max() < 1e-5 * np.abs(at).max()


def _gains(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, dict]:
    capsys.readouterr()
    code = main(["gains", *argv, "--json"])
    out = capsys.readouterr().out.strip().splitlines()
    return code, json.loads(out[-1])


def _length_events(data: dict | None, over: dict, base: Path | None) -> list[tuple]:
    cfg = make_config(data, over, base)
    res = simulate(cfg, cfg.waypoints(base), record_chords=False, watch=True)
    return [e for e in res.limit_events if e[2].startswith("length")]


@pytest.mark.parametrize("case", ["regulation", "tracking"])
def test_the_gain_bound_is_tight_from_both_sides(case: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``concord gains``: at 0.98 of its bound the simulation (Euler, dt 0.01) keeps every chord inside
    [0.5, 1.5] cm; at 1.05 of it the binding segment breaks the binding limit."""
    robot = tmp_path / "lengths.toml"
    robot.write_text(LENGTHS_ONLY)
    if case == "regulation":
        data, base = load_scenario(REGULATION)
        argv, over = [str(REGULATION), "--duration", "10"], {"duration": 10.0}
    else:
        (tmp_path / "path.csv").write_text(WAYPOINTS)
        data, base = None, None
        over = {"trajectory": str(tmp_path / "path.csv"), "target": None, "duration": 10.0}
        argv = ["--trajectory", str(tmp_path / "path.csv"), "--duration", "10"]
    code, bound = _gains([*argv, "--robot-file", str(robot)], capsys)
    assert code == 0 and bound["gain_bound"] is not None
    assert bound["auto_gain"] == pytest.approx(0.95 * bound["gain_bound"], rel=4 * EPS)
    assert bound["length_limits"] == [[0.5, 1.5]] * 5
    over = {**over, "robot": str(robot), "shape": "free"}
    assert _length_events(data, {**over, "gain": 0.98 * bound["gain_bound"]}, base) == []
    broken = _length_events(data, {**over, "gain": 1.05 * bound["gain_bound"]}, base)
    binding = bound["binding"]
    assert (broken[0][1], broken[0][2]) == (binding["segment"], f"length_{binding['limit']}"), broken
    if case == "tracking":
        assert len(bound["dwells"]) == 3 and all(d > 0 for d in bound["dwells"])


def test_gain_auto_takes_095_of_the_bound(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    robot = tmp_path / "lengths.toml"
    robot.write_text(LENGTHS_ONLY)
    _code, bound = _gains([str(REGULATION), "--duration", "10", "--robot-file", str(robot)], capsys)
    assert main(["sim", str(REGULATION), "--duration", "10", "--robot-file", str(robot), "--gain", "auto",
                 "--json"]) in (0, 1)
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["gain"] == pytest.approx(0.95 * bound["gain_bound"], rel=4 * EPS)
    assert summary["limit_violations"] == 0


def test_no_gain_keeps_the_chords_in_when_consensus_lies_outside(tmp_path: Path, capsys) -> None:
    """A target nearer than N L_min: every chord ends at |p_d| / N < L_min whatever the gain (eq. 33)."""
    robot = tmp_path / "lengths.toml"
    robot.write_text(LENGTHS_ONLY)
    code, bound = _gains(["--target", "1.0", "1.0", "--robot-file", str(robot)], capsys)
    assert code == 1 and bound["gain_bound"] is None
    assert bound["binding"]["where"] == "at consensus (|p_d|/N)"
    assert bound["binding"]["length"] == pytest.approx(math.sqrt(2.0) / 5, rel=4 * EPS)


@pytest.mark.parametrize(("argv", "asker"), [(["sim", "--gain", "auto", "--duration", "1"], "gain"),
                                             (["gains", "--duration", "1"], "concord gains")])
def test_a_gain_bound_without_length_limits_is_refused(argv: list[str], asker: str,
                                                       capsys: pytest.CaptureFixture) -> None:
    """One line, naming what asked for the bound: ``--gain auto``'s field, or the command (no gain was given)."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"concord: error: {asker}:") and "length limits" in err[0], err


# ----------------------------------------------------------------------------- found by a mutation campaign

STRAIGHT = np.tile([0.0, 1.0, 0.0], (5, 1))  # five straight 1-cm chords along y
LIMITS = (np.full(5, 0.5), np.full(5, 1.5))


@pytest.mark.parametrize("target", [[-1.5, 3.0, 0.0], [-3.0, 2.0, 0.0], [2.5, -2.5, 0.0]])
def test_the_bound_is_the_largest_gain_that_keeps_the_chords_in(target: list[float]) -> None:
    """At the bound itself the closed form breaks no limit; one bisection tolerance above it (2 rel_tol) the
    binding segment breaks the binding limit: the bound is the largest safe gain, not the first unsafe one."""
    from concord.analysis.gains import envelope, gain_bound, violation

    wps, rel_tol = np.array([target]), 1e-4
    bound = gain_bound(STRAIGHT, wps, 0.01, LIMITS, k_max=100.0, duration=10.0, rel_tol=rel_tol)
    assert bound.gain is not None and bound.binding["segment"] is not None
    assert violation(envelope(STRAIGHT, wps, bound.gain, 0.01, 10.0), LIMITS) is None
    above = violation(envelope(STRAIGHT, wps, bound.gain * (1 + 2 * rel_tol), 0.01, 10.0), LIMITS)
    assert above is not None and above[:2] == (bound.binding["segment"], bound.binding["limit"])


def test_a_chord_longer_than_its_limit_at_the_start_is_named_at_the_start() -> None:
    from concord.analysis.gains import gain_bound

    gp0 = STRAIGHT.copy()
    gp0[2] = [0.0, 2.0, 0.0]  # segment 3 starts beyond L_max = 1.5
    bound = gain_bound(gp0, np.array([[-1.5, 3.0, 0.0]]), 0.01, LIMITS, k_max=100.0, duration=10.0)
    assert bound.gain is None
    assert bound.binding == {"segment": 3, "limit": "max", "where": "at the start", "length": 2.0}


def test_consensus_is_checked_at_the_last_waypoint_not_the_first() -> None:
    """Eq. 33: every chord ends at p_d / N of the last waypoint; a first waypoint in reach does not hide a last
    one nearer than N L_min."""
    from concord.analysis.gains import gain_bound

    wps = np.array([[-1.5, 3.0, 0.0], [1.0, 1.0, 0.0]])
    bound = gain_bound(STRAIGHT, wps, 0.01, LIMITS, k_max=100.0, duration=10.0)
    assert bound.gain is None and bound.binding["where"] == "at consensus (|p_d|/N)"
    assert bound.binding["length"] == pytest.approx(math.sqrt(2.0) / 5, rel=4 * EPS)


def test_the_last_waypoint_is_followed_only_for_what_is_left_of_the_run() -> None:
    """One segment (L = 0): Gp(t) = w + (Gp(0) - w) e^{-K t} per waypoint.  From x = 1 to w1 = 2 (dwell
    T1 = log(1 / gamma) / K, eq. 37, ending at 2 - gamma) then to w2 = 3 the chord only grows, so its longest
    is at the run's end, D - T1 into the second leg: 3 - (1 + gamma) e^{-K (D - T1)}."""
    from concord.analysis.gains import envelope

    gain, gamma = 2.0, 0.01
    t1 = math.log(1.0 / gamma) / gain
    duration = t1 + 1.0
    env = envelope(np.array([[1.0, 0.0, 0.0]]), np.array([[2.0, 0.0, 0.0], [3.0, 0.0, 0.0]]), gain, gamma, duration)
    assert env.dwells[0] == pytest.approx(t1, rel=4 * EPS)
    assert env.lo[0] == pytest.approx(1.0, rel=4 * EPS)
    assert env.hi[0] == pytest.approx(3.0 - (1.0 + gamma) * math.exp(-gain * (duration - t1)), rel=1e-12)


def _expm(m: Array) -> Array:
    """``e^m`` by scaling and squaring of its Taylor series (no SciPy here): accurate to round-off for any m,
    defective ones included (K equal to a mode makes the chords' system one)."""
    s = max(0, math.ceil(math.log2(max(np.abs(m).sum(axis=1).max(), 1e-300) / 0.25)))
    a = m / 2.0**s
    out, term = np.eye(len(m)), np.eye(len(m))
    for k in range(1, 25):
        term = term @ a / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


@pytest.mark.parametrize("offset", [0.0, 1e-6, 1e-4, 1e-2], ids=["at", "1e-6", "1e-4", "1e-2"])
def test_the_closed_form_is_the_linear_systems_exponential_near_and_at_a_mode(offset: float) -> None:
    """``d(Gp)/dt = -(L (x) I) Gp - e_N K E``, ``dE/dt = -K E`` is linear: per coordinate ``[Gp; E]`` follows
    ``e^{M t}``, ``M = [[-L, -K e_N], [0, -K]]``, which needs no eigenvectors and holds at K = lambda_m (where the
    system is defective) as anywhere.  The closed form's ``phi`` takes its limit ``t e^{-K t}`` only where
    ``|lambda - K|`` is round-off (1e-9); a relative offset of 1e-4 from the mode must already be the general
    form.  Tolerance: ``phi``'s cancellation, ``eps / (|lambda - K| t)``, at the offsets here at most 1e-9."""
    n = 5
    lam = laplacian_modes(n)[0]
    gain = float(lam[2]) * (1.0 + offset)
    rng = np.random.default_rng(11)
    gp0, e0 = rng.normal(size=(n, 3)), np.array([0.3, -0.2, 0.5])
    t = np.array([0.5, 2.0, 5.0, 20.0])
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = -_path_laplacian(n)
    m[n - 1, n] = -gain
    m[n, n] = -gain
    want = np.stack([np.stack([(_expm(m * tk) @ np.r_[gp0[:, c], e0[c]])[:n] for c in range(3)], axis=1)
                     for tk in t])
    got = chords(gp0, e0, gain, t)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.abs(want).max())


def test_the_dwell_is_zero_once_within_gamma() -> None:
    """Eq. 37 holds for an error beyond gamma; within it (a waypoint already reached) the dwell is 0, never a
    negative time nor a log of 0."""
    from concord.analysis.gains import dwell

    assert dwell(2.0, 0.1, 0.05) == 0.0 and dwell(2.0, 0.1, 0.0) == 0.0
    assert dwell(2.0, 0.1, 1.0) == pytest.approx(math.log(10.0) / 2.0, rel=4 * EPS)


def test_a_chord_exactly_at_its_limit_is_inside_it() -> None:
    """The limits are [L_min, L_max], closed: a chord touching either bound breaks neither."""
    from concord.analysis.gains import ChordEnvelope, violation

    env = ChordEnvelope(lo=np.array([0.5, 0.9]), hi=np.array([1.2, 1.5]), dwells=[])
    assert violation(env, (np.array([0.5, 0.5]), np.array([1.5, 1.5]))) is None
    assert violation(env, (np.array([0.5, 0.5]), np.array([1.5, 1.4]))) == (2, "max", 1.5)


def test_no_gain_keeps_the_chords_in_when_consensus_lies_beyond_l_max() -> None:
    """A target farther than N L_max: every chord ends at |p_d| / N > L_max whatever the gain (eq. 33)."""
    from concord.analysis.gains import gain_bound

    bound = gain_bound(STRAIGHT, np.array([[6.0, 6.0, 0.0]]), 0.01, LIMITS, k_max=100.0, duration=10.0)
    assert bound.gain is None
    assert bound.binding == {"segment": 1, "limit": "max", "where": "at consensus (|p_d|/N)",
                             "length": pytest.approx(math.sqrt(72.0) / 5, rel=4 * EPS)}


def test_with_limits_no_gain_reaches_the_bound_is_k_max() -> None:
    from concord.analysis.gains import gain_bound

    wide = (np.full(5, 0.01), np.full(5, 100.0))
    bound = gain_bound(STRAIGHT, np.array([[-1.5, 3.0, 0.0]]), 0.01, wide, k_max=3.0, duration=10.0)
    assert bound.gain == 3.0 and bound.binding == {"segment": None, "limit": "stability (k_max)"}


def test_the_bounds_dwells_are_eq_37_at_the_bound_itself() -> None:
    """``dwells``: at the gain returned, eq. 37 per waypoint; the first from the start's error exactly."""
    from concord.analysis.gains import gain_bound

    wps, gamma = np.array([[-1.5, 3.0, 0.0], [-3.0, 2.0, 0.0]]), 0.01
    bound = gain_bound(STRAIGHT, wps, gamma, LIMITS, k_max=100.0, duration=10.0)
    assert bound.gain is not None and len(bound.dwells) == 2
    e0 = float(np.linalg.norm(STRAIGHT.sum(axis=0) - wps[0]))
    assert bound.dwells[0] == pytest.approx(math.log(e0 / gamma) / bound.gain, rel=1e-12)


def test_without_a_duration_the_last_waypoint_is_followed_until_consensus() -> None:
    """Two segments already at the target's sum (E = 0): only consensus moves them, ``Gp_1,2 = 1 +- e^{-2 t}``
    along y (lambda_2 = 2).  Without a duration the envelope runs until consensus is 20 time constants in, so
    the chords reach 1 cm from 2 and 0 cm to within e^-20, even at a fast gain."""
    from concord.analysis.gains import envelope

    env = envelope(np.array([[0.0, 2.0, 0.0], [0.0, 0.0, 0.0]]), np.array([[0.0, 2.0, 0.0]]), 1000.0, 0.01)
    assert env.dwells == [0.0]
    np.testing.assert_allclose(env.lo, [1.0, 0.0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(env.hi, [2.0, 1.0], rtol=0, atol=1e-8)
