"""Augmentation: one draw for every image of a sample, RGB and depth stay aligned, holes never blend."""
import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from sawam.data.augment import (
    AugmentParams,
    _hsv_to_rgb,
    _rgb_to_hsv,
    color_jitter,
    draw_params,
    policy_view,
    seeded_generator,
)
from sawam.images import Warp, apply_depth, apply_rgb, center_crop


def box_scene(h=60, w=72, box=(18, 40, 20, 46)):
    """White box on black (RGB) and a near box on a far floor (depth): the same edges in both."""
    y0, y1, x0, x1 = box
    rgb = torch.zeros(1, 3, h, w, dtype=torch.uint8)
    rgb[:, :, y0:y1, x0:x1] = 230
    depth = torch.full((1, h, w), 1.5)
    depth[:, y0:y1, x0:x1] = 0.6
    return rgb, depth


def centroid(mask):
    ys, xs = torch.nonzero(mask, as_tuple=True)
    return torch.stack([ys.float().mean(), xs.float().mean()])


@pytest.mark.parametrize("seed", range(6))
def test_rgb_and_depth_edges_move_together(seed):
    rgb, depth = box_scene()
    p = draw_params(torch.Generator().manual_seed(seed))
    geometric = dataclasses.replace(p, brightness=1.0, contrast=1.0, saturation=1.0, hue=0.0)
    m_d = None
    for params, tol in ((geometric, 0.25), (p, 0.6)):  # colour jitter (clipping) may shift the RGB half-level
        out_rgb, out_d = apply_rgb(rgb, params, (32, 32)), apply_depth(depth, params, (32, 32))
        assert out_rgb.shape == (1, 3, 32, 32) and out_d.shape == (1, 32, 32)
        gray = out_rgb[0].float().mean(0)
        m_rgb = gray > (gray.max() + gray.min()) / 2
        m_d = (out_d[0] > 0) & (out_d[0] < 1.0)
        assert m_rgb.sum() > 50
        assert (m_rgb ^ m_d).sum() <= 0.1 * m_rgb.sum()  # only boundary pixels may disagree
        assert torch.dist(centroid(m_rgb), centroid(m_d)) < tol
    # the transform really moves the box: the mirrored draw puts it elsewhere
    q = AugmentParams(offset_y=1.0 - p.offset_y, offset_x=1.0 - p.offset_x, angle=-p.angle)
    other = apply_depth(depth, q, (32, 32))[0]
    if abs(p.offset_x - 0.5) > 0.25 or abs(p.offset_y - 0.5) > 0.25:
        assert torch.dist(centroid(m_d), centroid((other > 0) & (other < 1.0))) > 1.0


def test_depth_is_nearest_and_holes_never_blend():
    g = torch.Generator().manual_seed(0)
    levels = torch.tensor([0.5, 1.0, 1.5, 2.0])
    depth = levels[torch.randint(4, (2, 50, 50), generator=g)]
    depth[torch.rand(depth.shape, generator=g) < 0.1] = 0.0
    depth[torch.rand(depth.shape, generator=g) < 0.05] = float("nan")
    for s in range(5):
        out = apply_depth(depth, draw_params(torch.Generator().manual_seed(s)), (40, 40))
        vals = out[~torch.isnan(out)]
        assert torch.isin(vals, torch.cat([levels, torch.zeros(1)])).all()  # no blended values
        assert torch.isnan(out).any()  # NaN holes stay NaN
    # pixels rotated in from outside the image become holes
    full = torch.full((1, 50, 50), 1.0)
    out = apply_depth(full, AugmentParams(offset_y=0.0, offset_x=0.0, angle=5.0), (32, 32))
    assert (out == 0).sum() > 0 and out[0, 0, 0] == 0 and out[0, 16, 16] == 1.0
    assert apply_depth(full[0], AugmentParams(), (20, 24)).shape == (20, 24)  # unbatched H,W


def test_black_stays_black_and_ranges_match_cosmos_policy():
    black = torch.zeros(4, 3, 40, 40, dtype=torch.uint8)
    draws = [draw_params(torch.Generator().manual_seed(s)) for s in range(200)]
    assert all(apply_rgb(black, p, (32, 32)).max() == 0 for p in draws[:10])
    assert all(0.7 <= p.brightness <= 1.3 and 0.6 <= p.contrast <= 1.4 and 0.5 <= p.saturation <= 1.5
               and abs(p.hue) <= 0.05 and abs(p.angle) <= 5.0 and sorted(p.order) == [0, 1, 2, 3] for p in draws)
    assert all(p.scale == pytest.approx(math.sqrt(0.9)) for p in draws)
    assert max(p.angle for p in draws) > 4 and min(p.angle for p in draws) < -4
    a, b = seeded_generator(0, 3, 1), seeded_generator(0, 3, 1)
    assert draw_params(a) == draw_params(b) and draw_params(seeded_generator(0, 3, 2)) != draw_params(b)


def test_one_draw_is_the_same_transform_for_every_image():
    g = torch.Generator().manual_seed(3)
    imgs = torch.randint(0, 256, (3, 3, 48, 48), dtype=torch.uint8, generator=g)
    p = draw_params(torch.Generator().manual_seed(1))
    together = apply_rgb(imgs, p, (32, 32))
    assert all(torch.equal(together[i], apply_rgb(imgs[i], p, (32, 32))) for i in range(3))


def test_colour_jitter_maths():
    x = torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(_hsv_to_rgb(*_rgb_to_hsv(x)), x, atol=1e-6)
    red = torch.zeros(1, 3, 2, 2)
    red[:, 0] = 1.0
    shifted = color_jitter(red, AugmentParams(hue=0.05))
    assert torch.allclose(shifted[0, :, 0, 0], torch.tensor([1.0, 0.3, 0.0]), atol=1e-6)
    gray = color_jitter(x, AugmentParams(saturation=0.0))
    assert torch.allclose(gray[:, 0], gray[:, 1], atol=1e-6) and torch.allclose(gray[:, 1], gray[:, 2], atol=1e-6)
    flat = color_jitter(x, AugmentParams(contrast=0.0))
    assert torch.allclose(flat.std(dim=(-2, -1)), torch.zeros(2, 3), atol=1e-6)
    assert torch.allclose(color_jitter(x, AugmentParams(brightness=0.5)), x * 0.5)


def test_augment_params_are_a_warp_whose_colour_is_the_jitter():
    """The geometry of a draw is a plain :class:`~sawam.images.Warp`; its colour hook is :func:`color_jitter`."""
    img = torch.randint(0, 256, (2, 3, 40, 48), dtype=torch.uint8, generator=torch.Generator().manual_seed(4))
    p = draw_params(torch.Generator().manual_seed(2))
    geometry = Warp(p.scale, p.offset_y, p.offset_x, p.angle)
    plain = AugmentParams(p.scale, p.offset_y, p.offset_x, p.angle)
    assert torch.equal(apply_rgb(img, plain, (32, 32)), apply_rgb(img, geometry, (32, 32)))
    assert not torch.equal(apply_rgb(img, p, (32, 32)), apply_rgb(img, geometry, (32, 32)))
    assert torch.equal(apply_depth(img[:, 0].float(), p, (32, 32)), apply_depth(img[:, 0].float(), geometry, (32, 32)))
    x = img.float() / 255
    assert torch.equal(p.colour(x), color_jitter(x, p)) and plain.colour(x) is x
    center = AugmentParams.center(0.8)
    assert isinstance(center, AugmentParams) and center == AugmentParams(scale=math.sqrt(0.8)) and not center.has_jitter


def test_center_crop_is_the_central_90_percent():
    img = torch.full((1, 3, 40, 40), 255, dtype=torch.uint8)
    img[:, :, 1:-1, 1:-1] = 0  # a one-pixel white border, outside the central 90% area (37.9 px)
    assert center_crop(img).shape == (1, 3, 40, 40) and center_crop(img).max() < 30
    d = torch.full((40, 40), 9.0)
    d[1:-1, 1:-1] = 1.0
    d[20, 20] = float("nan")
    out = center_crop(d, (32, 32))
    assert out.shape == (32, 32) and not (out == 9.0).any() and torch.isnan(out).sum() == 1
    assert torch.equal(center_crop(img, area=1.0), img)  # area 1: the identity
    x = torch.from_numpy(np.random.default_rng(0).uniform(0.2, 2, (2, 24, 24)).astype(np.float32))
    assert torch.equal(center_crop(x, area=1.0), x)


def test_policy_view_resizes_or_crops_rgb_depth_and_mask_alike():
    """The truth in the policy's view: without the crop a plain resize (depth and mask nearest, so the 4x4 box of
    an 8x8 image becomes the central 2x2 and no value is invented); with it exactly ``center_crop`` of each."""
    cfg = SimpleNamespace(policy=SimpleNamespace(image_size=(4, 4)))  # all it reads
    rgb, depth = box_scene(8, 8, (2, 6, 2, 6))
    mask = depth[0] < 1.0
    r, d, m = policy_view(cfg, rgb, depth, mask[None])
    assert r.shape == (1, 3, 4, 4) and r.dtype == torch.uint8 and m.dtype == torch.bool
    block = torch.zeros(4, 4, dtype=torch.bool)
    block[1:3, 1:3] = True
    assert torch.equal(m[0], block) and torch.equal(d[0], torch.where(block, 0.6, 1.5))
    inside = r[0][block.expand(3, 4, 4)]  # RGB: antialiased bilinear as the policy's input, so edges blend
    assert (inside > 150).all() and (r[0][~block.expand(3, 4, 4)] < 40).all() and inside.max() < 230
    rc, dc, mc = policy_view(cfg, rgb, depth, mask[None], crop_view=True)
    assert torch.equal(rc, center_crop(rgb, (4, 4))) and torch.equal(dc, center_crop(depth, (4, 4)))
    assert torch.equal(mc, center_crop(mask[None].float(), (4, 4)) > 0.5)
    assert policy_view(cfg, rgb)[1:] == (None, None)
