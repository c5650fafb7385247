"""Output paths and Rerun targets, checked before anything runs: one line naming the flag, or nothing left."""

from __future__ import annotations

import argparse
import os
import socket
import stat
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from concord.config import ConfigError


def path_arg(text: str) -> str:
    """A path flag's value: an empty one is refused (it would quietly mean "none" or "here")."""
    if not text.strip():
        raise argparse.ArgumentTypeError("needs a path, got an empty one")
    return text


RERUN_GRPC_PORT = 9876  # the port of a rerun+http:// URL that names none
RERUN_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def check_rerun_target(target: str, flag: str = "--rerun") -> Path | None:
    """Check a Rerun target before anything runs; returns the file it saves to, if it is one.

    A URL must answer now: a viewer that is not there costs a stream some 10 s of retries, then fails.
    """
    from recorder import RRD_SUFFIX, rerun_save_path, rerun_serves

    if rerun_serves(target):
        serve_ports(flag, target)
        return None
    if target == "spawn":
        check_display(f"{flag} spawn")
        return None
    use = "use spawn, serve[:WEB[:GRPC]], save:OUT.rrd (or OUT.rrd) or rerun+http://HOST:PORT/proxy"
    if target != "spawn" and not target.startswith(("save:", *RERUN_URL_SCHEMES)) \
            and not target.lower().endswith(RRD_SUFFIX):
        raise ConfigError(f"{flag}: {target!r}: {use}")
    word, colon, rest = target.partition(":")
    if colon and word.isalpha() and word not in ("save", "serve") and "://" not in target:  # sav:x.rrd, not a path
        raise ConfigError(f"{flag}: {target!r}: {word}: is none of its forms ({use}); a file named so: ./{target}"
                          + (f"; did you mean save:{rest}?" if rest.lower().endswith(RRD_SUFFIX) else ""))
    path = rerun_save_path(target)
    if path is not None:
        if not path:
            raise ConfigError(f"{flag}: save:PATH needs a path")
        return writable_file(flag, path, RRD_SUFFIX)
    if "://" in target:
        if urlsplit(target).path.rstrip("/") != "/proxy":  # the SDK refuses any other path, in the recorder
            raise ConfigError(f"{flag}: {target!r}: a Rerun URL ends in /proxy, e.g. rerun+http://127.0.0.1:9876/proxy")
        check_answers(flag, target)
    return None


def check_display(flag: str, env: Mapping[str, str] | None = None, platform: str | None = None) -> None:
    """A viewer spawned on Linux needs a display (X11's DISPLAY or Wayland's); without one it fails some 10 s
    into the run, in lines of the viewer's own logs."""
    env = os.environ if env is None else env
    if (platform or sys.platform).startswith("linux") and not (env.get("DISPLAY") or env.get("WAYLAND_DISPLAY")
                                                               or env.get("WAYLAND_SOCKET")):
        instead = ("serve a web viewer (--rerun serve) or save a file (--rerun save:PATH)" if flag.startswith("--rerun")
                   else "write a file instead (--save FILE.rrd, or no flag: RUN.rrd beside the MCAP) and open it "
                        "with rerun where there is a display")
        raise ConfigError(f"{flag}: no display here (DISPLAY and WAYLAND_DISPLAY are unset); {instead}")


def serve_ports(flag: str, target: str) -> tuple[int | None, int | None]:
    """``serve``, ``serve:WEB`` or ``serve:WEB:GRPC``: the web viewer's port and the port its page reads the run
    from (Rerun's gRPC server), None for one to pick; each given port must be free now."""
    if target == "serve":
        return None, None
    parts = target.removeprefix("serve:").split(":")
    if len(parts) > 2 or not all(p.isdigit() and 1 <= int(p) <= 65535 for p in parts):
        raise ConfigError(f"{flag}: {target!r}: serve:WEB[:GRPC] takes ports 1-65535 (the web page's, then the "
                          "data's)")
    ports = [int(p) for p in parts]
    if len(ports) == 2 and ports[0] == ports[1]:
        raise ConfigError(f"{flag}: {target!r}: the web page and the data need two different ports")
    for port in ports:
        with socket.socket() as s:
            try:
                s.bind(("0.0.0.0", port))
            except OSError as exc:
                raise ConfigError(f"{flag}: port {port} is taken ({exc.strerror or exc}); give another") from None
    return ports[0], ports[1] if len(ports) == 2 else None


def tunnel_line(web: int, grpc: int, host: str | None = None) -> str:
    """How a browser on another machine reaches a served viewer: its page reads the run from 127.0.0.1 (and
    Rerun's data server takes requests of local pages only), so both ports go through one ssh tunnel."""
    host = host or socket.gethostname()
    return (f"from another machine: ssh -L {web}:127.0.0.1:{web} -L {grpc}:127.0.0.1:{grpc} {host}, then open "
            f"that URL there (the page on port {web} reads the run from port {grpc}; --rerun serve:{web}:{grpc} "
            "serves the next run on the same ports)")


def check_answers(flag: str, url: str) -> None:
    """Something accepts TCP connections at ``url``'s host and port, or one line naming ``flag``."""
    try:
        parts = urlsplit(url)
        host, port = parts.hostname, parts.port or RERUN_GRPC_PORT
    except ValueError as exc:
        raise ConfigError(f"{flag}: {url!r}: {exc}") from None
    if not host:
        raise ConfigError(f"{flag}: {url!r} names no host")
    try:
        socket.create_connection((host, port), timeout=2.0).close()
    except OSError as exc:
        raise ConfigError(f"{flag}: nothing answers at {host}:{port} ({exc.strerror or exc}); "
                          "is the Rerun viewer or server running?") from None


def writable_file(flag: str, path: str | Path, suffix: str | None = None) -> Path:
    """Check, before anything runs, that ``path`` can be written as a file (making its parent directories),
    and that its name ends in ``suffix`` if one is given (``recorder.MCAP_SUFFIX``, ``RRD_SUFFIX``).

    A file or directory that was not there before is removed again: nothing is left of the check
    (the writers make their own directories). A link is written through: its target is checked, and a link
    whose target is not there yet stays as it was.
    """
    from recorder import misnamed

    text = os.fspath(path)
    path = Path(text)
    if path.is_dir() or text.endswith(os.sep):
        raise ConfigError(f"{flag}: {text} is a directory")
    what = kind_of(path)
    if what is not None:  # a device or a FIFO there would be replaced by the file, or block its writer
        raise ConfigError(f"{flag}: {text} is {what}, not a file; name another")
    real = Path(os.path.realpath(text))  # what the writer makes: a link's target (a dangling link's too)
    if suffix is not None and (problem := misnamed(text, suffix)):
        raise ConfigError(f"{flag}: {problem}")
    if suffix is not None and (problem := misnamed(str(real), suffix)):
        raise ConfigError(f"{flag}: {text} is a link: {problem}")
    existed = real.exists()
    made = [d for d in real.parents if not d.exists()]  # deepest first
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
        with open(real, "ab"):
            pass
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"{flag}: cannot write {text} (a directory on its way is a file)") from None
    except (OSError, ValueError) as exc:  # ValueError: an embedded NUL byte
        raise ConfigError(f"{flag}: cannot write {text} ({getattr(exc, 'strerror', None) or exc})") from None
    finally:
        if not existed and real.is_file():
            real.unlink()
        for d in made:
            try:
                d.rmdir()
            except OSError:
                pass
    return path


def same_file(a: Path, b: Path) -> bool:
    """Whether two paths name one file (both may not exist yet)."""
    return a.resolve() == b.resolve()


def writable_dir(flag: str, path: Path) -> Path:
    """Make the directory ``path`` (and its parents) now, or fail with one line naming the flag."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError(f"{flag}: {path} exists and is not a directory") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{flag}: cannot make {path} ({getattr(exc, 'strerror', None) or exc})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        why = "read-only file system" if read_only(path) else "permission denied"
        raise ConfigError(f"{flag}: cannot write in {path} ({why})")
    probe = path / f".concord-probe-{os.getpid()}"  # /proc and /sys say yes to access() and refuse a file
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"{flag}: cannot write in {path} ({exc.strerror or exc}): not a place for files") from None
    return path


def kind_of(path: Path) -> str | None:
    """What ``path`` is when it is no regular file: "a directory", "a FIFO (named pipe)", ...; None otherwise
    (a regular file, or nothing there)."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    for test, what in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device")):
        if test(mode):
            return what
    return None


def nothing_in_the_way(flag: str, path: Path, goes: str, fix: str) -> None:
    """Refuse, naming ``flag``, a directory, FIFO or device at ``path``, where ``goes`` (a file) is to go."""
    what = kind_of(path)
    if what is not None:
        raise ConfigError(f"{flag}: {path} is {what}, where {goes} goes; {fix}")


def regular_file(name: str, path: Path) -> Path:
    """``path`` if it is a regular file; else one line saying what it is (a FIFO would hang a reader)."""
    what = kind_of(path)
    if what is not None:
        raise ConfigError(f"{name}: {path} is {what}, not a file")
    if not path.exists():
        raise ConfigError(f"{name}: {path}: no such file")
    return path


def read_only(path: Path) -> bool:
    """Whether ``path`` lies on a file system mounted read-only."""
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False


class KeptFailureStream:
    """A text stream (the command's stdout) whose first failed write does not end the command: the failure (a
    full disk, an I/O error) is kept in :attr:`failure` and whatever is written after it is dropped, so a run
    goes on to its end and its own files; the command then says so and exits 3. A reader that left
    (BrokenPipeError) is still raised: that ends a command quietly (exit 141)."""

    def __init__(self, stream: Any, failure: OSError | None = None) -> None:
        self.stream = stream  # the stream it stands in front of (None: a stdout closed from the start)
        self.failure: OSError | None = failure

    def _unless_failed(self, act: Callable[[], object]) -> None:
        """``act()`` on the stream while nothing has failed; its first failure kept (a broken pipe raised)."""
        if self.failure is None:
            try:
                act()
            except BrokenPipeError:
                raise
            except OSError as exc:
                self.failure = exc

    def write(self, text: str) -> int:
        self._unless_failed(lambda: self.stream.write(text))
        return len(text)  # taken, whether written or dropped

    def flush(self) -> None:
        self._unless_failed(lambda: self.stream.flush())

    def isatty(self) -> bool:
        return self.stream is not None and bool(self.stream.isatty())

    def __getattr__(self, name: str) -> Any:  # fileno, encoding, ...: the stream's own
        return getattr(self.stream, name)
