"""AlexNet-LPIPS from weight files. The published weights (torchvision's alexnet-owt-7be5be79.pth and LPIPS'
v0.1 alex.pth) cannot be downloaded here, so these tests FAKE them: random tensors saved under the published
key layout and shapes. They check loading by key and the distance's invariants, not published LPIPS values."""
import numpy as np
import pytest
import torch

from sawam.analysis.lpips import CHANNELS, UNAVAILABLE, AlexNetFeatures, load_lpips

# torchvision alexnet().features parameter names and shapes (the published backbone file's "features.*" part)
TORCHVISION_FEATURES = {
    "features.0.weight": (64, 3, 11, 11), "features.0.bias": (64,),
    "features.3.weight": (192, 64, 5, 5), "features.3.bias": (192,),
    "features.6.weight": (384, 192, 3, 3), "features.6.bias": (384,),
    "features.8.weight": (256, 384, 3, 3), "features.8.bias": (256,),
    "features.10.weight": (256, 256, 3, 3), "features.10.bias": (256,),
}


def _fake_weights(tmp_path, seed=0):
    g = torch.Generator().manual_seed(seed)
    backbone = {k: torch.randn(s, generator=g) * (0.05 if len(s) > 1 else 0.01)
                for k, s in TORCHVISION_FEATURES.items()}
    backbone["classifier.1.weight"] = torch.randn(16, 8, generator=g)  # ignored, as the real classifier is
    linear = {f"lin{k}.model.1.weight": torch.rand(1, c, 1, 1, generator=g) for k, c in enumerate(CHANNELS)}
    torch.save(backbone, tmp_path / "alexnet-owt-fake.pth")
    torch.save(linear, tmp_path / "alex-fake.pth")
    return tmp_path / "alexnet-owt-fake.pth", tmp_path / "alex-fake.pth", backbone, linear


def test_alexnet_features_have_torchvision_keys():
    sd = AlexNetFeatures().state_dict()
    assert {k: tuple(v.shape) for k, v in sd.items()} == TORCHVISION_FEATURES


def test_lpips_loads_by_key_identical_images_give_zero(tmp_path):
    bb, lin, backbone, _ = _fake_weights(tmp_path)
    net = load_lpips(bb, lin)
    assert torch.equal(net.net.features[3].weight, backbone["features.3.weight"])
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (48, 40, 3), dtype=np.uint8)
    b = np.clip(a.astype(int) + rng.integers(-60, 60, a.shape), 0, 255).astype(np.uint8)
    assert net.distance(a, a) == 0.0
    d = net.distance(a, b)
    assert d > 0 and d == pytest.approx(net.distance(b, a), rel=1e-5)
    assert net.distance(a[:12, :20], b[:12, :20]) >= 0  # small crops are upsampled to MIN_SIDE
    # the same network from one full LPIPS-style state dict (net.slice{k}.{i}.* + lin*)
    slices = {1: (0,), 2: (3,), 3: (6,), 4: (8,), 5: (10,)}
    full = {f"net.slice{s}.{i}.{p}": backbone[f"features.{i}.{p}"] for s, ii in slices.items() for i in ii
            for p in ("weight", "bias")}
    full.update(torch.load(lin, weights_only=True))
    torch.save(full, tmp_path / "lpips_full.pth")
    assert load_lpips(linear=tmp_path / "lpips_full.pth").distance(a, b) == pytest.approx(d, rel=1e-6)


def test_lpips_without_weights_is_unavailable(tmp_path):
    assert load_lpips(None, None) is None
    assert UNAVAILABLE == "unavailable"
    bb, lin, _, _ = _fake_weights(tmp_path)
    with pytest.raises(ValueError, match="linear"):
        load_lpips(bb, None)
    with pytest.raises(ValueError, match="backbone"):
        load_lpips(None, lin)
    with pytest.raises(FileNotFoundError):
        load_lpips(tmp_path / "missing.pth", lin)
