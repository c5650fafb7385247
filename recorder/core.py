"""The recorder's bookkeeping as a sans-IO core (docs/design.md, "Recorder").

It subscribes to ``concord/<robot>/**`` and declares the liveliness token
``concord/<robot>/recorder/alive`` once it has seen the tokens of agents 1..N
and the leader (``expect_segments``, ``expect_leader``), or after
``expect_timeout`` s: peers route peer to peer, so a token seen here came over
a link to its owner, and that link carried this recorder's subscription too.
A plant started with ``wait_recorder`` waits for that token before tick 0, so
every publisher knows the recorder before the run starts.

:meth:`RecorderCore.file` does what filing one message needs: its kind and
segment index by its key, whether it parses (a malformed payload is recorded
all the same, and counted), and its publish time: the message's sim time, or
its tick's.  A key that is not a message key a robot of at most ``D.MAX_SEGMENTS``
segments can have (another robot's, a key of no kind, a liveliness key, an index past
the limit) is counted, logged at most once a second, and dropped: it gets no cache
entry, no channel and no line in the stats, so hostile keys cost no memory.  Writing
the file and drawing are :class:`recorder.recording.Recording`'s.
"""

from __future__ import annotations

import logging
from typing import Any, NamedTuple

from bus_config import defaults as D
from bus_config.node.core import CoreBase, Outputs, Subscribe, Token, Watch
from bus_config.node.guards import RejectCounter
from bus_config.wire.codec import BadMessage
from bus_config.wire.keys import ROBOT_KINDS, SEGMENT_KINDS, Keys, parse
from bus_config.wire.schema import MESSAGE_TYPES
from recorder.messages import parse as parse_message

SIM_TIMED = frozenset(("sense", "tip"))
TICK_TIMED = frozenset(("state", "cmd", "term"))
TICK_MEMORY = 4096  # ticks whose sim time is remembered for the tick-only messages
MAX_NS = 2**63 - 1  # MCAP times are uint64 ns; a hostile sim time (NaN, inf, negative, huge) falls back
#: The message keys a robot of at most ``D.MAX_SEGMENTS`` segments can have: the most the recorder files.
MAX_KEYS = (sum(k in MESSAGE_TYPES for k in ROBOT_KINDS)
            + sum(k in MESSAGE_TYPES for k in SEGMENT_KINDS) * D.MAX_SEGMENTS)


def as_ns(seconds: float, fallback: int) -> int:
    """``seconds`` as integer ns, or ``fallback`` when that is not a time an MCAP can hold."""
    t = seconds * 1e9
    return round(t) if 0.0 <= t <= MAX_NS else fallback  # NaN fails both comparisons


class Filed(NamedTuple):
    """One message as the recorder files it."""

    key: str
    payload: bytes
    kind: str | None  # None: not a concord message key
    segment: int | None  # the segment index the key names; None for a robot-wide kind or no message key
    msg: Any  # the parsed message, None if malformed or of no known kind
    log_time: int  # ns, when it was received
    publish_time: int  # ns of sim time (or the receive time when the message carries none)


class RecorderCore(CoreBase):
    """Which keys a recorder hears, when it declares its token, and how each message is filed."""

    def __init__(self, robot: str = D.ROBOT, *, expect_segments: int = 0, expect_leader: bool = False,
                 expect_timeout: float = D.START_TIMEOUT, validate: str = "parse",
                 log: logging.Logger | None = None) -> None:
        self.keys = Keys(robot)
        self.log = log or logging.getLogger("recorder")
        self.validate = validate
        self.want = {self.keys.alive(i) for i in range(1, expect_segments + 1)}
        if expect_leader:
            self.want.add(self.keys.leader_alive())
        self.expect_timeout = expect_timeout
        self.seen: set[str] = set()
        self.declared = False
        self.kinds: dict[str, tuple[str | None, int | None]] = {}
        self.malformed = RejectCounter(self.log, name="recorder: malformed (recorded anyway)")
        self.dropped = RejectCounter(self.log, name="recorder: not a message key of this robot (dropped)")
        self.tick_ns: dict[int, int] = {}
        self.dt: float | None = None

    def start(self, now: float) -> Outputs:
        outs: Outputs = [Subscribe(self.keys.all())]
        if not self.want:
            return [*outs, *self._declare()]
        self.timer = now + self.expect_timeout
        return [*outs, Watch(f"{self.keys.root}/**")]

    def _declare(self) -> Outputs:
        self.declared = True
        self.timer = None
        return [Token(self.keys.recorder_alive())]

    def on_liveliness(self, key: str, alive: bool, now: float) -> Outputs:
        (self.seen.add if alive else self.seen.discard)(key)
        if not self.declared and self.want <= self.seen:
            return self._declare()
        return []

    def on_timer(self, now: float) -> Outputs:
        if self.declared:
            return []
        self.log.warning("declaring the recorder token without having seen %s", sorted(self.want - self.seen))
        return self._declare()

    @property
    def missing(self) -> list[str]:
        """The expected tokens not seen (when the token was declared, or now)."""
        return sorted(self.want - self.seen)

    # ------------------------------------------------------------------ filing

    def kind_of(self, key: str) -> tuple[str | None, int | None]:
        """The concord kind and segment index of ``key``; ``(None, None)`` for a key of no message of this robot.

        Only message keys are cached, so the cache holds at most :data:`MAX_KEYS` entries.
        """
        found = self.kinds.get(key)
        if found is None:
            found = self._classify(key)
            if found[0] is None:
                return found
            self.kinds[key] = found
        return found

    def _classify(self, key: str) -> tuple[str | None, int | None]:
        try:
            robot, kind, index = parse(key)
        except ValueError:
            return None, None
        if robot != self.keys.robot or kind not in MESSAGE_TYPES or (index is not None and index > D.MAX_SEGMENTS):
            return None, None
        return kind, index

    def file(self, key: str, payload: bytes, log_time: int, now: float) -> Filed:
        """One received message, classified, parsed and timed (``log_time`` in ns, ``now`` in s)."""
        kind, index = self.kind_of(key)
        pub = log_time
        msg = None
        if kind is None:  # dropped: counted, logged at most once a second, never written
            self.dropped.reject("key", key[:200], now)
            return Filed(key, payload, None, None, None, log_time, pub)
        try:
            msg = parse_message(kind, payload, index, self.validate)
        except BadMessage as exc:
            self.malformed.reject(exc.reason, f"{key}: {exc}", now)
            return Filed(key, payload, kind, index, None, log_time, pub)
        if kind in SIM_TIMED:
            pub = as_ns(msg.sim_time, log_time)
            if msg.tick not in self.tick_ns:
                self.tick_ns[msg.tick] = pub
                if self.dt is None and msg.tick > 0 and 0.0 < msg.sim_time / msg.tick < 1e9:
                    self.dt = msg.sim_time / msg.tick
                if len(self.tick_ns) > TICK_MEMORY:
                    keep = sorted(self.tick_ns)[-TICK_MEMORY // 2 :]
                    self.tick_ns = {t: self.tick_ns[t] for t in keep}
        elif kind in TICK_TIMED:
            pub = self.tick_time(msg.tick, log_time)
        elif kind == "event":
            pub = as_ns(msg.sim_time, log_time) if msg.sim_time else self.tick_time(msg.tick, log_time)
        return Filed(key, payload, kind, index, msg, log_time, pub)

    def tick_time(self, tick: int, log_time: int) -> int:
        """The sim time of ``tick`` in ns: as the plant stamped it, else ``tick * dt``, else ``log_time``."""
        t = self.tick_ns.get(tick)
        if t is not None:
            return t
        if tick == 0:
            return 0
        return as_ns(tick * self.dt, log_time) if self.dt is not None else log_time

    def stats(self) -> dict:
        return {"malformed": self.malformed.total, "malformed_by_reason": self.malformed.by_reason,
                "unknown_keys": self.dropped.total}

    def flush(self) -> None:
        """Log the rejections not logged yet (at the end of a run)."""
        self.malformed.flush()
        self.dropped.flush()
