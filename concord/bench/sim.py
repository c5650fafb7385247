"""``concord bench sim``: throughput of the simulation, cost of the law, decentralized vs centralized.

Four measurements, each the best of a few repeats (wall clock, ``time.perf_counter``):

* segment-steps per second of ``concord.sim.simulate`` (Euler, ``record_chords=False``)
  at N = 15, 1 000 and 10 000, each run long enough to last about a second: the paper's law
  alone (free shapes), which the target is for, and at N = 15 and 1 000 with continuous shapes
  (the default), whose shape term each segment works out in Python on floats, as its agent does;
* the per-segment cost of the law (eq. 3-4): ``chain_rates`` over N segments divided by N,
  at N = 15, 100, 1 000, 10 000, one ``segment_command`` call (numpy) and one
  ``segment_command_floats`` call (what one agent runs), and one whole agent round in
  process (its sense and two neighbours' states decoded, the law, its state and command
  encoded; the bus replaced by no-op publishers);
* the codec: a sense, a state and a command encoded and decoded (``bus_config/wire/codec.py``: decoding
  validates);
* the cost of one control step, decentralized (leader term eq. 6 + ``chain_rates``) against
  the centralized resolved-rate baseline (``centralized_rates``, pseudo-inverse of the 3 x 6N
  tip Jacobian), timed side by side in one interleaved loop.

``quick`` shrinks durations, repeats and the largest centralized size for a smoke run.
"""

from __future__ import annotations

import gc
import math
import os
import platform
import time
from collections.abc import Callable

import numpy as np

from bus_config import defaults as D
from concord.config import make_config
from concord.sim.centralized import centralized_rates
from concord.sim.vectorised import simulate
from plant.kinematics import relative_rotations, tip_position, vec_buffer
from segment_agent.law import NeighbourMsg, chain_rates, segment_command
from segment_agent.local_law import segment_command_floats
from tip_leader.law import leader_term, tip_error

Array = np.ndarray

SIM_SIZES = (15, 1_000, 10_000)
CONTINUOUS_SIZES = (15, 1_000)
LAW_SIZES = (15, 100, 1_000, 10_000)
CONTROL_SIZES = (5, 15, 50, 200, 1_000)
SIM_TARGET = 10_000_000.0  # segment-steps/s at N = 10 000
FLAT_LIMIT = 1.5  # per-segment law cost at the largest N may be at most this times the cost at N = 1 000
TARGET = [-1.5, 3.5, 1.0]  # cm; 3D, so every component of the law is exercised


def bench_sim(quick: bool = False) -> dict:
    """Run the three measurements; return a JSON-ready dict with the numbers and the targets met."""
    sim_seconds, repeats = (0.12, 1) if quick else (1.0, 3)
    law_seconds = 0.02 if quick else 0.2
    control_sizes = CONTROL_SIZES[:-1] if quick else CONTROL_SIZES
    sim = [_sim_throughput(n, sim_seconds, repeats) for n in SIM_SIZES]
    sim_continuous = [_sim_throughput(n, sim_seconds, repeats, shape="continuous") for n in CONTINUOUS_SIZES]
    law = [_law_cost(n, law_seconds, 3 if quick else 5) for n in LAW_SIZES]
    command_us = _segment_command_cost(law_seconds, 3 if quick else 5)
    floats_us = _segment_command_floats_cost(law_seconds, 3 if quick else 5)
    round_us = _agent_round_cost(law_seconds, 3 if quick else 5)
    codec_us = _codec_costs(law_seconds, 3 if quick else 5)
    control = [_control_step(n, law_seconds, 3 if quick else 5) for n in control_sizes]
    big = next(r for r in sim if r["segments"] == 10_000)
    base = next(r for r in law if r["segments"] == 1_000)
    top = law[-1]
    ratio = top["per_segment_ns"] / base["per_segment_ns"]
    return {
        "benchmark": "sim",
        "quick": quick,
        "environment": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "machine": platform.machine(),
            "cpus": os.cpu_count(),
        },
        "sim": sim,
        "sim_continuous": sim_continuous,
        "law": law,
        "segment_command_us": command_us,
        "segment_command_floats_us": floats_us,
        "agent_round_us": round_us,
        "codec_us": codec_us,
        "control_step": control,
        "targets": {
            "sim_segment_steps_per_s_at_10000": {
                "target": SIM_TARGET,
                "measured": big["segment_steps_per_s"],
                "met": bool(big["segment_steps_per_s"] >= SIM_TARGET),
            },
            "law_per_segment_cost_flat": {
                "largest_segments": top["segments"],
                "per_segment_ns_at_1000": base["per_segment_ns"],
                "per_segment_ns_at_largest": top["per_segment_ns"],
                "ratio_largest_vs_1000": ratio,
                "limit": FLAT_LIMIT,
                "met": bool(ratio <= FLAT_LIMIT),
            },
        },
    }


def format_bench(result: dict) -> str:
    """The human-readable tables of a ``bench_sim`` result."""
    lines = ["simulation (Euler, no chord recording)"]
    lines.append(f"  {'N':>7} {'shapes':>11} {'ticks':>7} {'seconds':>8} {'segment-steps/s':>16}")
    for r in result["sim"] + result["sim_continuous"]:
        lines.append(f"  {r['segments']:>7} {r['shape']:>11} {r['ticks']:>7} {r['seconds']:>8.3f}"
                     f" {r['segment_steps_per_s']:>16.4g}")
    lines.append("law (eq. 3-4), chain_rates over the whole chain")
    lines.append(f"  {'N':>7} {'per call us':>12} {'per segment ns':>15}")
    for r in result["law"]:
        lines.append(f"  {r['segments']:>7} {r['call_us']:>12.2f} {r['per_segment_ns']:>15.1f}")
    lines.append(f"  segment_command (one segment, numpy): {result['segment_command_us']:.2f} us per call")
    floats_us = result["segment_command_floats_us"]
    lines.append(f"  segment_command_floats (one segment, what an agent runs): {floats_us:.2f} us per call")
    lines.append(f"  one agent round in process (decode sense + 2 states, law, encode state + cmd):"
                 f" {result['agent_round_us']:.1f} us")
    codec_us = result["codec_us"]
    lines.append("  the codec, us per message (bus_config/wire/codec.py): "
                 + ", ".join(f"{what} {codec_us[what]:.2f}" for what in codec_us))
    lines.append("control step: decentralized (leader term + chain_rates) vs centralized (J^+, J is 3 x 6N)")
    lines.append(f"  {'N':>7} {'decentral us':>13} {'central us':>11} {'central/decentral':>18}")
    for r in result["control_step"]:
        lines.append(
            f"  {r['segments']:>7} {r['decentralized_us']:>13.2f} {r['centralized_us']:>11.2f} {r['ratio']:>18.2f}"
        )
    t_sim = result["targets"]["sim_segment_steps_per_s_at_10000"]
    t_law = result["targets"]["law_per_segment_cost_flat"]
    lines.append("targets")
    lines.append(
        f"  >= {t_sim['target']:.3g} segment-steps/s at N = 10000: measured {t_sim['measured']:.4g}"
        f"  {'MET' if t_sim['met'] else 'MISSED'}"
    )
    lines.append(
        f"  law cost per segment flat: N = {t_law['largest_segments']} vs N = 1000,"
        f" ratio {t_law['ratio_largest_vs_1000']:.3f} (limit {t_law['limit']:g})  {'MET' if t_law['met'] else 'MISSED'}"
    )
    return "\n".join(lines)


# ---------------------------------------------------------------- measurements


def _best_of(fn: Callable[[], object], number: int, repeats: int) -> float:
    """Best time of ``repeats`` batches of ``number`` calls, seconds per call; GC paused."""
    best = math.inf
    enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            best = min(best, (time.perf_counter() - t0) / number)
    finally:
        if enabled:
            gc.enable()
    return best


def _calls_for(fn: Callable[[], object], seconds: float) -> int:
    """How many calls of ``fn`` take about ``seconds`` (one call to warm up, one to time)."""
    fn()
    t0 = time.perf_counter()
    fn()
    one = max(time.perf_counter() - t0, 1e-7)
    return max(1, int(seconds / one))


def _sim_throughput(n: int, seconds: float, repeats: int, shape: str = "free") -> dict:
    """Segment-steps/s of ``simulate`` at N segments with ``shape`` shapes, a run of about ``seconds``."""
    dt = 0.01

    def run(ticks: int) -> float:
        cfg = make_config(None, {"segments": n, "dt": dt, "duration": ticks * dt, "gain": D.GAIN, "target": TARGET,
                                 "shape": shape})
        wp = cfg.waypoints()
        gc.collect()
        t0 = time.perf_counter()
        simulate(cfg, wp, record_chords=False, snapshots=2)
        return time.perf_counter() - t0

    probe = 20
    per_tick = min(run(probe), run(probe)) / probe  # the first run also warms up
    ticks = max(probe, int(seconds / per_tick))
    first = run(ticks)
    if not 0.7 * seconds <= first <= 1.3 * seconds:  # the probe was off (start-up, a busy machine): rescale
        ticks = max(probe, int(ticks * seconds / first))
        first = run(ticks)
    best = min([first] + [run(ticks) for _ in range(repeats - 1)])
    return {"segments": n, "shape": shape, "ticks": ticks, "seconds": best, "segment_steps_per_s": n * ticks / best}


def _random_chain(n: int, seed: int) -> tuple[Array, Array]:
    """A random 3D chain: chords of 0.5-1.5 cm, orientations from QR of Gaussian matrices."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p *= rng.uniform(0.5, 1.5, size=(n, 1)) / np.linalg.norm(p, axis=1, keepdims=True)
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    R = q * np.sign(np.linalg.det(q))[:, None, None]
    held = vec_buffer(n)  # the layout the simulation holds chains in (each component contiguous)
    held[:] = p
    return held, R


def _law_cost(n: int, seconds: float, repeats: int) -> dict:
    """``chain_rates`` on N segments: time per call and per segment."""
    p, R = _random_chain(n, seed=n)
    rel = relative_rotations(R)
    term = leader_term(R[-1], np.array([0.3, -0.2, 0.1]), D.GAIN)

    def call() -> object:
        return chain_rates(p, rel, term)

    t = _best_of(call, _calls_for(call, seconds / repeats), repeats)
    return {"segments": n, "call_us": t * 1e6, "per_segment_ns": t / n * 1e9}


def _segment_command_cost(seconds: float, repeats: int) -> float:
    """One middle segment's ``segment_command`` (two neighbours, no leader term), microseconds per call."""
    p, R = _random_chain(3, seed=3)
    rel = relative_rotations(R)
    # What one agent holds: its own p and rel, and its neighbours' last messages (decoded arrays).
    prev, nxt = NeighbourMsg(p[0].copy(), rel[0].copy()), NeighbourMsg(p[2].copy(), rel[2].copy())
    pi, reli = p[1].copy(), rel[1].copy()

    def call() -> object:
        return segment_command(pi, reli, prev, nxt, None)

    return _best_of(call, _calls_for(call, seconds / repeats), repeats) * 1e6


def _segment_command_floats_cost(seconds: float, repeats: int) -> float:
    """``_segment_command_cost`` for the agents' plain-float law, microseconds per call."""
    p, R = _random_chain(3, seed=3)
    rel = relative_rotations(R).reshape(3, 9).tolist()
    chords = p.tolist()
    prev, nxt = (chords[0], rel[0]), (chords[2], rel[2])

    def call() -> object:
        return segment_command_floats(chords[1], rel[1], prev, nxt, None)

    return _best_of(call, _calls_for(call, seconds / repeats), repeats) * 1e6


def _agent_round_cost(seconds: float, repeats: int) -> float:
    """One lockstep round of a middle agent's core (segment 2 of 3) in process, microseconds per round:
    decode and check the sense and two states, the law, encode the state and the command."""
    from bus_config.wire import codec
    from segment_agent.core import AgentCore

    agent = AgentCore(2, "lockstep", robot="bench")
    agent.start(0.0)
    p, R = _random_chain(3, seed=4)
    rel = relative_rotations(R)
    keys = agent.keys
    feed = agent.on_message
    feeds = [(feed, keys.sense(2), "sense", 2), (feed, keys.state(1), "state", 1), (feed, keys.state(3), "state", 3)]
    rounds = 400 if seconds < 0.1 else 4000
    batches = []
    for batch in range(repeats):
        start = batch * rounds  # ticks keep rising from batch to batch
        payloads = []
        for k in range(start, start + rounds):
            for feed, key, kind, i in feeds:
                data = (codec.encode_sense(k, 0, i, k * 0.01, p[i - 1], rel[i - 1], True, True) if kind == "sense"
                        else codec.encode_state(k, 0, i, p[i - 1], rel[i - 1]))
                payloads.append((feed, key, data))
        batches.append(payloads)
    best = math.inf
    for payloads in batches:
        before = agent.commands
        t0 = time.perf_counter()
        for feed, key, data in payloads:
            feed(key, data, 0.0)
        elapsed = time.perf_counter() - t0
        if agent.commands - before != rounds:
            raise RuntimeError(f"the agent sent {agent.commands - before} commands in {rounds} rounds")
        best = min(best, elapsed / rounds)
    return best * 1e6


def _codec_costs(seconds: float, repeats: int) -> dict[str, float]:
    """Microseconds to encode, and to decode and validate, a sense, a state and a command of a chain's middle
    segment, as the loop sends them (the command with a null-space turn)."""
    from bus_config.wire import codec

    p, R = _random_chain(3, seed=5)
    rel = relative_rotations(R)
    p2, rel2 = p[1].tolist(), rel[1].reshape(9).tolist()
    v, w, turn = [0.1, -0.2, 0.3], [0.01, 0.02, -0.03], [0.0, 0.0, 0.001]
    encoders: dict[str, Callable[[], bytes]] = {
        "sense": lambda: codec.encode_sense(1234, 0, 2, 12.34, p2, rel2, True, True, False, 1, 3),
        "state": lambda: codec.encode_state(1234, 0, 2, p2, rel2),
        "cmd": lambda: codec.encode_cmd(1234, 0, 2, v, w, turn),
    }
    out: dict[str, float] = {}
    for kind, encode in encoders.items():
        payload = encode()
        out[f"encode {kind}"] = 1e6 * _best_of(encode, _calls_for(encode, seconds), repeats)

        def decode(kind: str = kind, payload: bytes = payload) -> object:
            return codec.decode(kind, payload, index=2, max_index=3)

        out[f"decode {kind}"] = 1e6 * _best_of(decode, _calls_for(decode, seconds), repeats)
    return out


def _control_step(n: int, seconds: float, repeats: int) -> dict:
    """One control step on the same state, decentralized and centralized, interleaved batch by batch."""
    p, R = _random_chain(n, seed=100 + n)
    rel = relative_rotations(R)
    error = tip_error(tip_position(p, R), np.array(TARGET))

    def decentralized() -> object:
        return chain_rates(p, rel, leader_term(R[-1], error, D.GAIN))

    def centralized() -> object:
        return centralized_rates(p, R, error, D.GAIN)

    n_dec = _calls_for(decentralized, seconds / repeats / 2)
    n_cen = _calls_for(centralized, seconds / repeats / 2)
    best_dec = best_cen = math.inf
    for _ in range(repeats):
        best_dec = min(best_dec, _best_of(decentralized, n_dec, 1))
        best_cen = min(best_cen, _best_of(centralized, n_cen, 1))
    return {
        "segments": n,
        "decentralized_us": best_dec * 1e6,
        "centralized_us": best_cen * 1e6,
        "ratio": best_cen / best_dec,
    }
