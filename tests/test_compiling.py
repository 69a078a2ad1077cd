"""torch.compile with sawam's persistent cache: where the cache lives, and compiled policies compute what
eager ones do (training step: loss and gradients; inference: the chunk) to float rounding."""
import copy
import os

import torch

from sawam import SAWAMPolicy
from sawam.compiling import ENV, cache_dir, compile_module, enable_cache
from tests.helpers import codec_for, micro_config, synthetic_batch


def test_cache_dir_order(monkeypatch, tmp_path):
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())  # what torch sets itself: not a choice
    monkeypatch.delenv(ENV, raising=False)
    assert cache_dir() == tmp_path / "xdg" / "sawam" / "inductor"
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))  # a user's choice is kept
    assert cache_dir() == tmp_path / "mine"
    monkeypatch.setenv(ENV, str(tmp_path / "sawam"))
    assert enable_cache() == tmp_path / "sawam" and os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "sawam")
    assert (tmp_path / "sawam").is_dir()


def _latent_batch(policy, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    c, h, w = policy.latent_frame_shape
    pc = policy.cfg.policy
    return {"latents": torch.randn(b, c, len(policy.layout), h, w, generator=g),
            "proprio": torch.rand(b, pc.proprio_dim, generator=g) * 2 - 1,
            "future_proprio": torch.rand(b, pc.proprio_dim, generator=g) * 2 - 1,
            "actions": torch.rand(b, pc.action_horizon, pc.action_dim, generator=g) * 2 - 1,
            "value": torch.rand(b, generator=g) * 2 - 1, "instruction": ["lift the red cube", "stack"][:b]}


def _loss_and_grads(policy, batch, denoiser):
    policy.denoiser.zero_grad(set_to_none=True)
    policy.denoiser.train()
    loss, metrics = policy.compute_loss(batch, sample_seeds=[3, 4], denoiser=denoiser)
    loss.backward()
    return loss.detach(), metrics, {n: p.grad.clone() for n, p in policy.denoiser.named_parameters()}


def test_compiled_policy_matches_eager_in_training_and_inference():
    """One micro policy (1 DiT block, so compiling stays short): the compiled training step's loss and every
    parameter gradient equal eager's to float rounding relative to their scale, and so does a compiled
    ``predict_chunk`` (``policy.compile()``, in place, same state dict)."""
    cfg = micro_config(**{"dit.num_layers": 1})
    obs = synthetic_batch(cfg, batch=2)
    policy = SAWAMPolicy.build(cfg, codec=codec_for(cfg, obs))
    with torch.no_grad():  # random weights everywhere (the zero-initialised layers too): every gradient is nonzero
        for p in policy.denoiser.parameters():
            p.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(5))
    batch = _latent_batch(policy)
    loss, metrics, grads = _loss_and_grads(policy, batch, None)
    c_loss, c_metrics, c_grads = _loss_and_grads(policy, batch, compile_module(policy.denoiser))
    assert torch.isfinite(loss) and abs(c_loss - loss) <= 1e-5 * loss
    assert all(isinstance(v, torch.Tensor) and v.ndim == 0 for v in c_metrics.values())
    assert abs(c_metrics["action_l1_norm"] - metrics["action_l1_norm"]) <= 1e-5 * metrics["action_l1_norm"]
    for name, g in grads.items():
        assert g.abs().max() > 0, name
        assert (c_grads[name] - g).abs().max() <= 1e-4 * g.abs().max(), name

    eager = copy.deepcopy(policy).eval()
    keys = set(policy.state_dict())
    assert policy.compile() is policy and set(policy.state_dict()) == keys
    obs = {k: v for k, v in obs.items() if not k.startswith("future") and k not in ("actions", "value")}
    ref, got = eager.predict_chunk(obs, seed=1)["actions"], policy.predict_chunk(obs, seed=1)["actions"]
    assert ref.abs().max() > 0 and (got - ref).abs().max() <= 1e-4 * ref.abs().max()


def test_trainer_compiles_its_step_when_asked_and_matches_eager(tmp_path):
    """``train.compile=on``: the Trainer's step runs the compiled denoiser (fused AdamW either way) and its loss
    and updated weights equal an eager Trainer's to float rounding; ``auto`` stays eager for a short run. The
    step's metrics are 0-d tensors (no host sync inside the step)."""
    from sawam.data.samples import collate
    from sawam.train.builder import with_config
    from sawam.train.loop import AUTO_COMPILE_STEPS, Trainer

    cfg = micro_config(**{"dit.num_layers": 1, "train.batch_size": 2, "train.max_steps": 4})
    obs = synthetic_batch(cfg, batch=2)
    base = SAWAMPolicy.build(cfg, codec=codec_for(cfg, obs))
    batch = _latent_batch(base)
    out = {}
    for mode in ("off", "on", "auto"):
        policy = with_config(copy.deepcopy(base), cfg.replace(**{"train.compile": mode}))
        trainer = Trainer(policy, [0] * 4, None, tmp_path / mode, collate, progress=False)
        assert trainer.optimizer.param_groups[0]["fused"]
        metrics = trainer.train_step([dict(batch, _seed=[1, 2])])
        assert all(isinstance(v, torch.Tensor) and v.ndim == 0 for k, v in metrics.items() if k != "lr")
        out[mode] = (float(metrics["loss"]), policy.denoiser.dit.proj_out.weight.detach().clone())
        compiled = trainer._step_model is not trainer.model
        assert compiled == (mode == "on"), mode  # auto: max_steps 4 < AUTO_COMPILE_STEPS
    assert cfg.train.max_steps < AUTO_COMPILE_STEPS
    (loss, weight), (c_loss, c_weight) = out["off"], out["on"]
    assert abs(c_loss - loss) <= 1e-5 * loss and (c_weight - weight).abs().max() <= 1e-5 * weight.abs().max()
    assert out["auto"][0] == loss and torch.equal(out["auto"][1], weight)
    assert not torch.equal(weight, base.denoiser.dit.proj_out.weight)  # the step did update the weights
