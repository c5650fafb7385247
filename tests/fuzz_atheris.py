"""Coverage-guided fuzzing of the decoders and the node cores with atheris (libFuzzer).

    python tests/fuzz_atheris.py -runs=100000          # or -max_total_time=600, and a corpus dir

Each input picks a kind, a segment index and a round from its first bytes, then either uses
the rest as the payload or mutates a valid encoding with it (``fuzzing.hostile``), and feeds
the result to ``codec.decode`` and to long-lived cores: three segment agents, a lockstep and a
realtime plant, the tip leader and the recorder (``core.on_message(key, payload, now)`` through
``fuzzing.Driver``; the lockstep plant also runs a round with the input among its commands).
A crash is any exception other than ``BadMessage`` from a decoder, any exception from a core,
a publication that does not decode, or a plant state that is not finite or not orthonormal.
tests/system/test_atheris.py runs it for a fixed number of inputs (atheris is in the ``dev``
extra); ``CONCORD_FUZZ_SELF_TEST=1`` plants a core that publishes a NaN, to show a crash is seen.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Any

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parent / "support"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

with atheris.instrument_imports():
    import numpy as np
    from fuzzing import KINDS, Driver, hostile, valid

    from bus_config.node.core import Publish
    from bus_config.wire import codec
    from bus_config.wire.codec import BadMessage
    from bus_config.wire.keys import Keys
    from plant.core import PlantCore, PlantSettings
    from recorder.core import RecorderCore
    from segment_agent.core import AgentCore
    from tip_leader.core import LeaderCore

LOG = logging.getLogger("atheris")
LOG.setLevel(logging.CRITICAL)
K = Keys("arm")
N = 3
REBUILD_EVERY = 5000  # inputs; long-lived cores accumulate state that a fresh one would not have
SELF_TEST = os.environ.get("CONCORD_FUZZ_SELF_TEST") == "1"


class AtherisSource:
    """An atheris FuzzedDataProvider as a ``fuzzing.Source``."""

    def __init__(self, fdp: atheris.FuzzedDataProvider) -> None:
        self.fdp = fdp

    def int(self, lo: int, hi: int) -> int:
        return self.fdp.ConsumeIntInRange(lo, hi)

    def bytes(self, n: int) -> bytes:
        return self.fdp.ConsumeBytes(n)


class PoisonedAgent(AgentCore):
    """The self-test: an agent whose states carry a NaN (a bug the harness must report)."""

    def on_message(self, key: str, payload: bytes, now: float) -> list[Any]:
        outs = super().on_message(key, payload, now)
        return [Publish(o.key, codec.encode_state(1, 0, self.i, [float("nan")] * 3, np.eye(3)))
                if isinstance(o, Publish) and o.key.endswith("/state") else o for o in outs]


def plant(mode: str) -> Driver:
    settings = PlantSettings(segments=N, mode=mode, duration=1e6, cmd_timeout=0.05, start_timeout=60.0)
    d = Driver(PlantCore(settings, log=LOG))
    for i in range(1, N + 1):
        d.liveliness(K.alive(i), True)
    d.liveliness(K.leader_alive(), True)
    return d


class World:
    """One of every core, rebuilt every REBUILD_EVERY inputs."""

    def __init__(self) -> None:
        self.count = 0
        agent = PoisonedAgent if SELF_TEST else AgentCore
        self.agents = {i: Driver(agent(i, "lockstep", log=LOG)) for i in range(1, N + 1)}
        self.leader = Driver(LeaderCore(np.array([[-1.5, 2.0, 0.0]]), 0.764, 0.01, log=LOG))
        self.plants = {mode: plant(mode) for mode in ("lockstep", "realtime")}
        self.recorder = RecorderCore(log=LOG)  # filing only: parse, classify, time
        self.drivers = [*self.agents.values(), self.leader, *self.plants.values()]


WORLD = World()
KEYED = {"sense": K.sense, "state": K.state, "cmd": K.cmd, "term": lambda _i: K.term(), "tip": lambda _i: K.tip(),
         "target": lambda _i: K.target(), "event": lambda _i: K.event(), "control": lambda _i: K.control()}


def check(world: World) -> None:
    """Every publication decodes; every plant state is finite with orthonormal frames."""
    for d in world.drivers:
        d.decoded()  # AssertionError (a crash) if a core sent something invalid
        d.published.clear()
    for d in world.plants.values():
        p, R = d.core.configuration()
        if not (np.isfinite(p).all() and np.isfinite(R).all()):
            raise AssertionError("the plant state is not finite")
        # a few ulps per step (tests/unit/bus_config/test_fuzz_cores.py): far below this in REBUILD_EVERY steps
        if np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max() > 1e-9:
            raise AssertionError("a plant frame is not orthonormal")


def lockstep_round(d: Driver, key: str, raw: bytes, kind: str, index: int) -> None:
    """Answer the plant's open round (the fuzzed command first), so that it steps."""
    core = d.core
    if core.done or not core.round_open:
        return
    tick, stage = core.tick, core.stage
    if kind == "cmd":
        d.message(key, raw)
    for i in sorted(core.expected):
        if core.round_open and (core.tick, core.stage) == (tick, stage):
            d.message(K.cmd(i), valid("cmd", tick=tick, stage=stage, index=i))
    if core.round_open and (core.tick, core.stage) == (tick, stage):
        d.timer()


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
        for d in world.agents.values():
            d.message(key, raw, 0.01)
            d.message(key, base)  # the genuine message of that round too
    if kind in ("tip", "target"):
        world.leader.message(key, raw, 0.01)
    if kind in ("cmd", "control") and not (kind == "control" and b"stop" in raw):
        realtime = world.plants["realtime"]
        realtime.core.tick = tick
        realtime.message(key, raw, 0.01)
        realtime.message(key, base)
        lockstep_round(world.plants["lockstep"], key, raw, kind, index)
    world.recorder.file(key, raw, 1_000_000_000, 0.0)
    check(world)
    world.count += 1
    if world.count >= REBUILD_EVERY:
        WORLD = World()


def main() -> None:
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
