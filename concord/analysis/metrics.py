"""Run metrics shared by the simulation and the distributed run: switching replay, path RMSE, summary."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.kinematics import chord_lengths, chord_to_arc, global_chords, junction_angles
from tip_leader.law import Switcher, error_norm, tip_error

Array = np.ndarray


@dataclass
class TipHistory:
    """What the leader saw, tick by tick: active waypoint, error and arrivals (eq. 7-9)."""

    active: Array  # (T+1,) waypoint index tracked at each tick, after switching
    errors: Array  # (T+1,) |E| w.r.t. that waypoint
    arrivals: list[int]  # tick at which each waypoint's gamma ball was entered
    switch_errors: list[float]  # |E| right after each switch (the E_l of eq. 37)


def replay_switching(tips: Array, waypoints: Array, gamma: float) -> TipHistory:
    """Re-run the leader's switching rule over a tip series (the same rule, the same result)."""
    sw = Switcher(waypoints, gamma)
    active = np.empty(len(tips), dtype=int)
    errors = np.empty(len(tips))
    arrivals: list[int] = []
    switch_errors: list[float] = []
    for k, tip in enumerate(tips):
        before = sw.reached
        switched = sw.update(tip)
        if sw.reached > before:
            arrivals.append(k)
        active[k] = sw.active
        errors[k] = error_norm(tip_error(tip, sw.target))
        if switched:
            switch_errors.append(errors[k])
    return TipHistory(active, errors, arrivals, switch_errors)


def point_to_polyline(points: Array, polyline: Array) -> Array:
    """Distance from each point to the nearest point of a polyline (a single point if m = 1)."""
    if len(polyline) == 1:
        return np.linalg.norm(points - polyline[0], axis=1)
    a = polyline[:-1][None, :, :]
    b = polyline[1:][None, :, :]
    ab = b - a
    denom = np.maximum(np.einsum("...k,...k->...", ab, ab), 1e-300)
    best = np.full(len(points), np.inf)
    for start in range(0, len(points), 4096):  # bounded memory for long runs
        q = points[start : start + 4096][:, None, :]
        t = np.clip(np.einsum("...k,...k->...", q - a, ab) / denom, 0.0, 1.0)
        d = np.linalg.norm(q - (a + t[..., None] * ab), axis=2)
        best[start : start + 4096] = d.min(axis=1)
    return best


def path_rmse(tips: Array, waypoints: Array, arrivals: list[int]) -> float | None:
    """RMS distance of the tip to the waypoint polyline, from the first arrival to the last.

    Counting stops at the last waypoint's arrival (or the end of the run), so
    that holding still at the end of a trajectory does not dilute the figure.
    A single target (regulation) is counted from its arrival to the end.
    """
    if not arrivals:
        return None
    done = len(arrivals) == len(waypoints) and len(waypoints) > 1
    end = arrivals[-1] if done else len(tips) - 1
    d = point_to_polyline(tips[arrivals[0] : end + 1], waypoints)
    return float(np.sqrt(np.mean(d * d)))


#: what a run's shape went through (plant.robot.ShapeWatch), in every summary
SHAPE_FIELDS = ("length_range", "max_bend", "max_junction_angle", "limit_violations", "first_violation")


def build_summary(
    *,
    segments: int,
    gain: float,
    dt: float,
    gamma: float,
    tips: Array,
    waypoints: Array,
    p_final: Array,
    R_final: Array,
    initial_length: float,
    mcap: str | None,
    extra: dict | None = None,
) -> dict:
    """The ``--json`` summary of the CLI contract, the same for ``sim`` and ``up``."""
    hist = replay_switching(tips, waypoints, gamma)
    rmse = path_rmse(tips, waypoints, hist.arrivals)
    reached = len(hist.arrivals)
    final_error = error_norm(tip_error(tips[-1], waypoints[-1]))  # to final_target, as the plant's result has it
    done = reached == len(waypoints)
    arc_len, bend = chord_to_arc(p_final)
    ticks = len(tips) - 1
    summary = {
        "segments": segments,
        "gain": gain,
        "dt": dt,
        "gamma": gamma,
        "ticks": ticks,
        "sim_time": ticks * dt,
        "initial_error": float(hist.errors[0]),
        "final_error": final_error,
        "converged": bool(final_error < gamma and done),
        "waypoints": len(waypoints),
        "waypoints_reached": reached,
        # a trajectory the run ended before: the waypoint the leader was heading for (1-based) and the tip's error to
        # it, and the sim time of the last arrival (None: none reached)
        "heading_for": None if done else {"waypoint": int(hist.active[-1]) + 1, "error": float(hist.errors[-1]),
                                          "last_arrival_s": hist.arrivals[-1] * dt if hist.arrivals else None},
        "rmse": rmse,
        "rmse_pct_length": None if rmse is None else 100.0 * rmse / initial_length,
        "initial_length": initial_length,
        "final_lengths": chord_lengths(p_final).tolist(),
        "final_p_global": global_chords(p_final, R_final).tolist(),
        "final_tip": tips[-1].tolist(),
        "final_target": waypoints[-1].tolist(),  # the point target, or a trajectory's last waypoint
        "final_arc_lengths": arc_len.tolist(),
        "final_bends": bend.tolist(),
        "final_junction_angle": float(junction_angles(p_final, R_final).max()) if segments > 1 else 0.0,
        "arrival_ticks": hist.arrivals,
        "mcap": mcap,
    }
    if extra:
        summary.update(extra)
    return summary
