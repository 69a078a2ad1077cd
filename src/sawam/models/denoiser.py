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
    """

    def __init__(self, dit: nn.Module, cfg: DiffusionConfig) -> None:
        super().__init__()
        self.dit = dit
        self.cfg = cfg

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
        sigma_bt = torch.where(is_cond, torch.full_like(sigma[:, None].expand(b, t), self.cfg.sigma_cond),
                               sigma[:, None].expand(b, t))
        c = precondition(sigma_bt, self.cfg.precond, self.cfg.sigma_data)
        frame = lambda v: v.view(b, 1, t, 1, 1).to(x_sigma.dtype)  # noqa: E731  B,T -> B,1,T,1,1
        mask = is_cond.view(1, 1, t, 1, 1).to(x_sigma.dtype)
        net_in = mask * cond / self.cfg.sigma_data + (1.0 - mask) * frame(c.c_in) * x_sigma
        cond_mask = mask.expand(b, 1, t, h, w)
        out = dit_forward(self.dit, net_in.to(self._dtype), c.c_noise.to(self._dtype), cond_mask.to(self._dtype),
                          text.to(self._dtype)).to(x_sigma.dtype)
        x0 = frame(c.c_skip) * x_sigma + frame(c.c_out) * out
        return mask * cond + (1.0 - mask) * x0

    @property
    def _dtype(self) -> torch.dtype:
        return next(self.dit.parameters()).dtype
