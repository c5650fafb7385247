"""Each fault's outcome in a run's summary: detection latency, the largest error after it, the time back within
gamma (concord.faults.suite.fault_outcomes), on made-up events and a tip path whose errors are known."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bus_config.wire import codec
from concord.faults.suite import fault_outcomes

DT, GAMMA, TARGET = 0.01, 0.01, np.array([1.0, 2.0, 0.0])


def _event(kind: str, segment: int = 0, **detail: object) -> object:
    return codec.decode("event", codec.encode_event(kind, "plant", segment=segment, detail=detail))


def _tips(errors: np.ndarray) -> np.ndarray:
    """A tip path whose distance to TARGET is ``errors`` at every tick (along x)."""
    return TARGET + np.outer(errors, [1.0, 0.0, 0.0])


def test_a_kill_detected_12_ms_after_it_with_the_error_bump_it_caused() -> None:
    t = np.arange(1001) * DT
    errors = 2.0 * np.exp(-1.0 * t)  # |E0| e^{-Kt}, K = 1
    errors[300:] += 0.3 * np.exp(-2.0 * (t[300:] - 3.0))  # the fault at 3 s knocks the tip away, then it comes back
    fired = [{"spec": "kill:seg3@3s", "target": "seg3", "phase": "start", "sim_time": 3.0}]
    t0 = 1_000_000_000
    events = [(t0 - 5_000_000, _event("join", 3)), (t0, _event("fault", 3, spec="kill:seg3@3s")),
              (t0 + 12_000_000, _event("death", 3)), (t0 + 20_000_000, _event("death", 4))]
    (out,) = fault_outcomes(events, fired, _tips(errors), TARGET[None], GAMMA, DT)
    assert out["detection_ms"] == 12.0
    assert abs(out["max_error_after"] - errors[300:].max()) <= 4e-16 * errors.max()  # the tips' round-off
    last_outside = np.nonzero(errors[300:] >= GAMMA)[0][-1]
    assert out["reconverge_s"] == (last_outside + 1) * DT
    # the closed form: back within gamma when 2 e^{-t} + 0.3 e^{-2 (t - 3)} = gamma, solved numerically
    fine = np.linspace(3.0, 10.0, 700001)
    cross = fine[np.nonzero(2 * np.exp(-fine) + 0.3 * np.exp(-2 * (fine - 3)) >= GAMMA)[0][-1]]
    assert abs(3.0 + out["reconverge_s"] - cross) <= DT


def test_a_second_faults_events_do_not_count_as_the_first_ones() -> None:
    errors = np.full(601, 0.001)
    fired = [{"spec": "kill:seg2@1s", "target": "seg2", "phase": "start", "sim_time": 1.0},
             {"spec": "stop:seg4@2s+1sw", "target": "seg4", "phase": "start", "sim_time": 2.0}]
    t1, t2 = 10**9, 2 * 10**9
    events = [(t1, _event("fault", 2, spec="kill:seg2@1s")), (t1 + 7_000_000, _event("death", 2)),
              (t2, _event("fault", 4, spec="stop:seg4@2s+1sw")), (t2 + 500_000_000, _event("stale", 4)),
              (t2 + 1_000_000_000, _event("fault_end", 4, spec="stop:seg4@2s+1sw"))]
    first, second = fault_outcomes(events, fired, _tips(errors), TARGET[None], GAMMA, DT)
    assert first["detection_ms"] == 7.0 and second["detection_ms"] == 500.0
    assert first["reconverge_s"] == second["reconverge_s"] == 0.0  # never left the gamma ball


def test_a_recorder_fault_has_no_detection_and_a_tip_never_back_is_said() -> None:
    errors = np.linspace(0.5, 0.2, 301)  # still outside gamma at the end
    fired = [{"spec": "kill:recorder@1s", "target": "recorder", "phase": "start", "sim_time": 1.0}]
    events = [(10**9, _event("fault", 0, spec="kill:recorder@1s"))]
    (out,) = fault_outcomes(events, fired, _tips(errors), TARGET[None], GAMMA, DT)
    assert out["detection_ms"] is None and out["reconverge_s"] is None
    assert json.dumps(out)  # the summary's JSON takes it


def _plant_event(kind: str, segment: int = 0) -> object:
    return codec.decode("event", codec.encode_event(kind, "plant", segment=segment))


def test_a_restart_is_back_in_the_loop_when_the_plant_says_so_not_detected() -> None:
    """A restart is no fault to detect: its outcome is how long until its process is back in the loop, the
    plant's leader_back for the leader (its term in the end's command), the plant's join of the segment for an
    agent; a join the agent itself announces, or one of another segment, is not it."""
    errors = np.full(1201, 0.001)
    fired = [{"spec": "kill:leader@2s", "target": "leader", "action": "kill", "phase": "start", "sim_time": 2.0},
             {"spec": "restart:leader@5s", "target": "leader", "action": "restart", "phase": "start",
              "sim_time": 5.0},
             {"spec": "restart:seg3@8s", "target": "seg3", "action": "restart", "phase": "start", "sim_time": 8.0},
             {"spec": "restart:seg4@9s", "target": "seg4", "action": "restart", "phase": "start", "sim_time": 9.0}]
    s = 10**9
    events = [(2 * s, _event("fault", 0, spec="kill:leader@2s", target="leader")),
              (2 * s + 13_000_000, _event("leader_lost")),
              (5 * s, _event("fault", 0, spec="restart:leader@5s", target="leader")),
              (6 * s + 870_000_000, _plant_event("leader_back")),
              (8 * s, _event("fault", 3, spec="restart:seg3@8s")),
              (8 * s + 90_000_000, codec.decode("event", codec.encode_event("join", "seg3", segment=3))),
              (8 * s + 95_000_000, _plant_event("join", 2)), (8 * s + 150_000_000, _plant_event("join", 3)),
              (9 * s, _event("fault", 4, spec="restart:seg4@9s"))]
    kill, leader, seg3, seg4 = fault_outcomes(events, fired, _tips(errors), TARGET[None], GAMMA, DT)
    assert kill["detection_ms"] == 13.0 and "recovery_ms" not in kill
    assert leader["detection_ms"] is None and leader["recovery_ms"] == 1870.0
    assert seg3["recovery_ms"] == 150.0
    assert seg4["recovery_ms"] is None  # never back
    from concord.cli.main import _run_lines

    lines = _run_lines({"fault_outcomes": [kill, leader, seg4], "faults": fired})
    assert any("restart:leader@5s at sim 5.00 s: back in the loop after 1870 ms" in line for line in lines), lines
    assert any("restart:seg4@9s at sim 9.00 s: not back in the loop by the end" in line for line in lines), lines


# ----------------------------------------------------------------------------- found by a mutation campaign


def test_a_detection_up_to_the_slack_after_the_fault_end_counts() -> None:
    """The window is the fault's start to DETECTION_SLACK_NS after its end, both ends included: a stale
    logged at the end plus the slack is the detection, one logged a nanosecond later is not."""
    from concord.faults.suite import DETECTION_SLACK_NS, first_detection_ms

    t0, spec = 10**9, "stop:seg3@1s+1sw"
    end = t0 + 10**9
    events = [(t0, _event("fault", 3, spec=spec)), (end, _event("fault_end", 3, spec=spec))]
    assert first_detection_ms([*events, (end + DETECTION_SLACK_NS + 1, _event("stale", 3))]) is None
    at_edge = first_detection_ms([*events, (end + DETECTION_SLACK_NS, _event("stale", 3))])
    assert at_edge == (end + DETECTION_SLACK_NS - t0) / 1e6


def test_a_tip_on_the_gamma_sphere_at_the_end_is_not_back_within_gamma() -> None:
    """Within gamma is |E| < gamma (eq. 7-9, the leader's switching rule): a tip whose last error is gamma
    itself never came back; one whose last error is a float below gamma came back at the tick after the last
    one outside."""
    origin = np.zeros((1, 3))
    approach = np.linspace(0.5, 2 * GAMMA, 300)
    fired = [{"spec": "kill:seg2@0s", "target": "seg2", "phase": "start", "sim_time": 0.0}]
    events = [(0, _event("fault", 2, spec="kill:seg2@0s"))]
    for last, back in ((GAMMA, None), (float(np.nextafter(GAMMA, 0.0)), 300 * DT)):
        errors = np.r_[approach, last]
        (out,) = fault_outcomes(events, fired, np.outer(errors, [1.0, 0.0, 0.0]), origin, GAMMA, DT)
        assert out["reconverge_s"] == back, (last, out)


def test_a_restart_whose_fault_event_is_not_on_file_claims_no_recovery() -> None:
    """Without the restart's own ``fault`` event there is no time to count its recovery from: the outcome makes
    no claim of one (not "never back in the loop")."""
    fired = [{"spec": "restart:seg3@1s", "target": "seg3", "action": "restart", "phase": "start", "sim_time": 1.0}]
    (out,) = fault_outcomes([], fired, _tips(np.full(201, 0.001)), TARGET[None], GAMMA, DT)
    assert "recovery_ms" not in out and out["detection_ms"] is None


def test_delay_decays_ratio_of_a_geometric_decay_is_rho_to_the_quarter() -> None:
    """For |E_k| = rho^k (monotone) each quarter's largest error is its first: the ratio is rho^(n // 4)
    exactly as the docstring's closed form says, for n a multiple of 4 and not."""
    from concord.faults.suite import delay_decays

    for n, rho in ((1000, 0.999), (1003, 0.998), (8, 0.5)):
        ok, ratio = delay_decays(rho ** np.arange(n))
        assert ratio == pytest.approx(rho ** (n // 4), rel=1e-12) and ok


def test_delay_decays_needs_a_quarter_to_judge() -> None:
    """Fewer than four errors have no last quarter: not converged, no ratio (no exception)."""
    from concord.faults.suite import delay_decays

    for errors in ([], [1.0], [1.0, 0.5, 0.25]):
        ok, ratio = delay_decays(np.array(errors))
        assert ok is False and np.isnan(ratio)


def test_bisect_delay_needs_a_bracket_and_keeps_it_on_the_margin() -> None:
    """On a made-up loop that converges below 0.2 s: a bracket whose upper end converges too is no bracket
    (no runs beyond the two); one that holds it narrows to within precision of its lower end, around 0.2."""
    from concord.faults.suite import bisect_delay

    def run(delay: float, _tag: str) -> dict:
        return {"wall_delay_s": delay, "converged": delay < 0.2}

    runs, good, bad = bisect_delay(run, 0.05, 0.15, 0.05)
    assert (good, bad, len(runs)) == (None, None, 2)
    runs, good, bad = bisect_delay(run, 0.05, 0.30, 0.05)
    assert good is not None and bad is not None
    assert good < 0.2 <= bad and bad - good <= 0.05 * good


# ---------------------------------------------------------------- a row of the suite's table, from a real recording


def test_lost_ticks_counts_the_tip_samples_missing_from_the_recording(tmp_path: Path) -> None:
    """A run of T ticks has T + 1 tips (tick 0 is the start): recorded whole, none is lost; with three ticks'
    tips dropped from the file, three are; a tick's tip recorded twice is one tick, and a look-ahead stage's
    tip (stage > 0) is no tick's sample."""
    from recordings import rewrite

    from concord.config import make_config
    from concord.faults.suite import analyse
    from concord.sim.loopback import LoopbackRun

    cfg = make_config(None, {"segments": 3, "duration": 0.2, "mode": "lockstep", "integrator": "rk4"})
    path = tmp_path / "run.mcap"
    run = LoopbackRun(cfg, cfg.waypoints(), record=path)
    result = run.run()
    summary = run.summary(result, str(path))
    tips = np.array(result["tips"], dtype=float)
    assert summary["ticks"] == len(tips) - 1 == round(cfg.duration / cfg.dt)

    def row(mcap: Path) -> dict:
        return analyse(cfg, summary, mcap, tips, cfg.waypoints())

    assert row(path)["lost_ticks"] == 0

    def tick(topic: str, data: bytes) -> tuple[int, int] | None:
        if not topic.endswith("/tip"):
            return None
        msg = codec.decode("tip", data)
        return msg.tick, msg.stage

    gone = {3, 7, 11}
    dropped = tmp_path / "dropped.mcap"
    n = rewrite(path, dropped, lambda topic, data: None if (tick(topic, data) or (-1, -1))[0] in gone else data)
    assert n >= len(gone)
    assert row(dropped)["lost_ticks"] == len(gone)

    stages = tmp_path / "stages.mcap"  # only the look-ahead stages' tips kept: every tick's sample is lost
    assert rewrite(path, stages, lambda topic, data: None if (tick(topic, data) or (-1, 1))[1] == 0 else data) \
        == summary["ticks"] + 1  # every tick's stage-0 tip dropped, one each
    assert row(stages)["lost_ticks"] == summary["ticks"] + 1


def test_delay_decays_at_its_boundaries() -> None:
    """Each inequality of the rule at equality: a ratio of exactly DECAY is no decay; a late error equal to the
    start's has not decayed; a last error of exactly ROUNDOFF times the start's is round-off, converged."""
    from concord.faults.suite import DECAY, ROUNDOFF, delay_decays

    def quarters(first: float, third: float, fourth: float, last: float | None = None) -> np.ndarray:
        e = np.concatenate([[first], np.full(3, first / 2), np.full(4, 0.0), np.full(4, third), np.full(4, fourth)])
        if last is not None:
            e[-1] = last
        return e

    assert delay_decays(quarters(2.0, 1.0, DECAY)) == (False, DECAY)
    assert delay_decays(quarters(2.0, 1.0, np.nextafter(DECAY, 0.0)))[0] is True
    ok, ratio = delay_decays(quarters(1.0, 2.0, 1.0))  # ratio 0.5, but the late error is the start's
    assert (ok, ratio) == (False, 0.5)
    assert delay_decays(quarters(1.0, 2.0, np.nextafter(1.0, 0.0)))[0] is True
    flat = quarters(1.0, 1e-12, 1e-12, last=ROUNDOFF * 1.0)  # ratio 1: no decay, but at round-off
    assert delay_decays(flat) == (True, 1.0)
    assert delay_decays(quarters(1.0, 1e-12, 1e-12, last=np.nextafter(ROUNDOFF, 1.0)))[0] is False
    ok, ratio = delay_decays(quarters(1.0, 0.0, 0.0, last=0.0))  # a third quarter of zeros: the ratio is 0
    assert (ok, ratio) == (True, 0.0)


def test_a_fault_before_the_first_arrival_is_told_from_one_that_knocked_the_tip_out() -> None:
    """A fault while the tip is still on its way (never within gamma before it), whose |E| only falls after: its
    line says the arrival is the first and the error no larger than at the fault; a fault after the arrival that
    pushes the tip out says how far and when it was back."""
    from concord.cli import main as cli

    t = np.arange(1201) * DT
    errors = 2.0 * np.exp(-t)  # within gamma from 5.3 s on
    fired = [{"spec": "stop:seg2@1s+1sw", "target": "seg2", "phase": "start", "sim_time": 1.0}]
    (early,) = fault_outcomes([], fired, _tips(errors), TARGET[None], GAMMA, DT)
    assert early["arrived_before"] is False and early["error_grew"] is False
    bumped = errors.copy()
    bumped[600:] += 0.5 * np.exp(-2.0 * (t[600:] - 6.0)) * (t[600:] - 6.0)  # a bump that rises, then falls
    late_fault = [{"spec": "kill:seg3@6s", "target": "seg3", "phase": "start", "sim_time": 6.0}]
    (late,) = fault_outcomes([], late_fault, _tips(bumped), TARGET[None], GAMMA, DT)
    assert late["arrived_before"] is True and late["error_grew"] is True
    lines = cli._run_lines({"fault_outcomes": [early, late]})
    said = [line for line in lines if line.startswith("fault ")]
    assert f"|E| {early['max_error_after']:.3g} cm at it and no larger after, within gamma " \
           f"{early['reconverge_s']:.2f} s after it, for the first time (it had not arrived before it)" in said[0]
    assert f"largest |E| after it {late['max_error_after']:.3g} cm, back within gamma {late['reconverge_s']:.2f} s " \
           "after it" in said[1]
