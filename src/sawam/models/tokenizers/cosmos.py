"""NVIDIA's Cosmos tokenizer (``kind="cosmos"``): diffusers' ``AutoencoderKLCosmos``, a causal continuous video
autoencoder (Cosmos-1.0 CV8x8x8: 16 latent channels, 8x spatial, 8x temporal); the shape contracts are
:mod:`sawam.models.tokenizers.base`'s.

Its posterior is deterministic (the encoder output itself). ``latents_mean`` / ``latents_std`` of the released
config hold one value per channel and latent frame (diffusers' Cosmos pipeline slices the first ``t`` frames),
which the base normalisation reads as such; a config without them normalises with 0 and 1.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from diffusers import AutoencoderKLCosmos
from diffusers.models.autoencoders.autoencoder_kl_cosmos import CosmosDownsample3d, CosmosUpsample3d

from sawam.config import TokenizerConfig

from .base import AutoencoderTokenizer


class CosmosTokenizer(AutoencoderTokenizer):
    """Frozen Cosmos tokenizer: ``latent_channels``, ``spatial_compression_ratio``, ``temporal_compression_ratio``
    of its config."""

    kind = "cosmos"
    vae_class = AutoencoderKLCosmos

    @classmethod
    def check_vae(cls, config: Mapping[str, Any]) -> None:
        if config.get("in_channels", 3) != 3 or config.get("out_channels", 3) != 3:
            raise ValueError("only RGB Cosmos tokenizers are supported (in_channels = out_channels = 3)")

    def prepare(self, vae: torch.nn.Module) -> torch.nn.Module:
        """``vae``, checked to compress by its config's ratios and to decode back to the input size: diffusers
        places the down- and upsampling layers by its block counts, and a config with too few blocks (or, in the
        decoder, blocks placed otherwise) compresses less than its ratios say, or does not invert the encoder."""
        cfg, patch = vae.config, int(math.log2(vae.config.patch_size))
        want = {"spatial": int(math.log2(cfg.spatial_compression_ratio)) - patch,
                "temporal": int(math.log2(cfg.temporal_compression_ratio)) - patch}
        for part, layer, verb in ((vae.encoder, CosmosDownsample3d, "downsample"),
                                  (vae.decoder, CosmosUpsample3d, "upsample")):
            got = {axis: sum(bool(getattr(m, f"{axis}_{verb}")) for m in part.modules() if isinstance(m, layer))
                   for axis in want}
            if got != want:
                raise ValueError(f"AutoencoderKLCosmos config: its {verb} layers ({got}) do not give the compression "
                                 f"ratios {cfg.spatial_compression_ratio} (spatial), {cfg.temporal_compression_ratio} "
                                 f"(temporal) over patch_size {cfg.patch_size} (needs {want}); change the number of "
                                 "encoder_block_out_channels / decode_block_out_channels")
        return vae

    @classmethod
    def factors(cls, config: Mapping[str, Any]) -> tuple[int, int, int]:
        return (int(config["latent_channels"]), int(config["spatial_compression_ratio"]),
                int(config["temporal_compression_ratio"]))

    # the whole clip is encoded at once, its first frame repeated patch_size times; the Haar patching's
    # full-resolution intermediates, about 7 copies of that input, are the peak (measured, tests). Attention is
    # counted as a fused kernel holds it (linear in tokens, as on a GPU); the CPU's math attention holds more.
    ENCODE_INPUT_COPIES = 7

    @classmethod
    def encode_bytes(cls, cfg: TokenizerConfig, clips: int, frames: int, height: int, width: int) -> int:
        """``ENCODE_INPUT_COPIES`` float32 copies of the patched input (``frames + patch_size - 1`` frames)."""
        return 4 * cls.ENCODE_INPUT_COPIES * clips * 3 * (frames + cfg.cosmos.patch_size - 1) * height * width
