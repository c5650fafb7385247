"""Bus messages of a chain of ``n`` segments, for the recorder's tests: a sense says which neighbours its segment
has and whether it is the end, as the plant's do; ``sense``, ``tip`` and ``term`` come parsed, as the recorder's
views take them (``recorder.messages.parse``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from bus_config.wire import codec
from recorder.messages import parse

DT = 0.01  # s a tick, for a message's sim time when none is given
TIP = (0.1, 0.2, 1.9)


def sense_bytes(tick: int, index: int, n: int, p: Sequence[float] = (1.0, 0.0, 0.0), stage: int = 0,
                sim_time: float | None = None) -> bytes:
    """Segment ``index`` of ``n``'s sense of ``tick`` (chord ``p``, identity frame), encoded."""
    t = tick * DT if sim_time is None else sim_time
    return codec.encode_sense(tick, stage, index, t, list(p), np.eye(3), index > 1, index < n, index == n)


def sense(tick: int, index: int, n: int, p: Sequence[float] = (1.0, 0.0, 0.0), stage: int = 0,
          sim_time: float | None = None) -> Any:
    return parse("sense", sense_bytes(tick, index, n, p, stage, sim_time), index)


def tip(tick: int, segments: int = 2) -> Any:
    return parse("tip", codec.encode_tip(tick, 0, tick * DT, list(TIP), np.eye(3), segments, segments))


def term(tick: int, waypoint: int = 0, error: float = 1.0, stage: int = 0) -> Any:
    return parse("term", codec.encode_term(tick, stage, 2, [0.0, 0.0, 0.0], waypoint, error), 2)
