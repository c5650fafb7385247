"""A Zenoh router in a Python process: ``python -m bus_config.transport.router --listen tcp/0.0.0.0:7447``.

For deployments where every other process opens the client profile and
connects here (docker compose, several hosts).  It opens a session with the
router profile, serves until SIGTERM or SIGINT, then closes it.  Listen
endpoints come from ``--listen``, else ``CONCORD_LISTEN``, else
``tcp/0.0.0.0:7447``.  The profile is ``--profile``, else ``CONCORD_PROFILE`` when
that names a file (a secure router's ``router.json5``), else ``router``: a built-in
name there (a compose file sets ``client`` for everyone else) is not for the router.
The log says whether authentication and access control are on.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import zenoh

from bus_config import defaults as D
from bus_config.node.args import ProcessArgumentParser
from bus_config.node.logs import setup_logging
from bus_config.node.proc import StopFlag, exit_process
from bus_config.transport.session import (
    ENV_LISTEN,
    ENV_PROFILE,
    PROFILES,
    _endpoints_arg,
    _flatten,
    build_config,
    open_session,
)


def build_parser() -> argparse.ArgumentParser:
    parser = ProcessArgumentParser(prog="python -m bus_config.transport.router", description=__doc__.splitlines()[0],
                                   name="router")
    parser.add_argument("--profile", default=None,
                        help=f"zenoh profile: router (default) or a .json5 path (env {ENV_PROFILE} if it names a file)")
    parser.add_argument("--listen", action="append", type=_endpoints_arg, default=None,
                        help=f"endpoint(s) to listen on, comma-separated, repeatable "
                             f"(env {ENV_LISTEN}; default {D.ROUTER_LISTEN})")
    parser.add_argument("--connect", action="append", type=_endpoints_arg, default=None,
                        help="other routers to connect to (optional)")
    return parser


def router_profile_from_env() -> str:
    """``CONCORD_PROFILE`` if it names a profile file; the built-in ``router`` otherwise."""
    value = os.environ.get(ENV_PROFILE) or ""
    return value if value and value not in PROFILES else "router"


def describe_security(config: zenoh.Config) -> str:
    """``authentication on|off, access control on|off`` of a router's configuration."""
    auth = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file") or "null")
    acl = json.loads(config.get_json("access_control/enabled") or "false")
    return f"authentication {'on' if auth else 'off'}, access control {'on' if acl else 'off'}"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        listen = _flatten(args.listen) or _flatten(os.environ.get(ENV_LISTEN) or None) or [D.ROUTER_LISTEN]
    except (ValueError, argparse.ArgumentTypeError) as exc:
        print(f"router: error: {ENV_LISTEN}: {exc}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    connect = _flatten(args.connect) or []
    profile = args.profile or router_profile_from_env()
    log = setup_logging("router")
    if os.environ.get("RUST_LOG"):  # zenoh's own log, on request: e.g. what the access control
        zenoh.init_log_from_env_or("error")  # denies, RUST_LOG=zenoh::net::routing::interceptor=trace
    stop = StopFlag()
    try:
        security = describe_security(build_config(profile, listen=listen, connect=connect))
        session = open_session(profile, listen=listen, connect=connect, runtime=D.ROUTER_ZENOH_RUNTIME)
    except ValueError as exc:
        print(f"router: error: {exc}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    except Exception as exc:  # zenoh.ZError: e.g. the port is taken
        print(f"router: error: cannot open the router session on {', '.join(listen)}: {exc}", file=sys.stderr)
        return D.EXIT_RUN_FAILED
    log.info("up: zid %s, listening on %s; profile %s; %s", session.info.zid(), ", ".join(listen), profile, security)
    try:
        while not stop.wait(1.0):
            pass
    finally:
        log.info("stopping (signal %s)", stop.signal)
        session.close()
    return D.EXIT_OK


if __name__ == "__main__":
    exit_process(main())
