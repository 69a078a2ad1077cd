"""robomimic-style HDF5: key mapping, flips, proprio composition, depth units, round trips, bad input."""
import json

import h5py
import numpy as np
import pytest

from sawam.formats.hdf5 import PRESETS, HDF5Dataset, HDF5Mapping, instruction_from_filename, write_hdf5
from sawam.formats.lerobot import LeRobotDataset, LeRobotWriter

from .rgbd_episodes import assert_frames_match_episode, make_episodes, write_robomimic
from .test_lerobot import VIDEO_MAX_MEAN_ABS, VIDEO_MIN_PSNR_DB, psnr


@pytest.fixture(scope="module")
def eps():
    return make_episodes(3)


@pytest.fixture(scope="module")
def robosuite_file(tmp_path_factory, eps):
    """As robosuite collection stores it: images upside down, depth T,H,W,1, proprio in robot0_* keys."""
    return write_robomimic(tmp_path_factory.mktemp("h5") / "lift.hdf5", eps, flip="vertical")


def test_mapping_flip_proprio_and_instruction(robosuite_file, eps):
    ds = HDF5Dataset(robosuite_file, HDF5Mapping(flip_images=True))
    assert len(ds) == 3 and ds.lengths() == [12] * 3 and ds.fps == 20
    assert ds.cameras == ("wrist", "agentview") and ds.depth_cameras == ("wrist", "agentview")
    for i, ref in enumerate(eps):
        ep = ds.episode(i)
        for cam in ref.cameras:
            np.testing.assert_array_equal(ep.rgb[cam], ref.rgb[cam])  # flipped back upright
            np.testing.assert_array_equal(ep.depth[cam], ref.depth[cam])
        np.testing.assert_array_equal(ep.proprio, ref.proprio)  # gripper qpos 2 + eef pos 3 + eef quat 4
        assert ep.proprio.shape == (12, 9) and ep.proprio.dtype == np.float32
        np.testing.assert_array_equal(ep.actions, ref.actions)
        np.testing.assert_array_equal(ep.states, ref.states)
        assert ep.instruction == ref.instruction  # RoboCasa-style ep_meta["lang"]
        assert ep.meta["proprio_names"][:3] == ["robot0_gripper_qpos.0", "robot0_gripper_qpos.1", "robot0_eef_pos.0"]
    unflipped = HDF5Dataset(robosuite_file).episode(0)
    np.testing.assert_array_equal(unflipped.rgb["wrist"], eps[0].rgb["wrist"][:, ::-1])
    assert_frames_match_episode(ds, 1, (7, 0, 11))  # one step read by slicing (flipped the same way)
    np.testing.assert_array_equal(ds.frame(1, 7).rgb["agentview"], eps[1].rgb["agentview"][7])
    with pytest.raises(IndexError, match="data/demo_1 has 12 steps, step 12 is out of range"):
        ds.frame(1, 12)


def test_round_trip_hdf5_lerobot_hdf5(tmp_path, robosuite_file, eps):
    mapping = HDF5Mapping(flip_images=True)
    src = HDF5Dataset(robosuite_file, mapping)
    for storage in ("video", "image"):
        root = tmp_path / f"lr_{storage}"
        with LeRobotWriter(root, fps=src.fps, rgb_storage=storage) as w:
            for i in range(len(src)):
                w.add_episode(src.episode(i))
        lr = LeRobotDataset(root)
        out = tmp_path / f"back_{storage}.hdf5"
        write_hdf5(out, (lr.episode(i) for i in range(len(lr))), mapping)
        back = HDF5Dataset(out, mapping)
        with h5py.File(robosuite_file) as a, h5py.File(out) as b:  # the raw (flipped) layout is reproduced
            assert set(a["data/demo_0/obs"].keys()) == set(b["data/demo_0/obs"].keys())
        for i, ref in enumerate(eps):
            ep = back.episode(i)
            np.testing.assert_array_equal(ep.actions, ref.actions)
            np.testing.assert_array_equal(ep.proprio, ref.proprio)
            assert ep.instruction == ref.instruction and ep.success  # the raw file has no success flags
            for cam in ref.cameras:
                d = ref.depth[cam]  # exact where valid; LeRobot stores every hole as 0
                np.testing.assert_array_equal(ep.depth[cam], np.where(np.isfinite(d) & (d > 0), d, 0))
                if storage == "image":
                    np.testing.assert_array_equal(ep.rgb[cam], ref.rgb[cam])
                else:
                    assert psnr(ep.rgb[cam], ref.rgb[cam]) > VIDEO_MIN_PSNR_DB
                    assert np.abs(ep.rgb[cam].astype(int) - ref.rgb[cam]).mean() < VIDEO_MAX_MEAN_ABS


def test_sawam_written_file_keeps_everything(tmp_path, eps):
    out = tmp_path / "sawam.hdf5"
    write_hdf5(out, eps)
    back = HDF5Dataset(out)
    for i, ref in enumerate(eps):
        ep = back.episode(i)
        assert ep.success == ref.success and ep.meta["seed"] == i
        for cam in ref.cameras:
            np.testing.assert_array_equal(ep.rgb[cam], ref.rgb[cam])
            np.testing.assert_array_equal(ep.intrinsics[cam], ref.intrinsics[cam])
            np.testing.assert_array_equal(ep.extrinsics[cam], ref.extrinsics[cam])


def test_libero_preset(tmp_path, eps):
    path = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    with h5py.File(path, "w") as f:
        for i, ep in enumerate(eps[:2]):
            g = f.create_group(f"data/demo_{i}")
            g.create_dataset("actions", data=ep.actions)
            g.create_dataset("robot_states", data=ep.proprio)
            g.create_dataset("obs/agentview_rgb", data=ep.rgb["agentview"][:, ::-1, ::-1])
            g.create_dataset("obs/eye_in_hand_rgb", data=ep.rgb["wrist"][:, ::-1, ::-1])
    ds = HDF5Dataset(path, HDF5Mapping.preset("libero"))
    ep = ds.episode(1)
    np.testing.assert_array_equal(ep.rgb["agentview"], eps[1].rgb["agentview"])  # rotated 180 degrees back
    np.testing.assert_array_equal(ep.proprio, eps[1].proprio)  # demo-level robot_states
    assert ep.instruction == "turn on the stove" and not ds.has_depth
    ds.close()  # h5py refuses to reopen a file for writing while a reader holds it
    with h5py.File(path, "a") as f:
        f["data"].attrs["problem_info"] = json.dumps({"language_instruction": "turn on the stove please"})
    assert HDF5Dataset(path, HDF5Mapping.preset("libero")).episode(0).instruction == "turn on the stove please"
    assert instruction_from_filename("LIVING_ROOM_SCENE2_put_both_the_soup_and_the_box_in_the_basket_demo.hdf5") \
        == "put both the soup and the box in the basket"
    assert set(PRESETS) == {"robosuite", "libero", "robocasa"}
    assert HDF5Mapping.preset("robocasa").cameras["left"] == "robot0_agentview_left"
    with pytest.raises(KeyError, match="preset 'nope' is unknown"):
        HDF5Mapping.preset("nope")


def test_depth_units(tmp_path, eps):
    mm = write_robomimic(tmp_path / "mm.hdf5", eps[:1], depth_scale=1000.0)
    got = HDF5Dataset(mm, HDF5Mapping(depth_unit="mm")).episode(0).depth["wrist"]
    np.testing.assert_allclose(got, eps[0].depth["wrist"], rtol=1e-6)
    near, far = 0.02, 5.0
    z = write_robomimic(tmp_path / "z.hdf5", eps[:1], depth_scale=1.0)
    with h5py.File(z, "a") as f, np.errstate(divide="ignore", invalid="ignore"):
        d = eps[0].depth["agentview"].astype(np.float64)
        del f["data/demo_0/obs/agentview_depth"]
        f["data/demo_0/obs/agentview_depth"] = ((1 - near / d) / (1 - near / far))[..., None]
    m = HDF5Mapping.preset("robosuite", flip_images=False, depth_near=near, depth_far=far)
    got = HDF5Dataset(z, m).episode(0).depth["agentview"]
    ok = np.isfinite(eps[0].depth["agentview"]) & (eps[0].depth["agentview"] > 0)
    np.testing.assert_allclose(got[ok], eps[0].depth["agentview"][ok], rtol=1e-5)
    with pytest.raises(ValueError, match="normalized-robosuite' needs depth_near and depth_far"):
        HDF5Dataset(z, HDF5Mapping.preset("robosuite"))


def test_bad_input_names_file_demo_key(tmp_path, eps):
    path = write_robomimic(tmp_path / "bad.hdf5", eps)
    with pytest.raises(KeyError, match=r"bad.hdf5: data/demo_0: camera 'left' missing: expected key obs/left_image"):
        HDF5Dataset(path, HDF5Mapping(cameras={"left": "left"}))
    with pytest.raises(KeyError, match=r"bad.hdf5: data/demo_0: proprio key 'robot0_joint_pos' missing: expected "
                                       r"obs/robot0_joint_pos"):
        HDF5Dataset(path, HDF5Mapping(proprio_keys=("robot0_joint_pos",), proprio_dims=None)).episode(0)
    with h5py.File(path, "a") as f:
        f["data/demo_1/actions"][3, 1] = np.nan
        del f["data/demo_2/obs/agentview_image"]
        f["data/demo_2/obs/agentview_image"] = eps[2].rgb["agentview"][:10]
    with HDF5Dataset(path) as ds:
        with pytest.raises(ValueError, match=r"bad.hdf5: data/demo_1/actions: NaN/inf at steps \[3\]"):
            ds.episode(1)
        with pytest.raises(ValueError, match=r"data/demo_2/obs/agentview_image: 10 steps, expected 12"):
            ds.episode(2)
    mm = write_robomimic(tmp_path / "mm.hdf5", eps[:1], depth_scale=1000.0)
    with pytest.raises(ValueError, match=r"mm.hdf5: data/demo_0/obs/robot0_eye_in_hand_depth: depth P98 = "
                                         r".*millimetres"):
        HDF5Dataset(mm).episode(0)
    with h5py.File(path, "a") as f:
        g = f.create_group("data/demo_3")
        g.create_dataset("actions", data=np.zeros((0, 7)))
        for k in f["data/demo_0/obs"]:
            g.create_dataset(f"obs/{k}", data=f[f"data/demo_0/obs/{k}"][:0])
    with HDF5Dataset(path) as ds, pytest.raises(ValueError, match=r"bad.hdf5: data/demo_3: empty episode"):
        ds.episode(3)
    trunc = tmp_path / "trunc.hdf5"
    trunc.write_bytes(path.read_bytes()[:2048])
    with pytest.raises(ValueError, match=r"trunc.hdf5: cannot open as HDF5 .*truncated"):
        HDF5Dataset(trunc)
    no_text = write_robomimic(tmp_path / "notext.hdf5", eps[:1], attrs_instruction="none")
    with pytest.raises(ValueError, match=r"notext.hdf5: data/demo_0: no instruction text"):
        HDF5Dataset(no_text).episode(0)
    assert HDF5Dataset(no_text, HDF5Mapping(instruction="lift it")).episode(0).instruction == "lift it"


def test_write_hdf5_is_atomic(tmp_path, eps):
    bad = make_episodes(2)
    bad[1].actions[0, 0] = np.inf

    out = tmp_path / "out.hdf5"
    with pytest.raises(ValueError, match=r"out.hdf5: episode 1: actions has NaN/inf"):
        write_hdf5(out, bad)
    assert list(tmp_path.iterdir()) == []  # neither the file nor a temporary is left


def test_the_mapping_module_is_what_reader_and_writer_share():
    """HDF5Mapping and its conventions live in sawam.formats.hdf5_mapping (reader and writer import them from there,
    no cycle); sawam.formats.hdf5 re-exports the public names."""
    from sawam.formats import hdf5, hdf5_mapping, hdf5_write

    assert hdf5.HDF5Mapping is hdf5_mapping.HDF5Mapping is hdf5_write.HDF5Mapping
    assert hdf5.PRESETS is hdf5_mapping.PRESETS and hdf5.write_hdf5 is hdf5_write.write_hdf5
    frames = np.arange(2 * 3 * 4).reshape(2, 3, 4)
    for mode, expect in (("vertical", frames[:, ::-1]), ("rot180", frames[:, ::-1, ::-1])):
        m = HDF5Mapping(flip_images=True, flip_mode=mode)
        flipped = hdf5_mapping.flip_frames(frames, m)
        assert np.array_equal(flipped, expect) and flipped.flags["C_CONTIGUOUS"]
        assert np.array_equal(hdf5_mapping.flip_frames(flipped, m), frames)  # an involution
    assert hdf5_mapping.flip_frames(frames, HDF5Mapping()) is frames
    names = ["demo_10", "demo_2", "extra", "demo_1"]
    assert sorted(names, key=hdf5_mapping.demo_sort_key) == ["demo_1", "demo_2", "demo_10", "extra"]
    assert [hdf5_mapping.text_value(v) for v in (b"lift", np.array("stack"), "x", 3)] == ["lift", "stack", "x", None]
