"""The on-disk rollout record of the failure analysis (format ``sawam-rollout-v1``, see docs/analysis.md).

One file per closed-loop rollout, written by the evaluator, read by ``sawam failure``:

``<name>.npz`` (``numpy.savez_compressed``), arrays in the policy's view (the predicted image's size and crop):

    pred_depth    H,W | N,H,W  float32  metres   predicted future depth of ``camera`` for the evaluated step(s)
    real_depth    H,W | N,H,W  float32  metres   depth realised (rendered) at that step; holes 0 / NaN / inf
    mask          H,W | N,H,W  bool              target-object mask at that step (e.g. simulator segmentation)
    K             3,3 | N,3,3  float64           pinhole intrinsics of that view (``failure.view_intrinsics``)
    success       ()           bool              rollout outcome
    cam_to_world  4,4 | N,4,4  float64           optional, OpenCV camera-to-world of that view
    pred_rgb, real_rgb  H,W,3 | N,H,W,3 uint8    optional, for the example figures
    meta          ()           str (JSON)        ``{"format": "sawam-rollout-v1", "camera", "task", "seed",
                                                  "episode", "steps": [...], "horizon", "event", "policy", ...}``

``N`` > 1 stacks several evaluated frames (e.g. several horizons); the rollout's error is the ``reduce``
(``mean`` or ``max``) over its frames' finite errors.

``<name>.json``: an error computed online (e.g. by :class:`~sawam.sim.failure.FailureMonitor`):
``{"format": "sawam-rollout-v1", "success": bool, "object_error": float | null, ...meta}``, or a list of
such objects (or ``{"rollouts": [...]}``) in one file. A ``sawam failure`` report's ``results.json`` is such a
file (its rollouts carry ``error``, scored with its top-level ``method`` / ``reduce``, kept in each record's
``meta``), so a report can be re-analysed without the arrays.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .failure import object_error

FORMAT = "sawam-rollout-v1"
REQUIRED = ("pred_depth", "real_depth", "mask", "K", "success")
OPTIONAL = ("cam_to_world", "pred_rgb", "real_rgb")


@dataclass
class RolloutRecord:
    """One rollout: arrays as in the module docstring (stacked to a leading ``N``), or only ``object_error``."""

    success: bool
    pred_depth: np.ndarray | None = None
    real_depth: np.ndarray | None = None
    mask: np.ndarray | None = None
    K: np.ndarray | None = None
    cam_to_world: np.ndarray | None = None
    pred_rgb: np.ndarray | None = None
    real_rgb: np.ndarray | None = None
    object_error: float | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    path: str | None = None

    def __post_init__(self) -> None:
        self.success = bool(self.success)
        if self.pred_depth is None:
            if self.object_error is None and "object_error" not in self.meta:
                raise ValueError(f"{self.path or 'rollout record'}: needs depth arrays or an object_error")
            return
        def stack(a, nd):
            return None if a is None else (np.asarray(a)[None] if np.asarray(a).ndim == nd else np.asarray(a))

        self.pred_depth, self.real_depth = stack(self.pred_depth, 2), stack(self.real_depth, 2)
        self.mask, self.K = stack(self.mask, 2), stack(self.K, 2)
        self.cam_to_world = stack(self.cam_to_world, 2)
        self.pred_rgb, self.real_rgb = stack(self.pred_rgb, 3), stack(self.real_rgb, 3)
        n, where = self.pred_depth.shape[0], self.path or "rollout record"
        if self.real_depth is None or self.mask is None or self.K is None:
            raise ValueError(f"{where}: pred_depth needs real_depth, mask and K")
        if self.K.shape[0] == 1 and n > 1:
            self.K = np.repeat(self.K, n, 0)
        for name in ("real_depth", "mask"):
            if getattr(self, name).shape != self.pred_depth.shape:
                raise ValueError(f"{where}: {name} {getattr(self, name).shape} != pred_depth {self.pred_depth.shape}")
        if self.K.shape != (n, 3, 3):
            raise ValueError(f"{where}: K must be 3,3 or {n},3,3, got {self.K.shape}")

    @property
    def frames(self) -> int:
        return 0 if self.pred_depth is None else int(self.pred_depth.shape[0])

    def errors(self, method: str = "pixel", min_pixels: int = 1) -> list[float]:
        """Per-frame object-region error (metres); ``[object_error]`` for a JSON record."""
        if self.pred_depth is None:
            e = self.object_error if self.object_error is not None else self.meta.get("object_error")
            return [math.nan if e is None else float(e)]
        T = self.cam_to_world
        return [object_error(self.pred_depth[i], self.real_depth[i], self.mask[i], self.K[i],
                             None if T is None else T[min(i, len(T) - 1)], method=method, min_pixels=min_pixels)
                for i in range(self.frames)]

    def error(self, method: str = "pixel", reduce: str = "mean", min_pixels: int = 1) -> float:
        e = np.asarray(self.errors(method, min_pixels), np.float64)
        e = e[np.isfinite(e)]
        if not len(e):
            return math.nan
        if reduce not in ("mean", "max"):
            raise ValueError(f"reduce must be 'mean' or 'max', got {reduce!r}")
        return float(e.mean() if reduce == "mean" else e.max())


def write_record(path: str | os.PathLike, pred_depth, real_depth, mask, K, success: bool, **extra) -> Path:
    """Write a ``.npz`` rollout record; ``extra``: the optional arrays (``cam_to_world``, ``pred_rgb``,
    ``real_rgb``) and any JSON-able metadata (``camera``, ``task``, ``seed``, ``episode``, ``steps``, ...)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    arrays = {k: extra.pop(k) for k in OPTIONAL if extra.get(k) is not None}
    for k in OPTIONAL:
        extra.pop(k, None)
    rec = RolloutRecord(success, pred_depth, real_depth, mask, K, meta=extra, **arrays)  # validates
    meta = json.dumps({"format": FORMAT, **extra}, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    data = {"pred_depth": rec.pred_depth.astype(np.float32), "real_depth": rec.real_depth.astype(np.float32),
            "mask": rec.mask.astype(bool), "K": rec.K.astype(np.float64), "success": np.array(bool(success)),
            "meta": np.array(meta)}
    for k in OPTIONAL:
        if getattr(rec, k) is not None:
            data[k] = getattr(rec, k).astype(np.uint8 if k.endswith("rgb") else np.float64)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez_compressed(tmp, **data)
    os.replace(tmp, path)
    return path


def read_record(path: str | os.PathLike) -> list[RolloutRecord]:
    """The record(s) in one ``.npz`` or ``.json`` file."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in REQUIRED if k not in z.files]
            if missing:
                raise ValueError(f"{path}: not a {FORMAT} record (missing {missing})")
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
            if meta.get("format", FORMAT) != FORMAT:
                raise ValueError(f"{path}: record format {meta.get('format')!r}, expected {FORMAT!r}")
            arrays = {k: z[k] for k in (*REQUIRED, *OPTIONAL) if k in z.files}
        return [RolloutRecord(bool(arrays.pop("success")), **arrays, meta=meta, path=str(path))]
    if path.suffix == ".json":
        data = json.loads(path.read_text())
        items = data.get("rollouts", [data]) if isinstance(data, dict) else data
        scored = {k: data[k] for k in ("method", "reduce") if isinstance(data, dict) and "rollouts" in data and k in data}
        out = []
        for i, item in enumerate(items):
            if "success" not in item:
                raise ValueError(f"{path}: rollout {i} has no 'success'")
            meta = {**{k: v for k, v in item.items() if k not in ("success", "object_error", "error")}, **scored}
            err = item.get("object_error", item.get("error"))
            out.append(RolloutRecord(bool(item["success"]), object_error=math.nan if err is None else float(err),
                                     meta=meta, path=f"{path}#{i}"))
        return out
    raise ValueError(f"{path}: expected a .npz or .json rollout record")


def iter_records(*paths: str | os.PathLike) -> Iterator[RolloutRecord]:
    """Records of the given files and folders (a folder: its ``*.npz`` and ``*.json``, sorted by name)."""
    for p in map(Path, paths):
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix in (".npz", ".json") and not f.name.startswith("."))
        elif p.is_file():
            files = [p]
        else:
            raise FileNotFoundError(f"{p}: no such rollout record or folder")
        for f in files:
            yield from read_record(f)
