"""``sawam demo``: the main job on the embedded default — SA-WAM acts in robosuite Lift (``--sim metaworld``:
Meta-World pick-place, the pre-registered comparison's recipe and its shipped seed-0 checkpoints).

    1. collect scripted RGB-D demonstrations (wrist + agentview, 64 px unless ``--image-size``), cached in ``<out>/data``
    2. the policy: by default the shipped checkpoint (``sawam/assets/demo_lift``, ``demo_metaworld``; trained by the command in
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

import time
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .analysis.worldmodel import evaluate_world_model, save_examples
from .experiment import CHECKPOINT_ASSET, TOKENIZER_ASSET, DemoConfig
from .formats.dataset import open_dataset
from .io import read_jsonl
from .pipeline import ensure_data, evaluate_policy, log, shipped_policy, train_variant
from .policy import SAWAMPolicy
from .sim.evaluate import episode_count


def plot_curves(runs: dict[str, Path], path: Path) -> Path:
    """Training (and validation) loss of each run, log scale, as a PNG."""
    fig = Figure(figsize=(6, 3.5))
    FigureCanvasAgg(fig)  # files only: no pyplot, no global backend
    ax = fig.add_subplot(1, 1, 1)
    for name, run in runs.items():
        rows = read_jsonl(run / "metrics.jsonl")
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
    return path


def future_examples(run: Path, data: Path, path: Path) -> Path:
    """Predicted vs real future RGB-D of ``run/policy`` on the demonstrations in ``data``, as a PNG."""
    policy = SAWAMPolicy.from_pretrained(run / "policy")
    res = evaluate_world_model(policy, open_dataset(data), samples=4, examples=2, name=run.name)
    save_examples(res, path)
    return path


def write_report(cfg: DemoConfig, results: dict[str, dict], runs: dict[str, Path], data: Path, wall: float) -> Path:
    out = cfg.out
    curve = plot_curves(runs, out / "training_loss.png")
    shipped = [n for n, r in runs.items() if not (r / "checkpoints").exists()]
    how = (f"Models {', '.join(shipped)}: the shipped checkpoints ({cfg.shipped_asset}, trained by the command in its "
           f"README.md), evaluated here; `--from-scratch` trains them instead." if shipped else
           f"Trained here: {cfg.steps} steps (batch {cfg.batch_size}) from a latent cache of {cfg.draws} augmented "
           f"draws per frame.")
    lines = [f"# sawam demo: {cfg.task} ({cfg.sim})", "",
             f"{cfg.episodes} scripted demonstrations (collection seed {cfg.collect_seed}), cameras "
             f"{', '.join(cfg.cameras)} at {cfg.image_size} px; {cfg.eval_episodes} closed-loop evaluation episodes "
             f"(seeds {', '.join(map(str, cfg.evaluation_seeds))}). {how} Wall time {wall / 60:.1f} min.", "",
             "| model | success | 95% interval | mean episode length |", "|---|---|---|---|"]
    for name, rep in results.items():
        lo, hi = rep["ci95"]
        wins = sum(p["successes"] for p in rep["per_seed"])
        lines.append(f"| {name} | {rep['success_rate']:.0%} ({wins}/{episode_count(rep)}) | "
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
    if not cfg.from_scratch and cfg.shipped_mismatch:
        raise ValueError(f"sawam demo: the shipped checkpoints ({cfg.shipped_asset}) cannot be evaluated with "
                         f"{cfg.shipped_mismatch}; add --from-scratch to train for this protocol")
    cfg.out.mkdir(parents=True, exist_ok=True)
    if not TOKENIZER_ASSET.is_dir():
        log(cfg, f"warning: no shipped tokenizer at {TOKENIZER_ASSET}; using a randomly initialised VAE")
    data = ensure_data(cfg)
    runs, results = {}, {}
    for with_depth in ((True, False) if cfg.baseline else (True,)):
        run = None if cfg.from_scratch else shipped_policy(cfg, with_depth)
        if run is None:
            run, _ = train_variant(cfg, data, with_depth)
        else:
            log(cfg, f"{run.name}: evaluating the shipped checkpoint ({cfg.shipped_asset / run.name}); "
                      "--from-scratch trains it instead")
        runs[run.name] = run
        results[run.name] = evaluate_policy(cfg, run)
    report = write_report(cfg, results, runs, data, time.perf_counter() - t0)
    log(cfg, f"report: {report}")
    return report


__all__ = ["CHECKPOINT_ASSET", "TOKENIZER_ASSET", "DemoConfig", "future_examples", "plot_curves", "run_demo",
           "write_report"]
