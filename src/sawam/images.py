"""Pixel-side conversions between user images and the tokenizer's [-1,1] range, and the crop warp (torch only).

    rgb uint8 ``B,3,H,W`` (or ``B,H,W,3``)  <->  float ``B,3,H,W`` in [-1,1]
    depth metres ``B,H,W``: resized with nearest neighbour so holes never blend into valid depth

The crop warp (:class:`Warp`, :func:`apply_rgb`, :func:`apply_depth`): a crop of ``scale**2`` of the image area
(aspect ratio kept) at ``offset_y/x``, rotated by ``angle`` degrees about its centre, resampled straight to
``out_size`` -- crop, rotation and resize are ONE warp (one resampling, less blur than three). Output pixels whose
source lies outside the image are black (RGB) / holes (depth, 0). The geometry is in normalised image
coordinates, so cameras of different resolutions (and a depth map and its RGB image) get the same crop of the
scene. :func:`center_crop` is the test-time view (the centred 90% crop, no rotation, resized): the view a
policy trained with augmentation (``sawam.data.augment`` draws the random warps) must be evaluated on.

Shapes: ``apply_rgb(img N,3,H,W | 3,H,W uint8) -> N,3,h,w | 3,h,w uint8``;
``apply_depth(depth N,H,W | H,W float) -> N,h,w | h,w float`` (same dtype), ``(h, w) = out_size``; every tensor
the warp makes (grid, masks, indices) is made on the input's device.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Self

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


# ---------------------------------------------------------------------------------------------- crop warp
@dataclass(frozen=True)
class Warp:
    """One crop warp. ``offset_y/x`` in [0,1] place the crop (0 top/left, 0.5 centred); ``scale`` is its side as
    a fraction of the image side (sqrt(area)); ``angle`` in degrees."""

    scale: float = math.sqrt(0.9)
    offset_y: float = 0.5
    offset_x: float = 0.5
    angle: float = 0.0

    @classmethod
    def center(cls, area: float = 0.9) -> Self:
        """The test-time view: centred crop of ``area``, no rotation (and, in a subclass, no colour change)."""
        return cls(scale=math.sqrt(area))

    def colour(self, x: torch.Tensor) -> torch.Tensor:
        """``N,3,h,w`` float in [0,1] after the warp -> the same, before rounding to uint8: unchanged here
        (``sawam.data.augment.AugmentParams`` adds its colour jitter)."""
        return x


def warp_grid(warp: Warp, in_hw: tuple[int, int], out_hw: tuple[int, int],
              device: torch.device | str | None = None) -> torch.Tensor:
    """``1,h,w,2`` float64 sampling grid (x, y) in the input's normalised coordinates (align_corners=False), on
    ``device`` (None: the CPU): the device of the image it samples, so a CUDA image never meets a CPU grid."""
    (H, W), (h, w) = in_hw, out_hw
    s = warp.scale
    cy, cx = -1 + s + 2 * warp.offset_y * (1 - s), -1 + s + 2 * warp.offset_x * (1 - s)
    v = (torch.arange(h, dtype=torch.float64, device=device) * 2 + 1) / h - 1
    u = (torch.arange(w, dtype=torch.float64, device=device) * 2 + 1) / w - 1
    dv, du = torch.meshgrid(v * s * H / 2, u * s * W / 2, indexing="ij")  # offsets from the centre, in pixels
    a = math.radians(warp.angle)
    dx, dy = math.cos(a) * du - math.sin(a) * dv, math.sin(a) * du + math.cos(a) * dv
    return torch.stack([cx + dx / (W / 2), cy + dy / (H / 2)], dim=-1).unsqueeze(0)


def _batched(x: torch.Tensor, ndim: int, what: str) -> tuple[torch.Tensor, bool]:
    """``x`` with a leading batch dimension (added when it has ``ndim - 1`` dims, then True)."""
    if x.ndim == ndim - 1:
        return x.unsqueeze(0), True
    if x.ndim != ndim:
        raise ValueError(f"{what}: expected {ndim}-D (or {ndim - 1}-D) input, got shape {tuple(x.shape)}")
    return x, False


def apply_rgb(img: torch.Tensor, warp: Warp, out_size: tuple[int, int]) -> torch.Tensor:
    """``N,3,H,W`` (or ``3,H,W``) uint8 -> same layout at ``out_size``, uint8: the warp (bilinear), then
    ``warp.colour`` on the [0,1] floats, then rounding."""
    x, single = _batched(img, 4, "rgb")
    if x.dtype != torch.uint8 or x.shape[1] != 3:
        raise TypeError(f"rgb: expected N,3,H,W uint8, got {tuple(x.shape)} {x.dtype}")
    H, W = x.shape[-2:]
    h, w = map(int, out_size)
    f = x.to(torch.float32) / 255.0
    # downscale first (antialiased) so the warp samples at ~1:1 and does not alias
    ph, pw = min(H, round(h / warp.scale)), min(W, round(w / warp.scale))
    if (ph, pw) != (H, W):
        f = F.interpolate(f, size=(ph, pw), mode="bilinear", antialias=True, align_corners=False)
    grid = warp_grid(warp, (H, W), (h, w), f.device).to(f.dtype).expand(f.shape[0], -1, -1, -1)
    f = F.grid_sample(f, grid, mode="bilinear", padding_mode="zeros", align_corners=False).clamp(0.0, 1.0)
    out = (warp.colour(f) * 255.0).round().to(torch.uint8)
    return out[0] if single else out


def apply_depth(depth: torch.Tensor, warp: Warp, out_size: tuple[int, int]) -> torch.Tensor:
    """``N,H,W`` (or ``H,W``) float metres -> same layout at ``out_size``: the warp of :func:`apply_rgb` with
    nearest-neighbour sampling from the full-resolution map (a hole, 0 or NaN, stays a hole and never blends
    with valid depth); out-of-image pixels are holes (0). No colour change."""
    d, single = _batched(depth, 3, "depth")
    if not d.is_floating_point():
        raise TypeError(f"depth: expected float metres, got {d.dtype}")
    N, H, W = d.shape
    grid = warp_grid(warp, (H, W), tuple(map(int, out_size)), d.device)[0]
    col = torch.floor((grid[..., 0] + 1) / 2 * W).long()
    row = torch.floor((grid[..., 1] + 1) / 2 * H).long()
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    flat = (row.clamp(0, H - 1) * W + col.clamp(0, W - 1)).reshape(-1)
    out = d.reshape(N, H * W)[:, flat].reshape(N, *row.shape)
    out = torch.where(inside, out, out.new_zeros(()))
    return out[0] if single else out


def center_crop(x: torch.Tensor, out_size: tuple[int, int] | None = None, area: float = 0.9) -> torch.Tensor:
    """Test-time view: the centred crop of ``area`` resized to ``out_size`` (default: the input size).

    uint8 input is RGB (``N,3,H,W`` / ``3,H,W``, bilinear); floating input is depth (``N,H,W`` / ``H,W``,
    nearest). The same warp as training with the crop centred, no rotation and no colour change."""
    out_size = tuple(out_size) if out_size is not None else tuple(x.shape[-2:])
    warp = Warp.center(area)
    return apply_rgb(x, warp, out_size) if x.dtype == torch.uint8 else apply_depth(x, warp, out_size)
