"""Zenoh key expressions of the concord bus: every key is built here, by :class:`Keys` (docs/design.md, "Keys").

Every key starts with ``concord/<robot>/``; segment indices run 1..N::

    concord/<robot>/seg/<i>/sense     plant -> agent i          Sense
    concord/<robot>/seg/<i>/state     agent i -> neighbours     State
    concord/<robot>/seg/<i>/cmd       agent i -> plant          Cmd
    concord/<robot>/seg/<i>/alive     liveliness token of agent i
    concord/<robot>/leader/term       leader -> end segment     LeaderTerm
    concord/<robot>/leader/alive      liveliness token of the leader
    concord/<robot>/recorder/alive    liveliness token of a recorder
    concord/<robot>/tip               plant -> leader, viewers  Tip
    concord/<robot>/target            anyone -> leader          Target
    concord/<robot>/event             anyone -> recorder        Event
    concord/<robot>/control           launcher -> plant         Control
    concord/<robot>/claim             agent -> plant (query)    Claim, reply ClaimReply
"""

from __future__ import annotations

import re

from bus_config.defaults import MAX_SEGMENTS, ROBOT

PREFIX = "concord"
DEFAULT_ROBOT = ROBOT
__all__ = ["DEFAULT_ROBOT", "KINDS", "MAX_INDEX", "MAX_SEGMENTS", "PREFIX", "ROBOT_KINDS", "SEGMENT_KINDS", "Keys",
           "parse", "validate_index", "validate_robot"]

#: Kinds that live under ``seg/<i>/`` and carry a segment index.
SEGMENT_KINDS: tuple[str, ...] = ("sense", "state", "cmd", "alive")
#: Kinds with a single key per robot, mapped to their key suffix.
ROBOT_KINDS: dict[str, str] = {
    "term": "leader/term",
    "tip": "tip",
    "target": "target",
    "event": "event",
    "control": "control",
}
#: Every kind a concrete key can have.
KINDS: tuple[str, ...] = SEGMENT_KINDS + tuple(ROBOT_KINDS)

#: Highest index a key can name: indices travel as uint32 (Sense.index), and :func:`parse` takes no more.
MAX_INDEX = 2**32 - 1

_ROBOT_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_INDEX_RE = re.compile(r"[1-9][0-9]{0,9}")
_SUFFIX_TO_KIND = {suffix: kind for kind, suffix in ROBOT_KINDS.items()}


def validate_robot(robot: str) -> str:
    """Return ``robot`` if it is 1-64 letters, digits, ``_`` or ``-``; else raise ValueError."""
    if not isinstance(robot, str) or not _ROBOT_RE.fullmatch(robot):
        raise ValueError(f"invalid robot name {robot!r}: use 1-64 letters, digits, '_' or '-'")
    return robot


def validate_index(index: int) -> int:
    """Return ``index`` if it is an int in 1..MAX_INDEX; else raise ValueError."""
    if isinstance(index, bool) or not isinstance(index, int) or not 1 <= index <= MAX_INDEX:
        raise ValueError(f"invalid segment index {index!r}: must be an int in 1..{MAX_INDEX}")
    return index


class Keys:
    """The keys of one robot: ``Keys("arm").sense(3) == "concord/arm/seg/3/sense"``."""

    __slots__ = ("robot", "root")

    def __init__(self, robot: str = DEFAULT_ROBOT) -> None:
        self.robot = validate_robot(robot)
        self.root = f"{PREFIX}/{self.robot}"

    def __repr__(self) -> str:
        return f"Keys({self.robot!r})"

    def _seg(self, kind: str, i: int) -> str:
        return f"{self.root}/seg/{validate_index(i)}/{kind}"

    def sense(self, i: int) -> str:
        """``seg/<i>/sense``: plant -> agent i."""
        return self._seg("sense", i)

    def state(self, i: int) -> str:
        """``seg/<i>/state``: agent i -> its neighbours."""
        return self._seg("state", i)

    def cmd(self, i: int) -> str:
        """``seg/<i>/cmd``: agent i -> plant."""
        return self._seg("cmd", i)

    def alive(self, i: int) -> str:
        """``seg/<i>/alive``: agent i's liveliness token."""
        return self._seg("alive", i)

    def seg_all(self, kind: str) -> str:
        """``seg/*/<kind>``, every segment's key of a segment kind."""
        if kind not in SEGMENT_KINDS:
            raise ValueError(f"{kind!r} is not a segment kind {SEGMENT_KINDS}")
        return f"{self.root}/seg/*/{kind}"

    def term(self) -> str:
        """``leader/term``: leader -> the live end segment."""
        return f"{self.root}/leader/term"

    def leader_alive(self) -> str:
        """``leader/alive``: the leader's liveliness token."""
        return f"{self.root}/leader/alive"

    def recorder_alive(self) -> str:
        """``recorder/alive``: a recorder's liveliness token (once every publisher knows its subscription)."""
        return f"{self.root}/recorder/alive"

    def tip(self) -> str:
        """``tip``: plant -> leader, viewers."""
        return f"{self.root}/tip"

    def target(self) -> str:
        """``target``: anyone -> leader."""
        return f"{self.root}/target"

    def event(self) -> str:
        """``event``: faults, joins, deaths, waypoint switches."""
        return f"{self.root}/event"

    def control(self) -> str:
        """``control``: launcher or operator -> plant."""
        return f"{self.root}/control"

    def claim(self) -> str:
        """``claim``: the plant's queryable that hands out segment slots (``--index auto``).

        Not a message kind: queries are not publications, so it is not in :data:`ROBOT_KINDS`.
        """
        return f"{self.root}/claim"

    def all(self) -> str:
        """``**``: everything of one robot (recorder, viewers)."""
        return f"{self.root}/**"

    def of(self, kind: str, index: int | None = None) -> str:
        """The key of ``kind``; ``index`` is required for segment kinds only."""
        if kind in SEGMENT_KINDS:
            if index is None:
                raise ValueError(f"kind {kind!r} needs a segment index")
            return self._seg(kind, index)
        if kind in ROBOT_KINDS:
            if index is not None:
                raise ValueError(f"kind {kind!r} takes no segment index")
            return f"{self.root}/{ROBOT_KINDS[kind]}"
        raise ValueError(f"unknown kind {kind!r}; known: {KINDS}")


def parse(key: str) -> tuple[str, str, int | None]:
    """Split a concrete concord key into ``(robot, kind, index or None)``.

    Raises ValueError for anything that is not exactly a key :class:`Keys` builds for a
    message (foreign prefixes, wildcards, bad robot names, index 0, leading zeros).
    """
    if not isinstance(key, str):
        raise ValueError(f"not a key: {key!r}")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != PREFIX or not _ROBOT_RE.fullmatch(parts[1]):
        raise ValueError(f"not a concord key: {key!r}")
    robot, rest = parts[1], parts[2:]
    if len(rest) == 3 and rest[0] == "seg" and rest[2] in SEGMENT_KINDS:
        if not _INDEX_RE.fullmatch(rest[1]) or int(rest[1]) > MAX_INDEX:
            raise ValueError(f"bad segment index in key {key!r}")
        return robot, rest[2], int(rest[1])
    kind = _SUFFIX_TO_KIND.get("/".join(rest))
    if kind is None:
        raise ValueError(f"unknown concord key: {key!r}")
    return robot, kind, None
