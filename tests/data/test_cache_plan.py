"""sawam.data.cache_plan: the shard split every process computes alike, the storage estimate of the paper
presets, the free-disk refusal and ``sawam cache --dry-run``."""
import argparse
import json
import shutil
from collections import namedtuple

import pytest

from sawam.config import preset
from sawam.data import cache_cli
from sawam.data.cache_plan import NotEnoughDisk, StoragePlan, check_disk, parse_shard, shard_from_env, shard_ranges
from sawam.data.latent_cache import storage_plan

Usage = namedtuple("Usage", "total used free")


@pytest.mark.parametrize("lengths, n", [([5] * 10, 3), ([1, 100, 1, 1, 1, 50], 4), ([7, 3], 2), ([4, 4, 4], 3),
                                        ([300] + [1] * 9, 5)])
def test_shards_are_contiguous_disjoint_non_empty_and_cover_every_episode(lengths, n):
    ranges = shard_ranges(lengths, n)
    assert len(ranges) == n and ranges[0][0] == 0 and ranges[-1][1] == len(lengths)
    assert all(a < b for a, b in ranges) and all(r[1] == s[0] for r, s in zip(ranges, ranges[1:]))
    assert shard_ranges(lengths, n) == ranges  # a function of the lengths only: every process agrees


def test_shards_hold_about_equal_steps():
    ranges = shard_ranges([100] * 40, 4)
    assert ranges == [(0, 10), (10, 20), (20, 30), (30, 40)]
    steps = [sum([37 + (i * 13) % 50 for i in range(200)][a:b]) for a, b in shard_ranges(
        [37 + (i * 13) % 50 for i in range(200)], 8)]
    assert max(steps) - min(steps) <= 2 * 87  # within two episodes of each other


def test_shard_arguments_and_torchrun_environment():
    assert parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "-1/2", "1", "a/b"):
        with pytest.raises(ValueError, match="--shard"):
            parse_shard(bad)
    with pytest.raises(ValueError, match="cannot split 2 episodes into 3 shards"):
        shard_ranges([5, 5], 3)
    assert shard_from_env({"RANK": "3", "WORLD_SIZE": "8", "LOCAL_RANK": "3"}) == (3, 8)
    assert shard_from_env({"RANK": "0", "WORLD_SIZE": "1"}) is None and shard_from_env({}) is None


def test_storage_of_the_paper_presets_and_float16_halves_it():
    """LIBERO (sequence mode, 13 slots of 16 x 28 x 28) and RoboCasa (17 slots): the issue's 0.65 / 0.85 MB."""
    libero, robocasa = preset("libero"), preset("robocasa")
    f32 = storage_plan(libero, 1000, 8, "float32")
    assert f32.row_shape == (16, 13, 28, 28) and f32.bytes_per_sample == 16 * 13 * 28 * 28 * 4 == 652_288
    assert storage_plan(robocasa, 1, 1, "float32").bytes_per_sample == 16 * 17 * 28 * 28 * 4 == 852_992
    f16 = storage_plan(libero, 1000, 8, "float16")
    assert f16.latent_bytes * 2 == f32.latent_bytes == 1000 * 8 * 652_288
    assert f32.total_bytes - f32.latent_bytes == 1000 * (7 + 9) * 4  # actions + proprio, float32
    assert "8 draws" in f32.describe() and "5.22 GB of latents" in f32.describe()


def test_disk_refusal(tmp_path, monkeypatch):
    """The free space is faked (shutil.disk_usage): a disk that is actually full cannot be made here."""
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9 - 5000, 5000))
    assert check_disk(tmp_path / "not" / "yet", 5000, "x") == 5000  # checked at the nearest existing folder
    with pytest.raises(NotEnoughDisk, match=r"the cache needs 5.00 KB but .* has 5.00 KB free.*--storage-dtype"):
        check_disk(tmp_path / "c", 5001, "the cache")
    plan = StoragePlan(10, 2, (4, 4), "float16")
    assert plan.bytes_per_sample == 32 and plan.latent_bytes == 640


def _cache(argv):
    parser = argparse.ArgumentParser(prog="sawam")
    cache_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["cache", *argv])
    return args.fn(args)


def test_dry_run_prints_the_plan_without_data_or_weights(capsys, tmp_path):
    """The LIBERO preset has no tokenizer weights here: a dry run needs none, and writes nothing."""
    plans = {}
    for dt in ("float32", "float16"):
        assert _cache(["--preset", "libero", "--dry-run", "--steps", "1000", "--draws", "8", "--out",
                       str(tmp_path / "c"), "--storage-dtype", dt]) == 0
        plans[dt] = json.loads(capsys.readouterr().out)
    assert plans["float32"]["latent_bytes"] == 1000 * 8 * 652_288 == 2 * plans["float16"]["latent_bytes"]
    assert plans["float16"]["bytes_per_sample"] == 326_144 and not (tmp_path / "c").exists()
    with pytest.raises(ValueError, match="--data is required"):
        _cache(["--preset", "libero", "--out", str(tmp_path / "c")])
    with pytest.raises(ValueError, match="--steps is for --dry-run only"):
        _cache(["--preset", "libero", "--data", "x", "--steps", "5", "--out", str(tmp_path / "c")])


def test_shard_flag_under_torchrun_is_refused(monkeypatch, tmp_path):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    with pytest.raises(ValueError, match=r"under torchrun: each rank already writes shard RANK/WORLD_SIZE \(1/2\)"):
        _cache(["--preset", "libero", "--dry-run", "--steps", "10", "--shard", "0/2", "--out", str(tmp_path)])
