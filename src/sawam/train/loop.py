"""The training loop: one code path from one CPU to many GPUs (torchrun), resumable bit-exactly.

Data order is a pure function of the step: an endless stream of per-epoch permutations of the
training samples (seeded), step ``s`` takes stream positions ``[s*B, (s+1)*B)``, split into
``grad_accum`` micro-batches and then across ranks. Every sample's augmentation and diffusion noise
are seeded by its stream position. Resuming therefore needs only the step, the weights, the optimizer
and the RNG states, which every checkpoint holds.

Run directory::

    config.json  stats.json  normalization.json  depth_codec.json   (written before step 0)
    checkpoints/step-XXXXXXXX/   policy/ (the latest exported SAWAMPolicy)   tb/ (TensorBoard)   metrics.jsonl
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import SAWAMConfig
from ..io import write_json
from . import checkpoint as ckpt
from .distributed import (
    DistInfo,
    all_mean,
    barrier,
    full_state,
    init_distributed,
    load_full_state,
    no_sync,
    shutdown,
    wrap_model,
)
from .schedule import lr_factor

_MIX = 0x9E3779B97F4A7C15


def sample_seed(base: int, position: int) -> int:
    """A 63-bit seed per stream position (splitmix64 finaliser)."""
    z = (base * _MIX + position + 1) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return (z ^ (z >> 31)) >> 1


@dataclass(frozen=True)
class SampleStream:
    """Stream position -> (sample index, seed): concatenated seeded permutations of ``n`` samples."""

    n: int
    seed: int

    def __call__(self, position: int) -> tuple[int, int]:
        epoch, offset = divmod(position, self.n)
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        return int(perm[offset]), sample_seed(self.seed, position)

    def micro_batches(self, step: int, global_batch: int, accum: int, info: DistInfo) -> list[list[int]]:
        """This rank's stream positions for ``step``: ``accum`` lists of ``global_batch / accum / world``."""
        micro = global_batch // accum
        per_rank = micro // info.world
        start = step * global_batch
        return [list(range(start + m * micro + info.rank * per_rank, start + m * micro + (info.rank + 1) * per_rank))
                for m in range(accum)]


class StreamDataset(torch.utils.data.Dataset):
    """Stream position -> training sample (augmentation seeded by the position); for DataLoader workers."""

    def __init__(self, dataset, stream: SampleStream) -> None:
        self.dataset, self.stream = dataset, stream

    def __len__(self) -> int:
        return 2 ** 62

    def __getitem__(self, position: int) -> dict:
        index, seed = self.stream(position)
        self.dataset.set_epoch(position // self.stream.n)  # augmentation draws are keyed by (epoch, index)
        sample = self.dataset.get(index)
        sample["_seed"] = seed
        return sample


class _SeedCollate:
    """Collate samples and carry their noise seeds along as ``batch["_seed"]`` (picklable for workers)."""

    def __init__(self, collate) -> None:
        self.collate = collate

    def __call__(self, samples: list[dict]) -> dict:
        seeds = [s.pop("_seed") for s in samples]
        batch = self.collate(samples)
        batch["_seed"] = seeds
        return batch


class _StepBatches(torch.utils.data.Sampler):
    def __init__(self, stream: SampleStream, cfg: SAWAMConfig, info: DistInfo, start: int, stop: int) -> None:
        self.stream, self.cfg, self.info, self.start, self.stop = stream, cfg, info, start, stop

    def __iter__(self):
        t = self.cfg.train
        for step in range(self.start, self.stop):
            yield from self.stream.micro_batches(step, t.batch_size, t.grad_accum, self.info)

    def __len__(self) -> int:
        return (self.stop - self.start) * self.cfg.train.grad_accum


def _check_batch_split(cfg: SAWAMConfig, info: DistInfo) -> None:
    t = cfg.train
    if t.batch_size % (t.grad_accum * info.world):
        raise ValueError(f"train.batch_size {t.batch_size} must be divisible by grad_accum x world size "
                         f"({t.grad_accum} x {info.world})")


class Trainer:
    """Owns the policy, its optimizer and the run directory; ``fit()`` trains to ``cfg.train.max_steps``."""

    def __init__(self, cfg: SAWAMConfig, policy, train_set, val_set, run_dir: str | Path, collate,
                 info: DistInfo | None = None, progress: bool = True) -> None:
        self.cfg, self.policy, self.collate = cfg, policy, collate
        self.run_dir, self.info, self.progress = Path(run_dir), info or DistInfo(), progress
        _check_batch_split(cfg, self.info)
        self.train_set, self.val_set = train_set, val_set
        self.stream = SampleStream(len(train_set), cfg.seed)
        policy.to(self.info.device)
        if cfg.train.grad_checkpointing:
            policy.denoiser.dit.enable_gradient_checkpointing()
        self.model = wrap_model(policy.denoiser, self.info, cfg.train.strategy)
        t = cfg.train
        self.optimizer = torch.optim.AdamW([p for p in self.model.parameters() if p.requires_grad], lr=t.lr,
                                           betas=tuple(t.betas), eps=t.eps, weight_decay=t.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda s: lr_factor(s, t))
        self.step = 0
        self._tb = None

    # ------------------------------------------------------------------ state
    def resume(self, found: tuple[Path, dict] | None = None) -> bool:
        """Load the newest verified checkpoint of the run (or ``found``, a ``latest_checkpoint`` result the
        caller already verified); False when there is none."""
        found = found or ckpt.latest_checkpoint(self.run_dir)
        if found is None:
            return False
        model_state, optim_state, state = ckpt.load_checkpoint(*found)
        load_full_state(self.model, self.optimizer, model_state, optim_state, self.info)
        self.scheduler.load_state_dict(state["scheduler"])
        ckpt.set_rng_state(state["rng"][min(self.info.rank, len(state["rng"]) - 1)])
        self.step = int(state["step"])
        return True

    def save(self) -> None:
        model_state, optim_state = full_state(self.model, self.optimizer, self.info)
        rngs = [ckpt.rng_state()]
        if self.info.is_main:
            ckpt.save_checkpoint(self.run_dir, self.step, model_state, optim_state,
                                 {"step": self.step, "scheduler": self.scheduler.state_dict(), "rng": rngs},
                                 keep_last=self.cfg.train.keep_last)
            dit = {k[len("dit."):]: v for k, v in model_state.items() if k.startswith("dit.")}
            self.policy.save_pretrained(self.run_dir / "policy", dit_state=dit)
        barrier(self.info)

    # ------------------------------------------------------------------ loop
    def _loader(self, start: int, stop: int):
        workers = self.cfg.train.num_workers
        return torch.utils.data.DataLoader(
            StreamDataset(self.train_set, self.stream), batch_sampler=_StepBatches(self.stream, self.cfg, self.info,
                                                                                start, stop),
            collate_fn=_SeedCollate(self.collate), num_workers=workers, pin_memory=self.info.device.type == "cuda",
            persistent_workers=False, prefetch_factor=2 if workers else None)

    def _autocast(self):
        on_gpu = self.info.device.type == "cuda" and self.cfg.train.bf16
        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=on_gpu)

    def train_step(self, micro_batches: Sequence[dict]) -> dict[str, float]:
        self.model.train()
        accum, logs = len(micro_batches), []
        for i, batch in enumerate(micro_batches):
            seeds = batch.pop("_seed")
            with no_sync(self.model, i == accum - 1), self._autocast():
                loss, info = self.policy.compute_loss(batch, sample_seeds=seeds, denoiser=self.model)
                (loss / accum).backward()
            logs.append(info)
        clip = self.cfg.train.grad_clip
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), clip) if clip > 0 else torch.tensor(0.0)
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        out = {k: float(np.mean([d[k] for d in logs])) for k in logs[0]}
        out.update(grad_norm=float(grad_norm), lr=self.scheduler.get_last_lr()[0])
        return out

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Diffusion loss (fixed seeds) and action L1/MSE of sampled chunks on held-out samples."""
        if self.val_set is None or len(self.val_set) == 0:
            return {}
        t, n = self.cfg.train, len(self.val_set)
        per = max(1, t.batch_size // t.grad_accum // self.info.world)
        losses, l1, mse = [], [], []
        for b in range(t.val_batches):
            idx = [(b * per * self.info.world + self.info.rank * per + j) % n for j in range(per)]
            seeds = [sample_seed(self.cfg.seed + 1, i) for i in idx]
            batch = self.collate([self.val_set.get(i) for i in idx])
            with self._autocast():
                losses.append(self.policy.compute_loss(batch, sample_seeds=seeds)[0].item())
                pred = self.policy.predict_chunk(batch, seed=b, crop=False)["actions"]  # already centre-cropped
            target = torch.as_tensor(batch["actions"], device=pred.device)
            keep = ~torch.as_tensor(batch["action_is_pad"], device=pred.device)
            err = (pred - target)[keep]
            l1.append(err.abs().mean().item())
            mse.append(err.pow(2).mean().item())
        return {k: all_mean(float(np.mean(v)), self.info) for k, v in
                (("val_loss", losses), ("val_action_l1", l1), ("val_action_mse", mse))}

    def _log(self, metrics: dict[str, float]) -> None:
        if not self.info.is_main:
            return
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.run_dir / "tb"))
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                self._tb.add_scalar(k, v, self.step)
        with open(self.run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps({"step": self.step, **metrics}) + "\n")

    def fit(self, stop: int | None = None) -> dict[str, float]:
        t = self.cfg.train
        stop = min(stop or t.max_steps, t.max_steps)
        bar = None
        if self.progress and self.info.is_main:
            from tqdm import tqdm

            bar = tqdm(total=stop, initial=self.step, desc="train", dynamic_ncols=True)
        loader = iter(self._loader(self.step, stop))
        last = {}
        t0, samples0 = time.perf_counter(), 0
        while self.step < stop:
            micro = [next(loader) for _ in range(t.grad_accum)]
            last = self.train_step(micro)
            samples0 += t.batch_size
            last["samples_per_s"] = samples0 / max(time.perf_counter() - t0, 1e-9)
            if self.step % t.log_every == 0 or self.step == stop:
                self._log(last)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{last['loss']:.4f}", lr=f"{last['lr']:.2e}", sps=f"{last['samples_per_s']:.1f}")
            if self.step % t.val_every == 0 or self.step == stop:
                val = self.validate()
                if val:
                    self._log(val)
                    last.update(val)
            if self.step % t.checkpoint_every == 0 or self.step == stop:
                self.save()
        if bar is not None:
            bar.close()
        if self._tb is not None:
            self._tb.flush()
        return last


def prepare_run(cfg: SAWAMConfig, run_dir: str | Path, stats: Any, info: DistInfo) -> None:
    """Write the resolved config and the data statistics next to the outputs (rank 0)."""
    if not info.is_main:
        return
    run_dir = Path(run_dir)
    write_json(run_dir / "config.json", cfg.to_dict())
    stats.save(run_dir / "stats.json")
    norm = stats.normalization()
    write_json(run_dir / "normalization.json", norm.to_dict())
    if cfg.policy.with_depth:
        stats.depth_codec(cfg.policy.depth_mode).save(run_dir / "depth_codec.json")


__all__ = ["SampleStream", "StreamDataset", "Trainer", "init_distributed", "prepare_run", "sample_seed", "shutdown"]
