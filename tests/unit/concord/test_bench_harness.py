"""The benchmarks' arithmetic on injected runs: interleaving, paired ratios, spreads and the ceiling's
bisection (the figures themselves are what ``concord bench`` reports, never asserted)."""

from __future__ import annotations

import json
import math
import os
import types
from collections.abc import Callable
from pathlib import Path

import pytest

import concord.bench.bare as bench_bare
from bus_config import defaults as D
from concord.bench.ab import ab_trials, rotated, spread, summarise, variant_environment
from concord.bench.bare import RATES, _NewestCommands
from concord.bench.bare import main as bare_main
from concord.bench.realtime import (
    bench_realtime,
    ceiling,
    format_bench_realtime,
    machine_shares,
    measured,
    read_proc_stat,
    sustained,
)
from concord.bench.variants import VARIANTS, Variant, distinct, variant, variant_from_env
from plant.core import period_lateness


def test_rotation_starts_each_repeat_with_the_next_variant() -> None:
    assert [rotated([1, 2, 3], r) for r in range(4)] == [[1, 2, 3], [2, 3, 1], [3, 1, 2], [1, 2, 3]]
    assert rotated([], 2) == []


def test_spread_is_median_low_high() -> None:
    assert spread([3.0, 1.0, 2.0, 10.0]) == {"median": 2.5, "low": 1.0, "high": 10.0, "n": 4}
    assert spread([])["median"] is None


def _fakes(speed: dict[str, float], drift: list[float], log: list):
    """Runs whose figure is the variant's speed times the repeat's machine speed (``drift``)."""
    repeat = [0]

    def bare(n, ticks, variant):
        log.append(("bare", n, variant.name))
        if variant.name == "broken":
            raise RuntimeError("deadlocked")
        return {"ticks_per_s": speed[variant.name] * drift[repeat[0]] / n}

    def floor(round_trips, variant):
        log.append(("floor", None, variant.name))
        return {"rtt_us": 1e6 / (speed[variant.name] * drift[repeat[0]]), "cpu_per_message_us": 100.0}

    def progress(line):
        said.append(line)
        if line.endswith("done"):
            repeat[0] += 1

    said: list[str] = []
    progress.said = said  # type: ignore[attr-defined]

    return bare, floor, progress


def test_trials_interleave_and_paired_ratios_cancel_the_machine_drift() -> None:
    a, b, broken = Variant("a"), Variant("b"), Variant("broken")
    speed = {"a": 100.0, "b": 130.0, "broken": 1.0}
    drift = [1.0, 2.0, 0.5]  # the machine's speed moves by 4x across the repeats
    log: list = []
    bare, floor, progress = _fakes(speed, drift, log)
    trials = ab_trials([5, 15], [a, b, broken], 3, 100, bare=bare, floor=floor, progress=progress)
    # Each repeat: the floor of every variant, then each size with every variant, the order rotated.
    assert log[:9] == [("floor", None, "a"), ("floor", None, "b"), ("floor", None, "broken"),
                       ("bare", 5, "a"), ("bare", 5, "b"), ("bare", 5, "broken"),
                       ("bare", 15, "a"), ("bare", 15, "b"), ("bare", 15, "broken")]
    assert [name for kind, n, name in log[9:12]] == ["b", "broken", "a"]
    assert len(trials) == 3 * (3 + 2 * 3)
    rows = {(r["bench"], r["segments"], r["variant"]): r for r in summarise(trials, "a")}
    for n in (5, 15):
        row = rows[("bare", n, "b")]
        # Every paired ratio is exactly 1.3 although the figures spread over 4x.
        assert row["ratio_to_baseline"]["low"] == pytest.approx(1.3)
        assert row["ratio_to_baseline"]["high"] == pytest.approx(1.3)
        assert row["figure"]["high"] / row["figure"]["low"] == pytest.approx(4.0)
        assert rows[("bare", n, "broken")]["failures"] == 3
        assert rows[("bare", n, "broken")]["errors"] == ["RuntimeError: deadlocked"]
        assert rows[("bare", n, "broken")]["ratio_to_baseline"]["n"] == 0
    assert rows[("floor", None, "b")]["ratio_to_baseline"]["median"] == pytest.approx(1.3)
    # Every trial is told as it ends (a long bench shows where it is), then each repeat's end.
    said = progress.said
    assert len(said) == len(trials) + 3
    assert said[0] == "repeat 1 of 3: floor a: 100 round trips/s"
    assert said[3] == "repeat 1 of 3: bare N=5 a: 20 ticks/s"
    assert said[5] == "repeat 1 of 3: bare N=5 broken: RuntimeError: deadlocked"
    assert said[9] == "repeat 1 of 3 done"


def test_a_variant_reaches_children_only_through_their_environment() -> None:
    env = VARIANTS["lowlatency"].env({"ZENOH_RUNTIME": "x", "CONCORD_SUBSCRIBE": "direct", "HOME": "/h",
                                      "CONCORD_PLANT_WAIT": "condition"})
    assert env == {"HOME": "/h", "CONCORD_LOWLATENCY": "1"}  # the bare plant on its channel, the default
    assert VARIANTS["condition"].env({}) == {"CONCORD_PLANT_WAIT": "condition"}
    # the goals' yardstick: zenoh's own runtimes and the bare plant woken by a Condition, as the default then was
    assert VARIANTS["zenoh"].env({}) == {"ZENOH_RUNTIME": "()", "CONCORD_PLANT_WAIT": "condition"}
    assert VARIANTS["default"].env({}) == {}  # concord's own runtime (bus_config.defaults.ZENOH_RUNTIME)
    assert VARIANTS["zenoh"].env({"ZENOH_RUNTIME": "x"})["ZENOH_RUNTIME"] == "()"  # zenoh's own
    assert VARIANTS["rx1"].env({})["ZENOH_RUNTIME"] == "(rx: (worker_threads: 1))"
    assert VARIANTS["noqos"].env({"CONCORD_QOS": "1"}) == {"CONCORD_QOS": "0"}
    assert VARIANTS["default"].env({"CONCORD_QOS": "0"}) == {}  # a QoS the shell turned off does not leak in
    # lowlatency turns QoS off itself: written out too, it is the same variant
    assert Variant("x", lowlatency=True, qos=False).settings == VARIANTS["lowlatency"].settings
    with pytest.raises(ValueError, match="unknown variant 'fast'"):
        variant("fast")
    with pytest.raises(ValueError, match="unknown delivery"):
        Variant("x", delivery="telepathy")
    with pytest.raises(ValueError, match="unknown link"):
        Variant("x", link="pigeon")
    assert VARIANTS["unix"].link == "unix" and VARIANTS["tcp"].link == "tcp" and VARIANTS["default"].link == D.LINK
    unlike = [v.name for v in distinct(list(VARIANTS.values()))]  # bench ab's set when given none
    kept = {VARIANTS[n].settings for n in unlike}
    assert unlike[0] == "default" and len(kept) == len(unlike)  # no two alike
    assert D.LINK not in unlike and all(v.settings in kept for v in VARIANTS.values())  # the link's: the default's
    assert "single" not in unlike  # concord's own runtime written out is the default's, not another variant
    # the endpoints are each benchmark's to give: none inherited would put every agent on one socket
    assert VARIANTS["unix"].env({"CONCORD_LISTEN": "unixsock-stream//tmp/a.sock", "CONCORD_CONNECT": "x"}) == {}


def test_the_environment_s_variant_is_the_switches_a_launched_process_inherits() -> None:
    assert variant_from_env({}).settings == VARIANTS["default"].settings and variant_from_env({}).env({}) == {}
    env = {"CONCORD_QOS": "0", "CONCORD_SUBSCRIBE": "callback", "ZENOH_RUNTIME": "()", "PATH": "/bin"}
    mine = variant_from_env(env)
    assert mine.env({}) == {"CONCORD_QOS": "0", "CONCORD_SUBSCRIBE": "callback", "ZENOH_RUNTIME": "()"}
    assert variant_from_env({"CONCORD_LOWLATENCY": "1"}).settings == VARIANTS["lowlatency"].settings
    with pytest.raises(ValueError, match="CONCORD_QOS='2'"):
        variant_from_env({"CONCORD_QOS": "2"})


def test_variant_environment_is_restored(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONCORD_SUBSCRIBE", "callback")
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    with variant_environment(VARIANTS["rx1"]):
        assert os.environ["ZENOH_RUNTIME"] == "(rx: (worker_threads: 1))"
        assert "CONCORD_SUBSCRIBE" not in os.environ
    assert os.environ["CONCORD_SUBSCRIBE"] == "callback" and "ZENOH_RUNTIME" not in os.environ


def _machine(limit: float):
    runs: list[float] = []

    def run(n, rate, duration):
        runs.append(rate)
        ok = rate <= limit
        return {"segments": n, "rate_hz": rate, "duration_s": duration, "status": "ok",
                "deadline_misses": 0 if ok else 3, "stale_rounds": 0}

    return run, runs


@pytest.mark.parametrize("limit", [37.0, 317.0, 999.0])
def test_the_ceiling_brackets_the_highest_sustained_rate(limit: float) -> None:
    run, runs = _machine(limit)
    found = ceiling(5, 60.0, high=1000.0, low=20.0, steps=6, run=run)
    good, bad = found["bracket_hz"]
    assert good <= limit < bad and found["ceiling_hz"] == good
    assert bad / good == pytest.approx(math.exp(math.log(1000.0 / 20.0) / 2 ** 6))
    assert runs[:2] == [1000.0, 20.0] and len(runs) == 2 + 6
    assert [p["sustained"] for p in found["probes"]] == [r <= limit for r in runs]


def test_the_ceiling_at_the_ends_of_its_range() -> None:
    assert ceiling(5, 1.0, high=1000.0, low=20.0, run=_machine(5000.0)[0])["ceiling_hz"] == 1000.0
    none = ceiling(5, 1.0, high=1000.0, low=20.0, run=_machine(10.0)[0])
    assert none["ceiling_hz"] is None and none["bracket_hz"] == [None, 20.0] and len(none["probes"]) == 2


def test_a_failing_run_or_a_stale_round_does_not_sustain_a_rate() -> None:
    def run(n, rate, duration):
        if rate > 100:
            raise RuntimeError("plant died")
        return {"segments": n, "rate_hz": rate, "duration_s": duration, "status": "ok",
                "deadline_misses": 0, "stale_rounds": 1 if rate > 50 else 0}

    found = ceiling(5, 1.0, high=1000.0, low=20.0, run=run)
    assert found["bracket_hz"][0] <= 50 < found["bracket_hz"][1]
    assert "plant died" in found["probes"][0]["error"]
    assert not sustained({"status": "stopped", "deadline_misses": 0, "stale_rounds": 0})


def test_the_loop_bench_pairs_concord_with_the_bare_loop_run_beside_it() -> None:
    from concord.bench.loop import bench_loop, format_bench_loop

    order: list[str] = []
    machine = iter([1.0, 1.0, 3.0, 3.0, 0.5, 0.5])  # each pair shares its moment's speed

    def concord(n, mode, ticks):
        order.append("concord")
        return {"ticks_per_s": 80.0 * next(machine) / n, "tick_p50_ms": 1.0, "tick_p99_ms": 2.0,
                "stale_rounds": 0, "agent_rss_mb_max": 41.0}

    def bare(n, ticks, variant):
        order.append("bare")
        given.append(variant)
        return {"ticks_per_s": 100.0 * next(machine) / n}

    def floor(round_trips, variant):
        order.append("floor")
        given.append(variant)
        return {"rtt_us": 200.0, "cpu_per_message_us": 150.0}

    given: list[Variant] = []

    python_ms = iter([0.5, 0.7, 0.6])

    def python(n, mode, ticks):
        order.append("python")
        plant = next(python_ms)
        return {"plant_ms": plant, "agent_ms": 0.1, "leader_ms": 0.05, "rest_ms": 0.2,
                "cores_ms": plant + 0.1 * n + 0.05}

    quiet = variant_from_env({"CONCORD_QOS": "0", "HOME": "/h"})
    result = bench_loop([5], "lockstep", 50, repeats=3, concord=concord, bare=bare, floor=floor, python=python,
                        variant=quiet)
    # the bare loop and the floor move their messages as the environment has concord's processes move theirs
    assert given == [quiet] * 6 and result["switches"] == {"CONCORD_QOS": "0"}
    assert order == ["floor", "concord", "bare", "python", "floor", "bare", "concord", "python",
                     "floor", "concord", "bare", "python"]
    row = result["rows"][0]
    assert row["ratio_to_bare"] == {"median": pytest.approx(0.8), "low": pytest.approx(0.8),
                                    "high": pytest.approx(0.8), "n": 3}
    assert row["concord_ticks_per_s"]["high"] / row["concord_ticks_per_s"]["low"] == pytest.approx(6.0)
    assert not row["meets_ratio_goal"] and row["meets_rss_goal"]
    # The CPU ceiling: 2 cores over (7N + 2) / 2 messages of 150 us each, for N = 5.
    assert row["cpu_ceiling_ticks_per_s"] == pytest.approx(result["cores"] / (18.5 * 150e-6))
    assert "ceilings" not in result
    # The cores' Python: the median of the three runs after the pairs, and each role's median.
    assert row["cores_python_ms"]["median"] == pytest.approx(0.6 + 0.5 + 0.05)
    assert row["python_by_role_ms"]["plant"] == pytest.approx(0.6)
    # What a ratio of 0.9 leaves: a ninth of the bare loop's tick (20, 60 and 10 ticks/s at N = 5: 50, 16.7, 100 ms).
    bare_ms = sorted(1e3 / (100.0 * m / 5) for m in (1.0, 3.0, 0.5))
    assert row["allowance_ms"]["median"] == pytest.approx(bare_ms[1] / 9.0)
    assert row["allowance_ms"]["low"] == pytest.approx(bare_ms[0] / 9.0)
    text = format_bench_loop(result)
    assert "the cores' Python 1.15 ms a tick (plant 0.60" in text
    cores = result["cores"]
    assert f"at least {(0.6 + 0.5 + 0.05) / cores:.2f} ms of the tick spread evenly over {cores} cores" in text
    assert f"leaves concord {bare_ms[1] / 9.0:.2f} ms a tick more than the bare loop's {bare_ms[1]:.2f} ms" in text
    assert "moving messages with CONCORD_QOS=0 from this environment, for every process of this benchmark" in text


def test_realtime_priorities_interleave_rotated_and_each_gets_its_misses_and_its_ceiling() -> None:
    """Three repeats of two sizes and two priorities: within each size the priorities alternate in a rotated
    order; the summary gives each (size, priority) the median and range of its own runs' misses, a failed run
    left out of them but counted among the runs; each ceiling bisects with its own priority."""
    calls: list[tuple[int, float, int]] = []
    misses = {(5, 0): [4, 9, 1], (5, 10): [0, 0, 2], (15, 0): [7, 7, 8], (15, 10): [0, 1, 0]}

    def run(n, rate, duration, rt_priority=0):
        calls.append((n, rate, rt_priority))
        k = sum(1 for c in calls if c[0] == n and c[2] == rt_priority and c[1] == 500.0) - 1
        if rate != 500.0:  # a ceiling probe: priority 10 holds up to 300 Hz, the OS's scheduling to 100 Hz
            ok = rate <= (300.0 if rt_priority else 100.0)
            return {"segments": n, "rate_hz": rate, "duration_s": duration, "status": "ok", "achieved_rate_hz": rate,
                    "deadline_misses": 0 if ok else 1, "stale_rounds": 0, "rt_priority": rt_priority,
                    "sense_to_cmd_p50_ms": 1.0, "sense_to_cmd_p99_ms": 2.0}
        if (n, rt_priority, k) == (15, 0, 1):
            raise RuntimeError("the plant died")
        return {"segments": n, "rate_hz": rate, "duration_s": duration, "status": "ok", "achieved_rate_hz": rate,
                "deadline_misses": misses[n, rt_priority][k], "stale_rounds": 0, "rt_priority": rt_priority,
                "sense_to_cmd_p50_ms": 1.0, "sense_to_cmd_p99_ms": 2.0}

    result = bench_realtime([5, 15], 500.0, 60.0, [0, 10], 3, ceiling_runs=True, run=run)
    main = [(n, p) for n, rate, p in calls if rate == 500.0]
    assert main == [(5, 0), (5, 10), (15, 0), (15, 10), (5, 10), (5, 0), (15, 10), (15, 0),
                    (5, 0), (5, 10), (15, 0), (15, 10)]
    assert len(result["runs"]) == 12 and sum("error" in r for r in result["runs"]) == 1
    by = {(s["segments"], s["rt_priority"]): s for s in result["summary"]}
    assert (by[5, 0]["misses_median"], by[5, 0]["misses_range"], by[5, 0]["sustained"]) == (4, [1, 9], 0)
    assert (by[5, 10]["misses_median"], by[5, 10]["misses_range"], by[5, 10]["sustained"]) == (0, [0, 2], 2)
    assert (by[15, 0]["runs"], by[15, 0]["misses_median"], by[15, 0]["misses_range"]) == (3, 7.5, [7, 8])
    assert by[15, 10]["sustained"] == 2
    ceilings = {(c["segments"], c["rt_priority"]): c for c in result["ceilings"]}
    for n in (5, 15):
        assert ceilings[n, 0]["ceiling_hz"] <= 100.0 < ceilings[n, 0]["bracket_hz"][1]
        assert ceilings[n, 10]["ceiling_hz"] <= 300.0 < ceilings[n, 10]["bracket_hz"][1]
    text = format_bench_realtime(result)
    assert "N = 5, plant on SCHED_FIFO 10: 2 of 3 runs sustained, deadline misses median 0 [0-2]" in text
    assert "N = 15: 0 of 3 runs sustained, deadline misses median 7.5 [7-8]" in text
    assert "failed: RuntimeError: the plant died" in text
    assert f"ceiling N = 5, plant on SCHED_FIFO 10: {ceilings[5, 10]['ceiling_hz']:.0f} Hz sustained" in text


def test_realtime_bench_with_the_bare_loop_interleaves_every_priority_and_loop_and_summarises_each() -> None:
    """``--bare``: each repeat runs every (priority, loop) once, rotated by the repeat; each run carries its loop and
    the machine's shares over it; the summary gives each (size, priority, loop) its own misses and cores busy."""
    calls: list[tuple[str, int]] = []
    readings = iter([[100, 0, 50, 800, 0, 0, 0, 50, 0, 0], [400, 0, 150, 800, 0, 0, 0, 50, 0, 0]] * 8)

    def runner(loop: str, busy: dict[int, list[float]]):
        def run(n, rate, duration, rt_priority=0):
            calls.append((loop, rt_priority))
            k = sum(1 for c in calls if c == (loop, rt_priority)) - 1
            return {"segments": n, "rate_hz": rate, "duration_s": duration, "status": "ok",
                    "achieved_rate_hz": rate, "deadline_misses": k if loop == "concord" else 0,
                    "stale_rounds": 0, "rt_priority": rt_priority, "sense_to_cmd_p50_ms": 1.0,
                    "sense_to_cmd_p99_ms": 2.0, "cores_busy": busy[rt_priority][k]}
        return run

    class Sampled:
        def __init__(self, duration: float) -> None:
            self.duration = duration

        def result(self) -> dict:
            return {"agent": {"main": 0.0, "python": 0.5, "zenoh": 0.25, "all": 0.75, "of": self.duration}}

        def wakes(self) -> dict:
            return {"agent": {"main": 20.0, "python": 1000.0, "zenoh": 400.0, "all": 1420.0}}

    concord = runner("concord", {0: [1.9, 1.7], 10: [1.8, 2.0]})
    bare = runner("bare", {0: [1.2, 1.4], 10: [1.3, 1.1]})
    said: list[tuple[str, int]] = []
    result = bench_realtime([15], 200.0, 60.0, [0, 10], 2, bare=True, threads=True, run=concord, bare_loop=bare,
                            stat=lambda: next(readings), sample=Sampled,
                            progress=lambda line: said.append((line, len(calls))))
    # each run is announced before it starts, counted; its figures come once, in the report
    assert [k for _line, k in said] == list(range(8))
    assert said[0][0] == "run 1 of 8: N = 15 at 200 Hz for 60 s"
    assert said[1][0] == "run 2 of 8: bare loop, N = 15 at 200 Hz for 60 s"
    assert said[7][0] == "run 8 of 8: N = 15 at 200 Hz for 60 s"
    assert said[2][0] == "run 3 of 8: N = 15 at 200 Hz, plant on SCHED_FIFO 10 for 60 s"
    assert calls == [("concord", 0), ("bare", 0), ("concord", 10), ("bare", 10),
                     ("bare", 0), ("concord", 10), ("bare", 10), ("concord", 0)]
    assert [r["loop"] for r in result["runs"]] == [loop for loop, _p in calls]
    assert all(r["threads"]["agent"]["of"] == 60.0 for r in result["runs"])  # each run sampled over its own
    for r in result["runs"]:  # no idle and no steal between the readings: the machine was busy all the time
        assert r["machine_busy"] == 1.0 and r["machine_steal"] == 0.0
    by = {(s["loop"], s["rt_priority"]): s for s in result["summary"]}
    assert set(by) == {("concord", 0), ("concord", 10), ("bare", 0), ("bare", 10)}
    assert (by["concord", 0]["misses_range"], by["concord", 0]["sustained"]) == ([0, 1], 1)
    assert (by["bare", 10]["misses_range"], by["bare", 10]["sustained"]) == ([0, 0], 2)
    assert by["concord", 10]["cores_busy_range"] == [1.8, 2.0]
    assert by["bare", 0]["cores_busy_median"] == pytest.approx(1.3)
    text = format_bench_realtime(result)
    assert "bare loop, N = 15, plant on SCHED_FIFO 10: 2 of 2 runs sustained, deadline misses median 0 [0-0]," \
           " cores busy median 1.20 [1.10-1.30]" in text
    assert "; 1.90 cores busy, machine 100 % busy, 0.0 % stolen" in text
    assert text.count("  threads, cores: agent 0.750 (main 0.000, python 0.500, zenoh 0.250)\n"
                      "  threads, wakes a tick: agent 7.10 (main 0.10, python 5.00, zenoh 2.00)") == 8  # at 200 Hz


def test_machine_shares_are_what_the_idle_and_steal_clocks_leave_of_the_interval() -> None:
    before = [10, 2, 5, 100, 3, 1, 1, 0, 7, 0]
    after = [40, 2, 15, 160, 13, 1, 1, 20, 9, 0]  # +60 idle, +10 iowait, +20 steal of 2 cores x 1 s x 100/s
    shares = machine_shares(before, after, 1.0, 2, 100.0)
    assert shares["machine_busy"] == pytest.approx(1 - 90 / 200)
    assert shares["machine_steal"] == pytest.approx(20 / 200)
    assert machine_shares(before, after, 0.0, 2, 100.0) == {"machine_busy": None, "machine_steal": None}
    assert machine_shares([1, 0, 0, 5], [3, 0, 0, 7], 0.01, 2, 100.0)["machine_busy"] == pytest.approx(0.0)
    assert machine_shares([1, 0, 0, 5], [3, 0, 0, 5], 0.01, 2, 100.0)["machine_steal"] == 0.0  # an old kernel's 4


def test_proc_stat_is_read_from_its_cpu_line(tmp_path: Path) -> None:
    good = tmp_path / "stat"
    good.write_text("cpu  4 0 2 90 1 0 0 3 0 0\ncpu0 2 0 1 45 0 0 0 1 0 0\n")
    assert read_proc_stat(str(good)) == [4, 0, 2, 90, 1, 0, 0, 3, 0, 0]
    bad = tmp_path / "other"
    bad.write_text("intr 1 2 3\n")
    with pytest.raises(ValueError):
        read_proc_stat(str(bad))


def test_a_run_is_measured_against_the_machine_over_its_own_wall_time() -> None:
    readings = iter([[0, 0, 0, 1000, 0, 0, 0, 0], [300, 0, 100, 1500, 0, 0, 0, 100]])
    clock = iter([50.0, 54.0])  # 4 s of 2 cores at 100 ticks/s: 800 ticks, 500 idle and 100 stolen
    result = measured(lambda n: {"segments": n}, 5, stat=lambda: next(readings), clock=lambda: next(clock),
                      cores=2, ticks_per_s=100.0)
    assert result["segments"] == 5
    assert result["machine_busy"] == pytest.approx(200 / 800) and result["machine_steal"] == pytest.approx(100 / 800)


def test_a_machine_whose_proc_stat_cannot_be_read_still_runs_the_bench() -> None:
    def unreadable() -> list[int]:
        raise OSError("no /proc here")

    result = measured(lambda: {"deadline_misses": 0}, stat=unreadable)
    assert result == {"deadline_misses": 0}


class _FakeBus:
    def __init__(self) -> None:
        self.subscribed: dict[str, tuple] = {}

    def subscribe(self, key: str, callback, keep: int = 0) -> None:
        self.subscribed[key] = (callback, keep)


def _cmd(tick: int) -> bytes:
    return RATES.pack(tick, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)


def test_the_bare_realtime_plant_takes_commands_by_the_plants_rules(monkeypatch: pytest.MonkeyPatch) -> None:
    """As plant.core takes a realtime command: none from the future, none not after the agent's last one, none
    more than max_lag ticks old; the newest kept with its arrival; each answer to a sent tick a latency."""
    clock = iter(float(t) for t in range(101, 200))  # each command arrives a second after the one before
    monkeypatch.setattr(bench_bare.time, "monotonic", lambda: next(clock))
    bus = _FakeBus()
    commands = _NewestCommands(bus, segments=2, max_lag=3, keep=8)
    on_cmd, keep = bus.subscribed["bare/*/cmd"]
    assert keep == 8
    commands.warming = False
    commands.begin(10, at=100.0)
    on_cmd("bare/1/cmd", _cmd(11))  # at 101: the future
    on_cmd("bare/1/cmd", _cmd(6))  # at 102: 4 ticks old, more than max_lag
    assert commands.newest == {}
    on_cmd("bare/2/cmd", _cmd(7))  # at 103: 3 ticks old, taken
    on_cmd("bare/1/cmd", _cmd(10))  # at 104
    on_cmd("bare/1/cmd", _cmd(9))  # at 105: not after its last one
    assert {i: (t, at) for i, (t, _r, at) in commands.newest.items()} == {1: (10, 104.0), 2: (7, 103.0)}
    assert commands.latencies == [4.0]  # tick 10's senses went out at 100; tick 7's are not known
    fresh, stale = commands.fresh(104.5, limit=1.0)
    assert (fresh, stale) == ([(1, [1.0, 2.0, 3.0, 0.0, 0.0, 0.0])], True)  # agent 2's is 1.5 s old
    fresh, stale = commands.fresh(104.0, limit=1.0)
    assert sorted(i for i, _r in fresh) == [1, 2] and not stale  # 1.0 s old is still fresh, as in plant.core
    assert commands.fresh(200.0, limit=1.0) == ([], True)


class _Sample:
    def __init__(self, segment: int, tick: int = 5, kind: str = "PUT", payload: bytes | None = None) -> None:
        self.key_expr, self.kind, self.payload = f"bare/{segment}/cmd", kind, self
        self.bytes = _cmd(tick) if payload is None else payload

    def to_bytes(self) -> bytes:
        return self.bytes


class _BlockingChannel:
    """A command FIFO that yields its samples one by one; while it is empty, the time moves on by the watchdog's
    period and the watchdog looks (``on_empty``), as it would while the main thread blocked; a wait that no look
    ends fails the test instead of hanging it."""

    def __init__(self) -> None:
        self.samples: list[_Sample] = []
        self.closed = False
        self.on_empty: Callable[[], None] = lambda: None

    def put(self, *samples: _Sample) -> None:
        self.samples += samples

    def recv(self) -> _Sample:
        if self.closed:
            raise RuntimeError("the subscriber is undeclared")
        for _look in range(100):
            if self.samples:
                break
            self.on_empty()
        assert self.samples, "the watchdog never ended the wait"
        return self.samples.pop(0)

    def try_recv(self) -> _Sample | None:
        return self.samples.pop(0) if self.samples else None


def test_a_bare_plant_on_its_channel_takes_a_ticks_commands_and_ends_a_wait_past_its_timeout(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """The channel's plant blocks on its FIFO, which has no timeout: its watchdog ends the process (exit 1, the
    Condition plant's words) once a tick has waited longer than the wait allowed, and not while ticks come; an
    older tick's command, a delete and a payload that does not unpack are no command of the tick.  The time is
    the test's: each look of the watchdog comes a period after the one before."""
    fifo = _BlockingChannel()
    exits: list[int] = []
    now = [100.0]

    def exit_(code: int) -> None:  # instead of ending the test's process
        exits.append(code)
        fifo.put(_Sample(2, tick=commands.current))  # and the test goes on: agent 2's command comes after all

    def look() -> None:
        now[0] += bench_bare.WATCHDOG_EVERY_S
        commands.look()

    monkeypatch.setattr(bench_bare.os, "_exit", exit_)
    commands = bench_bare._CommandsByChannel(types.SimpleNamespace(channel=lambda key: fifo), segments=2,
                                             put_kind="PUT", clock=lambda: now[0], watchdog=False)
    fifo.on_empty = look
    commands.begin(5)
    fifo.put(_Sample(1, tick=4), _Sample(2, kind="DELETE"), _Sample(2, payload=b"short"), _Sample(1), _Sample(2))
    rates = [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]
    assert commands.wait(1.0) == {1: rates, 2: rates} and commands.dropped == 2  # tick 4's is not dropped: old
    assert commands.waiting_since is None
    for _ in range(3):
        look()  # looks with nobody waiting, however long: no exit
    assert exits == []
    commands.begin(6)
    fifo.put(_Sample(1, tick=6), _Sample(2, tick=5))  # agent 2's answer to tick 5 does not answer tick 6
    assert commands.wait(2.5) == {1: rates, 2: rates}  # agent 2's came only once the watchdog had ended the wait
    assert exits == [1] and now[0] == 106.0  # the looks at 1, 2 s are within 2.5 s; the one at 3 s is not
    fifo.closed = True  # a wait that an exception ends is over: nothing watches it any more
    commands.begin(7)
    with pytest.raises(RuntimeError, match="undeclared"):
        commands.wait(1.0)
    assert commands.waiting_since is None and not commands.look()
    assert capsys.readouterr().err.splitlines() == ["bench_bare: error: bare plant: tick 6 got 1 of 2 commands"]


def test_the_bare_warm_up_is_woken_when_every_agent_has_answered_the_tick() -> None:
    bus = _FakeBus()
    commands = _NewestCommands(bus, segments=2, max_lag=3, keep=8)
    on_cmd, _keep = bus.subscribed["bare/*/cmd"]
    commands.begin(0)
    on_cmd("bare/1/cmd", _cmd(0))
    assert not commands.wait(0.0)
    on_cmd("bare/2/cmd", _cmd(0))
    assert commands.wait(0.0)
    commands.begin(1)
    assert not commands.wait(0.0)  # tick 0's answers do not answer tick 1


@pytest.mark.parametrize(("late", "miss", "restart"), [
    (0.0, False, False), (0.5, False, False), (0.6, True, False), (1.0, True, False), (1.5, True, True)])
def test_a_period_is_a_miss_past_half_a_period_and_restarts_the_schedule_past_a_whole_one(
        late: float, miss: bool, restart: bool) -> None:
    period, due = 0.25, 10.0  # binary fractions: the boundaries are exact
    now = due + late * period
    assert period_lateness(now, due, period) == (miss, now if restart else due)


@pytest.mark.parametrize(("argv", "says"), [
    (["--role", "agent", "--segments", "3", "--rate", "100"], "--rate is the plant's"),
    (["--role", "plant", "--segments", "3", "--duration", "5"], "--duration needs --rate"),
    (["--role", "plant", "--segments", "3", "--rt-priority", "5"], "--rt-priority needs --rate"),
    (["--role", "plant", "--segments", "3", "--rt-priority", "5", "--duration", "2"],
     "--duration and --rt-priority need --rate"),
    (["--role", "plant", "--segments", "3", "--rate", "abc"], "argument --rate: invalid float value: 'abc'"),
    (["--role", "nosuch", "--segments", "3"], "argument --role: invalid choice"),
    (["--role", "plant", "--segments", "3", "--rate", "0"], "need 0 < --rate <= 1000"),
    (["--role", "plant", "--segments", "3", "--rate", "nan"], "need 0 < --rate <= 1000"),
    (["--role", "plant", "--segments", "3", "--rate", "100", "--duration", "4000"], "0 < --duration <= 3600"),
    (["--role", "plant", "--segments", "3", "--rate", "100", "--rt-priority", "100"], "0 <= --rt-priority <= 99"),
    (["--role", "agent", "--segments", "3", "--index", "4"], "1 <= --index <= N"),
    (["--role", "plant", "--segments", "3", "--listen", "unixsock-stream//tmp/p.sock"], "the plant listens on"),
    (["--role", "agent", "--segments", "3", "--listen", "no endpoint"], "--listen: bad zenoh endpoint"),
    (["--role", "leader", "--segments", "3", "--listen", "tcp/127.0.0.1:1,tcp/127.0.0.1:2"], "one endpoint"),
])
def test_the_bare_loops_processes_refuse_bad_flags_on_one_line(argv: list[str], says: str,
                                                                capsys: pytest.CaptureFixture,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CONCORD_PLANT_WAIT", raising=False)
    try:
        code = bare_main(["--endpoint", "tcp/127.0.0.1:1", *argv])
    except SystemExit as exc:  # argparse's own checks leave through parser.exit
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bench_bare: error: ") and says in err[0], err


@pytest.mark.parametrize("wait", ["poll", "Channel", " "])
def test_a_bare_plant_refuses_an_unknown_wait_on_one_line(wait: str, capsys: pytest.CaptureFixture,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """``CONCORD_PLANT_WAIT`` other than channel or condition: exit 2 before any bus opens (an agent does not read
    it)."""
    monkeypatch.setenv("CONCORD_PLANT_WAIT", wait)
    assert bare_main(["--endpoint", "tcp/127.0.0.1:1", "--role", "plant", "--segments", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"bench_bare: error: CONCORD_PLANT_WAIT={wait!r}: use one of channel, condition"]


def test_a_run_line_says_how_late_its_worst_miss_was_and_why_its_misses_came() -> None:
    from concord.bench.realtime import format_run

    run = {"segments": 5, "rate_hz": 500.0, "duration_s": 60.0, "status": "ok", "achieved_rate_hz": 500.0,
           "deadline_misses": 4, "stale_rounds": 0, "sense_to_cmd_p50_ms": 1.0, "sense_to_cmd_p99_ms": 2.0,
           "rt_priority": 10, "worst_miss_ms": 2.256, "misses_noted": 4, "misses_in_gc": 1, "misses_in_wake": 2,
           "misses_in_work": 1}
    assert ("4 deadline misses (the worst 2.26 ms late; 2 after a wait that ended late, 1 in a garbage collection,"
            " 1 in the plant's own work),") in format_run(run)
    assert "; of the first 3 2 after a wait" in format_run({**run, "misses_noted": 3})  # the plant kept only 3
    assert "0 deadline misses," in format_run({**run, "deadline_misses": 0, "worst_miss_ms": None})
    bare = {**run, "misses_noted": None, "misses_in_gc": None, "misses_in_wake": None, "misses_in_work": None}
    assert "4 deadline misses (the worst 2.26 ms late)," in format_run(bare)  # the bare loop's plant tells none


def test_a_run_line_says_whether_the_run_was_sustained() -> None:
    """Sustained: it ran out with no deadline miss and no stale round (concord/bench/realtime.py ``sustained``)."""
    from concord.bench.realtime import format_run

    run = {"segments": 5, "rate_hz": 500.0, "duration_s": 60.0, "status": "ok", "achieved_rate_hz": 500.0,
           "deadline_misses": 0, "stale_rounds": 0, "sense_to_cmd_p50_ms": 1.0, "sense_to_cmd_p99_ms": 2.0,
           "rt_priority": 10, "worst_miss_ms": None, "misses_noted": 0, "misses_in_gc": 0, "misses_in_wake": 0,
           "misses_in_work": 0}
    assert format_run(run).endswith("ms; sustained")
    missed = {**run, "deadline_misses": 1, "worst_miss_ms": 1.5, "misses_noted": 1, "misses_in_wake": 1}
    assert format_run(missed).endswith("ms; not sustained")
    assert format_run({**run, "stale_rounds": 2}).endswith("ms; not sustained")
    assert format_run({**run, "status": "agents_gone"}).endswith("not sustained: the run ended early (status "
                                                                 "agents_gone)")


def test_the_record_table_says_which_trials_kept_up_and_by_what_rule() -> None:
    """A trial that lost nothing but fell behind is not sustained: its row says so, and the last line names the
    rule, so that "lost 0" beside "0 messages/s sustained" reads as what it is."""
    from concord.bench.record import KEPT_UP_DRAIN_S, KEPT_UP_LAG_S, format_bench_record

    trial = {"name": "flat_out", "ticks_per_s": 900.0, "messages_per_s": 42300.0, "published": 10, "recorded": 10,
             "lost": 0, "recorder_max_lag_s": 3.5, "recorder_drain_s": 4.0, "kept_up": False, "bytes_per_message": 90.0}
    result = {"segments": 15, "lockstep_ticks_per_s": 300.0, "lockstep_messages_per_s": 14100.0,
              "lockstep_source": "measured", "trials": [trial], "replay": {}, "sustained_messages_per_s": 0.0,
              "targets": {}}
    lines = format_bench_record(result).splitlines()
    assert "drain s kept up" in lines[1]
    assert lines[2].split()[-2] == "no" and lines[2].split()[5] == "0"
    assert lines[-1].startswith(f"sustained (no loss, kept up: lag <= {KEPT_UP_LAG_S:g} s and drain <= "
                                f"{KEPT_UP_DRAIN_S:g} s): 0 messages/s")
    met = format_bench_record({**result, "targets": {"keeps_up_n15": True, "replay_10x": False}}).splitlines()
    assert met[-1].endswith("0 messages/s; targets: keeps up n15 met, replay 10x MISSED"), met[-1]


def test_a_bare_process_whose_trial_fails_says_so_in_one_line(monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture) -> None:
    """A tick whose commands never come (a mesh that did not form) ends the bare plant with one line and exit 1,
    not a traceback, and not the code of a port taken (which starts the set again)."""
    monkeypatch.delenv("CONCORD_PLANT_WAIT", raising=False)

    def no_commands(endpoint: str, segments: int, ticks: int) -> dict:
        raise RuntimeError(f"bare plant: tick 0 got 2 of {segments} commands")

    monkeypatch.setattr(bench_bare, "run_plant", no_commands)
    assert bare_main(["--endpoint", "tcp/127.0.0.1:1", "--role", "plant", "--segments", "5"]) == 1
    assert bench_bare.EXIT_TRIAL_FAILED != bench_bare.EXIT_NO_BUS
    assert capsys.readouterr().err.strip().splitlines() == ["bench_bare: error: bare plant: tick 0 got 2 of 5 commands"]


class _FakeProcess:
    """A child of the bare loop that has ended with ``code``, the plant saying ``said`` on its stderr."""

    def __init__(self, code: int, said: str = "") -> None:
        self.returncode, self.said = code, said

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        return "", self.said

    def wait(self, timeout: float | None = None) -> int:
        return self.returncode

    def poll(self) -> int:
        return self.returncode


@pytest.mark.parametrize(("code", "starts", "says"), [
    (1, 1, "the bare loop's plant failed (exit 1): bare plant: tick 0 got 2 of 5 commands"),
    (bench_bare.EXIT_NO_BUS, bench_bare.PORT_ATTEMPTS, f"port taken {bench_bare.PORT_ATTEMPTS} times")])
def test_a_failed_bare_trial_is_started_once_and_names_its_cause(monkeypatch: pytest.MonkeyPatch, code: int,
                                                                 starts: int, says: str) -> None:
    """Only a port taken starts the set again; any other failure is the trial's, with the plant's own line."""
    plants: list[list[str]] = []

    def popen(argv: list[str], **_kw: object) -> _FakeProcess:
        if "plant" in argv:
            plants.append(argv)
            return _FakeProcess(code, "bench_bare: error: bare plant: tick 0 got 2 of 5 commands\n")
        return _FakeProcess(0)

    monkeypatch.setattr(bench_bare.subprocess, "Popen", popen)
    with pytest.raises(RuntimeError) as failed:
        bench_bare._run_set(5, [], 10.0, None)
    assert len(plants) == starts and says in str(failed.value)


@pytest.mark.parametrize(("argv", "names"), [(["--quick"], ["default", "zenoh"]),
                                             (["--quick", "--variants", "default", "unix"], ["default", "unix"]),
                                             ([], [v.name for v in distinct(list(VARIANTS.values()))])])
def test_bench_ab_compares_the_variants_asked_and_exits_3_when_a_trial_failed(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, argv: list[str], names: list[str]) -> None:
    """``--quick`` compares the default with zenoh's own runtimes unless told which; a failed trial is in the
    table, and the exit (3) says the benchmark is not whole."""
    import concord.bench.ab as ab
    from concord.cli.main import main

    asked: list[list[str]] = []

    def fake(sizes: list[int], variants: list[Variant], repeats: int, ticks: int, **_kw: object) -> dict:
        asked.append([v.name for v in variants])
        trials = [{"bench": "bare", "repeat": 0, "segments": 5, "variant": v.name, "ticks_per_s": 100.0}
                  for v in variants]
        trials[-1] = {**trials[-1], "error": "RuntimeError: the bare loop's plant failed (exit 1): bare plant: tick 0 "
                                             "got 2 of 5 commands"}
        trials[-1].pop("ticks_per_s")
        return {"benchmark": "ab", "trials": trials}

    monkeypatch.setattr(ab, "bench_ab", fake)
    monkeypatch.setattr(ab, "format_bench_ab", lambda result: "the table")
    assert main(["bench", "ab", *argv]) == D.EXIT_RUN_FAILED
    assert asked == [names]
    out, err_text = capsys.readouterr()
    assert "the machine's load average (1, 5, 15 min): " in out and " at the start (other work), " in out
    err = err_text.strip().splitlines()
    assert err[-1] == f"concord bench ab: 1 of {len(names)} trials failed (the table's failed column)"


# ---------------------------------------------------------------- a stop signal in a benchmark


def _loop_fakes(stop_at: int) -> dict:
    """bench_loop's parts, concord's run stopped by a signal (the launcher's stop, raised again) on call ``stop_at``."""
    from concord.cli.entry import EarlyStop

    calls = {"concord": 0}

    def concord(n, mode, ticks):
        calls["concord"] += 1
        if calls["concord"] == stop_at:
            raise EarlyStop(15)
        return {"ticks_per_s": 80.0, "tick_p50_ms": 1.0, "tick_p99_ms": 2.0, "stale_rounds": 0,
                "agent_rss_mb_max": 41.0}

    return {"concord": concord, "bare": lambda n, ticks, variant: {"ticks_per_s": 100.0},
            "floor": lambda round_trips, variant: {"rtt_us": 200.0, "cpu_per_message_us": 150.0},
            "python": lambda n, mode, ticks: {"plant_ms": 0.5, "agent_ms": 0.1, "leader_ms": 0.05, "rest_ms": 0.2,
                                              "cores_ms": 1.0}}


def test_a_stop_in_the_loop_bench_ends_it_with_the_pairs_that_ended() -> None:
    """Stopped in the third pair (N = 5 and 15 done in repeat 1, N = 5 of repeat 2 stopped): the partial result has
    both sizes' one pair each and says it was interrupted; stopped in the first, nothing was measured: the stop
    itself."""
    from concord.bench import BenchStopped
    from concord.bench.loop import bench_loop, format_bench_loop
    from concord.cli.entry import EarlyStop

    with pytest.raises(BenchStopped) as stop:
        bench_loop([5, 15], "lockstep", 50, repeats=2, **_loop_fakes(stop_at=3))
    partial = stop.value.partial
    assert stop.value.signum == 15 and partial["interrupted"] is True and partial["repeats"] == 1
    assert [(r["segments"], r["concord_ticks_per_s"]["n"]) for r in partial["rows"]] == [(5, 1), (15, 1)]
    assert format_bench_loop(partial).startswith("1 repeat of interleaved pairs")
    assert "goal N = 5" in format_bench_loop(partial)
    with pytest.raises(EarlyStop) as first:
        bench_loop([5], "lockstep", 50, repeats=2, **_loop_fakes(stop_at=1))
    assert not isinstance(first.value, BenchStopped) and first.value.signum == 15


def test_a_stop_in_the_realtime_bench_keeps_its_runs_and_the_ceilings_found() -> None:
    """Stopped in the third of four runs: the two that ended; stopped in N = 15's ceiling (its top rate missed, its
    lowest held, the bisection under way), after N = 5's (its top rate held): the runs and N = 5's ceiling."""
    from concord.bench import BenchStopped
    from concord.cli.entry import EarlyStop

    calls: list[float] = []
    stop_at = 3

    def run(n, rate, duration, rt_priority=0):
        calls.append(rate)
        if len(calls) == stop_at:
            raise EarlyStop(2)
        return {"segments": n, "rate_hz": rate, "duration_s": duration, "status": "ok", "achieved_rate_hz": rate,
                "deadline_misses": int(n == 15 and rate > 100.0), "stale_rounds": 0, "rt_priority": rt_priority,
                "sense_to_cmd_p50_ms": 1.0, "sense_to_cmd_p99_ms": 2.0}

    with pytest.raises(BenchStopped) as stop:
        bench_realtime([5], 100.0, 10.0, [0], 4, run=run)
    assert len(stop.value.partial["runs"]) == 2 and stop.value.partial["summary"][0]["runs"] == 2
    assert "ceilings" not in stop.value.partial
    assert "N = 5: 2 of 2 runs sustained" in format_bench_realtime(stop.value.partial)
    calls.clear()
    stop_at = 2 + 1 + 3  # the two runs, N = 5's one probe, then N = 15's top, lowest and first midpoint
    with pytest.raises(BenchStopped) as stop:
        bench_realtime([5, 15], 100.0, 10.0, [0], 1, ceiling_runs=True, run=run)
    assert len(stop.value.partial["runs"]) == 2 and stop.value.signum == 2
    assert [(c["segments"], c["ceiling_hz"]) for c in stop.value.partial["ceilings"]] == [(5, D.MAX_REALTIME_RATE)]


def test_a_stop_in_bench_ab_keeps_the_trials_that_ended() -> None:
    from concord.bench import BenchStopped
    from concord.bench.ab import bench_ab
    from concord.cli.entry import EarlyStop

    seen: list[str] = []

    def bare(n, ticks, variant):
        seen.append(variant.name)
        if len(seen) == 2:
            raise EarlyStop(2)
        return {"ticks_per_s": 100.0}

    variants = [variant("default"), variant("zenoh")]
    with pytest.raises(BenchStopped) as stop:
        bench_ab([5], variants, 2, 50, bare=bare,
                 floor=lambda round_trips, variant: {"rtt_us": 100.0, "cpu_per_message_us": 50.0})
    trials = stop.value.partial["trials"]
    assert [(t["bench"], t["variant"]) for t in trials] == [("floor", "default"), ("floor", "zenoh"),
                                                            ("bare", "default")]
    assert all("error" not in t for t in trials)  # the stopped trial is no failed one
    from concord.bench.ab import format_bench_ab

    assert stop.value.partial["repeats"] == 1 and format_bench_ab(stop.value.partial).startswith("1 interleaved repeat")


def test_a_run_a_stop_signal_ended_raises_the_stop_again() -> None:
    from concord.cli.entry import EarlyStop
    from concord.launch.launcher import stop_if_interrupted

    stop_if_interrupted(types.SimpleNamespace(interrupted=None, signalled=None))  # type: ignore[arg-type]
    # a caller's own stop (bench ab's time limit sets interrupted) is no signal: the caller counts its run failed
    stop_if_interrupted(types.SimpleNamespace(interrupted=15, signalled=None))  # type: ignore[arg-type]
    with pytest.raises(EarlyStop) as stop:  # a signal, whatever stopped the run first
        stop_if_interrupted(types.SimpleNamespace(interrupted=15, signalled=2))  # type: ignore[arg-type]
    assert stop.value.signum == 2


def test_the_launcher_keeps_the_first_stop_signal_even_after_a_callers_stop() -> None:
    """bench ab's time limit sets ``interrupted`` itself; a Ctrl-C after it is still the launcher's ``signalled``
    (the time limit's stop had swallowed it: the trial failed and the benchmark went on)."""
    import signal

    from concord.config import make_config
    from concord.launch.launcher import Launch, Launcher

    cfg = make_config(None, {"segments": 2, "duration": 0.1})
    launcher = Launcher(cfg, cfg.waypoints(), Launch(run_dir=Path("/nonexistent-run"), monitor=False))
    launcher.interrupted = signal.SIGTERM  # the time limit's
    launcher._on_signal(signal.SIGINT, None)
    launcher._on_signal(signal.SIGTERM, None)
    assert launcher.signalled == signal.SIGINT and launcher.interrupted == signal.SIGTERM


def test_the_command_prints_what_a_stopped_benchmark_measured_and_exits_on_the_signal(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    import concord.bench.loop as loop
    from concord.cli.main import main

    real = loop.bench_loop
    monkeypatch.setattr(loop, "bench_loop", lambda sizes, mode, ticks, **kw: real(
        sizes, mode, ticks, repeats=2, **_loop_fakes(stop_at=2)))
    assert main(["bench", "loop", "--segments", "5", "--ticks", "50", "--repeats", "2", "--json"]) == \
        D.EXIT_SIGNAL + 15
    out, err = capsys.readouterr()
    lines = out.strip().splitlines()
    assert lines[0] == "interrupted: what loop measured before the stop" and "goal N = 5" in out
    assert json.loads(lines[-1])["interrupted"] is True and json.loads(lines[-1])["rows"][0]["segments"] == 5
    assert err.strip().splitlines()[-1] == "concord: interrupted"


def test_the_record_bench_counts_each_lost_round_whatever_else_the_recording_holds() -> None:
    """Rounds of ticks 0 .. n - 1 per topic: one lost is one missing, however many rounds beyond (the final sense,
    a resent term) the recording holds; the counts never go below zero."""
    from concord.bench.record import missing_rounds

    full = {(k, 0) for k in range(4)}
    assert missing_rounds({"a": full, "b": full | {(4, 0)}}, {"a": 4, "b": 5}) == 0
    extra = (full - {(2, 0)}) | {(4, 0), (5, 0), (1, 1)}  # one lost, three beyond
    assert missing_rounds({"a": extra}, {"a": 4}) == 1
    assert missing_rounds({}, {"a": 4, "b": 2}) == 6


def test_a_pair_with_concord_faster_than_its_bare_loop_leaves_the_goal_undecided() -> None:
    """The bare loop moves concord's messages with no work: a pair in which concord ran faster is the machine's
    moment, and the goal line says undecided, not met."""
    from concord.bench.loop import bench_loop, format_bench_loop

    speeds = iter([150.0, 100.0, 125.0, 80.0])  # pair 1: concord 150, then bare 100; pair 2: bare 125, concord 80

    def concord(n, mode, ticks):
        return {"ticks_per_s": next(speeds), "tick_p50_ms": 1.0, "tick_p99_ms": 2.0, "stale_rounds": 0,
                "agent_rss_mb_max": 41.0}

    fakes = {**_loop_fakes(stop_at=0), "concord": concord,
             "bare": lambda n, ticks, variant: {"ticks_per_s": next(speeds)}}
    result = bench_loop([5], "lockstep", 50, repeats=2, **fakes)
    row = result["rows"][0]
    assert row["ratio_above_one"] and row["meets_ratio_goal"]  # the median of 1.5 and 0.64, 1.07, is past 0.9 ...
    assert row["goal"] == "undecided"
    assert "UNDECIDED: a pair had concord faster than the bare loop beside it (ratio 1.50)" in format_bench_loop(result)
    speeds = iter([150.0, 100.0, 125.0, 80.0])
    stale = {**fakes, "concord": lambda n, mode, ticks: {**concord(n, mode, ticks), "stale_rounds": 3}}
    row = bench_loop([5], "lockstep", 50, repeats=2, **stale)["rows"][0]
    assert row["goal"] == "missed"  # stale rounds miss the goal whatever the ratio
