"""World-model evaluation: an oracle gives the ideal scores (so steps, views and masks line up), tiny real
policies (RGB-D and RGB-only, random weights) run end to end and compare side by side, and the CLIs."""
import argparse
import json
import math

import numpy as np
import pytest
import torch

from sawam import SAWAMPolicy
from sawam.analysis.worldmodel import (
    evaluate_world_model,
    held_out_episodes,
    markdown_comparison,
    sample_steps,
    save_examples,
)
from sawam.data.augment import policy_view
from sawam.data.samples import future_index
from sawam.depth import DepthCodec
from tests.formats.rgbd_episodes import make_episode, write_robomimic
from tests.helpers import micro_config


class MemorySource:
    path = "memory"

    def __init__(self, episodes):
        self.eps = episodes

    def __len__(self):
        return len(self.eps)

    def lengths(self):
        return [e.length for e in self.eps]

    def episode(self, i, rgb=True):
        return self.eps[i]


def _episodes(n=4, size=32, steps=12):
    eps = []
    for s in range(n):
        ep = make_episode(s, steps=steps, size=size)
        ep.proprio[:, 0] = np.arange(steps)  # lets the oracle find the step
        ep.meta["masks"] = {c: ep.depth[c] < np.nanmedian(np.where(np.isfinite(ep.depth[c]), ep.depth[c], np.nan))
                            for c in ep.rgb}
        eps.append(ep)
    return eps


class Oracle:
    """Returns the true future frame (t' = min(t+H, T-1)) in the policy's view: a perfect world model."""

    def __init__(self, cfg, episode):
        self.cfg, self.ep = cfg, episode
        self.codec = DepthCodec(bounds={c: (0.05, 5.0) for c in cfg.policy.cameras})

    def predict_chunk(self, obs, return_future, seed=None, num_steps=None, crop=False):
        ts = [int(p) for p in obs["proprio"][:, 0]]
        tf = [future_index(t, self.ep.length, self.cfg.policy.action_horizon) for t in ts]
        rgb, depth = {}, {}
        for c in self.cfg.policy.cameras:
            r, d, _ = policy_view(self.cfg, torch.from_numpy(self.ep.rgb[c][tf].transpose(0, 3, 1, 2).copy()),
                                  torch.from_numpy(self.ep.depth[c][tf]), None, crop)
            rgb[c], depth[c] = r, d
        return {"future_rgb": rgb, "future_depth": depth}


@pytest.mark.parametrize("size,crop", [(32, True), (48, False)])
def test_oracle_scores_ideal(size, crop):
    cfg = micro_config()
    src = MemorySource(_episodes(size=size))
    steps = sample_steps(src, [1, 2], 6, seed=0)
    # one oracle per episode: evaluate each episode's steps separately
    for e in (1, 2):
        mine = [(ee, t) for ee, t in steps if ee == e]
        if not mine:
            continue
        res = evaluate_world_model(Oracle(cfg, src.eps[e]), src, steps=mine, crop_view=crop, batch_size=2)
        for c in cfg.policy.cameras:
            m = res.cameras[c]
            assert m["psnr"] == math.inf and m["ssim"] == pytest.approx(1.0) and m["lpips"] is None
            assert m["psnr_m"] == math.inf and m["ssim_m"] == pytest.approx(1.0) and m["psnr_m_n"] == len(mine)
            assert res.depth[c]["abs_rel"] == 0.0 and res.depth[c]["n"] > 0 and res.depth_masked[c]["rmse"] == 0.0
        assert res.groups["W"]["psnr"] == math.inf and res.groups["F"]["depth_abs_rel"] == 0.0
        assert [s[2] for s in res.samples] == [future_index(t, 12, cfg.policy.action_horizon) for _, t in mine]


def test_tiny_policies_side_by_side(tmp_path):
    cfg = micro_config(**{"diffusion.num_steps": 2})
    src = MemorySource(_episodes(n=4))
    codec = DepthCodec.fit({c: np.concatenate([e.depth[c] for e in src.eps]) for c in cfg.policy.cameras})
    rgbd = SAWAMPolicy.build(cfg, codec=codec)
    rgb = SAWAMPolicy.build(cfg.replace(**{"policy.with_depth": False}))
    held = held_out_episodes(src, cfg)
    assert len(held) == 1
    steps = sample_steps(src, held, 3, seed=0)
    a = evaluate_world_model(rgbd, src, steps=steps, name="SA-WAM (RGB-D)", examples=2)
    b = evaluate_world_model(rgb, src, steps=steps, name="RGB only")
    for r in (a, b):
        for c in cfg.policy.cameras:
            assert np.isfinite(r.cameras[c]["psnr"]) and -1 <= r.cameras[c]["ssim"] <= 1
            assert r.cameras[c]["lpips"] is None
    assert np.isfinite(a.depth["wrist"]["abs_rel"]) and a.depth["wrist"]["abs_rel"] > 0 and not b.depth
    md = markdown_comparison([a, b])
    assert "| SA-WAM (RGB-D) |" in md and "(RGB only)" in md and "unavailable" in md
    assert len(a.examples) == 4  # 2 samples x 2 cameras
    assert save_examples(a, tmp_path / "ex.png").stat().st_size > 1000
    json.dumps(a.to_dict(), default=str)


def _run(*argv):
    from sawam.analysis.cli import register

    parser = argparse.ArgumentParser(prog="sawam")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args([str(x) for x in argv])
    return args.fn(args)


def test_roundtrip_and_worldmodel_cli(tmp_path, capsys):
    eps = [make_episode(s, steps=8, size=32) for s in range(3)]
    data = write_robomimic(tmp_path / "d.hdf5", eps)
    cfg = micro_config(**{"diffusion.num_steps": 1})
    pol = SAWAMPolicy.build(cfg, codec=DepthCodec.fit({c: eps[0].depth[c] for c in cfg.policy.cameras}))
    pol.save_pretrained(tmp_path / "pol")
    assert _run("roundtrip", "--data", data, "--tokenizer", tmp_path / "pol", "--out", tmp_path / "rt",
                "--frames", 4) == 0
    assert _run("roundtrip", "--data", data, "--tokenizer", "identity", "--out", tmp_path / "rt_id", "--frames", 4,
                "--modes", "log", "--dtype", "float64") == 0
    res = json.loads((tmp_path / "rt_id" / "results.json").read_text())
    assert res["overall"]["log"]["all"]["abs_rel"] < 1e-12 and res["frames"]["wrist"] == 4
    assert res["rgb_psnr_db"]["all"] == "inf"  # +inf: the identity reproduces the RGB exactly
    rgb = json.loads((tmp_path / "rt" / "results.json").read_text())["rgb_psnr_db"]
    assert set(rgb) == {"wrist", "agentview", "all"} and 0 < rgb["all"] < 40  # an untrained VAE loses detail
    assert "RGB PSNR" in (tmp_path / "rt" / "summary.md").read_text()
    for name in ("summary.md", "error_vs_depth.png", "examples.png"):
        assert (tmp_path / "rt" / name).is_file()
    assert _run("worldmodel", "--policy", tmp_path / "pol", "--name", "tiny", "--data", data, "--out",
                tmp_path / "wm", "--samples", 2, "--episodes", "1") == 0
    out = capsys.readouterr()
    assert "LPIPS unavailable" in out.err
    summary = (tmp_path / "wm" / "summary.md").read_text()
    assert "| tiny |" in summary and "unavailable" in summary
    wm = json.loads((tmp_path / "wm" / "results.json").read_text())
    assert wm["lpips"] is False and wm["policies"][0]["cameras"]["wrist"]["lpips"] is None
    assert (tmp_path / "wm" / "examples_0.png").is_file()
