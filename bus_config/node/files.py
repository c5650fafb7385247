"""Files a run writes (atomically, never over an earlier run's, locked while written), and reads (bounded)."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
import time
from pathlib import Path


def file_stamp(path: str | os.PathLike[str]) -> str:
    """``YYYYmmdd-HHMMSS`` of the file's modification time, as :func:`keep_earlier` names a kept file."""
    return time.strftime("%Y%m%d-%H%M%S", time.localtime(os.path.getmtime(path)))


def kept_name(path: str | os.PathLike[str], stamp: str) -> str:
    """Where :func:`keep_earlier` keeps the file at ``path`` under ``stamp``: ``run.<stamp>.mcap``."""
    stem, ext = os.path.splitext(os.fspath(path))
    return f"{stem}.{stamp}{ext}"


def free_stamp(paths: list[str | os.PathLike[str]] | list[Path], stamp: str) -> str:
    """``stamp``, else ``stamp-2``, ``stamp-3``, ...: the first under which no file of ``paths`` is kept yet
    (:func:`kept_name`)."""
    chosen, n = stamp, 1
    while any(os.path.exists(kept_name(path, chosen)) for path in paths):
        n += 1
        chosen = f"{stamp}-{n}"
    return chosen


def keep_earlier(path: str | os.PathLike[str], stamp: str | None = None) -> str | None:
    """A file of an earlier run at ``path`` is moved aside, not written over; returns where it went.

    ``run.mcap`` becomes ``run.<its mtime, YYYYmmdd-HHMMSS>.mcap`` (with ``-2``, ``-3``, ... if taken):
    a second ``docker-compose up`` on the same runs directory used to replace the first run's files.
    ``stamp``: the time to name it by instead (one for a set of files written together).
    """
    if not os.path.isfile(path) or os.path.getsize(path) == 0:
        return None
    if in_use(path):  # a live run's file: moving it would leave that run writing under another name
        raise OSError(errno.EBUSY, "another process is writing it", os.fspath(path))
    target = kept_name(path, free_stamp([path], stamp or file_stamp(path)))
    os.rename(path, target)
    return target

def hold_lock(fd: int) -> None:
    """Hold an exclusive advisory lock on the open file ``fd`` until it is closed (see :func:`in_use`)."""
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)

def in_use(path: str | os.PathLike[str]) -> bool:
    """Whether another process holds :func:`hold_lock` on the file at ``path`` (a recorder writing it); no regular
    file is (a FIFO would block the open until a writer came)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return False
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)
    return False

def write_atomically(path: str | os.PathLike[str], text: str) -> None:
    """``path`` holds ``text`` whole or is as it was: written beside it, then renamed over it.

    Raises OSError (a full disk, say) with nothing half-written left behind.
    """
    tmp = f"{os.fspath(path)}.tmp-{os.getpid()}"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def read_text_limited(path: str | Path, limit: int) -> str:
    """The UTF-8 text of ``path``, a regular file of at most ``limit`` bytes; else ValueError (one line).

    Never reads more than ``limit + 1`` bytes: a FIFO, a device (``/dev/zero``) or a
    sparse 10 GB file is refused, not attempted.
    """
    path = Path(path)
    try:
        info = path.stat()
    except OSError as exc:
        raise ValueError(f"cannot read ({exc.strerror or type(exc).__name__})") from None
    if not stat.S_ISREG(info.st_mode):
        raise ValueError("cannot read (not a regular file)")
    if info.st_size > limit:
        raise ValueError(f"{info.st_size} bytes exceeds the limit of {limit} bytes")
    try:
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except OSError as exc:
        raise ValueError(f"cannot read ({exc.strerror or type(exc).__name__})") from None
    if len(data) > limit:
        raise ValueError(f"more than the limit of {limit} bytes")
    try:
        return data.decode("utf-8-sig")  # a byte-order mark, as a spreadsheet's "CSV UTF-8" starts, is no text
    except UnicodeDecodeError:
        raise ValueError("cannot read as UTF-8 text") from None


def missing_dirs(path: Path) -> list[Path]:
    """``path`` and each parent of it that does not exist yet, the leaf first: what ``mkdir(parents=True)`` of it
    would make."""
    missing = []
    while not os.path.lexists(path) and path != path.parent:
        missing.append(path)
        path = path.parent
    return missing


def remove_empty(made: list[Path]) -> None:
    """The directories :func:`missing_dirs` named, made since, removed again, the leaf first, as long as each is
    empty (an empty directory is all ``rmdir`` takes, so nothing written is lost)."""
    for directory in made:
        try:
            directory.rmdir()
        except OSError:  # something landed in it, or it was never made: nor are its parents empty
            break
