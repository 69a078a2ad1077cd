"""A shortened `sawam demo` end to end: every artifact exists and parses (the full demo is not a unit test).

The from-scratch path trains for 2 steps; the ablation reuses the demo's runs and trains one more variant.
"""
import json
import os

import pytest

from sawam.analysis.ablate import ablation_table, run_ablation, write_ablation
from sawam.demo import DemoConfig, run_demo


def _check_successes(ev: dict, episodes: int, horizon: int) -> int:
    """The evaluation's success figures agree with its own episode records; returns the successful episodes."""
    detail = ev["episodes_detail"]
    wins = sum(bool(r["success"]) for r in detail)
    assert ev["episodes"] == len(detail) == episodes
    assert ev["per_seed"][0]["successes"] == wins and ev["success_rate"] == wins / episodes
    lengths = [r["length"] for r in detail]
    assert all(1 <= n <= horizon for n in lengths) and ev["mean_length"] == pytest.approx(sum(lengths) / episodes)
    return wins


def test_short_demo_end_to_end(tmp_path):
    os.environ.setdefault("MUJOCO_GL", "egl")
    cfg = DemoConfig(out=tmp_path / "demo", episodes=3, steps=2, batch_size=4, draws=1, eval_episodes=2, workers=1,
                     videos=1, horizon=20, baseline=True, from_scratch=True, progress=False)
    report = run_demo(cfg)
    text = report.read_text()
    assert "| sawam |" in text and "| rgb_only |" in text
    for name in ("training_loss.png", "future_sawam.png", "future_rgb_only.png"):
        assert (cfg.out / name).stat().st_size > 1000, name
    for run in ("sawam", "rgb_only"):
        ev = json.loads((cfg.out / run / "eval.json").read_text())
        wins = _check_successes(ev, episodes=2, horizon=20)
        assert f"| {run} | {wins / 2:.0%} ({wins}/2) |" in text  # the report states the evaluation's figure
        assert (cfg.out / run / "policy" / "model.safetensors").is_file()
        assert any((cfg.out / "videos" / run).glob("*.mp4"))
    # a second run reuses data, caches and finished runs
    mtime = (cfg.out / "sawam" / "eval.json").stat().st_mtime_ns
    again = run_demo(cfg)
    assert again == report
    assert (cfg.out / "sawam" / "eval.json").stat().st_mtime_ns == mtime  # finished evaluation reused

    # the ablation: same protocol; the log and RGB-only variants are the demo's runs, linear is trained
    rows = run_ablation(cfg, ["rgb_only", "log", "linear"], data=cfg.out / "data" / "lift_64px")
    assert rows["log"]["eval"] == json.loads((cfg.out / "sawam" / "eval.json").read_text())
    assert (cfg.out / "sawam_linear" / "policy" / "depth_codec.json").is_file()
    codec = json.loads((cfg.out / "sawam_linear" / "policy" / "depth_codec.json").read_text())
    assert codec["mode"] == "linear"
    assert rows["linear"]["metrics"]["step"] == 2
    wins = _check_successes(rows["linear"]["eval"], episodes=2, horizon=20)
    table = write_ablation(cfg, rows).read_text()
    assert table.count("\n| ") == 4 and "| rgb_only | none (RGB only) |" in table
    assert f"| linear | linear | {wins / 2:.0%} ({wins}/2) |" in table
    assert ablation_table(rows) in table

    # a second training seed: its own run, the same latent cache, the evaluations pooled
    rows = run_ablation(cfg, ["linear"], data=cfg.out / "data" / "lift_64px", train_seeds=(0, 1))
    assert json.loads((cfg.out / "sawam_linear_seed1" / "config.json").read_text())["seed"] == 1
    assert sorted(p.name for p in (cfg.out / "cache").iterdir() if "linear" in p.name) == ["sawam_linear_64px_d1"]
    seed1 = rows["linear"]["seeds"][1]["eval"]
    wins1 = _check_successes(seed1, episodes=2, horizon=20)
    pooled = rows["linear"]["eval"]
    assert pooled["episodes"] == 4 and pooled["success_rate"] == (wins + wins1) / 4
    assert f"| 0: {wins / 2:.0%}, 1: {wins1 / 2:.0%} |" in write_ablation(cfg, rows).read_text()


def test_demo_evaluates_the_shipped_checkpoints(tmp_path):
    """The default demo path: the shipped SA-WAM and RGB-only checkpoints are installed and evaluated, not trained."""
    from sawam.demo import CHECKPOINT_ASSET
    from sawam.policy import SAWAMPolicy

    os.environ.setdefault("MUJOCO_GL", "egl")
    assert "sawam demo --from-scratch" in (CHECKPOINT_ASSET / "README.md").read_text()
    cfg = DemoConfig(out=tmp_path / "demo", episodes=2, eval_episodes=1, workers=1, videos=0, horizon=10,
                     baseline=True, progress=False)
    text = run_demo(cfg).read_text()
    for name, depth in (("sawam", True), ("rgb_only", False)):
        assert f"| {name} |" in text
        run = cfg.out / name
        assert not (run / "checkpoints").exists()  # installed, not trained
        assert (run / "metrics.jsonl").read_text() == (CHECKPOINT_ASSET / name / "metrics.jsonl").read_text()
        policy = SAWAMPolicy.from_pretrained(run / "policy")
        assert policy.cfg.policy.with_depth is depth and policy.cfg.policy.cameras == ("wrist", "agentview")
        ev = json.loads((run / "eval.json").read_text())
        assert ev["config"]["seeds"] == [cfg.eval_seed]
        wins = _check_successes(ev, episodes=1, horizon=10)
        assert f"| {name} | {wins:.0%} ({wins}/1) |" in text
