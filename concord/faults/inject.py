"""Fault injection for ``concord up``: parse ``--fault`` specs and fire them during a run.

Spec grammar (times are sim time; a ``w`` suffix makes them wall time: the start time since
the first tip, the duration since the fault began)::

    kill:seg3@5s             SIGKILL
    term:seg3@5s             SIGTERM
    stop:seg3@5s+2s          SIGSTOP, then SIGCONT 2 s later (stop:plant needs +2sw: sim time stops with it)
    delay:seg3=50ms@5s+10s   hold back every outgoing message of that process 50 ms, for 10 s
    restart:seg3@9s          start the process again (killing it first if it still runs)

Times, durations and amounts are finite numbers such as ``5``, ``2.5`` or ``1e3``; a delay's amount is
above 0 and below ``MAX_DELAY`` (what a process takes).  Targets are ``segN``, ``leader``, ``plant`` and
``recorder``.  Delays are injected in the process's own bus layer (``bus_config.transport.bus.Bus.set_delay``),
signalled with SIGUSR1 and a file ``<fault dir>/<name>.delay``; a process with no delay set pays nothing.
"""

from __future__ import annotations

import math
import os
import re
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from bus_config import defaults as D
from bus_config.defaults import MAX_DELAY
from bus_config.node.files import write_atomically
from bus_config.node.text import brief  # a part of a spec, in at most 40 characters
from concord.config import ConfigError

ACTIONS = ("kill", "term", "stop", "delay", "restart")
#: words for a fault that are not its action's name (the docs speak of freezing a process)
ACTION_WORDS = {"freeze": "stop", "pause": "stop", "sigstop": "stop", "sigkill": "kill", "sigterm": "term",
                "terminate": "term", "lag": "delay"}
_NUMBER = r"\d+(?:\.\d+)?(?:[eE][+-]?\d+)?"  # 5, 2.5 or 1e3: never negative, so no sign
_TIME = rf"({_NUMBER})(ms|s)(w)?"
_SPEC = re.compile(
    rf"^(?P<action>[a-z]+):(?P<target>[a-z]+\d*)(?:=(?P<amount>{_NUMBER})(?P<unit>ms|s))?"
    rf"@(?P<at>{_TIME})(?:\+(?P<dur>{_TIME}))?$"
)


@dataclass(frozen=True)
class Fault:
    """One parsed fault: what, to whom, when (s) and for how long (s)."""

    spec: str
    action: str
    target: str
    at: float
    wall: bool
    duration: float | None = None
    amount: float | None = None  # delay, s
    duration_wall: bool = False  # the duration counts wall time from the fault's start

    @property
    def segment(self) -> int:
        return int(self.target[3:]) if self.target.startswith("seg") else 0


def _seconds(text: str) -> tuple[float, bool]:
    m = re.fullmatch(_TIME, text)
    assert m is not None
    value = float(m.group(1)) / (1000.0 if m.group(2) == "ms" else 1.0)  # inf for 1e400 (or 400 digits)
    return value, m.group(3) == "w"


def parse_fault(spec: str, segments: int | None = None) -> Fault:
    """Parse one spec; ConfigError names what is wrong."""
    m = _SPEC.match(spec.strip())
    if m is None and re.search(r"[@+=]-", spec):
        raise ConfigError(f"fault {spec!r}: a time, duration or amount cannot be negative")
    if m is None:
        raise ConfigError(f"fault {spec!r}: expected ACTION:TARGET[=AMOUNT]@TIME[+DURATION], e.g. kill:seg3@5s")
    action, target = m.group("action"), m.group("target")
    if action not in ACTIONS:
        meant = ACTION_WORDS.get(action.lower())
        hint = f"; {action} is {meant} here: {spec.replace(action, meant, 1)}" if meant else ""
        raise ConfigError(f"fault {spec!r}: unknown action {action!r} (one of {', '.join(ACTIONS)}){hint}")
    if not (re.fullmatch(r"seg[1-9]\d*", target) or target in ("leader", "plant", "recorder")):
        raise ConfigError(f"fault {spec!r}: unknown target {target!r} (segN, leader, plant or recorder)")
    if segments is not None and target.startswith("seg") and int(target[3:]) > segments:
        raise ConfigError(f"fault {spec!r}: there is no segment {target[3:]} in a robot of {segments}")
    at, wall = _seconds(m.group("at"))
    if not math.isfinite(at):
        raise ConfigError(f"fault {spec!r}: the time {brief(m.group('at'))} is not a finite number of seconds")
    duration, duration_wall = _seconds(m.group("dur")) if m.group("dur") else (None, False)
    if duration is not None and not math.isfinite(duration):
        raise ConfigError(f"fault {spec!r}: the duration {brief(m.group('dur'))} is not a finite number of seconds")
    amount = None
    if m.group("amount"):
        amount = float(m.group("amount")) / (1000.0 if m.group("unit") == "ms" else 1.0)
        shown = brief(m.group("amount") + m.group("unit"))
        if action == "delay" and amount <= 0.0:
            raise ConfigError(f"fault {spec!r}: the delay's amount must be > 0, got {shown}")
        if action == "delay" and not amount < MAX_DELAY:  # what a process refuses (inf included)
            raise ConfigError(f"fault {spec!r}: the delay's amount {shown} is beyond its limit: it must be below "
                              f"{MAX_DELAY:g} s")
    if action in ("stop", "delay") and duration is None:
        raise ConfigError(f"fault {spec!r}: {action} needs a duration, e.g. @5s+2s")
    if action not in ("stop", "delay") and duration is not None:
        raise ConfigError(f"fault {spec!r}: only stop and delay take +DURATION")
    if duration == 0.0:
        raise ConfigError(f"fault {spec!r}: a {action} of no duration does nothing; give +DURATION > 0")
    if action == "stop" and target == "plant" and not duration_wall:
        raise ConfigError(f"fault {spec!r}: sim time stops with the plant; give the duration in wall time, "
                          f"e.g. +{m.group('dur')}w")
    if action == "delay" and amount is None:
        raise ConfigError(f"fault {spec!r}: delay needs an amount, e.g. delay:seg3=50ms@5s+10s")
    if action != "delay" and amount is not None:
        raise ConfigError(f"fault {spec!r}: only delay takes =AMOUNT")
    if action == "delay" and target == "recorder":
        raise ConfigError(f"fault {spec!r}: the recorder publishes nothing to delay (delay a segN, the leader or "
                          "the plant)")
    if action == "restart" and target in ("plant", "recorder"):
        raise ConfigError(f"fault {spec!r}: the {target} cannot be restarted within a run")
    return Fault(spec.strip(), action, target, at, wall, duration, amount, duration_wall)


def catches(pid: int, sig: int) -> bool:
    """Whether process ``pid`` has a handler for ``sig`` (``SigCgt`` of /proc/<pid>/status)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    except OSError:
        return False
    return False


def _signal_when_caught(pid: int, sig: int, name: str, wait: float = D.HOOK_WAIT) -> None:
    """Send ``sig`` once ``pid`` handles it: its default action (SIGUSR1: terminate) would kill a process
    that has not installed its hook yet, such as one restarted a moment ago."""
    deadline = time.monotonic() + wait
    while not catches(pid, sig):
        if time.monotonic() > deadline:
            raise RuntimeError(f"{name} did not install its delay hook within {wait:g} s")
        time.sleep(0.01)
    os.kill(pid, sig)


def parse_faults(specs: list[str], segments: int | None = None, duration: float | None = None) -> list[Fault]:
    """Parse every spec; with the run's ``duration`` (sim s), a fault timed in sim time at or after the
    end is refused (one in wall time may still miss the run: it is reported in ``faults_not_fired``)."""
    faults = [parse_fault(s, segments) for s in specs]
    for f in faults:
        if duration is not None and not f.wall and f.at >= duration:
            raise ConfigError(f"fault {f.spec!r}: at {f.at:g} s of sim time, but the run ends at {duration:g} s")
    return faults


def write_delay(fault_dir: Path, name: str, seconds: float) -> None:
    """The file a process reads on SIGUSR1 to learn its outgoing delay."""
    fault_dir.mkdir(parents=True, exist_ok=True)
    write_atomically(fault_dir / f"{name}.delay", repr(seconds))


class Injector:
    """Fires a run's faults at their sim or wall times, on its own thread.

    ``launcher`` provides ``children`` (name -> Child), ``request_respawn(name)`` (an Event set once the
    main thread has started it again), ``fault_dir`` and ``log_event``, by which every injection is
    published as an ``event``; sim time comes from the tips it is given (:meth:`on_tip`).
    """

    def __init__(self, launcher, faults: list[Fault], dt: float) -> None:
        self.launcher, self.faults, self.dt = launcher, faults, dt
        self.sim_time = -1.0
        self.wall0: float | None = None
        self.fired: list[dict] = []
        self.errors: list[dict] = []
        self._stop = threading.Event()
        # (when, clock, phase, fault); clock: "sim" s, "wall" s since the first tip, or "mono" (time.monotonic)
        self._pending: list[tuple[float, str, str, Fault]] = [
            (f.at, "wall" if f.wall else "sim", "start", f) for f in faults]
        self._thread = threading.Thread(target=self._run, name="faults", daemon=True)

    def on_tip(self, tick: int) -> None:
        """Sim time from the plant's tip sensor (called by the monitor)."""
        if self.wall0 is None:
            self.wall0 = time.monotonic()
        self.sim_time = max(self.sim_time, tick * self.dt)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=D.THREAD_JOIN_WAIT)

    @property
    def unfired(self) -> list[dict]:
        """Faults that did not happen: their time never came, or their target was gone."""
        late = [{"spec": f.spec, "phase": phase, "reason": "the run ended first"}
                for _, _, phase, f in self._pending if phase == "start"]
        return late + self.errors

    def _due(self, when: float, clock: str) -> bool:
        if clock == "mono":
            return time.monotonic() >= when
        if self.wall0 is None:
            return False
        return (time.monotonic() - self.wall0 >= when) if clock == "wall" else self.sim_time >= when

    def _end_of(self, fault: Fault) -> tuple[float, str]:
        """When a fault that began now ends: a wall duration from now, a sim one from the sim time now."""
        assert fault.duration is not None  # _run asks only for a fault with a duration
        if fault.duration_wall:
            return time.monotonic() + fault.duration, "mono"
        return self.sim_time + fault.duration, "sim"

    def _run(self) -> None:
        while not self._stop.wait(0.002) and self._pending:
            for entry in [e for e in self._pending if self._due(e[0], e[1])]:
                self._pending.remove(entry)
                _, _, phase, fault = entry
                try:
                    self._fire(fault, phase)
                except Exception as exc:  # a fault on a process that is already gone
                    self.errors.append({"spec": fault.spec, "phase": phase, "reason": str(exc)})
                    self.launcher.log_event("fault_error", fault.segment, {"spec": fault.spec, "error": str(exc)})
                    continue
                if phase == "start" and fault.duration is not None:
                    self._pending.append((*self._end_of(fault), "end", fault))

    def _fire(self, fault: Fault, phase: str) -> None:
        child = self.launcher.children.get(fault.target)
        pid = child.pid if child is not None else None
        alive = child is not None and child.popen.poll() is None
        action = fault.action
        if phase == "start":
            if action == "restart":
                if alive and pid is not None:  # pid is None only without a child, which is not alive
                    os.kill(pid, signal.SIGKILL)
                    child.popen.wait()
                if not self.launcher.request_respawn(fault.target).wait(30.0):
                    raise RuntimeError(f"{fault.target} was not restarted")
                pid = self.launcher.children[fault.target].pid
            elif not alive or pid is None:  # no child (pid None) is not alive either
                raise ProcessLookupError(f"{fault.target} is not running")
            elif action == "kill":
                os.kill(pid, signal.SIGKILL)
            elif action == "term":
                os.kill(pid, signal.SIGTERM)
            elif action == "stop":
                os.kill(pid, signal.SIGSTOP)
            elif action == "delay":
                assert fault.amount is not None  # parse_fault: a delay has an amount
                write_delay(self.launcher.fault_dir, fault.target, fault.amount)
                _signal_when_caught(pid, signal.SIGUSR1, fault.target)
        else:
            if not alive or pid is None:  # no child (pid None) is not alive either
                return
            if action == "stop":
                os.kill(pid, signal.SIGCONT)
            elif action == "delay":
                write_delay(self.launcher.fault_dir, fault.target, 0.0)
                _signal_when_caught(pid, signal.SIGUSR1, fault.target)
        record = {"spec": fault.spec, "action": action, "phase": phase, "target": fault.target, "pid": pid,
                  "sim_time": self.sim_time, "wall": time.time()}
        self.fired.append(record)
        self.launcher.log_event("fault" if phase == "start" else "fault_end", fault.segment, record)
