"""The memory model of a training step (sawam.train.memory, ``sawam plan``): parameter counts against built models,
activation bytes against what autograd actually saves on a real forward + loss, and the plan of the paper presets.

Saved bytes are counted with ``torch.autograd.graph.saved_tensors_hooks``: the sum of the unique storages still held
for the backward at the end of ``policy.compute_loss``, less the parameters' own storages (saved by reference).
Activation checkpointing keeps a block's arguments itself (the per-frame modulations are a tuple, which the hooks do
not see), so a spy on ``sawam.models.fast_dit.checkpoint`` (the real one still runs) adds the tensors it is given.
Both DiT forwards are counted: sawam's fused one and diffusers' own (``Denoiser.reference_dit``, whose checkpointed
blocks go through ``dit._gradient_checkpointing_func``, spied on alike). The CPU computes in float32; the bf16 terms
of the model are not checked here (that needs a GPU)."""
import weakref
from pathlib import Path

import pytest
import torch
from diffusers import AutoencoderKLCosmos
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

import sawam.models.fast_dit as fast_dit
from sawam.cli import main
from sawam.config import CosmosVAEConfig, DiTConfig, TokenizerConfig, VAEConfig, preset
from sawam.models.backbone import build_dit
from sawam.models.tokenizers.registry import tokenizer_class
from sawam.policy import SAWAMPolicy
from sawam.train.memory import (
    DiTShape,
    GiB,
    activations,
    dit_parameters,
    grad_accum_for,
    plan,
    report,
    resolve_micro_batch,
    static_memory,
    tokenizer_parameters,
    usable_bytes,
    vae_encode_per_sample,
)
from tests.helpers import codec_for, micro_config, synthetic_batch

SIZES = {  # micro: 52 tokens, width 64, a text projection, a learnable position embedding; mid: 468 tokens, width
    # 256, no projection, RoPE only
    "micro": {},
    "mid": {"dit.num_heads": 4, "dit.head_dim": 64, "policy.image_size": (96, 96), "dit.adaln_lora_dim": 32,
            "dit.text_embed_dim": 384, "dit.text_in_dim": None, "dit.learnable_pos_embed": False},
}


def saved_bytes(cfg, batch_size, checkpointing, monkeypatch, reference=False):
    """Bytes autograd holds for the backward after one ``compute_loss`` of ``batch_size`` samples (module docstring);
    ``reference``: through diffusers' own DiT forward."""
    batch = synthetic_batch(cfg, batch=batch_size)
    policy = SAWAMPolicy.build(cfg, codec=codec_for(cfg, batch))
    policy.denoiser.reference_dit = reference
    dit = policy.denoiser.dit
    if checkpointing:
        dit.enable_gradient_checkpointing()
    params = {p.untyped_storage().data_ptr() for p in policy.parameters()}
    held = []

    def note(t):
        held.append((weakref.ref(t), t.untyped_storage().data_ptr(), t.untyped_storage().nbytes()))

    def pack(t):
        note(t)
        return t

    def spy(real):
        def checkpoint(fn, *args, **kwargs):
            for arg in args:
                for t in arg if isinstance(arg, tuple) else (arg,):
                    if isinstance(t, torch.Tensor):
                        note(t)
            return real(fn, *args, **kwargs)
        return checkpoint

    monkeypatch.setattr(fast_dit, "checkpoint", spy(fast_dit.checkpoint))
    if checkpointing:  # diffusers' forward checkpoints each block through this attribute
        monkeypatch.setattr(dit, "_gradient_checkpointing_func", spy(dit._gradient_checkpointing_func))
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss, _ = policy.compute_loss(batch, sample_seeds=list(range(batch_size)))
    assert loss.requires_grad
    storages = {ptr: n for ref, ptr, n in held if ref() is not None and ptr not in params}
    return sum(storages.values())


@pytest.mark.parametrize("size", sorted(SIZES))
@pytest.mark.parametrize("checkpointing", [False, True], ids=["full", "checkpointed"])
@pytest.mark.parametrize("forward", ["fused", "reference"])
def test_the_activation_estimate_matches_the_bytes_autograd_saves(size, checkpointing, forward, monkeypatch):
    cfg = micro_config(**SIZES[size])
    est = activations(DiTShape.from_config(cfg), 4, checkpointing, forward)
    one, three = (saved_bytes(cfg, b, checkpointing, monkeypatch, reference=forward == "reference") for b in (1, 3))
    per_sample = (three - one) / 2
    assert abs(est.per_sample / per_sample - 1) < 0.15, (est.per_sample, per_sample)
    assert abs(est.saved(3) / three - 1) < 0.15, (est.saved(3), three)
    if not checkpointing:  # what one checkpointed block recomputes is one block of the full forward
        assert est.per_sample > 3 * activations(DiTShape.from_config(cfg), 4, True, forward).per_sample


def test_checkpointing_keeps_only_the_block_inputs_per_sample():
    s = DiTShape.from_config(preset("libero"))
    full, ck = activations(s, 2, False), activations(s, 2, True)
    assert ck.per_sample < full.per_sample / 20  # 28 blocks of ~50 L*D bytes against one L*D input each
    assert ck.recompute_per_sample * s.layers > 0.9 * (full.per_sample - ck.per_sample)


@pytest.mark.parametrize("dit", [micro_config().dit, preset("tiny").dit, SIZES["mid"], DiTConfig.cosmos_predict2_2b()],
                         ids=["micro", "tiny", "mid", "2b"])
def test_the_parameter_count_is_the_built_dit_s(dit):
    if isinstance(dit, dict):
        dit = micro_config(**dit).dit
    model = build_dit(dit, device="meta")
    assert dit_parameters(dit) == sum(p.numel() for p in model.parameters())


def test_the_tokenizer_count_is_its_kind_s_built_autoencoder_s():
    """The released Wan2.1 VAE has 126,892,531 parameters; a Cosmos tokenizer is counted as a Cosmos one (the
    frozen term of the plan follows the kind, it is no longer a Wan VAE's whatever the kind)."""
    assert tokenizer_parameters(TokenizerConfig()) == 126_892_531
    small = {"encoder_block_out_channels": (16, 32), "decode_block_out_channels": (32, 32), "latent_channels": 4,
             "num_layers": 1, "spatial_compression_ratio": 8, "temporal_compression_ratio": 4}
    for cosmos in (CosmosVAEConfig(), CosmosVAEConfig(**small)):
        built = sum(p.numel() for p in AutoencoderKLCosmos(**cosmos.to_diffusers_kwargs()).parameters())
        assert tokenizer_parameters(TokenizerConfig(kind="cosmos", cosmos=cosmos)) == built
    wan, cos = preset("libero"), preset("libero").replace(**{"tokenizer.kind": "cosmos"})
    assert static_memory(wan, 8).frozen == 4 * 126_892_531
    assert static_memory(cos, 8).frozen == 4 * tokenizer_parameters(cos.tokenizer) != static_memory(wan, 8).frozen


class LiveBytes(TorchDispatchMode):
    """The peak bytes of the storages that the ops run inside the mode create and that are still alive."""

    def __init__(self):
        super().__init__()
        self.live = self.peak = 0
        self.seen = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor) and t.untyped_storage().data_ptr() not in self.seen:
                storage = t.untyped_storage()
                key, n = storage.data_ptr(), storage.nbytes()
                self.seen.add(key)
                self.live += n
                self.peak = max(self.peak, self.live)
                weakref.finalize(storage, self._free, key, n)
        return out

    def _free(self, key, n):
        self.live -= n
        self.seen.discard(key)


@pytest.mark.parametrize("kind, clips, frames, size", [
    ("wan2.1", 2, 1, 64), ("wan2.1", 1, 9, 64), ("wan2.1", 2, 1, 128), ("cosmos", 2, 1, 64), ("cosmos", 1, 9, 64)])
def test_the_encode_estimate_is_within_a_quarter_of_what_an_encode_holds(kind, clips, frames, size):
    """Small random-weight autoencoders of each kind (published weights cannot exist here; the peak depends on
    the architecture's shapes, not its values). Cosmos at 64 px only: at larger sizes the CPU's math attention
    holds a quadratic matrix that a GPU's fused attention does not, and the estimate is for the GPU."""
    tok = TokenizerConfig(kind=kind, vae=VAEConfig(base_dim=8, z_dim=4), cosmos=CosmosVAEConfig(
        encoder_block_out_channels=(16, 32), decode_block_out_channels=(32, 32), latent_channels=4,
        attention_resolutions=(), resolution=64, num_layers=1, temporal_compression_ratio=4))
    torch.manual_seed(0)
    vae = tokenizer_class(kind).vae_class(**tok.architecture.to_diffusers_kwargs()).eval()
    x = torch.randn(clips, 3, frames, size, size)
    with torch.no_grad(), LiveBytes() as meter:
        vae.encode(x)
    estimate = tokenizer_class(kind).encode_bytes(tok, clips, frames, size, size)
    assert 0.75 * meter.peak <= estimate <= 1.25 * meter.peak


def test_the_plan_s_encode_term_is_the_kind_s_estimate_of_the_mode_s_clips():
    cfg = micro_config()  # independent: every image slot one 1-frame clip
    clips = sum(1 for s in cfg.layout().slots if s.is_image)
    h, w = cfg.policy.image_size
    assert vae_encode_per_sample(cfg) == tokenizer_class("wan2.1").encode_bytes(cfg.tokenizer, clips, 1, h, w)
    seq = micro_config(**{"tokenizer.mode": "sequence"})
    frames = 1 + seq.tokenizer.temporal_factor * len(seq.layout())
    assert vae_encode_per_sample(seq) == tokenizer_class("wan2.1").encode_bytes(seq.tokenizer, 1, frames, h, w)


@pytest.mark.parametrize("name", ["libero", "robocasa", "ur5-keystep"])
@pytest.mark.parametrize("forward", ["fused", "reference"])
def test_the_paper_presets_fit_an_80_gb_gpu_at_their_global_batch(name, forward):
    cfg = preset(name)
    p = plan(cfg, 8, 80 * GiB, forward)
    assert p.micro_batch * p.grad_accum * 8 == cfg.train.batch_size
    assert p.peak(p.micro_batch) <= usable_bytes(80 * GiB)
    assert resolve_micro_batch(cfg, 8, 80 * GiB, forward) == (p.micro_batch, p.grad_accum)
    per_rank = cfg.train.batch_size // 8
    if name != "ur5-keystep":  # the old default, the whole per-rank batch in one forward, does not fit
        assert p.peak(per_rank) > usable_bytes(80 * GiB) and p.grad_accum > 1


def test_fsdp_shards_the_state_and_one_gpu_holds_it_all():
    cfg = preset("libero")
    one, eight = static_memory(cfg, 1), static_memory(cfg, 8)
    p = dit_parameters(cfg.dit)
    assert (one.weights, one.gradients, one.optimizer) == (4 * p, 4 * p, 8 * p)
    assert (eight.weights, eight.gradients, eight.optimizer) == (4 * p // 8, 4 * p // 8, 8 * p // 8)
    ddp = static_memory(cfg.replace(**{"train.strategy": "ddp"}), 8)
    assert ddp.gradients == 8 * p  # the gradients and DDP's all-reduce buckets
    with pytest.raises(ValueError, match="not one sample per GPU fits 16 GiB"):
        plan(cfg.replace(**{"train.strategy": "ddp"}), 8, 16 * GiB)


def test_the_accumulation_meets_the_global_batch_exactly_or_is_refused_with_the_numbers():
    assert grad_accum_for(960, 60, 8) == 2 and grad_accum_for(800, 25, 8) == 4
    with pytest.raises(ValueError, match=r"960 / \(7 x 8\) is not an integer.*1, 2, 3, 4, 5, 6, 8, 10, 12"):
        grad_accum_for(960, 7, 8)
    with pytest.raises(ValueError, match="not divisible by 7 GPUs"):
        grad_accum_for(960, 1, 7)


def test_micro_batch_none_int_and_auto_resolve_the_accumulation():
    cfg = preset("tiny").replace(**{"train.batch_size": 32, "train.grad_accum": 2})
    assert resolve_micro_batch(cfg, 2, None) == (8, 2)  # None: grad_accum as configured
    fixed = preset("tiny").replace(**{"train.micro_batch": 4})
    assert resolve_micro_batch(fixed, 2, 80 * GiB) == (4, 4)
    with pytest.raises(ValueError, match="train.micro_batch 4 on 3 GPU"):
        resolve_micro_batch(fixed, 3, None)
    auto = preset("libero")
    assert auto.train.micro_batch == "auto" and preset("tiny").train.micro_batch is None
    assert resolve_micro_batch(auto, 8, None) == (120, 1)  # no GPU to plan for: the whole per-rank batch


def test_sawam_plan_prints_the_parts_and_refuses_a_batch_that_does_not_split(capsys):
    assert main(["plan", "--preset", "robocasa", "--gpus", "8", "--gpu-memory", "80"]) == 0
    out = capsys.readouterr().out
    p = plan(preset("robocasa"), 8, 80 * GiB)
    for part in ("weights (float32 master)", "AdamW moments", "frozen tokenizer (wan2.1, float32)", "no checkpointing",
                 "per-block checkpoint", f"micro-batch {p.micro_batch} x grad_accum {p.grad_accum} x 8 GPU(s) = "
                 "global batch 800"):
        assert part in out, part
    assert main(["plan", "--preset", "libero", "--gpus", "7"]) == 2
    assert "sawam plan: error: train.batch_size 960 does not split over 7 GPUs" in capsys.readouterr().err


def test_the_plans_in_docs_training_are_what_sawam_plan_prints():
    docs = (Path(__file__).resolve().parents[2] / "docs" / "training.md").read_text()
    for name in ("libero", "robocasa"):
        assert report(plan(preset(name), 8, 80 * GiB)) in docs, f"docs/training.md: rerun sawam plan --preset {name}"
