"""Deterministic integrators for the segment states ``(p_i, R_i)``.

The plant integrates ``p_i += v_i dt`` and ``R_i <- R_i exp(hat(omega_i) dt)``
(body angular velocity).  ``rates(p, R, stage)`` returns ``(v, omega)`` for
every segment; ``stage`` numbers the evaluations within one step so that a
distributed plant can run one bus round per evaluation.
"""

from __future__ import annotations

from collections.abc import Callable, Generator

import numpy as np

from plant.kinematics import COMPONENT_MIN, cross, exp_so3, matmul, vec_buffer

Array = np.ndarray
Rates = Callable[[Array, Array, int], tuple[Array, Array]]
Stages = Generator[tuple[Array, Array, int], tuple[Array, Array], tuple[Array, Array]]

STAGES = {"euler": 1, "rk4": 4}


def add_scaled(p: Array, c: float, v: Array) -> Array:
    """``p + c v`` elementwise; a chain comes out component-major, as ``plant.kinematics`` lays chains out."""
    n = p.shape[0] if p.ndim == 2 else 0
    if n < COMPONENT_MIN or v.shape != p.shape or p.dtype != np.float64 or v.dtype != np.float64:
        return p + c * v
    out = vec_buffer(n)
    np.multiply(c, v, out=out)
    np.add(p, out, out=out)
    return out


def euler_stages(p: Array, R: Array, dt: float) -> Stages:
    """Explicit Euler on ``R^3 x SO(3)`` (Lie-Euler for the frames): ``p += v dt``, ``R <- R exp(hat(w) dt)``."""
    v, w = yield p, R, 0
    return add_scaled(p, dt, v), matmul(R, exp_so3(w * dt))


def dexp_inv(sigma: Array, w: Array) -> Array:
    """Right-trivialised ``dexp^{-1}``, truncated as fourth order needs it.

    With ``R = R0 exp(hat(sigma))`` and ``R^T Rdot = hat(w)``,
    ``sigmadot = w + sigma x w / 2 + sigma x (sigma x w) / 12 + O(|sigma|^4)``.
    """
    sw = cross(sigma, w)
    return w + 0.5 * sw + cross(sigma, sw) / 12.0


def rk4_stages(p: Array, R: Array, dt: float) -> Stages:
    """Classical RK4 in Munthe-Kaas form (RKMK4) for the frames."""
    v1, w1 = yield p, R, 0
    s1 = w1
    sig = 0.5 * dt * s1
    v2, w2 = yield add_scaled(p, 0.5 * dt, v1), matmul(R, exp_so3(sig)), 1
    s2 = dexp_inv(sig, w2)
    sig = 0.5 * dt * s2
    v3, w3 = yield add_scaled(p, 0.5 * dt, v2), matmul(R, exp_so3(sig)), 2
    s3 = dexp_inv(sig, w3)
    sig = dt * s3
    v4, w4 = yield add_scaled(p, dt, v3), matmul(R, exp_so3(sig)), 3
    s4 = dexp_inv(sig, w4)
    p_next = add_scaled(p, dt / 6.0, v1 + 2.0 * v2 + 2.0 * v3 + v4)
    sig = (dt / 6.0) * (s1 + 2.0 * s2 + 2.0 * s3 + s4)
    return p_next, matmul(R, exp_so3(sig))


STAGED = {"euler": euler_stages, "rk4": rk4_stages}


def stages(integrator: str, p: Array, R: Array, dt: float) -> Stages:
    """One step of the named integrator (``euler`` or ``rk4``) as a generator: it yields each evaluation's
    ``(p, R, stage)``, takes that evaluation's rates ``(v, omega)``, and returns the stepped ``(p, R)``.

    A distributed plant runs one bus round per evaluation between two of its ``send`` calls.
    """
    try:
        return STAGED[integrator](p, R, dt)
    except KeyError:
        raise ValueError(f"unknown integrator {integrator!r}") from None


def step(integrator: str, p: Array, R: Array, dt: float, rates: Rates) -> tuple[Array, Array]:
    """One step of the named integrator, the rates of each evaluation from ``rates(p, R, stage)``."""
    run = stages(integrator, p, R, dt)
    evaluation = next(run)
    while True:
        try:
            evaluation = run.send(rates(*evaluation))
        except StopIteration as finished:
            return finished.value
