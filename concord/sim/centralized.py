"""The centralized baseline: resolved-rate control with the stacked tip Jacobian's pseudo-inverse."""

from __future__ import annotations

import numpy as np

from plant.kinematics import hat

Array = np.ndarray


def tip_jacobian(p: Array, R: Array) -> Array:
    """``d tip / d qdot`` for ``qdot = (v_1, omega_1, ..., v_N, omega_N)``: blocks ``R_i G_i``, shape (3, 6N).

    ``d(R_i p_i)/dt = R_i (v_i + omega_i x p_i) = R_i [I, -hat(p_i)] (v_i, omega_i)``.
    """
    blocks = np.concatenate((R, -R @ hat(p)), axis=2)  # (N, 3, 6)
    return blocks.transpose(1, 0, 2).reshape(3, -1)


def centralized_rates(p: Array, R: Array, error: Array, gain: float) -> tuple[Array, Array]:
    """``qdot = J^+ (-K E)``: the minimum-norm rates that give ``Edot = -K E``."""
    qdot = np.linalg.pinv(tip_jacobian(p, R)) @ (-gain * error)
    q = qdot.reshape(-1, 6)
    return q[:, :3], q[:, 3:]
