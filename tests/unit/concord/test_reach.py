"""How far the robot reaches (``concord.config.robot_reach``), and the note for a waypoint beyond it.

The tip is the sum of the global chords (eq. 21) and a PCC arc's chord is at most its arc, ``c = L sinc(a / 2)``:
so no shape of the robot puts its tip farther from the base than the sum of its arc lengths, and the straight
robot puts it exactly there.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from concord.cli import main as cli
from concord.config import RunConfig, chord_limits, farthest_waypoint, make_config, robot_reach
from plant.kinematics import initial_state, tip_position

ROOT = Path(__file__).resolve().parents[3]


@pytest.mark.parametrize(("segments", "length"), [(1, 1.0), (5, 1.0), (15, 0.37), (50, 2.5)])
def test_the_straight_robots_tip_lies_exactly_at_its_reach(segments: int, length: float) -> None:
    cfg = RunConfig(segments=segments, segment_length=length)
    p, R = initial_state(segments, length, 0.0)
    assert robot_reach(cfg) == pytest.approx(segments * length, rel=1e-15)
    assert float(np.linalg.norm(tip_position(p, R))) == pytest.approx(robot_reach(cfg), rel=1e-12)


def test_no_bent_robot_reaches_farther_than_its_reach() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(1, 20))
        lengths = rng.uniform(0.1, 3.0, n)
        cfg = RunConfig(segments=n, lengths=lengths.tolist())
        p, R = initial_state(n, lengths, float(rng.uniform(-3.0, 3.0)))
        assert float(np.linalg.norm(tip_position(p, R))) < robot_reach(cfg)


def test_with_length_limits_the_reach_is_every_chord_at_its_upper_limit() -> None:
    cfg = make_config(None, {"robot": str(ROOT / "robots" / "soft5.toml")})
    assert robot_reach(cfg) == pytest.approx(5 * 1.5)  # the file's five chords of at most 1.5 cm
    taper = make_config(None, {"robot": str(ROOT / "robots" / "tapered15.toml")})
    assert robot_reach(taper) == pytest.approx(1.5 * 15.0)  # each stretches to 1.5 times its length, 15 cm in all


def test_the_farthest_waypoint_is_found_by_its_distance_to_the_base() -> None:
    points = np.array([[1.0, 0.0, 0.0], [0.0, -3.0, 4.0], [2.0, 2.0, 0.0]])
    assert farthest_waypoint(points) == (1, pytest.approx(5.0))
    assert farthest_waypoint(np.zeros((0, 3))) is None


def test_no_note_for_a_target_within_reach_or_exactly_at_it() -> None:
    cfg = RunConfig(segments=5, segment_length=1.0)
    assert _note(cfg, np.array([[-1.5, 3.5, 0.0]])) is None
    assert _note(cfg, np.array([[3.0, 4.0, 0.0]])) is None  # 5 cm: the straight robot's tip


def test_a_target_beyond_reach_is_noted_with_its_distance_and_the_reach() -> None:
    cfg = RunConfig(segments=5, segment_length=1.0)
    note = _note(cfg, np.array([[100.0, 100.0, 0.0]]))
    assert note is not None and note.startswith("the target lies 141.4 cm") and "beyond the 5 cm" in note
    assert "--robot-file" in note  # without limits, the way to set them


def test_on_the_pcc_plant_the_note_says_its_arcs_stretch() -> None:
    cfg = RunConfig(segments=5, segment_length=1.0, plant="pcc")
    note = _note(cfg, np.array([[10.0, 0.0, 0.0]]))
    assert note is not None and "the PCC plant" in note and "stretching its arcs;" in note and "chords" not in note


def test_a_waypoint_beyond_reach_is_named_by_its_place_in_the_trajectory() -> None:
    cfg = RunConfig(segments=2, segment_length=1.0, target=None, trajectory="path.csv")
    note = _note(cfg, np.array([[1.0, 0.0, 0.0], [0.0, 2.5, 0.0], [0.5, 0.5, 0.0]]))
    assert note is not None and note.startswith("waypoint 2 of trajectory path.csv lies 2.5 cm")


def test_with_limits_the_note_says_the_run_goes_past_them() -> None:
    cfg = make_config(None, {"robot": str(ROOT / "robots" / "soft5.toml"), "target": [8.0, 0.0]})
    note = _note(cfg, cfg.waypoints())
    assert note is not None and "beyond the 7.5 cm" in note and "past its limits" in note


def _note(cfg: RunConfig, waypoints: np.ndarray) -> str | None:
    """The one note of ``reach_notes``, or None."""
    notes = cli.reach_notes(cfg, waypoints)
    assert len(notes) <= 1, notes
    return notes[0] if notes else None


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    capsys.readouterr()
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    return int(code or 0), capsys.readouterr().err


def test_sim_notes_a_target_beyond_reach_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    code, err = _run(["sim", "--target", "100", "100", "--duration", "0.5"], capsys)
    assert code == 1  # half a second does not converge from 137 cm away: exit 1, and the note all the same
    assert [ln for ln in err.splitlines() if "beyond the" in ln] == [
        "concord: note: the target lies 141.4 cm from the base, beyond the 5 cm of the robot's arcs laid straight: "
        "the paper's model, which has no length limits, gets there by stretching its chords past their arcs; a robot "
        "description (--robot-file, robots/) sets limits"]
    code, err = _run(["sim", "--duration", "0.5"], capsys)
    assert "beyond the" not in err


def test_a_refused_run_with_a_target_beyond_reach_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    code, err = _run(["sim", "--target", "100", "100", "--record", "run.txt"], capsys)
    assert code == 2 and err.strip().splitlines() == ["concord: error: --record: run.txt: name an MCAP recording "
                                                      "*.mcap"]
    assert not any(tmp_path.iterdir())


def test_sim_says_its_notes_only_once_nothing_can_refuse_the_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The last refusal sim can make is keeping an earlier recording aside: its notes come after it."""
    from concord.config import ConfigError

    monkeypatch.chdir(tmp_path)
    (tmp_path / "old.mcap").write_bytes(b"an earlier recording")

    def refuse(flag: str, path: Path, say: bool = True) -> None:
        raise ConfigError(f"{flag}: cannot move the earlier {path} aside")

    monkeypatch.setattr(cli, "_keep_earlier", refuse)
    code, err = _run(["sim", "--target", "100", "100", "--record", "old.mcap"], capsys)
    assert code == 2 and err.strip().splitlines() == ["concord: error: --record: cannot move the earlier old.mcap "
                                                      "aside"]
    code, err = _run(["sim", str(ROOT / "scenarios" / "faults" / "01_kill_middle.toml"), "--out", "old.mcap"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "injects no faults" not in err


def test_chord_limits_are_the_limits_on_the_papers_model_and_the_arcs_chords_on_the_pcc_plant() -> None:
    """A PCC arc ``L`` bent by ``a`` has the chord ``L sin(a/2) / (a/2)``: at most ``L_max`` (straight), at least
    ``L_min`` bent to ``bend_limit``."""
    soft = {"robot": str(ROOT / "robots" / "soft5.toml")}  # chords or arcs of 0.5 to 1.5 cm, bends up to 3 rad
    assert chord_limits(make_config(None, soft)) == [(0.5, 1.5)] * 5
    pcc = chord_limits(make_config(None, {**soft, "plant": "pcc"}))
    assert pcc is not None and len(pcc) == 5
    for lo, hi in pcc:
        assert hi == 1.5 and lo == pytest.approx(0.5 * math.sin(1.5) / 1.5, rel=1e-15)
    assert chord_limits(RunConfig()) is None


@pytest.mark.parametrize(("target", "plant", "words"), [
    ([14.0, 0.0], "kinematic", ["0.9333 cm", "outside the length limits of segment 15:", "goes past them"]),
    ([14.0, 0.0], "pcc", ["0.9333 cm", "the arcs of segment 15 cannot make",
                          "holds them at their stops, and may not reach it"]),
    ([2.0, 0.0], "kinematic", ["0.1333 cm", "of every segment"]),  # under every L_min, 0.3 to 0.7 cm
])
def test_an_end_the_consensus_puts_outside_the_limits_is_noted(target: list[float], plant: str,
                                                               words: list[str]) -> None:
    """Eq. 33's end, every chord at ``p_d / N``, against each segment's limits (robots/tapered15.toml: 15 cm,
    the tip's segment stretching to 0.9 cm at most): one note naming the segments it breaks."""
    cfg = make_config(None, {"robot": str(ROOT / "robots" / "tapered15.toml"), "target": target, "plant": plant})
    notes = cli.reach_notes(cfg, cfg.waypoints())
    assert len(notes) == 1 and all(w in notes[0] for w in words), notes
    inside = make_config(None, {"robot": str(ROOT / "robots" / "tapered15.toml"), "target": [8.0, 8.0]})
    assert cli.reach_notes(inside, inside.waypoints()) == []  # 0.754 cm: inside every segment's limits


def test_on_the_pcc_plant_with_stops_a_target_beyond_reach_is_short_of_it() -> None:
    cfg = make_config(None, {"robot": str(ROOT / "robots" / "soft5.toml"), "target": [8.0, 0.0], "plant": "pcc"})
    (note,) = cli.reach_notes(cfg, cfg.waypoints())
    assert "beyond the 7.5 cm" in note and "holds its arcs at those stops, short of it" in note


def test_up_notes_a_target_beyond_reach_before_it_starts_anything(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)

    class StartedError(Exception):
        pass

    def stop(_args: object) -> None:  # the call right after the note: no process is started
        raise StartedError

    monkeypatch.setattr(cli, "_warn_of_switches", stop)
    with pytest.raises(StartedError):
        cli.main(["up", "--target", "0", "9", "--run-dir", "r"])
    notes = [ln for ln in capsys.readouterr().err.splitlines() if "beyond the" in ln]
    assert len(notes) == 1 and notes[0].startswith("concord: note: the target lies 9 cm from the base")
