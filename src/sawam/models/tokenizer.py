"""Frozen Wan2.1 VAE tokenizer: a thin adapter over diffusers' ``AutoencoderKLWan``.

Shape contracts (pixels are float in [-1, 1]; latents are the normalised posterior MEAN; outputs are float32):
    encode_images    images   N,3,H,W    -> N,16,H/8,W/8        "independent": every image is a 1-frame clip
    encode_sequence  frames   B,S,3,H,W  -> B,16,1+S,H/8,W/8    "sequence" (Cosmos-Policy), see below
    encode_frames    frames   B,S,3,H,W  -> B,16,S,h,w ("independent") or B,16,1+S,h,w ("sequence")
    encode_clip      video    B,3,T,H,W  -> B,16,1+(T-1)/4,H/8,W/8   T must be 1+4k (else ValueError)
    decode_images    latents  N,16,h,w   -> N,3,8h,8w
    decode_clip      latents  B,16,t,h,w -> B,3,1+4(t-1),8h,8w
H and W must be divisible by 8. Normalisation: ``z = (mu - latents_mean) / latents_std * sigma_data`` with the
published Wan2.1 constants from the vae config (``denormalize`` is the exact inverse).

Sequence mode: the clip ``[blank, f1 x4, f2 x4, ..., fS x4]`` (each slot repeated 4 times, the temporal factor) is
encoded in ONE causal pass, so latent 0 is the blank frame and latent k is slot k. The blank frame is a constant
image of value ``blank_value``; the default -1.0 (black) is Cosmos-Policy's (its blank frame and the
placeholders of vector slots are all-zero uint8 images, i.e. -1 after scaling). The VAE is causal, so encoding only a prefix of the slots gives exactly the
latents of that prefix (at inference only the conditioning slots need encoding).

The tokenizer is always frozen: eval mode (``train()`` is a no-op), no parameter requires grad, and every method
runs under ``torch.no_grad()``. To train a VAE, train ``tokenizer.vae`` (an ``AutoencoderKLWan``) directly.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from diffusers import AutoencoderKLWan
from diffusers.loaders.single_file_utils import convert_wan_vae_to_diffusers
from diffusers.models.autoencoders.autoencoder_kl_wan import WanCausalConv3d

from sawam.devices import has_values
from sawam.io import read_json, write_json
from sawam.models.backbone import (
    cast_floats,
    load_strict,
    read_config_kwargs,
    read_torch_checkpoint,
    resolve_diffusers_folder,
)

PathLike = str | os.PathLike
MODES = ("independent", "sequence")
META_FILE = "sawam_tokenizer.json"  # written next to the VAE's config.json by save_pretrained (sigma_data)


def _first_frame_conv(self, x: torch.Tensor, cache_x: torch.Tensor | None = None) -> torch.Tensor:
    """``WanCausalConv3d.forward`` with an exact 2-D shortcut for a lone first frame.

    A causal 3-D conv pads time with ``k_t - 1`` zero frames before the first one, so on a 1-frame clip
    without a feature cache only the last temporal slice of the kernel meets data: the output is a 2-D
    conv with ``weight[:, :, -1]``. Same numbers (to float rounding), a third of the work, and 2-D kernels
    (measured here, base_dim 8 at 64x64, batch 16: forward+backward 11.7 s -> 5.7 s on 2 loaded cores).
    """
    kt = self.kernel_size[0]
    if x.shape[2] == 1 and cache_x is None and self._padding[4] == kt - 1:
        y = F.conv2d(F.pad(x[:, :, 0], self._padding[:4]), self.weight[:, :, -1], self.bias,
                     stride=self.stride[1:], dilation=self.dilation[1:])
        return y.unsqueeze(2)
    return WanCausalConv3d.forward(self, x, cache_x)


def enable_first_frame_fast_path(vae: AutoencoderKLWan) -> AutoencoderKLWan:
    """Route every causal conv of ``vae`` through :func:`_first_frame_conv` (idempotent; weights untouched)."""
    for module in vae.modules():
        if isinstance(module, WanCausalConv3d):
            module.forward = types.MethodType(_first_frame_conv, module)
    return vae


class WanTokenizer(torch.nn.Module):
    """Frozen Wan2.1 VAE: ``z_dim`` 16, ``spatial_factor`` 8, ``temporal_factor`` 4 (see module docstring)."""

    def __init__(self, vae: AutoencoderKLWan, sigma_data: float = 1.0) -> None:
        super().__init__()
        if not isinstance(vae, AutoencoderKLWan):
            raise TypeError(f"expected a diffusers AutoencoderKLWan, got {type(vae).__name__}")
        cfg = vae.config
        if cfg.patch_size is not None or cfg.is_residual or cfg.in_channels != 3 or cfg.out_channels != 3:
            raise ValueError("only the Wan2.1 layout is supported (RGB in/out, patch_size None, is_residual False)")
        if sum(bool(t) for t in cfg.temperal_downsample) != 2:
            raise ValueError(f"temperal_downsample must downsample time 4x (diffusers encodes 4-frame chunks), got "
                             f"{list(cfg.temperal_downsample)}")
        if not (isinstance(sigma_data, (int, float)) and math.isfinite(sigma_data) and sigma_data > 0):
            raise ValueError(f"sigma_data must be a positive finite number, got {sigma_data!r}")
        mean = torch.tensor(cfg.latents_mean, dtype=torch.float32)
        std = torch.tensor(cfg.latents_std, dtype=torch.float32)
        if mean.shape != (cfg.z_dim,) or std.shape != (cfg.z_dim,) or not bool((std > 0).all()):
            raise ValueError(f"latents_mean/latents_std must be {cfg.z_dim} values each (std > 0)")
        self.vae = enable_first_frame_fast_path(vae)
        self.z_dim = int(cfg.z_dim)
        self.spatial_factor = 2 ** (len(cfg.dim_mult) - 1)
        self.temporal_factor = 4
        self.sigma_data = float(sigma_data)
        self.register_buffer("latents_mean", mean, persistent=False)
        self.register_buffer("latents_std", std, persistent=False)
        vae.requires_grad_(False)
        super().train(False)

    # ------------------------------------------------------------------ module behaviour
    def train(self, mode: bool = True) -> "WanTokenizer":
        """Always stays in eval mode (the tokenizer is frozen)."""
        return super().train(False)

    def _apply(self, fn, recurse: bool = True):
        super()._apply(fn, recurse)
        self.latents_mean, self.latents_std = self.latents_mean.float(), self.latents_std.float()  # stay fp32
        return self

    @property
    def device(self) -> torch.device:
        return next(self.vae.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.vae.parameters()).dtype

    # ------------------------------------------------------------------ normalisation
    def _stats(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if x.ndim < 2 or x.shape[1] != self.z_dim:
            raise ValueError(f"latents need {self.z_dim} channels in dim 1, got shape {tuple(x.shape)}")
        shape = (1, self.z_dim) + (1,) * (x.ndim - 2)
        return self.latents_mean.to(x.device).view(shape), self.latents_std.to(x.device).view(shape)

    def normalize(self, mu: torch.Tensor) -> torch.Tensor:
        """Raw posterior mean (``N,16,...``) -> ``(mu - mean) / std * sigma_data``, float32."""
        mean, std = self._stats(mu)
        return (mu.float() - mean) / std * self.sigma_data

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        """Exact inverse of :meth:`normalize`, float32."""
        mean, std = self._stats(z)
        return z.float() / self.sigma_data * std + mean

    # ------------------------------------------------------------------ validation
    def _check_pixels(self, x: Any, layout: str, ndim: int, channel_dim: int) -> None:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"expected a tensor {layout}, got {type(x).__name__}")
        x = x.detach()
        if x.ndim != ndim:
            raise ValueError(f"expected {layout} ({ndim}-D), got shape {tuple(x.shape)}")
        if not x.is_floating_point():
            raise TypeError(f"expected floating-point pixels in [-1, 1] ({layout}), got {x.dtype}")
        if x.shape[channel_dim] != 3:
            raise ValueError(f"expected 3 (RGB) channels in {layout}, got {x.shape[channel_dim]} channels "
                             f"(shape {tuple(x.shape)})")
        if x.numel() == 0:
            raise ValueError(f"empty input {layout}: shape {tuple(x.shape)}")
        H, W = x.shape[-2:]
        f = self.spatial_factor
        if H % f or W % f:
            raise ValueError(f"H and W must be divisible by {f}; got H={H}, W={W}")
        if not has_values(x):  # the meta device: shapes only, nothing to check
            return
        # one device sync for the whole check: min/max propagate NaN, and any inf is an extreme
        lo, hi = torch.stack(torch.aminmax(x)).tolist()
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"pixels contain NaN or Inf values ({layout})")
        if lo < -1.001 or hi > 1.001:
            raise ValueError(f"pixel values must be in the expected range [-1, 1]; got min {lo:.4g}, max {hi:.4g} "
                             "(map uint8 images with x / 127.5 - 1)")

    def _check_latents(self, z: Any, layout: str, ndim: int) -> None:
        if not isinstance(z, torch.Tensor) or z.ndim != ndim or z.shape[1] != self.z_dim or z.numel() == 0:
            shape = tuple(z.shape) if isinstance(z, torch.Tensor) else type(z).__name__
            raise ValueError(f"expected latents {layout} with {self.z_dim} channels, got {shape}")
        if has_values(z) and not bool(torch.isfinite(z).all()):
            raise ValueError(f"latents contain NaN or Inf values ({layout})")

    def _check_frame_count(self, T: int) -> None:
        if T < 1 or (T - 1) % 4:
            lo = 1 + 4 * max(0, (T - 1) // 4)
            raise ValueError(f"clip has T={T} frames, but the Wan VAE encodes 1 + 4k frames (it would silently drop "
                             f"{max(0, T - lo)}); nearest valid frame counts: {lo} or {lo + 4}")

    # ------------------------------------------------------------------ encoding
    def _encode(self, clip: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            x = clip.to(device=self.device, dtype=self.dtype).clamp(-1.0, 1.0)
            posterior = self.vae.encode(x, return_dict=False)[0]
            return self.normalize(posterior.mean)

    def encode_clip(self, video: torch.Tensor) -> torch.Tensor:
        """``video B,3,T,H,W`` in [-1, 1], T = 1 + 4k -> ``B,16,1+k,H/8,W/8`` (one causal pass)."""
        self._check_pixels(video, "video B,3,T,H,W", 5, 1)
        self._check_frame_count(video.shape[2])
        return self._encode(video)

    def encode_images(self, images: torch.Tensor, chunk_size: int | None = None) -> torch.Tensor:
        """``images N,3,H,W`` in [-1, 1] -> ``N,16,H/8,W/8``; each image is its own 1-frame clip, all N in one
        VAE call (or in chunks of ``chunk_size`` to bound memory)."""
        self._check_pixels(images, "images N,3,H,W", 4, 1)
        clips = images.unsqueeze(2)
        parts = clips.split(chunk_size) if chunk_size else (clips,)
        return torch.cat([self._encode(c) for c in parts])[:, :, 0]

    def encode_sequence(self, frames: torch.Tensor, blank_value: float = -1.0) -> torch.Tensor:
        """``frames B,S,3,H,W`` in [-1, 1] -> ``B,16,1+S,H/8,W/8``: clip [blank, f1 x4, ..., fS x4] in one causal
        pass; latent 0 is the blank frame (constant ``blank_value``, default -1.0 = black), latent k slot k."""
        self._check_pixels(frames, "frames B,S,3,H,W", 5, 2)
        if not (isinstance(blank_value, (int, float)) and -1.0 <= blank_value <= 1.0):
            raise ValueError(f"blank_value must be a number in [-1, 1], got {blank_value!r}")
        B, S, _, H, W = frames.shape
        with torch.no_grad():
            slots = frames.to(device=self.device, dtype=self.dtype).transpose(1, 2)  # B,3,S,H,W
            slots = slots.repeat_interleave(self.temporal_factor, dim=2)
            blank = slots.new_full((B, 3, 1, H, W), float(blank_value))
            return self._encode(torch.cat([blank, slots], dim=2))

    def encode_frames(self, frames: torch.Tensor, mode: str = "sequence", blank_value: float = -1.0) -> torch.Tensor:
        """``frames B,S,3,H,W`` -> ``B,16,S,h,w`` ("independent") or ``B,16,1+S,h,w`` ("sequence")."""
        if mode == "sequence":
            return self.encode_sequence(frames, blank_value=blank_value)
        if mode != "independent":
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self._check_pixels(frames, "frames B,S,3,H,W", 5, 2)
        B, S = frames.shape[:2]
        return self.encode_images(frames.flatten(0, 1)).unflatten(0, (B, S)).transpose(1, 2)

    # ------------------------------------------------------------------ decoding
    def _decode(self, z: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            mu = self.denormalize(z).to(device=self.device, dtype=self.dtype)
            return self.vae.decode(mu, return_dict=False)[0].float()

    def decode_clip(self, latents: torch.Tensor) -> torch.Tensor:
        """``latents B,16,t,h,w`` (normalised) -> ``B,3,1+4(t-1),8h,8w`` in [-1, 1]."""
        self._check_latents(latents, "B,16,t,h,w", 5)
        return self._decode(latents)

    def decode_images(self, latents: torch.Tensor) -> torch.Tensor:
        """``latents N,16,h,w`` (normalised) -> ``N,3,8h,8w`` in [-1, 1]; each decoded as a 1-frame clip."""
        self._check_latents(latents, "N,16,h,w", 4)
        return self._decode(latents.unsqueeze(2))[:, :, 0]

    # ------------------------------------------------------------------ loading / saving
    @classmethod
    def from_pretrained(cls, path: PathLike, *, sigma_data: float | None = None,
                        torch_dtype: torch.dtype | None = None) -> "WanTokenizer":
        """A local diffusers VAE folder (config.json) or a pipeline folder with ``vae/``; never downloads.
        ``sigma_data`` None: the value saved by :meth:`save_pretrained`, else 1.0."""
        folder = resolve_diffusers_folder(path, "vae", "AutoencoderKLWan")
        try:
            vae = AutoencoderKLWan.from_pretrained(str(folder), local_files_only=True, torch_dtype=torch_dtype)
        except (OSError, ValueError, RuntimeError) as e:
            raise ValueError(f"{folder}: could not load AutoencoderKLWan: {e}") from e
        if sigma_data is None:
            meta = folder / META_FILE
            sigma_data = float(read_json(meta)["sigma_data"]) if meta.is_file() else 1.0
        return cls(vae, sigma_data=sigma_data)

    @classmethod
    def from_original(cls, pth_path: PathLike, config: Mapping[str, Any] | PathLike | None = None, *,
                      sigma_data: float = 1.0, dtype: torch.dtype = torch.float32) -> "WanTokenizer":
        """An original Wan2.1 ``.pth`` (flat state dict, or ``{"state_dict"|"model": ...}``), converted with
        diffusers' ``convert_wan_vae_to_diffusers`` and loaded strictly into ``AutoencoderKLWan(**config)``.

        ``config``: dict of diffusers kwargs, or a json / config folder holding them (None: the release config).
        Note diffusers' key mapping assumes the release decoder layout (num_res_blocks 2).
        """
        kwargs = read_config_kwargs(config) if config is not None else {}
        sd = convert_wan_vae_to_diffusers(read_torch_checkpoint(pth_path))
        try:
            with torch.device("meta"):
                vae = AutoencoderKLWan(**kwargs)
        except TypeError as e:
            raise ValueError(f"bad AutoencoderKLWan config: {e}") from e
        load_strict(vae, cast_floats(sd, dtype), pth_path)
        return cls(vae.eval(), sigma_data=sigma_data)

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | PathLike, *, sigma_data: float = 1.0,
                    seed: int | None = None) -> "WanTokenizer":
        """A randomly initialised VAE from diffusers kwargs (``seed`` makes the init reproducible)."""
        kwargs = read_config_kwargs(config)
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            vae = AutoencoderKLWan(**kwargs)
        return cls(vae, sigma_data=sigma_data)

    def save_pretrained(self, directory: PathLike) -> Path:
        """Write a diffusers VAE folder (config.json + safetensors) plus ``sawam_tokenizer.json`` (sigma_data)."""
        directory = Path(directory)
        self.vae.save_pretrained(str(directory), safe_serialization=True)
        write_json(directory / META_FILE, {"sigma_data": self.sigma_data, "fingerprint": self.fingerprint()})
        return directory

    def fingerprint(self) -> str:
        """16 hex chars of sha256 over the config, sigma_data and every weight (name, dtype, shape, bytes);
        stable across save/load; use it to key latent caches."""
        h = hashlib.sha256()
        cfg = {k: v for k, v in self.vae.config.items() if not k.startswith("_")}
        h.update(json.dumps({"config": cfg, "sigma_data": self.sigma_data}, sort_keys=True, default=list).encode())
        for name, t in sorted(self.vae.state_dict().items()):
            h.update(f"{name}|{t.dtype}|{tuple(t.shape)};".encode())
            h.update(t.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy())
        return h.hexdigest()[:16]


def build_tokenizer(cfg: Any) -> WanTokenizer:
    """The tokenizer a ``sawam.config.TokenizerConfig`` describes.

    ``cfg.weights``: None -> ``cfg.vae`` with seeded random weights; a folder -> :meth:`WanTokenizer.from_pretrained`;
    a ``.pth``/``.pt`` file -> :meth:`WanTokenizer.from_original` with ``cfg.vae`` as its architecture.
    The loaded architecture must agree with ``cfg.vae`` (z_dim, dim_mult, base_dim).
    """
    kwargs = cfg.vae.to_diffusers_kwargs()
    if cfg.weights is None:
        return WanTokenizer.from_config(kwargs, sigma_data=cfg.sigma_data, seed=cfg.seed)
    path = Path(cfg.weights)
    if path.is_dir():
        tok = WanTokenizer.from_pretrained(path, sigma_data=cfg.sigma_data)
    elif path.suffix in (".pth", ".pt"):
        tok = WanTokenizer.from_original(path, kwargs, sigma_data=cfg.sigma_data)
    else:
        raise FileNotFoundError(f"tokenizer weights {str(path)!r}: expected a diffusers folder or a Wan2.1 .pth file")
    got = {k: tok.vae.config[k] for k in ("z_dim", "dim_mult", "base_dim")}
    want = {k: kwargs[k] for k in got}
    if {k: list(v) if isinstance(v, (list, tuple)) else v for k, v in got.items()} != want:
        raise ValueError(f"tokenizer weights {str(path)!r} have architecture {got}, the config says {want}")
    return tok
