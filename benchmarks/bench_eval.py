"""Closed-loop evaluation throughput: episodes per minute of ``sawam eval`` settings on the same episodes.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_eval.py --policy src/sawam/assets/demo_lift/sawam/policy \
        --episodes 16 --configs 2x1,2x4,1x8 --repeats 2 [--json out.json]

A config ``WxB`` is ``--workers W --batch B`` (W processes, B environments in lockstep each, one torch thread
per process). Every config plays the same episodes (Lift, seed 0, episode indices 0..N-1); the configs are
interleaved ``--repeats`` times and the median wall time of each is reported with its ratio to the first
config, plus a check that every config produced the same records (success, length, final state).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from sawam.perf import median  # noqa: E402
from sawam.sim.evaluate import EvalConfig, evaluate  # noqa: E402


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
    args = ap.parse_args()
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
            outcomes[(w, b)] = [(r["index"], r["success"], r["length"], r["final_state"])
                                for r in rep["episodes_detail"]]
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
