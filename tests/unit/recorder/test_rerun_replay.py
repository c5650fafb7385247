"""``concord replay``: an MCAP into Rerun, written as an .rrd by the SDK in process and read back.

The values are checked against the MCAP (decoded with our schema classes, no ``rerun_view`` code), and the
geometry against values computed here by hand: the circle of a known arc length and bend, frames built from
explicit rotations, and the tip as the sum of the chords (eq. 21).  What needs the ``rerun`` CLI binary
(``rerun rrd verify``, its MCAP importer, a live viewer) is in tests/system/test_replay.py.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from recordings import Recorded, cut, damaged_copy, record, small_chunks

from bus_config.wire import codec
from bus_config.wire.keys import Keys
from concord.cli.main import main
from recorder.mcap_out import McapLog
from recorder.mcap_read import McapFile
from recorder.replay import replay

N = 5
T = 150
KEYS = Keys("arm")
F32 = float(np.finfo(np.float32).eps)


@pytest.fixture(scope="module")
def run3d(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    """A 3D target, so that the arcs leave the plane."""
    return record(tmp_path_factory.mktemp("sim") / "run.mcap", segments=N, duration=T * 0.01,
                  target=[-1.5, 3.0, 1.0])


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


def _mcap_values(path: Path) -> dict:
    """Tick-indexed values decoded straight from the MCAP (our schema classes, no rerun_view code)."""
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


def test_replay_holds_the_mcap_values(run3d: Recorded, tmp_path: Path) -> None:
    rrd = tmp_path / "replay.rrd"
    stats = replay(run3d.path, f"save:{rrd}")
    assert stats["complete"] and stats["ticks"] == T + 1 and stats["bad_chunks"] == 0  # ticks 0..T: the last too
    ref = _mcap_values(run3d.path)
    cols = _rrd_columns(rrd)
    for e in ("/robot/arcs", "/robot/links", "/robot/tip", "/robot/target", "/robot/waypoints", "/plots/error",
              "/events", *(f"/plots/length/{i}" for i in range(1, N + 1))):
        assert e in cols, e
    # tip: float32 positions, one per tick 0..T
    assert sorted(cols["/robot/tip"]) == list(range(T + 1))
    for k, pos in cols["/robot/tip"].items():
        np.testing.assert_array_equal(np.float32(pos[0]), np.float32(ref["tips"][k]))
    # error: float64, exactly the leader's |E|
    assert cols["/plots/error"] == {k: [e] for k, e in ref["errors"].items()}
    # lengths |p_i|: float64, the norm of the sensed chord
    for i in range(1, N + 1):
        got = cols[f"/plots/length/{i}"]
        assert sorted(got) == list(range(T + 1))
        for k, f in ref["senses"].items():
            assert got[k][0] == pytest.approx(math.sqrt(sum(x * x for x in f[i][0])), rel=2 * np.finfo(float).eps)
    # the last links end at the recorded final tip (eq. 21: the chords chain from the base to the tip)
    links = np.array(cols["/robot/links"][T], dtype=float)
    np.testing.assert_allclose(links[0][0], 0.0, atol=0)
    np.testing.assert_allclose(links[-1][1], ref["tips"][T], rtol=0, atol=F32 * np.abs(ref["tips"][T]).max())
    assert np.abs(np.array(cols["/robot/arcs"][T])[..., 2]).max() > 1e-3  # the 3D target bent the arcs


# ---------------------------------------------------------------- geometry against values by hand


def _rz(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _circle(L: float, a: float, s: np.ndarray) -> np.ndarray:
    """Points at arc length s L along a planar arc of length L and bend a, in its base frame: the circle of
    radius L/a through the origin, tangent to x there."""
    r = L / a
    return np.stack((r * np.sin(a * s), r * (1.0 - np.cos(a * s)), 0.0 * s), axis=1)


ARCS_BY_HAND = [  # (arc length, bend, this frame's turn from the frame before as a rotation matrix)
    (1.0, 0.6, _rz(0.2)),
    (1.5, -0.9, _rz(0.6)),  # tangent-continuous with the first: it turns by the first one's bend
    (0.8, 1.2, _rz(-0.9) @ _rx(0.7)),  # and a twist about its own x axis: out of the plane
]


def test_replay_draws_known_arcs_and_the_tip_of_eq21(tmp_path: Path) -> None:
    """Three arcs of known length and bend, frames turned by known rotations: every drawn point lies where the
    circle puts it, and the tip is the sum of the global chords (eq. 21), computed here by hand."""
    s = np.linspace(0.0, 1.0, 16)
    rels = [rel for _L, _a, rel in ARCS_BY_HAND]
    frames = [rels[0]]
    for rel in rels[1:]:
        frames.append(frames[-1] @ rel)
    base = np.zeros(3)
    want_arcs, want_links = [], []
    for (L, a, _rel), R in zip(ARCS_BY_HAND, frames, strict=True):
        local = _circle(L, a, s)
        want_arcs.append(base + local @ R.T)
        end = base + R @ local[-1]
        want_links.append([base, end])
        base = end
    tip = base  # eq. 21 by hand: the sum of R_i p_i, p_i the chord from the arc's base to its end
    mcap = tmp_path / "known.mcap"
    with McapLog(mcap) as log:
        log.write_topic(KEYS.event(), codec.encode_event("waypoints", "leader", detail={"waypoints": [tip.tolist()],
                                                                                          "gain": 1.0}), 1)
        for k in range(3):  # three ticks of the same configuration
            t = 0.1 * k
            for i, ((L, a, rel), _R) in enumerate(zip(ARCS_BY_HAND, frames, strict=True), start=1):
                p = _circle(L, a, np.array([1.0]))[0]
                log.write_topic(KEYS.sense(i), codec.encode_sense(k, 0, i, t, p, rel, i > 1, i < 3, i == 3), 10 * k + i)
            log.write_topic(KEYS.tip(), codec.encode_tip(k, 0, t, tip, frames[-1], 3), 10 * k + 5)
            log.write_topic(KEYS.term(), codec.encode_term(k, 0, 3, [0.0, 0.0, 0.0], 0, 0.0), 10 * k + 6)
    rrd = tmp_path / "known.rrd"
    assert replay(mcap, f"save:{rrd}")["ticks"] == 3
    cols = _rrd_columns(rrd)
    for k in range(3):
        arcs = np.array(cols["/robot/arcs"][k], dtype=float)
        assert arcs.shape == (3, 16, 3)
        # Rerun holds float32: each value within half a float32 ulp of the float64 one, below F32 |x|
        np.testing.assert_allclose(arcs, np.array(want_arcs), rtol=0, atol=F32 * np.abs(want_arcs).max())
        np.testing.assert_allclose(np.array(cols["/robot/links"][k], dtype=float), np.array(want_links), rtol=0,
                                   atol=F32 * np.abs(want_links).max())
        np.testing.assert_allclose(np.array(cols["/robot/tip"][k][0]), tip, rtol=0, atol=F32 * np.abs(tip).max())
        assert cols["/plots/length/2"][k] == [pytest.approx(np.linalg.norm(_circle(1.5, -0.9, np.array([1.0]))[0]),
                                                            rel=2 * np.finfo(float).eps)]
    # the twisted arc left the plane, the first two did not
    assert np.abs(np.array(want_arcs)[:2, :, 2]).max() == 0.0 and np.abs(np.array(want_arcs)[2, :, 2]).max() > 0.1


def _arc_colors(rrd: Path) -> dict[int, list[int]]:
    """tick -> the packed RGBA colour of every arc, as logged with the arcs."""
    from rerun.chunk import RrdReader

    out: dict[int, list[int]] = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        if chunk.entity_path != "/robot/arcs" or chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        names = [n for n in rb.schema.names if n.endswith("colors")]
        if names:
            out.update(zip(rb.column("tick").to_pylist(), rb.column(names[0]).to_pylist(), strict=True))
    return out


def _rgba(rgb: tuple[int, int, int]) -> int:
    return (rgb[0] << 24) | (rgb[1] << 16) | (rgb[2] << 8) | 0xFF


def test_an_arc_is_drawn_in_the_warning_colour_while_it_breaks_a_limit(tmp_path: Path) -> None:
    """A robot whose chords may stretch from 0.5 to 1.5 cm: at every tick each arc whose sensed chord (decoded
    from the MCAP here) is longer than 1.5 cm is in the warning colour, every other one in the arcs' colour;
    the plant's limit event is in the event log, at WARN level, saying what broke."""
    from recorder.rerun_view import ARC_COLOR, WARN_COLOR

    run = record(tmp_path / "limited.mcap", segments=N, duration=2.0,
                 robot={"segments": N, "length": 1.0, "length_limits": [0.5, 1.5]})
    rrd = tmp_path / "limited.rrd"
    replay(run.path, f"save:{rrd}")
    colors = _arc_colors(rrd)
    senses = _mcap_values(run.path)["senses"]
    assert sorted(colors) == sorted(senses)
    broke = 0
    for k, frame in senses.items():
        long = [math.sqrt(sum(x * x for x in frame[i][0])) > 1.5 for i in range(1, N + 1)]
        assert colors[k] == [_rgba(WARN_COLOR) if b else _rgba(ARC_COLOR) for b in long], k
        broke += any(long)
    assert 0 < broke < len(senses)  # it broke the limit for a while, then came back inside
    texts = _rrd_columns(rrd)["/events"]
    limits = [t for t in texts.values() if "limit seg5" in str(t)]
    assert len(limits) == 1 and "length_max" in str(limits[0]) and "above its limit 1.5 cm" in str(limits[0])
    shown = str(limits[0]).split("length_max ", 1)[1].split(" cm", 1)[0]
    assert float(shown) > 1.5  # written with the digits that tell it from its limit
    levels = _event_levels(rrd)
    assert levels[next(k for k, t in texts.items() if "limit seg5" in str(t))] == "WARN"


def _event_levels(rrd: Path) -> dict[int, str]:
    from rerun.chunk import RrdReader

    out: dict[int, str] = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        if chunk.entity_path != "/events" or chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        names = [n for n in rb.schema.names if n.endswith("level")]
        for t, v in zip(rb.column("tick").to_pylist(), rb.column(names[0]).to_pylist(), strict=True):
            out[t] = v[0] if isinstance(v, list) else v
    return out


# ---------------------------------------------------------------- cut and damaged files, bad input


def _replay_cli(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    code = main(["replay", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_replay_of_a_cut_file_draws_every_whole_chunk(run3d: Recorded, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    small = tmp_path / "small.mcap"
    total = small_chunks(run3d.path, small)
    seen = []
    for fraction in (0.3, 0.7):
        part = cut(small, tmp_path / f"cut{fraction}.mcap", int(fraction * small.stat().st_size))
        with McapFile(part) as mf:
            m = sum(1 for _ in mf.messages())
        code, out, err = _replay_cli(capsys, str(part), "--save", str(tmp_path / f"cut{fraction}.rrd"), "--json")
        assert code == 0, err
        assert "truncated file" in out
        stats = json.loads(out.strip().splitlines()[-1])
        assert stats["messages"] == m and not stats["complete"]
        seen.append(m)
    assert 0 < seen[0] < seen[1] < total


def test_replay_of_a_damaged_chunk_says_so(run3d: Recorded, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad, _ = damaged_copy(run3d.path, tmp_path)
    code, out, err = _replay_cli(capsys, str(bad), "--save", str(tmp_path / "bad.rrd"), "--json")
    assert code == 0, err
    assert "1 damaged chunk skipped" in out and "truncated" not in out, out
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["complete"] and stats["bad_chunks"] == 1
    assert (tmp_path / "bad.rrd").stat().st_size > 0


def test_replay_bad_input_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    for target in (tmp_path / "missing.mcap", junk):
        code, out, err = _replay_cli(capsys, str(target))
        assert code == 2 and out == "", (target, out, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not (tmp_path / "junk.rrd").exists()


@pytest.mark.parametrize(("argv", "words"), [
    (["--connect", "rerun+http://127.0.0.1:9876"], ["--connect", "ends in /proxy"]),
    (["--connect", "spawn"], ["--connect", "'spawn'", "--spawn starts a viewer"]),
    (["--connect", "save:x.rrd"], ["--connect", "--save writes a file"]),
])
def test_replay_connect_takes_a_rerun_url_only(run3d: Recorded, tmp_path: Path, argv: list[str], words: list[str],
                                               capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    code, _out, err = _replay_cli(capsys, str(run3d.path), *argv)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert all(w in err for w in words), err
    assert not (tmp_path / "x.rrd").exists()


# ---------------------------------------------------------------- the view's details


def test_sim_time_column_is_rounded_to_whole_nanoseconds() -> None:
    """The Rerun ``sim_time`` timeline carries round(t * 1e9) ns, as the MCAP publish times do."""
    from recorder.rerun_view import _nanoseconds

    ticks = np.arange(0, 2000)
    times = ticks * 0.01  # 819 * 0.01 = 8.190000000000001, 8.19 s truncates to 8189999999 ns
    assert _nanoseconds(times).astype(np.int64).tolist() == (ticks * 10_000_000).tolist()


def test_spawn_finds_the_viewer_beside_the_interpreter(monkeypatch: pytest.MonkeyPatch) -> None:
    """``.venv/bin/concord up --rerun spawn`` (no activated venv) failed: the viewer, .venv/bin/rerun,
    was not on PATH."""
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


def test_replay_draws_every_kth_ticks_arcs(tmp_path: Path) -> None:
    """``every = k``: the arcs of ticks 0, k, 2k ... are drawn (the tick count says how many), every tip still."""
    mcap = tmp_path / "five.mcap"
    with McapLog(mcap) as log:
        for k in range(5):
            for i in (1, 2):
                log.write_topic(KEYS.sense(i), codec.encode_sense(k, 0, i, 0.1 * k, [1.0, 0.0, 0.0], np.eye(3), i > 1,
                                                                  i < 2, i == 2), 10 * k + i)
            log.write_topic(KEYS.tip(), codec.encode_tip(k, 0, 0.1 * k, [2.0, 0.0, 0.0], np.eye(3), 2), 10 * k + 5)
    rrd = tmp_path / "five.rrd"
    assert replay(mcap, f"save:{rrd}", every=2)["ticks"] == len(range(0, 5, 2))
    cols = _rrd_columns(rrd)
    assert sorted(cols["/robot/arcs"]) == [0, 2, 4] and sorted(cols["/robot/tip"]) == list(range(5))
