"""Opening the Zenoh session of a concord process.

Every process calls :func:`open_session` (directly or via
:func:`add_bus_arguments` + :func:`session_from_args`).

Topologies (endpoints are given at open time, never in the profile files):

* peer (default): the plant opens ``profile="peer", listen=["tcp/127.0.0.1:PORT"]``;
  every other process opens ``profile="peer", connect=["tcp/127.0.0.1:PORT"]``.
  Gossip over the plant's link makes the peers connect to each other too.
* router: one process opens ``profile="router", listen=[...]``; every other
  process opens ``profile="client", connect=[...]``; all traffic goes through
  the router.

Links (a launcher's peers on one machine, ``bus_config.defaults.LINKS``): ``tcp``, or ``unix``: the plant
listens on ``unixsock-stream/<dir>/plant.sock`` and every other process on a socket of its own in the same
directory (:func:`unix_endpoint`), so that the mesh gossip builds runs over unix sockets too.

Environment fallbacks: ``CONCORD_PROFILE``, ``CONCORD_LISTEN``,
``CONCORD_CONNECT`` (comma-separated endpoints) and ``CONCORD_ROBOT``.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import socket
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import zenoh

from bus_config import defaults as D
from bus_config.node.text import one_line
from bus_config.wire.keys import validate_robot

PROFILE_DIR = Path(__file__).resolve().parent / "profiles"
PROFILES: tuple[str, ...] = ("peer", "client", "router")
DEFAULT_PROFILE = "peer"

ENV_PROFILE = "CONCORD_PROFILE"
ENV_LISTEN = "CONCORD_LISTEN"
ENV_CONNECT = "CONCORD_CONNECT"
ENV_ROBOT = "CONCORD_ROBOT"
ENV_LOWLATENCY = "CONCORD_LOWLATENCY"
#: ``CONCORD_QOS=0``: zenoh's QoS off alone, one queue a link instead of one per priority (a benchmark variant;
#: every process of a bus must agree)
ENV_QOS = "CONCORD_QOS"
NO_QOS = {"transport/unicast/qos/enabled": False}
#: zenoh settings that write a put on the publishing thread (no TX thread); they need QoS off, and every
#: process of a bus must use them or none (``CONCORD_LOWLATENCY=1``)
LOWLATENCY = {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}

_ENDPOINT_RE = re.compile(r"[a-z][a-z0-9+.-]*/\S+")


EPHEMERAL_RANGE = "/proc/sys/net/ipv4/ip_local_port_range"
LISTEN_PORTS_FROM = 10000  # free_port's first choice: from here to just below the ephemeral range
PORT_TRIES = 64


def ephemeral_range(path: str = EPHEMERAL_RANGE) -> tuple[int, int] | None:
    """The ports the OS hands out to outgoing connections (Linux), or None where that cannot be read."""
    try:
        with open(path) as f:
            low, high = (int(x) for x in f.read().split()[:2])
    except (OSError, ValueError):
        return None
    return (low, high) if 0 < low <= high <= 65535 else None


def listen_candidates(ephemeral: tuple[int, int] | None, rng: Any) -> list[int]:
    """Ports to try for a listener, in random order: below the ephemeral range, which no outgoing connection of
    any process can take between the check and the bind (none where that range starts too low to leave room)."""
    if ephemeral is None or ephemeral[0] - LISTEN_PORTS_FROM < PORT_TRIES:
        return []
    return rng.sample(range(LISTEN_PORTS_FROM, ephemeral[0]), PORT_TRIES)


def _bindable(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free right now on ``host``, for a listener the caller starts next (tests, launchers).

    Taken below the OS's ephemeral range where it can be: a port the OS picks for ``bind(0)`` comes from the
    range that every outgoing connection draws from, so one of them could take it before the listener binds.
    """
    import random

    for port in listen_candidates(ephemeral_range(), random.SystemRandom()):
        if _bindable(host, port):
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


#: the longest path a unix socket may have (Linux: sun_path holds 108 bytes with the NUL)
UNIX_PATH_MAX = 107


SOCKET_DIR_RE = re.compile(r"concord-(\d+)-[A-Za-z0-9_]+")  # concord-<launcher pid>-<random>


def socket_dir(root: str | None = None) -> Path:
    """A new private directory for one run's unix sockets, ``concord-<pid>-<random>`` under /tmp so that their
    paths stay short; those a killed launcher left behind go first (:func:`sweep_socket_dirs`)."""
    root = root or ("/tmp" if os.path.isdir("/tmp") else tempfile.gettempdir())
    sweep_socket_dirs(root)
    return Path(tempfile.mkdtemp(prefix=f"concord-{os.getpid()}-", dir=root))


def sweep_socket_dirs(root: str | os.PathLike[str]) -> list[Path]:
    """Remove the socket directories in ``root`` of launchers no longer running (SIGKILL skips their clean-up):
    this user's, named by :func:`socket_dir`, holding nothing but sockets and their lock files; the ones removed."""
    removed = []
    for entry in Path(root).iterdir():
        match = SOCKET_DIR_RE.fullmatch(entry.name)
        if match is None or entry.is_symlink() or not entry.is_dir():
            continue
        try:
            if entry.stat().st_uid != os.getuid() or Path(f"/proc/{match[1]}").exists():
                continue
            files = list(entry.iterdir())
            if any(not f.name.endswith((".sock", ".sock.lock")) or f.is_dir() for f in files):
                continue
            for f in files:
                f.unlink()
            entry.rmdir()
        except OSError:
            continue
        removed.append(entry)
    return removed


def unix_endpoint(directory: str | os.PathLike[str], name: str) -> str:
    """The endpoint of process ``name``'s unix socket in ``directory``; ValueError if its path is too long."""
    path = f"{os.fspath(directory)}/{name}.sock"
    if len(path.encode()) > UNIX_PATH_MAX:
        raise ValueError(f"unix socket path {path!r} is longer than {UNIX_PATH_MAX} bytes")
    return f"unixsock-stream/{path}"


def listening(endpoint: str) -> bool:
    """Whether something accepts connections on ``tcp/HOST:PORT`` or ``unixsock-stream/PATH`` right now."""
    proto, _, address = endpoint.partition("/")
    if proto == "unixsock-stream":
        family, target = socket.AF_UNIX, address
    elif proto in ("tcp", "tls"):
        host, _, port = address.rpartition(":")
        family, target = socket.AF_INET, (host.strip("[]"), int(port))  # type: ignore[assignment]
    else:
        raise ValueError(f"cannot tell whether {endpoint!r} listens: tcp, tls or unixsock-stream only")
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(target) == 0


def split_endpoints(value: str | Iterable[str] | None) -> list[str]:
    """Endpoints from a comma-separated string or an iterable of such strings; validated."""
    if value is None:
        return []
    items = [value] if isinstance(value, str) else list(value)
    out: list[str] = []
    for item in items:
        for ep in str(item).split(","):
            ep = ep.strip()
            if not ep:
                continue
            if not _ENDPOINT_RE.fullmatch(ep):
                raise ValueError(f"bad zenoh endpoint {ep!r}: expected <proto>/<address>, e.g. tcp/127.0.0.1:7447")
            if not _port_ok(ep):  # zenoh takes a bad port to --connect and then retries it forever
                raise ValueError(f"bad zenoh endpoint {ep!r}: the port must be a number from 0 to 65535")
            out.append(ep)
    return out


_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def _port_ok(endpoint: str) -> bool:
    """An IP endpoint (``tcp/HOST:PORT``, maybe with ``#config`` or ``?metadata``) names a port in 0..65535
    (0: any free one, to listen on)."""
    proto, _, address = endpoint.partition("/")
    if proto not in _IP_PROTOCOLS:
        return True
    host_port = re.split(r"[#?]", address, maxsplit=1)[0]
    _host, colon, port = host_port.rpartition(":")
    return bool(colon) and port.isdigit() and int(port) <= 65535


def profile_path(profile: str | os.PathLike[str] | None = None) -> Path:
    """Resolve a profile name (peer/client/router) or a JSON5 file path; ValueError if unknown."""
    if profile is None:
        profile = os.environ.get(ENV_PROFILE) or DEFAULT_PROFILE
    text = os.fspath(profile)
    if text in PROFILES:
        return PROFILE_DIR / f"{text}.json5"
    path = Path(text)
    if path.is_file():
        return path
    if path.is_dir():
        raise ValueError(f"zenoh profile {text}: a directory, not a .json5 file")
    if path.suffix in (".json5", ".json") or os.sep in text:
        raise ValueError(f"zenoh profile file not found: {text}")
    raise ValueError(f"unknown zenoh profile {text!r}: use one of {', '.join(PROFILES)} or a .json5 file path")


_SECRET_RE = re.compile(r"password|usrpwd|private_key", re.IGNORECASE)


def _profile_error(exc: BaseException, text: str) -> str:
    """Why a profile does not parse; for a file with credentials only where, never the text it quotes."""
    message = one_line(exc)
    if not _SECRET_RE.search(text):
        return message
    where = re.search(r"line:? ?\d+(,? column:? ?\d+)?", message)
    place = f" at {where.group(0)}" if where else ""
    return f"does not parse{place} (its text is not shown: the file holds credentials)"


def strip_rust_location(message: str) -> str:
    """A zenoh error without the Rust source locations it carries (``at /root/.cargo/...rs:61``)."""
    return re.sub(r"\s*\bat \S+\.rs:\d+\.?", "", one_line(message))


def _endpoints_or_env(given: str | Iterable[str] | None, var: str) -> list[str]:
    """``given`` endpoints, or those of ``$var`` when none are given; a bad variable is named."""
    if given is not None:
        return split_endpoints(given)
    try:
        return split_endpoints(os.environ.get(var))
    except ValueError as exc:
        raise ValueError(f"{var} (environment): {exc}") from None


def parse_profile(path: Path) -> zenoh.Config:
    """A profile file as zenoh reads it; ValueError ``bad zenoh profile PATH: why`` (no secret quoted)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"bad zenoh profile {path}: unreadable ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        return zenoh.Config.from_json5(text)
    except Exception as exc:
        raise ValueError(f"bad zenoh profile {path}: {_profile_error(exc, text)}") from None


def _switch_from_env(environ: Mapping[str, str], var: str, default: bool) -> bool:
    """A ``0``/``1`` switch of the environment (unset or empty: ``default``); ValueError for any other value."""
    value = environ.get(var) or ("1" if default else "0")
    if value not in ("0", "1"):
        raise ValueError(f"{var}={value!r}: use 1 or 0")
    return value == "1"


def lowlatency_from_env(environ: Mapping[str, str] = os.environ) -> bool:
    """Whether ``CONCORD_LOWLATENCY`` asks for :data:`LOWLATENCY` (``1``; unset or ``0``: no)."""
    return _switch_from_env(environ, ENV_LOWLATENCY, default=False)


def qos_from_env(environ: Mapping[str, str] = os.environ) -> bool:
    """Whether ``CONCORD_QOS`` leaves zenoh's QoS on (unset or ``1``; ``0``: off, :data:`NO_QOS`)."""
    return _switch_from_env(environ, ENV_QOS, default=True)


def on_loopback(endpoint: str) -> bool:
    """Whether a zenoh endpoint is on this machine only: a unix socket, or TCP/TLS to a loopback address."""
    proto, _, address = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    host = address.rsplit(":", 1)[0].strip("[]").split("#", 1)[0]
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def build_config(
    profile: str | os.PathLike[str] | None = None,
    listen: str | Iterable[str] | None = None,
    connect: str | Iterable[str] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """The zenoh.Config :func:`open_session` would use (see there for the arguments)."""
    path = profile_path(profile)
    config = parse_profile(path)
    listen_eps = _endpoints_or_env(listen, ENV_LISTEN)
    connect_eps = _endpoints_or_env(connect, ENV_CONNECT)
    mode = json.loads(config.get_json("mode") or "null")
    if not listen_eps and mode == "peer" and connect_eps and all(map(on_loopback, connect_eps)):
        # a peer of a bus on this machine: zenoh's default listener (tcp/[::]:0) would take connections from
        # any host, and gossip would hand its every interface to the others
        listen_eps = [D.LOOPBACK_LISTEN]
    if listen_eps:
        config.insert_json5("listen/endpoints", json.dumps(listen_eps))
    if connect_eps:
        config.insert_json5("connect/endpoints", json.dumps(connect_eps))
    settings = dict(D.TX_QUEUE)
    settings.update(NO_QOS if not qos_from_env() else {})
    settings.update(LOWLATENCY if lowlatency_from_env() else {})
    settings.update(extra or {})
    for key, value in settings.items():
        try:
            config.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise ValueError(f"bad zenoh setting {key}={value!r}: {one_line(exc)}") from None
    configured = json.loads(config.get_json("connect/endpoints") or "[]")
    if mode == "client" and not configured:
        raise ValueError("the client profile needs a connect endpoint (--connect or CONCORD_CONNECT)")
    return config


_runtime_chosen = False  # this process has opened a session: zenoh has read ZENOH_RUNTIME


def use_default_runtime(environ: dict[str, str] | os._Environ[str] = os.environ,
                        runtime: str = D.ZENOH_RUNTIME) -> str | None:
    """Give zenoh ``runtime`` (:data:`bus_config.defaults.ZENOH_RUNTIME`) unless ``ZENOH_RUNTIME`` names others
    (empty counts as unset).  Zenoh reads the variable once, when its first session starts, so this comes
    before; returns the value set, or None when the environment's stands (see :func:`restore_runtime`)."""
    if environ.get("ZENOH_RUNTIME"):
        return None
    environ["ZENOH_RUNTIME"] = runtime
    return runtime


def restore_runtime(set_here: str | None, environ: dict[str, str] | os._Environ[str] = os.environ) -> None:
    """Take a runtime :func:`use_default_runtime` set back out of the environment once zenoh has read it, so
    that the processes this one starts (a launcher's router and nodes) choose their own."""
    if set_here is not None and environ.get("ZENOH_RUNTIME") == set_here:
        del environ["ZENOH_RUNTIME"]


def open_session(
    profile: str | os.PathLike[str] | None = None,
    listen: str | Iterable[str] | None = None,
    connect: str | Iterable[str] | None = None,
    extra: Mapping[str, Any] | None = None,
    runtime: str = D.ZENOH_RUNTIME,
) -> zenoh.Session:
    """Open the process's zenoh session (on zenoh's ``runtime`` unless ``ZENOH_RUNTIME`` names another).

    ``profile``: ``peer`` (default), ``client``, ``router`` or a JSON5 file path;
    None reads ``CONCORD_PROFILE``.  ``listen``/``connect``: endpoints (a list or a
    comma-separated string); None reads ``CONCORD_LISTEN``/``CONCORD_CONNECT``,
    an empty list means none.  ``extra``: zenoh config paths to values, e.g.
    ``{"transport/link/tx/lease": 1000}``.  Bad profiles raise ValueError.
    Close the session explicitly (``session.close()`` or ``Bus.close()``).
    A session zenoh cannot open (an endpoint taken or malformed, no router to reach) raises
    BusUnavailableError, a ValueError: the process reports it in one line and exits 2.
    """
    config = build_config(profile, listen, connect, extra)
    global _runtime_chosen
    # zenoh reads the variable once, at the process's first open: set it for that one only (a later setenv
    # would race other threads' getenv for nothing)
    set_here = None if _runtime_chosen else use_default_runtime(runtime=runtime)
    _runtime_chosen = True
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        reason = strip_rust_location(str(exc))[:240]
        hint = LOGIN_HINT if profile_logs_in(profile) else ""
        raise BusUnavailableError(f"cannot open the bus ({reason}){hint}") from None
    finally:
        restore_runtime(set_here)


#: zenoh reports a refused login as a router it could not reach; a profile that logs in says so.
LOGIN_HINT = ("; this profile logs in, and a wrong password, an unknown user or a router certificate "
              "from another CA look the same")


def profile_logs_in(profile: str | os.PathLike[str] | None) -> bool:
    """Whether a bus profile logs in with a user name and password (the secure bus)."""
    try:
        return "usrpwd" in profile_path(profile).read_text(encoding="utf-8")
    except (OSError, ValueError):
        return False  # an unknown profile is reported when the session opens


def profile_user(profile: str | os.PathLike[str] | None) -> str | None:
    """The user name a bus profile logs in as (``transport/auth/usrpwd/user``), or None."""
    if not profile_logs_in(profile):
        return None
    try:
        user = json.loads(parse_profile(profile_path(profile)).get_json("transport/auth/usrpwd/user") or "null")
    except (OSError, ValueError):
        return None  # reported when the session opens
    return user if isinstance(user, str) else None


class BusUnavailableError(ValueError):
    """zenoh could not open the session the process was configured for."""


def _robot_arg(value: str) -> str:
    try:
        return validate_robot(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _endpoints_arg(value: str) -> list[str]:
    try:
        endpoints = split_endpoints(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if not endpoints:  # an empty flag would leave the process on a bus of its own, waiting for nobody
        raise argparse.ArgumentTypeError("expected a zenoh endpoint, e.g. tcp/127.0.0.1:7447; got none")
    return endpoints


def add_bus_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--profile --listen --connect --robot`` (defaults from the CONCORD_* variables)."""
    group = parser.add_argument_group("bus")
    env = getattr(parser, "env", None) or (lambda _flag, var, default: os.environ.get(var) or default)
    group.add_argument(
        "--profile",
        default=env("--profile", ENV_PROFILE, DEFAULT_PROFILE),
        help=f"zenoh profile: {', '.join(PROFILES)} or a .json5 path (env {ENV_PROFILE}; default %(default)s)",
    )
    group.add_argument(
        "--listen",
        action="append",
        type=_endpoints_arg,
        default=None,
        help=f"endpoint(s) to listen on, comma-separated, repeatable (env {ENV_LISTEN})",
    )
    group.add_argument(
        "--connect",
        action="append",
        type=_endpoints_arg,
        default=None,
        help=f"endpoint(s) to connect to, comma-separated, repeatable (env {ENV_CONNECT})",
    )
    group.add_argument(
        "--robot",
        type=_robot_arg,
        default=env("--robot", ENV_ROBOT, D.ROBOT),
        help=f"robot name, the key prefix concord/<robot>/ (env {ENV_ROBOT}; default %(default)s)",
    )
    return parser


def _flatten(value: list[list[str]] | list[str] | str | None) -> list[str] | None:
    if value is None:
        return None
    if isinstance(value, str):
        return split_endpoints(value)
    out: list[str] = []
    for item in value:
        out.extend([item] if isinstance(item, str) else item)
    return out


def session_from_args(args: argparse.Namespace, extra: Mapping[str, Any] | None = None) -> zenoh.Session:
    """Open the session described by the arguments of :func:`add_bus_arguments`."""
    return open_session(
        getattr(args, "profile", None),
        listen=_flatten(getattr(args, "listen", None)),
        connect=_flatten(getattr(args, "connect", None)),
        extra=extra,
    )
