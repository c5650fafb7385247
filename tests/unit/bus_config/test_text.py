"""Short text for log lines and event details (bus_config/node/text.py)."""

from __future__ import annotations

import pytest

from bus_config.node.text import json_object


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
