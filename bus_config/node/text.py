"""Lists and numbers written short for a log line, a progress line or a report, and strict JSON (pure)."""

from __future__ import annotations

import difflib
import json
import math
from typing import Any


def finite_or_null(obj: Any) -> Any:
    """``obj`` with every NaN or infinity (in dicts, lists, tuples, arrays) as None: strict JSON has no such numbers."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    if hasattr(obj, "tolist"):  # a numpy array or scalar
        return finite_or_null(obj.tolist())
    return obj


def strict_json(obj: Any, **kw: Any) -> str:
    """``json.dumps`` of ``obj`` as strict JSON (``allow_nan=False``), a non-finite number written as null."""
    return json.dumps(finite_or_null(obj), allow_nan=False, **kw)


def json_object(text: Any) -> dict[str, Any]:
    """The dict a JSON object's text holds (an event's detail); {} for free text, a JSON value that is no object,
    or nesting past the parser's depth."""
    try:
        value = json.loads(text)
    except (ValueError, TypeError, RecursionError):
        return {}
    return value if isinstance(value, dict) else {}


def brief(text: str, most: int = 40) -> str:
    """``text`` for an error message in at most ``most`` characters (a 400-digit number stays one short line)."""
    return text if len(text) <= most else f"{text[:most - 3]}..."


def unknown_key(key: str, known: tuple[str, ...]) -> str:
    """``unknown key 'segmets' (did you mean 'segments'? known: ...)``: one line, the key cut short."""
    near = difflib.get_close_matches(key, known, n=3)
    hint = f"did you mean {' or '.join(repr(k) for k in near)}? " if near else ""
    return f"unknown key {brief(repr(key))} ({hint}known: {', '.join(known)})"


def near_flag(word: str, known: list[str]) -> str | None:
    """The one of the ``known`` long flags a typed ``word`` (``--segmnets``, ``--tiks=5``) is a misspelling of, by
    its name after the ``--``; None for a word that is no flag, one it abbreviates or names, or none near."""
    flag = word.split("=", 1)[0]
    longs = [k for k in known if k.startswith("--")]
    if not flag.startswith("--") or len(flag) <= 2 or any(k.startswith(flag) for k in longs):
        return None
    match = difflib.get_close_matches(flag[2:], [k[2:] for k in longs], n=1)
    return f"--{match[0]}" if match else None


def flag_hints(message: str, known: list[str], typed: list[str] | tuple[str, ...] = ()) -> str:
    """argparse's ``unrecognized arguments: --segmnets 5`` with ``(did you mean --segments?)`` for each word of it
    that is a misspelt flag (:func:`near_flag`); ``the following arguments are required: ...``, which argparse says
    before the words it did not know, with each misspelt word of the command line ``typed``
    (``(--ot is not one of its flags: did you mean --out?)``); ``message`` as it is otherwise."""
    unknown, required = "unrecognized arguments: ", "the following arguments are required: "
    if message.startswith(unknown):
        near: list[str] = []
        for word in message[len(unknown):].split():
            match = near_flag(word, known)
            if match is not None and match not in near:
                near.append(match)
        return f"{message} (did you mean {' or '.join(near)}?)" if near else message
    if message.startswith(required):
        misspelt = [(word.split("=", 1)[0], match) for word in typed if (match := near_flag(word, known))]
        said = "; ".join(f"{word} is not one of its flags: did you mean {match}?" for word, match in misspelt)
        return f"{message} ({said})" if said else message
    return message


def one_line(text: object) -> str:
    """``text`` (an exception's message, say) on one line: every run of whitespace, newlines too, one space."""
    return " ".join(str(text).split())


def brief_list(items: list[int], most: int = 12) -> str:
    """``[1, 2, 3]``, or the first ``most`` and a count of the rest."""
    if len(items) <= most:
        return str(items)
    return f"[{', '.join(map(str, items[:most]))}, ... {len(items) - most} more]"


def apart(value: float, bound: float, digits: int = 4) -> tuple[str, str]:
    """``value`` and ``bound`` to ``digits`` significant digits, or to as many more as they need to read apart
    (a length of 1.5005 beyond a limit of 1.5 is not ``1.5 (limit 1.5)``); 17 tell any two doubles apart."""
    for d in range(digits, 17):
        a, b = f"{value:.{d}g}", f"{bound:.{d}g}"
        if a != b or value == bound:
            return a, b
    return f"{value:.17g}", f"{bound:.17g}"
