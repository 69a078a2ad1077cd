"""Object-centric 3D prediction error versus rollout success (paper Fig. 5) and an online failure monitor.

Camera model (OpenCV pinhole, as ``sawam.sim.render`` and ``Episode.intrinsics``): pixel (u, v) = (column,
row) has its centre at integer coordinates; a pixel with z-depth ``z`` (metres along the optical axis)
back-projects to ``X_cam = z * K^-1 [u, v, 1]^T`` and, with a camera-to-world ``T`` (OpenCV axes),
``X_world = T[:3,:3] X_cam + T[:3,3]``.

Object-region error of a predicted and a realised depth map of the SAME camera and view, inside the
target object's mask (metres; NaN when fewer than ``min_pixels`` pixels qualify):

    "pixel"     (default) mean over mask pixels valid in both maps of ||X_pred(u,v) - X_real(u,v)||
                = |z_pred - z_real| * ||K^-1 [u,v,1]||: per-pixel correspondences along the same ray;
    "chamfer"   symmetric Chamfer distance (mean of the two mean nearest-neighbour distances) between the
                two back-projected point sets, each over the mask pixels valid in its own map;
    "centroid"  distance between the two point sets' centroids.

All three are invariant to a rigid transform, so ``cam_to_world`` changes nothing (it is accepted so
callers can pass world-frame records unchanged). The predicted depth must be in the view the real depth,
mask and ``K`` describe: :func:`view_intrinsics` gives ``K`` after the policy's resize / centre crop.

Detection (:func:`roc_report`): a failure is the positive class and the error the score, so "flag the
rollout when error >= threshold"; scikit-learn's ``roc_curve`` / ``roc_auc_score``. Its uncertainty:
:func:`bootstrap_auc` (percentile bootstrap over rollouts); an operating point scored on rollouts it was not
chosen on: :func:`held_out_threshold`.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ..batch import to_numpy
from ..depth import valid_mask

METHODS = ("pixel", "chamfer", "centroid")


def _np(x, dtype=None) -> np.ndarray:
    a = to_numpy(x)
    return a.astype(dtype) if dtype is not None else a


def _check_k(K) -> np.ndarray:
    K = _np(K, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] == 0 or K[1, 1] == 0:
        raise ValueError(f"intrinsics must be a finite 3x3 pinhole K, got {K.tolist() if K.size < 10 else K.shape}")
    return K


def pixel_rays(h: int, w: int, K) -> np.ndarray:
    """``H,W,3`` float64: ``K^-1 [u, v, 1]`` per pixel (the point at z-depth 1)."""
    K = _check_k(K)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T


def backproject(depth, mask=None, K=None, cam_to_world=None) -> np.ndarray:
    """``N,3`` float64 points of the pixels of ``depth`` (``H,W`` m) where ``mask`` (``H,W`` bool, optional)
    holds and the depth is valid, in row-major pixel order; camera frame, or world with ``cam_to_world``."""
    if K is None:
        raise ValueError("backproject needs the camera intrinsics K (3x3)")
    d = _np(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be H,W metres, got shape {d.shape}")
    m = valid_mask(d)
    if mask is not None:
        mk = _np(mask).astype(bool)
        if mk.shape != d.shape:
            raise ValueError(f"mask {mk.shape} does not match depth {d.shape}")
        m &= mk
    pts = pixel_rays(*d.shape, K)[m] * d[m][:, None]
    if cam_to_world is not None:
        T = _np(cam_to_world, np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"cam_to_world must be 4x4, got {T.shape}")
        pts = pts @ T[:3, :3].T + T[:3, 3]
    return pts


def _nearest_mean(a: np.ndarray, b: np.ndarray, chunk: int = 2048) -> float:
    """Mean over ``a`` of the distance to the nearest point of ``b``."""
    try:
        from scipy.spatial import cKDTree

        return float(cKDTree(b).query(a)[0].mean())
    except ImportError:  # pragma: no cover - scipy ships with scikit-image / scikit-learn
        out = [np.sqrt(((a[i:i + chunk, None] - b[None]) ** 2).sum(-1)).min(1) for i in range(0, len(a), chunk)]
        return float(np.concatenate(out).mean())


def object_error(pred_depth, real_depth, mask, K, cam_to_world=None, method: str = "pixel",
                 min_pixels: int = 1) -> float:
    """Object-region 3D error in metres (module docstring); NaN with fewer than ``min_pixels`` pixels."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    p, r = _np(pred_depth, np.float64), _np(real_depth, np.float64)
    if p.shape != r.shape or p.ndim != 2:
        raise ValueError(f"predicted {p.shape} and realised {r.shape} depth must be the same H,W")
    m = _np(mask).astype(bool)
    if m.shape != p.shape:
        raise ValueError(f"mask {m.shape} does not match depth {p.shape}")
    if method == "pixel":
        both = m & valid_mask(p) & valid_mask(r)
        if both.sum() < max(min_pixels, 1):
            return math.nan
        ray_len = np.linalg.norm(pixel_rays(*p.shape, K)[both], axis=-1)
        return float(np.mean(np.abs(p[both] - r[both]) * ray_len))
    a, b = backproject(p, m, K, cam_to_world), backproject(r, m, K, cam_to_world)
    if min(len(a), len(b)) < max(min_pixels, 1):
        return math.nan
    if method == "centroid":
        return float(np.linalg.norm(a.mean(0) - b.mean(0)))
    return 0.5 * (_nearest_mean(a, b) + _nearest_mean(b, a))


def view_intrinsics(K, in_hw: tuple[int, int], out_hw: tuple[int, int], crop_area: float | None = None) -> np.ndarray:
    """``K`` of an ``in_hw`` image after the centred crop of ``crop_area`` (None: no crop; the policy's
    test-time view uses 0.9) resized to ``out_hw`` (pixel-centre convention, as ``sawam.images``' crop warp)."""
    K = _check_k(K).copy()
    (H, W), (h, w) = in_hw, out_hw
    s = math.sqrt(crop_area) if crop_area else 1.0
    for axis, size, out in ((0, W, w), (1, H, h)):
        f = out / (s * size)
        K[axis, axis] *= f
        K[axis, 2] = (K[axis, 2] + 0.5 - size * (1 - s) / 2) * f - 0.5
    return K


# ---------------------------------------------------------------------------------------------- ROC
def roc_report(errors: Sequence[float], success: Sequence[bool], fpr: float = 0.13) -> dict[str, Any]:
    """ROC of detecting FAILURES by a threshold on ``errors`` (higher error = more likely a failure).

    Returns ``auc``, the curve (``fpr``, ``tpr``, ``thresholds``; the first threshold is +inf, flag
    nothing), ``operating_point`` = the highest detection rate whose false-positive rate is <= ``fpr``
    (``{"threshold", "tpr", "fpr", "target_fpr"}``, rule: flag when error >= threshold),
    ``detection_at_fpr`` (its ``tpr``), counts and per-class error statistics. Rollouts with a NaN error
    are left out (counted in ``dropped``). Needs at least one success and one failure.
    """
    from sklearn.metrics import roc_auc_score, roc_curve

    e, s = np.asarray(errors, np.float64), np.asarray(success, bool)
    if e.shape != s.shape or e.ndim != 1:
        raise ValueError(f"errors {e.shape} and success {s.shape} must be equal-length 1-D sequences")
    keep = np.isfinite(e)
    e, s = e[keep], s[keep]
    if s.all() or (~s).all():
        raise ValueError(f"ROC needs both successes and failures; got {int(s.sum())} successes and "
                         f"{int((~s).sum())} failures with a finite error")
    y = (~s).astype(int)
    f, t, thr = roc_curve(y, e, drop_intermediate=False)
    ok = np.flatnonzero(f <= fpr + 1e-12)
    i = int(ok[np.lexsort((f[ok], -t[ok]))[0]])

    def stats(x: np.ndarray) -> dict[str, float]:
        return {"n": int(len(x)), "mean": float(x.mean()), "median": float(np.median(x)),
                "q25": float(np.percentile(x, 25)), "q75": float(np.percentile(x, 75))}

    return {"auc": float(roc_auc_score(y, e)), "fpr": f.tolist(), "tpr": t.tolist(), "thresholds": thr.tolist(),
            "operating_point": {"threshold": float(thr[i]), "tpr": float(t[i]), "fpr": float(f[i]), "target_fpr": fpr},
            "detection_at_fpr": float(t[i]), "n": int(len(e)), "n_success": int(s.sum()),
            "n_failure": int((~s).sum()), "dropped": int((~keep).sum()),
            "success_error": stats(e[s]), "failure_error": stats(e[~s])}


def bootstrap_auc(errors: Sequence[float], success: Sequence[bool], n: int = 2000, seed: int = 0,
                  level: float = 0.95) -> dict[str, Any]:
    """Percentile bootstrap interval of the failure-detection AUC (:func:`roc_report`): the rollouts with a
    finite error are resampled with replacement ``n`` times (``numpy.random.default_rng(seed)``), the AUC
    recomputed on each, and the ``(1 - level) / 2`` and ``(1 + level) / 2`` percentiles taken. A resample
    without both outcomes has no AUC and is skipped (``skipped``). Returns ``auc`` (on all rollouts), ``ci``,
    ``resamples``, ``skipped``, ``seed``, ``level`` and ``p_value``: the two-sided p of AUC = 0.5 (the
    Mann-Whitney U test, normal approximation without tie correction: ``z = (AUC - 1/2) / sqrt((n1 + n0 + 1) /
    (12 n1 n0))``)."""
    from sklearn.metrics import roc_auc_score

    if not (isinstance(n, int) and n >= 1) or not 0 < level < 1:
        raise ValueError(f"bootstrap_auc: needs n >= 1 resamples and 0 < level < 1, got n={n!r}, level={level!r}")
    e, s = np.asarray(errors, np.float64), np.asarray(success, bool)
    if e.shape != s.shape or e.ndim != 1:
        raise ValueError(f"errors {e.shape} and success {s.shape} must be equal-length 1-D sequences")
    keep = np.isfinite(e)
    y, e = (~s[keep]).astype(int), e[keep]
    if y.all() or not y.any():
        raise ValueError(f"bootstrap_auc needs both successes and failures with a finite error; got "
                         f"{int((y == 0).sum())} successes and {int(y.sum())} failures")
    rng, aucs = np.random.default_rng(seed), []
    for _ in range(n):
        i = rng.integers(0, len(e), len(e))
        if 0 < y[i].sum() < len(i):
            aucs.append(roc_auc_score(y[i], e[i]))
    if not aucs:
        raise ValueError(f"bootstrap_auc: none of the {n} resamples had both outcomes")
    lo, hi = np.percentile(aucs, [50 * (1 - level), 50 * (1 + level)])
    auc, n1, n0 = float(roc_auc_score(y, e)), int(y.sum()), int((y == 0).sum())
    z = (auc - 0.5) / math.sqrt((n1 + n0 + 1) / (12 * n1 * n0))
    return {"auc": auc, "ci": [float(lo), float(hi)], "resamples": len(aucs), "skipped": n - len(aucs),
            "seed": seed, "level": level, "p_value": math.erfc(abs(z) / math.sqrt(2))}


def held_out_threshold(errors: Sequence[float], success: Sequence[bool], choose: Sequence[bool],
                       fpr: float = 0.13) -> dict[str, Any]:
    """The operating point chosen on some rollouts and scored on the others: the threshold of
    :func:`roc_report` at target ``fpr`` over the rollouts where ``choose`` is True, then, on the rollouts where
    it is False, the share of failures flagged (``tpr``: error >= threshold) and of successes flagged
    (``fpr``). Rollouts with a NaN error are left out of both sides. Returns ``threshold``,
    ``chosen_on`` (the operating point on the choosing rollouts), ``tpr``, ``fpr``, ``n_failure``,
    ``n_success`` (scored side)."""
    e, s, c = (np.asarray(errors, np.float64), np.asarray(success, bool), np.asarray(choose, bool))
    if not (e.shape == s.shape == c.shape) or e.ndim != 1:
        raise ValueError(f"errors {e.shape}, success {s.shape} and choose {c.shape} must be equal-length 1-D")
    op = roc_report(e[c], s[c], fpr=fpr)["operating_point"]
    keep = ~c & np.isfinite(e)
    e, s = e[keep], s[keep]
    if s.all() or (~s).all():
        raise ValueError(f"held_out_threshold: the scored rollouts need both outcomes with a finite error; got "
                         f"{int(s.sum())} successes and {int((~s).sum())} failures")
    flag = e >= op["threshold"]
    return {"threshold": op["threshold"], "chosen_on": op, "tpr": float(flag[~s].mean()),
            "fpr": float(flag[s].mean()), "n_failure": int((~s).sum()), "n_success": int(s.sum())}


def markdown_roc(rep: Mapping[str, Any], unit: str = "m") -> str:
    op = rep["operating_point"]
    lines = ["| rollouts | successes | failures | AUC | detection @ FPR | threshold | median error success | "
             "median error failure |", "|---|---|---|---|---|---|---|---|",
             f"| {rep['n']} | {rep['n_success']} | {rep['n_failure']} | {rep['auc']:.3f} | "
             f"{op['tpr']:.1%} @ {op['fpr']:.1%} (target {op['target_fpr']:.1%}) | {op['threshold']:.4g} {unit} | "
             f"{rep['success_error']['median']:.4g} {unit} | {rep['failure_error']['median']:.4g} {unit} |"]
    if rep.get("dropped"):
        lines.append(f"\n{rep['dropped']} rollouts had no valid object pixels (NaN error) and are left out.")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- online
def _depth_of(x, camera: str) -> np.ndarray:
    """``H,W`` from ``H,W`` / ``1,H,W`` arrays, ``{camera: ...}`` or a ``predict_chunk`` output (``future_depth``)."""
    if isinstance(x, Mapping):
        if "future_depth" in x:
            x = x["future_depth"]
        if camera not in x:
            raise KeyError(f"no depth for camera {camera!r} (have {sorted(x)})")
        x = x[camera]
    d = _np(x, np.float64)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise ValueError(f"expected one H,W depth map for camera {camera!r}, got shape {d.shape}")
    return d


class FailureMonitor:
    """Early-failure monitor: flags a chunk whose predicted future depth disagrees with the depth later
    observed at the predicted step by more than ``threshold`` metres inside the target object's mask.

    Direct use: ``flag = monitor.update(predicted, observed, mask, K)``. Scheduled use in a rollout loop:
    at a new chunk at step ``t`` call ``monitor.expect(t + H, out)`` (``out``: ``predict_chunk(...,
    return_future=True)`` or a depth map), and every step ``monitor.observe(step, depth, mask, K)``, which
    compares (and returns the flag) when a prediction is due, else returns None. ``mask_fn(step, depth)``
    supplies the mask when none is passed (e.g. the simulator's segmentation of the target object).
    ``history`` keeps ``{"step", "error", "flag"}`` per comparison; ``flagged`` is True once any flag fired.
    A comparison with fewer than ``min_pixels`` object pixels gives a NaN error and never flags.
    """

    def __init__(self, threshold: float, camera: str = "wrist", method: str = "pixel", K=None,
                 mask_fn: Callable[[int | None, np.ndarray], Any] | None = None, min_pixels: int = 20) -> None:
        if not (isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold >= 0):
            raise ValueError(f"threshold must be a finite number >= 0 (metres), got {threshold!r}")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.threshold, self.camera, self.method = float(threshold), camera, method
        self.K = None if K is None else _check_k(K)
        self.mask_fn, self.min_pixels = mask_fn, int(min_pixels)
        self.reset()

    def reset(self) -> None:
        self.history: list[dict[str, Any]] = []
        self.pending: dict[int, np.ndarray] = {}
        self.flagged = False

    def update(self, predicted_depth, observed_depth, mask=None, K=None, step: int | None = None) -> bool:
        pred, obs = _depth_of(predicted_depth, self.camera), _depth_of(observed_depth, self.camera)
        if mask is None:
            if self.mask_fn is None:
                raise ValueError("FailureMonitor.update needs the object mask (or a mask_fn)")
            mask = self.mask_fn(step, obs)
        k = self.K if K is None else _check_k(K)
        if k is None:
            raise ValueError("FailureMonitor needs the intrinsics K (at construction or per call)")
        err = object_error(pred, obs, mask, k, method=self.method, min_pixels=self.min_pixels)
        flag = bool(math.isfinite(err) and err > self.threshold)
        self.flagged |= flag
        self.history.append({"step": step, "error": err, "flag": flag})
        return flag

    def expect(self, due_step: int, predicted) -> None:
        """Remember the depth predicted for step ``due_step`` (replaces an earlier one for that step)."""
        self.pending[int(due_step)] = _depth_of(predicted, self.camera)

    def observe(self, step: int, observed_depth, mask=None, K=None) -> bool | None:
        """Compare the prediction due at ``step`` (if any) with ``observed_depth``; None when none is due."""
        pred = self.pending.pop(int(step), None)
        if pred is None:
            return None
        return self.update(pred, observed_depth, mask, K, step=int(step))
