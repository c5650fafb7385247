"""``concord creds`` and the set-up of ``concord up --secure``.

``concord creds --segments N --out DIR`` writes a credentials directory
(:func:`bus_config.transport.secure.write_creds`): the router's ``user:password``
dictionary, one client profile per identity (``seg1..segN``, ``plant``,
``leader``, ``recorder``, ``viewer``, ``operator``) and the secure router
profile with its access-control list.  It prints paths, never a password.

``concord up --secure`` makes such a directory inside the run directory (or
takes ``--creds DIR``), starts a router with the secure profile and every
process as a client of it under its own identity (:func:`secure_launch`).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from bus_config import defaults as D
from bus_config.node.text import strict_json
from bus_config.transport.secure import (
    DICTIONARY,
    EARLIER,
    MANIFEST,
    ROUTER_PROFILE,
    STAGING_PREFIX,
    TLS_DIR,
    TLS_NAMES,
    Creds,
    TlsError,
    identities,
    load_creds,
    write_creds,
)
from bus_config.wire.keys import validate_robot
from concord.cli.outputs import path_arg
from concord.config import ConfigError


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """The ``creds`` subcommand (``sub`` is the CLI's subparsers object)."""
    p = sub.add_parser("creds", help="credentials and the access-control list of a secure bus (see docs/secure.md)")
    p.add_argument("--segments", type=int, required=True, help="number of segments N (identities seg1..segN)")
    p.add_argument("--out", type=path_arg, required=True, help="directory to write (created mode 0700; files 0600)")
    p.add_argument("--robot", default=D.ROBOT, help="robot name: the ACL covers concord/<robot>/...")
    p.add_argument("--bridge", action="store_true",
                   help="allow --repair bridge: segments may listen to any segment's state and token")
    p.add_argument("--tls", action="store_true", help="also make a CA and a router certificate (needs openssl)")
    p.add_argument("--tls-host", action="append", default=[], metavar="HOST",
                   help="with --tls: a further name or IP the router's certificate is valid for (repeatable; "
                        "localhost and 127.0.0.1 are always in it)")
    p.add_argument("--force", action="store_true", help="replace the credentials in an existing directory")
    p.add_argument("--json", action="store_true", help="print the file paths as one JSON line last")
    return p


DEFAULT_TLS_HOSTS = ("localhost", "127.0.0.1")
_TLS_HOST = re.compile(r"[A-Za-z0-9*]([A-Za-z0-9.*-]{0,252})?|[0-9A-Fa-f:.]+")


def tls_hosts(extra: list[str]) -> list[str]:
    """The router certificate's names: localhost and 127.0.0.1, then each ``--tls-host`` (checked), once each."""
    for host in extra:
        if not _TLS_HOST.fullmatch(host):
            raise ConfigError(f"--tls-host: {host!r} is not a host name or an IP address")
    return list(dict.fromkeys([*DEFAULT_TLS_HOSTS, *extra]))


def _make(directory: Path, robot: str, segments: int, *, bridge: bool, tls: bool, hosts: list[str],
          stale: list[str] | None = None) -> Creds:
    """``hosts``: the router certificate's names, from :func:`tls_hosts`; ``stale``: :func:`_stale`'s files."""
    try:
        return write_creds(directory, robot, segments, bridge=bridge, tls=tls, tls_hosts=hosts, stale=stale or ())
    except TlsError as exc:
        raise ConfigError(f"--tls: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"--out: cannot write {directory} ({exc.strerror or exc})") from None


def _earlier_set(out: Path) -> tuple[list[str], bool] | None:
    """The identities and TLS of the credentials ``--force`` replaces (their manifest's, and that of a set before
    them whose replacement was interrupted: ``EARLIER``), None with none there."""
    found: tuple[list[str], bool] | None = None
    for name in (EARLIER, MANIFEST):
        try:
            manifest = json.loads((out / name).read_text(encoding="utf-8"))
            names = manifest["identities"]
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                continue  # not a manifest this command wrote: nothing of it is removed
        except (OSError, ValueError, KeyError, TypeError):
            continue  # no set of ours there: only the new one's files are written
        tls = manifest.get("tls") is True
        found = (names, tls) if found is None else (list(dict.fromkeys([*found[0], *names])), found[1] or tls)
    return found


def _stale(earlier: tuple[list[str], bool], names: list[str], tls: bool) -> tuple[list[str], str]:
    """``--force``: the earlier set's files the new one has not (its profiles of other identities, and its TLS files
    if the new set has none), removed as the new set is moved in (``write_creds``'s ``stale``) so that no identity's
    password outlives its replacement, and the note that says so ("" for none); nothing else is touched."""
    old_names, old_tls = earlier
    keep = {*names, Path(ROUTER_PROFILE).stem}  # the new set's own files, the router's profile among them
    gone = [n for n in old_names if n not in keep and _IDENTITY.fullmatch(n)]
    files = [f"{name}.json5" for name in gone] + ([f"{TLS_DIR}/{name}" for name in TLS_NAMES] if old_tls and not tls
                                                  else [])
    what = [f"{len(gone)} profile{'s' if len(gone) != 1 else ''} ({_names_span(gone)})"] if gone else []
    what += ["the TLS files"] if old_tls and not tls else []
    return files, (f"--force: removed the earlier set's {' and '.join(what)}" if what else "")


def _names_span(names: list[str]) -> str:
    """``seg3..seg201`` for a run of segment identities, else the names."""
    segs = [int(n[3:]) for n in names if n.startswith("seg") and n[3:].isdigit()]
    if len(segs) == len(names) and len(segs) > 2 and segs == list(range(segs[0], segs[0] + len(segs))):
        return f"seg{segs[0]}..seg{segs[-1]}"
    return ", ".join(names)


#: an identity's name as a profile's file names it (never a path)
_IDENTITY = re.compile(r"[A-Za-z0-9_-]{1,64}")


def describe(creds: Creds) -> dict[str, Any]:
    """Paths of a credentials directory, for people and for ``--json`` (no secret in it)."""
    out: dict[str, Any] = {
        "dir": str(creds.directory), "robot": creds.robot, "segments": creds.segments, "bridge": creds.bridge,
        "router_profile": str(creds.router_profile), "dictionary": str(creds.dictionary),
        "profiles": {name: str(creds.profile(name)) for name in identities(creds.segments)},
        "tls": None,
    }
    if creds.tls is not None:
        out["tls"] = {"ca": str(creds.tls.ca), "certificate": str(creds.tls.certificate),
                      "private_key": str(creds.tls.private_key)}
    return out


def cmd_creds(args: argparse.Namespace) -> int:
    """``concord creds``: write the directory, print where everything is."""
    if not 1 <= args.segments <= D.MAX_CREDS_SEGMENTS:
        raise ConfigError(f"--segments: must be between 1 and {D.MAX_CREDS_SEGMENTS}, got {args.segments}")
    try:
        robot = validate_robot(args.robot)
    except ValueError as exc:
        raise ConfigError(f"--robot: {exc}") from None
    if args.tls_host and not args.tls:
        raise ConfigError("--tls-host: only with --tls (it names the router certificate's hosts)")
    hosts = tls_hosts(args.tls_host)  # bad names fail before anything is written
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out: {out} exists and is not a directory")
    for left in sorted(out.glob(f"{STAGING_PREFIX}*")) if out.is_dir() else []:  # a killed set's, never a set
        if left.is_dir() and not left.is_symlink():
            shutil.rmtree(left, ignore_errors=True)
            print(f"concord: note: --out: removed {left.name}, the staging directory of a set interrupted before",
                  file=sys.stderr)
    held = out.is_dir() and any(out.iterdir())
    if held and not args.force:
        raise ConfigError(f"--out: {out} is not empty (give --force to replace the credentials in it)")
    earlier = _earlier_set(out) if args.force else None
    if held and not any((out / name).is_file() for name in (MANIFEST, EARLIER, DICTIONARY, ROUTER_PROFILE)):
        raise ConfigError(f"--out: {out} holds no credentials (no {MANIFEST} of 'concord creds'): --force replaces a "
                          "set of credentials only; give a new or empty directory")
    stale, note = _stale(earlier, identities(args.segments), args.tls) if earlier is not None else ([], "")
    creds = _make(out, robot, args.segments, bridge=args.bridge, tls=args.tls, hosts=hosts, stale=stale)
    if note:
        print(f"concord: note: {note}", file=sys.stderr)
    scheme = creds.scheme
    print(f"credentials for robot {robot!r}, {args.segments} segment(s), in {creds.directory} "
          "(directory 0700, files 0600; no password is printed)")
    print(f"router:  python -m bus_config.transport.router --profile {creds.router_profile} "
          f"--listen {scheme}/0.0.0.0:{D.ROUTER_PORT}")
    print(f"clients: --profile {creds.directory}/<identity>.json5 --connect {scheme}/<router host>:{D.ROUTER_PORT}"
          f"  (identities seg1..seg{args.segments}, plant, leader, recorder, viewer, operator)")
    if args.json:
        print(strict_json(describe(creds)))
    return 0


def _expired(certificate: Path, within: int = 0) -> bool:
    """Whether a PEM certificate's notAfter is passed (or comes within ``within`` s); False if openssl is
    missing (zenoh will refuse it then)."""
    if shutil.which("openssl") is None:
        return False
    done = subprocess.run(["openssl", "x509", "-checkend", str(within), "-noout", "-in", str(certificate)],
                          capture_output=True, timeout=30)
    return done.returncode == 1 and b"will expire" in done.stdout


def secure_launch(run_dir: Path, segments: int, robot: str, *, creds_dir: str | None = None, tls: bool = False,
                  bridge: bool = False) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``Launch`` fields of a secure run, and what its summary reports about it.

    Without ``creds_dir`` fresh credentials go to ``<run_dir>/creds``; with it, the
    directory must be for this robot, at least ``segments`` segments, and have TLS
    files if ``tls`` is asked for.
    """
    if creds_dir is None:
        creds = _make(run_dir / "creds", robot, segments, bridge=bridge, tls=tls, hosts=tls_hosts([]))
    else:
        try:
            creds = load_creds(creds_dir)
        except ValueError as exc:
            raise ConfigError(f"--creds: {exc}") from None
        if creds.robot != robot:
            raise ConfigError(f"--creds: {creds_dir} is for robot {creds.robot!r}, the run is for {robot!r}")
        if creds.segments < segments:
            raise ConfigError(f"--creds: {creds_dir} has identities for {creds.segments} segment(s), "
                              f"the run has {segments}")
        if tls and creds.tls is None:
            raise ConfigError(f"--tls: {creds_dir} has no TLS files (make them with 'concord creds --tls')")
        if bridge and not creds.bridge:
            raise ConfigError(f"--repair bridge: {creds_dir} was made without --bridge; its ACL forbids it")
        if creds.tls is not None and _expired(creds.tls.certificate):
            raise ConfigError(f"--tls: the router certificate in {creds_dir} has expired (make new credentials "
                              "with 'concord creds --tls')")
        readable = [p.name for p in [creds.directory, *creds.directory.rglob("*")] if p.stat().st_mode & 0o077]
        if readable:
            print(f"concord: warning: --creds: {creds_dir}: {', '.join(readable[:3])}"
                  f"{' ...' if len(readable) > 3 else ''} can be read by other users (concord creds writes "
                  "0700/0600)", file=sys.stderr)
    names = [*(f"seg{i}" for i in range(1, segments + 1)), "plant", "leader", "recorder", "operator"]
    launch = {
        "topology": "router",
        "router_profile": str(creds.router_profile),
        "profiles": {name: str(creds.profile(name)) for name in names},
        "scheme": creds.scheme,
    }
    info = {"creds": str(creds.directory), "tls": creds.tls is not None, "access_control": "default deny",
            "identities": len(identities(creds.segments))}
    return launch, info
