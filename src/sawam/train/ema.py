"""An exponential moving average of the trained weights (``train.ema_decay``; 0: off).

The average lives in the optimizer's per-parameter state, under :data:`KEY`, beside AdamW's moments: a checkpoint
(full or sharded), a resume on any world size and FSDP's sharding carry it exactly as they carry the moments, with
no file of its own. The checkpoint's model weights stay the raw ones; the exported policy (``RUN/policy``) and
validation use the average. After optimizer step ``t`` (1, 2, ...)::

    d_t = min(decay, (1 + t) / (10 + t))      warm-up: the first steps follow the weights closely
    ema <- d_t * ema + (1 - d_t) * w          (ema = w at the first step)
"""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

KEY = "ema"


def decay_at(decay: float, step: int) -> float:
    """The decay applied after optimizer step ``step`` (>= 1): ``decay``, warmed up."""
    return min(float(decay), (1.0 + step) / (10.0 + step))


def _params(optimizer: torch.optim.Optimizer) -> Iterator[torch.Tensor]:
    for group in optimizer.param_groups:
        yield from group["params"]


@torch.no_grad()
def update(optimizer: torch.optim.Optimizer, decay: float, step: int) -> None:
    """Fold the weights after optimizer step ``step`` into the average (creating it at the first)."""
    d = decay_at(decay, step)
    for p in _params(optimizer):
        state = optimizer.state[p]
        if KEY not in state:
            state[KEY] = p.detach().clone()
        else:
            state[KEY].lerp_(p.detach(), 1.0 - d)


@contextmanager
@torch.no_grad()
def swapped(optimizer: torch.optim.Optimizer) -> Iterator[None]:
    """Inside, every parameter that has an average holds it (sharded parameters their shard of it); the raw
    weights are put back on leaving. No average yet (before the first step): the raw weights."""
    saved = []
    for p in _params(optimizer):
        ema = optimizer.state[p].get(KEY)
        if ema is not None:
            saved.append((p, p.detach().clone()))
            p.copy_(ema)
    try:
        yield
    finally:
        for p, raw in saved:
            p.copy_(raw)


__all__ = ["KEY", "decay_at", "swapped", "update"]
