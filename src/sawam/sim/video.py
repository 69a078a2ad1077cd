"""Rollout videos: RGB beside colour-mapped depth, and the predicted future beside the real one.

Each video frame is one row per camera: ``[real RGB | real depth]`` and, when the policy predicts the
future, ``[predicted RGB | predicted depth]`` for the same step (the prediction made H steps
earlier for this step; black until the first prediction comes due). Depth is colour-mapped (turbo)
over fixed per-camera bounds, so colours mean the same distance throughout a video; holes are black.
"""
from __future__ import annotations

from pathlib import Path

import av
import numpy as np

_LUT: np.ndarray | None = None


def _lut() -> np.ndarray:
    global _LUT
    if _LUT is None:
        from matplotlib import colormaps

        _LUT = (colormaps["turbo"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)
    return _LUT


def depth_bounds(depth: np.ndarray) -> tuple[float, float]:
    """Robust P2..P98 of the valid pixels of a depth map (metres)."""
    ok = depth[np.isfinite(depth) & (depth > 0)]
    if ok.size == 0:
        return 0.1, 2.0
    lo, hi = np.percentile(ok, [2, 98])
    return float(lo), float(max(hi, lo + 1e-3))


def colorize_depth(depth: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """``H,W`` metres -> ``H,W,3`` uint8 (near = blue ... far = red; holes black)."""
    lo, hi = bounds
    ok = np.isfinite(depth) & (depth > 0)
    t = np.clip((np.where(ok, depth, lo) - lo) / (hi - lo), 0.0, 1.0)
    img = _lut()[(t * 255).astype(np.int64)]
    img[~ok] = 0
    return img


def _fit(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Nearest-neighbour resize of ``H,W,3`` uint8 to (h, w) (predicted frames may be smaller)."""
    if img.shape[:2] == (h, w):
        return img
    ys = (np.arange(h) * img.shape[0] / h).astype(np.int64)
    xs = (np.arange(w) * img.shape[1] / w).astype(np.int64)
    return img[ys][:, xs]


class RolloutVideo:
    """Accumulate frames and write one H.264 (or MPEG-4) mp4 with PyAV."""

    def __init__(self, path: str | Path, fps: int = 20, with_future: bool = False) -> None:
        self.path, self.fps, self.with_future = Path(path), int(fps), with_future
        self.frames: list[np.ndarray] = []
        self.bounds: dict[str, tuple[float, float]] = {}

    def add(self, rgb: dict[str, np.ndarray], depth: dict[str, np.ndarray],
            future_rgb: dict[str, np.ndarray] | None = None, future_depth: dict[str, np.ndarray] | None = None) -> None:
        rows = []
        for cam in rgb:
            h, w = rgb[cam].shape[:2]
            if cam not in self.bounds:
                self.bounds[cam] = depth_bounds(depth[cam])
            panels = [rgb[cam], colorize_depth(depth[cam], self.bounds[cam])]
            if self.with_future:
                f_rgb = (future_rgb or {}).get(cam)
                f_depth = (future_depth or {}).get(cam)
                panels.append(np.zeros((h, w, 3), np.uint8) if f_rgb is None else _fit(f_rgb, h, w))
                panels.append(np.zeros((h, w, 3), np.uint8) if f_depth is None
                              else _fit(colorize_depth(f_depth, self.bounds[cam]), h, w))
            rows.append(np.concatenate(panels, axis=1))
        width = max(r.shape[1] for r in rows)
        rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
        self.frames.append(np.concatenate(rows, axis=0))

    def write(self) -> Path | None:
        if not self.frames:
            return None

        self.path.parent.mkdir(parents=True, exist_ok=True)
        h, w = self.frames[0].shape[:2]
        h2, w2 = h + h % 2, w + w % 2  # yuv420p needs even sizes
        codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
        tmp = self.path.with_name(f".{self.path.name}.tmp.mp4")
        with av.open(str(tmp), mode="w") as out:
            stream = out.add_stream(codec, rate=self.fps)
            stream.width, stream.height, stream.pix_fmt = w2, h2, "yuv420p"
            if codec == "libx264":
                stream.options = {"crf": "20", "preset": "veryfast"}
            for f in self.frames:
                f = np.pad(f, ((0, h2 - h), (0, w2 - w), (0, 0)))
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)
        tmp.replace(self.path)
        return self.path
