"""The unit lane: no test here starts a process or opens a zenoh session; the cores run on the loopback bus."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator

import pytest

# matplotlib's first import on a machine builds its font cache by running fc-list: let it do so here, once,
# before the lane refuses processes (else the first report test on a fresh machine fails on it)
try:
    import matplotlib.font_manager  # noqa: F401
except ImportError:  # pragma: no cover - matplotlib is a dependency of the reports
    pass


class ProcessStartedError(AssertionError):
    """A unit test tried to start a process: it belongs in tests/system."""


@pytest.fixture(autouse=True)
def no_processes(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Refuse subprocesses and zenoh sessions in the unit lane."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise ProcessStartedError(f"the unit lane starts no process and opens no bus: {args[:1]!r}")

    monkeypatch.setattr(subprocess.Popen, "__init__", refuse)
    import zenoh

    monkeypatch.setattr(zenoh, "open", refuse)
    yield
