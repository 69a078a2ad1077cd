"""Pixel-side conversions between user images and the tokenizer's [-1,1] range (torch only).

    rgb uint8 ``B,3,H,W`` (or ``B,H,W,3``)  <->  float ``B,3,H,W`` in [-1,1]
    depth metres ``B,H,W``: resized with nearest neighbour so holes never blend into valid depth
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def as_tensor(x, what: str) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, torch.Tensor):
        return x
    raise TypeError(f"{what}: expected a numpy array or torch tensor, got {type(x).__name__}")


def rgb_channels_first(rgb: torch.Tensor, what: str) -> torch.Tensor:
    """``B,3,H,W`` or ``B,H,W,3`` uint8 -> ``B,3,H,W`` uint8, with a clear error otherwise."""
    if rgb.ndim != 4:
        raise ValueError(f"{what}: expected B,3,H,W uint8, got shape {tuple(rgb.shape)}")
    if rgb.shape[1] != 3 and rgb.shape[-1] == 3:
        rgb = rgb.permute(0, 3, 1, 2)
    if rgb.shape[1] != 3:
        raise ValueError(f"{what}: expected 3 colour channels (B,3,H,W), got shape {tuple(rgb.shape)}")
    if rgb.dtype != torch.uint8:
        raise TypeError(f"{what}: expected uint8 pixels in [0,255], got {rgb.dtype}")
    return rgb


def rgb_to_model(rgb: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """uint8 ``B,3,H,W`` -> float32 ``B,3,h,w`` in [-1,1], resized (antialiased bilinear) to ``size``."""
    x = rgb.to(torch.float32) / 127.5 - 1.0
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False).clamp(-1.0, 1.0)
    return x


def model_to_rgb(x: torch.Tensor) -> torch.Tensor:
    """float ``...,3,H,W`` in [-1,1] -> uint8, rounded."""
    return ((x.float().clamp(-1.0, 1.0) + 1.0) * 127.5).round().to(torch.uint8)


def resize_depth(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``B,H,W`` metres -> ``B,h,w`` by nearest neighbour (holes stay holes, no mixed pixels)."""
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth
    return F.interpolate(depth.unsqueeze(1), size=size, mode="nearest").squeeze(1)
