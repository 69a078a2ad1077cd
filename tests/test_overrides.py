"""sawam.overrides.parse_overrides: --set KEY=VALUE pairs as JSON values (else strings), one parser for every
command."""
import argparse

import pytest

from sawam.config import preset
from sawam.overrides import apply_overrides, override_pair, parse_overrides


def test_values_are_json_when_they_parse_else_strings():
    got = parse_overrides(["train.max_steps=2000", "policy.cameras=[\"wrist\", \"side\"]", "name=lift",
                           "policy.with_depth=false", "dit_weights=null", "text.path=/a=b", "train.lr=5e-4"])
    assert got == {"train.max_steps": 2000, "policy.cameras": ["wrist", "side"], "name": "lift",
                   "policy.with_depth": False, "dit_weights": None, "text.path": "/a=b", "train.lr": 0.0005}
    cfg = preset("tiny").replace(**got)
    assert cfg.policy.cameras == ("wrist", "side") and cfg.train.max_steps == 2000 and cfg.name == "lift"


def test_a_pair_without_equals_sign_is_named():
    with pytest.raises(ValueError, match="--set expects KEY=VALUE .*, got 'train.max_steps'"):
        parse_overrides(["name=x", "train.max_steps"])
    assert parse_overrides([]) == {}


def test_string_fields_keep_the_text_as_typed():
    assert parse_overrides(["name=123", "text.path=null", "dit_weights=\"x\"", "train.max_steps=7"]) == \
        {"name": "123", "text.path": None, "dit_weights": "x", "train.max_steps": 7}


def test_apply_overrides_words_type_errors_as_the_pair():
    cfg = apply_overrides(preset("tiny"), ["train.max_steps=30", "train.lr=1"])
    assert cfg.train.max_steps == 30 and cfg.train.lr == 1.0
    with pytest.raises(ValueError, match=r"^--set train.max_steps=abc: expected an integer$"):
        apply_overrides(preset("tiny"), ["train.lr=1", "train.max_steps=abc"])
    with pytest.raises(ValueError, match=r"^--set train.augment=1: expected true or false$"):
        apply_overrides(preset("tiny"), ["train.augment=1"])
    assert apply_overrides(preset("tiny"), []) == preset("tiny")


def test_override_pair_is_an_argparse_type():
    assert override_pair("train.max_steps=3") == "train.max_steps=3"
    with pytest.raises(argparse.ArgumentTypeError, match="unknown config field 'train.max_step' "
                                                         r"\(did you mean 'train.max_steps'\?\)"):
        override_pair("train.max_step=3")
    with pytest.raises(argparse.ArgumentTypeError, match="^expects KEY=VALUE"):
        override_pair("=3")
