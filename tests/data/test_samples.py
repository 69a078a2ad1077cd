"""Sample builder (targets, padding, value), the episode split, the dataset and its collate."""
import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from sawam import batch as K
from sawam.data.samples import GAMMA, SampleIndex, TrainingDataset, build_sample, collate
from sawam.formats.episode import Episode
from tests.helpers import micro_config


def synthetic_episode(length, cameras=("wrist", "agentview"), hw=(40, 48), seed=0, success=True,
                      instruction="lift the red cube", action_dim=7, proprio_dim=9):
    """A bright box on a dark textured floor per camera, with depth whose edges coincide with the RGB edges
    (box nearer than the floor), a few holes (0 and NaN); the box moves one pixel per step."""
    rng = np.random.default_rng(seed)
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w]
    rgb, depth = {}, {}
    for k, cam in enumerate(cameras):
        imgs = np.zeros((length, h, w, 3), np.uint8)
        deps = np.zeros((length, h, w), np.float32)
        for t in range(length):
            y0, x0 = 8 + k, 10 + (t % 20)
            box = (yy >= y0) & (yy < y0 + 14) & (xx >= x0) & (xx < x0 + 12)
            floor = np.stack([30 + (xx % 7) * 3, 25 + (yy % 5) * 3, 20 + 0 * xx], -1)
            imgs[t] = np.where(box[..., None], np.array([230, 60, 50]), floor).astype(np.uint8)
            deps[t] = np.where(box, 0.5, 1.2 + 0.01 * yy).astype(np.float32)
            deps[t, 0, :3] = 0.0
            deps[t, -1, -2:] = np.nan
        rgb[cam], depth[cam] = imgs, deps
    return Episode(rgb=rgb, depth=depth, instruction=instruction, success=success,
                   actions=rng.uniform(-1, 1, (length, action_dim)).astype(np.float32),
                   proprio=rng.uniform(-1, 1, (length, proprio_dim)).astype(np.float32))


class MemorySource:
    """An in-memory EpisodeSource."""

    def __init__(self, episodes, path="memory://synthetic"):
        self.episodes, self.path = list(episodes), path

    def __len__(self):
        return len(self.episodes)

    def episode(self, index):
        return self.episodes[index]

    def lengths(self):
        return [e.length for e in self.episodes]

    @property
    def cameras(self):
        return self.episodes[0].cameras

    @property
    def has_depth(self):
        return bool(self.episodes[0].depth)


@pytest.fixture(scope="module")
def cfg():
    return micro_config()  # H = 8, image 32x32, cameras wrist + agentview, depth


def test_middle_step_targets(cfg):
    ep = synthetic_episode(20)
    s = build_sample(ep, 3, cfg)
    assert torch.equal(s[K.ACTIONS], torch.from_numpy(ep.actions[3:11])) and not s[K.ACTION_IS_PAD].any()
    assert torch.equal(s[K.PROPRIO], torch.from_numpy(ep.proprio[3]))
    assert torch.equal(s[K.FUTURE_PROPRIO], torch.from_numpy(ep.proprio[11]))  # t' = t + H
    assert torch.equal(s[K.FUTURE_RGB]["wrist"], torch.from_numpy(ep.rgb["wrist"][11]).permute(2, 0, 1))
    assert s[K.RGB]["agentview"].shape == (3, 40, 48) and s[K.RGB]["agentview"].dtype == torch.uint8
    assert s[K.DEPTH]["wrist"].shape == (40, 48) and s[K.DEPTH]["wrist"].dtype == torch.float32
    assert s[K.VALUE].item() == pytest.approx(2 * GAMMA ** (20 - 1 - 11) - 1)
    assert s[K.INSTRUCTION] == "lift the red cube"


def test_last_step_pads_by_repeating_the_last_action(cfg):
    ep = synthetic_episode(20)
    s = build_sample(ep, 19, cfg)
    assert s[K.ACTION_IS_PAD].tolist() == [False] + [True] * 7
    assert torch.equal(s[K.ACTIONS], torch.from_numpy(np.repeat(ep.actions[19:20], 8, axis=0)))
    assert torch.equal(s[K.FUTURE_PROPRIO], s[K.PROPRIO])  # t' = T - 1 = t
    assert torch.equal(s[K.FUTURE_DEPTH]["wrist"].nan_to_num(), s[K.DEPTH]["wrist"].nan_to_num())
    assert s[K.VALUE].item() == pytest.approx(1.0)  # success at the last step: G = 1
    near_end = build_sample(ep, 15, cfg)  # 5 real steps (15..19), 3 padded, future clamped to 19
    assert near_end[K.ACTION_IS_PAD].sum() == 3 and torch.equal(near_end[K.ACTIONS][5:], near_end[K.ACTIONS][4:5].expand(3, -1))
    assert torch.equal(near_end[K.FUTURE_PROPRIO], torch.from_numpy(ep.proprio[19]))


def test_failed_episode_values_are_minus_one(cfg):
    ep = synthetic_episode(12, success=False)
    assert all(build_sample(ep, t, cfg)[K.VALUE].item() == -1.0 for t in (0, 5, 11))
    short = synthetic_episode(3)  # shorter than the horizon
    s = build_sample(short, 0, cfg)
    assert s[K.ACTION_IS_PAD].sum() == 5 and s[K.VALUE].item() == pytest.approx(1.0)


def test_split_is_by_episode_deterministic_and_complete():
    lengths = [5, 7, 3, 9, 4, 6, 8, 2, 5, 5]
    tr, va = SampleIndex(lengths, split="train", val_fraction=0.2, seed=1), SampleIndex(lengths, split="val", val_fraction=0.2, seed=1)
    assert len(va.episodes) == 2 and not set(tr.episodes) & set(va.episodes)
    assert len(tr) + len(va) == sum(lengths) and len(SampleIndex(lengths, split="all")) == sum(lengths)
    pairs = [tr[i] for i in range(len(tr))]
    assert len(set(pairs)) == len(tr) and all(0 <= t < lengths[e] for e, t in pairs)
    assert list(SampleIndex(lengths, split="val", val_fraction=0.2, seed=1).episodes) == list(va.episodes)
    assert list(SampleIndex(lengths, split="val", val_fraction=0.2, seed=2).episodes) != list(va.episodes)
    with pytest.raises(ValueError, match="no samples"):
        SampleIndex([4], split="val", val_fraction=0.5)


def test_dataset_collate_matches_the_batch_contract_and_loads_in_workers(cfg):
    src = MemorySource([synthetic_episode(10, seed=i) for i in range(3)])
    ds = TrainingDataset(src, cfg, augment=True, split="all", seed=0)
    assert len(ds) == 30
    a, b = ds[4], ds[4]
    assert torch.equal(a[K.RGB]["wrist"], b[K.RGB]["wrist"])  # deterministic per (seed, epoch, index)
    ds.set_epoch(1)
    assert not torch.equal(ds[4][K.RGB]["wrist"], a[K.RGB]["wrist"])  # a new draw next epoch
    batch = collate([ds[i] for i in (0, 9, 17)])
    assert batch[K.RGB]["wrist"].shape == (3, 3, 32, 32) and batch[K.RGB]["wrist"].dtype == torch.uint8
    assert batch[K.FUTURE_DEPTH]["agentview"].shape == (3, 32, 32)
    assert batch[K.ACTIONS].shape == (3, 8, 7) and batch[K.ACTION_IS_PAD].dtype == torch.bool
    assert batch[K.VALUE].shape == (3,) and batch[K.PROPRIO].shape == (3, 9) and len(batch[K.INSTRUCTION]) == 3
    assert batch["episode"].tolist() == [0, 0, 1]
    pickle.loads(pickle.dumps(ds))
    loader = DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate)
    batches = list(loader)
    assert sum(len(x[K.INSTRUCTION]) for x in batches) == 30
    assert torch.equal(batches[0][K.RGB]["wrist"][0], ds[0][K.RGB]["wrist"])  # same draws in workers
    plain = TrainingDataset(src, cfg, augment=False, split="all")
    assert plain[0][K.RGB]["wrist"].shape == (3, 32, 32)


def test_sources_with_frame_access_give_the_same_samples(cfg):
    class FrameSource(MemorySource):  # like LeRobotDataset: frame(episode, step), episode(i, rgb=False)
        decoded = 0

        def episode(self, index, rgb=True):
            FrameSource.decoded += rgb
            return self.episodes[index]

        def frame(self, e, t):
            ep = self.episodes[e]
            return {"rgb": {c: ep.rgb[c][t] for c in ep.rgb}, "depth": {c: ep.depth[c][t] for c in ep.depth}}

    eps = [synthetic_episode(10, seed=i) for i in range(2)]
    fast = TrainingDataset(FrameSource(eps), cfg, augment=True, split="all")
    slow = TrainingDataset(MemorySource(eps), cfg, augment=True, split="all")
    for i in (0, 9, 13):
        a, b = fast[i], slow[i]
        assert torch.equal(a[K.FUTURE_RGB]["wrist"], b[K.FUTURE_RGB]["wrist"]) and torch.equal(a[K.ACTIONS], b[K.ACTIONS])
        assert torch.equal(a[K.DEPTH]["agentview"].nan_to_num(), b[K.DEPTH]["agentview"].nan_to_num())
    assert FrameSource.decoded == 0
