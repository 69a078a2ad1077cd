"""``torch.compile`` with a persistent cache, so a machine pays the compile time once.

Inductor keeps compiled graphs (FX graph cache) and their forward/backward splits (AOTAutograd cache)
in a directory; by default torch puts it under the system temp dir, which is often wiped. sawam points
it at a per-user cache instead, the first of:

    $SAWAM_COMPILE_CACHE
    $TORCHINDUCTOR_CACHE_DIR                  (when set by the user, not torch's own default)
    $XDG_CACHE_HOME/sawam/inductor            (default ~/.cache/sawam/inductor)

A first compile on a machine (an empty cache) takes minutes on a CPU; later processes with the same
model layout, shapes, torch version and thread count load the kernels from the cache in seconds
(BENCHMARKS.md). Deleting the folder is always safe. Used by :meth:`sawam.SAWAMPolicy.compile` and by
the Trainer's ``train.compile``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

ENV = "SAWAM_COMPILE_CACHE"


def cache_dir() -> Path:
    """The folder sawam keeps inductor's caches in (see the module docstring for the order)."""
    explicit = os.environ.get(ENV)
    if explicit:
        return Path(explicit).expanduser()
    inductor = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if inductor and os.path.abspath(inductor) != os.path.abspath(_torch_default_dir()):
        return Path(inductor).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "sawam" / "inductor"


def _torch_default_dir() -> str:
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    return default_cache_dir()


def enable_cache() -> Path:
    """Point inductor at :func:`cache_dir` and switch its FX-graph and AOTAutograd caches on; returns the folder."""
    path = cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(path.resolve())
    import torch._functorch.config as functorch_config
    import torch._inductor.config as inductor_config

    inductor_config.fx_graph_cache = True
    functorch_config.enable_autograd_cache = True
    return path


def compile_module(module: torch.nn.Module, **kwargs: Any) -> torch.nn.Module:
    """``torch.compile(module, dynamic=False, **kwargs)`` with the persistent cache on: a wrapper sharing
    ``module``'s parameters (its state dict keys gain an ``_orig_mod.`` prefix; save ``module`` itself).
    One graph per input shape, training flag and grad mode; the first call of each compiles."""
    enable_cache()
    kwargs.setdefault("dynamic", False)
    return torch.compile(module, **kwargs)


__all__ = ["ENV", "cache_dir", "compile_module", "enable_cache"]
