"""Fault injection with real processes: the shipped suite (read back from each run's MCAP), faults fired by
``concord up``, the delay margin of real processes against the loop's characteristic equation.

The protocol's fault logic runs on the virtual clock in the unit lane (tests/unit); here every bound on time
holds on a loaded machine, and the robot's motion is checked against the law itself: in lockstep every tick's
global input sums to ``sum_i R_i u_i = -K E`` (eq. 5-6, the consensus terms cancelling in pairs), read from the
recorded states, except in the round a fault cut into and while the leader is gone (the robot then holds still).
"""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from consensus import path_eigenvalues, path_laplacian
from proc_helpers import Up, kill_all, last_json, pid_alive, read_pids, run_cli, run_dirs_of

from bus_config import defaults as D
from bus_config.wire import codec
from concord.analysis.runlog import RunLog, read_run
from concord.config import ConfigError, make_config
from concord.faults.inject import parse_fault
from concord.faults.margin import Lags, model_margin, root_radius, rotation_coupling
from plant.kinematics import null_turn
from recorder.mcap_read import read_messages

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
GAIN = 0.764
EPS = float(np.finfo(float).eps)


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """``concord faults scenarios/faults --json``, once, rows by scenario name."""
    root = tmp_path_factory.mktemp("faults")
    argv = ["faults", str(ROOT / "scenarios" / "faults"), "--run-root", str(root), "--json"]
    try:
        r = subprocess.run([sys.executable, "-m", "concord", *argv], capture_output=True, text=True, timeout=1800,
                           cwd=ROOT)
    except BaseException:  # killed at its timeout: so is every process its runs started, by PID
        for run_dir in run_dirs_of(argv):
            kill_all(read_pids(run_dir))
        raise
    assert r.returncode in (0, 1), r.stderr[-2000:]
    result = last_json(r.stdout)
    assert result["run_root"] == str(root)  # and the table says where the runs are
    assert f"runs (logs and MCAP of each) in {root}" in r.stdout.splitlines()[-2]
    return {row["scenario"]: row for row in result["runs"]}


def _events(row: dict) -> list:
    out = []
    for _c, log_time, _p, _s, data in read_messages(Path(row["run_dir"]) / "run.mcap", ["event"]):
        out.append((log_time, codec.decode("event", data)))
    return out


def _run(row: dict) -> RunLog:
    return read_run(Path(row["run_dir"]) / "run.mcap")


def global_frames(run: RunLog) -> np.ndarray:
    """Every tick's frames ``R_i = R_prev rel_i`` from the recorded senses, ``prev`` the predecessor each sense
    names (across a bridged gap, the live one: plant.topology.sensed_rotations), else i - 1."""
    prev = np.tile(np.arange(run.segments), (len(run.ticks), 1))  # 0-based index of the predecessor + 1
    named: dict[int, int] = {}
    by_tick: dict[int, dict[int, int]] = {}
    for _c, _l, _p, _s, data in read_messages(run.path, ["sense"]):
        msg = codec.decode("sense", data)
        if msg.stage == 0 and msg.tick < len(run.ticks):
            by_tick.setdefault(msg.tick, {})[msg.index] = msg.prev_index
    for k in range(len(run.ticks)):
        named.update(by_tick.get(k, {}))
        for i, p in named.items():
            if p:
                prev[k, i - 1] = p
    R = np.empty_like(run.rel)
    for i in range(run.segments):
        for k in range(len(run.ticks)):
            p = prev[k, i]
            R[k, i] = run.rel[k, i] if p == 0 else R[k, p - 1] @ run.rel[k, i]
    return R


def null_turns(run: RunLog) -> np.ndarray:
    """``(T, N, 3)``: each tick's null-space turns (shape continuity) as the commands of its first stage carry
    them, zero where a command carries none."""
    turns = np.zeros((len(run.ticks), run.segments, 3))
    for _c, _l, _p, _s, data in read_messages(run.path, ["cmd"]):
        msg = codec.decode("cmd", data)
        if msg.stage == 0 and msg.tick < len(run.ticks) and len(msg.null_omega) == 3:
            turns[msg.tick, msg.index - 1] = list(msg.null_omega)
    return turns


def law_residual(run: RunLog) -> tuple[np.ndarray, np.ndarray]:
    """Per tick k, ``|sum_i R_i u_i + K E_k|`` with ``u_i = v_i + omega_i x p_i`` (``G G^+ u = u``, eq. 4) and the
    rates read back from the recorded states (``p += dt v``, ``R <- R exp(dt omega)``), once the plant's null-space
    turn of each step (which leaves every global chord as it is) is undone; and its round-off bound: a
    difference of two ticks' chords over dt and a few products per segment, summed over N."""
    R = global_frames(run)
    p_next, R_next = run.p[1:].copy(), R[1:].copy()
    turns = null_turns(run)[: len(R) - 1]
    if turns.any():
        p_next, R_next = null_turn(p_next, R_next, -turns, run.dt)  # exp(-x) undoes exp(x) to a few ulps
    step = np.einsum("knji,knjl->knil", R[:-1], R_next)  # R_k^T R_{k+1} = exp(dt omega)
    angle = np.arccos(np.clip((np.trace(step, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0))
    axis = np.stack([step[..., 2, 1] - step[..., 1, 2], step[..., 0, 2] - step[..., 2, 0],
                     step[..., 1, 0] - step[..., 0, 1]], axis=-1)
    scale = np.where(angle > 1e-8, angle / (2 * np.sin(np.maximum(angle, 1e-300))), 0.5)
    omega = axis * scale[..., None] / run.dt
    v = (p_next - run.p[:-1]) / run.dt
    u_global = np.einsum("knij,knj->kni", R[:-1], v + np.cross(omega, run.p[:-1]))
    error = run.tips[:-1] - run.waypoints[-1]
    residual = np.linalg.norm(u_global.sum(axis=1) + run.gain * error, axis=1)
    bound = 16 * run.segments * EPS * float(np.abs(run.p).max()) / run.dt
    return residual, np.full_like(residual, bound)


def global_chords(run: RunLog) -> np.ndarray:
    """``(T, N, 3)``: every tick's global chords ``Gp_i = R_i p_i``, from the recorded senses."""
    return np.einsum("knij,knj->kni", global_frames(run), run.p)


def chain_matrix(n: int, gain: float = 0.0) -> np.ndarray:
    """``A`` of a chain of ``n`` segments' closed loop, ``dY/dt = -A Y`` (tests/support/consensus.py): the chain's
    Laplacian, plus the leader's term on its last segment, ``K e_n 1^T``, if it has the leader."""
    return path_laplacian(n) + gain * np.outer(np.eye(n)[-1], np.ones(n))


def slowest_mode(chords: np.ndarray, gain: float = 0.0, carried: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """A chain's slowest mode that fades: its rate ``mu`` (the least positive eigenvalue of ``A``) and, per tick,
    how much of the chords ``(T, n, 3)`` is in it: ``|w^T Y|``, ``w`` its left eigenvector, ``Y = X - p' / n``
    with ``p'`` what of the target the chain carries (``carried``, per tick; a chain without the leader has none,
    and ``w^T 1 = 0``).  Under the law alone ``w^T Y`` falls by ``1 - dt mu`` a step, whatever the other modes do."""
    n = chords.shape[1]
    rates, left = np.linalg.eig(chain_matrix(n, gain).T)
    assert np.abs(rates.imag).max() == 0.0
    k = min((j for j in range(n) if rates[j].real > 1e-9), key=lambda j: rates[j].real)
    w = left[:, k].real
    y = np.einsum("i,kic->kc", w, chords)
    if carried is not None:
        y = y - w.sum() * carried / n
    return float(rates[k].real), np.linalg.norm(y, axis=1)


def mode_rate(amplitude: np.ndarray, k0: int, window_s: tuple[float, float], dt: float) -> float:
    """The rate, 1/s, at which a mode's ``amplitude`` falls from ``window_s[0]`` to ``window_s[1]`` s after tick
    ``k0``."""
    k1, k2 = (k0 + round(t / dt) for t in window_s)
    assert k2 < len(amplitude) and amplitude[k2] > 1e-9 * amplitude[k1], (k2, len(amplitude))  # a decay, not round-off
    return math.log(amplitude[k1] / amplitude[k2]) / ((k2 - k1) * dt)


def euler_rate(mu: float, dt: float) -> float:
    """The rate, 1/s, of a mode of rate ``mu`` stepped by Euler: ``(1 - dt mu)^k = e^{-rate k dt}``."""
    return -math.log1p(-dt * mu) / dt


def lambda2(n: int) -> float:
    """The slowest consensus mode of a chain of ``n`` segments, each talking to its neighbours: the path graph's
    algebraic connectivity ``2 - 2 cos(pi / n)`` (eq. 33)."""
    return float(path_eigenvalues(n)[1])


# The plant steps each frame by R exp(dt omega), which leaves a chord's step linear in the law only to first order
# in dt: the modes couple at second order, and a mode's measured rate agrees with Euler's to within 6.4e-5
# (docs/results.md; thousands of times closer than the chains a wrong repair would make: seven segments in a path,
# the dead one still counted, 0.198 against six's 0.268; three without the leader 1 against K = 0.764).
RATE_TOLERANCE = 2e-4


def ticks_off_the_law(run: RunLog) -> list[int]:
    residual, bound = law_residual(run)
    return [int(k) for k in np.nonzero(residual > bound)[0]]


def test_kill_a_middle_agent(suite) -> None:
    row = suite["kill_middle"]
    assert row["converged"] and row["detection_ms"] is not None
    run = _run(row)
    events = [e for _t, e in _events(row)]
    death = next(e for e in events if e.kind == "death" and e.segment == 4)
    fault = next(e for e in events if e.kind == "fault")
    # Detected by the closed link, not by a timeout, counted in ticks (lockstep: the plant waits for seg4 in the
    # round the kill cut into, and no tick passes while it does).  Its token went at once: no round waited out
    # the command timeout for it (a lease, 10 s, would have come after one, and hundreds of ticks later), and the
    # death falls in the round after seg4's last command (or the next, if that command reached the plant and not
    # the recorder), at or after the tick the launcher had seen when it fired the kill.
    assert json.loads(death.detail) == {"detected_by": "liveliness"}, death.detail
    assert not [e.tick for e in events if (e.kind, e.segment) == ("stale", 4)], "seg4 was waited out first"
    last_cmd = max(m.tick for m in (codec.decode("cmd", d) for _c, _l, _p, _s, d in read_messages(run.path, ["cmd"]))
                   if m.index == 4)
    assert fault.tick <= death.tick <= last_cmd + 2, (fault.tick, death.tick, last_cmd)
    # the law at every tick but the round of the kill (a neighbour may have summed over the state of that round)
    assert set(ticks_off_the_law(run)) <= {death.tick}
    # The dead segment stays frozen: its sensor reports the same global chord from the death on,
    # and the plant ends with that chord.
    gp4 = np.einsum("kij,kj->ki", run.R[death.tick + 1 :, 3], run.p[death.tick + 1 :, 3])
    assert len(gp4) > 100
    assert np.abs(gp4 - gp4[0]).max() < 1e-12
    summary = json.loads((Path(row["run_dir"]) / "plant_result.json").read_text())
    gp_final = np.array(summary["R"])[3] @ np.array(summary["p"])[3]
    assert np.abs(gp_final - gp4[0]).max() < 1e-12


def test_bridge_repairs_the_chain(suite) -> None:
    split, bridged = suite["kill_middle"], suite["kill_middle_bridge"]
    assert split["converged"] and bridged["converged"]
    death = next(e for _t, e in _events(bridged) if e.kind == "death" and e.segment == 4)
    assert set(ticks_off_the_law(_run(bridged))) <= {death.tick}  # summing across the gap keeps the law
    # Bridged: one chain of the six live segments (3 and 5 across the gap), carrying the target less the dead chord:
    # its slowest mode fades at a chain of six's rate, eq. 33 (the leader's K = 0.764 is faster).
    run = _run(bridged)
    chords, k0, dt = global_chords(run), death.tick + 1, run.dt
    mu, amplitude = slowest_mode(chords[:, [0, 1, 2, 4, 5, 6]], run.gain, run.waypoints[-1] - chords[:, 3])
    assert mu == pytest.approx(lambda2(6), rel=1e-12)
    assert mode_rate(amplitude, k0, (1.0, 30.0), dt) == pytest.approx(euler_rate(mu, dt), rel=RATE_TOLERANCE)
    # Split: two chains, 1-3 and 5-7. The first, without the leader, at a chain of three's rate (eq. 33: 1/s); the
    # second, with the leader's term, at K, the slowest of its modes (K and the chain's 1 and 3): its tip error.
    run = _run(split)
    chords, dt = global_chords(run), run.dt
    k0 = next(e for _t, e in _events(split) if e.kind == "death" and e.segment == 4).tick + 1
    mu, amplitude = slowest_mode(chords[:, :3])
    assert mu == pytest.approx(lambda2(3), rel=1e-12)
    assert mode_rate(amplitude, k0, (1.0, 10.0), dt) == pytest.approx(euler_rate(mu, dt), rel=RATE_TOLERANCE)
    mu, amplitude = slowest_mode(chords[:, 4:], run.gain, run.waypoints[-1] - chords[:, 3] - chords[:, :3].sum(axis=1))
    assert mu == pytest.approx(run.gain, rel=1e-12)
    assert mode_rate(amplitude, k0, (1.0, 10.0), dt) == pytest.approx(euler_rate(mu, dt), rel=RATE_TOLERANCE)
    # ... and where each ends is known from the death on: the consensus terms of 1-3 cancel in pairs, so their sum
    # stays (to the frames' second-order steps: a few 1e-5 of the gap), and 5-7 take the rest of the target, the
    # dead chord 4 frozen (eq. 21): the two chains end apart by the gap this predicts
    first = chords[k0, :3].mean(axis=0)
    second = (run.waypoints[-1] - chords[k0, 3] - 3 * first) / 3
    gap = float(np.abs(first - second).max())
    assert gap > 10 * D.GAMMA  # the chains end far apart, not within the run's tolerance of each other
    assert np.abs(chords[-1, :3] - first).max() < 1e-4 * gap and np.abs(chords[-1, 4:] - second).max() < 1e-4 * gap


def test_a_bridged_runs_recorded_frames_are_the_plants(suite) -> None:
    """The frames read back from a bridged run's MCAP are the plant's own (its result's final R), as they are
    for an unbridged one; global_frames above reads them right."""
    for name in ("kill_middle", "kill_middle_bridge"):
        row = suite[name]
        true_R = np.array(json.loads((Path(row["run_dir"]) / "plant_result.json").read_text())["R"])
        run = _run(row)
        assert np.abs(global_frames(run)[-1] - true_R).max() < 1e-12, name
        assert np.abs(run.R[-1] - true_R).max() < 1e-12, name


def test_freeze_and_resume(suite) -> None:
    """The flaky check here was that |E| shrinks at every tick after the rejoin: it rose by 1.6e-6 once.
    That is no protocol fault: Lie-Euler adds ``dt^2 (omega x v + ...)`` to each step, and the rejoining
    segment's large consensus rates make it larger than ``K dt |E|`` for a few ticks.  What the protocol
    owes is the law, every tick from the rejoin on, with the rejoined segment moving again."""
    row = suite["freeze"]
    events = _events(row)
    kinds = [(e.kind, e.segment) for _t, e in events]
    assert ("stale", 3) in kinds, "the freeze was not detected"
    assert ("rejoin", 3) in kinds, "the agent did not rejoin"
    assert kinds.index(("stale", 3)) < kinds.index(("rejoin", 3))
    # Once back, the agent stays: one stale and one rejoin (its neighbours' states, which jumped
    # ahead while it was stopped, are taken at once, not refused as forged for seconds).
    assert kinds.count(("stale", 3)) == 1 and kinds.count(("rejoin", 3)) == 1, kinds
    # "+2sw": the SIGSTOP lasts at least 2 s of wall time (the launcher's fault events carry the wall clock);
    # how much longer a loaded machine takes to send SIGCONT is no concern of the protocol, so no bound above.
    start = next(json.loads(e.detail) for _t, e in events if e.kind == "fault")
    end = next(json.loads(e.detail) for _t, e in events if e.kind == "fault_end")
    assert end["wall"] - start["wall"] >= 2.0, (start, end)
    # In ticks (the launcher's fault events carry the newest tick it had seen, at or before the plant's): detected
    # by a command timeout at or after the tick the freeze began (the plant waits in that round: no tick passes),
    # before the thaw, and back after it.
    fault = next(e.tick for _t, e in events if e.kind == "fault")
    stale_event = next(e for _t, e in events if (e.kind, e.segment) == ("stale", 3))
    stale = stale_event.tick
    rejoin = next(e.tick for _t, e in events if (e.kind, e.segment) == ("rejoin", 3))
    thawed = next(e.tick for _t, e in events if e.kind == "fault_end")
    assert json.loads(stale_event.detail)["detected_by"] == "cmd timeout", stale_event.detail
    assert fault <= stale <= thawed <= rejoin, (fault, stale, thawed, rejoin)
    # stale_rounds counts every tick seg3 (and a neighbour caught waiting for it) was held still: each segment
    # from the tick of its stale event to that of its rejoin, both held (lockstep closes the round that timed out,
    # and the one the rejoining command arrives in, with the segment still held)
    held: set[int] = set()
    for i in range(1, 6):
        went = [e.tick for _t, e in events if (e.kind, e.segment) == ("stale", i)]
        back = [e.tick for _t, e in events if (e.kind, e.segment) == ("rejoin", i)]
        assert len(back) == len(went), (i, went, back)  # every segment held was back by the end
        for a, b in zip(went, back, strict=True):
            held |= set(range(a, b + 1))
    assert row["stale_rounds"] == len(held), (row["stale_rounds"], sorted(held))
    run = _run(row)
    assert set(ticks_off_the_law(run)) <= {stale}  # the round the freeze cut into; never after the rejoin
    moved = np.abs(run.p[rejoin + 2 :, 2] - run.p[rejoin + 1, 2]).max()
    assert np.all(run.p[stale + 1 : rejoin, 2] == run.p[stale + 1, 2]) and moved > 0  # held, then moving again
    assert row["converged"]


def test_every_lockstep_run_of_the_suite_resimulates_bit_exact(suite) -> None:
    """resim on faulted runs: kills, a freeze, a leader that died and came back (its end agent acts
    without a term while the leader's token is gone, though the new leader's term may be on file)."""
    from concord.analysis.resim import resim_check

    for name, row in suite.items():
        if row.get("mode") == "realtime" or "run_dir" not in row:
            continue
        report = resim_check(Path(row["run_dir"]) / "run.mcap")
        assert report["commands_checked"] > 1000, (name, report["commands_checked"])
        assert report["mismatches"] == 0, (name, [a["first_mismatches"] for a in report["agents"]])


def test_kill_and_restart_rejoins_to_consensus(suite) -> None:
    row = suite["kill_restart"]
    kinds = [(e.kind, e.segment) for _t, e in _events(row)]
    assert ("death", 3) in kinds
    joins = [i for i, k in enumerate(kinds) if k == ("join", 3)]
    assert joins and joins[-1] > kinds.index(("death", 3)), "no join after the death"
    # the summary still names the killed process the restart replaced, and how it ended
    assert [(p["name"], p["exit_code"]) for p in row["replaced_processes"]] == [("seg3", 128 + 9)], row
    assert row["converged"]
    run = _run(row)
    death = next(e.tick for _t, e in _events(row) if (e.kind, e.segment) == ("death", 3))
    assert set(ticks_off_the_law(run)) <= {death}  # the kill's round; the new agent takes part from the next one
    # from the rejoin on, the five are one chain again, whose slowest mode fades at a chain of five's rate (eq. 33;
    # K is faster)
    joined = max(e.tick for _t, e in _events(row) if (e.kind, e.segment) == ("join", 3))
    mu, amplitude = slowest_mode(global_chords(run), run.gain, np.broadcast_to(run.waypoints[-1], (len(run.p), 3)))
    assert mu == pytest.approx(lambda2(5), rel=1e-12)
    assert mode_rate(amplitude, joined + 1, (1.0, 20.0), run.dt) == pytest.approx(euler_rate(mu, run.dt),
                                                                                  rel=RATE_TOLERANCE)


def test_kill_the_end_segment_fails_over(suite) -> None:
    row = suite["kill_end"]
    assert row["converged"]
    run_dir = Path(row["run_dir"])
    death = next(e for _t, e in _events(row) if e.kind == "death" and e.segment == 5)
    after = [codec.decode("term", d).index for _c, _l, _p, _s, d in read_messages(run_dir / "run.mcap", ["term"])
             if codec.decode("term", d).tick > death.tick + 1]
    assert after and set(after) == {4}, set(after)
    assert set(ticks_off_the_law(_run(row))) <= {death.tick}  # segment 4 takes the term at once


def test_leader_dies_the_tip_holds_then_converges(suite) -> None:
    """While the leader is gone the plant holds every segment still: the tip does not move by one bit."""
    row = suite["leader_restart"]
    events = [e for _t, e in _events(row)]
    lost = next(e for e in events if e.kind == "leader_lost")
    back = next(e for e in events if e.kind == "leader_back")
    run = _run(row)
    held = run.tips[lost.tick : back.tick + 1]
    assert len(held) > 10
    assert np.array_equal(held, np.broadcast_to(held[0], held.shape))  # exactly still
    assert not np.array_equal(run.tips[back.tick + 1], held[0])  # and it moves again
    # Off the law exactly at the ticks whose live end's command lacked the leader's term, from the end agent's own
    # sight of the leader's token going (which may come ticks before the plant's, on a loaded machine) to the new
    # leader's first term, and at the plant's leader_lost tick, which it holds whatever the command held (it may
    # have seen the token go first); none before the kill.
    off = set(ticks_off_the_law(run))
    without = {m.tick for m in (codec.decode("cmd", d) for _c, _l, _p, _s, d in read_messages(run.path, ["cmd"]))
               if m.index == run.segments and m.stage == 0 and not m.with_term}
    fault = next(e for e in events if e.kind == "fault")
    assert without <= off <= without | {lost.tick}, (sorted(off ^ without)[:10], lost.tick, back.tick)
    assert set(range(lost.tick + 1, back.tick)) <= without and fault.tick <= min(off) and max(without) < back.tick
    assert row["converged"]


def test_delay_in_realtime_is_inside_the_loops_margin_and_converges(suite) -> None:
    """50 ms on one agent's messages at 100 Hz: inside the margin the characteristic equation gives for every
    agent delayed alike (so inside it for one), and the run converges, as the roots say it must."""
    row = suite["delay_realtime"]
    spec = parse_fault("delay:seg3=50ms@3s+10s", 5)
    margin = model_margin(5, 100.0, 1.0, GAIN, np.array([-1.5, 3.5, 0.0]))
    assert spec.amount is not None and spec.amount < margin["wall_s"]
    assert row["mode"] == "realtime" and row["converged"] and row["final_error"] < make_config(None, {}).gamma
    assert row["not_fired"] == [], row["not_fired"]
    assert_delayed(row, 3, spec.amount)


def assert_delayed(row: dict, index: int, delay: float) -> None:
    """The delay was in force: between the fault's events, segment ``index``'s state of a tick reached the recorder
    at least ``delay`` after the sense of that tick did, for most ticks (a lower bound: load only adds to it; the
    first ticks, before the agent's SIGUSR1 handler ran, may be early).  With the delay a no-op the median lag on
    this 2-core machine under load was 12 ms, and 4 % of the ticks lagged 50 ms."""
    sense_at: dict[int, int] = {}
    state_at: dict[int, int] = {}
    for ch, log_time, _p, _s, data in read_messages(Path(row["run_dir"]) / "run.mcap", ["sense", "state"]):
        if ch.index == index:
            msg = codec.decode(ch.kind, data)
            (sense_at if ch.kind == "sense" else state_at).setdefault(msg.tick, log_time)
    events = [e for _t, e in _events(row)]
    begun = next(e.tick for e in events if e.kind == "fault")
    ended = next(e.tick for e in events if e.kind == "fault_end")
    lags = [state_at[k] - sense_at[k] for k in range(begun, ended) if k in state_at and k in sense_at]
    assert len(lags) > (ended - begun) // 4, (len(lags), begun, ended)
    assert float(np.median(lags)) >= delay * 1e9, (np.median(lags) / 1e6, "ms")


def test_kill_the_recorder_keeps_the_mcap_readable(suite, tmp_path: Path) -> None:
    """``kill:recorder@3s``: the MCAP is read up to its last complete chunk, and that is the run up to near the
    kill.  Its tips are every tick from 0 on, without a gap, the plant's own bit for bit; what the kill cost is
    at most the open chunk (CHUNK_SIZE of records, a count of ticks the file's own bytes per tick give) and a
    queue behind it, allowed as much again; replay draws every one of those ticks."""
    from bus_config.defaults import CHUNK_SIZE
    from recorder.mcap_read import McapFile

    row = suite["kill_recorder"]
    assert row["converged"]
    run_dir = Path(row["run_dir"])
    mcap = run_dir / "run.mcap"
    plant = json.loads((run_dir / "plant_result.json").read_text())
    fault = parse_fault("kill:recorder@3s")
    killed_at = round(fault.at / plant["dt"])  # fired once the launcher had seen this tick's tip: the plant was there
    tips: dict[int, list[float]] = {}
    record_bytes = 0
    with McapFile(mcap) as mf:
        for ch, _l, _p, _s, data in mf.messages():
            record_bytes += len(data) + 31  # the payload and its record and message headers
            if ch.kind == "tip":
                msg = codec.decode("tip", data)
                if msg.stage == 0:
                    tips.setdefault(msg.tick, list(msg.tip))
        assert not mf.complete  # cut by the kill: no summary, read chunk by chunk
    last = max(tips)
    assert sorted(tips) == list(range(last + 1)), "a gap in the recorded ticks"
    assert [tips[k] for k in range(last + 1)] == plant["tips"][: last + 1]
    chunk_ticks = CHUNK_SIZE / (record_bytes / (last + 1))
    assert killed_at - 2 * chunk_ticks - 1 <= last < len(plant["tips"]) - 1, (killed_at, last, chunk_ticks)
    r = run_cli(["replay", str(mcap), "--save", str(tmp_path / "out.rrd"), "--json"])
    assert r.returncode == 0, r.stderr
    replayed = last_json(r.stdout)
    assert replayed["complete"] is False and replayed["bad_chunks"] == 0, replayed
    assert replayed["ticks"] == last + 1, (replayed["ticks"], last)


def test_every_fault_and_detection_is_an_event_in_mcap_and_rrd(suite, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    row = suite["kill_restart"]
    kinds = {e.kind for _t, e in _events(row)}
    assert {"fault", "death", "join"} <= kinds
    out = tmp_path / "events.rrd"
    r = run_cli(["replay", str(Path(row["run_dir"]) / "run.mcap"), "--save", str(out)])
    assert r.returncode == 0, r.stderr
    text = []
    for chunk in RrdReader(str(out)).stream().to_chunks():
        if chunk.entity_path.startswith("/events") or chunk.entity_path.startswith("events"):
            text.append(str(chunk.to_record_batch().to_pydict()))
    blob = " ".join(text)
    for kind in ("fault", "death", "join"):
        assert kind in blob, kind


# ----------------------------------------------------------------------------- faults fired by concord up


def test_a_fault_that_ends_the_recorder_says_the_recording_ends_there(tmp_path: Path) -> None:
    """``term:recorder`` cut the recording short with every exit code 0 and nothing on stderr."""
    with Up(["--segments", "3", "--duration", "3", "--json", "--fault", "term:recorder@1s"], tmp_path / "run") as up:
        assert up.wait(timeout=300) in (0, 1), up.stderr[-2000:]
    assert "fault term:recorder@1s ended the recorder at sim 1." in up.stderr
    assert "the recording ends there" in up.stderr


def test_faults_fire_in_sim_time_without_a_recorder_and_a_missed_one_is_reported(tmp_path: Path) -> None:
    """--no-record: no recorder to wait for, and the kill still fires, at its sim time or after it (the fault
    thread reads sim time off the tip: a loaded machine may fire later, never earlier); a fault timed after
    the run's end is reported (summary and stderr), not dropped in silence."""
    with Up(["--segments", "5", "--duration", "20", "--no-record", "--json",
             "--fault", "kill:seg3@2s", "--fault", "kill:seg2@500sw"], tmp_path / "run") as up:
        code = up.wait(timeout=300)
        assert code == 0, up.stderr[-2000:]
        summary = up.summary()
    fired = [f for f in summary["faults"] if f["phase"] == "start"]
    assert [f["spec"] for f in fired] == ["kill:seg3@2s"]
    assert 2.0 <= fired[0]["sim_time"] < 20.0, fired
    assert summary["exit_codes"]["seg3"] == 128 + 9 and summary["exit_codes"]["seg2"] == 0  # as a shell says it
    assert summary["faults_not_fired"] == [{"spec": "kill:seg2@500sw", "phase": "start",
                                            "reason": "the run ended first"}]
    assert "fault kill:seg2@500sw (start) did not happen: the run ended first" in up.stderr
    assert "segment 3 died" in (tmp_path / "run" / "logs" / "plant.log").read_text()


def test_ctrl_c_stops_the_whole_fault_suite(tmp_path: Path) -> None:
    """One SIGINT ends `concord faults`: the current run stops, no later one starts, exit 130."""
    root = tmp_path / "suite"
    proc = subprocess.Popen([sys.executable, "-m", "concord", "faults", str(ROOT / "scenarios" / "faults"),
                             "--run-root", str(root), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)
    seen: dict[str, int] = {}
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and len(seen) < 5:  # the first run's plant, recorder, agents
            for run_dir in root.glob("*"):
                seen.update(read_pids(run_dir))
            time.sleep(0.1)
        assert len(seen) >= 5, seen
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for run_dir in root.glob("*"):
            seen.update(read_pids(run_dir))
        kill_all(seen)
    assert proc.returncode == 128 + signal.SIGINT, (proc.returncode, err[-2000:])
    assert [p.name for p in root.iterdir()] == ["01_kill_middle"]  # no later scenario was started
    assert "interrupted (exit 130)" in err and "interrupted (exit 130)" in out  # the partial table is printed
    partial = json.loads(out.strip().splitlines()[-1])  # and, with --json, the runs so far as the last line
    assert partial["interrupted"] and [r["run_dir"] for r in partial["runs"]] == [str(root / "01_kill_middle")]
    assert not any(pid_alive(pid) for pid in seen.values())


def test_every_agent_frozen_the_clock_waits_and_all_rejoin(tmp_path: Path) -> None:
    """Lockstep with every agent stopped at once: the plant (the clock) waits a --cmd-timeout per round
    for an answer instead of running out the sim time with nobody, so all three rejoin and it converges."""
    run_dir = tmp_path / "run"
    with Up(["--segments", "3", "--duration", "10", "--json",
             *[a for i in (1, 2, 3) for a in ("--fault", f"stop:seg{i}@1s+3sw")]], run_dir) as up:
        code = up.wait(timeout=300)
        assert code == 0, up.stderr[-2000:]
        summary = up.summary()
    assert summary["converged"]
    plant_log = (run_dir / "logs" / "plant.log").read_text()
    for i in (1, 2, 3):
        assert f"segment {i} is back" in plant_log, plant_log[-2000:]
    fired = {(f["target"], f["phase"]): f for f in summary["faults"]}
    assert len(fired) == 6, summary["faults"]
    # While nobody answers, a round closes only at its deadline, --cmd-timeout (1 s) after it opened: from the
    # plant's stale event (its own tick) to the SIGCONT (the tick the launcher had seen then, at most the
    # plant's) at most wall / timeout + 1 rounds pass, on any machine: a slower one makes fewer, never more.
    # (The old check, "sim time < 5 s at the SIGCONT", passed an idle round of 50 ms, 40 rounds in the 3 s.)
    events = read_run(run_dir / "run.mcap").events
    for i in (1, 2, 3):
        stale = next(e.tick for e in events if (e.kind, e.segment) == ("stale", i))
        thawed = next(e.tick for e in events if e.kind == "fault_end" and json.loads(e.detail)["target"] == f"seg{i}")
        wall = fired[(f"seg{i}", "end")]["wall"] - fired[(f"seg{i}", "start")]["wall"]
        assert 0 <= thawed - stale <= wall / D.CMD_TIMEOUT + 1, (i, stale, thawed, wall)


def test_realtime_at_a_rate_below_one_over_stale_still_moves(tmp_path: Path) -> None:
    """5 Hz with the default --stale 0.1 s: each command is held a 0.2 s period, and still counts.

    The tip error falls as the loop's roots say (concord.faults.margin, lags of an undelayed realtime loop: a
    neighbour's state and the term of the tick before): tick 0's commands have neither (E_1 = E_0), then no
    root is slower than the largest modulus rho and none faster than the tip's own ``z^2 - z + h K = 0``."""
    run_dir = tmp_path / "run"
    # the paper's law (the roots below are its loop's; at dt 0.2 s the default shape gain is past its bound)
    flags = ["--segments", "3", "--duration", "4", "--mode", "realtime", "--rate", "5", "--shape", "free"]
    with Up([*flags, "--no-record", "--json"], run_dir) as up:
        code = up.wait(timeout=300)
        summary = up.summary()
    assert code in (0, 1), up.stderr[-2000:]
    plant_log = (run_dir / "logs" / "plant.log").read_text()
    assert "holding it still" not in plant_log, plant_log[-2000:]  # no segment was taken for stale
    h, ticks = summary["dt"], summary["ticks"]
    assert (h, ticks) == (0.2, 20)
    rho = root_radius(3, h, GAIN, Lags(cmd=0, state=1, term=1), rotation_coupling(np.array([-1.5, 3.5, 0.0]), 3))
    fastest = (1 + math.sqrt(1 - 4 * h * GAIN)) / 2
    ratio = summary["final_error"] / summary["initial_error"]
    assert fastest ** (ticks - 1) < ratio < rho ** (ticks - 1), (fastest ** (ticks - 1), ratio, rho ** (ticks - 1))


def test_realtime_counts_the_ticks_a_frozen_agent_is_held_still(tmp_path: Path) -> None:
    """stale_rounds counted only lockstep rounds; a realtime freeze of 1 s at 50 Hz holds seg2 from the tick its
    newest command grew stale to the tick it was back: the summary counts exactly those ticks."""
    run_dir = tmp_path / "run"
    done = run_cli(["up", "--segments", "3", "--mode", "realtime", "--rate", "50", "--duration", "4", "--json",
                    "--fault", "stop:seg2@1s+1sw", "--run-dir", str(run_dir)])
    assert done.returncode in (0, 1), done.stderr[-2000:]
    up = last_json(done.stdout)
    assert [f["phase"] for f in up["faults"]] == ["start", "end"]
    events = read_run(run_dir / "run.mcap").events
    stale = [e.tick for e in events if (e.kind, e.segment) == ("stale", 2)]
    back = [e.tick for e in events if (e.kind, e.segment) == ("rejoin", 2)]
    held: set[int] = set()  # a loaded machine may hold another segment still too: a tick counts once
    for i in (1, 2, 3):
        starts = [e.tick for e in events if (e.kind, e.segment) == ("stale", i)]
        ends = [e.tick for e in events if (e.kind, e.segment) == ("rejoin", i)] + [up["ticks"] + 1]
        for s, b in zip(starts, ends, strict=False):
            held |= set(range(s, b))  # held from its stale tick to the tick before its rejoin
    assert up["stale_rounds"] == len(held) >= back[0] - stale[0] > 0, (up["stale_rounds"], sorted(held))
    fault = next(e.tick for e in events if e.kind == "fault")
    thawed = next(e.tick for e in events if e.kind == "fault_end")
    assert fault <= stale[0] <= thawed <= back[0] and len(stale) == len(back)


def test_a_plant_started_again_runs_with_the_same_agents_and_leader(procs, tmp_path: Path) -> None:
    """Compose keeps agents and leader up between plant runs: a second plant on the same endpoint right
    after the first is a new run for them (round 0 after a pause), not a stale message, and gives the
    same result bit for bit.

    The recorder is started as ``concord up`` starts it, expecting the agents' and the leader's tokens: it
    declares its own (which the plant waits for) only once each of them has linked to it.  Started plainly,
    it was now and then not yet linked to an agent at tick 0, and that agent's first command was not on file
    (449 commands checked of 450)."""
    from bus_config.transport.session import free_port
    from concord.analysis.resim import resim_check

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    plant_args = ["--segments", "3", "--listen", endpoint, "--start-timeout", "120", "--wait-recorder"]
    procs.module("plant1", "plant", *plant_args, "--duration", "1.0", "--result", str(tmp_path / "r1.json"))
    mcap = tmp_path / "both.mcap"
    procs.module("recorder", "recorder", "--out", str(mcap), "--connect", endpoint, "--expect-segments", "3",
                 "--expect-leader", "--expect-timeout", "120")
    for i in (1, 2, 3):
        procs.module(f"seg{i}", "segment_agent", "--index", str(i), "--connect", endpoint)
    procs.module("leader", "tip_leader", "--connect", endpoint)
    assert procs.procs["plant1"].wait(timeout=300) == 0, procs.logs()
    procs.module("plant2", "plant", *plant_args, "--duration", "0.5", "--result", str(tmp_path / "r2.json"))
    assert procs.procs["plant2"].wait(timeout=300) == 0, procs.logs()
    first, second = (json.loads((tmp_path / f"r{k}.json").read_text()) for k in (1, 2))
    assert second["rejected"] == 0 and second["stale_rounds"] == 0, procs.log("plant2")
    # the same run again, bit for bit (for the half as long)
    assert len(second["tips"]) == 51 and second["tips"] == first["tips"][:51]
    assert second["tips"][-1] != second["tips"][0]  # and the robot moved
    assert "a new run" in procs.log("leader") and "a new run" in procs.log("seg2"), procs.logs()
    # The recorder heard both runs in one file: read as the last one, and re-simulated run by run.
    procs.kill("recorder", signal.SIGINT)
    assert procs.procs["recorder"].wait(timeout=60) == 0, procs.log("recorder")
    run = read_run(mcap)
    assert run.runs_in_file == 2 and run.tips.tolist() == second["tips"]
    check = resim_check(mcap)
    assert check["runs"] == 2 and check["mismatches"] == 0, json.dumps(check)[:3000]
    # Every command is checked, but for the start race above, which a loaded machine still loses now and then
    # (449 of 450 beside two busy loops): at most each agent's first command of each run is not on file.
    everyone = 3 * (100 + 50)
    assert everyone - 3 * 2 <= check["commands_checked"], check
    assert check["commands_checked"] + check["unverifiable"] <= everyone, check


def test_a_delay_waits_for_the_hook_of_a_process_that_just_started(tmp_path: Path) -> None:
    """SIGUSR1's default action ends a process: a delay sent to an agent restarted a moment ago killed it.
    The injector now signals only once the process handles SIGUSR1 (and the recorder takes no delay).
    The child installs its handler only when told to (a line on stdin), so the test never races it."""
    from concord.faults.inject import _signal_when_caught, catches

    with pytest.raises(ConfigError, match="recorder publishes nothing"):
        parse_fault("delay:recorder=20ms@1s+1s")
    late_hook = ("import signal, sys, time\n"
                 "sys.stdin.readline()\n"
                 "got = []\n"
                 "signal.signal(signal.SIGUSR1, lambda *a: got.append(1))\n"
                 "deadline = time.monotonic() + 120\n"
                 "while not got and time.monotonic() < deadline:\n"
                 "    time.sleep(0.01)\n"
                 "sys.exit(0 if got else 5)\n")
    proc = subprocess.Popen([sys.executable, "-c", late_hook], stdin=subprocess.PIPE, text=True)
    try:
        assert not catches(proc.pid, signal.SIGUSR1)  # not yet: a signal now would end it
        assert proc.stdin is not None
        proc.stdin.write("hook\n")
        proc.stdin.flush()
        _signal_when_caught(proc.pid, signal.SIGUSR1, "late", wait=120.0)
        assert proc.wait(timeout=120) == 0  # it lived, and its handler ran
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    never = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        with pytest.raises(RuntimeError, match="did not install its delay hook"):
            _signal_when_caught(never.pid, signal.SIGUSR1, "never", wait=0.5)
        assert never.poll() is None  # and it was not signalled
    finally:
        never.kill()
        never.wait()


def test_a_frozen_plant_changes_nothing_in_lockstep(tmp_path: Path) -> None:
    """The plant is the clock: while it is stopped nobody is late, so on SIGCONT it must not hold agents
    still for a silence that was its own (it did, and the run drifted from the simulation)."""
    flags = ["--segments", "3", "--duration", "3"]
    sim = last_json(run_cli(["sim", *flags, "--json"]).stdout)
    run_dir = tmp_path / "run"
    with Up([*flags, "--json", "--no-record", "--cmd-timeout", "0.5", "--fault", "stop:plant@1s+1.5sw"],
            run_dir) as running:
        stat = Path(f"/proc/{running.wait_children(5)['plant']}/stat")
        stopped = False  # the plant seen stopped (state T): the fault's records alone are written whatever SIGSTOP did
        while running.proc.poll() is None and not stopped:
            try:
                stopped = stat.read_text().rsplit(")", 1)[1].split()[0] == "T"
            except OSError:
                break
            time.sleep(0.01)
        code = running.wait(timeout=300)
        up = running.summary()
    assert code == (0 if sim["converged"] else 1), running.stderr[-2000:]
    assert stopped, "the plant was never seen stopped"
    assert [f["phase"] for f in up["faults"]] == ["start", "end"]  # it was frozen, and for longer than the timeout
    assert up["stale_rounds"] == 0, (run_dir / "logs" / "plant.log").read_text()[-2000:]
    assert up["final_p_global"] == sim["final_p_global"] and up["final_error"] == sim["final_error"]


def test_a_killed_plant_without_a_recording_ends_cut_short(tmp_path: Path) -> None:
    """The plant dies and nothing was recorded: exit 3 and a last line that says the run was cut short
    (ended_early is for a run someone stopped)."""
    done = run_cli(["up", "--segments", "3", "--duration", "60", "--no-record", "--json",
                    "--fault", "kill:plant@1s", "--run-dir", str(tmp_path / "run")])
    assert done.returncode == 3, done.stderr[-2000:]
    assert last_json(done.stdout)["status"] == "cut_short", done.stdout[-500:]
    assert "the plant died" in done.stderr


def test_a_killed_plant_with_a_recording_says_where_the_run_ended(tmp_path: Path) -> None:
    """The plant dies and the recording tells what it did: exit 3, a summary of the recording up to there, a
    line on stderr that names the fault and the sim time, and the fault's line that the run ended with it."""
    done = run_cli(["up", "--segments", "3", "--duration", "60", "--json", "--fault", "kill:plant@1s",
                    "--run-dir", str(tmp_path / "run")])
    assert done.returncode == 3, done.stderr[-2000:]
    summary = last_json(done.stdout)
    assert summary["status"] == "cut_short" and summary["sim_time"] < 60, done.stdout[-500:]
    assert (f"the plant died at sim {summary['sim_time']:.2f} s (kill:plant@1s), before the run was done"
            in done.stderr), done.stderr[-2000:]
    line = re.search(r"fault kill:plant@1s at sim (\d+\.\d\d) s: the run ended with it", done.stdout)
    assert line and 1.0 <= float(line.group(1)) <= summary["sim_time"] + 0.01, done.stdout[-1000:]  # fired at a tip


def test_an_agent_beyond_a_shorter_robot_joins_the_next_longer_run_cleanly(procs, tmp_path: Path) -> None:
    """A walk: agents 1-3 up, a 2-segment plant run of 100 ticks, then a 3-segment one. Agent 3 had heard
    agent 2's whole first run and took its tick 0 of the second for stale: every round of the second run
    waited out the command timeout. Its first round now forgets what it heard before."""
    from bus_config.transport.session import free_port
    from concord.sim.vectorised import simulate

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--listen", endpoint, "--start-timeout", "120", "--cmd-timeout", "1.0"]
    procs.module("plant1", "plant", "--segments", "2", "--duration", "1.0", *common,
                 "--result", str(tmp_path / "r1.json"))
    for i in (1, 2, 3):
        procs.module(f"seg{i}", "segment_agent", "--index", str(i), "--connect", endpoint)
    procs.module("leader", "tip_leader", "--connect", endpoint)
    assert procs.procs["plant1"].wait(timeout=300) == 0, procs.logs()
    procs.module("plant2", "plant", "--segments", "3", "--duration", "0.5", *common,
                 "--result", str(tmp_path / "r2.json"))
    assert procs.procs["plant2"].wait(timeout=300) == 0, procs.logs()
    second = json.loads((tmp_path / "r2.json").read_text())
    assert second["stale_rounds"] == 0 and second["rejected"] == 0, procs.log("plant2")[-2000:]
    cfg = make_config(None, {"segments": 3, "duration": 0.5})
    want = simulate(cfg, cfg.waypoints())
    assert np.array_equal(np.array(second["tips"]), want.tips), "the second run is not the in-process one"


# ----------------------------------------------------------------------------- the delay margin of processes


DURATION = 30.0  # s of sim time of each delayed run (delay_margin's default)


def test_the_process_bisection_brackets_the_characteristic_equations_margin(tmp_path: Path) -> None:
    """The delay margin of real processes against the loop's characteristic equation (concord.faults.margin): the
    bisection of ``concord faults --delay-margin`` (concord.faults.suite.delay_margin) started on a bracket of
    ``n* - 3 + 1/2`` and ``n* + 3 + 1/2`` periods of every agent's delay, ``n*`` the first command lag the
    equation finds unstable (17 at N = 5, 100 Hz, time scale 2: 0.145 and 0.205 s of wall delay).  The first
    must converge and the second must not, each judged by delay_decays, so the bracket it reports holds the
    model's margin.

    Both are decided by the loop, not by the machine: half a period off the tick boundary, ``floor(d rate)``
    is ``n* - 3`` and ``n* + 3``, whose largest roots (about 0.996 and 1.004) shrink or grow a quarter of the
    run (375 ticks) by a factor of about 0.2 and 4, far from DECAY; and the three ticks on either side take
    up 30 ms of timing each way (an agent's own latency lengthens a lag, a plant falling behind its period
    shortens one), where the module docstring allows a loaded machine one tick near the boundary.  tau* is
    given beside it as the theory's comparison (every term delayed alike)."""
    from concord.faults.margin import process_lags
    from concord.faults.suite import DECAY, delay_margin_theory, format_delay_margin

    rate, scale, segments = 100.0, 2.0, 5  # delay_margin's defaults, as the CLI runs it
    model = model_margin(segments, rate, scale, GAIN, np.array([-1.5, 3.5, 0.0]))
    n = model["ticks"]
    h, c = scale / rate, model["rotation_coupling"]
    inside, beyond = root_radius(segments, h, GAIN, process_lags(n - 3), c), \
        root_radius(segments, h, GAIN, process_lags(n + 3), c)
    quarter = round(DURATION / h) // 4
    assert inside**quarter < DECAY and beyond**quarter > 1, (inside, beyond)  # as delay_decays judges a run
    lo, hi = (n - 3 + 0.5) / rate, (n + 3 + 0.5) / rate
    script = ("import json, sys\nfrom pathlib import Path\nfrom concord.faults.suite import delay_margin\n"
              f"r = delay_margin({segments}, lo={lo!r}, hi={hi!r}, steps=0, time_scale={scale!r}, rate={rate!r}, "
              f"duration={DURATION!r}, run_root=Path({str(tmp_path)!r}))\nprint(json.dumps(r))\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)
    try:
        out, err = proc.communicate(timeout=1200)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for tag in ("d0", "d1"):
            kill_all(read_pids(tmp_path / tag))
    assert proc.returncode == 0, err[-3000:]
    result = last_json(out)
    runs = result["runs"]
    assert [r["wall_delay_s"] for r in runs] == [lo, hi], runs
    assert runs[0]["converged"], ("inside the margin and diverged", runs[0])
    assert not runs[1]["converged"], ("beyond the margin and converged", runs[1])
    assert result["bracket_sim_s"] == [lo * scale, hi * scale]
    assert lo * scale < result["model_margin_sim_s"] == model["sim_s"] < hi * scale
    assert result["model"] == model and result["theory_tau_star_s"] == delay_margin_theory(segments)
    lines = format_delay_margin(result)
    assert f"theory tau* = pi / (2 lambda_max) = {delay_margin_theory(segments):.4f} s" in "\n".join(lines)
