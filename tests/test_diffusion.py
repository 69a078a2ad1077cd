"""Diffusion math: preconditioning identities, loss weight, hybrid noise, Karras schedule, 2AB sampler."""
import math

import pytest
import torch

from sawam.config import DiffusionConfig
from sawam.diffusion import (
    karras_sigmas,
    loss_weight,
    precondition,
    sample_2ab,
    sample_training_sigma,
    weighted_x0_loss,
)

SIGMAS = torch.tensor([0.01, 0.5, 1.0, 4.0, 80.0, 300.0])


def test_rf_preconditioning_recovers_x0_from_the_true_velocity():
    """With F = eps - x0 (the rectified-flow velocity) the RF denoiser returns x0 exactly."""
    x0, eps = torch.randn(6, 5, dtype=torch.float64), torch.randn(6, 5, dtype=torch.float64)
    c = precondition(SIGMAS.double()[:, None], "rf")
    x_sigma = x0 + SIGMAS.double()[:, None] * eps
    assert torch.allclose(c.c_skip * x_sigma + c.c_out * (eps - x0), x0, atol=1e-12)
    t = SIGMAS / (1 + SIGMAS)
    assert torch.allclose(c.c_in * x_sigma, ((1 - t[:, None]) * x0 + t[:, None] * eps).double())
    assert torch.allclose(c.c_noise, t[:, None].double())


@pytest.mark.parametrize("kind,sd", [("rf", 1.0), ("edm", 1.0), ("edm", 0.5)])
def test_loss_weight_makes_the_effective_weight_on_F_unity(kind, sd):
    c = precondition(SIGMAS, kind, sd)
    assert torch.allclose(loss_weight(SIGMAS, kind, sd) * c.c_out ** 2, torch.ones_like(SIGMAS), rtol=1e-5)


def test_edm_input_has_unit_variance():
    sd = 0.5
    c = precondition(SIGMAS, "edm", sd)
    assert torch.allclose(c.c_in ** 2 * (SIGMAS ** 2 + sd ** 2), torch.ones_like(SIGMAS), rtol=1e-5)
    assert torch.allclose(c.c_noise, torch.log(SIGMAS) / 4)
    with pytest.raises(ValueError, match="sigma_data = 1"):
        precondition(SIGMAS, "rf", 0.5)


def test_hybrid_noise_distribution():
    cfg = DiffusionConfig(scale_by_frames=False)
    s = sample_training_sigma(200_000, cfg, num_frames=9, generator=torch.Generator().manual_seed(0))
    # P(sigma in [1, 85]) = 0.3 + 0.7 * P(lognormal in [1, 85])
    normal = torch.distributions.Normal(math.log(4.0), 1.2)
    p_ln = (normal.cdf(torch.tensor(math.log(85.0))) - normal.cdf(torch.tensor(0.0))).item()
    frac = ((s >= 1) & (s <= 85)).float().mean().item()
    assert frac == pytest.approx(0.3 + 0.7 * p_ln, abs=0.005)
    below_one = (s < 1).float().mean().item()  # only the log-normal branch reaches below 1
    assert below_one == pytest.approx(0.7 * normal.cdf(torch.tensor(0.0)).item(), abs=0.005)
    scaled = sample_training_sigma(200_000, DiffusionConfig(scale_by_frames=True), num_frames=9,
                                   generator=torch.Generator().manual_seed(0))
    assert torch.allclose(scaled, s * 3.0)


def test_karras_schedule_matches_cosmos_policy_inference():
    s = karras_sigmas(5, 4.0, 80.0, 7.0)
    assert s.tolist() == pytest.approx([80.0, 42.29, 20.97, 9.62, 4.0], abs=0.01)
    assert karras_sigmas(1, 4.0, 80.0).tolist() == [80.0]


def test_sampler_recovers_a_known_x0_with_an_oracle_denoiser():
    x0 = torch.randn(2, 16, 3, 4, 4)
    calls = []

    def oracle(x, sigma):
        calls.append(sigma)
        return x0

    x = x0 + 80.0 * torch.randn_like(x0)
    out = sample_2ab(oracle, x, karras_sigmas(5, 4.0, 80.0))
    assert torch.allclose(out, x0) and len(calls) == 5 and calls[-1] == pytest.approx(4.0)


def _gaussian(mu, s):
    """Exact denoiser of N(mu, s^2) data and the exact probability-flow ODE solution."""
    def denoise(x, sigma):
        return mu + s ** 2 / (s ** 2 + sigma ** 2) * (x - mu)

    def flow(x_start, sig_start, sig_end):
        return mu + (x_start - mu) * math.sqrt(s ** 2 + sig_end ** 2) / math.sqrt(s ** 2 + sig_start ** 2)
    return denoise, flow


def _euler(denoise, x, sigmas):
    s = [float(v) for v in sigmas]
    for cur, nxt in zip(s[:-1], s[1:]):
        x = nxt / cur * x + (1 - nxt / cur) * denoise(x, cur)
    return x


def test_2ab_solves_the_probability_flow_ode_to_second_order():
    """Against the exact ODE solution for Gaussian data, on the inference range (80 -> 4):
    2AB converges ~4x per doubling of steps (second order), Euler ~2x, and 2AB is far closer."""
    mu, s, lo, hi = 0.3, 0.5, 4.0, 80.0
    denoise, flow = _gaussian(mu, s)
    x = torch.randn(4096, dtype=torch.float64) * math.sqrt(s ** 2 + hi ** 2) + mu
    exact = flow(x, hi, lo)

    def err_2ab(n):
        x0_read = sample_2ab(denoise, x, karras_sigmas(n, lo, hi))
        x_end = mu + (x0_read - mu) * (s ** 2 + lo ** 2) / s ** 2  # invert the final x0 read
        return (x_end - exact).abs().max().item()

    def err_euler(n):
        return (_euler(denoise, x, karras_sigmas(n, lo, hi)) - exact).abs().max().item()

    e_ab = [err_2ab(n) for n in (10, 20, 40)]
    e_eu = [err_euler(n) for n in (10, 20, 40)]
    assert e_ab[1] < e_eu[1] / 5
    assert e_ab[0] / e_ab[1] > 3.5 and e_ab[1] / e_ab[2] > 3.5
    assert e_eu[0] / e_eu[1] < 2.5 and e_eu[1] / e_eu[2] < 2.5


def test_weighted_loss_ignores_zero_weight_elements():
    cfg = DiffusionConfig()
    x0, x0_hat = torch.zeros(2, 1, 3, 1, 1), torch.ones(2, 1, 3, 1, 1)
    w = torch.tensor([0.0, 1.0, 1.0]).view(1, 1, 3, 1, 1)
    sigma = torch.tensor([1.0, 1.0])
    loss = weighted_x0_loss(x0_hat, x0, sigma, w, cfg, elements_per_sample=2)
    assert loss.item() == pytest.approx(4.0)  # lambda(1) = (1+1)^2/1 = 4, mean over the 2 denoised elements
    x0_hat[:, :, 0] = 100.0  # a conditioning slot: no effect
    assert weighted_x0_loss(x0_hat, x0, sigma, w, cfg, 2).item() == pytest.approx(4.0)


def test_weighted_loss_is_a_mean_over_samples():
    """Two half batches average to the full batch (what data-parallel gradient averaging relies on)."""
    cfg = DiffusionConfig()
    g = torch.Generator().manual_seed(0)
    x0, x0_hat = torch.randn(4, 2, 3, 2, 2, generator=g), torch.randn(4, 2, 3, 2, 2, generator=g)
    w = (torch.rand(4, 2, 3, 2, 2, generator=g) > 0.3).float()  # e.g. padded steps differ per sample
    sigma = torch.rand(4, generator=g) * 10 + 0.5
    full = weighted_x0_loss(x0_hat, x0, sigma, w, cfg, 24)
    halves = [weighted_x0_loss(x0_hat[i:i + 2], x0[i:i + 2], sigma[i:i + 2], w[i:i + 2], cfg, 24) for i in (0, 2)]
    assert torch.allclose(full, sum(halves) / 2)


def test_2ab_update_equals_the_documented_formula():
    """The sampler's fused update (three ops a step) is the module docstring's formula to float rounding."""
    g = torch.Generator().manual_seed(0)
    targets = [torch.randn(3, 4, generator=g) for _ in range(6)]
    calls = iter(targets)
    denoise = lambda x, s: next(calls) + 0.01 * x  # noqa: E731  (a different x0 read at every call)
    sigmas = karras_sigmas(6, 0.01, 50.0)
    x0 = torch.randn(3, 4, generator=g) * 50.0
    got = sample_2ab(denoise, x0.clone(), sigmas)
    calls = iter(targets)
    x, d_prev, h_prev = x0.clone(), None, None
    s = [float(v) for v in sigmas]
    for cur, nxt in zip(s[:-1], s[1:]):
        d = denoise(x, cur)
        h, r = math.log(cur / nxt), nxt / cur
        step = r * x + (1.0 - r) * d
        if d_prev is not None:
            step = step + ((h - 1.0 + r) / h_prev) * (d - d_prev)
        x, d_prev, h_prev = step, d, h
    want = denoise(x, s[-1])
    assert (got - want).abs().max() <= 1e-5 * want.abs().max()
