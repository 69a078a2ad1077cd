"""The one place a depth codec is built from data: bounds from the data, mode and fill rule from the config.

    codec = depth_codec_for(cfg, stats)          # training: P2/P98 of the dataset statistics
    codec = depth_codec_for(cfg, {cam: depths})  # arrays N,H,W (exact) or iterables of arrays (streamed)
    codec = depth_codec_for(cfg, saved_codec)    # a run's / policy's codec under the config's mode and fill

``depth_codec_for`` returns None for an RGB-only config (``policy.with_depth`` false). ``fit_codec`` is the
same without a config (explicit ``mode`` / ``fill``), for analyses that sweep the depth normalisation.
Every caller that used to fit or copy a codec by hand (``sawam train``, ``sawam demo``, ``sawam cache``,
``sawam predict``, ``sawam roundtrip``) goes through here, so the fill rule is never dropped on the way.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping

import numpy as np
import torch

from .config import SAWAMConfig
from .data.stats import DatasetStats
from .depth import DepthCodec

DepthData = DatasetStats | DepthCodec | Mapping[str, np.ndarray | torch.Tensor | Iterable]


def fit_codec(data: DepthData, mode: str = "log", fill: str = "far") -> DepthCodec:
    """A :class:`DepthCodec` with ``mode`` and ``fill`` whose bounds come from ``data``:

    - :class:`DatasetStats`: its per-camera P2/P98 (``DatasetStats.depth_codec``; the streamed histogram);
    - :class:`DepthCodec`: its bounds, percentiles and pixel statistics, unchanged;
    - ``{camera: depth}``: ``DepthCodec.fit`` (an array ``N,H,W`` in metres, exact percentiles, or an
      iterable of arrays, streamed).
    """
    if isinstance(data, DatasetStats):
        return data.depth_codec(mode, fill)
    if isinstance(data, DepthCodec):
        return dataclasses.replace(data, mode=mode, fill=fill,  # __post_init__ validates mode and fill
                                   stats={c: dict(v) for c, v in data.stats.items()})
    if isinstance(data, Mapping):
        return DepthCodec.fit(data, mode=mode, fill=fill)
    raise TypeError(f"depth codec data: expected DatasetStats, DepthCodec or {{camera: depth}}, "
                    f"got {type(data).__name__}")


def depth_codec_for(cfg: SAWAMConfig, data: DepthData) -> DepthCodec | None:
    """The depth codec of a policy with config ``cfg`` (``policy.depth_mode``, ``policy.depth_fill``) fitted
    on ``data`` (see :func:`fit_codec`); None when the config uses no depth. A camera of the policy that ``data``
    lacks is a ``ValueError`` naming both camera lists."""
    if not cfg.policy.with_depth:
        return None
    codec = fit_codec(data, cfg.policy.depth_mode, cfg.policy.depth_fill)
    missing = [c for c in cfg.policy.cameras if c not in codec.bounds]
    if missing:
        raise ValueError(f"cameras {missing} of the policy (policy.cameras {list(cfg.policy.cameras)}) are not in "
                         f"the depth data, whose cameras are {list(codec.bounds)}")
    return codec


__all__ = ["depth_codec_for", "fit_codec"]
