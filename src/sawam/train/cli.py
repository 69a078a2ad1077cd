"""``sawam train`` and ``sawam train-tokenizer``.

    sawam train --preset tiny --data DATASET --output-dir runs/lift [--set train.max_steps=2000 ...]
                [--latent-cache DIR] [--init POLICY_DIR] [--dry-run] [--device cuda]
    sawam train --resume runs/lift --data DATASET            (continue exactly, with the run's own config)
                [--max-steps N] [--restart] [--allow-other-data]  (--max-steps N = --set train.max_steps=N)
    torchrun --nproc_per_node 8 -m sawam.cli train ...        (same command, DDP / FSDP)
    sawam train-tokenizer --data DATASET --out DIR [--steps 3000] [--base-dim 8] [--image-size 64]
    sawam plan --preset libero --gpus 8 --gpu-memory 80 [--set k=v ...]   (GPU memory per rank; arithmetic only)
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ..config import PRESETS, preset, reconfigurable_text
from ..overrides import add_set_flag, apply_overrides

RESTART_HINT = ("pass --restart to start {run} over from step 0 (its checkpoints, policy/ and metrics are moved to "
                "{run}/aside/restart/, never deleted)")


def _set_pairs(args) -> list[str]:
    """The run's ``--set`` pairs, ``--max-steps N`` as ``train.max_steps=N`` (refused when a --set disagrees)."""
    pairs = list(args.set)
    if args.max_steps is not None:
        given = [p.partition("=")[2] for p in pairs if p.partition("=")[0] == "train.max_steps"]
        if any(g != str(args.max_steps) for g in given):
            raise ValueError(f"--max-steps {args.max_steps} and --set train.max_steps={given[-1]} disagree: give one "
                             "(--max-steps N is --set train.max_steps=N)")
        pairs.append(f"train.max_steps={args.max_steps}")
    return pairs


def _resolve_config(args):
    """The run's one config: a new run's preset, the saved policy's (``--init``: overrides it cannot take are
    refused) or the run's own (``--resume``), then every ``--set`` (and ``--max-steps``)."""
    from ..config import SAWAMConfig, preset
    from ..io import read_json
    from ..overrides import apply_overrides, naming_overrides, parse_overrides
    from .builder import init_config

    pairs = _set_pairs(args)
    if args.init:
        with naming_overrides(pairs):
            cfg = init_config(args.init, parse_overrides(pairs))
        if args.preset and args.preset != cfg.name:
            raise ValueError(f"--init {args.init} holds a {cfg.name!r} policy, and its config is the run's; "
                             f"--preset {args.preset} would be ignored: drop it (training settings: --set train.*)")
        return cfg
    saved = Path(args.run) / "config.json"
    if args.resume:
        if not saved.is_file():
            raise FileNotFoundError(f"--resume {args.run}: no run there ({saved} is missing)")
        cfg = SAWAMConfig.from_dict(read_json(saved))
    else:
        cfg = preset(args.preset or "tiny")
    return apply_overrides(cfg, pairs)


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


def _bookkeeping(args, run: Path, reuse: bool) -> None:
    """Rank 0, just before the run files are written: move a restarted run aside, or clean the folder of
    an attempt that stopped before its first checkpoint."""
    from .run import restart, truncate_metrics

    if args.restart:
        moved = restart(run)
        print(f"{run}: restarting from step 0" + (f"; its earlier outputs are in {moved}" if moved else ""),
              file=sys.stderr)
    if reuse:
        dropped = sum(truncate_metrics(run, 0))
        print(f"{run}: reusing the folder of an attempt that stopped before its first checkpoint"
              + (f" (dropped its {dropped} metrics row(s))" if dropped else ""), file=sys.stderr)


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
    from .builder import RunSpec, build_run
    from .distributed import init_distributed, shutdown

    run = Path(args.run)
    reuse = not args.resume and _reusable(run)
    point = _resume_point(args, run)
    if point is not None and point.step >= cfg.train.max_steps:
        raise ValueError(f"--resume {run}: already at step {point.step} >= train.max_steps = {cfg.train.max_steps}, "
                         f"nothing to train; extend the run with --max-steps N (N > {point.step})")
    spec = RunSpec(cfg, args.data, run, init=args.init, resume=point, allow_other_data=args.allow_other_data,
                   latent_cache=args.latent_cache, text_cache=args.text_cache, progress=not args.quiet,
                   allow_resize=args.allow_resize)
    info = init_distributed(args.device)
    try:
        built = build_run(spec, info, before_write=lambda: _bookkeeping(args, run, reuse))
        trainer = built.trainer
        if point is not None and info.is_main:
            print(f"resumed {run} at step {trainer.step}")
        last = trainer.fit()
        if info.is_main:
            print(json.dumps({"step": trainer.step, **{k: round(v, 6) for k, v in last.items()}}))
            print(f"policy written to {run / 'policy'} (step {trainer.step}; serve it: sawam serve --policy "
                  f"{run / 'policy'})")
    finally:
        shutdown(info)
    return 0


def cmd_train_tokenizer(args) -> int:
    from ..config import VAEConfig
    from ..formats.dataset import open_dataset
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


def cmd_plan(args) -> int:
    from .memory import GiB, plan, report

    if not args.gpu_memory > 0:
        raise ValueError(f"--gpu-memory must be positive (GiB), got {args.gpu_memory}")
    if args.gpus < 1:
        raise ValueError(f"--gpus must be >= 1, got {args.gpus}")
    cfg = apply_overrides(preset(args.preset), args.set)
    print(report(plan(cfg, args.gpus, int(args.gpu_memory * GiB), args.forward)))
    return 0


def register(sub) -> None:
    p = sub.add_parser("train", help="train a policy (single process or under torchrun)",
                       description="Train a policy: a new run (--output-dir), a fine-tune of a saved policy (--init) "
                                   "or the continuation of a run (--resume). Writes RUN/config.json, checkpoints/, "
                                   "metrics.jsonl and RUN/policy (the policy to evaluate or serve). docs/training.md.")
    p.add_argument("--preset", default=None, help="the config of a new run (default: tiny); --init and --resume "
                   "take the saved policy's / the run's")
    p.add_argument("--data", required=True, help="LeRobot v3 folder or robomimic-style HDF5 file")
    p.add_argument("--output-dir", "-o", help="run directory of a new run (config, checkpoints, policy/, tb/)")
    add_set_flag(p)
    p.add_argument("--latent-cache", help="train from this latent cache (sawam cache) instead of pixels")
    p.add_argument("--init", metavar="POLICY_DIR", help="start from this saved policy folder (RUN/policy): its "
                   f"weights, normalisation, depth codec and config (--set may change {reconfigurable_text()}; "
                   "other changes are refused)")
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
    p.add_argument("--max-steps", type=int, metavar="N", help="train to step N: --set train.max_steps=N (recorded in "
                   "the run's config; with --resume a larger N extends a finished run; default: train.max_steps)")
    p.add_argument("--allow-resize", action="store_true", help="train on data whose images are not "
                   "policy.image_size, resized (default: refused, naming both sizes)")
    p.add_argument("--device", help="cpu | cuda | cuda:N (default: cuda when available)")
    p.add_argument("--dry-run", action="store_true", help="print the resolved config and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_train)
    p = sub.add_parser("train-tokenizer", help="train the small Wan VAE of the embedded default on RGB frames",
                       description="Train a small Wan VAE (the tokenizer of the tiny preset) on a dataset's RGB "
                                   "frames and save it as a diffusers folder (--set tokenizer.weights=OUT uses it).")
    p.add_argument("--data", required=True, help="LeRobot v3 folder or robomimic-style HDF5 file")
    p.add_argument("--out", required=True, help="the tokenizer folder to write")
    p.add_argument("--steps", type=int, default=3000, help="optimiser steps")
    p.add_argument("--batch-size", type=int, default=32, help="frames per step")
    p.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate")
    p.add_argument("--base-dim", type=int, default=8, help="VAE width (tokenizer.vae.base_dim of the config)")
    p.add_argument("--image-size", type=int, default=64, help="frames are resized to this square size")
    p.add_argument("--max-frames", type=int, default=20000, help="frames sampled from the dataset")
    p.add_argument("--grey-p", type=float, default=0.0,
                   help="share of grey, intensity-jittered RGB frames (teaches the VAE grey images; never depth)")
    p.add_argument("--seed", type=int, default=0, help="seed of the frame sample, the weights and the batches")
    p.set_defaults(fn=cmd_train_tokenizer)
    p = sub.add_parser("plan", help="GPU memory of a training run per rank, and the micro-batch that fits",
                       description="Per GPU: weights, gradients, AdamW state, saved activations per sample (with and "
                                   "without checkpointing), the largest micro-batch that fits and the grad_accum "
                                   "that keeps the preset's global batch (what train.micro_batch=auto picks). "
                                   "Arithmetic on the config: no GPU, no weights.")
    p.add_argument("--preset", default="libero", choices=sorted(PRESETS), help="the preset whose run is planned")
    p.add_argument("--gpus", type=int, default=8, help="ranks (torchrun --nproc_per_node x nodes)")
    p.add_argument("--gpu-memory", type=float, default=80.0, metavar="GIB", help="memory of one card, GiB")
    p.add_argument("--forward", choices=("fused", "reference"), default="fused",
                   help="the DiT forward the run uses: sawam's fused one, or diffusers' (Denoiser.reference_dit, "
                        "what an FSDP-sharded DiT runs without the fused one)")
    add_set_flag(p)
    p.set_defaults(fn=cmd_plan)
