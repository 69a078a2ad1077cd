"""The weights' exponential moving average (train.ema_decay, sawam.train.ema) with real tiny trainings (the micro
config of tests.train.test_train, a checkpoint every step): the exported policy holds the average of the raw weights
each checkpoint keeps, computed here from those checkpoints by the documented rule; a resumed run ends with the same
average as an uninterrupted one; off, nothing changes (no state, the policy is the raw weights); with
train.export_raw, RUN/policy_raw is the run without the average. The tiny preset has it on (0.999, adopted by the
registered rule of RESULTS.md's Meta-World comparison); the paper presets, never measured with it, have it off."""
import pytest
import torch

from sawam import preset
from sawam.cli import main
from sawam.io import read_safetensors
from sawam.train import ema
from tests.train.test_train import _sets

DECAY = 0.5


def _train(dataset, run, steps, *extra):
    where = ["--resume", str(run)] if (run / "checkpoints").is_dir() else ["--output-dir", str(run)]
    return main(["train", "--preset", "tiny", "--data", str(dataset), *where, "--quiet",
                 *_sets([f"train.max_steps={steps}", "train.checkpoint_every=1", "train.keep_last=5", *extra])])


def _raw(run, step):
    state = read_safetensors(run / "checkpoints" / f"step-{step:08d}" / "model.safetensors")
    return {k[len("dit."):]: v for k, v in state.items() if k.startswith("dit.")}


def _policy(run, name="policy"):
    return read_safetensors(run / name / "model.safetensors")


def test_the_warm_up_the_presets_and_the_config_check():
    assert preset("tiny").train.ema_decay == 0.999 and not preset("tiny").train.export_raw
    assert [preset(p).train.ema_decay for p in ("libero", "robocasa", "ur5-keystep")] == [0.0, 0.0, 0.0]
    assert [round(ema.decay_at(0.999, t), 4) for t in (1, 2, 10, 1000)] == [0.1818, 0.25, 0.55, 0.9911]
    assert ema.decay_at(0.5, 100) == 0.5
    with pytest.raises(ValueError, match=r"train.ema_decay must lie in \[0,1\) \(0: off\), got 1.0"):
        preset("tiny").replace(**{"train.ema_decay": 1.0})


def test_the_policy_is_the_average_of_the_checkpointed_weights_and_resumes_exactly(dataset, tmp_path):
    run = tmp_path / "run"
    assert _train(dataset, run, 3, f"train.ema_decay={DECAY}") == 0
    raw = [_raw(run, t) for t in (1, 2, 3)]
    expected = {k: v.clone() for k, v in raw[0].items()}
    for t, w in ((2, raw[1]), (3, raw[2])):
        d = ema.decay_at(DECAY, t)
        expected = {k: d * expected[k] + (1 - d) * w[k] for k in expected}
    policy = _policy(run)
    assert set(policy) == set(expected)
    moved = [k for k in expected if not torch.equal(raw[2][k], raw[1][k])]
    assert moved  # the weights changed, so the average differs from the last ones
    for k in expected:
        torch.testing.assert_close(policy[k], expected[k], rtol=1e-5, atol=1e-6)
    assert any(not torch.allclose(policy[k], raw[2][k], atol=1e-7) for k in moved)

    resumed = tmp_path / "resumed"
    assert _train(dataset, resumed, 2, f"train.ema_decay={DECAY}") == 0
    assert _train(dataset, resumed, 3) == 0  # the average comes back with the optimizer state
    for k, v in _policy(resumed).items():
        torch.testing.assert_close(v, policy[k], rtol=1e-5, atol=1e-6)


def test_off_the_policy_is_the_raw_weights(dataset, tmp_path):
    run = tmp_path / "off"
    assert _train(dataset, run, 2, "train.ema_decay=0") == 0
    last = _raw(run, 2)
    for k, v in _policy(run).items():
        assert torch.equal(v, last[k]), k
    opt = read_safetensors(run / "checkpoints" / "step-00000002" / "optimizer.safetensors")
    assert not any(k.endswith(f"/{ema.KEY}") for k in opt)


def test_the_planner_counts_the_average_in_the_optimizer_state():
    from sawam.train.memory import static_memory

    cfg = preset("libero")
    off, on = static_memory(cfg, 8), static_memory(cfg.replace(**{"train.ema_decay": 0.999}), 8)
    assert on.optimizer * 8 == off.optimizer * 12 and on.weights == off.weights


def test_export_raw_gives_the_run_without_the_average_beside_it(dataset, tmp_path):
    """One run, both policies: policy_raw equals an ema-off run of the same seed (the average does not touch
    the optimisation), while policy holds the average; export_raw without an average is refused."""
    both, off = tmp_path / "both", tmp_path / "off"
    assert _train(dataset, both, 2, f"train.ema_decay={DECAY}", "train.export_raw=true") == 0
    assert _train(dataset, off, 2, "train.ema_decay=0") == 0
    raw, plain, average = _policy(both, "policy_raw"), _policy(off), _policy(both)
    assert set(raw) == set(plain) == set(average)
    for k in plain:
        torch.testing.assert_close(raw[k], plain[k], rtol=1e-5, atol=1e-6)
    assert any(not torch.allclose(average[k], raw[k], atol=1e-7) for k in raw)
    assert (both / "policy_raw" / "sawam.json").is_file()
    with pytest.raises(ValueError, match="train.export_raw needs train.ema_decay > 0"):
        preset("tiny").replace(**{"train.ema_decay": 0, "train.export_raw": True})
