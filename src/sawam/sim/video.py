"""Rollout videos a person can read: labelled tiles, depth in metres on a fixed colour scale, a header.

A frame (each tile the camera image upscaled by nearest neighbour to at least :data:`MIN_TILE` pixels a side)::

    TASK  SEED s  EPISODE i                                   <- header: the episode,
    STEP t  SUCCESS: YES (STEP n) | NO (n STEPS)                  the env step, the outcome
    [label] camera / REAL RGB | REAL DEPTH (m) [| PREDICTED RGB | PREDICTED DEPTH (m)]
    [tile ] ...                                                <- one such row per camera
    [bar  ]          colour bar lo .. hi m                     <- under each depth tile

The predicted tiles (when the policy predicts the future) show, at step t, the prediction made for step t
(H steps earlier; ``NOT YET DUE`` until the first one comes due). Depth is colour-mapped (turbo, near = blue,
far = red) over one fixed range per camera for the whole video (the policy's depth-codec bounds, else
:data:`DEFAULT_DEPTH_RANGE_M`), printed in metres under the bar; depth outside it takes the end colours, holes
(0, NaN, inf) are black. The outcome is known when the episode ends: frames are kept small while the episode
runs and composed when the video is written, so every frame's header shows it.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from ..io import atomic_path
from .bitmap_font import draw_text, text_width

MIN_TILE = 256  # pixels: the shorter side of a tile is upscaled (nearest, integer factor) to at least this
DEFAULT_DEPTH_RANGE_M = (0.0, 3.0)  # metres: the colour range of a camera the policy gives no bounds for
TEXT_SCALE = 2  # the font's 5x7 glyphs at 10x14 pixels
_LINE = 7 * TEXT_SCALE + 4
_PAD, _GAP, _BAR = 4, 4, 12
HEADER_H = 2 * _PAD + 2 * _LINE
LABEL_H = _PAD + 2 * _LINE
BAR_H = 2 * _PAD + _BAR + _LINE
_BG, _FG, _DIM = 24, (255, 255, 255), (140, 140, 140)
_YES, _NO = (90, 230, 90), (240, 90, 90)

_LUT: np.ndarray | None = None


def _lut() -> np.ndarray:
    global _LUT
    if _LUT is None:
        from matplotlib import colormaps

        _LUT = (colormaps["turbo"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)
    return _LUT


def colorize_depth(depth: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """``H,W`` metres -> ``H,W,3`` uint8 (near = blue ... far = red over ``bounds``, clipped; holes black)."""
    lo, hi = bounds
    ok = np.isfinite(depth) & (depth > 0)
    t = np.clip((np.where(ok, depth, lo) - lo) / (hi - lo), 0.0, 1.0)
    img = _lut()[(t * 255).astype(np.int64)]
    img[~ok] = 0
    return img


def _fit(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Nearest-neighbour resize of ``H,W[,C]`` to (h, w)."""
    if img.shape[:2] == (h, w):
        return img
    ys = (np.arange(h) * img.shape[0] / h).astype(np.int64)
    xs = (np.arange(w) * img.shape[1] / w).astype(np.int64)
    return img[ys][:, xs]


def _blit(tile: np.ndarray, img: np.ndarray) -> None:
    """Write ``img H,W,3`` into the view ``tile``, upscaled by nearest neighbour (an integer factor without
    copies, any other size through :func:`_fit`)."""
    (th, tw), (h, w) = tile.shape[:2], img.shape[:2]
    if th % h == 0 and tw % w == 0:
        tile.reshape(h, th // h, w, tw // w, 3)[:] = img[:, None, :, None]
    else:
        tile[:] = _fit(img, th, tw)


def _fitted_text(text: str, width: int) -> tuple[str, int]:
    """``(text, scale)``: ``text`` at :data:`TEXT_SCALE` if it fits ``width`` pixels, else at scale 1, else cut
    (ending in ``..``)."""
    for scale in (TEXT_SCALE, 1):
        if text_width(text, scale) <= width:
            return text, scale
    n = max(0, (width + 1) // 6 - 2)
    return text[:n] + "..", 1


def _label(img: np.ndarray, text: str, y: int, x: int, width: int, color=_FG) -> None:
    text, scale = _fitted_text(text, width)
    draw_text(img, text, y, x, scale, color)


@dataclass(frozen=True)
class Layout:
    """Where things are in a composed frame: ``tiles[(camera, column)] = (y, x, h, w)`` of each image tile
    (columns 0 real RGB, 1 real depth, 2 predicted RGB, 3 predicted depth), ``labels`` the same for the label
    band above each tile and ``bars`` for the colour bar band under each depth tile; ``size`` ``(H, W)``."""

    tiles: dict[tuple[str, int], tuple[int, int, int, int]]
    labels: dict[tuple[str, int], tuple[int, int, int, int]]
    bars: dict[tuple[str, int], tuple[int, int, int, int]]
    size: tuple[int, int]


_COLUMNS = ("REAL RGB", "REAL DEPTH (m)", "PREDICTED RGB", "PREDICTED DEPTH (m)")


def tile_scale(h: int, w: int) -> int:
    """The integer nearest-neighbour factor that makes the shorter side of an ``h x w`` image >= MIN_TILE."""
    return max(1, math.ceil(MIN_TILE / min(h, w)))


def layout(sizes: Mapping[str, tuple[int, int]], with_future: bool) -> Layout:
    """The :class:`Layout` of a video of cameras ``sizes {camera: (h, w)}`` (native pixels), in row order."""
    tiles, labels, bars = {}, {}, {}
    y, width = HEADER_H, 0
    for cam, (h, w) in sizes.items():
        k = tile_scale(h, w)
        th, tw = h * k, w * k
        x = _GAP
        for col in range(4 if with_future else 2):
            labels[(cam, col)] = (y, x, LABEL_H, tw)
            tiles[(cam, col)] = (y + LABEL_H, x, th, tw)
            if col % 2:
                bars[(cam, col)] = (y + LABEL_H + th, x, BAR_H, tw)
            x += tw + _GAP
        y += LABEL_H + th + BAR_H
        width = max(width, x)
    return Layout(tiles, labels, bars, (y + y % 2, width + width % 2))  # yuv420p needs even sizes


def _colour_bar(width: int, bounds: tuple[float, float]) -> np.ndarray:
    """``BAR_H, width, 3``: the colour scale over ``bounds`` and its ends and middle in metres."""
    band = np.full((BAR_H, width, 3), _BG, np.uint8)
    band[_PAD:_PAD + _BAR] = _lut()[np.linspace(0, 255, width).round().astype(np.int64)][None]
    lo, hi = bounds
    y = _PAD + _BAR + _PAD
    ticks = [(f"{lo:.2f}", 0), (f"{(lo + hi) / 2:.2f}", 1), (f"{hi:.2f} m", 2)]
    for text, where in ticks:
        tw = text_width(text, TEXT_SCALE)
        x = (0, (width - tw) // 2, width - tw)[where]
        draw_text(band, text, y, max(0, x), TEXT_SCALE)
        band[_PAD + _BAR: y - 1, min(width - 1, (0, width // 2, width - 1)[where])] = _FG  # a tick mark
    return band


def outcome_text(success: bool | None, length: int | None) -> tuple[str, tuple[int, int, int]]:
    """The header's outcome and its colour: ``SUCCESS: YES (STEP n)``, ``SUCCESS: NO (n STEPS)`` or ``?``."""
    if success is None:
        return "SUCCESS: ?", _FG
    if success:
        return "SUCCESS: YES" + (f" (STEP {length})" if length else ""), _YES
    return "SUCCESS: NO" + (f" ({length} STEPS)" if length else ""), _NO


@dataclass
class _Frame:
    step: int
    rgb: dict[str, np.ndarray]
    depth: dict[str, np.ndarray]
    future_rgb: dict[str, np.ndarray]
    future_depth: dict[str, np.ndarray]


class RolloutVideo:
    """Collect the frames of one episode and write one H.264 (or MPEG-4) mp4 with PyAV (module docstring).

    ``task``, ``seed``, ``episode``: the header; ``depth_ranges {camera: (lo, hi)}`` metres: each camera's fixed
    colour range (a camera not in it gets :data:`DEFAULT_DEPTH_RANGE_M`)."""

    def __init__(self, path: str | Path, fps: int = 20, with_future: bool = False, *, task: str = "",
                 seed: int | None = None, episode: int | None = None,
                 depth_ranges: Mapping[str, tuple[float, float]] | None = None) -> None:
        self.path, self.fps, self.with_future = Path(path), int(fps), with_future
        self.task, self.seed, self.episode = task, seed, episode
        self.depth_ranges = {}
        for cam, (lo, hi) in (depth_ranges or {}).items():
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
                raise ValueError(f"video depth range of camera {cam!r}: expected 0 <= lo < hi metres, got {(lo, hi)}")
            self.depth_ranges[str(cam)] = (float(lo), float(hi))
        self._frames: list[_Frame] = []

    def __len__(self) -> int:
        return len(self._frames)

    def depth_range(self, camera: str) -> tuple[float, float]:
        return self.depth_ranges.get(camera, DEFAULT_DEPTH_RANGE_M)

    def add(self, rgb: dict[str, np.ndarray], depth: dict[str, np.ndarray],
            future_rgb: dict[str, np.ndarray] | None = None, future_depth: dict[str, np.ndarray] | None = None,
            step: int | None = None) -> None:
        """One env step: ``rgb {camera: H,W,3 uint8}``, ``depth {camera: H,W metres}`` and the prediction due now
        (``future_*``, any size; absent cameras: not yet due). ``step``: the env step (default: the frame count)."""
        if self._frames and list(rgb) != list(self._frames[0].rgb):
            raise ValueError(f"video {self.path.name}: cameras {list(rgb)} differ from the first frame's "
                             f"{list(self._frames[0].rgb)}")
        missing = [c for c in rgb if c not in depth]
        if missing:
            raise ValueError(f"video {self.path.name}: no depth for cameras {missing}")
        self._frames.append(_Frame(len(self._frames) if step is None else int(step),
                                   {c: np.array(v, np.uint8) for c, v in rgb.items()},
                                   {c: np.array(depth[c], np.float32) for c in rgb},
                                   dict(future_rgb or {}), dict(future_depth or {})))

    def layout(self) -> Layout:
        return layout({c: v.shape[:2] for c, v in self._frames[0].rgb.items()}, self.with_future)

    def _template(self, lay: Layout) -> np.ndarray:
        """The frame without its images and step: header line 1, labels, colour bars (drawn once a video)."""
        img = np.full((*lay.size, 3), _BG, np.uint8)
        head = f"{self.task}  SEED {self.seed}  EPISODE {self.episode}" if self.seed is not None else self.task
        _label(img, head, _PAD, _GAP, lay.size[1] - 2 * _GAP)
        for (cam, col), (y, x, _, w) in lay.labels.items():
            _label(img, cam, y + _PAD, x, w)
            _label(img, _COLUMNS[col], y + _PAD + _LINE, x, w, _DIM if col >= 2 else _FG)
        for (cam, _), (y, x, h, w) in lay.bars.items():
            img[y:y + h, x:x + w] = _colour_bar(w, self.depth_range(cam))
        return img

    def frames(self, success: bool | None = None, length: int | None = None) -> Iterator[np.ndarray]:
        """The composed ``H,W,3`` uint8 frames (H, W even), the header showing ``success`` / ``length``."""
        if not self._frames:
            return
        lay = self.layout()
        template = self._template(lay)
        result, color = outcome_text(success, length)
        for fr in self._frames:
            img = template.copy()
            step = f"STEP {fr.step}"
            draw_text(img, step, _PAD + _LINE, _GAP, TEXT_SCALE)
            draw_text(img, result, _PAD + _LINE, _GAP + text_width(step + "   ", TEXT_SCALE), TEXT_SCALE, color)
            for cam in fr.rgb:
                self._paste(img, lay, cam, fr)
            yield img

    def _paste(self, img: np.ndarray, lay: Layout, cam: str, fr: _Frame) -> None:
        bounds = self.depth_range(cam)
        panels = [fr.rgb[cam], colorize_depth(fr.depth[cam], bounds)]
        if self.with_future:
            f_rgb, f_depth = fr.future_rgb.get(cam), fr.future_depth.get(cam)
            panels += [f_rgb, None if f_depth is None else colorize_depth(np.asarray(f_depth), bounds)]
        for col, panel in enumerate(panels):
            y, x, h, w = lay.tiles[(cam, col)]
            if panel is None:
                img[y:y + h, x:x + w] = 0
                _label(img, "NOT YET DUE", y + h // 2 - _LINE // 2, x + _GAP, w - 2 * _GAP, _DIM)
            else:
                _blit(img[y:y + h, x:x + w], np.asarray(panel))

    def write(self, success: bool | None = None, length: int | None = None) -> Path | None:
        """Encode the frames to ``path`` (atomically: a temporary file renamed); None (nothing written) without
        frames. ``success`` / ``length``: the episode's outcome for the header (None: unknown, ``?``)."""
        if not self._frames:
            return None
        h, w = self.layout().size
        codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
        with atomic_path(self.path) as tmp, av.open(str(tmp), mode="w", format="mp4") as out:
            stream = out.add_stream(codec, rate=self.fps)
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            if codec == "libx264":
                stream.options = {"crf": "20", "preset": "veryfast"}
            for f in self.frames(success, length):
                for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)
        return self.path
