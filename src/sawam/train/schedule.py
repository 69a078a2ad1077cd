"""The paper's learning-rate schedule as a multiplier of the peak lr.

    step < W:              linear warm-up from 0 to 1 (reaches 1 at step W)
    W <= step < D:         linear decay from 1 to min_factor at step D
    step >= D:             min_factor / final_drop, constant   (paper: a further /5 after 30k steps)

``min_factor = 0`` (with ``final_drop = 1``) is a plain linear decay to zero at step D (the UR5 key-step
recipe: W = 300, D = 2400); ``W = 0`` starts at the peak.
"""
from __future__ import annotations

from ..config import TrainConfig


def lr_factor(step: int, cfg: TrainConfig) -> float:
    w, d = cfg.warmup_steps, max(cfg.decay_until, cfg.warmup_steps)
    if step < w:
        return (step + 1) / w
    if step < d:
        return 1.0 + (cfg.min_factor - 1.0) * (step - w) / max(d - w, 1)
    return cfg.min_factor / cfg.final_drop
