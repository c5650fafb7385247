"""The in-process simulation: plant, N segment laws and the leader in one loop, no bus.

It calls the same law functions as the distributed processes, so a lockstep
run over the bus reproduces it tick for tick.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from concord.analysis.metrics import build_summary
from concord.config import RunConfig
from concord.sim.centralized import centralized_rates
from plant.integrators import step
from plant.kinematics import global_chords, initial_state, null_turn, relative_rotations, tip_position
from plant.robot import ShapeWatch
from segment_agent.law import chain_rates
from segment_agent.shape import chain_null_turns
from tip_leader.law import Switcher, leader_term, tip_error

Array = np.ndarray
Rates = Callable[[Array, Array, int], tuple[Array, Array]]


@dataclass
class SimResult:
    """A run's series: per tick the tip, and when recorded the global chords; snapshots of the shape."""

    config: RunConfig
    waypoints: Array
    tips: Array  # (T+1, 3)
    p_final: Array
    R_final: Array
    p_global: Array | None = None  # (T+1, N, 3)
    snapshots: list[tuple[int, Array, Array]] = field(default_factory=list)
    shape: dict | None = None  # the extremes the shape went through and the limits it broke (plant.robot.ShapeWatch)
    limit_events: list[tuple[int, int, str, float, float]] = field(default_factory=list)  # tick, segment, ...
    arc_lengths: Array | None = None  # (T+1, N) a PCC robot's arc lengths L_i, cm, when the chords are recorded

    def summary(self, mcap: str | None = None, extra: dict | None = None) -> dict:
        cfg = self.config
        extra = {**(self.shape or {}), **(extra or {})}
        return build_summary(
            segments=cfg.segments,
            gain=cfg.gain,
            dt=cfg.dt,
            gamma=cfg.gamma,
            tips=self.tips,
            waypoints=self.waypoints,
            p_final=self.p_final,
            R_final=self.R_final,
            initial_length=cfg.initial_length,
            mcap=mcap,
            extra={"controller": cfg.controller, "integrator": cfg.integrator, "shape": cfg.shape, **(extra or {})},
        )


def consensus_rates(switcher: Switcher, gain: float, seen: list | None = None,
                    shape: tuple[float, bool] | None = None, turns: list | None = None) -> Rates:
    """Rates of the whole decentralized system: leader (eq. 5-9) plus every segment (eq. 3-4).

    ``shape``: ``(k_s, clamped base)`` of shape continuity; each stage-0 evaluation then puts every
    segment's null-space turn, as its agent computes it, into ``turns[0]`` (an (N, 3) array).
    """

    def rates(p: Array, R: Array, stage: int) -> tuple[Array, Array]:
        tip = tip_position(p, R)
        rel = relative_rotations(R)
        if stage == 0:
            switcher.update(tip)
            if seen is not None:
                seen[0] = tip
            if shape is not None and turns is not None:
                n = p.shape[0]
                each = chain_null_turns(p.tolist(), rel.reshape(n, 9).tolist(), shape[0], shape[1])
                turns[0] = np.array([w if w is not None else (0.0, 0.0, 0.0) for w in each])
        term = leader_term(R[-1], tip_error(tip, switcher.target), gain)
        return chain_rates(p, rel, term)

    return rates


def baseline_rates(switcher: Switcher, gain: float, seen: list | None = None) -> Rates:
    """Rates of the centralized resolved-rate baseline on the same switching rule."""

    def rates(p: Array, R: Array, stage: int) -> tuple[Array, Array]:
        tip = tip_position(p, R)
        if stage == 0:
            switcher.update(tip)
            if seen is not None:
                seen[0] = tip
        return centralized_rates(p, R, tip_error(tip, switcher.target), gain)

    return rates


def simulate(
    cfg: RunConfig,
    waypoints: Array,
    *,
    record_chords: bool = True,
    snapshots: int = 8,
    progress: Callable[[int, Array, Switcher], None] | None = None,
    wrap_rates: Callable[[Rates, Switcher], Rates] | None = None,
    watch: bool = False,
) -> SimResult:
    """Run ``cfg.ticks`` steps from the initial PCC shape; record the tip every tick.

    ``wrap_rates(rates, switcher)`` may wrap the rates function (e.g. to record every evaluation).
    ``watch``: follow the shape's extremes and the robot's limits every tick (``SimResult.shape``).
    A run on the PCC plant (``cfg.plant == "pcc"``) is ``concord.sim.pcc.simulate_config``'s (it always watches).
    """
    if cfg.plant == "pcc":
        if progress is not None or wrap_rates is not None:
            raise ValueError("the PCC plant's simulation takes no progress or wrap_rates")
        from concord.sim.pcc import simulate_config

        return simulate_config(cfg, waypoints, record_chords=record_chords, snapshots=snapshots)
    p, R = initial_state(cfg.segments, np.array(cfg.start_lengths()), cfg.init_bend)
    ticks = cfg.ticks
    switcher = Switcher(waypoints, cfg.gamma)
    tips = np.empty((ticks + 1, 3))
    chords = np.empty((ticks + 1, cfg.segments, 3)) if record_chords else None
    snap_at = set(np.linspace(0, ticks, max(snapshots, 2)).round().astype(int).tolist())
    snaps: list[tuple[int, Array, Array]] = []
    seen: list = [None]  # the tip the leader saw at stage 0: the tip of this tick's state
    turns: list = [None]  # shape continuity: this step's null-space turns
    continuous = cfg.shape == "continuous" and cfg.controller == "consensus"
    if cfg.controller == "consensus":
        rates = consensus_rates(switcher, cfg.gain, seen, (cfg.shape_gain, cfg.clamped_base) if continuous else None,
                                turns)
    else:
        rates = baseline_rates(switcher, cfg.gain, seen)
    if wrap_rates is not None:
        rates = wrap_rates(rates, switcher)
    shape = ShapeWatch(cfg.robot_model()) if watch else None
    limit_events = []
    for k in range(ticks + 1):
        if chords is not None:
            chords[k] = global_chords(p, R)
        if shape is not None:
            limit_events += [(k, *broken) for broken in shape.observe(p, R, k)]
        if k in snap_at:
            snaps.append((k, p.copy(), R.copy()))
        if k == ticks:
            tips[k] = tip_position(p, R)
        else:
            p, R = step(cfg.integrator, p, R, cfg.dt, rates)
            if continuous:
                p, R = null_turn(p, R, turns[0], cfg.dt)
            tips[k] = seen[0]
        if progress is not None:
            progress(k, tips[k], switcher)
        if k == ticks:
            break
    return SimResult(cfg, waypoints, tips, p, R, chords, snaps, shape.summary() if shape else None, limit_events)
