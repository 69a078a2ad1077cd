"""sawam.depth_fit: the one codec factory. Bounds come from the data (dataset statistics, a saved codec, or
depth arrays / streams), mode and fill rule from the config; RGB-only configs get no codec."""
import numpy as np
import pytest
import torch

from sawam.data.stats import compute_stats
from sawam.depth import DepthCodec
from sawam.depth_fit import depth_codec_for, fit_codec
from sawam.formats.episode import EpisodeList
from tests.formats.rgbd_episodes import make_episodes
from tests.helpers import micro_config


def _depths(eps):
    return {c: np.concatenate([e.depth[c] for e in eps]) for c in eps[0].depth}


def test_the_config_sets_mode_and_fill_whatever_the_data():
    eps = make_episodes(3, steps=6, size=16)
    stats = compute_stats(EpisodeList(eps))
    cfg = micro_config(**{"policy.depth_mode": "inverse", "policy.depth_fill": "near"})
    streamed = {c: (e.depth[c] for e in eps) for c in eps[0].depth}
    for data in (stats, _depths(eps), streamed, stats.depth_codec("log", "far")):
        codec = depth_codec_for(cfg, data)
        assert (codec.mode, codec.fill) == ("inverse", "near"), type(data).__name__
    # a hole encodes as the near bound's code under fill="near": +1 for the inverse mode (near -> +1)
    hole = np.zeros((1, 4, 4), np.float32)
    assert np.all(depth_codec_for(cfg, stats).encode(hole, "wrist") == 1.0)
    assert depth_codec_for(micro_config(**{"policy.with_depth": False}), stats) is None


def test_bounds_come_from_the_data():
    eps = make_episodes(3, steps=6, size=16)
    stats = compute_stats(EpisodeList(eps))
    exact = fit_codec(_depths(eps))
    assert exact.bounds == DepthCodec.fit(_depths(eps)).bounds  # exact percentiles of the arrays
    from_stats = fit_codec(stats, "linear")
    assert from_stats.bounds == stats.depth_codec().bounds and from_stats.mode == "linear"
    for cam, (a, b) in exact.bounds.items():  # the statistics' histogram: 0.025 % resolution
        assert from_stats.bounds[cam] == pytest.approx((a, b), rel=1e-3)
    torch_in = fit_codec({c: torch.from_numpy(d) for c, d in _depths(eps).items()})
    assert torch_in.bounds == exact.bounds


def test_a_saved_codec_keeps_its_bounds_and_statistics_and_is_not_changed():
    saved = fit_codec(_depths(make_episodes(2, steps=4, size=16)), "log", "far")
    moved = fit_codec(saved, "linear", "near")
    assert moved.bounds == saved.bounds and moved.percentiles == saved.percentiles and moved.stats == saved.stats
    moved.stats["wrist"]["valid_pixels"] = -1
    assert saved.stats["wrist"]["valid_pixels"] > 0 and (saved.mode, saved.fill) == ("log", "far")


def test_bad_data_and_bad_settings_are_named():
    with pytest.raises(TypeError, match="expected DatasetStats, DepthCodec or"):
        fit_codec([np.ones((2, 4, 4))])
    with pytest.raises(ValueError, match="depth fill rule 'sideways'"):
        fit_codec({"wrist": np.linspace(0.1, 2, 32).reshape(2, 4, 4)}, fill="sideways")
    with pytest.raises(ValueError, match="camera 'wrist': no valid depth pixels"):
        fit_codec({"wrist": np.zeros((2, 4, 4))})


def test_a_policy_camera_missing_from_the_data_is_named_with_both_lists():
    eps = make_episodes(2, steps=4, size=16)
    stats = compute_stats(EpisodeList(eps))
    cfg = micro_config(**{"policy.cameras": ["wrist", "front"]})
    with pytest.raises(ValueError, match=r"cameras \['front'\] of the policy \(policy.cameras \['wrist', 'front'\]\) "
                                         r"are not in the depth data, whose cameras are \['wrist', 'agentview'\]"):
        depth_codec_for(cfg, stats)
