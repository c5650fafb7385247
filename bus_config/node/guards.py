"""Protocol guards every node core applies to its input: tick order per source, and rejections counted and
logged at most once a second per reason.

Both are plain state: the caller passes the current time, and the node runtime
that feeds a core serialises every call (docs/design.md, "Cores").
"""

from __future__ import annotations

import logging
from collections.abc import Hashable

from bus_config import defaults as D
from bus_config.wire.codec import BadMessage


class TickGuard:
    """Per-source ordering guard: a message's (tick, stage) must be newer than the last accepted.

    An older (tick, stage) is rejected as ``stale`` ("its tick is not from the
    past"); an equal one is a re-delivery, rejected as ``duplicate``.

    Hostile input (all optional; the default guard has none of it):

    * ``max_ahead``: a tick more than this many ticks past the source's newest is
      rejected as ``future``, so that one forged far-future tick cannot make every
      genuine message after it look stale; unless the source's message before it was
      rejected so too and this one follows that one within the window: the source has
      moved on, and the receiver missed what came between (a receiver stopped for a while
      is handed only the newest of its backlog, ``keep``).  Such a jump may be two forged
      ticks in that order: the next message that goes on in order from where the source was
      before it (within the window) is taken, and the source is back on that line, so the two
      hold its genuine messages up for one of them, as one forged tick inside the window
      would (a source that did move on sends no tick from before its jump again);
    * ``max_stage``: a stage above it is rejected as ``range``;
    * ``resync_after``: once nothing from a source was accepted for this many
      seconds, its next message is accepted whatever its tick (a restarted
      plant, a reconnection, or recovery from a forged tick inside the window);
    * ``restart_after``: the same, sooner, for round (0, 0) only: a source that
      starts a new run (a plant started again) after this many quiet seconds.
    """

    def __init__(
        self,
        *,
        max_ahead: int | None = None,
        max_stage: int | None = None,
        resync_after: float | None = None,
        restart_after: float | None = None,
    ) -> None:
        self._newest: dict[Hashable, tuple[int, int]] = {}
        self._accepted_at: dict[Hashable, float] = {}
        self._ahead: dict[Hashable, tuple[int, int]] = {}  # the source's last message refused as future
        self._before_jump: dict[Hashable, tuple[int, int]] = {}  # where it was before its last jump taken
        self.max_ahead = max_ahead
        self.max_stage = max_stage
        self.resync_after = resync_after
        self.restart_after = restart_after

    @classmethod
    def for_node(cls) -> TickGuard:
        """The guard every node core keeps: the protocol's window, stages and resyncs (bus_config/defaults.py)."""
        return cls(max_ahead=D.MAX_AHEAD, max_stage=D.MAX_STAGE, resync_after=D.RESYNC_AFTER,
                   restart_after=D.RESTART_AFTER)

    def check(self, source: Hashable, tick: int, stage: int, now: float, vouched: bool = False) -> None:
        """Accept and remember (tick, stage) at time ``now``, or raise BadMessage ``stale``, ``duplicate``,
        ``future`` or ``range``.

        ``vouched``: the caller has bounded the tick against a clock it trusts (an agent's own
        round, from the plant), so a jump past ``max_ahead`` is genuine (e.g. after a freeze).
        """
        here = (tick, stage)
        if self.max_stage is not None and stage > self.max_stage:
            raise BadMessage("range", f"{source}: stage {stage} above {self.max_stage}")
        last = self._newest.get(source)
        if last is not None:
            if here == last:
                raise BadMessage("duplicate", f"{source}: tick {tick} stage {stage} seen already")
            quiet = now - self._accepted_at[source]
            stalled = self.resync_after is not None and quiet > self.resync_after
            # a new run of the source: its first round, after a pause no running source makes
            stalled |= self.restart_after is not None and here == (0, 0) and quiet > self.restart_after
            if not stalled:
                if here < last:
                    before = self._before_jump.get(source)
                    if not (self.max_ahead is not None and before is not None and before < here
                            and tick - before[0] <= self.max_ahead):
                        raise BadMessage("stale",
                                         f"{source}: tick {tick} stage {stage} older than {last[0]}/{last[1]}")
                    del self._before_jump[source]  # the jump was forged: the source goes on from where it was
                elif self.max_ahead is not None and tick - last[0] > self.max_ahead and not vouched:
                    ahead = self._ahead.get(source)
                    if ahead is None or not (ahead < here and tick - ahead[0] <= self.max_ahead):
                        self._ahead[source] = here
                        raise BadMessage("future", f"{source}: tick {tick} more than {self.max_ahead} past {last[0]}")
                    self._before_jump[source] = last
        self._newest[source] = here
        self._accepted_at[source] = now
        self._ahead.pop(source, None)

    def accept(self, source: Hashable, tick: int, stage: int, now: float) -> bool:
        """Like :meth:`check`, returning False instead of raising."""
        try:
            self.check(source, tick, stage, now)
        except BadMessage:
            return False
        return True

    def newest(self, source: Hashable) -> tuple[int, int] | None:
        """The newest accepted (tick, stage) of ``source``."""
        return self._newest.get(source)

    def reset(self, source: Hashable | None = None) -> None:
        """Forget one source (e.g. after it rejoined) or, with None, all."""
        if source is None:
            self._newest.clear()
            self._accepted_at.clear()
            self._ahead.clear()
            self._before_jump.clear()
        else:
            self._newest.pop(source, None)
            self._accepted_at.pop(source, None)
            self._ahead.pop(source, None)
            self._before_jump.pop(source, None)


class RejectCounter:
    """Counts rejected messages per reason; logs each reason at most once per ``interval`` s.

    Each log line carries the count since that reason's previous log line.
    """

    def __init__(self, logger: logging.Logger | None = None, *, interval: float = 1.0, name: str = "") -> None:
        self.logger = logger if logger is not None else logging.getLogger("concord.reject")
        self.interval = interval
        self.name = name
        self.counts: dict[str, int] = {}
        self._pending: dict[str, int] = {}
        self._last_detail: dict[str, str] = {}
        self._last_log: dict[str, float] = {}
        self.total = 0

    @property
    def by_reason(self) -> dict[str, int]:
        """A copy of the counts per reason."""
        return dict(self.counts)

    def reject(self, reason: str | BaseException, detail: str, now: float) -> None:
        """Count one rejection at time ``now`` (a reason string, or a BadMessage or other exception)."""
        if isinstance(reason, BadMessage):
            reason, detail = reason.reason, detail or str(reason)
        elif isinstance(reason, BaseException):
            reason, detail = type(reason).__name__, detail or str(reason)
        self.total += 1
        self.counts[reason] = self.counts.get(reason, 0) + 1
        self._pending[reason] = self._pending.get(reason, 0) + 1
        self._last_detail[reason] = detail
        last = self._last_log.get(reason)
        if last is not None and now - last < self.interval:
            return
        self._last_log[reason] = now
        self._log(reason, self._pending.pop(reason), detail)

    def flush(self) -> None:
        """Log every reason that has unlogged rejections (e.g. at shutdown)."""
        pending, self._pending = self._pending, {}
        for reason, count in pending.items():
            self._log(reason, count, self._last_detail.get(reason, ""))

    def _log(self, reason: str, count: int, detail: str) -> None:
        who = f"{self.name}: " if self.name else ""
        self.logger.warning("%srejected %d message(s) [%s] since last report; last: %s", who, count, reason, detail)
