"""Performance tools: DiT FLOPs from the config, matmul peaks, timing helpers, and the straightforward
inference path that ``SAWAMPolicy.predict_chunk`` is measured against (benchmarks/, BENCHMARKS.md).

FLOPs (:func:`dit_forward_flops`) count the matmul work of one forward of diffusers'
``CosmosTransformer3DModel`` as sawam runs it (no padding-mask channel, per-frame timesteps), with
``L`` tokens per sample (``T_slots * (h/ph) * (w/pw)``), ``Lt`` text tokens, width ``d = heads * head_dim``,
MLP width ``m = mlp_ratio * d``, AdaLN-LoRA rank ``r``, text width ``dt`` (``text_embed_dim``) and input
text width ``di`` (``text_in_dim``). A multiply-add is 2 FLOPs; per sample:

    patch embed          2 L (C_in pt ph pw) d
    time embedding       2 T (d d + d 3d)                 (one row per latent frame)
    text projection      2 Lt di dt                       (only with text_in_dim)
    per block (x num_layers):
      AdaLN-LoRA x3      3 * 2 T (d r + r 3d)             (per latent frame, as sawam's fused forward and the
                                                           original Cosmos code run it; diffusers' own forward,
                                                           ``modulation="token"``, repeats it for every token:
                                                           L/T times the work, here and in the final layer)
      self-attn proj     2 L d 3d + 2 L d d               (QKV, out)
      self-attn          2 * 2 L L d                      (QK^T and A V over all heads)
      cross-attn proj    2 L d d + 2 Lt dt 2d + 2 L d d   (Q, KV from the text, out)
      cross-attn         2 * 2 L Lt d
      MLP                2 * 2 L d m
    final layer          2 T (d r + r 2d) + 2 L d (C_out pt ph pw)

Norms, RoPE, activations and the elementwise preconditioning are not counted (memory-bound, as in
``torch.utils.flop_counter.FlopCounterMode``, which tests/test_perf_flops.py checks this against: equal
for the fused and for diffusers' forward, and for a forward + backward). A training
step counts the forward plus a backward of twice the forward (weight and input gradients), less the input
gradients of the layers that read the inputs (patch embed, the timestep MLP's first layer, the text
projection, or without one the cross-attention K/V): model FLOPs, so recomputation under gradient
checkpointing is not counted.
"""
from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from .config import DiTConfig, SAWAMConfig
from .diffusion import karras_sigmas, sample_2ab
from .observation import Observation

# ----------------------------------------------------------------------------------------- FLOP counting


@dataclass(frozen=True)
class DiTFlops:
    """FLOPs of one DiT forward over ``batch`` samples, by part (see the module docstring)."""

    tokens: int
    text_tokens: int
    batch: int
    patch_embed: float
    time_embed: float
    text_proj: float
    adaln: float
    self_attn_proj: float
    self_attn: float
    cross_attn_proj: float
    cross_attn: float
    mlp: float
    final: float
    no_input_grad: float = 0.0  # forward matmuls whose input needs no gradient (first layers, text path)

    @property
    def attention(self) -> float:
        """The attention kernels proper (scores and weighted sums, self + cross): the part quadratic in tokens."""
        return self.self_attn + self.cross_attn

    @property
    def linear(self) -> float:
        return self.total - self.attention

    @property
    def total(self) -> float:
        return (self.patch_embed + self.time_embed + self.text_proj + self.adaln + self.self_attn_proj
                + self.self_attn + self.cross_attn_proj + self.cross_attn + self.mlp + self.final)

    @property
    def attention_share(self) -> float:
        return self.attention / self.total

    @property
    def training_step(self) -> float:
        """Model FLOPs of one training step on these samples: the forward and a backward of twice the
        forward, less the input gradients nobody needs (module docstring)."""
        return 3.0 * self.total - self.no_input_grad

    def as_dict(self) -> dict[str, float]:
        return {**asdict(self), "attention": self.attention, "linear": self.linear, "total": self.total,
                "attention_share": self.attention_share}


def dit_tokens(dit: DiTConfig, frames: int, latent_hw: tuple[int, int]) -> int:
    """Tokens per sample: ``frames/pt * (h/ph) * (w/pw)`` (:meth:`~sawam.config.DiTConfig.tokens`)."""
    return dit.tokens(frames, latent_hw)


MODULATIONS = ("frame", "token")


def dit_forward_flops(dit: DiTConfig, frames: int, latent_hw: tuple[int, int], text_tokens: int,
                      batch: int = 1, modulation: str = "frame") -> DiTFlops:
    """FLOPs of one forward of the DiT ``dit`` on ``batch`` sequences of ``frames`` latent frames of
    ``latent_hw`` with ``text_tokens`` text positions (module docstring for the formula).

    ``modulation``: ``"frame"`` (sawam's fused forward, :mod:`sawam.models.fast_dit`: the AdaLN-LoRA
    MLPs once per latent frame) or ``"token"`` (diffusers' own forward, ``Denoiser.reference_dit``:
    once per token)."""
    if modulation not in MODULATIONS:
        raise ValueError(f"modulation must be one of {MODULATIONS}, got {modulation!r}")
    L, Lt, B = dit_tokens(dit, frames, latent_hw), int(text_tokens), int(batch)
    d, r, n = dit.hidden_size, dit.adaln_lora_dim, dit.num_layers
    m = int(d * dit.mlp_ratio)
    dt = dit.text_embed_dim
    p = math.prod(dit.patch_size)
    T = frames // dit.patch_size[0]  # the time embedding runs once per latent frame (timesteps B,1,T,1,1)
    mod_rows = T if modulation == "frame" else L  # rows the modulation MLPs run on
    f = dict(
        patch_embed=2 * L * dit.in_channels * p * d,
        time_embed=2 * T * (d * d + d * 3 * d),
        text_proj=2 * Lt * dit.text_in_dim * dt if dit.text_in_dim not in (None, dt) else 0,
        adaln=n * 3 * 2 * mod_rows * (d * r + r * 3 * d),
        self_attn_proj=n * (2 * L * d * 3 * d + 2 * L * d * d),
        self_attn=n * 2 * 2 * L * L * d,
        cross_attn_proj=n * (2 * L * d * d + 2 * Lt * dt * 2 * d + 2 * L * d * d),
        cross_attn=n * 2 * 2 * L * Lt * d,
        mlp=n * 2 * 2 * L * d * m,
        final=2 * mod_rows * (d * r + r * 2 * d) + 2 * L * d * dit.out_channels * p,
    )
    text_path = f["text_proj"] if f["text_proj"] else n * 2 * Lt * dt * 2 * d  # projection, else cross K/V
    f["no_input_grad"] = f["patch_embed"] + 2 * T * d * d + text_path
    return DiTFlops(tokens=L, text_tokens=Lt, batch=B, **{k: float(v * B) for k, v in f.items()})


def policy_dit_flops(cfg: SAWAMConfig, batch: int = 1, modulation: str = "frame") -> DiTFlops:
    """One DiT forward of a policy with config ``cfg``: every slot of its layout, its latent size and
    ``cfg.text.max_tokens`` text positions (``modulation``: as :func:`dit_forward_flops`)."""
    return dit_forward_flops(cfg.dit, len(cfg.layout()), cfg.latent_hw, cfg.text.max_tokens, batch, modulation)


def count_flops(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[int, Any]:
    """``(FLOPs counted by torch.utils.flop_counter.FlopCounterMode, fn's result)`` for one call."""
    with FlopCounterMode(display=False) as counter:
        out = fn(*args, **kwargs)
    return counter.get_total_flops(), out


# ----------------------------------------------------------------------------------------- timing


def sync(device: torch.device | str | None = None) -> None:
    """Wait for queued kernels (CUDA); a no-op on CPU."""
    dev = torch.device(device) if device is not None else None
    if (dev is None or dev.type == "cuda") and torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize(dev)


def median(xs: Iterable[float]) -> float:
    return float(statistics.median(list(xs)))


def interleaved(cases: Mapping[str, Callable[[], Any]], repeats: int, warmup: int = 1,
                device: torch.device | str | None = None) -> dict[str, list[float]]:
    """Seconds per call of each case, ``repeats`` times, round-robin (the order rotates every repeat), so
    a shared machine's load falls on every case alike and ratios of medians compare like with like.
    ``warmup`` untimed rounds first."""
    names = list(cases)
    for _ in range(warmup):
        for name in names:
            cases[name]()
    sync(device)
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        k = r % len(names)
        for name in names[k:] + names[:k]:
            sync(device)
            t0 = time.perf_counter()
            cases[name]()
            sync(device)
            times[name].append(time.perf_counter() - t0)
    return times


def matmul_peak(dtype: torch.dtype = torch.float32, n: int = 2048, device: torch.device | str = "cpu",
                repeats: int = 5, warmup: int = 2) -> float:
    """Measured dense matmul throughput (FLOP/s, median of ``repeats``) of ``n x n @ n x n`` in ``dtype``:
    the practical peak this machine reaches in this run, for model FLOP utilisation."""
    g = torch.Generator(device="cpu").manual_seed(0)
    a = torch.randn(n, n, generator=g).to(device, dtype)
    b = torch.randn(n, n, generator=g).to(device, dtype)
    times = interleaved({"mm": lambda: torch.mm(a, b)}, repeats, warmup, device)["mm"]
    return 2.0 * n ** 3 / median(times)


class ModuleTimer:
    """Wall time spent inside the forwards of named modules, accumulated over calls::

        with ModuleTimer({"dit": policy.denoiser}) as t:
            policy.predict_chunk(obs)
        t.seconds["dit"]

    Hooks synchronise CUDA around each forward (exact attribution, slightly slower); nested calls of
    the same module count once.
    """

    def __init__(self, modules: Mapping[str, torch.nn.Module], device: torch.device | str | None = None) -> None:
        self.modules, self.device = dict(modules), device
        self.seconds = {name: 0.0 for name in self.modules}
        self.calls = {name: 0 for name in self.modules}
        self._handles: list[Any] = []
        self._start: dict[str, list[float]] = {name: [] for name in self.modules}

    def reset(self) -> None:
        self.seconds = {name: 0.0 for name in self.modules}
        self.calls = {name: 0 for name in self.modules}

    def __enter__(self) -> "ModuleTimer":
        for name, module in self.modules.items():
            self._handles.append(module.register_forward_pre_hook(self._pre(name)))
            self._handles.append(module.register_forward_hook(self._post(name)))
        return self

    def __exit__(self, *exc: Any) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()

    def _pre(self, name: str):
        def hook(module, args):
            sync(self.device)
            self._start[name].append(time.perf_counter())
        return hook

    def _post(self, name: str):
        def hook(module, args, output):
            sync(self.device)
            t0 = self._start[name].pop()
            if not self._start[name]:  # outermost call only
                self.seconds[name] += time.perf_counter() - t0
                self.calls[name] += 1
        return hook


# ----------------------------------------------------------------------------------------- reference path


@torch.inference_mode()
def _straightforward_predict_chunk(policy, obs: Mapping[str, Any], *, seed: int | None = None,
                                   num_steps: int | None = None, crop: bool | None = None,
                                   return_future: bool = True, channels_last: bool | None = None) -> dict[str, Any]:
    """Reference for benchmarks and tests, not a user option: ``predict_chunk`` the straightforward way,
    as Cosmos-Policy runs inference by default. Every call encodes the WHOLE slot sequence (the future
    image slots filled with copies of the current images, the vector slots and the blank frame with black
    placeholder images) and, with ``return_future``, decodes the future RGB/depth. Nothing is cached.

    Same sampler, noise draws and DiT inputs on the conditioning slots as ``policy.predict_chunk``, so the
    actions agree exactly in fp32 (the denoised slots start from noise; in ``sequence`` mode the causal
    prefix of the full clip is the prefix encoded alone). ``channels_last``: the VAE input layout (None:
    the policy's own choice, so only what is computed differs; False: contiguous, as Cosmos does). Only the
    policy's public surface is used: ``input_transform``, ``encoder``, ``text``, ``pack_sequence``,
    ``noise_stream``, ``autocast``, ``chunk_outputs``.
    """
    policy.eval()
    pc, lay, cfg, enc, dev = policy.cfg.policy, policy.layout, policy.cfg.diffusion, policy.encoder, policy.device
    obs = Observation.from_mapping(obs, meta=policy.metadata, resize=True)
    inputs = policy.input_transform
    pix = inputs.pixels(obs, crop=policy.cfg.train.augment if crop is None else crop, device=dev)
    b = obs.batch_size
    proprio = inputs.proprio(obs.proprio, device=dev)
    text = policy.text(list(obs.instruction), dev)
    black = torch.full((b, 3, *pc.image_size), policy.cfg.tokenizer.blank_value, device=dev)
    # what Cosmos-Policy feeds the VAE for each slot at inference: every slot's frame given, none left out
    frames = {s.name: pix[f"{s.kind.value}/{s.camera}"] if s.is_image else black for s in lay.slots}
    raw = enc.encode_sequence(frames, channels_last=enc.vae_channels_last(dev) if channels_last is None
                              else channels_last)
    cond = policy.pack_sequence(raw, {"proprio": proprio})
    cond_frames = ~lay.target_frames(dev)
    noise = torch.randn(cond.shape, generator=policy.noise_stream(seed)).to(dev)
    x = torch.where(cond_frames.view(1, 1, -1, 1, 1), cond, cfg.sigma_max * noise)

    def denoise(x_t: torch.Tensor, sigma: float) -> torch.Tensor:
        return policy.denoiser(x_t, torch.full((b,), sigma, device=dev), cond, cond_frames, text)

    sigmas = karras_sigmas(num_steps or cfg.num_steps, cfg.sigma_min, cfg.sigma_max, cfg.rho)
    with policy.autocast():
        x0 = sample_2ab(denoise, x, sigmas)
    return policy.chunk_outputs(x0, raw, return_future)

__all__ = ["MODULATIONS", "DiTFlops", "ModuleTimer", "count_flops", "dit_forward_flops", "dit_tokens",
           "interleaved", "matmul_peak", "median", "policy_dit_flops", "sync"]
