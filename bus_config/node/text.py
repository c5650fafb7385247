"""Lists and numbers written short for a log line, a progress line or a report (pure)."""

from __future__ import annotations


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
