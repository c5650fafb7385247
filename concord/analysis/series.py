"""A run's series in a plain format: ``series.npz`` plus ``summary.json`` in one directory.

``series.npz`` holds ``dt``, ``gain``, ``gamma``, ``tips`` (T+1, 3), ``waypoints`` (m, 3),
``p_global`` (T+1, N, 3) and the shape snapshots ``snap_ticks`` (S,), ``snap_p`` (S, N, 3),
``snap_R`` (S, N, 3, 3).  All lengths are cm, times s.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

Array = np.ndarray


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
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=1))


def read_series(run: Path) -> Series:
    """Read a run directory written by ``write_series``."""
    path = run / "series.npz" if run.is_dir() else run
    if not path.exists():
        raise FileNotFoundError(f"{path}: no series.npz (write one with 'concord sim --out DIR')")
    try:
        return _series_of(np.load(path))
    except (ValueError, KeyError, OSError, zipfile.BadZipFile) as exc:  # pickled objects, a missing array, not a zip
        raise ValueError(f"{path}: not a series.npz of 'concord sim --out' ({type(exc).__name__})") from None


def _series_of(z: np.lib.npyio.NpzFile) -> Series:
    return Series(
        dt=float(z["dt"]),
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
    )
