"""``concord replay``: an MCAP into Rerun; values read back from the .rrd equal the MCAP's."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from proc_helpers import run_cli

from bus_config.wire import codec

N = 5
TICKS = 150


@pytest.fixture(scope="module")
def sim_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``concord sim --record``: a 3D target, so that arcs leave the plane."""
    path = tmp_path_factory.mktemp("sim") / "run.mcap"
    r = run_cli(["sim", "--segments", str(N), "--target", "-1.5", "3", "1", "--duration", str(TICKS * 0.01),
                 "--record", str(path), "--json"])
    assert r.returncode in (0, 1), r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["mcap"] == str(path)
    return path


def _mcap_values(path: Path) -> dict:
    """Tick-indexed values decoded straight from the MCAP (our schema classes, no rerun_view code)."""
    from recorder.mcap_read import McapFile

    tips, errors, senses = {}, {}, {}
    with McapFile(path) as mf:
        for ch, _l, _p, _s, data in mf.messages(("tip", "term", "sense")):
            msg = codec.decode(ch.kind, data)
            if msg.stage:
                continue
            if ch.kind == "tip":
                tips[msg.tick] = list(msg.tip)
            elif ch.kind == "term":
                errors[msg.tick] = msg.error
            else:
                senses.setdefault(msg.tick, {})[msg.index] = (list(msg.p), list(msg.rel))
    return {"tips": tips, "errors": errors, "senses": senses}


def _rrd_columns(rrd: Path) -> dict[str, dict[int, object]]:
    """entity -> {tick: component value} for the temporal chunks of an .rrd."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[int, object]] = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if "tick" not in names:
            continue
        comp = next((n for n in names if n.split(":")[-1] in ("positions", "scalars", "strips", "text")), None)
        if comp is None:
            continue
        col = out.setdefault(chunk.entity_path, {})
        for t, v in zip(rb.column("tick").to_pylist(), rb.column(comp).to_pylist(), strict=True):
            col[t] = v
    return out


def test_replay_rrd_verifies_and_holds_the_mcap_values(sim_mcap: Path, tmp_path: Path,
                                                       rerun_env: dict[str, str]) -> None:
    from plant.kinematics import arc_points, chord_lengths, global_chords, rotations_from_relative, segment_bases

    rrd = tmp_path / "replay.rrd"
    r = run_cli(["replay", str(sim_mcap), "--save", str(rrd), "--json"], env=rerun_env)
    assert r.returncode == 0, r.stderr
    stats = json.loads(r.stdout.strip().splitlines()[-1])
    assert stats["complete"] and stats["ticks"] == TICKS + 1  # ticks 0..T drawn: the final configuration too
    v = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], env=rerun_env,
                       capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stdout + v.stderr

    ref = _mcap_values(sim_mcap)
    cols = _rrd_columns(rrd)
    for e in ("/robot/arcs", "/robot/links", "/robot/tip", "/robot/target", "/robot/waypoints", "/plots/error",
              "/events", *(f"/plots/length/{i}" for i in range(1, N + 1))):
        assert e in cols, e
    # tip: float32 positions, one per tick 0..T
    assert sorted(cols["/robot/tip"]) == list(range(TICKS + 1))
    for k, pos in cols["/robot/tip"].items():
        np.testing.assert_array_equal(np.float32(pos[0]), np.float32(ref["tips"][k]))
    # error: float64, exactly the leader's |E|
    assert cols["/plots/error"] == {k: [e] for k, e in ref["errors"].items()}
    # lengths |p_i|: float64, exactly
    for i in range(1, N + 1):
        got = cols[f"/plots/length/{i}"]
        assert sorted(got) == list(range(TICKS + 1))
        want = {k: float(chord_lengths(np.array(f[i][0]))) for k, f in ref["senses"].items()}
        assert got == {k: [w] for k, w in want.items()}, i
    # arcs: every segment's soft arc, chained from rel_i, as float32
    ticks = sorted(ref["senses"])
    P = np.array([[ref["senses"][k][i][0] for i in range(1, N + 1)] for k in ticks])
    REL = np.array([[ref["senses"][k][i][1] for i in range(1, N + 1)] for k in ticks]).reshape(len(ticks), N, 3, 3)
    R = rotations_from_relative(REL)
    arcs = arc_points(P, R, 16)
    assert sorted(cols["/robot/arcs"]) == ticks == list(range(TICKS + 1))  # the last configuration is drawn
    for row, k in enumerate(ticks):
        np.testing.assert_array_equal(np.array(cols["/robot/arcs"][k], dtype=np.float32), arcs[row].astype(np.float32))
    assert np.abs(arcs[..., 2]).max() > 1e-3  # the 3D target bent the arcs out of the plane
    bases = segment_bases(P, R)
    links = np.stack((bases, bases + global_chords(P, R)), axis=-2)
    k = ticks[-1]
    np.testing.assert_array_equal(np.array(cols["/robot/links"][k], dtype=np.float32), links[-1].astype(np.float32))
    np.testing.assert_allclose(links[-1, -1, 1], ref["tips"][TICKS], rtol=0, atol=1e-12)  # it ends at the final tip


def test_rerun_cli_decodes_our_mcap_natively(sim_mcap: Path, tmp_path: Path, rerun_env: dict[str, str]) -> None:
    """``rerun RUN.mcap --save x.rrd``: Rerun's own MCAP importer reads our protobuf channels field by field."""
    from rerun.chunk import RrdReader

    from bus_config.transport.session import free_port

    rrd = tmp_path / "native.rrd"
    r = subprocess.run([sys.executable, "-m", "rerun", str(sim_mcap), "--port", str(free_port()), "--save", str(rrd)],
                       env=rerun_env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    v = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], env=rerun_env,
                       capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stdout + v.stderr
    tips = {}
    entities = set()
    for chunk in RrdReader(rrd).stream().to_chunks():
        entities.add(chunk.entity_path)
        rb = chunk.to_record_batch()
        if chunk.entity_path == "/concord/arm/tip" and "concord.v1.Tip:message" in rb.schema.names:
            for row in rb.column("concord.v1.Tip:message").to_pylist():
                for m in row:  # one decoded protobuf message per row, as a struct
                    tips[(m.get("tick") or 0, m.get("stage") or 0)] = m["tip"]
    assert {f"/concord/arm/seg/{i}/{k}" for i in range(1, N + 1) for k in ("sense", "state", "cmd")} <= entities
    assert {"/concord/arm/tip", "/concord/arm/leader/term", "/concord/arm/event", "/scene"} <= entities
    ref = _mcap_values(sim_mcap)["tips"]
    assert {k: v for (k, s), v in tips.items() if s == 0} == ref


def _small_chunks(src_path: Path, path: Path) -> int:
    """Rewrite a run as the recorder does (4 KB chunks); returns its message count."""
    from recorder.mcap_out import McapLog
    from recorder.mcap_read import McapFile

    with McapFile(src_path) as src, McapLog(path, chunk_size=4096) as dst:
        n = 0
        for ch, log_time, pub, _seq, data in src.messages():
            if ch.kind is None:
                continue
            dst.write_topic(ch.topic, data, log_time, pub)
            n += 1
    return n


def test_replay_of_a_truncated_file(sim_mcap: Path, tmp_path: Path, rerun_env: dict[str, str]) -> None:
    """Cut a recorder-style file (small chunks) anywhere: every complete chunk is replayed."""
    from recorder.mcap_read import McapFile

    small = tmp_path / "small.mcap"
    n = _small_chunks(sim_mcap, small)
    size = small.stat().st_size
    seen = []
    for cut in (3 * size // 10, size // 2, 7 * size // 10):
        part = tmp_path / f"cut{cut}.mcap"
        with open(small, "rb") as f, open(part, "wb") as g:
            g.write(f.read(cut))
        with McapFile(part) as mf:
            m = sum(1 for _ in mf.messages())
            assert not mf.complete and mf.chunks > 0
        seen.append(m)
        rrd = tmp_path / f"cut{cut}.rrd"
        r = run_cli(["replay", str(part), "--save", str(rrd), "--json"], env=rerun_env)
        assert r.returncode == 0, r.stderr
        assert "truncated file" in r.stdout
        assert json.loads(r.stdout.strip().splitlines()[-1])["messages"] == m
    assert 0 < seen[0] < seen[1] < seen[2] < n
    shutil.rmtree(tmp_path, ignore_errors=True)


def _chunk_bodies(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of the body of every top-level chunk record of an MCAP file, in file order."""
    import struct

    pos, out = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            out.append((pos + 9, pos + 9 + length))
        if op == 0x0F:  # data end
            break
        pos += 9 + length
    return out


def _damaged_copy(sim_mcap: Path, tmp_path: Path) -> tuple[Path, list[tuple[int, int]]]:
    """``sim_mcap`` rewritten in small chunks, one byte flipped inside the middle one; and the chunk bodies."""
    small = tmp_path / "small.mcap"
    _small_chunks(sim_mcap, small)
    data = bytearray(small.read_bytes())
    bodies = _chunk_bodies(data)
    assert len(bodies) > 4
    start, end = bodies[len(bodies) // 2]
    data[(start + end) // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    return bad, bodies


def test_a_damaged_chunk_inside_a_whole_file_is_skipped_and_named(sim_mcap: Path, tmp_path: Path,
                                                                  rerun_env: dict[str, str]) -> None:
    """One flipped byte inside a middle chunk: the chunks after it are still read, and every reader says
    a chunk was skipped (it used to stop there and call the file truncated)."""
    from recorder.mcap_read import McapFile

    bad, bodies = _damaged_copy(sim_mcap, tmp_path)
    with McapFile(bad) as mf:
        tip_ticks = {codec.decode("tip", m[4]).tick for m in mf.messages(("tip",))}
        assert mf.complete and mf.bad_chunks == 1 and mf.chunks == len(bodies) - 1
    assert TICKS in tip_ticks and 0 in tip_ticks  # the first and the last chunks are read
    assert len(tip_ticks) < TICKS + 1  # the damaged one's ticks are not

    r = run_cli(["replay", str(bad), "--save", str(tmp_path / "bad.rrd"), "--json"], env=rerun_env)
    assert r.returncode == 0, r.stderr
    assert "1 damaged chunk skipped" in r.stdout and "truncated" not in r.stdout, r.stdout
    stats = json.loads(r.stdout.strip().splitlines()[-1])
    assert stats["complete"] and stats["bad_chunks"] == 1
    r = run_cli(["resim", str(bad), "--check", "--json"])
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 damaged chunk skipped" in r.stdout.splitlines()[0], r.stdout
    report = json.loads(r.stdout.strip().splitlines()[-1])
    assert report["bad_chunks"] == 1 and report["mismatches"] == 0 and report["commands_checked"] > 0
    r = run_cli(["report", str(bad), "--out", str(tmp_path / "figs")])
    assert r.returncode == 0, r.stderr
    assert "1 damaged chunk skipped" in r.stderr, r.stderr


def test_replay_bad_input_is_one_line_exit_2(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    for args in (["replay", str(tmp_path / "missing.mcap")], ["replay", str(junk)], ["resim", str(junk)],
                 ["report", str(junk), "--out", str(tmp_path / "o")]):
        r = run_cli(args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def test_report_names_what_is_wrong_with_its_input(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x80\x04 pickled, not an mcap")
    for target, words in ((tmp_path / "missing.mcap", "no such file"), (junk, "not an MCAP file")):
        r = run_cli(["report", str(target), "--out", str(tmp_path / "o")])
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert r.stderr.startswith(f"concord: error: {target}: {words}"), r.stderr


@pytest.mark.parametrize("argv", [["replay", "MCAP"], ["up", "--rerun", "save:live.rrd", "--duration", "1"]])
def test_without_the_rerun_sdk_the_fix_is_named_before_anything_runs(
        argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """``replay`` and ``up --rerun`` need the viz extra: one line with the fix, exit 2, no process started."""
    import importlib.util

    from concord.cli import main as cli

    mcap = tmp_path / "run.mcap"
    mcap.write_bytes(b"\x89MCAP0\r\n")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rerun" else real(name, *a))
    monkeypatch.chdir(tmp_path)
    assert cli.main([str(mcap) if a == "MCAP" else a for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install \".[viz]\" in the repository" in err[0], err
    assert not (tmp_path / "runs").exists() and not (tmp_path / "run.rrd").exists()


def test_sim_time_column_is_rounded_to_whole_nanoseconds() -> None:
    """The Rerun ``sim_time`` timeline carries round(t * 1e9) ns, as the MCAP publish times do."""
    from recorder.rerun_view import _nanoseconds

    ticks = np.arange(0, 2000)
    times = ticks * 0.01  # 819 * 0.01 = 8.190000000000001, 8.19 s truncates to 8189999999 ns
    ns = _nanoseconds(times).astype(np.int64)
    assert ns.tolist() == (ticks * 10_000_000).tolist()


def test_recorder_without_the_rerun_sdk_refuses_rerun_at_once(monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    """``python -m recorder --rerun ...`` (as compose runs it) names the fix instead of a traceback in its log."""
    import importlib.util

    import recorder.process as rp

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rerun" else real(name, *a))
    assert rp.main(["--rerun", "save:x.rrd", "--out", str(tmp_path / "r.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("recorder: error: --rerun: the Rerun SDK is not installed"), err
    assert not (tmp_path / "r.mcap").exists()


def test_report_events_close_in_time_share_one_label() -> None:
    """A fault and the death it causes 4 ms later are one line on the plot, not two overlapping labels."""
    from recorder.figures import merge_close_events

    events = [(5.004, "death seg3"), (5.0, "fault seg3: kill"), (12.0, "rejoin seg3"), (12.5, "fault_end")]
    assert merge_close_events(events, 0.2) == [(5.0, "fault seg3: kill / death seg3"), (12.0, "rejoin seg3"),
                                               (12.5, "fault_end")]
    assert merge_close_events(events, 1.0) == [(5.0, "fault seg3: kill / death seg3"),
                                               (12.0, "rejoin seg3 / fault_end")]
    assert merge_close_events([], 1.0) == []
    many = [(1.0, "fault seg3: kill:seg3@1s"), (1.0, "fault seg2: stop:seg2@1s"), (1.01, "death seg3")]
    assert merge_close_events(many, 0.1) == [(1.0, "fault seg3: kill:seg3@1s +2 more")]


def test_report_draws_the_ticks_a_damaged_chunk_lost_as_a_gap(sim_mcap: Path, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """The reader fills a lost stretch forward (resim and replay need a value per tick); the figures drew
    that as a robot standing still. Now the curves break there, over a grey band named in the legend."""
    from matplotlib.figure import Figure

    from concord.analysis.runlog import read_run, series_from_run
    from recorder.figures import write_figures
    from recorder.mcap_read import McapFile

    bad, _bodies = _damaged_copy(sim_mcap, tmp_path)
    with McapFile(bad) as mf:
        tip_ticks = {codec.decode("tip", m[4]).tick for m in mf.messages(("tip",))}
    run = read_run(bad)
    lost = np.flatnonzero(run.unrecorded)
    assert set(range(TICKS + 1)) - tip_ticks <= set(lost.tolist()) and len(lost) > 0
    assert not run.unrecorded[0] and not run.unrecorded[TICKS]
    assert not read_run(sim_mcap).unrecorded.any()  # the whole file lost nothing

    drawn: dict[str, Figure] = {}
    monkeypatch.setattr(Figure, "savefig", lambda fig, path, *a, **k: drawn.__setitem__(Path(path).name, fig))
    write_figures(series_from_run(run), tmp_path / "figs")
    error_ax, lengths_ax = drawn["error.png"].axes[0], drawn["lengths.png"].axes[0]
    for line in (error_ax.lines[0], *lengths_ax.lines[:N]):  # |E| and the N lengths: NaN exactly where lost
        y = np.asarray(line.get_ydata(), dtype=float)
        assert len(y) == TICKS + 1, line.get_label()
        assert np.isnan(y[lost]).all() and np.isfinite(np.delete(y, lost)).all(), line.get_label()
    for ax in (error_ax, lengths_ax):
        assert "not in the recording" in [t.get_text() for t in ax.get_legend().get_texts()]


def test_lost_ticks_are_grouped_into_spans() -> None:
    from recorder.figures import lost_spans

    assert lost_spans(np.array([False, True, True, False, True])) == [(1, 3), (4, 5)]
    assert lost_spans(np.array([True, False])) == [(0, 1)]
    assert lost_spans(np.zeros(4, dtype=bool)) == []


def test_report_names_a_centralized_run_and_draws_no_consensus_value(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """|p_d|/N is where the consensus law drives the lengths (eq. 33); the centralized controller does not."""
    from matplotlib.figure import Figure

    r = run_cli(["sim", "--controller", "centralized", "--duration", "1", "--out", str(tmp_path / "c")])
    assert r.returncode in (0, 1), r.stderr
    drawn: dict[str, Figure] = {}
    monkeypatch.setattr(Figure, "savefig", lambda fig, path, *a, **k: drawn.__setitem__(Path(path).name, fig))
    from concord.analysis.series import read_series
    from recorder.figures import write_figures

    series = read_series(tmp_path / "c")
    assert series.controller == "centralized"
    write_figures(series, tmp_path / "figs")
    lengths_ax = drawn["lengths.png"].axes[0]
    assert "centralized controller" in lengths_ax.get_title()
    assert not any("consensus" in t.get_text() for t in lengths_ax.get_legend().get_texts())
    assert "centralized controller" in drawn["error.png"].axes[0].get_title()


def test_report_draws_a_recording_that_never_heard_the_gain(sim_mcap: Path, tmp_path: Path) -> None:
    """A recording without the leader's announcement (K and gamma unknown, NaN): the figures are still
    drawn, without the closed-form curve (matplotlib refused NaN axis limits before)."""
    from concord.analysis.runlog import read_run, series_from_run
    from recorder.figures import write_figures

    series = series_from_run(read_run(sim_mcap))
    series.gain = series.gamma = float("nan")
    written = write_figures(series, tmp_path / "figs")
    assert {p.name for p in written} >= {"error.png", "lengths.png"} and all(p.stat().st_size > 0 for p in written)


@pytest.fixture
def mute_server() -> Iterator[str]:
    """A Rerun URL whose port accepts connections and never reads or answers (a hung viewer)."""
    import socket
    import threading

    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(16)
    held: list[socket.socket] = []

    def accept() -> None:
        while True:
            try:
                held.append(listener.accept()[0])
            except OSError:  # closed at the end of the test
                return

    threading.Thread(target=accept, daemon=True).start()
    try:
        yield f"rerun+http://127.0.0.1:{listener.getsockname()[1]}/proxy"
    finally:
        listener.close()
        for conn in held:
            conn.close()


def test_a_hung_viewer_costs_neither_the_recording_nor_the_run(tmp_path: Path, mute_server: str,
                                                               rerun_env: dict[str, str]) -> None:
    """The recorder closed its live stream before its MCAP, with no time limit: against a viewer that
    accepts and never reads, a 2 s run took 60 s, the launcher killed the recorder, and the MCAP was
    truncated. Now the file is whole, the run says the stream failed, and replay gives up in bounded time."""
    from recorder.mcap_read import McapFile

    run_dir = tmp_path / "run"
    up = run_cli(["up", "--segments", "3", "--duration", "1", "--run-dir", str(run_dir), "--rerun", mute_server],
                 timeout=180, env=rerun_env)
    assert up.returncode in (0, 1), up.stderr[-2000:]
    assert f"the live Rerun stream ({mute_server}) failed" in up.stderr and "the MCAP is whole" in up.stderr
    with McapFile(run_dir / "run.mcap") as f:
        assert sum(1 for _ in f.messages(("tip",))) == 101
        assert f.complete
    replayed = run_cli(["replay", str(run_dir), "--connect", mute_server], timeout=120, env=rerun_env)
    assert replayed.returncode == 3, replayed.stderr[-2000:]
    assert f"concord: error: --connect {mute_server}: the Rerun stream did not" in replayed.stderr


@pytest.mark.parametrize(("argv", "words"), [
    (["--connect", "rerun+http://127.0.0.1:9876"], ["--connect", "ends in /proxy"]),
    (["--connect", "spawn"], ["--connect", "'spawn'", "--spawn starts a viewer"]),
    (["--connect", "save:x.rrd"], ["--connect", "--save writes a file"]),
])
def test_replay_connect_takes_a_rerun_url_only(sim_mcap: Path, tmp_path: Path, argv: list[str],
                                               words: list[str]) -> None:
    r = run_cli(["replay", str(sim_mcap), *argv])
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert all(w in r.stderr for w in words), r.stderr
    assert not (Path.cwd() / "x.rrd").exists()


def test_spawn_finds_the_viewer_beside_the_interpreter(monkeypatch: pytest.MonkeyPatch) -> None:
    """``.venv/bin/concord up --rerun spawn`` (no activated venv) failed: the viewer, .venv/bin/rerun,
    was not on PATH."""
    import os

    from recorder.rerun_view import _viewer_on_path

    monkeypatch.setenv("PATH", "/usr/bin:/bin")
    _viewer_on_path()
    assert os.environ["PATH"].split(os.pathsep) == ["/usr/bin", "/bin", os.path.dirname(sys.executable)]
    _viewer_on_path()  # once only
    assert os.environ["PATH"].split(os.pathsep).count(os.path.dirname(sys.executable)) == 1
    assert (Path(sys.executable).parent / "rerun").exists()  # the viewer the SDK then finds


def test_a_repeated_waypoint_announcement_is_not_drawn_twice(tmp_path: Path) -> None:
    """The leader repeats its waypoints for a recorder that joins late; one that joined in time got
    them twice, and the view logged them (and the target) twice at tick 0."""
    pytest.importorskip("rerun")
    from recorder.messages import parse
    from recorder.rerun_view import RerunView, close_stream, open_stream

    def waypoints(points: list, **extra: object) -> object:
        return parse("event", codec.encode_event("waypoints", "leader", detail={"waypoints": points, **extra}), None)

    rec = open_stream("save:" + str(tmp_path / "w.rrd"))
    view = RerunView(rec)
    view.add("event", waypoints([[1.0, 2.0, 0.0], [0.0, 3.0, 0.0]]))
    view.add("event", waypoints([[0.0, 3.0, 0.0]], start=1, repeated=True))  # a part of the same list
    view.add("event", waypoints([[1.0, 2.0, 0.0], [0.0, 3.0, 0.0]], repeated=True))
    assert len(view._waypoint_rows.ticks) == 1
    view.add("event", waypoints([[5.0, 5.0, 0.0]], repeated=True))  # not the list drawn: drawn
    view.add("event", waypoints([[5.0, 5.0, 0.0]]))  # a new target (not a repeat) with the same points: drawn
    assert len(view._waypoint_rows.ticks) == 3
    view.flush(final=True)
    close_stream(rec)
