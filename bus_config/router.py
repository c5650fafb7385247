"""A Zenoh router in a Python process: ``python -m bus_config.router --listen tcp/0.0.0.0:7447``.

For deployments where every other process opens the client profile and
connects here (docker compose, several hosts).  It opens a session with the
router profile, serves until SIGTERM or SIGINT, then closes it.  Listen
endpoints come from ``--listen``, else ``CONCORD_LISTEN``, else
``tcp/0.0.0.0:7447``.  ``CONCORD_PROFILE`` is ignored here (a compose file
sets it to ``client`` for everyone else); pass ``--profile`` to override.
"""

from __future__ import annotations

import argparse
import os
import sys

import zenoh

from bus_config.proc import ProcessArgumentParser, StopFlag, exit_process, setup_logging
from bus_config.session import ENV_LISTEN, _endpoints_arg, _flatten, open_session

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def build_parser() -> argparse.ArgumentParser:
    parser = ProcessArgumentParser(prog="python -m bus_config.router", description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="router", help="zenoh profile: router (default) or a .json5 path")
    parser.add_argument("--listen", action="append", type=_endpoints_arg, default=None,
                        help=f"endpoint(s) to listen on, comma-separated, repeatable "
                             f"(env {ENV_LISTEN}; default {DEFAULT_LISTEN})")
    parser.add_argument("--connect", action="append", type=_endpoints_arg, default=None,
                        help="other routers to connect to (optional)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    listen = _flatten(args.listen) or _flatten(os.environ.get(ENV_LISTEN) or None) or [DEFAULT_LISTEN]
    connect = _flatten(args.connect) or []
    log = setup_logging("router")
    if os.environ.get("RUST_LOG"):  # zenoh's own log, on request: e.g. what the access control
        zenoh.init_log_from_env_or("error")  # denies, RUST_LOG=zenoh::net::routing::interceptor=trace
    stop = StopFlag()
    try:
        session = open_session(args.profile, listen=listen, connect=connect)
    except ValueError as exc:
        print(f"router: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # zenoh.ZError: e.g. the port is taken
        print(f"router: error: cannot open the router session on {', '.join(listen)}: {exc}", file=sys.stderr)
        return 1
    log.info("up: zid %s, listening on %s", session.info.zid(), ", ".join(listen))
    try:
        while not stop.wait(1.0):
            pass
    finally:
        log.info("stopping (signal %s)", stop.signal)
        session.close()
    return 0


if __name__ == "__main__":
    exit_process(main())
