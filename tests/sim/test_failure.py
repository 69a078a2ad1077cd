"""Back-projection, object-region 3D error, ROC against scikit-learn, the online monitor and rollout records."""
import argparse
import json
import math

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from sawam.images import center_crop
from sawam.sim.failure import (
    FailureMonitor,
    backproject,
    bootstrap_auc,
    held_out_threshold,
    object_error,
    pixel_rays,
    roc_report,
    view_intrinsics,
)
from sawam.sim.records import iter_records, read_record, write_record

K = np.array([[30.0, 0.0, 15.5], [0.0, 28.0, 11.5], [0.0, 0.0, 1.0]])


def plane_depth(n, d, K, hw):
    """z-depth of the plane n . X = d seen by a camera at the origin (OpenCV axes)."""
    rays = pixel_rays(*hw, K)
    return d / (rays @ n)


def test_backprojected_plane_is_the_plane():
    n = np.array([0.1, -0.3, 1.0])
    n /= np.linalg.norm(n)
    depth = plane_depth(n, 0.8, K, (24, 32))
    mask = np.zeros((24, 32), bool)
    mask[4:20, 3:30] = True
    pts = backproject(depth, mask, K)
    assert pts.shape == (mask.sum(), 3)
    np.testing.assert_allclose(pts @ n, 0.8, atol=1e-12)
    # world frame: rotate 90 deg about z and translate; the plane moves with the camera
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [0.5, -0.2, 1.0]
    world = backproject(depth, mask, K, T)
    np.testing.assert_allclose((world - T[:3, 3]) @ (T[:3, :3] @ n), 0.8, atol=1e-12)
    holes = depth.copy()
    holes[5, 5] = 0.0
    assert len(backproject(holes, mask, K)) == mask.sum() - 1


def test_view_intrinsics_follow_the_centre_crop():
    n = np.array([0.2, 0.1, 1.0])
    n /= np.linalg.norm(n)
    depth = plane_depth(n, 1.0, K, (24, 32))
    np.testing.assert_array_equal(view_intrinsics(K, (24, 32), (24, 32)), K)
    out = center_crop(torch.from_numpy(depth), (16, 16)).numpy()
    Kc = view_intrinsics(K, (24, 32), (16, 16), crop_area=0.9)
    pts = backproject(out, None, Kc)
    # nearest-neighbour resampling moves a pixel by < 1 source pixel: the plane holds to ~1 %
    assert np.abs(pts @ n - 1.0).max() < 0.02


def test_object_error_methods():
    rng = np.random.default_rng(0)
    real = rng.uniform(0.3, 0.6, (20, 24))
    mask = np.zeros_like(real, bool)
    mask[5:15, 6:18] = True
    for method in ("pixel", "chamfer", "centroid"):
        assert object_error(real, real, mask, K, method=method) == 0.0
    pred = real + 0.1
    rays = np.linalg.norm(pixel_rays(20, 24, K)[mask], axis=-1)
    assert object_error(pred, real, mask, K) == pytest.approx(0.1 * rays.mean(), rel=1e-12)
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    assert object_error(pred, real, mask, K, T, method="chamfer") == pytest.approx(
        object_error(pred, real, mask, K, method="chamfer"), rel=1e-9)
    assert object_error(pred, real, mask, K, method="centroid") > 0.09
    assert math.isnan(object_error(pred, real, np.zeros_like(mask), K))
    assert math.isnan(object_error(pred, real, mask, K, min_pixels=1000))


def test_roc_report_matches_sklearn():
    rng = np.random.default_rng(0)
    success = rng.random(200) < 0.6
    errors = np.where(success, rng.gamma(2.0, 0.01, 200), rng.gamma(2.0, 0.025, 200))
    errors[:3] = np.nan
    rep = roc_report(errors, success, fpr=0.13)
    keep = np.isfinite(errors)
    assert rep["auc"] == pytest.approx(roc_auc_score(~success[keep], errors[keep]), abs=1e-12)
    assert rep["dropped"] == 3 and rep["n"] == 197
    op = rep["operating_point"]
    assert op["fpr"] <= 0.13 and rep["detection_at_fpr"] == op["tpr"]
    flagged = errors[keep] >= op["threshold"]
    s = success[keep]
    assert flagged[~s].mean() == pytest.approx(op["tpr"]) and flagged[s].mean() == pytest.approx(op["fpr"])
    better = [t for f, t in zip(rep["fpr"], rep["tpr"]) if f <= 0.13]
    assert op["tpr"] == max(better)
    perfect = roc_report([0.1, 0.2, 0.9, 1.0], [True, True, False, False])
    assert perfect["auc"] == 1.0 and perfect["detection_at_fpr"] == 1.0
    with pytest.raises(ValueError, match="both"):
        roc_report([0.1, 0.2], [True, True])


def test_failure_monitor_online():
    real = np.full((16, 16), 0.5)
    mask = np.zeros((16, 16), bool)
    mask[4:12, 4:12] = True
    mon = FailureMonitor(threshold=0.05, camera="wrist", K=K, min_pixels=10)
    assert mon.update(real + 0.01, real, mask) is False
    assert mon.update(real + 0.2, real, mask) is True and mon.flagged
    mon.reset()
    out = {"future_depth": {"wrist": torch.from_numpy(real[None] + 0.3)}}  # a predict_chunk output
    mon.expect(8, out)
    assert mon.observe(7, real, mask) is None
    assert mon.observe(8, real, mask) is True and mon.history[-1]["step"] == 8
    tiny = np.zeros_like(mask)
    tiny[0, 0] = True
    mon2 = FailureMonitor(0.05, K=K, mask_fn=lambda step, depth: tiny, min_pixels=10)
    assert mon2.update(real + 1.0, real) is False and math.isnan(mon2.history[0]["error"])


def _records(folder, n=12, seed=0):
    rng = np.random.default_rng(seed)
    for i in range(n):
        ok = i % 3 != 0
        real = rng.uniform(0.3, 0.6, (16, 16)).astype(np.float32)
        mask = np.zeros((16, 16), bool)
        mask[4:12, 3:13] = True
        pred = real + (0.005 if ok else 0.05) * (1 + rng.random())
        rgb = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
        write_record(folder / f"rollout_{i:03d}", pred, real, mask, K, ok, pred_rgb=rgb, real_rgb=rgb,
                     camera="wrist", task="PnP", seed=0, episode=i, steps=[40], horizon=16, event="grasp")


def test_record_roundtrip_and_json(tmp_path):
    _records(tmp_path, n=2)
    rec = read_record(tmp_path / "rollout_000.npz")[0]
    assert rec.success is False and rec.frames == 1 and rec.meta["format"] == "sawam-rollout-v1"
    assert rec.meta["camera"] == "wrist" and rec.pred_rgb.shape == (1, 16, 16, 3) and rec.K.shape == (1, 3, 3)
    assert rec.error() == pytest.approx(object_error(rec.pred_depth[0], rec.real_depth[0], rec.mask[0], K))
    (tmp_path / "online.json").write_text(json.dumps({"rollouts": [{"success": True, "object_error": 0.01},
                                                                   {"success": False, "object_error": None}]}))
    recs = list(iter_records(tmp_path))
    assert len(recs) == 4 and recs[0].error() == 0.01 and math.isnan(recs[1].error())  # sorted by name
    with pytest.raises(ValueError, match="real_depth"):
        write_record(tmp_path / "bad", np.ones((4, 4)), np.ones((5, 4)), np.ones((4, 4), bool), K, True)


def test_failure_cli_report(tmp_path, capsys):
    from sawam.analysis.cli import register

    _records(tmp_path / "rollouts")
    parser = argparse.ArgumentParser(prog="sawam")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["failure", "--rollouts", str(tmp_path / "rollouts"), "--out", str(tmp_path / "rep")])
    assert args.fn(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-2])
    assert summary["auc"] == 1.0 and summary["detection_at_fpr"] == 1.0
    rep = tmp_path / "rep"
    for name in ("summary.md", "results.json", "roc.png", "box.png", "examples.png"):
        assert (rep / name).is_file(), name
    res = json.loads((rep / "results.json").read_text())
    assert len(res["rollouts"]) == 12 and res["rollouts"][0]["task"] == "PnP"
    assert "AUC" in (rep / "summary.md").read_text()


def test_bootstrap_auc_covers_the_binormal_auc():
    """Failures' errors N(1, 1), successes' N(0, 1): the AUC is Phi(1 / sqrt 2) = 0.7602; the bootstrap
    interval holds it and is as wide as the Hanley-McNeil standard error says (+-1.96 SE)."""
    rng = np.random.default_rng(7)
    n = 400
    errors = np.concatenate([rng.normal(1.0, 1.0, n), rng.normal(0.0, 1.0, n), [np.nan] * 5])
    success = np.concatenate([np.zeros(n, bool), np.ones(n, bool), np.ones(5, bool)])
    b = bootstrap_auc(errors, success, n=500, seed=3)
    truth = 0.5 * math.erfc(-1 / 2)  # Phi(1/sqrt 2)
    a = b["auc"]
    q1, q2 = a / (2 - a), 2 * a * a / (1 + a)
    se = math.sqrt((a * (1 - a) + (n - 1) * (q1 - a * a) + (n - 1) * (q2 - a * a)) / (n * n))
    assert b["ci"][0] < truth < b["ci"][1] and b["ci"][0] < a < b["ci"][1]
    assert b["ci"][1] - b["ci"][0] == pytest.approx(2 * 1.96 * se, rel=0.2)
    assert b["resamples"] == 500 and b["skipped"] == 0 and b["p_value"] < 1e-20
    assert bootstrap_auc(errors, success, n=500, seed=3) == b  # seeded
    assert bootstrap_auc(errors, success, n=500, seed=4)["ci"] != b["ci"]


def test_bootstrap_auc_of_separated_classes_and_its_p_value():
    """Perfect separation: every resample has AUC 1. The p-value is the Mann-Whitney test's (scipy)."""
    from scipy.stats import mannwhitneyu

    b = bootstrap_auc([0.1, 0.2, 0.3, 0.8, 0.9], [True, True, True, False, False], n=200, seed=0)
    assert b["auc"] == 1.0 and b["ci"] == [1.0, 1.0] and b["skipped"] > 0 and b["resamples"] + b["skipped"] == 200
    rng = np.random.default_rng(1)
    e, s = rng.normal(0, 1, 60), rng.random(60) < 0.5
    e[~s] += 0.6
    ref = mannwhitneyu(e[~s], e[s], alternative="two-sided", method="asymptotic", use_continuity=False).pvalue
    assert bootstrap_auc(e, s, n=10)["p_value"] == pytest.approx(ref, rel=1e-9)
    with pytest.raises(ValueError, match="both successes and failures"):
        bootstrap_auc([0.1, 0.2], [True, True])


def test_held_out_threshold_counts_the_other_rollouts():
    """Choosing side: successes 0.1-0.4 (one at 0.9), failures 0.5-0.8; at target FPR 0.2 the threshold is
    0.5 (flags 4/4 failures and 1/5 successes). Scored side: failures 0.45, 0.6, 0.7 and successes 0.2, 0.55,
    0.3, 0.35 -> 2/3 detected, 1/4 false positives."""
    choose_e = [0.1, 0.2, 0.3, 0.4, 0.9, 0.5, 0.6, 0.7, 0.8]
    choose_s = [True] * 5 + [False] * 4
    score_e = [0.45, 0.6, 0.7, 0.2, 0.55, 0.3, 0.35, math.nan]
    score_s = [False, False, False, True, True, True, True, False]
    h = held_out_threshold(choose_e + score_e, choose_s + score_s, [True] * 9 + [False] * 8, fpr=0.2)
    assert h["threshold"] == pytest.approx(0.5) and h["chosen_on"]["tpr"] == 1.0
    assert h["chosen_on"]["fpr"] == pytest.approx(0.2)
    assert h["tpr"] == pytest.approx(2 / 3) and h["fpr"] == pytest.approx(0.25)
    assert (h["n_failure"], h["n_success"]) == (3, 4)
    with pytest.raises(ValueError, match="scored rollouts need both"):
        held_out_threshold([0.1, 0.9, 0.2], [True, False, True], [True, True, False])


def test_failure_cli_reanalyses_a_stored_report(tmp_path, capsys):
    """A report's results.json (per-rollout errors with run seeds, no arrays) is re-read: the bootstrap and
    the cross-seed threshold come from it; another --method than the stored one is refused."""
    from sawam.analysis.cli import register

    rng = np.random.default_rng(0)
    rows = []
    for seed in (300, 301):
        for i in range(40):
            ok = i % 3 != 0
            rows.append({"success": ok, "error": float(rng.normal(0.03 if ok else 0.06, 0.01)), "seed": seed})
    rows.append({"success": False, "error": None, "seed": 301})
    stored = tmp_path / "results.json"
    stored.write_text(json.dumps({"method": "pixel", "reduce": "mean", "rollouts": rows}))
    parser = argparse.ArgumentParser(prog="sawam")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["failure", "--rollouts", str(stored), "--out", str(tmp_path / "rep"),
                              "--bootstrap", "300", "--threshold-from", "300"])
    assert args.fn(args) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-2])
    e = [r["error"] for r in rows[:-1]]
    s = [r["success"] for r in rows[:-1]]
    assert out["auc"] == pytest.approx(roc_auc_score([not x for x in s], e))
    assert out["auc_bootstrap"] == bootstrap_auc(e, s, n=300, seed=0)
    split = out["held_out_threshold"]
    assert [x["chosen_on_seeds"] for x in split] == [[300], [301]]
    assert split[0]["tpr"] == held_out_threshold(e, s, [r["seed"] == 300 for r in rows[:-1]])["tpr"]
    assert "Threshold chosen on other rollouts" in (tmp_path / "rep" / "summary.md").read_text()
    for bad in (["--method", "chamfer"], ["--threshold-from", "300,301"], ["--threshold-from", "5"]):
        args = parser.parse_args(["failure", "--rollouts", str(stored), "--out", str(tmp_path / "r2"), *bad])
        with pytest.raises(ValueError, match="--method|--threshold-from"):
            args.fn(args)
