"""``--set KEY=VALUE`` config overrides, shared by every command that takes them.

    parse_overrides(["train.max_steps=2000", "policy.cameras=[\"wrist\"]", "name=lift"])
    -> {"train.max_steps": 2000, "policy.cameras": ["wrist"], "name": "lift"}
    apply_overrides(cfg, ["train.max_steps=abc"])
    -> ValueError: --set train.max_steps=abc: expected an integer

A value is read as JSON when it parses (numbers, true/false/null, lists, objects), else kept as the
string; a string field (``name``, ``text.path``, ``policy.depth_mode``, ...) keeps the text as typed unless it
is ``null`` or a JSON string. :meth:`sawam.config.SAWAMConfig.replace` then applies, type-checks and validates
the dotted keys; :func:`naming_overrides` words its type errors as the ``--set`` the user typed. On the command
line, :func:`override_pair` (an argparse ``type=``) refuses a pair without ``=`` or with an unknown key as a
usage error (exit 2, naming it). Imports nothing heavy (the CLI's registration imports it).
"""
from __future__ import annotations

import argparse
import json
import typing
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Literal

from .config import FieldTypeError, SAWAMConfig, field_type


def _split(pair: str) -> tuple[str, str]:
    key, sep, raw = pair.partition("=")
    if not sep or not key:
        raise ValueError(f"--set expects KEY=VALUE (e.g. --set train.max_steps=2000), got {pair!r}")
    return key, raw


def _is_text(tp) -> bool:
    """A field whose values are strings (``str``, ``str | None``, a Literal of strings)."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) is Literal:
        return all(isinstance(a, str) for a in args)
    return tp is str or (bool(args) and all(_is_text(a) for a in args))


def _value(key: str, raw: str) -> Any:
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        return raw
    try:
        text = _is_text(field_type(key))
    except KeyError:
        text = False  # an unknown key: replace() names it
    return raw if text and value is not None and not isinstance(value, str) else value


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """``["a.b=1", ...]`` -> ``{"a.b": 1, ...}`` (JSON values, else strings); a pair without ``=``: ValueError
    naming it."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, raw = _split(pair)
        out[key] = _value(key, raw)
    return out


@contextmanager
def naming_overrides(pairs: Sequence[str]) -> Iterator[None]:
    """Inside: a :class:`~sawam.config.FieldTypeError` of an overridden key becomes a ValueError worded as the
    ``--set`` pair (``--set train.max_steps=abc: expected an integer``)."""
    try:
        yield
    except FieldTypeError as e:
        typed = {k: raw for k, raw in map(_split, pairs)}
        if e.key not in typed:
            raise
        raise ValueError(f"--set {e.key}={typed[e.key]}: expected {e.expected}") from None


def apply_overrides(cfg: SAWAMConfig, pairs: Sequence[str]) -> SAWAMConfig:
    """``cfg`` with the ``--set`` ``pairs`` applied and validated (errors worded as the pairs)."""
    if not pairs:
        return cfg
    with naming_overrides(pairs):
        return cfg.replace(**parse_overrides(pairs))


def override_pair(text: str) -> str:
    """argparse ``type=`` of ``--set``: ``text`` unchanged when it is ``KEY=VALUE`` with a known key; else an
    ArgumentTypeError naming it (argparse: exit 2 with the command's prefix)."""
    try:
        key, _ = _split(text)
        field_type(key)
    except (KeyError, ValueError) as e:
        raise argparse.ArgumentTypeError(e.args[0].removeprefix("--set ")) from None  # argparse names --set
    return text


def add_set_flag(p: argparse.ArgumentParser, what: str = "dotted config override") -> None:
    """The ``--set KEY=VALUE`` flag of a command (repeatable; :func:`override_pair` checks each)."""
    p.add_argument("--set", action="append", default=[], type=override_pair, metavar="KEY=VALUE",
                   help=f"{what}, repeatable; VALUE is JSON (numbers, true/false, null, lists) or a string "
                        "(sawam config PRESET prints the keys)")


__all__ = ["add_set_flag", "apply_overrides", "naming_overrides", "override_pair", "parse_overrides"]
