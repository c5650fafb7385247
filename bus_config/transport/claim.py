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
out slots one query at a time (its core handles one input at a time), and a slot
reserved for one claimer is not free for another.

The plant's end is its core (``plant.claims.ClaimBook`` behind
``PlantCore.on_query``); the agent's end is :func:`claim_slot` here; the
payloads are in ``bus_config.wire.codec``.  The agent learns only its own index and whether it is the end, never N.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import time
from collections.abc import Callable
from typing import Any, Protocol

from bus_config.wire.codec import BadMessage, Slot, decode_claim_reply, encode_claim


def claimer_id() -> str:
    """An id unique to this process: ``<hostname>-<pid>-<random hex>`` (a container's hostname is its id)."""
    host = "".join(c if c.isalnum() or c in "-_." else "_" for c in socket.gethostname())[:64] or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(4)}"


class _Waiter(Protocol):
    def wait(self, timeout: float) -> bool: ...

    def __bool__(self) -> bool: ...


def claim_slot(
    bus: Any,
    claimer: str,
    *,
    stop: _Waiter | None = None,
    timeout: float = 0.0,
    query_timeout: float = 1.0,
    retry: tuple[float, float] = (0.1, 1.0),
    log: logging.Logger | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> Slot | None:
    """Ask the plant for a slot until one is given; None on ``stop`` or after ``timeout`` s (0: no limit).

    Retries with a delay that doubles from ``retry[0]`` to ``retry[1]`` s while
    the plant does not answer (not up yet) or has no free slot.  ``clock`` measures ``timeout``;
    the waits between queries are ``stop.wait`` (``time.sleep`` without ``stop``).
    """
    log = log or logging.getLogger("concord.claim")
    key = bus.keys.claim()
    request = encode_claim(claimer)
    deadline = clock() + timeout if timeout > 0 else None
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
        if deadline is not None and clock() >= deadline:
            return None
        if stop is None:
            time.sleep(delay)
        elif stop.wait(delay):
            return None
        delay = min(delay * 2, retry[1])
    return None
