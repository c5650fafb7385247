"""Who sums over whom: the live chain the plant announces in every ``sense`` (pure functions)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.kinematics import matTmul


@dataclass(frozen=True)
class Links:
    """Segment i's neighbours for one round: indices 1..N, 0 for none; ``is_end`` takes the term."""

    prev: int
    next: int
    is_end: bool


def chain_links(n: int, active: set[int], bridge: bool) -> dict[int, Links]:
    """The neighbours of every active segment.

    Without bridging, i's neighbours are i-1 and i+1 when active: a dead
    segment splits the chain.  With bridging, they are the nearest active
    segments on either side, so the chain stays connected across a gap.  The
    live end (highest active index) receives the leader's term.
    """
    order = sorted(i for i in active if 1 <= i <= n)
    end = order[-1] if order else 0
    links = {}
    for k, i in enumerate(order):
        if bridge:
            prev = order[k - 1] if k > 0 else 0
            nxt = order[k + 1] if k + 1 < len(order) else 0
        else:
            prev = i - 1 if (i - 1) in active else 0
            nxt = i + 1 if (i + 1) in active else 0
        links[i] = Links(prev, nxt, i == end)
    return links


def sensed_rotations(R: np.ndarray, rel: np.ndarray, links: dict[int, Links]) -> np.ndarray:
    """``rel_i`` as segment i senses it: relative to its announced predecessor.

    Across a bridged gap that is ``R_j^T R_i`` with j the predecessor; elsewhere
    the adjacent ``rel_i = R_{i-1}^T R_i`` (``R_1`` for the first segment).
    """
    out = rel
    for i, link in links.items():
        if link.prev and link.prev != i - 1:
            if out is rel:
                out = rel.copy()
            out[i - 1] = matTmul(R[link.prev - 1], R[i - 1])
    return out
