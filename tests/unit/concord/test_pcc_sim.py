"""The consensus law on a buildable PCC robot (``concord.sim.pcc``) against the theory it must obey.

* The law from global chords equals eq. 3 from the senses; the batch law is ``segment_command_floats`` and
  ``chain_rates`` bit for bit.
* The realisation: ``d(R_i p_i)/dt = R_i (J_f (L', a') + psi_i' z x p_i)``, so with the exact relay the realised
  global chord rate is the law's ``R_i u_i`` to round-off; naive misses it by ``R_i (psi_i' - omega_i) z x p_i``.
* The batch equals the per-segment reference (plain floats through ``segment_agent.realise``) bit for bit.
* 5-segment regulation (K = 0.764, target (2, 3)): exact relay within 5 % of Euler's closed form
  ``|E0| (1 - K dt)^k`` while ``|E| > 1e-6 |E0|``, and its departure from ``|E0| e^{-Kt}`` first order in dt;
  the one-tick-late relay converges but its tail decays at the consensus rate ``lambda_2``, not K (the
  delayed frame rates feed the consensus motion into the tip, by O(dt)); naive does not converge.
* The end shape: equal parallel chords ``p_d / N``, so a zigzag ``a_i = +-2 phi`` of equal lengths.
* With the exact relay the PCC robot follows the paper's plant: the same tips and, as bends, the alternating
  sums of its chord angles (``implied_arcs``), to first order in dt.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_config.defaults import SIGMA_DAMP
from concord.analysis.metrics import replay_switching
from concord.config import RunConfig
from concord.sim import pcc as sim
from concord.sim.vectorised import simulate
from plant import pcc
from segment_agent.law import chain_rates
from segment_agent.local_law import segment_command_floats

Array = np.ndarray
EPS = np.finfo(float).eps
K = 0.764
TARGET = np.array([[2.0, 3.0, 0.0]])
N = 5
LAMBDA_2 = 2.0 - 2.0 * math.cos(math.pi / N)
RNG_SEED = 20260522


def _trig_is_libm() -> bool:
    """numpy's sin, cos and atan2 round as the C library's (``math``) on this machine: then bits agree."""
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-7, 7, 2000), rng.uniform(-7, 7, 2000)
    same = np.array_equal(np.sin(x), [math.sin(v) for v in x]) and np.array_equal(np.cos(x), [math.cos(v) for v in x])
    return same and np.array_equal(np.arctan2(y, x), [math.atan2(b, c) for b, c in zip(y, x, strict=True)])


def _random_state(rng: np.random.Generator, batch: int, n: int, bend: float = 2.5) -> tuple[Array, Array]:
    return rng.uniform(0.5, 2.0, (batch, n)), rng.uniform(-bend, bend, (batch, n))


def _term(view: sim.PlantView, target: Array, gains: Array) -> tuple[Array, ...]:
    from tip_leader.law import leader_term_floats, tip_error_floats

    return tuple(leader_term_floats(view.r_end, tip_error_floats(view.tip, target.T), gains))


# ------------------------------------------------------------------ the law


def test_law_from_global_chords_equals_eq3() -> None:
    """``u_i = R_i^T sum_j (Gp_j - Gp_i) - [i = N] R_N^T K E`` is eq. 3: ``R_i^T R_j p_j = iR_j p_j``."""
    rng = np.random.default_rng(RNG_SEED)
    L, a = _random_state(rng, 32, N)
    target, gains = rng.uniform(-3, 3, (32, 3)) * [1, 1, 0], rng.uniform(0.1, 2.0, 32)
    view = sim.plant_view(L, a)
    v, w = sim.chain_command(view, _term(view, target, gains))
    vg, wg = sim.chain_command_global(L, a, target, gains)
    scale = np.abs(vg).max() + np.abs(wg).max()
    np.testing.assert_allclose(np.stack(v, -1), vg, rtol=0, atol=64 * EPS * scale)
    np.testing.assert_allclose(np.stack(w, -1), wg, rtol=0, atol=64 * EPS * scale)
    assert np.abs(wg[..., :2]).max() == 0.0 and np.abs(vg[..., 2]).max() == 0.0  # planar: omega is about z


@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_batch_law_is_the_agents_and_chain_rates_bit_for_bit(n: int) -> None:
    rng = np.random.default_rng(RNG_SEED + n)
    L, a = _random_state(rng, 4, n)
    target, gains = rng.uniform(-3, 3, (4, 3)) * [1, 1, 0], rng.uniform(0.1, 2.0, 4)
    view = sim.plant_view(L, a)
    term = _term(view, target, gains)
    v, w = sim.chain_command(view, term)
    p, rel = pcc.senses(L, a)
    for b in range(4):
        tb = [float(t[b]) for t in term]
        cv, cw = chain_rates(p[b], rel[b], np.array(tb))
        np.testing.assert_array_equal(np.stack(v, -1)[b], cv)
        np.testing.assert_array_equal(np.stack(w, -1)[b], cw)
        for i in range(n):
            prev = (p[b, i - 1].tolist(), rel[b, i - 1].reshape(9).tolist()) if i else None
            nxt = (p[b, i + 1].tolist(), rel[b, i + 1].reshape(9).tolist()) if i + 1 < n else None
            fv, fw = segment_command_floats(p[b, i].tolist(), rel[b, i].reshape(9).tolist(), prev, nxt,
                                            tb if i == n - 1 else None)
            assert [float(c[b, i]) for c in v] == fv and [float(c[b, i]) for c in w] == fw


# ------------------------------------------------------------------ the realisation


def _realised_global_rates(L: Array, a: Array, x0: Array, x1: Array, psi: Array) -> Array:
    """``R_i (J_f (L', a') + psi_i' z x p_i)``, the rate of each global chord (planar, ``(..., N, 2)``)."""
    j = pcc.chord_jacobian(L, a)
    p = pcc.chords(L, a)
    local = j @ np.stack((x0, x1), -1)[..., None]
    local = local[..., 0] + psi[..., None] * np.stack((-p[..., 1], p[..., 0]), -1)
    return pcc.rotate(np.concatenate((local, np.zeros_like(local[..., :1])), -1), pcc.frame_angles(a))[..., :2]


def test_exact_relay_realises_the_laws_global_chord_rate() -> None:
    rng = np.random.default_rng(RNG_SEED + 10)
    L, a = _random_state(rng, 16, N)
    target, gains = rng.uniform(-3, 3, (16, 3)) * [1, 1, 0], rng.uniform(0.1, 2.0, 16)
    view = sim.plant_view(L, a)
    v, w = sim.chain_command(view, _term(view, target, gains))
    x0, x1, psi, solver = sim.realise_chain(view.p, v, w, np.zeros_like(L), "exact")
    assert np.all(solver.mu == 0.0)  # away from the singular bends: the plain inverse
    np.testing.assert_array_equal(psi[:, 0], 0.0)
    np.testing.assert_array_equal(psi[:, 1:], np.cumsum(x1, axis=-1)[:, :-1])  # the upstream bend rates, in order
    vg, wg = sim.chain_command_global(L, a, target, gains)
    p = pcc.chords(L, a)
    wanted = pcc.rotate(vg + np.cross(wg, p), pcc.frame_angles(a))[..., :2]  # R_i G_i G_i^+ u_i = R_i u_i
    got = _realised_global_rates(L, a, x0, x1, psi)
    cond = np.sqrt((solver.a + solver.d) / np.maximum(solver.smallest, EPS) ** 2).max()
    np.testing.assert_allclose(got, wanted, rtol=0, atol=64 * EPS * cond * np.abs(wanted).max())
    # the rate is the derivative of plant.pcc's global chords along (L', a'): a central difference, O(h^2)
    h = 1e-6
    fd = (pcc.global_chords(L + h * x0, a + h * x1) - pcc.global_chords(L - h * x0, a - h * x1))[..., :2] / (2 * h)
    assert np.abs(fd - got).max() <= 1e-7 * (1 + np.abs(got).max())
    # naive misses it by R_i (psi_i' - omega_i) z x p_i
    n0, n1, _, _ = sim.realise_chain(view.p, v, w, np.zeros_like(L), "naive")
    miss = _realised_global_rates(L, a, n0, n1, psi) - wanted
    expected_miss = pcc.rotate((psi - wg[..., 2])[..., None] * np.stack((-p[..., 1], p[..., 0], 0 * p[..., 0]), -1),
                               pcc.frame_angles(a))[..., :2]
    np.testing.assert_allclose(miss, expected_miss, rtol=0, atol=1e-9 * np.abs(wanted).max() * cond)
    assert np.abs(miss).max() > 0.1 * np.abs(wanted).max()


def test_late_relay_is_a_shift_register() -> None:
    """``psi_i'(k) = r_{i-1}(k) = psi_{i-1}'(k-1) + a_{i-1}'(k-1)``: upstream rates arrive i - j ticks late."""
    rng = np.random.default_rng(RNG_SEED + 11)
    rates = rng.normal(size=(6, N))
    psi = np.zeros(N)
    history = []
    for k in range(6):
        history.append(psi)
        psi = sim.late_relay(psi, rates[k])
    for k in range(6):
        for i in range(N):
            expected = sum(rates[k - (i - j), j] for j in range(i) if k - (i - j) >= 0)
            assert history[k][i] == pytest.approx(expected, abs=8 * EPS * np.abs(rates).sum())


# ------------------------------------------------------------------ the batch and the agents


@pytest.mark.parametrize("mode", ["late", "exact", "naive"])
def test_batch_equals_the_agents_reference(mode: str) -> None:
    """Two runs in one batch: one held by both stops, one tracking three waypoints; every tick's tip and |E|,
    the end state and the arrivals (replayed through ``tip_leader.law.Switcher`` on the reference's tips)."""
    waypoints = np.array([[1.5, 3.0, 0.0], [2.5, 2.0, 0.0], [0.5, 3.5, 0.0]])
    stopped = sim.PccSettings(dt=0.02, mode=mode, gamma=0.3, bend_limit=0.9, length_limits=(0.6, 1.3))
    free = sim.PccSettings(dt=0.02, mode=mode, gamma=0.3)
    L, a = sim.initial_arcs(2, N)
    a[1] = np.linspace(0.2, 0.4, N)
    ticks, gains = 200, (K, 1.5)
    batch = sim.simulate_batch(free, np.array(gains), waypoints, L, a, ticks, bend_limits=np.array([0.9, np.inf]),
                               length_limits=np.array([[0.6, 1.3], [-np.inf, np.inf]]))
    assert batch.bend_clamps[0] > 0 and batch.length_clamps[0] > 0 and batch.bend_clamps[1] == 0
    assert batch.bend_peak[0] <= 0.9 and batch.length_low[0] >= 0.6 and batch.length_high[0] <= 1.3
    for b, settings in enumerate((stopped, free)):
        ref = sim.simulate_reference(settings, gains[b], waypoints, L[b], a[b], ticks)
        if _trig_is_libm():
            np.testing.assert_array_equal(batch.tips[:, b], ref.tips)
            np.testing.assert_array_equal(batch.errors[:, b], ref.errors)
            np.testing.assert_array_equal(batch.lengths[b], ref.lengths)
            np.testing.assert_array_equal(batch.bends[b], ref.bends)
        else:  # a ulp per trig call, carried along a contracting run
            np.testing.assert_allclose(batch.tips[:, b], ref.tips, rtol=0, atol=1e-12 * ticks)
        assert batch.arrival_list(b) == replay_switching(ref.tips, waypoints, settings.gamma).arrivals
    if mode != "naive":
        assert batch.reached[1] >= 2  # the switching was exercised


def test_kinematic_mode_is_the_vectorised_simulation() -> None:
    """The planar paper plant (``theta += omega dt``) against ``concord.sim.vectorised`` (``R exp(hat(omega) dt)``):
    the same Euler step, so round-off only, carried along a contracting run: 16 eps per tick and cm."""
    ticks = 300
    cfg = RunConfig(segments=N, gain=K, dt=0.01, duration=ticks * 0.01, target=TARGET[0].tolist(), integrator="euler")
    ref = simulate(cfg, TARGET)
    batch = sim.simulate_batch(sim.PccSettings(dt=0.01, mode="kinematic"), K, TARGET, *sim.initial_arcs(1, N), ticks)
    assert np.abs(batch.tips[:, 0] - ref.tips).max() <= 16 * EPS * ticks * np.abs(ref.tips).max()


# ------------------------------------------------------------------ 5-segment regulation


@pytest.fixture(scope="module")
def exact_runs() -> sim.PccBatch:
    """Exact relay at dt 0.04, 0.02, 0.01 for 1900 ticks: past |E| = 1e-6 |E0| (t = 18 s) for all three."""
    dts = np.array([0.04, 0.02, 0.01])
    return sim.simulate_batch(sim.PccSettings(mode="exact", record_tips=False), K, TARGET, *sim.initial_arcs(3, N),
                              1900, dts=dts)


@pytest.fixture(scope="module")
def late_runs() -> sim.PccBatch:
    """The one-tick-late relay at dt 0.04 and 0.02 to t = 60 s and 30 s."""
    return sim.simulate_batch(sim.PccSettings(mode="late", record_tips=False), K, TARGET, *sim.initial_arcs(2, N),
                              1500, dts=np.array([0.04, 0.02]))


def _window(errors: Array, floor: float = 1e-6) -> int:
    """The ticks before |E| first falls to ``floor |E0|``."""
    below = errors <= floor * errors[0]
    return int(np.argmax(below)) if below.any() else len(errors)


def _deviation(errors: Array, dt: float, euler: bool) -> float:
    end = _window(errors)
    k = np.arange(end)
    expected = errors[0] * ((1 - K * dt) ** k if euler else np.exp(-K * k * dt))
    return float(np.abs(errors[:end] / expected - 1).max())


def test_exact_relay_follows_the_laws_decay(exact_runs: sim.PccBatch) -> None:
    """It realises the law's rates, so ``E(k+1) = (1 - K dt) E(k) + O(dt^2)``: within 5 % of Euler's closed form
    at dt 0.01, and its departure from ``e^{-Kt}`` over the window is first order: it halves with dt, the ratio
    tending to 2 as ``2 + O(dt)``."""
    e = exact_runs.errors
    assert _window(e[:, 2]) < len(e)
    assert _deviation(e[:, 2], 0.01, euler=True) < 0.05
    dev = [_deviation(e[:, j], dt, euler=False) for j, dt in enumerate((0.04, 0.02, 0.01))]
    coarse, fine = dev[0] / dev[1], dev[1] / dev[2]
    assert 1.5 < coarse < 2.5 and 1.5 < fine < 2.5
    assert abs(fine - 2.0) < abs(coarse - 2.0)
    np.testing.assert_allclose(exact_runs.deviation, dev, rtol=1e-12)  # the batch's own figure agrees


def test_late_relay_converges_but_its_tail_decays_at_lambda2(late_runs: sim.PccBatch) -> None:
    """Segment i frames turn at the bend rates of i - j ticks ago, an O(dt) error driven by the consensus
    motion, which decays at ``lambda_2 = 2 - 2 cos(pi/N)``; with ``K > lambda_2`` that tail outlives
    ``e^{-Kt}``: ``|E| ~ |E0| e^{-Kt} + c dt e^{-lambda_2 t}``, so the late rate tends to ``lambda_2`` as dt -> 0."""
    e = late_runs.errors
    assert np.all(late_runs.arrivals[:, 0] >= 0) and np.all(late_runs.diverged_at < 0)
    rates = []
    for j, dt in enumerate((0.04, 0.02)):
        k0, k1 = round(20 / dt), round(30 / dt)
        rates.append(-math.log(e[k1, j] / e[k0, j]) / 10.0)
    gaps = [abs(r - LAMBDA_2) for r in rates]
    assert gaps[1] < 0.05 * LAMBDA_2 and 1.5 < gaps[0] / gaps[1] < 2.5
    assert max(rates) < K / 1.5  # far from the law's K: the must-show of e^{-Kt} down to 1e-6 |E0| fails here
    tail = e[round(30 / 0.02), 1] * math.exp(LAMBDA_2 * 30)
    assert tail > 1e3 * e[0, 1] * math.exp(-K * 30) * math.exp(LAMBDA_2 * 30)  # the tail dominates e^{-Kt}


def test_naive_realisation_does_not_converge() -> None:
    """Ignoring the frame, the chords shrink to the singular ``L = 0`` and ``|E|`` grows instead of decaying."""
    batch = sim.simulate_batch(sim.PccSettings(mode="naive", dt=0.02, record_tips=False), K, TARGET,
                               *sim.initial_arcs(1, N), 500)
    e = batch.errors[:, 0]
    assert e[-1] > e[0]  # while e^{-K t} would be below 1e-3 |E0|
    assert batch.arrivals[0, 0] == -1
    assert batch.sigma_low[0] < SIGMA_DAMP and batch.damped[0] > 0  # J_f near singular: the damped solve took over


def test_end_shape_is_the_zigzag_of_equal_parallel_chords(exact_runs: sim.PccBatch) -> None:
    """Consensus: every global chord ``p_d / N``.  A clamped chain of equal parallel chords at angle phi
    has ``theta_i + a_i / 2 = phi`` with ``theta_1 = 0``: ``a = (2 phi, -2 phi, 2 phi, ...)`` and
    ``L = |p_d| / N (phi / sin phi)``.

    The bound: the global chords obey ``Gp' = -Lap Gp - K E (e_N - 1/N)``, so their disagreement is at
    most ``(1 - lambda_2 dt)^k (|delta_0| + K |E0| sqrt((N-1)/N) / (K - lambda_2))``; a chord off by d turns
    by at most d / |c|, and the bends propagate it: ``|da_i| <= 2 sum_{j <= i} |d beta_j|``.
    """
    dt, k = 0.02, exact_runs.ticks  # t = 38 s: (1 - lambda_2 dt)^k = 5e-7
    L, a = exact_runs.lengths[1], exact_runs.bends[1]
    L0, a0 = sim.initial_arcs(1, N)
    g0 = pcc.global_chords(L0, a0)[0]
    delta0 = np.linalg.norm(g0 - g0.mean(axis=0))
    bound = (1 - LAMBDA_2 * dt) ** k * (delta0 + K * exact_runs.errors[0, 1] * math.sqrt((N - 1) / N) / (K - LAMBDA_2))
    g = pcc.global_chords(L, a)
    c = TARGET[0] / N
    off = np.linalg.norm(g - c, axis=1)
    assert np.linalg.norm(g - g.mean(axis=0)) <= bound
    assert off.max() <= bound + exact_runs.errors[-1, 1] / N
    phi = math.atan2(TARGET[0, 1], TARGET[0, 0])
    turn = 2 * np.cumsum(off / np.linalg.norm(c))
    expected_a = 2 * phi * (-1.0) ** np.arange(N)
    assert np.all(np.abs(a - expected_a) <= turn)
    chord = np.linalg.norm(c)
    expected_L = chord * phi / math.sin(phi)
    h = phi + np.linspace(-1.0, 1.0, 101)[:, None] * turn / 2  # L = |Gp| h / sin h, h = |a| / 2 in this interval
    slope = np.abs(1 / np.sin(h) - h * np.cos(h) / np.sin(h) ** 2).max(axis=0)
    assert np.all(np.abs(L - expected_L) <= off * (h / np.sin(h)).max(axis=0) + chord * slope * turn / 2)
    assert np.abs(a - expected_a).max() > 0.0  # not trivially equal: the run ended at a finite time


def test_exact_pcc_follows_the_papers_plant() -> None:
    """Exact realisation: the same global chord ODE as the paper's plant, so the same tips and, as bends, the
    alternating sums of its chord angles (``implied_arcs``); both Euler, so they part by O(dt): halving dt
    halves the gap of the tips, of the last bends and of the largest bend of the run."""
    gaps_tip, gaps_bend, gaps_peak = [], [], []
    for dt in (0.02, 0.01):
        ticks = round(3.0 / dt)
        kin = sim.simulate_batch(sim.PccSettings(dt=dt, mode="kinematic"), K, TARGET, *sim.initial_arcs(1, N), ticks)
        ex = sim.simulate_batch(sim.PccSettings(dt=dt, mode="exact"), K, TARGET, *sim.initial_arcs(1, N), ticks)
        gaps_tip.append(np.abs(kin.tips - ex.tips).max())
        gaps_bend.append(np.abs(kin.bends - ex.bends).max())
        gaps_peak.append(abs(kin.bend_peak[0] - ex.bend_peak[0]))  # the largest |a| of any tick
    assert 1.5 < gaps_tip[0] / gaps_tip[1] < 2.5
    assert 1.5 < gaps_bend[0] / gaps_bend[1] < 2.5
    assert 1.5 < gaps_peak[0] / gaps_peak[1] < 2.5
    assert gaps_tip[1] < 0.01 * np.abs(TARGET).max()


def test_implied_arcs_invert_the_chain() -> None:
    """``implied_arcs`` of a PCC state's own chords gives that state back."""
    rng = np.random.default_rng(RNG_SEED + 20)
    L, a = _random_state(rng, 8, 7, bend=3.0)
    g = pcc.global_chords(L, a)
    beta = pcc.frame_angles(a) + a / 2  # the chord of an arc of bend a leaves at a/2
    length, bend = sim.implied_arcs(np.hypot(g[..., 0], g[..., 1]), beta)
    np.testing.assert_allclose(bend, a, rtol=0, atol=64 * EPS * 7 * 3.0)
    np.testing.assert_allclose(length, L, rtol=1e-12)
    far = sim.implied_arcs(np.ones((1, 2)), np.array([[0.5, 3.5]]))  # a_2 = 2 (3.5 - 1) = 5 < 2 pi, a_1 = 1
    np.testing.assert_allclose(far[1], [[1.0, 5.0]])
    beyond = sim.implied_arcs(np.ones((1, 2)), np.array([[0.5, 4.5]]))  # a_2 = 7 > 2 pi: no arc has it
    assert np.isinf(beyond[0][0, 1]) and np.isfinite(beyond[0][0, 0])


def test_diverged_runs_are_held_and_marked() -> None:
    """A run whose length passes ``blowup`` is stopped there and marked; the other run of the batch goes on."""
    settings = sim.PccSettings(dt=0.01, mode="exact", blowup=11.5, record_tips=False)
    targets = np.array([[[12.0, 0.0, 0.0]], [[0.8, 0.3, 0.0]]])  # one segment: the first must stretch to ~12 cm
    batch = sim.simulate_batch(settings, K, targets, *sim.initial_arcs(2, 1), 800)
    assert batch.errors[0, 0] < 11.5
    assert batch.diverged_at[0] > 0 and batch.diverged_at[1] == -1
    assert batch.length_high[0] > 11.5 and batch.arrivals[1, 0] >= 0
    held = batch.errors[batch.diverged_at[0]:, 0]
    np.testing.assert_array_equal(held, held[0])
