"""Dataset statistics in one streaming pass: action/proprio ranges and moments, per-camera depth bounds.

``compute_stats`` first checks the source's files cheaply where it can (``LeRobotDataset.verify_files``:
every referenced video exists and holds the frames the metadata promises), then reads one episode at a
time (images are not decoded where the source allows it) and keeps constant memory:

- min / max: exact.
- mean / std (population, ddof=0): exact up to float64 rounding (Chan et al.'s pairwise update of
  per-episode mean and squared deviations).
- q01 / q99 per dimension: from a uniform reservoir sample of ``QUANTILE_RESERVOIR`` = 100,000 steps
  (Vitter's algorithm R, fixed seed). Exact (``np.quantile``) while the dataset has at most that many
  steps; beyond, the estimate is a sample quantile whose rank error has standard deviation
  sqrt(q (1 - q) / 100000) = 0.031 percentage points at q = 0.01 (so within the true P0.9..P1.1 range
  with ~99.9 % probability).
- depth P2 / P98 per camera over valid pixels (finite, > 0): ``DepthHistogram`` (the streaming path of
  ``DepthCodec.fit``), log-spaced bins with 2.5e-4 relative resolution; plus the valid-pixel fraction.

Statistics are saved as JSON next to the dataset (``<root>/meta/sawam_stats.json`` for LeRobot,
``<file>.sawam_stats.json`` for HDF5) with a fingerprint of the dataset files (sizes and mtimes);
``load_or_compute_stats`` recomputes them when the dataset changed (``cached_stats``: the saved ones when
still up to date, else None). ``DatasetStats.to_dict`` is what a checkpoint carries.
"""
from __future__ import annotations

import hashlib
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..depth import DepthCodec, DepthHistogram, valid_mask
from ..formats.episode import Episode, EpisodeSource
from ..formats.lerobot_schema import SAWAM_STATS_PATH, STAGING_DIR
from ..io import read_json, write_json
from ..normalize import MinMaxNormalizer, Normalization

QUANTILE_RESERVOIR = 100_000
STATS_VERSION = 1
HDF5_STATS_SUFFIX = ".sawam_stats.json"


@dataclass
class VectorStats:
    """Per-dimension statistics of an ``N,D`` stream (lists of length D)."""

    min: list[float]
    max: list[float]
    mean: list[float]
    std: list[float]
    q01: list[float]
    q99: list[float]
    count: int

    @property
    def dim(self) -> int:
        return len(self.min)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("min", "max", "mean", "std", "q01", "q99", "count")}

    @classmethod
    def from_dict(cls, d: Mapping) -> VectorStats:
        return cls(*(list(map(float, d[k])) for k in ("min", "max", "mean", "std", "q01", "q99")), int(d["count"]))


@dataclass
class DatasetStats:
    """Statistics of one dataset. ``depth[camera]`` holds ``p_lo``/``p_hi`` (the codec bounds at
    ``percentiles``), ``min``/``max`` of valid depth, ``valid_fraction``, ``valid_pixels`` and ``pixels``."""

    action: VectorStats
    proprio: VectorStats
    depth: dict[str, dict] = field(default_factory=dict)
    n_episodes: int = 0
    n_steps: int = 0
    depth_mode: str = "log"
    percentiles: tuple[float, float] = (2.0, 98.0)
    fingerprint: str | None = None
    source: str | None = None

    def normalization(self) -> Normalization:
        """Min-max action/proprio normalisers (``sawam.normalize``) from these ranges."""
        return Normalization(MinMaxNormalizer(tuple(self.action.min), tuple(self.action.max), "action"),
                             MinMaxNormalizer(tuple(self.proprio.min), tuple(self.proprio.max), "proprio"))

    def depth_codec(self, mode: str | None = None, fill: str = "far") -> DepthCodec:
        """The per-camera depth codec (bounds = P2/P98 of valid depth)."""
        if not self.depth:
            raise ValueError(f"{self.source or 'dataset'}: no depth statistics (the dataset has no depth)")
        return DepthCodec(bounds={c: (d["p_lo"], d["p_hi"]) for c, d in self.depth.items()},
                          mode=mode or self.depth_mode, fill=fill, percentiles=tuple(self.percentiles),
                          stats={c: {"valid_pixels": d["valid_pixels"], "valid_fraction": d["valid_fraction"]}
                                 for c, d in self.depth.items()})

    def to_dict(self) -> dict:
        return {"version": STATS_VERSION, "source": self.source, "fingerprint": self.fingerprint,
                "n_episodes": self.n_episodes, "n_steps": self.n_steps, "depth_mode": self.depth_mode,
                "percentiles": list(self.percentiles), "action": self.action.to_dict(),
                "proprio": self.proprio.to_dict(), "depth": self.depth}

    @classmethod
    def from_dict(cls, d: Mapping) -> DatasetStats:
        try:
            return cls(action=VectorStats.from_dict(d["action"]), proprio=VectorStats.from_dict(d["proprio"]),
                       depth={c: dict(v) for c, v in d.get("depth", {}).items()}, n_episodes=int(d["n_episodes"]),
                       n_steps=int(d["n_steps"]), depth_mode=d.get("depth_mode", "log"),
                       percentiles=tuple(d.get("percentiles", (2.0, 98.0))), fingerprint=d.get("fingerprint"),
                       source=d.get("source"))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not a sawam dataset statistics dict ({type(e).__name__}: {e})") from e

    def save(self, path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path) -> DatasetStats:
        try:
            return cls.from_dict(read_json(path))
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from e


class _Moments:
    """Streaming min/max/mean/M2 (Chan's parallel update) and a reservoir sample for quantiles."""

    def __init__(self, name: str, reservoir: int, seed: int) -> None:
        self.name, self.k, self.rng = name, reservoir, np.random.default_rng(seed)
        self.n, self.mean, self.m2, self.lo, self.hi, self.buf, self.fill = 0, None, None, None, None, None, 0

    def update(self, x: np.ndarray, where: str) -> None:
        x = np.asarray(x, np.float64).reshape(len(x), -1)
        if not np.isfinite(x).all():
            steps = np.unique(np.nonzero(~np.isfinite(x))[0])[:5].tolist()
            raise ValueError(f"{where}: {self.name} has NaN/inf at steps {steps}")
        if self.mean is None:
            d = x.shape[1]
            self.mean, self.m2 = np.zeros(d), np.zeros(d)
            self.lo, self.hi = np.full(d, np.inf), np.full(d, -np.inf)
            self.buf = np.empty((self.k, d))
        elif x.shape[1] != self.mean.shape[0]:
            raise ValueError(f"{where}: {self.name} has {x.shape[1]} dims, earlier episodes {self.mean.shape[0]}")
        m = len(x)
        if m == 0:
            return
        mb = x.mean(0)
        m2b = ((x - mb) ** 2).sum(0)
        delta, total = mb - self.mean, self.n + m
        self.mean = self.mean + delta * (m / total)
        self.m2 = self.m2 + m2b + delta ** 2 * (self.n * m / total)
        self.lo, self.hi = np.minimum(self.lo, x.min(0)), np.maximum(self.hi, x.max(0))
        take = min(self.k - self.fill, m)  # fill the reservoir, then replace with probability k / (seen + 1)
        self.buf[self.fill:self.fill + take] = x[:take]
        self.fill += take
        rest = x[take:]
        if len(rest):
            seen = self.n + take
            j = self.rng.integers(0, seen + np.arange(1, len(rest) + 1))
            keep = j < self.k
            self.buf[j[keep]] = rest[keep]  # numpy keeps the last write to an index: sequential semantics
        self.n = total

    def result(self) -> VectorStats:
        if not self.n:
            raise ValueError(f"{self.name}: no steps")
        q = np.quantile(self.buf[:self.fill], [0.01, 0.99], axis=0)
        return VectorStats(self.lo.tolist(), self.hi.tolist(), self.mean.tolist(),
                           np.sqrt(np.maximum(self.m2 / self.n, 0.0)).tolist(), q[0].tolist(), q[1].tolist(), self.n)


def _numeric_episode(source: EpisodeSource, i: int) -> Episode:
    return source.episode(i, rgb=False)  # depth and vectors only: readers skip decoding images


def compute_stats(source: EpisodeSource, depth_mode: str = "log", *, percentiles: tuple[float, float] = (2.0, 98.0),
                  reservoir: int = QUANTILE_RESERVOIR, seed: int = 0) -> DatasetStats:
    """One streaming pass over ``source``; see the module docstring for the accuracy of each number."""
    if len(source) == 0:
        raise ValueError(f"{source.path}: the dataset has no episodes")
    verify = getattr(source, "verify_files", None)
    if callable(verify):  # LeRobot: every referenced video exists and holds its frames (packets, no decoding)
        verify()
    acts, prop = _Moments("actions", reservoir, seed), _Moments("proprio", reservoir, seed + 1)
    hists: dict[str, DepthHistogram] = {}
    pix: dict[str, list] = {}  # camera -> [pixels, min, max]
    steps = 0
    for i in range(len(source)):
        ep = _numeric_episode(source, i)
        where = f"{source.path}: episode {i}"
        acts.update(ep.actions, where)
        prop.update(ep.proprio, where)
        steps += ep.length
        for cam, d in ep.depth.items():
            h = hists.setdefault(cam, DepthHistogram())
            h.update(d)
            acc = pix.setdefault(cam, [0, math.inf, -math.inf])
            acc[0] += int(d.size)
            ok = d[valid_mask(d)]
            if ok.size:
                acc[1], acc[2] = min(acc[1], float(ok.min())), max(acc[2], float(ok.max()))
    depth = {}
    for cam, h in hists.items():
        if h.total == 0:
            raise ValueError(f"{source.path}: camera {cam!r} has no valid depth pixels (all 0, negative, NaN or inf)")
        depth[cam] = {"p_lo": h.percentile(percentiles[0]), "p_hi": h.percentile(percentiles[1]),
                      "min": pix[cam][1], "max": pix[cam][2], "valid_pixels": h.total, "pixels": pix[cam][0],
                      "valid_fraction": h.total / max(pix[cam][0], 1)}
    return DatasetStats(action=acts.result(), proprio=prop.result(), depth=depth, n_episodes=len(source),
                        n_steps=steps, depth_mode=depth_mode, percentiles=tuple(map(float, percentiles)),
                        source=str(source.path))


def stats_path(dataset_path) -> Path:
    """Where the statistics JSON of a dataset lives (LeRobot folder or HDF5 file)."""
    p = Path(dataset_path)
    return p / SAWAM_STATS_PATH if p.is_dir() else p.with_name(p.name + HDF5_STATS_SUFFIX)


def dataset_fingerprint(dataset_path) -> str:
    """Hash of (relative path, size, mtime) of the dataset's files; the stats JSON itself is excluded."""
    p = Path(dataset_path)
    if p.is_dir():
        files = [f for f in sorted(p.rglob("*")) if f.is_file() and not f.name.startswith(".")
                 and STAGING_DIR not in f.parts and f.relative_to(p).as_posix() != SAWAM_STATS_PATH]
    elif p.is_file():
        files = [p]
    else:
        raise FileNotFoundError(f"{p}: no such dataset")
    h = hashlib.sha256()
    for f in files:
        st = f.stat()
        rel = f.relative_to(p).as_posix() if p.is_dir() else f.name
        h.update(f"{rel}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:20]


def cached_stats(source: EpisodeSource, *, depth_mode: str = "log") -> DatasetStats | None:
    """The saved statistics of ``source`` when they are up to date (fingerprint, every depth camera), else
    None. Cheap: reads the JSON and stats the dataset's files."""
    path, fp = stats_path(source.path), dataset_fingerprint(source.path)
    if not path.is_file():
        return None
    try:
        st = DatasetStats.load(path)
    except ValueError as e:
        warnings.warn(f"{e}; recomputing", stacklevel=3)
        return None
    need = set(getattr(source, "depth_cameras", ()))
    if st.fingerprint != fp or not need <= set(st.depth):
        return None
    st.depth_mode = depth_mode
    return st


def load_or_compute_stats(source: EpisodeSource, *, depth_mode: str = "log", recompute: bool = False,
                          save: bool = True) -> DatasetStats:
    """Cached statistics of ``source``, recomputed if missing, stale (fingerprint) or lacking a camera."""
    st = None if recompute else cached_stats(source, depth_mode=depth_mode)
    if st is not None:
        return st
    path, fp = stats_path(source.path), dataset_fingerprint(source.path)
    st = compute_stats(source, depth_mode)
    st.fingerprint = fp
    if save:
        try:
            st.save(path)
        except OSError as e:
            warnings.warn(f"{path}: could not save dataset statistics ({e})", stacklevel=2)
    return st
