"""The DiT FLOP model (sawam.perf.dit_forward_flops) against torch's FlopCounterMode on the real forwards.

Both sides count the same matmuls from their shapes (integers), so the tolerance is exact equality: any
missing or extra term (a per-token modulation, a text path, a patch size) shows up as a difference.
"""
import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

from sawam import preset
from sawam.config import DiTConfig
from sawam.models.backbone import build_dit, dit_forward
from sawam.models.fast_dit import supports_fused
from sawam.perf import count_flops, dit_forward_flops, policy_dit_flops

TINY = dict(num_layers=2, num_heads=2, head_dim=32, text_embed_dim=64, adaln_lora_dim=16)
CASES = {
    "text projection": DiTConfig(**TINY, text_in_dim=48),
    "no projection, mlp 3x": DiTConfig(**TINY, mlp_ratio=3.0),
    "learnable position": DiTConfig(**TINY, text_in_dim=40, learnable_pos_embed=True),
}
B, T, HW, LT = 2, 5, (8, 6), 7  # non-square grid, T != L so per-frame and per-token modulation differ


def _inputs(dit: DiTConfig):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(B, dit.out_channels, T, *HW, generator=g)
    cond = torch.zeros(B, 1, T, *HW)
    cond[:, :, :2] = 1.0
    return x, torch.rand(B, T, generator=g), cond, torch.randn(B, LT, dit.text_dim, generator=g)


def _count(model, dit: DiTConfig, *, reference: bool = False, backward: bool = False) -> int:
    x, ts, cond, text = _inputs(dit)
    with sdpa_kernel(SDPBackend.MATH):  # the CPU flash kernel is not in the counter's table
        if backward:
            counted, _ = count_flops(lambda: dit_forward(model, x, ts, cond, text, reference=reference).sum().backward())
            model.zero_grad(set_to_none=True)
        else:
            with torch.no_grad():
                counted, _ = count_flops(dit_forward, model, x, ts, cond, text, reference=reference)
    return counted


@pytest.mark.parametrize("name", list(CASES))
def test_flop_model_counts_the_fused_forward_exactly(name):
    dit = CASES[name]
    model = build_dit(dit)
    assert supports_fused(model)
    f = dit_forward_flops(dit, T, HW, LT, batch=B)
    assert f.tokens == T * (HW[0] // 2) * (HW[1] // 2) and f.total > 0
    assert _count(model, dit) == f.total
    assert _count(model, dit, backward=True) == f.training_step  # forward + backward, no unneeded input grads


def test_per_token_modulation_is_diffusers_forward():
    """diffusers' own forward runs the AdaLN-LoRA MLPs on every token: exactly ``modulation="token"``, and
    the difference from the fused forward is (L - T) rows of every block's three modulations + the final one."""
    dit = CASES["text projection"]
    model = build_dit(dit)
    frame = dit_forward_flops(dit, T, HW, LT, batch=B)
    token = dit_forward_flops(dit, T, HW, LT, batch=B, modulation="token")
    assert _count(model, dit, reference=True) == token.total
    d, r, L = dit.hidden_size, dit.adaln_lora_dim, frame.tokens
    per_row = dit.num_layers * 3 * 2 * (d * r + r * 3 * d) + 2 * (d * r + r * 2 * d)
    assert token.total - frame.total == B * (L - T) * per_row
    assert token.training_step - frame.training_step == 3 * B * (L - T) * per_row
    with pytest.raises(ValueError, match="modulation"):
        dit_forward_flops(dit, T, HW, LT, modulation="pixel")


@pytest.mark.parametrize("name", ["libero", "robocasa"])
def test_flop_model_counts_the_2b_presets_exactly(name):
    """The real Cosmos-Predict2 2B DiT at the preset's layout, built on the meta device (shapes only, no
    memory, no compute), counted by FlopCounterMode through the fused forward."""
    cfg = preset(name)
    model = build_dit(cfg.dit, device="meta")
    assert supports_fused(model)
    t, (h, w) = len(cfg.layout()), cfg.latent_hw
    x = torch.zeros(1, cfg.dit.out_channels, t, h, w, device="meta")
    text = torch.zeros(1, cfg.text.max_tokens, cfg.dit.text_dim, device="meta")
    with torch.no_grad():
        counted, _ = count_flops(dit_forward, model, x, torch.zeros(1, t, device="meta"),
                                 torch.zeros(1, 1, t, h, w, device="meta"), text)
    f = policy_dit_flops(cfg)
    assert counted == f.total
    assert 1e13 < f.total < 2e13  # 10-15 TFLOP per forward: 2B parameters x 2 x 2.5-3.3k tokens, + attention
