"""The bare loop: the lockstep message graph of ``concord up`` with nothing else in it.

A plant, N agents and a leader run as separate processes over zenoh, as in a
real run, and move the same messages per tick: N senses and the tip from the
plant, a state and a command from every agent, the term from the leader to
agent N, through the same ``Bus`` (session, publishers, subscriptions).
Payloads are fixed ``struct`` records and nothing is validated, no law is
computed and nothing is logged.  Its ticks/s, measured in the same
invocation as the real loop, is what this machine allows for that message
graph; the real loop's ratio to it is the cost of everything concord adds.

With ``--rate`` the loop runs in realtime instead, as ``concord up --mode realtime`` does: the
plant publishes a tick's senses on every period of its own clock and steps with the newest
command of each agent, and every agent answers a sense at once with its neighbours' newest
states.  :func:`bare_realtime` reports what ``concord bench realtime`` reports of a realtime
run (deadline misses, stale ticks, sense-to-command latency) and the CPU of every process,
the yardstick of what the message graph alone takes at that rate (docs/bench_loop.md).

``python -m concord.bench.bare --role plant|agent|leader ...``; :func:`bare_loop` and
:func:`bare_realtime` start the whole set and return the plant's figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import threading
import time

from bus_config import defaults as D
from bus_config.node.proc import exit_process
from bus_config.node.sched import fifo_threads, run_on_fifo
from concord.bench.bus import children_cpu_seconds, cpu_seconds
from concord.bench.variants import VARIANTS, Variant

WARMUP_TICKS = 100
RECORD = struct.Struct("<q12d")  # tick, then p (3) and a rotation (9): a sense, a state or the tip
RATES = struct.Struct("<q6d")  # tick, v, omega: a command
TERM = struct.Struct("<q3d")  # tick, u
RESEND_S = 0.05  # tick 0 is re-sent until every process has answered (links come up one by one)
START_TIMEOUT_S = 60.0


def _bus(endpoint: str, listen: bool, name: str):
    """A peer session on loopback, opened and delivered as every concord process's (``transport.bus.Bus``)."""
    from bus_config.transport.bus import Bus

    return Bus.open("peer", [endpoint] if listen else [], [] if listen else [endpoint], robot="bench", name=name)


class _CommandsByCondition:
    """The plant's commands of a tick, filled by the subscription's thread; the main thread waits on a Condition."""

    def __init__(self, bus, segments: int) -> None:
        self.cond, self.current, self.cmds, self.segments = threading.Condition(), 0, {}, segments
        bus.subscribe("bare/*/cmd", self._on_cmd)

    def _on_cmd(self, key: str, payload: bytes) -> None:
        tick, *rates = RATES.unpack(payload)
        with self.cond:
            if tick == self.current:
                self.cmds[int(key.split("/")[1])] = rates
                if len(self.cmds) == self.segments:
                    self.cond.notify()

    def begin(self, tick: int) -> None:
        with self.cond:
            self.current = tick
            self.cmds.clear()

    def wait(self, timeout: float) -> dict | None:
        with self.cond:
            if self.cond.wait_for(lambda: len(self.cmds) == self.segments, timeout):
                return dict(self.cmds)
            return None


class _CommandsByChannel:
    """The plant's commands of a tick, taken by the main thread itself from the subscription's FIFO."""

    def __init__(self, bus, segments: int) -> None:
        self.sub, self.current, self.cmds, self.segments = bus.channel("bare/*/cmd"), 0, {}, segments

    def begin(self, tick: int) -> None:
        self.current, self.cmds = tick, {}

    def _take(self, sample) -> None:
        tick, *rates = RATES.unpack(sample.payload.to_bytes())
        if tick == self.current:
            self.cmds[int(str(sample.key_expr).split("/")[1])] = rates

    def wait(self, timeout: float) -> dict | None:
        deadline = time.perf_counter() + timeout
        while len(self.cmds) < self.segments:
            if timeout >= 1.0:  # a running loop blocks on the FIFO (the caller's timeout is a failure anyway)
                self._take(self.sub.recv())
                continue
            sample = self.sub.try_recv()
            if sample is not None:
                self._take(sample)
            elif time.perf_counter() >= deadline:
                return None
            else:
                time.sleep(0.001)
        return self.cmds


class _NewestCommands:
    """A realtime plant's commands: each agent's newest (its tick, rates, arrival), and each sense-to-command
    latency; :meth:`begin` and :meth:`wait` serve the lockstep ticks that bring the links up first."""

    def __init__(self, bus, segments: int) -> None:
        self.cond, self.current, self.segments = threading.Condition(), 0, segments
        self.newest: dict[int, tuple[int, list[float], float]] = {}
        self.sent: dict[int, float] = {}  # tick -> when its senses went out (realtime ticks only)
        self.latencies: list[float] = []
        bus.subscribe("bare/*/cmd", self._on_cmd)

    def _on_cmd(self, key: str, payload: bytes) -> None:
        now = time.monotonic()
        tick, *rates = RATES.unpack(payload)
        with self.cond:
            self.newest[int(key.split("/")[1])] = (tick, rates, now)
            sent = self.sent.get(tick)  # every agent's answer to a tick counts
            if sent is not None:
                self.latencies.append(now - sent)
            if tick == self.current and self._answered():
                self.cond.notify()

    def _answered(self) -> bool:
        return sum(t == self.current for t, _r, _at in self.newest.values()) == self.segments

    def begin(self, tick: int) -> None:
        with self.cond:
            self.current = tick

    def wait(self, timeout: float) -> dict | None:
        with self.cond:
            if self.cond.wait_for(self._answered, timeout):
                return {i: r for i, (_t, r, _at) in self.newest.items()}
            return None

    def sensed(self, tick: int, at: float) -> None:
        """Tick ``tick``'s senses went out at ``at``; the record of ticks long past is let go."""
        with self.cond:
            self.sent[tick] = at
            self.sent.pop(tick - 1000, None)


def any_stale(newest: dict[int, float], segments: int, now: float, limit: float) -> bool:
    """Whether some agent's newest command arrived more than ``limit`` s before ``now`` (or never): a stale tick,
    as the realtime plant counts one (its ``stale`` limit, ``bus_config.defaults.realtime_stale``)."""
    return any(now - newest.get(i, -math.inf) > limit for i in range(1, segments + 1))


def percentile_ms(seconds: list[float], q: float) -> float | None:
    """The ``q``-th percentile of ``seconds`` (nearest rank), in ms; None for none."""
    if not seconds:
        return None
    ordered = sorted(seconds)
    return 1e3 * ordered[min(len(ordered) - 1, max(0, math.ceil(q / 100.0 * len(ordered)) - 1))]


def _lockstep_ticks(commands, publish, segments: int, ticks: int, opened: float) -> None:
    """``ticks`` lockstep ticks (tick 0 re-sent until every agent has answered): the links are up after them."""
    for k in range(ticks):
        commands.begin(k)
        while True:
            publish(k)
            if commands.wait(RESEND_S if k == 0 else 30.0) is not None:
                break
            if k or time.perf_counter() - opened > START_TIMEOUT_S:
                raise RuntimeError(f"bare plant: tick {k} got fewer than {segments} commands")


def run_plant_realtime(endpoint: str, segments: int, rate: float, duration: float, rt_priority: int = 0) -> dict:
    """The realtime clock: every period the senses and the tip of the next tick, the state stepped with the newest
    commands; deadline misses and stale ticks counted as ``plant.core`` counts them."""
    if rt_priority:
        run_on_fifo(rt_priority)  # before the session opens: zenoh's threads inherit it
    bus = _bus(endpoint, True, "bare-plant")
    senses = [bus.publisher(f"bare/{i}/sense", express=True, drop=True) for i in range(1, segments + 1)]
    tip = bus.publisher("bare/tip", express=True, drop=True)
    quit_ = bus.publisher("bare/quit", express=True)
    commands = _NewestCommands(bus, segments)
    p = [[0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] for _ in range(segments)]

    def publish(k: int) -> None:
        tip(RECORD.pack(k, *p[-1]))
        for i in range(segments):
            senses[i](RECORD.pack(k, *p[i]))

    period, limit = 1.0 / rate, D.realtime_stale(D.STALE, rate)
    ticks = max(1, round(rate * duration))
    try:
        _lockstep_ticks(commands, publish, segments, WARMUP_TICKS, time.perf_counter())
        commands.latencies.clear()
        misses = stale = 0
        start, cpu0 = time.monotonic(), cpu_seconds()
        next_t = start
        for k in range(WARMUP_TICKS, WARMUP_TICKS + ticks):
            next_t += period
            wait = next_t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            now = time.monotonic()
            late = now - next_t
            if late > 0.5 * period:  # as plant.core's _note_lateness
                misses += 1
                if late > period:
                    next_t = now
            with commands.cond:
                newest = dict(commands.newest)
            if now - start >= 2 * limit and any_stale({i: at for i, (_t, _r, at) in newest.items()},
                                                              segments, now, limit):
                stale += 1
            for i, (_t, v, at) in newest.items():
                if now - at <= limit:
                    row = p[i - 1]
                    row[0] += period * v[0]
                    row[1] += period * v[1]
                    row[2] += period * v[2]
            commands.sensed(k, time.monotonic())
            publish(k)
        seconds, cpu = time.monotonic() - start, cpu_seconds() - cpu0
        on_fifo, threads = fifo_threads(rt_priority) if rt_priority else (0, 0)
    finally:
        for _ in range(3):
            quit_(b"1")
            time.sleep(0.05)
        bus.close()
    with commands.cond:
        lat = list(commands.latencies)
    return {"loop": "bare", "segments": segments, "rate_hz": rate, "duration_s": duration, "status": "ok",
            "ticks": ticks, "seconds": seconds, "achieved_rate_hz": ticks / seconds, "deadline_misses": misses,
            "stale_rounds": stale, "sense_to_cmd_p50_ms": percentile_ms(lat, 50),
            "sense_to_cmd_p99_ms": percentile_ms(lat, 99), "plant_cpu_s": cpu, "rt_priority": rt_priority,
            "plant_fifo_threads": on_fifo if rt_priority else None, "plant_threads": threads if rt_priority else None}


def run_plant(endpoint: str, segments: int, ticks: int) -> dict:
    """The clock: tick k publishes the senses and the tip, then waits for all N commands of k."""
    bus = _bus(endpoint, True, "bare-plant")
    senses = [bus.publisher(f"bare/{i}/sense", express=True) for i in range(1, segments + 1)]
    tip, quit_ = bus.publisher("bare/tip", express=True), bus.publisher("bare/quit", express=True)
    wait = os.environ.get("CONCORD_PLANT_WAIT") or "condition"
    commands = (_CommandsByChannel if wait == "channel" else _CommandsByCondition)(bus, segments)
    p = [[0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] for _ in range(segments)]  # p, then R = I
    total = WARMUP_TICKS + ticks
    start, opened = (0.0, 0.0), time.perf_counter()
    try:
        for k in range(total):
            if k == WARMUP_TICKS:
                start = (time.perf_counter(), cpu_seconds())
            commands.begin(k)
            while True:
                tip(RECORD.pack(k, *p[-1]))
                for i in range(segments):
                    senses[i](RECORD.pack(k, *p[i]))
                rates = commands.wait(RESEND_S if k == 0 else 30.0)
                if rates is not None:
                    break
                if k or time.perf_counter() - opened > START_TIMEOUT_S:
                    raise RuntimeError(f"bare plant: tick {k} got {len(commands.cmds)} of {segments} commands")
            for i in range(segments):
                row, v = p[i], rates[i + 1]
                row[0] += 1e-3 * v[0]
                row[1] += 1e-3 * v[1]
                row[2] += 1e-3 * v[2]
        seconds, cpu = time.perf_counter() - start[0], cpu_seconds() - start[1]
    finally:
        for _ in range(3):
            quit_(b"1")
            time.sleep(0.05)
        bus.close()
    return {"segments": segments, "ticks": ticks, "seconds": seconds, "ticks_per_s": ticks / seconds,
            "plant_cpu_s": cpu}


def run_agent(endpoint: str, segments: int, index: int, realtime: bool = False) -> None:
    """Sense k in, state k out; the neighbours' states (and at the end the term) of k in, command k out.

    ``realtime``: the command goes out with the state, from the neighbours' newest states (and term), as a
    realtime agent answers (``segment_agent.core``)."""
    bus = _bus(endpoint, False, f"bare-seg{index}")
    state = bus.publisher(f"bare/{index}/state", express=True, drop=realtime)
    cmd = bus.publisher(f"bare/{index}/cmd", express=True, drop=realtime)
    neighbours = [j for j in (index - 1, index + 1) if 1 <= j <= segments]
    lock, done = threading.Lock(), threading.Event()
    mine: dict[int, tuple] = {}
    inputs: dict[int, dict] = {}
    needs = len(neighbours) + (index == segments)

    def try_cmd(tick: int) -> None:
        got, p = inputs.get(tick, {}), mine.get(tick)
        if p is None or len(got) < needs:
            return
        u = [sum(x[c] for x in got.values()) - len(got) * p[c] for c in range(3)]
        cmd(RATES.pack(tick, *u, 0.0, 0.0, 0.0))
        for old in [t for t in inputs if t <= tick]:
            del inputs[old]
        mine.pop(tick - 1, None)

    newest: dict[str, list] = {}

    def on_sense(_key: str, payload: bytes) -> None:
        tick, *values = RECORD.unpack(payload)
        with lock:
            state(payload)
            if realtime:
                u = [sum(x[c] for x in newest.values()) - len(newest) * values[c] for c in range(3)]
                cmd(RATES.pack(tick, *u, 0.0, 0.0, 0.0))
                return
            mine[tick] = values
            try_cmd(tick)

    def on_input(key: str, payload: bytes) -> None:
        source = key.split("/")[1]
        tick, *values = (TERM if source == "term" else RECORD).unpack(payload)
        with lock:
            if realtime:
                newest[source] = values
                return
            inputs.setdefault(tick, {})[source] = values
            try_cmd(tick)

    bus.subscribe(f"bare/{index}/sense", on_sense)
    for j in neighbours:
        bus.subscribe(f"bare/{j}/state", on_input)
    if index == segments:
        bus.subscribe("bare/term/u", on_input)
    bus.subscribe("bare/quit", lambda _k, _p: done.set())
    done.wait(600.0)
    bus.close()


def run_leader(endpoint: str, realtime: bool = False) -> None:
    """The tip in, the term out (to the end agent)."""
    bus = _bus(endpoint, False, "bare-leader")
    term, done = bus.publisher("bare/term/u", express=True, drop=realtime), threading.Event()

    def on_tip(_key: str, payload: bytes) -> None:
        tick, x, y, z, *_ = RECORD.unpack(payload)
        term(TERM.pack(tick, -x, -y, -z))

    bus.subscribe("bare/tip", on_tip)
    bus.subscribe("bare/quit", lambda _k, _p: done.set())
    done.wait(600.0)
    bus.close()


def bare_loop(segments: int, ticks: int, timeout: float = 600.0, variant: Variant | None = None) -> dict:
    """Start the plant, N agents and the leader; the plant's figures (every child is reaped).

    ``variant``: how every process moves its messages (None: the default).
    """
    return _run_set(segments, ["--ticks", str(ticks)], timeout, variant)


def bare_realtime(segments: int, rate: float, duration: float, rt_priority: int = 0,
                  timeout: float | None = None) -> dict:
    """The bare loop in realtime at ``rate`` Hz for ``duration`` s, the plant on SCHED_FIFO at ``rt_priority``
    (0: the OS's scheduling): the plant's figures, with ``cpu_s``, the CPU of every process of the set, and
    ``cores_busy``, that over the run's wall time."""
    limit = timeout if timeout is not None else START_TIMEOUT_S + 2.0 * duration + 30.0
    return _run_set(segments, ["--rate", repr(rate), "--duration", repr(duration), "--rt-priority",
                               str(rt_priority)], limit, None, realtime=True)


def _run_set(segments: int, plant_args: list[str], timeout: float, variant: Variant | None,
             realtime: bool = False) -> dict:
    from bus_config.transport.session import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = [sys.executable, "-m", "concord.bench.bare", "--endpoint", endpoint, "--segments", str(segments)]
    mode = ["--realtime"] if realtime else []
    env = (variant or VARIANTS["default"]).env()
    cpu0, wall0 = children_cpu_seconds(), time.monotonic()
    plant = subprocess.Popen([*base, "--role", "plant", *plant_args], stdout=subprocess.PIPE, text=True, env=env)
    others = [subprocess.Popen([*base, "--role", "agent", "--index", str(i), *mode], env=env)
              for i in range(1, segments + 1)]
    others.append(subprocess.Popen([*base, "--role", "leader", *mode], env=env))
    try:
        out, _ = plant.communicate(timeout=timeout)
        if plant.returncode == 0:
            for proc in others:  # they leave on the plant's quit message
                proc.wait(timeout=10.0)
    finally:
        for proc in [plant, *others]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if plant.returncode:
        raise RuntimeError(f"the bare loop's plant failed (exit {plant.returncode})")
    result = json.loads(out.strip().splitlines()[-1])
    if realtime:  # every child is reaped: their CPU is in this process's children's
        result["cpu_s"] = children_cpu_seconds() - cpu0
        result["cores_busy"] = result["cpu_s"] / (time.monotonic() - wall0)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m concord.bench.bare", description=__doc__.splitlines()[0])
    parser.add_argument("--role", choices=("plant", "agent", "leader"), required=True)
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--segments", type=int, required=True)
    parser.add_argument("--ticks", type=int, default=1000)
    parser.add_argument("--index", type=int, default=1)
    parser.add_argument("--rate", type=float, help="plant: realtime at this rate, Hz (else lockstep)")
    parser.add_argument("--duration", type=float, default=10.0, help="plant, realtime: s")
    parser.add_argument("--rt-priority", type=int, default=0, dest="rt_priority",
                        help="plant, realtime: its threads' SCHED_FIFO priority (0: the OS's scheduling)")
    parser.add_argument("--realtime", action="store_true", help="agent, leader: answer as in a realtime run")
    args = parser.parse_args(argv)
    if args.segments < 1 or args.ticks < 1 or not 1 <= args.index <= args.segments:
        print("bench_bare: error: need --segments >= 1, --ticks >= 1 and 1 <= --index <= N", file=sys.stderr)
        return 2
    realtime = args.rate is not None
    if realtime and not (0 < args.rate <= D.MAX_REALTIME_RATE and 0 < args.duration <= 3600
                         and 0 <= args.rt_priority <= D.MAX_RT_PRIORITY):
        print(f"bench_bare: error: need 0 < --rate <= {D.MAX_REALTIME_RATE:g}, 0 < --duration <= 3600 and"
              f" 0 <= --rt-priority <= {D.MAX_RT_PRIORITY}", file=sys.stderr)
        return 2
    os.environ.setdefault("CONCORD_LOG", "WARNING")
    if args.role == "plant":
        result = (run_plant_realtime(args.endpoint, args.segments, args.rate, args.duration, args.rt_priority)
                  if realtime else run_plant(args.endpoint, args.segments, args.ticks))
        print(json.dumps(result), flush=True)
    elif args.role == "agent":
        run_agent(args.endpoint, args.segments, args.index, args.realtime)
    else:
        run_leader(args.endpoint, args.realtime)
    return 0


if __name__ == "__main__":
    exit_process(main())
