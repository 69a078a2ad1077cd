"""LeRobot v3: write/read round trip, LeRobot loader schema rules, random access, crash safety, bad input."""
import json
import os

import numpy as np
import pyarrow.parquet as pq
import pytest

from sawam.formats.lerobot import LeRobotDataset, LeRobotWriter, check_lerobot_v3
from sawam.formats.lerobot_schema import DEFAULT_FEATURES, INFO_KEYS, STAGING_DIR, read_info

from .rgbd_episodes import assert_frames_match_episode, make_episode, make_episodes

VIDEO_MIN_PSNR_DB = 32.0  # measured >= 34.5 dB on these 32x32 frames (libx264 CRF 18, yuv420p); docs/datasets.md
VIDEO_MAX_MEAN_ABS = 4.0  # measured <= 3.0 (of 255)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / mse))


def write(root, episodes, **kw):
    with LeRobotWriter(root, fps=10, **kw) as w:
        for ep in episodes:
            w.add_episode(ep)
    return root


@pytest.fixture(scope="module")
def video_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("lr") / "video"
    eps = make_episodes(3)
    write(root, eps)
    return root, eps


def test_round_trip_video_storage(video_ds):
    root, eps = video_ds
    ds = LeRobotDataset(root)
    assert len(ds) == 3 and ds.lengths() == [12, 12, 12] and ds.fps == 10
    assert ds.cameras == ("wrist", "agentview") and ds.has_depth
    for i, ref in enumerate(eps):
        ep = ds.episode(i)
        np.testing.assert_array_equal(ep.actions, ref.actions)
        np.testing.assert_array_equal(ep.proprio, ref.proprio)
        np.testing.assert_array_equal(ep.states, ref.states)
        for cam in ref.cameras:
            d = ref.depth[cam]  # exact where valid; every hole (0 / NaN / inf) is stored as LeRobot's 0
            np.testing.assert_array_equal(ep.depth[cam], np.where(np.isfinite(d) & (d > 0), d, 0))
            assert np.isnan(d).any() and np.isinf(d).any()  # the reference has every kind of hole
            np.testing.assert_array_equal(ep.intrinsics[cam], ref.intrinsics[cam])
            np.testing.assert_array_equal(ep.extrinsics[cam], ref.extrinsics[cam])
            assert ep.rgb[cam].shape == ref.rgb[cam].shape and ep.rgb[cam].dtype == np.uint8
            assert psnr(ep.rgb[cam], ref.rgb[cam]) > VIDEO_MIN_PSNR_DB
            assert np.abs(ep.rgb[cam].astype(int) - ref.rgb[cam]).mean() < VIDEO_MAX_MEAN_ABS
        assert ep.instruction == ref.instruction and ep.success == ref.success
        assert ep.meta["seed"] == i


def test_round_trip_image_storage_and_uint16_depth(tmp_path):
    eps = make_episodes(2)
    root = write(tmp_path / "img", eps, rgb_storage="image", depth_storage="uint16_mm")
    assert check_lerobot_v3(root) == []
    ds = LeRobotDataset(root)
    info = read_info(root)
    assert info["features"]["observation.images.wrist"]["dtype"] == "image"
    assert info["features"]["observation.depth.wrist"]["dtype"] == "uint16"
    for i, ref in enumerate(eps):
        ep = ds.episode(i)
        for cam in ref.cameras:
            np.testing.assert_array_equal(ep.rgb[cam], ref.rgb[cam])  # PNG: exact
            d = ref.depth[cam]
            ok = np.isfinite(d) & (d > 0)
            want = np.where(ok, np.rint(np.where(ok, d, 0) * 1000) / 1000, 0).astype(np.float32)
            np.testing.assert_allclose(ep.depth[cam], want, rtol=0, atol=1e-6)  # 1 mm steps, holes -> 0
            assert np.abs(ep.depth[cam][ok] - d[ok]).max() <= 0.0005 + 1e-6


def test_schema_follows_lerobot_loader_rules(video_ds):
    root, eps = video_ds
    assert check_lerobot_v3(root) == []
    info = json.loads((root / "meta/info.json").read_text())
    assert set(INFO_KEYS) <= set(info) and info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == 3 and info["total_frames"] == 36 and info["total_tasks"] == 2
    assert info["splits"] == {"train": "0:3"}
    feats = info["features"]
    for key, ft in DEFAULT_FEATURES.items():
        assert feats[key]["dtype"] == ft["dtype"]
    vid = feats["observation.images.wrist"]
    assert vid["dtype"] == "video" and vid["shape"] == [32, 32, 3] and vid["info"]["video.fps"] == 10
    cols = set(pq.read_schema(root / "data/chunk-000/file-000.parquet").names)
    assert cols == {k for k, ft in feats.items() if ft["dtype"] != "video"}
    ep_cols = pq.read_schema(root / "meta/episodes/chunk-000/file-000.parquet").names
    for c in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
              "dataset_to_index", "videos/observation.images.wrist/from_timestamp", "stats/action/mean"):
        assert c in ep_cols
    assert pq.ParquetFile(root / "data/chunk-000/file-000.parquet").metadata.num_row_groups == 3
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.shape(stats["observation.images.wrist"]["mean"]) == (3, 1, 1)
    all_actions = np.concatenate([e.actions for e in eps])
    np.testing.assert_allclose(stats["action"]["mean"], all_actions.mean(0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(stats["action"]["std"], all_actions.std(0), rtol=1e-5, atol=1e-7)
    assert stats["action"]["count"] == [36]
    tasks_meta = json.loads(pq.read_schema(root / "meta/tasks.parquet").metadata[b"pandas"])
    assert tasks_meta["index_columns"] == ["__index_level_0__"]


def test_checker_reports_broken_datasets(video_ds, tmp_path):
    import shutil

    root = tmp_path / "broken"
    shutil.copytree(video_ds[0], root)
    info = json.loads((root / "meta/info.json").read_text())
    info["total_frames"] = 99
    (root / "meta/info.json").write_text(json.dumps(info))
    pq.write_table(pq.read_table(root / "data/chunk-000/file-000.parquet"), root / "data/chunk-000/file-001.parquet")
    problems = "\n".join(check_lerobot_v3(root))
    assert "total_frames = 99, expected 36" in problems
    assert "file-001.parquet: not referenced" in problems


def test_frame_random_access_matches_episode(video_ds):
    ds = LeRobotDataset(video_ds[0], cache_episodes=1)
    assert_frames_match_episode(ds, 2, (11, 0, 5))
    f0 = ds.frame(0, 3)  # another episode, evicting the cache
    np.testing.assert_array_equal(f0.action, ds.episode(0).actions[3])
    with pytest.raises(IndexError, match="episode 2 has 12 steps"):
        ds.frame(2, 12)
    light = ds.episode(1, rgb=False)
    assert light.rgb == {} and light.depth["wrist"].shape == (12, 32, 32)


def test_resume_discards_partial_episode_and_appends(tmp_path):
    root = tmp_path / "collect"
    eps = make_episodes(5)
    w = LeRobotWriter(root, fps=10)
    w.add_episode(eps[0])
    w.add_episode(eps[1])
    partial = root / STAGING_DIR / ".tmp-episode-000002-crash"  # a crash in the middle of episode 2
    partial.mkdir()
    (partial / "data.parquet").write_bytes(b"half")
    del w
    with pytest.raises(ValueError, match="resume=True"):
        LeRobotWriter(root, fps=10)
    w = LeRobotWriter(root, fps=10, resume=True)
    assert w.num_episodes == 2 and not partial.exists()
    assert w.add_episode(eps[2]) == 2
    w.finalize()
    w.finalize()  # idempotent
    assert check_lerobot_v3(root) == [] and len(LeRobotDataset(root)) == 3
    with LeRobotWriter(root, fps=10, resume=True) as w:  # append to a finished dataset: new files
        assert w.num_episodes == 3
        w.add_episode(eps[3])
        w.add_episode(eps[4])
    assert check_lerobot_v3(root) == []
    ds = LeRobotDataset(root)
    assert len(ds) == 5 and (root / "data/chunk-000/file-001.parquet").exists()
    assert (root / "videos/observation.images.wrist/chunk-000/file-001.mp4").exists()
    for i in (2, 4):
        np.testing.assert_array_equal(ds.episode(i).actions, eps[i].actions)
    assert [ds.episode(i, rgb=False).instruction for i in range(5)] == [e.instruction for e in eps]


def test_interrupted_finalize_recovers(tmp_path, monkeypatch):
    root = tmp_path / "crash"
    eps = make_episodes(2)
    w = LeRobotWriter(root, fps=10)
    for ep in eps:
        w.add_episode(ep)

    def boom(self, rows):
        raise OSError("disk full")

    with monkeypatch.context() as m:
        m.setattr(LeRobotWriter, "_write_episodes", boom)
        with pytest.raises(OSError):
            w.finalize()
    assert (root / "data/chunk-000/file-000.parquet").exists()  # orphan: not committed
    with pytest.raises(FileNotFoundError):
        LeRobotDataset(root)
    w = LeRobotWriter(root, fps=10, resume=True)
    assert w.num_episodes == 2 and not (root / "data/chunk-000/file-000.parquet").exists()
    w.finalize()
    assert check_lerobot_v3(root) == []
    np.testing.assert_array_equal(LeRobotDataset(root).episode(1).actions, eps[1].actions)


def test_bad_episodes_are_rejected_with_context(tmp_path):
    w = LeRobotWriter(tmp_path / "bad", fps=10)
    w.add_episode(make_episode(0))
    nan = make_episode(1)
    nan.actions[4, 2] = np.nan
    with pytest.raises(ValueError, match=r"bad: episode 1: actions has NaN/inf at steps \[4\]"):
        w.add_episode(nan)
    with pytest.raises(ValueError, match=r"episode 1: missing observation.images.agentview"):
        w.add_episode(make_episode(1, cameras=("wrist",)))
    with pytest.raises(ValueError, match=r"episode 1: observation.images.wrist has shape \[16, 16, 3\], "
                                         r"expected \[32, 32, 3\]"):
        w.add_episode(make_episode(1, size=16))
    empty = make_episode(1)
    empty.actions, empty.proprio = empty.actions[:0], empty.proprio[:0]
    with pytest.raises(ValueError, match="episode 1: empty episode"):
        w.add_episode(empty)
    mm = make_episode(1)
    mm.depth["wrist"] = mm.depth["wrist"] * 1000.0
    with pytest.raises(ValueError, match="episode 1: depth/wrist has P98 = .* millimetres"):
        w.add_episode(mm)
    assert w.num_episodes == 1
    odd = LeRobotWriter(tmp_path / "odd", fps=10)
    with pytest.raises(ValueError, match=r"odd: episode 0: video \(yuv420p\) needs even image sizes"):
        odd.add_episode(make_episode(0, size=31))
    assert odd.add_episode(make_episode(0, size=16)) == 0  # a failed first episode fixes no schema


def test_bad_files_name_file_episode_and_key(video_ds, tmp_path):
    import shutil

    with pytest.raises(KeyError, match=r"info.json: camera 'left' not found: expected feature "
                                       r"'observation.images.left'"):
        LeRobotDataset(video_ds[0], cameras=["left"])
    root = tmp_path / "trunc"
    shutil.copytree(video_ds[0], root)
    mp4 = root / "videos/observation.images.agentview/chunk-000/file-000.mp4"
    mp4.write_bytes(mp4.read_bytes()[: mp4.stat().st_size // 2])
    ds = LeRobotDataset(root)
    with pytest.raises(ValueError, match=r"episode 0: observation.images.agentview: .*file-000.mp4"):
        ds.episode(0)
    data = root / "data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"data/chunk-000/file-000.parquet: not a readable parquet file"):
        LeRobotDataset(root).episode(1, rgb=False)


def test_not_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a LeRobot dataset"):
        LeRobotDataset(tmp_path)
    os.makedirs(tmp_path / "meta")
    (tmp_path / "meta/info.json").write_text(json.dumps({k: None for k in INFO_KEYS} | {"codebase_version": "v2.1"}))
    with pytest.raises(ValueError, match="only LeRobot v3"):
        LeRobotDataset(tmp_path)
