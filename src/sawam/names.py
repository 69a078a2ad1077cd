"""Close-match hints for names a user types (presets, tasks, cameras, config keys).

    close_match_hint("Tiny", ["tiny", "libero"])  ->  " (did you mean 'tiny'?)"
    close_match_hint("zzz", ["tiny"])             ->  ""

Case slips match first (``lift`` -> ``Lift``), then :func:`difflib.get_close_matches`. Imports nothing of sawam.
"""
from __future__ import annotations

import difflib
from collections.abc import Iterable


def close_match(name: str, choices: Iterable[str]) -> str | None:
    """The choice ``name`` most likely meant: the one equal up to case, else the closest by difflib, else None."""
    choices = [str(c) for c in choices]
    folded = [c for c in choices if c.casefold() == str(name).casefold()]
    if folded:
        return folded[0]
    close = difflib.get_close_matches(str(name), choices, n=1, cutoff=0.6)
    return close[0] if close else None


def close_match_hint(name: str, choices: Iterable[str]) -> str:
    """``" (did you mean 'X'?)"`` for the :func:`close_match` of ``name``, "" when there is none."""
    match = close_match(name, choices)
    return f" (did you mean {match!r}?)" if match is not None and match != name else ""


__all__ = ["close_match", "close_match_hint"]
