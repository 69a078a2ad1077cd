"""GPU memory of a training step, from the config alone (arithmetic; no tensor is allocated, the tokenizer is
only built on the ``meta`` device to count its parameters): what ``sawam plan`` prints and what
``train.micro_batch = "auto"`` picks the micro-batch from.

What the trainer holds (``sawam.train.loop``, ``sawam.train.fsdp``), ``P`` the DiT's trainable parameters,
``N`` the GPUs:

    weights      float32 master copy, 4 P (FSDP: a 1/N shard each, 4 P / N)
    gradients    float32, 4 P (DDP: plus its float32 all-reduce buckets, another 4 P; FSDP: 4 P / N)
    AdamW        two float32 moments, 8 P (FSDP: 8 P / N)
    compute      bf16 (autocast, ``train.bf16``): DDP / one GPU keeps autocast's bf16 copy of every weight
                 for the step (2 P); FSDP all-gathers bf16 weights one block at a time (two blocks alive, the
                 prefetched one included) and holds one block's gradients in bf16 and float32 for the
                 reduce-scatter, plus the DiT's own (non-block) weights in bf16
    frozen       the tokenizer's weights, float32 (the policy moves its tokenizer to the GPU), counted by its
                 kind on a ``meta``-device build; no text encoder (T5 is never loaded for training, its
                 embeddings are cached; MiniLM runs on the CPU)

Saved activations, per sample, of sawam's fused DiT forward (:mod:`sawam.models.fast_dit`) with
``L`` tokens, ``Lt`` text tokens, ``T`` latent frames, width ``D = H * Dh`` (``H`` heads), MLP width ``M``,
in the compute dtype ``c`` (bf16 under autocast) or float32 ``f`` (what the forward casts up: LayerNorm
outputs under autocast, the RMS-normalised and rotated queries and keys, softmax statistics). Per block,
without checkpointing (:func:`block_activations`)::

    residual stream at the 3 norms            3 L D c      sublayer outputs at the 3 gates   3 L D c
    LayerNorm outputs                         3 L D f      modulated sublayer inputs         3 L D c
    self-attn: QKV 3 L D c; Q,K RMS-normalised, half-swapped 4 L D f; rotated Q,K 2 L D c; out L D c
               (under autocast also the float32 copy of Q,K the RMS norm reads, 2 L D f)
    cross-attn: Q normalised 2 L D f; Q, out 2 L D c; text K,V 2 Lt D c, K 1 Lt D f + 1 Lt D c
    MLP: GELU input and output                2 L M c
    norm / softmax statistics                 (6 + 5 H) L f + H Lt f

The attention output is the out-projection's input (one storage: the kernels lay it out token-major). In
float32 that is ``26 L D + 2 L M + 4 Lt D`` values a block. Shared by all blocks (:func:`shared_activations`):
the patch-embed input, the time embedding, the AdaLN-LoRA modulations (``9 T D`` a block, per frame), the text
projection, the final layer and the loss. Independent of the batch (:func:`constant_activations`): the weight
copies the fused forward concatenates (QKV, cross K/V, the LoRA stacks), the RoPE tables and the learnable
position embedding. With per-block activation checkpointing a block keeps only its input (``L D c``) and one
block at a time recomputes its activations in the backward, next to its gradient temporaries
(:func:`backward_temporaries`, an estimate: the gradients of the MLP's hidden and of a few ``L D`` tensors).
Diffusers' own forward (``Denoiser.reference_dit``) runs the AdaLN-LoRA per token and saves more
(:func:`reference_block_activations`); ``forward="reference"`` plans for it. tests/train/test_memory.py counts
the bytes autograd actually saves on the CPU (float32) against both.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import DiTConfig, SAWAMConfig, TokenizerConfig
from ..models.slot_encoder import clips_per_sample
from ..models.tokenizers.registry import tokenizer_class

GiB = 2 ** 30
DTYPE_BYTES = {"float32": 4, "bfloat16": 2}
# what the GPU cannot give the step: the CUDA context, NCCL and cuBLAS workspaces, and the caching allocator's
# fragmentation, as a share of the card
RESERVED_BYTES = 3 * GiB
FRAGMENTATION = 0.10


@dataclass(frozen=True)
class DiTShape:
    """The sizes the activation formulas read: ``tokens`` L, ``text_tokens`` Lt, ``frames`` T, ``hidden`` D,
    ``heads`` H, ``mlp`` M, ``context`` (text_embed_dim), ``text_in`` (the projection's input width, or None),
    ``lora`` r, ``patch_in`` (in_channels * patch volume), ``latents`` (C*T*h*w of one sample), ``layers``."""

    tokens: int
    text_tokens: int
    frames: int
    hidden: int
    heads: int
    mlp: int
    context: int
    text_in: int | None
    lora: int
    patch_in: int
    latents: int
    layers: int
    learnable_pos: bool

    @classmethod
    def from_config(cls, cfg: SAWAMConfig) -> "DiTShape":
        d, frames = cfg.dit, len(cfg.layout())
        h, w = cfg.latent_hw
        proj = d.text_in_dim if d.text_in_dim not in (None, d.text_embed_dim) else None
        return cls(tokens=cfg.dit_tokens, text_tokens=cfg.text.max_tokens, frames=frames // d.patch_size[0],
                   hidden=d.hidden_size, heads=d.num_heads, mlp=int(d.hidden_size * d.mlp_ratio),
                   context=d.text_embed_dim, text_in=proj, lora=d.adaln_lora_dim,
                   patch_in=d.in_channels * math.prod(d.patch_size), latents=d.out_channels * frames * h * w,
                   layers=d.num_layers, learnable_pos=d.learnable_pos_embed)


# ----------------------------------------------------------------------------------------- parameters
def block_parameters(dit: DiTConfig) -> int:
    """One transformer block: 3 AdaLN-LoRA (D r + r 3D), self-attention 4 D^2, cross-attention 2 D^2 + 2 D dt,
    the MLP 2 D M, four RMS-norm weights (Dh each); no biases."""
    d, r, dt, m = dit.hidden_size, dit.adaln_lora_dim, dit.text_embed_dim, int(dit.hidden_size * dit.mlp_ratio)
    return 3 * 4 * d * r + 4 * d * d + 2 * d * d + 2 * d * dt + 2 * d * m + 4 * dit.head_dim


def dit_parameters(dit: DiTConfig) -> int:
    """Every parameter of the DiT as sawam builds it (no padding-mask channel): the blocks, the patch embedding,
    the time embedding (D^2 + 3 D^2 + D), the output AdaLN-LoRA and head, the text projection and the learnable
    position embedding when configured. The 2B: 1,956,405,248."""
    d, p = dit.hidden_size, math.prod(dit.patch_size)
    outside = d * dit.in_channels * p + 4 * d * d + d + 3 * d * dit.adaln_lora_dim + d * dit.out_channels * p
    if dit.text_in_dim not in (None, dit.text_embed_dim):
        outside += dit.text_in_dim * dit.text_embed_dim + dit.text_embed_dim
    if dit.learnable_pos_embed:
        outside += d * sum(m // q for m, q in zip(dit.max_size, dit.patch_size))
    return dit.num_layers * block_parameters(dit) + outside


def tokenizer_parameters(tokenizer: TokenizerConfig) -> int:
    """The frozen tokenizer's parameters, by its kind (exact: its architecture built on ``meta``)."""
    return tokenizer_class(tokenizer.kind).parameter_count(tokenizer)


# ----------------------------------------------------------------------------------------- activations
def block_activations(s: DiTShape, c: int) -> int:
    """Bytes one block saves for its backward, per sample, without checkpointing (module docstring); ``c``:
    the compute dtype's bytes (4 float32, 2 bf16 under autocast)."""
    f = 4
    L, Lt, D, M, H = s.tokens, s.text_tokens, s.hidden, s.mlp, s.heads
    upcast = 2 * L * D * f if c != f else 0  # autocast: the float32 copy of Q,K the RMS norm reads
    k_upcast = Lt * D * f if c != f else 0
    residual = 3 * L * D * c + 3 * L * D * f + 3 * L * D * c + 3 * L * D * c  # norms' inputs/outputs, inputs, gates
    self_attn = 3 * L * D * c + 4 * L * D * f + 2 * L * D * c + L * D * c + upcast
    cross_attn = 2 * L * D * f + 2 * L * D * c + 2 * Lt * D * c + Lt * D * (f + c) + k_upcast
    mlp = 2 * L * M * c
    stats = (6 + 5 * H) * L * f + H * Lt * f
    return residual + self_attn + cross_attn + mlp + stats


def reference_block_activations(s: DiTShape, c: int) -> int:
    """As :func:`block_activations` for diffusers' own forward (``Denoiser.reference_dit``, what a sharded DiT runs
    without the fused one): the AdaLN-LoRA runs per token, so each of the 3 norms saves its SiLU output, the
    LoRA hidden (L r), ``1 + scale``, the 3 L D modulation (through the gate) besides the norm's input, output and
    the modulated input; the attention saves Q, K raw and normalised, the rotated Q, K, V copies and the output;
    ``39 L D + 2 L M + 4 Lt D + 3 L r`` values a block in float32."""
    f = 4
    L, Lt, D, M, H, r = s.tokens, s.text_tokens, s.hidden, s.mlp, s.heads, s.lora
    norms = 3 * (L * D * (c + c + f + c + c + 3 * c) + L * r * c)
    self_attn = 2 * L * D * c + 2 * L * D * f + 3 * L * D * c + L * D * c + L * D * c
    cross_attn = L * D * (c + f + c + c + c) + 4 * Lt * D * c
    mlp = 2 * L * M * c + L * D * c
    stats = (6 + 5 * H) * L * f + H * Lt * f
    return norms + self_attn + cross_attn + mlp + stats


def block_input(s: DiTShape, c: int) -> int:
    """Bytes a checkpointed block keeps per sample: its input, ``L D`` in the compute dtype."""
    return s.tokens * s.hidden * c


def shared_activations(s: DiTShape, c: int) -> int:
    """Bytes per sample saved outside the blocks: patch-embed input, time embedding (6 T D), the AdaLN-LoRA
    hidden ((3n+1) T r) and modulations (9 n T D + 2 T D), the text (input, projection), the final layer
    (3 L D) and the loss (2 latent-sized float32 tensors)."""
    f = 4
    L, T, D, n = s.tokens, s.frames, s.hidden, s.layers
    text = s.text_tokens * ((s.text_in + 2 * s.context) if s.text_in else s.context) * c
    modulation = (6 * T * D + (3 * n + 1) * T * s.lora + (9 * n + 2) * T * D) * c
    final = 2 * L * D * c + L * D * f + 2 * L * f
    return L * s.patch_in * c + modulation + text + final + 2 * s.latents * f


def reference_shared_activations(s: DiTShape, c: int, checkpointing: bool) -> int:
    """:func:`shared_activations` for diffusers' forward: the per-token embedded timestep (L D), the final layer
    (5 L D + L r), the time embedding (4 T D), the text, the loss and the learnable position embedding, which
    diffusers builds for every sample (L D + 2 L); checkpointed blocks also keep the per-token ``temb`` (3 L D)
    and the position embedding (L D) they are called with."""
    f = 4
    L, T, D = s.tokens, s.frames, s.hidden
    text = s.text_tokens * ((s.text_in + 2 * s.context) if s.text_in else s.context) * c
    per_token = L * D * c + (3 * L * D * c if checkpointing else 0)
    final = 4 * L * D * c + L * D * f + L * s.lora * c + 2 * L * f
    position = (L * D + 2 * L) * f + (L * D * c if checkpointing else 0) if s.learnable_pos else 0
    return L * s.patch_in * c + 4 * T * D * c + per_token + text + final + position + 2 * s.latents * f


def reference_constant_activations(s: DiTShape) -> int:
    """Batch-independent bytes of diffusers' forward: the two float32 RoPE tables (it reads the weights
    themselves, no concatenated copies)."""
    return 2 * s.tokens * (s.hidden // s.heads) * 4


def constant_activations(s: DiTShape, c: int, blocks: int, checkpointing: bool = False) -> int:
    """Bytes saved independently of the batch: the weight copies the fused forward concatenates in ``blocks``
    blocks (QKV 3 D^2; cross K/V 2 D dt, saved only when the text is projected, so needs a gradient) and for
    the LoRA stacks, the RoPE tables (float32: two ``L Dh`` tables and, per block, two ``2 L Dh`` products with
    the norm weights) and the learnable position embedding (with checkpointing also its ``L D`` sum, an input
    every checkpointed block keeps)."""
    f = 4
    L, D, n, r = s.tokens, s.hidden, s.layers, s.lora
    dh = D // s.heads
    per_block = (3 * D * D + (2 * D * s.context if s.text_in else 0)) * c + 4 * L * dh * f
    lora = ((3 * n + 1) * r * D + 9 * n * r * D) * c
    position = (L * D + 2 * L) * f + (L * D * c if checkpointing else 0) if s.learnable_pos else 0
    return blocks * per_block + lora + 2 * L * dh * f + position


def backward_temporaries(s: DiTShape, c: int) -> int:
    """Per sample, an estimate of one block's gradient temporaries in its backward: the MLP hidden's gradient
    in and out (2 L M) and four ``L D`` gradients (the residual stream and the sublayer being differentiated)."""
    return 2 * s.tokens * s.mlp * c + 4 * s.tokens * s.hidden * 4


@dataclass(frozen=True)
class Activations:
    """Activation bytes of one training forward: ``per_sample`` (saved to the end of the forward), ``constant``
    (independent of the batch), ``recompute_per_sample`` / ``recompute_constant`` (what a checkpointed
    block recomputes in the backward, alive one block at a time; 0 without checkpointing) and
    ``backward_per_sample`` (gradient temporaries of one block)."""

    per_sample: int
    constant: int
    recompute_per_sample: int
    recompute_constant: int
    backward_per_sample: int

    def saved(self, batch: int) -> int:
        """Bytes saved for the backward at the end of the forward of ``batch`` samples."""
        return batch * self.per_sample + self.constant

    def peak(self, batch: int) -> int:
        """The peak during the backward: saved, plus one block's recompute and gradient temporaries."""
        return (self.saved(batch) + batch * (self.recompute_per_sample + self.backward_per_sample)
                + self.recompute_constant)


FORWARDS = ("fused", "reference")


def activations(s: DiTShape, c: int, checkpointing: bool, forward: str = "fused") -> Activations:
    """The activation bytes of the forward + loss with shape ``s`` in compute dtype bytes ``c``; ``forward``:
    sawam's fused DiT forward or diffusers' own (``"reference"``)."""
    if forward not in FORWARDS:
        raise ValueError(f"forward must be one of {FORWARDS}, got {forward!r}")
    if forward == "reference":
        return _reference_activations(s, c, checkpointing)
    shared = shared_activations(s, c)
    if not checkpointing:
        return Activations(s.layers * block_activations(s, c) + shared, constant_activations(s, c, s.layers), 0, 0,
                           backward_temporaries(s, c))
    stored = constant_activations(s, c, 0, checkpointing=True)
    return Activations(s.layers * block_input(s, c) + shared, stored, block_activations(s, c),
                       constant_activations(s, c, 1, checkpointing=True) - stored, backward_temporaries(s, c))


def _reference_activations(s: DiTShape, c: int, checkpointing: bool) -> Activations:
    shared, const = reference_shared_activations(s, c, checkpointing), reference_constant_activations(s)
    block = reference_block_activations(s, c)
    if not checkpointing:
        return Activations(s.layers * block + shared, const, 0, 0, backward_temporaries(s, c))
    return Activations(s.layers * block_input(s, c) + shared, const, block, 0, backward_temporaries(s, c))


# ----------------------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class Static:
    """Bytes per GPU that do not depend on the micro-batch (module docstring)."""

    weights: int
    gradients: int
    optimizer: int
    compute_copies: int
    frozen: int

    @property
    def total(self) -> int:
        return self.weights + self.gradients + self.optimizer + self.compute_copies + self.frozen


def static_memory(cfg: SAWAMConfig, gpus: int) -> Static:
    """Weights, gradients, AdamW state, bf16 compute copies and frozen modules per GPU for ``gpus`` ranks
    under ``cfg.train.strategy`` (one GPU trains unwrapped)."""
    p, t = dit_parameters(cfg.dit), cfg.train
    sharded = gpus > 1 and t.strategy == "fsdp"
    share = gpus if sharded else 1
    grads = 4 * p // share + (4 * p if gpus > 1 and not sharded else 0)  # DDP's all-reduce buckets
    if sharded:
        blk = block_parameters(cfg.dit)
        pd = DTYPE_BYTES[t.fsdp_param_dtype]
        copies = 2 * blk * pd + blk * (pd + DTYPE_BYTES[t.fsdp_reduce_dtype]) + (p - cfg.dit.num_layers * blk) * pd
    else:
        copies = 2 * p if t.bf16 else 0  # autocast's cached bf16 cast of every weight
    frozen = 4 * tokenizer_parameters(cfg.tokenizer)
    moments = 12 if t.ema_decay else 8  # AdamW's two float32 moments, and the weight average (sawam.train.ema)
    return Static(weights=4 * p // share, gradients=grads, optimizer=moments * p // share, compute_copies=copies,
                  frozen=frozen)


def vae_encode_per_sample(cfg: SAWAMConfig) -> int:
    """Estimated bytes of a no-grad tokenizer encode per sample (validation from pixels): the clips of
    ``cfg.tokenizer.mode`` at the policy's image size, by the tokenizer kind's own estimate."""
    h, w = cfg.policy.image_size
    clips, frames = clips_per_sample(cfg)
    return tokenizer_class(cfg.tokenizer.kind).encode_bytes(cfg.tokenizer, clips, frames, h, w)


def divisors(n: int) -> list[int]:
    return [k for k in range(1, n + 1) if n % k == 0]


def grad_accum_for(batch_size: int, micro_batch: int, world: int) -> int:
    """``batch_size / (micro_batch * world)``: the accumulation steps that keep the global batch exactly;
    a ValueError naming the numbers (and the micro-batches that would work) when it is not an integer."""
    if micro_batch <= 0 or world <= 0:
        raise ValueError(f"train.micro_batch and the world size must be positive, got {micro_batch}, {world}")
    if batch_size % (micro_batch * world):
        fits = divisors(batch_size // world) if batch_size % world == 0 else []
        hint = (f"micro-batches that divide it on {world} GPU(s): {', '.join(map(str, fits))}" if fits else
                f"{batch_size} is not divisible by {world} GPUs at all: choose another train.batch_size or --gpus")
        raise ValueError(f"train.batch_size {batch_size} cannot be met exactly with train.micro_batch "
                         f"{micro_batch} on {world} GPU(s): {batch_size} / ({micro_batch} x {world}) is not an "
                         f"integer; {hint}")
    return batch_size // (micro_batch * world)


@dataclass(frozen=True)
class Plan:
    """The memory plan of ``cfg`` on ``gpus`` GPUs of ``gpu_bytes``: ``static`` per GPU, ``train`` activations
    (with the config's checkpointing), ``other`` (with the other choice, for comparison), ``max_fit``: the
    largest micro-batch that fits (0: none), ``micro_batch`` / ``grad_accum``: the largest that fits and meets
    ``train.batch_size`` exactly, ``peak`` at it; ``forward``: the DiT forward planned for."""

    cfg: SAWAMConfig
    gpus: int
    gpu_bytes: int
    static: Static
    train: Activations
    other: Activations
    vae_per_sample: int
    max_fit: int
    micro_batch: int
    grad_accum: int
    forward: str = "fused"

    @property
    def usable(self) -> int:
        return usable_bytes(self.gpu_bytes)

    def peak(self, batch: int) -> int:
        return self.static.total + max(self.train.peak(batch), batch * self.vae_per_sample)


def usable_bytes(gpu_bytes: int) -> int:
    """What a step may use of a card of ``gpu_bytes``: less the reserve and the fragmentation margin."""
    return int(gpu_bytes * (1 - FRAGMENTATION)) - RESERVED_BYTES


def plan(cfg: SAWAMConfig, gpus: int, gpu_bytes: int, forward: str = "fused") -> Plan:
    """The micro-batch per GPU and accumulation that fit ``gpu_bytes`` and keep ``cfg.train.batch_size``
    (compute dtype bf16 with ``train.bf16``, as on a GPU; ``forward``: the DiT forward that runs, as
    :func:`activations`); a ValueError naming the numbers when the global batch does not split over ``gpus``
    or not even one sample fits."""
    t = cfg.train
    if gpus <= 0:
        raise ValueError(f"--gpus must be positive, got {gpus}")
    if t.batch_size % gpus:
        raise ValueError(f"train.batch_size {t.batch_size} does not split over {gpus} GPUs")
    s, c = DiTShape.from_config(cfg), DTYPE_BYTES["bfloat16" if t.bf16 else "float32"]
    train = activations(s, c, t.grad_checkpointing, forward)
    other = activations(s, c, not t.grad_checkpointing, forward)
    static = static_memory(cfg, gpus)
    vae = vae_encode_per_sample(cfg)
    room = usable_bytes(gpu_bytes) - static.total
    per_rank = t.batch_size // gpus
    fits = [b for b in range(1, per_rank + 1) if max(train.peak(b), b * vae) <= room]
    max_fit = fits[-1] if fits else 0
    usable = [b for b in divisors(per_rank) if b <= max_fit]
    if not usable:
        raise ValueError(f"{cfg.name}: not one sample per GPU fits {gpu_bytes / GiB:.0f} GiB: weights, gradients "
                         f"and optimizer take {static.total / GiB:.1f} GiB of {usable_bytes(gpu_bytes) / GiB:.1f} "
                         f"usable, one sample's activations {train.peak(1) / GiB:.2f} GiB (more GPUs shard the "
                         "state with train.strategy=fsdp; train.grad_checkpointing=true saves activations)")
    micro = usable[-1]
    return Plan(cfg, gpus, gpu_bytes, static, train, other, vae, max_fit, micro,
                grad_accum_for(t.batch_size, micro, gpus), forward)


def resolve_micro_batch(cfg: SAWAMConfig, world: int, gpu_bytes: int | None, forward: str = "fused"
                        ) -> tuple[int, int]:
    """``(micro_batch, grad_accum)`` per GPU a run of ``world`` ranks trains with: ``train.micro_batch`` None
    keeps ``train.grad_accum``; an int sets the accumulation from it; ``"auto"`` asks :func:`plan` for the
    card's ``gpu_bytes`` (None, no GPU: the whole per-rank batch at once) and the DiT ``forward`` that runs."""
    t = cfg.train
    if t.micro_batch is None:
        return t.batch_size // (t.grad_accum * world), t.grad_accum
    if t.micro_batch == "auto":
        if gpu_bytes is None:
            return t.batch_size // world, grad_accum_for(t.batch_size, t.batch_size // world, world)
        p = plan(cfg, world, gpu_bytes, forward)
        return p.micro_batch, p.grad_accum
    return t.micro_batch, grad_accum_for(t.batch_size, t.micro_batch, world)


def _row(label: str, n: float, note: str = "") -> str:
    return f"  {label:<40s}{n / GiB:8.2f} GiB" + (f"  {note}" if note else "")


def report(p: Plan) -> str:
    """``sawam plan``'s text: the parts per GPU, the activations per sample, the micro-batch and accumulation."""
    t, cfg, s = p.cfg.train, p.cfg, p.static
    sharded = p.gpus > 1 and t.strategy == "fsdp"
    shard = f"/ {p.gpus}, FSDP shards" if sharded else ("+ DDP buckets" if p.gpus > 1 else "")
    ck, nock = (p.train, p.other) if t.grad_checkpointing else (p.other, p.train)
    shape = DiTShape.from_config(cfg)
    strategy = t.strategy if p.gpus > 1 else "one GPU, unwrapped"
    b = p.micro_batch
    return "\n".join([
        f"plan: {cfg.name} on {p.gpus} x {p.gpu_bytes / GiB:.0f} GiB ({strategy}; compute "
        f"{'bf16 autocast' if t.bf16 else 'float32'}; "
        f"{'sawam' + chr(39) + 's fused' if p.forward == 'fused' else 'diffusers' + chr(39) + ' own'} DiT forward)",
        f"  DiT {dit_parameters(cfg.dit):,} parameters, {cfg.dit.num_layers} blocks, {shape.tokens:,} tokens and "
        f"{shape.text_tokens} text tokens a sample",
        _row("weights (float32 master)", s.weights, shard.replace("+ DDP buckets", "")),
        _row("gradients (float32)", s.gradients, shard),
        _row("AdamW moments (2 x float32)" + (" + weight average" if cfg.train.ema_decay else ""), s.optimizer,
             shard.replace("+ DDP buckets", "")),
        _row("bf16 compute copies of the weights", s.compute_copies,
             "all-gathered blocks" if sharded else "autocast's cast cache"),
        _row(f"frozen tokenizer ({cfg.tokenizer.kind}, float32)", s.frozen, "no text encoder on the GPU"),
        _row("static per GPU", s.total),
        _row("activations/sample, no checkpointing", nock.per_sample),
        _row("activations/sample, per-block checkpoint", ck.per_sample,
             f"+ {ck.recompute_per_sample / GiB:.2f} GiB/sample while a block recomputes"),
        _row("backward temporaries/sample (estimate)", p.train.backward_per_sample),
        _row("batch-independent (weight copies, RoPE)", p.train.constant + p.train.recompute_constant),
        _row("validation encode/sample (estimate)", p.vae_per_sample),
        _row("usable per GPU", p.usable, f"less {RESERVED_BYTES / GiB:.0f} GiB reserve and "
             f"{FRAGMENTATION:.0%} fragmentation"),
        f"  largest micro-batch that fits: {p.max_fit} per GPU (train.grad_checkpointing="
        f"{str(t.grad_checkpointing).lower()})",
        f"  micro-batch {b} x grad_accum {p.grad_accum} x {p.gpus} GPU(s) = global batch {b * p.grad_accum * p.gpus} "
        f"(train.batch_size {t.batch_size}); peak {p.peak(b) / GiB:.1f} GiB per GPU",
        f"  train.micro_batch=auto picks this on such a card; --set train.micro_batch={b} fixes it",
    ])


__all__ = ["Activations", "DiTShape", "GiB", "Plan", "Static", "activations", "block_activations",
           "block_parameters", "dit_parameters", "grad_accum_for", "plan", "report", "resolve_micro_batch",
           "static_memory", "tokenizer_parameters", "usable_bytes"]
