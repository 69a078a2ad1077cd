"""Depth and image metrics (numpy / torch float64; inputs may be numpy arrays or torch tensors).

Depth (metres), over the pixels where BOTH maps are valid (``sawam.depth.valid_mask``: finite, > 0)
and an optional boolean ``mask`` holds; with ``t`` the true and ``p`` the predicted depth:

    abs_rel  = mean(|p - t| / t)            sq_rel   = mean((p - t)^2 / t)           [m]
    rmse     = sqrt(mean((p - t)^2))  [m]   rmse_log = sqrt(mean((ln p - ln t)^2))
    mae      = mean(|p - t|)          [m]   delta_k  = mean(max(p/t, t/p) < 1.25^k),  k = 1, 2, 3

:class:`DepthErrors` accumulates the sums over any number of frames (pixel-pooled, so pooling frames
or cameras is exact), optionally binned by TRUE depth (``edges``, e.g. :data:`WRIST_RANGES`).

Images (uint8-range by default, ``data_range`` 255), ``H,W,C`` channel-last or ``3,H,W`` or ``H,W``:

    psnr  10 log10(R^2 / MSE), MSE over all pixels and channels (or over the ``mask`` pixels); +inf when
          the images are identical (as scikit-image).
    ssim  Wang et al. 2004: 11x11 Gaussian window (sigma 1.5, truncated at 3.5 sigma), K1 0.01, K2 0.03,
          population covariances, computed per channel on the window positions fully inside the image
          and averaged; equal to ``skimage.metrics.structural_similarity(a, b, gaussian_weights=True,
          sigma=1.5, use_sample_covariance=False, data_range=255, channel_axis=-1)`` (to ~1e-15).
    mask_bbox / crop: the bounding box of a mask (for SSIM/LPIPS on the mask's crop).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..depth import valid_mask

DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "mae", "delta1", "delta2", "delta3")
# (lo, hi, label) in metres: the wrist-camera ranges of paper Table I a
WRIST_RANGES: tuple[tuple[float, float, str], ...] = ((0.0, 0.3, "<0.3 m"), (0.3, 1.0, "0.3-1 m"),
                                                      (1.0, math.inf, ">1 m"))
SSIM_SIGMA, SSIM_TRUNCATE, SSIM_K1, SSIM_K2 = 1.5, 3.5, 0.01, 0.03


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


# ---------------------------------------------------------------------------------------------- depth
def depth_pixels(pred, true, mask=None) -> np.ndarray:
    """Boolean ``H,W`` (any shape): where both depths are valid and ``mask`` (if given) holds."""
    p, t = _np(pred), _np(true)
    if p.shape != t.shape:
        raise ValueError(f"predicted depth {p.shape} and true depth {t.shape} differ in shape")
    m = valid_mask(p) & valid_mask(t)
    if mask is not None:
        mk = _np(mask)
        if mk.shape != t.shape:
            raise ValueError(f"mask {mk.shape} does not match depth {t.shape}")
        m &= mk.astype(bool)
    return m


class DepthErrors:
    """Pixel-pooled depth error sums; ``edges`` (metres, increasing) bins pixels by true depth.

    ``update(pred, true, mask=None)`` with same-shaped depth maps (metres); ``metrics()`` pools every bin
    (pixels outside all bins are ignored), ``bins()`` gives ``[(lo, hi, metrics), ...]``. Metrics of an
    empty selection are NaN with ``n = 0``.
    """

    _SUMS = ("abs_rel", "sq_rel", "sq", "sq_log", "abs", "d1", "d2", "d3")

    def __init__(self, edges: Sequence[float] | None = None) -> None:
        self.edges = np.asarray([0.0, math.inf] if edges is None else edges, np.float64)
        if self.edges.ndim != 1 or len(self.edges) < 2 or np.any(np.diff(self.edges) <= 0):
            raise ValueError(f"edges must be >= 2 increasing values, got {edges}")
        nb = len(self.edges) - 1
        self.n = np.zeros(nb, np.int64)
        self.sums = {k: np.zeros(nb, np.float64) for k in self._SUMS}

    @classmethod
    def ranges(cls, ranges: Sequence[tuple[float, float, str]] = WRIST_RANGES) -> "DepthErrors":
        """Contiguous ``(lo, hi, label)`` ranges, e.g. :data:`WRIST_RANGES`."""
        edges = [ranges[0][0]] + [r[1] for r in ranges]
        if any(a[1] != b[0] for a, b in zip(ranges, ranges[1:])):
            raise ValueError(f"ranges must be contiguous, got {ranges}")
        return cls(edges)

    def update(self, pred, true, mask=None) -> "DepthErrors":
        m = depth_pixels(pred, true, mask)
        p, t = _np(pred)[m].astype(np.float64), _np(true)[m].astype(np.float64)
        b = np.searchsorted(self.edges, t, side="right") - 1
        keep = (b >= 0) & (b < len(self.n))
        p, t, b = p[keep], t[keep], b[keep]
        diff = p - t
        ratio = np.maximum(p / t, t / p)
        nb = len(self.n)

        def add(w):
            return np.bincount(b, weights=w, minlength=nb)

        self.n += np.bincount(b, minlength=nb)
        for key, w in (("abs_rel", np.abs(diff) / t), ("sq_rel", diff ** 2 / t), ("sq", diff ** 2),
                       ("sq_log", (np.log(p) - np.log(t)) ** 2), ("abs", np.abs(diff)),
                       ("d1", (ratio < 1.25).astype(np.float64)), ("d2", (ratio < 1.25 ** 2).astype(np.float64)),
                       ("d3", (ratio < 1.25 ** 3).astype(np.float64))):
            self.sums[key] += add(w)
        return self

    def merge(self, other: "DepthErrors") -> "DepthErrors":
        if not np.array_equal(self.edges, other.edges):
            raise ValueError("cannot merge DepthErrors with different bin edges")
        self.n += other.n
        for k in self._SUMS:
            self.sums[k] += other.sums[k]
        return self

    @staticmethod
    def _metrics(n: int, s: dict) -> dict[str, float]:
        if n == 0:
            return {**{k: math.nan for k in DEPTH_METRICS}, "n": 0}
        return {"abs_rel": s["abs_rel"] / n, "sq_rel": s["sq_rel"] / n, "rmse": math.sqrt(s["sq"] / n),
                "rmse_log": math.sqrt(s["sq_log"] / n), "mae": s["abs"] / n, "delta1": s["d1"] / n,
                "delta2": s["d2"] / n, "delta3": s["d3"] / n, "n": int(n)}

    def metrics(self) -> dict[str, float]:
        return self._metrics(int(self.n.sum()), {k: float(v.sum()) for k, v in self.sums.items()})

    def bins(self) -> list[tuple[float, float, dict[str, float]]]:
        return [(float(self.edges[i]), float(self.edges[i + 1]),
                 self._metrics(int(self.n[i]), {k: float(v[i]) for k, v in self.sums.items()}))
                for i in range(len(self.n))]


def depth_metrics(pred, true, mask=None) -> dict[str, float]:
    """All :data:`DEPTH_METRICS` (and ``n``, the pixel count) of one pair of depth maps."""
    return DepthErrors().update(pred, true, mask).metrics()


def abs_rel(pred, true, mask=None) -> float:
    return depth_metrics(pred, true, mask)["abs_rel"]


# ---------------------------------------------------------------------------------------------- images
def to_hwc(img) -> np.ndarray:
    """``H,W,C`` (C in 1..4), ``3,H,W`` or ``H,W`` (numpy or torch) -> numpy ``H,W,C``."""
    a = _np(img)
    if a.ndim == 2:
        return a[..., None]
    if a.ndim != 3:
        raise ValueError(f"expected an image H,W,C / 3,H,W / H,W, got shape {a.shape}")
    if a.shape[0] == 3 and a.shape[-1] not in (1, 3, 4):
        return np.transpose(a, (1, 2, 0))
    return a


def _pair(pred, true) -> tuple[np.ndarray, np.ndarray]:
    p, t = to_hwc(pred).astype(np.float64), to_hwc(true).astype(np.float64)
    if p.shape != t.shape:
        raise ValueError(f"predicted image {p.shape} and true image {t.shape} differ in shape")
    return p, t


def psnr(pred, true, mask=None, data_range: float = 255.0) -> float:
    """Peak signal-to-noise ratio in dB; ``mask`` (``H,W`` bool) restricts the MSE to its pixels
    (all channels). Identical images give +inf; an empty mask gives NaN."""
    p, t = _pair(pred, true)
    if mask is not None:
        m = _np(mask).astype(bool)
        if m.shape != p.shape[:2]:
            raise ValueError(f"mask {m.shape} does not match image {p.shape[:2]}")
        if not m.any():
            return math.nan
        p, t = p[m], t[m]
    mse = float(np.mean((p - t) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(data_range ** 2 / mse)


def gaussian_kernel1d(sigma: float = SSIM_SIGMA, truncate: float = SSIM_TRUNCATE) -> np.ndarray:
    """The normalised 1-D Gaussian of ``scipy.ndimage``: radius ``int(truncate * sigma + 0.5)`` (5 -> 11 taps)."""
    r = int(truncate * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def ssim(pred, true, data_range: float = 255.0, sigma: float = SSIM_SIGMA, k1: float = SSIM_K1,
         k2: float = SSIM_K2) -> float:
    """Mean structural similarity (module docstring); images of at least 11x11 pixels."""
    p, t = _pair(pred, true)
    g = gaussian_kernel1d(sigma)
    win = len(g)
    h, w, c = p.shape
    if h < win or w < win:
        raise ValueError(f"SSIM needs images of at least {win}x{win} pixels, got {h}x{w}")
    x = torch.from_numpy(np.concatenate([p, t, p * p, t * t, p * t], -1)).permute(2, 0, 1)[None]  # 1,5C,H,W
    gt = torch.from_numpy(g)
    x = F.conv2d(x, gt.view(1, 1, win, 1).expand(5 * c, 1, win, 1).contiguous(), groups=5 * c)
    x = F.conv2d(x, gt.view(1, 1, 1, win).expand(5 * c, 1, 1, win).contiguous(), groups=5 * c)[0]
    ux, uy, uxx, uyy, uxy = x.split(c)
    vx, vy, vxy = uxx - ux * ux, uyy - uy * uy, uxy - ux * uy
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    return float(s.mean(dim=(1, 2)).mean())


def mask_bbox(mask, margin: int = 0, min_size: int = 0) -> tuple[int, int, int, int] | None:
    """``(y0, y1, x0, x1)`` (half-open) of the True pixels of an ``H,W`` mask, grown by ``margin`` and to at
    least ``min_size`` per side (symmetrically, shifted to stay inside the image); None for an empty mask."""
    m = _np(mask).astype(bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be H,W, got shape {m.shape}")
    if not m.any():
        return None
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    box = []
    for lo, hi, size in ((rows[0], rows[-1] + 1, m.shape[0]), (cols[0], cols[-1] + 1, m.shape[1])):
        lo, hi = max(0, lo - margin), min(size, hi + margin)
        target = min(size, max(min_size, hi - lo))
        lo = min(max(0, lo - (target - (hi - lo)) // 2), size - target)
        hi = lo + target
        box += [int(lo), int(hi)]
    return box[0], box[1], box[2], box[3]


def crop(img, box: tuple[int, int, int, int]) -> np.ndarray:
    """``H,W[,C]`` (channel-last after :func:`to_hwc`) cropped to ``box = (y0, y1, x0, x1)``."""
    y0, y1, x0, x1 = box
    return to_hwc(img)[y0:y1, x0:x1]


def masked_ssim(pred, true, mask, data_range: float = 255.0) -> float:
    """SSIM on the bounding-box crop of ``mask`` (grown to >= 11x11); NaN for an empty mask."""
    box = mask_bbox(mask, min_size=len(gaussian_kernel1d()))
    if box is None:
        return math.nan
    return ssim(crop(pred, box), crop(true, box), data_range=data_range)
