"""Building a training run from its config: one path for ``sawam train``, ``sawam demo`` and ``sawam ablate``.

    spec = RunSpec(cfg, data="data/lift", run_dir=Path("runs/lift"), latent_cache="cache/lift")
    run = build_run(spec)            # data + statistics -> policy -> run files -> latent cache -> datasets -> Trainer
    run.trainer.fit()

The steps, each usable alone:

    load_data(path, cfg, info)         the episodes and their statistics (rank 0 computes or validates them first)
    new_policy(cfg, stats)             fresh weights; normalisation and depth codec fitted on the data
    init_config(dir, overrides)        ``--init``: the saved policy's config plus the overrides a trained
    init_policy(dir, cfg)                policy can take (anything else is refused, naming it)
    resumed_policy(run_dir, cfg, ...)  ``--resume``: the run's own normalisation and depth codec
    with_config(policy, cfg)           the same weights under a config that differs only in RECONFIGURABLE fields
    open_cache(path, source, policy)   a latent cache, opened (refused when stale) or, if asked, built
    training_sets(cfg, source, cache)  the train / validation TrainingDatasets

One config per run: the :class:`~sawam.train.loop.Trainer` reads ``policy.cfg``; the run's ``config.json``
and ``policy/config.json`` are both ``policy.cfg``.
"""
from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..config import RECONFIGURABLE, SAWAMConfig
from ..data.latent_cache import LatentCache
from ..data.samples import TrainingDataset, collate
from ..data.stats import DatasetStats, cached_stats, load_or_compute_stats, stats_path
from ..depth_fit import depth_codec_for
from ..devices import encode_dtype
from ..formats.dataset import open_dataset
from ..formats.episode import EpisodeSource
from ..io import read_json, write_json
from ..names import close_match_hint
from ..policy import SAWAMPolicy, require_policy_folder
from . import checkpoint as ckpt
from . import run as run_state
from .distributed import DistInfo, Parallel, barrier
from .loop import TRAINER_STATE, Trainer

# what a trained policy's config may change without touching its weights, tokenizer, layout, text encoder or
# normalisation: a field equal to one of these or under one ending in "." (the depth fill rule re-derives the
# codec from the same bounds)


@dataclass(frozen=True)
class RunSpec:
    """What a run is built from. ``cfg`` is the run's whole config (a new run: preset + overrides; a resume:
    the run's config + overrides; ``--init``: :func:`init_config`). ``init``: a saved policy folder to start
    from; ``resume``: the verified checkpoint to continue from (None: a new run); ``latent_cache``: a cache
    folder to train from, built with ``cache_draws`` augmented draws per frame when absent or stale
    (None: open only, refused when absent or stale); ``text_cache``: instruction embeddings (default: the
    cache's)."""

    cfg: SAWAMConfig
    data: str | Path
    run_dir: Path
    init: str | Path | None = None
    resume: ckpt.ResumePoint | None = None
    allow_other_data: bool = False
    latent_cache: str | Path | None = None
    cache_draws: int | None = None
    text_cache: str | Path | None = None
    progress: bool = True
    allow_resize: bool = False  # train on images of another size than policy.image_size (resized); else refused

    def __post_init__(self) -> None:
        if self.init is not None and self.resume is not None:
            raise ValueError("a run starts from --init or resumes from its checkpoint, not both")
        if self.resume is not None and self.resume.found is None:
            raise ValueError(f"{self.run_dir}: resume from a ResumePoint without a verified checkpoint")


@dataclass
class Run:
    """A built run: ``trainer.fit()`` trains it. ``same_data``: False when a resume continues on other data
    (``allow_other_data``) under the run's normalisation."""

    spec: RunSpec
    source: EpisodeSource
    stats: DatasetStats
    policy: SAWAMPolicy
    cache: LatentCache | None
    train_set: TrainingDataset
    val_set: TrainingDataset | None
    trainer: Trainer
    same_data: bool = True


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


# ---------------------------------------------------------------- config
def _leaves(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_diff(old: SAWAMConfig, new: SAWAMConfig) -> dict[str, tuple[Any, Any]]:
    """The dotted fields whose values differ between two configs, sorted: field -> (old value, new value)."""
    a, b = _leaves(old.to_dict()), _leaves(new.to_dict())
    return {k: (a.get(k), b.get(k)) for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k)}


def config_changes(old: SAWAMConfig, new: SAWAMConfig) -> list[str]:
    """The dotted fields whose values differ between two configs, sorted."""
    return list(config_diff(old, new))


def reconfigurable(field: str) -> bool:
    return any(field == r or (r.endswith(".") and field.startswith(r)) for r in RECONFIGURABLE)


def _refusal(where: str, fields: Iterable[str], keys: Iterable[str] | None = None) -> ValueError:
    fields = sorted(fields)
    what = f"--set {', '.join(sorted(keys))} would change" if keys else "the config changes"
    return ValueError(f"{where}: {what} {', '.join(fields)} of the saved policy, which its weights, tokenizer, "
                      f"layout, text encoder or normalisation were trained with; a trained policy can change only "
                      f"{', '.join(f'{r}*' if r.endswith('.') else r for r in RECONFIGURABLE)}. Drop "
                      f"{'them' if len(fields) > 1 else 'it'}, or train a new run without --init")


def init_config(init_dir: str | Path, overrides: Mapping[str, Any] | None = None) -> SAWAMConfig:
    """The config of a run that starts from the saved policy ``init_dir``: its own config with every override
    applied; an override of a field outside :data:`RECONFIGURABLE` (its architecture, layout, tokenizer, text
    encoder, ...) that changes its value is refused with a ValueError naming the overrides and the fields."""
    path = require_policy_folder(init_dir, "--init") / "config.json"
    base = SAWAMConfig.from_dict(read_json(path))
    overrides = dict(overrides or {})
    cfg = base.replace(**overrides) if overrides else base
    refused = [f for f in config_changes(base, cfg) if not reconfigurable(f)]
    if refused:
        keys = [k for k in overrides if any(f == k or f.startswith(k + ".") for f in refused)]
        raise _refusal(f"--init {init_dir}", refused, keys)
    return cfg


def with_config(policy: SAWAMPolicy, cfg: SAWAMConfig, where: str = "policy") -> SAWAMPolicy:
    """``policy``'s weights, tokenizer, normalisation, text embeddings and depth codec bounds under ``cfg``,
    which may differ from ``policy.cfg`` only in :data:`RECONFIGURABLE` fields (else a ValueError naming the
    others). The modules are shared, not copied."""
    refused = [f for f in config_changes(policy.cfg, cfg) if not reconfigurable(f)]
    if refused:
        raise _refusal(where, refused)
    codec = depth_codec_for(cfg, policy.codec) if policy.codec is not None else None
    return policy.reconfigured(cfg, codec)


# ---------------------------------------------------------------- data and policy
def load_data(data: str | Path, cfg: SAWAMConfig, info: DistInfo | None = None) -> tuple[EpisodeSource, DatasetStats]:
    """The dataset and its statistics: computed (one pass over every depth frame) and saved next to the
    dataset on a first single-process run. Under torchrun every rank reads the saved ones, and when they are
    missing or stale all ranks refuse at once (RuntimeError: run ``sawam stats DATA`` first), rather than
    wait in a barrier, under the process group's watchdog, while rank 0 computes them."""
    info = info or DistInfo()
    source = open_dataset(data)
    if not info.enabled:
        return source, load_or_compute_stats(source, depth_mode=cfg.policy.depth_mode)
    stats = cached_stats(source, depth_mode=cfg.policy.depth_mode)
    if stats is None:
        raise RuntimeError(f"{data}: no up-to-date dataset statistics at {stats_path(data)} (missing, or the "
                           f"dataset changed since). Under torchrun they are not computed (one pass over every "
                           f"depth frame, while the other ranks would wait): run `sawam stats {data}` first, once")
    return source, stats


def check_frames(source: EpisodeSource, cfg: SAWAMConfig, data: str | Path, allow_resize: bool = False) -> None:
    """Refuse data that lacks a camera of ``policy.cameras`` (naming it, a close match and the data's cameras), or
    whose images (first frame of episode 0) are not ``policy.image_size``: training would resize every one
    (ValueError naming both sizes and the opt-in ``allow_resize``)."""
    if not len(source):
        return
    rgb = source.frame(0, 0).rgb
    missing = [c for c in cfg.policy.cameras if c not in rgb]
    if missing:
        raise ValueError(f"{data} has no camera {missing[0]!r}{close_match_hint(missing[0], rgb)}; its cameras: "
                         f"{', '.join(rgb)} (policy.cameras is {list(cfg.policy.cameras)}; --set "
                         f"'policy.cameras={json.dumps(list(rgb))}' trains on them)")
    want = tuple(cfg.policy.image_size)
    other = {c: tuple(rgb[c].shape[:2]) for c in cfg.policy.cameras if tuple(rgb[c].shape[:2]) != want}
    if other and not allow_resize:
        sizes = ", ".join(f"{c} {h}x{w}" for c, (h, w) in other.items())
        raise ValueError(f"{data}: images are {sizes} px, the config's policy.image_size is {want[0]}x{want[1]}: "
                         "collect the data at that size, train at the data's size (--set policy.image_size=[H, W]) "
                         "or pass --allow-resize to train on resized images")


def new_policy(cfg: SAWAMConfig, stats: DatasetStats, info: DistInfo | None = None) -> SAWAMPolicy:
    """A policy of ``cfg`` with fresh weights, the data's min-max normalisation and its depth codec. Under FSDP
    (torchrun) the DiT is built on ``meta`` and rank 0 alone reads its weights (rank-0 loading: the Trainer's
    sharding fills every rank's shards from rank 0)."""
    info = info or DistInfo()
    deferred = info.rank if Parallel.from_config(cfg.train, info).rank0_loading else None
    return SAWAMPolicy.build(cfg, normalization=stats.normalization(), codec=depth_codec_for(cfg, stats),
                             deferred_rank=deferred)


def init_policy(init_dir: str | Path, cfg: SAWAMConfig) -> SAWAMPolicy:
    """The saved policy ``init_dir`` under ``cfg`` (:func:`init_config`)."""
    return with_config(SAWAMPolicy.from_pretrained(init_dir), cfg, where=f"--init {init_dir}")


def resumed_policy(run_dir: Path, cfg: SAWAMConfig, stats: DatasetStats, data: str | Path,
                   allow_other_data: bool = False) -> tuple[SAWAMPolicy, bool]:
    """The policy a resume rebuilds (its weights come from the checkpoint) under the run's normalisation and
    depth codec, and whether ``data`` is the run's own (else :class:`~sawam.train.run.DatasetMismatch`, or
    False with ``allow_other_data``)."""
    same = run_state.check_dataset(run_dir, stats, data, allow_other_data)
    norm, codec = run_state.run_normalization(run_dir, cfg)
    return SAWAMPolicy.build(cfg, normalization=norm, codec=codec), same


def _policy(spec: RunSpec, stats: DatasetStats, info: DistInfo) -> tuple[SAWAMPolicy, bool]:
    if spec.resume is not None:
        return resumed_policy(spec.run_dir, spec.cfg, stats, spec.data, spec.allow_other_data)
    if spec.init is not None:
        return init_policy(spec.init, spec.cfg), True
    return new_policy(spec.cfg, stats, info), True


def _write_run_files(spec: RunSpec, policy: SAWAMPolicy, stats: DatasetStats, same_data: bool,
                     log: Callable[[str], None]) -> None:
    """Rank 0, before training: a new run's config, statistics, dataset record, normalisation and codec; a
    resume's config (the run's, plus any override) and, on other data, the dataset record's note."""
    run = spec.run_dir
    if spec.resume is None:
        run_state.prepare_run(run, policy, stats)
        return
    write_json(run / "config.json", policy.cfg.to_dict())
    if not same_data:
        run_state.note_other_data(run, stats, spec.data, spec.resume.step)
        log(f"--allow-other-data: continuing {run} on {spec.data} under the run's normalisation and depth codec")


# ---------------------------------------------------------------- cache and datasets
def open_cache(path: str | Path | None, source: EpisodeSource, policy: SAWAMPolicy, *, draws: int | None = None,
               device: torch.device | str = "cpu", progress: bool = True, log: Callable[[str], None] = _stderr
               ) -> LatentCache | None:
    """The latent cache at ``path`` for ``policy`` trained on ``device`` (None without a path). Absent, stale
    or encoded in another precision than :func:`~sawam.devices.encode_dtype` of ``device``: refused (FileNotFoundError / ValueError naming
    the difference), or with ``draws`` rebuilt there with that many augmented draws per frame (seeded by
    ``policy.cfg.seed``, stored float32)."""
    if path is None:
        return None
    cfg, encode = policy.cfg, encode_dtype(device)
    try:
        return LatentCache.open(path, source=source, tokenizer=policy.tokenizer, codec=policy.codec, cfg=cfg,
                                encode_dtype=encode)
    except (FileNotFoundError, ValueError):
        if draws is None:
            raise
    log(f"encoding the dataset into a latent cache ({draws} augmented draws per frame)")
    return LatentCache.build(source, policy.tokenizer, policy.codec, cfg,
                             path, n_draws=draws, seed=cfg.seed, encode_dtype=encode,
                             progress=progress)


def training_sets(cfg: SAWAMConfig, source: EpisodeSource, cache: LatentCache | None = None
                  ) -> tuple[TrainingDataset, TrainingDataset | None]:
    """The training samples (augmented per ``train.augment``, from ``cache`` when given) and the held-out
    validation samples (None when ``train.val_fraction`` is 0); episodes split by ``seed``."""
    t = cfg.train
    train = TrainingDataset(source, cfg, augment=t.augment, split="train", latent_cache=cache, seed=cfg.seed,
                            val_fraction=t.val_fraction)
    val = TrainingDataset(source, cfg, augment=False, split="val", seed=cfg.seed, val_fraction=t.val_fraction) \
        if t.val_fraction > 0 else None
    return train, val


# ---------------------------------------------------------------- the run
def build_run(spec: RunSpec, info: DistInfo | None = None, *, before_write: Callable[[], None] | None = None,
              log: Callable[[str], None] = _stderr) -> Run:
    """Build the run ``spec`` describes, resumed when ``spec.resume`` is given. ``before_write`` runs on rank 0
    just before the run files are written (``sawam train``'s restart / reuse bookkeeping). Every rank builds the
    same policy and datasets; only rank 0 writes."""
    info = info or DistInfo()
    if spec.cache_draws is not None and info.world > 1:
        raise ValueError("training does not build its latent cache under torchrun: build it first with sawam cache "
                         "(sharded over the GPUs: torchrun --nproc_per_node N -m sawam.cli cache ...)")
    source, stats = load_data(spec.data, spec.cfg, info)
    check_frames(source, spec.cfg, spec.data, spec.allow_resize)
    policy, same = _policy(spec, stats, info)
    if info.is_main:
        if before_write is not None:
            before_write()
        _write_run_files(spec, policy, stats, same, log)
    barrier(info)
    cache = open_cache(spec.latent_cache, source, policy, draws=spec.cache_draws, device=info.device,
                       progress=spec.progress, log=log)
    policy.use_text_embeddings(spec.text_cache or (cache.text_embeddings_path if cache else None),
                               require=sorted(set(cache.instructions)) if cache else ())
    train_set, val_set = training_sets(policy.cfg, source, cache)
    trainer = Trainer(policy, train_set, val_set, spec.run_dir, collate, info, progress=spec.progress)
    if spec.resume is not None:
        trainer.resume(spec.resume)
    return Run(spec, source, stats, policy, cache, train_set, val_set, trainer, same)


def resume_point(run_dir: str | Path) -> ckpt.ResumePoint | None:
    """For a caller that continues a run whenever it can (``sawam demo``): the newest verified checkpoint,
    None when the run has none; :class:`~sawam.train.checkpoint.ResumeRefused` when it has checkpoints but
    none verifies (starting over would silently lose them)."""
    point = ckpt.find_resume_point(run_dir, TRAINER_STATE)
    if point.found is None and point.refused:
        raise ckpt.resume_refused(run_dir, point, "move them away to start over from step 0")
    return point if point.found is not None else None


__all__ = ["RECONFIGURABLE", "Run", "RunSpec", "build_run", "check_frames", "config_changes", "config_diff", "init_config",
           "init_policy",
           "load_data", "new_policy", "open_cache", "reconfigurable", "resume_point", "resumed_policy",
           "training_sets", "with_config"]
