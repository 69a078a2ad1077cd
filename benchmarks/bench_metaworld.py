"""Meta-World as an RGB-D source: rendering speed and the scripted experts' episode lengths.

    python benchmarks/bench_metaworld.py render  [--task peg-insert-side] [--steps 200] [--repeats 3]
    python benchmarks/bench_metaworld.py experts [--seeds 1000-1009] [--tasks all] [--json OUT]

``render``: env steps/s of the scripted expert with two RGB-D cameras (wrist + agentview) at 64 px rendered at every
step, sawam's tuned renderer (no multisampling, shadows or reflections) against MuJoCo's default look, in the same
process, alternating, median of ``--repeats`` rounds; physics-only steps/s beside them.

``experts``: per task, how often Meta-World's scripted policy succeeds within 500 steps over the seeds, and its
episode lengths; the suggested step budget ``min(500, ceil(1.5 * longest success / 10) * 10)`` is what
``sawam.sim.metaworld.HORIZONS`` holds (a failed episode runs to its budget, so evaluation time is set by it).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from sawam.experiment import seed_list  # noqa: E402
from sawam.sim.metaworld import MAX_PATH_LENGTH, MetaWorldEnv, task_names  # noqa: E402
from sawam.sim.render import RenderSettings  # noqa: E402


def _steps_per_s(env: MetaWorldEnv, steps: int, render: bool) -> float:
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(env.expert_action())
        if render:
            env.observe()
    return steps / (time.perf_counter() - t0)


def bench_render(task: str, steps: int, repeats: int) -> dict:
    tuned = MetaWorldEnv(task, image_size=(64, 64))
    look = dataclasses.replace(RenderSettings.default(), hidden_geom_groups=(), skybox=False)
    default = MetaWorldEnv(task, image_size=(64, 64), settings=look)
    rounds = {"tuned": [], "mujoco_default": [], "physics_only": []}
    for _ in range(repeats):
        rounds["tuned"].append(_steps_per_s(tuned, steps, True))
        rounds["mujoco_default"].append(_steps_per_s(default, steps, True))
        rounds["physics_only"].append(_steps_per_s(tuned, steps, False))
    out = {k: round(statistics.median(v), 1) for k, v in rounds.items()}
    out["tuned_over_default"] = round(out["tuned"] / out["mujoco_default"], 2)
    tuned.close()
    default.close()
    return {"task": task, "cameras": ["wrist", "agentview"], "image_size": 64, "steps": steps, "repeats": repeats,
            "median_steps_per_s": out, "rounds": {k: [round(x, 1) for x in v] for k, v in rounds.items()}}


def budget(lengths: list[int]) -> int:
    """The step budget from the expert's successful episode lengths: 1.5x the longest, rounded up to 10, <= 500."""
    if not lengths:
        return MAX_PATH_LENGTH
    return min(MAX_PATH_LENGTH, int(math.ceil(1.5 * max(lengths) / 10.0)) * 10)


def bench_experts(tasks: list[str], seeds: list[int]) -> dict:
    out = {}
    for task in tasks:
        env = MetaWorldEnv(task, cameras=None)
        lengths = []
        for s in seeds:
            env.reset(seed=s)
            for k in range(MAX_PATH_LENGTH):
                if env.step(env.expert_action())[2]:
                    lengths.append(k + 1)
                    break
        env.close()
        out[task] = {"group": env.spec.group, "success": len(lengths), "episodes": len(seeds), "lengths": lengths,
                     "budget": budget(lengths)}
        print(f"{task:28s} {env.spec.group:10s} {len(lengths):2d}/{len(seeds)} "
              f"max {max(lengths) if lengths else '-':>4} budget {out[task]['budget']}", flush=True)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("render")
    r.add_argument("--task", default="peg-insert-side")
    r.add_argument("--steps", type=int, default=200)
    r.add_argument("--repeats", type=int, default=3)
    e = sub.add_parser("experts")
    e.add_argument("--seeds", default="1000-1009", help="a range lo-hi or a comma list")
    e.add_argument("--tasks", default="all")
    for q in (r, e):
        q.add_argument("--json", default=None, help="also write the result here")
    a = p.parse_args(argv)
    if a.mode == "render":
        res = bench_render(a.task, a.steps, a.repeats)
        print(json.dumps(res["median_steps_per_s"]))
    else:
        res = bench_experts(task_names() if a.tasks == "all" else a.tasks.split(","), seed_list(a.seeds))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
