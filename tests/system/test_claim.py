"""Index claiming (``--index auto``) with real processes on loopback zenoh.

The rules themselves (the slot book, the start wait and its timeout, the agent's retries) are unit tests on
the virtual clock: tests/unit/plant/test_claims.py and tests/unit/bus_config/test_claim_wire.py.  Here every
wait is an upper bound for something that must happen, and the one timeout the plant races (its start
timeout) starts only once every process that must beat it is running already.
"""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path
from typing import Any

import pytest
from spawn import Procs, wait_until

from bus_config import defaults as D
from bus_config.transport.bus import Bus
from bus_config.transport.session import free_port
from bus_config.wire import codec
from bus_config.wire.keys import Keys, parse

K = Keys("arm")
WAIT = 60.0  # s: an upper bound for what must happen


class Observer:
    """A peer on the plant's endpoint that records liveliness tokens and events."""

    def __init__(self, endpoint: str) -> None:
        self.bus = Bus.open("peer", connect=[endpoint], name="observer")
        self.alive: set[int] = set()
        self.events: list[Any] = []
        self._lock = threading.Lock()
        self.bus.watch_liveliness(K.seg_all("alive"), self._on_token)
        self.bus.subscribe(K.event(), self._on_event)

    def _on_token(self, key: str, alive: bool) -> None:
        i = parse(key)[2]
        with self._lock:
            (self.alive.add if alive else self.alive.discard)(i)

    def _on_event(self, _key: str, payload: bytes) -> None:
        with self._lock:
            self.events.append(codec.decode("event", payload))

    def held(self) -> set[int]:
        with self._lock:
            return set(self.alive)

    def kinds(self, source: str = "plant") -> list[str]:
        with self._lock:
            return [e.kind for e in self.events if e.source == source]

    def close(self) -> None:
        self.bus.close()


def claimed_slot(procs: Procs, name: str) -> int | None:
    for line in procs.log(name).splitlines():
        if "claimed slot" in line:
            return int(line.split("claimed slot")[1].split()[0])
    return None


def plant_args(endpoint: str, segments: int, *extra: str) -> list[str]:
    return ["--segments", str(segments), "--mode", "realtime", "--duration", "600", "--start-timeout", "120",
            "--listen", endpoint, *extra]


@pytest.mark.slow
def test_auto_agents_claim_distinct_slots_and_replacements_reclaim_freed_ones(procs: Procs) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    agent = ["--index", "auto", "--mode", "realtime", "--connect", endpoint]
    # The agents start first: they must keep asking until the plant is up.
    for k in (1, 2, 3):
        procs.module(f"a{k}", "segment_agent", *agent)
    assert procs.wait_log("a1", "no plant answers", WAIT), procs.logs()
    procs.module("plant", "plant", *plant_args(endpoint, 3))
    observer = Observer(endpoint)
    try:
        procs.module("leader", "tip_leader", "--connect", endpoint, "--target", "-1", "2", "0")
        assert wait_until(lambda: observer.held() == {1, 2, 3}, WAIT), procs.logs()
        slots = {name: claimed_slot(procs, name) for name in ("a1", "a2", "a3")}
        assert sorted(slots.values()) == [1, 2, 3], slots  # type: ignore[type-var]
        assert procs.wait_log("plant", "end)", WAIT), procs.logs()  # slot 3 was told it is the end
        end = next(name for name, i in slots.items() if i == 3)
        assert "(the end segment)" in procs.log(end)
        assert wait_until(lambda: "start" in observer.kinds(), WAIT), procs.logs()
        assert "start_incomplete" not in observer.kinds()

        # A fourth agent finds every slot taken and keeps asking.
        procs.module("spare", "segment_agent", *agent)
        assert procs.wait_log("spare", "every slot is taken", WAIT), procs.logs()
        victim = next(name for name, i in slots.items() if i == 2)
        procs.kill(victim)  # SIGKILL: its token vanishes, slot 2 is free
        assert wait_until(lambda: claimed_slot(procs, "spare") == 2, WAIT), procs.logs()
        assert wait_until(lambda: observer.held() == {1, 2, 3}, WAIT)

        # Kill the end segment, start a fresh agent: it gets slot 3 (and is the end).
        procs.kill(end)
        assert wait_until(lambda: observer.held() == {1, 2}, WAIT)
        procs.module("fresh", "segment_agent", *agent)
        assert wait_until(lambda: claimed_slot(procs, "fresh") == 3, WAIT), procs.logs()
        assert "(the end segment)" in procs.log("fresh")
        assert wait_until(lambda: observer.held() == {1, 2, 3}, WAIT)
        assert wait_until(lambda: observer.kinds().count("death") == 2, WAIT)
        assert observer.kinds().count("claim") >= 2  # the spare's and the fresh one's, at least
    finally:
        observer.close()


@pytest.mark.slow
def test_plant_waits_for_every_slot_and_reports_the_missing_ones(procs: Procs, tmp_path: Path) -> None:
    """Four slots, three agents (one with a fixed index from the environment, two claiming) and the leader, all
    started and waiting before the plant is: the plant's start timeout begins only with the plant, and they
    need it only to connect and claim."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result = tmp_path / "result.json"
    procs.module("fixed", "segment_agent", "--connect", endpoint, "--mode", "realtime", env={"SEGMENT_INDEX": "3"})
    for k in (1, 2):
        procs.module(f"a{k}", "segment_agent", "--index", "auto", "--connect", endpoint, "--mode", "realtime")
    procs.module("leader", "tip_leader", "--connect", endpoint)
    for name in ("a1", "a2"):
        assert procs.wait_log(name, "no plant answers", WAIT), procs.logs()
    assert procs.wait_log("fixed", "up:", WAIT) and procs.wait_log("leader", "up:", WAIT), procs.logs()
    procs.module("plant", "plant", "--segments", "4", "--mode", "realtime", "--duration", "0.5",
                 "--start-timeout", "20", "--listen", endpoint, "--result", str(result))
    observer = Observer(endpoint)
    try:
        assert wait_until(lambda: "start" in observer.kinds(), WAIT), procs.logs()
        assert sorted(claimed_slot(procs, n) for n in ("a1", "a2")) == [1, 2]  # type: ignore[type-var]
        kinds = observer.kinds()
        assert kinds.index("start_incomplete") < kinds.index("start")  # it waited for slot 4 until the timeout
        incomplete = next(e for e in observer.events if e.kind == "start_incomplete")
        assert json.loads(incomplete.detail) == {"missing": [4], "leader": True, "claimed": []}
        assert "starting without segments [4]" in procs.log("plant")
        assert wait_until(lambda: procs.procs["plant"].poll() is not None, WAIT)
        assert procs.procs["plant"].returncode == 0
        assert json.loads(result.read_text())["status"] == "ok"
        assert json.loads(result.read_text())["start_missing"] == [4]
    finally:
        observer.close()


@pytest.mark.slow
def test_agent_stopped_while_claiming_exits_cleanly(procs: Procs) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = procs.module("a", "segment_agent", "--index", "auto", "--connect", endpoint)
    assert procs.wait_log("a", "no plant answers", WAIT), procs.logs()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=WAIT) == 0
    timed = procs.module("b", "segment_agent", "--index", "auto", "--connect", endpoint, "--claim-timeout", "0.5")
    assert timed.wait(timeout=WAIT) == D.EXIT_RUN_FAILED  # no slot: its run failed
    assert "no slot claimed" in procs.log("b") and "none within 0.5s" in procs.log("b")
