"""LIBERO harness. Always: its protocol loop (fake env), and the sawam side of regeneration (rendered HDF5 ->
dataset). With ``SAWAM_LIBERO_PYTHON`` (the LIBERO environment, scripts/libero/setup_env.sh): the real
RGB-D check and a one-trial protocol run. The full check is ``bash scripts/libero/smoke_test.sh``."""
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
LIBERO_PY = os.environ.get("SAWAM_LIBERO_PYTHON")


def _load(name):
    sys.path.insert(0, str(ROOT / "scripts" / "libero"))
    try:
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / "libero" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    finally:
        sys.path.pop(0)


class FakeLiberoEnv:
    instruction = "put the bowl on the plate"

    def __init__(self, succeed_at=None):
        self.succeed_at, self.actions, self.observed = succeed_at, [], 0

    def reset_to(self, state):
        self.actions.clear()

    def step(self, action):
        self.actions.append(np.asarray(action))
        return self.succeed_at is not None and len(self.actions) >= self.succeed_at

    def observe(self):
        self.observed += 1
        return {"rgb": {"wrist": np.zeros((8, 8, 3), np.uint8)}, "depth": {"wrist": np.ones((8, 8), np.float32)},
                "proprio": np.zeros(9, np.float32)}


def test_protocol_warmup_chunks_and_budget():
    ev = _load("libero_eval")
    env, pol = FakeLiberoEnv(), ev.ZeroPolicy()
    ok, steps = ev.run_trial(env, pol, None, max_steps=20, n_exec=8, with_depth=True, seed=1)
    assert not ok and steps == 20
    assert len(env.actions) == 10 + 20 and env.observed == 3  # 10 warm-up no-ops; a chunk every 8 steps
    assert all(np.array_equal(a, ev.C.NOOP_ACTION) for a in env.actions[:10])
    env = FakeLiberoEnv(succeed_at=10 + 5)
    assert ev.run_trial(env, pol, None, 20, 8, True, 1) == (True, 5)
    res = ev.summarize({"runs": {"195/0": {"seed": 195, "successes": 3, "trials": 4},
                                 "196/0": {"seed": 196, "successes": 1, "trials": 4}}})
    assert res["per_seed"]["195"]["success_rate"] == 0.75 and res["mean_over_seeds"] == 0.5
    assert ev.C.SUITE_MAX_STEPS == {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300,
                                    "libero_10": 520}


def test_rendered_hdf5_to_dataset(tmp_path):
    h5py = pytest.importorskip("h5py")
    from sawam.data.lerobot import LeRobotDataset
    from sawam.sim.regenerate import regenerate

    path = tmp_path / "rendered.hdf5"
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs.update(instruction="put the bowl on the plate", task="KITCHEN_SCENE1_put", fps=20,
                          cameras=json.dumps(["wrist", "agentview"]))
        for d, t in enumerate((6, 5)):
            g = data.create_group(f"demo_{d}")
            acts = rng.uniform(-1, 1, (t, 7)).astype(np.float32)
            acts[2] = [0, 0, 0, 0, 0, 0, acts[1, 6]]  # a no-op
            g.create_dataset("actions", data=acts)
            g.create_dataset("proprio", data=rng.normal(size=(t, 9)).astype(np.float32))
            g.create_dataset("states", data=rng.normal(size=(t, 40)))
            g.create_dataset("success", data=d == 0)
            g.attrs["meta"] = json.dumps({"source_demo": f"demo_{d}"})
            obs, k = g.create_group("obs"), g.create_group("intrinsics")
            for c in ("wrist", "agentview"):
                obs.create_dataset(f"{c}_rgb", data=rng.integers(0, 255, (t, 16, 16, 3), dtype=np.uint8))
                obs.create_dataset(f"{c}_depth", data=rng.uniform(0.1, 2, (t, 16, 16)).astype(np.float32))
                obs.create_dataset(f"{c}_extrinsics", data=np.tile(np.eye(4), (t, 1, 1)))
                k.create_dataset(c, data=np.eye(3))
    report = regenerate(path, tmp_path / "ds", rgb_storage="image", progress=False)
    assert report["episodes_out"] == 2 and report["noops_dropped"] == 2
    ds = LeRobotDataset(tmp_path / "ds")
    assert ds.lengths() == [5, 4] and ds.episode(0).instruction == "put the bowl on the plate"
    assert ds.episode(0).success and not ds.episode(1).success
    with pytest.raises(ValueError, match="LIBERO environment"):
        regenerate(path, tmp_path / "ds2", cameras=("wrist",), progress=False)


@pytest.mark.skipif(not LIBERO_PY, reason="set SAWAM_LIBERO_PYTHON to the LIBERO environment's python")
def test_libero_rgbd_and_protocol_in_its_environment(tmp_path):
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    run = lambda *a: subprocess.run([LIBERO_PY, *a], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    r = run("scripts/libero/check_rgbd.py", "--task", "0")
    assert r.returncode == 0, r.stdout + r.stderr
    r = run("scripts/libero/libero_eval.py", "--suite", "libero_spatial", "--tasks", "0", "--trials", "1",
            "--seeds", "195", "--max-steps", "5", "--policy-url", "zero", "--out", str(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads((tmp_path / "libero_spatial.json").read_text())
    assert res["runs"]["195/0"]["trials"] == 1 and res["warmup_steps"] == 10
