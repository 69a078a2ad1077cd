"""``sawam train`` and ``sawam train-tokenizer``.

    sawam train --preset tiny --data DATASET --output-dir runs/lift [--set train.max_steps=2000 ...]
                [--latent-cache DIR] [--init POLICY_DIR] [--dry-run] [--device cuda]
    sawam train --resume runs/lift --data DATASET            (continue exactly, with the run's own config)
                [--restart] [--allow-other-data]
    torchrun --nproc_per_node 8 -m sawam.cli train ...        (same command, DDP / FSDP)
    sawam train-tokenizer --data DATASET --out DIR [--steps 3000] [--base-dim 8] [--image-size 64]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

RESTART_HINT = ("pass --restart to start {run} over from step 0 (its checkpoints, policy/ and metrics are moved to "
                "{run}/aside/restart/, never deleted)")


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


def _check_flags(args) -> None:
    if args.resume and args.output_dir and Path(args.resume) != Path(args.output_dir):
        raise ValueError("--resume RUN and --output-dir name different directories")
    if (args.restart or args.allow_other_data) and not args.resume:
        raise ValueError("--restart and --allow-other-data go with --resume RUN")
    if args.init and args.resume and not args.restart:
        raise ValueError("--init starts a new run; --resume continues from the run's checkpoint "
                         "(add --restart to start the run over from --init)")


def _reusable(run: Path) -> bool:
    """For a new run: True when ``run`` holds only what an attempt that failed before its first checkpoint
    wrote (the same command reuses it), False when there is no run; else an error."""
    from .run import training_outputs

    if not (run / "config.json").exists():
        return False
    held = training_outputs(run)
    if held:
        raise ValueError(f"{run} already holds a run ({', '.join(held[:3])}{' ...' if len(held) > 3 else ''}): "
                         f"continue it with --resume {run}, or choose another --output-dir")
    return True


def _resume_point(args, run: Path):
    """The checkpoint a resume continues from, verified before any work (read-only); None for a new run
    or a restart. No checkpoint that verifies: :class:`ResumeRefused` listing each and why."""
    if not args.resume or args.restart:
        return None
    from .checkpoint import require_resume_point
    from .loop import TRAINER_STATE

    return require_resume_point(run, TRAINER_STATE, hint=RESTART_HINT.format(run=run))


def _build_policy(args, cfg, run: Path, stats, resuming: bool):
    """The policy to train and whether the data is the run's own. A resume keeps the run's normalisation
    and depth codec (refusing other data unless --allow-other-data)."""
    from ..policy import SAWAMPolicy
    from .run import check_dataset, run_normalization

    if resuming:
        same = check_dataset(run, stats, args.data, args.allow_other_data)
        norm, codec = run_normalization(run, cfg)
        return SAWAMPolicy.build(cfg, normalization=norm, codec=codec), same
    if args.init:
        policy = SAWAMPolicy.from_pretrained(args.init)
        if policy.layout.names != cfg.layout().names:
            raise ValueError(f"--init {args.init}: its slots {policy.layout.names} differ from the config's")
        return policy, True
    codec = stats.depth_codec(cfg.policy.depth_mode, cfg.policy.depth_fill) if cfg.policy.with_depth else None
    return SAWAMPolicy.build(cfg, normalization=stats.normalization(), codec=codec), True


def _prepare(args, cfg, run: Path, stats, policy, point, reuse: bool, same_data: bool, info) -> None:
    """Rank 0's writes before training: restart, reuse or resume bookkeeping, then the run files."""
    from ..io import write_json
    from .loop import prepare_run
    from .run import note_other_data, restart, truncate_metrics

    if args.restart:
        moved = restart(run)
        print(f"{run}: restarting from step 0" + (f"; its earlier outputs are in {moved}" if moved else ""),
              file=sys.stderr)
    if reuse:
        dropped = sum(truncate_metrics(run, 0))
        print(f"{run}: reusing the folder of an attempt that stopped before its first checkpoint"
              + (f" (dropped its {dropped} metrics row(s))" if dropped else ""), file=sys.stderr)
    if point is None:
        prepare_run(cfg, run, stats, info, policy=policy)
        return
    write_json(run / "config.json", cfg.to_dict())  # the run's own, plus any --set
    if not same_data:
        note_other_data(run, stats, args.data, point.step)
        print(f"--allow-other-data: continuing {run} on {args.data} under the run's normalisation and depth codec",
              file=sys.stderr)


def cmd_train(args) -> int:
    _check_flags(args)
    args.run = args.resume or args.output_dir
    if not args.run:
        raise ValueError("give --output-dir DIR for a new run, or --resume RUN to continue one")
    cfg = _resolve_config(args)
    if args.from_scratch:
        cfg = cfg.replace(from_scratch=True)
    if args.dry_run:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    if not args.init:
        cfg.require_pretrained()  # before any data is read: the published architectures need their weights
    from ..data.samples import TrainingDataset, collate
    from ..data.stats import load_or_compute_stats, open_dataset
    from .distributed import barrier, init_distributed, shutdown
    from .loop import Trainer

    run = Path(args.run)
    reuse = not args.resume and _reusable(run)
    point = _resume_point(args, run)
    info = init_distributed(args.device)
    try:
        source = open_dataset(args.data)
        if info.is_main:  # one rank computes (or validates) the statistics, the others read them
            stats = load_or_compute_stats(source, depth_mode=cfg.policy.depth_mode)
        barrier(info)
        stats = load_or_compute_stats(source, depth_mode=cfg.policy.depth_mode)
        policy, same_data = _build_policy(args, cfg, run, stats, resuming=point is not None)
        codec = policy.codec
        if info.is_main:
            _prepare(args, cfg, run, stats, policy, point, reuse, same_data, info)
        barrier(info)
        cache = None
        if args.latent_cache:
            from ..data.latent_cache import LatentCache

            cache = LatentCache.open(args.latent_cache, source=source, tokenizer=policy.tokenizer, codec=codec, cfg=cfg)
        policy.use_text_embeddings(args.text_cache or (cache.text_embeddings_path if cache else None),
                                   require=sorted(set(cache.instructions)) if cache else ())
        t = cfg.train
        train_set = TrainingDataset(source, cfg, augment=t.augment, split="train", latent_cache=cache, seed=cfg.seed,
                                    val_fraction=t.val_fraction)
        val_set = TrainingDataset(source, cfg, augment=False, split="val", seed=cfg.seed, val_fraction=t.val_fraction) \
            if t.val_fraction > 0 else None
        trainer = Trainer(cfg, policy, train_set, val_set, run, collate, info, progress=not args.quiet)
        if point is not None and trainer.resume(point) and info.is_main:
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
    p.add_argument("--from-scratch", action="store_true",
                   help="build the published architectures (2B DiT, Wan2.1 VAE) with random weights on purpose")
    p.add_argument("--text-cache", help="instruction embeddings (a sawam cache text_embeddings.safetensors; "
                   "default: the --latent-cache's)")
    p.add_argument("--resume", metavar="RUN", help="continue RUN from its newest valid checkpoint (refused when "
                   "none verifies; newer corrupt ones are moved to RUN/aside/)")
    p.add_argument("--restart", action="store_true",
                   help="with --resume: start RUN over from step 0 with its config, moving its checkpoints, policy/ "
                        "and metrics to RUN/aside/restart/ (never deleted)")
    p.add_argument("--allow-other-data", action="store_true",
                   help="with --resume: continue on --data other than the run's, keeping the run's normalisation "
                        "and depth codec")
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
