"""Instruction embeddings at train / serve time come from the `sawam cache` file; T5 loads only to build it.

The T5 encoder here is a stand-in for the published T5-11B (which cannot exist on this machine): a real
transformers ``T5EncoderModel`` at tiny size with random weights (``tests.models.test_text._write_tiny_t5``).
Unit tests that only need a cache file write it with :class:`_Rows`, a deterministic stand-in encoder.
"""
import json

import numpy as np
import pytest
import torch

from sawam.cli import main
from sawam.formats.lerobot import LeRobotWriter
from sawam.models import text as text_mod
from sawam.models.text import CachedEmbeddingsOnly, MissingTextEmbeddingError, T5TextEncoder
from sawam.models.text_cache import TextEmbeddingCache
from sawam.policy import SAWAMPolicy, instruction_embedder
from tests.formats.rgbd_episodes import INSTRUCTIONS, make_episodes
from tests.helpers import MICRO, micro_config, synthetic_batch
from tests.models.test_text import _write_tiny_t5

T5_SETS = {"text.kind": "t5", "text.dim": 32, "dit.text_in_dim": 32, "text.max_tokens": 20}


class _Rows:
    """Stand-in encoder (fingerprint ``t5-rows``): row i of a text is ``len(text) + i`` on real tokens."""

    fingerprint, max_tokens, dim = "t5-rows", 20, 32

    def encode(self, texts):
        emb = torch.zeros(len(texts), self.max_tokens, self.dim)
        mask = torch.zeros(len(texts), self.max_tokens, dtype=torch.bool)
        for i, t in enumerate(texts):
            n = 1 + len(t.split())
            mask[i, :n] = True
            emb[i, :n] = len(t) + torch.arange(n, dtype=torch.float32)[:, None]
        return emb, mask


def _cache_file(tmp_path, texts=("lift the red cube", "open the top drawer")):
    cache = TextEmbeddingCache(_Rows())
    cache.precompute(list(texts))
    cache.save(tmp_path / "text_embeddings.safetensors")
    return tmp_path / "text_embeddings.safetensors"


@pytest.fixture
def no_t5(monkeypatch):
    """Any attempt to load a T5 model fails the test."""
    def refuse(self, *a, **k):
        raise AssertionError("T5 was loaded outside sawam cache")

    monkeypatch.setattr(T5TextEncoder, "__init__", refuse)


def test_cached_embeddings_are_served_and_missing_ones_refused(tmp_path, no_t5):
    path = _cache_file(tmp_path)
    cfg = micro_config(**T5_SETS)
    emb = instruction_embedder(cfg.text, path)
    assert isinstance(emb.cache.encoder, CachedEmbeddingsOnly)
    got = emb(["open the top drawer", "lift the red cube"], "cpu")
    want, _ = _Rows().encode(["open the top drawer", "lift the red cube"])
    assert torch.equal(got, want) and got[0, 0, 0].item() == 19.0
    with pytest.raises(MissingTextEmbeddingError) as e:
        emb(["lift the red cube", "close the door"], "cpu")
    msg = str(e.value)
    assert "'close the door'" in msg and str(path) in msg and "2 instructions" in msg and "sawam cache" in msg
    assert "lift the red cube" not in msg.split("looked in")[0]  # only the missing one is named as missing
    assert isinstance(e.value, KeyError)  # the policy server maps it to a 422 naming the instruction


def test_policy_build_save_load_keep_the_cache(tmp_path, no_t5):
    path = _cache_file(tmp_path)
    cfg = micro_config(**T5_SETS)
    batch = synthetic_batch(cfg, batch=2)
    batch["instruction"] = ["lift the red cube", "open the top drawer"]
    policy = SAWAMPolicy.build(cfg, codec=_codec(cfg, batch), text_embeddings=path)
    loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)
    policy.save_pretrained(tmp_path / "policy")
    again = SAWAMPolicy.from_pretrained(tmp_path / "policy")
    assert again.text.cache.texts == ["lift the red cube", "open the top drawer"]
    assert again.text.cache.fingerprint == "t5-rows"
    obs = {k: batch[k] for k in ("rgb", "depth", "proprio")}
    out = again.predict_chunk({**obs, "instruction": "open the top drawer"}, seed=0)
    assert out["actions"].shape == (2, cfg.policy.action_horizon, cfg.policy.action_dim)
    with pytest.raises(MissingTextEmbeddingError, match="'wipe the table'.*text_embeddings.safetensors"):
        again.predict_chunk({**obs, "instruction": "wipe the table"}, seed=0)


def test_use_text_embeddings_refuses_up_front(tmp_path, no_t5):
    cfg = micro_config(**T5_SETS)
    batch = synthetic_batch(cfg, batch=1)
    policy = SAWAMPolicy.build(cfg, codec=_codec(cfg, batch))
    with pytest.raises(ValueError, match="text.kind='t5'.*none was given.*sawam cache"):
        policy.use_text_embeddings(None)
    path = _cache_file(tmp_path)
    with pytest.raises(MissingTextEmbeddingError, match="1 instruction.*'stack the blocks'"):
        policy.use_text_embeddings(path, require=["lift the red cube", "stack the blocks"])
    assert policy.use_text_embeddings(path, require=["lift the red cube"]).text.cache.texts[0] == "lift the red cube"


def test_a_cache_of_other_width_is_refused_naming_the_file(tmp_path, no_t5):
    path = _cache_file(tmp_path)
    cfg = micro_config(**{**T5_SETS, "text.dim": 48, "dit.text_in_dim": 48})
    with pytest.raises(ValueError, match=r"text_embeddings\.safetensors.*expected emb \(2, 20, 48\)"):
        instruction_embedder(cfg.text, path)


def _codec(cfg, batch):
    from sawam.depth import DepthCodec

    return DepthCodec.fit({c: batch["depth"][c] for c in cfg.policy.cameras}, mode=cfg.policy.depth_mode)


def _sets(d):
    return [a for k, v in d.items() for a in ("--set", f"{k}={json.dumps(list(v) if isinstance(v, tuple) else v)}")]


def test_cache_then_train_never_loads_t5(tmp_path, monkeypatch, capsys):
    """`sawam cache` embeds every instruction with T5 once; `sawam train --latent-cache` then trains with T5
    unloadable, and the exported policy serves the cached instructions and refuses others."""
    t5_dir = tmp_path / "t5"
    _write_tiny_t5(t5_dir, seed=0)
    data = tmp_path / "lift"
    with LeRobotWriter(data, fps=20, rgb_storage="image") as w:
        for ep in make_episodes(3, steps=10, size=32):
            w.add_episode(ep)
    model_sets = {**MICRO, **T5_SETS, "text.path": str(t5_dir)}
    assert main(["cache", "--preset", "tiny", *_sets(model_sets), "--data", str(data), "--out",
                 str(tmp_path / "cache"), "--no-augment", "--device", "cpu", "--quiet"]) == 0
    expected, _ = T5TextEncoder(t5_dir, max_tokens=20).encode(["open the top drawer"])

    def refuse(self, *a, **k):
        raise AssertionError("T5 was loaded outside sawam cache")

    monkeypatch.setattr(text_mod.T5TextEncoder, "__init__", refuse)
    train = {"train.batch_size": 4, "train.max_steps": 2, "train.warmup_steps": 1, "train.decay_until": 2,
             "train.checkpoint_every": 2, "train.val_fraction": 0.0, "train.num_workers": 0, "train.augment": False}
    run = tmp_path / "run"
    assert main(["train", "--preset", "tiny", "--data", str(data), "--output-dir", str(run), "--quiet",
                 "--latent-cache", str(tmp_path / "cache"), *_sets({**model_sets, **train})]) == 0
    policy = SAWAMPolicy.from_pretrained(run / "policy")
    assert sorted(policy.text.cache.texts) == sorted(set(INSTRUCTIONS))
    assert torch.equal(policy.text(["open the top drawer"], "cpu"), expected)
    capsys.readouterr()
    # without the cache, the same command is refused before training, naming what to do
    assert main(["train", "--preset", "tiny", "--data", str(data), "--output-dir", str(tmp_path / "run2"),
                 "--quiet", *_sets({**model_sets, **train})]) == 2
    assert "none was given" in capsys.readouterr().err
    assert main(["train", "--preset", "tiny", "--data", str(data), "--output-dir", str(tmp_path / "run2"),
                 "--quiet", "--text-cache", str(tmp_path / "cache" / "text_embeddings.safetensors"),
                 *_sets({**model_sets, **train})]) == 0  # the same folder, now with the embeddings


def test_policy_server_answers_422_for_an_uncached_instruction(tmp_path, no_t5):
    from fastapi.testclient import TestClient

    from sawam.client import PolicyClient, PolicyServerError
    from sawam.serve.server import create_app

    cfg = micro_config(**T5_SETS)
    batch = synthetic_batch(cfg, batch=1)
    policy = SAWAMPolicy.build(cfg, codec=_codec(cfg, batch), text_embeddings=_cache_file(tmp_path))
    obs = {k: (v.numpy() if hasattr(v, "numpy") else {c: x.numpy() for c, x in v.items()})
           for k, v in batch.items() if k in ("rgb", "depth", "proprio")}
    with TestClient(create_app(policy)) as http:
        client = PolicyClient(http_client=http)
        out = client.predict_chunk({**obs, "instruction": "lift the red cube"})
        assert np.asarray(out["actions"]).shape == (1, cfg.policy.action_horizon, cfg.policy.action_dim)
        with pytest.raises(PolicyServerError) as e:
            client.predict_chunk({**obs, "instruction": "sweep the floor"})
        assert e.value.status == 422 and "'sweep the floor'" in str(e.value)
        assert client.predict_chunk({**obs, "instruction": "open the top drawer"})["actions"] is not None
