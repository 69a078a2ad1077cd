"""The Wan2.1 VAE tokenizer (``kind="wan2.1"``): diffusers' ``AutoencoderKLWan``, 16 latent channels, 8x spatial,
4x temporal; the shape contracts are :mod:`sawam.models.tokenizers.base`'s.

Normalisation uses the published Wan2.1 per-channel constants of the vae config. Besides a diffusers folder it
loads an original Wan2.1 ``.pth`` (:meth:`WanTokenizer.from_original`), and every causal conv takes an exact 2-D
shortcut on a lone first frame (:func:`enable_first_frame_fast_path`), the path every image slot goes through.
"""
from __future__ import annotations

import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from diffusers import AutoencoderKLWan
from diffusers.loaders.single_file_utils import convert_wan_vae_to_diffusers
from diffusers.models.autoencoders.autoencoder_kl_wan import WanCausalConv3d

from sawam.config import TokenizerConfig

from ..checkpoint_io import cast_floats, load_strict, read_config_kwargs, read_torch_checkpoint
from .base import AutoencoderTokenizer, PathLike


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


class WanTokenizer(AutoencoderTokenizer):
    """Frozen Wan2.1 VAE: ``latent_channels`` = ``z_dim`` 16, ``spatial_factor`` 8, ``temporal_factor`` 4."""

    kind = "wan2.1"
    vae_class = AutoencoderKLWan
    fingerprint_kind = False  # the fingerprints recorded before kinds existed stay valid

    @classmethod
    def check_vae(cls, config: Mapping[str, Any]) -> None:
        if config.get("patch_size") is not None or config.get("is_residual") or config.get("in_channels", 3) != 3 \
                or config.get("out_channels", 3) != 3:
            raise ValueError("only the Wan2.1 layout is supported (RGB in/out, patch_size None, is_residual False)")
        if sum(bool(t) for t in config["temperal_downsample"]) != 2:
            raise ValueError(f"temperal_downsample must downsample time 4x (diffusers encodes 4-frame chunks), got "
                             f"{list(config['temperal_downsample'])}")
        z = config["z_dim"]
        if config.get("latents_mean") is None or len(config["latents_mean"]) != z \
                or len(config.get("latents_std") or ()) != z:
            raise ValueError(f"latents_mean/latents_std must be {z} values each (std > 0)")

    @classmethod
    def factors(cls, config: Mapping[str, Any]) -> tuple[int, int, int]:
        return int(config["z_dim"]), 2 ** (len(config["dim_mult"]) - 1), 4

    # diffusers encodes a clip causally in chunks of up to 4 frames; per frame of a chunk its first stage holds
    # about 10 full-resolution maps of base_dim channels (measured with live-tensor accounting, tests)
    ENCODE_CHUNK_FRAMES = 4
    ENCODE_FEATURE_MAPS = 10

    @classmethod
    def encode_bytes(cls, cfg: TokenizerConfig, clips: int, frames: int, height: int, width: int) -> int:
        """The input clips and ``ENCODE_FEATURE_MAPS`` first-stage maps per frame of one chunk, float32."""
        pixels = height * width
        maps = cls.ENCODE_FEATURE_MAPS * cfg.vae.base_dim * pixels * min(frames, cls.ENCODE_CHUNK_FRAMES)
        return 4 * clips * (3 * frames * pixels + maps)

    @property
    def z_dim(self) -> int:
        return self.latent_channels

    def prepare(self, vae: torch.nn.Module) -> torch.nn.Module:
        return enable_first_frame_fast_path(vae)

    @classmethod
    def build(cls, cfg: TokenizerConfig) -> "WanTokenizer":
        """As :meth:`AutoencoderTokenizer.build`, and a ``.pth``/``.pt`` file -> :meth:`from_original` with
        ``cfg.vae`` as its architecture; the loaded architecture must agree with ``cfg.vae`` (z_dim, dim_mult,
        base_dim)."""
        kwargs = cfg.vae.to_diffusers_kwargs()
        if cfg.weights is None:
            return cls.from_config(kwargs, sigma_data=cfg.sigma_data, seed=cfg.seed)
        path = Path(cfg.weights)
        if path.is_dir():
            tok = cls.from_pretrained(path, sigma_data=cfg.sigma_data)
        elif path.suffix in (".pth", ".pt"):
            tok = cls.from_original(path, kwargs, sigma_data=cfg.sigma_data)
        else:
            raise FileNotFoundError(f"tokenizer weights {str(path)!r}: expected a diffusers folder or a Wan2.1 .pth "
                                    "file")
        got = {k: tok.vae.config[k] for k in ("z_dim", "dim_mult", "base_dim")}
        want = {k: kwargs[k] for k in got}
        if {k: list(v) if isinstance(v, (list, tuple)) else v for k, v in got.items()} != want:
            raise ValueError(f"tokenizer weights {str(path)!r} have architecture {got}, the config says {want}")
        return tok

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
