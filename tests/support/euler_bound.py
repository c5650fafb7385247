"""An Euler run of the paper's plant and, per tick, a bound on how far its tip error leaves the discrete law's.

A Lie-Euler step moves chord i to ``R exp(hat(w h)) (p + v h) = R p + h R u + R r`` (``u = v + w x p``,
``r = h^2 w x v + (exp(hat(w h)) - I - hat(w h)) (p + v h)``), and the law makes ``sum_i R_i u_i = -K E`` (the
consensus terms cancel; a null turn after it moves no global chord).  So ``E_{k+1} = (1 - K h) E_k + d_k`` with
``|d_k| <= sum_i h^2 |w||v| + (e^{|w| h} - 1 - |w| h)(|p| + |v| h)``, and ``E_k - (1 - K h)^k E_0 =
sum_j (1 - K h)^{k-1-j} d_j``; plus round-off, an ulp of each chord per step.  Used by
tests/unit/concord/test_theory.py and tests/system/test_theory_figures.py.
"""

from __future__ import annotations

import numpy as np

from concord.config import RunConfig
from concord.sim.vectorised import Rates, SimResult, simulate

EPS = np.finfo(float).eps


def euler_run_with_bound(cfg: RunConfig) -> tuple[SimResult, np.ndarray]:
    """An Euler run of ``cfg``, and per tick the bound on ``|E_k - (1 - K h)^k E_0|`` from the step's own rates."""
    rec: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def wrap(rates: Rates, _switcher: object) -> Rates:  # the simulation's own rates, recorded
        def recorded(p: np.ndarray, R: np.ndarray, stage: int) -> tuple[np.ndarray, np.ndarray]:
            v, w = rates(p, R, stage)
            rec.append((p.copy(), np.array(v), np.array(w)))
            return v, w
        return recorded

    res = simulate(cfg, cfg.waypoints(), snapshots=2, wrap_rates=wrap)
    assert len(rec) == cfg.ticks  # one evaluation a step
    h, q = cfg.dt, 1.0 - cfg.gain * cfg.dt
    bound = np.zeros(cfg.ticks + 1)
    for k, (p, v, w) in enumerate(rec):
        wn, vn, pn = (np.linalg.norm(x, axis=1) for x in (w, v, p))
        step = float(np.sum(h * h * wn * vn + (np.expm1(wn * h) - wn * h) * (pn + vn * h)) + 4 * EPS * pn.sum())
        bound[k + 1] = q * bound[k] + step
    return res, bound
