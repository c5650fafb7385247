"""The delay margin: the loop's characteristic equation (concord.faults.margin) against closed forms and against a
bisection of the delayed loop on the loopback bus, which runs the processes' cores on the virtual clock exactly.

``tests/system/test_faults.py`` checks that the bisection of real processes brackets the same margin.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_config.wire import codec
from bus_config.wire.keys import parse
from concord.config import make_config
from concord.faults.margin import (
    Lags,
    first_unstable,
    levin_may_bound,
    loop_lags,
    loop_matrix,
    model_margin,
    process_lags,
    root_radius,
    roots_outside,
    rotation_coupling,
    spectral_radius,
    stable,
    uniform_lags,
)
from concord.faults.suite import DECAY, delay_decays, delay_margin, delay_margin_theory
from concord.sim.loopback import LoopbackRun

N, GAIN, RATE, TIME_SCALE = 5, 0.764, 100.0, 2.0
H = TIME_SCALE / RATE
TARGET = np.array([-1.5, 3.5, 0.0])


def laplacian_eigenvalues(n: int) -> list[float]:
    """The path Laplacian's spectrum, ``2 - 2 cos(k pi / n)``, k = 0..n-1."""
    return [2.0 - 2.0 * math.cos(k * math.pi / n) for k in range(n)]


def test_tau_star_is_the_consensus_theorys_closed_form() -> None:
    assert delay_margin_theory(N) == pytest.approx(math.pi / (2 * (2 + 2 * math.cos(math.pi / N))), rel=1e-15)


@pytest.mark.parametrize("coupling", [0.0, 0.37], ids=["along-xbar", "across-xbar"])
def test_without_lags_the_roots_are_euler_steps_of_the_loops_rates(coupling: float) -> None:
    """No lag: ``x_{m+1} = (I - h (L + K e_N 1^T)) x_m``, whose rates are K and the Laplacian's nonzero
    eigenvalues (1^T is a left eigenvector of rate K; on 1^T x = 0 the loop is L): roots 1 - h rate."""
    lags = Lags(cmd=0, state=0, term=0)
    roots = np.linalg.eigvals(loop_matrix(N, H, GAIN, lags, coupling))
    nonzero = np.sort(roots[np.abs(roots) > 1e-9].real)
    want = np.sort([1 - H * GAIN] + [1 - H * lam for lam in laplacian_eigenvalues(N)[1:]])
    assert np.abs(roots.imag).max() < 1e-12
    assert np.allclose(nonzero, want, rtol=0, atol=1e-13), (nonzero, want)
    # the characteristic equation counts them: all five inside |z| = 1, two outside a circle between the
    # second and third largest
    assert roots_outside(1.0, N, H, GAIN, lags, coupling) == 0
    assert roots_outside(0.5 * (want[-2] + want[-3]), N, H, GAIN, lags, coupling) == 2


@pytest.mark.parametrize("n", [2, 5])
def test_the_characteristic_equation_and_the_one_tick_map_have_the_same_roots(n: int) -> None:
    """Both components of the loop's lags for a delay of n to n + 1 periods: the largest root modulus from the
    root count on circles (to its tolerance) and from the eigenvalues of the history map."""
    lags, c = process_lags(n), rotation_coupling(TARGET, N)
    assert root_radius(N, H, GAIN, lags, c) == pytest.approx(spectral_radius(N, H, GAIN, lags, c), abs=1e-6)
    for comp in (0.0, c):
        roots = np.linalg.eigvals(loop_matrix(N, H, GAIN, lags, comp))
        for r in (0.95, 0.99, 0.9925):
            assert roots_outside(r, N, H, GAIN, lags, comp) == int(np.sum(np.abs(roots) > r)), (comp, r)


@pytest.mark.parametrize("h", [0.02, 0.05])
def test_a_uniform_lag_loses_stability_where_levin_and_may_say(h: float) -> None:
    """Every term D ticks old: ``x_{m+1} = x_m - h A x_{m-D}`` is stable iff ``h lambda < 2 cos(D pi / (2D + 1))``
    for each rate of A, the largest being lambda_max; and D h tends to tau* (within a step)."""
    lam_max = max(laplacian_eigenvalues(N))
    first = first_unstable(N, h, GAIN, uniform_lags)
    want = next(d for d in range(1, 1000) if h * lam_max >= levin_may_bound(d))
    assert first == want
    assert abs(first * h - delay_margin_theory(N)) <= h
    if h >= 0.05:  # small matrices: the eigenvalues agree, and a lag on the command alone delays every term alike
        below, at = (spectral_radius(N, h, GAIN, uniform_lags(d)) for d in (first - 1, first))
        assert below < 1.0 <= at
        assert spectral_radius(N, h, GAIN, Lags(cmd=first, state=0, term=0)) == pytest.approx(at, rel=1e-12)


def test_the_lags_of_a_delay_are_those_the_cores_see_on_the_loopback() -> None:
    """Every agent delayed (n + 1/2) periods: each command and state of tick k arrives between the ticks k + n
    and k + n + 1 (so a command steps the plant from tick k + n, and the sense of tick k + n + 1 is the first
    to find that state), and the term of tick k after every sense of tick k (the end agent answers tick k
    with the term of k - 1)."""
    n = 7
    delay = (n + 0.5) / RATE
    assert loop_lags(delay, RATE) == Lags(cmd=n, state=n + 1, term=1)
    cfg = make_config(None, {"segments": 3, "mode": "realtime", "rate": RATE, "time_scale": TIME_SCALE,
                             "duration": 1.0})
    run = LoopbackRun(cfg, cfg.waypoints(), timing={"stale": 1.0})
    for i in (1, 2, 3):
        run.bus.set_delay(f"seg{i}", delay)
    seen: list[tuple[float, str, int]] = []
    run.bus.taps.append(lambda t, _s, key, payload: seen.append((t, parse(key)[1], codec.decode(
        parse(key)[1], payload).tick)) if parse(key)[1] in ("cmd", "state", "term", "sense") else None)
    run.run()
    late = [(t * RATE - tick, kind) for t, kind, tick in seen if kind in ("cmd", "state")]
    assert len(late) > 100 and all(n < lag < n + 1 for lag, _ in late), sorted(set(late))[:5]
    order = {(kind, tick): k for k, (_t, kind, tick) in enumerate(seen) if kind in ("sense", "term")}
    terms = [tick for _t, kind, tick in seen if kind == "term"]
    assert len(terms) > 40 and all(order[("term", k)] > order[("sense", k)] for k in terms)


def test_delay_decays_reads_the_envelope_of_the_last_half() -> None:
    ticks = np.arange(1000)
    wave = np.abs(np.cos(0.3 * ticks)) + 0.01
    assert delay_decays(wave * 0.999**ticks)[0]  # a root inside the unit circle
    assert not delay_decays(wave * 1.0005**ticks)[0]  # outside
    assert not delay_decays(wave)[0]  # on it: an oscillation that keeps its size
    _ok, ratio = delay_decays(wave * 0.999**ticks)
    assert ratio == pytest.approx(0.999**250, rel=0.02) and ratio < DECAY
    assert delay_decays(np.r_[1.0, np.full(999, 1e-13)])[0]  # round-off
    assert not delay_decays(np.r_[1.0, np.full(998, 1e-3), np.nan])[0]
    # grown out of the linear regime: swings far above the start, the last quarter's a little smaller
    swung = np.r_[1.0, np.full(499, 50.0), 400.0 * wave[:250], 100.0 * wave[:250]]
    ok, ratio = delay_decays(swung)
    assert not ok and ratio < DECAY
    assert delay_decays(np.r_[10.0, wave[1:] * 5.0 * 0.999**ticks[1:]])[0]  # an overshoot that decays below the start


@pytest.fixture(scope="module")
def model() -> dict:
    return model_margin(N, RATE, TIME_SCALE, GAIN, TARGET)


def test_the_models_margin_is_the_first_lag_with_a_root_outside_the_unit_circle(model: dict) -> None:
    n = model["ticks"]
    c = rotation_coupling(TARGET, N)
    assert c == pytest.approx((np.dot(TARGET, TARGET) / N**2) / (1 + np.dot(TARGET, TARGET) / N**2), rel=1e-15)
    assert all(stable(N, H, GAIN, loop_lags((k + 0.5) / RATE, RATE), c) for k in range(n))
    assert not stable(N, H, GAIN, loop_lags((n + 0.5) / RATE, RATE), c)
    assert model["radius_below"] < 1.0 <= model["radius_at"]
    assert (model["wall_s"], model["sim_s"]) == (n / RATE, n * H)


def test_a_bisection_on_the_loopback_brackets_the_models_margin_within_5_percent() -> None:
    """The bisection of ``concord faults --delay-margin``, its runs on the loopback (deterministic), from a
    bracket of the closed form: the own chord undelayed (tau* at most) and the neighbours' twice (tau*/2).

    At time scale 4 (h = 0.04 s), half the ticks of the default for the same sim time: the model is the same
    code for any step (the default's margin is bracketed by the processes' bisection, tests/system).
    """
    scale = 4.0
    model = model_margin(N, RATE, scale, GAIN, TARGET)
    tau = delay_margin_theory(N) / scale  # wall s
    result = delay_margin(N, lo=tau / 2, hi=tau, precision=0.05, time_scale=scale, duration=20.0, loopback=True)
    good, bad = result["bracket_wall_s"]
    assert good < model["wall_s"] < bad and bad - good <= 0.05 * good, (result["runs"], model)
    assert result["model"] == model
    converged = [r["wall_delay_s"] for r in result["runs"] if r["converged"]]
    diverged = [r["wall_delay_s"] for r in result["runs"] if not r["converged"]]
    assert max(converged) == good and min(diverged) == bad  # the runs agree with the bracket


# ----------------------------------------------------------------------------- found by a mutation campaign


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("coupling", [0.0, 0.37, 0.9], ids=["along-xbar", "across-xbar", "strong-drift"])
def test_every_root_modulus_of_each_component_agrees_between_the_two_forms(n: int, coupling: float) -> None:
    """The characteristic equation and the one-tick map are the same equation solved two ways (module
    docstring), component by component: on a circle between any two neighbouring root moduli (away from the
    tiny roots, where the count on a circle is ill-conditioned) the argument principle counts exactly the
    eigenvalues outside it.  Catches a frame-drift or leader term changed on one side only."""
    lags = process_lags(n)
    roots = np.linalg.eigvals(loop_matrix(N, H, GAIN, lags, coupling))
    moduli = np.unique(np.round(np.abs(roots), 9))
    moduli = moduli[moduli > 0.5]
    radii = (0.5 * (moduli[:-1] + moduli[1:]))[np.diff(moduli) > 1e-5].tolist()
    assert len(radii) >= 3
    for r in [*radii, 0.5 * (1.0 + moduli[-1])]:
        assert roots_outside(r, N, H, GAIN, lags, coupling) == int(np.sum(np.abs(roots) > r)), r


@pytest.mark.parametrize("hk", [0.3, 0.6, 0.9, 1.2])
def test_one_segments_margin_is_levin_and_mays_bound_of_one_lag_more(hk: float) -> None:
    """One segment has no neighbours (no drift, no consensus): its loop is ``x_{m+1} = x_m - h K x_{m-n-1}``
    (the command n ticks late, the term one tick old), stable iff ``h K < 2 cos((n + 1) pi / (2 n + 3))``; at
    h K >= 1 it is unstable without any delay (lag 0)."""
    want = next(n for n in range(MAX_TEST_LAG) if hk >= levin_may_bound(n + 1))
    assert first_unstable(1, hk, 1.0, process_lags) == want
    assert first_unstable(1, hk, 1.0, process_lags, 0.5) == want  # one segment: the drift couples nothing
    if want == 0:
        margin = model_margin(1, 1.0, hk, 1.0, np.array([0.0, 0.0, 1.0]))
        assert margin["ticks"] == 0 and math.isnan(margin["radius_below"]) and margin["radius_at"] >= 1.0


MAX_TEST_LAG = 100


def test_the_root_radius_is_found_beyond_the_first_circle_of_radius_2() -> None:
    """No lag, one segment: the one root is ``1 - h K`` (Euler's step), here -2.3, outside the bisection's first
    bracket [0, 2]."""
    assert root_radius(1, 1.0, 3.3, Lags(cmd=0, state=0, term=0)) == pytest.approx(2.3, abs=2e-6)


def test_a_root_on_the_circle_is_counted_outside_and_the_loop_not_stable() -> None:
    """One segment without the leader's gain: ``x_{m+1} = x_m``, root z = 1 on the unit circle (the tip stays
    where it is; it does not converge); and with h K = 1/2 the root 1/2 lies on the circle of radius 1/2."""
    assert roots_outside(1.0, 1, H, 0.0, Lags(cmd=0, state=0, term=0)) == 1
    assert not stable(1, H, 0.0, Lags(cmd=0, state=0, term=0))
    assert roots_outside(0.5, 1, 0.5, 1.0, Lags(cmd=0, state=0, term=0)) == 1


@pytest.mark.parametrize(("h", "gain", "n", "coupling"), [(0.1, 0.764, 6, 0.3), (0.3, 2.0, 1, 0.3)],
                         ids=["along-unstable", "across-unstable"])
def test_a_loop_is_stable_only_if_both_components_are(h: float, gain: float, n: int, coupling: float) -> None:
    """Two segments where exactly one of the two components (along and across xbar) has a root outside the
    unit circle: the loop is not stable either way."""
    lags = process_lags(n)
    along, across = (roots_outside(1.0, 2, h, gain, lags, c) for c in (0.0, coupling))
    assert (along == 0) != (across == 0)  # the case: one component stable, the other not
    assert stable(2, h, gain, lags, coupling) is False


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("coupling", [0.0, 0.37, 0.9], ids=["along-xbar", "across-xbar", "strong-drift"])
def test_each_eigenvalue_of_the_one_tick_map_makes_the_characteristic_matrix_singular(n: int,
                                                                                      coupling: float) -> None:
    """The eigenvalues of the history map are the roots of ``det Q(z) = 0``: at each (away from the tiny ones)
    ``Q`` is singular to round-off, its smallest singular value some 1e-14 of its largest."""
    from concord.faults.margin import characteristic_matrix

    lags = process_lags(n)
    roots = np.linalg.eigvals(loop_matrix(N, H, GAIN, lags, coupling))
    roots = roots[np.abs(roots) > 0.5]
    assert len(roots) >= N
    sv = np.linalg.svd(characteristic_matrix(roots, N, H, GAIN, lags, coupling), compute_uv=False)
    assert np.max(sv[:, -1] / sv[:, 0]) < 1e-10


def test_a_root_on_the_circle_between_any_two_points_is_counted_outside_too() -> None:
    """h K = 1 exactly and no delay: one segment's loop ``x_{m+1} = x_m - x_{m-1}`` (the term one tick old) has the
    roots of ``z^2 - z + 1``, ``e^(+-i pi/3)``, on the unit circle and on no point the circle is sampled at: the
    tip oscillates and does not converge, so lag 0 is already unstable (an answer, not an ArithmeticError)."""
    assert roots_outside(1.0, 1, 1.0, 1.0, process_lags(0)) == 1
    assert first_unstable(1, 1.0, 1.0, process_lags) == 0
    assert first_unstable(1, 0.999, 1.0, process_lags) == 1  # just inside Levin and May's bound for lag 0
