"""``sawam convert | stats | inspect`` through an argparse parser built with ``sawam.data.cli.register``."""
import argparse
import json

import h5py
import numpy as np
import pytest

from sawam.data.cli import register
from sawam.formats.hdf5 import HDF5Dataset, HDF5Mapping
from sawam.formats.lerobot import LeRobotDataset, check_lerobot_v3
from tests.formats.rgbd_episodes import make_episodes, write_robomimic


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
    out = capsys.readouterr()
    assert "wrote 3 episodes (36 steps)" in out.out and "renamed" not in out.err  # names kept: no notice
    ds = LeRobotDataset(lr)
    assert ds.cameras == ("agentview", "robot0_eye_in_hand")  # the obs prefixes, not renamed to 'wrist'
    names = json.loads((lr / "meta/info.json").read_text())["features"]["observation.state"]["names"]
    assert names[:3] == ["robot0_gripper_qpos.0", "robot0_gripper_qpos.1", "robot0_eef_pos.0"]
    back = tmp_path / "back.hdf5"
    assert run("convert", lr, back, "--flip", "--quiet", "--no-stats") == 0
    capsys.readouterr()
    with h5py.File(src) as a, h5py.File(back) as b:  # the raw layout comes back: camera and proprio keys
        assert set(a["data/demo_0/obs"].keys()) == set(b["data/demo_0/obs"].keys())
        np.testing.assert_array_equal(b["data/demo_1/obs/robot0_eef_quat"][()], eps[1].proprio[:, 5:9])
    ds = HDF5Dataset(back, HDF5Mapping(flip_images=True))
    for i, ref in enumerate(eps):
        ep = ds.episode(i)
        np.testing.assert_array_equal(ep.actions, ref.actions)
        d = ref.depth["wrist"]  # exact where valid; LeRobot stores every hole as 0
        np.testing.assert_array_equal(ep.depth["wrist"], np.where(np.isfinite(d) & (d > 0), d, 0))
    again = tmp_path / "again"
    assert run("convert", back, again, "--quiet", "--no-stats") == 0  # the file's recorded mapping: same names
    assert LeRobotDataset(again).cameras == ds_cameras(lr)
    capsys.readouterr()
    assert run("stats", lr, "--json") == 0
    st = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(st["action"]["max"], np.concatenate([e.actions for e in eps]).max(0))
    sheet = tmp_path / "sheet.png"
    assert run("inspect", lr, "--sheet", sheet, "--episodes", "0,2", "--frames", "3") == 0
    out = capsys.readouterr().out
    for text in ("episodes: 3   steps: 36   fps: 20", "camera robot0_eye_in_hand: rgb 32x32  + depth",
                 "depth agentview: P2", "% valid", "action [7]: min", "proprio [9]: min",
                 "episode 1: 12 steps  success=True", f"contact sheet: {sheet}"):
        assert text in out, text
    assert sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and sheet.stat().st_size > 5000


def ds_cameras(root):
    return LeRobotDataset(root).cameras


def test_renames_only_when_asked_and_say_so(raw, tmp_path, capsys):
    src, _ = raw
    lr = tmp_path / "renamed"
    assert run("convert", src, lr, "--mapping", "robosuite", "--depth-unit", "m", "--quiet", "--no-stats") == 0
    assert ds_cameras(lr) == ("wrist", "agentview")
    assert "notice: cameras renamed (--mapping robosuite): robot0_eye_in_hand -> wrist" in capsys.readouterr().err
    lr2 = tmp_path / "renamed2"
    assert run("convert", src, lr2, "--camera", "hand=robot0_eye_in_hand", "--quiet", "--no-stats") == 0
    assert ds_cameras(lr2) == ("hand",)
    assert "cameras renamed (--camera): robot0_eye_in_hand -> hand" in capsys.readouterr().err


def test_lerobot_state_names_label_the_hdf5_split(tmp_path, capsys):
    """A LeRobot state whose names are not obs keys is written as one 'proprio' key, names kept."""
    from sawam.formats.lerobot import LeRobotWriter

    eps = make_episodes(2)
    for ep in eps:
        ep.meta["proprio_names"] = [f"joint{i}.pos" for i in range(9)]  # LeRobot-style motor names
    lr = tmp_path / "lr"
    with LeRobotWriter(lr, fps=10) as w:
        for ep in eps:
            w.add_episode(ep)
    out = tmp_path / "out.hdf5"
    assert run("convert", lr, out, "--quiet", "--no-stats") == 0
    with h5py.File(out) as f:
        assert sorted(f["data/demo_0/obs"].keys()) == ["agentview_depth", "agentview_image", "proprio", "wrist_depth",
                                                       "wrist_image"]  # no robot0_eef_* labels for joint angles
    back = tmp_path / "back"
    assert run("convert", out, back, "--quiet", "--no-stats") == 0
    info = json.loads((back / "meta/info.json").read_text())
    assert info["features"]["observation.state"]["names"] == [f"joint{i}.pos" for i in range(9)]
    assert ds_cameras(back) == ("wrist", "agentview")


def test_rgb_only_libero_file_is_accepted_with_a_notice(tmp_path, capsys):
    eps = make_episodes(2)
    path = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"  # the published LIBERO layout: RGB only
    with h5py.File(path, "w") as f:
        for i, ep in enumerate(eps):
            g = f.create_group(f"data/demo_{i}")
            g.create_dataset("actions", data=ep.actions)
            g.create_dataset("robot_states", data=ep.proprio)
            g.create_dataset("obs/agentview_rgb", data=ep.rgb["agentview"][:, ::-1, ::-1])
            g.create_dataset("obs/eye_in_hand_rgb", data=ep.rgb["wrist"][:, ::-1, ::-1])
    with pytest.raises(KeyError, match=r"camera 'wrist' missing: expected key obs/robot0_eye_in_hand_image; obs keys: "
                                       r"\['agentview_rgb', 'eye_in_hand_rgb'\]; this file matches --mapping libero"):
        run("convert", path, tmp_path / "no_mapping", "--quiet")
    lr = tmp_path / "libero"
    assert run("convert", path, lr, "--mapping", "libero", "--quiet") == 0
    err = capsys.readouterr().err
    assert "has no depth for camera(s) wrist, agentview: it is read as RGB-only" in err
    assert "Add metric depth with `sawam regenerate`" in err
    ds = LeRobotDataset(lr)
    assert not ds.has_depth and ds.cameras == ("wrist", "agentview")
    np.testing.assert_array_equal(ds.episode(1).actions, eps[1].actions)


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
        "--cameras", "robot0_eye_in_hand", "--quiet", "--no-stats")
    ds = LeRobotDataset(lr)
    assert ds.fps == 15 and ds.cameras == ("robot0_eye_in_hand",)
    assert json.loads((lr / "meta/info.json").read_text())["features"]["observation.depth.robot0_eye_in_hand"][
        "dtype"] == "uint16"
    np.testing.assert_array_equal(ds.episode(1).rgb["robot0_eye_in_hand"], eps[1].rgb["wrist"])
    with pytest.raises(ValueError, match="--camera expects NAME=OBS_PREFIX"):
        run("stats", src, "--camera", "wrist")
