"""Every core of a distributed run in one process, on the loopback bus (docs/design.md, "Loopback").

:class:`LoopbackRun` puts the plant, N segment agents, the leader and
optionally a recorder on one :class:`bus_config.transport.loopback.Loopback`,
the same cores the processes run, fed the same bytes.  ``concord sim
--record`` records through it, the unit tests run the protocol on it (faults
included, on the virtual clock), and a lockstep run on it equals ``concord
sim`` bit for bit.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus_config import defaults as D
from bus_config.transport.loopback import Loopback
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from concord.analysis.metrics import SHAPE_FIELDS, build_summary
from concord.config import RunConfig, config_event_detail
from concord.sim.pcc import pcc_fields
from plant.core import PlantSettings
from plant.pcc_core import make_plant
from segment_agent.core import AgentCore, run_realise, run_shape_gain
from tip_leader.core import LeaderCore

QUIET = logging.getLogger("concord.loopback")
QUIET.addHandler(logging.NullHandler())
QUIET.propagate = False


def plant_settings(cfg: RunConfig, *, wait_recorder: bool = False, robot: str = D.ROBOT,
                   **timing: Any) -> PlantSettings:
    """The plant's settings of run ``cfg`` (``timing``: ``cmd_timeout``, ``stale``, ``start_timeout``)."""
    return PlantSettings(segments=cfg.segments, segment_length=cfg.segment_length, init_bend=cfg.init_bend,
                         dt=cfg.dt, duration=cfg.duration, integrator=cfg.integrator, mode=cfg.mode, rate=cfg.rate,
                         time_scale=cfg.time_scale, wait_recorder=wait_recorder, bridge=cfg.repair == "bridge",
                         robot=robot, lengths=tuple(cfg.lengths) if cfg.lengths else None,
                         length_limits=cfg.robot_model().length_limits, bend_limit=cfg.bend_limit, plant=cfg.plant,
                         realise=cfg.realise, **timing)


@dataclass
class LoopbackRun:
    """The cores of one run on one loopback bus; :meth:`run` plays it to the plant's end."""

    cfg: RunConfig
    waypoints: np.ndarray
    record: str | os.PathLike[str] | None = None
    robot: str = D.ROBOT
    latency: float = 0.0
    timing: dict[str, float] = field(default_factory=dict)  # cmd_timeout, stale, start_timeout
    log: logging.Logger = QUIET

    def __post_init__(self) -> None:
        cfg = self.cfg
        self.keys = Keys(self.robot)
        self.bus = Loopback(latency=self.latency)
        self.recorder: Any = None
        if self.record is not None:
            from recorder.recording import RecordingNode

            self.recorder = RecordingNode(self.record, robot=self.robot, log=self.log)
            self.bus.add("recorder", self.recorder)
        self.plant = make_plant(plant_settings(cfg, wait_recorder=False, robot=self.robot, **self.timing),
                                log=self.log)
        self.leader = LeaderCore(self.waypoints, cfg.gain, cfg.gamma, robot=self.robot, log=self.log,
                                 robot_length=cfg.initial_length)
        self.agents = {i: self.agent(i) for i in range(1, cfg.segments + 1)}
        self._tick_actions: dict[int, list[Callable[[], None]]] = {}
        self.bus.taps.append(self._on_tap)
        if self.recorder is not None:
            self.announce_config()
        self.bus.add("plant", self.plant)
        self.bus.add("leader", self.leader)
        for i, agent in self.agents.items():
            self.bus.add(f"seg{i}", agent)

    def agent(self, i: int) -> AgentCore:
        """Segment ``i``'s core as the run's settings make it (a restart makes another the same way)."""
        cfg = self.cfg
        return AgentCore(i, cfg.mode, robot=self.robot, log=self.log, clamped_base=cfg.clamped_base,
                         shape_gain=run_shape_gain(cfg.shape, cfg.shape_gain),
                         realise=run_realise(cfg.plant, cfg.realise), pcc_realise=cfg.realise)

    def config_detail(self) -> dict:
        """The detail of the run's ``config`` event, built as ``concord up`` builds it (with the plant's timing)."""
        s = self.plant.s
        return config_event_detail(self.cfg, robot=self.robot, cmd_timeout=s.cmd_timeout, stale=s.stale,
                                   record=self.record, source="concord sim")

    def announce_config(self) -> None:
        """The run's configuration as an ``event`` of kind ``config``, as ``concord up`` announces it."""
        detail = self.config_detail()
        self.bus.publish(self.keys.event(), codec.encode_event("config", "sim", detail=detail), sender="sim")

    # ------------------------------------------------------------------ faults, by tick

    def on_tick(self, tick: int, action: Callable[[], None]) -> None:
        """Call ``action()`` when the plant's tip of ``tick`` (stage 0) goes out."""
        self._tick_actions.setdefault(tick, []).append(action)

    def _on_tap(self, _t: float, sender: str, key: str, payload: bytes) -> None:
        """A tick's actions fire on the plant's own tip of that tick (another sender's, or a payload the codec
        refuses, fires none: the run goes on, as every core refuses such a tip)."""
        if not self._tick_actions or key != self.keys.tip() or sender != "plant":
            return
        try:
            msg = codec.decode("tip", payload)
        except codec.BadMessage:
            return
        if msg.stage == 0:
            for action in self._tick_actions.pop(msg.tick, ()):
                action()

    # ------------------------------------------------------------------ running

    def run(self, max_events: int | None = None) -> dict:
        """Until the plant's run is over, then what it sent last is delivered; returns the plant's result."""
        bus = self.bus
        bus.run(done=lambda: self.plant.done, max_events=max_events)
        bus.run(until=bus.now)  # the last senses, run_end and the leader's answer to the last tip
        if self.recorder is not None:
            self.recorder.close()
        return self.plant.result()

    def summary(self, result: dict, mcap: str | None = None) -> dict:
        """The ``--json`` summary of the run (as ``concord sim`` gives it)."""
        cfg = self.cfg
        return build_summary(segments=cfg.segments, gain=cfg.gain, dt=result["dt"], gamma=cfg.gamma,
                             tips=np.array(result["tips"], dtype=float), waypoints=self.waypoints,
                             p_final=np.array(result["p"], dtype=float), R_final=np.array(result["R"], dtype=float),
                             initial_length=cfg.initial_length, mcap=mcap,
                             extra={"controller": cfg.controller, "integrator": cfg.integrator, "shape": cfg.shape,
                                    **{k: result[k] for k in SHAPE_FIELDS if k in result},
                                    **pcc_fields(cfg, result)})
