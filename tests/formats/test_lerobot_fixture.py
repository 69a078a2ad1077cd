"""LeRobot datasets as LeRobot writes them: the fixture written by LeRobot's own writer (lerobot-dataset 0.4.4,
``scripts/lerobot/make_fixture.py``), LeRobot >= 0.6's depth maps (12-bit HEVC video, TIFF images), stats as
LeRobot computes them, the checker agreeing with the reader, and the cheap video check before statistics."""
import json
import shutil
import warnings
from fractions import Fraction

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sawam.data.stats import load_or_compute_stats, stats_path
from sawam.formats.lerobot import LeRobotDataset, LeRobotWriter, check_lerobot_v3
from sawam.formats.lerobot_frames import column_numpy

from . import lerobot_fixture as fx

LEROBOT_HIST_BINS = 5000  # LeRobot's quantiles come from a 5000-bin histogram per episode
AV1_MIN_PSNR_DB = 30.0  # the fixture's AV1 video (LeRobot's default libsvtav1, CRF 30) against its source frames


def psnr(a, b) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / mse))


def copy_fixture(tmp_path, name="ds"):
    root = tmp_path / name
    shutil.copytree(fx.FIXTURE, root)
    return root


def edit_info(root, fn):
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    fn(info)
    path.write_text(json.dumps(info))


def test_reads_the_dataset_lerobot_wrote():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no NumPy/pyarrow deprecation warnings on the nested-list path
        ds = LeRobotDataset(fx.FIXTURE)
        assert check_lerobot_v3(fx.FIXTURE) == []
        assert ds.cameras == fx.CAMERAS and ds.depth_cameras == fx.CAMERAS and ds.lengths() == list(fx.LENGTHS)
        assert ds.depth_spec("agentview").shape == (fx.H, fx.W, 1) and ds.depth_spec("wrist").shape == (fx.H, fx.W)
        assert ds.depth_spec("wrist").dtype == "uint16"
        for e, n in enumerate(fx.LENGTHS):
            ep = ds.episode(e)
            assert ep.instruction == fx.TASKS[e]
            for t in range(n):
                np.testing.assert_array_equal(ep.proprio[t], fx.state(e, t))
                np.testing.assert_array_equal(ep.actions[t], fx.action(e, t))
                np.testing.assert_array_equal(ep.depth["agentview"][t], fx.depth_m("agentview", e, t).astype(np.float32))
                mm = fx.stored_depth("wrist", e, t).astype(np.float32) / np.float32(1000)  # millimetres -> metres
                np.testing.assert_array_equal(ep.depth["wrist"][t], mm)
                np.testing.assert_array_equal(ep.rgb["wrist"][t], fx.rgb("wrist", e, t))  # PNG: exact
            assert (ep.depth["wrist"][:, fx.WRIST_HOLE[0], fx.WRIST_HOLE[1]] == 0).all()  # the hole stays a hole
            want = np.stack([fx.rgb("agentview", e, t) for t in range(n)])
            assert psnr(ep.rgb["agentview"], want) > AV1_MIN_PSNR_DB
            f = ds.frame(e, n - 1)
            np.testing.assert_array_equal(f.depth["wrist"], ep.depth["wrist"][n - 1])


def test_nested_list_depth_is_read_as_one_numeric_array():
    """The (H, W, 1) float32 column (HF datasets Array3D) flattens to float32 numbers, never Python objects."""
    table = pq.read_table(fx.FIXTURE / "data/chunk-000/file-000.parquet", columns=["observation.depth.agentview"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = column_numpy(table["observation.depth.agentview"], (fx.H, fx.W, 1), "x")
    assert d.dtype == np.float32 and d.shape == (sum(fx.LENGTHS), fx.H, fx.W, 1)
    with pytest.raises(ValueError, match=r"x: shape mismatch: 8448 values for 11 rows, expected shape \(11, 24, 31"):
        column_numpy(table["observation.depth.agentview"], (fx.H, fx.W - 1, 1), "x")


def test_sawam_writes_depth_and_stats_as_lerobot_does(tmp_path):
    src = LeRobotDataset(fx.FIXTURE)
    root = tmp_path / "out"
    with LeRobotWriter(root, fps=src.fps, rgb_storage="image") as w:
        for i in range(len(src)):
            w.add_episode(src.episode(i))
    info = json.loads((root / "meta/info.json").read_text())
    for cam in fx.CAMERAS:  # LeRobot's depth shape, whatever the source's
        ft = info["features"][f"observation.depth.{cam}"]
        assert ft["shape"] == [fx.H, fx.W, 1] and ft["names"] == ["height", "width", "channels"]
        assert ft["dtype"] == "float32" and ft["info"]["depth_unit"] == "m"
    assert check_lerobot_v3(root) == []
    ours = json.loads((root / "meta/stats.json").read_text())
    theirs = json.loads((fx.FIXTURE / "meta/stats.json").read_text())
    same = ["action", "observation.state", "observation.depth.agentview", "timestamp", "index", "frame_index",
            "episode_index", "task_index", "observation.images.wrist", "observation.images.agentview"]
    for key in same:
        assert set(ours[key]) == set(theirs[key]), key
        for stat, ref in theirs[key].items():
            got, ref = np.asarray(ours[key][stat]), np.asarray(ref)
            assert got.shape == ref.shape, (key, stat)
            span = np.asarray(theirs[key]["max"], np.float64) - np.asarray(theirs[key]["min"], np.float64)
            if key.startswith("observation.images.") and stat == "std":
                # lerobot-dataset 0.4.4 squares uint8 pixels without a cast (an overflow LeRobot 0.6 fixed, it
                # casts to float32 first): compare with numpy over the source frames instead
                frames = np.stack([fx.rgb(key.rsplit(".", 1)[1], e, t) for e, n in enumerate(fx.LENGTHS)
                                   for t in range(n)]) / 255.0
                np.testing.assert_allclose(got.ravel(), frames.std((0, 1, 2)), atol=0.03 if "agent" in key else 1e-6)
            elif key == "observation.images.agentview":  # sawam sees the decoded AV1 frames, LeRobot the source
                np.testing.assert_allclose(got, ref, atol=0.03, err_msg=f"{key} {stat}")
            elif stat.startswith("q"):  # histogram quantiles: within two bins of the exact ones
                tol = 2 * span / LEROBOT_HIST_BINS + 1e-7
                assert np.all(np.abs(got - ref) <= tol), (key, stat, got, ref)
            else:
                np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-7, err_msg=f"{key} {stat}")
    for key in ("index", "frame_index", "episode_index", "task_index"):  # integer index stats as int64
        assert all(isinstance(v, int) for v in ours[key]["min"] + ours[key]["max"]), key
    row = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet", columns=["stats/index/min"])
    assert row.schema.field("stats/index/min").type == pa.list_(pa.int64())


# ------------------------------------------------------------------------------- LeRobot >= 0.6 depth maps
def lerobot_codes(d: np.ndarray, dmin=0.01, dmax=10.0, shift=3.5) -> np.ndarray:
    """LeRobot's depth_utils.quantize_depth (log mode), restated: metres -> 12-bit codes."""
    lo, hi = np.log(dmin + shift), np.log(dmax + shift)
    return np.clip(np.rint((np.log(d + shift) - lo) / (hi - lo) * 4095), 0, 4095).astype(np.uint16)


def write_depth_video(path, codes: np.ndarray, fps: int) -> None:
    """12-bit gray HEVC, lossless (LeRobot's DepthEncoderConfig defaults), frame k at k / fps."""
    with av.open(str(path), "w", format="mp4") as out:
        s = out.add_stream("libx265", rate=fps, options={"x265-params": "lossless=1:log-level=error", "g": "2"})
        s.width, s.height, s.pix_fmt = codes.shape[2], codes.shape[1], "gray12le"
        s.codec_context.time_base = Fraction(1, fps)
        for k, c in enumerate(codes):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(c), format="gray12le")
            frame.pts = k
            out.mux(s.encode(frame))
        out.mux(s.encode())


def tiff(depth_mm: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(depth_mm).save(buf, format="TIFF", compression="raw")
    return buf.getvalue()


def to_lerobot06(tmp_path):
    """The fixture with LeRobot >= 0.6's depth: agentview as a depth-map video, wrist as TIFF images."""
    root = copy_fixture(tmp_path, "v06")
    key_v, key_i = "observation.images.agentview_depth", "observation.images.wrist_depth"
    data_path = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(data_path)
    rows = [(e, k) for e, n in enumerate(fx.LENGTHS) for k in range(n)]
    codes = np.stack([lerobot_codes(fx.depth_m("agentview", e, k)) for e, k in rows])
    vpath = root / f"videos/{key_v}/chunk-000/file-000.mp4"
    vpath.parent.mkdir(parents=True)
    write_depth_video(vpath, codes, fx.FPS)
    images = pa.StructArray.from_arrays([pa.array([tiff(fx.stored_depth("wrist", e, k)) for e, k in rows]),
                                         pa.array([f"frame-{i:06d}.tiff" for i in range(len(rows))])],
                                        names=["bytes", "path"])
    t = t.drop_columns(["observation.depth.agentview", "observation.depth.wrist"]).append_column(key_i, images)
    pq.write_table(t, data_path)
    ep_path = root / "meta/episodes/chunk-000/file-000.parquet"
    ep = pq.read_table(ep_path)
    starts = np.concatenate([[0], np.cumsum(fx.LENGTHS)[:-1]]) / fx.FPS
    for col, vals in (("chunk_index", [0, 0]), ("file_index", [0, 0]), ("from_timestamp", starts.tolist()),
                      ("to_timestamp", (starts + np.array(fx.LENGTHS) / fx.FPS).tolist())):
        ep = ep.append_column(f"videos/{key_v}/{col}", pa.array(vals))
    ep = ep.drop_columns([c for c in ep.column_names if c.startswith("stats/observation.depth.")])
    pq.write_table(ep, ep_path)

    def edit(info):
        f = info["features"]
        del f["observation.depth.agentview"], f["observation.depth.wrist"]
        shape = {"shape": [fx.H, fx.W, 1], "names": ["height", "width", "channels"]}
        f[key_v] = {"dtype": "video", **shape, "info": {
            "video.height": fx.H, "video.width": fx.W, "video.codec": "hevc", "video.pix_fmt": "gray12le",
            "video.fps": fx.FPS, "video.channels": 1, "is_depth_map": True, "depth_unit": "m",
            "video.depth_min": 0.01, "video.depth_max": 10.0, "video.shift": 3.5, "video.use_log": True}}
        f[key_i] = {"dtype": "image", **shape, "info": {"is_depth_map": True, "depth_unit": "mm"}}

    edit_info(root, edit)
    stats = json.loads((root / "meta/stats.json").read_text())
    for k in ("observation.depth.agentview", "observation.depth.wrist"):
        del stats[k]
    (root / "meta/stats.json").write_text(json.dumps(stats))
    return root


def test_reads_lerobot_06_depth_maps(tmp_path):
    root = to_lerobot06(tmp_path)
    assert check_lerobot_v3(root) == []
    ds = LeRobotDataset(root)
    assert ds.cameras == fx.CAMERAS and ds.depth_cameras == fx.CAMERAS  # the depth maps are not RGB cameras
    assert ds.depth_spec("agentview").storage == "video" and ds.depth_spec("wrist").storage == "image"
    ds.verify_files()
    step = (np.log(10.0 + 3.5) - np.log(0.01 + 3.5)) / 4095  # one code, in log(d + shift)
    for e, n in enumerate(fx.LENGTHS):
        ep = ds.episode(e, rgb=False)
        for k in range(n):
            d = fx.depth_m("agentview", e, k)
            tol = 0.5 * step * (d + 3.5) * 1.001  # half a quantum: lossless HEVC, only the 12-bit rounding
            assert np.all(np.abs(ep.depth["agentview"][k] - d) <= tol)
            np.testing.assert_array_equal(ep.depth["wrist"][k], fx.stored_depth("wrist", e, k) / np.float32(1000))
        f = ds.frame(e, n - 1)
        np.testing.assert_array_equal(f.depth["agentview"], ep.depth["agentview"][n - 1])
    holes = to_lerobot06(tmp_path / "holes")  # code 0 (a sensor's 0, at or below depth_min) is a hole
    vpath = holes / "videos/observation.images.agentview_depth/chunk-000/file-000.mp4"
    codes = np.stack([lerobot_codes(fx.depth_m("agentview", e, k)) for e, n in enumerate(fx.LENGTHS)
                      for k in range(n)])
    codes[:, 0, 0] = 0
    write_depth_video(vpath, codes, fx.FPS)
    d = LeRobotDataset(holes).episode(1, rgb=False).depth["agentview"]
    assert (d[:, 0, 0] == 0).all() and (d[:, 1:, 1:] > 0.5).all()


# ------------------------------------------------------------------------------- the checker and the reader agree
def _set(key, field, value):
    def fn(info):
        info["features"][key][field] = value
    return fn


def _set_info(key, field, value):
    def fn(info):
        info["features"][key].setdefault("info", {})[field] = value
    return fn


BAD_INFO = [
    (_set("observation.depth.agentview", "shape", [24, 32, 2]),
     r"observation.depth.agentview: expected shape \[H, W\], \[H, W, 1\] or \[1, H, W\], got \[24, 32, 2\]"),
    (_set("observation.depth.wrist", "shape", [24, 30]),
     r"observation.depth.wrist: depth is 24x30 \(shape \[24, 30\]\), expected the size of "
     r"observation.images.wrist, 24x32"),
    (_set("observation.depth.wrist", "dtype", "string"),
     r"observation.depth.wrist: depth dtype must be one of .*got 'string'"),
    (_set_info("observation.depth.wrist", "depth_unit", "cm"),
     r"observation.depth.wrist: info depth_unit must be one of \('m', 'mm'\), got 'cm'"),
    (_set("observation.images.wrist", "shape", [24, 32, 4]),
     r"observation.images.wrist: RGB feature shape must be \[H, W, 3\], got \[24, 32, 4\]"),
]


@pytest.mark.parametrize("edit,message", BAD_INFO)
def test_checker_and_reader_agree_on_bad_features(tmp_path, edit, message):
    root = copy_fixture(tmp_path)
    edit_info(root, edit)
    problems = "\n".join(check_lerobot_v3(root))
    assert problems and __import__("re").search(message, problems), problems
    with pytest.raises(ValueError, match=message) as err:
        LeRobotDataset(root)
    assert "meta/info.json" in str(err.value)
    if "RGB feature" in message:
        assert "depth" not in str(err.value)  # an RGB shape error names the RGB feature


def test_fps_that_is_not_a_number_names_file_and_field(tmp_path):
    root = copy_fixture(tmp_path)
    edit_info(root, lambda info: info.update(fps="twenty"))
    with pytest.raises(ValueError, match=r"meta/info.json: field 'fps' must be a positive integer .*'twenty'"):
        LeRobotDataset(root)
    assert any("field 'fps'" in p and "'twenty'" in p for p in check_lerobot_v3(root))


def test_unit_from_info_overrides_the_dtype(tmp_path):
    root = copy_fixture(tmp_path)
    edit_info(root, _set_info("observation.depth.agentview", "depth_unit", "mm"))  # float32 values, in mm
    d = LeRobotDataset(root).episode(0, rgb=False).depth["agentview"]
    np.testing.assert_allclose(d[0], fx.depth_m("agentview", 0, 0) / 1000, rtol=1e-6)
    edit_info(root, _set_info("observation.depth.wrist", "depth_unit", "m"))  # uint16 millimetres called metres
    with pytest.raises(ValueError, match=r"episode 0: observation.depth.wrist: depth P98 = .* not plausible metres"
                                         r".*read as uint16 with unit 'm'; set the feature's info.depth_unit"):
        LeRobotDataset(root).episode(0, rgb=False)


# ------------------------------------------------------------------------------- videos checked before statistics
def test_stats_refuse_missing_or_short_videos_before_writing(tmp_path):
    from sawam.formats.lerobot_video import encode_video

    video = "videos/observation.images.agentview/chunk-000/file-000.mp4"
    root = copy_fixture(tmp_path, "missing")
    (root / video).unlink()
    with pytest.raises(ValueError, match=r"file-000.mp4: video referenced by meta/episodes is missing"):
        load_or_compute_stats(LeRobotDataset(root))
    assert not stats_path(root).exists()
    root = copy_fixture(tmp_path, "short")
    encode_video(root / video, np.stack([fx.rgb("agentview", 0, t) for t in range(8)]), fx.FPS)  # 8 of 11 frames
    with pytest.raises(ValueError, match=r"file-000.mp4: episode 1: 2 frames in \[0.6000, 1.1000\) s, expected "
                                         r"length 5"):
        load_or_compute_stats(LeRobotDataset(root))
    assert not stats_path(root).exists()
    root = copy_fixture(tmp_path, "truncated")
    data = (root / video).read_bytes()
    (root / video).write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match=r"file-000.mp4"):
        load_or_compute_stats(LeRobotDataset(root))
    assert not stats_path(root).exists()
    good = copy_fixture(tmp_path, "good")
    st = load_or_compute_stats(LeRobotDataset(good))
    assert stats_path(good).is_file() and set(st.depth) == set(fx.CAMERAS)


def test_bad_depth_maps_name_file_episode_and_feature(tmp_path):
    from sawam.formats.lerobot_video import encode_video

    key_v, key_i = "observation.images.agentview_depth", "observation.images.wrist_depth"
    root = to_lerobot06(tmp_path)
    data_path = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(data_path)
    col = t[key_i].combine_chunks()
    data = col.field("bytes").to_pylist()
    data[2] = b"not a tiff"
    t = t.set_column(t.column_names.index(key_i), key_i,
                     pa.StructArray.from_arrays([pa.array(data), col.field("path")], names=["bytes", "path"]))
    pq.write_table(t, data_path)
    with pytest.raises(ValueError, match=rf"episode 0: {key_i}: frame 2: depth image bytes are not a readable image"):
        LeRobotDataset(root).episode(0, rgb=False)
    video = root / f"videos/{key_v}/chunk-000/file-000.mp4"
    encode_video(video, np.zeros((sum(fx.LENGTHS), fx.H, fx.W, 3), np.uint8), fx.FPS)  # 8-bit RGB, not 12-bit codes
    with pytest.raises(ValueError, match=rf"file-000.mp4: depth map {key_v} has pixel format yuv420p, expected "
                                         r"12-bit codes \(gray12le\)"):
        LeRobotDataset(root).verify_files()
    assert any("pixel format yuv420p" in p for p in check_lerobot_v3(root))
    video.unlink()
    with pytest.raises(FileNotFoundError, match=rf"episode 1: {key_v}: video file .*file-000.mp4 is missing"):
        LeRobotDataset(root).frame(1, 0)
    edit_info(root, _set_info(key_v, "video.depth_max", "far"))
    with pytest.raises(ValueError, match=rf"meta/info.json: {key_v}: info 'video.depth_max' must be a number "
                                         r"\(metres\), got 'far'"):
        LeRobotDataset(root)
