"""The paper's figures from a run's series, as PNG files (matplotlib Agg, no display).

* ``lengths.png``: prismatic lengths ``|Gp_i| = |p_i|`` over time and the consensus
  value ``|p_d| / N`` (eq. 33; paper Fig. 4, 5);
* ``error.png``: tip error ``|E(t)|`` against ``|E_0| e^{-K t}`` (eq. 24, 26; Fig. 6),
  restarted at every waypoint switch of a trajectory (eq. 7-9, 37);
* ``shapes.png``: configuration snapshots, soft arcs (eq. 1) and RPR chords, with the
  target or the waypoints and the tip path (Fig. 7, 8, 9).

The series is duck-typed (``concord.series.Series`` has every field): ``dt``, ``gain``,
``gamma``, ``tips``, ``waypoints``, ``p_global``, ``snap_ticks``, ``snap_p``, ``snap_R``,
``events`` (list of ``(time_s, label)``) and optionally ``errors`` (``|E|`` per tick),
``controller`` (``"consensus"`` unless said) and ``unrecorded`` (a bool per tick: the ticks
a damaged recording lost, drawn as gaps in a grey band rather than as the values filled
forward).  Lengths are cm, times s.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import BoundaryNorm, Colormap, ListedColormap
from matplotlib.figure import Figure

from plant.kinematics import arc_points, segment_bases
from tip_leader.law import Switcher, dwell_time, error_norm, tip_error

Array = np.ndarray

MAX_PLOT_POINTS = 4000  # samples per time series line; longer series are strided
MAX_SEGMENT_LINES = 20  # above this many segments, lengths are drawn as an envelope
DPI = 120
_FLOOR = 1e-16  # log-scale floor for |E|, cm


def write_figures(series: Any, out: Path) -> list[Path]:
    """Write ``lengths.png``, ``error.png`` and ``shapes.png`` into ``out``; return the paths written.

    ``lengths.png`` needs the per-tick chords (``p_global``) and ``shapes.png`` the
    snapshots; a figure whose data the run did not record is skipped.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tips = np.asarray(series.tips, dtype=float)
    waypoints = np.asarray(series.waypoints, dtype=float)
    if tips.ndim != 2 or tips.shape[1] != 3 or len(tips) == 0:
        raise ValueError("series: tips must be a non-empty (T, 3) array")
    if waypoints.ndim != 2 or waypoints.shape[1] != 3 or len(waypoints) == 0:
        raise ValueError("series: waypoints must be a non-empty (m, 3) array")
    errors, _active, switches = tip_errors(series, tips, waypoints)
    lost = unrecorded_mask(series, len(tips))
    errors = np.where(lost, np.nan, errors)
    events = list(getattr(series, "events", None) or [])
    written: list[Path] = []
    p_global = _array_or_none(getattr(series, "p_global", None))
    if p_global is not None and p_global.ndim == 3 and len(p_global) == len(tips):
        p_global = np.where(lost[:, None, None], np.nan, p_global)
        written.append(_lengths_figure(series, p_global, waypoints, events, out / "lengths.png"))
    written.append(_error_figure(series, errors, switches, events, out / "error.png"))
    snap_p = _array_or_none(getattr(series, "snap_p", None))
    snap_R = _array_or_none(getattr(series, "snap_R", None))
    if snap_p is not None and snap_R is not None and snap_p.ndim == 3 and len(snap_p) > 0:
        path_tips = np.where(lost[:, None], np.nan, tips)
        written.append(_shapes_figure(series, path_tips, waypoints, snap_p, snap_R, out / "shapes.png"))
    return written


def unrecorded_mask(series: Any, n: int) -> Array:
    """``(n,)`` bool: the ticks the series marks as lost from its recording (none if it does not say)."""
    mask = _array_or_none(getattr(series, "unrecorded", None))
    if mask is None or mask.shape != (n,):
        return np.zeros(n, dtype=bool)
    return mask.astype(bool)


def lost_spans(lost: Array) -> list[tuple[int, int]]:
    """The runs of True in ``lost`` as half-open tick ranges ``[a, b)``, in order."""
    edges = np.diff(np.concatenate(([0], lost.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True))


def _shade_lost(ax: Axes, series: Any, n: int) -> None:
    """A grey band over each stretch of ticks the recording lost."""
    dt = float(series.dt)
    for k, (a, b) in enumerate(lost_spans(unrecorded_mask(series, n))):
        ax.axvspan((a - 0.5) * dt, (b - 0.5) * dt, color="0.85", zorder=0,
                   label="not in the recording" if k == 0 else None)


def _is_consensus(series: Any) -> bool:
    return str(getattr(series, "controller", "consensus") or "consensus") == "consensus"


def tip_errors(series: Any, tips: Array, waypoints: Array) -> tuple[Array, Array, list[int]]:
    """``|E|`` per tick against the active waypoint, the active index per tick, and the switch ticks.

    Uses ``series.errors`` when the series has it; otherwise replays the leader's
    switching rule (eq. 7-9, ``tip_leader.law.Switcher``) over the tip samples.
    """
    given = _array_or_none(getattr(series, "errors", None))
    sw = Switcher(waypoints, float(series.gamma))
    active = np.empty(len(tips), dtype=int)
    errors = np.empty(len(tips))
    switches: list[int] = []
    for k, tip in enumerate(tips):
        if sw.update(tip):
            switches.append(k)
        active[k] = sw.active
        errors[k] = error_norm(tip_error(tip, sw.target))
    if given is not None and given.shape == errors.shape:
        errors = given.astype(float)
    return errors, active, switches


def _array_or_none(value: Any) -> Array | None:
    if value is None:
        return None
    arr = np.asarray(value)
    if arr.dtype == object or arr.ndim == 0:
        return None
    return arr.astype(float) if arr.dtype.kind in "iu" else arr


def _stride(n: int) -> int:
    return max(1, -(-n // MAX_PLOT_POINTS))


def _times(series: Any, n: int) -> Array:
    return np.arange(n) * float(series.dt)


MAX_EVENT_LABEL = 36  # characters of a merged label; beyond, the first label and a count of the rest


def _join_labels(labels: list[str]) -> str:
    joined = " / ".join(labels)
    return joined if len(joined) <= MAX_EVENT_LABEL or len(labels) == 1 else f"{labels[0]} +{len(labels) - 1} more"


def merge_close_events(events: list[tuple[float, str]], min_gap: float) -> list[tuple[float, str]]:
    """Events less than ``min_gap`` s after the previous one share its line and label, in time order.

    The label joins theirs with " / " while it stays short, else names the first and counts the rest.
    """
    merged: list[tuple[float, list[str]]] = []
    last = -np.inf
    for t, label in sorted(((float(t), str(label)) for t, label in events), key=lambda e: e[0]):
        if merged and t - last < min_gap:
            merged[-1][1].append(label)
        else:
            merged.append((t, [label]))
        last = t
    return [(t, _join_labels(labels)) for t, labels in merged]


def _mark_events(ax: Axes, events: list[tuple[float, str]]) -> None:
    """Eq.-free annotations: a vertical line per fault/event, labelled at the top of the axes.

    Events closer than 2 % of the time axis share one line, so their labels do not overlap.
    """
    lo, hi = ax.get_xlim()
    for k, (t, label) in enumerate(merge_close_events(events, 0.02 * (hi - lo))):
        ax.axvline(float(t), color="tab:red", lw=1.0, ls=":", alpha=0.9, label="event" if k == 0 else None)
        ax.annotate(
            str(label), xy=(float(t), 1.0), xycoords=("data", "axes fraction"), xytext=(3, -3),
            textcoords="offset points", rotation=90, va="top", ha="left", fontsize=8, color="tab:red",
        )


def _lengths_figure(series: Any, p_global: Array, waypoints: Array, events: list, path: Path) -> Path:
    """Paper Fig. 4/5: every ``|Gp_i|`` and the consensus value ``|p_d|/N`` (eq. 33)."""
    n_ticks, n_seg, _ = p_global.shape
    s = _stride(n_ticks)
    t = _times(series, n_ticks)[::s]
    lengths = np.sqrt(np.sum(p_global[::s] ** 2, axis=2))  # (T', N)
    consensus = float(np.linalg.norm(waypoints[-1])) / n_seg
    recorded_rows = np.isfinite(lengths).any(axis=1)
    fig = Figure(figsize=(8, 4.5), dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    if n_seg <= MAX_SEGMENT_LINES:
        colors = _segment_colors(n_seg)
        for i in range(n_seg):
            ax.plot(t, lengths[:, i], color=colors[i], lw=1.4, label=f"segment {i + 1}" if n_seg <= 10 else None)
        if n_seg > 10:  # too many for the legend: a colour bar names the segments
            _segment_colorbar(fig, ax, colors)
    else:
        low, high, mean = np.full(len(t), np.nan), np.full(len(t), np.nan), np.full(len(t), np.nan)
        low[recorded_rows], high[recorded_rows] = lengths[recorded_rows].min(axis=1), lengths[recorded_rows].max(axis=1)
        mean[recorded_rows] = lengths[recorded_rows].mean(axis=1)
        ax.fill_between(t, low, high, color="tab:blue", alpha=0.25, label=f"min-max over {n_seg} segments")
        ax.plot(t, mean, color="tab:blue", lw=1.4, label="mean")
    if _is_consensus(series):
        which = " (last waypoint)" if len(waypoints) > 1 else ""
        ax.axhline(consensus, color="k", ls="--", lw=1.2,
                   label=rf"consensus $|p_d|/N${which} = {consensus:.4g} cm")
    _shade_lost(ax, series, n_ticks)
    _mark_events(ax, events)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(r"prismatic length $|{}^Gp_i|$ [cm]")
    ax.set_title(f"Segment lengths, N = {n_seg}, K = {float(series.gain):g} 1/s{_controller_note(series)}")
    ax.set_xlim(t[0], t[-1] if len(t) > 1 else t[0] + float(series.dt))
    ax.grid(True, alpha=0.3)
    if n_seg <= 10:  # one entry per segment: outside the axes, where it hides no line
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    else:  # a colour bar names the segments; the few entries left fit inside
        ax.legend(loc="best", fontsize=8)
    fig.savefig(path)
    return path


def _error_figure(series: Any, errors: Array, switches: list[int], events: list, path: Path) -> Path:
    """Paper Fig. 6: ``|E(t)|`` on a log scale beside ``|E_l| e^{-K (t - t_l)}`` (eq. 26, 37)."""
    gain, gamma, dt = float(series.gain), float(series.gamma), float(series.dt)
    n = len(errors)
    t_all = _times(series, n)
    starts = [0, *switches]
    ends = [*switches, n]
    closed = np.empty(n)
    known = math.isfinite(gain) and math.isfinite(gamma)  # a file without the leader's announcement lacks them
    for a, b in zip(starts, ends, strict=True):
        closed[a:b] = errors[a] * np.exp(-gain * (t_all[a:b] - t_all[a])) if known else np.nan
    s = _stride(n)
    t = t_all[::s]
    fig = Figure(figsize=(8, 4.5), dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    ax.semilogy(t, np.maximum(errors[::s], _FLOOR), color="tab:blue", lw=1.6, label=r"$|E(t)|$ simulated")
    label = r"$|E_0|\,e^{-Kt}$ (eq. 26)" if not switches else r"$|E_l|\,e^{-K(t-t_l)}$ per waypoint (eq. 26, 37)"
    if known:
        ax.semilogy(t, np.maximum(closed[::s], _FLOOR), color="tab:orange", ls="--", lw=1.3, label=label)
        ax.axhline(gamma, color="tab:green", ls="-.", lw=1.0, label=rf"$\gamma$ = {gamma:g} cm")
    for k, tick in enumerate(switches):
        ax.axvline(tick * dt, color="0.6", lw=0.6, alpha=0.6, label="waypoint switch" if k == 0 else None)
    if known and not switches and errors[0] > gamma:
        dwell = dwell_time(gain, gamma, float(errors[0]))
        if dwell <= t_all[-1]:  # off the axis on a shorter run: no legend entry for a line not drawn
            ax.axvline(dwell, color="tab:green", ls=":", lw=1.0, label=f"dwell time T = {dwell:.3g} s (eq. 37)")
    _shade_lost(ax, series, n)
    _mark_events(ax, events)
    seen = errors[np.isfinite(errors)]
    lo = max(_FLOOR, float(np.min(np.maximum(seen, _FLOOR))) / 3.0) if len(seen) else _FLOOR
    hi = max(float(np.max(seen)) if len(seen) else _FLOOR, float(np.nanmax(np.nan_to_num(closed)))) * 3.0
    ax.set_ylim(lo, max(hi, gamma * 3.0) if known else hi)
    ax.set_xlim(t[0], t[-1] if len(t) > 1 else t[0] + dt)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(r"tip error $|E|$ [cm]")
    what = "regulation" if not switches and len(series.waypoints) == 1 else f"{len(series.waypoints)} waypoints"
    ax.set_title(f"Tip error ({what}), K = {gain:g} 1/s{_controller_note(series)}")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.savefig(path)
    return path


def _controller_note(series: Any) -> str:
    return "" if _is_consensus(series) else f", {series.controller} controller"


def _shapes_figure(series: Any, tips: Array, waypoints: Array, snap_p: Array, snap_R: Array, path: Path) -> Path:
    """Paper Fig. 7-9: snapshots of the soft arcs (eq. 1) and the RPR chords, x-y (and x-z for 3D runs)."""
    snap_ticks = np.asarray(getattr(series, "snap_ticks", np.arange(len(snap_p))), dtype=float)
    dt = float(series.dt)
    arcs = [arc_points(p, R) for p, R in zip(snap_p, snap_R, strict=True)]  # (N, samples, 3) each
    joints = [np.vstack((segment_bases(p, R), _chain_end(p, R))) for p, R in zip(snap_p, snap_R, strict=True)]
    trajectory = len(waypoints) > 1
    spread_z = max(_spread(tips[:, 2]), _spread(waypoints[:, 2]), max(_spread(a[..., 2]) for a in arcs))
    is_3d = bool(spread_z > 1e-9 or np.any(np.abs(waypoints[:, 2]) > 1e-12))
    views = [(0, 1, "y")] + ([(0, 2, "z")] if is_3d else [])
    fig = Figure(figsize=(7.5 * len(views), 6.5), dpi=DPI, layout="constrained")
    axes = [fig.add_subplot(1, len(views), k + 1) for k in range(len(views))]
    cmap = _colormap()
    count = len(arcs)
    for ax, (h, v, vname) in zip(axes, views, strict=True):
        for k in range(count):
            c = cmap(0.15 + 0.75 * k / max(count - 1, 1))
            curve = arcs[k].reshape(-1, 3)
            ax.plot(curve[:, h], curve[:, v], color=c, lw=2.0, solid_capstyle="round",
                    label=f"t = {snap_ticks[k] * dt:.4g} s" if count <= 12 else None)
            ax.plot(joints[k][:, h], joints[k][:, v], color=c, lw=0.8, ls="--", alpha=0.8,
                    marker="o" if len(joints[k]) <= 101 else None, ms=2.5)
        if trajectory:
            s = _stride(len(tips))
            ax.plot(waypoints[:, h], waypoints[:, v], color="0.55", lw=2.5, alpha=0.5, marker="o", ms=3,
                    label="waypoints (reference)")
            ax.plot(tips[::s, h], tips[::s, v], color="tab:red", lw=1.1, label="tip path")
        else:
            ax.plot(waypoints[:, h], waypoints[:, v], "r*", ms=13, label=r"target $p_d$")
        ax.plot([0.0], [0.0], "ks", ms=6, label="base")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [cm]")
        ax.set_ylabel(f"{vname} [cm]")
        ax.grid(True, alpha=0.3)
        ax.set_title(f"{'x-y' if vname == 'y' else 'x-z'} plane")
    axes[0].plot([], [], color="0.4", lw=0.8, ls="--", marker="o", ms=2.5, label="RPR chords")
    axes[0].legend(loc="best", fontsize=8)
    n_seg = snap_p.shape[1]
    kind = f"trajectory, {len(waypoints)} waypoints" if trajectory else "regulation"
    fig.suptitle(f"Configurations: {n_seg} segments, {kind}, K = {float(series.gain):g} 1/s"
                 f"{_controller_note(series)} (soft arcs solid)")
    fig.savefig(path)
    return path


def _spread(values: Array) -> float:
    """Peak to peak of the finite values (0 if none)."""
    finite = values[np.isfinite(values)]
    return float(np.ptp(finite)) if len(finite) else 0.0


def _chain_end(p: Array, R: Array) -> Array:
    """End of the last chord: the last base plus the last global chord."""
    bases = segment_bases(p, R)
    return (bases[-1] + R[-1] @ p[-1])[None, :]


def _segment_colors(n: int) -> list[tuple[float, float, float, float]]:
    cmap = _colormap()
    return [cmap(0.1 + 0.8 * i / max(n - 1, 1)) for i in range(n)]


def _segment_colorbar(fig: Figure, ax: Axes, colors: list) -> None:
    """A discrete colour bar, one band per segment 1..N, in the colours of its lines."""
    n = len(colors)
    mappable = ScalarMappable(BoundaryNorm(np.arange(0.5, n + 1.5), n), ListedColormap(colors))
    bar = fig.colorbar(mappable, ax=ax, pad=0.01, fraction=0.04)
    bar.set_ticks(sorted({1, *range(5, n, 5), n}))
    bar.set_label("segment i")


def _colormap() -> Colormap:
    return colormaps["viridis"]
