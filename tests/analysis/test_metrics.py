"""Depth and image metrics against reference implementations (numpy formulas, scikit-image) on fixed inputs."""
import math

import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from sawam.analysis.metrics import (
    WRIST_RANGES,
    DepthErrors,
    crop,
    depth_metrics,
    mask_bbox,
    masked_ssim,
    psnr,
    ssim,
    to_hwc,
)


def _images(seed=0, shape=(40, 52, 3)):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    base = np.stack([3 * xx + 2 * yy, 120 + 60 * np.sin(xx / 5.0), 255 - 4 * yy], -1)[..., :shape[2]]
    a = np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8)
    b = np.clip(a.astype(np.int64) + rng.integers(-40, 41, a.shape), 0, 255).astype(np.uint8)
    return a, b


def _sk_ssim(a, b, **kw):
    return structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=255,
                                 **kw)


@pytest.mark.parametrize("seed,shape", [(0, (40, 52, 3)), (1, (11, 11, 3)), (2, (64, 33, 3))])
def test_ssim_matches_scikit_image(seed, shape):
    a, b = _images(seed, shape)
    assert abs(ssim(a, b) - _sk_ssim(a, b, channel_axis=-1)) < 1e-6
    assert abs(ssim(a[..., 0], b[..., 0]) - _sk_ssim(a[..., 0], b[..., 0])) < 1e-6  # grayscale
    # channel-first torch input is the same image
    assert ssim(torch.from_numpy(a).permute(2, 0, 1), torch.from_numpy(b).permute(2, 0, 1)) == ssim(a, b)


def test_ssim_perfect_and_too_small():
    a, _ = _images()
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="11x11"):
        ssim(a[:10], a[:10])


def test_psnr_matches_scikit_image_and_masks():
    a, b = _images(3)
    assert psnr(b, a) == pytest.approx(peak_signal_noise_ratio(a, b, data_range=255), abs=1e-9)
    assert psnr(a, a) == math.inf
    mask = np.zeros(a.shape[:2], bool)
    mask[5:20, 10:30] = True
    mse = np.mean((a[mask].astype(np.float64) - b[mask]) ** 2)
    assert psnr(b, a, mask) == pytest.approx(10 * np.log10(255 ** 2 / mse), abs=1e-9)
    assert math.isnan(psnr(b, a, np.zeros_like(mask)))
    assert psnr(b / 255.0, a / 255.0, data_range=1.0) == pytest.approx(psnr(b, a), abs=1e-9)


def test_mask_bbox_and_masked_ssim():
    m = np.zeros((40, 50), bool)
    m[10:14, 20:23] = True
    assert mask_bbox(m) == (10, 14, 20, 23)
    assert mask_bbox(m, margin=2) == (8, 16, 18, 25)
    y0, y1, x0, x1 = mask_bbox(m, min_size=11)
    assert (y1 - y0, x1 - x0) == (11, 11) and y0 <= 10 and y1 >= 14 and x0 <= 20 and x1 >= 23
    corner = np.zeros((40, 50), bool)
    corner[0, 49] = True
    assert mask_bbox(corner, min_size=11) == (0, 11, 39, 50)  # shifted to stay inside
    assert mask_bbox(np.zeros((5, 5), bool)) is None
    a, b = _images(4, (40, 50, 3))
    box = mask_bbox(m, min_size=11)
    assert masked_ssim(b, a, m) == pytest.approx(_sk_ssim(crop(a, box), crop(b, box), channel_axis=-1), abs=1e-6)
    assert math.isnan(masked_ssim(a, b, np.zeros_like(m)))
    assert to_hwc(np.zeros((3, 8, 9))).shape == (8, 9, 3)


def _ref_depth(p, t):
    """The standard depth metrics written out in numpy (Eigen et al. 2014)."""
    ratio = np.maximum(p / t, t / p)
    return {"abs_rel": np.mean(np.abs(p - t) / t), "sq_rel": np.mean((p - t) ** 2 / t),
            "rmse": np.sqrt(np.mean((p - t) ** 2)), "rmse_log": np.sqrt(np.mean((np.log(p) - np.log(t)) ** 2)),
            "mae": np.mean(np.abs(p - t)), "delta1": np.mean(ratio < 1.25), "delta2": np.mean(ratio < 1.25 ** 2),
            "delta3": np.mean(ratio < 1.25 ** 3)}


def test_depth_metrics_match_numpy_over_valid_pixels():
    rng = np.random.default_rng(0)
    t = rng.uniform(0.1, 3.0, (24, 30))
    p = t * rng.uniform(0.6, 1.6, t.shape)
    t[0, :5] = 0.0
    t[1, 0] = np.nan
    p[2, :3] = np.inf
    mask = np.ones_like(t, bool)
    mask[20:] = False
    got = depth_metrics(p, t, mask)
    ok = np.isfinite(t) & (t > 0) & np.isfinite(p) & (p > 0) & mask
    ref = _ref_depth(p[ok], t[ok])
    assert got["n"] == ok.sum()
    for k, v in ref.items():
        assert got[k] == pytest.approx(v, rel=1e-12), k
    perfect = depth_metrics(t, t)
    assert perfect["abs_rel"] == perfect["rmse"] == perfect["rmse_log"] == 0 and perfect["delta1"] == 1


def test_depth_errors_pool_and_bin_exactly():
    rng = np.random.default_rng(1)
    ts = [rng.uniform(0.05, 2.5, (16, 16)) for _ in range(3)]
    ps = [t + rng.normal(0, 0.05, t.shape) for t in ts]
    ps = [np.where(p > 0, p, 0.01) for p in ps]
    acc, parts = DepthErrors.ranges(WRIST_RANGES), []
    for p, t in zip(ps, ts):
        acc.update(p, t)
        parts.append(DepthErrors().update(p, t))
    P, T = np.concatenate([p.ravel() for p in ps]), np.concatenate([t.ravel() for t in ts])
    merged = parts[0].merge(parts[1]).merge(parts[2]).metrics()
    for k, v in _ref_depth(P, T).items():
        assert acc.metrics()[k] == pytest.approx(v, rel=1e-12)
        assert merged[k] == pytest.approx(v, rel=1e-12)
    for (lo, hi, m), (_, _, label) in zip(acc.bins(), WRIST_RANGES):
        sel = (T >= lo) & (T < hi)
        assert m["n"] == sel.sum(), label
        assert m["abs_rel"] == pytest.approx(_ref_depth(P[sel], T[sel])["abs_rel"], rel=1e-12)
    empty = DepthErrors([5.0, 6.0]).update(ps[0], ts[0]).metrics()
    assert empty["n"] == 0 and math.isnan(empty["abs_rel"])
