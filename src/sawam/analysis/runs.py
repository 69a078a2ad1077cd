"""Comparisons over training runs: each run of a recipe is one observation of its success rate.

An interval over evaluation episodes (Wilson, McNemar) says whether more episodes of *these* checkpoints would
change the answer; whether another training run of the same recipe would agree is a question about runs. At CPU
scale the second dominates (RESULTS.md: three runs of one recipe reach 75%, 63% and 37%), so ``sawam ablate``
(training seeds of one variant) and ``sawam robustness`` (``--group``: policies trained by one recipe) report both.

    runs = across_runs([(112, 150), (94, 150), (56, 150)])     # (successes, episodes) per training run
    d = run_difference([0.75, 0.50], [0.75, 0.63, 0.37])       # group A's runs minus group B's
"""
from __future__ import annotations

import statistics
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from ..intervals import excess_sd, mean_interval, welch_interval


def across_runs(runs: Sequence[tuple[int, int]]) -> dict:
    """``runs``: ``(successes, episodes)`` per training run, two or more. Returns the mean of the runs' rates with
    its Student t 95% interval (clipped to [0, 1]), their sample standard deviation ``sd``, and ``excess_sd``, the
    part of it the runs' own episode noise does not explain (:func:`sawam.intervals.excess_sd`)."""
    rates = [k / n for k, n in runs]
    m, lo, hi = mean_interval(rates)
    return {"runs": len(rates), "mean": m, "ci95": [max(0.0, lo), min(1.0, hi)], "sd": statistics.stdev(rates),
            "excess_sd": excess_sd([k for k, _ in runs], [n for _, n in runs])}


def run_difference(a: Sequence[float], b: Sequence[float]) -> dict:
    """Mean of ``a`` minus mean of ``b`` (per-run values, e.g. success rates or drops, two or more each) with
    Welch's 95% interval (clipped to [-1, 1]); ``separated``: the interval excludes 0."""
    d, lo, hi = welch_interval(list(a), list(b))
    return {"runs": [len(a), len(b)], "difference": d, "ci95": [max(-1.0, lo), min(1.0, hi)],
            "separated": lo > 0 or hi < 0}


def paired_run_difference(a: Sequence[float], b: Sequence[float]) -> dict:
    """Runs matched in pairs (``a[i]`` and ``b[i]`` trained with the same seed on the same data): the mean of the
    per-pair differences with a Student t 95% interval over pairs (clipped to [-1, 1]); two or more pairs."""
    if len(a) != len(b):
        raise ValueError(f"paired_run_difference: expected as many runs in each group, got {len(a)} and {len(b)}")
    d, lo, hi = mean_interval([x - y for x, y in zip(a, b)])
    return {"pairs": len(a), "difference": d, "ci95": [max(-1.0, lo), min(1.0, hi)], "separated": lo > 0 or hi < 0}


def group_comparisons(groups: Mapping[str, Sequence[str]], axes: Iterable[str],
                      cells: Sequence[Mapping[str, Any]], nominal: str = "nominal") -> list[dict[str, Any]]:
    """``sawam robustness --group``. ``cells``: ``{"axis", "policy", "successes", "episodes"}`` rows (others
    ignored); ``nominal``: the unperturbed axis. Per axis (when groups are given): each group's success over its
    policies (:func:`across_runs`) with ``mean_drop`` (nominal minus the axis, rate units), and the first group
    minus each other one in ``success`` and (perturbed axes) ``drop``, Welch over runs, and, when the two
    groups have as many runs, ``paired_success``: member ``i`` of one matched with member ``i`` of the other
    (list them in training-seed order), :func:`paired_run_difference`. Axes a group lacks a cell of are left out."""
    by = {(c["axis"], c["policy"]): c for c in cells if "successes" in c}
    rate = {k: c["successes"] / c["episodes"] for k, c in by.items()}
    names, out = list(groups), []
    for axis in axes if groups else ():
        summary, rates, drops = {}, {}, {}
        for g, members in groups.items():
            if not all((axis, m) in by for m in members):
                continue
            rates[g] = [rate[(axis, m)] for m in members]
            summary[g] = across_runs([(by[(axis, m)]["successes"], by[(axis, m)]["episodes"]) for m in members])
            if axis != nominal and all((nominal, m) in by for m in members):
                drops[g] = [rate[(nominal, m)] - r for m, r in zip(members, rates[g])]
                summary[g]["mean_drop"] = sum(drops[g]) / len(drops[g])
        diffs = []
        for other in names[1:]:
            if names[0] in rates and other in rates:
                d = {"a": names[0], "b": other, "success": run_difference(rates[names[0]], rates[other])}
                if names[0] in drops and other in drops:
                    d["drop"] = run_difference(drops[names[0]], drops[other])
                if len(rates[names[0]]) == len(rates[other]):
                    d["paired_success"] = paired_run_difference(rates[names[0]], rates[other])
                diffs.append(d)
        if summary:
            out.append({"axis": axis, "groups": summary, "differences": diffs})
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def groups_markdown(rows: Sequence[Mapping[str, Any]], members: Mapping[str, Sequence[str]]) -> list[str]:
    """Markdown lines of :func:`group_comparisons` (``[]`` without groups)."""
    if not rows:
        return []
    lines = ["", "Across training runs (groups: " + "; ".join(f"{g} = {', '.join(m)}" for g, m in
             members.items()) + "): each run's success one observation; mean [Student t 95%] and "
             "the first group minus each other one [Welch 95%], in success and in drop.", "",
             "| axis | group | runs | mean success [t 95%] | run sd (beyond episodes) | mean drop |", "|---|---|---|---|---|---|"]
    for r in rows:
        for g, s in r["groups"].items():
            drop = "-" if "mean_drop" not in s else f"{100 * s['mean_drop']:+.0f} pp"
            lines.append(f"| {r['axis']} | {g} | {s['runs']} | {_pct(s['mean'])} [{_pct(s['ci95'][0])}, "
                         f"{_pct(s['ci95'][1])}] | {_pct(s['sd'])} ({_pct(s['excess_sd'])}) | {drop} |")
    lines += ["", "| axis | A minus B | success difference [Welch 95%] | drop difference [Welch 95%] | "
              "success difference, runs paired in listed order [t 95%] |", "|---|---|---|---|---|"]
    for r in rows:
        for d in r["differences"]:
            parts = [f"{100 * x['difference']:+.1f} pp [{100 * x['ci95'][0]:+.0f}, {100 * x['ci95'][1]:+.0f}]"
                     + (" separated" if x["separated"] else "") if x else "-"
                     for x in (d["success"], d.get("drop"), d.get("paired_success"))]
            lines.append(f"| {r['axis']} | {d['a']} - {d['b']} | {parts[0]} | {parts[1]} | {parts[2]} |")
    return lines


__all__ = ["across_runs", "group_comparisons", "groups_markdown", "paired_run_difference", "run_difference"]
