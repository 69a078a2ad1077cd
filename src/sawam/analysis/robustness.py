"""``sawam robustness``: policies x LIBERO-Plus-style perturbation axes on the same seeded episodes.

    from sawam.analysis.robustness import RobustnessConfig, run_robustness
    table = run_robustness(RobustnessConfig(task="Lift", policies={"sawam": "runs/sawam/policy"},
                                            episodes=10, out="results/robustness_lift"))

Every policy plays episodes ``0 .. episodes-1`` of run seed ``seed`` on the nominal task and under each axis
(:data:`sawam.sim.perturb.AXES`, or ``axis_specs``); episode ``i`` resets the env, the policy and the
perturbation from ``episode_seed(seed, i)``, so each cell of one axis sees the same initial states, camera
offsets, lights, colours and instructions for every policy (checked: ``identical_episodes``). The
language axis is skipped for a policy that ignores its instruction (``metadata.uses_instruction`` False: the
scripted expert, the random policy) and reported as such.

Output folder: ``robustness.json`` (format ``sawam-robustness-v1``: the config, the policies, the axes and
one cell per (axis, policy): successes, Wilson 95% interval, drop from nominal in percentage points, every
episode), ``robustness.md`` (the table) and ``robustness.png`` (bars with the intervals). Each finished cell
is also written to ``cells/POLICY__AXIS.json`` as it completes; a rerun with the same settings reuses
matching cells (an interrupted run resumes) and recomputes those whose settings differ.

Failure records (``failure_records=True``, ``--failure-records``): every evaluated cell also writes one
``sawam-rollout-v1`` record per episode (:mod:`sawam.sim.probe`, as ``sawam eval --failure-records``) into
``failure_records/POLICY/AXIS/``, the folders ``sawam failure --rollouts`` reads; the cell lists its record
files (``failure_records``) and each episode row gets its ``grasp_step``, ``object_error`` and record name.
Each such cell is one :func:`~sawam.sim.evaluate.evaluate` (``evaluate_perturbations`` offers no records), of
the policy spec (a folder or server is loaded / connected once per cell). Resume: without the option a
matching cell is reused whether or not it has records; with it, a matching cell is reused only when all its
record files exist, otherwise it is played again with records (the outcomes are the same: records change
no action) and replaces the cell; record files of the cell's folder that the new cell does not list (an
earlier run with other settings) are removed before the cell is written.

Groups (``groups``, ``--group NAME=P1,P2,...``): policies that are training runs of one recipe (say three
training seeds of SA-WAM and three of RGB-only). Per axis, each group's mean success over its runs with a
Student t 95% interval and its mean drop, and the first group minus each other one, in success and in drop,
with Welch's interval over runs (:mod:`sawam.analysis.runs`): the comparison that says whether another training
run would agree, which a paired test of two checkpoints does not. Groups of as many runs, listed in training-seed
order, are also compared run by run: the mean per-pair difference with a t interval over pairs, and a McNemar row
for each matched pair in ``paired``.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..intervals import mcnemar_exact
from ..io import atomic_path
from ..protocols import Closable, Policy, check_policy
from ..sim.evaluate import (
    EvalConfig,
    episode_count,
    episode_rows,
    evaluate,
    evaluate_perturbations,
    load_policy,
    wilson_interval,
)
from ..sim.perturb import AXES, parse_perturbations
from ..sim.simulators import simulator
from .runs import group_comparisons, groups_markdown

FORMAT = "sawam-robustness-v1"
NOMINAL = "nominal"


@dataclass
class RobustnessConfig:
    """``policies``: name -> policy spec (a folder, ``expert[:NOISE]``, ``random``, ``http://...``);
    ``axes``: axis names evaluated besides nominal (default: all of :data:`AXES`); ``axis_specs``: name ->
    perturbation string, overriding or adding axes; ``episodes`` per cell, from run seed ``seed``;
    ``horizon``: step budget (None: the task's); ``threads``: torch threads (same value: identical results);
    ``failure_records``: also write the failure-probe records of every evaluated cell (module docstring);
    ``groups``: group name -> two or more policy names, training runs of one recipe (module docstring);
    ``sim``: the simulator of ``task`` (:mod:`sawam.sim.simulators`); by default only the axes it supports."""

    task: str
    policies: Mapping[str, Any]
    out: str
    axes: Sequence[str] | None = None
    axis_specs: Mapping[str, str] = field(default_factory=dict)
    episodes: int = 10
    seed: int = 100
    horizon: int | None = None
    threads: int | None = 1
    workers: int = 1
    batch: int = 1  # environments in lockstep per process (sawam.sim.lockstep); same results
    progress: bool = True
    failure_records: bool = False
    groups: Mapping[str, Sequence[str]] = field(default_factory=dict)
    sim: str = "robosuite"

    def __post_init__(self) -> None:
        if not self.policies:
            raise ValueError("robustness needs at least one policy")
        for g, members in self.groups.items():
            unknown = [m for m in members if m not in self.policies]
            if unknown or len(set(members)) < 2:
                raise ValueError(f"group {g!r}: expected two or more of the policies {list(self.policies)}, "
                                 f"got {list(members)}" + (f" ({unknown} unknown)" if unknown else ""))
        self.groups = {g: list(dict.fromkeys(m)) for g, m in self.groups.items()}
        for name in self.policies:
            if not name or "/" in name or "__" in name or name != name.strip():
                raise ValueError(f"policy name {name!r}: expected a short name without '/', '__' or spaces")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        known = {**AXES, **dict(self.axis_specs)}
        sim = simulator(self.sim)
        sim.check_task(self.task)
        supported = [a for a in known if all(k in sim.perturbations for k in parse_perturbations(known[a]).to_dict())]
        axes = list(self.axes) if self.axes is not None else supported
        unknown = [a for a in axes if a not in known]
        if unknown:
            raise ValueError(f"unknown robustness axes {unknown}; known: {sorted(known)} (add one with axis_specs)")
        if NOMINAL in axes or NOMINAL in self.axis_specs:
            raise ValueError(f"{NOMINAL!r} is always evaluated and cannot be redefined")
        self.axes = list(dict.fromkeys(axes))
        for a in self.axes:  # fail now, not after an hour of rollouts
            if not parse_perturbations(known[a]).active:
                raise ValueError(f"axis {a!r}: perturbation {known[a]!r} perturbs nothing")
            if a not in supported:
                raise ValueError(f"axis {a!r} ({known[a]}): {self.sim} supports only the axes {supported}")

    def axis_table(self) -> dict[str, dict[str, float]]:
        """Axis name -> perturbation (``{}`` for nominal), in evaluation order."""
        known = {**AXES, **dict(self.axis_specs)}
        return {NOMINAL: {}, **{a: parse_perturbations(known[a]).to_dict() for a in self.axes}}


def conditions_on_text(policy: Policy) -> bool:
    """Whether a policy reads the instruction: its metadata's ``uses_instruction`` (False for the scripted
    experts and the random policy; a SAWAMPolicy embeds it; a policy server reports its policy's)."""
    return check_policy(policy).metadata.uses_instruction


def _spec_name(spec: Any) -> str:
    return str(spec) if isinstance(spec, (str, os.PathLike)) else type(spec).__name__


def _cell_key(cfg: RobustnessConfig, policy: str, axis: str, perturb: Mapping[str, float]) -> dict[str, Any]:
    key = {"task": cfg.task, "policy": policy, "spec": _spec_name(cfg.policies[policy]), "axis": axis,
           "perturbations": dict(perturb), "episodes": cfg.episodes, "seed": cfg.seed, "horizon": cfg.horizon,
           "threads": cfg.threads}
    return key if cfg.sim == "robosuite" else {**key, "sim": cfg.sim}  # robosuite cells stored before keep their key


def _write_json(path: Path, data: Any) -> None:
    with atomic_path(path) as tmp:  # values JSON lacks (paths) become strings
        tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")


def _cached_cell(path: Path, key: Mapping[str, Any]) -> dict[str, Any] | None:
    """The stored cell at ``path`` if it was made with exactly ``key``'s settings, else None."""
    if not path.is_file():
        return None
    try:
        cell = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # a damaged file is recomputed (and replaced atomically)
    return cell if cell.get("key") == json.loads(json.dumps(key)) else None


def _episode_rows(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    keep = ("index", "episode_seed", "success", "length", "perturbation", "grasp_step", "object_error")
    rows = [{k: r[k] for k in keep if k in r} for r in episode_rows(report)]
    for row, r in zip(rows, episode_rows(report)):
        if r.get("failure_record"):
            row["failure_record"] = Path(r["failure_record"]).name
    return rows


def _cell(report: Mapping[str, Any]) -> dict[str, Any]:
    return {"successes": int(sum(r["success"] for r in episode_rows(report))), "episodes": episode_count(report),
            "mean_length": report["mean_length"], "wall_s": report["wall_s"],
            "episodes_detail": _episode_rows(report)}


def records_dir(out: str | os.PathLike, policy: str, axis: str) -> Path:
    """The folder of one cell's failure records (``sawam failure --rollouts`` reads it)."""
    return Path(out) / "failure_records" / policy / axis


def _has_records(cell: Mapping[str, Any], out: Path) -> bool:
    """Whether a stored cell lists one failure record per episode and all those files exist."""
    if "skipped" in cell:
        return True  # nothing was played, nothing to record
    info = cell.get("failure_records")
    if not isinstance(info, Mapping) or len(info.get("files", ())) != cell.get("episodes"):
        return False
    return all((out / info["dir"] / f).is_file() for f in info["files"])


def _records_info(report: Mapping[str, Any], folder: Path, out: Path) -> dict[str, Any]:
    """The cell's ``failure_records`` entry; removes record files of ``folder`` that this cell does not list."""
    files = [Path(r["failure_record"]).name for r in episode_rows(report) if r.get("failure_record")]
    if len(files) != episode_count(report):
        raise RuntimeError(f"{folder}: {len(files)} failure records for {episode_count(report)} episodes")
    for f in folder.iterdir():
        if f.suffix in (".npz", ".json") and not f.name.startswith(".") and f.name not in files:
            f.unlink()  # a record of an earlier run with other settings: `sawam failure` would read it
    summary = report.get("failure_records", {})
    return {"dir": folder.relative_to(out).as_posix(), "camera": summary.get("camera"), "files": files,
            "with_error": summary.get("with_error"), "no_grasp": summary.get("no_grasp")}


def _policy_cells(cfg: RobustnessConfig, name: str, axes: Mapping[str, Mapping[str, float]],
                  out: Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]], int]:
    """``(policy info, axis -> cell, cells reused)`` of one policy: stored cells whose settings match are
    reused (when all are, and they record whether the policy reads its instruction, the policy is not even
    loaded: a table can be rebuilt from cells whose checkpoints are gone), the language cell of a policy that
    ignores its instruction is skipped, the rest are evaluated with one policy load (:func:`~sawam.sim.evaluate.evaluate_perturbations`; with failure records one
    :func:`~sawam.sim.evaluate.evaluate` per cell) and each is written as it finishes."""
    spec = cfg.policies[name]
    keys = {axis: _cell_key(cfg, name, axis, perturb) for axis, perturb in axes.items()}
    path = {axis: out / "cells" / f"{name}__{axis}.json" for axis in axes}
    stored = {axis: _cached_cell(path[axis], keys[axis]) for axis in axes}
    if cfg.failure_records:  # results without records: played again, with them
        stored = {a: c if c is not None and _has_records(c, out) else None for a, c in stored.items()}
    flags = {c.get("conditions_on_text") for c in stored.values() if c is not None}
    if None not in stored.values() and len(flags) == 1 and None not in flags:
        # every cell is stored with what the policy reads: nothing to play, so the checkpoint is not needed
        return {"spec": _spec_name(spec), "conditions_on_text": flags.pop()}, stored, len(stored)
    policy = load_policy(spec, cfg.task, cfg.sim)  # once: what it reads, and (one worker) the object that plays
    text = conditions_on_text(policy)
    info = {"spec": _spec_name(spec), "conditions_on_text": text}
    cells: dict[str, dict[str, Any]] = {}
    todo, reused = {}, 0
    for axis, perturb in axes.items():
        if stored[axis] is not None:
            cells[axis], reused = stored[axis], reused + 1
        elif perturb.get("language", 0) > 0 and not text:
            cells[axis] = {"key": keys[axis], "conditions_on_text": text, "skipped": "the policy ignores the instruction"}
            _write_json(path[axis], cells[axis])
        else:
            todo[axis] = ",".join(f"{k}={v}" for k, v in perturb.items())

    def finished(axis: str, report: Mapping[str, Any]) -> None:
        cells[axis] = {"key": keys[axis], "conditions_on_text": text, **_cell(report)}
        if cfg.failure_records:
            cells[axis]["failure_records"] = _records_info(report, records_dir(out, name, axis), out)
        _write_json(path[axis], cells[axis])
        if cfg.progress:
            rec = cells[axis].get("failure_records")
            note = f"; {rec['with_error']} records with an object error in {rec['dir']}" if rec else ""
            print(f"robustness {cfg.task}: {name} / {axis}: {_cell_text(cells[axis])}{note}", flush=True)

    if todo:
        ecfg = EvalConfig(task=cfg.task, sim=cfg.sim, episodes=cfg.episodes, seeds=(cfg.seed,), horizon=cfg.horizon,
                          workers=cfg.workers, batch=cfg.batch, threads=cfg.threads, progress=cfg.progress)
        if not cfg.failure_records:
            evaluate_perturbations(policy if cfg.workers <= 1 else spec, ecfg, todo, on_report=finished)
            return info, {a: cells[a] for a in axes}, reused
        play = spec if isinstance(spec, (str, os.PathLike)) or cfg.workers > 1 else policy
        if play is not policy and isinstance(policy, Closable):
            policy.close()  # each cell's evaluate() loads (and closes) its own
        for axis, perturb in todo.items():
            rec = str(records_dir(out, name, axis))
            finished(axis, evaluate(play, dataclasses.replace(ecfg, perturb=perturb, failure_records=rec)))
    elif isinstance(policy, Closable):
        policy.close()
    return info, {a: cells[a] for a in axes}, reused


def run_robustness(cfg: RobustnessConfig) -> dict[str, Any]:
    """Evaluate every (axis, policy) cell (reusing finished ones), write the JSON / markdown / plot; returns
    the table (see the module docstring)."""
    out = Path(cfg.out)
    axes = cfg.axis_table()
    t0 = time.perf_counter()
    cells: list[dict[str, Any]] = []
    policies: dict[str, dict[str, Any]] = {}
    reused = 0
    for name in cfg.policies:
        policies[name], by_axis, n = _policy_cells(cfg, name, axes, out)
        reused += n
        cells += [{"axis": a, "policy": name, **{k: v for k, v in c.items() if k != "key"}} for a, c in by_axis.items()]
    table = build_table(cfg, axes, policies, cells)
    table["wall_s"] = time.perf_counter() - t0
    table["cells_reused"] = reused
    write_outputs(table, out)
    return table


def run_robustness_seeds(cfg: RobustnessConfig, seeds: Sequence[int]) -> dict[str, Any]:
    """:func:`run_robustness` once per run seed, each in ``OUT/seed-S`` (resumable on its own), pooled into
    ``OUT/robustness.*``: a cell's successes, episodes and episode rows are those of all seeds together, so its
    Wilson interval is over ``episodes x len(seeds)`` episodes. One seed: :func:`run_robustness` in ``OUT``."""
    seeds = list(dict.fromkeys(int(s) for s in seeds))
    if not seeds:
        raise ValueError("robustness needs at least one run seed")
    if len(seeds) == 1:
        return run_robustness(dataclasses.replace(cfg, seed=seeds[0]))
    t0 = time.perf_counter()
    tables = [run_robustness(dataclasses.replace(cfg, seed=s, out=str(Path(cfg.out) / f"seed-{s}"))) for s in seeds]
    table = pool_tables(cfg, tables)
    table["wall_s"] = time.perf_counter() - t0
    table["cells_reused"] = sum(t["cells_reused"] for t in tables)
    write_outputs(table, cfg.out)
    return table


def pool_tables(cfg: RobustnessConfig, tables: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One table from per-seed tables of the same policies and axes (see :func:`run_robustness_seeds`)."""
    first = tables[0]
    pooled: dict[tuple[str, str], dict[str, Any]] = {}
    for t in tables:
        if list(t["axes"]) != list(first["axes"]) or list(t["policies"]) != list(first["policies"]):
            raise ValueError(f"seed {t['seed']}: other axes or policies than seed {first['seed']}")
        for c in t["cells"]:
            key = (c["axis"], c["policy"])
            if "successes" not in c:
                pooled.setdefault(key, {k: c[k] for k in ("axis", "policy", "skipped")})
                continue
            p = pooled.setdefault(key, {"axis": c["axis"], "policy": c["policy"], "successes": 0, "episodes": 0,
                                        "wall_s": 0.0, "episodes_detail": []})
            p["successes"] += int(c["successes"])
            p["episodes"] += int(c["episodes"])
            p["wall_s"] += float(c["wall_s"])
            p["episodes_detail"] += list(c["episodes_detail"])
    for p in pooled.values():
        if "episodes_detail" in p:
            p["mean_length"] = sum(e["length"] for e in p["episodes_detail"]) / len(p["episodes_detail"])
    table = build_table(cfg, first["axes"], first["policies"], list(pooled.values()))
    table.update(episodes=cfg.episodes * len(tables), seed=[t["seed"] for t in tables])
    return table


def build_table(cfg: RobustnessConfig, axes: Mapping[str, Mapping[str, float]], policies: Mapping[str, Any],
                cells: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Add rate, Wilson 95% interval and drop from nominal (percentage points, positive = worse) to every
    evaluated cell, and per axis whether all policies played identical episodes."""
    nominal = {c["policy"]: c["successes"] / c["episodes"] for c in cells if c["axis"] == NOMINAL and "successes" in c}
    rows = []
    for c in cells:
        row = dict(c)
        if "successes" in c:
            k, n = int(c["successes"]), int(c["episodes"])
            row["success_rate"] = k / n
            row["ci95"] = list(wilson_interval(k, n))
            base = nominal.get(c["policy"])
            row["drop_pp"] = None if base is None else 100.0 * (base - k / n)
        rows.append(row)
    same = {}
    for axis in axes:
        plays = [[(e["episode_seed"], json.dumps(e.get("perturbation"), sort_keys=True)) for e in r["episodes_detail"]]
                 for r in rows if r["axis"] == axis and "episodes_detail" in r]
        same[axis] = all(p == plays[0] for p in plays)
    return {"format": FORMAT, "task": cfg.task, "episodes": cfg.episodes, "seed": cfg.seed, "horizon": cfg.horizon,
            "threads": cfg.threads, "policies": dict(policies), "axes": {a: dict(p) for a, p in axes.items()},
            "identical_episodes": same, "cells": rows, "paired": _paired_rows(cfg, axes, list(policies), rows),
            "group_members": {g: list(m) for g, m in cfg.groups.items()},
            "groups": group_comparisons(cfg.groups, axes, rows)}


def _paired_rows(cfg: RobustnessConfig, axes: Iterable[str], names: Sequence[str],
                 rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The first policy against each other one, then (groups of as many runs) the first group's member ``i``
    against each other group's member ``i``, each pair once."""
    pairs = [(names[0], n) for n in names[1:]] if names else []
    groups = list(cfg.groups.values())
    for other in groups[1:]:
        if len(other) == len(groups[0]):
            pairs += [p for p in zip(groups[0], other) if p not in pairs]
    out = []
    for a, b in pairs:
        out += paired_comparisons(axes, [a, b], rows)
    return sorted(out, key=lambda r: list(axes).index(r["axis"]))


def _outcomes(cell: Mapping[str, Any]) -> dict[tuple[int, str], bool]:
    """``(episode seed, perturbation) -> success`` of a cell's episodes."""
    return {(int(e["episode_seed"]), json.dumps(e.get("perturbation"), sort_keys=True)): bool(e["success"])
            for e in cell["episodes_detail"]}


def paired_comparisons(axes: Iterable[str], names: Sequence[str], cells: Sequence[Mapping[str, Any]]
                       ) -> list[dict[str, Any]]:
    """Per axis, the first policy against each other one on the episodes both played (the same seeds and
    perturbations): how many only one of them solved, and the two-sided exact McNemar p of that split."""
    by = {(c["axis"], c["policy"]): c for c in cells if "episodes_detail" in c}
    out = []
    for axis in axes:
        a = by.get((axis, names[0])) if names else None
        for other in names[1:]:
            b = by.get((axis, other))
            if a is None or b is None:
                continue
            oa, ob = _outcomes(a), _outcomes(b)
            shared = [k for k in oa if k in ob]
            only_a = sum(oa[k] and not ob[k] for k in shared)
            only_b = sum(ob[k] and not oa[k] for k in shared)
            out.append({"axis": axis, "a": names[0], "b": other, "episodes": len(shared), "only_a": only_a,
                        "only_b": only_b, "both": sum(oa[k] and ob[k] for k in shared),
                        "mcnemar_p": mcnemar_exact(only_a, only_b)})
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _cell_text(c: Mapping[str, Any]) -> str:
    if "skipped" in c:
        return f"n/a ({c['skipped']})"
    k, n = int(c["successes"]), int(c["episodes"])
    lo, hi = wilson_interval(k, n)
    return f"{_pct(k / n)} [{_pct(lo)}, {_pct(hi)}] ({k}/{n})"


def _seeds_text(seed: int | Sequence[int]) -> str:
    seeds = [seed] if isinstance(seed, int) else list(seed)
    return ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(str(s) for s in seeds)


def _axis_text(perturb: Mapping[str, float]) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in perturb.items()) or "-"


def markdown_table(table: Mapping[str, Any]) -> str:
    """The table as markdown: one row per axis; per policy its success [Wilson 95%] (k/n) and the drop."""
    names = list(table["policies"])
    by = {(c["axis"], c["policy"]): c for c in table["cells"]}
    horizon = table["horizon"] if table["horizon"] is not None else "the task's"
    lines = [f"# Robustness: {table['task']}",
             "",
             f"{table['episodes']} episodes per cell (run {_seeds_text(table['seed'])}, the same episodes for every policy), "
             f"step budget {horizon}, torch threads {table['threads']}. Success [Wilson 95% interval] (successes/"
             f"episodes); drop = nominal minus perturbed success in percentage points (positive = worse).",
             "",
             "| axis | perturbation | " + " | ".join(f"{n} | {n} drop" for n in names) + " |",
             "|---|---|" + "---|---|" * len(names)]
    for axis, perturb in table["axes"].items():
        parts = []
        for n in names:
            c = by.get((axis, n))
            if c is None:
                parts += ["-", "-"]
                continue
            drop = c.get("drop_pp")
            parts += [_cell_text(c), "-" if axis == "nominal" or drop is None else f"{drop:+.0f} pp"]
        lines.append(f"| {axis} | {_axis_text(perturb)} | " + " | ".join(parts) + " |")
    paired = table.get("paired") or []
    if paired:
        lines += ["", "Paired, on the same episodes: how many only one policy solved, and the two-sided exact McNemar "
                  "p of that split (one test per row: compare p with 0.05 divided by the number of rows).", "",
                  "| axis | A | B | episodes | only A | only B | both | McNemar p |", "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['axis']} | {r['a']} | {r['b']} | {r['episodes']} | {r['only_a']} | {r['only_b']} | "
                  f"{r['both']} | {r['mcnemar_p']:.3g} |" for r in paired]
    lines += groups_markdown(table.get("groups") or [], table.get("group_members") or {})
    lines.append("")
    for n, p in table["policies"].items():
        lines.append(f"- `{n}`: `{p['spec']}`" + ("" if p["conditions_on_text"] else
                                                  " (ignores the instruction: no language cell)"))
    recs = [c["failure_records"] for c in table["cells"] if c.get("failure_records")]
    if recs:
        lines.append(f"- failure records (`sawam failure --rollouts`): {sum(len(r['files']) for r in recs)} in "
                     f"`failure_records/POLICY/AXIS/`, {sum(r['with_error'] or 0 for r in recs)} with an object error")
    bad = [a for a, ok in table["identical_episodes"].items() if not ok]
    if bad:
        lines.append(f"- WARNING: the policies did not play identical episodes on axes {bad}")
    return "\n".join(lines) + "\n"


def write_outputs(table: Mapping[str, Any], out: str | os.PathLike) -> dict[str, Path]:
    """``robustness.json``, ``robustness.md`` and ``robustness.png`` in ``out`` (each written atomically)."""
    from .plots import plot_robustness

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "robustness.json", "markdown": out / "robustness.md", "plot": out / "robustness.png"}
    _write_json(paths["json"], table)
    with atomic_path(paths["markdown"]) as tmp:
        tmp.write_text(markdown_table(table))
    with atomic_path(paths["plot"]) as tmp:
        plot_robustness(table, tmp)
    return paths
