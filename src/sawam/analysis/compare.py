"""A pre-registered comparison of two layouts over tasks and training seeds (``sawam compare``).

Records: one evaluation report per task, layout, training seed and weights, in the folder layout that
results/metaworld_geometry/run.sh writes::

    ROOT/TASK/LAYOUT-sSEED/eval_WEIGHTS/eval_TASK.json      (WEIGHTS: raw | ema)

Every run of one task is evaluated on the same episodes (the report's rows carry their seeds), so layouts are
paired twice: by training seed (layout A and B of seed s share initialisation seed, split, batch order and
noise) and, within a seed, by episode. The tests (RESULTS.md's pre-registration):

    d_s      = mean over the primary tasks of (success_A(task, s) - success_B(task, s))
    primary  = mean_s d_s with its Student t 95% interval over the seeds (needs 2+ seeds); supported if lo > 0
    per task = exact McNemar over all (seed, episode) pairs of the task, Holm-adjusted over the tasks
    spread   = per task and layout, the standard deviation of success over seeds, for each weights kind
    adopt    = kind 2 lowers the mean spread and is not worse: mean sd_2 < mean sd_1 and the upper bound of the
               paired t interval of (success_2 - success_1) over the runs is above 0

Both verdicts are the registered ones only with ``seeds`` training seeds (3 in RESULTS.md's registration) in
every group they average; with fewer they are computed and marked preliminary (``registered: false``).

Only complete seeds enter the primary test (every primary task, both layouts, this weights kind); the others
are listed as incomplete, never silently dropped from the per-task rows.

Costs (:func:`run_costs`) come from each cell's ``cost.json`` (run.sh's wall seconds: ``train_s``, ``eval_W_s``
per weights kind) and the training's ``metrics.jsonl`` (median ``samples_per_s``); a cell without them is listed
with its successes and no costs.
"""
from __future__ import annotations

import re
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..intervals import holm, mcnemar_exact, mean_interval, t_p_value
from ..io import read_json, read_jsonl
from ..sim.evaluate import episode_rows

CELL = re.compile(r"^(?P<layout>.+)-s(?P<seed>\d+)$")


@dataclass(frozen=True)
class Run:
    """One evaluated policy: its task, layout, training seed, weights kind and per-episode outcomes, keyed by
    ``(run seed, episode index)`` (what makes two reports' episodes the same episode)."""

    task: str
    layout: str
    seed: int
    weights: str
    outcomes: Mapping[tuple[int, int], bool]

    @property
    def rate(self) -> float:
        return sum(self.outcomes.values()) / len(self.outcomes)


def load_runs(root: str | Path, tasks: Sequence[str], layouts: Sequence[str], weights: Sequence[str]
              ) -> list[Run]:
    """Every record under ``root`` of ``tasks`` x ``layouts`` x ``weights``; a report without episode rows is
    refused (FileNotFoundError / ValueError naming the file)."""
    root, runs = Path(root), []
    for task in tasks:
        folder = root / task
        for cell in sorted(folder.iterdir()) if folder.is_dir() else ():
            m = CELL.match(cell.name)
            if not m or m["layout"] not in layouts:
                continue
            for w in weights:
                path = cell / f"eval_{w}" / f"eval_{task}.json"
                if path.is_file():
                    runs.append(Run(task, m["layout"], int(m["seed"]), w, _outcomes(path)))
    return runs


def _outcomes(path: Path) -> dict[tuple[int, int], bool]:
    report = read_json(path)
    try:
        rows = episode_rows(report)
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not an evaluation report with episode rows ({e})") from None
    if not rows:
        raise ValueError(f"{path}: the report has no episode rows (evaluated by a sawam older than its rows?)")
    return {(int(r["seed"]), int(r["index"])): bool(r["success"]) for r in rows}


def _paired(a: Run, b: Run) -> tuple[int, int]:
    """``(only_a, only_b)``: episodes only ``a`` / only ``b`` succeeded on; both runs must hold the same ones."""
    if set(a.outcomes) != set(b.outcomes):
        raise ValueError(f"{a.task} seed {a.seed}: {a.layout} and {b.layout} were evaluated on different episodes "
                         f"({len(a.outcomes)} vs {len(b.outcomes)}; the pairing needs the same run seeds)")
    only_a = sum(a.outcomes[k] and not b.outcomes[k] for k in a.outcomes)
    only_b = sum(b.outcomes[k] and not a.outcomes[k] for k in a.outcomes)
    return only_a, only_b


def compare(runs: Sequence[Run], a: str, b: str, primary: Sequence[str], controls: Sequence[str] = (),
            weights: str = "raw", seeds: int = 3) -> dict[str, Any]:
    """The pre-registered analysis of ``runs`` for one weights kind: layout ``a`` minus ``b``; the primary
    verdict is the registered one once ``seeds`` seeds are complete."""
    by = {(r.task, r.layout, r.seed): r for r in runs if r.weights == weights}
    tasks = list(primary) + [t for t in controls if t not in primary]
    rows = [_task_row(by, t, a, b, t in primary) for t in tasks]
    tested = [r for r in rows if r["pairs"]]
    for r, adj in zip(tested, holm([r["mcnemar_p"] for r in tested]) if tested else []):
        r["holm_p"] = adj
    seen = sorted({s for (_, _, s) in by})
    complete = [s for s in seen if all((t, lay, s) in by for t in primary for lay in (a, b))]
    d = [statistics.fmean(by[(t, a, s)].rate - by[(t, b, s)].rate for t in primary) for s in complete]
    out: dict[str, Any] = {"a": a, "b": b, "weights": weights, "primary_tasks": list(primary),
                           "controls": list(controls), "complete_seeds": complete,
                           "incomplete_seeds": [s for s in seen if s not in complete], "d_per_seed": d,
                           "tasks": rows}
    if len(d) >= 2:
        m, lo, hi = mean_interval(d)
        sd = statistics.stdev(d)
        p = t_p_value(m / (sd / len(d) ** 0.5), len(d) - 1) if sd > 0 else (1.0 if m == 0 else 0.0)
        out["primary"] = {"difference": m, "ci95": [lo, hi], "p": p, "supported": lo > 0,
                          "registered": len(d) >= seeds}
    else:
        out["primary"] = {"difference": d[0] if d else None, "ci95": None, "p": None, "supported": None,
                          "registered": False}
    out["seeds_required"] = seeds
    return out


def _task_row(by: Mapping[tuple[str, str, int], Run], task: str, a: str, b: str, primary: bool) -> dict:
    seeds = sorted({s for (t, _, s) in by if t == task})
    rates = {lay: {s: by[(task, lay, s)].rate for s in seeds if (task, lay, s) in by} for lay in (a, b)}
    only_a = only_b = pairs = 0
    for s in seeds:
        if (task, a, s) in by and (task, b, s) in by:
            oa, ob = _paired(by[(task, a, s)], by[(task, b, s)])
            only_a, only_b, pairs = only_a + oa, only_b + ob, pairs + len(by[(task, a, s)].outcomes)
    return {"task": task, "role": "primary" if primary else "control", "rates": rates, "pairs": pairs,
            "only_a": only_a, "only_b": only_b, "mcnemar_p": mcnemar_exact(only_a, only_b) if pairs else None}


def spread(runs: Sequence[Run], weights: Sequence[str] = ("raw", "ema"), seeds: int = 3) -> dict[str, Any]:
    """Run-to-run spread per weights kind: per (task, layout) with 2+ seeds in every kind, the standard
    deviation of success over its seeds; their mean; the paired (second kind - first kind) success over
    the runs both kinds evaluated, with its t 95% interval (2+ runs); and the adoption rule for the second
    kind (module docstring), registered once every group has ``seeds`` seeds."""
    by = {(r.task, r.layout, r.seed, r.weights): r.rate for r in runs}
    groups = sorted({(t, lay) for (t, lay, _, _) in by})
    rows = []
    for t, lay in groups:
        per = {w: [by[k] for k in sorted(by) if k[:2] == (t, lay) and k[3] == w] for w in weights}
        n = min(len(v) for v in per.values())
        if n >= 2:
            rows.append({"task": t, "layout": lay, "seeds": n, **{w: statistics.stdev(v) for w, v in per.items()}})
    first, second = weights[0], weights[-1]
    diffs = [by[(t, lay, s, second)] - by[(t, lay, s, first)] for (t, lay, s, w) in by
             if w == first and (t, lay, s, second) in by]
    out: dict[str, Any] = {"weights": list(weights), "groups": rows,
                           "mean_sd": {w: statistics.fmean(r[w] for r in rows) if rows else None for w in weights},
                           "runs": len(diffs)}
    if len(diffs) >= 2:
        m, lo, hi = mean_interval(diffs)
        out["success_difference"] = {"difference": m, "ci95": [lo, hi]}
        sd = out["mean_sd"]
        if rows:
            out["adopt"] = {"kind": second, "lower_spread": sd[second] < sd[first], "not_worse": hi > 0,
                            "adopted": sd[second] < sd[first] and hi > 0,
                            "registered": len(rows) == len(groups) and all(r["seeds"] >= seeds for r in rows)}
    return out


def run_costs(root: str | Path, runs: Sequence[Run], weights: Sequence[str]) -> list[dict[str, Any]]:
    """One row per evaluated cell (task, layout, seed) of ``runs``: ``successes`` per weights kind as
    ``[k, n]``, and where the cell holds them, ``train_min``, ``samples_per_s`` (the median over the logged
    steps) and ``eval_s`` per kind (module docstring)."""
    cells: dict[tuple[str, str, int], dict[str, Any]] = {}
    for r in runs:
        row = cells.setdefault((r.task, r.layout, r.seed), {"task": r.task, "layout": r.layout, "seed": r.seed,
                                                             "successes": {}})
        row["successes"][r.weights] = [sum(r.outcomes.values()), len(r.outcomes)]
    for (task, layout, seed), row in cells.items():
        cell = Path(root) / task / f"{layout}-s{seed}"
        if (cell / "cost.json").is_file():
            cost = read_json(cell / "cost.json")
            row["train_min"] = cost["train_s"] / 60
            row["eval_s"] = {w: cost[f"eval_{w}_s"] for w in weights if f"eval_{w}_s" in cost}
        if (cell / "metrics.jsonl").is_file():
            speed = [m["samples_per_s"] for m in read_jsonl(cell / "metrics.jsonl") if "samples_per_s" in m]
            row["samples_per_s"] = statistics.median(speed) if speed else None
    return list(cells.values())


def costs_markdown(rows: Sequence[Mapping[str, Any]], weights: Sequence[str], tasks: Sequence[str],
                   layouts: Sequence[str]) -> list[str]:
    """Markdown lines of :func:`run_costs`, ordered by seed, then task and layout in the given orders."""
    lines = ["| task | layout | seed | " + " | ".join(f"success, {w}" for w in weights)
             + " | training | samples/s (median) | evaluation (" + " + ".join(weights) + ") |",
             "|---|---|---|" + "---|" * (len(weights) + 3)]
    for r in sorted(rows, key=lambda r: (r["seed"], tasks.index(r["task"]), layouts.index(r["layout"]))):
        ok = [f"{_pct(k / n)} ({k}/{n})" if (k, n) != (0, 0) else "-"
              for k, n in (r["successes"].get(w, (0, 0)) for w in weights)]
        train = f"{r['train_min']:.1f} min" if "train_min" in r else "-"
        speed = f"{r['samples_per_s']:.1f}" if r.get("samples_per_s") is not None else "-"
        ev = " + ".join(f"{r['eval_s'][w]} s" if w in r.get("eval_s", {}) else "-" for w in weights)
        lines.append(f"| {r['task']} | {r['layout']} | {r['seed']} | " + " | ".join(ok)
                     + f" | {train} | {speed} | {ev} |")
    return lines


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def markdown(result: Mapping[str, Any]) -> list[str]:
    """Markdown lines of one :func:`compare` result."""
    a, b = result["a"], result["b"]
    lines = [f"| task | role | {a} per seed | {b} per seed | pairs | only {a} / only {b} | McNemar p | Holm p |",
             "|---|---|---|---|---|---|---|---|"]
    for r in result["tasks"]:
        per = [", ".join(_pct(v) for _, v in sorted(r["rates"][lay].items())) or "-" for lay in (a, b)]
        p = "-" if r["mcnemar_p"] is None else f"{r['mcnemar_p']:.3g}"
        hp = f"{r['holm_p']:.3g}" if "holm_p" in r else "-"
        lines.append(f"| {r['task']} | {r['role']} | {per[0]} | {per[1]} | {r['pairs']} | {r['only_a']} / "
                     f"{r['only_b']} | {p} | {hp} |")
    pr = result["primary"]
    seeds = ", ".join(map(str, result["complete_seeds"])) or "none"
    if pr["ci95"] is None:
        verdict = "not testable yet (needs 2+ complete seeds)"
        if pr["difference"] is not None:
            verdict += f"; seed {seeds}: {100 * pr['difference']:+.1f} pp"
    else:
        lo, hi = pr["ci95"]
        verdict = (f"{100 * pr['difference']:+.1f} pp [t 95% {100 * lo:+.1f}, {100 * hi:+.1f}], p {pr['p']:.3g}: "
                   + ("supported" if pr["supported"] else "not supported"))
        if not pr["registered"]:
            verdict += (f" (preliminary: {len(result['complete_seeds'])} of the {result['seeds_required']} "
                        "seeds the registered test needs)")
    lines += ["", f"Primary ({result['weights']} weights; {a} - {b} averaged over "
              f"{', '.join(result['primary_tasks'])}; complete seeds {seeds}): {verdict}."]
    if result["incomplete_seeds"]:
        lines.append(f"Seeds not yet complete: {', '.join(map(str, result['incomplete_seeds']))}.")
    return lines


__all__ = ["Run", "compare", "costs_markdown", "load_runs", "markdown", "run_costs", "spread"]
