"""Zenoh key expressions of the concord bus.

Every key starts with ``concord/<robot>/``; segment indices run 1..N::

    concord/<robot>/seg/<i>/sense     plant -> agent i          Sense
    concord/<robot>/seg/<i>/state     agent i -> neighbours     State
    concord/<robot>/seg/<i>/cmd       agent i -> plant          Cmd
    concord/<robot>/seg/<i>/alive     liveliness token of agent i
    concord/<robot>/leader/term       leader -> end segment     LeaderTerm
    concord/<robot>/tip               plant -> leader, viewers  Tip
    concord/<robot>/target            anyone -> leader          Target
    concord/<robot>/event             anyone -> recorder        Event
    concord/<robot>/control           launcher -> plant         Control
    concord/<robot>/claim             agent -> plant (query)    Claim, reply ClaimReply

Per-segment builders accept ``sense(robot, i)`` or, with the default robot,
``sense(i)``.  :class:`Keys` binds a robot name once.
"""

from __future__ import annotations

import re

from google.protobuf.message import Message

PREFIX = "concord"
DEFAULT_ROBOT = "arm"
MAX_SEGMENTS = 100_000  # the largest robot: segment indices run 1..MAX_SEGMENTS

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

_ROBOT_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_INDEX_RE = re.compile(r"[1-9][0-9]{0,9}")
_SUFFIX_TO_KIND = {suffix: kind for kind, suffix in ROBOT_KINDS.items()}


def validate_robot(robot: str) -> str:
    """Return ``robot`` if it is 1-64 letters, digits, ``_`` or ``-``; else raise ValueError."""
    if not isinstance(robot, str) or not _ROBOT_RE.fullmatch(robot):
        raise ValueError(f"invalid robot name {robot!r}: use 1-64 letters, digits, '_' or '-'")
    return robot


def validate_index(index: int) -> int:
    """Return ``index`` if it is an int >= 1; else raise ValueError."""
    if isinstance(index, bool) or not isinstance(index, int) or index < 1:
        raise ValueError(f"invalid segment index {index!r}: must be an int >= 1")
    return index


def _robot_and_index(robot: str | int, i: int | None) -> tuple[str, int]:
    if i is None:
        if isinstance(robot, str):
            raise TypeError("a segment index is required")
        return DEFAULT_ROBOT, validate_index(robot)
    if not isinstance(robot, str):
        raise TypeError(f"robot must be a str, got {type(robot).__name__}")
    return validate_robot(robot), validate_index(i)


def _seg(kind: str, robot: str | int, i: int | None) -> str:
    r, idx = _robot_and_index(robot, i)
    return f"{PREFIX}/{r}/seg/{idx}/{kind}"


def _root(robot: str) -> str:
    return f"{PREFIX}/{validate_robot(robot)}"


def sense(robot: str | int, i: int | None = None) -> str:
    """``concord/<robot>/seg/<i>/sense``."""
    return _seg("sense", robot, i)


def state(robot: str | int, i: int | None = None) -> str:
    """``concord/<robot>/seg/<i>/state``."""
    return _seg("state", robot, i)


def cmd(robot: str | int, i: int | None = None) -> str:
    """``concord/<robot>/seg/<i>/cmd``."""
    return _seg("cmd", robot, i)


def alive(robot: str | int, i: int | None = None) -> str:
    """``concord/<robot>/seg/<i>/alive`` (a liveliness token, no payload)."""
    return _seg("alive", robot, i)


def term(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/leader/term``."""
    return f"{_root(robot)}/leader/term"


def tip(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/tip``."""
    return f"{_root(robot)}/tip"


def target(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/target``."""
    return f"{_root(robot)}/target"


def event(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/event``."""
    return f"{_root(robot)}/event"


def control(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/control``."""
    return f"{_root(robot)}/control"


def claim(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/claim``: the plant's queryable that hands out segment slots (``--index auto``).

    Not a message kind: queries are not publications, so it is not in :data:`ROBOT_KINDS`.
    """
    return f"{_root(robot)}/claim"


def all(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/**``: everything of one robot (recorder, viewers)."""
    return f"{_root(robot)}/**"


def seg_wildcard(kind: str, robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/seg/*/<kind>`` for a segment kind."""
    if kind not in SEGMENT_KINDS:
        raise ValueError(f"{kind!r} is not a segment kind {SEGMENT_KINDS}")
    return f"{_root(robot)}/seg/*/{kind}"


def sense_all(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/seg/*/sense``."""
    return seg_wildcard("sense", robot)


def state_all(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/seg/*/state``."""
    return seg_wildcard("state", robot)


def cmd_all(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/seg/*/cmd`` (the plant listens here)."""
    return seg_wildcard("cmd", robot)


def alive_all(robot: str = DEFAULT_ROBOT) -> str:
    """``concord/<robot>/seg/*/alive`` (liveliness of every agent)."""
    return seg_wildcard("alive", robot)


def key_for(kind: str, robot: str = DEFAULT_ROBOT, index: int | None = None) -> str:
    """Build the key of ``kind``; ``index`` is required for segment kinds only."""
    if kind in SEGMENT_KINDS:
        if index is None:
            raise ValueError(f"kind {kind!r} needs a segment index")
        return _seg(kind, robot, index)
    if kind in ROBOT_KINDS:
        if index is not None:
            raise ValueError(f"kind {kind!r} takes no segment index")
        return f"{_root(robot)}/{ROBOT_KINDS[kind]}"
    raise ValueError(f"unknown kind {kind!r}; known: {KINDS}")


def parse(key: str) -> tuple[str, str, int | None]:
    """Split a concrete concord key into ``(robot, kind, index or None)``.

    Raises ValueError for anything that is not exactly a key built by this
    module (foreign prefixes, wildcards, bad robot names, index 0, leading zeros).
    """
    if not isinstance(key, str):
        raise ValueError(f"not a key: {key!r}")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != PREFIX or not _ROBOT_RE.fullmatch(parts[1]):
        raise ValueError(f"not a concord key: {key!r}")
    robot, rest = parts[1], parts[2:]
    if len(rest) == 3 and rest[0] == "seg" and rest[2] in SEGMENT_KINDS:
        if not _INDEX_RE.fullmatch(rest[1]):
            raise ValueError(f"bad segment index in key {key!r}")
        return robot, rest[2], int(rest[1])
    kind = _SUFFIX_TO_KIND.get("/".join(rest))
    if kind is None:
        raise ValueError(f"unknown concord key: {key!r}")
    return robot, kind, None


def kind_of_message(kind: str) -> type[Message]:
    """The protobuf class that travels on keys of ``kind`` (ValueError for ``alive``/unknown)."""
    from bus_config.wire.schema import MESSAGE_TYPES

    try:
        return MESSAGE_TYPES[kind]
    except KeyError:
        raise ValueError(f"no message travels on kind {kind!r}") from None


class Keys:
    """Key builders bound to one robot name: ``Keys("arm").sense(3)``."""

    __slots__ = ("robot",)

    def __init__(self, robot: str = DEFAULT_ROBOT) -> None:
        self.robot = validate_robot(robot)

    def __repr__(self) -> str:
        return f"Keys({self.robot!r})"

    def sense(self, i: int) -> str:
        """Sense key of segment ``i``."""
        return sense(self.robot, i)

    def state(self, i: int) -> str:
        """State key of segment ``i``."""
        return state(self.robot, i)

    def cmd(self, i: int) -> str:
        """Cmd key of segment ``i``."""
        return cmd(self.robot, i)

    def alive(self, i: int) -> str:
        """Liveliness key of segment ``i``."""
        return alive(self.robot, i)

    def term(self) -> str:
        """Leader term key."""
        return term(self.robot)

    def tip(self) -> str:
        """Tip key."""
        return tip(self.robot)

    def target(self) -> str:
        """Target key."""
        return target(self.robot)

    def event(self) -> str:
        """Event key."""
        return event(self.robot)

    def control(self) -> str:
        """Control key."""
        return control(self.robot)

    def claim(self) -> str:
        """Claim queryable key."""
        return claim(self.robot)

    def all(self) -> str:
        """``concord/<robot>/**``."""
        return all(self.robot)

    def sense_all(self) -> str:
        """``seg/*/sense``."""
        return sense_all(self.robot)

    def state_all(self) -> str:
        """``seg/*/state``."""
        return state_all(self.robot)

    def cmd_all(self) -> str:
        """``seg/*/cmd``."""
        return cmd_all(self.robot)

    def alive_all(self) -> str:
        """``seg/*/alive``."""
        return alive_all(self.robot)
