"""The agent's end of the slot-claim protocol (bus_config/transport/claim.py) as a sans-IO state machine.

An agent started with ``--index auto`` asks the plant for a slot until one is given.  :class:`ClaimCore`
makes every decision of that: when to ask, how long to wait before asking again (a delay that doubles from
``retry[0]`` to ``retry[1]`` s), which reply to take, and when to give up.  Its inputs are the current time
and each reply to a query, or the end of a query's window with no slot given, or a timer; its outputs are
one step each:

* :class:`Query`: send the claim query now; feed each reply to :meth:`ClaimCore.on_reply` and, if none
  gave a slot, the end of the query to :meth:`ClaimCore.on_query_end`;
* :class:`Wait`: call :meth:`ClaimCore.on_timer` at ``until`` (``delay`` s from the input's time);
* :class:`Claimed`: the slot is this agent's;
* :class:`GiveUp`: no slot (the ``timeout`` passed, or the agent was stopped), with the reason.

A reply the codec refuses (garbled, or for another claimer) or naming an index outside
``1..MAX_SEGMENTS`` is counted (:class:`~bus_config.node.guards.RejectCounter`) and dropped, and the
claim goes on.  The adapter (:func:`bus_config.transport.claim.claim_slot`) does the query and the waits.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

from bus_config import defaults as D
from bus_config.node.guards import RejectCounter
from bus_config.wire.codec import BadMessage, Slot, decode_claim_reply, encode_claim


class Query(NamedTuple):
    """Send the claim query ``payload`` now."""

    payload: bytes


class Wait(NamedTuple):
    """Ask again at ``until``: ``delay`` s after the input's time (what a sleep of the adapter takes)."""

    until: float
    delay: float


class Claimed(NamedTuple):
    """The plant gave this agent ``slot``."""

    slot: Slot


class GiveUp(NamedTuple):
    """No slot: ``reason`` says why."""

    reason: str


Step = Query | Wait | Claimed | GiveUp

#: the reason a query gave no slot
NO_ANSWER = "no plant answers"
ALL_TAKEN = "every slot is taken"


class ClaimCore:
    """One claimer's claim: ``start``, then each reply and the end of each query, the timers, until done.

    ``timeout``: give up once a query ends this many s after the start without a slot (0: never).
    """

    def __init__(self, claimer: str, *, timeout: float = 0.0, retry: tuple[float, float] = D.CLAIM_RETRY,
                 log: logging.Logger | None = None) -> None:
        if not 0.0 < retry[0] <= retry[1]:
            raise ValueError(f"retry {retry}: the first wait must be above 0 and at most the second")
        if not timeout >= 0.0:
            raise ValueError(f"timeout {timeout}: must be 0 (no limit) or above")
        self.claimer = claimer
        self.timeout = timeout
        self.retry = retry
        self.log = log or logging.getLogger("concord.claim")
        self.rejects = RejectCounter(self.log, name="claim")
        self.request = encode_claim(claimer)  # raises BadMessage ``claimer`` for an empty or overlong id
        self.deadline: float | None = None
        self.delay = retry[0]
        self.slot: Slot | None = None
        self.gave_up: str | None = None  # why the claim gave up, once it has
        #: the absolute time of the next :meth:`on_timer` call wanted, or None
        self.timer: float | None = None
        self.done = False
        self.queries = 0
        self.replies = 0
        self._reason = NO_ANSWER  # why the current query has given no slot so far
        self._last_reason = ""

    def start(self, now: float) -> Step:
        """The first query; the ``timeout`` runs from ``now``."""
        self.deadline = now + self.timeout if self.timeout > 0 else None
        return self._query()

    def on_reply(self, payload: bytes, now: float) -> Claimed | None:
        """One reply to the current query: the slot it gives (the claim is over), or None (go on)."""
        if self.done:
            return None
        self.replies += 1
        try:
            slot = decode_claim_reply(payload, self.claimer)
        except BadMessage as exc:
            self.rejects.reject(exc, "", now)
            return None
        if slot is None:
            self._reason = ALL_TAKEN
            return None
        if not 1 <= slot.index <= D.MAX_SEGMENTS:
            self.rejects.reject("range", f"a claim reply's index {slot.index} outside 1..{D.MAX_SEGMENTS}", now)
            return None
        self.slot, self.done, self.timer = slot, True, None
        return Claimed(slot)

    def on_query_end(self, now: float) -> Step:
        """The current query's replies are all in and gave no slot: wait and ask again, or give up."""
        if self.done:
            return self._over()
        reason, self._reason = self._reason, NO_ANSWER
        if reason != self._last_reason:
            self.log.info("claim %s: %s; asking again", self.claimer, reason)
            self._last_reason = reason
        if self.deadline is not None and now >= self.deadline:
            return self._give_up(f"none within {self.timeout:g}s ({reason})")
        wait = Wait(now + self.delay, self.delay)
        self.delay = min(self.delay * 2, self.retry[1])
        self.timer = wait.until
        return wait

    def on_timer(self, now: float) -> Step:
        """The wait is over: ask again."""
        if self.done:
            return self._over()
        self.timer = None
        return self._query()

    def on_stop(self, now: float) -> Step:
        """The agent was asked to stop: give up (a slot already claimed stays claimed)."""
        if self.done:
            return self._over()
        return self._give_up("stopped")

    def stats(self) -> dict:
        """Queries sent, replies heard, replies rejected by reason."""
        return {"queries": self.queries, "replies": self.replies, "rejected": self.rejects.by_reason}

    def _query(self) -> Query:
        self.queries += 1
        return Query(self.request)

    def _give_up(self, reason: str) -> GiveUp:
        self.done, self.timer, self.gave_up = True, None, reason
        return GiveUp(reason)

    def _over(self) -> Step:
        """What the claim came to, for an input after it was over."""
        return Claimed(self.slot) if self.slot is not None else GiveUp(self.gave_up or "")
