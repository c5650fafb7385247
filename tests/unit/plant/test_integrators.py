"""The integrators (``plant.integrators.step`` and ``stages``) against ODEs with known solutions, and their order.

* constant body rates: ``p = p0 + v t``, ``R = R0 exp(hat(omega) t)`` (both integrators are exact);
* ``p' = -k p`` (``v = -k p``, no turn): Euler gives ``(1 - k h)^n``, RK4 its stability polynomial
  ``(1 - z + z^2/2 - z^3/6 + z^4/24)^n``, ``z = k h`` (this pins RK4's stage weights);
* the closed loop (law + plant): the error halves with h for Euler and falls sixteenfold for RK4.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from concord.config import RunConfig
from concord.sim.vectorised import simulate
from plant.integrators import STAGES, stages, step

Array = np.ndarray
EPS = np.finfo(float).eps
RNG_SEED = 20240602


def _random_rotations(rng: np.random.Generator, n: int) -> Array:
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    return q * np.sign(np.linalg.det(q))[:, None, None]


def _hat(w: Array) -> Array:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _rodrigues(w: Array) -> Array:
    """exp(hat(w)), written here independently of plant.kinematics."""
    th = float(np.linalg.norm(w))
    if th == 0.0:
        return np.eye(3)
    K = _hat(w / th)
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_exact_for_constant_body_rates(integrator: str) -> None:
    """p' = v, R' = R hat(omega) with constant (v, omega): p = p0 + v t, R = R0 exp(hat(omega) t)."""
    rng = np.random.default_rng(RNG_SEED)
    n = 4
    p0 = rng.normal(size=(n, 3))
    R0 = _random_rotations(rng, n)
    v = rng.normal(size=(n, 3))
    w = rng.normal(size=(n, 3)) * 1.5
    calls: list[int] = []

    def rates(_p: Array, _R: Array, stage: int) -> tuple[Array, Array]:
        calls.append(stage)
        return v, w

    dt, steps = 0.05, 40
    p, R = p0, R0
    for _ in range(steps):
        p, R = step(integrator, p, R, dt, rates)
    assert calls == list(range(STAGES[integrator])) * steps
    T = dt * steps
    # round-off only: 40 steps of a few flops each
    np.testing.assert_allclose(p, p0 + v * T, rtol=0, atol=64 * EPS * steps)
    for i in range(n):
        np.testing.assert_allclose(R[i], R0[i] @ _rodrigues(w[i] * T), rtol=0, atol=64 * EPS * steps)


@pytest.mark.parametrize(("integrator", "polynomial"), [
    ("euler", lambda z: 1.0 - z),
    ("rk4", lambda z: 1.0 - z + z * z / 2.0 - z**3 / 6.0 + z**4 / 24.0),
])
def test_linear_decay_follows_the_stability_polynomial(integrator: str, polynomial) -> None:
    """v = -k p: one step multiplies p by the method's stability polynomial of z = k h (frames stay put)."""
    rng = np.random.default_rng(RNG_SEED + 1)
    p0 = rng.normal(size=(3, 3))
    R0 = _random_rotations(rng, 3)
    k, h, steps = 0.8, 0.1, 50

    def rates(p: Array, _R: Array, _stage: int) -> tuple[Array, Array]:
        return -k * p, np.zeros_like(p)

    p, R = p0, R0
    for _ in range(steps):
        p, R = step(integrator, p, R, h, rates)
    np.testing.assert_allclose(p, p0 * polynomial(k * h) ** steps, rtol=32 * EPS * steps, atol=0)
    np.testing.assert_array_equal(R, R0)  # exp(0) is I exactly: the frames do not move
    # and the next order: RK4's one-step error against e^{-z} is z^5/120 (Euler's z^2/2)
    z = k * h
    lead = z**5 / 120.0 if integrator == "rk4" else z * z / 2.0
    assert abs(polynomial(z) - math.exp(-z)) == pytest.approx(lead, rel=z)


def test_stages_yield_each_evaluation_and_return_the_step() -> None:
    """``stages`` is ``step`` unrolled: it yields (p, R, stage) for stages 0..3 and returns the stepped state."""
    rng = np.random.default_rng(RNG_SEED + 2)
    p0, R0 = rng.normal(size=(2, 3)), _random_rotations(rng, 2)

    def rates(p: Array, R: Array, stage: int) -> tuple[Array, Array]:
        return np.cos(p) + stage, np.sin(R[:, 0, :])  # state-dependent, so every stage's input matters

    run = stages("rk4", p0, R0, 0.1)
    seen = []
    evaluation = next(run)
    while True:
        seen.append(evaluation[2])
        assert evaluation[0].shape == (2, 3) and evaluation[1].shape == (2, 3, 3)
        try:
            evaluation = run.send(rates(*evaluation))
        except StopIteration as done:
            p, R = done.value
            break
    assert seen == [0, 1, 2, 3]
    want_p, want_R = step("rk4", p0, R0, 0.1, rates)
    np.testing.assert_array_equal(p, want_p)
    np.testing.assert_array_equal(R, want_R)
    first = next(stages("euler", p0, R0, 0.1))
    assert first[2] == 0 and first[0] is p0 and first[1] is R0  # the first evaluation is at the state itself


def test_unknown_integrator_is_named() -> None:
    with pytest.raises(ValueError, match="unknown integrator 'midpoint'"):
        stages("midpoint", np.zeros((1, 3)), np.eye(3)[None], 0.1)


# ---------------------------------------------------------------- order on the closed loop


def _closed_loop_state(integrator: str, dt: float, duration: float = 2.0) -> Array:
    cfg = RunConfig(integrator=integrator, dt=dt, duration=duration, shape="free")  # the paper's law, one integrator
    res = simulate(cfg, cfg.waypoints(), record_chords=False, snapshots=2)
    return np.concatenate((res.p_final.ravel(), res.R_final.ravel()))


def _observed_order(integrator: str, dt: float, ref_dt: float) -> float:
    """log2 of the error ratio between steps dt and dt/2, against RK4 at ``ref_dt`` (whose error is far below)."""
    ref = _closed_loop_state("rk4", ref_dt)
    e1 = np.abs(_closed_loop_state(integrator, dt) - ref).max()
    e2 = np.abs(_closed_loop_state(integrator, dt / 2) - ref).max()
    assert e2 > 1e3 * EPS  # far above round-off: the ratio measures the method
    return math.log2(e1 / e2)


@pytest.mark.parametrize(("integrator", "dt", "ref_dt", "order"), [("rk4", 0.1, 0.1 / 8, 4), ("euler", 0.02, 0.02, 1)])
def test_order_on_the_closed_loop(integrator: str, dt: float, ref_dt: float, order: int) -> None:
    """Halving h divides the error by 2^order: the observed order is the method's (to O(h) in the exponent).

    The reference's own error is small against the finer run's: RK4 at dt/8 has (1/8)^4 = 1/4096 of RK4's
    error at dt (1/256 of it at dt/2); RK4 at Euler's step is O(h^4) against Euler's O(h).
    """
    assert abs(_observed_order(integrator, dt, ref_dt) - order) < 0.5


def test_rk4_is_fourth_order_on_non_commuting_rates() -> None:
    """``R' = hat(a) R + R hat(b)`` (a fixed spatial rate a and body rate b) has the solution
    ``R(t) = exp(hat(a) t) R0 exp(hat(b) t)``; its body rate ``R^T R' = hat(R^T a + b)`` turns with the frame,
    so the stages' rotation vectors do not commute with their rates and RKMK4 needs ``dexp^{-1}`` to its
    ``sigma x (sigma x w) / 12`` term to stay fourth order (without it, or with any term wrong, the order falls
    to 2 or 3).  Halving h divides the error at T = 1 by 2^4, to within 1/2 in the observed order."""
    rng = np.random.default_rng(RNG_SEED + 3)
    n = 3
    a, b = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    p0, R0 = rng.normal(size=(n, 3)), _random_rotations(rng, n)

    def rates(_p: Array, R: Array, _stage: int) -> tuple[Array, Array]:
        return np.zeros((n, 3)), np.einsum("nji,nj->ni", R, a) + b  # body rate R^T a + b

    T = 1.0
    exact = np.stack([_rodrigues(a[i] * T) @ R0[i] @ _rodrigues(b[i] * T) for i in range(n)])
    errors = []
    for h in (0.1, 0.05):
        p, R = p0, R0
        for _ in range(round(T / h)):
            p, R = step("rk4", p, R, h, rates)
        np.testing.assert_array_equal(p, p0)  # no chord rate: the chords do not move
        errors.append(float(np.abs(R - exact).max()))
    assert errors[1] > 1e3 * EPS  # far above round-off: the ratio measures the method
    assert abs(math.log2(errors[0] / errors[1]) - 4) < 0.5, errors
