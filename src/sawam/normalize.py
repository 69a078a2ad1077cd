"""Action / proprio normalisation: an explicit, saved, invertible min-max map to [-1,1].

``x_n = 2 (x - low) / (high - low) - 1`` per dimension, from dataset statistics; the same object
is used in training and inference and travels in the checkpoint as JSON. A dimension whose range
is zero (a constant joint, an unused gripper channel) maps to 0 and back to its constant value.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

EPS_RANGE = 1e-8


@dataclass(frozen=True)
class MinMaxNormalizer:
    """Per-dimension min-max map to [-1,1]. ``low``/``high`` are length-D float lists."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    name: str = "x"

    def __post_init__(self) -> None:
        low, high = tuple(map(float, self.low)), tuple(map(float, self.high))
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        if len(low) != len(high) or not low:
            raise ValueError(f"{self.name}: low and high must be non-empty and of equal length, "
                             f"got {len(low)} and {len(high)}")
        bad = [i for i, (a, b) in enumerate(zip(low, high)) if not (np.isfinite(a) and np.isfinite(b) and a <= b)]
        if bad:
            raise ValueError(f"{self.name}: dimensions {bad} have non-finite or inverted bounds")

    @property
    def dim(self) -> int:
        return len(self.low)

    @classmethod
    def fit(cls, data: np.ndarray | torch.Tensor, name: str = "x") -> "MinMaxNormalizer":
        """Bounds from ``data: N,D`` (any leading dims are flattened)."""
        arr = data.detach().cpu().numpy() if isinstance(data, torch.Tensor) else np.asarray(data)
        arr = arr.reshape(-1, arr.shape[-1]).astype(np.float64)
        if not np.isfinite(arr).all():
            rows = np.unique(np.nonzero(~np.isfinite(arr))[0])[:5].tolist()
            raise ValueError(f"{name}: non-finite values in rows {rows}")
        return cls(tuple(arr.min(0)), tuple(arr.max(0)), name)

    def _params(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if x.shape[-1] != self.dim:
            raise ValueError(f"{self.name}: expected last dimension {self.dim}, got shape {tuple(x.shape)}")
        low = torch.tensor(self.low, dtype=x.dtype, device=x.device)
        high = torch.tensor(self.high, dtype=x.dtype, device=x.device)
        span = high - low
        return low, span, span > EPS_RANGE

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``...,D`` raw units -> ``...,D`` in [-1,1] (values outside the training range extrapolate).

        A CPU ``x`` is checked finite here; a tensor on an accelerator is not (the check would wait for the
        device): the paths that move data there check it on the CPU first (``sawam.loss.batch_vector``, the
        ``Normalize`` transform, the observation check)."""
        if x.device.type == "cpu" and not torch.isfinite(x).all():
            raise ValueError(f"{self.name}: input contains NaN or inf")
        low, span, live = self._params(x)
        return torch.where(live, 2.0 * (x - low) / span.clamp_min(EPS_RANGE) - 1.0, torch.zeros_like(x))

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Exact inverse of :meth:`normalize` on live dimensions; constants come back exactly."""
        low, span, live = self._params(x)
        return torch.where(live, (x + 1.0) / 2.0 * span + low, low.expand_as(x))

    def to_dict(self) -> dict:
        return {"name": self.name, "low": list(self.low), "high": list(self.high)}

    @classmethod
    def from_dict(cls, d: Mapping) -> "MinMaxNormalizer":
        return cls(tuple(d["low"]), tuple(d["high"]), d.get("name", "x"))


@dataclass(frozen=True)
class Normalization:
    """The action and proprio normalisers of one policy (saved as ``normalization.json``)."""

    action: MinMaxNormalizer
    proprio: MinMaxNormalizer

    @classmethod
    def identity(cls, action_dim: int, proprio_dim: int) -> "Normalization":
        """[-1,1] <-> [-1,1]: for data already normalised, and for a freshly built model."""
        return cls(MinMaxNormalizer((-1.0,) * action_dim, (1.0,) * action_dim, "action"),
                   MinMaxNormalizer((-1.0,) * proprio_dim, (1.0,) * proprio_dim, "proprio"))

    @classmethod
    def fit(cls, actions: np.ndarray | torch.Tensor, proprio: np.ndarray | torch.Tensor) -> "Normalization":
        return cls(MinMaxNormalizer.fit(actions, "action"), MinMaxNormalizer.fit(proprio, "proprio"))

    def to_dict(self) -> dict:
        return {"action": self.action.to_dict(), "proprio": self.proprio.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Normalization":
        return cls(MinMaxNormalizer.from_dict(d["action"]), MinMaxNormalizer.from_dict(d["proprio"]))

    def check_dims(self, action_dim: int, proprio_dim: int, where: str = "") -> None:
        for norm, want in ((self.action, action_dim), (self.proprio, proprio_dim)):
            if norm.dim != want:
                raise ValueError(f"{where}{norm.name} normalisation has {norm.dim} dims, the model expects {want} "
                                 f"(for data with {norm.dim}-D {norm.name}s: --set policy.{norm.name}_dim={norm.dim})")

