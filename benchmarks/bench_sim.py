"""Simulation benchmarks: scripted-expert success rates, and env steps per second with RGB-D rendering.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_sim.py experts --episodes 50 --noise 0.05
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_sim.py render --steps 40
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_sim.py physics --steps 400

``experts``: each task's expert from seeded initial states (episode seeds as the evaluator derives them
from ``--seed``), no rendering; success rate with a Wilson 95% interval, mean/max episode length.
``render``: Lift, one observation per step (step + render of every camera), for 2 cameras (wrist,
agentview) and 3 (+ side) at 64/128/224 px, with MuJoCo's default look (4x MSAA, shadows,
reflections) and sawam's tuned settings; plus physics alone and robosuite's own camera observations
(``use_camera_obs=True`` with depth) as references. ``physics``: where a physics-only Lift step goes
(cProfile over ``--steps`` random actions, no rendering): robosuite's controllers (``robot.control``, run at
every one of the 25 physics substeps), MuJoCo's ``mj_step1``/``mj_step2``, the rest. Prints a markdown table;
``--json`` writes it too.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np


def bench_experts(args) -> list[dict]:
    from sawam.sim.env import SimEnv
    from sawam.sim.evaluate import episode_seed, wilson_interval
    from sawam.sim.experts import EXPERT_TASKS, make_expert

    rows = []
    for task in args.tasks or EXPERT_TASKS:
        env = SimEnv(task, cameras=None)
        expert = make_expert(task, noise=args.noise)
        wins, lengths, t0 = 0, [], time.perf_counter()
        for i in range(args.episodes):
            s = episode_seed(args.seed, i)
            env.reset(seed=s)
            expert.reset(seed=s)
            expert.attach(env)
            ok = False
            for step in range(env.horizon):  # noqa: B007 (used after the loop)
                _, _, ok = env.step(expert.select_action())
                if ok:
                    break
            wins += ok
            lengths.append(step + 1)
        lo, hi = wilson_interval(wins, args.episodes)
        rows.append({"task": task, "episodes": args.episodes, "noise": args.noise, "success": wins / args.episodes,
                     "ci95": [lo, hi], "mean_len": float(np.mean(lengths)), "max_len": int(np.max(lengths)),
                     "horizon": env.horizon, "wall_s": time.perf_counter() - t0})
        env.close()
        r = rows[-1]
        print(f"| {task} | {r['episodes']} | {r['noise']} | {r['success']:.0%} [{lo:.0%}, {hi:.0%}] | "
              f"{r['mean_len']:.0f} / {r['max_len']} (horizon {r['horizon']}) | {r['wall_s']:.0f} s |", flush=True)
    return rows


def _steps_per_s(env, steps: int, render: bool) -> float:
    env.reset(seed=0)
    a = np.zeros(7)
    env.step(a)
    if render:
        env.observe()  # warm up: GL context, shaders, buffers
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(a)
        if render:
            env.observe()
    return steps / (time.perf_counter() - t0)


def _robosuite_obs_steps_per_s(cams: list[str], px: int, steps: int) -> float:
    import contextlib
    import io

    import robosuite

    from sawam.sim.env import controller_config

    with contextlib.redirect_stdout(io.StringIO()):
        env = robosuite.make("Lift", robots="Panda", controller_configs=controller_config(), has_renderer=False,
                             has_offscreen_renderer=True, use_camera_obs=True, camera_names=cams,
                             camera_heights=px, camera_widths=px, camera_depths=True, hard_reset=False,
                             ignore_done=True, seed=0)
        env.reset()
    a = np.zeros(7)
    env.step(a)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(a)
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def bench_render(args) -> list[dict]:
    from sawam.sim.env import SimEnv
    from sawam.sim.render import RenderSettings

    rows = []
    env = SimEnv("Lift", cameras=None)
    rate = _steps_per_s(env, args.steps, render=False)
    env.close()
    rows.append({"cameras": 0, "px": 0, "settings": "physics only", "steps_per_s": rate})
    print(f"| 0 | - | physics only | {rate:.1f} | {1000 / rate:.1f} |", flush=True)
    cams3 = ("wrist", "agentview", "side")
    for ncam in (2, 3):
        for px in (64, 128, 224):
            for name, settings in (("default", RenderSettings.default()), ("tuned", RenderSettings())):
                env = SimEnv("Lift", cameras=cams3[:ncam], image_size=(px, px), settings=settings)
                rate = _steps_per_s(env, args.steps, render=True)
                env.close()
                rows.append({"cameras": ncam, "px": px, "settings": name, "steps_per_s": rate})
                print(f"| {ncam} | {px} | {name} | {rate:.1f} | {1000 / rate:.1f} |", flush=True)
    if not args.skip_robosuite:
        rs_cams = ["robot0_eye_in_hand", "agentview", "sideview"]
        rate = _robosuite_obs_steps_per_s(rs_cams, 128, args.steps)
        rows.append({"cameras": 3, "px": 128, "settings": "robosuite camera obs", "steps_per_s": rate})
        print(f"| 3 | 128 | robosuite camera obs (RGB-D) | {rate:.1f} | {1000 / rate:.1f} |", flush=True)
    return rows


PHYSICS_PARTS = (("robosuite controllers (robot.control, per substep; cumulative)", "fixed_base_robot.py", "control"),
                 ("MuJoCo mj_step1 + mj_step2", None, "mj_step"))


def bench_physics(args) -> list[dict]:
    """cProfile of ``args.steps`` physics-only Lift steps: cumulative time of each part / the total."""
    import cProfile
    import pstats

    from sawam.sim.env import SimEnv

    env = SimEnv("Lift", cameras=None)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-0.3, 0.3, size=(args.steps + 50, 7))
    for a in acts[:50]:  # warm-up
        env.step(a)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for a in acts[50:]:
        env.step(a)
    prof.disable()
    wall = time.perf_counter() - t0
    stats = pstats.Stats(prof).stats  # (file, line, name) -> (calls, primitive calls, tottime, cumtime, callers)
    total = sum(v[2] for v in stats.values())
    rows = []
    for label, file, name in PHYSICS_PARTS:
        if file is None:
            t = sum(v[2] for (f, _, n), v in stats.items() if name in n)
        else:
            t = sum(v[3] for (f, _, n), v in stats.items() if f.endswith(file) and n == name)
        rows.append({"part": label, "s": t, "share": t / total})
    rest = total - sum(r["s"] for r in rows)
    rows.append({"part": "the rest (robosuite's step, observables, sawam's wrapper)", "s": rest, "share": rest / total})
    for r in rows:
        print(f"| {r['part']} | {1000 * r['s'] / args.steps:.2f} | {r['share']:.0%} |")
    print(f"\n{args.steps} steps, {1000 * wall / args.steps:.2f} ms per step under the profiler")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="mode", required=True)
    e = sub.add_parser("experts")
    e.add_argument("--episodes", type=int, default=50)
    e.add_argument("--noise", type=float, default=0.05)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--tasks", nargs="*")
    r = sub.add_parser("render")
    r.add_argument("--steps", type=int, default=40)
    r.add_argument("--skip-robosuite", action="store_true")
    ph = sub.add_parser("physics")
    ph.add_argument("--steps", type=int, default=400)
    for q in (e, r, ph):
        q.add_argument("--json", help="also write the rows here")
    args = p.parse_args(argv)
    print(f"# {args.mode} | MUJOCO_GL={os.environ.get('MUJOCO_GL')} | {platform.processor() or platform.machine()} "
          f"| {os.cpu_count()} CPUs | python {sys.version.split()[0]}")
    if args.mode == "experts":
        print("| task | episodes | noise | success [95% CI] | mean / max length | wall |\n|---|---|---|---|---|---|")
        rows = bench_experts(args)
    elif args.mode == "physics":
        print("| part | ms per control step | share |\n|---|---|---|")
        rows = bench_physics(args)
    else:
        print("| cameras | px | rendering | env steps/s | ms/step |\n|---|---|---|---|---|")
        rows = bench_render(args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
