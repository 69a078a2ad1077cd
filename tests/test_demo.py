"""A shortened `sawam demo` end to end: every artifact exists and parses (the full demo is not a unit test).

The from-scratch path trains for 2 steps; the ablation reuses the demo's runs and trains one more variant.
"""
import dataclasses
import json
import os

import pytest

from sawam.analysis.ablate import ablation_table, run_ablation, write_ablation
from sawam.demo import DemoConfig, run_demo


def _check_successes(ev: dict, episodes: int, horizon: int) -> int:
    """The evaluation's success figures agree with its own episode records; returns the successful episodes."""
    detail = ev["episodes"]
    wins = sum(bool(r["success"]) for r in detail)
    assert ev["n_episodes"] == len(detail) == episodes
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
    # trained with the tiny preset's weight average; a resume under another recipe is refused, naming the field
    assert json.loads((cfg.out / "sawam" / "config.json").read_text())["train"]["ema_decay"] == 0.999
    with pytest.raises(ValueError, match=r"sawam: trained under another recipe than this protocol's "
                                         r"\(train.ema_decay 0.999 -> 0.0; .*config.json\)"):
        run_demo(dataclasses.replace(cfg, ema_decay=0.0))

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
    assert pooled["n_episodes"] == 4 and pooled["success_rate"] == (wins + wins1) / 4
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


def test_image_size_is_a_protocol_option():
    """``--image-size`` reaches the protocol and the run's config; a size the VAE and patch cannot tile is refused
    when the protocol is built, before anything is collected."""
    import argparse

    from sawam.experiment import add_protocol_arguments, protocol_config

    p = argparse.ArgumentParser()
    p.add_argument("--out", default="runs/x")
    add_protocol_arguments(p)
    cfg = protocol_config(p.parse_args(["--image-size", "96", "--task", "Stack"]))
    assert cfg.image_size == 96 and cfg.policy_config(True).policy.image_size == (96, 96)
    assert protocol_config(p.parse_args([])).image_size == 64
    with pytest.raises(ValueError, match=r"image size 100: .*multiple of 16"):
        DemoConfig(image_size=100)


@pytest.mark.parametrize("change", [{"task": "Stack"}, {"image_size": 96}])
def test_demo_refuses_the_shipped_checkpoints_for_another_protocol(tmp_path, change):
    """The shipped checkpoints are Lift at 64 px: another task or image size without --from-scratch is an error
    naming the difference, raised before anything is collected."""
    cfg = DemoConfig(out=tmp_path / "demo", progress=False, **change)
    key, value = next(iter(change.items()))
    with pytest.raises(ValueError, match=rf"{key} {value!r} \(shipped: .*--from-scratch"):
        run_demo(cfg)
    assert not cfg.out.exists()


def test_ablation_at_96_px(tmp_path):
    """A 96 px protocol end to end: collected frames, latent cache, trained policy and evaluation all at 96 px."""
    from sawam.formats.lerobot import LeRobotDataset
    from sawam.policy import SAWAMPolicy

    os.environ.setdefault("MUJOCO_GL", "egl")
    cfg = DemoConfig(out=tmp_path / "ab", episodes=2, image_size=96, steps=1, batch_size=2, draws=1, eval_episodes=1,
                     workers=1, videos=0, horizon=8, progress=False)
    rows = run_ablation(cfg, ["log"])
    data = LeRobotDataset(cfg.out / "data" / "lift_96px")
    frame = data.frame(0, 0)
    assert {c: v.shape for c, v in frame.rgb.items()} == {"wrist": (96, 96, 3), "agentview": (96, 96, 3)}
    assert {c: v.shape for c, v in frame.depth.items()} == {"wrist": (96, 96), "agentview": (96, 96)}
    assert [p.name for p in (cfg.out / "cache").iterdir()] == ["sawam_96px_d1"]
    policy = SAWAMPolicy.from_pretrained(cfg.out / "sawam" / "policy")
    assert policy.metadata.image_size == (96, 96) and policy.cfg.policy.with_depth
    _check_successes(rows["log"]["eval"], episodes=1, horizon=8)


def test_the_protocol_defaults_follow_the_simulator():
    """``--sim metaworld`` gives the pre-registered Meta-World recipe (pick-place, 40 demonstrations, 1000 steps,
    run seeds 100 and 101 x 25 episodes, 4-D actions and proprio); options given on the line still win, and a
    task of the other simulator is refused naming it."""
    import argparse

    from sawam.experiment import add_protocol_arguments, protocol_config

    p = argparse.ArgumentParser()
    p.add_argument("--out", default="runs/x")
    add_protocol_arguments(p)
    mw = protocol_config(p.parse_args(["--sim", "metaworld"]))
    assert (mw.task, mw.episodes, mw.steps, mw.eval_episodes, mw.evaluation_seeds) == \
        ("pick-place", 40, 1000, 25, (100, 101))
    pc = mw.policy_config(True).policy
    assert (pc.action_dim, pc.proprio_dim) == (4, 4)
    assert mw.shipped_asset.name == "demo_metaworld" and mw.shipped_mismatch is None
    own = protocol_config(p.parse_args(["--sim", "metaworld", "--task", "push", "--eval-seed", "300"]))
    assert (own.task, own.evaluation_seeds) == ("push", (300,)) and "task 'push'" in own.shipped_mismatch
    lift = protocol_config(p.parse_args([]))
    assert (lift.sim, lift.task, lift.episodes, lift.steps, lift.evaluation_seeds) == ("robosuite", "Lift", 50, 3000,
                                                                                         (100,))
    with pytest.raises(KeyError, match=r"it is a metaworld task \(--sim metaworld\)"):
        protocol_config(p.parse_args(["--task", "pick-place"]))
    # the weight average: the tiny preset's unless --ema-decay says otherwise (0: the earlier Lift recipe)
    assert lift.ema_decay is None and lift.policy_config(True).train.ema_decay == 0.999
    off = protocol_config(p.parse_args(["--ema-decay", "0"]))
    assert off.policy_config(False).train.ema_decay == 0.0 and off.policy_config(False).policy.with_depth is False
    with pytest.raises(ValueError, match=r"train.ema_decay must lie in \[0,1\) \(0: off\), got 1.5"):
        DemoConfig(ema_decay=1.5)


def test_a_short_metaworld_demo_from_scratch(tmp_path):
    """The demo's pipeline on Meta-World: collected with its expert, trained 2 steps, evaluated in Meta-World,
    the report written; the evaluation record names the simulator."""
    cfg = DemoConfig.for_sim("metaworld", out=tmp_path / "demo", episodes=2, steps=2, batch_size=4, draws=1,
                             eval_episodes=2, eval_seeds=(100,), workers=1, videos=1, horizon=10,
                             from_scratch=True, progress=False)
    text = run_demo(cfg).read_text()
    assert text.startswith("# sawam demo: pick-place (metaworld)")
    ev = json.loads((cfg.out / "sawam" / "eval.json").read_text())
    assert ev["config"]["sim"] == "metaworld" and ev["task"] == "pick-place"
    wins = _check_successes(ev, episodes=2, horizon=10)
    assert f"| sawam | {wins / 2:.0%} ({wins}/2) |" in text
    assert json.loads((cfg.out / "sawam" / "config.json").read_text())["policy"]["action_dim"] == 4
    assert any((cfg.out / "videos" / "sawam").glob("*.mp4"))


def test_the_metaworld_demo_evaluates_its_shipped_checkpoints(tmp_path):
    """``sawam demo --sim metaworld``'s default path: the shipped pick-place checkpoints (seed 0 of the
    pre-registered comparison) are installed and evaluated in Meta-World, not trained; the SA-WAM one plays the
    first episode of the protocol as its committed record says (results/metaworld_geometry)."""
    from pathlib import Path

    from sawam.experiment import SHIPPED_ASSETS
    from sawam.policy import SAWAMPolicy

    cfg = DemoConfig.for_sim("metaworld", out=tmp_path / "demo", episodes=2, eval_episodes=1, eval_seeds=(100,),
                             workers=1, videos=0, baseline=True, progress=False)
    text = run_demo(cfg).read_text()
    asset = SHIPPED_ASSETS["metaworld"]
    for name, depth in (("sawam", True), ("rgb_only", False)):
        run = cfg.out / name
        assert not (run / "checkpoints").exists() and f"| {name} |" in text
        assert (run / "metrics.jsonl").read_text() == (asset / name / "metrics.jsonl").read_text()
        pc = SAWAMPolicy.from_pretrained(run / "policy").cfg.policy
        assert pc.with_depth is depth and (pc.action_dim, pc.proprio_dim) == (4, 4)
        assert json.loads((run / "eval.json").read_text())["config"]["sim"] == "metaworld"
    record = Path(__file__).resolve().parents[1] / "results" / "metaworld_geometry" / "pick-place" / "sawam-s0"
    first = json.loads((record / "eval_raw" / "eval_pick-place.json").read_text())["episodes"][0]
    got = json.loads((cfg.out / "sawam" / "eval.json").read_text())["episodes"][0]
    assert (got["episode_seed"], got["success"], got["length"]) == (first["episode_seed"], first["success"],
                                                                     first["length"])
