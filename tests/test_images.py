"""sawam.images: uint8 RGB <-> the tokenizer's [-1, 1] floats, depth resizing that never blends holes, and the
crop warp (centre crop, rotation) of RGB and depth."""
import numpy as np
import pytest
import torch

from sawam.images import (
    Warp,
    apply_depth,
    apply_rgb,
    as_tensor,
    center_crop,
    model_to_rgb,
    resize_depth,
    rgb_channels_first,
    rgb_to_model,
    warp_grid,
)


def _rgb(b=2, h=8, w=6, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).integers(0, 256, (b, 3, h, w), dtype=np.uint8))


def test_as_tensor_takes_numpy_and_torch_and_names_anything_else():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    t = as_tensor(a, "depth")
    assert t.dtype == torch.float32 and t.tolist() == a.tolist()
    assert as_tensor(a.T, "depth").is_contiguous() and as_tensor(a.T, "depth").tolist() == a.T.tolist()
    x = torch.ones(2)
    assert as_tensor(x, "proprio") is x
    with pytest.raises(TypeError, match="rgb wrist: expected a numpy array or torch tensor, got list"):
        as_tensor([[1, 2]], "rgb wrist")


def test_channels_last_is_transposed_and_bad_images_are_named():
    rgb = _rgb()
    assert torch.equal(rgb_channels_first(rgb.permute(0, 2, 3, 1), "rgb wrist"), rgb)
    assert rgb_channels_first(rgb, "rgb wrist") is rgb
    with pytest.raises(ValueError, match=r"rgb wrist: expected B,3,H,W uint8, got shape \(3, 8, 6\)"):
        rgb_channels_first(rgb[0], "rgb wrist")
    with pytest.raises(ValueError, match=r"rgb side: expected 3 colour channels \(B,3,H,W\), got shape \(2, 4, 8, 6\)"):
        rgb_channels_first(torch.zeros(2, 4, 8, 6, dtype=torch.uint8), "rgb side")
    with pytest.raises(TypeError, match="rgb wrist: expected uint8 pixels in \\[0,255\\], got torch.float32"):
        rgb_channels_first(rgb.float(), "rgb wrist")


def test_uint8_to_model_range_and_back_is_exact():
    rgb = _rgb()
    x = rgb_to_model(rgb, (8, 6))
    assert x.dtype == torch.float32 and float(x.min()) >= -1.0 and float(x.max()) <= 1.0
    assert torch.equal(model_to_rgb(x), rgb)  # every uint8 value survives the round trip
    ends = rgb_to_model(torch.tensor([0, 255], dtype=torch.uint8).view(1, 1, 1, 2).expand(1, 3, 1, 2), (1, 2))
    assert ends[0, :, 0, 0].tolist() == [-1.0] * 3 and ends[0, :, 0, 1].tolist() == [1.0] * 3
    assert model_to_rgb(torch.tensor([-3.0, 0.0, 2.0])).tolist() == [0, 128, 255]  # clamped, rounded (127.5 -> 128)


def test_resizing_rgb_keeps_a_flat_image_flat_and_stays_in_range():
    flat = torch.full((1, 3, 16, 12), 200, dtype=torch.uint8)
    small = rgb_to_model(flat, (8, 6))
    assert small.shape == (1, 3, 8, 6) and torch.allclose(small, torch.full_like(small, 200 / 127.5 - 1), atol=1e-6)
    noisy = rgb_to_model(_rgb(1, 32, 32), (8, 8))
    assert float(noisy.min()) >= -1.0 and float(noisy.max()) <= 1.0


def test_depth_is_resized_by_nearest_neighbour_so_holes_never_blend():
    d = torch.full((1, 8, 8), 2.0)
    d[:, :4] = 0.5
    d[:, 0, 0] = 0.0  # a hole
    out = resize_depth(d, (4, 4))
    assert out.shape == (1, 4, 4)
    assert set(out.unique().tolist()) <= {0.0, 0.5, 2.0}  # only input values: no mixed depths
    assert out[0, 0, 0] == 0.0 and out[0, 0, 1] == 0.5 and out[0, 3, 3] == 2.0
    assert resize_depth(d, (8, 8)) is d


# ---------------------------------------------------------------------------------------------- crop warp
def _depth(n=2, h=10, w=10, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).uniform(0.2, 2.0, (n, h, w)).astype(np.float32))


def test_center_crop_of_a_whole_pixel_crop_is_those_pixels():
    """area 0.64 of a 10x10 image is its central 8x8 (side 0.8): resized to 8x8 every output pixel centre lands on
    an input pixel centre, so RGB (bilinear) and depth (nearest) are exactly ``x[..., 1:9, 1:9]``."""
    rgb, depth = _rgb(2, 10, 10), _depth()
    assert torch.equal(center_crop(rgb, (8, 8), area=0.64), rgb[..., 1:9, 1:9])
    assert torch.equal(center_crop(depth, (8, 8), area=0.64), depth[..., 1:9, 1:9])
    assert torch.equal(center_crop(depth[0], (8, 8), area=0.64), depth[0, 1:9, 1:9])  # unbatched H,W
    assert center_crop(rgb).shape == rgb.shape and center_crop(rgb, (4, 6)).shape == (2, 3, 4, 6)
    assert center_crop(depth, (5, 7)).dtype == torch.float32 and center_crop(depth.double()).dtype == torch.float64


def test_center_crop_drops_the_border_and_area_one_is_the_identity():
    img = torch.full((1, 3, 40, 40), 255, dtype=torch.uint8)
    img[:, :, 1:-1, 1:-1] = 0  # a one-pixel white border, outside the central 90% (37.9 px)
    assert center_crop(img).max() < 30
    assert torch.equal(center_crop(img, area=1.0), img)
    d = _depth(2, 24, 24)
    assert torch.equal(center_crop(d, area=1.0), d)


def test_a_quarter_turn_is_rot90_and_out_of_image_pixels_are_black_or_holes():
    rgb, depth = _rgb(2, 12, 12), _depth(2, 12, 12)
    quarter = Warp(scale=1.0, angle=90.0)
    assert torch.equal(apply_depth(depth, quarter, (12, 12)), torch.rot90(depth, 1, dims=(-2, -1)))
    assert torch.equal(apply_rgb(rgb, quarter, (12, 12)), torch.rot90(rgb, 1, dims=(-2, -1)))
    tilted = Warp(scale=1.0, angle=45.0)  # the corners of the output come from outside the image
    d, r = apply_depth(depth, tilted, (12, 12)), apply_rgb(torch.full_like(rgb, 200), tilted, (12, 12))
    assert (d[:, 0, 0] == 0).all() and (d[:, 6, 6] > 0).all()
    assert (r[:, :, 0, 0] == 0).all() and (r[:, :, 6, 6] == 200).all()


def test_warped_depth_is_nearest_so_holes_never_blend():
    g = torch.Generator().manual_seed(0)
    levels = torch.tensor([0.5, 1.0, 1.5, 2.0])
    depth = levels[torch.randint(4, (2, 30, 30), generator=g)]
    depth[torch.rand(depth.shape, generator=g) < 0.1] = 0.0
    depth[0, 15, 15] = float("nan")
    for warp in (Warp(), Warp(offset_y=0.1, offset_x=0.9, angle=-4.0), Warp(scale=0.7, angle=3.0)):
        out = apply_depth(depth, warp, (17, 23))
        assert out.shape == (2, 17, 23)
        assert torch.isin(out[~torch.isnan(out)], torch.cat([levels, torch.zeros(1)])).all()  # only input values
    assert torch.isnan(apply_depth(depth, Warp(), (30, 30))[0]).sum() == 1  # the NaN hole stays one NaN pixel


def test_the_crop_position_moves_with_the_offsets():
    """offset 0 / 1 put the crop at the top-left / bottom-right corner of the image."""
    depth = torch.arange(100, dtype=torch.float32).view(1, 10, 10)
    assert torch.equal(apply_depth(depth, Warp(scale=0.8, offset_y=0.0, offset_x=0.0), (8, 8)), depth[:, :8, :8])
    assert torch.equal(apply_depth(depth, Warp(scale=0.8, offset_y=1.0, offset_x=1.0), (8, 8)), depth[:, 2:, 2:])
    grid = warp_grid(Warp(scale=0.8, offset_y=0.0, offset_x=1.0), (10, 10), (8, 8))
    assert grid.shape == (1, 8, 8, 2) and grid.dtype == torch.float64
    assert grid[0, 0, -1].tolist() == pytest.approx([0.9, -0.9])  # (x, y) of the top-right output pixel's centre


def test_one_warp_for_a_batch_is_the_warp_of_each_image_and_colour_runs_before_rounding():
    rgb = _rgb(3, 20, 24)
    warp = Warp(offset_y=0.3, offset_x=0.8, angle=2.5)
    together = apply_rgb(rgb, warp, (16, 16))
    assert together.shape == (3, 3, 16, 16) and together.dtype == torch.uint8
    assert all(torch.equal(together[i], apply_rgb(rgb[i], warp, (16, 16))) for i in range(3))

    class Inverted(Warp):
        def colour(self, x: torch.Tensor) -> torch.Tensor:
            return 1.0 - x

    inverted = apply_rgb(rgb, Inverted(offset_y=0.3, offset_x=0.8, angle=2.5), (16, 16))
    assert (inverted.int() + together.int() - 255).abs().max() <= 1  # 1 - x, then rounded


def test_warp_inputs_are_checked():
    with pytest.raises(TypeError, match=r"rgb: expected N,3,H,W uint8, got \(2, 3, 8, 6\) torch.float32"):
        apply_rgb(_rgb().float(), Warp(), (4, 4))
    with pytest.raises(ValueError, match=r"rgb: expected 4-D \(or 3-D\) input, got shape \(8, 6\)"):
        apply_rgb(_rgb()[0, 0], Warp(), (4, 4))
    with pytest.raises(TypeError, match="depth: expected float metres, got torch.int64"):
        apply_depth(torch.zeros(2, 8, 8, dtype=torch.int64), Warp(), (4, 4))


def test_the_crop_warp_makes_its_grid_masks_and_indices_on_the_inputs_device():
    """On meta (which, as CUDA, refuses CPU operands): the grid, the in-image mask and the gather index of
    the warp are made where the image is, for RGB and for depth."""
    meta = torch.device("meta")
    assert warp_grid(Warp.center(), (32, 32), (16, 16), meta).device == meta
    rgb = center_crop(torch.zeros(2, 3, 40, 48, dtype=torch.uint8, device=meta), (32, 32))
    depth = center_crop(torch.zeros(2, 40, 48, device=meta), (32, 32))
    assert rgb.shape == (2, 3, 32, 32) and rgb.device == meta and rgb.dtype == torch.uint8
    assert depth.shape == (2, 32, 32) and depth.device == meta
