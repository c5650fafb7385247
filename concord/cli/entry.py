"""The ``concord`` console script's first code: a stop signal is an orderly exit from the first instant.

Importing the CLI (numpy, protobuf, the launcher) takes a good part of a second; a Ctrl-C in that time
printed a traceback, and a SIGTERM ended the process with no word. Both are handled here before those
imports, and until the launcher installs its own handlers. What is left is the interpreter's own start and the
console script's first lines (some 40 ms here), before any code of concord's runs.
"""

from __future__ import annotations

import os
import signal
import sys

# Nothing else is imported before the handlers are in (entry): each import here widens the window in which a
# Ctrl-C ends in the interpreter's traceback.


class EarlyStop(KeyboardInterrupt):
    """A stop signal (SIGINT or SIGTERM) outside a launcher's own handlers; ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _raise_early_stop(signum: int, _frame: object) -> None:
    raise EarlyStop(signum)


def print_run_end(status: str, code: int, run_dir: object | None, reached: dict | None = None) -> None:
    """The last stdout line of an ``up --json`` that has no summary: how it ended, where its files are and, if
    known, where the run had got (``reached``: its tick, sim time, ``|E|`` and waypoint)."""
    from bus_config.node.text import strict_json

    line = {"status": status, "exit": code, "run_dir": None if run_dir is None else str(run_dir)}
    print(strict_json({**line, **({"reached": reached} if reached else {})}), flush=True)


#: the recording ``concord sim --record`` is writing, once its writer has it open (set by the command): a stop then
#: leaves what was written so far, and says so
recording_underway: str | None = None


def stopped_early(stop: KeyboardInterrupt, argv: list[str]) -> int:
    """Exit code ``D.EXIT_SIGNAL`` (128) + the signal, with the ``ended_early`` line that ``up --json`` promises."""
    from bus_config import defaults as D

    code = D.EXIT_SIGNAL + getattr(stop, "signum", signal.SIGINT)
    record = recording_underway
    kept = (f"; {record} keeps what was recorded (concord report, replay and resim read it)"
            if record and os.path.isfile(record) and os.path.getsize(record) else "")
    print(f"concord: interrupted{kept}", file=sys.stderr)
    if argv[:1] == ["up"] and "--json" in argv:
        print_run_end("ended_early", code, None)
    return code


def entry() -> None:
    """Install the early handlers, import the CLI, run it."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _raise_early_stop)
    try:
        from concord.cli.main import entry as cli_entry
    except KeyboardInterrupt as stop:
        raise SystemExit(stopped_early(stop, sys.argv[1:])) from None
    cli_entry()
