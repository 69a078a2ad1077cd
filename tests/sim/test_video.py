"""sawam.sim.video: colour-mapped depth on a fixed metric scale (holes black), the labelled, upscaled rollout layout
and its header, decoded back with PyAV (no simulator needed)."""
import av
import numpy as np
import pytest
from matplotlib import colormaps

from sawam.sim.bitmap_font import draw_text, text_width
from sawam.sim.video import (
    BAR_H,
    DEFAULT_DEPTH_RANGE_M,
    HEADER_H,
    LABEL_H,
    MIN_TILE,
    RolloutVideo,
    colorize_depth,
    outcome_text,
)

TURBO = (colormaps["turbo"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)


def _depth(h=8, w=10, seed=0, lo=0.3, hi=1.5):
    d = np.random.default_rng(seed).uniform(lo, hi, (h, w)).astype(np.float32)
    d[0, :3] = 0.0
    d[1, 0] = np.nan
    d[2, 0] = np.inf
    return d


def _decode(path):
    with av.open(str(path)) as f:
        return [fr.to_ndarray(format="rgb24") for fr in f.decode(video=0)]


def _crop(img, box):
    y, x, h, w = box
    return img[y:y + h, x:x + w]


def test_colorize_maps_near_to_the_first_turbo_colour_and_holes_to_black():
    d = np.array([[0.5, 1.0, 2.0, 0.0, np.nan, 5.0]])
    img = colorize_depth(d, (0.5, 2.0))
    assert img.shape == (1, 6, 3) and img.dtype == np.uint8
    assert img[0, 0].tolist() == TURBO[0].tolist() and img[0, 2].tolist() == TURBO[255].tolist()
    assert img[0, 1].tolist() == TURBO[int(0.5 / 1.5 * 255)].tolist()
    assert img[0, 3].tolist() == img[0, 4].tolist() == [0, 0, 0]
    assert img[0, 5].tolist() == TURBO[255].tolist()  # beyond the far bound: clipped


def test_the_font_stamps_distinct_glyphs_and_clips_at_the_border():
    img = np.zeros((20, 40, 3), np.uint8)
    draw_text(img, "AB", 2, 3, scale=2, color=(255, 0, 0))
    a, b = img[2:16, 3:13, 0] > 0, img[2:16, 15:25, 0] > 0
    assert a.any() and b.any() and (a != b).any() and not img[..., 1:].any()
    assert text_width("AB", 2) == 22 and text_width("", 2) == 0
    draw_text(img, "WWWWWWWWWW", 15, 30, scale=2)  # runs off the right and bottom edges: clipped, no error
    assert img[15:, 30:].any()
    lower, upper = np.zeros((7, 5, 3), np.uint8), np.zeros((7, 5, 3), np.uint8)
    draw_text(lower, "x", 0, 0)
    draw_text(upper, "X", 0, 0)
    assert (lower == upper).all() and lower.any()  # letters are drawn upper case


def _two_camera_video(path, with_future=True, ranges=None, steps=3, depth=None):
    h, w = 16, 20
    rgb = {"wrist": np.full((h, w, 3), 200, np.uint8), "agentview": np.full((h, w, 3), 50, np.uint8)}
    depth = depth or {c: _depth(h, w, i) for i, c in enumerate(rgb)}
    video = RolloutVideo(path, fps=10, with_future=with_future, task="Lift", seed=3, episode=1, depth_ranges=ranges)
    for t in range(steps):
        fut = ({"wrist": np.full((8, 10, 3), 255, np.uint8)}, {"wrist": depth["wrist"][::2, ::2]}) if t else ({}, {})
        video.add(rgb, depth, *fut, step=t)
    return video, rgb, depth


def test_tiles_are_upscaled_by_nearest_neighbour_to_at_least_256_pixels_and_decode_at_that_size(tmp_path):
    video, rgb, depth = _two_camera_video(tmp_path / "v" / "ep.mp4")
    lay = video.layout()
    k = -(-MIN_TILE // 16)  # 16 x 20 frames: the shorter side reaches 256
    for _, _, th, tw in lay.tiles.values():
        assert (th, tw) == (16 * k, 20 * k) and min(th, tw) >= MIN_TILE
    first, second, _ = video.frames(True, 3)
    assert first.shape == (*lay.size, 3) and lay.size[0] % 2 == 0 == lay.size[1] % 2
    assert (_crop(first, lay.tiles[("wrist", 0)]) == 200).all() and (_crop(first, lay.tiles[("agentview", 0)]) == 50).all()
    want = np.repeat(np.repeat(colorize_depth(depth["wrist"], video.depth_range("wrist")), k, 0), k, 1)
    assert (_crop(first, lay.tiles[("wrist", 1)]) == want).all()  # nearest neighbour: every pixel a k x k block
    assert (_crop(second, lay.tiles[("wrist", 2)]) == 255).all()  # the smaller prediction, fitted to the tile
    pending = _crop(first, lay.tiles[("wrist", 2)])
    assert pending.max() < 200 and pending.any()  # before the first prediction: black, "NOT YET DUE" in grey
    assert (_crop(second, lay.tiles[("agentview", 2)]) == _crop(first, lay.tiles[("agentview", 2)])).all()
    path = video.write(True, 3)
    assert path == tmp_path / "v" / "ep.mp4" and not [p for p in path.parent.iterdir() if p.name != "ep.mp4"]
    frames = _decode(path)
    assert len(frames) == 3 and frames[0].shape == (*lay.size, 3)
    assert abs(float(_crop(frames[1], lay.tiles[("wrist", 2)]).mean()) - 255.0) < 12.0  # lossy, but the tile is there


def test_each_tile_is_labelled_with_camera_and_kind(tmp_path):
    video, _, _ = _two_camera_video(tmp_path / "ep.mp4")
    lay, frame = video.layout(), next(video.frames())
    bands = {key: _crop(frame, box) for key, box in lay.labels.items()}
    for band in bands.values():
        assert band.shape[0] == LABEL_H and (band == 255).all(axis=-1).sum() > 50  # white text on the band
    assert (bands[("wrist", 0)] != bands[("agentview", 0)]).any()  # the camera names differ
    assert (bands[("wrist", 0)] != bands[("wrist", 1)]).any()  # RGB / depth
    assert (bands[("wrist", 1)] != bands[("wrist", 3)]).any()  # real / predicted
    assert set(lay.bars) == {(c, col) for c in ("wrist", "agentview") for col in (1, 3)}  # a bar under depth only
    no_future, _, _ = _two_camera_video(tmp_path / "b.mp4", with_future=False)
    assert {col for _, col in no_future.layout().tiles} == {0, 1}


def test_depth_colours_are_fixed_in_metres_whatever_the_scene_range(tmp_path):
    """The same metric depth is the same colour in two videos whose scenes span different depths, and in every
    frame of one video; the colour bar under the tile shows the range's colours end to end."""
    ranges = {"wrist": (0.2, 2.0), "agentview": (0.2, 2.0)}
    near = {c: _depth(16, 20, i, 0.3, 0.6) for i, c in enumerate(("wrist", "agentview"))}
    far = {c: _depth(16, 20, i + 5, 0.3, 1.9) for i, c in enumerate(("wrist", "agentview"))}
    for d in (near, far):
        d["wrist"][5, 5] = 0.5
    a, _, _ = _two_camera_video(tmp_path / "a.mp4", ranges=ranges, depth=near)
    b, _, _ = _two_camera_video(tmp_path / "b.mp4", ranges=ranges, depth=far)
    lay = a.layout()
    assert lay == b.layout()
    y, x, th, tw = lay.tiles[("wrist", 1)]
    k = th // 16
    colours = [f[y + 5 * k, x + 5 * k].tolist() for v in (a, b) for f in v.frames()]
    assert colours == [TURBO[int((0.5 - 0.2) / 1.8 * 255)].tolist()] * 6
    by, bx, bh, bw = lay.bars[("wrist", 1)]
    bar = next(a.frames())[by + 6, bx:bx + bw]  # a row through the colour bar
    assert bar[0].tolist() == TURBO[0].tolist() and bar[-1].tolist() == TURBO[255].tolist()
    assert bh == BAR_H
    default = RolloutVideo(tmp_path / "c.mp4")
    assert default.depth_range("wrist") == DEFAULT_DEPTH_RANGE_M  # a policy without codec bounds
    with pytest.raises(ValueError, match="camera 'wrist'.*0 <= lo < hi"):
        RolloutVideo(tmp_path / "d.mp4", depth_ranges={"wrist": (1.0, 0.5)})


def test_the_header_shows_the_step_and_the_outcome_on_every_frame(tmp_path):
    video, _, _ = _two_camera_video(tmp_path / "ep.mp4", steps=3)
    f0, f1, f2 = (f[:HEADER_H] for f in video.frames(True, 3))
    assert (f0 != f1).any() and (f1 != f2).any()  # STEP 0, 1, 2
    half = HEADER_H // 2  # line 1: task, seed, episode (static); line 2: step and outcome
    assert (f0[:half] == f1[:half]).all()
    won, lost = next(video.frames(True, 3))[:HEADER_H], next(video.frames(False, 3))[:HEADER_H]
    assert (won != lost).any()
    green = (won[..., 1] > 200) & (won[..., 0] < 120)
    red = (lost[..., 0] > 200) & (lost[..., 1] < 120)
    assert green.sum() > 50 and red.sum() > 50 and not green[:half].any()
    other = RolloutVideo(tmp_path / "o.mp4", with_future=True, task="Stack", seed=3, episode=1)
    other.add(*_two_camera_video(tmp_path / "x.mp4", steps=1)[1:], step=0)
    assert (next(other.frames(True, 3))[:half] != won[:half]).any()  # another task in line 1
    assert outcome_text(True, 87)[0] == "SUCCESS: YES (STEP 87)" and outcome_text(False, 120)[0] == "SUCCESS: NO (120 STEPS)"
    assert outcome_text(None, None)[0] == "SUCCESS: ?"


def test_odd_sizes_are_padded_and_an_empty_video_writes_nothing(tmp_path):
    assert RolloutVideo(tmp_path / "none.mp4").write() is None and not (tmp_path / "none.mp4").exists()
    video = RolloutVideo(tmp_path / "odd.mp4")
    video.add({"wrist": np.zeros((7, 9, 3), np.uint8)}, {"wrist": _depth(7, 9)})
    k = -(-MIN_TILE // 7)
    h, w = video.layout().size
    assert h % 2 == 0 == w % 2 and h >= 7 * k and w >= 2 * 9 * k
    with av.open(str(video.write())) as f:
        frame = next(f.decode(video=0))
    assert (frame.height, frame.width) == (h, w)
    with pytest.raises(ValueError, match="cameras \\['side'\\] differ"):
        video.add({"side": np.zeros((7, 9, 3), np.uint8)}, {"side": _depth(7, 9)})
    with pytest.raises(ValueError, match="no depth for cameras \\['wrist'\\]"):
        RolloutVideo(tmp_path / "x.mp4").add({"wrist": np.zeros((7, 9, 3), np.uint8)}, {})
