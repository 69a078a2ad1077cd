"""sawam.overrides.parse_overrides: --set KEY=VALUE pairs as JSON values (else strings), one parser for every
command."""
import pytest

from sawam.config import preset
from sawam.overrides import parse_overrides


def test_values_are_json_when_they_parse_else_strings():
    got = parse_overrides(["train.max_steps=2000", "policy.cameras=[\"wrist\", \"side\"]", "name=lift",
                           "policy.with_depth=false", "dit_weights=null", "text.path=/a=b", "train.lr=5e-4"])
    assert got == {"train.max_steps": 2000, "policy.cameras": ["wrist", "side"], "name": "lift",
                   "policy.with_depth": False, "dit_weights": None, "text.path": "/a=b", "train.lr": 0.0005}
    cfg = preset("tiny").replace(**got)
    assert cfg.policy.cameras == ("wrist", "side") and cfg.train.max_steps == 2000 and cfg.name == "lift"


def test_a_pair_without_equals_sign_is_named():
    with pytest.raises(SystemExit, match="--set expects key=value, got 'train.max_steps'"):
        parse_overrides(["name=x", "train.max_steps"])
    assert parse_overrides([]) == {}
