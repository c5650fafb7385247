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
