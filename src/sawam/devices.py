"""Where tensors live and what precision runs there: the device-aware checks and the inference dtype policy.

Checks of values (NaN / inf, ranges) need the values: on the ``meta`` device (what the tests use to prove a path
device-clean without a GPU) there are none, so :func:`has_values` is False there and the checks are skipped; on
a GPU each check is one device-to-host sync, so the training path checks its inputs on the CPU, before they
are moved (:func:`check_finite` on the tensor as it comes from the data loader).

Inference precision (``--dtype`` of ``sawam serve`` / ``eval`` / ``predict``): :func:`inference_dtype` maps
``auto | bf16 | fp16 | fp32`` and a device to the DiT's autocast dtype (``auto``: bfloat16 on CUDA, float32
elsewhere); :func:`enable_tf32` lets CUDA float32 matmuls use TF32 (set once where a CUDA policy is placed).

Tokenizer precision: one rule for every pixel -> latent encode (the latent cache, a training step without one,
validation, the inference conditioning), so that training, validation and serving see the same tokenizer:
:func:`encode_dtype` is bfloat16 (autocast) on CUDA and float32 elsewhere, whatever the DiT's own precision, and
:func:`encode_autocast` is the context the tokenizer runs under (it overrides a caller's autocast). A latent cache
records the precision it was encoded in; training refuses one of another precision.
"""
from __future__ import annotations

import contextlib

import torch

from .config import ENCODE_DTYPES
from .config import INFERENCE_DTYPE_CHOICES as DTYPE_CHOICES

DTYPE_NAMES = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}


def has_values(x: torch.Tensor) -> bool:
    """Whether ``x`` holds data that can be read (False on the ``meta`` device: shapes only)."""
    return x.device.type != "meta"


def check_finite(x: torch.Tensor, what: str) -> None:
    """Raise ``ValueError`` naming ``what`` if ``x`` holds NaN or inf; skipped on ``meta`` (no values). On an
    accelerator this waits for the device: check tensors on the CPU, before they are moved, where possible."""
    if has_values(x) and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{what}: contains NaN or inf")


def to_device(x: torch.Tensor, device: torch.device | str) -> torch.Tensor:
    """``x`` (a CPU tensor made for one step: noise drawn by CPU generators, stacked text embeddings) on
    ``device``: to CUDA through pinned memory, asynchronously (no pageable staging copy, no wait); else ``.to``."""
    device = torch.device(device)
    if device.type == "cuda" and x.device.type == "cpu":
        return x.pin_memory().to(device, non_blocking=True)
    return x.to(device)


def no_autocast(device: torch.device | str) -> contextlib.AbstractContextManager:
    """A context with autocast off on ``device``'s type (the tokenizer encodes in its own dtype even inside a
    caller's autocast); nothing to turn off on a device type without autocast (``meta``)."""
    kind = torch.device(device).type
    return torch.autocast(kind, enabled=False) if torch.amp.is_autocast_available(kind) else contextlib.nullcontext()


def encode_dtype(device: torch.device | str) -> str:
    """The precision the tokenizer encodes pixels in on ``device`` (module docstring): ``"bfloat16"`` on CUDA,
    ``"float32"`` elsewhere."""
    return "bfloat16" if torch.device(device).type == "cuda" else "float32"


def encode_autocast(device: torch.device | str, dtype: str | None = None) -> contextlib.AbstractContextManager:
    """The context the tokenizer encodes under on ``device``: bfloat16 autocast for ``"bfloat16"``, autocast off
    for ``"float32"`` (also inside a caller's autocast); ``dtype`` None: :func:`encode_dtype` of ``device``."""
    dtype = encode_dtype(device) if dtype is None else dtype
    if dtype not in ENCODE_DTYPES:
        raise ValueError(f"encode dtype must be one of {list(ENCODE_DTYPES)}, got {dtype!r}")
    if dtype == "float32":
        return no_autocast(device)
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


def inference_dtype(name: str, device: torch.device | str) -> torch.dtype:
    """The DiT's inference autocast dtype for ``--dtype name`` on ``device``: ``auto`` is bfloat16 on CUDA and
    float32 elsewhere (the CPU default stays full precision); ``fp16`` only on CUDA."""
    device = torch.device(device)
    if name == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    if name not in DTYPE_NAMES:
        raise ValueError(f"--dtype: expected one of {list(DTYPE_CHOICES)}, got {name!r}")
    if name == "fp16" and device.type != "cuda":
        raise ValueError(f"--dtype fp16 needs a CUDA device (got {device}); use bf16 or fp32")
    return DTYPE_NAMES[name]


def enable_tf32(device: torch.device | str) -> bool:
    """On a CUDA ``device``, let float32 matmuls and convolutions use TF32 (``float32_matmul_precision
    'high'``): what the fp32 parts of inference (the VAE, a ``--dtype fp32`` DiT) run at. Process-wide; returns
    whether it was set (False off CUDA, where nothing changes)."""
    if torch.device(device).type != "cuda":
        return False
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.set_float32_matmul_precision("high")
    return True


__all__ = ["DTYPE_CHOICES", "DTYPE_NAMES", "check_finite", "enable_tf32", "has_values", "inference_dtype",
           "no_autocast", "to_device"]
