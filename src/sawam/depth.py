"""Depth codec: metric depth <-> the frozen tokenizer's 3-channel [-1,1] image (paper eqs. 2-3).

Per camera c the bounds are robust percentiles of the training set's valid depth,
``d_min = P2``, ``d_max = P98``. A depth map is clipped to ``[d_min, d_max]``, mapped to [0,1]
by a monotone ``f``, rescaled to ``2f - 1`` and replicated to three channels (eq. 2):

    linear   f(z) = (z - a) / (b - a)
    inverse  f(z) = (1/z - 1/b) / (1/a - 1/b)
    log      f(z) = log(z / a) / log(b / a)                                  (eq. 3)

(``inverse`` is decreasing, near -> +1, exactly as eq. 3 writes it; the other two are increasing.)

Decoding takes the mean of the three channels, clamps it to [-1,1] and inverts ``f``; it is the
exact inverse on ``[d_min, d_max]`` (float64 round trip relative error ~1e-15).

Invalid pixels (0, negative, NaN, +-inf) never reach the network as NaN. They are reported by
``valid_mask`` (also returned by ``encode(..., return_mask=True)``) and filled by the codec's
documented ``fill`` rule before encoding:

    fill="far"   (default) a hole becomes d_max (code +1): sensors mostly lose depth on far,
                 dark or specular surfaces, and "far" never invents an obstacle in front of the arm;
    fill="near"  a hole becomes d_min (code -1).

Statistics and metrics must use the mask, never the filled values.
"""
from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from .io import read_json, write_json

DepthMode = Literal["linear", "inverse", "log"]
FillRule = Literal["far", "near"]
MODES: tuple[str, ...] = ("linear", "inverse", "log")
FILLS: tuple[str, ...] = ("far", "near")
# Anything whose robust maximum exceeds this cannot be a manipulation scene in metres:
# the usual cause is a uint16-millimetre map passed where metres were expected.
MAX_PLAUSIBLE_METRES = 100.0


def valid_mask(depth: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """True where depth is a usable measurement: finite and strictly positive."""
    if isinstance(depth, np.ndarray):
        return np.isfinite(depth) & (depth > 0)
    return torch.isfinite(depth) & (depth > 0)


def _as_tensor(x) -> tuple[torch.Tensor, bool]:
    """Return (tensor, was_numpy); numpy keeps its float precision."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x)), True
    if isinstance(x, torch.Tensor):
        return x, False
    raise TypeError(f"expected a numpy array or torch tensor, got {type(x).__name__}")


class DepthHistogram:
    """Streaming percentile estimate over valid depth: log-spaced bins from 0.1 mm to 1 km.

    2**16 bins give a relative resolution of ln(1e7)/65536 = 2.5e-4 (0.025 %) on the percentiles,
    in constant memory, so the bounds of a dataset too large for RAM come from one pass.
    """

    LO, HI, BINS = 1e-4, 1e3, 1 << 16

    def __init__(self) -> None:
        self.counts = np.zeros(self.BINS, dtype=np.int64)
        self.below = 0  # valid but < LO (clipped into the first bin for percentiles)
        self.above = 0  # valid but > HI

    def update(self, depth: np.ndarray | torch.Tensor) -> None:
        d = depth.detach().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth)
        d = d[valid_mask(d)].astype(np.float64)
        self.below += int((d < self.LO).sum())
        self.above += int((d > self.HI).sum())
        idx = np.log(np.clip(d, self.LO, self.HI) / self.LO) / math.log(self.HI / self.LO) * self.BINS
        self.counts += np.bincount(np.clip(idx.astype(np.int64), 0, self.BINS - 1), minlength=self.BINS)

    @property
    def total(self) -> int:
        return int(self.counts.sum())

    def percentile(self, q: float) -> float:
        if self.total == 0:
            raise ValueError("no valid depth pixels were seen")
        cdf = np.cumsum(self.counts)
        i = int(np.searchsorted(cdf, q / 100.0 * self.total, side="left"))
        centre = (i + 0.5) / self.BINS * math.log(self.HI / self.LO)
        return float(self.LO * math.exp(centre))


@dataclass
class DepthCodec:
    """Per-camera depth bounds plus the normalisation ``mode``; see the module docstring.

    Shapes: ``encode(depth: ...,H,W metres) -> ...,3,H,W`` in [-1,1]; ``decode`` is the inverse.
    Numpy in gives numpy out, torch in gives torch out.
    """

    bounds: dict[str, tuple[float, float]]
    mode: DepthMode = "log"
    fill: FillRule = "far"
    percentiles: tuple[float, float] = (2.0, 98.0)
    stats: dict[str, dict] = field(default_factory=dict)  # per camera: valid-pixel count, fraction

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"depth mode {self.mode!r} is not one of {MODES}")
        if self.fill not in FILLS:
            raise ValueError(f"depth fill rule {self.fill!r} is not one of {FILLS}")
        self.bounds = {str(c): (float(a), float(b)) for c, (a, b) in self.bounds.items()}
        for cam, (a, b) in self.bounds.items():
            if not (math.isfinite(a) and math.isfinite(b) and 0 < a < b):
                raise ValueError(f"camera {cam!r}: depth bounds must satisfy 0 < d_min < d_max, got ({a}, {b})")
            if b > MAX_PLAUSIBLE_METRES:
                raise ValueError(
                    f"camera {cam!r}: d_max = {b:g} m is not a plausible metric depth (> {MAX_PLAUSIBLE_METRES:g} m); "
                    "is this depth in millimetres? Convert to metres first (e.g. depth_mm / 1000)."
                )

    # ----------------------------------------------------------------- fitting
    @classmethod
    def fit(cls, depths: Mapping[str, np.ndarray | torch.Tensor | Iterable], mode: DepthMode = "log",
            fill: FillRule = "far", percentiles: tuple[float, float] = (2.0, 98.0)) -> "DepthCodec":
        """Bounds per camera = (P_lo, P_hi) of its valid pixels.

        ``depths[camera]`` is one array ``N,H,W`` in metres (exact percentiles) or an iterable of
        arrays (streamed through :class:`DepthHistogram`, 0.025 % resolution).
        """
        lo_q, hi_q = percentiles
        if not 0 <= lo_q < hi_q <= 100:
            raise ValueError(f"percentiles must satisfy 0 <= lo < hi <= 100, got {percentiles}")
        bounds, stats = {}, {}
        for cam, d in depths.items():
            if isinstance(d, (np.ndarray, torch.Tensor)):
                arr = d.detach().cpu().numpy() if isinstance(d, torch.Tensor) else d
                vals = arr[valid_mask(arr)].astype(np.float64)
                n_total = arr.size
                if vals.size == 0:
                    raise ValueError(f"camera {cam!r}: no valid depth pixels (all 0, negative, NaN or inf)")
                a, b = np.percentile(vals, [lo_q, hi_q])
                n_valid = int(vals.size)
            else:
                hist, n_total = DepthHistogram(), 0
                for chunk in d:
                    hist.update(chunk)
                    n_total += int(np.size(chunk))
                if hist.total == 0:
                    raise ValueError(f"camera {cam!r}: no valid depth pixels (all 0, negative, NaN or inf)")
                a, b = hist.percentile(lo_q), hist.percentile(hi_q)
                n_valid = hist.total
            if not a < b:
                raise ValueError(f"camera {cam!r}: depth is constant ({a:g} m); P{lo_q:g} must be below P{hi_q:g}")
            bounds[cam] = (float(a), float(b))
            stats[cam] = {"valid_pixels": n_valid, "valid_fraction": n_valid / max(n_total, 1)}
        return cls(bounds=bounds, mode=mode, fill=fill, percentiles=(float(lo_q), float(hi_q)), stats=stats)

    # ----------------------------------------------------------------- codec
    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.bounds)

    def _bounds(self, camera: str) -> tuple[float, float]:
        try:
            return self.bounds[camera]
        except KeyError:
            raise KeyError(f"camera {camera!r} has no depth bounds; known cameras: {sorted(self.bounds)}") from None

    def normalize(self, depth_m, camera: str):
        """Eq. 3 on clipped, hole-filled depth: ``...,H,W`` metres -> ``f`` in [0,1] (same dtype)."""
        a, b = self._bounds(camera)
        d, was_np = _as_tensor(depth_m)
        d = d if d.is_floating_point() else d.double()
        fill = b if self.fill == "far" else a
        z = torch.where(valid_mask(d), d, torch.full_like(d, fill)).clamp(a, b)
        if self.mode == "linear":
            f = (z - a) / (b - a)
        elif self.mode == "inverse":
            f = (1.0 / z - 1.0 / b) / (1.0 / a - 1.0 / b)
        else:
            f = torch.log(z / a) / math.log(b / a)
        f = f.clamp(0.0, 1.0)
        return f.numpy() if was_np else f

    def denormalize(self, f, camera: str):
        """Inverse of eq. 3: ``f`` in [0,1] -> metres in [d_min, d_max]."""
        a, b = self._bounds(camera)
        t, was_np = _as_tensor(f)
        t = (t if t.is_floating_point() else t.double()).clamp(0.0, 1.0)
        if self.mode == "linear":
            z = a + t * (b - a)
        elif self.mode == "inverse":
            z = 1.0 / (1.0 / b + t * (1.0 / a - 1.0 / b))
        else:
            z = a * torch.exp(t * math.log(b / a))
        return z.numpy() if was_np else z

    def encode(self, depth_m, camera: str, *, dtype=torch.float32, return_mask: bool = False):
        """Eq. 2: ``depth_m: ...,H,W`` metres -> image ``...,3,H,W`` in [-1,1] (``dtype``, float32 default).

        With ``return_mask`` also returns the valid mask ``...,H,W`` (bool).
        """
        d, was_np = _as_tensor(depth_m)
        if d.ndim < 2:
            raise ValueError(f"camera {camera!r}: depth must be at least 2-D (...,H,W), got shape {tuple(d.shape)}")
        f = self.normalize(d, camera)
        img = (2.0 * f - 1.0).to(dtype).unsqueeze(-3).expand(*f.shape[:-2], 3, *f.shape[-2:]).contiguous()
        mask = valid_mask(d)
        if was_np:
            img, mask = img.numpy(), mask.numpy()
        return (img, mask) if return_mask else img

    def decode(self, image, camera: str):
        """``image: ...,3,H,W`` (a tokenizer reconstruction or a prediction) -> metres ``...,H,W``."""
        t, was_np = _as_tensor(image)
        if t.ndim < 3 or t.shape[-3] != 3:
            raise ValueError(f"camera {camera!r}: depth image must be ...,3,H,W, got shape {tuple(t.shape)}")
        t = t if t.is_floating_point() else t.double()
        code = torch.nan_to_num(t.mean(dim=-3), nan=0.0).clamp(-1.0, 1.0)
        z = self.denormalize((code + 1.0) / 2.0, camera)
        return z.numpy() if was_np else z

    # ----------------------------------------------------------------- persistence
    def to_dict(self) -> dict:
        return {"mode": self.mode, "fill": self.fill, "percentiles": list(self.percentiles),
                "bounds": {c: list(v) for c, v in self.bounds.items()}, "stats": self.stats}

    @classmethod
    def from_dict(cls, data: Mapping) -> "DepthCodec":
        missing = [k for k in ("mode", "bounds") if k not in data]
        if missing:
            raise ValueError(f"depth codec description lacks {missing}")
        return cls(bounds={c: tuple(v) for c, v in data["bounds"].items()}, mode=data["mode"],
                   fill=data.get("fill", "far"), percentiles=tuple(data.get("percentiles", (2.0, 98.0))),
                   stats=dict(data.get("stats", {})))

    def save(self, path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path) -> "DepthCodec":
        try:
            return cls.from_dict(read_json(path))
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a valid depth codec file ({e})") from e

    def fingerprint(self) -> str:
        """Short hash of everything that changes the encoded images (mode, fill, bounds)."""
        key = {k: v for k, v in self.to_dict().items() if k != "stats"}
        return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
