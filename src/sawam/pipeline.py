"""The steps of the demo / ablation protocol (:class:`sawam.experiment.DemoConfig`), each resumable:

    ensure_data(cfg)                       collect the scripted demonstrations once (an interrupted collection resumes)
    shipped_policy(cfg, with_depth)        install a shipped checkpoint as a variant's run
    train_variant(cfg, data, depth, mode)  train (or finish training) a variant: the run builder of ``sawam train``
                                           (:func:`sawam.train.builder.build_run`), from a latent cache it builds once
    evaluate_policy(cfg, run)              closed-loop evaluation, reused when done with the same protocol

Used by ``sawam demo`` (:mod:`sawam.demo`) and ``sawam ablate`` (:mod:`sawam.analysis.ablate`).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from .config import SAWAMConfig
from .experiment import DemoConfig, variant_name
from .formats.dataset import open_dataset
from .io import read_json
from .sim.collect import collect
from .sim.evaluate import EvalConfig, evaluate, format_report
from .train.builder import RunSpec, build_run, config_diff, resume_point
from .train.run import DatasetMismatch


def log(cfg: DemoConfig, msg: str) -> None:
    if cfg.progress:
        print(f"[demo] {msg}", flush=True)


def ensure_data(cfg: DemoConfig) -> Path:
    """The collected dataset (collected once; an interrupted collection resumes)."""
    root = cfg.out / "data" / f"{cfg.task.lower()}_{cfg.image_size}px"
    try:
        if len(open_dataset(root, format="lerobot")) >= cfg.episodes:
            return root
    except (FileNotFoundError, ValueError):
        pass
    log(cfg, f"collecting {cfg.episodes} scripted {cfg.task} demonstrations into {root}")
    collect(cfg.task, root, cfg.episodes, cameras=cfg.cameras, image_size=(cfg.image_size, cfg.image_size),
            seed=cfg.collect_seed, resume=root.exists(), progress=cfg.progress, sim=cfg.sim)
    return root


def shipped_policy(cfg: DemoConfig, with_depth: bool) -> Path | None:
    """Install the shipped checkpoint of a variant into ``<out>/<variant>``; None when none is shipped."""
    name = variant_name(with_depth)
    src = cfg.shipped_asset / name
    if not (src / "policy" / "model.safetensors").is_file():
        return None
    run = cfg.out / name
    if not (run / "policy" / "model.safetensors").is_file():
        tmp = cfg.out / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
        shutil.rmtree(run, ignore_errors=True)
        tmp.rename(run)
    return run


def train_variant(cfg: DemoConfig, data: Path, with_depth: bool, depth_mode: str = "log") -> tuple[Path, dict]:
    """Train (or finish training) one variant in ``<out>/<cfg.run_name(...)>``, from the latent cache
    ``<out>/cache/<variant>_<size>px_d<draws>`` (built when absent or stale); a run with a checkpoint
    resumes. Returns the run directory and the last metrics ({} when it had already finished)."""
    pcfg = cfg.policy_config(with_depth, depth_mode)
    name = cfg.run_name(with_depth, depth_mode)
    run = cfg.out / name
    point = resume_point(run)
    if point is not None:
        _check_same_recipe(run, pcfg)
    if point is not None and point.step >= pcfg.train.max_steps and (run / "policy").is_dir():
        log(cfg, f"{name}: finished at step {point.step} ({run})")
        return run, {}
    cache = cfg.out / "cache" / f"{variant_name(with_depth, depth_mode)}_{cfg.image_size}px_d{cfg.draws}"
    spec = RunSpec(pcfg, data, run, resume=point, latent_cache=cache, cache_draws=cfg.draws, progress=cfg.progress)
    try:
        built = build_run(spec, log=lambda msg: log(cfg, msg))
    except DatasetMismatch as e:
        raise ValueError(f"{e}. ({data} changed since {run} was trained: give this protocol another --out)") from e
    trainer, t = built.trainer, pcfg.train
    if point is not None:
        log(cfg, f"{name}: resumed at step {trainer.step}")
    log(cfg, f"{name}: training to step {t.max_steps} (batch {t.batch_size}, {len(built.train_set)} samples)")
    last = trainer.fit() if trainer.step < t.max_steps else {}
    return run, last


# what a resume may change in a variant's config: the length of the run (``--steps``: the schedule does not depend
# on it) and where the shipped tokenizer lies
_RESUMABLE_CHANGES = ("train.max_steps", "train.checkpoint_every", "train.val_every", "tokenizer.weights")


def _check_same_recipe(run: Path, pcfg: SAWAMConfig) -> None:
    """Refuse to resume ``run`` under a recipe other than the one it was trained with (an option given, or the
    preset changed since: e.g. the tiny preset's weight average), naming the fields; a silent switch mid-run would
    mix two recipes in one set of weights."""
    changed = {f: v for f, v in config_diff(SAWAMConfig.from_dict(read_json(run / "config.json")), pcfg).items()
               if f not in _RESUMABLE_CHANGES}
    if changed:
        diff = ", ".join(f"{f} {old!r} -> {new!r}" for f, (old, new) in changed.items())
        raise ValueError(f"{run}: trained under another recipe than this protocol's ({diff}; "
                         f"{run / 'config.json'}); resuming would mix the two in one set of weights: give the "
                         f"options it was trained with (e.g. --ema-decay) to finish it, or another --out")


def evaluate_policy(cfg: DemoConfig, run: Path) -> dict:
    """Closed-loop evaluation of ``run/policy``; a finished evaluation with the same protocol is reused."""
    name = run.name
    done = run / "eval.json"
    if done.is_file():
        rep = json.loads(done.read_text())
        c = rep.get("config", {})
        if (rep.get("task"), c.get("sim", "robosuite"), c.get("episodes"), c.get("seeds"), c.get("horizon")) == \
                (cfg.task, cfg.sim, cfg.eval_episodes, list(cfg.evaluation_seeds), cfg.horizon):
            log(cfg, f"{name}: reusing {done}")
            return rep
    ecfg = EvalConfig(cfg.task, sim=cfg.sim, episodes=cfg.eval_episodes, seeds=cfg.evaluation_seeds, workers=cfg.workers,
                      batch=cfg.eval_batch, threads=1,
                      horizon=cfg.horizon,
                      videos=cfg.videos, video_dir=str(cfg.out / "videos" / name), out=str(run / "eval.json"),
                      progress=cfg.progress)
    log(cfg, f"{name}: evaluating on {cfg.eval_episodes} episodes x seeds {list(cfg.evaluation_seeds)} with {cfg.workers} workers")
    report = evaluate(str(run / "policy"), ecfg)
    log(cfg, format_report(report))
    return report


__all__ = ["ensure_data", "evaluate_policy", "log", "shipped_policy", "train_variant"]
