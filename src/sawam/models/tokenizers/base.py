"""The tokenizer protocol and the frozen diffusers-autoencoder tokenizer every implementation builds on.

Shape contracts (pixels are float in [-1, 1]; latents are the normalised posterior mode; outputs float32;
``C`` = ``latent_channels``, ``f`` = ``spatial_factor``, ``k`` = ``temporal_factor``):
    encode_images    images   N,3,H,W    -> N,C,H/f,W/f        every image a 1-frame clip ("independent")
    encode_sequence  frames   B,S,3,H,W  -> B,C,1+S,H/f,W/f    clip [blank, f1 x k, ..., fS x k] ("sequence")
    encode_clip      video    B,3,T,H,W  -> B,C,1+(T-1)/k,H/f,W/f   T must be 1 + k n (else ValueError)
    decode_images    latents  N,C,h,w    -> N,3,f h,f w
    decode_clip      latents  B,C,t,h,w  -> B,3,1+k(t-1),f h,f w
H and W must be divisible by ``f``. Normalisation: ``z = (mode - latents_mean) / latents_std * sigma_data`` with
the autoencoder config's constants: one per channel, or one per channel and latent frame (diffusers' Cosmos
pipeline; frame ``i`` of a clip takes the ``i``-th), or none (0 and 1); ``denormalize`` is the exact inverse.

Sequence mode needs a causal autoencoder: latent 0 is the blank frame (constant ``blank_value``, default -1.0,
Cosmos-Policy's black), latent ``i`` is slot ``i``, and encoding a prefix of the slots gives exactly that
prefix's latents.

A tokenizer is always frozen: eval mode (``train()`` is a no-op), no parameter requires grad, every method runs
under ``torch.no_grad()``. To train an autoencoder, train ``tokenizer.vae`` directly.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

import torch

from sawam.config import TokenizerConfig
from sawam.devices import has_values
from sawam.io import read_json, write_json

from ..checkpoint_io import read_config_kwargs, resolve_diffusers_folder

PathLike = str | os.PathLike
META_FILE = "sawam_tokenizer.json"  # written next to the autoencoder's config.json: kind, sigma_data, fingerprint
LEGACY_KIND = "wan2.1"  # a tokenizer folder saved before kinds existed holds the Wan2.1 VAE


@runtime_checkable
class Tokenizer(Protocol):
    """What the policy, the slot encoders, the latent cache and the analyses use of a tokenizer (module docstring).

    ``kind``: its key in :data:`sawam.models.tokenizers.registry.TOKENIZERS`, saved in ``sawam_tokenizer.json``;
    ``fingerprint()`` keys latent caches (stable across save / load); ``compile_targets()`` the modules
    ``SAWAMPolicy.compile(tokenizer=True)`` compiles."""

    kind: str
    latent_channels: int
    spatial_factor: int
    temporal_factor: int
    sigma_data: float

    @property
    def device(self) -> torch.device: ...

    def encode_images(self, images: torch.Tensor, chunk_size: int | None = None) -> torch.Tensor: ...

    def encode_sequence(self, frames: torch.Tensor, blank_value: float = -1.0) -> torch.Tensor: ...

    def encode_clip(self, video: torch.Tensor) -> torch.Tensor: ...

    def decode_images(self, latents: torch.Tensor) -> torch.Tensor: ...

    def decode_clip(self, latents: torch.Tensor) -> torch.Tensor: ...

    def fingerprint(self) -> str: ...

    def save_pretrained(self, directory: PathLike) -> Path: ...

    def compile_targets(self) -> list[torch.nn.Module]: ...


def read_meta(folder: PathLike) -> dict[str, Any]:
    """``sawam_tokenizer.json`` of a saved tokenizer folder ({} when there is none: a plain diffusers folder)."""
    meta = Path(folder) / META_FILE
    data = read_json(meta) if meta.is_file() else {}
    if not isinstance(data, dict):
        raise ValueError(f"{meta}: expected a JSON object (kind, sigma_data, fingerprint)")
    return data


def _check_sigma_data(sigma_data: Any) -> float:
    if not (isinstance(sigma_data, (int, float)) and math.isfinite(sigma_data) and sigma_data > 0):
        raise ValueError(f"sigma_data must be a positive finite number, got {sigma_data!r}")
    return float(sigma_data)


class AutoencoderTokenizer(torch.nn.Module):
    """A frozen diffusers video autoencoder behind :class:`Tokenizer` (module docstring).

    A subclass names its ``kind`` and diffusers class (``vae_class``), checks the autoencoder's config
    (:meth:`check_vae`) and gives its factors (:meth:`factors`); everything else is shared."""

    kind: ClassVar[str]
    vae_class: ClassVar[type]
    # the fingerprint hashes the kind too; False only for the Wan2.1 VAE, whose fingerprints (recorded in latent
    # caches) were computed before kinds existed
    fingerprint_kind: ClassVar[bool] = True

    def __init__(self, vae: torch.nn.Module, sigma_data: float = 1.0) -> None:
        super().__init__()
        if not isinstance(vae, self.vae_class):
            raise TypeError(f"expected a diffusers {self.vae_class.__name__}, got {type(vae).__name__}")
        self.check_vae(vae.config)
        self.sigma_data = _check_sigma_data(sigma_data)
        self.latent_channels, self.spatial_factor, self.temporal_factor = self.factors(vae.config)
        mean, std = self._latent_stats(vae.config)
        self.vae = self.prepare(vae)
        self.register_buffer("latents_mean", mean, persistent=False)
        self.register_buffer("latents_std", std, persistent=False)
        vae.requires_grad_(False)
        super().train(False)

    # ------------------------------------------------------------------ what a subclass gives
    @classmethod
    def check_vae(cls, config: Mapping[str, Any]) -> None:
        """Raise ValueError when the autoencoder's config is a layout this tokenizer does not support."""

    @classmethod
    def factors(cls, config: Mapping[str, Any]) -> tuple[int, int, int]:
        """``(latent_channels, spatial_factor, temporal_factor)`` of an autoencoder config."""
        raise NotImplementedError

    def prepare(self, vae: torch.nn.Module) -> torch.nn.Module:
        """The autoencoder as the tokenizer runs it (a subclass may install faster equivalent forwards)."""
        return vae

    @classmethod
    def encode_bytes(cls, cfg: TokenizerConfig, clips: int, frames: int, height: int, width: int) -> int:
        """Estimated peak bytes of a no-grad float32 encode of ``clips`` clips of ``frames`` frames at
        ``height x width`` (the memory planner's validation term, sawam.train.memory)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ planning, from the config alone
    @classmethod
    def parameter_count(cls, cfg: TokenizerConfig) -> int:
        """The parameters of the autoencoder ``cfg.architecture`` describes, counted on a ``meta``-device build
        (exact; nothing is allocated and no weights are read)."""
        with torch.device("meta"):
            vae = cls.vae_class(**cfg.architecture.to_diffusers_kwargs())
        return sum(p.numel() for p in vae.parameters())

    def compile_targets(self) -> list[torch.nn.Module]:
        """The modules ``torch.compile`` compiles in place (the encoder and the decoder)."""
        return [self.vae.encoder, self.vae.decoder]

    # ------------------------------------------------------------------ module behaviour
    def train(self, mode: bool = True) -> "AutoencoderTokenizer":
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
    def _latent_stats(self, config: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """``C`` (per channel) or ``C,F`` (per channel and latent frame) mean and std of ``config``."""
        c = self.latent_channels
        mean, std = config.get("latents_mean"), config.get("latents_std")
        if mean is None and std is None:
            return torch.zeros(c), torch.ones(c)
        mean = torch.tensor(mean, dtype=torch.float32)
        std = torch.tensor(std, dtype=torch.float32)
        if mean.ndim != 1 or mean.shape != std.shape or mean.numel() % c or not bool((std > 0).all()):
            raise ValueError(f"latents_mean/latents_std must be {c} values each, or a multiple of {c} (per channel "
                             f"and latent frame), std > 0; got {tuple(mean.shape)} and {tuple(std.shape)}")
        return (mean, std) if mean.numel() == c else (mean.view(c, -1), std.view(c, -1))

    def _stats(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.latent_channels
        if x.ndim < 2 or x.shape[1] != c:
            raise ValueError(f"latents need {c} channels in dim 1, got shape {tuple(x.shape)}")
        mean, std = self.latents_mean, self.latents_std
        if mean.ndim == 1 or x.ndim != 5:  # per channel, or an image: latent frame 0
            mean, std = (mean, std) if mean.ndim == 1 else (mean[:, 0], std[:, 0])
            shape = (1, c) + (1,) * (x.ndim - 2)
        else:
            t = x.shape[2]
            if t > mean.shape[1]:
                raise ValueError(f"latents have {t} frames; latents_mean/std hold {mean.shape[1]} per channel")
            mean, std = mean[:, :t], std[:, :t]
            shape = (1, c, t, 1, 1)
        return mean.to(x.device).reshape(shape), std.to(x.device).reshape(shape)

    def normalize(self, mu: torch.Tensor) -> torch.Tensor:
        """Raw posterior mode (``N,C,...``) -> ``(mu - mean) / std * sigma_data``, float32."""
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
        c = self.latent_channels
        if not isinstance(z, torch.Tensor) or z.ndim != ndim or z.shape[1] != c or z.numel() == 0:
            shape = tuple(z.shape) if isinstance(z, torch.Tensor) else type(z).__name__
            raise ValueError(f"expected latents {layout} with {c} channels, got {shape}")
        if has_values(z) and not bool(torch.isfinite(z).all()):
            raise ValueError(f"latents contain NaN or Inf values ({layout})")

    def _check_frame_count(self, T: int) -> None:
        k = self.temporal_factor
        if T < 1 or (T - 1) % k:
            lo = 1 + k * max(0, (T - 1) // k)
            raise ValueError(f"clip has T={T} frames, but the {self.kind} tokenizer encodes 1 + {k}n frames (it would "
                             f"silently drop {max(0, T - lo)}); nearest valid frame counts: {lo} or {lo + k}")

    # ------------------------------------------------------------------ encoding
    def _encode(self, clip: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            x = clip.to(device=self.device, dtype=self.dtype).clamp(-1.0, 1.0)
            posterior = self.vae.encode(x, return_dict=False)[0]
            return self.normalize(posterior.mode())

    def encode_clip(self, video: torch.Tensor) -> torch.Tensor:
        """``video B,3,T,H,W`` in [-1, 1], T = 1 + k n -> ``B,C,1+n,H/f,W/f`` (one causal pass)."""
        self._check_pixels(video, "video B,3,T,H,W", 5, 1)
        self._check_frame_count(video.shape[2])
        return self._encode(video)

    def encode_images(self, images: torch.Tensor, chunk_size: int | None = None) -> torch.Tensor:
        """``images N,3,H,W`` in [-1, 1] -> ``N,C,H/f,W/f``; each image is its own 1-frame clip, all N in one
        call (or in chunks of ``chunk_size`` to bound memory)."""
        self._check_pixels(images, "images N,3,H,W", 4, 1)
        clips = images.unsqueeze(2)
        parts = clips.split(chunk_size) if chunk_size else (clips,)
        return torch.cat([self._encode(c) for c in parts])[:, :, 0]

    def encode_sequence(self, frames: torch.Tensor, blank_value: float = -1.0) -> torch.Tensor:
        """``frames B,S,3,H,W`` in [-1, 1] -> ``B,C,1+S,H/f,W/f``: clip [blank, f1 x k, ..., fS x k] in one causal
        pass; latent 0 is the blank frame (constant ``blank_value``, default -1.0 = black), latent i slot i."""
        self._check_pixels(frames, "frames B,S,3,H,W", 5, 2)
        if not (isinstance(blank_value, (int, float)) and -1.0 <= blank_value <= 1.0):
            raise ValueError(f"blank_value must be a number in [-1, 1], got {blank_value!r}")
        B, S, _, H, W = frames.shape
        with torch.no_grad():
            slots = frames.to(device=self.device, dtype=self.dtype).transpose(1, 2)  # B,3,S,H,W
            slots = slots.repeat_interleave(self.temporal_factor, dim=2)
            blank = slots.new_full((B, 3, 1, H, W), float(blank_value))
            return self._encode(torch.cat([blank, slots], dim=2))

    # ------------------------------------------------------------------ decoding
    def _decode(self, z: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            mu = self.denormalize(z).to(device=self.device, dtype=self.dtype)
            # clamped to the pixel range (the Wan2.1 VAE clamps already; the Cosmos decoder does not)
            return self.vae.decode(mu, return_dict=False)[0].float().clamp(-1.0, 1.0)

    def decode_clip(self, latents: torch.Tensor) -> torch.Tensor:
        """``latents B,C,t,h,w`` (normalised) -> ``B,3,1+k(t-1),f h,f w`` in [-1, 1]."""
        self._check_latents(latents, "B,C,t,h,w", 5)
        return self._decode(latents)

    def decode_images(self, latents: torch.Tensor) -> torch.Tensor:
        """``latents N,C,h,w`` (normalised) -> ``N,3,f h,f w`` in [-1, 1]; each decoded as a 1-frame clip."""
        self._check_latents(latents, "N,C,h,w", 4)
        return self._decode(latents.unsqueeze(2))[:, :, 0]

    # ------------------------------------------------------------------ loading / saving
    @classmethod
    def from_pretrained(cls, path: PathLike, *, sigma_data: float | None = None,
                        torch_dtype: torch.dtype | None = None) -> "AutoencoderTokenizer":
        """A local diffusers folder of ``vae_class`` (config.json) or a pipeline folder with ``vae/``; never
        downloads. ``sigma_data`` None: the value saved by :meth:`save_pretrained`, else 1.0."""
        name = cls.vae_class.__name__
        folder = resolve_diffusers_folder(path, "vae", name)
        meta = read_meta(folder)
        saved = meta.get("kind", LEGACY_KIND)
        if meta and saved != cls.kind:
            raise ValueError(f"{folder / META_FILE}: a {saved!r} tokenizer, not {cls.kind!r}")
        try:
            vae = cls.vae_class.from_pretrained(str(folder), local_files_only=True, torch_dtype=torch_dtype)
        except (OSError, ValueError, RuntimeError) as e:
            raise ValueError(f"{folder}: could not load {name}: {e}") from e
        if sigma_data is None:
            sigma_data = float(meta.get("sigma_data", 1.0))
        return cls(vae, sigma_data=sigma_data)

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | PathLike, *, sigma_data: float = 1.0,
                    seed: int | None = None) -> "AutoencoderTokenizer":
        """A randomly initialised autoencoder from diffusers kwargs (``seed`` makes the init reproducible)."""
        kwargs = read_config_kwargs(config)
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            try:
                vae = cls.vae_class(**kwargs)
            except TypeError as e:
                raise ValueError(f"bad {cls.vae_class.__name__} config: {e}") from e
        return cls(vae, sigma_data=sigma_data)

    @classmethod
    def build(cls, cfg: TokenizerConfig) -> "AutoencoderTokenizer":
        """The tokenizer a :class:`~sawam.config.TokenizerConfig` of this kind describes: ``cfg.weights`` None ->
        ``cfg.architecture`` with seeded random weights; a folder -> :meth:`from_pretrained`, whose architecture
        must agree with ``cfg.architecture``."""
        kwargs = cfg.architecture.to_diffusers_kwargs()
        if cfg.weights is None:
            return cls.from_config(kwargs, sigma_data=cfg.sigma_data, seed=cfg.seed)
        path = Path(cfg.weights)
        if not path.is_dir():
            raise FileNotFoundError(f"tokenizer weights {str(path)!r}: expected a diffusers "
                                    f"{cls.vae_class.__name__} folder")
        tok = cls.from_pretrained(path, sigma_data=cfg.sigma_data)
        tok.check_architecture(kwargs, path)
        return tok

    def check_architecture(self, kwargs: Mapping[str, Any], source: Any) -> None:
        """ValueError when the loaded autoencoder's latent channels or factors differ from ``kwargs``'."""
        got = self.latent_channels, self.spatial_factor, self.temporal_factor
        want = self.factors(kwargs)
        if got != want:
            raise ValueError(f"tokenizer weights {str(source)!r} have (latent channels, spatial factor, temporal "
                             f"factor) {got}, the config says {want}")

    def save_pretrained(self, directory: PathLike) -> Path:
        """Write a diffusers folder (config.json + safetensors) plus ``sawam_tokenizer.json`` (kind, sigma_data,
        fingerprint)."""
        directory = Path(directory)
        self.vae.save_pretrained(str(directory), safe_serialization=True)
        write_json(directory / META_FILE, {"kind": self.kind, "sigma_data": self.sigma_data,
                                           "fingerprint": self.fingerprint()})
        return directory

    def fingerprint(self) -> str:
        """16 hex chars of sha256 over the config, sigma_data (and the kind, :attr:`fingerprint_kind`) and every
        weight (name, dtype, shape, bytes); stable across save/load; use it to key latent caches."""
        h = hashlib.sha256()
        cfg = {k: v for k, v in self.vae.config.items() if not k.startswith("_")}
        head: dict[str, Any] = {"config": cfg, "sigma_data": self.sigma_data}
        if self.fingerprint_kind:
            head["kind"] = self.kind
        h.update(json.dumps(head, sort_keys=True, default=list).encode())
        for name, t in sorted(self.vae.state_dict().items()):
            h.update(f"{name}|{t.dtype}|{tuple(t.shape)};".encode())
            h.update(t.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy())
        return h.hexdigest()[:16]
