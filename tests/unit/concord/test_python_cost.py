"""The Python of the cores a tick, on the loopback bus (concord/bench/python_cost.py): what is timed and how it
adds up (the figures themselves are what ``concord bench loop`` reports, never asserted)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from concord.bench import python_cost
from concord.bench.python_cost import python_per_tick, time_inputs


class _Clock:
    """A fake ``time.perf_counter``: it moves only when a test's core says so, and counts its reads."""

    def __init__(self) -> None:
        self.now, self.reads = 100.0, 0

    def perf_counter(self) -> float:
        self.reads += 1
        return self.now


class _Core:
    def __init__(self, clock: _Clock) -> None:
        self.clock = clock
        self.seen: list[str] = []

    def on_message(self, key: str, payload: bytes, now: float) -> list:
        self.seen.append(key)
        self.clock.now += 0.25  # the input's work, on the fake clock (binary fractions: the sums are exact)
        return ["out"]

    def on_timer(self, now: float) -> list:
        self.clock.now += 0.125
        raise ValueError("the core's own error")


def test_each_input_adds_its_time_to_its_role_and_passes_its_result_and_errors_through(
        monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(python_cost, "time", SimpleNamespace(perf_counter=clock.perf_counter))
    spent: dict[str, float] = {}
    core = _Core(clock)
    time_inputs(core, "plant", spent)
    assert spent == {"plant": 0.0} and clock.reads == 0  # wrapping reads no clock
    clock.now += 1.0  # time outside an input is no input's
    assert core.on_message("k", b"", 0.0) == ["out"] and core.seen == ["k"]
    assert spent["plant"] == 0.25 and clock.reads == 2  # one read before the input, one after
    with pytest.raises(ValueError, match="own error"):
        core.on_timer(0.0)
    assert spent["plant"] == 0.25 + 0.125 and clock.reads == 4  # a failed input is timed too
    assert not hasattr(core, "on_query")  # an input the core lacks is not made up


def test_a_short_loopback_run_times_every_role_and_adds_them_up() -> None:
    out = python_per_tick(3, "lockstep", 20)
    assert out["ticks"] == 20
    for role in ("plant_ms", "agents_ms", "leader_ms"):
        assert out[role] > 0.0
    assert out["cores_ms"] == pytest.approx(out["plant_ms"] + out["agents_ms"] + out["leader_ms"])
    assert out["agent_ms"] == pytest.approx(out["agents_ms"] / 3)
    assert out["rest_ms"] >= 0.0
