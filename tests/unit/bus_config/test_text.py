"""Short text for log lines and event details (bus_config/node/text.py)."""

from __future__ import annotations

import pytest

from bus_config.node.text import flag_hints, json_object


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


KNOWN = ["-h", "--help", "--segments", "--seed", "--ticks", "--json"]


@pytest.mark.parametrize(("message", "expected"), [
    ("unrecognized arguments: --segmnets 5", "unrecognized arguments: --segmnets 5 (did you mean --segments?)"),
    ("unrecognized arguments: --tiks=9", "unrecognized arguments: --tiks=9 (did you mean --ticks?)"),
    ("unrecognized arguments: --segmnts --jsno", "unrecognized arguments: --segmnts --jsno "
                                                 "(did you mean --segments or --json?)"),
    ("unrecognized arguments: --segmnets --segmets", "unrecognized arguments: --segmnets --segmets "
                                                      "(did you mean --segments?)"),  # one hint, once
    ("unrecognized arguments: --xyz 5", "unrecognized arguments: --xyz 5"),  # nothing near: no hint
    ("unrecognized arguments: segments", "unrecognized arguments: segments"),  # a stray word, not a flag
    ("unrecognized arguments: --segments", "unrecognized arguments: --segments"),  # a flag it has, out of place
    ("unrecognized arguments: --seg", "unrecognized arguments: --seg"),  # argparse's abbreviation of one
    ("argument --segments: expected one argument", "argument --segments: expected one argument"),
])
def test_a_misspelt_flag_is_told_the_flag_it_is_near(message: str, expected: str) -> None:
    assert flag_hints(message, KNOWN) == expected
    assert flag_hints(message, KNOWN, ["--segmnets", "--tiks"]) == expected  # the words quoted are the ones


def test_a_required_flag_that_was_misspelt_is_named() -> None:
    """argparse names the flag missing, not the word typed for it: the command line's words are the hint's."""
    message = "the following arguments are required: --segments"
    assert flag_hints(message, KNOWN, ["run", "--segmnets=3"]) == f"{message} (did you mean --segments?)"
    assert flag_hints(message, KNOWN, ["run", "--seg", "3"]) == message  # an abbreviation: nothing misspelt
    assert flag_hints(message, KNOWN) == message
