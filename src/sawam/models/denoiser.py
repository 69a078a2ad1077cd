"""The denoiser D(x_sigma; sigma, conditioning): a preconditioned Cosmos DiT over the latent sequence.

Conditioning frames (the layout's prefix) enter clean: the DiT sees ``cond / sigma_data`` there
and ``c_in * x_sigma`` elsewhere, a condition-mask channel, and per-frame timesteps where clean
frames carry ``c_noise(sigma_cond)``. The output on conditioning frames is replaced by the clean
latent, so they carry no loss and receive no gradient (Cosmos-Predict2 Video2World, as used by
Cosmos-Policy). The math of the coefficients lives in :mod:`sawam.diffusion`.
"""
from __future__ import annotations

import torch
from torch import nn

from ..config import DiffusionConfig
from ..diffusion import precondition
from .backbone import dit_forward


class Denoiser(nn.Module):
    """``forward(x_sigma, sigma, cond, cond_frames, text) -> x0_hat``.

    x_sigma, cond: ``B,C,T,h,w`` (cond is only read on conditioning frames);
    sigma: ``B`` noise level of the denoised frames; cond_frames: ``T`` bool;
    text: ``B,L,D`` embeddings (zeros on padding, no mask, as Cosmos).

    ``reference_dit``: run diffusers' own DiT forward instead of sawam's fused one (the same function to
    float rounding; for benchmarks and tests). The fused forward does not go through the DiT module's
    ``__call__``, so forward hooks on ``dit`` or its blocks do not fire there; hook the Denoiser instead.
    """

    def __init__(self, dit: nn.Module, cfg: DiffusionConfig) -> None:
        super().__init__()
        self.dit = dit
        self.cfg = cfg
        self.reference_dit = False

    def forward(self, x_sigma: torch.Tensor, sigma: torch.Tensor, cond: torch.Tensor,
                cond_frames: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        b, _, t, h, w = x_sigma.shape
        if cond_frames.shape != (t,):
            raise ValueError(f"cond_frames must have one flag per latent frame ({t}), got {tuple(cond_frames.shape)}")
        sigma = torch.as_tensor(sigma, dtype=torch.float32, device=x_sigma.device).reshape(-1)
        sigma = sigma.expand(b) if sigma.numel() == 1 else sigma
        if sigma.shape != (b,):
            raise ValueError(f"sigma must be a scalar or have one value per sample ({b}), got {tuple(sigma.shape)}")
        is_cond = cond_frames.to(x_sigma.device).view(1, t)
        c = precondition(torch.where(is_cond, self.cfg.sigma_cond, sigma[:, None]), self.cfg.precond,
                         self.cfg.sigma_data)  # per frame: B,T
        frame = lambda v: v.view(b, 1, t, 1, 1).to(x_sigma.dtype)  # noqa: E731  B,T -> B,1,T,1,1
        mask = is_cond.view(1, 1, t, 1, 1)
        net_in = torch.where(mask, cond / self.cfg.sigma_data, frame(c.c_in) * x_sigma)
        dtype = self._dtype
        out = dit_forward(self.dit, net_in.to(dtype), c.c_noise.to(dtype), mask.to(dtype).expand(b, 1, t, h, w),
                          text.to(dtype), reference=self.reference_dit).to(x_sigma.dtype)
        return torch.where(mask, cond, torch.addcmul(frame(c.c_skip) * x_sigma, frame(c.c_out), out))

    @property
    def _dtype(self) -> torch.dtype:
        return next(self.dit.parameters()).dtype
