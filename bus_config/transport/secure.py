"""The secure bus: identities, their grants, the access-control list and the profiles that carry them.

A secure deployment has one Zenoh router (``python -m bus_config.transport.router
--profile DIR/router.json5``) and every process connects to it as a client
with its own identity (a usrpwd user).  The router authenticates each client
against a ``user:password`` dictionary and filters every message with an
access-control list whose default is *deny*.

:func:`grants` states what each identity may do, from what the processes
actually declare (``Bus.declared_*``); :func:`access_control` turns the grants
into zenoh's ``access_control`` section.  How zenoh filters, as read from its
1.x sources and checked on this build by experiment (``tests/test_secure.py``):

* the router applies the rules per client transport; ``ingress`` is what a
  client sends to the router, ``egress`` what the router sends to a client;
* a rule applies to a message when one of its key expressions *includes* the
  message's key expression (a subscription on ``seg/*/cmd`` needs a rule key
  that includes ``seg/*/cmd``);
* a client publisher sends nothing until the router has told it of a matching
  subscriber (writer-side filtering), so a publisher also needs the *egress*
  ``declare_subscriber`` of the subscriptions that match its keys, keyed by
  the subscriber's key expression (``concord/arm/**`` for the recorder);
* a received put needs ``put`` on egress to the subscriber; a liveliness watch
  needs ``declare_liveliness_subscriber`` (and ``liveliness_query``) on ingress
  and ``liveliness_token`` on egress; a queryable needs ``declare_queryable``
  and ``reply`` on ingress and ``query`` on egress.

The pure functions here return plain dicts (JSON is valid JSON5);
:func:`write_private` writes files readable by their owner only.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from bus_config import defaults as D
from bus_config.node.files import missing_dirs, remove_empty
from bus_config.node.text import one_line
from bus_config.transport.session import parse_profile
from bus_config.wire.keys import Keys, validate_index, validate_robot

#: Identities besides the segments: the plant, the tip leader, the recorder, a read-only
#: viewer, and the operator (the launcher's own sessions: config and fault events, the
#: progress bar; a person sending targets or ``stop``).
SERVICES: tuple[str, ...] = ("plant", "leader", "recorder", "viewer", "operator")
#: Bytes of randomness in each password (``secrets.token_urlsafe``: no ``:`` and no newline).
PASSWORD_BYTES = 24

DICTIONARY = "dictionary.txt"
ROUTER_PROFILE = "router.json5"
MANIFEST = "creds.json"
EARLIER = "creds.json.earlier"  # the earlier set's manifest while a new set is moved in (its identities, no secret)
TLS_DIR = "tls"


def identities(segments: int) -> list[str]:
    """``seg1..segN`` then :data:`SERVICES`."""
    return [f"seg{i}" for i in range(1, segments + 1)] + list(SERVICES)


@dataclass(frozen=True)
class Grants:
    """What one identity may do on the bus; every entry is a key expression."""

    put: tuple[str, ...] = ()  # keys it publishes
    sub: tuple[str, ...] = ()  # key expressions it subscribes to
    tokens: tuple[str, ...] = ()  # liveliness tokens it declares
    watch: tuple[str, ...] = ()  # liveliness key expressions it watches
    serve: tuple[str, ...] = ()  # queryables it declares
    ask: tuple[str, ...] = ()  # key expressions it queries


def grants(robot: str, segments: int, *, bridge: bool = False) -> dict[str, Grants]:
    """Every identity's grants for robot ``robot`` with ``segments`` segments.

    Segment i: puts its own ``state`` and ``cmd``; declares its own token;
    subscribes to its own ``sense``, its neighbours' ``state`` and ``leader/term``;
    watches its neighbours' and the leader's tokens.  Every segment may take the
    term, because the plant hands the term to the nearest live segment when the
    end one dies.  ``bridge`` (``--repair bridge``): a segment may also listen to
    (never publish) any segment's ``state`` and token, since its neighbours across
    a gap are not known in advance.  Segments send no ``event`` and no claim
    query: in a secure run the credentials fix the index (no ``--index auto``).
    """
    validate_index(segments)
    k = Keys(robot)
    out: dict[str, Grants] = {}
    for i in range(1, segments + 1):
        nbrs = [j for j in (i - 1, i + 1) if 1 <= j <= segments]
        states = [k.seg_all("state")] if bridge else [k.state(j) for j in nbrs]
        alive = [k.seg_all("alive")] if bridge else [k.alive(j) for j in nbrs]
        out[f"seg{i}"] = Grants(
            put=(k.state(i), k.cmd(i)),
            sub=(k.sense(i), *states, k.term()),
            tokens=(k.alive(i),),
            watch=(*alive, k.leader_alive(), k.recorder_alive()),
        )
    out["plant"] = Grants(
        put=(*(k.sense(i) for i in range(1, segments + 1)), k.tip(), k.event()),
        sub=(k.seg_all("cmd"), k.control(), k.event()),  # events: the leader's waypoints, for its log
        watch=(k.seg_all("alive"), k.leader_alive(), k.recorder_alive()),
        serve=(k.claim(),),
    )
    out["leader"] = Grants(
        put=(k.term(), k.event()),
        sub=(k.tip(), k.target()),
        tokens=(k.leader_alive(),),
        watch=(k.recorder_alive(),),
    )
    out["recorder"] = Grants(sub=(k.all(),), tokens=(k.recorder_alive(),), watch=(k.all(),))
    out["viewer"] = Grants(sub=(k.all(),), watch=(k.all(),))
    out["operator"] = Grants(
        put=(k.event(), k.target(), k.control()),
        sub=(k.tip(), k.term(), k.event()),  # events: the launcher's progress line, fault outcomes and summary
    )
    return out


def _intersecting(keys: Iterable[str], exprs: Iterable[str]) -> list[str]:
    """The expressions of ``exprs`` that intersect one of ``keys`` (sorted, unique)."""
    kes = [zenoh.KeyExpr(k) for k in keys]
    return sorted({e for e in exprs if any(zenoh.KeyExpr(e).intersects(k) for k in kes)})


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: Iterable[str]) -> dict[str, Any] | None:
    keys = sorted(set(key_exprs))
    if not keys:
        return None
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def access_control(robot: str, segments: int, *, bridge: bool = False) -> dict[str, Any]:
    """Zenoh's ``access_control`` section: default deny, one subject and one policy per identity."""
    g = grants(robot, segments, bridge=bridge)
    all_subs = sorted({s for x in g.values() for s in x.sub})
    all_serve = sorted({s for x in g.values() for s in x.serve})
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name, x in g.items():
        mine = [
            _rule(f"{name}.put", "ingress", ["put"], x.put),
            # writer-side filtering: tell its publishers about the subscribers they feed
            _rule(f"{name}.put-match", "egress", ["declare_subscriber"], _intersecting(x.put, all_subs)),
            _rule(f"{name}.sub", "ingress", ["declare_subscriber"], x.sub),
            _rule(f"{name}.recv", "egress", ["put"], x.sub),
            _rule(f"{name}.token", "ingress", ["liveliness_token"], x.tokens),
            _rule(f"{name}.watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], x.watch),
            _rule(f"{name}.watch-recv", "egress", ["liveliness_token"], x.watch),
            _rule(f"{name}.serve", "ingress", ["declare_queryable", "reply"], x.serve),
            _rule(f"{name}.serve-recv", "egress", ["query"], x.serve),
            _rule(f"{name}.ask", "ingress", ["query"], x.ask),
            _rule(f"{name}.ask-match", "egress", ["declare_queryable", "reply"],
                  [*_intersecting(x.ask, all_serve), *x.ask]),
        ]
        rules += [r for r in mine if r is not None]
        subjects.append({"id": name, "usernames": [name]})
        policies.append({"id": name, "subjects": [name], "rules": [r["id"] for r in mine if r is not None]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# --------------------------------------------------------------------------- profiles


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of a TLS deployment: the CA that signed the router's certificate, and the router's pair."""

    ca: Path
    certificate: Path
    private_key: Path


#: the router's handshakes: a connection that has not logged in within 2 s is dropped, and up to 1024 may be in
#: their handshake at once, so that idle connections (300 of them held a valid login off for 10 s) cannot
#: take every slot; at most 1024 sessions (every identity of a 200-segment robot, several times over)
ACCEPT = {"accept_timeout": 2000, "accept_pending": 1024, "max_sessions": 1024}


def router_profile(dictionary: str | os.PathLike[str], acl: dict[str, Any], tls: TlsFiles | None = None) -> dict:
    """The secure router's zenoh config (listen endpoints are given at start: ``--listen``)."""
    config: dict[str, Any] = {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": os.fspath(dictionary)}}, "unicast": dict(ACCEPT)},
        "access_control": acl,
    }
    if tls is not None:
        config["transport"]["link"] = {
            "protocols": ["tls"],
            "tls": {"listen_certificate": str(tls.certificate), "listen_private_key": str(tls.private_key)},
        }
    return config


def client_profile(user: str, password: str, tls: TlsFiles | None = None) -> dict:
    """One identity's client config: the ``client.json5`` settings plus its usrpwd login (and the CA to trust)."""
    config: dict[str, Any] = {
        "mode": "client",
        "connect": {
            "timeout_ms": 10000,
            "exit_on_failure": True,
            "retry": {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2},
        },
        "scouting": {"multicast": {"enabled": False}},
        "open": {"return_conditions": {"declares": True}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
    }
    if tls is not None:
        config["transport"]["link"] = {"protocols": ["tls"], "tls": {"root_ca_certificate": str(tls.ca)}}
    return config


def new_password() -> str:
    """A random password (URL-safe base64: never ``:`` or a newline)."""
    return secrets.token_urlsafe(PASSWORD_BYTES)


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to a new file that only its owner can read (mode 0600 from the start)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.chmod(path, 0o600)  # whatever the umask


def _compact(value: Any, indent: str = "") -> str:
    """JSON, one line per entry unless the entry fits in 110 characters."""
    flat = json.dumps(value)
    if len(indent) + len(flat) <= 110 or not isinstance(value, (dict, list)) or not value:
        return flat
    inner = indent + "  "
    if isinstance(value, dict):
        body = ",\n".join(f"{inner}{json.dumps(k)}: {_compact(v, inner)}" for k, v in value.items())
        return "{\n" + body + "\n" + indent + "}"
    body = ",\n".join(inner + _compact(v, inner) for v in value)
    return "[\n" + body + "\n" + indent + "]"


def dump_profile(config: dict, comment: str) -> str:
    """A profile as JSON5 text: ``//`` comment lines, then the JSON (which is valid JSON5)."""
    head = "".join(f"// {line}\n" if line else "//\n" for line in comment.splitlines())
    return head + _compact(config) + "\n"


# --------------------------------------------------------------------------- TLS


#: the TLS files of a credentials directory's ``tls/``: the CA's certificate, the router's certificate and key
TLS_NAMES = ("ca.pem", "router.pem", "router.key")
#: the prefix of a set's staging directory inside its target (one an interrupted set left is removed by the next)
STAGING_PREFIX = ".creds-"


class TlsError(RuntimeError):
    """The TLS files could not be made (no ``openssl``, or it failed)."""


def make_tls(directory: Path, hosts: Iterable[str] = ("localhost", "127.0.0.1")) -> TlsFiles:
    """A fresh CA and a router certificate it signs (for ``hosts``), with ``openssl``.

    The CA's private key lives only in a temporary directory and is deleted:
    nobody can sign another certificate with it.  Private keys are mode 0600.
    """
    openssl = shutil.which("openssl")
    if openssl is None:
        raise TlsError("openssl is not installed: cannot make the TLS certificates")
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    names = [h for h in hosts if h]
    san = ",".join(f"IP:{h}" if h.replace(".", "").isdigit() or ":" in h else f"DNS:{h}" for h in names)
    ca, cert, key = (directory / name for name in TLS_NAMES)
    with tempfile.TemporaryDirectory(prefix="concord-ca-") as tmp:
        t = Path(tmp)
        (t / "ext.cnf").write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n"
                                   "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
        steps = [
            [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(t / "ca.key"),
             "-out", str(ca), "-days", "365", "-subj", "/CN=concord bus CA"],
            [openssl, "req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(t / "router.csr"),
             "-subj", f"/CN={names[0] if names else 'localhost'}"],
            [openssl, "x509", "-req", "-in", str(t / "router.csr"), "-CA", str(ca), "-CAkey", str(t / "ca.key"),
             "-CAserial", str(t / "ca.srl"), "-CAcreateserial", "-out", str(cert), "-days", "365",
             "-extfile", str(t / "ext.cnf")],
        ]
        old = os.umask(0o077)
        try:
            for argv in steps:
                done = subprocess.run(argv, capture_output=True, text=True, cwd=tmp)
                if done.returncode != 0:
                    last = (done.stderr.strip().splitlines() or ["no output"])[-1]
                    raise TlsError(f"openssl {argv[1]} failed: {last}")
        finally:
            os.umask(old)
    for path in (ca, cert, key):
        os.chmod(path, 0o600)
    return TlsFiles(ca.resolve(), cert.resolve(), key.resolve())


# --------------------------------------------------------------------------- a credentials directory


@dataclass(frozen=True)
class Creds:
    """A credentials directory written by :func:`write_creds` (paths only; passwords stay in the files)."""

    directory: Path
    robot: str
    segments: int
    bridge: bool
    tls: TlsFiles | None

    @property
    def router_profile(self) -> Path:
        return self.directory / ROUTER_PROFILE

    @property
    def dictionary(self) -> Path:
        return self.directory / DICTIONARY

    def profile(self, identity: str) -> Path:
        """The client profile of ``identity`` (``seg3``, ``plant``, ...)."""
        if identity not in identities(self.segments):
            raise ValueError(f"no identity {identity!r} in {self.directory} (segments 1..{self.segments})")
        return self.directory / f"{identity}.json5"

    @property
    def scheme(self) -> str:
        """The link protocol of the router's endpoint: ``tls`` or ``tcp``."""
        return "tls" if self.tls is not None else "tcp"


def write_creds(directory: str | os.PathLike[str], robot: str, segments: int, *, bridge: bool = False,
                tls: bool = False, tls_hosts: Iterable[str] = ("localhost", "127.0.0.1"),
                stale: Iterable[str] = ()) -> Creds:
    """Write a fresh credentials directory (mode 0700, every file 0600).

    * ``dictionary.txt``: the router's ``user:password`` lines;
    * ``<identity>.json5``: one client profile per identity, holding its password;
    * ``router.json5``: the router profile (usrpwd against the dictionary, the ACL);
    * ``creds.json``: robot, segment count and options, no secret;
    * ``tls/`` (with ``tls``): ``ca.pem``, ``router.pem``, ``router.key``.

    The set is written in a staging directory inside ``directory`` and moved in file by file: first the earlier
    set's manifest goes (it is no set from there on), then each new file over the old one of its name, then the
    ``stale`` files (the earlier set's that the new one lacks, relative paths) go, and the manifest comes last
    (the earlier manifest is kept aside as ``EARLIER`` until then). A set
    that fails or is interrupted before the move leaves the earlier one as it was; one interrupted during it leaves no
    manifest, so nothing loads it, and ``concord creds --force`` writes a whole one.

    Passwords come from :mod:`secrets` and are never returned or printed.
    """
    validate_robot(robot)
    validate_index(segments)
    if segments > D.MAX_CREDS_SEGMENTS:
        raise ValueError(f"segments: at most {D.MAX_CREDS_SEGMENTS}, got {segments}")
    d = Path(directory)
    made = missing_dirs(d)  # the directory and the parents of it this call makes, the leaf first
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    d = d.resolve()
    stage = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=d))  # 0700; the set is written here, then moved in
    try:
        creds = _write_set(stage, d, robot, segments, bridge, tls, tls_hosts)
        _move_in(stage, d, identities(segments), tls, list(stale))
        return creds
    except BaseException:  # interrupted (Ctrl-C) or failed: no half-made set is left, and an earlier one stays
        shutil.rmtree(stage, ignore_errors=True)
        remove_empty(made)
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _set_files(names: list[str], tls: bool) -> list[str]:
    """A set's files, relative to its directory; the manifest last (a set without it is no set)."""
    return [*((f"{TLS_DIR}/{name}" for name in TLS_NAMES) if tls else ()), DICTIONARY,
            *(f"{name}.json5" for name in names), ROUTER_PROFILE, MANIFEST]


def _move_in(stage: Path, d: Path, names: list[str], tls: bool, stale: list[str]) -> None:
    """The staged set into ``d`` (see :func:`write_creds`): the earlier manifest out, each file over the old one of
    its name, the ``stale`` files out, the manifest in."""
    if (d / MANIFEST).exists():  # kept aside, so that a set interrupted here knows what the earlier one had
        os.replace(d / MANIFEST, d / EARLIER)
    if tls:
        (d / TLS_DIR).mkdir(mode=0o700, exist_ok=True)
        os.chmod(d / TLS_DIR, 0o700)
    files = _set_files(names, tls)
    for rel in files[:-1]:
        os.replace(stage / rel, d / rel)
    for rel in stale:
        (d / rel).unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        (d / TLS_DIR).rmdir()  # only if nothing is left in it
    os.replace(stage / files[-1], d / files[-1])
    (d / EARLIER).unlink(missing_ok=True)


def _write_set(stage: Path, d: Path, robot: str, segments: int, bridge: bool, tls: bool,
               tls_hosts: Iterable[str]) -> Creds:
    """The set's files in ``stage``, naming their paths in ``d``, where :func:`_move_in` puts them."""
    if tls:
        make_tls(stage / TLS_DIR, tls_hosts)
    tls_files = TlsFiles(*(d / TLS_DIR / name for name in TLS_NAMES)) if tls else None
    names = identities(segments)
    passwords = {name: new_password() for name in names}
    write_private(stage / DICTIONARY, "".join(f"{name}:{passwords[name]}\n" for name in names))
    for name in names:
        write_private(stage / f"{name}.json5", dump_profile(
            client_profile(name, passwords[name], tls_files),
            f"concord client profile of identity {name!r} (robot {robot!r}): secret, keep it 0600.\n"
            "Use: --profile THIS_FILE --connect <the router's endpoint>.",
        ))
    acl = access_control(robot, segments, bridge=bridge)
    write_private(stage / ROUTER_PROFILE, dump_profile(
        router_profile(d / DICTIONARY, acl, tls_files),
        f"concord secure router profile: robot {robot!r}, {segments} segments{', bridge' if bridge else ''}.\n"
        "Use: python -m bus_config.transport.router --profile THIS_FILE --listen <proto>/<host>:<port>\n"
        "usrpwd authentication against the dictionary; access control, default deny.",
    ))
    manifest = {"robot": robot, "segments": segments, "bridge": bridge, "tls": tls_files is not None,
                "identities": names}
    write_private(stage / MANIFEST, json.dumps(manifest, indent=2) + "\n")
    return Creds(d, robot, segments, bridge, tls_files)


def load_creds(directory: str | os.PathLike[str]) -> Creds:
    """Read a credentials directory's manifest; ValueError naming the problem."""
    d = Path(directory)
    try:
        manifest = json.loads((d / MANIFEST).read_text(encoding="utf-8"))
        robot, segments = validate_robot(manifest["robot"]), validate_index(manifest["segments"])
        bridge, tls = bool(manifest.get("bridge", False)), bool(manifest.get("tls", False))
    except FileNotFoundError:
        if not os.path.lexists(d):
            raise ValueError(f"{d}: no such directory (make one with 'concord creds --segments N --out {d}')") from None
        raise ValueError(f"{d}: not a credentials directory (no {MANIFEST}; make one with 'concord creds')") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{d / MANIFEST}: unreadable ({one_line(exc)})") from None
    d = d.resolve()
    tls_files = TlsFiles(d / TLS_DIR / "ca.pem", d / TLS_DIR / "router.pem", d / TLS_DIR / "router.key") if tls \
        else None
    creds = Creds(d, robot, segments, bridge, tls_files)
    missing = [p for p in (creds.router_profile, creds.dictionary, *(creds.profile(n) for n in identities(segments)),
                           *((tls_files.ca, tls_files.certificate, tls_files.private_key) if tls_files else ()))
               if not p.is_file()]
    if missing:
        raise ValueError(f"{d}: missing {', '.join(str(p.name) for p in missing)}")
    for profile in (creds.router_profile, *(creds.profile(n) for n in identities(segments))):
        parse_profile(profile)  # a damaged profile is bad input now, not a process that dies at start
        elsewhere = [f for f in _absolute_paths(profile) if not Path(f).resolve().is_relative_to(d)]
        if elsewhere:
            raise ValueError(f"{d}: {profile.name} names {elsewhere[0]}, outside this directory (credentials "
                             "were moved or copied); make them here with 'concord creds --out DIR'")
    return creds


def _absolute_paths(profile: Path) -> list[str]:
    """The absolute file paths a generated profile names (its ``//`` comment lines are skipped)."""
    text = "".join(line for line in profile.read_text(encoding="utf-8").splitlines(keepends=True)
                   if not line.lstrip().startswith("//"))
    try:
        config = json.loads(text)
    except ValueError:
        return []  # not one this project wrote: zenoh reports it when the session opens

    def walk(value: object) -> list[str]:
        if isinstance(value, dict):
            return [p for v in value.values() for p in walk(v)]
        if isinstance(value, list):
            return [p for v in value for p in walk(v)]
        return [value] if isinstance(value, str) and value.startswith("/") else []

    return walk(config)
