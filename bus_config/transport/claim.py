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
``PlantCore.on_query``); the agent's end is a core too (``bus_config.node.claim.ClaimCore``: when to ask,
the backoff, the deadline, which reply to take), and :func:`claim_slot` here is its adapter (the query, the
waits); the payloads are in ``bus_config.wire.codec``.  The agent learns only its own index and whether it
is the end, never N.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import time
from collections.abc import Callable
from typing import Any, Protocol

from bus_config import defaults as D
from bus_config.node.claim import ClaimCore, Claimed, GiveUp, Query, Step
from bus_config.wire.codec import Slot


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
    query_timeout: float = D.CLAIM_QUERY_TIMEOUT,
    retry: tuple[float, float] = D.CLAIM_RETRY,
    log: logging.Logger | None = None,
    clock: Callable[[], float] = time.monotonic,
    figures: dict[str, Any] | None = None,
) -> Slot | None:
    """Ask the plant for a slot until one is given; None on ``stop`` or after ``timeout`` s (0: no limit).

    Retries with a delay that doubles from ``retry[0]`` to ``retry[1]`` s while
    the plant does not answer (not up yet) or has no free slot.  ``clock`` measures ``timeout``;
    the waits between queries are ``stop.wait`` (``time.sleep`` without ``stop``).  A garbled reply, one
    for another claimer or one naming an index outside ``1..MAX_SEGMENTS`` is counted, logged (at most once
    a second per reason) and dropped (:class:`~bus_config.node.claim.ClaimCore` decides all this).  ``figures``,
    if given, gets the claim's queries, replies and rejected replies when it ends (the agent's ``STATS`` line).
    """
    log = log or logging.getLogger("concord.claim")
    core = ClaimCore(claimer, timeout=timeout, retry=retry, log=log)
    key = bus.keys.claim()
    step: Step = core.start(clock())
    try:
        while True:
            if isinstance(step, Claimed):
                return step.slot
            if isinstance(step, GiveUp):
                log.warning("no slot claimed (%s)", step.reason)  # the core's reason: stopped, or which wait ran out
                return None
            if isinstance(step, Query):
                if stop:
                    step = core.on_stop(clock())
                    continue
                claimed = None
                for _reply_key, payload in bus.get(key, step.payload, timeout=query_timeout):
                    claimed = core.on_reply(payload, clock())
                    if claimed is not None:
                        break
                step = claimed if claimed is not None else core.on_query_end(clock())
            elif stop is None:
                time.sleep(step.delay)
                step = core.on_timer(clock())
            else:
                step = core.on_stop(clock()) if stop.wait(step.delay) else core.on_timer(clock())
    finally:
        core.rejects.flush()
        if figures is not None:
            figures.update(core.stats())
