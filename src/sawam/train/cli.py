"""``sawam train`` and ``sawam train-tokenizer``.

    sawam train --preset tiny --data DATASET --output-dir runs/lift [--set train.max_steps=2000 ...]
                [--latent-cache DIR] [--init POLICY_DIR] [--dry-run] [--device cuda]
    sawam train --resume runs/lift --data DATASET            (continue exactly, with the run's own config)
    torchrun --nproc_per_node 8 -m sawam.cli train ...        (same command, DDP / FSDP)
    sawam train-tokenizer --data DATASET --out DIR [--steps 3000] [--base-dim 8] [--image-size 64]
"""
from __future__ import annotations

import json
from pathlib import Path


def _resolve_config(args):
    from ..cli import _parse_overrides
    from ..config import SAWAMConfig, preset
    from ..io import read_json

    saved = Path(args.run) / "config.json"
    if args.resume:
        if not saved.is_file():
            raise FileNotFoundError(f"--resume {args.run}: no run there ({saved} is missing)")
        cfg = SAWAMConfig.from_dict(read_json(saved))
    else:
        cfg = preset(args.preset)
    return cfg.replace(**_parse_overrides(args.set)) if args.set else cfg


def cmd_train(args) -> int:
    if args.resume and args.output_dir and Path(args.resume) != Path(args.output_dir):
        raise ValueError("--resume RUN and --output-dir name different directories")
    args.run = args.resume or args.output_dir
    if not args.run:
        raise ValueError("give --output-dir DIR for a new run, or --resume RUN to continue one")
    cfg = _resolve_config(args)
    if args.dry_run:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    from ..data.samples import TrainingDataset, collate
    from ..data.stats import load_or_compute_stats, open_dataset
    from ..policy import SAWAMPolicy
    from .distributed import barrier, init_distributed, shutdown
    from .loop import Trainer, prepare_run

    run = Path(args.run)
    if (run / "config.json").exists() and not args.resume:
        raise ValueError(f"{run} already holds a run: continue it with --resume {run}, or choose another --output-dir")
    info = init_distributed(args.device)
    try:
        source = open_dataset(args.data)
        if info.is_main:  # one rank computes (or validates) the statistics, the others read them
            stats = load_or_compute_stats(source, depth_mode=cfg.policy.depth_mode)
        barrier(info)
        stats = load_or_compute_stats(source, depth_mode=cfg.policy.depth_mode)
        codec = stats.depth_codec(cfg.policy.depth_mode, cfg.policy.depth_fill) if cfg.policy.with_depth else None
        if args.init:
            policy = SAWAMPolicy.from_pretrained(args.init)
            if policy.layout.names != cfg.layout().names:
                raise ValueError(f"--init {args.init}: its slots {policy.layout.names} differ from the config's")
        else:
            policy = SAWAMPolicy.build(cfg, normalization=stats.normalization(), codec=codec)
        prepare_run(cfg, run, stats, info)
        cache = None
        if args.latent_cache:
            from ..data.latent_cache import LatentCache

            cache = LatentCache.open(args.latent_cache, source=source, tokenizer=policy.tokenizer, codec=codec, cfg=cfg)
        t = cfg.train
        train_set = TrainingDataset(source, cfg, augment=t.augment, split="train", latent_cache=cache, seed=cfg.seed,
                                    val_fraction=t.val_fraction)
        val_set = TrainingDataset(source, cfg, augment=False, split="val", seed=cfg.seed, val_fraction=t.val_fraction) \
            if t.val_fraction > 0 else None
        trainer = Trainer(cfg, policy, train_set, val_set, run, collate, info, progress=not args.quiet)
        if args.resume and trainer.resume() and info.is_main:
            print(f"resumed {run} at step {trainer.step}")
        last = trainer.fit(args.max_steps)
        if info.is_main:
            print(json.dumps({"step": trainer.step, **{k: round(v, 6) for k, v in last.items()}}))
    finally:
        shutdown(info)
    return 0


def cmd_train_tokenizer(args) -> int:
    from ..config import VAEConfig
    from ..data.stats import open_dataset
    from ..models.vae_training import FramePool, TokenizerTraining, train_tokenizer

    pool = FramePool.from_source(open_dataset(args.data), max_frames=args.max_frames, seed=args.seed)
    cfg = TokenizerTraining(steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                            image_size=(args.image_size, args.image_size), seed=args.seed,
                            grey_p=args.grey_p)
    print(f"training a Wan VAE (base_dim {args.base_dim}) on {len(pool.frames)} RGB frames")
    train_tokenizer(pool, VAEConfig(base_dim=args.base_dim), cfg, args.out,
                    log=lambda r: print(json.dumps({k: round(v, 5) if isinstance(v, float) else v for k, v in r.items()}),
                                        flush=True))
    print(f"wrote {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("train", help="train a policy (single process or under torchrun)")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--data", required=True, help="LeRobot v3 folder or robomimic-style HDF5 file")
    p.add_argument("--output-dir", "-o", help="run directory of a new run (config, checkpoints, policy/, tb/)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="dotted config override")
    p.add_argument("--latent-cache", help="train from this latent cache (sawam cache) instead of pixels")
    p.add_argument("--init", help="start from this saved policy folder")
    p.add_argument("--resume", metavar="RUN", help="continue RUN from its newest valid checkpoint")
    p.add_argument("--max-steps", type=int, help="stop at this step (default: train.max_steps)")
    p.add_argument("--device", help="cpu | cuda | cuda:N (default: cuda when available)")
    p.add_argument("--dry-run", action="store_true", help="print the resolved config and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_train)
    p = sub.add_parser("train-tokenizer", help="train the small Wan VAE of the embedded default on RGB frames")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--base-dim", type=int, default=8)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--max-frames", type=int, default=20000)
    p.add_argument("--grey-p", type=float, default=0.0,
                   help="share of grey, intensity-jittered RGB frames (teaches the VAE grey images; never depth)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(fn=cmd_train_tokenizer)
