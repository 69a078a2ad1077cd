"""``sawam demo``: the main job on the embedded default — SA-WAM acts in robosuite Lift.

    1. collect scripted RGB-D demonstrations (wrist + agentview, 64 px), cached in ``<out>/data``
    2. the policy: by default the shipped checkpoint (``sawam/assets/demo_lift``, trained by the command in
       its ``README.md``: this very pipeline with ``--from-scratch``); with ``--from-scratch``, pre-encode the
       demonstrations with the shipped frozen tokenizer (latent cache, ``<out>/cache``) and train the
       ``tiny`` SA-WAM (log depth codec) from the cache, ``<out>/sawam``
    3. evaluate it in closed loop (parallel workers, evaluation seeds disjoint from the collection seeds),
       with rollout videos
    4. write ``<out>/report.md``: success rate with its 95% interval, the training curve, a rollout
       video, predicted vs real future RGB and depth on the freshly collected (held-out) demonstrations.

``--baseline`` does the same for the RGB-only model (Cosmos-Policy's layout) and puts both side by side.
Everything is resumable: a second run reuses the data, the cache, finished runs and finished evaluations.
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from .config import SAWAMConfig, preset

TOKENIZER_ASSET = Path(__file__).parent / "assets" / "tiny_wan_vae"
CHECKPOINT_ASSET = Path(__file__).parent / "assets" / "demo_lift"  # <variant>/{policy/, metrics.jsonl}


@dataclass(frozen=True)
class DemoConfig:
    out: Path = Path("runs/demo")
    task: str = "Lift"
    episodes: int = 50  # collected demonstrations
    cameras: tuple[str, ...] = ("wrist", "agentview")
    image_size: int = 64
    steps: int = 3000
    batch_size: int = 32
    draws: int = 2  # augmented draws per frame in the latent cache
    eval_episodes: int = 20
    eval_seed: int = 100  # evaluation episodes: episode_seed(100, i), disjoint from the collection seeds
    collect_seed: int = 1000
    workers: int = 2
    videos: int = 2
    horizon: int | None = None  # evaluation episode limit (None: the task's)
    baseline: bool = False
    from_scratch: bool = False  # train instead of evaluating the shipped checkpoint
    progress: bool = True

    def policy_config(self, with_depth: bool, depth_mode: str = "log") -> SAWAMConfig:
        s = self.image_size
        return preset("tiny").replace(**{
            "tokenizer.weights": str(TOKENIZER_ASSET) if TOKENIZER_ASSET.is_dir() else None,
            "policy.cameras": list(self.cameras), "policy.image_size": [s, s], "policy.with_depth": with_depth,
            "policy.depth_mode": depth_mode,
            "train.max_steps": self.steps, "train.batch_size": self.batch_size,
            "train.checkpoint_every": max(1, min(500, self.steps)), "train.val_every": max(1, min(500, self.steps)),
        })


def _log(cfg: DemoConfig, msg: str) -> None:
    if cfg.progress:
        print(f"[demo] {msg}", flush=True)


def ensure_data(cfg: DemoConfig) -> Path:
    """The collected dataset (collected once; an interrupted collection resumes)."""
    from .data.lerobot import LeRobotDataset
    from .sim.collect import collect

    root = cfg.out / "data" / f"{cfg.task.lower()}_{cfg.image_size}px"
    try:
        if len(LeRobotDataset(root)) >= cfg.episodes:
            return root
    except (FileNotFoundError, ValueError):
        pass
    _log(cfg, f"collecting {cfg.episodes} scripted {cfg.task} demonstrations into {root}")
    collect(cfg.task, root, cfg.episodes, cameras=cfg.cameras, image_size=(cfg.image_size, cfg.image_size),
            seed=cfg.collect_seed, resume=root.exists(), progress=cfg.progress)
    return root


def variant_name(with_depth: bool, depth_mode: str = "log") -> str:
    """Run-directory name of a model variant: ``sawam`` (log codec, the paper's), ``sawam_<mode>``, ``rgb_only``."""
    if not with_depth:
        return "rgb_only"
    return "sawam" if depth_mode == "log" else f"sawam_{depth_mode}"


def shipped_policy(cfg: DemoConfig, with_depth: bool) -> Path | None:
    """Install the shipped checkpoint of a variant into ``<out>/<variant>``; None when none is shipped."""
    name = variant_name(with_depth)
    src = CHECKPOINT_ASSET / name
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


def train_policy(cfg: DemoConfig, data: Path, with_depth: bool, depth_mode: str = "log") -> tuple[Path, dict]:
    """Train (or finish training) one variant; returns its run directory and last metrics."""
    from .data.latent_cache import LatentCache
    from .data.samples import TrainingDataset, collate
    from .data.stats import load_or_compute_stats, open_dataset
    from .policy import SAWAMPolicy
    from .train.checkpoint import latest_checkpoint
    from .train.distributed import DistInfo
    from .train.loop import Trainer, prepare_run

    pcfg = cfg.policy_config(with_depth, depth_mode)
    name = variant_name(with_depth, depth_mode)
    run = cfg.out / name
    found = latest_checkpoint(run)
    if found is not None and found[1]["trainer"]["step"] >= pcfg.train.max_steps and (run / "policy").is_dir():
        _log(cfg, f"{name}: finished at step {found[1]['trainer']['step']} ({run})")
        return run, {}
    source = open_dataset(data)
    stats = load_or_compute_stats(source, depth_mode=pcfg.policy.depth_mode)
    codec = stats.depth_codec(pcfg.policy.depth_mode, pcfg.policy.depth_fill) if with_depth else None
    policy = SAWAMPolicy.build(pcfg, normalization=stats.normalization(), codec=codec)
    cache_dir = cfg.out / "cache" / f"{name}_{cfg.image_size}px_d{cfg.draws}"
    try:
        cache = LatentCache.open(cache_dir, source=source, tokenizer=policy.tokenizer, codec=codec, cfg=pcfg)
    except (FileNotFoundError, ValueError):
        _log(cfg, f"encoding the dataset into a latent cache ({cfg.draws} augmented draws per frame)")
        cache = LatentCache.build(source, policy, pcfg, cache_dir, n_draws=cfg.draws, seed=pcfg.seed,
                                  progress=cfg.progress)
    t = pcfg.train
    train_set = TrainingDataset(source, pcfg, augment=True, split="train", latent_cache=cache, seed=pcfg.seed,
                                val_fraction=t.val_fraction)
    val_set = TrainingDataset(source, pcfg, augment=False, split="val", seed=pcfg.seed, val_fraction=t.val_fraction)
    if not (run / "config.json").exists():
        prepare_run(pcfg, run, stats, DistInfo())
    trainer = Trainer(pcfg, policy, train_set, val_set, run, collate, progress=cfg.progress)
    if trainer.resume(found):
        _log(cfg, f"{name}: resumed at step {trainer.step}")
    _log(cfg, f"{name}: training to step {t.max_steps} (batch {t.batch_size}, {len(train_set)} samples)")
    last = trainer.fit() if trainer.step < t.max_steps else {}
    return run, last


def evaluate_policy(cfg: DemoConfig, run: Path) -> dict:
    """Closed-loop evaluation of ``run/policy``; a finished evaluation with the same protocol is reused."""
    from .sim.evaluate import EvalConfig, evaluate, format_report

    name = run.name
    done = run / "eval.json"
    if done.is_file():
        rep = json.loads(done.read_text())
        c = rep.get("config", {})
        if (rep.get("task"), c.get("episodes"), c.get("seeds"), c.get("horizon")) == \
                (cfg.task, cfg.eval_episodes, [cfg.eval_seed], cfg.horizon):
            _log(cfg, f"{name}: reusing {done}")
            return rep
    ecfg = EvalConfig(cfg.task, episodes=cfg.eval_episodes, seeds=(cfg.eval_seed,), workers=cfg.workers, threads=1,
                      horizon=cfg.horizon,
                      videos=cfg.videos, video_dir=str(cfg.out / "videos" / name), out=str(run / "eval.json"),
                      progress=cfg.progress)
    _log(cfg, f"{name}: evaluating on {cfg.eval_episodes} episodes with {cfg.workers} workers")
    report = evaluate(str(run / "policy"), ecfg)
    _log(cfg, format_report(report))
    return report


def plot_curves(runs: dict[str, Path], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, run in runs.items():
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        train = [(r["step"], r["loss"]) for r in rows if "loss" in r]
        val = [(r["step"], r["val_loss"]) for r in rows if "val_loss" in r]
        ax.plot(*zip(*train), label=f"{name} train", alpha=0.8)
        if val:
            ax.plot(*zip(*val), "o--", label=f"{name} val")
    ax.set_xlabel("step")
    ax.set_ylabel("weighted x0 loss")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def future_examples(run: Path, data: Path, path: Path) -> Path:
    from .analysis.worldmodel import evaluate_world_model, save_examples
    from .data.stats import open_dataset
    from .policy import SAWAMPolicy

    policy = SAWAMPolicy.from_pretrained(run / "policy")
    res = evaluate_world_model(policy, open_dataset(data), samples=4, examples=2, name=run.name)
    save_examples(res, path)
    return path


def write_report(cfg: DemoConfig, results: dict[str, dict], runs: dict[str, Path], data: Path, wall: float) -> Path:
    out = cfg.out
    curve = plot_curves(runs, out / "training_loss.png")
    shipped = [n for n, r in runs.items() if not (r / "checkpoints").exists()]
    how = (f"Models {', '.join(shipped)}: the shipped checkpoints ({CHECKPOINT_ASSET}, trained by the command in its "
           f"README.md), evaluated here; `--from-scratch` trains them instead." if shipped else
           f"Trained here: {cfg.steps} steps (batch {cfg.batch_size}) from a latent cache of {cfg.draws} augmented "
           f"draws per frame.")
    lines = [f"# sawam demo: {cfg.task}", "",
             f"{cfg.episodes} scripted demonstrations (collection seed {cfg.collect_seed}), cameras "
             f"{', '.join(cfg.cameras)} at {cfg.image_size} px; {cfg.eval_episodes} closed-loop evaluation episodes "
             f"(seed {cfg.eval_seed}). {how} Wall time {wall / 60:.1f} min.", "",
             "| model | success | 95% interval | mean episode length |", "|---|---|---|---|"]
    for name, rep in results.items():
        lo, hi = rep["ci95"]
        wins = sum(p["successes"] for p in rep["per_seed"])
        lines.append(f"| {name} | {rep['success_rate']:.0%} ({wins}/{rep['episodes']}) | "
                     f"{lo:.0%}-{hi:.0%} | {rep['mean_length']:.1f} |")
    lines += ["", f"![training loss]({curve.name})", ""]
    for name, run in runs.items():
        png = future_examples(run, data, out / f"future_{name}.png")
        lines += [f"## {name}", "", "Predicted vs real future (t + H) on held-out demonstrations:", "",
                  f"![future {name}]({png.name})", ""]
        videos = sorted((out / "videos" / name).glob("*.mp4"))
        if videos:
            lines += ["Rollout videos (RGB | depth, predicted future next to the real one): " +
                      ", ".join(f"[{v.name}]({v.relative_to(out)})" for v in videos), ""]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report


def run_demo(cfg: DemoConfig) -> Path:
    t0 = time.perf_counter()
    cfg.out.mkdir(parents=True, exist_ok=True)
    if not TOKENIZER_ASSET.is_dir():
        _log(cfg, f"warning: no shipped tokenizer at {TOKENIZER_ASSET}; using a randomly initialised VAE")
    data = ensure_data(cfg)
    runs, results = {}, {}
    for with_depth in ((True, False) if cfg.baseline else (True,)):
        run = None if cfg.from_scratch else shipped_policy(cfg, with_depth)
        if run is None:
            run, _ = train_policy(cfg, data, with_depth)
        else:
            _log(cfg, f"{run.name}: evaluating the shipped checkpoint ({CHECKPOINT_ASSET / run.name}); "
                      "--from-scratch trains it instead")
        runs[run.name] = run
        results[run.name] = evaluate_policy(cfg, run)
    report = write_report(cfg, results, runs, data, time.perf_counter() - t0)
    _log(cfg, f"report: {report}")
    return report


PROTOCOL_FIELDS = ("task", "episodes", "steps", "batch_size", "draws", "eval_episodes", "eval_seed", "workers")


def add_protocol_arguments(p, steps: int | None = None) -> None:
    """The data / training / evaluation protocol options shared by ``sawam demo`` and ``sawam ablate``."""
    d = DemoConfig()
    p.add_argument("--task", default=d.task)
    p.add_argument("--episodes", type=int, default=d.episodes, help="scripted demonstrations to collect")
    p.add_argument("--steps", type=int, default=d.steps if steps is None else steps)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--draws", type=int, default=d.draws)
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes)
    p.add_argument("--eval-seed", type=int, default=d.eval_seed)
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--quiet", action="store_true")


def protocol_config(a, **kw) -> DemoConfig:
    """A :class:`DemoConfig` from :func:`add_protocol_arguments`' options (plus ``kw``)."""
    return DemoConfig(out=Path(a.out), progress=not a.quiet, **{f: getattr(a, f) for f in PROTOCOL_FIELDS}, **kw)


def register(sub) -> None:
    p = sub.add_parser("demo", help="collect Lift demos, evaluate the shipped tiny SA-WAM (or train it: --from-scratch), write a report")
    d = DemoConfig()
    p.add_argument("--out", default=str(d.out))
    add_protocol_arguments(p)
    p.add_argument("--videos", type=int, default=d.videos)
    p.add_argument("--collect-seed", type=int, default=d.collect_seed)
    p.add_argument("--baseline", action="store_true", help="also evaluate (or train) the RGB-only model")
    p.add_argument("--from-scratch", action="store_true",
                   help="train the policies on the collected demonstrations instead of using the shipped checkpoints")
    p.set_defaults(fn=cmd_demo)


def cmd_demo(a) -> int:
    run_demo(protocol_config(a, videos=a.videos, collect_seed=a.collect_seed, baseline=a.baseline,
                             from_scratch=a.from_scratch))
    return 0
