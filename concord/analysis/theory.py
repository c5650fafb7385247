"""The paper's closed forms measured on the simulation: the figures of the README's theory rows.

``python -m concord.analysis.theory [--json]`` prints them; ``tests/unit/concord/test_theory.py`` asserts them against
the closed forms with the same functions:

- eq. 24/26: ``|E(t)| = |E0| e^{-Kt}`` (RK4), and Euler's discrete rate ``(1 - K dt)^k``;
- eq. 33: the late consensus rate equals ``lambda_2`` of the path Laplacian;
- eq. 37: the dwell time per waypoint ``T_l = -(1/K) log(gamma / |E_l|)``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bus_config.node.args import ProcessArgumentParser
from bus_config.node.text import strict_json
from concord.analysis.metrics import replay_switching
from concord.config import RunConfig, load_scenario, make_config
from concord.sim.vectorised import SimResult, simulate
from tip_leader.law import dwell_time

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
EXP_WINDOW = 1e-8  # |E| is compared with the exponential while |E| > EXP_WINDOW |E0| (below, round-off rules)
CONSENSUS_WINDOW = (1e-9, 1e-3)  # cm: the late, linear regime of the consensus error
#: four waypoints a few cm apart (eq. 37 is checked for each of the three switches)
DWELL_WAYPOINTS = np.array([[-1.5, 3.5, 0.0], [0.5, 3.8, 0.0], [1.5, 2.0, 0.0], [-0.5, 2.5, 0.0]])
DWELL_CONFIG = RunConfig(integrator="rk4", dt=0.01, duration=40.0, gain=0.764, gamma=0.01, segments=5)


def path_laplacian_lambda2(n: int) -> float:
    """The second-smallest eigenvalue of the path graph's Laplacian: ``2 - 2 cos(pi / n)``."""
    return 2.0 - 2.0 * math.cos(math.pi / n)


def scenario(name: str, **overrides: object) -> RunConfig:
    """A shipped scenario with some keys overridden."""
    data, _ = load_scenario(SCENARIOS / name)
    return make_config(data, dict(overrides))


def run(cfg: RunConfig, waypoints: np.ndarray | None = None) -> SimResult:
    return simulate(cfg, cfg.waypoints() if waypoints is None else waypoints, snapshots=2)


def error_norms(res: SimResult) -> np.ndarray:
    """|E_k| of a point-target run, tick by tick."""
    return np.linalg.norm(res.tips - np.array(res.config.target), axis=1)


def exponential_deviation(E: np.ndarray, gain: float, dt: float) -> tuple[float, int]:
    """Eq. 24/26: ``max |E_k / (|E_0| e^{-K k dt}) - 1|`` while ``|E| > EXP_WINDOW |E_0|``; and the samples."""
    keep = E > EXP_WINDOW * E[0]
    model = E[0] * np.exp(-gain * np.arange(len(E))[keep] * dt)
    return float(np.max(np.abs(E[keep] / model - 1.0))), int(keep.sum())


def discrete_rate_deviation(E: np.ndarray, gain: float, dt: float) -> float:
    """Euler: ``max |E_k - |E_0| (1 - K dt)^k| / |E_0|``, of order dt."""
    k = np.arange(len(E))
    return float(np.max(np.abs(E - E[0] * (1.0 - gain * dt) ** k)) / E[0])


def consensus_rate(res: SimResult) -> tuple[float, int]:
    """Eq. 33: the decay rate of ``max_i |Gp_i - p_d / N|`` in its late window; and the window's length."""
    n = res.config.segments
    dev = np.linalg.norm(res.p_global - np.array(res.config.target) / n, axis=2).max(axis=1)
    t = np.arange(len(dev)) * res.config.dt
    low, high = CONSENSUS_WINDOW
    window = (dev < high) & (dev > low)
    return float(-np.polyfit(t[window], np.log(dev[window]), 1)[0]), int(window.sum())


def dwell_times(res: SimResult, waypoints: np.ndarray) -> list[dict[str, float]]:
    """Eq. 37 per switch: the error right after it, the measured dwell and the predicted one (s)."""
    cfg = res.config
    hist = replay_switching(res.tips, waypoints, cfg.gamma)
    out = []
    for j in range(1, len(hist.arrivals)):
        e_l = hist.switch_errors[j - 1]
        out.append({"error_at_switch": e_l, "measured": (hist.arrivals[j] - hist.arrivals[j - 1]) * cfg.dt,
                    "predicted": dwell_time(cfg.gain, cfg.gamma, e_l)})
    return out


def figures() -> dict[str, object]:
    """Every figure of the README's theory rows."""
    fast = run(scenario("paper_regulation_k0.764.toml", integrator="rk4"))
    slow = run(scenario("paper_regulation_k0.0382.toml", integrator="rk4"))  # the whole 250 s
    target_3d = run(scenario("paper_regulation_k0.764.toml", integrator="rk4", target=[2.0, 2.0, 2.0]))
    exp = {name: exponential_deviation(error_norms(r), r.config.gain, r.config.dt)[0]
           for name, r in (("K=0.764", fast), ("K=0.0382", slow), ("3D target (2,2,2)", target_3d))}
    euler = {}
    for dt in (0.01, 0.005):
        r = run(RunConfig(gain=0.764, dt=dt, duration=10.0, integrator="euler"))
        euler[f"dt={dt:g}"] = discrete_rate_deviation(error_norms(r), 0.764, dt)
    rate, _ = consensus_rate(fast)
    dwell = dwell_times(run(DWELL_CONFIG, DWELL_WAYPOINTS), DWELL_WAYPOINTS)
    return {"exponential_max_rel_deviation_rk4": exp, "euler_discrete_rate_deviation_k0.764": euler,
            "consensus_rate_k0.764": rate, "lambda2_n5": path_laplacian_lambda2(5), "dwell_times_s": dwell}


def format_figures(f: dict) -> list[str]:
    exp = ", ".join(f"{v:.2g} ({k})" for k, v in f["exponential_max_rel_deviation_rk4"].items())
    euler = ", ".join(f"{v:.2g} at {k}" for k, v in f["euler_discrete_rate_deviation_k0.764"].items())
    dwell = ", ".join(f"{d['measured']:.2f} / {d['predicted']:.2f}" for d in f["dwell_times_s"])
    return [f"|E(t)| vs |E0| e^(-Kt), RK4 dt 0.01: max relative deviation {exp}",
            f"Euler vs (1 - K dt)^k, K 0.764: max deviation / |E0| {euler}",
            f"late consensus rate, K 0.764: {f['consensus_rate_k0.764']:.6f} (lambda_2 {f['lambda2_n5']:.6f})",
            f"dwell per waypoint, measured / eq. 37: {dwell} s"]


def main(argv: list[str] | None = None) -> int:
    parser = ProcessArgumentParser(prog="python -m concord.analysis.theory", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON line last")
    args = parser.parse_args(argv)
    f = figures()
    print("\n".join(format_figures(f)))
    if args.json:
        print(strict_json(f))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
