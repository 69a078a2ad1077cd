"""Matplotlib PNGs for the analyses (object-oriented Agg figures: no global backend is changed).

    depth_colormap(depth H,W m, bounds) -> H,W,3 uint8   turbo, near blue ... far red, holes black
    plot_error_vs_depth(roundtrip result, path)          binned AbsRel vs depth, one line per normalisation
    plot_roc(roc report, path)                           ROC curve with AUC and the operating point
    plot_error_box(errors, success, path)                object-region 3D error, successes vs failures
    save_prediction_grid(rows, path)                     true / predicted RGB, true / predicted depth, |error|
    plot_robustness(table, path)                         success per axis and policy, Wilson 95% bars
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..depth import valid_mask
from .metrics import to_hwc

DEPTH_CMAP = "turbo"
ERROR_CMAP = "magma"


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path


def depth_bounds(*depths: np.ndarray) -> tuple[float, float]:
    """Robust P2..P98 of the valid pixels of the given depth maps (metres)."""
    vals = np.concatenate([np.asarray(d)[valid_mask(np.asarray(d))].ravel() for d in depths]) if depths else []
    if len(vals) == 0:
        return 0.1, 2.0
    lo, hi = np.percentile(vals, [2, 98])
    return float(lo), float(max(hi, lo + 1e-3))


def depth_colormap(depth, bounds: tuple[float, float] | None = None, cmap: str = DEPTH_CMAP,
                   valid: np.ndarray | None = None) -> np.ndarray:
    """``H,W`` metres -> ``H,W,3`` uint8 over ``bounds`` (default: the map's P2..P98); pixels outside
    ``valid`` (default: ``valid_mask``, so holes) are black."""
    from matplotlib import colormaps

    d = np.asarray(depth, np.float64)
    lo, hi = bounds or depth_bounds(d)
    ok = valid_mask(d) if valid is None else np.asarray(valid, bool)
    t = np.clip((np.where(ok, d, lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    img = (colormaps[cmap](t)[..., :3] * 255).round().astype(np.uint8)
    img[~ok] = 0
    return img


def plot_error_vs_depth(result, path, metric_label: str = "AbsRel [%]") -> Path:
    """One panel per camera of a :class:`~sawam.analysis.roundtrip.RoundTripResult`: AbsRel per depth bin
    (log-spaced), one line per normalisation; the wrist ranges' edges (0.3 m, 1 m) are dashed."""
    cams = list(result.cameras)
    fig = _figure(4.2 * len(cams), 3.4)
    for i, cam in enumerate(cams):
        ax = fig.add_subplot(1, len(cams), i + 1)
        for mode in result.modes:
            c = result.curves[mode][cam]
            e = np.asarray(c["edges"], np.float64)
            lo, hi = result.bounds[cam]
            e = np.clip(e, lo, hi)
            x = np.sqrt(e[:-1] * e[1:])
            y = np.asarray(c["abs_rel"], np.float64) * 100
            keep = np.asarray(c["n"]) > 0
            ax.plot(x[keep], y[keep], marker="o", ms=3, label=mode)
        for edge in (0.3, 1.0):
            if result.bounds[cam][0] < edge < result.bounds[cam][1]:
                ax.axvline(edge, color="0.6", ls="--", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("true depth [m]")
        ax.set_ylabel(metric_label)
        ax.set_title(cam)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_roc(report: Mapping[str, Any], path, title: str = "failure detection") -> Path:
    """ROC of :func:`~sawam.sim.failure.roc_report`: TPR = detected failures, FPR = flagged successes."""
    fig = _figure(4.2, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(report["fpr"], report["tpr"], lw=2, label=f"AUC = {report['auc']:.3f}")
    ax.plot([0, 1], [0, 1], color="0.6", ls="--", lw=0.8)
    op = report.get("operating_point")
    if op:
        ax.scatter([op["fpr"]], [op["tpr"]], color="C3", zorder=3,
                   label=f"{op['tpr']:.0%} detected at {op['fpr']:.0%} FPR")
    ax.set_xlabel("false positive rate (successes flagged)")
    ax.set_ylabel("detection rate (failures flagged)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def plot_error_box(errors: Sequence[float], success: Sequence[bool], path, unit: str = "m") -> Path:
    """Box plot (with the individual rollouts jittered on top) of the error for successes vs failures."""
    e, s = np.asarray(errors, np.float64), np.asarray(success, bool)
    ok = np.isfinite(e)
    groups = [e[ok & s], e[ok & ~s]]
    fig = _figure(4.2, 3.8)
    ax = fig.add_subplot(1, 1, 1)
    ax.boxplot([g if len(g) else [math.nan] for g in groups], showfliers=False)
    ax.set_xticks([1, 2], [f"success (n={len(groups[0])})", f"failure (n={len(groups[1])})"])
    rng = np.random.default_rng(0)
    for i, g in enumerate(groups):
        ax.scatter(i + 1 + rng.uniform(-0.12, 0.12, len(g)), g, s=8, alpha=0.5, color=f"C{i}")
    ax.set_ylabel(f"object-region 3D error [{unit}]")
    ax.grid(True, axis="y", alpha=0.3)
    return _save(fig, path)


def save_prediction_grid(rows: Sequence[Mapping[str, Any]], path, title: str | None = None) -> Path:
    """One row per entry: ``true_rgb``, ``pred_rgb`` (``H,W,3`` / ``3,H,W`` uint8) and/or ``true_depth``,
    ``pred_depth`` (``H,W`` metres, one colour scale per row: ``bounds`` or the true map's P2..P98) with
    their absolute error; ``mask`` (``H,W`` bool, optional) is outlined on the depth panels; ``label``
    titles the row."""
    if not rows:
        raise ValueError("save_prediction_grid needs at least one row")

    with_rgb = any(r.get("pred_rgb") is not None for r in rows)
    with_depth = any(r.get("pred_depth") is not None for r in rows)
    cols = 2 * with_rgb + 3 * with_depth
    if cols == 0:
        raise ValueError("rows need pred_rgb/true_rgb and/or pred_depth/true_depth")
    fig = _figure(2.2 * cols, 2.2 * len(rows) + (0.4 if title else 0))
    for i, r in enumerate(rows):
        panels = []
        if with_rgb and r.get("pred_rgb") is not None:
            panels += [("true RGB", to_hwc(r["true_rgb"]), False), ("predicted RGB", to_hwc(r["pred_rgb"]), False)]
        if with_depth and r.get("pred_depth") is not None:
            td, pd = np.asarray(r["true_depth"], np.float64), np.asarray(r["pred_depth"], np.float64)
            b = r.get("bounds") or depth_bounds(td)
            err = np.where(valid_mask(td) & valid_mask(pd), np.abs(pd - td), np.nan)
            emax = max(float(np.nanpercentile(err, 98)) if np.isfinite(err).any() else 1.0, 1e-6)
            panels += [(f"true depth {b[0]:.2f}-{b[1]:.2f} m", depth_colormap(td, b), True),
                       ("predicted depth", depth_colormap(pd, b), True),
                       (f"|error| 0-{emax:.3f} m", depth_colormap(err, (0, emax), ERROR_CMAP, np.isfinite(err)), True)]
        for j, (name, img, is_depth) in enumerate(panels):
            ax = fig.add_subplot(len(rows), cols, i * cols + j + 1)
            ax.imshow(img, interpolation="nearest")
            if is_depth and r.get("mask") is not None and np.asarray(r["mask"]).any():
                ax.contour(np.asarray(r["mask"], float), levels=[0.5], colors="w", linewidths=0.8)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(name, fontsize=7)
            if j == 0 and r.get("label"):
                ax.set_ylabel(str(r["label"]), fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def plot_robustness(table: Mapping[str, Any], path) -> Path:
    """Grouped bars of a :mod:`~sawam.analysis.robustness` table: one group per axis (nominal first), one bar
    per policy with its Wilson 95% interval; a skipped cell (a policy that ignores the instruction) is marked
    ``n/a``; each policy's nominal rate is a dotted line in its colour."""
    axes, names = list(table["axes"]), list(table["policies"])
    by = {(c["axis"], c["policy"]): c for c in table["cells"]}
    width = 0.8 / max(len(names), 1)
    fig = _figure(1.5 + 0.7 * len(axes) * (0.5 + 0.25 * len(names)), 3.6)
    ax = fig.add_subplot(1, 1, 1)
    for j, name in enumerate(names):
        x = np.arange(len(axes)) + (j - (len(names) - 1) / 2) * width
        rate, lo, hi = (np.full(len(axes), np.nan) for _ in range(3))
        for i, a in enumerate(axes):
            c = by.get((a, name))
            if c is not None and "success_rate" in c:
                rate[i], (lo[i], hi[i]) = c["success_rate"], c["ci95"]
            elif c is not None:
                ax.text(x[i], 0.02, "n/a", ha="center", va="bottom", fontsize=7, rotation=90, color=f"C{j}")
        ok = np.isfinite(rate)
        ax.bar(x[ok], 100 * rate[ok], width * 0.9, color=f"C{j}", label=name,
               yerr=100 * np.stack([rate[ok] - lo[ok], hi[ok] - rate[ok]]), capsize=2, error_kw={"lw": 0.8})
        if ok[0]:
            ax.axhline(100 * rate[0], color=f"C{j}", ls=":", lw=0.8)
    ax.set_xticks(np.arange(len(axes)), axes, rotation=20, ha="right")
    ax.set_xlim(-0.5, len(axes) - 0.5)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success [%] (Wilson 95%)")
    ax.set_title(f"{table['task']}: {table['episodes']} episodes per cell", fontsize=9)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    return _save(fig, path)
