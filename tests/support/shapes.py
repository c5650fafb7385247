"""Shape continuity by hand, for tests: the mismatch map M, rotations, and chains built to a given shape.

Everything here is written from the definitions in segment_agent/shape.py's docstring (docs/design.md,
"Shape"), with numpy only, independent of the code under test:

* the end frame of arc i is ``H_i R_i D`` (``H_i = 2 c c^T - I`` the half-turn about the global chord,
  ``D = diag(1, -1, -1)``), so a chain is tangent-continuous when ``R_{i+1} = R_i (2 q q^T - I) D`` with
  ``q = p_i / |p_i|`` the local chord direction;
* a null motion ``omega`` moves the mismatches as ``delta_0' = omega_1`` (a clamped base) and
  ``delta_j' = omega_{j+1} - D omega_j``: ``delta' = M omega``.
"""

from __future__ import annotations

import math

import numpy as np

Array = np.ndarray
D = np.diag([1.0, -1.0, -1.0])


def rodrigues(w: Array) -> Array:
    """``exp(hat(w))`` by Rodrigues' formula, written out."""
    theta = float(np.linalg.norm(w))
    if theta == 0.0:
        return np.eye(3)
    k = np.asarray(w, dtype=float) / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K)


def rot_z(t: float) -> Array:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def half_turn(q: Array) -> Array:
    """``2 q q^T - I`` for the unit vector along ``q``."""
    u = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return 2.0 * np.outer(u, u) - np.eye(3)


def null_matrix(n: int, clamped: bool, planar: bool = False) -> Array:
    """M with ``delta' = M omega``: rows (base, if clamped; then junctions 1..n-1), columns segments 1..n.

    ``planar``: the z components only (D's z entry is -1, so ``delta_j' = omega_{j+1} + omega_j``)."""
    b = 1 if planar else 3
    eye, d = (np.eye(1), -np.eye(1)) if planar else (np.eye(3), D)
    rows = (n if clamped else n - 1)
    m = np.zeros((b * rows, b * n))
    r = 0
    if clamped:
        m[0:b, 0:b] = eye
        r = 1
    for j in range(n - 1):
        m[b * r:b * r + b, b * (j + 1):b * (j + 2)] = eye
        m[b * r:b * r + b, b * j:b * j + b] = -d
        r += 1
    return m


def continuous_frames(gp: Array, first: Array) -> tuple[Array, Array]:
    """Local chords and frames of a tangent-continuous chain whose global chords are ``gp`` (N, 3), frame 1
    being ``first``: ``R_{i+1} = R_i (2 q_i q_i^T - I) D``."""
    n = len(gp)
    R = np.empty((n, 3, 3))
    p = np.empty((n, 3))
    R[0] = first
    for i in range(n):
        p[i] = R[i].T @ gp[i]
        if i + 1 < n:
            R[i + 1] = R[i] @ half_turn(p[i]) @ D
    return p, R


def random_rotation(rng: np.random.Generator) -> Array:
    """A random rotation from QR (det +1)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q
