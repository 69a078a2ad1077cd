"""Training samples for a :class:`~sawam.layout.LatentLayout`, the map-style dataset and its collate.

A sample is one step ``t`` of one episode of ``T`` steps (every step is a sample), with ``H`` =
``cfg.policy.action_horizon`` (Cosmos-Policy's conventions):

    future index     t' = min(t + H, T - 1)
    actions          a_t .. a_{t+H-1}; steps past the episode end repeat a_{T-1}, ``action_is_pad`` True there
    value            V(s_t') = 2 * gamma^(T-1-t') * R - 1, R = 1 on success else 0 (gamma 0.99): in [-1, 1],
                     failures are -1 everywhere
    proprio          q_t; future_proprio q_t'; images at t and t'; the episode's instruction

Keys and shapes (``sawam.batch``); one unbatched sample / a batch of ``B`` from :func:`collate`::

    rgb, future_rgb        {camera: 3,H,W uint8}             -> {camera: B,3,H,W uint8}
    depth, future_depth    {camera: H,W float32 metres}      -> {camera: B,H,W float32}  (with depth)
    proprio, future_proprio  P float32                       -> B,P
    actions                H,D float32 (dataset units)       -> B,H,D
    action_is_pad          H bool                            -> B,H
    value                  () float32                        -> B
    instruction            str                               -> list of B str
    latents                C,T,h,w float32 (cache only, replaces the four image keys) -> B,C,T,h,w
    episode, step          int (extras for bookkeeping)      -> B int64

Checks: each sample's current and future step is read as a :class:`~sawam.formats.episode.Frame` and checked
as an :class:`~sawam.observation.Observation` against the config (:func:`frame_observation`: its cameras, RGB
H,W,3 uint8, float metric depth of the RGB's size where it uses depth (holes allowed, as at inference), proprio of
``cfg.policy.proprio_dim``), so a bad frame fails naming the dataset, episode, step and camera / field.

Resolution: :func:`build_sample` returns images at the EPISODE's resolution; :class:`TrainingDataset`
resizes them to ``cfg.policy.image_size`` (random augmentation crop, or the test-time 90% centre crop
without augmentation), so a collated batch is already at the model's size and the policy resizes nothing.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from .. import batch as K
from ..formats.episode import Episode, EpisodeSource, Frame
from ..images import apply_depth, apply_rgb
from ..observation import Observation
from ..protocols import PolicyMetadata
from .augment import AugmentParams, draw_params, seeded_generator

GAMMA = 0.99
IMAGE_KEYS = (K.RGB, K.DEPTH, K.FUTURE_RGB, K.FUTURE_DEPTH)


# ---------------------------------------------------------------------------------------------- targets
def future_index(t: int, length: int, horizon: int) -> int:
    return min(t + horizon, length - 1)


def value_target(t_future: int, length: int, success: bool, gamma: float = GAMMA) -> float:
    """Rescaled Monte-Carlo return of the sparse terminal reward at step ``t_future``, in [-1, 1]."""
    return 2.0 * (gamma ** (length - 1 - t_future)) * float(bool(success)) - 1.0


def action_chunk(actions: np.ndarray, t: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``actions T,D`` -> chunk ``H,D`` from step ``t`` (the last action repeated past the end), pad ``H`` bool."""
    idx = np.arange(t, t + horizon)
    pad = idx >= len(actions)
    return np.asarray(actions[np.minimum(idx, len(actions) - 1)], dtype=np.float32), pad


def build_vectors(actions: np.ndarray, proprio: np.ndarray, success: bool, instruction: str, t: int,
                  horizon: int) -> dict[str, Any]:
    """The non-image part of a sample from per-episode arrays ``actions T,D`` and ``proprio T,P``."""
    T = len(actions)
    if not 0 <= t < T:
        raise IndexError(f"step {t} is outside the episode (0..{T - 1})")
    tf = future_index(t, T, horizon)
    chunk, pad = action_chunk(actions, t, horizon)
    return {K.PROPRIO: torch.from_numpy(np.asarray(proprio[t], dtype=np.float32).copy()),
            K.FUTURE_PROPRIO: torch.from_numpy(np.asarray(proprio[tf], dtype=np.float32).copy()),
            K.ACTIONS: torch.from_numpy(chunk), K.ACTION_IS_PAD: torch.from_numpy(pad),
            K.VALUE: torch.tensor(value_target(tf, T, success), dtype=torch.float32),
            K.INSTRUCTION: instruction, "step": t}


def build_sample(ep: Episode, t: int, cfg, *, where: str = "episode") -> dict[str, Any]:
    """One unbatched training sample (module docstring), images at the episode's resolution; ``where`` names
    the episode in errors."""
    return _sample(ep, ep.frame, t, cfg, where)


def frame_metadata(cfg) -> PolicyMetadata:
    """What a sample's frames are checked against: ``cfg.policy``'s cameras, depth and proprio width."""
    pc = cfg.policy
    return PolicyMetadata(cameras=tuple(pc.cameras), image_size=tuple(pc.image_size), action_dim=pc.action_dim,
                          proprio_dim=pc.proprio_dim, action_horizon=pc.action_horizon, n_exec=pc.n_exec,
                          with_depth=pc.with_depth, action_space=pc.action_space, uses_instruction=True)


def frame_observation(frame: Frame, instruction: str, meta: PolicyMetadata, where: str) -> Observation:
    """``frame`` as a checked :class:`Observation` of batch 1 (views, no copy of a contiguous image): exactly
    ``meta``'s cameras, RGB ``1,H,W,3`` uint8, depth ``1,H,W`` float metres (when ``meta.with_depth``; 0 / NaN /
    inf are holes, as at inference, where the codec fills them: a frame without any measurement is kept), proprio ``1,P`` finite of ``meta.proprio_dim``; any size (samples are resized later).
    Errors (:class:`~sawam.observation.ObservationError`) start with ``where`` (dataset, episode, step)."""
    obs = Observation.from_mapping({K.RGB: {c: v[None] for c, v in frame.rgb.items()},
                                    K.DEPTH: {c: v[None] for c, v in frame.depth.items()},
                                    K.PROPRIO: np.asarray(frame.proprio)[None], K.INSTRUCTION: instruction},
                                   meta=meta, resize=True, where=where)
    return obs


def _sample(ep: Episode, frame_at: Callable[[int], Frame], t: int, cfg, where: str) -> dict[str, Any]:
    """The sample at step ``t``: vectors from ``ep`` (its images are not read), images of ``frame_at(t)`` and
    ``frame_at(t')`` checked by :func:`frame_observation` (errors name ``where`` and the step)."""
    pc, meta = cfg.policy, frame_metadata(cfg)
    out = build_vectors(ep.actions, ep.proprio, ep.success, ep.instruction, t, pc.action_horizon)
    tf = future_index(t, ep.length, pc.action_horizon)
    for key, dkey, step in ((K.RGB, K.DEPTH, t), (K.FUTURE_RGB, K.FUTURE_DEPTH, tf)):
        obs = frame_observation(frame_at(step), ep.instruction, meta, f"{where} step {step}: frame")
        out[key] = {c: torch.from_numpy(np.ascontiguousarray(obs.rgb_chw(c)[0])) for c in pc.cameras}
        if pc.with_depth:
            out[dkey] = {c: torch.from_numpy(np.array(obs.depth[c][0], dtype=np.float32)) for c in pc.cameras}
    return out


def transform_views(rgb: Mapping[str, torch.Tensor], depth: Mapping[str, torch.Tensor],
                    params: AugmentParams, out_size: tuple[int, int]) -> tuple[dict, dict]:
    """Apply ONE geometric/colour draw to every camera: ``rgb {cam: [N,]3,H,W uint8}``, ``depth {cam: [N,]H,W}``
    -> the same at ``out_size``. Used by the dataset and the latent cache alike (identical pixels)."""
    return ({c: apply_rgb(x, params, out_size) for c, x in rgb.items()},
            {c: apply_depth(x, params, out_size) for c, x in depth.items()})


# ---------------------------------------------------------------------------------------------- index
class SampleIndex:
    """Flat sample id -> ``(episode, t)`` over the episodes of one split.

    The split is by episode: a seeded permutation puts ``round(val_fraction * n)`` episodes (at least one
    when ``val_fraction > 0`` and there are two or more) in ``val``, the rest in ``train``; ``"all"`` keeps
    every episode. Deterministic for a given ``(lengths, val_fraction, seed)``.
    """

    SPLITS = ("train", "val", "all")

    def __init__(self, lengths: Sequence[int], *, split: str = "train", val_fraction: float = 0.05, seed: int = 0):
        if split not in self.SPLITS:
            raise ValueError(f"split must be one of {self.SPLITS}, got {split!r}")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction}")
        self.lengths = np.asarray([int(n) for n in lengths], dtype=np.int64)
        n = len(self.lengths)
        n_val = 0 if val_fraction == 0 or n < 2 else min(n - 1, max(1, round(val_fraction * n)))
        perm = np.random.default_rng(seed).permutation(n)
        val = np.sort(perm[:n_val])
        chosen = {"all": np.arange(n), "val": val, "train": np.setdiff1d(np.arange(n), val)}[split]
        self.split, self.episodes = split, chosen.astype(np.int64)
        self._ends = np.cumsum(self.lengths[self.episodes])
        if len(self) == 0:
            why = ("a validation split needs 2 or more episodes (one stays for training)" if split == "val"
                   else "the dataset has no steps")
            raise ValueError(f"split {split!r} has no samples ({n} episode(s), val_fraction={val_fraction}): {why}; "
                             "train without validation: sawam train --set train.val_fraction=0 (Python: "
                             "val_fraction=0 or split='all'), or collect more episodes")

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def __getitem__(self, i: int) -> tuple[int, int]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range ({len(self)} samples)")
        i %= len(self)
        k = int(np.searchsorted(self._ends, i, side="right"))
        start = int(self._ends[k - 1]) if k else 0
        return int(self.episodes[k]), i - start


# ---------------------------------------------------------------------------------------------- dataset
class TrainingDataset(Dataset):
    """Map-style dataset of training samples (module docstring for keys and shapes).

    ``augment=True``: every ``__getitem__`` draws fresh augmentation parameters (one draw for all images of
    the sample) from a generator seeded by ``(seed, epoch, index)``, so results do not depend on the number
    of workers; call :meth:`set_epoch` each epoch for new draws. ``augment=False``: the test-time centre crop
    of ``crop_area`` (``1.0``: plain resize). With ``latent_cache`` (a :class:`~sawam.data.latent_cache.LatentCache`)
    samples carry ``latents`` instead of images and are read from the cache alone (no episode decoding);
    with augmentation one of the cache's draws is picked at random per sample.

    ``seed`` keys the episode split, the per-sample draws and, for ``get(i, draw=d)`` from pixels, the draws
    of a latent cache built with the same seed (``LatentCache.build(seed=...)``).

    Picklable for ``DataLoader(num_workers>0)``: the source must be (the readers open files lazily) and the
    cache reopens its memory maps in each worker.
    """

    def __init__(self, source: EpisodeSource, cfg, *, augment: bool, split: str = "train", latent_cache=None,
                 seed: int = 0, val_fraction: float = 0.05, crop_area: float = 0.9) -> None:
        self.source, self.cfg, self.augment, self.seed = source, cfg, bool(augment), int(seed)
        self.crop_area, self.epoch, self.cache = float(crop_area), 0, latent_cache
        lengths = list(source.lengths())
        self.index = SampleIndex(lengths, split=split, val_fraction=val_fraction, seed=seed)
        if latent_cache is not None:
            latent_cache.check_compatible(lengths, augment=self.augment, crop_area=self.crop_area, cfg=cfg)
        self._last: tuple[int, Episode] | None = None

    def __len__(self) -> int:
        return len(self.index)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_last": None}

    def _episode(self, e: int) -> Episode:
        """Episode ``e`` without images (``rgb=False``), kept while consecutive samples read it."""
        if self._last is None or self._last[0] != e:
            self._last = (e, self.source.episode(e, rgb=False))
        return self._last[1]

    def _pixel_sample(self, e: int, t: int) -> dict[str, Any]:
        """``build_sample`` through the source: the episode's arrays without images, and only the two frames
        the sample shows (``source.frame``: a reader that can decodes just those steps)."""
        return _sample(self._episode(e), lambda step: self.source.frame(e, step), t, self.cfg,
                       f"{self.source.path}: episode {e}")

    def params(self, episode: int, draw: int | None, generator: torch.Generator) -> AugmentParams:
        """The augmentation of a sample: fresh from ``generator``, or the cache's draw ``draw`` of ``episode``."""
        if not self.augment:
            return AugmentParams.center(self.crop_area)
        if draw is None:
            return draw_params(generator)
        return draw_params(seeded_generator(self.seed, episode, draw))

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.get(i)

    def get(self, i: int, *, draw: int | None = None) -> dict[str, Any]:
        """Sample ``i``; ``draw`` fixes the augmentation to draw ``draw`` of the latent cache (with a cache it
        selects the stored draw; without, it recomputes those exact parameters from pixels)."""
        e, t = self.index[i]
        gen = seeded_generator(self.seed, self.epoch, i)
        if self.cache is not None:
            n = self.cache.n_draws
            d = int(torch.randint(n, (1,), generator=gen)) if draw is None else int(draw)
            out = self.cache.vectors(e, t, self.cfg.policy.action_horizon)
            out[K.LATENTS] = self.cache.sequence(e, t, d)
        else:
            out = self._pixel_sample(e, t)
            p = self.params(e, draw, gen)
            size = tuple(self.cfg.policy.image_size)
            for rk, dk in ((K.RGB, K.DEPTH), (K.FUTURE_RGB, K.FUTURE_DEPTH)):
                out[rk], dep = transform_views(out[rk], out.get(dk, {}), p, size)
                if dk in out:
                    out[dk] = dep
        out["episode"] = e
        return out


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack unbatched samples into the batch contract of :mod:`sawam.batch` (module docstring)."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    first, out = samples[0], {}
    for key, val in first.items():
        vals = [s[key] for s in samples]
        if isinstance(val, Mapping):
            out[key] = {c: torch.stack([torch.as_tensor(v[c]) for v in vals]) for c in val}
        elif isinstance(val, str):
            out[key] = list(vals)
        elif isinstance(val, (int, np.integer)):
            out[key] = torch.tensor(vals, dtype=torch.int64)
        else:
            out[key] = torch.stack([torch.as_tensor(v) for v in vals])
    return out
