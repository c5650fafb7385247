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
import os
import shutil
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from bus_config import defaults as D
from bus_config.node.args import ProcessArgumentParser
from bus_config.node.logs import ENV_LOG
from bus_config.node.proc import exit_process
from bus_config.node.sched import fifo_threads, run_on_fifo
from concord.bench.bus import children_cpu_seconds, cpu_seconds
from concord.bench.variants import DEFAULT_PLANT_WAIT, ENV_PLANT_WAIT, PLANT_WAITS, VARIANTS, Variant

if TYPE_CHECKING:  # zenoh is imported by the processes that open a bus, not by the harness that starts them
    from bus_config.transport.bus import Bus

WARMUP_TICKS = 100
RECORD = struct.Struct("<q12d")  # tick, then p (3) and a rotation (9): a sense, a state or the tip
RATES = struct.Struct("<q6d")  # tick, v, omega: a command
TERM = struct.Struct("<q3d")  # tick, u
WATCHDOG_EVERY_S = 1.0  # the channel plant's watchdog looks this often at a blocking wait
RESEND_S = 0.05  # tick 0 is re-sent until every process has answered (links come up one by one)
MAX_DURATION_S = 3600.0  # the longest realtime run (concord bench's --duration too)
DEFAULT_DURATION_S = 10.0  # a realtime plant's run when run by hand without --duration
EXIT_TRIAL_FAILED = 1  # the trial failed (a tick's commands never came): not started again, not EXIT_NO_BUS
EXIT_NO_BUS = 3  # a process could not open its bus (its port taken): the set is started again on another
PORT_ATTEMPTS = 3
#: an agent or the leader leaves on the plant's quit message, or after this (its plant gone unheard)
LIFETIME_S = D.START_TIMEOUT + MAX_DURATION_S + 60.0


def _bus(endpoint: str, listen: bool, name: str, own: str | None = None) -> Bus:
    """A peer session on loopback, opened and delivered as every concord process's (``transport.bus.Bus``);
    ``own``: an endpoint this process listens on too (a unix socket of its own, as ``concord up --link unix``)."""
    from bus_config.transport.bus import Bus

    mine = [endpoint] if listen else ([own] if own else [])
    return Bus.open("peer", mine, [] if listen else [endpoint], robot="bench", name=name)


def parse_command(key: str, payload: bytes) -> tuple[int, int, list[float]]:
    """A bare command: its segment (from ``bare/<i>/cmd``), its tick and its six rates; struct.error, ValueError or
    IndexError for one that is not."""
    tick, *rates = RATES.unpack(payload)
    return int(key.split("/")[1]), tick, rates


class _CommandsByCondition:
    """The plant's commands of a tick, filled by the subscription's thread; the main thread waits on a Condition."""

    cmds: dict[int, list[float]]  # segment -> its six rates

    def __init__(self, bus, segments: int) -> None:
        self.cond, self.current, self.cmds, self.segments = threading.Condition(), 0, {}, segments
        bus.subscribe("bare/*/cmd", self._on_cmd)

    def _on_cmd(self, key: str, payload: bytes) -> None:
        i, tick, rates = parse_command(key, payload)
        with self.cond:
            if tick == self.current:
                self.cmds[i] = rates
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
    """The plant's commands of a tick, taken by the main thread itself from the subscription's FIFO.

    A running loop blocks on the FIFO, which has no timeout: a watchdog thread, looking every
    ``WATCHDOG_EVERY_S``, ends the process when a tick has waited longer than its ``wait`` allowed (the
    Condition's failure, told the same way)."""

    cmds: dict[int, list[float]]  # segment -> its six rates

    def __init__(self, bus, segments: int, put_kind: Any = None, clock: Callable[[], float] = time.perf_counter,
                 watchdog: bool = True) -> None:
        self.sub, self.current, self.cmds, self.segments = bus.channel("bare/*/cmd"), 0, {}, segments
        if put_kind is None:
            import zenoh

            put_kind = zenoh.SampleKind.PUT
        self.put_kind = put_kind  # a sample of another kind (a delete) is no command, as the pump skips it
        self.clock = clock
        self.dropped = 0  # samples that were no command: another kind, or a payload that does not unpack
        self.waiting_since: float | None = None  # when the main thread began a blocking wait, and for how long
        self.allowed = 0.0
        if watchdog:  # a test drives :meth:`look` itself, on a clock of its own
            threading.Thread(target=self._watch, name="bare-plant-watchdog", daemon=True).start()

    def _watch(self) -> None:
        while True:
            time.sleep(WATCHDOG_EVERY_S)
            self.look()

    def look(self) -> bool:
        """One look of the watchdog: a blocking wait begun more than its allowance ago ends the process (exit 1,
        the Condition plant's words); True if it did (``os._exit`` does not return; a test's stand-in for it
        does)."""
        since = self.waiting_since
        if since is None or self.clock() - since <= self.allowed:
            return False
        print(f"bench_bare: error: bare plant: tick {self.current} got {len(self.cmds)} of "
              f"{self.segments} commands", file=sys.stderr, flush=True)
        os._exit(1)
        return True

    def begin(self, tick: int) -> None:
        self.current, self.cmds = tick, {}

    def _take(self, sample) -> None:
        if sample.kind != self.put_kind:
            self.dropped += 1
            return
        try:
            i, tick, rates = parse_command(str(sample.key_expr), sample.payload.to_bytes())
        except (struct.error, ValueError, IndexError):
            self.dropped += 1
            return
        if tick == self.current:
            self.cmds[i] = rates

    def wait(self, timeout: float) -> dict | None:
        if timeout >= 1.0:  # a running loop blocks on the FIFO (the caller's timeout is a failure anyway)
            self.allowed, self.waiting_since = timeout, self.clock()
            try:
                while len(self.cmds) < self.segments:
                    self._take(self.sub.recv())
            finally:
                self.waiting_since = None
            return self.cmds
        deadline = time.perf_counter() + timeout
        while len(self.cmds) < self.segments:
            sample = self.sub.try_recv()
            if sample is not None:
                self._take(sample)
            elif time.perf_counter() >= deadline:
                return None
            else:
                time.sleep(0.001)
        return self.cmds


class _NewestCommands:
    """A realtime plant's commands as ``plant.core`` takes them: each agent's newest (its tick, rates, arrival),
    a command from the future, not after the agent's last one, or more than ``max_lag`` ticks old left out;
    and each sense-to-command latency.  :meth:`begin` and :meth:`wait` serve the lockstep warm-up."""

    def __init__(self, bus: Any, segments: int, max_lag: int, keep: int) -> None:
        self.cond, self.current, self.segments, self.max_lag = threading.Condition(), 0, segments, max_lag
        self.newest: dict[int, tuple[int, list[float], float]] = {}
        self.sent: dict[int, float] = {}  # tick -> when its senses went out (realtime ticks only)
        self.latencies: list[float] = []
        self.warming = True  # the lockstep warm-up: wait() is woken when every agent has answered
        bus.subscribe("bare/*/cmd", self._on_cmd, keep=keep)

    def _on_cmd(self, key: str, payload: bytes) -> None:
        now = time.monotonic()
        i, tick, rates = parse_command(key, payload)
        with self.cond:
            last = self.newest.get(i)
            if tick > self.current or (last is not None and tick <= last[0]) or self.current - tick > self.max_lag:
                return  # from the future, out of order, or answering a sense long gone (plant.core rejects it)
            self.newest[i] = (tick, rates, now)
            sent = self.sent.get(tick)  # every agent's answer to a tick counts
            if sent is not None:
                self.latencies.append(now - sent)
            if self.warming and tick == self.current and self._answered():
                self.cond.notify()

    def _answered(self) -> bool:
        return sum(t == self.current for t, _r, _at in self.newest.values()) == self.segments

    def begin(self, tick: int, at: float | None = None) -> None:
        """Tick ``tick`` is the current one; its senses go out at ``at`` (a realtime tick: latencies count)."""
        with self.cond:
            self.current = tick
            if at is not None:
                self.sent[tick] = at
                self.sent.pop(tick - self.max_lag - 1, None)

    def wait(self, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(self._answered, timeout)

    def fresh(self, now: float, limit: float) -> tuple[list[tuple[int, list[float]]], bool]:
        """The agents whose newest command arrived at most ``limit`` s before ``now``, with its rates, and whether
        some agent's is older (or missing): a stale tick."""
        with self.cond:
            newest = list(self.newest.items())
        fresh = [(i, rates) for i, (_t, rates, at) in newest if now - at <= limit]
        return fresh, len(fresh) < self.segments


def _warm_up(commands: _NewestCommands, publish: Callable[[int], None], ticks: int) -> None:
    """``ticks`` lockstep ticks, each re-sent every RESEND_S until every agent has answered it (realtime
    messages may be dropped): the plant's links to every agent and theirs back are up after them."""
    for k in range(ticks):
        commands.begin(k)
        deadline = time.monotonic() + D.START_TIMEOUT
        publish(k)
        while not commands.wait(RESEND_S):
            if time.monotonic() > deadline:
                raise RuntimeError(f"bare plant: tick {k} not answered by every agent in {D.START_TIMEOUT:g} s")
            publish(k)


def _step(p: list[list[float]], fresh: list[tuple[int, list[float]]], period: float) -> None:
    """The bare state's trivial step: each fresh command's linear rate over one period."""
    for i, v in fresh:
        row = p[i - 1]
        row[0] += period * v[0]
        row[1] += period * v[1]
        row[2] += period * v[2]


def run_plant_realtime(endpoint: str, segments: int, rate: float, duration: float,
                       rt_priority: int = D.RT_PRIORITY) -> dict:
    """The realtime clock: every period the senses and the tip of the next tick, the state stepped with the fresh
    newest commands; deadline misses and stale ticks counted by ``plant.core``'s rules."""
    from plant.core import latency_percentiles, period_lateness

    if rt_priority:
        run_on_fifo(rt_priority)  # before the session opens: zenoh's threads inherit it
    bus = _bus(endpoint, True, "bare-plant")
    senses = [bus.publisher(f"bare/{i}/sense", express=True, drop=True) for i in range(1, segments + 1)]
    tip = bus.publisher("bare/tip", express=True, drop=True)
    quit_ = bus.publisher("bare/quit", express=True)
    period, limit = 1.0 / rate, D.realtime_stale(D.STALE, rate)
    commands = _NewestCommands(bus, segments, D.periods_in(limit, rate), D.CMD_KEEP_PER_SEGMENT * segments)
    p = [[0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] for _ in range(segments)]

    def publish(k: int) -> None:
        tip(RECORD.pack(k, *p[-1]))
        for i in range(segments):
            senses[i](RECORD.pack(k, *p[i]))

    ticks = realtime_ticks(rate, duration)
    misses = stale = 0
    worst: float | None = None  # the most any missed tick began late, s
    try:
        _warm_up(commands, publish, WARMUP_TICKS)
        with commands.cond:
            commands.warming = False
            commands.latencies.clear()
        start, cpu0 = time.monotonic(), cpu_seconds()
        due = start
        for n, k in enumerate(range(WARMUP_TICKS, WARMUP_TICKS + ticks), start=1):
            due += period
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            now = time.monotonic()
            missed, next_due = period_lateness(now, due, period)
            if missed:
                misses += 1
                worst = max(worst or 0.0, now - due)
            due = next_due
            fresh, some_stale = commands.fresh(now, limit)
            stale += some_stale and n * period >= 2 * limit  # the first commands are still on their way
            _step(p, fresh, period)
            commands.begin(k, now)
            publish(k)
        seconds, cpu = time.monotonic() - start, cpu_seconds() - cpu0
        on_fifo, threads = fifo_threads(rt_priority) if rt_priority else (None, None)
    finally:
        for _ in range(3):
            quit_(b"1")
            time.sleep(0.05)
        bus.close()
    with commands.cond:
        latencies = list(commands.latencies)
    return {"loop": "bare", "segments": segments, "rate_hz": rate, "duration_s": duration, "status": "ok",
            "ticks": ticks, "seconds": seconds, "achieved_rate_hz": ticks / seconds, "deadline_misses": misses,
            "stale_rounds": stale, **latency_percentiles(latencies, "sense_to_cmd"), "plant_cpu_s": cpu,
            "worst_miss_ms": None if worst is None else worst * 1e3,
            "rt_priority": rt_priority, "plant_fifo_threads": on_fifo, "plant_threads": threads}


def realtime_ticks(rate: float, duration: float) -> int:
    """The realtime ticks of ``duration`` s at ``rate`` Hz (at least one)."""
    return max(1, round(rate * duration))


def plant_wait_from_env() -> str:
    """How the bare plant waits for its commands: ``CONCORD_PLANT_WAIT`` (unset or empty: the default); ValueError
    for another value."""
    wait = os.environ.get(ENV_PLANT_WAIT) or DEFAULT_PLANT_WAIT
    if wait not in PLANT_WAITS:
        raise ValueError(f"{ENV_PLANT_WAIT}={wait!r}: use one of {', '.join(PLANT_WAITS)}")
    return wait


def run_plant(endpoint: str, segments: int, ticks: int) -> dict:
    """The clock: tick k publishes the senses and the tip, then waits for all N commands of k."""
    bus = _bus(endpoint, True, "bare-plant")
    senses = [bus.publisher(f"bare/{i}/sense", express=True) for i in range(1, segments + 1)]
    tip, quit_ = bus.publisher("bare/tip", express=True), bus.publisher("bare/quit", express=True)
    commands = (_CommandsByChannel if plant_wait_from_env() == "channel" else _CommandsByCondition)(bus, segments)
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
                if k or time.perf_counter() - opened > D.START_TIMEOUT:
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


def run_agent(endpoint: str, segments: int, index: int, realtime: bool = False, own: str | None = None) -> None:
    """Sense k in, state k out; the neighbours' states (and at the end the term) of k in, command k out.

    ``realtime``: the command goes out with the state, from the neighbours' newest states (and term), as a
    realtime agent answers (``segment_agent.core``)."""
    bus = _bus(endpoint, False, f"bare-seg{index}", own)
    state = bus.publisher(f"bare/{index}/state", express=True, drop=realtime)
    cmd = bus.publisher(f"bare/{index}/cmd", express=True, drop=realtime)
    neighbours = [j for j in (index - 1, index + 1) if 1 <= j <= segments]
    lock, done = threading.Lock(), threading.Event()
    mine: dict[int, list[float]] = {}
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

    newest_only = 1 if realtime else 0  # a realtime agent reads the newest sense and term (segment_agent.core)
    bus.subscribe(f"bare/{index}/sense", on_sense, keep=newest_only)
    for j in neighbours:
        bus.subscribe(f"bare/{j}/state", on_input)
    if index == segments:
        bus.subscribe("bare/term/u", on_input, keep=newest_only)
    bus.subscribe("bare/quit", lambda _k, _p: done.set())
    done.wait(LIFETIME_S)
    bus.close()


def run_leader(endpoint: str, realtime: bool = False, own: str | None = None) -> None:
    """The tip in, the term out (to the end agent)."""
    bus = _bus(endpoint, False, "bare-leader", own)
    term, done = bus.publisher("bare/term/u", express=True, drop=realtime), threading.Event()

    def on_tip(_key: str, payload: bytes) -> None:
        tick, x, y, z, *_ = RECORD.unpack(payload)
        term(TERM.pack(tick, -x, -y, -z))

    bus.subscribe("bare/tip", on_tip, keep=1 if realtime else 0)  # the newest tip, as tip_leader.core reads it
    bus.subscribe("bare/quit", lambda _k, _p: done.set())
    done.wait(LIFETIME_S)
    bus.close()


def bare_loop(segments: int, ticks: int, timeout: float = 600.0, variant: Variant | None = None) -> dict:
    """Start the plant, N agents and the leader; the plant's figures (every child is reaped).

    ``variant``: how every process moves its messages (None: the default).
    """
    return _run_set(segments, ["--ticks", str(ticks)], timeout, variant)


def bare_realtime(segments: int, rate: float, duration: float, rt_priority: int = D.RT_PRIORITY,
                  timeout: float | None = None) -> dict:
    """The bare loop in realtime at ``rate`` Hz for ``duration`` s, the plant on SCHED_FIFO at ``rt_priority``
    (0: the OS's scheduling): the plant's figures, with ``cpu_s``, the CPU of every process of the set, and
    ``cores_busy``, that over the run's wall time."""
    from concord.launch.launcher import child_environment

    run_s = realtime_ticks(rate, duration) / rate
    limit = timeout if timeout is not None else 2.0 * D.START_TIMEOUT + 2.0 * run_s + 30.0
    return _run_set(segments, ["--rate", repr(rate), "--duration", repr(duration), "--rt-priority",
                               str(rt_priority)], limit, child_environment(), realtime=True)


def _run_set(segments: int, plant_args: list[str], timeout: float, variant: Variant | dict[str, str] | None,
             realtime: bool = False) -> dict:
    """The plant (``plant_args``), N agents and the leader, in the environment of ``variant`` (a dict: that
    environment itself); the plant's figures.  A plant that finds its free port taken before it listens (another
    process may take any port between the check and the bind) is started again on a new one."""
    for attempt in range(1, PORT_ATTEMPTS + 1):
        try:
            return _run_set_once(segments, plant_args, timeout, variant, realtime)
        except _PortTakenError:
            if attempt == PORT_ATTEMPTS:
                raise RuntimeError(f"the bare loop's plant found its port taken {PORT_ATTEMPTS} times") from None
    raise AssertionError("unreachable")


class _PortTakenError(Exception):
    """The bare plant could not listen on the port it was given."""


def _run_set_once(segments: int, plant_args: list[str], timeout: float, variant: Variant | dict[str, str] | None,
                  realtime: bool) -> dict:
    """One try of :func:`_run_set`: every process is reaped, by its PID, whatever happens."""
    from bus_config.transport.session import free_port, socket_dir, unix_endpoint

    if isinstance(variant, dict):
        chosen, env = None, variant
    else:
        chosen = variant or VARIANTS["default"]
        env = chosen.env()
    mode = ["--realtime"] if realtime else []
    cpu0, wall0 = children_cpu_seconds(), time.monotonic()
    plant: subprocess.Popen | None = None
    out, err = "", ""
    others: list[subprocess.Popen] = []
    sockets = None
    try:
        sockets = socket_dir() if chosen is not None and chosen.link == "unix" else None
        endpoint = unix_endpoint(sockets, "plant") if sockets else f"tcp/127.0.0.1:{free_port()}"
        base = [sys.executable, "-m", "concord.bench.bare", "--endpoint", endpoint, "--segments", str(segments)]

        def own(name: str) -> list[str]:
            return ["--listen", unix_endpoint(sockets, name)] if sockets else []

        # each in a process group of its own: a terminal's Ctrl-C reaches this process, which ends them (below)
        plant = subprocess.Popen([*base, "--role", "plant", *plant_args], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env=env, process_group=0)
        for i in range(1, segments + 1):
            others.append(subprocess.Popen([*base, "--role", "agent", "--index", str(i), *mode, *own(f"seg{i}")],
                                           env=env, process_group=0))
        others.append(subprocess.Popen([*base, "--role", "leader", *mode, *own("leader")], env=env, process_group=0))
        out, err = plant.communicate(timeout=timeout)
        if plant.returncode == 0:
            for other in others:  # they leave on the plant's quit message
                other.wait(timeout=10.0)
    finally:
        for proc in [plant, *others]:
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        if sockets is not None:
            shutil.rmtree(sockets, ignore_errors=True)
    assert plant is not None
    if plant.returncode == EXIT_NO_BUS:
        raise _PortTakenError
    if plant.returncode:
        said = [line for line in (err or "").splitlines() if line.strip()]
        why = f": {said[-1].removeprefix('bench_bare: error: ')}" if said else ""
        raise RuntimeError(f"the bare loop's plant failed (exit {plant.returncode}){why}")
    result = json.loads(out.strip().splitlines()[-1])
    if realtime:  # every child is reaped: their CPU is in this process's children's
        result["cpu_s"] = children_cpu_seconds() - cpu0
        result["cores_busy"] = result["cpu_s"] / (time.monotonic() - wall0)
    return result


def _bad_flags(args: argparse.Namespace) -> str | None:
    """What is wrong with the flags, as one line (None: nothing)."""
    if args.segments < 1 or args.ticks < 1 or not 1 <= args.index <= args.segments:
        return "need --segments >= 1, --ticks >= 1 and 1 <= --index <= N"
    if args.listen is not None:
        if args.role == "plant":
            return "--listen is an agent's or the leader's (the plant listens on --endpoint)"
        from bus_config.transport.session import split_endpoints

        try:
            if len(split_endpoints(args.listen)) != 1:
                return "--listen takes one endpoint"
        except ValueError as exc:
            return f"--listen: {exc}"
    if args.rate is None:
        given = [flag for flag, value in (("--duration", args.duration), ("--rt-priority", args.rt_priority))
                 if value is not None]
        if given:
            return f"{' and '.join(given)} need{'s' if len(given) == 1 else ''} --rate (a realtime plant)"
        return None
    if args.role != "plant":
        return "--rate is the plant's (agents and the leader take --realtime)"
    duration = DEFAULT_DURATION_S if args.duration is None else args.duration
    priority = D.RT_PRIORITY if args.rt_priority is None else args.rt_priority
    if not (0 < args.rate <= D.MAX_REALTIME_RATE and 0 < duration <= MAX_DURATION_S
            and 0 <= priority <= D.MAX_RT_PRIORITY):
        return (f"need 0 < --rate <= {D.MAX_REALTIME_RATE:g}, 0 < --duration <= {MAX_DURATION_S:g} and"
                f" 0 <= --rt-priority <= {D.MAX_RT_PRIORITY}")
    return None


def main(argv: list[str] | None = None) -> int:
    parser = ProcessArgumentParser(prog="python -m concord.bench.bare", description=__doc__.splitlines()[0],
                                   name="bench_bare")
    parser.add_argument("--role", choices=("plant", "agent", "leader"), required=True)
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--segments", type=int, required=True)
    parser.add_argument("--ticks", type=int, default=1000)
    parser.add_argument("--index", type=int, default=1)
    parser.add_argument("--rate", type=float, help="plant: realtime at this rate, Hz (else lockstep)")
    parser.add_argument("--duration", type=float, help="plant, realtime: s (default 10)")
    parser.add_argument("--rt-priority", type=int, dest="rt_priority",
                        help="plant, realtime: its threads' SCHED_FIFO priority (default 0: the OS's scheduling)")
    parser.add_argument("--realtime", action="store_true", help="agent, leader: answer as in a realtime run")
    parser.add_argument("--listen", help="agent, leader: also listen on this endpoint (a unix socket of its own)")
    args = parser.parse_args(argv)
    problem = _bad_flags(args)
    if problem is None and args.role == "plant" and args.rate is None:  # a realtime plant has one wait of its own
        try:
            plant_wait_from_env()
        except ValueError as exc:
            problem = str(exc)
    if problem:
        print(f"bench_bare: error: {problem}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    if args.rate is not None and args.rt_priority:
        from bus_config.node.sched import fifo_refusal

        refusal = fifo_refusal(args.rt_priority)
        if refusal:
            print(f"bench_bare: error: --rt-priority {args.rt_priority}: {refusal}", file=sys.stderr)
            return D.EXIT_BAD_INPUT
    os.environ.setdefault(ENV_LOG, "WARNING")
    from bus_config.transport.session import BusUnavailableError

    try:
        if args.role == "plant":
            result = (run_plant(args.endpoint, args.segments, args.ticks) if args.rate is None else
                      run_plant_realtime(args.endpoint, args.segments, args.rate,
                                         args.duration or DEFAULT_DURATION_S, args.rt_priority or D.RT_PRIORITY))
            print(json.dumps(result), flush=True)
        elif args.role == "agent":
            run_agent(args.endpoint, args.segments, args.index, args.realtime, args.listen)
        else:
            run_leader(args.endpoint, args.realtime, args.listen)
    except BusUnavailableError as exc:  # e.g. the plant's port taken: the caller may try another
        print(f"bench_bare: error: {exc}", file=sys.stderr)
        return EXIT_NO_BUS
    except RuntimeError as exc:  # a tick whose commands never came (a mesh that did not form): the trial failed
        print(f"bench_bare: error: {exc}", file=sys.stderr)
        return EXIT_TRIAL_FAILED
    return 0


if __name__ == "__main__":
    exit_process(main())
