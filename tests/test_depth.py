"""DepthCodec (paper eqs. 2-3): round trip, monotonicity, range, holes, bounds, persistence."""
import json

import numpy as np
import pytest
import torch

from sawam import DepthCodec
from sawam.depth import MODES, DepthHistogram


@pytest.fixture()
def depths():
    rng = np.random.default_rng(0)
    return {"wrist": rng.uniform(0.05, 1.5, (4, 16, 16)), "agentview": rng.uniform(0.5, 3.0, (4, 16, 16))}


def test_fit_bounds_are_p2_p98_of_valid_pixels(depths):
    d = depths["wrist"].copy()
    d[0, :4] = 0.0
    d[1, :2] = np.nan
    d[2, :1] = np.inf
    d[3, :1] = -1.0
    codec = DepthCodec.fit({"wrist": d}, mode="log")
    valid = d[np.isfinite(d) & (d > 0)]
    assert codec.bounds["wrist"] == pytest.approx(tuple(np.percentile(valid, [2, 98])), rel=1e-12)
    assert codec.stats["wrist"]["valid_pixels"] == valid.size


@pytest.mark.parametrize("mode", MODES)
def test_float64_round_trip_is_exact_on_the_bounds(depths, mode):
    codec = DepthCodec.fit(depths, mode=mode)
    a, b = codec.bounds["wrist"]
    z = np.linspace(a, b, 10001)
    img = codec.encode(z[None, None], "wrist", dtype=torch.float64)  # B=1, H=1, W=10001
    back = codec.decode(img, "wrist")
    assert img.dtype == np.float64 and img.shape == (1, 3, 1, 10001) and back.shape == (1, 1, 10001)
    assert np.max(np.abs(back[0, 0] - z) / z) < 1e-9


@pytest.mark.parametrize("mode", MODES)
def test_encode_is_monotone_in_range_and_three_equal_channels(depths, mode):
    codec = DepthCodec.fit(depths, mode=mode)
    z = torch.linspace(0.01, 5.0, 2000)[None]  # H=1, W=2000, beyond both bounds: clipped
    img = codec.encode(z, "wrist")
    assert img.dtype == torch.float32 and img.shape == (3, 1, 2000)
    assert img.min() >= -1.0 and img.max() <= 1.0
    assert img.min() == -1.0 and img.max() == 1.0  # the clip reaches both ends
    assert torch.equal(img[0], img[1]) and torch.equal(img[1], img[2])
    diffs = torch.diff(img[0, 0].double()) * (-1 if mode == "inverse" else 1)  # inverse: near -> +1 (eq. 3)
    assert (diffs >= 0).all() and (diffs > 0).sum() > 500


def test_modes_allocate_resolution_as_the_paper_says(depths):
    """Near-field resolution: inverse > log > linear (sensitivity 1/z^2, 1/z, constant)."""
    near = {}
    for mode in MODES:
        codec = DepthCodec.fit(depths, mode=mode)
        a, b = codec.bounds["wrist"]
        z = torch.tensor([[a, a * 1.01]], dtype=torch.float64)
        near[mode] = abs(float(torch.diff(codec.encode(z, "wrist", dtype=torch.float64)[0, 0])))  # channel 0, row 0
    assert near["inverse"] > near["log"] > near["linear"] > 0


def test_holes_never_become_nan_and_follow_the_fill_rule(depths):
    d = torch.tensor(depths["wrist"][0], dtype=torch.float32)
    d[0, 0], d[0, 1], d[0, 2], d[0, 3] = 0.0, float("nan"), float("inf"), -0.5
    for fill, code in (("far", 1.0), ("near", -1.0)):
        codec = DepthCodec.fit(depths, mode="log", fill=fill)
        img, valid = codec.encode(d, "wrist", return_mask=True)
        assert torch.isfinite(img).all()
        assert valid[0, :4].tolist() == [False] * 4 and bool(valid[1:].all())
        assert torch.all(img[:, 0, :4] == code)  # img: 3,H,W
        back = codec.decode(img, "wrist")
        assert torch.isfinite(back).all()


def test_decode_handles_out_of_range_and_nan_predictions(depths):
    codec = DepthCodec.fit(depths, mode="log")
    a, b = codec.bounds["wrist"]
    img = torch.tensor([[[-3.0, 3.0, float("nan")]]]).expand(3, 1, 3)  # 3,H=1,W=3
    z = codec.decode(img, "wrist")[0]
    mid = codec.decode(torch.zeros(3, 1, 1), "wrist").item()
    assert z.tolist() == pytest.approx([a, b, mid])


def test_unknown_camera_is_named(depths):
    codec = DepthCodec.fit(depths)
    with pytest.raises(KeyError, match="'left'.*agentview.*wrist"):
        codec.encode(np.ones((2, 2)), "left")


def test_implausible_metres_and_empty_cameras_are_errors(depths):
    with pytest.raises(ValueError, match="millimetres"):
        DepthCodec.fit({"wrist": depths["wrist"] * 1000.0})
    with pytest.raises(ValueError, match="no valid depth"):
        DepthCodec.fit({"wrist": np.zeros((2, 4, 4))})
    with pytest.raises(ValueError, match="constant"):
        DepthCodec.fit({"wrist": np.ones((2, 4, 4))})
    with pytest.raises(ValueError, match="mode"):
        DepthCodec.fit(depths, mode="sqrt")


def test_save_load_round_trip_and_fingerprint(tmp_path, depths):
    codec = DepthCodec.fit(depths, mode="inverse", fill="near")
    codec.save(tmp_path / "codec.json")
    again = DepthCodec.load(tmp_path / "codec.json")
    assert again.bounds == codec.bounds and again.mode == "inverse" and again.fill == "near"
    x = depths["agentview"][0]
    assert np.array_equal(again.encode(x, "agentview"), codec.encode(x, "agentview"))
    assert again.fingerprint() == codec.fingerprint()
    assert DepthCodec.fit(depths, mode="log").fingerprint() != codec.fingerprint()
    (tmp_path / "bad.json").write_text(json.dumps({"mode": "log"}))
    with pytest.raises(ValueError, match="bad.json"):
        DepthCodec.load(tmp_path / "bad.json")


def test_streaming_fit_matches_exact_percentiles(depths):
    """One pass over chunks (the dataset statistics path) agrees with np.percentile to 0.03 %."""
    d = np.random.default_rng(1).lognormal(-0.5, 0.6, (50, 64, 64))  # 204,800 pixels
    exact = DepthCodec.fit({"wrist": d}).bounds["wrist"]
    streamed = DepthCodec.fit({"wrist": (frame for frame in d)}).bounds["wrist"]
    assert streamed == pytest.approx(exact, rel=3e-4)
    h = DepthHistogram()
    h.update(np.array([0.0, np.nan, 1.0]))
    assert h.total == 1
