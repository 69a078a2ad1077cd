"""The GPU paths are device-clean: with the model and its inputs on the ``meta`` device (shapes only, and any op
that mixes a CPU tensor with a meta one raises, as CUDA does) inference with the test-time crop, the training
loss and its backward, one trainer step, the server's ``/act``, the evaluator's policy call and the latent-cache
encode all run, for the tiny preset and a paper preset (``libero``) at reduced size.

Where a path reaches numpy (the server's wire encoding, the simulator's ``env.step``, the cache's memmap) it
stops at that boundary: a meta tensor has no values to copy out, so the tests check the tensors handed to it
are on the device. The ``libero`` policy's T5 embeddings come from a cache file written by a stand-in encoder
(the published T5-11B cannot exist here; ``tests.models.test_text_from_cache._Rows``).
"""
import pytest
import torch

from sawam import SAWAMPolicy, preset
from sawam.models.text_cache import TextEmbeddingCache
from sawam.observation import Observation
from tests.helpers import codec_for, micro_config, numpy_obs, synthetic_batch
from tests.models.test_text_from_cache import _Rows

META = torch.device("meta")
# the paper preset at reduced size: one block, small heads, 32 px, a 4-channel-base VAE, 32-dim text
LIBERO_SMALL = {"dit.num_layers": 1, "dit.num_heads": 2, "dit.head_dim": 16, "dit.text_embed_dim": 32,
                "dit.adaln_lora_dim": 8, "policy.image_size": (32, 32), "tokenizer.vae.base_dim": 4,
                "text.dim": 32, "text.max_tokens": 20, "from_scratch": True}
OBS_KEYS = ("rgb", "depth", "proprio", "instruction")


def test_the_meta_device_raises_on_a_cpu_device_mix():
    with pytest.raises(RuntimeError, match="device"):
        torch.zeros(2, 3, device=META) + torch.ones(2, 3)


def _policy(name, tmp_path):
    if name == "tiny":
        cfg = micro_config()
        batch = synthetic_batch(cfg, 2)
        return SAWAMPolicy.build(cfg, codec=codec_for(cfg, batch)), batch
    cfg = preset("libero").replace(**LIBERO_SMALL)
    batch = synthetic_batch(cfg, 2)
    cache = TextEmbeddingCache(_Rows())
    cache.precompute(batch["instruction"])
    cache.save(tmp_path / "text_embeddings.safetensors")
    policy = SAWAMPolicy.build(cfg, codec=codec_for(cfg, batch), text_embeddings=tmp_path / "text_embeddings.safetensors")
    return policy, batch


@pytest.fixture(params=["tiny", "libero"])
def on_meta(request, tmp_path):
    """(policy on meta, a CPU batch of 2, preset name); the test-time crop is on (the presets train with augment)."""
    policy, batch = _policy(request.param, tmp_path)
    assert policy.cfg.train.augment and policy.metadata.test_time_crop
    policy.text.cache.precompute(batch["instruction"])
    return policy.to(META), batch, request.param


def _on_meta(out):
    return all(v.device == META for v in (out.values() if isinstance(out, dict) else [out]))


def test_predict_chunk_with_the_crop(on_meta):
    policy, batch, _ = on_meta
    obs = {k: batch[k] for k in OBS_KEYS}
    out = policy.predict_chunk(obs, seed=0, return_future=True)
    pc = policy.cfg.policy
    assert out["actions"].shape == (2, pc.action_horizon, pc.action_dim) and out["actions"].device == META
    assert all(_on_meta(out[k]) for k in ("future_rgb", "future_depth")) and out["future_proprio"].device == META


def test_compute_loss_and_backward(on_meta):
    policy, batch, _ = on_meta
    loss, metrics = policy.compute_loss(batch, sample_seeds=[3, 4])
    loss.backward()
    assert loss.device == META and _on_meta(metrics)
    grads = [p.grad for p in policy.denoiser.parameters() if p.requires_grad]
    assert grads and all(g is not None and g.device == META for g in grads)


def test_one_trainer_step(on_meta, tmp_path):
    from sawam.train.distributed import DistInfo
    from sawam.train.loop import Trainer

    policy, batch, _ = on_meta
    trainer = Trainer(policy, list(range(4)), None, tmp_path / "run", collate=None, progress=False,
                      info=DistInfo(device=META))
    before = next(policy.denoiser.parameters())
    out = trainer.train_step([{**batch, "_seed": [11, 12]}])
    assert trainer.step == 1 and out["loss"].device == META and out["grad_norm"].device == META
    assert next(policy.denoiser.parameters()).device == before.device == META


def test_the_servers_act_reaches_the_wire_with_device_tensors(on_meta, monkeypatch):
    """A real ``/act`` request; the chunk the policy returns is on meta, and the request stops where the server
    encodes it for the wire (numpy: no values on meta)."""
    from fastapi.testclient import TestClient

    from sawam.serve import server
    from sawam.serve.protocol import MSGPACK, PROTOCOL_VERSION, pack

    policy, batch, _ = on_meta
    handed, real = [], policy.predict_chunk

    def predict_chunk(*args, **kwargs):  # the chunk the server gets from the policy, then encodes for the wire
        handed.append(real(*args, **kwargs))
        return handed[-1]

    monkeypatch.setattr(policy, "predict_chunk", predict_chunk)
    obs = {**numpy_obs({k: batch[k] for k in OBS_KEYS}), "depth_unit": "m"}
    with TestClient(server.create_app(policy), raise_server_exceptions=False) as client:
        r = client.post("/act", content=pack({"v": PROTOCOL_VERSION, "obs": obs, "seed": 0}, MSGPACK),
                        headers={"Content-Type": MSGPACK})
    assert len(handed) == 1 and handed[0]["actions"].device == META
    assert r.status_code == 500  # numpy of a meta tensor: the boundary


def test_the_evaluators_policy_call(on_meta):
    """The observation the evaluator's episode asks a chunk for (a real simulator frame), answered by the policy
    on meta; the episode then hands the chunk to ``env.step`` (numpy), the boundary."""
    pytest.importorskip("robosuite")
    from sawam.sim.episode import EpisodeRunner
    from sawam.sim.evaluate import EvalConfig

    policy, _, name = on_meta
    size = tuple(policy.cfg.policy.image_size)
    runner = EpisodeRunner(EvalConfig("Lift", horizon=3, image_size=size, progress=False), "meta", policy)
    try:
        request = next(runner.episode(0, 0))
        assert isinstance(request.obs, Observation)
        out = policy.predict_chunk(request.obs, return_future=request.return_future)
    finally:
        runner.close()
    assert out["actions"].device == META


def test_the_latent_cache_encode(on_meta):
    """A batch's latents (``encode_latents``: what a latent cache stores and the loss reads), on meta."""
    policy, batch, _ = on_meta
    lat = policy.encode_latents(batch)
    c, h, w = policy.latent_frame_shape
    assert lat.shape == (2, c, len(policy.layout), h, w) and lat.device == META
