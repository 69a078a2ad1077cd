"""The diffusion math, in one place: preconditioning, loss weight, training noise, sampler.

Noising is EDM's: ``x_sigma = x0 + sigma * eps``. The denoiser is
``D(x; sigma) = c_skip(sigma) x + c_out(sigma) F(c_in(sigma) x; c_noise(sigma))`` with

    rf  (released Cosmos-Predict2 scaling, sigma_data = 1), t = sigma / (1 + sigma):
        c_skip = 1 - t,  c_out = -t,  c_in = 1 - t,  c_noise = t
        (so c_in x = (1-t) x0 + t eps is the rectified-flow interpolant and F predicts eps - x0)
    edm (Karras et al. 2022, Table 1):
        c_skip = sd^2 / (sigma^2 + sd^2),  c_out = sigma sd / sqrt(sigma^2 + sd^2),
        c_in = 1 / sqrt(sigma^2 + sd^2),   c_noise = ln(sigma) / 4

Loss (paper, Training Objective): ``lambda(sigma) || D(x0 + n; sigma) - x0 ||^2`` with
``lambda = (1 + sigma)^2 / sigma^2`` (rf) or ``(sigma^2 + sd^2) / (sigma sd)^2`` (edm), on the
denoised slots only.

Training noise (Cosmos-Policy's hybrid): with p = 0.7 ``ln sigma ~ N(ln 4, 1.2)``, else
``sigma ~ U(1, 85)``; optionally times ``sqrt(number of latent frames)``; one sigma per sample.

Sampler ("2ab"): a 2nd-order Adams-Bashforth exponential integrator in x0-space on a Karras
rho = 7 schedule from sigma_max to sigma_min, ending with an x0 read at sigma_min. With
``lambda = -ln sigma`` and ``h = lambda_next - lambda_cur``, ``r = exp(-h) = sigma_next / sigma_cur``:

    first step (Euler / DDIM):  x' = r x + (1 - r) D_cur
    later steps:                x' = r x + (1 - r) D_cur + (h - 1 + r) (D_cur - D_prev) / h_prev

(the exact integral of the linear extrapolation of D in lambda; identical to the phi-function
form b1 = phi1(-h) - b2, b2 = phi2(-h) / c2 of RES multistep samplers).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from .config import DiffusionConfig


@dataclass(frozen=True)
class Coefficients:
    c_skip: torch.Tensor
    c_out: torch.Tensor
    c_in: torch.Tensor
    c_noise: torch.Tensor


def precondition(sigma: torch.Tensor, kind: str, sigma_data: float = 1.0) -> Coefficients:
    """The four preconditioning coefficients for ``sigma`` (any shape); see the module docstring."""
    sigma = sigma if sigma.is_floating_point() else sigma.to(torch.float32)
    if kind == "rf":
        if sigma_data != 1.0:
            raise ValueError("rectified-flow preconditioning assumes sigma_data = 1")
        t = sigma / (1.0 + sigma)
        return Coefficients(1.0 - t, -t, 1.0 - t, t)
    if kind == "edm":
        sd2 = sigma_data ** 2
        root = torch.sqrt(sigma ** 2 + sd2)
        return Coefficients(sd2 / (sigma ** 2 + sd2), sigma * sigma_data / root, 1.0 / root,
                            torch.log(sigma.clamp_min(1e-20)) / 4.0)
    raise ValueError(f"unknown preconditioning {kind!r}; use 'rf' or 'edm'")


def loss_weight(sigma: torch.Tensor, kind: str, sigma_data: float = 1.0) -> torch.Tensor:
    """lambda(sigma): makes the x0 loss equal to the (unit-weighted) loss on F's target."""
    if kind == "rf":
        return (1.0 + sigma) ** 2 / sigma ** 2
    if kind == "edm":
        return (sigma ** 2 + sigma_data ** 2) / (sigma * sigma_data) ** 2
    raise ValueError(f"unknown preconditioning {kind!r}; use 'rf' or 'edm'")


def sample_training_sigma(batch: int, cfg: DiffusionConfig, num_frames: int,
                          generator: torch.Generator | None = None, device=None) -> torch.Tensor:
    """``B`` noise levels from the hybrid distribution (see module docstring)."""
    normal = torch.randn(batch, generator=generator, device=device)
    lognormal = torch.exp(cfg.lognormal_mean + cfg.lognormal_std * normal)
    u = torch.rand(batch, generator=generator, device=device)
    uniform = cfg.uniform_low + (cfg.uniform_high - cfg.uniform_low) * u
    pick = torch.rand(batch, generator=generator, device=device) < cfg.p_lognormal
    sigma = torch.where(pick, lognormal, uniform)
    return sigma * math.sqrt(num_frames) if cfg.scale_by_frames else sigma


def weighted_x0_loss(x0_hat: torch.Tensor, x0: torch.Tensor, sigma: torch.Tensor, weights: torch.Tensor,
                     cfg: DiffusionConfig, elements_per_sample: int) -> torch.Tensor:
    """``mean_b [ sum lambda(sigma_b) * weights * (x0_hat - x0)^2 / elements_per_sample ]``.

    ``x0_hat, x0: B,C,T,h,w``; ``sigma: B``; ``weights``: broadcastable to ``x0`` (0 on conditioning
    slots and padded action steps, 1 elsewhere); ``elements_per_sample``: the number of elements in
    the denoised slots. A fixed per-sample denominator makes the batch loss a plain mean over samples,
    so data-parallel ranks averaging their gradients reproduce the single-process gradient exactly.
    """
    lam = loss_weight(sigma, cfg.precond, cfg.sigma_data).view(-1, 1, 1, 1, 1)
    err = weights.to(x0.dtype) * (x0_hat.float() - x0.float()) ** 2
    return (lam * err).sum() / (x0.shape[0] * elements_per_sample)


def karras_sigmas(num_steps: int, sigma_min: float, sigma_max: float, rho: float = 7.0) -> torch.Tensor:
    """``num_steps`` noise levels from sigma_max down to sigma_min (Karras et al. 2022, eq. 5)."""
    if num_steps == 1:
        return torch.tensor([float(sigma_max)], dtype=torch.float64)
    i = torch.arange(num_steps, dtype=torch.float64) / (num_steps - 1)
    a, b = sigma_max ** (1.0 / rho), sigma_min ** (1.0 / rho)
    return (a + i * (b - a)) ** rho


Denoise = Callable[[torch.Tensor, float], torch.Tensor]


def sample_2ab(denoise: Denoise, x: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """Integrate the probability-flow ODE from ``x`` (at ``sigmas[0]``) and return the x0 read at
    ``sigmas[-1]``. ``denoise(x, sigma) -> x0_hat``; ``len(sigmas)`` denoiser calls in all.
    With a single sigma it is one x0 read.
    """
    d_prev, h_prev = None, None
    s = [float(v) for v in sigmas]
    for cur, nxt in zip(s[:-1], s[1:]):
        d = denoise(x, cur)
        h = math.log(cur / nxt)
        r = nxt / cur
        if d_prev is None:
            step = torch.add(x * r, d, alpha=1.0 - r)
        else:  # r x + (1 - r) d + c (d - d_prev), as r x + (1 - r + c) d - c d_prev: three ops, not six
            c = (h - 1.0 + r) / h_prev
            step = torch.add(x * r, d, alpha=1.0 - r + c).sub_(d_prev, alpha=c)
        x, d_prev, h_prev = step, d, h
    return denoise(x, s[-1])
