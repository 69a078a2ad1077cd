"""sawam's fused DiT forward against diffusers' own CosmosTransformer3DModel forward (the reference):
same outputs and parameter gradients to float rounding, relative to their scale."""
import pytest
import torch

from sawam.config import DiTConfig
from sawam.models.backbone import build_dit, dit_forward
from sawam.models.fast_dit import BLOCK_METHOD, ROOT_METHOD, compile_blocks, install_module_calls, supports_fused

# the tiny preset's block layout (learnable position embedding, a text projection) and the plain one
WITH_EXTRAS = DiTConfig(num_layers=2, num_heads=2, head_dim=16, text_embed_dim=32, text_in_dim=24, adaln_lora_dim=8,
                        learnable_pos_embed=True)
PLAIN = DiTConfig(num_layers=2, num_heads=2, head_dim=16, text_embed_dim=32, adaln_lora_dim=8)


def _model(cfg, seed=0):
    """Every parameter random (the zero-initialised ones too, so every path carries signal)."""
    torch.manual_seed(seed)
    model = build_dit(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.3)
    return model


def _inputs(cfg, B=2, T=5, h=4, w=6, seed=1):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, 16, T, h, w, generator=g)
    t = torch.rand(B, T, generator=g)
    cond = torch.zeros(B, 1, T, h, w)
    cond[:, :, :2] = 1.0
    return x, t, cond, torch.randn(B, 7, cfg.text_in_dim or cfg.text_embed_dim, generator=g)


def _output_and_grads(model, inputs, reference):
    model.zero_grad(set_to_none=True)
    out = dit_forward(model, *inputs, reference=reference)
    weights = torch.linspace(-1.0, 1.0, out.numel()).view_as(out)  # a loss that weighs every output differently
    (out * weights).sum().backward()
    return out.detach(), {n: p.grad.clone() for n, p in model.named_parameters()}


def _rel(a, b):
    return ((a - b).abs().max() / b.abs().max()).item()


@pytest.mark.parametrize("cfg", [WITH_EXTRAS, PLAIN], ids=["pos-embed+text-proj", "plain"])
@pytest.mark.parametrize("ckpt", [False, True], ids=["no-ckpt", "grad-ckpt"])
def test_fused_forward_equals_the_diffusers_forward(cfg, ckpt):
    model = _model(cfg)
    assert supports_fused(model)
    if ckpt:
        model.enable_gradient_checkpointing()
    inputs = _inputs(cfg)
    ref, ref_grads = _output_and_grads(model, inputs, reference=True)
    out, grads = _output_and_grads(model, inputs, reference=False)
    assert ref.shape == out.shape == (2, 16, 5, 4, 6)
    assert _rel(out, ref) < 1e-5
    assert set(grads) == set(ref_grads)
    for name, g in ref_grads.items():
        assert g.abs().max() > 0, name  # every parameter is reached
        assert _rel(grads[name], g) < 1e-4, name


def test_fused_forward_under_bf16_autocast_stays_within_bf16_rounding():
    model = _model(WITH_EXTRAS).eval()
    inputs = _inputs(WITH_EXTRAS)
    with torch.no_grad():
        full = dit_forward(model, *inputs)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = dit_forward(model, *inputs)
            ref_low = dit_forward(model, *inputs, reference=True)
    assert _rel(low.float(), full) < 0.05 and _rel(ref_low.float(), full) < 0.05


def test_unsupported_layouts_run_the_diffusers_forward():
    """A padding-mask model is refused by dit_forward; a block replaced by a subclass (other than FSDP's
    ``FSDP<Class>``, which install_module_calls serves) makes the whole forward fall back to diffusers'."""
    model = _model(PLAIN).eval()
    inputs = _inputs(PLAIN)
    block = model.transformer_blocks[1]
    block.__class__ = type("WrappedBlock", (type(block),), {})
    assert not supports_fused(model)
    with torch.no_grad():
        assert torch.equal(dit_forward(model, *inputs), dit_forward(model, *inputs, reference=True))


def test_rope_tables_made_under_inference_mode_are_not_reused_for_training():
    """Inference first (predict_chunk runs under inference_mode), then a training step on the same grid: the
    cached RoPE tables of inference mode cannot be saved for a backward, so training gets its own."""
    model = _model(PLAIN)
    inputs = _inputs(PLAIN, T=3, h=2, w=2)  # a grid no other test uses
    with torch.inference_mode():
        dit_forward(model, *inputs)
    dit_forward(model, *inputs).sum().backward()
    assert model.proj_out.weight.grad.abs().max() > 0


def test_cross_attention_rms_norm_takes_the_fused_kernel_under_bf16_weights(monkeypatch):
    """bf16 weights (FSDP's param dtype, a bf16 checkpoint): every ``F.rms_norm`` with a weight gets an input of
    the weight's dtype (the fused kernel; a float32 input with a bf16 weight misses it), and the output stays
    within bf16 rounding of diffusers' forward on the same bf16 model."""
    model = _model(WITH_EXTRAS).eval().to(torch.bfloat16)
    inputs = [x.to(torch.bfloat16) for x in _inputs(WITH_EXTRAS)]
    seen, real = [], torch.nn.functional.rms_norm

    def spy(x, shape, weight=None, eps=None):
        if weight is not None:
            seen.append((x.dtype, weight.dtype))
        return real(x, shape, weight, eps)

    monkeypatch.setattr(torch.nn.functional, "rms_norm", spy)
    with torch.no_grad():
        out = dit_forward(model, *inputs)
    monkeypatch.undo()
    with torch.no_grad():
        ref = dit_forward(model, *inputs, reference=True)
        full = dit_forward(_model(WITH_EXTRAS).eval(), *[x.float() for x in inputs])
    assert len(seen) == 2 * WITH_EXTRAS.num_layers  # the cross-attention's q and k norms of every block
    assert all(x == w == torch.bfloat16 for x, w in seen), seen
    assert out.dtype == ref.dtype == torch.bfloat16
    assert _rel(out.float(), ref.float()) < 0.05 and _rel(out.float(), full) < 0.05


@pytest.mark.parametrize("ckpt", [False, True], ids=["no-ckpt", "grad-ckpt"])
def test_fused_forward_through_module_methods_equals_the_diffusers_forward(ckpt):
    """install_module_calls (what FSDP needs: each block's part a method of that block, its modulations computed
    there): the same outputs and gradients as the reference, and every block method runs once per forward (and
    once more in the backward under checkpointing, the recompute)."""
    model = _model(WITH_EXTRAS)
    if ckpt:
        model.enable_gradient_checkpointing()
    inputs = _inputs(WITH_EXTRAS)
    ref, ref_grads = _output_and_grads(model, inputs, reference=True)
    install_module_calls(model)
    calls = []
    for i, block in enumerate(model.transformer_blocks):
        method = getattr(block, BLOCK_METHOD)
        setattr(block, BLOCK_METHOD, lambda *a, _m=method, _i=i: calls.append(_i) or _m(*a))
    out, grads = _output_and_grads(model, inputs, reference=False)
    assert sorted(calls) == ([0, 0, 1, 1] if ckpt else [0, 1])
    assert hasattr(model, ROOT_METHOD) and _rel(out, ref) < 1e-5
    for name, g in ref_grads.items():
        assert _rel(grads[name], g) < 1e-4, name


def test_compile_blocks_needs_module_calls_and_keeps_the_forward():
    model = _model(PLAIN).eval()
    with pytest.raises(ValueError, match="install_module_calls"):
        compile_blocks(model)
    inputs = _inputs(PLAIN)
    with torch.no_grad():
        ref = dit_forward(model, *inputs, reference=True)
        compile_blocks(install_module_calls(model), backend="eager")  # the compile path, without inductor's minutes
        assert _rel(dit_forward(model, *inputs), ref) < 1e-5
