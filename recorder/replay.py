"""Replay a concord MCAP into Rerun: the same entities as the live stream, from the file alone.

Works on a truncated file (a recorder killed with SIGKILL): every complete
chunk is replayed.
"""

from __future__ import annotations

import os
import time
from typing import Any

from recorder.mcap_messages import decoded
from recorder.recording import VIEW_KINDS
from recorder.rerun_view import RerunView, close_stream, open_stream


def replay(
    path: str | os.PathLike[str],
    target: str,
    *,
    every: int = 1,
    recording_id: str | None = None,
) -> dict[str, Any]:
    """Log ``path`` to ``target`` (``save:OUT.rrd``, ``OUT.rrd``, ``rerun+http://...``, ``spawn``).

    Returns ``messages`` (records in the file), ``decoded``, ``seconds``,
    ``messages_per_s``, ``complete``, ``bad_chunks`` and ``ticks``.
    """
    t0 = time.perf_counter()
    stats: dict[str, Any] = {}
    rec = open_stream(target, recording_id=recording_id)
    view = RerunView(rec, every=every)
    add = view.add
    n = 0
    try:
        for ch, _log_time, msg in decoded(path, VIEW_KINDS, stats=stats):
            assert ch.kind is not None  # decoded yields only channels of a message kind
            add(ch.kind, msg)
            n += 1
        view.flush(final=True)
    finally:
        close_stream(rec)
    seconds = time.perf_counter() - t0
    messages = int(stats.get("messages", 0))
    return {
        "mcap": str(path), "target": target, "messages": messages, "decoded": n,
        "malformed": stats.get("malformed", 0), "complete": bool(stats.get("complete")),
        "bad_chunks": stats.get("bad_chunks", 0),
        "chunks": stats.get("chunks", 0), "ticks": view.logged_ticks, "seconds": seconds,
        "messages_per_s": messages / seconds if seconds > 0 else None,
    }
