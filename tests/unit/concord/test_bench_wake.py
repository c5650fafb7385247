"""The wake benchmark's arithmetic on a fake clock (concord/bench/wake.py): each period's lateness, the
plant's miss rule, the schedule after a long lateness, and the interleaving of its runs."""

from __future__ import annotations

import pytest

from concord.bench.wake import bench_wake, format_bench_wake, lateness_figures, main, wake_lateness


class Sleeper:
    """A clock and a wait on it: each wait takes what it asked for, plus ``over[k]`` s on the k-th wait."""

    def __init__(self, over: dict[int, float]) -> None:
        self.now, self.waits, self.over = 100.0, 0, over

    def clock(self) -> float:
        return self.now

    def wait(self, seconds: float) -> None:
        self.now += seconds + self.over.get(self.waits, 0.0)
        self.waits += 1


class WokenEarly(Sleeper):
    """Every other wait ends halfway (a signal, a nudge)."""

    def wait(self, seconds: float) -> None:
        self.now += seconds if self.waits % 2 else 0.5 * seconds
        self.waits += 1


def test_each_period_s_lateness_is_its_wait_s_overshoot_and_a_long_one_restarts_the_schedule() -> None:
    """At 500 Hz: on time, then 0.5 ms late (not a miss), 1.5 ms late (a miss, the schedule kept), 5 ms late
    (more than a period: the schedule starts again from then, no backlog), then on time again."""
    sleeper = Sleeper({1: 0.0005, 2: 0.0015, 4: 0.005})
    lates = wake_lateness(500.0, 0.014, sleeper.clock, sleeper.wait)  # 7 periods
    assert len(lates) == 7
    assert list(lates) == pytest.approx([0.0, 0.0005, 0.0015, 0.0, 0.005, 0.0, 0.0], abs=1e-12)
    assert sleeper.now == pytest.approx(100.0 + 0.014 + 0.005, abs=1e-12)  # the 5 ms are not caught up
    figures = lateness_figures(lates, 500.0)
    assert figures["wakes"] == 7 and figures["deadline_misses"] == 2  # 1.5 ms and 5 ms; 0.5 ms is not over 1 ms
    assert figures["late_max_ms"] == pytest.approx(5.0) and figures["late_p50_us"] == pytest.approx(0.0, abs=1e-6)


def test_a_miss_is_more_than_half_a_period_late_not_half_itself() -> None:
    half = 0.5 / 200.0  # 2.5 ms at 200 Hz: an exact binary fraction away from it on either side
    figures = lateness_figures([half, half + 2 ** -20, half - 2 ** -20, 0.0], 200.0)
    assert figures["deadline_misses"] == 1
    assert figures["late_p99_us"] == pytest.approx((half + 2 ** -20) * 1e6)
    assert lateness_figures([], 200.0) == {"wakes": 0, "deadline_misses": 0, "late_p50_us": None,
                                           "late_p99_us": None, "late_max_ms": None}


def test_the_runs_are_interleaved_and_summed_up_per_priority_and_company() -> None:
    calls: list[tuple[int, str]] = []

    def run(rate: float, duration: float, p: int, beside: str) -> dict:
        calls.append((p, beside))
        if (p, beside) == (10, "busy") and len(calls) > 4:
            raise RuntimeError("refused")
        misses = {"none": 0, "busy": 2}[beside] + len(calls) % 2
        return {"rate_hz": rate, "duration_s": duration, "rt_priority": p, "beside": beside, "wakes": 100,
                "deadline_misses": misses, "late_p50_us": 10.0, "late_p99_us": 20.0, "late_max_ms": 1.0 + misses}

    result = bench_wake(500.0, 1.0, [0, 10], 2, ["none", "busy"], run=run)
    assert calls == [(0, "none"), (0, "busy"), (10, "none"), (10, "busy"),
                     (0, "busy"), (10, "none"), (10, "busy"), (0, "none")]
    by = {(s["rt_priority"], s["beside"]): s for s in result["summary"]}
    assert by[0, "none"]["without_miss"] == 1 and by[0, "none"]["misses_range"] == [0, 1]
    assert by[10, "busy"]["runs"] == 2 and by[10, "busy"]["misses_range"] == [2, 2]  # one of its two failed
    assert by[10, "none"]["late_max_ms_range"] == [1.0, 2.0]
    text = format_bench_wake(result)
    assert "wakes at 500 Hz on SCHED_FIFO 10, beside busy: failed: RuntimeError: refused" in text
    assert "the OS's scheduling, beside none: 1 of 2 runs without a miss, misses median 0.5 [0-1]" in text


def test_a_wait_that_ends_early_is_waited_again_not_counted_early() -> None:
    sleeper = WokenEarly({})
    lates = wake_lateness(200.0, 0.05, sleeper.clock, sleeper.wait)
    assert list(lates) == pytest.approx([0.0] * 10, abs=1e-12) and sleeper.waits == 20


@pytest.mark.parametrize(("argv", "says"), [
    (["--rate", "x", "--duration", "1"], "argument --rate: invalid float value: 'x'"),
    (["--rate", "0", "--duration", "1"], "--rate must be in (0, 1000] Hz"),
    (["--rate", "1e-300", "--duration", "1"], "holds no period"),
    (["--rate", "nan", "--duration", "1"], "--rate must be in (0, 1000] Hz"),
    (["--rate", "500", "--duration", "inf"], "--duration must be a number of s in (0, 3600]"),
    (["--rate", "500"], "--rate and --duration are needed"),
    (["--rate", "500", "--duration", "1", "--rt-priority", "100"], "--rt-priority must be between 0 and 99"),
    (["--spin", "hard"], "argument --spin: invalid choice"),
])
def test_the_run_s_own_flags_are_refused_on_one_line(argv: list[str], says: str,
                                                    capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and err.startswith("bench_wake: error: ") and says in err
