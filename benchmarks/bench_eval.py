"""Closed-loop evaluation throughput: episodes per minute of ``sawam eval`` settings on the same episodes.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_eval.py --policy src/sawam/assets/demo_lift/sawam/policy \
        --episodes 16 --configs 2x1,2x4,1x8 --repeats 2 [--json out.json]

A config ``WxB`` is ``--workers W --batch B`` (W processes, B environments in lockstep each, one torch thread
per process). Every config plays the same episodes (Lift, seed 0, episode indices 0..N-1); the configs are
interleaved ``--repeats`` times and the median wall time of each is reported with its ratio to the first
config, and whether every config produced the same records (success, length, final state: the same episodes
always, but at another batch size a chunk equals batch 1's only to float rounding, so a trajectory may diverge;
docs/simulation.md, Lockstep).

``--ceiling``: what any policy-side speed-up (batching, a faster network) can reach at most. The policy plays
the episodes once in this process with its chunks recorded; then a replay policy, which answers every
``predict_chunk`` with the recorded chunk of that episode at no cost, plays them again through the same
evaluator (``--workers 2``, same renders, same simulation: the records must match). Its episodes per minute are
the simulator's bound; the ratio to the real policy's ``2 x 1`` is the most any policy-side change can buy.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from sawam.batch import to_numpy  # noqa: E402
from sawam.perf import median  # noqa: E402
from sawam.protocols import PolicyMetadata  # noqa: E402
from sawam.sim.episode import EpisodeRunner, load_policy  # noqa: E402
from sawam.sim.evaluate import EvalConfig, episode_rows, evaluate  # noqa: E402


class RecordingPolicy:
    """Wraps a policy: ``predict_chunk`` passes through and keeps each chunk's actions (``1,H,D``) under the seed
    of the episode it belongs to (``reset(seed)``)."""

    def __init__(self, policy) -> None:
        self.policy, self.needs_observation = policy, policy.needs_observation
        self.chunks: dict[int, list[np.ndarray]] = {}
        self._episode: list[np.ndarray] = []

    @property
    def metadata(self) -> PolicyMetadata:
        return self.policy.metadata

    def reset(self, seed=None) -> None:
        self.policy.reset(seed=seed)
        self._episode = self.chunks.setdefault(int(seed), [])

    def predict_chunk(self, obs, **kw) -> dict:
        out = self.policy.predict_chunk(obs, **kw)
        self._episode.append(to_numpy(out["actions"]).copy())
        return out

    def select_action(self, obs):
        return self.policy.select_action(obs)


class ReplayPolicy:
    """Answers ``predict_chunk`` with the recorded chunks of the episode ``reset(seed)`` named, in order, at no
    cost; the same metadata as the recorded policy. ``path``: an ``.npz`` of :func:`save_recording`."""

    needs_observation = True

    def __init__(self, path: str) -> None:
        data = np.load(path, allow_pickle=False)
        self.metadata = PolicyMetadata.from_dict(json.loads(str(data["metadata"])))
        self.chunks = {int(k.split("_")[1]): data[k] for k in data.files if k.startswith("seed_")}
        self._queue: list[np.ndarray] = []

    def reset(self, seed=None) -> None:
        self._queue = list(self.chunks[int(seed)])

    def predict_chunk(self, obs, **kw) -> dict:
        return {"actions": self._queue.pop(0)}

    def select_action(self, obs):
        return self.predict_chunk(obs)["actions"][:, 0]


def save_recording(rec: RecordingPolicy, path: str) -> None:
    np.savez(path, metadata=json.dumps(rec.metadata.to_dict()),
             **{f"seed_{s}": np.stack(c) for s, c in rec.chunks.items()})


def _outcomes(records: list[dict]) -> list[tuple]:
    return [(r["index"], r["success"], r["length"], r["final_state"]) for r in records]


def ceiling(args) -> dict:
    """The simulator's bound (module docstring): record, replay at 2 x 1, compare with the real policy's 2 x 1."""
    cfg = EvalConfig(args.task, episodes=args.episodes, seeds=(0,), workers=1, threads=1, progress=False)
    rec = RecordingPolicy(load_policy(args.policy, args.task))
    runner = EpisodeRunner(cfg, args.policy, policy=rec)
    t0 = time.perf_counter()
    recorded = [runner.run(0, i) for i in range(args.episodes)]
    one_process = time.perf_counter() - t0
    runner.close()
    path = os.path.join(tempfile.mkdtemp(prefix="sawam-replay-"), "chunks.npz")
    save_recording(rec, path)
    walls: dict[str, list[float]] = {"policy": [], "replay": []}
    episode_s: dict[str, list[float]] = {"policy": [], "replay": []}  # summed episode times / 2 workers
    outcomes = {}
    for _ in range(args.repeats):
        for name, spec in (("policy", args.policy), ("replay", functools.partial(ReplayPolicy, path))):
            two = EvalConfig(args.task, episodes=args.episodes, seeds=(0,), workers=2, threads=1, progress=False)
            t0 = time.perf_counter()
            rep = evaluate(spec, two)
            walls[name].append(time.perf_counter() - t0)
            outcomes[name] = _outcomes(episode_rows(rep))
            episode_s[name].append(sum(r["wall_s"] for r in episode_rows(rep)) / 2)
    same = outcomes["policy"] == outcomes["replay"] == _outcomes(recorded)
    med = {k: median(v) for k, v in walls.items()}
    steady = {k: median(v) for k, v in episode_s.items()}
    print(f"{args.task}, {args.episodes} episodes, {args.repeats} interleaved repeats, 2 workers x 1; load average "
          f"{os.getloadavg()[0]:.1f}; the replay played the same episodes: {same}")
    print("| 2 workers x 1 | median wall (s) | episodes / min | vs the policy | steady state: episode time per "
          "worker (s) | episodes / min | vs the policy |\n|---|---|---|---|---|---|---|")
    for k, label in (("policy", "the policy"), ("replay", "replayed chunks, no policy compute: the simulator's bound")):
        print(f"| {label} | {med[k]:.1f} | {60 * args.episodes / med[k]:.1f} | {med['policy'] / med[k]:.2f}x | "
              f"{steady[k]:.1f} | {60 * args.episodes / steady[k]:.1f} | {steady['policy'] / steady[k]:.2f}x |")
    print(f"recording pass (1 process, the policy): {one_process:.1f} s. Steady state: the episodes' own times "
          "(each record's wall_s, summed over both workers, / 2), i.e. without process start and policy loading.")
    return {"task": args.task, "episodes": args.episodes, "same_records": same, "wall_s": walls,
            "episode_s_per_worker": episode_s, "median_s": med, "steady_s": steady,
            "bound_speedup": med["policy"] / med["replay"], "steady_bound_speedup": steady["policy"] / steady["replay"],
            "recording_s": one_process}


def _config(text: str) -> tuple[int, int]:
    w, _, b = text.lower().partition("x")
    return int(w), int(b or 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--task", default="Lift")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--configs", default="2x1,2x4,1x8", help="comma list of WORKERSxBATCH")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json")
    ap.add_argument("--ceiling", action="store_true", help="the simulator's bound: the policy vs replayed chunks")
    args = ap.parse_args()
    if args.ceiling:
        out = ceiling(args)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(out, f, indent=2)
        return
    configs = [_config(c) for c in args.configs.split(",") if c.strip()]
    walls: dict[tuple[int, int], list[float]] = {c: [] for c in configs}
    outcomes = {}
    for _ in range(args.repeats):
        for w, b in configs:
            cfg = EvalConfig(args.task, episodes=args.episodes, seeds=(0,), workers=w, batch=b, threads=1,
                             progress=False)
            t0 = time.perf_counter()
            rep = evaluate(args.policy, cfg)
            walls[(w, b)].append(time.perf_counter() - t0)
            outcomes[(w, b)] = _outcomes(episode_rows(rep))
    base = median(walls[configs[0]])
    same = all(o == outcomes[configs[0]] for o in outcomes.values())
    rows = []
    print(f"{args.task}, {args.episodes} episodes, {args.repeats} interleaved repeats; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; same records in every config: {same}")
    print("| workers x batch | median wall (s) | episodes / min | speed-up vs first |\n|---|---|---|---|")
    for c in configs:
        m = median(walls[c])
        rows.append({"workers": c[0], "batch": c[1], "wall_s": walls[c], "median_s": m,
                     "episodes_per_min": 60 * args.episodes / m, "speedup": base / m})
        print(f"| {c[0]} x {c[1]} | {m:.1f} | {60 * args.episodes / m:.1f} | {base / m:.2f}x |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"task": args.task, "episodes": args.episodes, "same_records": same, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
