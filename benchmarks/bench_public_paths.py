"""Median ms of ``predict_chunk`` (shipped Lift SA-WAM, batch 1, 25 calls) and of one ``compute_loss`` + backward
(batch 8 from pixels, 8 steps), through the public API only, so the same script times two source trees:

    PYTHONPATH=OLD_TREE/src OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_public_paths.py   # before
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_public_paths.py                           # after

Alternate the two a few times (rounds under the same load) and compare medians. Prints one JSON line.
"""
from __future__ import annotations

import json
import time

import numpy as np
import torch

import sawam
from sawam.policy import SAWAMPolicy

POLICY = "src/sawam/assets/demo_lift/sawam/policy"


def observation(policy: SAWAMPolicy, b: int, rng: np.random.Generator) -> dict:
    pc = policy.cfg.policy
    h, w = pc.image_size
    return {"rgb": {c: rng.integers(0, 255, (b, h, w, 3), dtype=np.uint8) for c in pc.cameras},
            "depth": {c: rng.uniform(0.3, 2.0, (b, h, w)).astype(np.float32) for c in pc.cameras},
            "proprio": rng.normal(size=(b, pc.proprio_dim)).astype(np.float32), "instruction": "lift the red cube"}


def timed(fn, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main() -> None:
    torch.set_num_threads(1)
    policy = SAWAMPolicy.from_pretrained(POLICY)
    rng = np.random.default_rng(0)
    pc = policy.cfg.policy
    obs = observation(policy, 1, rng)
    batch = observation(policy, 8, rng)
    batch.update(future_rgb=batch["rgb"], future_depth=batch["depth"], future_proprio=batch["proprio"],
                 actions=rng.normal(size=(8, pc.action_horizon, pc.action_dim)).astype(np.float32))
    if pc.with_value:
        batch["value"] = np.zeros(8, np.float32)
    chunk_ms = timed(lambda: policy.predict_chunk(obs, seed=0), 25, 3)
    policy.train()
    gen = torch.Generator().manual_seed(0)

    def step() -> None:
        loss, _ = policy.compute_loss(batch, generator=gen)
        loss.backward()

    print(json.dumps({"src": sawam.__file__, "chunk_ms": chunk_ms, "train_step_ms": timed(step, 8, 2)}))


if __name__ == "__main__":
    main()
