"""RoboCasa evaluation, the LIBERO harness's shape: a client of a sawam policy server, in RoboCasa's own env.

RoboCasa CANNOT run without its kitchen assets (several GB of textures and object meshes downloaded by
``python -m robocasa.scripts.download_kitchen_assets``, which needs network access this project's machines do
not have): this script stops with that message when ``robocasa`` or its assets are missing. It was written
against RoboCasa's public API and has not been run here.

    python scripts/libero/robocasa_eval.py --policy-url http://127.0.0.1:8777 --out results/robocasa

Protocol (Cosmos-Policy): the 24 atomic tasks, 50 trials per task, 3 seeds, object split B (the held-out
object instances, ``obj_instance_split="B"``), cameras robot0_agentview_left / right + robot0_eye_in_hand,
RGB-D from sawam's renderer at the policy's image size; chunks executed ``n_exec`` actions at a time.
A 7-D policy action (arm 6 + gripper) is padded with zeros for the mobile base / torso and -1 for the
PandaOmron's control-mode entry (arm control), so the base never moves.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import libero_common as C
import numpy as np

ATOMIC_TASKS = (
    "PickPlaceCounterToCabinet", "PickPlaceCabinetToCounter", "PickPlaceCounterToSink", "PickPlaceSinkToCounter",
    "PickPlaceCounterToMicrowave", "PickPlaceMicrowaveToCounter", "PickPlaceCounterToStove",
    "PickPlaceStoveToCounter", "OpenSingleDoor", "CloseSingleDoor", "OpenDoubleDoor", "CloseDoubleDoor",
    "OpenDrawer", "CloseDrawer", "TurnOnSinkFaucet", "TurnOffSinkFaucet", "TurnSinkSpout", "TurnOnStove",
    "TurnOffStove", "CoffeeSetupMug", "CoffeeServeMug", "CoffeePressButton", "TurnOnMicrowave", "TurnOffMicrowave")
CAMERAS = {"wrist": "robot0_eye_in_hand", "left": "robot0_agentview_left", "right": "robot0_agentview_right"}
DEFAULT_SEEDS = (0, 1, 2)


def require_robocasa():
    try:
        import robocasa
        from robocasa.models.scenes.scene_registry import get_style_path  # noqa: F401
    except ImportError as e:
        raise SystemExit(f"RoboCasa is not installed ({e}). It needs its own environment and its kitchen assets "
                         "(python -m robocasa.scripts.download_kitchen_assets, network access); it cannot run "
                         "without them.") from e
    assets = Path(robocasa.__file__).parent / "models" / "assets"
    if not (assets / "textures").is_dir() or not any((assets / "objects").glob("*")):
        raise SystemExit(f"RoboCasa's kitchen assets are missing under {assets}; run "
                         "python -m robocasa.scripts.download_kitchen_assets (needs network). RoboCasa cannot run "
                         "without them.")


class RoboCasaRGBD:
    def __init__(self, task: str, cameras: dict[str, str], image_size, seed: int):
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        self.env = robosuite.make(task, robots="PandaOmron", controller_configs=load_composite_controller_config(
            robot="PandaOmron"), has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
            ignore_done=True, obj_instance_split="B", seed=seed)
        self.cameras, self.image_size = dict(cameras), tuple(image_size)
        self._R = C.load_render_module()
        self._renderer, self._model, self.obs = None, None, None

    @property
    def instruction(self) -> str:
        return self.env.get_ep_meta()["lang"]

    def reset(self):
        self.obs = self.env.reset()

    def step(self, action) -> bool:
        a = np.zeros(self.env.action_dim)
        a[: len(action)] = np.clip(action, -1, 1)
        if self.env.action_dim > len(action):
            a[-1] = -1.0  # PandaOmron control mode: arm
        self.obs, _, _, _ = self.env.step(a)
        return bool(self.env._check_success())

    def observe(self) -> dict:
        model = self.env.sim.model._model
        if self._renderer is None or self._model is not model:
            self._renderer = self._R.CameraRenderer(model, max_size=(max(self.image_size[0], 256),) * 2)
            self._model = model
        frames = self._renderer.render(self.env.sim.data._data, list(self.cameras.values()), self.image_size)
        proprio = np.concatenate([np.asarray(self.obs[k], np.float32).reshape(-1) for k in C.PROPRIO_KEYS])
        return {"rgb": {c: frames[rc][0] for c, rc in self.cameras.items()},
                "depth": {c: frames[rc][1] for c, rc in self.cameras.items()}, "proprio": proprio}

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
        self.env.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy-url", default="http://127.0.0.1:8777")
    p.add_argument("--tasks", default=",".join(ATOMIC_TASKS))
    p.add_argument("--trials", type=int, default=50)
    p.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)))
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--out", default="results/robocasa")
    args = p.parse_args(argv)
    require_robocasa()
    policy = C.policy_client_class()(args.policy_url)
    meta = policy.metadata()
    cams = {c: CAMERAS.get(c, c) for c in meta.cameras}
    results = {"policy": args.policy_url, "trials": args.trials, "max_steps": args.max_steps, "obj_split": "B",
               "cameras": cams, "runs": {}}
    t0 = time.perf_counter()
    for seed in (int(s) for s in args.seeds.split(",")):
        for task in args.tasks.split(","):
            env = RoboCasaRGBD(task, cams, meta.image_size, seed)
            wins = 0
            for trial in range(args.trials):
                env.reset()
                policy.reset(seed=int(np.random.SeedSequence([seed, trial]).generate_state(1)[0]))
                queue, ok = [], False
                for _ in range(args.max_steps):
                    if not queue:
                        obs = C.policy_obs(env.observe(), env.instruction, meta.with_depth)
                        queue = list(np.asarray(policy.predict_chunk(obs)["actions"])[0][: meta.n_exec])
                    if env.step(queue.pop(0)):
                        ok = True
                        break
                wins += ok
            env.close()
            results["runs"][f"{seed}/{task}"] = {"seed": seed, "task": task, "successes": wins, "trials": args.trials}
            print(f"seed {seed} {task}: {wins}/{args.trials}", flush=True)
            C.write_json(Path(args.out) / "robocasa.json", results)
    per_seed = {}
    for r in results["runs"].values():
        s = per_seed.setdefault(r["seed"], [0, 0])
        s[0] += r["successes"]
        s[1] += r["trials"]
    results["per_seed"] = {str(k): {"success_rate": v[0] / v[1], "ci95": list(C.wilson_interval(*v))}
                           for k, v in per_seed.items()}
    rates = [v["success_rate"] for v in results["per_seed"].values()]
    results.update(mean_over_seeds=float(np.mean(rates)), std_over_seeds=float(np.std(rates)),
                   wall_s=time.perf_counter() - t0)
    C.write_json(Path(args.out) / "robocasa.json", results)
    print(f"RoboCasa atomic: {results['mean_over_seeds']:.1%} +- {results['std_over_seeds']:.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
