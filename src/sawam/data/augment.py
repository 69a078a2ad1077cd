"""Training-time image augmentation as Cosmos-Policy does it, in plain torch ops (no torchvision).

One :class:`AugmentParams` is drawn per training sample and applied to ALL its images (every camera,
current and future, RGB and depth) by :func:`sawam.images.apply_rgb` / :func:`sawam.images.apply_depth`,
so the views stay consistent with each other:

* geometry (:class:`sawam.images.Warp`, which :class:`AugmentParams` extends): a random crop of ``area``
  (0.9) of the image, aspect ratio kept, at a random position, rotated by a random angle in +-5 degrees
  about the crop centre, resampled straight to ``out_size`` in one warp.
* colour (RGB only, :meth:`AugmentParams.colour`): brightness 0.7-1.3, contrast 0.6-1.4, saturation
  0.5-1.5, hue +-0.05, applied in a random order (as torchvision's ColorJitter). Every op maps black to
  black, so black frames stay black.
* depth: the same warp with nearest-neighbour sampling (holes stay holes), no colour change.

Test time: :func:`sawam.images.center_crop` (the centred 90% crop, no rotation, no jitter);
:func:`policy_view` puts ground truth into the policy's view.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import torch

from ..images import Warp, center_crop, model_to_rgb, resize_depth, rgb_to_model

VERSION = 1  # bump when the maths here or of sawam.images' warp changes: latent caches of another are refused
_GRAY = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class AugmentParams(Warp):
    """One draw: the warp (:class:`~sawam.images.Warp`: ``scale``, ``offset_y/x``, ``angle``) and the colour
    jitter factors (1 / 0 for none) in the order ``order`` (0 brightness, 1 contrast, 2 saturation, 3 hue)."""

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0
    order: tuple[int, ...] = (0, 1, 2, 3)

    @property
    def has_jitter(self) -> bool:
        return (self.brightness, self.contrast, self.saturation, self.hue) != (1.0, 1.0, 1.0, 0.0)

    def colour(self, x: torch.Tensor) -> torch.Tensor:
        """``N,3,h,w`` float in [0,1] -> the same through :func:`color_jitter` (unchanged without jitter)."""
        return color_jitter(x, self) if self.has_jitter else x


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


# ---------------------------------------------------------------------------------------------- views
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
