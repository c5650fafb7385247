"""Eq. 3-4 for one segment on plain Python floats: what an agent process runs.

The operations and their order are those of ``segment_agent.law.segment_command``
(numpy), so the bits are the same (tests/unit/segment_agent/test_law.py).  This module imports
no numpy: an agent's process never loads it, which keeps its memory small.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:  # the agent's process never loads numpy (see above); concord.sim.pcc passes arrays
    import numpy as np

Floats = Sequence[float]
#: A neighbour's ``(p_j, rel_j)`` as plain floats: 3 and 9 (row-major) values.
FloatMsg = tuple[Floats, Floats]
#: What the law computes on: a float (an agent), or an array of one component over many segments or runs
#: (``concord.sim.pcc``: the same operations elementwise).
Num = TypeVar("Num", float, "np.ndarray")


def segment_command_floats(
    p: Sequence[Num],
    rel: Sequence[Num],
    prev: tuple[Sequence[Num], Sequence[Num]] | None,
    next_: tuple[Sequence[Num], Sequence[Num]] | None,
    leader_term: Sequence[Num] | None = None,
) -> tuple[list[Num], list[Num]]:
    """Eq. 3 (``u_i``, plus the leader term at the end), then eq. 4 (``G^+ u_i``) for segment i.

    ``p``: my chord (3 values); ``rel``: my relative rotation (9, row-major);
    ``prev``/``next_``: the live neighbours' ``(p_j, rel_j)``, or None.  Returns
    ``(v_i, omega_i)``.  Every product and sum is the one ``segment_command``
    computes, in the same order, and a Python float rounds as a float64 does.
    """
    p0, p1, p2 = p
    u0 = u1 = u2 = 0.0
    have = False
    if prev is not None:  # from_prev: rel_i^T p_{i-1} - p_i
        q0, q1, q2 = prev[0]
        u0 = rel[0] * q0 + rel[3] * q1 + rel[6] * q2 - p0
        u1 = rel[1] * q0 + rel[4] * q1 + rel[7] * q2 - p1
        u2 = rel[2] * q0 + rel[5] * q1 + rel[8] * q2 - p2
        have = True
    if next_ is not None:  # from_next: rel_{i+1} p_{i+1} - p_i
        (n0, n1, n2), r = next_
        t0 = r[0] * n0 + r[1] * n1 + r[2] * n2 - p0
        t1 = r[3] * n0 + r[4] * n1 + r[5] * n2 - p1
        t2 = r[6] * n0 + r[7] * n1 + r[8] * n2 - p2
        if have:
            u0, u1, u2 = u0 + t0, u1 + t1, u2 + t2
        else:
            u0, u1, u2 = t0, t1, t2
    if leader_term is not None:
        e0, e1, e2 = leader_term
        u0, u1, u2 = u0 + e0, u1 + e1, u2 + e2
    scale = 1.0 / (1.0 + (p0 * p0 + p1 * p1 + p2 * p2))  # eq. 4, as pinv_rates
    pu = p0 * u0 + p1 * u1 + p2 * u2
    v = [(u0 + p0 * pu) * scale, (u1 + p1 * pu) * scale, (u2 + p2 * pu) * scale]
    w = [(p1 * u2 - p2 * u1) * scale, (p2 * u0 - p0 * u2) * scale, (p0 * u1 - p1 * u0) * scale]
    return v, w


def sense_links(sense: Any, i: int) -> tuple[int, int]:
    """The neighbours ``(prev, next)`` a sense to segment ``i`` names, as its agent reads them; 0 for none.

    Its ``prev_index``/``next_index`` when set (a bridge across a dead segment), else ``i - 1``/``i + 1`` as
    ``has_prev``/``has_next`` say (segment 1 has none before it); never ``i`` itself.  The one rule of the agent
    (``AgentCore``) and of ``concord resim``, which replays it.
    """
    prev = sense.prev_index or (i - 1 if sense.has_prev and i > 1 else 0)
    nxt = sense.next_index or (i + 1 if sense.has_next else 0)
    return (0 if prev == i else prev), (0 if nxt == i else nxt)
