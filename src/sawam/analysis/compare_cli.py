"""``sawam compare``: the pre-registered layout comparison over tasks and training seeds (sawam.analysis.compare).

    sawam compare results/metaworld_geometry --primary pick-place,push,coffee-push,stick-push \\
        --controls button-press-topdown,handle-press [--layouts sawam,rgb_only] [--weights raw,ema] [--seeds 3]
        [--out DIR]

Prints the per-task table and the primary test per weights kind, the run-to-run spread of each kind, then
every run's successes and costs (training minutes, samples/s, evaluation seconds, from run.sh's records); with
``--out`` also writes ``compare.md`` and ``compare.json`` there (atomically).
"""
from __future__ import annotations

import json
from pathlib import Path

from ..experiment import DEFAULT, name_list
from ..io import atomic_path
from .compare import compare, costs_markdown, load_runs, markdown, run_costs, spread


def _spread_lines(s: dict, seeds: int) -> list[str]:
    kinds = s["weights"]
    lines = ["| task | layout | " + " | ".join(f"sd over seeds ({w})" for w in kinds) + " |",
             "|---|---|" + "---|" * len(kinds)]
    for r in s["groups"]:
        lines.append(f"| {r['task']} | {r['layout']} | " + " | ".join(f"{100 * r[w]:.1f} pp" for w in kinds) + " |")
    mean = ", ".join(f"{w} {'-' if v is None else f'{100 * v:.1f} pp'}" for w, v in s["mean_sd"].items())
    lines += ["", f"Mean sd: {mean} ({len(s['groups'])} task x layout groups with 2+ seeds)."]
    if "success_difference" in s:
        d = s["success_difference"]
        lines.append(f"Success {kinds[-1]} - {kinds[0]} over {s['runs']} runs: {100 * d['difference']:+.1f} pp "
                     f"[t 95% {100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}].")
    if "adopt" in s:
        ad = s["adopt"]
        why = (f"mean sd {'lower' if ad['lower_spread'] else 'not lower'}; success difference's upper bound "
               f"{'above' if ad['not_worse'] else 'at or below'} 0")
        verdict = f"{'adopted' if ad['adopted'] else 'not adopted'} ({why})"
        if not ad["registered"]:
            verdict = f"preliminary (fewer than {seeds} seeds in some group), {verdict}"
        lines.append(f"Adopt {ad['kind']}: {verdict}.")
    return lines


def cmd_compare(args) -> int:
    if args.seeds < 2:
        raise ValueError(f"--seeds: the registered t tests need 2 or more training seeds, got {args.seeds}")
    if len(args.layouts) != 2:
        raise ValueError(f"--layouts: expected two layouts A,B, got {','.join(args.layouts)!r}")
    a, b = args.layouts
    controls = args.controls or ()
    tasks = list(dict.fromkeys(args.primary + controls))
    runs = load_runs(args.root, tasks, (a, b), args.weights)
    if not runs:
        raise FileNotFoundError(f"{args.root}: no records TASK/LAYOUT-sSEED/eval_WEIGHTS/eval_TASK.json for tasks "
                                f"{', '.join(tasks)}, layouts {a}, {b}, weights {', '.join(args.weights)}")
    results = [compare(runs, a, b, args.primary, controls, w, args.seeds) for w in args.weights]
    lines = []
    for r in results:
        lines += [f"## {a} - {b}, {r['weights']} weights", "", *markdown(r), ""]
    s = spread(runs, args.weights, args.seeds) if len(args.weights) > 1 else None
    if s is not None:
        lines += [f"## Run-to-run spread, {' vs '.join(args.weights)}", "", *_spread_lines(s, args.seeds), ""]
    costs = run_costs(args.root, runs, args.weights)
    lines += ["## Runs: success and costs", "", *costs_markdown(costs, args.weights, tasks, (a, b)), ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        with atomic_path(out / "compare.md") as tmp:
            tmp.write_text(text)
        with atomic_path(out / "compare.json") as tmp:
            tmp.write_text(json.dumps({"comparisons": results, "spread": s, "runs": costs}, indent=1) + "\n")
    return 0


def register(subparsers) -> None:
    """Add ``compare`` to an ``argparse`` subparsers object."""
    help = "the pre-registered comparison of two layouts over tasks and training seeds (paired t, McNemar, Holm)"
    p = subparsers.add_parser("compare", help=help, description=help[0].upper() + help[1:] + ".")
    p.add_argument("root", help="records ROOT/TASK/LAYOUT-sSEED/eval_WEIGHTS/eval_TASK.json "
                                "(results/metaworld_geometry/run.sh writes them)")
    p.add_argument("--primary", type=name_list, required=True, help="comma list of the tasks the hypothesis averages")
    p.add_argument("--controls", type=name_list, help="comma list of control tasks (reported, not in the primary test)")
    p.add_argument("--layouts", type=name_list, default="sawam,rgb_only", help="layout A,B (A minus B)" + DEFAULT)
    p.add_argument("--weights", type=name_list, default="raw,ema",
                   help="weights kinds, the first primary (raw: policy_raw, ema: the average)" + DEFAULT)
    p.add_argument("--seeds", type=int, default=3,
                   help="training seeds the registered tests need; with fewer, verdicts are marked preliminary"
                   + DEFAULT)
    p.add_argument("--out", help="folder for compare.md and compare.json")
    p.set_defaults(fn=cmd_compare)
