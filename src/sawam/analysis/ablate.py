"""``sawam ablate`` (paper Table I b): RGB-only vs RGB-D with each depth normalisation, same protocol.

Every variant is trained by the demo's pipeline (:func:`sawam.pipeline.train_variant`, which builds the run as
``sawam train`` does: the ``tiny`` preset, wrist + agentview, the shipped frozen tokenizer, latent cache) on the
same demonstrations with the same seeds, steps and batch, then evaluated in closed loop on the same evaluation
seeds. ``--train-seeds`` trains each variant once per training seed (train/validation split, initialisation,
augmentation and noise draws all follow it) and pools their evaluations, since one training run per variant cannot
tell a layout effect from run-to-run variance. The command is registered by :mod:`sawam.analysis.cli`. Runs and
evaluations are resumable: an interrupted ablation picks up where it stopped, and variants or seeds can be
trained by separate processes (``--variants``, ``--train-seeds``) and tabulated together afterwards.

    sawam ablate --out runs/ablate --steps 1000 --eval-episodes 20 [--data DATASET] [--variants rgb_only,log]
                 [--train-seeds 0,1,2]

Writes ``<out>/ablation.md`` (success with Wilson 95% intervals, final losses) and ``<out>/ablation.json``. With two
or more training seeds per variant it also reports what the episode interval leaves out: the mean over training
runs with a Student t 95% interval, the run-to-run spread beyond episode noise, and each variant's difference
from RGB-only with Welch's interval (:mod:`sawam.analysis.runs`).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from ..experiment import ABLATION_VARIANTS as VARIANTS
from ..experiment import DemoConfig
from ..intervals import wilson_interval
from ..io import atomic_path, read_jsonl, write_json
from ..pipeline import ensure_data, evaluate_policy, train_variant
from ..sim.evaluate import episode_count
from .runs import across_runs, paired_run_difference, run_difference


def _last_metrics(run: Path) -> dict:
    """Last training loss and last validation metrics from ``run/metrics.jsonl``."""
    out: dict = {}
    path = run / "metrics.jsonl"
    if not path.is_file():
        return out
    for row in read_jsonl(path):
        if "loss" in row:
            out["loss"], out["step"] = row["loss"], row["step"]
        for k, v in row.items():
            if k.startswith("val_"):
                out[k] = v
    return out


def run_ablation(cfg: DemoConfig, variants: list[str], data: Path | None = None,
                 evaluate: bool = True, train_seeds: tuple[int, ...] = (0,)) -> dict[str, dict]:
    """Train (and evaluate) each variant once per training seed; returns ``{variant: row}``.

    ``row["seeds"]``: ``{seed: {"run", "eval", "metrics"}}``, one run per training seed (``cfg.out`` is the
    ablation folder; the run of seed ``N`` is ``cfg.run_name(...)``, its latent cache shared by the seeds);
    ``row["eval"]``: the evaluations pooled over the training seeds (:func:`pooled_eval`; one seed: its
    evaluation itself); ``row["run"]``, ``row["metrics"]``: the first seed's.
    """
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"ablate: unknown variant(s) {unknown}; expected some of {list(VARIANTS)}")
    if not train_seeds or len(set(train_seeds)) != len(train_seeds):
        raise ValueError(f"ablate: expected distinct training seeds, got {list(train_seeds)}")
    data = Path(data) if data else ensure_data(cfg)
    rows = {}
    for v in variants:
        mode = VARIANTS[v]
        per_seed = {}
        for seed in train_seeds:
            scfg = replace(cfg, train_seed=seed)
            run, _ = train_variant(scfg, data, mode is not None, mode or "log")
            per_seed[seed] = {"run": str(run), "metrics": _last_metrics(run),
                              "eval": evaluate_policy(scfg, run) if evaluate else None}
        first = per_seed[train_seeds[0]]
        evals = [r["eval"] for r in per_seed.values()]
        rows[v] = {"run": first["run"], "metrics": first["metrics"], "seeds": per_seed,
                   "eval": None if not evaluate else evals[0] if len(evals) == 1 else pooled_eval(per_seed)}
    return rows


def pooled_eval(per_seed: dict[int, dict]) -> dict:
    """The evaluations of several training seeds as one: successes and episodes summed, a Wilson 95% interval
    over all episodes (it covers evaluation episodes, not training-run variance: ``per_train_seed`` shows that),
    the episode-weighted mean length, and ``per_seed`` (every evaluation seed of every run, tagged ``train_seed``)."""
    wins = n = 0
    length = 0.0
    per_eval, per_train = [], []
    for seed, row in per_seed.items():
        ev = row["eval"]
        k = sum(p["successes"] for p in ev["per_seed"])
        count = episode_count(ev)
        wins, n, length = wins + k, n + count, length + ev["mean_length"] * count
        per_eval += [{**p, "train_seed": seed} for p in ev["per_seed"]]
        per_train.append({"train_seed": seed, "successes": k, "n_episodes": count,
                          "success_rate": ev["success_rate"], "ci95": list(ev["ci95"])})
    return {"success_rate": wins / n, "ci95": list(wilson_interval(wins, n)), "n_episodes": n,
            "mean_length": length / n, "per_seed": per_eval, "per_train_seed": per_train,
            "across_runs": across_runs([(r["successes"], r["n_episodes"]) for r in per_train])
            if len(per_train) > 1 else None}


def run_differences(rows: dict[str, dict], reference: str = "rgb_only") -> list[dict]:
    """Each variant's mean success over training runs minus ``reference``'s, with Welch's 95% interval, for the
    variants that (like the reference) have two or more evaluated training runs; ``[]`` otherwise. When both have
    the same training seeds, ``paired`` matches the runs by seed (:func:`~sawam.analysis.runs.paired_run_difference`:
    the same data split, initialisation seed and draws)."""
    def rates(row: dict) -> dict[int, float]:
        ev = row.get("eval") or {}
        return {r["train_seed"]: r["successes"] / episode_count(r) for r in ev.get("per_train_seed", [])}
    ref = rates(rows[reference]) if reference in rows else {}
    if len(ref) < 2:
        return []
    out = []
    for v, row in rows.items():
        mine = rates(row)
        if v == reference or len(mine) < 2:
            continue
        d = {"variant": v, "reference": reference, **run_difference(list(mine.values()), list(ref.values()))}
        if sorted(mine) == sorted(ref):
            d["paired"] = paired_run_difference([mine[s] for s in sorted(ref)], [ref[s] for s in sorted(ref)])
        out.append(d)
    return out


def differences_table(diffs: list[dict]) -> str:
    """Markdown of :func:`run_differences`."""
    lines = ["| variant | minus | training runs | difference of mean success | 95% interval (Welch, over runs) | "
             "95% interval, runs paired by training seed (t) |", "|---|---|---|---|---|---|"]
    for d in diffs:
        lo, hi = d["ci95"]
        paired = d.get("paired")
        pair = "-" if not paired else f"{paired['ci95'][0]:+.0%} to {paired['ci95'][1]:+.0%}"
        lines.append(f"| {d['variant']} | {d['reference']} | {d['runs'][0]} vs {d['runs'][1]} | "
                     f"{d['difference']:+.1%} | {lo:+.0%} to {hi:+.0%} | {pair} |")
    return "\n".join(lines)


def ablation_table(rows: dict[str, dict]) -> str:
    """Markdown: one line per variant (pooled over its training seeds when it has several)."""
    several = any(len(r.get("seeds", {})) > 1 for r in rows.values())
    lines = ["| variant | depth codec | success | 95% interval | mean episode length | final train loss | "
             "val action L1 |" + (" per training seed | mean over runs (t 95%) | run-to-run sd (beyond episodes) |"
                                   if several else ""),
             "|---|---|---|---|---|---|---|" + ("---|---|---|" if several else "")]
    for v, row in rows.items():
        ev, m = row.get("eval"), row["metrics"]
        if ev:
            wins = sum(p["successes"] for p in ev["per_seed"])
            lo, hi = ev["ci95"]
            succ = f"{ev['success_rate']:.0%} ({wins}/{episode_count(ev)})"
            ci, length = f"{lo:.0%}-{hi:.0%}", f"{ev['mean_length']:.1f}"
        else:
            succ, ci, length = "not evaluated", "-", "-"
        l1 = m.get("val_action_l1")
        line = (f"| {v} | {VARIANTS[v] or 'none (RGB only)'} | {succ} | {ci} | {length} | "
                f"{m.get('loss', float('nan')):.4f} | {'-' if l1 is None else f'{l1:.4f}'} |")
        if several:
            parts = [f"{s}: {r['eval']['success_rate']:.0%}" if r.get("eval") else f"{s}: -"
                     for s, r in row.get("seeds", {}).items()]
            line += f" {', '.join(parts)} |"
            runs = (ev or {}).get("across_runs")
            line += (f" {runs['mean']:.0%} [{runs['ci95'][0]:.0%}, {runs['ci95'][1]:.0%}] | {runs['sd']:.0%} "
                     f"({runs['excess_sd']:.0%}) |" if runs else " - | - |")
        lines.append(line)
    return "\n".join(lines)


def _eval_summary(ev: dict | None) -> dict | None:
    keys = ("success_rate", "ci95", "mean_length", "per_seed", "per_train_seed", "across_runs")
    return None if ev is None else {"n_episodes": episode_count(ev), **{k: ev[k] for k in keys if k in ev}}


def write_ablation(cfg: DemoConfig, rows: dict[str, dict]) -> Path:
    out = Path(cfg.out)
    table = ablation_table(rows)
    seeds = sorted({s for r in rows.values() for s in r.get("seeds", {})}) or [cfg.train_seed]
    head = (f"# Ablation: depth normalisation ({cfg.task})\n\n"
            f"tiny preset, cameras {', '.join(cfg.cameras)} at {cfg.image_size} px, {cfg.steps} steps at batch "
            f"{cfg.batch_size}, {cfg.draws} augmented draws per frame, training seed(s) "
            f"{', '.join(map(str, seeds))}; closed loop on {cfg.eval_episodes} episodes "
            f"of each evaluation seed {', '.join(map(str, cfg.evaluation_seeds))}"
            + (" per training seed (pooled; the interval covers episodes, not training runs)" if len(seeds) > 1
               else "") + ".\n\n")
    diffs = run_differences(rows)
    if diffs:
        table += ("\n\nAcross training runs (each run's success rate one observation, so the interval includes "
                  "run-to-run variance):\n\n" + differences_table(diffs))
    with atomic_path(out / "ablation.md") as tmp:
        tmp.write_text(head + table + "\n")
    write_json(out / "ablation.json", {v: {
        "run": r["run"], "metrics": r["metrics"], "eval": _eval_summary(r["eval"]),
        "seeds": {str(s): {"run": x["run"], "metrics": x["metrics"], "eval": _eval_summary(x["eval"])}
                  for s, x in r.get("seeds", {}).items()}} for v, r in rows.items()} | {"_differences": diffs})
    return out / "ablation.md"


__all__ = ["VARIANTS", "ablation_table", "differences_table", "pooled_eval", "run_ablation",
           "run_differences", "write_ablation"]
