"""Shape continuity in the closed loop (docs/design.md, "Shape"): what the null-space term changes and what not.

* It changes no global chord, so the tip of a continuous run is the free run's, tick for tick, to round-off
  (the law is equivariant under a frame's turn: the rates turn with it, and so does each step's chord), and
  the tip error keeps its closed forms (``|E0| e^{-Kt}`` for RK4, the free run's Euler deviation);
* at consensus the law is still, and the mismatches follow ``delta_{k+1} = (I - dt k_s M M^T) delta_k``:
  exactly in the plane (angles add), to first order in 3-D;
* a clamped base pulls frame 1 onto the base frame, a free one does not; so at consensus a clamped continuous
  chain alternates bends ``+-2 phi`` (phi: the chord ``p_d / N``'s angle to the base tangent).

The loops here are the simulation's own (``concord.sim.vectorised.consensus_rates``, ``plant.integrators.step``,
``plant.kinematics.null_turn``) started from states built by hand (tests/support/shapes.py).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
from shapes import continuous_frames, null_matrix, rodrigues, rot_z

from concord.analysis import theory
from concord.cli.main import main
from concord.config import RunConfig, load_scenario, make_config
from concord.sim.vectorised import SimResult, consensus_rates, simulate
from plant.integrators import step
from plant.kinematics import chord_to_arc, global_chords, junction_angles, null_turn, relative_rotations
from segment_agent.shape import base_mismatch, junction_mismatch, null_stability_bound, rotation_log
from tip_leader.law import Switcher

Array = np.ndarray
EPS = np.finfo(float).eps
ROOT = Path(__file__).resolve().parents[3]
SCENARIOS = ROOT / "scenarios"
SEED = 20251222


def _scenario(name: str, **over: object) -> tuple[RunConfig, Array]:
    data, base = load_scenario(SCENARIOS / name)
    cfg = make_config(data, over, base)
    return cfg, cfg.waypoints(base)


def _lambda2(n: int) -> float:
    return 2.0 - 2.0 * math.cos(math.pi / n)


# ---------------------------------------------------------------- the tip is the free run's


CASES = {  # scenario, overrides: a regulation, a 3-D target, a tracking run (15 segments through the letters), and
    # the regulation as shipped (50 s: docs/results.md's "2.49 -> 0.191 rad" is its largest junction angle)
    "regulation": ("regulation_continuous.toml", {"duration": 5.0}),
    "3-D target": ("regulation_continuous.toml", {"duration": 5.0, "target": [-1.5, 3.0, 1.0]}),
    "tracking": ("paper_asu_continuous.toml", {"duration": 40.0}),
    "regulation, as shipped": ("regulation_continuous.toml", {}),
}


@functools.cache
def _pair(case: str, integrator: str) -> tuple[SimResult, SimResult]:
    name, over = CASES[case]
    runs = []
    for shape in ("free", "continuous"):
        cfg, wps = _scenario(name, **over, integrator=integrator, shape=shape)
        runs.append(simulate(cfg, wps, watch=True, snapshots=cfg.ticks + 1))  # every tick's state
    return runs[0], runs[1]


def _round_off(res: SimResult) -> float:
    """What round-off can make of a difference in the chords: an ulp of the largest coordinate per operation on
    each of N chords, every step, which the closed loop damps at its slowest rate min(K, lambda_2) (eq. 33):
    it holds at most ``1 / (dt rho)`` steps' worth."""
    cfg = res.config
    rho = min(cfg.gain, _lambda2(cfg.segments))
    scale = float(np.abs(res.tips).max())
    return cfg.segments * EPS * scale / (cfg.dt * rho)


def _wrap(angle: Array) -> Array:
    """An angle in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _mismatch_series(res: SimResult) -> Array:
    """Every tick's mismatches (base first if clamped), (T + 1, rows, 3), from the run's per-tick snapshots."""
    assert len(res.snapshots) == res.config.ticks + 1
    return np.array([_mismatches(p, R, res.config.clamped_base).reshape(-1, 3) for _, p, R in res.snapshots])


def _filtered(free_z: Array, cfg: RunConfig) -> Array:
    """The continuous run's planar mismatches, predicted from the free run's alone (T + 1, rows).

    In the plane frame i is ``Rz(theta_i)`` and a mismatch is an angle: ``delta = M theta - 2 beta`` (mod 2 pi;
    ``delta_0 = theta_1``, ``delta_j = theta_j + theta_{j+1} - 2 beta_j``, beta the chords' angles).  Both runs
    have the same global chords, and the law turns both runs' frames by the same angle each step (its rates
    turn with the frame); the continuous run's frames turn by ``dt w`` more, ``w = -k_s M^T delta_cont``.  So
    ``e = delta_cont - delta_free = M (theta_cont - theta_free)`` moves, exactly (angles add), as
    ``e_{k+1} = e_k - dt k_s M M^T delta_cont,k`` from ``e_0 = 0``: the free run's mismatches through the rule."""
    m = null_matrix(cfg.segments, cfg.clamped_base, planar=True)
    step = cfg.dt * cfg.shape_gain * (m @ m.T)
    e = np.zeros(free_z.shape[1])
    out = np.empty_like(free_z)
    for k, delta_free in enumerate(free_z):
        out[k] = _wrap(delta_free + e)
        e = e - step @ out[k]
    return out


@pytest.mark.parametrize(("case", "integrator"), [("regulation", "euler"), ("regulation", "rk4"),
                                                   ("3-D target", "euler"), ("tracking", "euler"),
                                                   ("regulation, as shipped", "euler")])
def test_a_continuous_run_has_the_free_runs_tip_at_every_tick(case: str, integrator: str) -> None:
    """The null turn leaves every global chord, and the law's step is equivariant under it: tips equal to
    round-off, tick for tick, and the final global chords to 1e-9; while the shapes differ (the junctions
    close).  In the plane the continuous run's mismatches are the free run's through the rule (``_filtered``),
    at every tick to round-off (an ulp of each angle a step, adding up at most linearly), and so is its largest
    junction angle: a shape gain 0.1 % off fails.  The 3-D target's out-of-plane turns do not commute, so there
    the rule holds to first order only; that case keeps a bound on the measured figure (below)."""
    free, cont = _pair(case, integrator)
    assert np.abs(cont.tips - free.tips).max() <= _round_off(free)
    final_free, final_cont = free.summary()["final_p_global"], cont.summary()["final_p_global"]
    np.testing.assert_allclose(final_cont, final_free, rtol=1e-9, atol=1e-9 * np.abs(final_free).max())
    assert np.abs(chord_to_arc(cont.p_final)[1] - chord_to_arc(free.p_final)[1]).max() > 0.1
    largest_free, largest_cont = free.shape["max_junction_angle"], cont.shape["max_junction_angle"]
    if case == "3-D target":
        # measured 0.122 of the free run's; the planar regulation from the same start over the same 5 s has
        # 0.129 (a consequence of _filtered, exactly): 0.15 leaves the out-of-plane part 16 %
        assert largest_cont < 0.15 * largest_free
        return
    cfg = cont.config
    free_d, cont_d = _mismatch_series(free), _mismatch_series(cont)
    assert np.all(free_d[:, :, :2] == 0.0) and np.all(cont_d[:, :, :2] == 0.0)  # planar: about z only
    want = _filtered(free_d[:, :, 2], cfg)
    tol = cfg.ticks * 8 * EPS * math.pi
    assert np.abs(_wrap(cont_d[:, :, 2] - want)).max() <= tol
    junctions = 1 if cfg.clamped_base else 0  # the watch's junction angles leave the base out
    assert abs(largest_cont - np.abs(want[:, junctions:]).max()) <= tol
    assert abs(largest_free - np.abs(free_d[:, junctions:, 2]).max()) <= tol
    if case == "regulation, as shipped":
        # docs/results.md: 2.49 rad (free) -> 0.191 rad, a ratio 0.0767 that depends on the free run's growth
        # alone (a measurement: no closed form); 0.08 is that ratio to the rounding of its two figures (at most
        # 0.1915 / 2.485 = 0.0771) with 4 % to spare
        assert largest_cont < 0.08 * largest_free


def test_the_tip_error_keeps_its_closed_forms() -> None:
    """RK4: ``|E_k| = |E0| e^{-K k dt}`` up to RK4's O(dt^4): halving dt divides the deviation by 2^4 (order 4
    within 0.5), free and continuous alike; Euler: its deviation from ``|E0| (1 - K dt)^k`` (the Lie-Euler step's
    O(dt) terms) is the free run's, to round-off."""
    free, cont = _pair("regulation", "rk4")
    for res in (free, cont):
        devs = []
        for dt in (2 * res.config.dt, res.config.dt):
            run = res if dt == res.config.dt else simulate(RunConfig(**{**res.config.to_dict(), "dt": dt}),
                                                           np.array([res.config.target]), watch=True)
            dev, checked = theory.exponential_deviation(theory.error_norms(run), run.config.gain, dt)
            assert checked == len(run.tips)  # every sample is above the window
            devs.append(dev)
        order = math.log2(devs[0] / devs[1])
        assert abs(order - 4.0) < 0.5, (res.config.shape, devs)
    devs = []
    for res in _pair("regulation", "euler"):
        E = theory.error_norms(res)
        devs.append(theory.discrete_rate_deviation(E, res.config.gain, res.config.dt))
    assert devs[0] > 0 and abs(devs[1] - devs[0]) <= _round_off(free) / float(np.abs(free.tips).max())


# ---------------------------------------------------------------- the mismatches at consensus


def _mismatches(p: Array, R: Array, clamped: bool) -> Array:
    rel = relative_rotations(R)
    out = [base_mismatch(rel[0].ravel().tolist())] if clamped else []
    out += [junction_mismatch(p[j].tolist(), rel[j + 1].ravel().tolist()) for j in range(len(p) - 1)]
    return np.array(out, dtype=float).ravel()


def _closed_loop(p: Array, R: Array, target: Array, k_s: float, clamped: bool, dt: float, steps: int) -> Array:
    """``steps`` of the simulation's loop (law, Euler step, null turn) from ``(p, R)``: the mismatches per step."""
    switcher = Switcher(np.array([target]), 0.01)
    turns: list = [None]
    rates = consensus_rates(switcher, 0.764, [None], (k_s, clamped), turns)
    out = [_mismatches(p, R, clamped)]
    for _ in range(steps):
        p, R = step("euler", p, R, dt, rates)
        p, R = null_turn(p, R, turns[0], dt)
        out.append(_mismatches(p, R, clamped))
    return np.array(out)


def _predicted(delta0: Array, m: Array, dt: float, k_s: float, steps: int) -> Array:
    A = np.eye(len(m)) - dt * k_s * (m @ m.T)
    out = [delta0]
    for _ in range(steps):
        out.append(A @ out[-1])
    return np.array(out)


@pytest.mark.parametrize("clamped", [True, False])
def test_planar_mismatches_decay_exactly_as_the_linear_rule(clamped: bool) -> None:
    """Every global chord equal to c and the target N c: E = 0 and consensus, so the law is still and only
    the null turns act. In the plane frame angles add, so ``delta_{k+1} = (I - dt k_s M M^T) delta_k``
    exactly; round-off of each step (an ulp of each angle) adds up at most linearly."""
    rng = np.random.default_rng(SEED)
    n, dt, k_s, steps = 5, 0.01, 20.0, 400
    c = np.array([0.4, 0.8, 0.0])
    R = np.array([rot_z(t) for t in rng.uniform(-0.6, 0.6, n)])
    p = np.einsum("nji,j->ni", R, c)  # R_i^T c: every global chord c, the junctions broken
    got = _closed_loop(p, R, n * c, k_s, clamped, dt, steps).reshape(steps + 1, -1, 3)
    assert np.all(got[:, :, :2] == 0.0)
    want = _predicted(got[0, :, 2], null_matrix(n, clamped, planar=True), dt, k_s, steps)
    scale = float(np.abs(got[0, :, 2]).max())
    assert scale > 0.5
    np.testing.assert_allclose(got[:, :, 2], want, rtol=0, atol=steps * 8 * EPS * scale)
    assert np.abs(want[-1]).max() < 0.1 * scale  # and it did decay


def test_3d_mismatches_decay_at_the_linearised_rate() -> None:
    """A continuous chain at consensus (a 3-D chord), every frame turned by a small random rotation (its chord
    turned back): the mismatches follow the linear rule up to their second order, so halving the start halves
    them and quarters the deviation."""
    n, dt, k_s, steps = 5, 0.01, 5.0, 200
    c = np.array([0.3, 0.7, 0.4])
    devs = []
    for size in (1e-3, 5e-4):
        rng = np.random.default_rng(SEED)
        p, R = continuous_frames(np.tile(c, (n, 1)), np.eye(3))
        for i in range(n):
            R[i] = R[i] @ rodrigues(size * rng.normal(size=3))
            p[i] = R[i].T @ c
        got = _closed_loop(p, R, n * c, k_s, True, dt, steps)
        want = _predicted(got[0], null_matrix(n, True), dt, k_s, steps)
        assert np.abs(got[-1]).max() < 0.2 * np.abs(got[0]).max()
        devs.append(float(np.abs(got - want).max()))
    assert abs(math.log2(devs[0] / devs[1]) - 2.0) < 0.25, devs


# ---------------------------------------------------------------- the base clamp and its consequence


@functools.cache
def _regulation(robot: str | None, duration: float = 50.0) -> SimResult:
    over = {"robot": str(ROOT / robot)} if robot else {}
    cfg, wps = _scenario("regulation_continuous.toml", **over, duration=duration)
    return simulate(cfg, wps, record_chords=False)


def test_a_clamped_base_pulls_frame_one_onto_the_base_and_a_free_one_does_not() -> None:
    """At the end of the continuous regulation (50 s) |log R_1| is what is left of the slow modes; with a free
    base (robots/free_base5.toml) frame 1 goes where the law takes it."""
    clamped, free = _regulation(None), _regulation("robots/free_base5.toml", 20.0)
    assert clamped.config.clamped_base and not free.config.clamped_base
    left = np.linalg.norm(rotation_log(clamped.R_final[0].ravel().tolist()))
    assert left < 1e-6
    assert np.linalg.norm(rotation_log(free.R_final[0].ravel().tolist())) > 0.1
    assert junction_angles(free.p_final, free.R_final).max() < 1e-3  # the junctions close either way


def test_at_consensus_a_clamped_continuous_chain_alternates_bends_of_twice_the_chord_angle() -> None:
    """R_1 = I and every chord c = p_d / N: arc 1 bends by 2 phi, so frame 2 is Rz(2 phi), whose chord sits at
    -phi: arc 2 bends by -2 phi, frame 3 is Rz(0) again, and so on. The run's residuals bound the distance to
    that closed form: with psi_i the chord angles and e_i the frame angles' errors, e_1 = delta_0,
    a_i - a*_i = 2 (dpsi_i - e_i) and e_{i+1} = -e_i + 2 dpsi_i + delta_i."""
    res = _regulation(None)
    cfg = res.config
    c = np.array(cfg.target) / cfg.segments
    phi = math.atan2(c[1], c[0])
    want = 2.0 * phi * (-1.0) ** np.arange(cfg.segments)
    gp = global_chords(res.p_final, res.R_final)
    dpsi = np.abs(np.arctan2(gp[:, 1], gp[:, 0]) - phi)
    delta = np.abs(_mismatches(res.p_final, res.R_final, True).reshape(-1, 3)[:, 2])
    bound, e = [], delta[0]
    for i in range(cfg.segments):
        bound.append(2.0 * (dpsi[i] + e))
        e = e + 2.0 * dpsi[i] + (delta[i + 1] if i + 1 < cfg.segments else 0.0)
    bends = chord_to_arc(res.p_final)[1]
    assert np.all(np.abs(bends - want) <= np.array(bound) + 64 * EPS)
    assert max(bound) < 1e-5 and abs(phi) > 1.0  # the residuals are small, the bends far from zero


# ---------------------------------------------------------------- bad input


def test_a_shape_gain_beyond_its_bound_is_refused(capsys: pytest.CaptureFixture) -> None:
    """dt k_s lambda_max(M M^T) >= 2 makes the junctions diverge: exit 2, one line naming shape_gain.

    For N clamped segments M M^T is tridiagonal, 1 then 2 on the diagonal and 1 beside it (similar to the
    path Laplacian grounded at one end), so its eigenvalues are ``2 + 2 cos(2 k pi / (2N + 1))``, k = 1..N,
    and the largest ``2 + 2 cos(2 pi / (2N + 1))``: the same as tests/support/shapes.py's M gives
    (3-D, with D) and as the code's bound (segment_agent/shape.py ``null_stability_bound``, by bisection)."""
    n = 5
    lam_max = 2.0 + 2.0 * math.cos(2.0 * math.pi / (2 * n + 1))
    m = null_matrix(n, True)
    assert np.linalg.eigvalsh(m @ m.T).max() == pytest.approx(lam_max, rel=64 * EPS)
    assert null_stability_bound(n, True) == pytest.approx(lam_max, rel=64 * EPS)
    k_s = 2.0 / (0.01 * lam_max) * 1.001
    assert main(["sim", "--shape-gain", f"{k_s}", "--dt", "0.01", "--segments", "5", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("concord: error: shape_gain and dt:") and "below 2" in err[0], err
    assert main(["sim", "--shape-gain", f"{k_s / 1.002}", "--dt", "0.01", "--segments", "5",
                 "--duration", "0.1"]) in (0, 1)
