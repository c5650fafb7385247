"""Coverage-guided fuzzing of the decoders and the process handlers with atheris (libFuzzer).

    python tests/fuzz_atheris.py -runs=100000          # or -max_total_time=600, and a corpus dir

Each input picks a kind, a segment index and a round from its first bytes, then either
uses the rest as the payload or mutates a valid encoding with it (``fuzzing.hostile``),
and feeds the result to ``codec.decode`` and to long-lived instances of the segment
agent, the plant, the tip leader and the recorder on in-memory buses.  A crash is any
exception other than ``BadMessage`` from a decoder, any exception from a handler, a
published payload that does not decode, or a non-finite plant state.  atheris is optional
(``pip install atheris``); ``tests/test_fuzz.py`` runs this for a few thousand inputs when
it is installed.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

with atheris.instrument_imports():
    import numpy as np
    from fuzzing import KINDS, FakeBus, hostile, valid

    from bus_config.wire import codec, keys
    from bus_config.wire.codec import BadMessage
    from plant.process import Plant
    from plant.process import build_parser as plant_parser
    from recorder.process import Recorder
    from recorder.process import build_parser as recorder_parser
    from segment_agent.process import Agent
    from tip_leader.process import Leader

LOG = logging.getLogger("atheris")
LOG.setLevel(logging.CRITICAL)
K = keys.Keys("arm")
N = 3


class AtherisSource:
    """An atheris FuzzedDataProvider as a ``fuzzing.Source``."""

    def __init__(self, fdp: atheris.FuzzedDataProvider) -> None:
        self.fdp = fdp

    def int(self, lo: int, hi: int) -> int:
        return self.fdp.ConsumeIntInRange(lo, hi)

    def bytes(self, n: int) -> bytes:
        return self.fdp.ConsumeBytes(n)


class World:
    """One instance of every handler, rebuilt every few thousand inputs."""

    def __init__(self) -> None:
        self.count = 0
        self.agents = {i: Agent(FakeBus(f"seg{i}"), i, "lockstep", LOG) for i in range(1, N + 1)}
        self.leader = Leader(FakeBus("leader"), np.array([[-1.5, 2.0, 0.0]]), 0.764, 0.01, LOG)
        self.plant = {}
        for mode in ("lockstep", "realtime"):
            bus = FakeBus("plant")
            plant = Plant(bus, plant_parser().parse_args(["--segments", str(N), "--mode", mode]), LOG)
            for i in range(1, N + 1):
                bus.watches[K.alive_all()](K.alive(i), True)
            self.plant[mode] = plant
        self.recorder = Recorder(recorder_parser().parse_args([]), LOG)  # no file: parse, timing, counting
        self.buses = [a.bus for a in self.agents.values()] + [self.leader.bus] + [p.bus for p in self.plant.values()]


class Go:
    def __bool__(self) -> bool:
        return False


WORLD = World()
KEYED = {"sense": K.sense, "state": K.state, "cmd": K.cmd, "term": lambda _i: K.term(), "tip": lambda _i: K.tip(),
         "target": lambda _i: K.target(), "event": lambda _i: K.event(), "control": lambda _i: K.control()}


def check(world: World) -> None:
    for bus in world.buses:
        for key, payload in bus.published:
            codec.decode_key(key, payload)  # raises (a crash) if a process sent something invalid
        bus.published.clear()
    for plant in world.plant.values():
        if not (np.isfinite(plant.p).all() and np.isfinite(plant.R).all()):
            raise AssertionError("the plant state is not finite")


def one_input(data: bytes) -> None:
    global WORLD
    fdp = atheris.FuzzedDataProvider(data)
    src = AtherisSource(fdp)
    kind = KINDS[fdp.ConsumeIntInRange(0, len(KINDS) - 1)]
    index = fdp.ConsumeIntInRange(1, N)
    tick = fdp.ConsumeIntInRange(0, 40)
    base = valid(kind, tick=tick, index=index, n=N)
    raw = fdp.ConsumeBytes(fdp.remaining_bytes()) if fdp.ConsumeBool() else hostile(src, kind, base, tick=tick, n=N)
    try:
        codec.decode(kind, raw, index=index, max_index=N)
    except BadMessage:
        pass
    key = KEYED[kind](index)
    world = WORLD
    if kind in ("sense", "state", "term"):
        for agent in world.agents.values():
            agent.handle(kind, (key, raw))
            agent.handle(kind, (key, base))  # the genuine message of that round too
    if kind in ("tip", "target"):
        world.leader.handle(kind, (key, raw))
    if kind in ("cmd", "control") and not (kind == "control" and b"stop" in raw):
        realtime = world.plant["realtime"]
        realtime.tick = tick
        realtime.handle(kind, (key, raw))
        realtime.handle(kind, (key, base))
        lockstep = world.plant["lockstep"]
        feed = lockstep.bus.subs[K.cmd_all()]

        def on_publish(pkey: str, payload: bytes) -> None:  # the round's commands: the fuzzed one first
            if pkey.endswith("/sense"):
                msg = codec.decode("sense", payload)
                if msg.index == index and kind == "cmd":
                    feed(key, raw)
                feed(K.cmd(msg.index), valid("cmd", tick=msg.tick, stage=msg.stage, index=msg.index))

        lockstep.bus.on_publish = on_publish
        lockstep.run_lockstep(1, Go())
    world.recorder.handle(1_000_000_000, key, raw)
    check(world)
    world.count += 1
    if world.count >= 5000:
        WORLD = World()


def main() -> None:
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
