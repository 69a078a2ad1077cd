"""Human-readable summaries of a dataset and a contact sheet of RGB next to colour-mapped depth.

``describe`` lists episodes, lengths, cameras, image sizes and, given :class:`DatasetStats`, the depth
ranges (P2/P98, valid fraction) and action/proprio ranges. ``contact_sheet`` renders a PNG grid: one row
per (episode, camera), a few evenly spaced steps per row, each step as RGB then depth (``turbo``
colour map over the camera's P2..P98, holes in magenta).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..depth import valid_mask
from ..formats.episode import EpisodeSource
from ..io import atomic_path

HOLE_COLOUR = "magenta"
DEPTH_CMAP = "turbo"


def _fmt(values: Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:+.3f}" for v in values) + "]"


def describe(source: EpisodeSource, stats=None) -> str:
    """A multi-line text summary of ``source`` (and its ``DatasetStats`` when given)."""
    lengths = source.lengths()
    lines = [f"{type(source).__name__}: {source.path}",
             f"episodes: {len(source)}   steps: {sum(lengths)}   fps: {getattr(source, 'fps', '?')}"]
    if lengths:
        shown = ", ".join(map(str, lengths[:20])) + (", ..." if len(lengths) > 20 else "")
        lines.append(f"lengths: min {min(lengths)}  mean {np.mean(lengths):.1f}  max {max(lengths)}  ({shown})")
    depth_cams = set(getattr(source, "depth_cameras", ()))
    for cam in source.cameras:
        size = "x".join(map(str, source.image_size(cam))) if hasattr(source, "image_size") and len(source) else "?"
        lines.append(f"camera {cam}: rgb {size}" + ("  + depth" if cam in depth_cams else ""))
    tasks = getattr(source, "tasks", None)
    if tasks:
        lines.append(f"tasks ({len(tasks)}): " + "; ".join(tasks[:5]) + (" ..." if len(tasks) > 5 else ""))
    if stats is not None:
        lo, hi = stats.percentiles
        for cam, d in stats.depth.items():
            lines.append(f"depth {cam}: P{lo:g} {d['p_lo']:.3f} m  P{hi:g} {d['p_hi']:.3f} m  "
                         f"(valid {d['min']:.3f}..{d['max']:.3f} m, {100 * d['valid_fraction']:.1f}% valid)")
        for name, v in (("action", stats.action), ("proprio", stats.proprio)):
            lines.append(f"{name} [{v.dim}]: min {_fmt(v.min)}")
            lines.append(f"{' ' * (len(name) + len(str(v.dim)) + 3)} max {_fmt(v.max)}")
    return "\n".join(lines)


def _steps(n: int, k: int) -> list[int]:
    return sorted(set(np.round(np.linspace(0, n - 1, min(k, n))).astype(int).tolist()))


def contact_sheet(source: EpisodeSource, out_path, *, episodes: Sequence[int] = (0,), frames: int = 4,
                  cameras: Sequence[str] | None = None, stats=None) -> Path:
    """Render the contact sheet PNG to ``out_path`` (atomically) and return its path."""
    cams = list(cameras or source.cameras)
    lengths = source.lengths()
    episodes = [e for e in episodes if 0 <= e < len(source)]
    if not episodes:
        raise ValueError(f"{source.path}: none of the requested episodes exist ({len(source)} episodes)")
    depth_cams = set(getattr(source, "depth_cameras", ()))
    cols = 2 * frames
    fig = Figure(figsize=(1.6 * cols, 1.9 * len(episodes) * len(cams)), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = np.atleast_2d(fig.subplots(len(episodes) * len(cams), cols, squeeze=False))
    cmap = colormaps[DEPTH_CMAP].with_extremes(bad=HOLE_COLOUR)
    row = 0
    for e in episodes:
        steps = _steps(lengths[e], frames)
        got = [source.frame(e, s) for s in steps]
        for cam in cams:
            ds = [g.depth.get(cam) for g in got]
            vmin = vmax = None
            if stats is not None and cam in stats.depth:
                vmin, vmax = stats.depth[cam]["p_lo"], stats.depth[cam]["p_hi"]
            elif any(d is not None and valid_mask(d).any() for d in ds):
                vals = np.concatenate([d[valid_mask(d)] for d in ds if d is not None])
                vmin, vmax = np.percentile(vals, [2, 98]) if vals.size else (None, None)
            for j in range(frames):
                a_rgb, a_d = axes[row, 2 * j], axes[row, 2 * j + 1]
                for a in (a_rgb, a_d):
                    a.set_xticks([])
                    a.set_yticks([])
                if j >= len(got):
                    a_rgb.axis("off")
                    a_d.axis("off")
                    continue
                a_rgb.imshow(got[j].rgb[cam])
                a_rgb.set_title(f"{cam} ep{e} t={steps[j]}", fontsize=7)
                d = ds[j]
                if d is None or cam not in depth_cams:
                    a_d.text(0.5, 0.5, "no depth", ha="center", va="center", fontsize=7)
                else:
                    im = a_d.imshow(np.ma.masked_array(d, ~valid_mask(d)), cmap=cmap, vmin=vmin, vmax=vmax)
                    a_d.set_title("depth [m]", fontsize=7)
                    if j == len(got) - 1:
                        fig.colorbar(im, ax=a_d, fraction=0.046, pad=0.02).ax.tick_params(labelsize=6)
            row += 1
    fig.suptitle(f"{source.path} (depth holes in {HOLE_COLOUR})", fontsize=8)
    out = Path(out_path)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return out
