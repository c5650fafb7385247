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
    """The one of the ``known`` long flags a typed ``word`` (``--segmnets``, ``--tiks=5``, ``--output``) is a
    misspelling of, by its name after the ``--``: one it begins with, else the closest near enough; None for a word
    that is no flag, one it abbreviates or names, or none near."""
    flag = word.split("=", 1)[0]
    longs = [k for k in known if k.startswith("--")]
    if not flag.startswith("--") or len(flag) <= 2 or any(k.startswith(flag) for k in longs):
        return None
    name, names = flag[2:], [k[2:] for k in longs]
    begun = [n for n in names if len(n) >= 3 and name.startswith(n)]  # --output for --out, --faults for --fault
    if begun:
        return f"--{max(begun, key=len)}"
    swapped = [n for n in names if _one_swap_apart(name, n)]  # --otu for --out: a short name's ratio is low
    if swapped:
        return f"--{swapped[0]}"
    match = difflib.get_close_matches(name, names, n=1, cutoff=NEAR_FLAG)
    return f"--{match[0]}" if match else None


def _one_swap_apart(a: str, b: str) -> bool:
    """Whether ``a`` is ``b`` with two adjacent letters swapped."""
    if len(a) != len(b) or a == b:
        return False
    diff = [k for k in range(len(a)) if a[k] != b[k]]
    return len(diff) == 2 and diff[1] == diff[0] + 1 and a[diff[0]] == b[diff[1]] and a[diff[1]] == b[diff[0]]


NEAR_FLAG = 0.7  # difflib's ratio from which a name is near (0.6, its default, takes --stale for --shape)


def flag_hints(message: str, known: list[str], typed: list[str] | tuple[str, ...] = (),
               elsewhere: dict[str, str] | None = None) -> str:
    """argparse's ``unrecognized arguments: --segmnets 5`` with ``(did you mean --segments?)`` for each word of it
    that is a misspelt flag (:func:`near_flag`), ``--fault is a flag of concord up`` for one that is another
    command's (``elsewhere``: flag -> the commands that take it) and ``--gian is near --gain, a flag of ...`` for a
    misspelling of one; ``the following arguments are required: ...``,
    which argparse says before the words it did not know, with each misspelt word of the command line ``typed``
    (``(--ot is not one of its flags: did you mean --out?)``); ``message`` as it is otherwise."""
    unknown, required = "unrecognized arguments: ", "the following arguments are required: "
    elsewhere = elsewhere or {}
    if message.startswith(unknown):
        near: list[str] = []
        others: list[str] = []
        for word in message[len(unknown):].split():
            flag = word.split("=", 1)[0]
            if flag[:1] == "-" and flag[1:2] not in ("-", "") and len(flag) > 2 and f"-{flag}" in known:
                if f"-{flag}" not in near:  # one dash for two: -duration
                    near.append(f"-{flag}")
            elif flag in elsewhere and flag not in known:
                if (theirs := f"{flag} is a flag of {elsewhere[flag]}") not in others:
                    others.append(theirs)
            elif (match := near_flag(word, known)) is not None:
                if match not in near:
                    near.append(match)
            elif (match := near_flag(word, [f for f in elsewhere if f not in known])) is not None:
                if (theirs := f"{flag} is near {match}, a flag of {elsewhere[match]}") not in others:
                    others.append(theirs)
        said = ([f"did you mean {' or '.join(near)}?"] if near else []) + others
        return f"{message} ({'; '.join(said)})" if said else message
    if message.startswith(required):
        misspelt = [(word.split("=", 1)[0], match) for word in typed if (match := near_flag(word, known))]
        told = "; ".join(f"{word} is not one of its flags: did you mean {match}?" for word, match in misspelt)
        return f"{message} ({told})" if told else message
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
