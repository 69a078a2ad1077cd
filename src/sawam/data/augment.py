"""Training-time image augmentation as Cosmos-Policy does it, in plain torch ops (no torchvision).

One :class:`AugmentParams` is drawn per training sample and applied to ALL its images (every camera,
current and future, RGB and depth), so the views stay consistent with each other:

* geometry: a random crop of ``area`` (0.9) of the image, aspect ratio kept (a square crop of a square
  image), at a random position, rotated by a random angle in +-5 degrees about the crop centre, resampled
  straight to ``out_size``. Crop, rotation and resize are ONE warp (one resampling, less blur than three);
  output pixels whose source lies outside the original image are black (RGB) / holes (depth, 0).
* colour (RGB only): brightness 0.7-1.3, contrast 0.6-1.4, saturation 0.5-1.5, hue +-0.05, applied in a
  random order (as torchvision's ColorJitter). Every op maps black to black, so black frames stay black.
* depth: the same warp with nearest-neighbour sampling (a hole, 0 or NaN, stays a hole and never blends
  with valid depth; pixels from outside the image become 0), no colour change.

Geometry is defined in normalised image coordinates, so cameras of different resolutions (and a depth
map and its RGB image) get the same crop of the scene. Test time: :func:`center_crop` (the centred 90%
crop, no rotation, no jitter, resized to ``out_size``) -- the view a policy trained with augmentation
must be evaluated on.

Shapes: ``apply_rgb(img N,3,H,W | 3,H,W uint8) -> N,3,h,w | 3,h,w uint8``;
``apply_depth(depth N,H,W | H,W float) -> N,h,w | h,w float`` (same dtype), ``(h, w) = out_size``.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..images import model_to_rgb, resize_depth, rgb_to_model

VERSION = 1  # bump when the maths below changes: latent caches built with another version are refused
_GRAY = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class AugmentParams:
    """One draw. ``offset_y/x`` in [0,1] place the crop (0 top/left, 0.5 centred); ``scale`` is its side as
    a fraction of the image side (sqrt(area)); ``angle`` in degrees; jitter factors are 1 / 0 for none."""

    scale: float = math.sqrt(0.9)
    offset_y: float = 0.5
    offset_x: float = 0.5
    angle: float = 0.0
    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0
    order: tuple[int, ...] = (0, 1, 2, 3)  # brightness, contrast, saturation, hue

    @classmethod
    def center(cls, area: float = 0.9) -> "AugmentParams":
        """The test-time view: centred crop of ``area``, no rotation, no colour change."""
        return cls(scale=math.sqrt(area))

    @property
    def has_jitter(self) -> bool:
        return (self.brightness, self.contrast, self.saturation, self.hue) != (1.0, 1.0, 1.0, 0.0)


def draw_params(generator: torch.Generator | None = None, *, area: float = 0.9, max_angle: float = 5.0,
                brightness: tuple[float, float] = (0.7, 1.3), contrast: tuple[float, float] = (0.6, 1.4),
                saturation: tuple[float, float] = (0.5, 1.5), hue: float = 0.05) -> AugmentParams:
    """One random draw (Cosmos-Policy's ranges by default) from a ``torch.Generator``."""
    u = torch.rand(7, generator=generator, dtype=torch.float64).tolist()
    order = tuple(torch.randperm(4, generator=generator).tolist())
    lerp = lambda r, x: r[0] + (r[1] - r[0]) * x
    return AugmentParams(scale=math.sqrt(area), offset_y=u[0], offset_x=u[1], angle=(2 * u[2] - 1) * max_angle,
                         brightness=lerp(brightness, u[3]), contrast=lerp(contrast, u[4]),
                         saturation=lerp(saturation, u[5]), hue=(2 * u[6] - 1) * hue, order=order)


def seeded_generator(*keys: int | str) -> torch.Generator:
    """A generator seeded by a stable hash of ``keys`` (e.g. seed, episode, draw), the same in every process."""
    digest = hashlib.sha256("/".join(map(str, keys)).encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") >> 1)


# ---------------------------------------------------------------------------------------------- geometry
def _grid(p: AugmentParams, in_hw: tuple[int, int], out_hw: tuple[int, int]) -> torch.Tensor:
    """``1,h,w,2`` sampling grid (x, y) in the input's normalised coordinates (align_corners=False)."""
    (H, W), (h, w) = in_hw, out_hw
    s = p.scale
    cy, cx = -1 + s + 2 * p.offset_y * (1 - s), -1 + s + 2 * p.offset_x * (1 - s)
    v = (torch.arange(h, dtype=torch.float64) * 2 + 1) / h - 1
    u = (torch.arange(w, dtype=torch.float64) * 2 + 1) / w - 1
    dv, du = torch.meshgrid(v * s * H / 2, u * s * W / 2, indexing="ij")  # offsets from the centre, in pixels
    a = math.radians(p.angle)
    dx, dy = math.cos(a) * du - math.sin(a) * dv, math.sin(a) * du + math.cos(a) * dv
    return torch.stack([cx + dx / (W / 2), cy + dy / (H / 2)], dim=-1).unsqueeze(0)


def _batched(x: torch.Tensor, ndim: int, what: str) -> tuple[torch.Tensor, bool]:
    if x.ndim == ndim - 1:
        return x.unsqueeze(0), True
    if x.ndim != ndim:
        raise ValueError(f"{what}: expected {ndim}-D (or {ndim - 1}-D) input, got shape {tuple(x.shape)}")
    return x, False


def apply_rgb(img: torch.Tensor, params: AugmentParams, out_size: tuple[int, int]) -> torch.Tensor:
    """``N,3,H,W`` (or ``3,H,W``) uint8 -> same layout at ``out_size``, uint8: warp (bilinear) then jitter."""
    x, single = _batched(img, 4, "rgb")
    if x.dtype != torch.uint8 or x.shape[1] != 3:
        raise TypeError(f"rgb: expected N,3,H,W uint8, got {tuple(x.shape)} {x.dtype}")
    H, W = x.shape[-2:]
    h, w = map(int, out_size)
    f = x.to(torch.float32) / 255.0
    # downscale first (antialiased) so the warp samples at ~1:1 and does not alias
    ph, pw = min(H, round(h / params.scale)), min(W, round(w / params.scale))
    if (ph, pw) != (H, W):
        f = F.interpolate(f, size=(ph, pw), mode="bilinear", antialias=True, align_corners=False)
    grid = _grid(params, (H, W), (h, w)).to(f.dtype).expand(f.shape[0], -1, -1, -1)
    f = F.grid_sample(f, grid, mode="bilinear", padding_mode="zeros", align_corners=False).clamp(0.0, 1.0)
    if params.has_jitter:
        f = color_jitter(f, params)
    out = (f * 255.0).round().to(torch.uint8)
    return out[0] if single else out


def apply_depth(depth: torch.Tensor, params: AugmentParams, out_size: tuple[int, int]) -> torch.Tensor:
    """``N,H,W`` (or ``H,W``) float metres -> same layout at ``out_size``: the warp of :func:`apply_rgb` with
    nearest-neighbour sampling from the full-resolution map; out-of-image pixels are holes (0)."""
    d, single = _batched(depth, 3, "depth")
    if not d.is_floating_point():
        raise TypeError(f"depth: expected float metres, got {d.dtype}")
    N, H, W = d.shape
    grid = _grid(params, (H, W), tuple(map(int, out_size)))[0]
    col = torch.floor((grid[..., 0] + 1) / 2 * W).long()
    row = torch.floor((grid[..., 1] + 1) / 2 * H).long()
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    flat = (row.clamp(0, H - 1) * W + col.clamp(0, W - 1)).reshape(-1)
    out = d.reshape(N, H * W)[:, flat].reshape(N, *row.shape)
    out = torch.where(inside, out, torch.zeros((), dtype=d.dtype))
    return out[0] if single else out


def center_crop(x: torch.Tensor, out_size: tuple[int, int] | None = None, area: float = 0.9) -> torch.Tensor:
    """Test-time view: the centred crop of ``area`` resized to ``out_size`` (default: the input size).

    uint8 input is RGB (``N,3,H,W`` / ``3,H,W``, bilinear); floating input is depth (``N,H,W`` / ``H,W``,
    nearest). The same warp as training with the crop centred, no rotation and no colour change."""
    out_size = tuple(out_size) if out_size is not None else tuple(x.shape[-2:])
    p = AugmentParams.center(area)
    return apply_rgb(x, p, out_size) if x.dtype == torch.uint8 else apply_depth(x, p, out_size)


def policy_view(cfg, rgb: torch.Tensor, depth: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                crop_view: bool = False) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Truth in the policy's view: ``rgb N,3,H,W uint8``, ``depth N,H,W`` metres, ``mask N,H,W`` bool ->
    the same at ``cfg.policy.image_size`` (:mod:`sawam.analysis.worldmodel`, :mod:`sawam.sim.probe`)."""
    size = tuple(cfg.policy.image_size)
    if crop_view:
        rgb = center_crop(rgb, size)
        depth = None if depth is None else center_crop(depth.to(torch.float32), size)
        mask = None if mask is None else center_crop(mask.to(torch.float32), size) > 0.5
    else:
        rgb = model_to_rgb(rgb_to_model(rgb, size))
        depth = None if depth is None else resize_depth(depth.to(torch.float32), size)
        mask = None if mask is None else resize_depth(mask.to(torch.float32), size) > 0.5
    return rgb, depth, mask


# ---------------------------------------------------------------------------------------------- colour
def _gray(x: torch.Tensor) -> torch.Tensor:
    r, g, b = x.unbind(1)
    return (_GRAY[0] * r + _GRAY[1] * g + _GRAY[2] * b).unsqueeze(1)


def _blend(x: torch.Tensor, other: torch.Tensor, factor: float) -> torch.Tensor:
    return (factor * x + (1.0 - factor) * other).clamp(0.0, 1.0)


def color_jitter(x: torch.Tensor, p: AugmentParams) -> torch.Tensor:
    """``N,3,H,W`` float in [0,1]: brightness, contrast, saturation, hue in ``p.order`` (torchvision's maths)."""
    for op in p.order:
        if op == 0 and p.brightness != 1.0:
            x = (x * p.brightness).clamp(0.0, 1.0)
        elif op == 1 and p.contrast != 1.0:
            x = _blend(x, _gray(x).mean(dim=(-2, -1), keepdim=True), p.contrast)
        elif op == 2 and p.saturation != 1.0:
            x = _blend(x, _gray(x), p.saturation)
        elif op == 3 and p.hue != 0.0:
            h, s, v = _rgb_to_hsv(x)
            x = _hsv_to_rgb(torch.remainder(h + p.hue, 1.0), s, v)
    return x


def _rgb_to_hsv(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r, g, b = x.unbind(1)
    maxc, minc = x.amax(dim=1), x.amin(dim=1)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    dc = delta.clamp_min(1e-12)
    rc, gc, bc = (maxc - r) / dc, (maxc - g) / dc, (maxc - b) / dc
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, torch.remainder(h / 6.0, 1.0), torch.zeros_like(h))
    return h, s, maxc


def _hsv_to_rgb(h: torch.Tensor, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    i = torch.floor(h * 6.0)
    f = h * 6.0 - i
    i = i.long() % 6
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    choices = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    out = [torch.zeros_like(v) for _ in range(3)]
    for k, rgb in enumerate(choices):
        m = i == k
        out = [torch.where(m, c, o) for c, o in zip(rgb, out)]
    return torch.stack(out, dim=1).clamp(0.0, 1.0)
