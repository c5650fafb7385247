"""The plant's slot book for agents started with ``--index auto`` (the protocol: bus_config/transport/claim.py).

:func:`choose_slot` is the pure rule; :class:`ClaimBook` is the plant core's state.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from bus_config.defaults import CLAIM_HOLD
from bus_config.wire.codec import Slot


@dataclass(frozen=True)
class Reservation:
    """Slot reserved for ``claimer`` until ``until`` (monotonic seconds)."""

    claimer: str
    until: float


def choose_slot(
    n: int, held: set[int] | frozenset[int], reservations: Mapping[int, Reservation], claimer: str, now: float
) -> int:
    """The slot to give ``claimer``; 0 if none is free.

    * A claimer that already has an unexpired reservation on a slot nobody
      holds gets that slot again (a retried query is idempotent).
    * Otherwise the lowest slot in 1..n that no token holds and no other
      claimer has an unexpired reservation on.
    """
    for i, r in reservations.items():
        if r.claimer == claimer and r.until > now and i not in held and 1 <= i <= n:
            return i
    for i in range(1, n + 1):
        if i in held:
            continue
        other = reservations.get(i)
        if other is not None and other.until > now:
            continue
        return i
    return 0


class ClaimBook:
    """The plant's slot table: which slots tokens hold, which are reserved for whom.

    Plain state: the caller passes the time, and the plant core's runtime serialises the calls.
    """

    def __init__(self, n: int, hold: float = CLAIM_HOLD) -> None:
        if n < 1:
            raise ValueError(f"a claim book needs n >= 1, got {n}")
        self.n = n
        self.hold = hold
        self._held: set[int] = set()
        self._reserved: dict[int, Reservation] = {}

    def claim(self, claimer: str, now: float) -> Slot | None:
        """Reserve a slot for ``claimer`` at time ``now``; None if none is free now."""
        self._prune(now)
        i = choose_slot(self.n, self._held, self._reserved, claimer, now)
        if i == 0:
            return None
        self._reserved[i] = Reservation(claimer, now + self.hold)
        return Slot(i, i == self.n)

    def token(self, index: int, alive: bool) -> None:
        """A liveliness token on ``seg/<index>/alive`` appeared (True) or vanished (False)."""
        if not 1 <= index <= self.n:
            return
        if alive:
            self._held.add(index)
            self._reserved.pop(index, None)
        else:
            self._held.discard(index)

    def _prune(self, now: float) -> None:
        for i in [i for i, r in self._reserved.items() if r.until <= now]:
            del self._reserved[i]

    def snapshot(self, now: float) -> dict[str, Any]:
        """``{"held": [...], "reserved": {slot: claimer}, "free": [...]}`` at time ``now``."""
        self._prune(now)
        held = sorted(self._held)
        reserved = {i: r.claimer for i, r in sorted(self._reserved.items())}
        free = [i for i in range(1, self.n + 1) if i not in held and i not in reserved]
        return {"held": held, "reserved": reserved, "free": free}
