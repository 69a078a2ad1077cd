"""``sawam convert | stats | inspect`` through an argparse parser built with ``sawam.data.cli.register``."""
import argparse
import json

import numpy as np
import pytest

from sawam.data.cli import register
from sawam.data.hdf5 import HDF5Dataset, HDF5Mapping
from sawam.data.lerobot import LeRobotDataset, check_lerobot_v3

from .rgbd_episodes import make_episodes, write_robomimic


def run(*argv) -> int:
    parser = argparse.ArgumentParser(prog="sawam")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args([str(a) for a in argv])
    return args.fn(args)


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    eps = make_episodes(3)
    return write_robomimic(tmp_path_factory.mktemp("cli") / "lift.hdf5", eps, flip="vertical"), eps


def test_convert_both_ways_then_stats_and_inspect(raw, tmp_path, capsys):
    src, eps = raw
    lr = tmp_path / "lift_lerobot"
    assert run("convert", src, lr, "--flip", "--quiet") == 0
    assert check_lerobot_v3(lr) == [] and (lr / "meta/sawam_stats.json").is_file()
    assert "wrote 3 episodes (36 steps)" in capsys.readouterr().out
    back = tmp_path / "back.hdf5"
    assert run("convert", lr, back, "--flip", "--quiet", "--no-stats") == 0
    capsys.readouterr()
    ds = HDF5Dataset(back, HDF5Mapping(flip_images=True))
    for i, ref in enumerate(eps):
        ep = ds.episode(i)
        np.testing.assert_array_equal(ep.actions, ref.actions)
        np.testing.assert_array_equal(ep.depth["wrist"], ref.depth["wrist"])
    assert run("stats", lr, "--json") == 0
    st = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(st["action"]["max"], np.concatenate([e.actions for e in eps]).max(0))
    sheet = tmp_path / "sheet.png"
    assert run("inspect", lr, "--sheet", sheet, "--episodes", "0,2", "--frames", "3") == 0
    out = capsys.readouterr().out
    for text in ("episodes: 3   steps: 36   fps: 20", "camera wrist: rgb 32x32  + depth", "depth agentview: P2",
                 "% valid", "action [7]: min", "proprio [9]: min", "episode 1: 12 steps  success=True",
                 f"contact sheet: {sheet}"):
        assert text in out, text
    assert sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and sheet.stat().st_size > 5000


def test_convert_refuses_existing_and_leaves_nothing_on_failure(raw, tmp_path):
    src, _ = raw
    dst = tmp_path / "out"
    dst.mkdir()
    with pytest.raises(ValueError, match="already exists"):
        run("convert", src, dst)
    bad = write_robomimic(tmp_path / "bad.hdf5", make_episodes(3))
    import h5py

    with h5py.File(bad, "a") as f:
        f["data/demo_2/actions"][5, 0] = np.nan
    with pytest.raises(ValueError, match=r"bad.hdf5: data/demo_2/actions: NaN/inf at steps \[5\]"):
        run("convert", bad, tmp_path / "half", "--quiet")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.hdf5", "out"]  # no half-written dataset or temp


def test_convert_options_reach_the_writer(raw, tmp_path):
    src, eps = raw
    lr = tmp_path / "png"
    run("convert", src, lr, "--flip", "--rgb-storage", "image", "--depth-storage", "uint16_mm", "--fps", "15",
        "--cameras", "wrist", "--quiet", "--no-stats")
    ds = LeRobotDataset(lr)
    assert ds.fps == 15 and ds.cameras == ("wrist",)
    np.testing.assert_array_equal(ds.episode(1).rgb["wrist"], eps[1].rgb["wrist"])
    with pytest.raises(ValueError, match="--camera expects NAME=OBS_PREFIX"):
        run("stats", src, "--camera", "wrist")
