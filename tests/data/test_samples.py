"""Sample builder (targets, padding, value), frame checks, the episode split, the dataset and its collate."""
import dataclasses
import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from sawam import batch as K
from sawam.data.samples import GAMMA, SampleIndex, TrainingDataset, build_sample, collate
from sawam.formats.episode import Episode, EpisodeList, Frame
from sawam.formats.hdf5 import HDF5Dataset, HDF5Mapping
from sawam.formats.lerobot import LeRobotDataset
from sawam.observation import ObservationError
from tests.formats.rgbd_episodes import make_episodes, write_robomimic
from tests.formats.test_lerobot import write as write_lerobot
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


class MemorySource(EpisodeList):
    """An in-memory EpisodeSource (``EpisodeList``: the default ``frame``)."""

    def __init__(self, episodes, path="memory://synthetic"):
        super().__init__(episodes, path)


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


def _equal_samples(a, b):
    """Bit-identical samples (NaN depth holes compare equal)."""
    assert a.keys() == b.keys()
    for key, x in a.items():
        if isinstance(x, dict):
            assert x.keys() == b[key].keys(), key
            for c in x:
                assert torch.equal(x[c].nan_to_num(), b[key][c].nan_to_num()), (key, c)
        elif isinstance(x, torch.Tensor):
            assert torch.equal(x, b[key]), key
        else:
            assert x == b[key], key


def test_sources_with_frame_access_give_the_same_samples(cfg):
    class FrameSource(MemorySource):  # like LeRobotDataset: its own frame(episode, step), episode(i, rgb=False)
        decoded = 0

        def episode(self, index, *, rgb=True):
            FrameSource.decoded += rgb
            return self.episodes[index]

        def frame(self, episode, step):
            ep = self.episodes[episode]
            return Frame(rgb={c: ep.rgb[c][step].copy() for c in ep.rgb}, depth={c: ep.depth[c][step].copy() for c in ep.depth},
                         proprio=ep.proprio[step].copy(), action=ep.actions[step].copy())

    eps = [synthetic_episode(10, seed=i) for i in range(2)]
    fast = TrainingDataset(FrameSource(eps), cfg, augment=True, split="all")
    slow = TrainingDataset(MemorySource(eps), cfg, augment=True, split="all")
    for i in (0, 9, 13):
        _equal_samples(fast[i], slow[i])
    assert FrameSource.decoded == 0
    for t in (0, 9):  # and the dataset's sample at resolution 40x48 is build_sample's before the resize
        built = build_sample(eps[1], t, cfg)
        assert torch.equal(built[K.FUTURE_RGB]["agentview"], torch.from_numpy(eps[1].rgb["agentview"][min(t + 8, 9)]).permute(2, 0, 1))


def test_the_default_frame_indexes_the_episode():
    class Counting(EpisodeList):  # frame is the protocol's default: it reads through episode()
        calls = []

        def episode(self, index, *, rgb=True):
            self.calls.append((index, rgb))
            return super().episode(index, rgb=rgb)

    eps = [synthetic_episode(6, seed=i) for i in range(2)]
    src = Counting(eps)
    for e, t in ((0, 0), (1, 5), (1, 2)):
        f = src.frame(e, t)
        assert set(f.rgb) == {"wrist", "agentview"} and set(f.depth) == set(f.rgb)
        for c in f.rgb:
            np.testing.assert_array_equal(f.rgb[c], eps[e].rgb[c][t])
            np.testing.assert_array_equal(f.depth[c], eps[e].depth[c][t])
            assert np.shares_memory(f.rgb[c], eps[e].rgb[c])  # a view, not a copy
        np.testing.assert_array_equal(f.proprio, eps[e].proprio[t])
        np.testing.assert_array_equal(f.action, eps[e].actions[t])
    assert src.calls == [(0, True), (1, True), (1, True)]  # one decode per frame
    with pytest.raises(IndexError, match=r"step 6 is outside the episode \(0\.\.5\)"):
        src.frame(0, 6)


class BadFrames(MemorySource):
    """Episode ``bad_episode``'s step ``bad_step`` is broken by ``breaks(frame) -> frame``."""

    def __init__(self, episodes, bad_episode, bad_step, breaks):
        super().__init__(episodes, path="memory://bad")
        self.bad, self.breaks = (bad_episode, bad_step), breaks

    def frame(self, episode, step):
        f = super().frame(episode, step)
        return self.breaks(f) if (episode, step) == self.bad else f


def _without(group, cam):
    return {c: v for c, v in group.items() if c != cam}


BREAKS = {  # what breaks -> the error (ObservationError: a KeyError, TypeError or ValueError)
    "missing camera": (lambda f: dataclasses.replace(f, rgb=_without(f.rgb, "agentview")),
                       r"memory://bad: episode 1 step 8: frame\.rgb has no camera 'agentview' \(cameras given: "
                       r"\['wrist'\]; expected: \['wrist', 'agentview'\]\)"),
    "missing depth": (lambda f: dataclasses.replace(f, depth=_without(f.depth, "wrist")),
                      r"memory://bad: episode 1 step 8: frame\.depth has no camera 'wrist'"),
    "float rgb": (lambda f: dataclasses.replace(f, rgb={**f.rgb, "wrist": f.rgb["wrist"].astype(np.float32)}),
                  r"memory://bad: episode 1 step 8: frame\.rgb/wrist: expected uint8 pixels in \[0, 255\], got float32"),
    "rgb without channels": (lambda f: dataclasses.replace(f, rgb={**f.rgb, "wrist": f.rgb["wrist"][..., 0]}),
                             r"episode 1 step 8: frame\.rgb/wrist: expected shape B,3,H,W or B,H,W,3 \(uint8\), "
                             r"got shape \(1, 40, 48\)"),
    "millimetre depth": (lambda f: dataclasses.replace(f, depth={**f.depth, "agentview": np.full((40, 48), 800, np.uint16)}),
                         r"episode 1 step 8: frame\.depth/agentview: expected float metres, got uint16 \(integer depth"),
    "depth of another size": (lambda f: dataclasses.replace(f, depth={**f.depth, "wrist": f.depth["wrist"][:, :40]}),
                              r"episode 1 step 8: frame\.depth/wrist: expected depth B,H,W in metres matching "
                              r"rgb/wrist \(40x48\), got shape \(1, 40, 40\)"),
    "NaN proprio": (lambda f: dataclasses.replace(f, proprio=np.full(9, np.nan, np.float32)),
                    r"episode 1 step 8: frame\.proprio: contains NaN or inf"),
    "short proprio": (lambda f: dataclasses.replace(f, proprio=f.proprio[:5]),
                      r"episode 1 step 8: frame\.proprio: expected shape \(1, 9\) \(B,P\), got \(1, 5\)"),
}


@pytest.mark.parametrize("what", list(BREAKS))
def test_a_bad_frame_fails_naming_the_episode_step_and_camera(cfg, what):
    breaks, message = BREAKS[what]
    eps = [synthetic_episode(10, seed=i) for i in range(2)]
    ds = TrainingDataset(BadFrames(eps, 1, 8, breaks), cfg, augment=False, split="all")
    for i in (10, 18):  # episode 1: step 0 shows step 8 as its future, step 8 as its present
        with pytest.raises(ObservationError, match=message):
            ds[i]
    assert ds.index[11] == (1, 1)  # episode 1, steps 1 and 9: the same source's other samples still load
    assert all(ds[i][K.FUTURE_RGB]["wrist"].shape == (3, 32, 32) for i in (9, 11))


def test_build_sample_checks_the_episode_frames(cfg):
    ep = synthetic_episode(10)
    ep.depth["wrist"][4] = np.nan  # a depth frame without any measurement: holes, filled by the codec as at inference
    assert torch.isnan(build_sample(ep, 4, cfg)[K.DEPTH]["wrist"]).all()
    ep.rgb["wrist"] = ep.rgb["wrist"].astype(np.float32)
    with pytest.raises(ObservationError, match=r"demo_3 step 4: frame\.rgb/wrist: expected uint8"):
        build_sample(ep, 4, cfg, where="demo_3")
    ep.rgb["wrist"] = ep.rgb["wrist"].astype(np.uint8)
    with pytest.raises(ObservationError, match=r"^episode step 0: frame\.proprio: expected shape \(1, 9\)"):
        build_sample(synthetic_episode(10, proprio_dim=4), 0, cfg)
    with pytest.raises(KeyError, match=r"frame\.rgb has no camera 'agentview'"):
        build_sample(synthetic_episode(10, cameras=("wrist",)), 0, cfg)
    rgb_only = build_sample(dataclasses.replace(ep, depth={}), 4, cfg.replace(**{"policy.with_depth": False}))
    assert K.DEPTH not in rgb_only and rgb_only[K.RGB]["wrist"].shape == (3, 40, 48)  # depth is not read


@pytest.fixture(scope="module")
def file_sources(tmp_path_factory):
    """The same three episodes as a LeRobot v3 folder (video RGB) and a robomimic HDF5 file (flipped images)."""
    tmp = tmp_path_factory.mktemp("sources")
    eps = make_episodes(3)
    return (LeRobotDataset(write_lerobot(tmp / "lerobot", eps), cache_episodes=1),
            HDF5Dataset(write_robomimic(tmp / "demo.hdf5", eps, flip="vertical"), HDF5Mapping(flip_images=True)))


@pytest.mark.parametrize("kind", [0, 1], ids=["lerobot", "hdf5"])
def test_file_readers_frames_give_the_samples_of_their_episodes(file_sources, kind):
    """``frame`` of LeRobotDataset / HDF5Dataset (one step decoded) equals their ``episode()`` arrays, so a
    dataset over the reader gives bit-identical samples to one over the decoded episodes."""
    src = file_sources[kind]
    decoded = MemorySource([src.episode(i) for i in range(len(src))])
    for e, t in ((2, 11), (0, 0), (2, 4)):
        f, ep = src.frame(e, t), decoded.episodes[e]
        assert set(f.rgb) == set(ep.rgb) == {"wrist", "agentview"} and set(f.depth) == set(ep.depth)
        for c in f.rgb:
            np.testing.assert_array_equal(f.rgb[c], ep.rgb[c][t])
            np.testing.assert_array_equal(f.depth[c], ep.depth[c][t])
        np.testing.assert_array_equal(f.proprio, ep.proprio[t])
        np.testing.assert_array_equal(f.action, ep.actions[t])
    cfg = micro_config()
    a = TrainingDataset(src, cfg, augment=True, split="all", seed=3)
    b = TrainingDataset(decoded, cfg, augment=True, split="all", seed=3)
    for i in (0, 11, 17, 35):
        _equal_samples(a[i], b[i])
