"""A recording read back (``concord.analysis.runlog.read_run``) and drawn (``concord report``, in process).

``read_run`` must give the run the plant made (tips, chords, frames: the plant's own result, bit for
bit), also from a cut or damaged file, where it fills lost ticks forward and marks them; the figures must
draw the paper's closed forms (``|E_0| e^{-Kt}``, ``|p_d| / N`` while the chain is whole) and break their curves
where ticks were lost; the shape's figures draw the bends and junction angles an independent computation gives
from the recorded chords and frames, the robot's limits and every limit broken; event labels sit outside the
curves; every figure has a PDF beside its PNG.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.text import Annotation
from recordings import Recorded, cut, damaged_copy, record, records, small_chunks, write

from bus_config.wire import codec
from concord.analysis.runlog import chain_note, read_run, series_from_run, unrecorded_ticks
from concord.analysis.series import read_series
from concord.cli.main import main
from concord.config import make_config
from concord.sim.loopback import LoopbackRun
from recorder.figures import MAX_NOTE_LINES, event_note, lost_spans, merge_close_events, write_figures
from recorder.mcap_read import McapFile

N = 5
T = 150
TARGET = [-1.5, 3.0, 1.0]
EPS = np.finfo(float).eps
FIGURES = ["lengths", "error", "tip", "bends", "shapes"]
LIMITED = {"segments": N, "length": 1.0, "length_limits": [0.5, 1.5], "bend_limit": 1.0}


@pytest.fixture(scope="module")
def run3d(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    return record(tmp_path_factory.mktemp("run") / "run.mcap", segments=N, duration=T * 0.01, target=TARGET)


@pytest.fixture(scope="module")
def limited(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    """A planar regulation on a robot whose chords may stretch from 0.5 to 1.5 cm and bend 1 rad: it breaks both
    (segment 5 stretches beyond 1.5 cm, the arcs bend beyond 1 rad); its config event carries the limits."""
    return record(tmp_path_factory.mktemp("limited") / "run.mcap", robot=LIMITED, duration=3.0)


@pytest.fixture(scope="module")
def killed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A regulation whose segment 3 is killed at tick 100: the chain splits there for good."""
    path = tmp_path_factory.mktemp("killed") / "run.mcap"
    cfg = make_config(None, {"mode": "lockstep", "segments": N, "duration": 2.0})
    run = LoopbackRun(cfg, cfg.waypoints(), record=path)
    run.on_tick(100, lambda: run.bus.kill("seg3"))
    run.run()
    return path


@pytest.fixture
def drawn(monkeypatch: pytest.MonkeyPatch) -> dict[str, Figure]:
    """The figures ``write_figures`` saves, by file name (each file written empty: no drawing)."""
    figs: dict[str, Figure] = {}

    def save(fig: Figure, path: object, *_a: object, **_k: object) -> None:
        figs[Path(str(path)).name] = fig
        Path(str(path)).write_bytes(b"")

    monkeypatch.setattr(Figure, "savefig", save)
    return figs


# ---------------------------------------------------------------- read_run


def test_read_run_is_the_plants_run(run3d: Recorded) -> None:
    run = read_run(run3d.path)
    res = run3d.result
    assert (run.segments, run.dt, run.gain, run.gamma, run.integrator, run.mode) == (N, 0.01, 0.764, 0.01, "euler",
                                                                                     "lockstep")
    assert run.complete and run.bad_chunks == 0 and run.runs_in_file == 1 and not run.unrecorded.any()
    np.testing.assert_array_equal(run.ticks, np.arange(T + 1))
    assert run.tips.tobytes() == np.array(res["tips"], dtype=float).tobytes()
    assert run.p[-1].tobytes() == np.array(res["p"], dtype=float).tobytes()  # the plant's final senses
    np.testing.assert_array_equal(run.waypoints, [TARGET])
    # the leader's |E| per tick: |tip - target| of the same tips
    np.testing.assert_allclose(run.errors, np.linalg.norm(run.tips - TARGET, axis=1), rtol=4 * np.finfo(float).eps)
    # the frames chained from the sensed rel_i are the plant's R_i (a product of N rotations: N ulps)
    np.testing.assert_allclose(run.R[-1], res["R"], rtol=0, atol=8 * N * np.finfo(float).eps)


def _with_forged_last_commands(recs: list) -> list:
    """The last round's commands each preceded by one of absurd rates and followed by a forged repeat: the
    plant refuses the first (beyond its bound on rates) and takes only the first of a round."""
    out = []
    for rec in recs:
        if rec[0].endswith("/cmd") and (msg := codec.decode("cmd", rec[5])).tick == T - 1:
            out.append((*rec[:5], codec.encode_cmd(T - 1, 0, msg.index, [1e9, 0.0, 0.0], [0.0, 0.0, 0.0])))
            out.append(rec)
            out.append((*rec[:5], codec.encode_cmd(T - 1, 0, msg.index, [0.5, 0.5, 0.5], [0.0, 0.0, 0.2])))
        else:
            out.append(rec)
    return out


def test_read_run_of_a_bridged_run_chains_each_frame_onto_the_predecessor_its_sense_names(tmp_path: Path) -> None:
    """Across a bridged gap the plant senses ``rel_i`` relative to the live segment before the gap
    (plant.topology.sensed_rotations): chained onto ``R_{i-1}`` the frames beyond the gap came out wrong."""
    from concord.config import make_config
    from concord.sim.loopback import LoopbackRun

    cfg = make_config(None, {"segments": 6, "duration": 2.0, "repair": "bridge"})
    run = LoopbackRun(cfg, cfg.waypoints(), record=tmp_path / "bridged.mcap")
    run.on_tick(50, lambda: run.bus.kill("seg3"))
    result = run.run()
    log = read_run(tmp_path / "bridged.mcap")
    true_R = np.array(result["R"])
    assert np.abs(log.R[-1] - true_R).max() < 1e-13  # frames chained in another order: round-off only
    assert np.array_equal(log.p[-1], np.array(result["p"]))
    beyond = log.R[-1, 3:]  # seg4..seg6, past the gap: chained the old way they are another rotation
    naive = log.R[-1, 2] @ log.rel[-1, 3]  # onto the dead seg3, which stopped turning when it died
    assert np.abs(naive - true_R[3]).max() > 1e-3 and np.abs(beyond[0] - true_R[3]).max() < 1e-13


def test_read_run_integrates_the_last_step_from_the_last_commands(run3d: Recorded, tmp_path: Path) -> None:
    """A file without the plant's final senses: the last configuration is the plant's step, made again from the
    last round's recorded commands (Lie-Euler), equal to the plant's to round-off; the commands the plant
    refused or never took (a forged repeat of the round) are not used."""
    finals = tmp_path / "nofinal.mcap"
    keep = [r for r in records(run3d.path)
            if not (r[0].endswith("/sense") and codec.decode("sense", r[5]).tick == T)]
    write(finals, _with_forged_last_commands(keep))
    run = read_run(finals)
    assert run.final_from_cmds and not run.unrecorded.any()
    np.testing.assert_allclose(run.p[-1], run3d.result["p"], rtol=0, atol=4 * np.finfo(float).eps)


def test_read_run_of_a_cut_file_fills_forward_and_marks_the_lost_ticks(run3d: Recorded, tmp_path: Path) -> None:
    small = tmp_path / "small.mcap"
    small_chunks(run3d.path, small)
    part = cut(small, tmp_path / "cut.mcap", small.stat().st_size // 2)
    run = read_run(part)
    assert not run.complete
    last = len(run.ticks) - 1
    assert 0 < last < T
    full = read_run(run3d.path)
    assert run.tips.tobytes() == full.tips[: last + 1].tobytes()  # what was read is what was recorded


def test_read_run_marks_the_ticks_a_damaged_chunk_lost(run3d: Recorded, tmp_path: Path) -> None:
    bad, _ = damaged_copy(run3d.path, tmp_path)
    with McapFile(bad) as mf:
        tip_ticks = {codec.decode("tip", m[4]).tick for m in mf.messages(("tip",))}
    run = read_run(bad)
    lost = np.flatnonzero(run.unrecorded)
    assert run.bad_chunks == 1 and len(lost) > 0
    assert set(range(T + 1)) - tip_ticks <= set(lost.tolist())
    assert not run.unrecorded[0] and not run.unrecorded[T]
    before = lost[0] - 1
    np.testing.assert_array_equal(run.tips[lost[0]], run.tips[before])  # filled forward from the tick before


def test_unrecorded_ticks() -> None:
    senses = {0: {1: 0}, 1: {1: 0}, 3: {1: 0}}
    np.testing.assert_array_equal(unrecorded_ticks(3, {0: 1, 2: 1, 3: 1}, senses, False), [False, True, True, False])
    np.testing.assert_array_equal(unrecorded_ticks(1, {0: 1, 1: 1}, {0: {1: 0}}, True), [False, False])


def test_read_run_refuses_a_file_without_tips(tmp_path: Path) -> None:
    empty = tmp_path / "events.mcap"
    write(empty, records_of_events(tmp_path))
    with pytest.raises(ValueError, match="no tip messages"):
        read_run(empty)


def records_of_events(tmp_path: Path) -> list:
    """The events of a tiny recorded run, and nothing else: a concord file without a run in it."""
    run = record(tmp_path / "tiny.mcap", segments=2, duration=0.05)
    return [r for r in records(run.path) if r[0].endswith("/event")]


# ---------------------------------------------------------------- the figures


def test_the_error_figure_draws_the_closed_form(run3d: Recorded, tmp_path: Path, drawn: dict[str, Figure]) -> None:
    """error.png: the recorded |E| and |E_0| e^{-K t} (eq. 26) with t = k dt; lengths.png: |p_d| / N (eq. 33)."""
    written = write_figures(series_from_run(read_run(run3d.path)), tmp_path / "figs")
    assert [p.name for p in written] == [f"{name}.{ext}" for name in FIGURES for ext in ("png", "pdf")]
    ax = drawn["error.png"].axes[0]
    measured, closed = (np.asarray(line.get_ydata(), dtype=float) for line in ax.lines[:2])
    t = np.arange(T + 1) * 0.01
    e = np.linalg.norm(np.array(run3d.result["tips"]) - TARGET, axis=1)
    np.testing.assert_allclose(measured, e, rtol=4 * np.finfo(float).eps)
    np.testing.assert_allclose(closed, e[0] * np.exp(-0.764 * t), rtol=4 * np.finfo(float).eps)
    assert ax.get_yscale() == "log"
    lengths = drawn["lengths.png"].axes[0]
    consensus = [line for line in lengths.lines if "consensus" in str(line.get_label())]
    assert len(consensus) == 1
    assert consensus[0].get_ydata()[0] == pytest.approx(np.linalg.norm(TARGET) / N, rel=4 * np.finfo(float).eps)
    p = read_run(run3d.path).p
    for i in range(N):  # |Gp_i| = |R_i p_i| = |p_i|, to the round-off of the chained frames (N products)
        np.testing.assert_allclose(lengths.lines[i].get_ydata(), np.linalg.norm(p[:, i], axis=1),
                                   rtol=8 * N * np.finfo(float).eps)


def test_the_figures_draw_the_lost_ticks_as_a_gap(run3d: Recorded, tmp_path: Path, drawn: dict[str, Figure]) -> None:
    """The reader fills a lost stretch forward (resim and replay need a value per tick); the figures break
    their curves there, over a grey band named in the legend, rather than draw a robot standing still."""
    bad, _ = damaged_copy(run3d.path, tmp_path)
    run = read_run(bad)
    lost = np.flatnonzero(run.unrecorded)
    write_figures(series_from_run(run), tmp_path / "figs")
    error_ax, lengths_ax = drawn["error.png"].axes[0], drawn["lengths.png"].axes[0]
    for line in (error_ax.lines[0], *lengths_ax.lines[:N]):  # |E| and the N lengths: NaN exactly where lost
        y = np.asarray(line.get_ydata(), dtype=float)
        assert len(y) == T + 1, line.get_label()
        assert np.isnan(y[lost]).all() and np.isfinite(np.delete(y, lost)).all(), line.get_label()
    for ax in (error_ax, lengths_ax):
        assert "not in the recording" in [t.get_text() for t in ax.get_legend().get_texts()]


def test_lost_ticks_are_grouped_into_spans() -> None:
    assert lost_spans(np.array([False, True, True, False, True])) == [(1, 3), (4, 5)]
    assert lost_spans(np.array([True, False])) == [(0, 1)]
    assert lost_spans(np.zeros(4, dtype=bool)) == []


def test_a_recording_that_never_heard_the_gain_is_drawn_without_the_closed_form(run3d: Recorded, tmp_path: Path,
                                                                                drawn: dict[str, Figure]) -> None:
    """No leader announcement (K and gamma unknown, NaN): the figures are drawn, without the closed form."""
    series = series_from_run(read_run(run3d.path))
    series.gain = series.gamma = float("nan")
    written = write_figures(series, tmp_path / "figs")
    assert {p.name for p in written} >= {"error.png", "lengths.png"}
    labels = [str(line.get_label()) for line in drawn["error.png"].axes[0].lines]
    assert not any("e^{-K" in label for label in labels)


def test_a_centralized_run_is_named_and_draws_no_consensus_value(tmp_path: Path, drawn: dict[str, Figure],
                                                                capsys: pytest.CaptureFixture) -> None:
    """|p_d|/N is where the consensus law drives the lengths (eq. 33); the centralized controller does not."""
    assert main(["sim", "--controller", "centralized", "--duration", "1", "--out", str(tmp_path / "c")]) in (0, 1)
    capsys.readouterr()
    series = read_series(tmp_path / "c")
    assert series.controller == "centralized"
    write_figures(series, tmp_path / "figs")
    lengths_ax = drawn["lengths.png"].axes[0]
    assert "centralized controller" in lengths_ax.get_title()
    assert not any("consensus" in t.get_text() for t in lengths_ax.get_legend().get_texts())
    assert "centralized controller" in drawn["error.png"].axes[0].get_title()


def test_events_close_in_time_share_one_entry_that_names_them_all() -> None:
    """A fault and the death it causes 4 ms later are one line on the plot, not two overlapping labels; the
    entry names every event (no "+1 more"), a repeated one once with its count."""
    events = [(5.004, "death seg3"), (5.0, "fault seg3: kill"), (12.0, "rejoin seg3"), (12.5, "fault_end")]
    assert merge_close_events(events, 0.2) == [(5.0, "fault seg3: kill, death seg3"), (12.0, "rejoin seg3"),
                                               (12.5, "fault_end")]
    assert merge_close_events(events, 1.0) == [(5.0, "fault seg3: kill, death seg3"),
                                               (12.0, "rejoin seg3, fault_end")]
    assert merge_close_events([], 1.0) == []
    many = [(1.0, "fault seg3: kill:seg3@1s"), (1.0, "fault seg2: stop:seg2@1s"), (1.01, "death seg3"),
            (1.02, "deadline_miss"), (1.03, "deadline_miss")]
    assert merge_close_events(many, 0.1) == [
        (1.0, "fault seg3: kill:seg3@1s, fault seg2: stop:seg2@1s, death seg3, deadline_miss x2")]


def test_the_event_list_is_whole_entries_and_says_what_it_leaves_out() -> None:
    numbered = [(k, float(k), f"fault seg{k % 7 + 1}: kill:seg{k % 7 + 1}@{k}s") for k in range(1, 200)]
    note = event_note(numbered)
    lines = note.splitlines()
    assert len(lines) == MAX_NOTE_LINES
    listed = [k for k, _t, label in numbered if f"({k}) t = {k:.4g} s: {label}" in note]
    assert listed == list(range(1, len(listed) + 1))  # whole entries, in order, none cut
    assert lines[-1].startswith(f"... and {len(numbered) - len(listed)} more event")
    assert f"from t = {len(listed) + 1:.4g} s on" in lines[-1]
    assert event_note(numbered[:2]) == "events: (1) t = 1 s: fault seg2: kill:seg2@1s   (2) t = 2 s: fault seg3: " \
                                       "kill:seg3@2s"


def _lines(ax: object, prefix: str = "") -> list[Line2D]:
    return [line for line in ax.lines if str(line.get_label()).startswith(prefix)]  # type: ignore[attr-defined]


def _horizontal_at(ax: object) -> set[float]:
    """The y values of the horizontal lines drawn across the axes (axhline)."""
    return {float(line.get_ydata()[0]) for line in ax.lines  # type: ignore[attr-defined]
            if len(line.get_ydata()) == 2 and line.get_ydata()[0] == line.get_ydata()[1]
            and tuple(line.get_xdata()) == (0, 1)}


def _recorded_limits(path: Path) -> list[tuple[float, int, str, float, float]]:
    """The plant's limit events, decoded straight from the file (the ``mcap`` package, our schema)."""
    out = []
    for rec in records(path):
        if rec[0].endswith("/event") and (ev := codec.decode("event", rec[5])).kind == "limit":
            d = json.loads(ev.detail)
            out.append((ev.sim_time, ev.segment, d["limit"], d["value"], d["bound"]))
    return out


def test_the_length_figure_draws_the_limits_and_marks_every_limit_broken(limited: Recorded, tmp_path: Path,
                                                                        drawn: dict[str, Figure]) -> None:
    """A line at L_min and at L_max (from the run's config event), a cross at the time and length of every
    length limit the plant reported."""
    run = read_run(limited.path)
    assert run.config["length_limits"] == [[0.5, 1.5]] * N
    write_figures(series_from_run(run), tmp_path / "figs")
    ax = drawn["lengths.png"].axes[0]
    assert {0.5, 1.5} <= _horizontal_at(ax)
    want = [(t, v) for t, _i, what, v, _b in _recorded_limits(limited.path) if what.startswith("length")]
    assert want and any(v > 1.5 for _t, v in want)
    marks = [(float(line.get_xdata()[0]), float(line.get_ydata()[0])) for line in ax.lines
             if line.get_marker() == "X"]
    assert marks == want
    assert "consensus" in " ".join(t.get_text() for t in ax.get_legend().get_texts())  # the chain stayed whole


def test_on_the_pcc_plant_the_length_figure_draws_the_arcs_its_limits_bound(
        tmp_path: Path, capsys: pytest.CaptureFixture, drawn: dict[str, Figure]) -> None:
    """A PCC robot's length limits stop its arcs, not its chords: the figure draws each arc ``L_i`` (solid, from a
    recording the arc of eq. 1 inverted from the chord; from ``sim --out`` the plant's own) beside its chord, and the
    arc that reached its stop runs along the L_max line while its chord, shorter by its bend, stays below it."""
    robot = {**LIMITED, "bend_limit": 3.0}  # bends free enough for segment 5's arc to reach L_max
    recorded = record(tmp_path / "pcc.mcap", robot=robot, plant="pcc", duration=2.0)
    assert main(["sim", "--plant", "pcc", "--robot-file", str(_robot_file(tmp_path, robot)),
                 "--duration", "2", "--out", str(tmp_path / "sim"), "--json"]) in (0, 1)
    capsys.readouterr()
    for series in (series_from_run(read_run(recorded.path)), read_series(tmp_path / "sim")):
        drawn.clear()
        write_figures(series, tmp_path / "figs")
        ax = drawn["lengths.png"].axes[0]
        assert ax.get_ylabel().startswith("arc length") and ax.get_title().startswith("Arc lengths")
        arcs = series.arc_lengths
        assert arcs is not None and arcs.shape == series.p_global.shape[:2]
        chords = np.linalg.norm(series.p_global, axis=2)
        for i in range(N):
            (arc,) = _lines(ax, f"segment {i + 1}")
            np.testing.assert_array_equal(arc.get_ydata(), arcs[:, i])
        assert np.all(arcs >= chords - 1e-12)  # a chord is at most its arc (sinc <= 1)
        held = np.isclose(arcs, 1.5, rtol=0, atol=1e-12)
        assert held.any() and chords[held].max() < 1.5 - 1e-3  # at the stop the arc, bent, not the chord
        assert arcs.max() <= 1.5 + 1e-12 and arcs.min() >= 0.5 - 1e-12
    kinematic = series_from_run(read_run(record(tmp_path / "k.mcap", robot=LIMITED, duration=0.5).path))
    assert kinematic.arc_lengths is None  # the paper's model: its limits bound the chords the figure draws


def _robot_file(root: Path, robot: dict) -> Path:
    path = root / "robot.toml"
    path.write_text("".join(f"{k} = {json.dumps(v)}\n" for k, v in robot.items()))
    return path


def _bends_by_hand(p: np.ndarray) -> np.ndarray:
    """Twice the chord's angle to the frame's x axis, signed by the side it bends to (a planar run)."""
    return 2.0 * np.arctan2(np.cross(np.array([1.0, 0.0, 0.0]), p)[..., 2], p[..., 0])


def _junctions_by_hand(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Arc i ends along the half-turn about its global chord of its start tangent; the angle to the next one."""
    gp = np.einsum("tnij,tnj->tni", R, p)
    c = gp / np.linalg.norm(gp, axis=-1, keepdims=True)
    t0 = R[..., :, 0]
    end = 2.0 * np.sum(c * t0, axis=-1, keepdims=True) * c - t0
    start = t0[:, 1:]
    cross = np.linalg.norm(np.cross(end[:, :-1], start), axis=-1)
    return np.arctan2(cross, np.sum(end[:, :-1] * start, axis=-1))


def test_the_bends_figure_draws_every_bend_and_junction_angle(limited: Recorded, tmp_path: Path,
                                                             drawn: dict[str, Figure]) -> None:
    """bends.png: a_i(t) and the junction angles at every tick, as computed here from the recorded chords and
    frames; the bend limit +-1 rad, and a cross at each bend limit broken (at +-|a_i| as the arc bends)."""
    run = read_run(limited.path)
    write_figures(series_from_run(run), tmp_path / "figs")
    top, bottom = drawn["bends.png"].axes[:2]
    bends = _lines(top, "segment ")
    assert len(bends) == N
    for i, line in enumerate(bends):
        np.testing.assert_allclose(line.get_ydata(), _bends_by_hand(run.p[:, i]), rtol=0, atol=64 * EPS)
    junctions = _lines(bottom, "junction ")
    by_hand = _junctions_by_hand(run.p, run.R)
    for j, line in enumerate(junctions):
        np.testing.assert_allclose(line.get_ydata(), by_hand[:, j], rtol=0, atol=1e-12)
    assert len(junctions) == N - 1 and by_hand.max() > 1e-3  # the run is continuous but not exactly
    assert {1.0, -1.0} <= _horizontal_at(top)
    want = [(t, i, v) for t, i, what, v, _b in _recorded_limits(limited.path) if what == "bend"]
    marks = [(float(line.get_xdata()[0]), float(line.get_ydata()[0])) for line in top.lines
             if line.get_marker() == "X"]
    assert len(marks) == len(want) > 0
    for (t, i, v), (mt, my) in zip(want, marks, strict=True):
        tick = round(t / run.dt)
        assert mt == t and my == pytest.approx(math.copysign(v, _bends_by_hand(run.p[tick, i - 1])), rel=8 * EPS)


def test_a_bend_limit_broken_is_marked_on_the_side_the_arc_bends(tmp_path: Path, drawn: dict[str, Figure]) -> None:
    """The plant reports |a_i|; an arc bent the negative way is marked at -|a_i|, where its line is."""
    from concord.analysis.series import LimitBroken, Series

    ticks = np.arange(11)
    bends = np.stack((-0.1 * ticks, 0.05 * ticks), axis=1)  # segment 1 bends ever more negatively
    series = Series(dt=0.1, gain=1.0, gamma=0.01, tips=np.tile([1.0, 0.0, 0.0], (11, 1)),
                    waypoints=np.array([[1.0, 0.0, 0.0]]), p_global=None, snap_ticks=None, snap_p=None, snap_R=None,
                    events=[], shape_ticks=ticks, bends=bends, junctions=np.zeros((11, 1)), bend_limit=0.75,
                    limits=[LimitBroken(0.8, 1, "bend", 0.8, 0.75)])
    write_figures(series, tmp_path / "figs")
    (mark,) = [line for line in drawn["bends.png"].axes[0].lines if line.get_marker() == "X"]
    assert (float(mark.get_xdata()[0]), float(mark.get_ydata()[0])) == (0.8, -0.8)


def test_the_tip_figure_draws_each_coordinate_beside_the_targets(run3d: Recorded, tmp_path: Path,
                                                                 drawn: dict[str, Figure]) -> None:
    write_figures(series_from_run(read_run(run3d.path)), tmp_path / "figs")
    ax = drawn["tip.png"].axes[0]
    tips = np.array(run3d.result["tips"])
    for c, name in enumerate("xyz"):  # a 3-D target: all three
        (tip,) = _lines(ax, f"tip {name}")
        (target,) = _lines(ax, f"target {name}")
        np.testing.assert_array_equal(tip.get_ydata(), tips[:, c])
        np.testing.assert_array_equal(target.get_ydata(), np.full(len(tips), TARGET[c]))
        np.testing.assert_allclose(tip.get_xdata(), np.arange(T + 1) * 0.01, rtol=4 * EPS)


def test_after_the_chain_splits_the_consensus_value_is_not_drawn(killed: Path, tmp_path: Path,
                                                                 drawn: dict[str, Figure]) -> None:
    """Segment 3 killed at 1 s: the chords agree on nothing like |p_d|/N any more; the legend says why."""
    series = series_from_run(read_run(killed))
    assert series.chain_note == "segment 3 out of the chain from t = 1 s"
    write_figures(series, tmp_path / "figs")
    ax = drawn["lengths.png"].axes[0]
    texts = " ".join(t.get_text() for t in ax.get_legend().get_texts())
    assert "consensus $" not in texts and "no consensus value" in texts and "segment 3" in texts
    consensus = float(np.linalg.norm(read_run(killed).waypoints[-1])) / N
    assert consensus not in _horizontal_at(ax)


def _event(kind: str, segment: int, tick: int) -> SimpleNamespace:
    return SimpleNamespace(kind=kind, segment=segment, tick=tick, sim_time=tick * 0.01, detail="{}")


def test_the_chain_is_whole_again_once_every_segment_is_back() -> None:
    def note(*events: SimpleNamespace) -> str | None:
        return chain_note(SimpleNamespace(events=list(events), dt=0.01))  # type: ignore[arg-type]

    assert note(_event("join", 3, 0)) is None
    assert note(_event("death", 3, 100), _event("rejoin", 3, 300)) is None
    assert note(_event("death", 3, 100), _event("stale", 2, 150), _event("rejoin", 3, 300)) == \
        "segment 2 out of the chain from t = 1.5 s"
    assert note(_event("death", 4, 100), _event("death", 2, 120)) == "segments 2, 4 out of the chain from t = 1 s"
    assert note(_event("leader_lost", 0, 50)) == "no leader from t = 0.5 s"
    assert note(_event("leader_lost", 0, 50), _event("leader_back", 0, 60)) is None


def test_event_labels_sit_above_the_axes_and_are_listed_below(killed: Path, tmp_path: Path,
                                                              drawn: dict[str, Figure]) -> None:
    """Each event line is tagged with its number just above the top spine (outside the curves), and the list
    below the axes names it: "(1) t = 1 s: death seg3"."""
    write_figures(series_from_run(read_run(killed)), tmp_path / "figs")
    for name in ("lengths.png", "error.png", "tip.png", "bends.png"):
        fig = drawn[name]
        notes = [a for ax in fig.axes for a in ax.texts if isinstance(a, Annotation)]
        tags = [a for a in notes if a.get_text() == "1"]
        assert len(tags) == 1, name
        tag = tags[0]
        assert tag.xy == (1.0, 1.0) and tag.xyann[1] > 0 and tag.get_va() == "bottom", name  # above y = 1 (axes)
        listed = [a.get_text() for a in notes if a.get_text().startswith("events:")]
        assert listed == ["events: (1) t = 1 s: death seg3"], (name, listed)
        fig.draw_without_rendering()
        ax = fig.axes[0]
        assert tag.get_window_extent().y0 >= ax.get_window_extent().y1  # wholly above the plotting area


def test_a_simulated_series_keeps_the_shape_and_the_limits_broken(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                                 drawn: dict[str, Figure]) -> None:
    """``concord sim --out`` writes the shape's series and the limits into series.npz: its last row is the
    summary's final bends and junction angle, its limits the run's limit events; ``concord report`` of the
    directory draws them."""
    robot = tmp_path / "limited.toml"
    robot.write_text("segments = 5\nlength_limits = [0.5, 1.5]\nbend_limit = 1.0\n")
    assert main(["sim", "--robot-file", str(robot), "--duration", "2", "--out", str(tmp_path / "run"),
                 "--json"]) in (0, 1)
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    series = read_series(tmp_path / "run")
    assert series.shape_ticks.tolist() == list(range(201))
    assert series.bends[-1].tolist() == summary["final_bends"]
    assert series.junctions[-1].max() == summary["final_junction_angle"]
    np.testing.assert_array_equal(series.length_limits, [[0.5, 1.5]] * N)
    assert series.bend_limit == 1.0
    assert len(series.limits) == summary["limit_violations"] > 0
    first = series.limits[0]
    want = summary["first_violation"]
    assert (round(first.time / 0.01), first.segment, first.limit, first.value, first.bound) == \
        (want["tick"], want["segment"], want["limit"], want["value"], want["bound"])
    write_figures(series, tmp_path / "figs")
    assert {"bends.png", "bends.pdf"} <= set(drawn)
    assert _lines(drawn["bends.png"].axes[0], "segment 1")[0].get_ydata().tolist() == series.bends[:, 0].tolist()


# ---------------------------------------------------------------- concord report, in process


def test_report_of_a_recording_writes_the_figures(run3d: Recorded, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    """A PNG and, beside it for papers, a PDF of each figure."""
    assert main(["report", str(run3d.path), "--out", str(tmp_path / "figs")]) == 0
    out = capsys.readouterr()
    names = [f"{name}.{ext}" for name in FIGURES for ext in ("png", "pdf")]
    assert [Path(p).name for p in out.out.split()] == names
    for name in names:
        head = (tmp_path / "figs" / name).read_bytes()[:8]
        assert head.startswith(b"\x89PNG" if name.endswith(".png") else b"%PDF-"), name
    assert out.err == ""


def test_report_of_a_damaged_file_says_so(run3d: Recorded, tmp_path: Path, capsys: pytest.CaptureFixture,
                                          drawn: dict[str, Figure]) -> None:
    bad, _ = damaged_copy(run3d.path, tmp_path)
    assert main(["report", str(bad), "--out", str(tmp_path / "figs")]) == 0
    assert "1 damaged chunk skipped" in capsys.readouterr().err


def test_report_names_what_is_wrong_with_its_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x80\x04 pickled, not an mcap")
    for target, words in ((tmp_path / "missing.mcap", "no such file"), (junk, "not an MCAP file")):
        assert main(["report", str(target), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1, err
        assert err.startswith(f"concord: error: {target}: {words}"), err


def test_report_of_a_file_with_no_run_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    events = tmp_path / "events.mcap"
    write(events, records_of_events(tmp_path))
    assert main(["report", str(events), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no tip messages" in err, err


# ---------------------------------------------------------------- found by a mutation campaign


def _runs_file(path: Path, runs: list[tuple[int, list[str]]], repeat_first_tip: bool = False) -> Path:
    """An MCAP of plant runs one after the other on one bus, written by hand: each ``(ticks, events)`` is a
    ``start`` event, tips 0..ticks (tick 0 sent twice if ``repeat_first_tip``, as a re-send), then ``events``."""
    from bus_config.wire.keys import Keys
    from recorder.mcap_out import McapLog

    keys = Keys("arm")
    t = 1
    with McapLog(path) as log:
        for r, (ticks, after) in enumerate(runs):
            log.write_topic(keys.event(), codec.encode_event("start", "plant", detail={"dt": 0.01, "run": r}), t)
            t += 1
            for k in [0, *([0] if repeat_first_tip else []), *range(1, ticks + 1)]:
                log.write_topic(keys.tip(), codec.encode_tip(k, 0, 0.01 * k, [float(r), 0.0, 1.0], np.eye(3), 1, 1),
                                t)
                t += 1
            for kind in after:
                log.write_topic(keys.event(), codec.encode_event(kind, "plant", tick=ticks), t)
                t += 1
    return path


def test_a_resent_tick_0_is_the_same_run(tmp_path: Path) -> None:
    """A second tip of tick 0 before any later tick is a re-send, not a new run: one run, its events kept."""
    run = read_run(_runs_file(tmp_path / "resent.mcap", [(3, ["run_end"])], repeat_first_tip=True))
    assert run.runs_in_file == 1 and len(run.ticks) == 4
    assert [e.kind for e in run.events] == ["start", "run_end"]


def test_the_last_run_of_a_file_has_its_own_events_not_the_run_end_of_the_one_before(tmp_path: Path) -> None:
    """Tick 0 again after later ticks starts the file's next run: the run read is the last, with the events that
    came since the run before sent its last tick (its own start) but not that run's ``run_end``."""
    run = read_run(_runs_file(tmp_path / "two.mcap", [(3, ["run_end"]), (2, [])]))
    assert run.runs_in_file == 2 and len(run.ticks) == 3 and run.tips[0].tolist() == [1.0, 0.0, 1.0]
    assert [(e.kind, json.loads(e.detail).get("run")) for e in run.events] == [("start", 1)]


def test_the_chain_note_gives_when_the_chain_first_split_and_the_leader_was_first_lost() -> None:
    """A segment stale again, or the leader lost again, before it came back: the note gives the first time."""
    def note(*events: SimpleNamespace) -> str | None:
        return chain_note(SimpleNamespace(events=list(events), dt=0.01))  # type: ignore[arg-type]

    assert note(_event("stale", 2, 100), _event("stale", 2, 200)) == "segment 2 out of the chain from t = 1 s"
    assert note(_event("leader_lost", 0, 50), _event("leader_lost", 0, 80)) == "no leader from t = 0.5 s"
    assert note(_event("death", 2, 100), _event("join", 2, 0)) == "segment 2 out of the chain from t = 1 s"


def test_limits_broken_are_those_of_the_robots_segments_at_their_sim_time() -> None:
    """Each ``limit`` event of a segment 1..N becomes one excursion at its sim time (tick * dt only when it
    carries none); one of a segment the robot lacks, or of no known limit, is not the robot's."""
    from concord.analysis.runlog import limits_broken

    def limit(segment: int, tick: int, sim_time: float, what: str = "length_max") -> SimpleNamespace:
        return SimpleNamespace(kind="limit", segment=segment, tick=tick, sim_time=sim_time,
                               detail=json.dumps({"limit": what, "value": 1.6, "bound": 1.5}))

    run = SimpleNamespace(segments=3, dt=0.01,
                          events=[limit(2, 10, 0.125), limit(3, 20, 0.0), limit(4, 30, 0.3), limit(1, 5, 0.05, "x")])
    got = limits_broken(run)  # type: ignore[arg-type]
    assert [(b.time, b.segment, b.limit, b.value, b.bound) for b in got] == [(0.125, 2, "length_max", 1.6, 1.5),
                                                                             (20 * 0.01, 3, "length_max", 1.6, 1.5)]


def test_a_join_told_again_to_a_late_recorder_is_no_marker() -> None:
    """Start-up joins (tick 0) and a join repeated for a recorder that came late are not events of the run; a
    join later in the run is, and so is a fault of any kind."""
    from concord.analysis.runlog import _event_label

    def ev(kind: str, tick: int, detail: dict) -> SimpleNamespace:
        return SimpleNamespace(kind=kind, segment=2, tick=tick, sim_time=tick * 0.01, detail=json.dumps(detail))

    assert _event_label(ev("join", 0, {})) is None and _event_label(ev("join", 40, {"repeated": True})) is None
    assert _event_label(ev("join", 40, {})) == "join seg2"
    assert _event_label(ev("fault_drop", 40, {"spec": "drop 0.5"})) == "fault_drop seg2: drop 0.5"


def _without_final_senses(run3d: Recorded) -> list:
    return [r for r in records(run3d.path) if not (r[0].endswith("/sense") and codec.decode("sense", r[5]).tick == T)]


def test_a_command_beyond_the_bound_on_turn_rates_is_not_the_one_the_plant_took(run3d: Recorded,
                                                                              tmp_path: Path) -> None:
    """The plant refuses a command whose ``|omega|`` (not only ``|v|``) is beyond MAX_CMD_RATE: one such before
    each of the last round's commands is not used, and the last configuration is still the plant's."""
    from bus_config.defaults import MAX_CMD_RATE

    out = []
    for rec in _without_final_senses(run3d):
        if rec[0].endswith("/cmd") and (msg := codec.decode("cmd", rec[5])).tick == T - 1:
            out.append((*rec[:5], codec.encode_cmd(T - 1, 0, msg.index, [0.0, 0.0, 0.0],
                                                   [2 * MAX_CMD_RATE, 0.0, 0.0])))
        out.append(rec)
    write(tmp_path / "omega.mcap", out)
    run = read_run(tmp_path / "omega.mcap")
    assert run.final_from_cmds
    np.testing.assert_allclose(run.p[-1], run3d.result["p"], rtol=0, atol=4 * EPS)
    np.testing.assert_allclose(run.R[-1], run3d.result["R"], rtol=0, atol=8 * N * EPS)


def test_a_repeated_tip_of_a_tick_is_not_the_tick_the_plant_sent(run3d: Recorded, tmp_path: Path) -> None:
    """The first tip of a tick is the plant's; a later one of the same tick (a forged or re-sent copy, elsewhere)
    changes nothing read."""
    out = []
    for rec in records(run3d.path):
        out.append(rec)
        if rec[0].endswith("/tip") and (msg := codec.decode("tip", rec[5])).tick in (1, T // 2, T):
            out.append((*rec[:5], codec.encode_tip(msg.tick, 0, msg.sim_time, [9.0, 9.0, 9.0], np.eye(3),
                                                   msg.segments)))
    write(tmp_path / "twice.mcap", out)
    run = read_run(tmp_path / "twice.mcap")
    assert run.tips.tobytes() == np.array(run3d.result["tips"], dtype=float).tobytes()


def test_a_command_recorded_before_its_rounds_sense_is_still_the_rounds(run3d: Recorded, tmp_path: Path) -> None:
    """The recorder hears the plant and the agents over different links: an agent's command of round k may come
    before the plant's sense of round k. It is of the newest round, not an older one: the last step is still
    re-integrated from it (the file lacks the plant's final senses)."""
    recs = _without_final_senses(run3d)
    last_cmds = [r for r in recs if r[0].endswith("/cmd") and codec.decode("cmd", r[5]).tick == T - 1]
    first_sense = next(i for i, r in enumerate(recs)
                       if r[0].endswith("/sense") and codec.decode("sense", r[5]).tick == T - 1)
    rest = [r for r in recs if not any(r is c for c in last_cmds)]
    assert len(last_cmds) == N and len(rest) == len(recs) - N
    write(tmp_path / "early.mcap", rest[:first_sense] + last_cmds + rest[first_sense:])
    run = read_run(tmp_path / "early.mcap")
    assert run.final_from_cmds and not run.unrecorded.any()
    np.testing.assert_allclose(run.p[-1], run3d.result["p"], rtol=0, atol=4 * EPS)


def test_the_error_of_a_tick_is_its_first_stage_0_term(run3d: Recorded, tmp_path: Path) -> None:
    """``errors`` is the leader's |E| of each tick's stage-0 term as the end segment took it: a term of a later
    stage heard first, or a repeat of the round's term after it, is not it (still |tip - target| per tick)."""
    out = []
    for rec in records(run3d.path):
        term = codec.decode("term", rec[5]) if rec[0].endswith("/term") else None
        if term is not None and term.stage == 0:
            out.append((*rec[:5], codec.encode_term(term.tick, 1, term.index, term.u, term.waypoint, 99.0)))
        out.append(rec)
        if term is not None and term.stage == 0:
            out.append((*rec[:5], codec.encode_term(term.tick, 0, term.index, term.u, term.waypoint, 77.0)))
    write(tmp_path / "terms.mcap", out)
    run = read_run(tmp_path / "terms.mcap")
    np.testing.assert_allclose(run.errors, np.linalg.norm(run.tips - TARGET, axis=1), rtol=4 * EPS)


def test_the_runs_config_and_start_are_their_first_events(run3d: Recorded, tmp_path: Path) -> None:
    """A later ``config`` or ``start`` event (a peer's, or one told again) does not replace the run's own: the
    config, dt, integrator and mode read are those the run began with."""
    recs = records(run3d.path)
    ev = next(r for r in recs if r[0].endswith("/event"))
    t = recs[-1][4]
    other = {"dt": 0.5, "integrator": "rk4", "mode": "realtime", "gain": 9.0, "segments": 2}
    extra = [(*ev[:4], t, codec.encode_event("config", "launcher", detail=other)),
             (*ev[:4], t, codec.encode_event("start", "plant", detail=other))]
    write(tmp_path / "again.mcap", recs + extra)
    run, first = read_run(tmp_path / "again.mcap"), read_run(run3d.path)
    assert first.config and first.config.get("gain") != 9.0
    assert run.config == first.config
    assert (run.dt, run.integrator, run.mode) == (0.01, "euler", "lockstep")


def _with_events_changed(recs: list, change: dict) -> list:
    """``recs`` with the detail of each ``start`` and ``config`` event updated by ``change`` (its kind in the key)."""
    out = []
    for rec in recs:
        if rec[0].endswith("/event") and (ev := codec.decode("event", rec[5])).kind in change:
            detail = {**json.loads(ev.detail), **change[ev.kind]}
            rec = (*rec[:5], codec.encode_event(ev.kind, ev.source, tick=ev.tick, sim_time=ev.sim_time,
                                                segment=ev.segment, detail=detail))
        out.append(rec)
    return out


def test_the_runs_dt_is_the_plants_start_not_the_config_told(run3d: Recorded, tmp_path: Path) -> None:
    """The plant's ``start`` event says the step it ran; the ``config`` event's dt is a fallback only."""
    write(tmp_path / "dt.mcap", _with_events_changed(records(run3d.path), {"config": {"dt": 0.02}}))
    assert read_run(tmp_path / "dt.mcap").dt == 0.01


def test_a_realtime_file_without_its_final_senses_is_not_integrated_from_commands(run3d: Recorded,
                                                                                tmp_path: Path) -> None:
    """Only a lockstep plant steps once per round with that round's commands; a realtime one takes whatever
    command it holds each period, so its last tick is not re-integrated: it is filled forward and marked lost."""
    recs = _with_events_changed(_without_final_senses(run3d), {"config": {"mode": "realtime"},
                                                               "start": {"mode": "realtime"}})
    write(tmp_path / "rt.mcap", recs)
    run = read_run(tmp_path / "rt.mcap")
    assert run.mode == "realtime" and not run.final_from_cmds
    assert run.unrecorded[T] and not run.unrecorded[:T].any()
    assert run.p[T].tobytes() == run.p[T - 1].tobytes()


def test_ticks_before_the_first_tip_read_take_the_first_tip_read(run3d: Recorded, tmp_path: Path) -> None:
    """A file whose first tips were lost: the ticks before the first tip read are filled with it (the nearest
    known), not with any later one, and marked lost."""
    lost = 5
    recs = [r for r in records(run3d.path)
            if not (r[0].endswith("/tip") and codec.decode("tip", r[5]).tick < lost)]
    write(tmp_path / "late.mcap", recs)
    run = read_run(tmp_path / "late.mcap")
    tips = np.array(run3d.result["tips"], dtype=float)
    np.testing.assert_array_equal(run.tips[:lost], np.broadcast_to(tips[lost], (lost, 3)))
    assert run.tips[lost:].tobytes() == tips[lost:].tobytes()
    assert run.unrecorded[:lost].all() and not run.unrecorded[lost:].any()


def test_the_last_step_is_not_integrated_from_a_round_with_a_sense_lost(run3d: Recorded, tmp_path: Path) -> None:
    """Re-integrating the last step needs every segment's sense of the last round: with one lost the start of the
    step is not known (its chord only filled forward), so the last tick is not made up from the commands."""
    recs = [r for r in _without_final_senses(run3d)
            if not (r[0].endswith("/sense") and (m := codec.decode("sense", r[5])).tick == T - 1 and m.index == 2)]
    write(tmp_path / "lost.mcap", recs)
    run = read_run(tmp_path / "lost.mcap")
    assert not run.final_from_cmds and run.unrecorded[T]


def test_a_file_without_start_or_config_events_is_read_with_the_defaults(run3d: Recorded, tmp_path: Path) -> None:
    """No ``start`` or ``config`` event (a recorder that came late): dt from the tips' sim times, the plant's
    defaults (lockstep, Euler, bus_config.defaults), so the last step is still the plant's, re-integrated."""
    from bus_config import defaults as D

    recs = [r for r in _without_final_senses(run3d)
            if not (r[0].endswith("/event") and codec.decode("event", r[5]).kind in ("start", "config"))]
    write(tmp_path / "bare.mcap", recs)
    run = read_run(tmp_path / "bare.mcap")
    assert (run.integrator, run.mode) == (D.INTEGRATOR, D.MODE) == ("euler", "lockstep")
    assert run.dt == pytest.approx(0.01, rel=1e-12) and run.final_from_cmds
    np.testing.assert_allclose(run.p[-1], run3d.result["p"], rtol=0, atol=1e-12)


def test_a_re_integrated_last_step_has_the_relative_rotations_of_its_frames(run3d: Recorded, tmp_path: Path) -> None:
    """The last tick made from the commands gives ``rel`` too: the plant's own final senses' (to round-off), each
    ``R_{i-1}^T R_i`` of the frames made (``rel_1 = R_1``)."""
    write(tmp_path / "nofinal.mcap", _without_final_senses(run3d))
    run, full = read_run(tmp_path / "nofinal.mcap"), read_run(run3d.path)
    assert run.final_from_cmds
    np.testing.assert_allclose(run.rel[T], full.rel[T], rtol=0, atol=64 * EPS)
    np.testing.assert_allclose(run.rel[T, 0], run.R[T, 0], rtol=0, atol=4 * EPS)
    np.testing.assert_allclose(run.rel[T, 1], run.R[T, 0].T @ run.R[T, 1], rtol=0, atol=8 * EPS)


def test_without_waypoints_events_the_target_is_the_configs_else_the_last_tip(run3d: Recorded, tmp_path: Path) -> None:
    """No ``waypoints`` event read: the waypoints are the config's target; without one either, the last tip."""
    recs = [r for r in records(run3d.path)
            if not (r[0].endswith("/event") and codec.decode("event", r[5]).kind == "waypoints")]
    write(tmp_path / "nowp.mcap", recs)
    np.testing.assert_array_equal(read_run(tmp_path / "nowp.mcap").waypoints, [TARGET])
    write(tmp_path / "none.mcap", _with_events_changed(recs, {"config": {"target": None}}))
    run = read_run(tmp_path / "none.mcap")
    np.testing.assert_array_equal(run.waypoints, [run3d.result["tips"][-1]])


def test_an_rk4_runs_last_step_is_re_integrated_from_its_four_stages(tmp_path: Path) -> None:
    """RK4 takes four rounds of commands per tick (stages 0..3): the last step made again from them is the
    plant's, to round-off."""
    rk4 = record(tmp_path / "rk4.mcap", segments=3, duration=0.05, target=TARGET, integrator="rk4")
    recs = [r for r in records(rk4.path)
            if not (r[0].endswith("/sense") and codec.decode("sense", r[5]).tick == 5)]
    write(tmp_path / "nofinal.mcap", recs)
    run = read_run(tmp_path / "nofinal.mcap")
    assert run.integrator == "rk4" and run.final_from_cmds
    np.testing.assert_allclose(run.p[-1], rk4.result["p"], rtol=0, atol=1e-12)


def test_event_labels_name_the_segment_only_when_there_is_one_and_prefer_the_spec() -> None:
    """A join after tick 0 (tick 1 too) is a marker; a label names ``segN`` only for a segment's event; its text
    is the fault's spec when the detail gives one, before the fault's kind."""
    from concord.analysis.runlog import _event_label

    def ev(kind: str, segment: int, tick: int, detail: dict) -> SimpleNamespace:
        return SimpleNamespace(kind=kind, segment=segment, tick=tick, sim_time=tick * 0.01, detail=json.dumps(detail))

    assert _event_label(ev("join", 3, 1, {})) == "join seg3"
    assert _event_label(ev("fault", 0, 40, {"fault": "kill"})) == "fault: kill"
    assert _event_label(ev("fault", 2, 40, {"fault": "kill", "spec": "kill:seg2@0.4s"})) == "fault seg2: kill:seg2@0.4s"


def test_a_limit_event_of_no_segment_is_not_the_robots() -> None:
    """Segment 0 (the plant's own events) is no segment of the robot: its ``limit`` event is no excursion."""
    from concord.analysis.runlog import limits_broken

    ev = SimpleNamespace(kind="limit", segment=0, tick=10, sim_time=0.1,
                         detail=json.dumps({"limit": "bend", "value": 1.2, "bound": 1.0}))
    assert limits_broken(SimpleNamespace(segments=3, dt=0.01, events=[ev])) == []  # type: ignore[arg-type]


def test_the_figures_mark_an_event_at_its_sim_time(run3d: Recorded) -> None:
    """An event's marker is at the sim time it carries (tick * dt only without one)."""
    run = read_run(run3d.path)
    run.events = [SimpleNamespace(kind="fault", segment=2, tick=10, sim_time=0.123, detail="{}"),
                  SimpleNamespace(kind="fault", segment=3, tick=20, sim_time=0.0, detail="{}")]
    assert series_from_run(run).events == [(0.123, "fault seg2"), (20 * run.dt, "fault seg3")]


def test_only_the_first_stages_null_space_turn_is_applied(tmp_path: Path) -> None:
    """The plant applies a command's null-space turn at stage 0 only (plant/core.py): one that a later RK4
    stage's command carries (the same rates) changes nothing of the last step made again."""
    rk4 = record(tmp_path / "rk4.mcap", segments=3, duration=0.05, target=TARGET, integrator="rk4")
    out = []
    for rec in records(rk4.path):
        if rec[0].endswith("/sense") and codec.decode("sense", rec[5]).tick == 5:
            continue
        if rec[0].endswith("/cmd") and (m := codec.decode("cmd", rec[5])).tick == 4 and m.stage == 2:
            out.append((*rec[:5], codec.encode_cmd(4, 2, m.index, list(m.v), list(m.omega), [0.5, -0.5, 0.5])))
        out.append(rec)
    write(tmp_path / "turned.mcap", out)
    run = read_run(tmp_path / "turned.mcap")
    assert run.final_from_cmds
    np.testing.assert_allclose(run.p[-1], rk4.result["p"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.R[-1], rk4.result["R"], rtol=0, atol=1e-12)


def test_a_command_the_plant_refuses_for_its_null_space_turn_is_not_the_run(tmp_path: Path) -> None:
    """``read_run`` takes what the plant takes (plant/core.py ``_rates``): a command whose null-space turn is
    beyond MAX_CMD_RATE is refused there, so it is no part of the run here either.  A copy of each last-round
    command with a turn of twice the bound, put before the genuine one, and the final senses gone (so the last
    step is re-integrated from the commands): the last frames are still the plant's own, to round-off."""
    from bus_config.defaults import MAX_CMD_RATE

    rec = record(tmp_path / "run.mcap", segments=3, duration=0.2, target=[-1.5, 3.0, 1.0])
    last = round(0.2 / rec.cfg.dt)
    out = []
    for r in records(rec.path):
        if r[0].endswith("/sense") and codec.decode("sense", r[5]).tick == last:
            continue
        if r[0].endswith("/cmd") and (m := codec.decode("cmd", r[5])).tick == last - 1:
            out.append((*r[:5], codec.encode_cmd(last - 1, 0, m.index, list(m.v), list(m.omega),
                                                 [2 * MAX_CMD_RATE, 0.0, 0.0])))
        out.append(r)
    forged = tmp_path / "forged.mcap"
    write(forged, out)
    run = read_run(forged)
    assert run.final_from_cmds
    assert np.abs(run.R[-1] - np.array(rec.result["R"])).max() < 1e-12
    assert np.abs(run.p[-1] - np.array(rec.result["p"])).max() < 1e-12


# ---------------------------------------------------------------- found by a second mutation campaign


def test_a_tip_of_a_later_stage_is_neither_the_ticks_tip_nor_a_new_run(run3d: Recorded, tmp_path: Path) -> None:
    """``tips`` are the stage-0 tips (an RK4 plant also sends one per trial stage): a later stage's tip heard before
    a tick's stage-0 one is not that tick's, and a later stage's tip of tick 0 heard after later ticks starts no
    new run (only a stage-0 tick 0 does)."""
    out = []
    for rec in records(run3d.path):
        if rec[0].endswith("/tip") and (msg := codec.decode("tip", rec[5])).tick == 10:
            out.append((*rec[:5], codec.encode_tip(10, 1, msg.sim_time, [9.0, 9.0, 9.0], np.eye(3), msg.segments)))
        out.append(rec)
    tip0 = next(r for r in out if r[0].endswith("/tip"))
    out.append((*tip0[:4], out[-1][4], codec.encode_tip(0, 1, 0.0, [9.0, 9.0, 9.0], np.eye(3), N)))
    write(tmp_path / "stages.mcap", out)
    run = read_run(tmp_path / "stages.mcap")
    assert run.runs_in_file == 1 and len(run.ticks) == T + 1
    assert run.tips.tobytes() == np.array(run3d.result["tips"], dtype=float).tobytes()


def test_a_command_at_exactly_the_bound_on_rates_is_one_the_plant_takes(run3d: Recorded, tmp_path: Path) -> None:
    """The plant refuses only rates *beyond* MAX_CMD_RATE (plant/core.py ``_rates``): a last-round command whose
    ``|omega|`` is the bound itself is the round's command, taken whether or not a genuine one follows it."""
    from bus_config.defaults import MAX_CMD_RATE

    only, first = [], []
    for rec in _without_final_senses(run3d):
        if rec[0].endswith("/cmd") and (msg := codec.decode("cmd", rec[5])).tick == T - 1:
            at_bound = (*rec[:5], codec.encode_cmd(T - 1, 0, msg.index, [0.0, 0.0, 0.0], [0.0, 0.0, MAX_CMD_RATE]))
            only.append(at_bound)
            first += [at_bound, rec]
        else:
            only.append(rec)
            first.append(rec)
    write(tmp_path / "only.mcap", only)
    write(tmp_path / "first.mcap", first)
    alone, before = read_run(tmp_path / "only.mcap"), read_run(tmp_path / "first.mcap")
    assert alone.final_from_cmds and before.final_from_cmds
    assert alone.R[T].tobytes() == before.R[T].tobytes() and alone.p[T].tobytes() == before.p[T].tobytes()
    assert np.abs(before.R[T] - np.array(run3d.result["R"])).max() > 1e-3  # the command at the bound was the one used


def test_a_waypoints_part_that_continues_no_list_is_skipped(run3d: Recorded, tmp_path: Path) -> None:
    """A ``waypoints`` part that neither starts nor continues the list (a forged or stray one) is refused by the
    accumulator: the file is still read, with the list the leader announced."""
    recs = records(run3d.path)
    ev = next(r for r in recs if r[0].endswith("/event"))
    stray = codec.encode_event("waypoints", "leader", detail={"waypoints": [[9.0, 9.0, 9.0]], "start": 5, "total": 9})
    write(tmp_path / "stray.mcap", [*recs, (*ev[:4], recs[-1][4], stray)])
    np.testing.assert_array_equal(read_run(tmp_path / "stray.mcap").waypoints, [TARGET])


def test_the_runs_integrator_and_mode_are_the_plants_start_not_the_config_told(run3d: Recorded,
                                                                             tmp_path: Path) -> None:
    """The plant's ``start`` event says how it stepped (it runs Euler whenever it is realtime, whatever the config
    asks); the ``config`` event's integrator and mode are fallbacks only, as its dt is."""
    write(tmp_path / "told.mcap", _with_events_changed(records(run3d.path),
                                                       {"config": {"integrator": "rk4", "mode": "realtime"}}))
    run = read_run(tmp_path / "told.mcap")
    assert run.config["integrator"] == "rk4" and (run.integrator, run.mode) == ("euler", "lockstep")


def test_the_runs_gain_is_the_one_the_leader_announced(run3d: Recorded, tmp_path: Path) -> None:
    """K and gamma are the leader's, as its ``waypoints`` events announce them (the K of the closed form
    ``|E_0| e^{-Kt}``); the ``config`` event's are a fallback for a file without an announcement."""
    write(tmp_path / "gain.mcap", _with_events_changed(records(run3d.path), {"config": {"gain": 9.0, "gamma": 0.5}}))
    run, plain = read_run(tmp_path / "gain.mcap"), read_run(run3d.path)
    assert run.config["gain"] == 9.0 and (run.gain, run.gamma) == (plain.gain, plain.gamma) != (9.0, 0.5)


def test_a_file_of_tick_0_alone_without_senses_is_read(tmp_path: Path) -> None:
    """A recording that ends after the plant's first tip (no sense heard): one tick, its chords unknown and so
    marked unrecorded, nothing re-integrated."""
    run = read_run(_runs_file(tmp_path / "first.mcap", [(0, [])]))
    assert len(run.ticks) == 1 and run.tips.tolist() == [[0.0, 0.0, 1.0]]
    assert not run.final_from_cmds and run.unrecorded.tolist() == [True]


def test_terms_of_ticks_past_the_last_tip_read_are_not_the_run(run3d: Recorded, tmp_path: Path) -> None:
    """The last tips lost (a cut or damaged end) while the leader's terms of those ticks were kept: the run ends at
    the last tip read, and its errors are still ``|tip - target|`` of its own ticks."""
    lost = 3
    recs = [r for r in records(run3d.path) if not (r[0].endswith("/tip") and codec.decode("tip", r[5]).tick > T - lost)]
    assert any(r[0].endswith("/term") and codec.decode("term", r[5]).tick > T - lost for r in recs)
    write(tmp_path / "noend.mcap", recs)
    run = read_run(tmp_path / "noend.mcap")
    assert len(run.ticks) == T - lost + 1
    np.testing.assert_allclose(run.errors, np.linalg.norm(run.tips - TARGET, axis=1), rtol=4 * EPS)


def test_a_re_integrated_last_step_does_not_make_lost_middle_ticks_read(run3d: Recorded, tmp_path: Path) -> None:
    """Only the last tick is made from the commands: a tick in the middle whose senses were all lost stays marked
    unrecorded in a file whose final senses are re-integrated."""
    gone = T // 3
    recs = [r for r in _without_final_senses(run3d)
            if not (r[0].endswith("/sense") and codec.decode("sense", r[5]).tick == gone)]
    write(tmp_path / "hole.mcap", recs)
    run = read_run(tmp_path / "hole.mcap")
    assert run.final_from_cmds
    assert np.flatnonzero(run.unrecorded).tolist() == [gone]


def test_a_segment_not_sensed_yet_has_no_turn_relative_to_the_one_before(run3d: Recorded, tmp_path: Path) -> None:
    """Segment 3's first senses lost: until its first sense read, its ``rel`` is the identity (no turn known) and its
    frame, like every frame, is chained from ``rel`` (``R_3 = R_2 rel_3``), a rotation."""
    lost = 5
    recs = [r for r in records(run3d.path)
            if not (r[0].endswith("/sense") and (m := codec.decode("sense", r[5])).index == 3 and m.tick < lost)]
    write(tmp_path / "late3.mcap", recs)
    run = read_run(tmp_path / "late3.mcap")
    np.testing.assert_array_equal(run.rel[:lost, 2], np.broadcast_to(np.eye(3), (lost, 3, 3)))
    np.testing.assert_allclose(run.R[:, 2], run.R[:, 1] @ run.rel[:, 2], rtol=0, atol=4 * EPS)
    assert np.abs(run.R[1:lost, 1] - np.eye(3)).max() > 1e-9  # segment 2 turned meanwhile: R_3 follows it


def test_the_chain_note_gives_the_sim_time_an_event_carries() -> None:
    """The note's times are the events' own sim times (realtime runs: not tick * dt); tick * dt only without one."""
    def note(*events: SimpleNamespace) -> str | None:
        return chain_note(SimpleNamespace(events=list(events), dt=0.01))  # type: ignore[arg-type]

    death = SimpleNamespace(kind="death", segment=3, tick=100, sim_time=1.234, detail="{}")
    lost = SimpleNamespace(kind="leader_lost", segment=0, tick=50, sim_time=0.0, detail="{}")
    assert note(death, lost) == "segment 3 out of the chain from t = 1.234 s; no leader from t = 0.5 s"


def test_a_limit_event_whose_numbers_are_no_numbers_is_skipped() -> None:
    """A ``limit`` event whose value or bound does not parse as a number (a peer's free text) is no excursion, and
    does not stop the others being read."""
    from concord.analysis.runlog import limits_broken

    def limit(value: object) -> SimpleNamespace:
        return SimpleNamespace(kind="limit", segment=1, tick=10, sim_time=0.1,
                               detail=json.dumps({"limit": "bend", "value": value, "bound": 1.0}))

    got = limits_broken(SimpleNamespace(segments=2, dt=0.01, events=[limit("n/a"), limit(1.2)]))  # type: ignore[arg-type]
    assert [(b.segment, b.limit, b.value) for b in got] == [(1, "bend", 1.2)]


def test_the_limits_drawn_are_only_a_config_events_valid_ones() -> None:
    """The figures' robot limits come from the ``config`` event (RunConfig.to_dict): length limits only as one finite
    ``[min, max]`` per segment, a bend limit only in (0, inf) (plant/robot.py accepts (0, 2 pi)); anything else in
    the file (another robot's, a peer's junk) is no limit, and no error."""
    from concord.analysis.runlog import _limits_of_config

    lengths, bend = _limits_of_config({"length_limits": [[0.5, 1.5]] * 3, "bend_limit": 1.0}, 3)
    assert lengths is not None and lengths.tolist() == [[0.5, 1.5]] * 3 and bend == 1.0
    assert _limits_of_config({"length_limits": [[0.5, 1.5]] * 2}, 3) == (None, None)  # another robot's
    assert _limits_of_config({"length_limits": [[0.5, float("nan")]] * 3}, 3) == (None, None)
    for no_bend in (0.0, -1.0, float("inf"), float("nan")):
        assert _limits_of_config({"bend_limit": no_bend}, 3) == (None, None), no_bend
    assert _limits_of_config({"length_limits": "0.5 to 1.5", "bend_limit": 1.0}, 3) == (None, None)
    assert _limits_of_config({"bend_limit": "stiff"}, 3) == (None, None)


def test_the_snapshots_hold_the_first_and_the_last_tick_however_few_are_asked(run3d: Recorded) -> None:
    """The shape's snapshots always include the start and the end of the run (as the simulator's do)."""
    series = series_from_run(read_run(run3d.path), snapshots=1)
    assert series.snap_ticks.tolist() == [0, T]


def test_a_file_without_a_config_event_is_drawn_as_the_default_controllers(run3d: Recorded, tmp_path: Path) -> None:
    """No ``config`` event (a recorder that came late): the controller is the default, consensus
    (bus_config.defaults.CONTROLLER), so the figures draw its closed forms."""
    from bus_config import defaults as D

    recs = [r for r in records(run3d.path)
            if not (r[0].endswith("/event") and codec.decode("event", r[5]).kind in ("start", "config"))]
    write(tmp_path / "bare.mcap", recs)
    assert series_from_run(read_run(tmp_path / "bare.mcap")).controller == D.CONTROLLER == "consensus"
