"""A run's series in a plain format: ``series.npz`` plus ``summary.json`` in one directory.

``series.npz`` holds ``dt``, ``gain``, ``gamma``, ``tips`` (T+1, 3), ``waypoints`` (m, 3),
``p_global`` (T+1, N, 3) and the shape snapshots ``snap_ticks`` (S,), ``snap_p`` (S, N, 3),
``snap_R`` (S, N, 3, 3); and of the robot's shape (plant.robot.ShapeWatch): ``shape_ticks`` (H,) with
the signed ``bends`` (H, N) and ``junctions`` (H, N-1) at those ticks, the robot's ``length_limits`` (N, 2)
and ``bend_limit`` (NaN: none), and the limits broken, ``limit_ticks``, ``limit_segments``, ``limit_kinds``,
``limit_values``, ``limit_bounds`` (one entry per excursion).  All lengths are cm, angles rad, times s.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bus_config.node.text import strict_json

Array = np.ndarray


@dataclass(frozen=True)
class LimitBroken:
    """One excursion out of a robot limit: when, which segment, which limit, how far (the plant's limit event)."""

    time: float  # s
    segment: int  # 1..N
    limit: str  # length_min, length_max or bend
    value: float  # the chord length (cm) or |bend| (rad) at that time
    bound: float  # the limit it broke


@dataclass
class Series:
    """What the figures need from a run."""

    dt: float
    gain: float
    gamma: float
    tips: Array
    waypoints: Array
    p_global: Array
    snap_ticks: Array
    snap_p: Array
    snap_R: Array
    events: list[tuple[float, str]]
    controller: str = "consensus"  # or "centralized" (concord sim --controller)
    unrecorded: Array | None = None  # (T+1,) bool: ticks a damaged recording lost (their values filled forward)
    # the robot's shape over time and its limits (None: the run did not say)
    shape_ticks: Array | None = None  # (H,) ticks of the rows of bends and junctions
    bends: Array | None = None  # (H, N) signed bend a_i of every arc, rad
    junctions: Array | None = None  # (H, N-1) angle between arc i's end tangent and arc i+1's base tangent, rad
    length_limits: Array | None = None  # (N, 2) [L_min, L_max] of every chord, cm
    bend_limit: float | None = None  # rad
    limits: list[LimitBroken] = field(default_factory=list)  # every limit broken (the plant's limit events)
    chain_note: str | None = None  # why the consensus value |p_d|/N does not apply (a segment out of the chain)
    arc_lengths: Array | None = None  # (T+1, N) a PCC robot's arc lengths L_i, cm: its length limits bound these


def write_series(out: Path, result, summary: dict) -> None:  # result: concord.sim.SimResult
    """Write ``series.npz`` and ``summary.json`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    cfg = result.config
    np.savez_compressed(
        out / "series.npz",
        dt=cfg.dt,
        gain=cfg.gain,
        gamma=cfg.gamma,
        tips=result.tips,
        waypoints=result.waypoints,
        p_global=result.p_global,
        snap_ticks=np.array([s[0] for s in result.snapshots]),
        snap_p=np.array([s[1] for s in result.snapshots]),
        snap_R=np.array([s[2] for s in result.snapshots]),
        controller=np.array(cfg.controller),
        **_shape_arrays(result),  # type: ignore[arg-type]  # its keys are array names, never allow_pickle
    )
    (out / "summary.json").write_text(strict_json(summary, indent=1))


def _shape_arrays(result) -> dict[str, Array]:  # result: concord.sim.SimResult
    """The shape's series, the robot's limits and the limits broken, as ``series.npz`` keeps them."""
    cfg = result.config
    out: dict[str, Array] = {}
    history = getattr(result.shape, "history", None)  # plant.robot.ShapeSummary (a sim with watch=True)
    if history is not None and history.ticks:
        out["shape_ticks"], out["bends"], out["junctions"] = history.arrays()
    if getattr(result, "arc_lengths", None) is not None:
        out["arc_lengths"] = np.asarray(result.arc_lengths, dtype=float)
    if cfg.length_limits:
        out["length_limits"] = np.array(cfg.length_limits, dtype=float).reshape(-1, 2)
    out["bend_limit"] = np.array(np.nan if cfg.bend_limit is None else float(cfg.bend_limit))
    events = list(getattr(result, "limit_events", None) or [])  # (tick, segment, limit, value, bound)
    out["limit_ticks"] = np.array([e[0] for e in events], dtype=int)
    out["limit_segments"] = np.array([e[1] for e in events], dtype=int)
    out["limit_kinds"] = np.array([e[2] for e in events], dtype="U16")
    out["limit_values"] = np.array([e[3] for e in events], dtype=float)
    out["limit_bounds"] = np.array([e[4] for e in events], dtype=float)
    return out


def read_series(run: Path) -> Series:
    """Read a run directory written by ``write_series``."""
    path = run / "series.npz" if run.is_dir() else run
    if not path.exists():
        raise FileNotFoundError(f"{path}: no series.npz (write one with 'concord sim --out DIR')")
    try:
        return _series_of(np.load(path))
    except (ValueError, KeyError, OSError, zipfile.BadZipFile) as exc:  # pickled objects, a missing array, not a zip
        raise ValueError(f"{path}: not a series.npz of 'concord sim --out' ({type(exc).__name__})") from None


def _optional(z: np.lib.npyio.NpzFile, key: str) -> Array | None:
    return z[key] if key in z.files else None


def _series_of(z: np.lib.npyio.NpzFile) -> Series:
    dt = float(z["dt"])
    bend_limit = _optional(z, "bend_limit")
    limits = []
    if "limit_ticks" in z.files:
        limits = [LimitBroken(int(t) * dt, int(i), str(kind), float(v), float(b)) for t, i, kind, v, b in zip(
            z["limit_ticks"], z["limit_segments"], z["limit_kinds"], z["limit_values"], z["limit_bounds"],
            strict=True)]
    return Series(
        dt=dt,
        gain=float(z["gain"]),
        gamma=float(z["gamma"]),
        tips=z["tips"],
        waypoints=z["waypoints"],
        p_global=z["p_global"],
        snap_ticks=z["snap_ticks"],
        snap_p=z["snap_p"],
        snap_R=z["snap_R"],
        events=[],
        controller=str(z["controller"]) if "controller" in z.files else "consensus",
        arc_lengths=_optional(z, "arc_lengths"),
        shape_ticks=_optional(z, "shape_ticks"),
        bends=_optional(z, "bends"),
        junctions=_optional(z, "junctions"),
        length_limits=_optional(z, "length_limits"),
        bend_limit=None if bend_limit is None or not np.isfinite(bend_limit) else float(bend_limit),
        limits=limits,
    )
