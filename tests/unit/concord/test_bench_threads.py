"""``concord bench realtime --threads``: each role's CPU by kind of thread, read from a /proc tree (a fake one
here; a real run's in tests/system/test_bench.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from concord.bench.threads import (
    ThreadSampler,
    kind_of,
    role_of,
    sampling_window,
    snapshot,
    thread_shares,
    thread_wakes,
)


def _process(proc: Path, pid: int, ppid: int, cmdline: str, threads: dict[int, tuple[str, int]],
             state: str = "S") -> None:
    d = proc / str(pid)
    (d / "task").mkdir(parents=True)
    (d / "stat").write_text(f"{pid} (python) {state} {ppid} {pid} 0 0\n")
    (d / "cmdline").write_bytes(cmdline.replace(" ", "\0").encode() + b"\0")
    for tid, (comm, ns) in threads.items():
        t = d / "task" / str(tid)
        t.mkdir()
        (t / "comm").write_text(comm + "\n")
        (t / "schedstat").write_text(f"{ns} 5000 12\n")
        (t / "status").write_text(f"Name:\t{comm}\nvoluntary_ctxt_switches:\t{ns * 3}\n"
                                  "nonvoluntary_ctxt_switches:\t4\n")


def test_roles_and_kinds() -> None:
    assert role_of("/venv/bin/python -m plant --segments 5") == "plant"
    assert role_of("python -m segment_agent --index 3") == "agent"
    assert role_of("python -m tip_leader --gain 1") == "leader"
    assert role_of("python -m concord.bench.bare --endpoint e --segments 5 --role agent --index 2") == "agent"
    assert role_of("python -m recorder --out x.mcap") == "other"
    assert kind_of(10, 10, "python") == "main"
    assert kind_of(10, 11, "python") == "python"
    assert kind_of(10, 12, "app-0") == "zenoh"


def test_a_snapshot_holds_every_thread_of_the_callers_children_only(tmp_path: Path) -> None:
    _process(tmp_path, 100, 1, "python -m plant --segments 2", {100: ("python", 5), 101: ("app-0", 7)})
    _process(tmp_path, 200, 1, "python -m segment_agent --index 1", {200: ("python", 11)})
    _process(tmp_path, 300, 42, "python -m segment_agent --index 2", {300: ("python", 13), 301: ("python", 17)})
    _process(tmp_path, 400, 1, "", {400: ("python", 19)}, state="Z")  # a child that ended, not yet reaped
    (tmp_path / "self").mkdir()  # not a process
    snap = snapshot(1, proc=str(tmp_path))
    assert snap == {(100, 100): ("plant", "main", 5, 15), (100, 101): ("plant", "zenoh", 7, 21),
                    (200, 200): ("agent", "main", 11, 33)}


def test_shares_are_each_roles_cores_by_kind_over_the_window() -> None:
    before = {(1, 1): ("plant", "main", 0, 10), (1, 2): ("plant", "zenoh", 1_000_000_000, 0),
              (2, 2): ("agent", "main", 0, 0), (2, 3): ("agent", "python", 0, 5), (3, 3): ("agent", "main", 0, 0)}
    after = {(1, 1): ("plant", "main", 500_000_000, 30), (1, 2): ("plant", "zenoh", 2_000_000_000, 800),
             (2, 2): ("agent", "main", 100_000_000, 6), (2, 3): ("agent", "python", 900_000_000, 405),
             (3, 3): ("agent", "main", 1_000_000_000, 4), (4, 4): ("leader", "main", 9_000_000_000, 99)}
    shares = thread_shares(before, after, 2.0)
    assert shares["plant"] == pytest.approx({"main": 0.25, "python": 0.0, "zenoh": 0.5, "all": 0.75})
    assert shares["agent"] == pytest.approx({"main": 0.55, "python": 0.45, "zenoh": 0.0, "all": 1.0})
    assert "leader" not in shares  # a process that started within the window is not counted
    assert thread_shares(before, after, 0.0) == {}
    wakes = thread_wakes(before, after, 2.0)  # the sleeps that ended in the window, a second
    assert wakes["plant"] == pytest.approx({"main": 10.0, "python": 0.0, "zenoh": 400.0, "all": 410.0})
    assert wakes["agent"] == pytest.approx({"main": 5.0, "python": 200.0, "zenoh": 0.0, "all": 205.0})
    assert "leader" not in wakes and thread_wakes(before, after, 0.0) == {}


def test_the_sampler_takes_its_two_snapshots_a_window_apart() -> None:
    waits: list[float] = []
    snaps = iter([{(1, 1): ("plant", "main", 0, 7)}, {(1, 1): ("plant", "main", 3_000_000_000, 607)}])
    sampler = ThreadSampler(4.0, 6.0, take=lambda: next(snaps), wait=lambda s: waits.append(s) or False).start()
    assert sampler.result()["plant"]["all"] == pytest.approx(0.5)
    assert sampler.wakes()["plant"]["main"] == pytest.approx(100.0)
    assert waits == [4.0, 6.0]


def test_a_run_that_ends_before_the_window_has_no_sample() -> None:
    """``result`` stops the wait for the window: no snapshot is taken (the sampler's thread counts it, since a
    failure raised on that thread would not fail the test)."""
    taken: list[int] = []
    sampler = ThreadSampler(3600.0, 10.0, take=lambda: taken.append(1) or {}).start()
    assert sampler.result() == {}
    assert taken == []


def test_the_window_is_the_middle_half_of_the_runs_ticks() -> None:
    assert sampling_window(60.0, start_s=1.5) == pytest.approx((16.5, 30.0))
    start, window = sampling_window(4.0, start_s=1.0)
    assert (start, window) == pytest.approx((2.0, 2.0))  # ticks from 1 s to 5 s: their middle half
