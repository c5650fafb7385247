"""``series.npz`` and ``summary.json`` (concord/analysis/series.py): what ``write_series`` writes, ``read_series``
reads back whole, and what it refuses.  The run is a stand-in with the fields of a ``SimResult`` that are written."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from concord.analysis.series import LimitBroken, read_series, write_series

N = 3
DT = 0.05


def result(*, bend_limit: float | None = 0.9, length_limits: list | None = None, limits: list | None = None,
           history: bool = True) -> SimpleNamespace:
    """A run of 5 ticks of 3 segments, with its shape's history and the limits it broke."""
    rng = np.random.default_rng(7)
    cfg = SimpleNamespace(dt=DT, gain=0.764, gamma=0.01, controller="centralized", bend_limit=bend_limit,
                          length_limits=length_limits)
    snaps = [(k, rng.normal(size=(N, 3)), np.broadcast_to(np.eye(3), (N, 3, 3)).copy()) for k in (0, 4)]
    ticks = [0, 2, 4]
    bends = rng.normal(size=(3, N))
    junctions = rng.normal(size=(3, N - 1))
    shape = SimpleNamespace(history=SimpleNamespace(ticks=ticks, arrays=lambda: (np.array(ticks), bends, junctions)))
    return SimpleNamespace(config=cfg, tips=rng.normal(size=(5, 3)), waypoints=rng.normal(size=(2, 3)),
                           p_global=rng.normal(size=(5, N, 3)), snapshots=snaps,
                           shape=shape if history else None, limit_events=limits or [])


def test_a_series_reads_back_as_written(tmp_path: Path) -> None:
    """Every array and figure, bit for bit; each limit broken at its tick's time (tick * dt), with its segment,
    kind, value and bound in that order; the summary as JSON beside it."""
    res = result(length_limits=[[0.5, 1.5]] * N, limits=[(3, 2, "length_max", 1.7, 1.5), (4, 1, "bend", 1.1, 0.9)])
    write_series(tmp_path, res, {"final_error": 0.25})
    s = read_series(tmp_path)
    assert (s.dt, s.gain, s.gamma, s.controller) == (DT, 0.764, 0.01, "centralized")
    for name in ("tips", "waypoints", "p_global"):
        assert getattr(s, name).tobytes() == getattr(res, name).tobytes(), name
    assert s.snap_ticks.tolist() == [0, 4]
    assert s.snap_p.tobytes() == np.array([x[1] for x in res.snapshots]).tobytes()
    ticks, bends, junctions = res.shape.history.arrays()
    assert s.shape_ticks.tolist() == ticks.tolist() and s.bends.tobytes() == bends.tobytes()
    assert s.junctions.tobytes() == junctions.tobytes()
    assert s.length_limits.tolist() == [[0.5, 1.5]] * N and s.bend_limit == 0.9
    assert s.limits == [LimitBroken(3 * DT, 2, "length_max", 1.7, 1.5), LimitBroken(4 * DT, 1, "bend", 1.1, 0.9)]
    assert json.loads((tmp_path / "summary.json").read_text()) == {"final_error": 0.25}
    assert read_series(tmp_path / "series.npz").limits == s.limits  # the file itself reads as its directory


def test_a_run_without_limits_or_history_reads_back_without_them(tmp_path: Path) -> None:
    """No bend limit (written as NaN) reads as None, no length limits and no shape history as absent."""
    write_series(tmp_path, result(bend_limit=None, history=False), {})
    s = read_series(tmp_path)
    assert s.bend_limit is None and s.length_limits is None and s.limits == []
    assert s.shape_ticks is None and s.bends is None and s.junctions is None


def test_what_is_no_series_is_refused_with_a_line_that_says_so(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"no series\.npz"):
        read_series(tmp_path)
    (tmp_path / "series.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"not a series\.npz"):
        read_series(tmp_path)
    np.savez(tmp_path / "series.npz", dt=0.1)  # an npz without the run's arrays
    with pytest.raises(ValueError, match=r"not a series\.npz .*\(KeyError\)"):
        read_series(tmp_path)
