"""Lockstep guarantee: the vectorised law and plant equal the per-segment ones bit for bit.

(1) ``chain_rates`` (eq. 3-4 for the whole chain) equals ``segment_command``
    called per segment on that segment's local data only, including dead
    segments (a dead neighbour is passed as ``None``).
(2) ``concord.sim.simulate`` equals a slow reference loop that runs the law
    segment by segment and integrates with ``plant.integrators``.

(3) with the component-major fast paths switched off (``COMPONENT_MIN`` set
    out of reach) the simulation runs the plain broadcasting code, i.e. the
    original formulas; the fast paths must give the same bits.

Equality is on the bytes of the float64 arrays (so even the sign of a zero
counts), not ``allclose``.  Sizes cover both the small-batch and the
component-major large-batch code paths of the kinematics and the law.
"""

from __future__ import annotations

import numpy as np
import pytest

import plant.integrators
import plant.kinematics
import segment_agent.law
from concord.config import make_config
from concord.sim.vectorised import simulate
from plant.integrators import step
from plant.kinematics import exp_so3, initial_state, matmul, matTmul, relative_rotations, tip_position
from segment_agent.law import NeighbourMsg, chain_rates, segment_command
from segment_agent.local_law import segment_command_floats
from tip_leader.law import Switcher, leader_term, tip_error

Array = np.ndarray

BIG = plant.kinematics.COMPONENT_MIN  # from here on chains take the component-major path
assert segment_agent.law.COMPONENT_MIN == BIG
# Small chains take the plain broadcasting path; the last two the component-major path.
SIZES = [1, 2, 7, BIG, BIG + 75]


def _same(a: Array, b: Array) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


def _random_rotations(rng: np.random.Generator, n: int) -> Array:
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    return q * np.sign(np.linalg.det(q))[:, None, None]


def _per_segment_rates(
    p: Array, rel: Array, term: Array | None, live: Array, term_index: int
) -> tuple[list[Array | None], list[Array | None]]:
    """Eq. 3-4 segment by segment, each from its own ``p_i``, ``rel_i`` and its live neighbours' messages."""
    n = len(p)
    vs: list[Array | None] = []
    ws: list[Array | None] = []
    for i in range(n):
        if not live[i]:
            vs.append(None)
            ws.append(None)
            continue
        prev = NeighbourMsg(p[i - 1].copy(), rel[i - 1].copy()) if i > 0 and live[i - 1] else None
        nxt = NeighbourMsg(p[i + 1].copy(), rel[i + 1].copy()) if i + 1 < n and live[i + 1] else None
        lead = term if i == term_index else None
        v, w = segment_command(p[i].copy(), rel[i].copy(), prev, nxt, lead)
        vs.append(v)
        ws.append(w)
    return vs, ws


def _random_chain(rng: np.random.Generator, n: int) -> tuple[Array, Array, Array]:
    p = rng.normal(size=(n, 3)) * rng.uniform(0.1, 2.0, size=(n, 1))
    R = _random_rotations(rng, n)
    term = leader_term(R[-1], rng.normal(size=3), 0.764)
    return p, R, term


@pytest.mark.parametrize("n", SIZES)
def test_chain_rates_equal_segment_command_all_live(n: int) -> None:
    rng = np.random.default_rng(1000 + n)
    for _ in range(3):
        p, R, term = _random_chain(rng, n)
        rel = relative_rotations(R)
        v, w = chain_rates(p, rel, term)
        vs, ws = _per_segment_rates(p, rel, term, np.ones(n, dtype=bool), n - 1)
        for i in range(n):
            assert _same(v[i], vs[i]), i
            assert _same(w[i], ws[i]), i


@pytest.mark.parametrize("n", SIZES)
def test_chain_rates_equal_segment_command_with_dead_segments(n: int) -> None:
    rng = np.random.default_rng(2000 + n)
    for trial in range(4):
        p, R, term = _random_chain(rng, n)
        rel = relative_rotations(R)
        live = rng.random(n) > 0.3
        if trial == 0:
            live[-1] = False  # the end segment is dead: the leader term goes to the last live one
        if not live.any():
            live[0] = True
        k = int(np.flatnonzero(live)[-1])
        v, w = chain_rates(p, rel, term, live=live, term_index=k)
        vs, ws = _per_segment_rates(p, rel, term, live, k)
        for i in range(n):
            if live[i]:
                assert _same(v[i], vs[i]), i
                assert _same(w[i], ws[i]), i
            else:
                assert not np.any(v[i]) and not np.any(w[i]), i


@pytest.mark.parametrize("magnitude", [1e-300, 1e-8, 1.0, 1e3, 1e120, 1e200], ids=lambda m: f"{m:g}")
def test_float_law_equals_numpy_law(magnitude: float) -> None:
    """The agents' plain-float law gives segment_command's bits, for every mix of neighbours and term.

    The magnitudes reach underflow and overflow (inf, then nan), whose bits must agree too.
    """
    rng = np.random.default_rng(int(-np.log10(magnitude) * 7) % 2**31)
    for trial in range(40):
        p, R, term = _random_chain(rng, 3)
        p = p * magnitude * rng.uniform(0.5, 2.0)
        rel = relative_rotations(R)
        term = term * magnitude
        for mask in range(8):
            has_prev, has_next, has_term = mask & 1, mask & 2, mask & 4
            prev = NeighbourMsg(p[0].copy(), rel[0].copy()) if has_prev else None
            nxt = NeighbourMsg(p[2].copy(), rel[2].copy()) if has_next else None
            lead = term if has_term else None
            with np.errstate(all="ignore"):  # overflow is part of the comparison
                v, w = segment_command(p[1].copy(), rel[1].copy(), prev, nxt, lead)
            fv, fw = segment_command_floats(
                p[1].tolist(), rel[1].reshape(9).tolist(),
                (p[0].tolist(), rel[0].reshape(9).tolist()) if has_prev else None,
                (p[2].tolist(), rel[2].reshape(9).tolist()) if has_next else None,
                term.tolist() if has_term else None,
            )
            assert _same(v, fv), (trial, mask)
            assert _same(w, fw), (trial, mask)
            assert all(type(x) is float for x in fv + fw)


@pytest.mark.parametrize("scales", [(0.0, 1e-8, 1e-3, 1.0), (1e-9,), (0.5,)], ids=["mixed", "tiny", "large"])
@pytest.mark.parametrize("n", SIZES)
def test_plant_batch_equals_per_segment(n: int, scales: tuple[float, ...]) -> None:
    """exp_so3 (small-angle series, Rodrigues, or both), matmul and the relative rotations: chain == per segment."""
    rng = np.random.default_rng(3000 + n)
    R = _random_rotations(rng, n)
    w = rng.normal(size=(n, 3)) * rng.choice(scales, size=(n, 1))
    if n > 1:
        w[0, :2] = 0.0  # planar: exact zeros in x and y
    E = exp_so3(w)
    RE = matmul(R, E)
    rel = relative_rotations(R)
    for i in range(n):
        assert _same(E[i], exp_so3(w[i].copy())), i
        assert _same(RE[i], matmul(R[i].copy(), E[i].copy())), i
        want = R[0] if i == 0 else matTmul(R[i - 1].copy(), R[i].copy())
        assert _same(rel[i], want), i


def _reference_run(
    n: int, waypoints: Array, gain: float, gamma: float, dt: float, ticks: int, integrator: str
) -> tuple[Array, Array, Array]:
    """The slow loop: leader (eq. 5-9), law per segment (eq. 3-4), plant per segment (Euler) or per chain (RK4)."""
    p, R = initial_state(n, 1.0, 0.3)
    switcher = Switcher(waypoints, gamma)
    tips = np.empty((ticks + 1, 3))
    live = np.ones(n, dtype=bool)

    def rates(pp: Array, RR: Array, stage: int) -> tuple[Array, Array]:
        tip = tip_position(pp, RR)
        if stage == 0:
            switcher.update(tip)
        term = leader_term(RR[-1], tip_error(tip, switcher.target), gain)
        rel = np.array([RR[0]] + [matTmul(RR[i - 1].copy(), RR[i].copy()) for i in range(1, n)])
        vs, ws = _per_segment_rates(pp, rel, term, live, n - 1)
        return np.array(vs), np.array(ws)

    for k in range(ticks + 1):
        tips[k] = tip_position(p, R)
        if k == ticks:
            break
        if integrator == "euler":
            v, w = rates(p, R, 0)
            rows = [step("euler", p[i].copy(), R[i].copy(), dt, lambda *_, vi=v[i], wi=w[i]: (vi, wi)) for i in range(n)]
            p = np.array([r[0] for r in rows])
            R = np.array([r[1] for r in rows])
        else:
            p, R = step("rk4", p, R, dt, rates)
    return tips, p, R


@pytest.mark.parametrize(
    ("n", "integrator", "waypoints"),
    [
        (5, "euler", [[-1.5, 3.5, 0.0]]),  # the paper's planar regulation case
        (7, "euler", [[-2.0, 3.0, 1.5], [-1.0, 4.0, 1.0], [0.0, 4.0, 2.0]]),  # 3D, switching waypoints
        (BIG + 3, "euler", [[10.0, 30.0, 5.0], [12.0, 28.0, 6.0]]),
        (7, "rk4", [[-2.0, 3.0, 1.5], [-1.0, 4.0, 1.0]]),
        (BIG, "rk4", [[10.0, 20.0, 5.0]]),
    ],
)
def test_sim_equals_reference_loop(n: int, integrator: str, waypoints: list[list[float]]) -> None:
    wp = np.array(waypoints, dtype=float)
    ticks = 150 if n < BIG else 40
    cfg = make_config(
        None,
        {"segments": n, "gain": 4.0, "gamma": 0.2, "dt": 0.01, "duration": ticks * 0.01, "integrator": integrator,
         "target": waypoints[0]},
    )
    res = simulate(cfg, wp, record_chords=False, snapshots=2)
    tips, p, R = _reference_run(n, wp, cfg.gain, cfg.gamma, cfg.dt, ticks, integrator)
    assert _same(res.tips, tips)
    assert _same(res.p_final, p)
    assert _same(res.R_final, R)


@pytest.mark.parametrize(("n", "integrator"), [(BIG, "euler"), (3 * BIG + 5, "euler"), (BIG + 1, "rk4")])
def test_fast_paths_equal_plain_formulas(n: int, integrator: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The whole simulation with and without the component-major paths: the same bits."""
    wp = np.array([[0.3 * n, 0.5 * n, 0.2 * n], [0.3 * n, 0.4 * n, 0.3 * n]])
    cfg = make_config(
        None, {"segments": n, "gain": 2.0, "gamma": 0.5, "dt": 0.01, "duration": 0.6, "integrator": integrator,
               "target": wp[0].tolist()},
    )
    fast = simulate(cfg, wp, record_chords=True, snapshots=2)
    for module in (plant.kinematics, plant.integrators, segment_agent.law):
        monkeypatch.setattr(module, "COMPONENT_MIN", 10**18)
    plain = simulate(cfg, wp, record_chords=True, snapshots=2)
    assert _same(fast.tips, plain.tips)
    assert _same(fast.p_global, plain.p_global)
    assert _same(fast.p_final, plain.p_final)
    assert _same(fast.R_final, plain.R_final)


@pytest.mark.parametrize("magnitude", [1e-300, 1e-6, 1.0, 1e150, 1e300])
def test_leader_floats_equal_numpy_leader(magnitude: float) -> None:
    """The leader process's plain-float eq. 5-6 and |E| give the numpy law's bits (overflow included)."""
    from tip_leader.law import error_norm, error_norm_floats, leader_term_floats, tip_error_floats

    rng = np.random.default_rng(int(np.log10(magnitude)) % 2**31)
    for _ in range(50):
        tip, target = rng.normal(size=3) * magnitude, rng.normal(size=3) * magnitude
        R_end = _random_rotations(rng, 1)[0]
        gain = float(rng.uniform(0.01, 2.0))
        with np.errstate(all="ignore"):
            error = tip_error(tip, target)
            u, norm = leader_term(R_end, error, gain), error_norm(error)
        fe = tip_error_floats(tip.tolist(), target.tolist())
        assert _same(error, fe)
        assert _same(u, leader_term_floats(R_end.reshape(9).tolist(), fe, gain))
        assert _same(np.float64(norm), np.float64(error_norm_floats(fe)))


def test_switcher_takes_floats_and_arrays_alike() -> None:
    """Eq. 7-9's switch sees the same |E| from a tip as an array (the simulation) or as floats (the leader)."""
    waypoints = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for tip in ([1.0, 0.005, 0.0], np.array([1.0, 0.005, 0.0])):
        sw = Switcher(waypoints, 0.01)
        assert sw.update(tip) and (sw.active, sw.reached) == (1, 1)
        assert not sw.update(tip)
