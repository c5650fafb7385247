"""Files a run writes (bus_config/node/files.py): never over an earlier run's, atomically, locked while written;
and a recording whose disk fills keeps what it wrote and says why."""

from __future__ import annotations

import errno
import os
import time
from pathlib import Path

import pytest
from fuzzing import valid

from bus_config.node.files import hold_lock, in_use, keep_earlier, write_atomically
from bus_config.wire import codec
from bus_config.wire.keys import Keys

K = Keys("arm")


def stamp_of(path: Path, when: tuple[int, ...]) -> str:
    """Set ``path``'s mtime to the local time ``when``; the stamp keep_earlier names it by."""
    t = time.mktime((*when, 0, 0, -1))
    os.utime(path, (t, t))
    return "{:04d}{:02d}{:02d}-{:02d}{:02d}{:02d}".format(*when)


def test_an_earlier_run_s_file_is_kept_aside_not_written_over(tmp_path: Path) -> None:
    """A second ``docker-compose up`` on the same runs directory replaced the first run's recording."""
    run = tmp_path / "run.mcap"
    assert keep_earlier(run) is None  # nothing there
    run.write_bytes(b"")
    assert keep_earlier(run) is None and run.exists()  # an empty file holds no run
    run.write_bytes(b"first run")
    stamp = stamp_of(run, (2026, 12, 14, 1, 2, 3))
    assert keep_earlier(run) == str(tmp_path / f"run.{stamp}.mcap") and not run.exists()
    run.write_bytes(b"second run")
    stamp_of(run, (2026, 12, 14, 1, 2, 3))
    assert keep_earlier(run) == str(tmp_path / f"run.{stamp}-2.mcap")
    run.write_bytes(b"third run")
    stamp_of(run, (2026, 12, 14, 1, 2, 3))
    assert keep_earlier(str(run)) == str(tmp_path / f"run.{stamp}-3.mcap")
    assert sorted(p.read_bytes() for p in tmp_path.iterdir()) == [b"first run", b"second run", b"third run"]
    (tmp_path / "adir").mkdir()
    assert keep_earlier(tmp_path / "adir") is None and (tmp_path / "adir").is_dir()  # not a file: left alone


def test_a_file_being_written_is_in_use_and_is_not_moved(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    path.write_bytes(b"data")
    assert not in_use(path) and not in_use(tmp_path / "missing")
    fd = os.open(path, os.O_WRONLY)
    try:
        hold_lock(fd)  # flock locks belong to the open file: this process's own check sees it too
        assert in_use(path)
        with pytest.raises(OSError) as moved:
            keep_earlier(path)
        assert moved.value.errno == errno.EBUSY and path.read_bytes() == b"data"
        with pytest.raises(BlockingIOError):
            fd2 = os.open(path, os.O_WRONLY)
            try:
                hold_lock(fd2)  # a second writer is refused
            finally:
                os.close(fd2)
    finally:
        os.close(fd)
    assert not in_use(path)
    assert keep_earlier(path) is not None


def test_a_recording_being_written_refuses_a_second_writer_and_is_not_truncated(tmp_path: Path) -> None:
    """A second run with the same --record path renamed the first run's live file (which it kept writing
    under the new name), and the first run's summary named a file that held the other run."""
    from recorder.mcap_out import FileInUseError, McapLog

    path = tmp_path / "shared.mcap"
    live = McapLog(path)
    live.write_topic(K.tip(), valid("tip", tick=0), 1)
    live.flush()
    size = path.stat().st_size
    try:
        assert in_use(path)
        with pytest.raises(FileInUseError, match="another recorder is writing it"):
            McapLog(path)
        with pytest.raises(OSError) as moved:
            keep_earlier(path)
        assert moved.value.errno == errno.EBUSY
        assert path.stat().st_size == size  # not truncated by the refused writer
    finally:
        live.close()
    assert not in_use(path)
    assert keep_earlier(path) is not None  # a finished recording is kept aside as before


def test_write_atomically_leaves_the_whole_text_or_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "result.json"
    write_atomically(path, "first")
    write_atomically(str(path), "second é")
    assert path.read_text(encoding="utf-8") == "second é"
    target = tmp_path / "a-directory"
    target.mkdir()
    (target / "keep").write_text("x")
    with pytest.raises(OSError):
        write_atomically(target, "cannot replace a directory")
    assert (target / "keep").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-directory", "result.json"]  # no temporary left


def test_write_atomically_on_a_full_disk_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "result.json"
    path.write_text("old")
    real_open = open

    class FullFile:
        def __init__(self, f: object) -> None:
            self.f = f

        def __enter__(self) -> FullFile:
            return self

        def __exit__(self, *exc: object) -> None:
            self.f.close()  # type: ignore[attr-defined]

        def write(self, _text: str) -> int:
            raise OSError(errno.ENOSPC, "No space left on device")

    def full_open(file: object, mode: str = "r", *args: object, **kw: object) -> object:
        f = real_open(file, mode, *args, **kw)  # type: ignore[call-overload]
        return FullFile(f) if "w" in mode else f

    monkeypatch.setattr("builtins.open", full_open)
    with pytest.raises(OSError) as info:
        write_atomically(path, "new")
    monkeypatch.undo()
    assert info.value.errno == errno.ENOSPC
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["result.json"]


def test_a_recording_whose_disk_fills_keeps_what_it_wrote_and_says_why(tmp_path: Path) -> None:
    """ENOSPC in mid-run: the recorder crashed with a traceback and ``concord up`` said ``recorded``. Now it
    stops writing, keeps counting, names the failure in its stats, and the chunks written before read back."""
    from recorder.core import RecorderCore
    from recorder.mcap_read import McapFile
    from recorder.recording import Recording

    out = tmp_path / "r.mcap"
    core = RecorderCore()
    rec = Recording(out, chunk_size=2048, malformed=core.malformed)
    assert rec.mcap is not None
    sink, written = rec.mcap._sink, []
    real_write = sink.write

    def write_until_full(data: bytes) -> int:
        if len(written) >= 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        written.append(len(data))
        return real_write(data)

    sink.write = write_until_full  # type: ignore[method-assign]
    for tick in range(200):
        rec.write(core.file(K.tip(), valid("tip", tick=tick), 1_000_000 + tick, 0.0), 0.0)
        rec.flush_due()
    rec.finish(2_000_000)  # no exception: the summary section cannot be written, the file is closed as it stands
    stats = rec.stats()
    assert stats["file_error"] == f"{out}: No space left on device", stats
    assert stats["channels"][K.tip()] == 200  # every sample still counted
    with McapFile(out) as mf:
        ticks = [codec.decode("tip", m[4]).tick for m in mf.messages(("tip",))]
        assert not mf.complete
    assert ticks and ticks == list(range(len(ticks))) and len(ticks) < 200
