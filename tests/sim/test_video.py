"""sawam.sim.video: colour-mapped depth (fixed per-camera bounds, holes black) and the rollout mp4 layout, decoded
back with PyAV (no simulator needed)."""
import av
import numpy as np
import pytest
from matplotlib import colormaps

from sawam.sim.video import RolloutVideo, colorize_depth, depth_bounds


def _depth(h=8, w=10, seed=0):
    d = np.random.default_rng(seed).uniform(0.3, 1.5, (h, w)).astype(np.float32)
    d[0, :3] = 0.0
    d[1, 0] = np.nan
    d[2, 0] = np.inf
    return d


def test_depth_bounds_are_robust_percentiles_of_the_valid_pixels():
    d = _depth()
    ok = d[np.isfinite(d) & (d > 0)]
    assert depth_bounds(d) == pytest.approx(tuple(np.percentile(ok, [2, 98])))
    assert depth_bounds(np.zeros((4, 4))) == (0.1, 2.0)  # nothing valid: a default range
    lo, hi = depth_bounds(np.full((4, 4), 0.8))
    assert lo == pytest.approx(0.8) and hi == pytest.approx(0.801)  # constant depth: a 1 mm range


def test_colorize_maps_near_to_the_first_turbo_colour_and_holes_to_black():
    turbo = (colormaps["turbo"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)
    d = np.array([[0.5, 1.0, 2.0, 0.0, np.nan, 5.0]])
    img = colorize_depth(d, (0.5, 2.0))
    assert img.shape == (1, 6, 3) and img.dtype == np.uint8
    assert img[0, 0].tolist() == turbo[0].tolist() and img[0, 2].tolist() == turbo[255].tolist()
    assert img[0, 1].tolist() == turbo[int(0.5 / 1.5 * 255)].tolist()
    assert img[0, 3].tolist() == img[0, 4].tolist() == [0, 0, 0]
    assert img[0, 5].tolist() == turbo[255].tolist()  # beyond the far bound: clipped


def test_a_video_has_one_row_per_camera_and_the_prediction_beside_the_real_frame(tmp_path):
    h, w = 8, 10
    rgb = {"wrist": np.full((h, w, 3), 200, np.uint8), "agentview": np.full((h, w, 3), 50, np.uint8)}
    depth = {c: _depth(h, w, i) for i, c in enumerate(rgb)}
    video = RolloutVideo(tmp_path / "v" / "ep.mp4", fps=10, with_future=True)
    video.add(rgb, depth)  # no prediction due yet: black panels
    video.add(rgb, depth, future_rgb={"wrist": np.full((4, 5, 3), 255, np.uint8)},
              future_depth={"wrist": depth["wrist"][::2, ::2]})
    first, second = video.frames
    assert first.shape == (2 * h, 4 * w, 3)
    assert (first[:, 2 * w:] == 0).all()  # predicted RGB and depth: black until due
    assert (second[:h, 2 * w:3 * w] == 255).all()  # the predicted RGB, resized to the real frame's size
    assert (second[h:, 2 * w:] == 0).all()  # no prediction for agentview
    assert (first[:h, :w] == 200).all() and (first[h:, :w] == 50).all()
    assert video.bounds["wrist"] == depth_bounds(depth["wrist"])  # fixed by the first frame
    path = video.write()
    assert path == tmp_path / "v" / "ep.mp4" and not list(path.parent.glob(".*tmp*"))
    with av.open(str(path)) as f:
        frames = [fr.to_ndarray(format="rgb24") for fr in f.decode(video=0)]
    assert len(frames) == 2 and frames[0].shape == (2 * h, 4 * w, 3)  # even sizes: no padding needed
    assert abs(float(frames[1][:h, 2 * w:3 * w].mean()) - 255.0) < 12.0  # lossy, but the panel is there


def test_odd_sizes_are_padded_and_an_empty_video_writes_nothing(tmp_path):
    assert RolloutVideo(tmp_path / "none.mp4").write() is None and not (tmp_path / "none.mp4").exists()
    video = RolloutVideo(tmp_path / "odd.mp4")
    video.add({"wrist": np.zeros((7, 9, 3), np.uint8)}, {"wrist": _depth(7, 9)})
    with av.open(str(video.write())) as f:
        frame = next(f.decode(video=0))
    assert (frame.height, frame.width) == (8, 18)
