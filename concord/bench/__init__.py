"""``concord bench``: figures and JSON, not tests (docs/results.md)."""

from __future__ import annotations

import signal
from typing import Any

from concord.cli.entry import EarlyStop


class BenchStopped(EarlyStop):
    """A stop signal (Ctrl-C, SIGTERM) in a benchmark: ``signum``, and ``partial``, what it measured before it (the
    benchmark's result of the runs that ended, with ``interrupted``: True), which the command prints and exits
    128 + signum on."""

    def __init__(self, signum: int, partial: dict[str, Any]) -> None:
        super().__init__(signum)
        self.partial = {**partial, "interrupted": True}


def stopped(stop: KeyboardInterrupt, partial: dict[str, Any] | None) -> KeyboardInterrupt:
    """The stop to raise for ``stop``: a :class:`BenchStopped` with ``partial``, or ``stop`` itself if nothing was
    measured yet (None)."""
    if partial is None:
        return stop
    return BenchStopped(getattr(stop, "signum", signal.SIGINT), partial)
