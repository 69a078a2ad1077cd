"""sawam.parts: the DiT a policy starts from and the depth codec check (the instruction embedder's cache
handling is tested in tests/models/test_text_from_cache.py)."""
import pytest
import torch

from sawam.depth_fit import fit_codec
from sawam.parts import check_codec, initial_dit
from tests.helpers import micro_config, synthetic_batch


def test_the_random_dit_is_seeded_by_the_config_and_leaves_torch_rng_alone():
    cfg = micro_config()
    state = torch.random.get_rng_state()
    a, b = initial_dit(cfg), initial_dit(cfg)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert a.training and all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    other = initial_dit(micro_config(seed=cfg.seed + 1))
    assert any(not torch.equal(v, other.state_dict()[k]) for k, v in a.state_dict().items())


def test_check_codec_names_what_a_depth_policy_lacks():
    cfg = micro_config()
    depth = {c: d.numpy() for c, d in synthetic_batch(cfg, batch=2)["depth"].items()}
    codec = fit_codec(depth, cfg.policy.depth_mode)
    assert check_codec(cfg.policy, codec) is codec
    assert check_codec(micro_config(**{"policy.with_depth": False}).policy, None) is None
    with pytest.raises(ValueError, match="fit a DepthCodec"):
        check_codec(cfg.policy, None)
    with pytest.raises(ValueError, match=r"no bounds for cameras \['wrist'\]"):
        check_codec(cfg.policy, fit_codec({"agentview": depth["agentview"]}, "log"))
    with pytest.raises(ValueError, match="depth codec mode 'linear' differs from the config's 'log'"):
        check_codec(cfg.policy, fit_codec(depth, "linear"))
