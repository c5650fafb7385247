"""The bare loop: the lockstep message graph of ``concord up`` with nothing else in it.

A plant, N agents and a leader run as separate processes over zenoh, as in a
real run, and move the same messages per tick: N senses and the tip from the
plant, a state and a command from every agent, the term from the leader to
agent N, through the same ``Bus`` (session, publishers, subscriptions).
Payloads are fixed ``struct`` records and nothing is validated, no law is
computed and nothing is logged.  Its ticks/s, measured in the same
invocation as the real loop, is what this machine allows for that message
graph; the real loop's ratio to it is the cost of everything concord adds.

``python -m concord.bench.bare --role plant|agent|leader ...``; :func:`bare_loop`
starts the whole set and returns the plant's figures.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import threading
import time

from bus_config.node.proc import exit_process
from concord.bench.bus import cpu_seconds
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


def run_agent(endpoint: str, segments: int, index: int) -> None:
    """Sense k in, state k out; the neighbours' states (and at the end the term) of k in, command k out."""
    bus = _bus(endpoint, False, f"bare-seg{index}")
    state, cmd = bus.publisher(f"bare/{index}/state", express=True), bus.publisher(f"bare/{index}/cmd", express=True)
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

    def on_sense(_key: str, payload: bytes) -> None:
        tick, *values = RECORD.unpack(payload)
        with lock:
            mine[tick] = values
            state(payload)
            try_cmd(tick)

    def on_input(key: str, payload: bytes) -> None:
        source = key.split("/")[1]
        tick, *values = (TERM if source == "term" else RECORD).unpack(payload)
        with lock:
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


def run_leader(endpoint: str) -> None:
    """The tip in, the term out (to the end agent)."""
    bus = _bus(endpoint, False, "bare-leader")
    term, done = bus.publisher("bare/term/u", express=True), threading.Event()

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
    from bus_config.transport.session import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = [sys.executable, "-m", "concord.bench.bare", "--endpoint", endpoint, "--segments", str(segments)]
    env = (variant or VARIANTS["default"]).env()
    plant = subprocess.Popen([*base, "--role", "plant", "--ticks", str(ticks)], stdout=subprocess.PIPE, text=True,
                             env=env)
    others = [subprocess.Popen([*base, "--role", "agent", "--index", str(i)], env=env)
              for i in range(1, segments + 1)]
    others.append(subprocess.Popen([*base, "--role", "leader"], env=env))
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
    return json.loads(out.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m concord.bench.bare", description=__doc__.splitlines()[0])
    parser.add_argument("--role", choices=("plant", "agent", "leader"), required=True)
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--segments", type=int, required=True)
    parser.add_argument("--ticks", type=int, default=1000)
    parser.add_argument("--index", type=int, default=1)
    args = parser.parse_args(argv)
    if args.segments < 1 or args.ticks < 1 or not 1 <= args.index <= args.segments:
        print("bench_bare: error: need --segments >= 1, --ticks >= 1 and 1 <= --index <= N", file=sys.stderr)
        return 2
    os.environ.setdefault("CONCORD_LOG", "WARNING")
    if args.role == "plant":
        print(json.dumps(run_plant(args.endpoint, args.segments, args.ticks)), flush=True)
    elif args.role == "agent":
        run_agent(args.endpoint, args.segments, args.index)
    else:
        run_leader(args.endpoint)
    return 0


if __name__ == "__main__":
    exit_process(main())
