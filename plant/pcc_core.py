"""The PCC plant's protocol: :class:`plant.core.PlantCore`'s rounds, start wait, faults and timing on a robot
that could be built (docs/design.md, "PCC plant").

Its state is each arc's length and bend ``(L_i, a_i)`` (``plant.pcc.Arm``), planar, the base clamped; each
frame turns with every bend before it.  Segment i senses what a real segment could: its chord ``p_i`` in its
base frame and ``rel_i = Rz(a_{i-1})`` (``Rz(theta_i - theta_j)`` across a bridged gap to j).  It takes each
segment's command as ``(L_i', a_i')`` (``Cmd.length_rate``, ``Cmd.bend_rate``; the agent realised the law's
``(v_i, omega_i)`` through them), steps them by Euler and holds them at the robot's stops (its description's
length limits and bend limit).  A dead or silent segment holds its bend and its length.  A command without
the two rates (an agent started for the paper's plant) is refused: that segment is held still.
"""

from __future__ import annotations

import logging
from typing import Any, cast

import numpy as np

from bus_config import defaults as D
from bus_config.node.core import Outputs
from bus_config.wire.codec import BadMessage
from plant import pcc
from plant.core import PlantCore, PlantSettings
from plant.kinematics import rotz
from plant.robot import Robot

Array = np.ndarray
PccCmds = dict[int, tuple[float, float]]  # the PCC plant's commands of a step: segment -> (L_i', a_i')


class PccWatch:
    """What the arcs went through: each arc's length range, the largest bend and junction angle, every stop that
    held (once per excursion: a segment at a stop is reported when it reaches it, again only after it left it),
    and how near two arcs that are not neighbours came (``plant.pcc.arc_clearance``; 0: they crossed or touched,
    which no robot's body can).  Its summary has the keys of ``plant.robot.ShapeWatch``'s, the lengths being arc
    lengths; the stops hold the robot inside its description, so it breaks no limit."""

    def __init__(self, robot: Robot) -> None:
        n = robot.segments
        self.length_min = np.full(n, np.inf)
        self.length_max = np.zeros(n)
        self.max_bend = 0.0
        self.max_junction = 0.0  # always: the arcs are tangent by their kinematics (see observe)
        self.observed = False  # a step was observed: the extremes above mean something
        self.at_stop: set[tuple[int, str]] = set()
        self.stops = 0  # segment-ticks a stop held
        self.first_stop: dict | None = None
        self.clearance = np.inf  # the least distance of two arcs not neighbours so far (inf: fewer than 3 arcs)
        self.clearance_at: dict | None = None  # its tick, arcs and accuracy (the two sagittas), where first reached

    def observe(self, arm: pcc.Arm, p: Array, theta: Array, tick: int) -> None:
        self.observed = True
        # only a pair that may come nearer than the nearest so far is measured
        near, i, j = pcc.arc_clearance(arm.L, arm.a, below=self.clearance, frames=(p, theta))
        if i:
            within = float(pcc.polyline_sagitta(arm.L[[i - 1, j - 1]], arm.a[[i - 1, j - 1]]).sum())
            self.clearance, self.clearance_at = near, {"tick": tick, "arcs": [i, j], "within": within}
        np.minimum(self.length_min, arm.L, out=self.length_min)
        np.maximum(self.length_max, arm.L, out=self.length_max)
        self.max_bend = max(self.max_bend, float(np.abs(arm.a).max()))
        # no junction angle: each arc's frame is the one before turned by that arc's bend (plant/pcc.py
        # frame_angles), so every arc leaves its end tangent to the next; a reading of the chords would take an arc
        # held at L = 0 (its chord 0, its bend kept) for a bend of 0, and a junction of 2 pi - |a|

    def held(self, arm: pcc.Arm, tick: int) -> list[tuple[int, str, float, float]]:
        """The stops the last step reached anew: ``(segment, limit, asked, bound)``."""
        now = {(seg, what) for seg, what, _asked, _bound in arm.held}
        fresh = [h for h in arm.held if (h[0], h[1]) not in self.at_stop]
        self.at_stop = now
        self.stops += len(arm.held)
        if fresh and self.first_stop is None:
            seg, what, asked, bound = fresh[0]
            self.first_stop = {"tick": tick, "segment": seg, "limit": what, "asked": asked, "bound": bound}
        return fresh

    def summary(self) -> dict:
        """As ``ShapeWatch.summary``: before any step the extremes are None."""
        seen = self.observed
        ranges = [[float(a), float(b)] for a, b in zip(self.length_min, self.length_max, strict=True)]
        return {"length_range": ranges if seen else None, "max_bend": self.max_bend if seen else None,
                "max_junction_angle": self.max_junction if seen else None, "limit_violations": 0,
                "first_violation": None, "stops_held": self.stops, "first_stop": self.first_stop,
                "min_clearance": self.clearance if self.clearance_at else None, "clearance_at": self.clearance_at}


class PccPlantCore(PlantCore):
    """The plant with the PCC robot's state; rounds, waits and timing are :class:`PlantCore`'s."""

    PCC = True  # agents follow it: they realise the law as each arc's two rates

    def __init__(self, settings: PlantSettings, *, log: logging.Logger | None = None,
                 no_agents_hint: str = "is every process on this bus?") -> None:
        if (problem := pcc.integrator_problem(settings.integrator)) is not None:
            raise ValueError(problem)
        if settings.realise not in D.REALISATIONS:
            raise ValueError(f"realise: must be one of {', '.join(D.REALISATIONS)}, got {settings.realise!r}")
        super().__init__(settings, log=log, no_agents_hint=no_agents_hint)
        robot = settings.robot_model()
        low, high = robot.limits_arrays()  # without a description's limits, an arc's own: 0 <= L
        self.arm = pcc.Arm(np.array(robot.lengths), np.full(self.n, float(settings.init_bend)), low, high,
                           robot.bend_limit)
        self.on_rows = False
        self.shape: Any = PccWatch(robot)
        self.view: tuple[Array, Array] = (self.arm.chords(), self.arm.frame_angles())
        self.damping: dict[int, float] = {}  # each segment's damping, of its command of the round (or newest)
        self.max_damping = 0.0
        self.damped = 0  # commands taken that were solved with damping
        self.max_rates = [0.0, 0.0]  # the largest |L'| and |a'| taken
        self._sync()

    # ------------------------------------------------------------------ commands

    def _rates(self, i: int, msg: Any) -> tuple[tuple[float, float], tuple[float, ...]]:
        if not msg.HasField("length_rate"):
            raise BadMessage("plant", f"cmd {i} carries no (L', a'): an agent for the paper's plant on a PCC plant "
                                      "that does not follow the plant's kind (start it with --plant pcc)")
        rates = (msg.length_rate, msg.bend_rate)  # finite, with frame_rate and damping (validated)
        if max(map(abs, rates)) > D.MAX_CMD_RATE:
            raise BadMessage("range", f"cmd {i}: rate beyond {D.MAX_CMD_RATE:g}")
        self.damping[i] = msg.damping
        return rates, ()

    def end_notes(self) -> list[str]:
        """The run end's notes, and the segment-ticks its stops held."""
        held = self.shape.stops
        stops = [f"held at a stop {held} time{'s' if held != 1 else ''} (a segment-tick at two stops is two)"] \
            if held else []
        return [*super().end_notes(), *stops]

    def start_settings(self) -> dict:
        robot = self.s.robot_model()
        return {**super().start_settings(), "plant": "pcc", "realise": self.s.realise, "lengths": list(robot.lengths),
                "length_limits": [list(x) for x in robot.length_limits] if robot.length_limits else None,
                "bend_limit": robot.bend_limit}

    # ------------------------------------------------------------------ sensors

    def _sync(self) -> None:
        """This tick's chords and frame angles, and ``p``/``R`` for the record and the result."""
        p, theta = self.arm.chords(), self.arm.frame_angles()
        self.view = (p, theta)
        self.p, self.R = p, rotz(theta)

    def _publish_arm(self, stage: int, active: set[int], final: bool = False) -> Outputs:
        """Every segment's sense and the tip (with ``R_e`` of the live end e), from this tick's state."""
        p, theta = self.view
        links = self.links(active)
        turn = self.arm.rel_angles(theta, {i: link.prev for i, link in links.items()})
        end = max(active) if active else self.n
        r_end = rotz(theta[end - 1]).reshape(9).tolist()
        return self._play(self.tip_now, end, r_end, p.tolist(), rotz(turn).reshape(self.n, 9).tolist(), links, stage,
                          final)

    def _observe(self) -> Outputs:
        """This tick's state: its tip noted, its extremes watched."""
        self._sync()
        p, theta = self.view
        self.tip_now = self.arm.tip(p, theta).tolist()
        self.tips.append(self.tip_now)
        self.shape.observe(self.arm, p, theta, self.tick)
        return []

    def _step_arm(self, cmds: PccCmds, now: float) -> Outputs:
        """One Euler step of every arc; a segment without a command holds still."""
        n = self.n
        l_rates = np.array([cmds[i][0] if i in cmds else 0.0 for i in range(1, n + 1)])
        a_rates = np.array([cmds[i][1] if i in cmds else 0.0 for i in range(1, n + 1)])
        for i in cmds:
            mu = self.damping.get(i, 0.0)
            self.damped += mu > 0.0
            self.max_damping = max(self.max_damping, mu)
        if cmds:
            self.max_rates = [max(self.max_rates[0], float(np.abs(l_rates).max())),
                              max(self.max_rates[1], float(np.abs(a_rates).max()))]
        if not self.arm.step(self.dt, l_rates, a_rates):
            self.rejects.reject("nonfinite", f"tick {self.tick}: the step gave a non-finite state; held", now)
        return [self._event("stop", seg, {"limit": what, "asked": asked, "bound": bound})
                for seg, what, asked, bound in self.shape.held(self.arm, self.tick + 1)]

    # ------------------------------------------------------------------ lockstep

    def _begin_tick(self, now: float) -> Outputs:
        outs = self._observe()
        if self.tick == self.ticks or self.stop_asked or self.stopped:
            return self._end(now, outs)
        self.tick_started = now
        self.held_this_tick = False
        self.turns = {}
        return outs + self._open_round(0, now, lambda active: self._publish_arm(0, active))

    def _close_round(self, now: float) -> Outputs:
        self.round_open = False
        held = self.expected & self.live  # an agent whose token vanished in the round is held still
        cmds = cast(PccCmds, {i: c for i, c in self.round_cmds.items() if i in held})  # this plant's _rates: floats
        self.held_this_tick |= bool(self.live & self.silent)
        outs = self._rejoin(set(self.round_cmds) - self.expected)
        if not self.leader_in_loop:
            cmds = {}  # no goal: hold still
        outs += self._step_arm(cmds, now)
        self.tick_seconds.append(now - self.tick_started)
        self.stale_rounds += self.held_this_tick
        self.tick += 1
        return outs + self._begin_tick(now)

    def _end(self, now: float, outs: Outputs, final: bool = True) -> Outputs:
        if self.s.mode == "lockstep" and self.phase == "running":
            self.stage = 0
            if final:
                outs += self._publish_arm(0, self.live - self.silent, final=True)
        return self._finish(now, outs)

    # ------------------------------------------------------------------ realtime

    def _realtime_publish(self, now: float) -> Outputs:
        outs = self._observe()
        self._note_tick(now)
        outs += self._mark_stale_realtime(now)
        last = self.tick == self.ticks
        outs += self._publish_arm(0, self._active_realtime(), final=last)
        return self._after_realtime_publish(now, outs, last)

    def _realtime_tick(self, now: float) -> Outputs:
        """The period is over: step with each segment's newest fresh command (a zero-order hold), then tick k+1."""
        self._note_lateness(now)
        moving = self.live - self.silent if self.leader_in_loop else set()
        cmds = cast(PccCmds, {i: (lr, ar) for i, (lr, ar, t_recv) in self.latest_cmds.items()  # this plant's _rates
                              if i in moving and now - t_recv <= self.stale})
        outs = self._step_arm(cmds, now)
        self.tick += 1
        return outs + self._realtime_publish(now)

    # ------------------------------------------------------------------ the result

    def configuration(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.p), np.asarray(self.R)  # the arm's chords and frames, synced at every step

    def stats(self) -> dict:
        return {**super().stats(), "plant": "pcc", "realise": self.s.realise, "max_damping": self.max_damping,
                "damped_commands": self.damped,
                "max_length_rate": self.max_rates[0], "max_bend_rate": self.max_rates[1]}

    def result(self) -> dict:
        return {**super().result(), "lengths": self.arm.L.tolist(), "bends": self.arm.a.tolist()}


def make_plant(settings: PlantSettings, **kw: Any) -> PlantCore:
    """The plant core of ``settings.plant``: the paper's (``kinematic``) or the PCC robot's (``pcc``)."""
    if settings.plant == "pcc":
        return PccPlantCore(settings, **kw)
    if settings.plant != "kinematic":
        raise ValueError(f"plant: must be kinematic or pcc, got {settings.plant!r}")
    return PlantCore(settings, **kw)
