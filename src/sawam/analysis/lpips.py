"""AlexNet-LPIPS (Zhang et al. 2018, "lin" v0.1) in plain torch, loaded from user-given weight files.

Nothing is downloaded and torchvision is not used: :class:`AlexNetFeatures` re-declares torchvision's
``alexnet().features`` layer for layer, so its state-dict keys are the same (``features.0.weight`` ...
``features.10.bias``) and the standard backbone file ``alexnet-owt-7be5be79.pth`` loads by key (its
``classifier.*`` entries are ignored). The five linear heads use the key layout of the LPIPS release's
``weights/v0.1/alex.pth`` (``lin0.model.1.weight`` ... ``lin4.model.1.weight``, each ``1,C,1,1``). A full
LPIPS model state dict (``net.slice{k}.{i}.*`` + ``lin*``) is accepted as either file.

Distance of two images in [-1,1] (``N,3,H,W``): scale ``(x - shift) / scale`` with LPIPS' constants, take
the ReLU outputs after conv1..conv5 (64, 192, 384, 256, 256 channels), unit-normalise each feature
vector over channels (eps 1e-10), square the difference, weight channels with ``lin_k`` (a 1x1 conv),
average over space and sum over the five layers. Identical images give exactly 0.

Inputs whose short side is below :data:`MIN_SIDE` (32 px, e.g. small mask crops) are first upsampled
(bilinear, aspect kept) so every layer keeps at least one spatial position.

Without weight files :func:`load_lpips` returns None, and reports must print :data:`UNAVAILABLE`,
never a number.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from torch import nn

from .metrics import to_hwc

CHANNELS = (64, 192, 384, 256, 256)
TAPS = (1, 4, 7, 9, 11)  # indices of the ReLUs after conv1..conv5 in alexnet().features
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)
MIN_SIDE = 32
UNAVAILABLE = "unavailable"
UNAVAILABLE_WHY = ("LPIPS unavailable: no AlexNet / LPIPS weight files were given (the weights cannot be downloaded "
                   "here); pass the torchvision backbone alexnet-owt-*.pth and the LPIPS v0.1 alex.pth")


class AlexNetFeatures(nn.Module):
    """torchvision's ``alexnet().features`` (same modules, same indices, same state-dict keys)."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2), nn.ReLU(), nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(64, 192, kernel_size=5, padding=2), nn.ReLU(), nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(192, 384, kernel_size=3, padding=1), nn.ReLU(),
            nn.Conv2d(384, 256, kernel_size=3, padding=1), nn.ReLU(),
            nn.Conv2d(256, 256, kernel_size=3, padding=1), nn.ReLU(), nn.MaxPool2d(kernel_size=3, stride=2))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """``N,3,H,W`` -> the five ReLU outputs (``TAPS``)."""
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in TAPS:
                out.append(x)
            if i == TAPS[-1]:
                break
        return out


class _Lin(nn.Module):
    """LPIPS' ``NetLinLayer``: ``model = Sequential(Dropout, Conv2d(C, 1, 1, bias=False))``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.model = nn.Sequential(nn.Dropout(), nn.Conv2d(channels, 1, kernel_size=1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class LPIPS(nn.Module):
    """AlexNet-LPIPS; always in eval mode, no gradients. ``forward(x0, x1)``: ``N,3,H,W`` in [-1,1] -> ``N``."""

    def __init__(self) -> None:
        super().__init__()
        self.net = AlexNetFeatures()
        for k, c in enumerate(CHANNELS):
            self.add_module(f"lin{k}", _Lin(c))
        self.register_buffer("shift", torch.tensor(SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(SCALE).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True) -> "LPIPS":
        return super().train(False)

    @staticmethod
    def _unit(f: torch.Tensor, eps: float = 1e-10) -> torch.Tensor:
        return f / (torch.sqrt((f * f).sum(dim=1, keepdim=True)) + eps)

    @torch.no_grad()
    def forward(self, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        if x0.shape != x1.shape or x0.ndim != 4 or x0.shape[1] != 3:
            raise ValueError(f"LPIPS expects two N,3,H,W images of one shape, got {tuple(x0.shape)}, {tuple(x1.shape)}")
        dev = self.shift.device
        x0, x1 = _min_side(x0.to(dev, torch.float32)), _min_side(x1.to(dev, torch.float32))
        f0 = self.net((x0 - self.shift) / self.scale)
        f1 = self.net((x1 - self.shift) / self.scale)
        total = torch.zeros(x0.shape[0], device=dev)
        for k, (a, b) in enumerate(zip(f0, f1)):
            d = (self._unit(a) - self._unit(b)) ** 2
            total = total + getattr(self, f"lin{k}")(d).mean(dim=(1, 2, 3))
        return total

    def distance(self, pred, true) -> float:
        """LPIPS of two uint8-range images (``H,W,3`` or ``3,H,W``, numpy or torch)."""
        a, b = (torch.from_numpy(np.ascontiguousarray(to_hwc(x), dtype=np.float32)).permute(2, 0, 1)[None] / 127.5 - 1.0
                for x in (pred, true))
        return float(self(a, b)[0])


def _min_side(x: torch.Tensor) -> torch.Tensor:
    h, w = x.shape[-2:]
    if min(h, w) >= MIN_SIDE:
        return x
    f = MIN_SIDE / min(h, w)
    return F.interpolate(x, size=(max(MIN_SIDE, round(h * f)), max(MIN_SIDE, round(w * f))), mode="bilinear",
                         align_corners=False)


def _read(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such LPIPS/AlexNet weight file")
    if path.suffix == ".safetensors":
        sd = load_file(str(path))
    else:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(sd, Mapping) and key in sd and isinstance(sd[key], Mapping):
            sd = sd[key]
    if not isinstance(sd, Mapping):
        raise ValueError(f"{path}: not a state dict")
    return {k.removeprefix("module."): v for k, v in sd.items() if isinstance(v, torch.Tensor)}


def _split(sd: Mapping[str, torch.Tensor]) -> tuple[dict, dict]:
    """(backbone ``features.*``, linear ``lin*``) entries of a torchvision / LPIPS / full-LPIPS state dict."""
    net, lin = {}, {}
    for k, v in sd.items():
        if k.startswith("features."):
            net[k] = v
        elif k.startswith("net.slice"):  # LPIPS keeps alexnet's module indices inside its slices
            net["features." + k.split(".", 2)[2]] = v
        elif k.startswith("lin"):
            lin[k] = v
    return net, lin


def load_lpips(backbone: str | os.PathLike | None = None, linear: str | os.PathLike | None = None,
               device: str | torch.device = "cpu") -> LPIPS | None:
    """The LPIPS network from ``backbone`` (torchvision ``alexnet-owt-*.pth``) and ``linear`` (LPIPS v0.1
    ``alex.pth``); either may instead be a full LPIPS state dict holding both parts. None when neither is
    given (LPIPS unavailable); a ValueError when a part is missing or a key/shape does not match."""
    if backbone is None and linear is None:
        return None
    net, lin = {}, {}
    for path in (backbone, linear):
        if path is not None:
            part_net, part_lin = _split(_read(path))
            net.update(part_net)
            lin.update(part_lin)
    model = LPIPS()
    want = model.state_dict()
    have = {**{"net." + k: v for k, v in net.items()}, **lin}
    missing = [k for k in want if k not in have]
    if missing:
        part = "backbone (alexnet-owt-*.pth)" if missing[0].startswith("net.") else "linear (alex.pth)"
        raise ValueError(f"LPIPS weights incomplete: the {part} part is missing keys {missing[:3]}")
    sd = {}
    for k, ref in want.items():
        if tuple(have[k].shape) != tuple(ref.shape):
            raise ValueError(f"LPIPS weights: {k} has shape {tuple(have[k].shape)}, expected {tuple(ref.shape)}")
        sd[k] = have[k].float()
    model.load_state_dict(sd, strict=True)
    return model.to(device)
