"""sawam.images: uint8 RGB <-> the tokenizer's [-1, 1] floats, and depth resizing that never blends holes."""
import numpy as np
import pytest
import torch

from sawam.images import as_tensor, model_to_rgb, resize_depth, rgb_channels_first, rgb_to_model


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
