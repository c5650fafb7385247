"""Where the consensus law works on a buildable PCC robot, and how far it can be pushed
(docs/design.md, "PCC plant").

What the theory says first.  With the exact relay a PCC segment realises the law's global chord rate
``R_i u_i`` exactly, and ``u_i`` in global terms depends on the global chords only; so in continuous
time the PCC robot's global chords follow the paper's plant's exactly, and its state is fixed by them:
the base is clamped, so ``a_i = 2 (beta_i - theta_i)`` with ``beta_i`` the angle of chord i, that is
``a_i = 2 beta_i - 4 beta_{i-1} + 4 beta_{i-2} - ...``, and ``L_i = |Gp_i| (a_i/2) / sin(a_i/2)``
(``concord.sim.pcc.implied_arcs``).  The PCC robot can follow the law as long as these implied bends
stay inside ``(-2 pi, 2 pi)`` with ``J_f`` well conditioned (``det J_f = L (1 - cos a) / a^2``), and
nothing it does changes them: the law leaves it no freedom.  A stop (a clamp on the bend or the
length) can only break the realisation, not steer the shape.  The levers are the gain (how far the
tip drags the chain from consensus), the step, the start shape, the target or trajectory and N.

The maps measure it: regulation over (realisation, N, K, dt, target direction and distance) and
tracking of a trajectory over (realisation, K, dt, start bend), each batched (``concord.sim.pcc``).
``python -m concord.analysis.domain [--out DIR]`` prints the tables and draws the maps.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bus_config import defaults as D
from bus_config.node.args import ProcessArgumentParser
from concord.analysis.metrics import path_rmse
from concord.sim.pcc import MODES, PccBatch, PccSettings, initial_arcs, run_ticks, simulate_batch
from plant import pcc
from plant.robot import Robot as RobotDescription
from plant.robot_file import load as load_robot
from tip_leader.law import dwell_time
from tip_leader.trajectories import asu, densify

Array = np.ndarray


@dataclass(frozen=True)
class Robot:
    """The robot's description: its start and what it can do (bends ``|a| <= bend_max``, lengths in
    ``length_range`` cm).  ``stops``: the plant holds it there (clamps); else leaving it is a failure (an arc is
    held at zero length all the same, as the PCC plant holds every arc: ``plant.pcc.NO_LENGTH_LIMITS``)."""

    segment_length: float = D.SEGMENT_LENGTH
    init_bend: float = D.INIT_BEND
    bend_max: float = 1.5 * math.pi
    length_range: tuple[float, float] = (0.2, 3.0)
    stops: bool = False

    @classmethod
    def of(cls, description: RobotDescription, init_bend: float = D.INIT_BEND, stops: bool = False) -> Robot:
        """The map's robot from a robot description (plant/robot.py): its mean start length, its bend limit
        (none: ``2 pi``, where the arc's chord vanishes) and the widest of its length limits (none: any length);
        ``stops``: held there, as the PCC plant holds a run of that description."""
        low, high = description.limits_arrays()
        bend = description.bend_limit if description.bend_limit is not None else 2.0 * math.pi
        return cls(float(np.mean(description.lengths)), float(init_bend), float(bend),
                   (float(low.min()), float(high.max())), stops)

    def settings(self, mode: str, dt: float, gamma: float, **kw: object) -> PccSettings:
        if self.stops:
            return PccSettings(dt=dt, mode=mode, gamma=gamma, bend_limit=self.bend_max,
                               length_limits=self.length_range, **kw)  # type: ignore[arg-type]
        return PccSettings(dt=dt, mode=mode, gamma=gamma, **kw)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Criteria:
    """What success is.

    A regulation run succeeds if it does not diverge, enters the gamma ball within ``reach_factor``
    times the dwell time of eq. 37 (``T = ln(|E0|/gamma)/K``; by the tick that saw it inside, which comes up to
    one step after it entered), is inside it at the end, its ``|E|``
    stays within ``1 +- fidelity`` of Euler's ``|E0| |1 - K dt|^k`` (eq. 24 stepped) until then, and
    every bend and length stays within the robot's description.  A tracking run succeeds if it
    reaches every waypoint, within the description, with a path RMSE of at most ``rmse_pct`` % of the
    robot's length (``concord.analysis.metrics.path_rmse``).
    """

    gamma: float = D.GAMMA
    reach_factor: float = 2.0
    fidelity: float = 0.5
    rmse_pct: float = 0.16
    hold: float = 3.0  # regulation runs reach_factor T + hold / K


def within(robot: Robot, batch: PccBatch) -> Array:
    """``(B,)``: every bend and length of the run stayed within the robot's description."""
    low, high = robot.length_range
    return (batch.bend_peak <= robot.bend_max) & (batch.length_low >= low) & (batch.length_high <= high)


def stable_step(gain: float, segments: int, dt: float) -> bool:
    """Euler's bound for the law (``concord.config``'s check): ``max(K, lambda_max) dt < 2``."""
    return max(gain, D.path_laplacian_lambda_max(segments)) * dt < D.STABLE_STEP["euler"]


# ------------------------------------------------------------------ regulation


def targets(directions: Array, distances: Array, robot_length: float) -> Array:
    """Points at ``distance x robot_length`` from the base, at angle ``direction`` from the base tangent:
    ``(len(directions), len(distances), 3)``."""
    d = np.asarray(directions, dtype=float)[:, None]
    r = np.asarray(distances, dtype=float)[None, :] * robot_length
    return np.stack((r * np.cos(d), r * np.sin(d), np.zeros_like(r * d)), axis=-1)


#: the axes of a regulation map, in the order of its arrays' dimensions
REG_AXES = ("mode", "segments", "gain", "dt", "direction", "distance")
REG_FIELDS = ("success", "diverged", "arrived", "within", "faithful", "arrival_time", "final_error", "deviation",
              "bend_peak", "length_low", "length_high", "sigma_low", "clamps")


@dataclass
class RegulationMap:
    """Regulation outcomes on the grid ``REG_AXES``; every field an array of the grid's shape."""

    axes: dict[str, tuple]
    robot: Robot
    criteria: Criteria
    success: Array
    diverged: Array
    arrived: Array  # entered the gamma ball in time and inside it at the end
    within: Array  # within the robot's description
    faithful: Array  # |E| within 1 +- fidelity of Euler's closed form until the ball
    arrival_time: Array  # s (nan: never)
    final_error: Array
    deviation: Array  # max | |E| / (|E0| |1 - K dt|^k) - 1 | while |E| >= gamma
    bend_peak: Array
    length_low: Array
    length_high: Array
    sigma_low: Array
    clamps: Array  # segment-ticks a stop held
    stable: Array = field(default_factory=lambda: np.zeros(0, dtype=bool))  # Euler's bound holds

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(self.axes[a]) for a in REG_AXES)

    def fraction(self, keep: Sequence[str], what: str = "success") -> Array:
        """The share of runs with ``what`` True, over every axis not in ``keep``."""
        values = getattr(self, what).astype(float)
        drop = tuple(i for i, a in enumerate(REG_AXES) if a not in keep)
        return values.mean(axis=drop)


def regulation_map(modes: Sequence[str] = MODES, segments: Sequence[int] = (5,),
                   gains: Sequence[float] = (0.25, 0.764, 2.0), dts: Sequence[float] = (0.01, 0.05, 0.2),
                   directions: Sequence[float] = tuple(np.linspace(-math.pi, math.pi, 8, endpoint=False)),
                   distances: Sequence[float] = (0.3, 0.6), robot: Robot = Robot(),
                   criteria: Criteria = Criteria(), max_ticks: int = 20_000) -> RegulationMap:
    """Regulate to every target of the grid; one batch per (mode, N, dt) over (K, direction, distance)."""
    axes = {"mode": tuple(modes), "segments": tuple(segments), "gain": tuple(float(g) for g in gains),
            "dt": tuple(float(d) for d in dts), "direction": tuple(float(d) for d in directions),
            "distance": tuple(float(d) for d in distances)}
    shape = tuple(len(axes[a]) for a in REG_AXES)
    out = {name: np.zeros(shape, dtype=bool if name in REG_FIELDS[:5] else float) for name in REG_FIELDS}
    stable = np.zeros(shape, dtype=bool)
    for (im, mode), (i_n, n), (i_dt, dt) in itertools.product(enumerate(modes), enumerate(segments), enumerate(dts)):
        pts = targets(np.asarray(directions), np.asarray(distances), n * robot.segment_length)
        grid = np.broadcast_to(pts, (len(gains), *pts.shape)).reshape(-1, 1, 3)
        gain_col = np.repeat(np.asarray(gains, dtype=float), pts.shape[0] * pts.shape[1])
        batch, duration = _regulate(mode, n, float(dt), gain_col, grid, robot, criteria, max_ticks)
        fields = _regulation_fields(batch, gain_col, duration, robot, criteria)
        for name, values in fields.items():
            out[name][im, i_n, :, i_dt] = values.reshape(len(gains), len(directions), len(distances))
        for ik, g in enumerate(gains):
            stable[im, i_n, ik, i_dt] = stable_step(float(g), n, float(dt))
    return RegulationMap(axes=axes, robot=robot, criteria=criteria, stable=stable, **out)


def _regulate(mode: str, n: int, dt: float, gains: Array, waypoints: Array, robot: Robot, criteria: Criteria,
              max_ticks: int) -> tuple[PccBatch, float]:
    L, a = initial_arcs(len(gains), n, robot.segment_length, robot.init_bend)
    start = pcc.tip(L[:1], a[:1])[0]
    e0 = np.linalg.norm(waypoints[:, 0] - start, axis=1)
    dwell = np.array([dwell_time(float(k), criteria.gamma, float(e)) for k, e in zip(gains, e0, strict=True)])
    duration = float(np.max(criteria.reach_factor * dwell + criteria.hold / gains))
    ticks = min(max_ticks, run_ticks(duration, dt))
    settings = robot.settings(mode, dt, criteria.gamma, record_tips=False)
    return simulate_batch(settings, gains, waypoints, L, a, ticks), duration


def _regulation_fields(batch: PccBatch, gains: Array, duration: float, robot: Robot, criteria: Criteria
                       ) -> dict[str, Array]:
    e0 = batch.errors[0]
    dwell = np.array([dwell_time(float(k), criteria.gamma, float(e)) for k, e in zip(gains, e0, strict=True)])
    arrival = batch.arrivals[:, 0]
    arrival_time = np.where(arrival >= 0, arrival * batch.dts, np.nan)
    final = batch.errors[-1]
    arrived = (arrival >= 0) & (arrival_time <= criteria.reach_factor * dwell + batch.dts) & (final < criteria.gamma)
    ok = within(robot, batch)
    faithful = batch.deviation_euler <= criteria.fidelity
    diverged = batch.diverged
    return {
        "success": arrived & ok & faithful & ~diverged, "diverged": diverged, "arrived": arrived & ~diverged,
        "within": ok, "faithful": faithful, "arrival_time": arrival_time, "final_error": final,
        "deviation": batch.deviation_euler, "bend_peak": batch.bend_peak, "length_low": batch.length_low,
        "length_high": batch.length_high, "sigma_low": batch.sigma_low,
        "clamps": (batch.bend_clamps + batch.length_clamps).astype(float),
    }


# ------------------------------------------------------------------ tracking


def circle(robot_length: float, spacing: float = D.SPACING) -> Array:
    """A circle of radius 0.3 of the length about (0, 0.45 of the length), from its rightmost point,
    counter-clockwise, densified to ``spacing`` (a harder trajectory than ASU: it sweeps both sides)."""
    t = np.linspace(0.0, 2.0 * math.pi, 49)
    c, r = 0.45 * robot_length, 0.3 * robot_length
    corners = np.stack((r * np.cos(t), c + r * np.sin(t), np.zeros_like(t)), axis=1)
    return densify(corners, spacing, "trajectory circle")


TRAJECTORIES = {"asu": asu, "circle": circle}
QUICK_TRAJECTORIES = ("asu",)  # --quick tracks this one
TRACK_AXES = ("mode", "gain", "dt", "init_bend")
TRACK_FIELDS = ("success", "diverged", "complete", "within", "reached", "rmse_pct", "bend_peak", "length_low",
                "length_high", "sigma_low", "clamps", "sim_time")


@dataclass
class TrackingMap:
    """Tracking outcomes of one trajectory on the grid ``TRACK_AXES``."""

    trajectory: str
    segments: int
    axes: dict[str, tuple]
    robot: Robot
    criteria: Criteria
    waypoints: int
    success: Array
    diverged: Array
    complete: Array  # every waypoint reached
    within: Array
    reached: Array  # waypoints reached
    rmse_pct: Array  # path RMSE, % of the robot's length (nan: not every waypoint reached)
    bend_peak: Array
    length_low: Array
    length_high: Array
    sigma_low: Array
    clamps: Array
    sim_time: Array  # s of simulated time until the last arrival (or the run's end)

    def fraction(self, keep: Sequence[str], what: str = "success") -> Array:
        values = getattr(self, what).astype(float)
        drop = tuple(i for i, a in enumerate(TRACK_AXES) if a not in keep)
        return values.mean(axis=drop)


def tracking_map(trajectory: str = "asu", segments: int = 15, modes: Sequence[str] = ("exact", "late", "kinematic"),
                 gains: Sequence[float] = (0.25, 0.5), dts: Sequence[float] = (0.05, 0.2),
                 init_bends: Sequence[float] = (D.INIT_BEND,), robot: Robot = Robot(),
                 criteria: Criteria = Criteria(), max_ticks: int = 40_000,
                 waypoints: Array | None = None) -> TrackingMap:
    """Track ``trajectory`` (``TRAJECTORIES``, or ``waypoints`` under that name) with N segments; one batch per
    mode over (K, dt, start bend)."""
    length = segments * robot.segment_length
    wps = TRAJECTORIES[trajectory](length) if waypoints is None else np.asarray(waypoints, dtype=float)
    axes = {"mode": tuple(modes), "gain": tuple(float(g) for g in gains), "dt": tuple(float(d) for d in dts),
            "init_bend": tuple(float(b) for b in init_bends)}
    grid = list(itertools.product(gains, dts, init_bends))
    gain_col = np.array([g for g, _, _ in grid], dtype=float)
    dt_col = np.array([d for _, d, _ in grid], dtype=float)
    L = np.full((len(grid), segments), robot.segment_length)
    a = np.array([[b] * segments for _, _, b in grid], dtype=float)
    ticks = min(max_ticks, run_ticks(_tracking_time(wps, L, a, float(min(gains)), criteria), float(min(dts))))
    shape = tuple(len(axes[x]) for x in TRACK_AXES)
    out = {name: np.zeros(shape, dtype=bool if name in TRACK_FIELDS[:4] else float) for name in TRACK_FIELDS}
    for im, mode in enumerate(modes):
        settings = robot.settings(mode, float(dts[0]), criteria.gamma, stop_when_done=True)
        batch = simulate_batch(settings, gain_col, wps, L, a, ticks, dts=dt_col)
        fields = _tracking_fields(batch, wps, length, robot, criteria)
        for name, values in fields.items():
            out[name][im] = values.reshape(shape[1:])
    return TrackingMap(trajectory=trajectory, segments=segments, axes=axes, robot=robot, criteria=criteria,
                       waypoints=len(wps), **out)


def _tracking_time(wps: Array, L: Array, a: Array, gain: float, criteria: Criteria) -> float:
    """Twice the sum of eq. 37's dwell times, from the start's tip through every waypoint."""
    start = pcc.tip(L[:1], a[:1])[0]
    legs = np.linalg.norm(np.diff(np.vstack((start, wps)), axis=0), axis=1)
    return 2.0 * sum(dwell_time(gain, criteria.gamma, float(e)) for e in legs)


def _tracking_fields(batch: PccBatch, wps: Array, length: float, robot: Robot, criteria: Criteria
                     ) -> dict[str, Array]:
    reached = batch.reached
    complete = reached == len(wps)
    rmse = np.full(len(reached), np.nan)
    assert batch.tips is not None
    for j in np.flatnonzero(complete):
        value = path_rmse(batch.tips[:, j], wps, batch.arrival_list(j))
        rmse[j] = np.nan if value is None else 100.0 * value / length
    ok = within(robot, batch)
    end = np.where(complete, batch.arrivals[:, -1], batch.ticks)
    diverged = batch.diverged
    return {
        "success": complete & ok & ~diverged & (rmse <= criteria.rmse_pct), "diverged": diverged,
        "complete": complete & ~diverged, "within": ok, "reached": reached.astype(float), "rmse_pct": rmse,
        "bend_peak": batch.bend_peak, "length_low": batch.length_low, "length_high": batch.length_high,
        "sigma_low": batch.sigma_low, "clamps": (batch.bend_clamps + batch.length_clamps).astype(float),
        "sim_time": end * batch.dts,
    }


# ------------------------------------------------------------------ tables and figures


def _fmt(x: float) -> str:
    """A figure of a table: ``-`` when not measured (nan), ``inf`` when no arc has it."""
    return "-" if np.isnan(x) else f"{x:.3g}"


def regulation_table(m: RegulationMap) -> str:
    """Success share per realisation and N, then per realisation over K and over dt (Markdown)."""
    lines = ["| realisation | N | success | arrived | within | faithful | diverged |", "|---|---|---|---|---|---|---|"]
    for im, mode in enumerate(m.axes["mode"]):
        for i_n, n in enumerate(m.axes["segments"]):
            cells = [m.fraction(("mode", "segments"), w)[im, i_n] for w in
                     ("success", "arrived", "within", "faithful", "diverged")]
            lines.append(f"| {mode} | {n} | " + " | ".join(f"{c:.0%}" for c in cells) + " |")
    for axis in ("gain", "dt", "direction"):
        values = m.axes[axis]
        label = [f"{math.degrees(v):.0f} deg" if axis == "direction" else f"{v:g}" for v in values]
        lines += ["", f"| success by {axis} | " + " | ".join(label) + " |", "|---" * (len(values) + 1) + "|"]
        share = m.fraction(("mode", axis))
        for im, mode in enumerate(m.axes["mode"]):
            lines.append(f"| {mode} | " + " | ".join(f"{s:.0%}" for s in share[im]) + " |")
    return "\n".join(lines)


def regulation_legend(m: RegulationMap) -> str:
    """What the regulation tables' columns say (:func:`_regulation_fields`, with the map's criteria and robot)."""
    c, r = m.criteria, m.robot
    low, high = r.length_range
    return "\n".join((
        "Each share is of the grid's runs over the axes a table does not name (realisation: how each agent realises "
        "the law on the PCC plant; kinematic: the paper's plant):",
        "- success: arrived, within and faithful, and not diverged (success by an axis: the same, by its value)",
        f"- arrived: the tip entered the gamma ball ({c.gamma:g} cm) within {c.reach_factor:g} times eq. 37's dwell "
        "T = ln(|E0| / gamma) / K and was inside it at the end",
        f"- within: every bend |a| <= {r.bend_max:.3g} rad and every length in {low:g} to {high:g} cm, all the run "
        "long (kinematic: the bends and lengths its chords imply)",
        f"- faithful: |E| stayed within 1 +- {c.fidelity:g} of Euler's |E0| |1 - K dt|^k (eq. 24 stepped) until "
        "the ball",
        f"- diverged: a length or |E| beyond {PccSettings.blowup:g} cm, or not finite (the run stops there)",
    ))


def tracking_legend(m: TrackingMap) -> str:
    """What the tracking tables' columns say (:func:`_tracking_fields`)."""
    return "\n".join((
        "reached: waypoints reached; RMSE %: the path RMSE, % of the robot's length (-: not every waypoint "
        "reached); largest bend (rad) and lengths (cm): the extremes of the run;",
        f"success: every waypoint reached, within the robot's description, not diverged, and RMSE % at most "
        f"{m.criteria.rmse_pct:g}",
    ))


def tracking_table(m: TrackingMap) -> str:
    """One row per run of the grid (Markdown)."""
    lines = [f"{m.trajectory}, N = {m.segments}, {m.waypoints} waypoints, robot: |a| <= {m.robot.bend_max:.3g} rad, "
             f"L in {m.robot.length_range} cm{' (stops)' if m.robot.stops else ''}",
             "| realisation | K | dt | start bend | reached | RMSE % | largest bend | lengths | success |",
             "|---|---|---|---|---|---|---|---|---|"]
    for idx in itertools.product(*(range(len(m.axes[a])) for a in TRACK_AXES)):
        mode, gain, dt, bend = (m.axes[a][i] for a, i in zip(TRACK_AXES, idx, strict=True))
        lines.append(f"| {mode} | {gain:g} | {dt:g} | {bend:g} | {m.reached[idx]:.0f}/{m.waypoints} | "
                     f"{_fmt(m.rmse_pct[idx])} | {_fmt(m.bend_peak[idx])} | "
                     f"{_fmt(m.length_low[idx])}-{_fmt(m.length_high[idx])} | {'yes' if m.success[idx] else 'no'} |")
    return "\n".join(lines)


def draw_regulation(m: RegulationMap, path: Path) -> Path:
    """Per realisation: the success share over (K, dt) and over (direction, distance), as a PNG."""
    from matplotlib.figure import Figure

    modes = m.axes["mode"]
    fig = Figure(figsize=(3.2 * len(modes), 6.0), dpi=120, layout="constrained")
    axes = fig.subplots(2, len(modes), squeeze=False)
    by_gain_dt = m.fraction(("mode", "gain", "dt"))
    by_target = m.fraction(("mode", "direction", "distance"))
    image = None
    for im, mode in enumerate(modes):
        ax = axes[0, im]
        image = ax.imshow(by_gain_dt[im], origin="lower", vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(m.axes["dt"])), [f"{d:g}" for d in m.axes["dt"]])
        ax.set_yticks(range(len(m.axes["gain"])), [f"{g:g}" for g in m.axes["gain"]])
        ax.set_xlabel("dt (s)")
        ax.set_ylabel("K (1/s)")
        ax.set_title(mode)
        ax = axes[1, im]
        ax.imshow(by_target[im].T, origin="lower", vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(m.axes["direction"])), [f"{math.degrees(d):.0f}" for d in m.axes["direction"]],
                      rotation=90)
        ax.set_yticks(range(len(m.axes["distance"])), [f"{r:g}" for r in m.axes["distance"]])
        ax.set_xlabel("target direction (deg)")
        ax.set_ylabel("distance / length")
    if image is not None:
        fig.colorbar(image, ax=axes[:, -1].tolist(), label="share of runs that succeed")
    fig.suptitle(f"Regulation on the PCC plant (N = {', '.join(map(str, m.axes['segments']))})")
    path = Path(path)
    fig.savefig(path)
    return path


def draw_tracking(m: TrackingMap, path: Path) -> Path:
    """Per realisation and start bend: the largest bend over (K, dt), success marked, as a PNG."""
    from matplotlib.figure import Figure

    modes, bends = m.axes["mode"], m.axes["init_bend"]
    fig = Figure(figsize=(3.4 * len(modes), 2.8 * len(bends) + 0.6), dpi=120, layout="constrained")
    axes = fig.subplots(len(bends), len(modes), squeeze=False)
    image = None
    for im, ib in itertools.product(range(len(modes)), range(len(bends))):
        ax = axes[ib, im]
        peak = np.minimum(m.bend_peak[im, :, :, ib], 4.0 * math.pi)
        image = ax.imshow(peak, origin="lower", vmin=0.0, vmax=4.0 * math.pi, cmap="magma", aspect="auto")
        for ik, idt in itertools.product(range(len(m.axes["gain"])), range(len(m.axes["dt"]))):
            ax.text(idt, ik, "ok" if m.success[im, ik, idt, ib] else "x", ha="center", va="center",
                    color="tab:green" if m.success[im, ik, idt, ib] else "tab:red", fontsize=9)
        ax.set_xticks(range(len(m.axes["dt"])), [f"{d:g}" for d in m.axes["dt"]])
        ax.set_yticks(range(len(m.axes["gain"])), [f"{g:g}" for g in m.axes["gain"]])
        ax.set_xlabel("dt (s)")
        ax.set_ylabel("K (1/s)")
        ax.set_title(f"{modes[im]}, start bend {bends[ib]:g}")
    if image is not None:
        fig.colorbar(image, ax=axes[:, -1].tolist(), label="largest |bend| (rad; kinematic: implied)")
    fig.suptitle(f"Tracking {m.trajectory} on the PCC plant, N = {m.segments}")
    path = Path(path)
    fig.savefig(path)
    return path


# ------------------------------------------------------------------ the two plants side by side


#: the paper's two tasks: 5-segment regulation (Fig. 5) and the 15-segment ASU (Fig. 9), the paper's law (free)
TASKS: dict[str, dict] = {
    "regulation": {"segments": 5, "gain": 0.764, "gamma": 0.01, "dt": 0.01, "duration": 20.0,
                   "target": [-1.5, 3.5, 0.0], "shape": "free"},
    "asu": {"segments": 15, "gain": 0.25, "gamma": 0.01, "dt": 0.05, "duration": 920.0, "trajectory": "asu",
            "spacing": 1.0, "shape": "free"},
}
PLANTS: tuple[tuple[str, dict[str, str]], ...] = (
    ("kinematic", {}), ("pcc exact", {"plant": "pcc", "realise": "exact"}),
    ("pcc late", {"plant": "pcc", "realise": "late"}))


def leg_deviation(tips: Array, waypoints: Array, gamma: float, gain: float, dt: float, floor: float = 1e-6) -> float:
    """The largest ``| |E| / (|E_l| e^{-K (t - t_l)}) - 1 |`` over the legs of a run (a leg: from the switch to
    waypoint l, at ``t_l`` with ``|E_l|``, to the next switch), while ``|E| > floor |E_l|``."""
    from concord.analysis.metrics import replay_switching

    hist = replay_switching(tips, waypoints, gamma)
    starts = [0, *(k for k in hist.arrivals if k > 0 and hist.active[k] != hist.active[k - 1])]
    ends = [*starts[1:], len(tips)]
    worst = 0.0
    for s0, s1 in zip(starts, ends, strict=True):
        E = hist.errors[s0:s1]
        expected = E[0] * np.exp(-gain * dt * np.arange(len(E)))
        live = E > floor * E[0]
        if live.any():
            worst = max(worst, float(np.abs(E[live] / expected[live] - 1.0).max()))
    return worst


def results_rows(tasks: Sequence[str] = tuple(TASKS), plants: Sequence[tuple[str, dict]] = PLANTS,
                 **overrides: object) -> list[dict]:
    """Each task on each plant, in process (``concord sim``; the lockstep bus equals it bit for bit): waypoints
    reached, path RMSE (% of the length; a single target: the RMS distance after its arrival), the deviation
    from ``e^{-K t}`` (:func:`leg_deviation`), the largest bend and the lengths (arcs on the PCC plant, chords
    on the paper's)."""
    from concord.config import make_config
    from concord.sim.vectorised import simulate

    rows = []
    for task in tasks:
        for label, plant in plants:
            cfg = make_config({**TASKS[task], **overrides}, plant)
            waypoints = cfg.waypoints()
            run = simulate(cfg, waypoints, record_chords=False, watch=True)
            summary = run.summary()
            ranges = np.array(summary["length_range"])
            rows.append({"task": task, "plant": label, "segments": cfg.segments,
                         "reached": summary["waypoints_reached"], "waypoints": summary["waypoints"],
                         "rmse_pct": summary["rmse_pct_length"],
                         "deviation": leg_deviation(run.tips, waypoints, cfg.gamma, cfg.gain, cfg.dt),
                         "max_bend": summary["max_bend"], "length_low": float(ranges[:, 0].min()),
                         "length_high": float(ranges[:, 1].max())})
    return rows


def results_table(rows: Sequence[dict]) -> str:
    """:func:`results_rows` as a Markdown table (README-ready)."""
    lines = ["| task | plant | reached | RMSE % of length | max dev. from e^{-Kt} | largest bend (rad) "
             "| lengths, cm (chords; PCC: arcs) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        rmse = "-" if r["rmse_pct"] is None else f"{r['rmse_pct']:.4g}"
        lines.append(f"| {r['task']} (N = {r['segments']}) | {r['plant']} | {r['reached']}/{r['waypoints']} | {rmse} | "
                     f"{r['deviation']:.3g} | {r['max_bend']:.3g} | {r['length_low']:.3g}-{r['length_high']:.3g} |")
    return "\n".join(lines)


# ------------------------------------------------------------------ the command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``concord domain`` and ``python -m concord.analysis.domain``."""
    parser.add_argument("--out", type=Path, default=None, help="directory for the PNG maps")
    parser.add_argument("--quick", action="store_true",
                        help="a coarse grid: about 20 s, where the full grid takes about 6 min on two cores")
    parser.add_argument("--robot-file", type=Path, default=None, metavar="FILE",
                        help="a robot description (robots/NAME.toml): the maps judge runs against its bend and "
                             "length limits (default: bends up to 1.5 pi, lengths 0.2 to 3 cm)")
    parser.add_argument("--table", action="store_true",
                        help="also the kinematic and PCC plants side by side on the paper's regulation and ASU "
                             "(Markdown; about a minute)")


def robot_arg(path: Path | None) -> Robot:
    """The map's robot: a description's (:meth:`Robot.of`), or the default."""
    return Robot() if path is None else Robot.of(load_robot(path))


def map_files(out: Path, quick: bool) -> dict[str, Path]:
    """Where ``--out`` draws each map: ``regulation`` and every trajectory tracked (``--quick``: asu only)."""
    names = QUICK_TRAJECTORIES if quick else TRAJECTORIES
    return {"regulation": out / "pcc_regulation.png", **{name: out / f"pcc_{name}.png" for name in names}}


def _stage(what: str) -> None:
    """A progress line on stderr before each map: the full maps take minutes with nothing on stdout meanwhile."""
    print(f"concord domain: {what} ...", file=sys.stderr, flush=True)


def run(args: argparse.Namespace, keep_earlier: Callable[[Path], object] | None = None) -> int:
    """Print the maps' tables (and with ``--table`` the two plants side by side); draw the maps to ``--out``.

    ``keep_earlier(path)``: called for each map's file just before the maps are drawn, once every map is made (an
    earlier map moved aside; a run refused or stopped before then leaves ``--out`` as it was)."""
    robot = robot_arg(args.robot_file)
    _stage("the regulation map" + ("" if args.quick else ", N = 5 and 15 (the longest part)"))
    if args.quick:
        reg = regulation_map(segments=(5,), gains=(0.764,), dts=(0.01, 0.2), robot=robot)
        tracks = [tracking_map(name, gains=(0.25,), dts=(0.05,), modes=("late",), max_ticks=20_000, robot=robot)
                  for name in QUICK_TRAJECTORIES]
    else:
        reg = regulation_map(segments=(5, 15), gains=(0.25, 0.764, 2.0), dts=(0.01, 0.05, 0.2, 0.5),
                             directions=tuple(np.linspace(-math.pi, math.pi, 8, endpoint=False)),
                             distances=(0.3, 0.6, 0.9), max_ticks=6000, robot=robot)
        tracks = []
        for name in TRAJECTORIES:
            _stage(f"tracking {name}")
            tracks.append(tracking_map(name, gains=(0.25, 0.5, 1.0), dts=(0.05, 0.1, 0.2), init_bends=(0.3, 0.05),
                                       max_ticks=20_000, robot=robot))
    print(regulation_table(reg), flush=True)
    if not args.quick:
        _stage("the regulation map held at the robot's stops")
        held = regulation_map(modes=("late", "exact"), segments=(5,), gains=(0.25, 0.764, 2.0), dts=(0.01, 0.05, 0.2),
                              directions=tuple(np.linspace(-math.pi, math.pi, 8, endpoint=False)),
                              distances=(0.3, 0.6, 0.9), robot=Robot(**{**robot.__dict__, "stops": True}),
                              max_ticks=6000)
        print("\nThe same, N = 5, the robot held at its description's limits by stops (clamps):\n")
        print(regulation_table(held))
    print()
    print(regulation_legend(reg), flush=True)
    for t in tracks:
        print()
        print(tracking_table(t), flush=True)
    if tracks:
        print()
        print(tracking_legend(tracks[0]), flush=True)
    if args.table:
        print()
        print(results_table(results_rows()))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        files = map_files(args.out, args.quick)
        for path in files.values():
            if keep_earlier is not None:
                keep_earlier(path)
        draw_regulation(reg, files["regulation"])
        for t in tracks:
            draw_tracking(t, files[t.trajectory])
        print(f"maps in {args.out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = ProcessArgumentParser(prog="python -m concord.analysis.domain", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
