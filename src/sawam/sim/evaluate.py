"""Closed-loop evaluation of a policy in a robosuite task: success per seed with 95% intervals.

    from sawam.sim.evaluate import EvalConfig, evaluate
    report = evaluate("runs/policy", EvalConfig("Lift", episodes=50, seeds=(0, 1, 2), workers=4))

``policy``: a policy folder (:class:`~sawam.policy.SAWAMPolicy`), ``http(s)://...`` (a
:class:`~sawam.client.PolicyClient`), ``expert`` / ``expert:NOISE`` (the scripted expert), ``random``,
a picklable zero-argument factory, or (one worker only) a policy object. A policy has ``reset(seed)``
and ``predict_chunk(obs, return_future=...)`` (chunks of ``n_exec`` actions are executed from its
queue; the scene is rendered only when a new chunk is needed) and/or ``select_action(obs)``
(rendered every step). ``needs_observation = False`` (experts, random) skips rendering;
``attach(env)`` gives privileged access to the :class:`~sawam.sim.env.SimEnv`.

Failure analysis (:mod:`sawam.sim.probe`): ``failure_records=DIR`` writes one ``sawam-rollout-v1`` record
per rollout (predicted vs realised depth of ``failure_camera`` inside the target object's mask, at the
chunk predicted at / right after the grasp attempt) for ``sawam failure``; ``monitor=THRESHOLD`` runs
:class:`~sawam.analysis.failure.FailureMonitor` online on every chunk and reports flagged rollouts.

Determinism: episode ``i`` of seed ``s`` resets the env, the policy and the perturbations with
``episode_seed(s, i)``, so results do not depend on the worker count or order. Workers are spawned
processes, each with its own env and GL context; a neural policy is bit-identical across worker
counts when ``threads`` (torch threads per episode runner) is the same.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..batch import to_numpy
from .perturb import Perturbation, PerturbationSpec, parse_perturbations


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode ``index`` under run seed ``seed`` (a 32-bit hash of both)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95% interval of a success rate (well-behaved at 0% and 100%)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class EvalConfig:
    """``cameras`` / ``image_size``: None -> the policy's (else wrist+agentview at 128 px).
    ``videos``: rollout videos for the first ``videos`` episodes of each seed, into ``video_dir``.
    ``failure_records``: folder for one failure record per rollout; ``failure_camera``: its camera;
    ``failure_horizon``: steps from the evaluated chunk to the compared frame (None: the policy's
    ``action_horizon``; only policies without a world model may set another); ``monitor``: threshold (m)
    of the online early-failure monitor (None: off)."""

    task: str
    episodes: int = 50
    seeds: Sequence[int] = (0, 1, 2)
    cameras: Sequence[str] | None = None
    image_size: tuple[int, int] | None = None
    horizon: int | None = None
    n_exec: int | None = None
    workers: int = 1
    threads: int | None = None
    perturb: PerturbationSpec | str | None = None
    video_dir: str | None = None
    videos: int = 0
    out: str | None = None
    progress: bool = True
    failure_records: str | None = None
    failure_camera: str = "wrist"
    failure_horizon: int | None = None
    monitor: float | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.perturb, str) or self.perturb is None:
            self.perturb = parse_perturbations(self.perturb)
        self.seeds = tuple(int(s) for s in self.seeds)
        if self.episodes < 1 or not self.seeds:
            raise ValueError("need episodes >= 1 and at least one seed")


def load_policy(spec: Any, task: str):
    """A policy object from a spec (see the module docstring)."""
    from .experts import ExpertPolicy, RandomPolicy

    if not isinstance(spec, (str, os.PathLike)):
        is_policy = hasattr(spec, "select_action") or hasattr(spec, "predict_chunk")
        return spec if is_policy and not isinstance(spec, type) else spec()
    spec = str(spec)
    if spec == "random":
        return RandomPolicy()
    if spec == "expert" or spec.startswith("expert:"):
        return ExpertPolicy(task, noise=float(spec.partition(":")[2] or 0.05))
    if spec.startswith(("http://", "https://")):
        from ..client import PolicyClient

        return PolicyClient(spec)
    from ..policy import SAWAMPolicy

    return SAWAMPolicy.from_pretrained(spec)


def policy_info(policy) -> dict[str, Any]:
    """cameras, image_size, n_exec of a SAWAMPolicy (``cfg.policy``), a PolicyClient (``metadata()``), or None."""
    pc = getattr(getattr(policy, "cfg", None), "policy", None)
    if pc is None and hasattr(policy, "metadata"):
        pc = policy.metadata()
    if pc is None:
        return {"cameras": None, "image_size": None, "n_exec": getattr(policy, "n_exec", None)}
    return {"cameras": tuple(pc.cameras), "image_size": tuple(pc.image_size), "n_exec": int(pc.n_exec)}


def policy_env(task: str, info: dict[str, Any], cameras: Sequence[str] | None = None,
               image_size: tuple[int, int] | None = None, horizon: int | None = None):
    """The :class:`~sawam.sim.env.SimEnv` a policy acts in: ``cameras`` / ``image_size`` when given, else the
    policy's (``policy_info``), else wrist + agentview at 128 px."""
    from .env import SimEnv

    return SimEnv(task, cameras=cameras or info["cameras"] or ("wrist", "agentview"),
                  image_size=tuple(image_size or info["image_size"] or (128, 128)), horizon=horizon)


def _hwc(img: np.ndarray) -> np.ndarray:
    return np.transpose(img, (1, 2, 0)) if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3 else img


@contextmanager
def _torch_threads(n: int | None):
    if n is None or "torch" not in sys.modules:
        yield
        return
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


class EpisodeRunner:
    """One env + one policy; ``run(seed, index)`` plays one episode and returns its record."""

    def __init__(self, cfg: EvalConfig, policy_spec: Any) -> None:
        self.cfg = cfg
        self.policy = load_policy(policy_spec, cfg.task)
        info = policy_info(self.policy)
        self.n_exec = cfg.n_exec or info["n_exec"]
        self.needs_obs = getattr(self.policy, "needs_observation", True)
        self.chunked = self.needs_obs and hasattr(self.policy, "predict_chunk")
        self.env = policy_env(cfg.task, info, cfg.cameras, cfg.image_size, cfg.horizon)
        self.probe = None
        if cfg.failure_records or cfg.monitor is not None:
            from .probe import FailureProbe

            name = str(policy_spec) if isinstance(policy_spec, (str, os.PathLike)) else type(self.policy).__name__
            self.probe = FailureProbe(cfg, self.env, self.policy, {"spec": name}, self.chunked)

    def _observe(self, pert: Perturbation | None, step: int, masks: bool = False, for_policy: bool = True):
        """``(clean frame, policy frame)``: the render, and (``for_policy``) the render with the pixel
        perturbations of env step ``step`` applied (drawn per step, so the same for every policy)."""
        hook = pert.scene_hook if pert is not None and pert.needs_scene_hook else None
        frame = self.env.observe(scene_hook=hook, masks=masks)
        if not for_policy:
            return frame, None
        return frame, (frame if pert is None else pert.apply(frame, step=step))

    def run(self, seed: int, index: int, perturb: PerturbationSpec | None = None) -> dict[str, Any]:
        """Play episode ``index`` of run seed ``seed`` under ``perturb`` (None: ``cfg.perturb``)."""
        from .video import RolloutVideo

        cfg, env, policy = self.cfg, self.env, self.policy
        spec = cfg.perturb if perturb is None else perturb
        s = episode_seed(seed, index)
        t0 = time.perf_counter()
        pert = Perturbation(spec, s, env=env) if spec.active else None
        if pert is not None:
            pert.reset_env(env)  # the seeded reset, plus the robot-initial-state / object-layout perturbations
        else:
            env.reset(seed=s)
        instruction = pert.instruction(env.spec) if pert is not None else env.instruction
        policy.reset(seed=s)
        if hasattr(policy, "attach"):
            policy.attach(env)
        chunked, probe = self.chunked, self.probe
        if probe is not None:
            probe.reset(seed, index, s)
        video = None
        if cfg.video_dir and index < cfg.videos:
            video = RolloutVideo(Path(cfg.video_dir) / f"{cfg.task}_seed{seed}_ep{index:03d}.mp4",
                                 with_future=chunked)
        queue: list[np.ndarray] = []
        futures: dict[int, tuple[dict, dict]] = {}
        shown: tuple[dict, dict] = ({}, {})
        success, renders, length, final, t = False, 0, None, None, -1
        limit = env.horizon + 256  # after the episode ends, a pending failure record may need a few more steps
        while t + 1 < limit:
            t += 1
            if length is not None and not (probe is not None and probe.record_pending):
                break
            live = length is None
            frame = None
            probe_due = probe is not None and probe.due(t)
            wants = (video is not None and live) or (self.needs_obs and not (chunked and queue))
            if wants or probe_due:
                clean, frame = self._observe(pert, t, masks=probe_due, for_policy=wants)
                renders += int(wants and live)
                if probe_due:
                    probe.on_frame(t, clean)
            obs = frame.policy_obs(instruction) if frame is not None else None
            if chunked:
                if not queue:
                    out = policy.predict_chunk(obs, return_future=video is not None or (probe is not None
                                                                                        and probe.wants_future))
                    acts = to_numpy(out["actions"])[0]
                    queue = list(acts[: self.n_exec or len(acts)])
                    if video is not None and "future_rgb" in out:
                        futures[t + len(acts)] = ({c: _hwc(to_numpy(v)[0]) for c, v in out["future_rgb"].items()},
                                                  {c: to_numpy(v)[0] for c, v in out.get("future_depth", {}).items()})
                    if probe is not None:
                        probe.on_chunk(t, out)
                action = queue.pop(0)
            else:
                action = to_numpy(policy.select_action(obs)).reshape(-1)
            if probe is not None and probe.on_action(t, action):  # static predictor: the frame at the grasp
                probe.on_frame(t, clean if probe_due else self._observe(pert, t, masks=True, for_policy=False)[0])
            if video is not None and live:
                due = [k for k in futures if k <= t]
                if due:
                    shown = futures.pop(max(due))
                    for k in due:
                        futures.pop(k, None)
                video.add(frame.rgb, frame.depth, *shown)
            _, _, ok = env.step(action)
            if live and (ok or t + 1 >= env.horizon):
                success, length = bool(ok), t + 1
                final = hashlib.sha1(np.ascontiguousarray(env.get_state()).tobytes()).hexdigest()[:12]
                if probe is not None:
                    probe.ended = True
        path = video.write() if video is not None else None
        rec = {"seed": int(seed), "index": int(index), "episode_seed": s, "success": bool(success),
               "length": length, "renders": renders, "final_state": final, "wall_s": time.perf_counter() - t0,
               "video": str(path) if path else None}
        if pert is not None and pert.initial:
            rec["perturbation"] = dict(pert.initial)  # the episode's instruction / joint offset / object centres
        if probe is not None:
            rec.update(probe.finish(success, length))
        return rec

    def close(self) -> None:
        self.env.close()
        if hasattr(self.policy, "close"):
            self.policy.close()


_RUNNER: EpisodeRunner | None = None


def _init_worker(cfg: EvalConfig, spec: Any, threads: int | None) -> None:
    global _RUNNER
    if threads is not None:
        try:
            import torch

            torch.set_num_threads(int(threads))
        except ImportError:
            pass
    _RUNNER = EpisodeRunner(cfg, spec)


def _work(item: tuple[int, tuple]) -> tuple[int, dict[str, Any]]:
    position, job = item
    return position, _RUNNER.run(*job)


def summarize(records: list[dict], cfg: EvalConfig) -> dict[str, Any]:
    per_seed = []
    for seed in cfg.seeds:
        rs = [r for r in records if r["seed"] == seed]
        k, n = sum(r["success"] for r in rs), len(rs)
        lo, hi = wilson_interval(k, n)
        ok_lens = [r["length"] for r in rs if r["success"]]
        per_seed.append({"seed": seed, "episodes": n, "successes": k, "success_rate": k / n, "ci95": [lo, hi],
                         "mean_length": float(np.mean([r["length"] for r in rs])),
                         "mean_length_success": float(np.mean(ok_lens)) if ok_lens else None})
    k, n = sum(r["success"] for r in records), len(records)
    rates = [p["success_rate"] for p in per_seed]
    return {"success_rate": k / n, "ci95": list(wilson_interval(k, n)), "episodes": n,
            "mean_over_seeds": float(np.mean(rates)), "std_over_seeds": float(np.std(rates)),
            "mean_length": float(np.mean([r["length"] for r in records])), "per_seed": per_seed}


Job = tuple[int, int, "PerturbationSpec | None"]  # (run seed, episode index, perturbation or None: cfg's)


def _play(policy: Any, cfg: EvalConfig, jobs: Sequence[Job], on_record: Callable[[int, dict], None]) -> None:
    """Play ``jobs`` with one runner (``cfg.workers <= 1``) or a pool of spawned workers; calls
    ``on_record(position of the job, record)`` as each episode finishes (in any order with workers)."""
    if cfg.workers <= 1:
        with _torch_threads(cfg.threads):
            runner = EpisodeRunner(cfg, policy)
            try:
                for position, job in enumerate(jobs):
                    on_record(position, runner.run(*job))
            finally:
                runner.close()
        return
    import multiprocessing as mp

    try:
        pickle.dumps(policy)
    except Exception as e:
        raise TypeError(f"workers > 1 needs a picklable policy spec (a folder, 'expert', a factory); "
                        f"got {type(policy).__name__} ({e})") from e
    threads = cfg.threads if cfg.threads is not None else 1
    with mp.get_context("spawn").Pool(cfg.workers, _init_worker, (cfg, policy, threads)) as pool:
        for position, rec in pool.imap_unordered(_work, list(enumerate(jobs))):
            on_record(position, rec)


def _report(policy: Any, cfg: EvalConfig, records: list[dict], wall: float) -> dict[str, Any]:
    order = {s: i for i, s in enumerate(cfg.seeds)}
    records = sorted(records, key=lambda r: (order[r["seed"]], r["index"]))
    cfg_d = {k: v for k, v in asdict(cfg).items() if k not in ("progress", "out", "perturb")}
    report = {"task": cfg.task, "policy": policy if isinstance(policy, str) else type(policy).__name__,
              "config": cfg_d, "perturbations": cfg.perturb.to_dict(), **summarize(records, cfg),
              "wall_s": wall, "env_steps_per_s": sum(r["length"] for r in records) / max(wall, 1e-9),
              "episodes_detail": records}
    if cfg.failure_records or cfg.monitor is not None:
        from .probe import probe_summary

        report.update(probe_summary(records, cfg))
    return report


def evaluate(policy: Any, cfg: EvalConfig) -> dict[str, Any]:
    """Run ``cfg.episodes`` x ``len(cfg.seeds)`` episodes; returns (and with ``cfg.out`` writes) the report."""
    jobs = [(seed, i, None) for seed in cfg.seeds for i in range(cfg.episodes)]
    t0 = time.perf_counter()
    bar = _progress(len(jobs), cfg)
    records: list[dict] = []

    def on_record(_: int, rec: dict) -> None:
        records.append(rec)
        _tick(bar, records)

    try:
        _play(policy, cfg, jobs, on_record)
    finally:
        if bar is not None:
            bar.close()
    report = _report(policy, cfg, records, time.perf_counter() - t0)
    if cfg.out:
        _write_json(cfg.out, report)
    return report


def evaluate_perturbations(policy: Any, cfg: EvalConfig, perturbs: Mapping[str, PerturbationSpec | str],
                           on_report: Callable[[str, dict], None] | None = None) -> dict[str, dict[str, Any]]:
    """:func:`evaluate` under each of several perturbations (name -> spec) with one env and one policy load
    (one runner, or one worker pool): the same episodes of ``cfg.seeds`` for every name. Returns name ->
    report (as :func:`evaluate`'s, with ``cfg.perturb`` replaced; ``wall_s`` is the sum of its episodes'
    wall times); ``on_report(name, report)`` is called as soon as a name's episodes are all done (with one
    worker: one name after the other, in order). Videos and failure records are not offered here."""
    if cfg.video_dir or cfg.failure_records or cfg.monitor is not None or cfg.out:
        raise ValueError("evaluate_perturbations: videos, failure records, the monitor and out are per "
                         "evaluation; use evaluate() for them")
    specs = {name: parse_perturbations(p) if isinstance(p, str) else p for name, p in perturbs.items()}
    episodes = [(seed, i) for seed in cfg.seeds for i in range(cfg.episodes)]
    jobs = [(seed, i, spec) for spec in specs.values() for seed, i in episodes]
    names = [name for name in specs for _ in episodes]
    bar = _progress(len(jobs), cfg)
    done: dict[str, list[dict]] = {name: [] for name in specs}
    reports: dict[str, dict[str, Any]] = {}
    every: list[dict] = []

    def on_record(position: int, rec: dict) -> None:
        name = names[position]
        done[name].append(rec)
        every.append(rec)
        _tick(bar, every)
        if len(done[name]) == len(episodes):
            sub = replace(cfg, perturb=specs[name], progress=False)
            reports[name] = _report(policy, sub, done[name], float(sum(r["wall_s"] for r in done[name])))
            if on_report is not None:
                on_report(name, reports[name])

    try:
        _play(policy, cfg, jobs, on_record)
    finally:
        if bar is not None:
            bar.close()
    return {name: reports[name] for name in specs}


def _progress(total: int, cfg: EvalConfig):
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=f"eval {cfg.task}", unit="ep", dynamic_ncols=True)


def _tick(bar, records: list[dict]) -> None:
    if bar is not None:
        bar.update(1)
        bar.set_postfix(success=f"{np.mean([r['success'] for r in records]):.0%}")


def _write_json(path: str | os.PathLike, data: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def format_report(report: dict[str, Any]) -> str:
    """Human-readable lines: one per seed, then the pooled rate."""
    lines = [f"task {report['task']}  policy {report['policy']}  perturbations {report['perturbations'] or 'none'}"]
    for p in report["per_seed"]:
        lo, hi = p["ci95"]
        lines.append(f"  seed {p['seed']}: {p['successes']}/{p['episodes']} = {p['success_rate']:.1%} "
                     f"[95% CI {lo:.1%}, {hi:.1%}]  mean length {p['mean_length']:.1f}")
    lo, hi = report["ci95"]
    lines.append(f"  all: {report['success_rate']:.1%} [95% CI {lo:.1%}, {hi:.1%}]  "
                 f"(mean over seeds {report['mean_over_seeds']:.1%} +- {report['std_over_seeds']:.1%})  "
                 f"wall {report['wall_s']:.1f}s  {report['env_steps_per_s']:.1f} env steps/s")
    m = report.get("monitor")
    if m:
        def pct(x):
            return "n/a" if x is None else f"{x:.1%}"

        lines.append(f"  monitor (threshold {m['threshold']:g} m, {m['camera']}): {m['flagged']}/{m['rollouts']} "
                     f"rollouts flagged, success {pct(m['flagged_success_rate'])} flagged vs "
                     f"{pct(m['unflagged_success_rate'])} not flagged ({m['comparisons']} comparisons)")
    f = report.get("failure_records")
    if f:
        lines.append(f"  failure records: {f['written']} in {f['dir']} ({f['with_error']} with an object error, "
                     f"{f['no_grasp']} without a grasp attempt)")
    return "\n".join(lines)


PolicyFactory = Callable[[], Any]
