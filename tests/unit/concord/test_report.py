"""A recording read back (``concord.analysis.runlog.read_run``) and drawn (``concord report``, in process).

``read_run`` must give the run the plant made (tips, chords, frames: the plant's own result, bit for
bit), also from a cut or damaged file, where it fills lost ticks forward and marks them; the figures must
draw the paper's closed forms (``|E_0| e^{-Kt}``, ``|p_d| / N``) and break their curves where ticks were lost.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from recordings import Recorded, cut, damaged_copy, record, records, small_chunks, write

from bus_config.wire import codec
from concord.analysis.runlog import read_run, series_from_run, unrecorded_ticks
from concord.analysis.series import read_series
from concord.cli.main import main
from recorder.figures import lost_spans, merge_close_events, write_figures
from recorder.mcap_read import McapFile

N = 5
T = 150
TARGET = [-1.5, 3.0, 1.0]


@pytest.fixture(scope="module")
def run3d(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    return record(tmp_path_factory.mktemp("run") / "run.mcap", segments=N, duration=T * 0.01, target=TARGET)


@pytest.fixture
def drawn(monkeypatch: pytest.MonkeyPatch) -> dict[str, Figure]:
    """The figures ``write_figures`` saves, by file name (nothing is written)."""
    figs: dict[str, Figure] = {}
    monkeypatch.setattr(Figure, "savefig", lambda fig, path, *a, **k: figs.__setitem__(Path(path).name, fig))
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
    assert {p.name for p in written} == {"error.png", "lengths.png", "shapes.png"}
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


def test_events_close_in_time_share_one_label() -> None:
    """A fault and the death it causes 4 ms later are one line on the plot, not two overlapping labels."""
    events = [(5.004, "death seg3"), (5.0, "fault seg3: kill"), (12.0, "rejoin seg3"), (12.5, "fault_end")]
    assert merge_close_events(events, 0.2) == [(5.0, "fault seg3: kill / death seg3"), (12.0, "rejoin seg3"),
                                               (12.5, "fault_end")]
    assert merge_close_events(events, 1.0) == [(5.0, "fault seg3: kill / death seg3"),
                                               (12.0, "rejoin seg3 / fault_end")]
    assert merge_close_events([], 1.0) == []
    many = [(1.0, "fault seg3: kill:seg3@1s"), (1.0, "fault seg2: stop:seg2@1s"), (1.01, "death seg3")]
    assert merge_close_events(many, 0.1) == [(1.0, "fault seg3: kill:seg3@1s +2 more")]


# ---------------------------------------------------------------- concord report, in process


def test_report_of_a_recording_writes_the_figures(run3d: Recorded, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    assert main(["report", str(run3d.path), "--out", str(tmp_path / "figs")]) == 0
    out = capsys.readouterr()
    assert [Path(p).name for p in out.out.split()] == ["lengths.png", "error.png", "shapes.png"]
    assert all((tmp_path / "figs" / name).stat().st_size > 0 for name in ("lengths.png", "error.png", "shapes.png"))
    assert out.err == ""


def test_report_of_a_damaged_file_says_so(run3d: Recorded, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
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
