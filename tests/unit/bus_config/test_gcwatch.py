"""The cycle collector's pauses as a process's adapter notes them (bus_config/node/gcwatch.py)."""

from __future__ import annotations

import gc

import pytest

from bus_config.node.gcwatch import MIN_KEPT_PAUSE_S, GcWatch, overlapping


def test_an_interval_counts_when_it_shares_time_with_a_pause() -> None:
    pauses = [(1.0, 2.0), (5.0, 5.5), (9.0, 12.0)]
    assert overlapping([(1.5, 1.6)], pauses) == 1  # inside a pause
    assert overlapping([(4.0, 6.0)], pauses) == 1  # a pause inside it
    assert overlapping([(0.5, 1.2), (11.0, 13.0)], pauses) == 2  # overlapping either end
    assert overlapping([(2.0, 3.0), (3.0, 5.0), (6.0, 9.0)], pauses) == 0  # touching ends, or between
    assert overlapping([(0.0, 0.5), (20.0, 21.0)], pauses) == 0
    assert overlapping([(1.8, 9.5)], pauses) == 1  # one interval over three pauses counts once
    assert overlapping([(1.0, 2.0)], []) == 0


def test_the_watch_counts_each_generation_on_its_clock() -> None:
    now = [10.0]
    watch = GcWatch(clock=lambda: now[0], keep=2)
    for gen, took in ((0, 0.001), (2, 0.004), (1, 0.002)):
        watch._on_gc("start", {"generation": gen})
        now[0] += took
        watch._on_gc("stop", {"generation": gen, "collected": 0})
        now[0] += 1.0
    figures = watch.figures()
    assert figures["gc_collections"] == [1, 1, 1]
    assert figures["gc_longest_ms"] == pytest.approx(4.0) and figures["gc_total_ms"] == pytest.approx(7.0)
    assert watch.pauses == [(10.0, pytest.approx(10.001)), (pytest.approx(11.001), pytest.approx(11.005))]  # keep=2
    assert watch.in_pause((11.002, 11.003)) and not watch.in_pause((11.005, 11.5))
    assert watch.overlapping([(11.002, 11.003), (12.0, 12.5)]) == 1
    watch._on_gc("stop", {"generation": 0})  # a stop without its start (installed mid-collection): not counted
    assert watch.figures()["gc_collections"] == [1, 1, 1]


def test_a_pause_too_short_to_make_a_miss_is_counted_but_not_kept() -> None:
    now = [0.0]
    watch = GcWatch(clock=lambda: now[0])
    for took in (MIN_KEPT_PAUSE_S / 2, 2 * MIN_KEPT_PAUSE_S):
        watch._on_gc("start", {"generation": 0})
        now[0] += took
        watch._on_gc("stop", {"generation": 0})
        now[0] += 1.0
    assert watch.counts[0] == 2 and len(watch.pauses) == 1 and watch.pauses[0][0] == pytest.approx(1.00005)


def test_an_installed_watch_sees_a_real_collection_and_a_removed_one_does_not() -> None:
    watch = GcWatch().install()
    try:
        assert watch.install() is watch and gc.callbacks.count(watch._on_gc) == 1  # installed once
        gc.collect()
        assert watch.figures()["gc_collections"][2] >= 1 and watch.longest > 0.0
        begin, end = watch.pauses[-1]
        assert end >= begin
    finally:
        watch.remove()
    seen = list(watch.counts)
    gc.collect()
    assert watch.counts == seen and watch._on_gc not in gc.callbacks
