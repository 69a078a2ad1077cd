"""``--set KEY=VALUE`` config overrides, shared by every command that takes them.

    parse_overrides(["train.max_steps=2000", "policy.cameras=[\"wrist\"]", "name=lift"])
    -> {"train.max_steps": 2000, "policy.cameras": ["wrist"], "name": "lift"}

A value is read as JSON when it parses (numbers, true/false/null, lists, objects), else kept as the
string; :meth:`sawam.config.SAWAMConfig.replace` then applies and validates the dotted keys. Imports
nothing heavy (the CLI's registration imports it).
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """``["a.b=1", ...]`` -> ``{"a.b": 1, ...}`` (JSON values, else strings); a pair without ``=`` exits
    with a message naming it."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep:
            raise SystemExit(f"--set expects key=value, got {pair!r}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


__all__ = ["parse_overrides"]
