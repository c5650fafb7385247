"""Short text for log lines and event details (bus_config/node/text.py)."""

from __future__ import annotations

import pytest

from bus_config.node.text import flag_hints, json_object, near_flag


@pytest.mark.parametrize(("text", "expected"), [
    ('{"waits_for_term": true}', {"waits_for_term": True}),
    ("", {}),
    ("a free-text detail", {}),
    ("[1, 2]", {}),
    ("3", {}),
    (None, {}),
    ("[" * 100_000, {}),  # nested past the parser's depth: RecursionError, from a 4 KB detail a peer may send
    ('{"a": ' * 50_000 + "1" + "}" * 50_000, {}),
])
def test_an_events_detail_is_its_json_object_or_nothing(text: str | None, expected: dict) -> None:
    """An event's detail is read as a dict whatever a peer put in it: free text, a JSON value that is no object,
    or nesting the JSON parser refuses by recursion give {} (the fault outcomes and the progress read details of
    events off the bus, where anyone may publish one)."""
    assert json_object(text) == expected


KNOWN = ["-h", "--help", "--segments", "--seed", "--ticks", "--json", "--out", "--tls", "--gain", "--record",
         "--check"]


@pytest.mark.parametrize(("message", "expected"), [
    ("unrecognized arguments: --segmnets 5", "unrecognized arguments: --segmnets 5 (did you mean --segments?)"),
    ("unrecognized arguments: --tiks=9", "unrecognized arguments: --tiks=9 (did you mean --ticks?)"),
    ("unrecognized arguments: --segmnts --jsno", "unrecognized arguments: --segmnts --jsno "
                                                 "(did you mean --segments or --json?)"),
    ("unrecognized arguments: --segmnets --segmets", "unrecognized arguments: --segmnets --segmets "
                                                      "(did you mean --segments?)"),  # one hint, once
    ("unrecognized arguments: --xyz 5", "unrecognized arguments: --xyz 5"),  # nothing near: no hint
    # the two dashes are no likeness: a flag of another command is near none of these
    ("unrecognized arguments: --fault kill:seg1@1s", "unrecognized arguments: --fault kill:seg1@1s"),
    ("unrecognized arguments: --link unix", "unrecognized arguments: --link unix"),
    ("unrecognized arguments: --rerun serve", "unrecognized arguments: --rerun serve"),
    ("unrecognized arguments: segments", "unrecognized arguments: segments"),  # a stray word, not a flag
    ("unrecognized arguments: --", "unrecognized arguments: --"),
    ("unrecognized arguments: --segments", "unrecognized arguments: --segments"),  # a flag it has, out of place
    ("unrecognized arguments: --seg", "unrecognized arguments: --seg"),  # argparse's abbreviation of one
    ("argument --segments: expected one argument", "argument --segments: expected one argument"),
])
def test_a_misspelt_flag_is_told_the_flag_it_is_near(message: str, expected: str) -> None:
    assert flag_hints(message, KNOWN) == expected
    assert flag_hints(message, KNOWN, ["--segmnets", "--tiks"]) == expected  # the words quoted are the ones


@pytest.mark.parametrize(("word", "near"), [
    ("--output", "--out"), ("--jsons", "--json"),  # a known name it begins with
    ("--stale", None), ("--repair", None), ("--save", None), ("--seed", None),  # 0.6-0.67 of --shape, --realise,
    ("--gian", "--gain"), ("--chek", "--check"), ("--ot", "--out"), ("--realse", "--realise"),  # --secure: not near
    ("--otu", "--out"), ("--josn", "--json"), ("--sjon", "--json"),  # two letters swapped: a short name's ratio is low
    ("--tuo", None), ("--otuo", None),  # not one adjacent swap
])
def test_a_flag_is_near_one_it_begins_with_or_close_by_name(word: str, near: str | None) -> None:
    assert near_flag(word, ["-h", "--shape", "--realise", "--secure", "--out", "--json", "--gain", "--check"]) == near


def test_a_flag_of_another_command_is_named_as_its() -> None:
    elsewhere = {"--fault": "concord up", "--save": "concord replay", "--segments": "concord up or concord sim"}
    message = "unrecognized arguments: --fault kill:seg3@3s --segmnets 4 --save x.rrd"
    assert flag_hints(message, KNOWN, elsewhere=elsewhere) == (
        f"{message} (did you mean --segments?; --fault is a flag of concord up; --save is a flag of concord replay)")
    assert flag_hints("unrecognized arguments: --fault", ["--fault"], elsewhere=elsewhere) == \
        "unrecognized arguments: --fault"  # its own: out of place, not another command's


def test_a_misspelt_flag_of_another_command_is_named_as_near_it() -> None:
    """A word near none of the command's own flags but near another's: named as near it, once; a word near one of
    its own gets its own (the command's own ``--seed`` wins for ``--sed``)."""
    elsewhere = {"--fault": "concord up", "--save": "concord replay"}
    message = "unrecognized arguments: --fualt x --fualt y --svae z"
    assert flag_hints(message, KNOWN, elsewhere=elsewhere) == (
        f"{message} (--fualt is near --fault, a flag of concord up; --svae is near --save, a flag of concord replay)")
    assert flag_hints("unrecognized arguments: --sed 1", ["--seed"], elsewhere={"--speed": "x"}) == \
        "unrecognized arguments: --sed 1 (did you mean --seed?)"
    assert flag_hints("unrecognized arguments: --zzz", KNOWN, elsewhere=elsewhere) == "unrecognized arguments: --zzz"


def test_a_flag_typed_with_one_dash_is_offered_with_two() -> None:
    assert flag_hints("unrecognized arguments: -ticks 5 -zz", KNOWN) == \
        "unrecognized arguments: -ticks 5 -zz (did you mean --ticks?)"


def test_a_required_argument_said_before_a_misspelt_word_names_that_word() -> None:
    """argparse names what is missing before the words it did not know: the hint names the word typed, whatever
    is missing (a flag, or a positional argument)."""
    missing = "the following arguments are required: --out"
    assert (flag_hints(missing, KNOWN, ["run", "--ot=figs"])
            == f"{missing} (--ot is not one of its flags: did you mean --out?)")
    positional = "the following arguments are required: mcap"
    assert (flag_hints(positional, KNOWN, ["--chek"])
            == f"{positional} (--chek is not one of its flags: did you mean --check?)")
    assert flag_hints(missing, KNOWN, ["run", "--seg", "3"]) == missing  # an abbreviation: nothing misspelt
    assert flag_hints(missing, KNOWN, ["run", "--fault", "kill:seg1@1s"]) == missing  # near none
    assert flag_hints(missing, KNOWN) == missing
