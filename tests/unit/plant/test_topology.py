"""Who sums over whom (plant/topology.py): the chain the plant announces, split or bridged across dead segments."""

from __future__ import annotations

import numpy as np
import pytest

from plant.kinematics import exp_so3, relative_rotations
from plant.topology import Links, chain_links, sensed_rotations


def L(prev: int, nxt: int, end: bool = False) -> Links:  # a table row's shorthand
    return Links(prev, nxt, end)


@pytest.mark.parametrize(("active", "bridge", "want"), [
    ({1, 2, 3, 4, 5}, False, {1: L(0, 2), 2: L(1, 3), 3: L(2, 4), 4: L(3, 5), 5: L(4, 0, True)}),
    ({1, 2, 3, 4, 5}, True, {1: L(0, 2), 2: L(1, 3), 3: L(2, 4), 4: L(3, 5), 5: L(4, 0, True)}),
    ({1, 2, 4, 5}, False, {1: L(0, 2), 2: L(1, 0), 4: L(0, 5), 5: L(4, 0, True)}),  # split at 3
    ({1, 2, 4, 5}, True, {1: L(0, 2), 2: L(1, 4), 4: L(2, 5), 5: L(4, 0, True)}),  # bridged over 3
    ({2, 3, 4, 5}, True, {2: L(0, 3), 3: L(2, 4), 4: L(3, 5), 5: L(4, 0, True)}),  # the first dead
    ({1, 2, 3, 4}, True, {1: L(0, 2), 2: L(1, 3), 3: L(2, 4), 4: L(3, 0, True)}),  # the end dead: 4 takes the term
    ({1, 5}, True, {1: L(0, 5), 5: L(1, 0, True)}),
    ({1, 5}, False, {1: L(0, 0), 5: L(0, 0, True)}),
    ({3}, True, {3: L(0, 0, True)}),
    (set(), True, {}),
    ({0, 2, 6}, True, {2: L(0, 0, True)}),  # indices outside 1..N are no segments
])
def test_the_links_of_a_chain_split_or_bridged(active: set[int], bridge: bool, want: dict[int, Links]) -> None:
    assert chain_links(5, active, bridge) == want


def test_a_bridged_sensed_rotation_is_relative_to_the_announced_predecessor_and_leaves_its_input_alone() -> None:
    """Across the gap, ``R_j^T R_i`` with j the predecessor; elsewhere the adjacent ``rel_i``; the caller's ``rel``
    is not written over (a pure function: the plant keeps its own)."""
    R = exp_so3(np.random.default_rng(5).standard_normal((5, 3)))
    rel = relative_rotations(R)
    kept = rel.copy()
    sensed = sensed_rotations(R, rel, chain_links(5, {1, 2, 4, 5}, bridge=True))
    assert np.array_equal(rel, kept)
    np.testing.assert_allclose(sensed[3], R[1].T @ R[3], rtol=0, atol=1e-15)  # segment 4 beside segment 2
    for i in (0, 1, 4):
        assert np.array_equal(sensed[i], rel[i])
    assert sensed_rotations(R, rel, chain_links(5, {1, 2, 4, 5}, bridge=False)) is rel  # no gap bridged: as it is
