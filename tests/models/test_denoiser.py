"""Denoiser: clean conditioning frames, per-frame timesteps, no gradient into conditioning slots."""
import pytest
import torch

from sawam.config import DiffusionConfig, DiTConfig
from sawam.diffusion import precondition
from sawam.models.backbone import build_dit
from sawam.models.denoiser import Denoiser
from tests.dit_spy import spy_dit_forward

CFG = DiTConfig(num_layers=1, num_heads=2, head_dim=16, text_embed_dim=8, adaln_lora_dim=4, learnable_pos_embed=True)
B, T, H, W = 2, 5, 4, 4
COND = torch.tensor([True, True, False, False, False])


@pytest.fixture()
def denoiser():
    torch.manual_seed(0)
    return Denoiser(build_dit(CFG), DiffusionConfig())


def _inputs():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(B, 16, T, H, W, generator=g)
    cond = torch.randn(B, 16, T, H, W, generator=g)
    text = torch.randn(B, 3, 8, generator=g)
    return x, cond, text


def test_conditioning_frames_come_back_clean_and_ignore_the_noisy_input(denoiser):
    x, cond, text = _inputs()
    sigma = torch.tensor([2.0, 30.0])
    out = denoiser(x, sigma, cond, COND, text)
    assert torch.equal(out[:, :, :2], cond[:, :, :2])
    x2 = x.clone()
    x2[:, :, :2] += 100.0  # the noisy tensor's conditioning frames are never read
    assert torch.allclose(denoiser(x2, sigma, cond, COND, text), out, atol=1e-6)
    cond2 = cond.clone()
    cond2[:, :, 2:] += 100.0  # nor are the clean tensor's target frames
    assert torch.allclose(denoiser(x, sigma, cond2, COND, text), out, atol=1e-6)


def test_the_dit_gets_per_frame_timesteps_and_the_condition_mask(denoiser, monkeypatch):
    calls = spy_dit_forward(monkeypatch)
    x, cond, text = _inputs()
    sigma = torch.tensor([2.0, 30.0])
    denoiser(x, sigma, cond, COND, text)
    (seen,) = calls
    t = seen["timestep"]
    assert t.shape == (B, T) and not seen["reference"]
    c_noise = precondition(torch.tensor([1e-4, 2.0, 30.0]), "rf").c_noise
    assert torch.allclose(t[0], torch.stack([c_noise[0]] * 2 + [c_noise[1]] * 3))
    assert torch.allclose(t[1, 2:], c_noise[2].expand(3))
    assert seen["cond_mask"].shape == (B, 1, T, H, W)
    assert torch.equal(seen["cond_mask"][:, 0, :, 0, 0], COND.float().expand(B, T))
    # the network input on conditioning frames is the clean latent; elsewhere c_in * x
    net_in = seen["x"]
    assert torch.allclose(net_in[:, :, :2], cond[:, :, :2])
    c_in = precondition(sigma, "rf").c_in.view(B, 1, 1, 1, 1)
    assert torch.allclose(net_in[:, :, 2:], c_in * x[:, :, 2:])


def test_no_gradient_reaches_the_dit_output_on_conditioning_frames(denoiser, monkeypatch):
    calls = spy_dit_forward(monkeypatch)
    x, cond, text = _inputs()
    grads = {}
    out = denoiser(x, torch.tensor([3.0, 3.0]), cond, COND, text)
    calls[0]["out"].register_hook(lambda g: grads.setdefault("out", g))
    ((out - torch.zeros_like(out)) ** 2).sum().backward()
    g = grads["out"]
    assert g[:, :, :2].abs().max() == 0.0 and g[:, :, 2:].abs().max() > 0.0


def test_shape_errors(denoiser):
    x, cond, text = _inputs()
    with pytest.raises(ValueError, match="one flag per latent frame"):
        denoiser(x, torch.tensor(1.0), cond, COND[:3], text)
    with pytest.raises(ValueError, match="one value per sample"):
        denoiser(x, torch.ones(3), cond, COND, text)


def test_the_reference_dit_switch_changes_only_rounding(denoiser):
    """``reference_dit`` runs diffusers' own DiT forward: the same denoised output to float rounding."""
    with torch.no_grad():
        for p in denoiser.parameters():  # random weights everywhere, so the DiT output carries signal
            p.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(3))
    x, cond, text = _inputs()
    sigma = torch.tensor([2.0, 30.0])
    with torch.no_grad():
        fused = denoiser(x, sigma, cond, COND, text)
        denoiser.reference_dit = True
        ref = denoiser(x, sigma, cond, COND, text)
    assert torch.equal(fused[:, :, :2], ref[:, :, :2])  # the clean conditioning frames, exactly
    assert (fused - ref).abs().max() < 1e-5 * ref.abs().max()
