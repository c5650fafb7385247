"""The closed-loop chord dynamics in closed form, computed independently of the code under test.

With ``G G^+ = I`` (eq. 4) every global chord moves as ``d(Gp_i)/dt = R_i u_i``, and eq. 3 with the leader's
term (eq. 6) makes that linear in the chords ``X`` (rows ``Gp_i``):

    dX/dt = -L X - K e_N (1^T X - p_d),

``L`` the path graph's Laplacian.  With ``Y = X - p_d / N`` this is ``dY/dt = -A Y``, ``A = L + K e_N 1^T``,
whose eigenvalues are ``K`` (left eigenvector 1: the tip error, eq. 24-26) and the non-zero ones of ``L``,
``2 - 2 cos(k pi / N)`` (eq. 33).  So ``Y(t) = V e^{-Lambda t} V^{-1} Y(0)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Array = np.ndarray


def path_laplacian(n: int) -> Array:
    """The Laplacian of the path graph 1 - 2 - ... - n (each segment talks to its two neighbours)."""
    lap = 2.0 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    lap[0, 0] = lap[-1, -1] = 1.0
    return lap


def path_eigenvalues(n: int) -> Array:
    """``2 - 2 cos(k pi / n)``, k = 0 .. n-1 (ascending)."""
    return np.array([2.0 - 2.0 * math.cos(k * math.pi / n) for k in range(n)])


@dataclass
class ChordModes:
    """``Y(t) = sum_k v_k c_k^T e^{-mu_k t}``: the closed-loop modes of one run's start."""

    rates: Array  # (N,) mu_k
    vectors: Array  # (N, N) columns v_k
    coefficients: Array  # (N, 3) rows c_k
    target: Array  # (3,) p_d

    def chords(self, t: Array) -> Array:
        """``X(t)`` (T, N, 3): the global chords of the exact solution at times ``t``."""
        decay = np.exp(-np.outer(np.asarray(t, dtype=float), self.rates))  # (T, N)
        y = np.einsum("ik,tk,kc->tic", self.vectors, decay, self.coefficients)
        return self.target / len(self.rates) + y

    def mode(self, k: int, t: Array) -> Array:
        """The part of ``Y(t)`` in mode ``k`` alone, (T, N, 3)."""
        decay = np.exp(-np.asarray(t, dtype=float) * self.rates[k])
        return np.einsum("i,t,c->tic", self.vectors[:, k], decay, self.coefficients[k])


def chord_modes(x0: Array, target: Array, gain: float) -> ChordModes:
    """The modes of ``dY/dt = -A Y`` from the start ``X(0) = x0`` (N, 3); real eigenpairs of A, ascending."""
    n = len(x0)
    a = path_laplacian(n) + gain * np.outer(np.eye(n)[-1], np.ones(n))
    rates, vectors = np.linalg.eig(a)
    assert np.abs(rates.imag).max() == 0.0 and np.abs(vectors.imag).max() == 0.0
    order = np.argsort(rates.real)
    rates, vectors = rates.real[order], vectors.real[:, order]
    coefficients = np.linalg.solve(vectors, x0 - np.asarray(target) / n)
    return ChordModes(rates, vectors, coefficients, np.asarray(target, dtype=float))
