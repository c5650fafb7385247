"""The paper's figures from a run's series, as PNG files with a PDF of each beside it (matplotlib Agg, no display).

* ``lengths.png``: prismatic lengths ``|Gp_i| = |p_i|`` over time and the consensus
  value ``|p_d| / N`` (eq. 33; paper Fig. 4, 5) while the whole chain is under control,
  the robot's length limits and every limit it broke; on the PCC plant, whose limits bound
  the arcs, each arc's length ``L_i`` beside its chord;
* ``error.png``: tip error ``|E(t)|`` against ``|E_0| e^{-K t}`` (eq. 24, 26; Fig. 6),
  restarted at every waypoint switch of a trajectory (eq. 7-9, 37);
* ``tip.png``: the tip's x, y (and z) against time beside the active waypoint's;
* ``bends.png``: every arc's bend ``a_i`` and every junction angle (the tangent's kink
  between arc i and arc i+1, docs/design.md "Shape") over time, with the bend limit and
  every bend limit broken;
* ``shapes.png``: configuration snapshots, soft arcs (eq. 1) and RPR chords, with the
  target or the waypoints and the tip path (Fig. 7, 8, 9).

Events (faults, deaths, rejoins ...) are dotted lines tagged with a number above the axes and
named in a list below them, so that no label covers a curve.

The series is duck-typed (``concord.series.Series`` has every field): ``dt``, ``gain``,
``gamma``, ``tips``, ``waypoints``, ``p_global``, ``snap_ticks``, ``snap_p``, ``snap_R``,
``events`` (list of ``(time_s, label)``) and optionally ``errors`` (``|E|`` per tick),
``controller`` (``"consensus"`` unless said), ``unrecorded`` (a bool per tick: the ticks
a damaged recording lost, drawn as gaps in a grey band rather than as the values filled
forward), and the shape's ``shape_ticks``, ``bends``, ``junctions``, ``length_limits``,
``bend_limit``, ``limits`` (``concord.analysis.series.LimitBroken``) and ``chain_note``.
Lengths are cm, angles rad, times s.
"""

from __future__ import annotations

import math
import textwrap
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


FORMATS = (".png", ".pdf")  # every figure as a PNG and, for papers, a PDF beside it


def write_figures(series: Any, out: Path) -> list[Path]:
    """Write ``lengths``, ``error``, ``tip``, ``bends`` and ``shapes`` as PNG and PDF into ``out``; return the
    paths written (each figure's PNG, then its PDF).

    ``lengths`` needs the per-tick chords (``p_global``), ``bends`` the shape's series and ``shapes`` the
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
    errors, active, switches = tip_errors(series, tips, waypoints)
    lost = unrecorded_mask(series, len(tips))
    errors = np.where(lost, np.nan, errors)
    events = list(getattr(series, "events", None) or [])
    written: list[Path] = []
    p_global = _array_or_none(getattr(series, "p_global", None))
    if p_global is not None and p_global.ndim == 3 and len(p_global) == len(tips):
        p_global = np.where(lost[:, None, None], np.nan, p_global)
        written += _lengths_figure(series, p_global, waypoints, events, out / "lengths.png")
    written += _error_figure(series, errors, switches, events, out / "error.png")
    path_tips = np.where(lost[:, None], np.nan, tips)
    written += _tip_figure(series, path_tips, waypoints[active], events, out / "tip.png")
    shape = shape_series(series, len(tips))
    if shape is not None:
        written += _bends_figure(series, *shape, events, out / "bends.png")
    snap_p = _array_or_none(getattr(series, "snap_p", None))
    snap_R = _array_or_none(getattr(series, "snap_R", None))
    if snap_p is not None and snap_R is not None and snap_p.ndim == 3 and len(snap_p) > 0:
        written += _shapes_figure(series, path_tips, waypoints, snap_p, snap_R, out / "shapes.png")
    return written


def _save(fig: Figure, path: Path) -> list[Path]:
    """``fig`` as ``path`` in every one of :data:`FORMATS`."""
    paths = [path.with_suffix(suffix) for suffix in FORMATS]
    for p in paths:
        fig.savefig(p)
    return paths


def shape_series(series: Any, n_ticks: int) -> tuple[Array, Array, Array] | None:
    """``(times (H,), bends (H, N), junctions (H, N-1))`` of the series, NaN at ticks the recording lost;
    None if it has none."""
    ticks = _array_or_none(getattr(series, "shape_ticks", None))
    bends = _array_or_none(getattr(series, "bends", None))
    junctions = _array_or_none(getattr(series, "junctions", None))
    if ticks is None or bends is None or junctions is None or bends.ndim != 2 or len(ticks) == 0:
        return None
    if len(ticks) != len(bends) or junctions.shape != (len(bends), max(bends.shape[1] - 1, 0)):
        return None
    ticks = ticks.astype(int)
    inside = (ticks >= 0) & (ticks < n_ticks)
    ticks, bends, junctions = ticks[inside], bends[inside].astype(float), junctions[inside].astype(float)
    lost = unrecorded_mask(series, n_ticks)[ticks]
    bends[lost], junctions[lost] = np.nan, np.nan
    return ticks * float(series.dt), bends, junctions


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


def _join_labels(labels: list[str]) -> str:
    """Every label once, in order, with how often it came (``death seg3 x2``)."""
    counts: dict[str, int] = {}
    for label in labels:
        counts[label] = counts.get(label, 0) + 1
    return ", ".join(label if k == 1 else f"{label} x{k}" for label, k in counts.items())


def merge_close_events(events: list[tuple[float, str]], min_gap: float) -> list[tuple[float, str]]:
    """Events less than ``min_gap`` s after the previous one share its line and its entry, in time order.

    The entry names every label of the group once, with its count when it came more than once.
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


EVENT_COLOR = "tab:red"
MAX_NOTE_LINES = 8  # lines of the event list below the axes
NOTE_WIDTH = 130  # characters per line of it


def _mark_events(ax: Axes, events: list[tuple[float, str]], tags: bool = True) -> list[tuple[int, float, str]]:
    """A dotted line per event (events closer than 2 % of the time axis share one), tagged above the axes
    with its number (``tags``); returns ``(number, time, entry)`` for :func:`_note_events`."""
    lo, hi = ax.get_xlim()
    numbered = [(k + 1, t, label) for k, (t, label) in enumerate(merge_close_events(events, 0.02 * (hi - lo)))]
    for k, t, _label in numbered:
        ax.axvline(float(t), color=EVENT_COLOR, lw=1.0, ls=":", alpha=0.9, label="event" if k == 1 else None)
        if tags:
            ax.annotate(str(k), xy=(float(t), 1.0), xycoords=("data", "axes fraction"), xytext=(0, 2),
                        textcoords="offset points", ha="center", va="bottom", fontsize=7, color="white",
                        bbox={"boxstyle": "circle,pad=0.15", "fc": EVENT_COLOR, "ec": "none"},
                        annotation_clip=False)
    return numbered


def event_note(numbered: list[tuple[int, float, str]]) -> str:
    """The numbered events as a list below the axes: whole entries per line, at most MAX_NOTE_LINES lines
    (the last then says how many entries it leaves out and from when)."""
    lines: list[str] = []
    line = "events:"
    for j, (k, t, label) in enumerate(numbered):
        entry = f"({k}) t = {t:.4g} s: {label}"
        if line and len(line) + 3 + len(entry) > NOTE_WIDTH:
            lines.append(line)
            line = ""
            if len(lines) == MAX_NOTE_LINES - 1:
                lines.append(f"... and {len(numbered) - j} more events from t = {t:.4g} s on "
                             "(every event is in the run's record)")
                return "\n".join(lines)
        line = entry if not line else f"{line} {entry}" if line == "events:" else f"{line}   {entry}"
    lines.append(line)
    return "\n".join(lines)


def _note_events(ax: Axes, numbered: list[tuple[int, float, str]]) -> None:
    """The event list below ``ax`` (under its x label), inside the figure's layout."""
    if not numbered:
        return
    ax.annotate(event_note(numbered), xy=(0.0, 0.0), xycoords="axes fraction", xytext=(0, -32),
                textcoords="offset points", ha="left", va="top", fontsize=7.5, color=EVENT_COLOR,
                annotation_clip=False)


def _title(ax: Axes, text: str, numbered: list) -> None:
    """The axes' title, raised above the event tags when there are any."""
    ax.set_title(text, pad=16 if numbered else 6)


def _lengths_figure(series: Any, p_global: Array, waypoints: Array, events: list, path: Path) -> list[Path]:
    """Paper Fig. 4/5: every ``|Gp_i|``, the consensus value ``|p_d|/N`` (eq. 33) while it applies, the
    robot's length limits and every length limit broken. On a PCC robot, whose limits bound its arcs, the arcs'
    lengths are drawn solid beside the chords, dotted (:func:`pcc_arc_lengths`)."""
    n_ticks, n_seg, _ = p_global.shape
    s = _stride(n_ticks)
    t = _times(series, n_ticks)[::s]
    lengths = np.sqrt(np.sum(p_global[::s] ** 2, axis=2))  # (T', N)
    consensus = float(np.linalg.norm(waypoints[-1])) / n_seg
    fig = Figure(figsize=(8, 4.5), dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    colors = _segment_colors(n_seg)
    arcs = pcc_arc_lengths(series, p_global)
    main = arcs[::s] if arcs is not None else lengths
    if n_seg <= MAX_SEGMENT_LINES:
        for i in range(n_seg):
            ax.plot(t, main[:, i], color=colors[i], lw=1.4, label=f"segment {i + 1}" if n_seg <= 10 else None)
            if arcs is not None:
                ax.plot(t, lengths[:, i], color=colors[i], lw=0.9, ls=":",
                        label=r"its chord $|{}^Gp_i|$ (dotted)" if i == n_seg - 1 else None)
        if n_seg > 10:  # too many for the legend: a colour bar names the segments
            _segment_colorbar(fig, ax, colors)
    else:
        rows = np.isfinite(main).any(axis=1)
        low, high, mean = (np.full(len(t), np.nan) for _ in range(3))
        low[rows], high[rows], mean[rows] = main[rows].min(axis=1), main[rows].max(axis=1), main[rows].mean(axis=1)
        ax.fill_between(t, low, high, color="tab:blue", alpha=0.25, label=f"min-max over {n_seg} segments")
        ax.plot(t, mean, color="tab:blue", lw=1.4, label="mean")
    note = getattr(series, "chain_note", None)
    if _is_consensus(series) and not note:
        which = " (last waypoint)" if len(waypoints) > 1 else ""
        whose = "the chords' " if arcs is not None else ""
        ax.axhline(consensus, color="k", ls="--", lw=1.2,
                   label=rf"{whose}consensus $|p_d|/N${which} = {consensus:.4g} cm")
    elif _is_consensus(series):
        ax.plot([], [], ls="none", label="\n".join(textwrap.wrap(f"no consensus value |p_d|/N: {note}", 30)))
    _length_limits(ax, series, colors)
    _mark_limits(ax, series, ("length_min", "length_max"))
    _shade_lost(ax, series, n_ticks)
    ax.set_xlim(t[0], t[-1] if len(t) > 1 else t[0] + float(series.dt))
    numbered = _mark_events(ax, events)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(r"arc length $L_i$ [cm]" if arcs is not None else r"prismatic length $|{}^Gp_i|$ [cm]")
    what = "Arc" if arcs is not None else "Segment"
    _title(ax, f"{what} lengths, N = {n_seg}, K = {float(series.gain):g} 1/s{_controller_note(series)}", numbered)
    ax.grid(True, alpha=0.3)
    if n_seg <= 10:  # one entry per segment: outside the axes, where it hides no line
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    else:  # a colour bar names the segments; the few entries left fit inside
        ax.legend(loc="best", fontsize=8)
    _note_events(ax, numbered)
    return _save(fig, path)


def pcc_arc_lengths(series: Any, p_global: Array) -> Array | None:
    """A PCC robot's arc lengths ``L_i`` at every tick of the chords ``(T, N)`` (its length limits bound them;
    eq. 1: its chord is the arc shrunk by its bend); None for the paper's model, whose limits bound the chords."""
    arcs = _array_or_none(getattr(series, "arc_lengths", None))
    return None if arcs is None or arcs.shape != p_global.shape[:2] else arcs.astype(float)


def length_limits(series: Any, n_seg: int) -> Array | None:
    """The series' length limits as an (N, 2) array of [L_min, L_max], or None."""
    limits = _array_or_none(getattr(series, "length_limits", None))
    if limits is None or limits.shape != (n_seg, 2):
        return None
    return limits.astype(float)


def _length_limits(ax: Axes, series: Any, colors: list) -> None:
    """A horizontal line at each length limit: one pair for a robot whose segments share them, else each
    segment's pair in its colour."""
    limits = length_limits(series, len(colors))
    if limits is None:
        return
    if np.all(limits == limits[0]):
        lo, hi = limits[0]
        for k, y in enumerate((lo, hi)):
            ax.axhline(y, color="0.25", ls="-.", lw=1.0,
                       label=f"length limits {lo:g}, {hi:g} cm" if k == 0 else None)
        return
    for i, (lo, hi) in enumerate(limits):
        for y in (lo, hi):
            ax.axhline(y, color=colors[i], ls="-.", lw=0.7, alpha=0.7,
                       label="length limits (each segment's colour)" if i == 0 and y == lo else None)


def _mark_limits(ax: Axes, series: Any, kinds: tuple[str, ...], signs: Any = None) -> None:
    """A cross at every limit broken of ``kinds``, at its time and value, numbered by its segment.
    ``signs(time, segment)``: the sign to draw a |bend| with."""
    broken = [b for b in (getattr(series, "limits", None) or []) if b.limit in kinds]
    for k, b in enumerate(broken):
        y = b.value * (signs(b.time, b.segment) if signs is not None else 1.0)
        ax.plot([b.time], [y], ls="none", marker="X", ms=8, color=EVENT_COLOR, mec="k", mew=0.6, zorder=5,
                label="limit broken (segment)" if k == 0 else None)
        ax.annotate(str(b.segment), xy=(b.time, y), xytext=(5, 3), textcoords="offset points", fontsize=7,
                    color=EVENT_COLOR)


def _error_figure(series: Any, errors: Array, switches: list[int], events: list, path: Path) -> list[Path]:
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
    seen = errors[np.isfinite(errors)]
    lo = max(_FLOOR, float(np.min(np.maximum(seen, _FLOOR))) / 3.0) if len(seen) else _FLOOR
    hi = max(float(np.max(seen)) if len(seen) else _FLOOR, float(np.nanmax(np.nan_to_num(closed)))) * 3.0
    ax.set_ylim(lo, max(hi, gamma * 3.0) if known else hi)
    ax.set_xlim(t[0], t[-1] if len(t) > 1 else t[0] + dt)
    numbered = _mark_events(ax, events)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(r"tip error $|E|$ [cm]")
    what = "regulation" if not switches and len(series.waypoints) == 1 else f"{len(series.waypoints)} waypoints"
    _title(ax, f"Tip error ({what}), K = {gain:g} 1/s{_controller_note(series)}", numbered)
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    _note_events(ax, numbered)
    return _save(fig, path)


AXIS_COLORS = ("tab:blue", "tab:orange", "tab:green")


def _tip_figure(series: Any, tips: Array, targets: Array, events: list, path: Path) -> list[Path]:
    """The tip's coordinates against time, each beside the active waypoint's (dashed, the reference)."""
    n = len(tips)
    s = _stride(n)
    t = _times(series, n)[::s]
    planar = _spread(tips[:, 2]) <= 1e-9 and not np.any(np.abs(targets[:, 2]) > 1e-12)
    axes_drawn = (0, 1) if planar else (0, 1, 2)
    fig = Figure(figsize=(8, 4.5), dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    for c in axes_drawn:
        name = "xyz"[c]
        ax.plot(t, tips[::s, c], color=AXIS_COLORS[c], lw=1.5, label=f"tip {name}")
        ax.plot(t, targets[::s, c], color=AXIS_COLORS[c], lw=1.0, ls="--", alpha=0.8,
                label=f"waypoint {name}" if len(series.waypoints) > 1 else f"target {name}")
    _shade_lost(ax, series, n)
    ax.set_xlim(t[0], t[-1] if len(t) > 1 else t[0] + float(series.dt))
    numbered = _mark_events(ax, events)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("tip position [cm]")
    what = "regulation" if len(series.waypoints) == 1 else f"{len(series.waypoints)} waypoints"
    _title(ax, f"Tip against time ({what}), K = {float(series.gain):g} 1/s{_controller_note(series)}", numbered)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    _note_events(ax, numbered)
    return _save(fig, path)


def _bends_figure(series: Any, times: Array, bends: Array, junctions: Array, events: list,
                  path: Path) -> list[Path]:
    """Every arc's bend ``a_i`` (with the bend limit and each bend limit broken) and every junction angle,
    against time."""
    n_seg = bends.shape[1]
    s = _stride(len(times))
    t, b, j = times[::s], bends[::s], junctions[::s]
    fig = Figure(figsize=(8, 6.5), dpi=DPI, layout="constrained")
    top = fig.add_subplot(2, 1, 1)
    bottom = fig.add_subplot(2, 1, 2, sharex=top)
    colors = _segment_colors(n_seg)
    _lines_or_envelope(top, t, b, colors, "segment")
    limit = getattr(series, "bend_limit", None)
    if limit is not None and math.isfinite(float(limit)):
        for k, y in enumerate((float(limit), -float(limit))):
            top.axhline(y, color="0.25", ls="-.", lw=1.0, label=rf"bend limit $\pm${float(limit):g} rad" if k == 0
                        else None)

    def sign(time: float, segment: int) -> float:  # the bend's sign at the row nearest ``time``
        row = int(np.argmin(np.abs(times - time)))
        value = bends[row, segment - 1]
        return -1.0 if math.isfinite(value) and value < 0 else 1.0

    _mark_limits(top, series, ("bend",), sign)
    if junctions.shape[1]:
        _lines_or_envelope(bottom, t, j, _segment_colors(junctions.shape[1]), "junction")
    for ax in (top, bottom):
        _shade_lost(ax, series, len(np.asarray(series.tips)))
        ax.set_xlim(t[0], t[-1] if len(t) > 1 else t[0] + float(series.dt))
        ax.grid(True, alpha=0.3)
    numbered = _mark_events(top, events)
    _mark_events(bottom, events, tags=False)
    top.set_ylabel(r"bend $a_i$ [rad]")
    bottom.set_ylabel("junction angle [rad]")
    bottom.set_xlabel("time t [s]")
    largest = float(np.nanmax(junctions)) if junctions.size and np.isfinite(junctions).any() else 0.0
    _title(top, f"Bends, N = {n_seg}, K = {float(series.gain):g} 1/s{_controller_note(series)}", numbered)
    bottom.set_title(f"Junction angles (arc i's end tangent to arc i+1's base tangent), largest {largest:.3g} rad",
                     fontsize=10)
    for ax in (top, bottom):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    _note_events(bottom, numbered)
    return _save(fig, path)


def _lines_or_envelope(ax: Axes, t: Array, values: Array, colors: list, what: str) -> None:
    """One line per column in its colour (named in the legend up to 10, by a colour bar up to
    MAX_SEGMENT_LINES), or the min-max envelope and the mean beyond."""
    n = values.shape[1]
    if n <= MAX_SEGMENT_LINES:
        for i in range(n):
            ax.plot(t, values[:, i], color=colors[i], lw=1.2, label=f"{what} {i + 1}" if n <= 10 else None)
        if n > 10:
            _segment_colorbar(ax.figure, ax, colors, f"{what} i")
        return
    rows = np.isfinite(values).any(axis=1)
    low, high, mean = (np.full(len(t), np.nan) for _ in range(3))
    low[rows], high[rows], mean[rows] = values[rows].min(axis=1), values[rows].max(axis=1), values[rows].mean(axis=1)
    ax.fill_between(t, low, high, color="tab:blue", alpha=0.25, label=f"min-max over {n} {what}s")
    ax.plot(t, mean, color="tab:blue", lw=1.2, label="mean")


def _controller_note(series: Any) -> str:
    return "" if _is_consensus(series) else f", {series.controller} controller"


def _shapes_figure(series: Any, tips: Array, waypoints: Array, snap_p: Array, snap_R: Array,
                   path: Path) -> list[Path]:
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
    return _save(fig, path)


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


def _segment_colorbar(fig: Any, ax: Axes, colors: list, label: str = "segment i") -> None:
    """A discrete colour bar, one band per segment 1..N, in the colours of its lines."""
    n = len(colors)
    mappable = ScalarMappable(BoundaryNorm(np.arange(0.5, n + 1.5), n), ListedColormap(colors))
    bar = fig.colorbar(mappable, ax=ax, pad=0.01, fraction=0.04)
    bar.set_ticks(sorted({1, *range(5, n, 5), n}))
    bar.set_label(label)


def _colormap() -> Colormap:
    return colormaps["viridis"]
