"""The plant process: the robot's true state, its sensors, and the clock.

It integrates the commands ``(v_i, omega_i)`` it receives on ``seg/*/cmd`` and
plays every segment's sensor (``seg/<i>/sense``: ``p_i`` and ``rel_i``) and the
tip localisation sensor (``tip``).  A hardware bridge could take its place.

lockstep: one bus round per integrator evaluation; the round closes when
every live agent's command is in (a token that vanishes drops its agent; an
agent silent for ``--cmd-timeout`` s is held still for that round).
realtime: a fixed wall-clock period, zero-order hold of each segment's newest
command, and commands older than ``--stale`` s count as zero.
Dead or silent segments are held still.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bus_config.node.args import ProcessArgumentParser
from bus_config.node.files import keep_earlier, write_atomically
from bus_config.node.guards import RejectCounter
from bus_config.node.logs import setup_logging
from bus_config.node.proc import Serial, StopFlag, emit_stats, install_delay_hook
from bus_config.transport.bus import Bus
from bus_config.transport.claim import ClaimBook, Slot, serve_claims
from bus_config.transport.session import add_bus_arguments
from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from bus_config.wire.keys import MAX_SEGMENTS, seg_wildcard
from plant import rows
from plant.integrators import step
from plant.kinematics import initial_state, relative_rotations, tip_position
from plant.topology import Links, chain_links, sensed_rotations

Vec = tuple[float, ...]  # three finite floats of a validated command

ALONE = Links(0, 0, False)
MAX_RATE = 1.0e6  # |v| cm/s and |omega| rad/s beyond this are rejected as implausible
SELF_PAUSE = 0.5  # s: a 50 ms wait that took longer than this means the plant itself was paused
LEADER_ALIVE = "leader/alive"
RECORDER_ALIVE = "recorder/alive"
# Lockstep Euler on chains up to this many segments steps on float rows (plant.rows: numpy's bits,
# without numpy's per-call cost, which is most of a short chain's tick); longer chains on numpy.
ROWS_MAX = 24
ZERO: Vec = (0.0, 0.0, 0.0)


def _brief_list(items: list[int], most: int = 12) -> str:
    """``[1, 2, 3]``, or the first ``most`` and a count of the rest."""
    if len(items) <= most:
        return str(items)
    return f"[{', '.join(map(str, items[:most]))}, ... {len(items) - most} more]"


class Plant:
    """The plant's state and bus traffic; callbacks are handled one at a time under one lock."""

    def __init__(self, bus: Bus, args: argparse.Namespace, log) -> None:
        self.bus, self.args, self.log = bus, args, log
        n = args.segments
        self.n = n
        self.keys = bus.keys
        self.p, self.R = initial_state(n, args.segment_length, args.init_bend)
        self.inbox = Serial(self.handle, self.wakes_main)
        self.round_expected: set[int] = set()  # the agents the current lockstep round waits for
        self.rejects = RejectCounter(log, name="plant rejected")
        self.live: set[int] = set()
        self.leader_alive = False
        self.recorder_alive = not getattr(args, "wait_recorder", False)  # True: nobody to wait for
        self.silent: set[int] = set()
        self.stopped = False
        self.tick = 0
        self.stage = 0
        self.round_cmds: dict[int, tuple[Vec, Vec]] = {}
        self.latest_cmds: dict[int, tuple[Vec, Vec, float]] = {}
        self.cmd_ticks: dict[int, int] = {}  # realtime: the tick of each segment's newest command
        # realtime: a command more ticks old than --stale s of periods answers a sense long gone
        self.max_cmd_lag = math.ceil(realtime_stale(args.stale, args.rate) * args.rate)
        self.tips: list[list[float]] = []
        self.deadline_misses = 0
        self.tick_seconds: list[float] = []  # lockstep: wall time of each tick's bus rounds
        self.stale_rounds = 0  # ticks in which some live segment was held still as silent
        self.held_this_tick = False
        self._links_key: frozenset[int] | None = None
        self._links: dict[int, Links] = {}
        self.pub_sense = [bus.publisher(self.keys.sense(i), express=True) for i in range(1, n + 1)]
        self.pub_tip = bus.publisher(self.keys.tip(), express=True)
        self.pub_event = bus.publisher(self.keys.event())
        bus.subscribe(seg_wildcard("cmd", bus.robot), self.inbox.feeder("cmd"))
        bus.subscribe(self.keys.control(), self.inbox.feeder("control"))
        # Slots for agents started with --index auto: a claimer's token holds its slot.
        self.claims = ClaimBook(n, args.claim_hold)
        bus.watch_liveliness(seg_wildcard("alive", bus.robot), self._on_token)
        serve_claims(bus, self.claims, on_claim=lambda c, slot: self.inbox.put("claim", (c, slot)),
                     on_reject=lambda exc: self.inbox.put("claim_bad", exc))
        bus.watch_liveliness(f"concord/{bus.robot}/{LEADER_ALIVE}", lambda k, a: self.inbox.put("leader", a))
        self.start_detail: dict | None = None  # the run's set-up, once tick 0 is near
        bus.watch_liveliness(f"concord/{bus.robot}/{RECORDER_ALIVE}", lambda k, a: self.inbox.put("recorder", a))

    # ------------------------------------------------------------------ bus input

    def _on_token(self, key: str, alive: bool) -> None:
        """Liveliness of ``seg/<i>/alive`` (zenoh thread): the claim book first, at once; then the inbox."""
        try:
            self.claims.token(int(key.split("/")[-2]), alive)
        except ValueError:
            pass
        self.inbox.put("live", (key, alive))

    def on_claim(self, claimer: str, slot: Slot | None) -> None:
        if slot is None:
            self.log.debug("claim by %s: no free slot", claimer)  # it asks again every second or so
            return
        self.log.info("claim by %s: slot %d%s", claimer, slot.index, " (end)" if slot.is_end else "")
        self.event("claim", slot.index, {"claimer": claimer, "is_end": slot.is_end})

    def event(self, kind: str, segment: int = 0, detail: object = "") -> None:
        self.pub_event(codec.encode_event(kind, "plant", tick=self.tick, sim_time=self.tick * self.dt,
                                          segment=segment, detail=detail))

    @property
    def dt(self) -> float:
        return self.args.dt

    def handle(self, kind: str, item) -> None:
        if kind == "live":
            key, alive = item
            try:
                i = int(key.split("/")[-2])
            except ValueError:
                return
            if not 1 <= i <= self.n:
                if alive:  # an agent started with an index this robot does not have: say so, once per index
                    self.rejects.reject("index", f"an agent holds seg/{i}/alive, but this robot has "
                                                 f"{self.n} segments; it gets no sense")
                return
            if alive and i not in self.live:
                self.live.add(i)
                self.silent.discard(i)
                self.event("join", i)
                if self.tips:  # after the start: a return (a restarted agent, or one that came late)
                    self.log.info("segment %d joined (liveliness token); it takes part from the next round", i)
            elif not alive and i in self.live:
                self.live.discard(i)
                self.silent.discard(i)
                self.round_cmds.pop(i, None)
                self.latest_cmds.pop(i, None)
                self.event("death", i, {"detected_by": "liveliness"})
                self.log.warning("segment %d died (liveliness token gone); holding it still", i)
            return
        if kind == "leader":
            alive = bool(item)
            if alive != self.leader_alive and self.tips:
                self.event("leader_back" if alive else "leader_lost", 0, {"detected_by": "liveliness"})
                if not alive:
                    self.log.warning("the leader is gone; holding the robot still until it is back")
                else:
                    self.log.info("the leader is back")
            self.leader_alive = alive
            return
        if kind == "recorder":
            self.recorder_alive = self.recorder_alive or bool(item)  # only the start waits for it
            if item and self.start_detail is not None:  # a recorder that joined after the start: tell it the set-up
                self.event("start", detail={**self.start_detail, "repeated": True})
            return
        if kind == "claim":
            self.on_claim(*item)
            return
        if kind == "claim_bad":
            self.rejects.reject(item.reason, f"claim query: {item}")
            return
        key, payload = item
        try:
            if kind == "control":
                msg = codec.decode("control", payload)
                if msg.command == "stop":
                    self.stopped = True
                return
            _, i, msg = codec.decode_key(key, payload, max_index=self.n, robot=self.bus.robot)
            v, w = tuple(msg.v), tuple(msg.omega)  # finite, 3 each (validated); arrays once per round
            if max(map(abs, v)) > MAX_RATE or max(map(abs, w)) > MAX_RATE:
                raise BadMessage("range", f"cmd {i}: rate beyond {MAX_RATE:g}")
            if self.args.mode == "lockstep":
                if (msg.tick, msg.stage) != (self.tick, self.stage):
                    raise BadMessage("stale", f"cmd {i}: round {msg.tick}/{msg.stage}, now {self.tick}/{self.stage}")
                if i in self.round_cmds:
                    raise BadMessage("duplicate", f"cmd {i} repeated (two agents started with index {i}?)")
                self.round_cmds[i] = (v, w)
            else:  # an agent answers the sense of a tick: never a later one, and in order
                if msg.tick > self.tick:
                    raise BadMessage("future", f"cmd {i}: tick {msg.tick}, now {self.tick}")
                if msg.tick <= self.cmd_ticks.get(i, -1):
                    raise BadMessage("stale", f"cmd {i}: tick {msg.tick} not after {self.cmd_ticks[i]}")
                if self.tick - msg.tick > self.max_cmd_lag:  # an agent working off a backlog (after a freeze)
                    raise BadMessage("stale", f"cmd {i}: tick {msg.tick} is {self.tick - msg.tick} ticks old")
                self.cmd_ticks[i] = msg.tick
                self.latest_cmds[i] = (v, w, time.monotonic())
        except BadMessage as exc:
            self.rejects.reject(exc.reason, str(exc))

    def wakes_main(self, kind: str) -> bool:
        """Whether the main thread must look now: after anything but a command, and after the command
        that completes a lockstep round (not after each of the N commands)."""
        if kind != "cmd":
            return True
        return self.args.mode == "lockstep" and not (self.round_expected & self.live) - self.round_cmds.keys()

    def drain(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for the next handled bus input (handling runs on the bus threads)."""
        if timeout > 0:
            with self.inbox.lock:
                self.inbox.wake.wait(timeout)

    # ------------------------------------------------------------------ sensors

    def publish(self, p: np.ndarray, R: np.ndarray, stage: int, active: set[int], final: bool = False) -> None:
        """Play the sensors for round (tick, stage), the tip first, from the state as arrays.

        ``final``: the run's last configuration, sensed for the record; the agents do not answer it.

        ``active`` segments sum over each other (``chain_links``); any other one
        (silent, dead) is sensed alone: a silent agent's answer marks it rejoined,
        and a dead one's sensor still reports its frozen chord to the recorder.
        """
        links = self.links(active)
        rel_rows = sensed_rotations(R, relative_rotations(R), links).reshape(self.n, 9).tolist()
        end = max(active) if active else self.n
        self.play(tip_position(p, R).tolist(), end, R[end - 1], p.tolist(), rel_rows, links, stage, final)

    def publish_rows(self, p_rows: list[list[float]], r_rows: list[list[float]], tip: list[float], stage: int,
                     active: set[int], final: bool = False) -> None:
        """:meth:`publish` from the state as float rows (:mod:`plant.rows`), its tip computed already."""
        links = self.links(active)
        end = max(active) if active else self.n
        self.play(tip, end, r_rows[end - 1], p_rows, rows.sensed(r_rows, links), links, stage, final)

    def links(self, active: set[int]) -> dict[int, Links]:
        """``chain_links`` of the active set, kept while the set stays the same."""
        key = frozenset(active)
        if self._links_key != key:
            self._links_key, self._links = key, chain_links(self.n, active, self.args.bridge)
        return self._links

    def play(self, tip: list[float], end: int, r_end, p_rows: list[list[float]], rel_rows: list[list[float]],
             links: dict[int, Links], stage: int, final: bool) -> None:
        """Publish the tip (with the frame of the live end segment ``end``), then every segment's sense."""
        t = self.tick * self.dt
        self.pub_tip(codec.encode_tip(self.tick, stage, t, tip, r_end, self.n, end))
        realtime = self.args.mode == "realtime"
        for i in range(1, self.n + 1):
            link = links.get(i, ALONE)
            self.pub_sense[i - 1](codec.encode_sense(
                self.tick, stage, i, t, p_rows[i - 1], rel_rows[i - 1], link.prev > 0, link.next > 0, link.is_end,
                link.prev, link.next, realtime, final))

    def rejoin(self, indices: set[int]) -> None:
        """Silent segments whose commands came back take part again from the next round."""
        for i in sorted(indices & self.silent):
            self.silent.discard(i)
            self.event("rejoin", i, {"detected_by": "command"})
            self.log.info("segment %d is back; it takes part from the next round", i)

    # ------------------------------------------------------------------ lockstep

    def lockstep_rates(self, p: np.ndarray, R: np.ndarray, stage: int) -> tuple[np.ndarray, np.ndarray]:
        """One bus round from the state as arrays: the (N, 3) rates ``v`` and ``omega``."""
        return rates_array(self.n, self.lockstep_round(stage, lambda expected: self.publish(p, R, stage, expected)))

    def lockstep_round(self, stage: int, publish: Callable[[set[int]], None]) -> dict[int, tuple[Vec, Vec]]:
        """One bus round: ``publish(expected)`` plays the sensors; then wait for every live agent's command."""
        lock, wake = self.inbox.lock, self.inbox.wake
        with lock:
            self.stage = stage
            self.round_cmds = {}
            expected = self.round_expected = self.live - self.silent
        publish(expected)
        last = time.monotonic()
        deadline = last + self.args.cmd_timeout
        with lock:
            while True:
                waiting = (expected & self.live) - set(self.round_cmds)
                # Every live agent silent: the clock waits for one to answer (up to the timeout), so that
                # sim time does not run out while nobody controls the robot and nobody could rejoin.
                idle = not expected and bool(self.live & self.silent) and not self.round_cmds
                if not (waiting or idle) or self.stopped:
                    break
                now = time.monotonic()
                if now - last > SELF_PAUSE:  # this process was stopped or not scheduled: not the agents' silence
                    deadline += now - last
                last = now
                left = deadline - now
                if left <= 0:
                    links = self.links(expected)
                    for i in sorted(waiting - self.silent):
                        # A neighbour silent too: i may only be waiting for its state (lockstep), so both go
                        # still for this round, and i rejoins at the next one, which it plays without it.
                        link = links.get(i, ALONE)
                        also = [j for j in (link.prev, link.next) if j and j in waiting]
                        self.event("stale", i, {"detected_by": "cmd timeout", "timeout_s": self.args.cmd_timeout,
                                                **({"neighbours_silent": also} if also else {})})
                        self.log.warning("segment %d silent for %.2fs; holding it still%s", i, self.args.cmd_timeout,
                                         f" (neighbour {' and '.join(map(str, also))} silent too: it may be waiting "
                                         "for its state)" if also else "")
                    self.silent |= waiting
                    break
                wake.wait(min(left, 0.05))
            cmds = {i: c for i, c in self.round_cmds.items() if i in expected}
            self.held_this_tick |= bool(self.live & self.silent)  # a live segment held still (stale_rounds)
            self.rejoin(set(self.round_cmds) - expected)
            if not self.leader_alive:
                cmds = {}  # no goal: hold still (consensus alone would move the tip by O(dt^2) per step)
        return cmds

    def run_lockstep(self, ticks: int, stop: StopFlag) -> None:
        """The lockstep clock: one step a tick, each from the bus rounds of its integrator's stages.

        Euler on a chain of up to ROWS_MAX segments keeps the state as float rows (``plant.rows``,
        numpy's bits without numpy's per-call cost); any other run keeps it as arrays.
        """
        n = self.n
        on_rows = self.args.integrator == "euler" and n <= ROWS_MAX
        state = (self.p.tolist(), self.R.reshape(n, 9).tolist()) if on_rows else (self.p, self.R)
        advance = self._advance_rows if on_rows else self._advance_arrays
        try:
            for k in range(ticks + 1):
                self.tick = k
                tip = rows.tip(*state) if on_rows else tip_position(*state).tolist()
                self.tips.append(tip)
                if k == ticks or stop or self.stopped:
                    break
                t_start = time.perf_counter()
                self.held_this_tick = False
                stepped, finite = advance(state, tip)
                self.tick_seconds.append(time.perf_counter() - t_start)
                self.stale_rounds += self.held_this_tick
                if finite:
                    state = stepped
                else:
                    self.rejects.reject("nonfinite", f"tick {k}: integration gave a non-finite state; held")
        finally:
            self.p, self.R = (np.array(state[0]), np.array(state[1]).reshape(n, 3, 3)) if on_rows else state
        self.stage = 0
        self.publish(self.p, self.R, 0, self.live - self.silent, final=True)  # the last configuration, for the record

    def _advance_arrays(self, state: tuple[np.ndarray, np.ndarray], _tip: list[float]) -> tuple[tuple, bool]:
        """One step of the run's integrator on arrays (a bus round per stage), and whether it is finite."""
        p, R = step(self.args.integrator, *state, self.dt, self.lockstep_rates)
        return (p, R), bool(np.all(np.isfinite(p)) and np.all(np.isfinite(R)))

    def _advance_rows(self, state: tuple[list, list], tip: list[float]) -> tuple[tuple, bool]:
        """One Euler step on float rows (one bus round), and whether it is finite; a step that turns a
        segment by 0.1 rad or more is numpy's."""
        p_rows, r_rows = state
        n = self.n
        cmds = self.lockstep_round(0, lambda expected: self.publish_rows(p_rows, r_rows, tip, 0, expected))
        v_rows = [cmds[i][0] if i in cmds else ZERO for i in range(1, n + 1)]
        w_rows = [cmds[i][1] if i in cmds else ZERO for i in range(1, n + 1)]
        stepped = rows.euler(p_rows, r_rows, self.dt, v_rows, w_rows)
        if stepped is None:
            p, R = step("euler", np.array(p_rows), np.array(r_rows).reshape(n, 3, 3), self.dt,
                        lambda *_: (np.array(v_rows), np.array(w_rows)))
            stepped = p.tolist(), R.reshape(n, 9).tolist()
        return stepped, rows.all_finite(stepped[0]) and rows.all_finite(stepped[1])

    # ------------------------------------------------------------------ realtime

    def run_realtime(self, ticks: int, stop: StopFlag) -> None:
        period = 1.0 / self.args.rate
        stale = realtime_stale(self.args.stale, self.args.rate)
        if stale > self.args.stale:
            self.log.info("--stale %g s is shorter than this rate allows; commands count as stale after %g s",
                          self.args.stale, stale)
        next_t = time.monotonic()
        for k in range(ticks + 1):
            self.tick = k
            self.tips.append(tip_position(self.p, self.R).tolist())
            with self.inbox.lock:
                self.mark_stale_realtime(time.monotonic(), stale)
                active = self.live - self.silent
                if self.live & self.silent:  # a tick with some live segment held still (as in lockstep)
                    self.stale_rounds += 1
            self.publish(self.p, self.R, 0, active, final=k == ticks)
            if k == ticks or stop or self.stopped:
                break
            next_t += period
            while True:
                left = next_t - time.monotonic()
                if left <= 0:
                    break
                self.drain(left)
            self.drain(0)
            if time.monotonic() - next_t > 0.5 * period:
                self.deadline_misses += 1
                if time.monotonic() - next_t > period:
                    next_t = time.monotonic()  # do not try to catch up a backlog
            now = time.monotonic()
            with self.inbox.lock:
                latest = [(i, c) for i, c in self.latest_cmds.items()
                          if i in self.live and i not in self.silent and self.leader_alive]
            v, w = rates_array(self.n, {i: (vi, wi) for i, (vi, wi, t_recv) in latest if now - t_recv <= stale})
            p, R = step("euler", self.p, self.R, self.dt, lambda *_, v=v, w=w: (v, w))
            if np.all(np.isfinite(p)) and np.all(np.isfinite(R)):
                self.p, self.R = p, R

    def mark_stale_realtime(self, now: float, stale: float) -> None:
        """Realtime staleness: a live agent whose newest command is older than ``stale`` s is silent."""
        if self.tick * self.dt < 2 * stale * self.args.time_scale:
            return  # the first commands are still on their way
        for i in self.live:
            cmd = self.latest_cmds.get(i)
            fresh = cmd is not None and now - cmd[2] <= stale
            if not fresh and i not in self.silent:
                self.silent.add(i)
                self.event("stale", i, {"detected_by": "command age", "stale_s": stale})
                self.log.warning("segment %d: no command for %.2fs; holding it still", i, stale)
            elif fresh and i in self.silent:
                self.rejoin({i})

    # ------------------------------------------------------------------ start

    def missing(self) -> list[int]:
        """Slots 1..N that no agent's liveliness token holds right now."""
        return sorted(set(range(1, self.n + 1)) - self.live)

    def waiting_line(self, waited: float) -> str:
        """What the start still waits for: ``waiting 5s for segments [...] (...), the leader, the recorder``."""
        missing = self.missing()
        reserved = self.claims.snapshot()["reserved"]
        what = [f"{len(missing)} of {self.n} segments {_brief_list(missing)}"
                + (f" ({sorted(reserved)} claimed, token pending)" if reserved else "")] if missing else []
        what += [] if self.leader_alive else ["the leader"]
        what += [] if self.recorder_alive else ["the recorder"]
        return f"waiting {waited:.0f}s for {', '.join(what) or 'nothing'}"

    def wait_for_agents(self, timeout: float, stop: StopFlag, report_every: float = 5.0) -> list[int]:
        """Wait until every slot 1..N is held by a token and the leader is up; return the missing slots.

        Fixed-index agents hold their slot by declaring its token; ``--index auto``
        agents claim one first (``concord/<robot>/claim``).  Every ``report_every``
        s the log names the slots still missing and those claimed but not yet held.
        """
        start = time.monotonic()
        deadline = start + timeout
        next_report = start + report_every
        while not stop:
            self.drain(0.05)
            if len(self.live) == self.n and self.leader_alive and self.recorder_alive:
                return []
            now = time.monotonic()
            if now > deadline:
                break
            if now >= next_report:
                next_report = now + report_every
                self.log.info("%s", self.waiting_line(now - start))
        return self.missing()


def latency_percentiles(seconds: list[float]) -> dict[str, float | None]:
    """p50 and p99 of the lockstep tick latency, in ms."""
    if not seconds:
        return {"tick_p50_ms": None, "tick_p99_ms": None}
    ms = np.array(seconds) * 1e3
    return {"tick_p50_ms": float(np.percentile(ms, 50)), "tick_p99_ms": float(np.percentile(ms, 99))}


#: The plant's run flags: flag, type (or choices), environment variable, default, help.
_FLAGS: tuple[tuple[str, type | tuple[str, ...], str, str, str], ...] = (
    ("--segments", int, "CONCORD_SEGMENTS", "5", "N, the segments it integrates"),
    ("--segment-length", float, "CONCORD_SEGMENT_LENGTH", "1.0", "arc length of each segment at the start, cm"),
    ("--init-bend", float, "CONCORD_INIT_BEND", "0.3", "bend angle of each segment at the start, rad"),
    ("--dt", float, "CONCORD_DT", "0.01", "lockstep: step, simulated s (realtime steps time-scale / rate)"),
    ("--duration", float, "CONCORD_DURATION", "40", "simulated s to run"),
    ("--integrator", ("euler", "rk4"), "CONCORD_INTEGRATOR", "euler", "lockstep integrator (realtime is euler)"),
    ("--mode", ("lockstep", "realtime"), "CONCORD_MODE", "lockstep",
     "lockstep: the plant is the clock; realtime: a fixed wall-clock period (agents follow)"),
    ("--rate", float, "CONCORD_RATE", "100", "realtime: Hz"),
    ("--time-scale", float, "CONCORD_TIME_SCALE", "1", "realtime: simulated s per wall s"),
    ("--cmd-timeout", float, "CONCORD_CMD_TIMEOUT", "1.0", "lockstep: hold a silent agent still after this many s"),
    ("--stale", float, "CONCORD_STALE", "0.1", "realtime: a command older than this many wall s counts as zero"),
    ("--start-timeout", float, "CONCORD_START_TIMEOUT", "30",
     "wall s to wait for every agent and the leader before tick 0"),
)


def build_parser() -> ProcessArgumentParser:
    env = os.environ.get
    parser = ProcessArgumentParser(prog="python -m plant", description=__doc__.splitlines()[0],
                                   formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for flag, kind, var, default, text in _FLAGS:
        extra = {"choices": kind} if isinstance(kind, tuple) else {"type": kind}
        parser.add_argument(flag, default=parser.env(flag, var, default), help=f"{text} (env {var})", **extra)
    parser.add_argument("--claim-hold", type=float, default=parser.env("--claim-hold", "CONCORD_CLAIM_HOLD", "5"),
                        help="--index auto: s a claimed slot stays reserved until the claimer's token appears")
    parser.add_argument("--wait-recorder", action="store_true",
                        help="also wait for the recorder's token (concord/<robot>/recorder/alive) before tick 0")
    parser.add_argument("--bridge", action="store_true", default=env("CONCORD_REPAIR") == "bridge",
                        help="neighbours of a dead segment sum over each other (repair: bridge)")
    parser.add_argument("--result", default=parser.env("--result", "CONCORD_RESULT"),
                        help="write the run's tips and final state here (JSON; env CONCORD_RESULT)")
    add_bus_arguments(parser)
    return parser


def _check(args: argparse.Namespace, origin: Callable[[str], str] = str) -> str | None:
    """The first problem with the run flags, naming each value as ``origin`` does (a flag or its variable)."""
    for name in ("segment_length", "dt", "duration", "rate", "time_scale", "cmd_timeout", "stale", "start_timeout",
                 "claim_hold"):
        value = getattr(args, name)
        if not math.isfinite(value) or value <= 0:
            return f"{origin('--' + name.replace('_', '-'))}: must be a finite number > 0"
    if not 1 <= args.segments <= MAX_SEGMENTS:
        return f"{origin('--segments')}: must be between 1 and {MAX_SEGMENTS}"
    if os.environ.get("CONCORD_REPAIR", "none") not in ("none", "bridge", ""):
        return f"CONCORD_REPAIR: must be none or bridge, got {os.environ['CONCORD_REPAIR'][:20]!r}"
    if args.result and (Path(args.result).is_dir() or not Path(args.result).parent.is_dir()):
        return f"{origin('--result')}: cannot write {args.result} (a directory, or in a directory that does not exist)"
    if not math.isfinite(args.init_bend):
        return f"{origin('--init-bend')}: must be finite"
    return None


def _no_agents_hint(args: argparse.Namespace) -> str:
    """What to check when no agent came: the by-hand recipe on a peer bus, the agents' router otherwise."""
    if args.profile == "peer":
        return "is every process on this bus? (give this plant --listen ENDPOINT and the others --connect ENDPOINT)"
    return ("did any agent start, on the same router? (under compose: docker-compose up --scale segment=N; "
            "every agent needs the router's endpoint, CONCORD_CONNECT)")


def realtime_stale(stale: float, rate: float) -> float:
    """The realtime staleness limit: ``stale`` s, but never under 2.5 periods.

    A command is held a whole period before the next one comes, so a limit under
    one period would hold every segment still at low rates (1 Hz with the 0.1 s default).
    """
    return max(stale, 2.5 / rate)


def rates_array(n: int, cmds: dict[int, tuple[Vec, Vec]]) -> tuple[np.ndarray, np.ndarray]:
    """The (N, 3) rates ``v`` and ``omega`` of one round; a segment without a command holds still."""
    v, w = np.zeros((n, 3)), np.zeros((n, 3))
    if cmds:
        rows = np.array(list(cmds), dtype=np.intp) - 1
        v[rows] = [c[0] for c in cmds.values()]
        w[rows] = [c[1] for c in cmds.values()]
    return v, w


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    problem = _check(args, parser.origin)
    if problem:
        print(f"plant: error: {problem}", file=sys.stderr)
        return 2
    if args.mode == "realtime":
        args.dt = args.time_scale / args.rate
    ticks = round(args.duration / args.dt)
    log = setup_logging("plant")
    stop = StopFlag()
    try:
        bus = Bus.from_args(args, name="plant")
    except ValueError as exc:
        print(f"plant: error: {exc}", file=sys.stderr)
        return 2
    install_delay_hook(bus, "plant")
    plant = Plant(bus, args, log)
    status = "ok"
    t0 = time.monotonic()
    missing: list[int] = []
    leader_at_start = True
    try:
        missing = plant.wait_for_agents(args.start_timeout, stop)
        leader_at_start = plant.leader_alive or bool(stop)
        if not plant.live and not stop:  # nobody to control the robot: no run at all
            status = "no_agents"
            log.error("no segment agent joined within %g s; %s", args.start_timeout, _no_agents_hint(args))
            return 3
        if (missing or not plant.leader_alive) and not stop:  # (stopped while it waited: it starts nothing)
            log.warning("starting without segments %s%s", missing, "" if plant.leader_alive else " and the leader")
            plant.event("start_incomplete", detail={"missing": missing, "leader": plant.leader_alive,
                                                    "claimed": sorted(plant.claims.snapshot()["reserved"])})
        start = {"segments": args.segments, "mode": args.mode, "ticks": ticks, "dt": args.dt,
                 "integrator": args.integrator if args.mode == "lockstep" else "euler",
                 "segment_length": args.segment_length, "init_bend": args.init_bend}
        with plant.inbox.lock:
            plant.start_detail = start
            plant.event("start", detail=start)
        if not stop:
            log.info("start: %d segments, %s, %d ticks of %g s", args.segments, args.mode, ticks, args.dt)
        t0 = time.monotonic()
        if args.mode == "lockstep":
            plant.run_lockstep(ticks, stop)
        else:
            plant.run_realtime(ticks, stop)
        if stop or plant.stopped:
            status = "stopped"
    finally:
        wall = time.monotonic() - t0
        done = max(len(plant.tips) - 1, 0)
        plant.event("run_end", detail={"status": status, "ticks": done})
        stats = {
            "process": "plant", "status": status, "ticks": done, "wall": wall,
            "ticks_per_s": done / wall if wall > 0 else None,
            "achieved_rate_hz": done / wall if wall > 0 else None,
            "deadline_misses": plant.deadline_misses, "stale_rounds": plant.stale_rounds,
            "rejected": plant.rejects.total, "rejected_by_reason": plant.rejects.by_reason,
            "dt": args.dt, "start_missing": missing, "start_without_leader": not leader_at_start,
            **latency_percentiles(plant.tick_seconds),
        }
        try:
            if args.result:
                if kept := keep_earlier(args.result):
                    log.warning("%s held an earlier run's result: kept as %s", args.result, kept)
                write_atomically(Path(args.result), json.dumps({
                    **stats, "tips": plant.tips, "p": plant.p.tolist(), "R": plant.R.tolist(),
                }))
        except OSError as exc:
            log.error("cannot write the result %s (%s)", args.result, exc.strerror or exc)
            status = "no result"
        finally:
            plant.rejects.flush()
            emit_stats(stats)
            bus.close()
    if status == "stopped" and stop.signal is not None:
        return 128 + stop.signal  # a stop asked for (docker-compose down, Ctrl-C) is no failed run
    return 0 if status == "ok" else 3
