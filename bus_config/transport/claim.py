"""Segment slot claiming: how an agent started with ``--index auto`` learns its index.

Scaled replicas (``docker-compose up --scale segment=N``) cannot be told their
index, so they ask the plant.  The protocol:

1. The agent queries ``concord/<robot>/claim`` with a ``Claim`` carrying a
   claimer id unique to the process (:func:`claimer_id`).  No reply (the plant
   is not up yet) or ``index 0`` (every slot is taken) means: ask again later.
2. The plant answers with a free slot ``1..N`` and whether it is the end
   segment, and reserves that slot for the claimer for ``hold`` seconds.  A
   claimer that asks again (its reply was lost) gets the same slot back.
3. The agent declares its liveliness token ``seg/<i>/alive``.  From then on
   the token holds the slot; the reservation is dropped.  When the token
   vanishes (crash, container kill) the slot is free for the next claimer, so a
   replacement reclaims it.  A reservation whose token never comes expires.

Two claimers racing for the last slot never get the same one: the plant hands
out slots one query at a time under a lock (:class:`ClaimBook`), and a slot
reserved for one claimer is not free for another.

:func:`choose_slot` is the pure rule; :class:`ClaimBook` is the plant's
thread-safe state; :func:`serve_claims` and :func:`claim_slot` are the two bus
ends.  The agent learns only its own index and whether it is the end, never N.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from bus_config.wire import concord_pb2 as pb
from bus_config.wire.codec import BadMessage

#: Seconds a slot stays reserved for a claimer whose liveliness token has not appeared yet.
DEFAULT_HOLD = 5.0
#: Longest accepted claimer id, in characters.
MAX_CLAIMER = 256
MAX_CLAIM_PAYLOAD = 4096


@dataclass(frozen=True)
class Reservation:
    """Slot reserved for ``claimer`` until ``until`` (monotonic seconds)."""

    claimer: str
    until: float


@dataclass(frozen=True)
class Slot:
    """What a claimer is told: its index and whether it is the end segment."""

    index: int
    is_end: bool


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
        r = reservations.get(i)
        if r is not None and r.until > now:
            continue
        return i
    return 0


class ClaimBook:
    """The plant's slot table: which slots tokens hold, which are reserved for whom.

    :meth:`claim` runs on zenoh query threads and :meth:`token` on liveliness
    threads; one lock serialises them.  ``clock`` is injectable for tests.
    """

    def __init__(self, n: int, hold: float = DEFAULT_HOLD, clock: Callable[[], float] = time.monotonic) -> None:
        if n < 1:
            raise ValueError(f"a claim book needs n >= 1, got {n}")
        self.n = n
        self.hold = hold
        self._clock = clock
        self._lock = threading.Lock()
        self._held: set[int] = set()
        self._reserved: dict[int, Reservation] = {}

    def claim(self, claimer: str) -> Slot | None:
        """Reserve a slot for ``claimer``; None if none is free now."""
        with self._lock:
            now = self._clock()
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
        with self._lock:
            if alive:
                self._held.add(index)
                self._reserved.pop(index, None)
            else:
                self._held.discard(index)

    def _prune(self, now: float) -> None:
        for i in [i for i, r in self._reserved.items() if r.until <= now]:
            del self._reserved[i]

    def snapshot(self) -> dict[str, Any]:
        """``{"held": [...], "reserved": {slot: claimer}, "free": [...]}`` right now."""
        with self._lock:
            self._prune(self._clock())
            held = sorted(self._held)
            reserved = {i: r.claimer for i, r in sorted(self._reserved.items())}
        free = [i for i in range(1, self.n + 1) if i not in held and i not in reserved]
        return {"held": held, "reserved": reserved, "free": free}


# --------------------------------------------------------------------------- wire


def claimer_id() -> str:
    """An id unique to this process: ``<hostname>-<pid>-<random hex>`` (a container's hostname is its id)."""
    host = "".join(c if c.isalnum() or c in "-_." else "_" for c in socket.gethostname())[:64] or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(4)}"


def _check_claimer(claimer: str) -> str:
    if not claimer or len(claimer) > MAX_CLAIMER:
        raise BadMessage("claimer", f"claimer id must be 1-{MAX_CLAIMER} characters")
    return claimer


def _parse(cls: type, payload: bytes | bytearray | memoryview | None, what: str) -> Any:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise BadMessage("parse", f"{what}: no payload")
    if len(payload) > MAX_CLAIM_PAYLOAD:
        raise BadMessage("size", f"{what} of {len(payload)} bytes is too large")
    msg = cls()
    try:
        msg.ParseFromString(bytes(payload))
    except Exception as exc:  # any parse failure means "bad message"
        raise BadMessage("parse", f"{what}: {type(exc).__name__}") from None
    return msg


def encode_claim(claimer: str) -> bytes:
    """The query payload of a claim."""
    return pb.Claim(claimer=_check_claimer(claimer)).SerializeToString()


def decode_claim(payload: bytes | bytearray | memoryview | None) -> str:
    """The claimer id of a claim query; raises :class:`BadMessage` only."""
    return _check_claimer(_parse(pb.Claim, payload, "claim").claimer)


def encode_claim_reply(claimer: str, slot: Slot | None, hold: float) -> bytes:
    """The plant's reply: the reserved slot, or index 0 when none is free."""
    return pb.ClaimReply(claimer=claimer, index=slot.index if slot else 0,
                         is_end=bool(slot and slot.is_end), hold=hold).SerializeToString()


def decode_claim_reply(payload: bytes | bytearray | memoryview, claimer: str) -> Slot | None:
    """The slot in a reply meant for ``claimer`` (None: none free); raises :class:`BadMessage` only."""
    msg = _parse(pb.ClaimReply, payload, "claim reply")
    if msg.claimer != claimer:
        raise BadMessage("claimer", f"reply for {msg.claimer!r}, not {claimer!r}")
    if msg.index == 0:
        return None
    return Slot(int(msg.index), bool(msg.is_end))


# --------------------------------------------------------------------------- bus ends


class _Waiter(Protocol):
    def wait(self, timeout: float) -> bool: ...

    def __bool__(self) -> bool: ...


def serve_claims(
    bus: Any,
    book: ClaimBook,
    on_claim: Callable[[str, Slot | None], None] | None = None,
    on_reject: Callable[[BadMessage], None] | None = None,
) -> Any:
    """Declare the plant's claim queryable on ``concord/<robot>/claim`` (``bus``: a transport ``Bus``).

    ``on_claim(claimer, slot)`` is called after each answered claim (on a zenoh thread).
    """

    def handle(_key: str, payload: bytes | None) -> bytes | None:
        try:
            claimer = decode_claim(payload)
        except BadMessage as exc:
            if on_reject is not None:
                on_reject(exc)
            return None
        slot = book.claim(claimer)
        if on_claim is not None:
            on_claim(claimer, slot)
        return encode_claim_reply(claimer, slot, book.hold)

    return bus.queryable(bus.keys.claim(), handle)


def claim_slot(
    bus: Any,
    claimer: str,
    *,
    stop: _Waiter | None = None,
    timeout: float = 0.0,
    query_timeout: float = 1.0,
    retry: tuple[float, float] = (0.1, 1.0),
    log: logging.Logger | None = None,
) -> Slot | None:
    """Ask the plant for a slot until one is given; None on ``stop`` or after ``timeout`` s (0: no limit).

    Retries with a delay that doubles from ``retry[0]`` to ``retry[1]`` s while
    the plant does not answer (not up yet) or has no free slot.
    """
    log = log or logging.getLogger("concord.claim")
    key = bus.keys.claim()
    request = encode_claim(claimer)
    deadline = time.monotonic() + timeout if timeout > 0 else None
    delay = retry[0]
    last_reason = ""
    while not stop:
        reason = "no plant answers"
        for _reply_key, payload in bus.get(key, request, timeout=query_timeout):
            try:
                slot = decode_claim_reply(payload, claimer)
            except BadMessage as exc:
                log.debug("ignoring a claim reply: %s", exc)
                continue
            if slot is not None:
                return slot
            reason = "every slot is taken"
        if reason != last_reason:
            log.info("claim %s: %s; asking again", claimer, reason)
            last_reason = reason
        if deadline is not None and time.monotonic() >= deadline:
            return None
        if stop is None:
            time.sleep(delay)
        elif stop.wait(delay):
            return None
        delay = min(delay * 2, retry[1])
    return None
