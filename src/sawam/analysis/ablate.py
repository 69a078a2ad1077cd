"""``sawam ablate`` (paper Table I b): RGB-only vs RGB-D with each depth normalisation, same protocol.

Every variant is trained by the demo's pipeline (:func:`sawam.pipeline.train_variant`, which builds the run as
``sawam train`` does: the ``tiny`` preset, wrist + agentview, the shipped frozen tokenizer, latent cache) on the
same demonstrations with the same seed, steps and batch, then evaluated in closed loop on the same evaluation
seeds. The command is registered by :mod:`sawam.analysis.cli`. Runs and evaluations are resumable: an interrupted ablation picks up where it stopped, and variants can be trained by separate
processes (``--variants``) and tabulated together afterwards.

    sawam ablate --out runs/ablate --steps 1000 --eval-episodes 20 [--data DATASET] [--variants rgb_only,log]

Writes ``<out>/ablation.md`` (success with Wilson 95% intervals, final losses) and ``<out>/ablation.json``.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..experiment import ABLATION_VARIANTS as VARIANTS
from ..experiment import DemoConfig
from ..pipeline import ensure_data, evaluate_policy, train_variant


def _last_metrics(run: Path) -> dict:
    """Last training loss and last validation metrics from ``run/metrics.jsonl``."""
    out: dict = {}
    path = run / "metrics.jsonl"
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        row = json.loads(line)
        if "loss" in row:
            out["loss"], out["step"] = row["loss"], row["step"]
        for k, v in row.items():
            if k.startswith("val_"):
                out[k] = v
    return out


def run_ablation(cfg: DemoConfig, variants: list[str], data: Path | None = None,
                 evaluate: bool = True) -> dict[str, dict]:
    """Train (and evaluate) each variant; returns ``{variant: {"run", "eval", "metrics"}}``.

    ``cfg``'s ``out`` is the ablation folder.
    """
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"ablate: unknown variant(s) {unknown}; expected some of {list(VARIANTS)}")
    data = Path(data) if data else ensure_data(cfg)
    rows = {}
    for v in variants:
        mode = VARIANTS[v]
        run, _ = train_variant(cfg, data, mode is not None, mode or "log")
        rows[v] = {"run": str(run), "metrics": _last_metrics(run),
                   "eval": evaluate_policy(cfg, run) if evaluate else None}
    return rows


def ablation_table(rows: dict[str, dict]) -> str:
    lines = ["| variant | depth codec | success | 95% interval | mean episode length | final train loss | "
             "val action L1 |", "|---|---|---|---|---|---|---|"]
    for v, row in rows.items():
        ev, m = row.get("eval"), row["metrics"]
        if ev:
            wins = sum(p["successes"] for p in ev["per_seed"])
            lo, hi = ev["ci95"]
            succ = f"{ev['success_rate']:.0%} ({wins}/{ev['episodes']})"
            ci, length = f"{lo:.0%}-{hi:.0%}", f"{ev['mean_length']:.1f}"
        else:
            succ, ci, length = "not evaluated", "-", "-"
        l1 = m.get("val_action_l1")
        lines.append(f"| {v} | {VARIANTS[v] or 'none (RGB only)'} | {succ} | {ci} | {length} | "
                     f"{m.get('loss', float('nan')):.4f} | {'-' if l1 is None else f'{l1:.4f}'} |")
    return "\n".join(lines)


def write_ablation(cfg: DemoConfig, rows: dict[str, dict]) -> Path:
    out = Path(cfg.out)
    table = ablation_table(rows)
    head = (f"# Ablation: depth normalisation ({cfg.task})\n\n"
            f"tiny preset, cameras {', '.join(cfg.cameras)} at {cfg.image_size} px, {cfg.steps} steps at batch "
            f"{cfg.batch_size}, {cfg.draws} augmented draws per frame; closed loop on {cfg.eval_episodes} episodes "
            f"of each evaluation seed {', '.join(map(str, cfg.evaluation_seeds))}.\n\n")
    (out / "ablation.md").write_text(head + table + "\n")
    (out / "ablation.json").write_text(json.dumps(
        {v: {"run": r["run"], "metrics": r["metrics"],
             "eval": None if r["eval"] is None else {k: r["eval"][k] for k in
                                                     ("success_rate", "ci95", "episodes", "mean_length", "per_seed")}}
         for v, r in rows.items()}, indent=2))
    return out / "ablation.md"


__all__ = ["VARIANTS", "ablation_table", "run_ablation", "write_ablation"]
