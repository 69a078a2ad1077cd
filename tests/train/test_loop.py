"""The training loop's data order (sawam.train.loop): stream position -> (sample, seed) is a pure function,
each epoch a seeded permutation, every step's positions split exactly across accumulation steps and ranks."""
import numpy as np
import pytest

from sawam.data.samples import collate
from sawam.train.builder import RunSpec, build_run, with_config
from sawam.train.distributed import DistInfo
from sawam.train.loop import SampleStream, StreamDataset, Trainer, sample_seed
from tests.helpers import micro_config


def test_each_epoch_is_a_permutation_seeded_by_seed_and_epoch():
    n = 7
    stream = SampleStream(n, seed=3)
    epochs = [[stream(e * n + i)[0] for i in range(n)] for e in range(4)]
    for e, order in enumerate(epochs):
        assert sorted(order) == list(range(n))
        assert order == np.random.default_rng([3, e]).permutation(n).tolist()  # the documented construction
    assert len({tuple(o) for o in epochs}) > 1  # the order changes between epochs
    assert [SampleStream(n, seed=3)(p) for p in range(30)] == [stream(p) for p in range(30)]  # pure
    assert [SampleStream(n, seed=4)(p)[0] for p in range(n)] != epochs[0]


def test_every_position_has_its_own_63_bit_seed():
    stream = SampleStream(5, seed=11)
    seeds = [stream(p)[1] for p in range(5000)]
    assert seeds == [sample_seed(11, p) for p in range(5000)]
    assert len(set(seeds)) == len(seeds) and all(0 <= s < 2 ** 63 for s in seeds)
    assert sample_seed(12, 0) != sample_seed(11, 0) and sample_seed(11, 1) != sample_seed(11, 0)
    assert max(seeds) > 2 ** 62  # the full 63-bit range is used, not a small one


@pytest.mark.parametrize("world, accum", [(1, 1), (1, 4), (2, 2), (4, 1)])
def test_micro_batches_split_each_step_exactly_across_accumulation_and_ranks(world, accum):
    stream, batch, step = SampleStream(10, 0), 8, 3
    per_rank = [stream.micro_batches(step, batch, accum, DistInfo(rank=r, world=world)) for r in range(world)]
    assert all(len(m) == accum and all(len(b) == batch // accum // world for b in m) for m in per_rank)
    every = sorted(p for m in per_rank for b in m for p in b)
    assert every == list(range(step * batch, (step + 1) * batch))  # no position twice, none left out
    for m in range(accum):  # micro-step m of every rank together is one contiguous block
        block = sorted(p for r in range(world) for p in per_rank[r][m])
        assert block == list(range(step * batch + m * batch // accum, step * batch + (m + 1) * batch // accum))


class Samples:
    """A dataset that records the epoch it was set to (as TrainingDataset keys augmentation by it)."""

    def __init__(self, n):
        self.n, self.epoch = n, None

    def __len__(self):
        return self.n

    def set_epoch(self, epoch):
        self.epoch = epoch

    def get(self, i):
        return {"index": i, "epoch": self.epoch}


def test_the_stream_dataset_sets_the_epoch_and_carries_the_seed():
    data = Samples(4)
    ds = StreamDataset(data, SampleStream(4, seed=2))
    sample = ds[9]  # epoch 2, offset 1
    index, seed = SampleStream(4, seed=2)(9)
    assert sample == {"index": index, "epoch": 2, "_seed": seed}


def test_validation_in_micro_batches_equals_one_call_and_micro_batch_sets_the_accumulation(dataset, tmp_path):
    """The held-out metrics of a per-rank batch of 4 run as 4 micro-batches of 1 equal one call of 4 (noise seeded
    per sample), and train.micro_batch=2 makes a global batch of 4 two accumulation steps."""
    cfg = micro_config(**{"train.batch_size": 4, "train.val_fraction": 0.25, "train.val_batches": 2,
                          "train.num_workers": 0, "train.max_steps": 2})
    run = build_run(RunSpec(cfg, dataset, tmp_path / "run", progress=False), log=lambda m: None)
    whole = run.trainer.validate()
    assert (run.trainer.micro_batch, run.trainer.grad_accum) == (4, 1)
    split = Trainer(with_config(run.policy, cfg.replace(**{"train.micro_batch": 1})), run.train_set, run.val_set,
                    tmp_path / "run", collate, progress=False)
    assert (split.micro_batch, split.grad_accum) == (1, 4)
    parts = split.validate()
    assert set(parts) == {"val_loss", "val_action_l1", "val_action_mse"} == set(whole)
    for k, v in whole.items():
        assert parts[k] == pytest.approx(v, rel=1e-4, abs=1e-6), k
    two = Trainer(with_config(run.policy, cfg.replace(**{"train.micro_batch": 2})), run.train_set, run.val_set,
                  tmp_path / "run", collate, progress=False)
    assert (two.micro_batch, two.grad_accum) == (2, 2)


def test_validation_encodes_at_the_one_tokenizer_precision_inside_the_training_autocast(dataset, tmp_path,
                                                                                        monkeypatch):
    """The trainer's validation runs the loss and the sampler under its bf16 autocast (CUDA; here its CPU
    counterpart stands in, no GPU exists), while every VAE encode (the loss's latents, the sampler's
    conditioning) runs at sawam.devices.encode_dtype of the device, float32 on the CPU (autocast off), as the latent
    cache's and the server's: the real tokenizer at micro size, a spy on its call."""
    import torch

    from sawam.data.samples import collate
    from sawam.train import builder
    from sawam.train.loop import Trainer
    from tests.helpers import micro_config

    cfg = micro_config(**{"train.val_fraction": 0.5, "train.val_batches": 1, "train.batch_size": 2,
                          "diffusion.num_steps": 2})
    source, stats = builder.load_data(dataset, cfg)
    policy = builder.new_policy(cfg, stats)
    train_set, val_set = builder.training_sets(cfg, source)
    trainer = Trainer(policy, train_set, val_set, tmp_path / "run", collate, progress=False)
    monkeypatch.setattr(Trainer, "_autocast", lambda self: torch.autocast("cpu", dtype=torch.bfloat16))
    tok, calls, real = policy.tokenizer, [], policy.tokenizer.encode_images

    def spy(images, *args, **kwargs):
        calls.append(torch.is_autocast_enabled("cpu"))
        return real(images, *args, **kwargs)

    monkeypatch.setattr(tok, "encode_images", spy)
    val = trainer.validate()
    assert set(val) == {"val_loss", "val_action_l1", "val_action_mse"}
    assert len(calls) >= 2 and not any(calls), calls  # the loss's encode and the sampler's, both autocast off
