"""A concord MCAP read back into arrays: :func:`read_run`; and into the series the figures draw.

:func:`read_run` reads any concord MCAP (also a truncated one) into arrays;
:func:`series_from_run` turns that into the :class:`concord.series.Series`
that :func:`recorder.figures.write_figures` draws.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus_config.defaults import MAX_CMD_RATE
from bus_config.node.text import json_object
from bus_config.wire.codec import BadMessage
from bus_config.wire.waypoints import Announcements
from concord.analysis.series import LimitBroken, Series
from plant.integrators import step
from plant.kinematics import (
    chord_to_arc,
    global_chords,
    junction_angles,
    matmul,
    null_turn,
    relative_rotations,
    rotations_from_relative,
)
from recorder.mcap_messages import decoded
from recorder.mcap_read import nothing_read

Array = np.ndarray
Rates = Callable[[Array, Array, int], tuple[Array, Array]]
RoundCmd = tuple[list[float], list[float], list[float]]  # a recorded command's v, omega and null_omega

#: Event kinds that become markers in the figures (waypoint switches are drawn by the figures themselves).
MARKER_KINDS = frozenset(("fault", "death", "stale", "join", "deadline_miss", "target", "start_incomplete",
                          "rejoin", "restart", "handover", "leader_lost", "leader_back"))
#: Events that take a segment out of the chain (its chord held still), and those that bring it back.
OUT_KINDS = frozenset(("death", "stale"))
BACK_KINDS = frozenset(("rejoin", "join"))
LIMIT_KINDS = frozenset(("length_min", "length_max", "bend"))


# =============================================================================== MCAP -> arrays


@dataclass
class RunLog:
    """What a concord MCAP says about a run, tick by tick (stage 0), with gaps filled forward."""

    path: Path
    segments: int
    dt: float
    gain: float
    gamma: float
    integrator: str
    mode: str
    ticks: Array  # (T+1,) 0..T
    tips: Array  # (T+1, 3)
    p: Array  # (T+1, N, 3) own chords
    rel: Array  # (T+1, N, 3, 3)
    R: Array  # (T+1, N, 3, 3) chained from rel
    waypoints: Array  # (m, 3)
    errors: Array  # (T+1,) |E| from the leader's term (NaN where none)
    events: list[Any] = field(default_factory=list)  # decoded Event messages
    config: dict[str, Any] = field(default_factory=dict)
    complete: bool = True
    messages: int = 0
    final_from_cmds: bool = False
    bad_chunks: int = 0  # damaged chunks skipped in reading
    unrecorded: Array | None = None  # (T+1,) bool: ticks whose tip or senses were not read (filled forward)
    runs_in_file: int = 1  # plant runs the file holds (a recorder that outlived its plant); this is the last


def chain_frames(rel: Array, prev: Array) -> Array:
    """Global frames from sensed rotations: ``R_i = R_prev rel_i``, ``prev`` the predecessor each sense names
    (across a bridged gap the live one before it, plant.topology.sensed_rotations; 0: the base).

    ``rel`` is (T, N, 3, 3) and ``prev`` (T, N), 1-based; without bridging this is ``rotations_from_relative``."""
    if np.array_equal(prev, np.broadcast_to(np.arange(rel.shape[1]), prev.shape)):
        return rotations_from_relative(rel)
    R = np.empty_like(rel)
    for i in range(rel.shape[1]):
        before = prev[:, i]
        R[:, i] = rel[:, i]
        chained = before > 0
        if chained.any():
            rows = np.nonzero(chained)[0]
            R[rows, i] = matmul(R[rows, before[rows] - 1], rel[rows, i])
    return R


def event_detail(event: Any) -> dict[str, Any]:
    """An event's detail as the dict its JSON holds; {} for free text or anything else a peer put there."""
    return json_object(event.detail)


def read_run(path: str | os.PathLike[str]) -> RunLog:
    """Read a concord MCAP (complete or truncated) into a :class:`RunLog`; ValueError if it holds no run.

    What the run's receivers would refuse is not the run: a message that fails their validation (NaN, a
    frame that is no rotation), a command beyond the plant's bound on rates, and any repeat of a round
    (the first sense, tip, term or command of a round is the one its receiver took).
    """
    path = Path(path)
    stats: dict[str, Any] = {}
    tips: dict[int, list[float]] = {}
    tip_time: dict[int, float] = {}
    senses: dict[int, dict[int, tuple[Any, Any, int]]] = {}  # (p, rel, prev_index) of each stage-0 sense
    errors: dict[int, float] = {}
    cmds: dict[int, dict[tuple[int, int], RoundCmd]] = {}
    events: list[Any] = []
    segments = 0
    newest_sense = -1
    runs = 1
    since_data: list[Any] = []  # the events since the newest message of a later tick than 0
    for ch, _log_time, msg in decoded(path, ("tip", "sense", "term", "event", "cmd"), stats=stats, validate="full"):
        kind = ch.kind
        if kind == "event":
            since_data.append(msg)
        elif msg.tick > 0:
            since_data = []
        elif kind == "tip" and msg.stage == 0 and tips and max(tips) > 0:
            # Tick 0 again: a plant started another run on the bus this recorder still listened to.
            # Keep the last run, with the events that came since the run before sent its last tick
            # (the new run's start and waypoints; a start may also come just after its tick 0).
            runs += 1
            tips, tip_time, senses, errors, cmds = {}, {}, {}, {}, {}
            events = [ev for ev in since_data if ev.kind != "run_end"]
            segments, newest_sense = 0, -1
        if kind == "sense":
            if msg.stage == 0:
                senses.setdefault(msg.tick, {}).setdefault(msg.index, (msg.p, msg.rel, msg.prev_index))
                if msg.tick > newest_sense:
                    newest_sense = msg.tick
                    for old in [t for t in cmds if t < newest_sense]:
                        del cmds[old]
                segments = max(segments, msg.index)
        elif kind == "cmd":
            # the plant's bound on rates (plant/core.py _rates): the null-space turn's too
            if msg.tick >= newest_sense and max(map(abs, (*msg.v, *msg.omega, *msg.null_omega))) <= MAX_CMD_RATE:
                cmds.setdefault(msg.tick, {}).setdefault((msg.stage, msg.index),
                                                         (list(msg.v), list(msg.omega), list(msg.null_omega)))
        elif kind == "tip":
            if msg.stage == 0 and msg.tick not in tips:
                tips[msg.tick] = list(msg.tip)
                tip_time[msg.tick] = msg.sim_time
            segments = max(segments, msg.segments)
        elif kind == "term":
            if msg.stage == 0 and msg.tick not in errors:
                errors[msg.tick] = msg.error
        elif kind == "event":
            events.append(msg)
    if not tips:
        why = nothing_read(stats.get("messages", 0), stats.get("complete", True), stats.get("bad_chunks", 0),
                           "tip messages")
        raise ValueError(f"{path}: {why}")
    config: dict[str, Any] = {}
    start: dict[str, Any] = {}
    announced = Announcements()  # the waypoints events' list, put together in place
    for ev in events:
        if ev.kind == "config" and not config:
            config = event_detail(ev)
        elif ev.kind == "start" and not start:
            start = event_detail(ev)
        elif ev.kind == "waypoints":
            try:
                announced.take(ev.detail)
            except BadMessage:
                pass  # a part that neither starts nor continues the list, or is no list of points
    T = max(tips)
    dt = start.get("dt") or config.get("dt")
    if not dt:
        later = [t for t in tip_time if t > 0]
        dt = tip_time[later[0]] / later[0] if later else 1.0
    gain = announced.gain if announced.gain is not None else float(config.get("gain", float("nan")))
    gamma = announced.gamma if announced.gamma is not None else float(config.get("gamma", float("nan")))
    integrator = str(start.get("integrator") or config.get("integrator") or "euler")
    mode = str(start.get("mode") or config.get("mode") or "lockstep")
    n = segments
    ticks = np.arange(T + 1)
    tip_arr = np.empty((T + 1, 3))
    last = np.array(tips[min(tips)], dtype=float)
    for k in range(T + 1):
        v = tips.get(k)
        if v is not None:
            last = np.array(v, dtype=float)
        tip_arr[k] = last
    P = np.zeros((T + 1, n, 3))
    REL = np.broadcast_to(np.eye(3), (T + 1, n, 3, 3)).copy()
    PREV = np.tile(np.arange(n), (T + 1, 1))  # each sense's predecessor (1-based; 0: the base)
    fill_p: dict[int, Any] = {}
    fill_rel: dict[int, Any] = {}
    fill_prev: dict[int, int] = {}
    for k in range(T + 1):
        frame = senses.get(k)
        if frame:
            for i, (p, rel, prev) in frame.items():
                if i <= n:
                    fill_p[i], fill_rel[i] = p, rel
                    fill_prev[i] = prev if 0 < prev < i else i - 1
        for i, p in fill_p.items():
            P[k, i - 1] = p
            REL[k, i - 1] = np.array(fill_rel[i], dtype=float).reshape(3, 3)
            PREV[k, i - 1] = fill_prev[i]
    R = chain_frames(REL, PREV)
    final_from_cmds = False
    last_sense = max(senses) if senses else -1
    if mode == "lockstep" and 0 <= last_sense == T - 1 and len(senses[last_sense]) == n:
        final = _integrate_final(P[last_sense], R[last_sense], cmds.get(last_sense, {}), n, integrator, float(dt))
        if final is not None:
            P[T], R[T] = final
            REL[T] = relative_rotations(R[T])
            final_from_cmds = True
    if announced.points:
        waypoints = np.array(announced.points, dtype=float).reshape(-1, 3)
    elif config.get("target") is not None:
        waypoints = np.array([config["target"]], dtype=float).reshape(-1, 3)
    else:
        waypoints = tip_arr[-1:].copy()
    err = np.full(T + 1, np.nan)
    for k, e in errors.items():
        if k <= T:
            err[k] = e
    unrecorded = unrecorded_ticks(T, tips, senses, final_from_cmds)
    return RunLog(path, n, float(dt), gain, gamma, integrator, mode, ticks, tip_arr, P, REL, R, waypoints, err,
                  events, config, bool(stats.get("complete")), int(stats.get("messages", 0)), final_from_cmds,
                  int(stats.get("bad_chunks", 0)), unrecorded, runs)


def unrecorded_ticks(last: int, tips: Mapping[int, Any], senses: Mapping[int, Any], final_from_cmds: bool) -> Array:
    """``(last+1,)`` bool: the ticks 0..last with no tip or no sense read (a lost or damaged chunk).

    The last tick of a recording without the plant's final senses counts as read when it was
    re-integrated from the last round's commands (``final_from_cmds``).
    """
    out = np.ones(last + 1, dtype=bool)
    for k in range(last + 1):
        out[k] = k not in tips or not (senses.get(k) or (k == last and final_from_cmds))
    return out


def _integrate_final(p: Array, R: Array, cmds: Mapping[tuple[int, int], RoundCmd], n: int,
                     integrator: str, dt: float) -> tuple[Array, Array] | None:
    """The plant's last step, re-run with the recorded commands of the last round (None if any is missing),
    their null-space turns (shape continuity) applied after it as the plant applies them."""
    stages = {"euler": 1, "rk4": 4}.get(integrator, 1)
    rates: dict[int, tuple[Array, Array]] = {}
    turns = np.zeros((n, 3))
    for s in range(stages):
        v, w = np.zeros((n, 3)), np.zeros((n, 3))
        for i in range(1, n + 1):
            c = cmds.get((s, i))
            if c is None:
                return None
            v[i - 1], w[i - 1] = c[0], c[1]
            if s == 0 and c[2]:
                turns[i - 1] = c[2]
        rates[s] = (v, w)
    p_next, R_next = step(integrator, p, R, dt, lambda _p, _R, s: rates[s])
    return null_turn(p_next, R_next, turns, dt) if turns.any() else (p_next, R_next)


def _event_label(ev: Any) -> str | None:
    if ev.kind in MARKER_KINDS or ev.kind.startswith("fault"):
        d = event_detail(ev)
        if ev.kind == "join" and (ev.tick == 0 or d.get("repeated")):
            return None  # the start-up joins, and an agent's join told again to a recorder that came later
        who = f" seg{ev.segment}" if ev.segment else ""
        what = d.get("spec") or d.get("fault") or d.get("type") or ""
        return f"{ev.kind}{who}" + (f": {what}" if what else "")
    return None


def limits_broken(run: RunLog) -> list[LimitBroken]:
    """The plant's ``limit`` events (one per excursion out of a robot limit), in the order recorded."""
    out = []
    for ev in run.events:
        if ev.kind != "limit":
            continue
        d = event_detail(ev)
        try:
            what, value, bound = str(d["limit"]), float(d["value"]), float(d["bound"])
        except (KeyError, TypeError, ValueError):
            continue
        if what in LIMIT_KINDS and 1 <= ev.segment <= run.segments:
            out.append(LimitBroken(ev.sim_time or ev.tick * run.dt, int(ev.segment), what, value, bound))
    return out


def chain_note(run: RunLog) -> str | None:
    """Why the consensus value ``|p_d| / N`` (eq. 33) does not hold at the end of ``run``, or None if it does.

    A segment that died or was held still (``death``, ``stale``) and did not come back (``rejoin``, ``join``)
    splits the chain: its chord stays where it was and the others agree on what is left; without the leader
    (``leader_lost`` and no ``leader_back``) the chords agree on the tip instead of the target.
    """
    out: dict[int, float] = {}
    leader_lost: float | None = None
    for ev in run.events:
        t = ev.sim_time or ev.tick * run.dt
        if ev.kind in OUT_KINDS and ev.segment:
            out.setdefault(int(ev.segment), t)
        elif ev.kind in BACK_KINDS and ev.segment and ev.tick > 0:
            out.pop(int(ev.segment), None)
        elif ev.kind == "leader_lost":
            leader_lost = t if leader_lost is None else leader_lost
        elif ev.kind == "leader_back":
            leader_lost = None
    notes = []
    if out:
        segs = sorted(out)
        who = f"segment {segs[0]}" if len(segs) == 1 else "segments " + ", ".join(map(str, segs))
        notes.append(f"{who} out of the chain from t = {min(out.values()):.4g} s")
    if leader_lost is not None:
        notes.append(f"no leader from t = {leader_lost:.4g} s")
    return "; ".join(notes) or None


def _limits_of_config(config: dict[str, Any], segments: int) -> tuple[Array | None, float | None]:
    """The robot's length limits (N, 2) and bend limit from the run's ``config`` event (RunConfig.to_dict)."""
    lengths, bend = None, None
    try:
        raw = config.get("length_limits")
        if raw is not None:
            arr = np.array(raw, dtype=float).reshape(-1, 2)
            lengths = arr if len(arr) == segments and np.isfinite(arr).all() else None
        if config.get("bend_limit") is not None:
            bend = float(config["bend_limit"])
            bend = bend if np.isfinite(bend) and bend > 0 else None
    except (TypeError, ValueError):
        return None, None
    return lengths, bend


def series_from_run(run: RunLog, snapshots: int = 8) -> Series:
    """The figures' :class:`Series` of a :class:`RunLog`."""
    T = len(run.ticks) - 1
    snap_ticks = np.unique(np.linspace(0, T, max(snapshots, 2)).round().astype(int))
    p_global = global_chords(run.p, run.R)
    events: list[tuple[float, str]] = []
    for ev in run.events:
        label = _event_label(ev)
        if label is not None:
            events.append((ev.sim_time or ev.tick * run.dt, label))
    length_limits, bend_limit = _limits_of_config(run.config, run.segments)
    arcs, bends = chord_to_arc(run.p)
    series = Series(
        dt=run.dt, gain=run.gain, gamma=run.gamma, tips=run.tips, waypoints=run.waypoints, p_global=p_global,
        snap_ticks=snap_ticks, snap_p=run.p[snap_ticks].copy(), snap_R=run.R[snap_ticks].copy(), events=events,
        controller=str(run.config.get("controller") or "consensus"), unrecorded=run.unrecorded,
        shape_ticks=run.ticks.copy(), bends=bends,
        junctions=junction_angles(run.p, run.R) if run.segments > 1 else np.zeros((T + 1, 0)),
        length_limits=length_limits, bend_limit=bend_limit, limits=limits_broken(run), chain_note=chain_note(run),
        arc_lengths=arcs if run.config.get("plant") == "pcc" else None,
    )
    if np.isfinite(run.errors).all():
        series.errors = run.errors  # type: ignore[attr-defined]  # the leader's own |E|, which figures prefer
    return series
