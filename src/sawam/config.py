"""Typed, validated configuration and the named presets.

``preset(name)`` returns a :class:`SAWAMConfig`: ``tiny`` (CPU-sized, the embedded default),
``libero`` and ``robocasa`` (the paper: 2B Cosmos-Predict2 DiT, Wan2.1 VAE, 224x224, H=32 with
16 executed, T5 1024-d text) and ``ur5-keystep`` (one fixed RGB-D camera, 8-D end-effector
waypoints, chunk 3 with 2 executed). Configs round-trip through JSON (``to_dict``/``from_dict``)
and a run writes its resolved config next to its outputs. This module imports nothing heavy.

A part with the published architecture (the 2B DiT, the Wan2.1 VAE) is never built with random weights by
accident: :meth:`SAWAMConfig.require_pretrained` refuses unless ``dit_weights`` / ``tokenizer.weights`` are
set or ``from_scratch`` says so.
"""
from __future__ import annotations

import dataclasses
import inspect
import math
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .depth import FILLS, MODES
from .layout import LatentLayout
from .names import close_match_hint

WAN21_LATENTS_MEAN = (-0.7571, -0.7089, -0.9113, 0.1075, -0.1745, 0.9653, -0.1517, 1.5508,
                      0.4134, -0.0715, 0.5517, -0.3632, -0.1922, -0.9497, 0.2503, -0.2921)
WAN21_LATENTS_STD = (2.8184, 1.4541, 2.3275, 2.6558, 1.2196, 1.7708, 2.6052, 2.0743,
                     3.2687, 2.1526, 2.8652, 1.5579, 1.6382, 1.1253, 2.8251, 1.9160)


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


# the tokenizer modes (sawam.models.slot_encoder has one encoder per mode): each image slot a 1-frame clip, or
# Cosmos-Policy's one causal pass over a blank frame and every slot repeated temporal_factor times
TOKENIZER_MODES = ("independent", "sequence")


@dataclass(frozen=True)
class VAEConfig:
    """``diffusers.AutoencoderKLWan`` architecture (defaults: the released Wan2.1 VAE, 126.9M params)."""

    base_dim: int = 96
    z_dim: int = 16
    dim_mult: tuple[int, ...] = (1, 2, 4, 4)
    num_res_blocks: int = 2
    temperal_downsample: tuple[bool, ...] = (False, True, True)
    attn_scales: tuple[float, ...] = ()
    latents_mean: tuple[float, ...] = WAN21_LATENTS_MEAN
    latents_std: tuple[float, ...] = WAN21_LATENTS_STD

    def validate(self) -> None:
        _check(self.base_dim > 0 and self.z_dim > 0, "vae: base_dim and z_dim must be positive")
        _check(len(self.temperal_downsample) == len(self.dim_mult) - 1,
               "vae: temperal_downsample needs len(dim_mult) - 1 entries")
        _check(len(self.latents_mean) == self.z_dim == len(self.latents_std), "vae: latents_mean/std need z_dim values")
        _check(all(s > 0 for s in self.latents_std), "vae: latents_std must be positive")

    @property
    def latent_channels(self) -> int:
        return self.z_dim

    @property
    def spatial_factor(self) -> int:
        return 2 ** (len(self.dim_mult) - 1)

    @property
    def temporal_factor(self) -> int:
        return 2 ** sum(bool(t) for t in self.temperal_downsample)

    def to_diffusers_kwargs(self) -> dict:
        return {"base_dim": self.base_dim, "z_dim": self.z_dim, "dim_mult": list(self.dim_mult),
                "num_res_blocks": self.num_res_blocks, "attn_scales": list(self.attn_scales),
                "temperal_downsample": list(self.temperal_downsample), "dropout": 0.0,
                "latents_mean": list(self.latents_mean), "latents_std": list(self.latents_std)}


def _pow2(n: Any) -> bool:
    return isinstance(n, int) and n > 0 and n & (n - 1) == 0


@dataclass(frozen=True)
class CosmosVAEConfig:
    """``diffusers.AutoencoderKLCosmos`` architecture, NVIDIA's causal Cosmos tokenizer (defaults: diffusers', the
    continuous 8x8x8 video tokenizer). ``latents_mean`` / ``latents_std``: ``latent_channels`` values, or that many
    times a number of latent frames (per channel and frame, as diffusers' Cosmos pipeline reads them); empty: no
    per-channel normalisation (mean 0, std 1)."""

    latent_channels: int = 16
    encoder_block_out_channels: tuple[int, ...] = (128, 256, 512, 512)
    decode_block_out_channels: tuple[int, ...] = (256, 512, 512, 512)
    attention_resolutions: tuple[int, ...] = (32,)
    resolution: int = 1024
    num_layers: int = 2
    patch_size: int = 4
    patch_type: Literal["haar", "rearrange"] = "haar"
    spatial_compression_ratio: int = 8
    temporal_compression_ratio: int = 8
    latents_mean: tuple[float, ...] = ()
    latents_std: tuple[float, ...] = ()

    def validate(self) -> None:
        where = "tokenizer.cosmos"
        _check(self.latent_channels > 0 and self.num_layers > 0, f"{where}: latent_channels and num_layers must be > 0")
        _check(self.patch_type in ("haar", "rearrange"), f"{where}.patch_type must be haar|rearrange")
        for name in ("patch_size", "spatial_compression_ratio", "temporal_compression_ratio"):
            _check(_pow2(getattr(self, name)), f"{where}.{name} must be a power of 2, got {getattr(self, name)!r}")
        for ratio in ("spatial_compression_ratio", "temporal_compression_ratio"):
            _check(getattr(self, ratio) >= self.patch_size,
                   f"{where}.{ratio} ({getattr(self, ratio)}) must be at least patch_size ({self.patch_size})")
        _check(len(self.encoder_block_out_channels) >= 2 and len(self.decode_block_out_channels) >= 2,
               f"{where}: encoder_block_out_channels and decode_block_out_channels need 2 or more blocks")
        _check(len(self.latents_mean) == len(self.latents_std), f"{where}: latents_mean and latents_std differ in length")
        _check(len(self.latents_mean) % self.latent_channels == 0,
               f"{where}: latents_mean needs a multiple of latent_channels ({self.latent_channels}) values")
        _check(all(s > 0 for s in self.latents_std), f"{where}: latents_std must be positive")

    @property
    def spatial_factor(self) -> int:
        return self.spatial_compression_ratio

    @property
    def temporal_factor(self) -> int:
        return self.temporal_compression_ratio

    def to_diffusers_kwargs(self) -> dict:
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name, value in kw.items():
            if isinstance(value, tuple):
                kw[name] = list(value)
        kw["latents_mean"] = kw["latents_mean"] or None
        kw["latents_std"] = kw["latents_std"] or None
        return kw


# tokenizer.kind -> the TokenizerConfig field holding its architecture and what its default architecture is
# (the published one: built with random weights only with from_scratch). sawam.models.tokenizers.registry holds
# the implementation of each kind (tests/models/test_tokenizers.py checks the two agree).
TOKENIZER_KINDS: dict[str, tuple[str, str]] = {
    "wan2.1": ("vae", "Wan2.1 VAE"),
    "cosmos": ("cosmos", "Cosmos tokenizer (CV8x8x8)"),
}


@dataclass(frozen=True)
class TokenizerConfig:
    """The frozen tokenizer: which one (``kind``), its architecture, where its weights come from, how slots are
    encoded.

    ``kind``: a key of :data:`TOKENIZER_KINDS`: ``wan2.1`` (the Wan2.1 VAE, architecture ``vae``) or ``cosmos``
    (NVIDIA's Cosmos tokenizer, architecture ``cosmos``); the other kind's architecture field is unused.
    ``mode``: ``independent`` (each image a 1-frame clip) or ``sequence`` (Cosmos-Policy: a blank frame then
    every slot repeated ``temporal_factor`` times in one causal pass). ``weights``: a diffusers folder (or, for
    ``wan2.1``, an original Wan2.1 ``.pth``); ``None`` builds the architecture with seeded random weights
    (tests, or before ``sawam train-tokenizer``).
    """

    vae: VAEConfig = field(default_factory=VAEConfig)
    mode: Literal[TOKENIZER_MODES] = "independent"
    weights: str | None = None
    blank_value: float = -1.0  # Cosmos-Policy: the blank frame and vector placeholders are black images
    sigma_data: float = 1.0
    seed: int = 0
    kind: str = "wan2.1"
    cosmos: CosmosVAEConfig = field(default_factory=CosmosVAEConfig)

    def validate(self) -> None:
        _check(self.kind in TOKENIZER_KINDS, f"tokenizer.kind {self.kind!r} is not a registered tokenizer"
               f"{close_match_hint(self.kind, TOKENIZER_KINDS)}; kinds: {sorted(TOKENIZER_KINDS)}")
        self.architecture.validate()
        _check(self.mode in TOKENIZER_MODES,
               f"tokenizer.mode must be {'|'.join(TOKENIZER_MODES)}, got {self.mode!r}")
        _check(-1.0 <= self.blank_value <= 1.0, "tokenizer.blank_value must lie in [-1,1]")

    @property
    def architecture(self) -> VAEConfig | CosmosVAEConfig:
        """The architecture config of ``kind`` (``vae`` or ``cosmos``)."""
        return getattr(self, TOKENIZER_KINDS[self.kind][0])

    @property
    def published(self) -> bool:
        """Whether ``kind``'s architecture is the published one (its default)."""
        arch = self.architecture
        return arch == type(arch)()

    @property
    def latent_channels(self) -> int:
        return self.architecture.latent_channels

    @property
    def spatial_factor(self) -> int:
        return self.architecture.spatial_factor

    @property
    def temporal_factor(self) -> int:
        return self.architecture.temporal_factor


# what ``policy.action_space`` may say: relative end-effector moves (robosuite OSC_POSE, LIBERO), absolute
# end-effector waypoints (the key-step UR5 mode, sawam.serve.keystep) or joint targets
ActionSpace = Literal["delta_eef", "abs_eef_waypoint", "joint"]
ACTION_SPACES: tuple[str, ...] = typing.get_args(ActionSpace)
# train.micro_batch's values in words (its type check and validate() name them alike)
MICRO_BATCH_VALUES = 'an integer >= 1, "auto" or null'


def _pos_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v > 0


@dataclass(frozen=True)
class DiTConfig:
    """Our subset of ``CosmosTransformer3DModel`` (RoPE only, no padding-mask channel, optional text projection).

    ``in_channels`` counts the latent channels plus the condition-mask channel (16 + 1).
    ``text_in_dim``: when set and != ``text_embed_dim``, a Linear+GELU maps text of that width to text_embed_dim.
    """

    num_layers: int
    num_heads: int
    head_dim: int
    mlp_ratio: float = 4.0
    in_channels: int = 17
    out_channels: int = 16
    text_embed_dim: int = 1024
    text_in_dim: int | None = None
    adaln_lora_dim: int = 256
    patch_size: tuple[int, int, int] = (1, 2, 2)
    rope_scale: tuple[float, float, float] = (1.0, 3.0, 3.0)
    max_size: tuple[int, int, int] = (128, 240, 240)
    # a learnable absolute (t, h, w) position embedding added in every block (diffusers' "learnable"
    # extra_pos_embed_type). The released Cosmos-Predict2 weights use RoPE only (False); a model trained
    # from scratch learns slot identity and in-frame position much faster with it.
    learnable_pos_embed: bool = False

    def __post_init__(self) -> None:
        for name in ("patch_size", "rope_scale", "max_size"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

    @classmethod
    def cosmos_predict2_2b(cls) -> "DiTConfig":
        """Cosmos-Predict2-2B-Video2World: 28 layers, 16 heads x 128, T5-11B text (1024), AdaLN-LoRA 256."""
        return cls(num_layers=28, num_heads=16, head_dim=128)

    @property
    def hidden_size(self) -> int:
        return self.num_heads * self.head_dim

    def tokens(self, frames: int, latent_hw: tuple[int, int]) -> int:
        """Tokens per sample of ``frames`` latent frames of ``latent_hw``: ``frames/pt * (h/ph) * (w/pw)``."""
        pt, ph, pw = self.patch_size
        return (frames // pt) * (latent_hw[0] // ph) * (latent_hw[1] // pw)

    @property
    def text_dim(self) -> int:
        """Width of the text embeddings the model takes as input."""
        return self.text_in_dim if self.text_in_dim is not None else self.text_embed_dim

    def validate(self) -> "DiTConfig":
        err = [f"{n} must be a positive int, got {getattr(self, n)!r}" for n in
               ("num_layers", "num_heads", "head_dim", "in_channels", "out_channels", "text_embed_dim",
                "adaln_lora_dim") if not _pos_int(getattr(self, n))]
        if self.text_in_dim is not None and not _pos_int(self.text_in_dim):
            err.append(f"text_in_dim must be None or a positive int, got {self.text_in_dim!r}")
        if _pos_int(self.head_dim) and (self.head_dim % 2 or self.head_dim < 12):
            err.append(f"head_dim must be even and >= 12 (the 3-D RoPE splits it into t/h/w parts), "
                       f"got {self.head_dim}")
        if _pos_int(self.in_channels) and self.in_channels < 2:
            err.append(f"in_channels counts latent channels + 1 condition-mask channel, must be >= 2, "
                       f"got {self.in_channels}")
        if not (isinstance(self.mlp_ratio, (int, float)) and self.mlp_ratio > 0):
            err.append(f"mlp_ratio must be > 0, got {self.mlp_ratio!r}")
        if len(self.patch_size) != 3 or not all(map(_pos_int, self.patch_size)):
            err.append(f"patch_size must be 3 positive ints (t, h, w), got {self.patch_size!r}")
        elif self.patch_size[0] != 1:
            err.append(f"patch_size[0] must be 1 (per-frame timesteps need one token row per latent frame), "
                       f"got {self.patch_size!r}")
        if len(self.max_size) != 3 or not all(map(_pos_int, self.max_size)):
            err.append(f"max_size must be 3 positive ints (t, h, w), got {self.max_size!r}")
        elif len(self.patch_size) == 3 and any(m % p for m, p in zip(self.max_size, self.patch_size)):
            err.append(f"max_size {self.max_size} must be divisible by patch_size {self.patch_size}")
        if len(self.rope_scale) != 3 or not all(isinstance(s, (int, float)) and s > 0 for s in self.rope_scale):
            err.append(f"rope_scale must be 3 positive numbers (t, h, w), got {self.rope_scale!r}")
        if _pos_int(self.in_channels) and _pos_int(self.out_channels) and self.in_channels != self.out_channels + 1:
            err.append(f"in_channels must be out_channels + 1 (the condition mask), got {self.in_channels}")
        if err:
            raise ValueError("invalid DiTConfig: " + "; ".join(err))
        return self

    def to_diffusers_kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = dict(
            in_channels=self.in_channels, out_channels=self.out_channels, num_attention_heads=self.num_heads,
            attention_head_dim=self.head_dim, num_layers=self.num_layers, mlp_ratio=float(self.mlp_ratio),
            text_embed_dim=self.text_embed_dim, adaln_lora_dim=self.adaln_lora_dim, max_size=self.max_size,
            patch_size=self.patch_size, rope_scale=tuple(float(s) for s in self.rope_scale),
            concat_padding_mask=False, extra_pos_embed_type="learnable" if self.learnable_pos_embed else None)
        if self.text_in_dim is not None and self.text_in_dim != self.text_embed_dim:
            kw.update(use_crossattn_projection=True, crossattn_proj_in_channels=self.text_in_dim,
                      encoder_hidden_states_channels=self.text_embed_dim)
        return kw

    @classmethod
    def from_diffusers_kwargs(cls, kwargs: Mapping[str, Any]) -> "DiTConfig":
        """Inverse of :meth:`to_diffusers_kwargs`; absent keys take diffusers' defaults; ``concat_padding_mask``
        is ignored (we always drop the padding channel); unsupported options raise."""
        from diffusers import CosmosTransformer3DModel

        params = inspect.signature(CosmosTransformer3DModel.__init__).parameters
        kw = {k: p.default for k, p in params.items() if p.default is not inspect.Parameter.empty}
        given = {k: v for k, v in kwargs.items() if not k.startswith("_")}
        unknown = sorted(set(given) - set(kw))
        if unknown:
            raise ValueError(f"unknown CosmosTransformer3DModel kwargs: {unknown[:10]}")
        kw.update(given)
        if kw["extra_pos_embed_type"] not in (None, "learnable"):
            raise ValueError(f"extra_pos_embed_type={kw['extra_pos_embed_type']!r} is not supported (None or 'learnable')")
        if kw["controlnet_block_every_n"] is not None or kw["img_context_dim_in"]:
            raise ValueError("controlnet / image-context variants of CosmosTransformer3DModel are not supported")
        text_in = None
        if kw["use_crossattn_projection"]:
            text_in = kw["crossattn_proj_in_channels"]
            if kw["encoder_hidden_states_channels"] != kw["text_embed_dim"] or text_in == kw["text_embed_dim"]:
                raise ValueError("use_crossattn_projection needs encoder_hidden_states_channels == text_embed_dim "
                                 "and crossattn_proj_in_channels != text_embed_dim")
        return cls(num_layers=kw["num_layers"], num_heads=kw["num_attention_heads"],
                   head_dim=kw["attention_head_dim"], mlp_ratio=kw["mlp_ratio"], in_channels=kw["in_channels"],
                   out_channels=kw["out_channels"], text_embed_dim=kw["text_embed_dim"], text_in_dim=text_in,
                   adaln_lora_dim=kw["adaln_lora_dim"], patch_size=kw["patch_size"], rope_scale=kw["rope_scale"],
                   max_size=kw["max_size"], learnable_pos_embed=kw["extra_pos_embed_type"] == "learnable")



@dataclass(frozen=True)
class TextConfig:
    """Instruction encoder: ``minilm`` (bundled 384-d, offline) or ``t5`` (a local T5 folder)."""

    kind: Literal["minilm", "t5"] = "minilm"
    path: str | None = None
    max_tokens: int = 32
    dim: int = 384

    def validate(self) -> None:
        _check(self.kind in ("minilm", "t5"), f"text.kind must be minilm|t5, got {self.kind!r}")
        _check(self.max_tokens > 0 and self.dim > 0, "text.max_tokens and text.dim must be positive")


@dataclass(frozen=True)
class DiffusionConfig:
    """Preconditioning, training noise and the sampler (docs/design.md: the Preconditioning, Training noise and
    Sampler rows)."""

    precond: Literal["rf", "edm"] = "rf"
    sigma_data: float = 1.0
    # hybrid training noise: p_lognormal of ln(sigma) ~ N(lognormal_mean, lognormal_std), else U(uniform_low, uniform_high)
    p_lognormal: float = 0.7
    lognormal_mean: float = math.log(4.0)
    lognormal_std: float = 1.2
    uniform_low: float = 1.0
    uniform_high: float = 85.0
    scale_by_frames: bool = True  # multiply sigma by sqrt(number of latent frames), as Cosmos-Policy trains
    # noise level reported to the DiT for clean conditioning frames (Cosmos-Predict2: 1e-4; Cosmos-Policy
    # overrides it to 0, which EDM's c_noise = ln(sigma)/4 cannot take; the two differ by 1e-4 in c_noise for RF)
    sigma_cond: float = 1e-4
    # sampler: 2nd-order multistep on a Karras schedule; num_steps denoiser calls, the last an x0 read
    num_steps: int = 5
    sigma_min: float = 4.0
    sigma_max: float = 80.0
    rho: float = 7.0

    def validate(self) -> None:
        _check(self.precond in ("rf", "edm"), f"diffusion.precond must be rf|edm, got {self.precond!r}")
        _check(0.0 <= self.p_lognormal <= 1.0, "diffusion.p_lognormal must lie in [0,1]")
        _check(0 < self.uniform_low < self.uniform_high, "diffusion: need 0 < uniform_low < uniform_high")
        _check(self.lognormal_std > 0 and self.sigma_data > 0 and self.sigma_cond >= 0, "diffusion: bad sigma params")
        _check(self.num_steps >= 1, "diffusion.num_steps must be >= 1")
        _check(0 < self.sigma_min <= self.sigma_max, "diffusion: need 0 < sigma_min <= sigma_max")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation recipe (paper + Cosmos-Policy) and run mechanics.

    Learning rate: linear warm-up over ``warmup_steps`` to ``lr``, linear decay to ``lr * min_factor``
    at ``decay_until``, then a further ``/ final_drop`` held constant (paper: decay until 30k, then /5).
    ``min_factor = 0`` decays to zero (the UR5 key-step recipe: 300 warm-up steps, linear to 0 at 2,400).
    """

    lr: float = 1e-4
    weight_decay: float = 0.1
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-8
    grad_clip: float = 1.0
    # exponential moving average of the weights (sawam.train.ema): the exported policy and validation use it, the
    # checkpoints keep the raw weights too; 0 = off (the tiny preset: 0.999, as measured on Meta-World)
    ema_decay: float = 0.0
    # with ema_decay on, also export the raw weights as a policy (RUN/policy_raw): both from one run, to compare
    # (the average does not change the optimisation, so policy_raw is the run without it)
    export_raw: bool = False
    warmup_steps: int = 1000
    decay_until: int = 30000
    min_factor: float = 0.3
    final_drop: float = 5.0
    max_steps: int = 45000
    batch_size: int = 800  # global, over all ranks and accumulation steps
    grad_accum: int = 1
    # per GPU: samples of one forward/backward; sets the accumulation (batch_size = micro_batch x grad_accum x
    # GPUs, met exactly or refused). "auto": the largest that fits the card by sawam.train.memory (sawam plan);
    # None: grad_accum as given
    micro_batch: int | Literal["auto"] | None = field(default=None, metadata={"expected": MICRO_BATCH_VALUES})
    bf16: bool = True  # autocast on GPU; ignored on CPU
    grad_checkpointing: bool = False  # recompute each DiT block in the backward (activation checkpointing)
    strategy: Literal["ddp", "fsdp"] = "ddp"  # under torchrun; a single process trains unwrapped either way
    # FSDP mixed precision: parameters are all-gathered and computed in fsdp_param_dtype, gradients
    # reduce-scattered in fsdp_reduce_dtype; the sharded master weights and AdamW state stay float32
    fsdp_param_dtype: Literal["bfloat16", "float32"] = "bfloat16"
    fsdp_reduce_dtype: Literal["float32", "bfloat16"] = "float32"
    # torch.compile of the training step (the denoiser's forward + backward; persistent cache, sawam.compiling):
    # "on", "off", or "auto": on for runs of at least sawam.train.loop.AUTO_COMPILE_STEPS steps (max_steps)
    compile: Literal["off", "on", "auto"] = "off"
    num_workers: int = 4
    val_fraction: float = 0.05  # held-out episodes
    val_every: int = 1000
    val_batches: int = 4
    checkpoint_every: int = 1000
    keep_last: int = 3
    log_every: int = 10
    augment: bool = True

    def validate(self) -> None:
        _check(self.lr > 0 and self.eps > 0 and self.grad_clip >= 0, "train: lr, eps must be > 0, grad_clip >= 0")
        _check(all(0 <= b < 1 for b in self.betas), "train.betas must lie in [0,1)")
        _check(0 <= self.ema_decay < 1, f"train.ema_decay must lie in [0,1) (0: off), got {self.ema_decay!r}")
        _check(not self.export_raw or self.ema_decay > 0,
               "train.export_raw needs train.ema_decay > 0 (without an average, RUN/policy holds the raw weights)")
        _check(0 <= self.min_factor <= 1 and self.final_drop >= 1,
               f"train: need 0 <= min_factor <= 1 and final_drop >= 1, got min_factor={self.min_factor!r}, "
               f"final_drop={self.final_drop!r}")
        _check(self.warmup_steps >= 0 and self.decay_until >= 0,
               f"train: warmup_steps and decay_until must be >= 0, got {self.warmup_steps}, {self.decay_until}")
        _check(self.max_steps > 0 and self.batch_size > 0 and self.grad_accum > 0, "train: steps/batch must be > 0")
        _check(self.batch_size % self.grad_accum == 0, "train.batch_size must be divisible by grad_accum")
        _check(self.micro_batch in (None, "auto") or _pos_int(self.micro_batch),
               f"train.micro_batch: expected {MICRO_BATCH_VALUES}, got {self.micro_batch!r}")
        _check(self.micro_batch is None or self.grad_accum == 1,
               f"train.micro_batch={self.micro_batch!r} sets grad_accum (batch_size / (micro_batch x GPUs)); "
               f"leave train.grad_accum at 1 (got {self.grad_accum}), or set train.micro_batch=null to give "
               "grad_accum yourself")
        _check(not _pos_int(self.micro_batch) or self.batch_size % self.micro_batch == 0,
               f"train.batch_size {self.batch_size} is not a multiple of train.micro_batch {self.micro_batch}")
        _check(self.strategy in ("ddp", "fsdp"), f"train.strategy must be ddp|fsdp, got {self.strategy!r}")
        for name in ("fsdp_param_dtype", "fsdp_reduce_dtype"):
            _check(getattr(self, name) in ("bfloat16", "float32"),
                   f"train.{name} must be bfloat16|float32, got {getattr(self, name)!r}")
        _check(0 <= self.val_fraction < 1, "train.val_fraction must lie in [0,1)")
        _check(self.keep_last >= 1 and self.checkpoint_every > 0, "train: keep_last >= 1, checkpoint_every > 0")
        _check(self.compile in ("off", "on", "auto"), f"train.compile must be off|on|auto, got {self.compile!r}")


@dataclass(frozen=True)
class PolicyConfig:
    """The task side: cameras, image size, depth codec, action chunk, dims."""

    cameras: tuple[str, ...] = ("wrist", "agentview")
    with_depth: bool = True
    depth_mode: Literal["linear", "inverse", "log"] = "log"
    depth_fill: Literal["far", "near"] = "far"
    image_size: tuple[int, int] = (64, 64)
    action_horizon: int = 16
    n_exec: int = 8
    action_dim: int = 7
    proprio_dim: int = 9
    with_value: bool = True
    action_space: ActionSpace = "delta_eef"  # what the actions mean, for users and servers (ActionSpace)

    def validate(self, spatial_factor: int = 8, patch: int = 2) -> None:
        _check(len(self.cameras) > 0 and len(set(self.cameras)) == len(self.cameras), "policy.cameras must be unique")
        _check(self.depth_mode in MODES, f"policy.depth_mode must be one of {MODES}")
        _check(self.depth_fill in FILLS, f"policy.depth_fill must be one of {FILLS}")
        m = spatial_factor * patch
        _check(all(s > 0 and s % m == 0 for s in self.image_size),
               f"policy.image_size {self.image_size} must be a multiple of {m} (VAE x{spatial_factor}, patch {patch})")
        _check(1 <= self.n_exec <= self.action_horizon, "policy: need 1 <= n_exec <= action_horizon")
        _check(self.action_space in ACTION_SPACES,
               f"policy.action_space: expected {expected_type(ActionSpace)}, got {self.action_space!r}")

    def layout(self) -> LatentLayout:
        return LatentLayout(cameras=self.cameras, with_depth=self.with_depth, action_horizon=self.action_horizon,
                            action_dim=self.action_dim, proprio_dim=self.proprio_dim, with_value=self.with_value)


@dataclass(frozen=True)
class SAWAMConfig:
    name: str = "tiny"
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    dit: DiTConfig = field(default_factory=DiTConfig.cosmos_predict2_2b)
    text: TextConfig = field(default_factory=TextConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # initial DiT weights: a diffusers folder or an original Cosmos-Predict2 .pt (None: random init)
    dit_weights: str | None = None
    # the published architectures (Cosmos-Predict2-2B DiT, Wan2.1 VAE) start from their published weights;
    # True builds them with random weights instead (see missing_pretrained / require_pretrained)
    from_scratch: bool = False
    seed: int = 0

    def validate(self) -> "SAWAMConfig":
        for part in (self.tokenizer, self.dit, self.text, self.diffusion, self.train):
            part.validate()
        self.policy.validate(self.tokenizer.spatial_factor, self.dit.patch_size[1])
        _check(self.dit.out_channels == self.tokenizer.latent_channels,
               f"dit.out_channels ({self.dit.out_channels}) must equal the tokenizer's latent channels "
               f"({self.tokenizer.latent_channels})")
        _check(self.dit.text_dim == self.text.dim,
               f"text.dim {self.text.dim} must equal dit.text_in_dim (or text_embed_dim)")
        layout, (h, w) = self.layout(), self.latent_hw
        frame = self.tokenizer.latent_channels * h * w
        _check(layout.vector_size("action") <= frame,
               f"an action chunk of {layout.vector_size('action')} values does not fit a {frame}-value latent frame")
        _check(len(layout) <= self.dit.max_size[0], f"{len(layout)} slots exceed dit.max_size[0]")
        return self

    def layout(self) -> LatentLayout:
        return self.policy.layout()

    def missing_pretrained(self, parts: Iterable[str] = ("dit", "tokenizer")) -> list[str]:
        """The settings (``dit_weights``, ``tokenizer.weights``) that are unset although their part has the
        published architecture, which would otherwise be built with random weights; [] with ``from_scratch``."""
        if self.from_scratch:
            return []
        unset = {"dit": self.dit_weights is None and self.dit == DiTConfig.cosmos_predict2_2b(),
                 "tokenizer": self.tokenizer.weights is None and self.tokenizer.published}
        unknown = sorted(set(parts) - set(unset))
        if unknown:
            raise ValueError(f"missing_pretrained: unknown parts {unknown}; valid: {sorted(unset)}")
        return [PRETRAINED_SETTINGS[p] for p in unset if p in parts and unset[p]]

    def require_pretrained(self, parts: Iterable[str] = ("dit", "tokenizer")) -> "SAWAMConfig":
        """Refuse to build a published architecture with random weights (and check that the weight paths
        given exist). Returns ``self``; raises ValueError naming the settings otherwise."""
        parts = tuple(parts)
        missing = self.missing_pretrained(parts)
        if missing:
            kind = self.tokenizer.kind
            raise ValueError(
                f"config {self.name!r} builds the published {_published_names(missing, kind)} with random weights: "
                f"{' and '.join(missing)} {'is' if len(missing) == 1 else 'are'} unset. Give the published "
                f"weights ({_weights_hint(missing, kind)}), or pass --from-scratch (config: from_scratch=true) to "
                "train from random initialisation on purpose. docs/training.md lists the files.")
        given = {"dit": ("dit_weights", self.dit_weights), "tokenizer": ("tokenizer.weights", self.tokenizer.weights)}
        for part in parts:
            name, value = given[part]
            if value is not None and not Path(value).exists():
                raise FileNotFoundError(f"config {self.name!r}: {name} = {value!r}: no such file or folder")
        return self

    @property
    def dit_tokens(self) -> int:
        """DiT tokens per sample: every slot of the layout over the latent grid (the FLOP and memory models')."""
        return self.dit.tokens(len(self.layout()), self.latent_hw)

    @property
    def latent_hw(self) -> tuple[int, int]:
        f = self.tokenizer.spatial_factor
        return self.policy.image_size[0] // f, self.policy.image_size[1] // f

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SAWAMConfig":
        return _build(cls, data, "config").validate()

    def replace(self, **overrides: Any) -> "SAWAMConfig":
        """Dotted overrides, e.g. ``replace(**{"policy.with_depth": False, "diffusion.num_steps": 10})``."""
        d = self.to_dict()
        for key, value in overrides.items():
            field_type(key)  # KeyError naming an unknown key (and a close match)
            *sections, last = key.split(".")
            target = d
            for part in sections:
                target = target[part]
            target[last] = value
        return SAWAMConfig.from_dict(d)


# what a trained policy's config may change (sawam train --init, builder.with_config): a field equal to an entry,
# or under one ending in "."; its weights, tokenizer, layout, text encoder and normalisation fix the rest
RECONFIGURABLE = ("train.", "diffusion.", "seed", "name", "from_scratch", "policy.n_exec", "policy.action_space",
                  "policy.depth_fill")


def reconfigurable_text() -> str:
    """:data:`RECONFIGURABLE` as docs and help list it: ``train.*, diffusion.*, seed, ...``."""
    return ", ".join(f"{r}*" if r.endswith(".") else r for r in RECONFIGURABLE)


# --dtype of sawam serve / eval / predict: the DiT's inference precision (sawam.devices.inference_dtype)
INFERENCE_DTYPE_CHOICES = ("auto", "bf16", "fp16", "fp32")
# the tokenizer's encode precisions (sawam.devices.encode_dtype: bfloat16 on CUDA, float32 elsewhere; a latent
# cache records its own)
ENCODE_DTYPES = ("float32", "bfloat16")
PRETRAINED_SETTINGS = {"dit": "dit_weights", "tokenizer": "tokenizer.weights"}
_PUBLISHED = {"dit_weights": ("Cosmos-Predict2-2B DiT", "--set dit_weights=PATH: a diffusers folder of "
                              "Cosmos-Predict2-2B-Video2World or its original model .pt"),
              "tokenizer.weights": ("Wan2.1 VAE", "--set tokenizer.weights=PATH: Wan2.1_VAE.pth or a diffusers "
                                    "AutoencoderKLWan folder")}


def _published_names(settings: list[str], kind: str = "wan2.1") -> str:
    names = {**{s: v[0] for s, v in _PUBLISHED.items()}, "tokenizer.weights": TOKENIZER_KINDS[kind][1]}
    return " and ".join(names[s] for s in settings)


def _weights_hint(settings: list[str], kind: str = "wan2.1") -> str:
    other = f"--set tokenizer.weights=PATH: a diffusers folder of the {TOKENIZER_KINDS[kind][1]}"
    hints = {**{s: v[1] for s, v in _PUBLISHED.items()}, **({"tokenizer.weights": other} if kind != "wan2.1" else {})}
    return "; ".join(hints[s] for s in settings)


def _build(cls, data: Mapping[str, Any], where: str):
    """Typed construction of a (nested) frozen dataclass from JSON-like data; unknown keys are errors."""
    if not isinstance(data, Mapping):
        raise TypeError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    declared = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = set(data) - set(declared)
    if unknown:
        raise KeyError(f"{where}: unknown fields {sorted(unknown)}; valid: {sorted(declared)}")
    kwargs = {k: _coerce_field(declared[k], hints[k], v, f"{where}.{k}") for k, v in data.items()}
    return cls(**kwargs)


def _coerce_field(f: dataclasses.Field, tp, value, where: str):
    """:func:`_coerce` for the field ``f``; a field that words its values itself (``metadata["expected"]``, as
    ``train.micro_batch`` does) is named with those words in the :class:`FieldTypeError`."""
    try:
        return _coerce(tp, value, where)
    except FieldTypeError:
        if "expected" not in f.metadata:
            raise
        raise FieldTypeError(where, f.metadata["expected"], value) from None


class FieldTypeError(TypeError, ValueError):
    """A config value of the wrong type: ``key`` (dotted, e.g. ``train.max_steps``), what was ``expected`` (in
    words: "an integer") and the ``value`` given. Its message names all three."""

    def __init__(self, where: str, expected: str, value: Any, hint: str = "") -> None:
        self.key, self.expected, self.value = where.partition(".")[2] or where, expected, value
        super().__init__(f"{where}: expected {expected}, got {value!r}{hint}")


def expected_type(tp) -> str:
    """A field type in words, as the type errors name it (``int`` -> "an integer")."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(map(repr, args))
    if origin is tuple:
        n = "" if len(args) == 2 and args[1] is Ellipsis else f"{len(args)} "
        return f"a list of {n}{_plural(args[0]) if args else 'values'}"
    if origin in (typing.Union, types.UnionType):
        words = [expected_type(a) for a in args if a is not type(None)]
        return " or ".join(words + (["null"] if type(None) in args else []))
    return _WORDS.get(tp, getattr(tp, "__name__", str(tp)))


_WORDS = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}
_PLURALS = {int: "integers", float: "numbers", bool: "booleans (true / false)", str: "strings"}


def _plural(tp) -> str:
    return _PLURALS.get(tp, expected_type(tp))


def _coerce(tp, value, where: str):
    """``value`` as a field of type ``tp`` (a list becomes a tuple, an integer a float); a value of another
    type: :class:`FieldTypeError` naming ``where``, the expected type and the value."""
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
            raise FieldTypeError(where, expected_type(tp), value,
                                 f" (on the command line, JSON: --set {where.partition('.')[2]}='[\"a\", \"b\"]')")
        items = tuple(value)
        fixed = not (len(args) == 2 and args[1] is Ellipsis)
        if fixed and len(items) != len(args):
            raise FieldTypeError(where, expected_type(tp), value)
        try:
            return tuple(_coerce(args[i] if fixed else args[0], v, where) for i, v in enumerate(items))
        except FieldTypeError:
            raise FieldTypeError(where, expected_type(tp), value) from None
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for inner in (a for a in args if a is not type(None)):  # the first member that takes the value
            try:
                return _coerce(inner, value, where)
            except FieldTypeError:
                continue
        raise FieldTypeError(where, expected_type(tp), value)
    if origin is Literal:
        if value not in args:
            raise FieldTypeError(where, expected_type(tp), value)
        return value
    if tp is bool and not isinstance(value, bool):
        raise FieldTypeError(where, expected_type(tp), value)
    if tp is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise FieldTypeError(where, expected_type(tp), value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise FieldTypeError(where, expected_type(tp), value)
        return float(value)
    if tp is str and not isinstance(value, str):
        raise FieldTypeError(where, expected_type(tp), value)
    return value


def field_type(key: str):
    """The type of the config field at the dotted ``key`` (``"train.max_steps"`` -> ``int``); KeyError naming
    the key (and a close match) when there is none."""
    cls = SAWAMConfig
    parts = key.split(".")
    for i, part in enumerate(parts):
        hints = typing.get_type_hints(cls)
        if part not in hints or not dataclasses.is_dataclass(cls):
            names = [".".join([*parts[:i], n]) for n in hints]
            raise KeyError(f"unknown config field {key!r}{close_match_hint('.'.join(parts[:i + 1]), names)}")
        cls = hints[part]
    return cls


# ----------------------------------------------------------------------------- presets
def _tiny() -> SAWAMConfig:
    return SAWAMConfig(
        name="tiny",
        policy=PolicyConfig(cameras=("wrist", "agentview"), image_size=(64, 64), action_horizon=16, n_exec=8),
        tokenizer=TokenizerConfig(vae=VAEConfig(base_dim=8)),
        dit=DiTConfig(num_layers=4, num_heads=4, head_dim=32, text_embed_dim=128, text_in_dim=384, adaln_lora_dim=32,
                      learnable_pos_embed=True),
        text=TextConfig(kind="minilm", max_tokens=32, dim=384),
        # trained from scratch: EDM's preconditioning (the network predicts x0 at high noise) reached the
        # validation action error of RF's in 2.5x fewer steps on Lift (RESULTS.md); the paper presets keep RF,
        # the scaling the pretrained Cosmos-Predict2 weights were trained with
        diffusion=DiffusionConfig(precond="edm"),
        # compile "auto": a 3000-step run is faster compiled, its compile time included (BENCHMARKS.md);
        # the weight average is the exported policy: over 3 training seeds x 12 Meta-World task-layout groups it cut
        # the run-to-run spread (mean sd 9.1 -> 6.1 points) without costing success (RESULTS.md, issue 26)
        train=TrainConfig(lr=5e-4, weight_decay=0.01, warmup_steps=100, decay_until=3000, max_steps=4000,
                          batch_size=32, num_workers=0, val_every=500, checkpoint_every=500, val_batches=2,
                          compile="auto", ema_decay=0.999),
    )


def _paper(name: str, cameras: tuple[str, ...], max_steps: int = 45000, batch_size: int = 800) -> SAWAMConfig:
    return SAWAMConfig(
        name=name,
        train=TrainConfig(max_steps=max_steps, batch_size=batch_size, strategy="fsdp", grad_checkpointing=True,
                          micro_batch="auto"),
        policy=PolicyConfig(cameras=cameras, image_size=(224, 224), action_horizon=32, n_exec=16),
        tokenizer=TokenizerConfig(vae=VAEConfig(), mode="sequence"),
        dit=DiTConfig.cosmos_predict2_2b(),
        text=TextConfig(kind="t5", max_tokens=512, dim=1024),
    )


def _ur5_keystep() -> SAWAMConfig:
    """The paper's real-robot recipe: 2,400 iterations at global batch 192, 300 warm-up steps, then a linear
    decay of the learning rate to zero at the last step."""
    base = _paper("ur5-keystep", ("front",))
    train = dataclasses.replace(base.train, max_steps=2400, batch_size=192, warmup_steps=300, decay_until=2400,
                                min_factor=0.0, final_drop=1.0)
    return dataclasses.replace(base, train=train, policy=PolicyConfig(
        cameras=("front",), image_size=(224, 224), action_horizon=3, n_exec=2, action_dim=8, proprio_dim=8,
        action_space="abs_eef_waypoint"))


PRESETS = {
    "tiny": _tiny,
    "libero": lambda: _paper("libero", ("wrist", "agentview"), max_steps=40000, batch_size=960),
    "robocasa": lambda: _paper("robocasa", ("wrist", "left", "right")),
    "ur5-keystep": _ur5_keystep,
}


def preset(name: str) -> SAWAMConfig:
    """A named, validated preset: one of ``PRESETS``."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}{close_match_hint(name, PRESETS)}; presets: {sorted(PRESETS)}")
    return PRESETS[name]().validate()
