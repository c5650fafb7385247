"""``concord domain`` and the two plants side by side (concord/analysis/domain.py): the map's robot from a robot
description, the deviation from ``e^{-K t}`` per leg against closed forms, the results table, and what the
command refuses.  The maps themselves: tests/unit/concord/test_domain.py.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from concord.analysis import domain
from concord.cli.main import main
from plant.robot import Robot as RobotDescription


def test_the_maps_robot_is_the_descriptions() -> None:
    desc = RobotDescription((1.0, 1.2, 0.8), ((0.5, 1.5), (0.6, 1.8), (0.4, 1.2)), 2.5)
    robot = domain.Robot.of(desc, init_bend=0.1, stops=True)
    assert robot.segment_length == pytest.approx(1.0) and robot.bend_max == 2.5 and robot.stops
    assert robot.length_range == (0.4, 1.8) and robot.init_bend == 0.1
    free = domain.Robot.of(RobotDescription((1.0, 1.0)))
    assert free.bend_max == 2.0 * math.pi and free.length_range == (0.0, math.inf) and not free.stops


def test_leg_deviation_is_zero_on_the_closed_form_and_sees_a_departure() -> None:
    """Tips on ``p_d + E0 e^{-K t}`` (two legs): no deviation; one sample off by 1 % of its |E|: 1 %."""
    K, dt, gamma = 0.8, 0.01, 0.05
    t = np.arange(900) * dt
    start, first, second = np.array([3.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.0])
    leg1 = first + (start - first) * np.exp(-K * t)[:, None]
    switch = int(np.argmax(np.linalg.norm(leg1 - first, axis=1) < gamma))
    tip_at = leg1[switch]
    leg2 = second + (tip_at - second) * np.exp(-K * t)[:, None]
    tips = np.vstack((leg1[:switch], leg2))
    waypoints = np.array([first, second])
    assert domain.leg_deviation(tips, waypoints, gamma, K, dt) == pytest.approx(0.0, abs=1e-12)
    bent = tips.copy()
    k = switch + 50
    bent[k] = second + (tips[k] - second) * 1.01
    assert domain.leg_deviation(bent, waypoints, gamma, K, dt) == pytest.approx(0.01, rel=1e-9)


def test_the_results_table_sets_the_plants_side_by_side(capsys: pytest.CaptureFixture[str]) -> None:
    rows = domain.results_rows(tasks=("regulation",), duration=2.0)
    assert [r["plant"] for r in rows] == ["kinematic", "pcc exact", "pcc late"]
    table = domain.results_table(rows)
    lines = table.splitlines()
    assert len(lines) == 2 + 3 and all(line.count("|") == 8 for line in lines)
    assert [line.split(" | ")[1] for line in lines[2:]] == ["kinematic", "pcc exact", "pcc late"]
    # each row is its run's summary: the same figures as ``concord sim`` gives for it
    exact = rows[1]
    argv = ["sim", "--plant", "pcc", "--realise", "exact", "--segments", "5", "--gain", "0.764", "--dt", "0.01",
            "--duration", "2", "--target", "-1.5", "3.5", "--json"]
    capsys.readouterr()
    main(argv)
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    ranges = np.array(summary["length_range"])
    assert (exact["max_bend"], exact["rmse_pct"], exact["reached"]) == (summary["max_bend"],
                                                                        summary["rmse_pct_length"],
                                                                        summary["waypoints_reached"])
    assert (exact["length_low"], exact["length_high"]) == (ranges[:, 0].min(), ranges[:, 1].max())


def test_concord_domain_refuses_a_missing_robot_file(capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["domain", "--quick", "--robot-file", "no/such.toml"]) == 2
    assert "no such file" in capsys.readouterr().err


def test_concord_domain_says_a_robot_file_that_is_a_directory_is_one(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture) -> None:
    assert main(["domain", "--quick", "--robot-file", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"concord: error: --robot-file: {tmp_path} is a directory, not a file"], err


def _maps_made_at_once(monkeypatch: pytest.MonkeyPatch, out: Path, drawn: list[set[str]],
                       made: Callable[[], None] = lambda: None) -> None:
    """``run``'s maps and tables made at once (the 20 s of maps left out); ``drawn`` gets ``out``'s files as the
    regulation map is drawn, and ``made()`` runs as the regulation map is made."""
    def regulation(**_kw: object) -> str:
        made()
        return "map"

    monkeypatch.setattr(domain, "regulation_map", regulation)
    monkeypatch.setattr(domain, "tracking_map", lambda name, **_kw: SimpleNamespace(trajectory=name))
    for name in ("regulation_table", "regulation_legend", "tracking_table", "tracking_legend"):
        monkeypatch.setattr(domain, name, lambda *_a: "")
    monkeypatch.setattr(domain, "draw_regulation", lambda _m, _p: drawn.append({p.name for p in out.iterdir()}))
    monkeypatch.setattr(domain, "draw_tracking", lambda _t, _p: None)


def test_concord_domain_keeps_earlier_maps_in_its_out_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """No command writes over a file: a map of an earlier ``--out`` run is renamed with its time once the new maps
    are made, just before they are drawn."""
    files = domain.map_files(tmp_path, quick=True)
    assert set(files) == {"regulation", *domain.QUICK_TRAJECTORIES}
    files["regulation"].write_text("an earlier map")
    drawn: list[set[str]] = []
    there: list[set[str]] = []
    _maps_made_at_once(monkeypatch, tmp_path, drawn, made=lambda: there.append({p.name for p in tmp_path.iterdir()}))
    assert main(["domain", "--quick", "--out", str(tmp_path)]) == 0
    assert there == [{"pcc_regulation.png"}]  # still in its place while the maps are made
    kept = [p for p in drawn[0] if p.startswith("pcc_regulation.") and p != "pcc_regulation.png"]
    assert drawn == [set(kept)] and len(kept) == 1, drawn  # moved aside before the drawing, nothing else there
    assert (tmp_path / kept[0]).read_text() == "an earlier map"
    err = capsys.readouterr().err
    assert "held an earlier file" in err and "concord domain: the regulation map ..." in err, err


def test_concord_domain_refused_or_stopped_leaves_its_out_directory_as_it_was(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Bad input moves nothing (a robot description with its length limits the wrong way round), and neither does
    a stop while the maps are made."""
    files = domain.map_files(tmp_path, quick=True)
    files["regulation"].write_text("an earlier map")
    bad = tmp_path / "inverted.toml"
    bad.write_text("segments = 5\nlength = 1.0\nlength_limits = [1.5, 0.5]\n")
    assert main(["domain", "--quick", "--out", str(tmp_path), "--robot-file", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("concord: error:"), err
    assert {p.name for p in tmp_path.iterdir()} == {"pcc_regulation.png", "inverted.toml"}

    def stop() -> None:
        raise KeyboardInterrupt

    drawn: list[set[str]] = []
    _maps_made_at_once(monkeypatch, tmp_path, drawn, made=stop)
    with pytest.raises(KeyboardInterrupt):
        domain.run(SimpleNamespace(robot_file=None, quick=True, table=False, out=tmp_path),
                   keep_earlier=lambda _p: pytest.fail("moved aside before the maps were made"))
    assert files["regulation"].read_text() == "an earlier map" and drawn == []
