"""Training throughput: latent cache vs on-the-fly encoding, data-loader stalls, gradient checkpointing.

    .venv/bin/python benchmarks/bench_train.py [--batch 8] [--repeats 5] [--iters 4] [--workers 0,2] [--threads 1]

The real training step (``Trainer.train_step``: ``compute_loss`` with per-sample seeds, backward, gradient
clipping, AdamW, LR schedule) fed by the real loader (``Trainer._loader``: the step-keyed sampler,
``num_workers``, pinned memory on CUDA), tiny preset, on the synthetic RGB-D episodes of
benchmarks/bench_data.py (80x80, augmented crops to 64x64; the latent cache holds 2 augmentation draws).

* pixels vs cache, per loader worker count: samples/s of whole steps, and the share of each step spent
  waiting for the loader (``next(loader)``); and the loader alone (samples/s it can deliver).
* gradient checkpointing (cache, 0 workers): step time on vs off, and the activations autograd keeps for
  the backward (bytes of the tensors saved in the forward, counted once per storage; under checkpointing
  the block inputs the checkpoint holds are not included).

Cases run round-robin (``--repeats`` rounds of ``--iters`` steps each); medians, ratios from this run.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import common  # noqa: F401
import numpy as np
import torch
from bench_data import synthetic_source
from common import (
    build_policy,
    command_line,
    latent_batch,
    machine,
    machine_line,
    ms,
    parse_ints,
    set_threads,
    table,
    update_markdown,
    write_json,
)

from sawam import DepthCodec, preset
from sawam.data.latent_cache import LatentCache
from sawam.data.samples import TrainingDataset, collate
from sawam.perf import median
from sawam.train.loop import Trainer


class _Stream:
    """One endless loader iterator and its trainer; ``run(iters)`` -> (samples/s, data-wait share)."""

    def __init__(self, trainer: Trainer, batch: int, steps: int) -> None:
        self.trainer, self.batch = trainer, batch
        self.it = iter(trainer._loader(0, steps))

    def run(self, iters: int, train: bool = True) -> tuple[float, float]:
        wait = 0.0
        t0 = time.perf_counter()
        for _ in range(iters):
            t1 = time.perf_counter()
            micro = next(self.it)
            wait += time.perf_counter() - t1
            if train:
                self.trainer.train_step([micro])
        total = time.perf_counter() - t0
        return iters * self.batch / total, wait / total


def saved_activation_bytes(policy, batch: dict) -> int:
    """Bytes autograd saves for the backward during one ``compute_loss`` forward (unique storages)."""
    seen: dict[int, int] = {}

    def pack(t):
        try:
            st = t.untyped_storage()
            seen[st.data_ptr()] = st.nbytes()
        except (RuntimeError, NotImplementedError):
            pass
        return t

    policy.denoiser.train()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    loss.backward()
    policy.denoiser.zero_grad(set_to_none=True)
    params = {p.untyped_storage().data_ptr() for p in policy.parameters()}
    return sum(n for ptr, n in seen.items() if ptr not in params)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iters", type=int, default=4, help="training steps per timed repeat")
    ap.add_argument("--workers", default="0,2", help="loader worker counts to compare")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    set_threads(args.threads)
    info = machine()

    workers = parse_ints(args.workers)
    cfg = preset("tiny").replace(**{"train.batch_size": args.batch, "train.grad_accum": 1, "train.log_every": 10 ** 6})
    source = synthetic_source(cfg, args.episodes, args.steps)
    codec = DepthCodec.fit({c: np.concatenate([source.episode(i).depth[c] for i in range(len(source))])
                            for c in cfg.policy.cameras}, mode=cfg.policy.depth_mode)
    policy = build_policy(cfg)
    policy.codec = codec
    policy.text.cache.precompute([f"task {i}" for i in range(3)])
    total_steps = (args.repeats + 2) * args.iters + 4
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        cache = LatentCache.build(source, policy, cfg, Path(tmp) / "cache", n_draws=args.draws, progress=False)
        build_s = time.perf_counter() - t0
        streams = {}
        for w in workers:
            wcfg = cfg.replace(**{"train.num_workers": w})
            for kind, lc in (("pixels", None), ("cache", cache)):
                ds = TrainingDataset(source, wcfg, augment=True, split="all", latent_cache=lc)
                tr = Trainer(wcfg, policy, ds, None, Path(tmp) / f"run-{kind}-{w}", collate, progress=False)
                streams[(kind, w)] = _Stream(tr, args.batch, total_steps)
        for s in streams.values():  # warm-up (and start the workers)
            s.run(1)
        sps = {k: [] for k in streams}
        wait = {k: [] for k in streams}
        for r in range(args.repeats):
            keys = list(streams)
            keys = keys[r % len(keys):] + keys[:r % len(keys)]
            for k in keys:
                a, b = streams[k].run(args.iters)
                sps[k].append(a)
                wait[k].append(b)
        loader_only = {k: [streams[k].run(args.iters, train=False)[0] for _ in range(2)] for k in streams}

        # gradient checkpointing, same batch of cached latents, interleaved on / off
        lat = latent_batch(policy, args.batch)
        dit = policy.denoiser.dit
        tr = streams[("cache", workers[0])].trainer
        seeds = list(range(args.batch))

        def step(ckpt: bool):
            (dit.enable_gradient_checkpointing if ckpt else dit.disable_gradient_checkpointing)()
            b = dict(lat, _seed=seeds)
            tr.train_step([b])

        gc_times = {True: [], False: []}
        step(True), step(False)
        for r in range(args.repeats):
            for ckpt in ((True, False) if r % 2 == 0 else (False, True)):
                t1 = time.perf_counter()
                for _ in range(args.iters):
                    step(ckpt)
                gc_times[ckpt].append((time.perf_counter() - t1) / args.iters)
        dit.enable_gradient_checkpointing()
        saved_on = saved_activation_bytes(policy, dict(lat))
        dit.disable_gradient_checkpointing()
        saved_off = saved_activation_bytes(policy, dict(lat))

    med = {k: median(v) for k, v in sps.items()}
    rows = []
    for w in workers:
        px, ca = med[("pixels", w)], med[("cache", w)]
        rows.append([w, f"{px:.1f}", f"{ca:.1f}", f"{ca / px:.2f}x",
                     f"{median(wait[('pixels', w)]):.1%} / {median(wait[('cache', w)]):.1%}",
                     f"{median(loader_only[('pixels', w)]):.0f} / {median(loader_only[('cache', w)]):.0f}"])
    on, off = median(gc_times[True]), median(gc_times[False])
    body = "\n\n".join([
        f"Command: `{command_line()}`",
        f"Machine: {machine_line(info)}; {args.threads} torch thread(s), device {policy.device}.",
        f"Tiny preset ({len(policy.layout)} slots, {cfg.policy.image_size[0]}x{cfg.policy.image_size[1]}), batch "
        f"{args.batch}, {args.episodes}x{args.steps} synthetic steps at 80x80; latent cache build {build_s:.1f} s "
        f"({sum(source.lengths()) * args.draws / build_s:.0f} steps/s, {args.draws} draws). Medians over "
        f"{args.repeats} round-robin repeats of {args.iters} steps.",
        table(["loader workers", "pixels samples/s", "cache samples/s", "cache / pixels",
               "waiting for data (pixels / cache)", "loader alone, samples/s (pixels / cache)"], rows),
        table(["gradient checkpointing", "step ms (cache latents)", "saved activations MB"],
              [["off", ms(off), f"{saved_off / 1e6:.1f}"], ["on", ms(on), f"{saved_on / 1e6:.1f}"],
               ["on / off", f"{on / off:.2f}x", f"{saved_on / max(saved_off, 1):.2f}x"]]),
    ])
    print(body)
    if not args.no_write:
        write_json("train", {"machine": info, "command": command_line(), "samples_per_s": {f"{k[0]}-{k[1]}": v for k, v in sps.items()},
                             "data_wait": {f"{k[0]}-{k[1]}": v for k, v in wait.items()},
                             "loader_only": {f"{k[0]}-{k[1]}": v for k, v in loader_only.items()},
                             "grad_ckpt_s": {"on": gc_times[True], "off": gc_times[False]},
                             "saved_bytes": {"on": saved_on, "off": saved_off}, "cache_build_s": build_s})
        update_markdown("train", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
