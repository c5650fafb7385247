"""Process logging to stderr, and a child that dies with its launcher."""

from __future__ import annotations

import logging
import os
import signal
import sys
from collections.abc import Mapping


def setup_logging(name: str, level: str | None = None) -> logging.Logger:
    """Log to stderr as ``<name>: LEVEL message``; level from CONCORD_LOG (default INFO)."""
    die_with_parent()
    level = (level or os.environ.get(ENV_LOG) or "INFO").upper()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"{name}: %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    known = level in LOG_LEVELS
    root.setLevel(getattr(logging, level) if known else logging.INFO)
    log = logging.getLogger(name)
    if not known:
        log.warning("%s=%s is not a level (%s); logging at INFO", ENV_LOG, level[:20], ", ".join(LOG_LEVELS))
    return log

ENV_LOG = "CONCORD_LOG"  # the processes' log level (default INFO)
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def log_level_problem(environ: Mapping[str, str] = os.environ) -> str | None:
    """What is wrong with ``CONCORD_LOG`` (None: unset, empty or a level, in any case): what a launcher refuses
    before it starts processes that would each only warn of it in their logs."""
    value = environ.get(ENV_LOG) or "INFO"
    if value.upper() in LOG_LEVELS:
        return None
    return f"{ENV_LOG}={value[:20]!r} is not a level: use one of {', '.join(LOG_LEVELS)}"


def die_with_parent() -> None:
    """Started by a launcher (``CONCORD_PARENT_PID``): get SIGTERM when it dies, so no orphan survives.

    Called by the child itself at start-up (Linux ``PR_SET_PDEATHSIG``); a launcher
    that is already gone makes the child exit at once.
    """
    parent = os.environ.get("CONCORD_PARENT_PID")
    if not parent:
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):
        sys.exit(0)
