"""Key expressions (bus_config/wire/keys.py): the layout its docstring documents, names, indices, parse."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus_config.wire import keys
from bus_config.wire.keys import Keys
from bus_config.wire.schema import MESSAGE_TYPES


def test_every_key_has_the_documented_layout() -> None:
    k = Keys("arm")
    assert (k.sense(3), k.state(1), k.cmd(12), k.alive(2)) == (
        "concord/arm/seg/3/sense", "concord/arm/seg/1/state", "concord/arm/seg/12/cmd", "concord/arm/seg/2/alive")
    assert (k.term(), k.leader_alive(), k.recorder_alive()) == (
        "concord/arm/leader/term", "concord/arm/leader/alive", "concord/arm/recorder/alive")
    assert (k.tip(), k.target(), k.event(), k.control(), k.claim(), k.all()) == (
        "concord/arm/tip", "concord/arm/target", "concord/arm/event", "concord/arm/control", "concord/arm/claim",
        "concord/arm/**")
    assert [k.seg_all(kind) for kind in keys.SEGMENT_KINDS] == [
        f"concord/arm/seg/*/{kind}" for kind in ("sense", "state", "cmd", "alive")]
    other = Keys("left-arm_2")
    assert (other.sense(4), other.term(), other.seg_all("state")) == (
        "concord/left-arm_2/seg/4/sense", "concord/left-arm_2/leader/term", "concord/left-arm_2/seg/*/state")
    assert Keys().robot == keys.DEFAULT_ROBOT == "arm"


def test_of_builds_the_same_keys_as_the_named_builders() -> None:
    k = Keys("r2")
    assert [k.of(kind, 7) for kind in keys.SEGMENT_KINDS] == [k.sense(7), k.state(7), k.cmd(7), k.alive(7)]
    assert [k.of(kind) for kind in keys.ROBOT_KINDS] == [k.term(), k.tip(), k.target(), k.event(), k.control()]
    with pytest.raises(ValueError, match="needs a segment index"):
        k.of("sense")
    with pytest.raises(ValueError, match="takes no segment index"):
        k.of("tip", 1)
    with pytest.raises(ValueError, match="unknown kind"):
        k.of("claim")
    with pytest.raises(ValueError, match="not a segment kind"):
        k.seg_all("tip")


def test_every_message_kind_has_a_schema_and_liveliness_has_none() -> None:
    assert set(keys.KINDS) - {"alive"} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("robot", ["", "a/b", "a b", "*", "**", "é", "a" * 65, "x$", None, 3])
def test_bad_robot_names(robot: object) -> None:
    with pytest.raises(ValueError):
        Keys(robot)  # type: ignore[arg-type]


@pytest.mark.parametrize("robot", ["a", "A-Z_0", "a" * 64])
def test_good_robot_names(robot: str) -> None:
    assert Keys(robot).tip() == f"concord/{robot}/tip"


@pytest.mark.parametrize("index", [0, -1, True, False, 1.0, "1", None, keys.MAX_INDEX + 1])
def test_bad_indices(index: object) -> None:
    with pytest.raises(ValueError):
        Keys().sense(index)  # type: ignore[arg-type]


@given(robot=st.text(alphabet="abcXYZ019_-", min_size=1, max_size=64), index=st.integers(1, keys.MAX_INDEX))
@settings(max_examples=100, deadline=None, database=None)
def test_key_round_trip(robot: str, index: int) -> None:
    """Every key Keys builds parses back (up to the wire's largest index, uint32); nothing beyond is built."""
    k = Keys(robot)
    for kind in keys.SEGMENT_KINDS:
        assert keys.parse(k.of(kind, index)) == (robot, kind, index)
    for kind in keys.ROBOT_KINDS:
        assert keys.parse(k.of(kind)) == (robot, kind, None)


@pytest.mark.parametrize(
    "key",
    [
        "other/arm/tip", "concord/arm", "concord/arm/", "concord/arm/seg/0/sense", "concord/arm/seg/03/sense",
        "concord/arm/seg/x/sense", "concord/arm/seg/*/cmd", "concord/arm/seg/1/bogus", "concord/arm/**",
        "concord/arm/leader", "concord/arm/tip/extra", "concord/a b/tip", "concord/arm/claim",
        "concord/arm/leader/alive", "concord/arm/seg/12345678901/sense", f"concord/arm/seg/{2**32}/cmd", "", None,
        "concord/arm/seg/1/sense/extra", "concord/arm/seg/2/cmd/**",  # a segment key with more after its kind
    ],
)
def test_parse_rejects_foreign_keys(key: object) -> None:
    with pytest.raises(ValueError):
        keys.parse(key)  # type: ignore[arg-type]
