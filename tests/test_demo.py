"""A shortened `sawam demo` end to end: every artifact exists and parses (the full demo is not a unit test)."""
import json
import os

from sawam.demo import DemoConfig, run_demo


def test_short_demo_end_to_end(tmp_path):
    os.environ.setdefault("MUJOCO_GL", "egl")
    cfg = DemoConfig(out=tmp_path / "demo", episodes=3, steps=2, batch_size=4, draws=1, eval_episodes=2, workers=1,
                     videos=1, horizon=20, baseline=True, progress=False)
    report = run_demo(cfg)
    text = report.read_text()
    assert "| sawam |" in text and "| rgb_only |" in text
    for name in ("training_loss.png", "future_sawam.png", "future_rgb_only.png"):
        assert (cfg.out / name).stat().st_size > 1000, name
    for run in ("sawam", "rgb_only"):
        ev = json.loads((cfg.out / run / "eval.json").read_text())
        assert ev["episodes"] == 2 and 0.0 <= ev["success_rate"] <= 1.0
        assert (cfg.out / run / "policy" / "model.safetensors").is_file()
        assert any((cfg.out / "videos" / run).glob("*.mp4"))
    # a second run reuses data, caches and finished runs
    again = run_demo(cfg)
    assert again == report
