"""The tip of every tick, kept as one flat array of floats (docs/design.md, "The cycle collector").

A list per tick would leave one object for Python's cycle collector behind each tick: every 700 of them
start a young collection, and every tenth of those an older one, which took 0.9-2.4 ms in the realtime
plant: a deadline miss at 500 Hz when it came at the wrong moment.  Floats in an :class:`array.array` are
no such objects, so a realtime tick leaves nothing behind for the collector.
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence


class TipLog:
    """Every tick's tip ``(x, y, z)``, in order: ``append``, ``len``, ``log[k]`` (a list) and ``tolist``."""

    __slots__ = ("_xyz",)

    def __init__(self) -> None:
        self._xyz = array("d")

    def append(self, tip: Sequence[float]) -> None:
        """Note the tip of the next tick (three floats)."""
        if len(tip) != 3:
            raise ValueError(f"a tip has 3 coordinates, got {len(tip)}")
        self._xyz.extend(tip)

    def __len__(self) -> int:
        return len(self._xyz) // 3

    def __getitem__(self, k: int) -> list[float]:
        n = len(self)
        if not -n <= k < n:
            raise IndexError(f"tick {k} of {n}")
        k %= n
        return self._xyz[3 * k:3 * k + 3].tolist()

    def __eq__(self, other: object) -> bool:
        if isinstance(other, TipLog):
            return self._xyz == other._xyz
        if isinstance(other, list):
            return self.tolist() == other
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]  # mutable

    def tolist(self) -> list[list[float]]:
        """Every tip as a list of three floats (the result's ``tips``), bit for bit as noted."""
        xyz = self._xyz.tolist()
        return [xyz[k:k + 3] for k in range(0, len(xyz), 3)]
