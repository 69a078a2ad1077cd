"""Write a tiny LIBERO-format demonstration HDF5 from a short rollout (smoke tests: the published LIBERO
demonstrations are a separate download). Runs in the LIBERO environment.

    scripts/libero/.venv/bin/python scripts/libero/make_test_demo.py --out /tmp/libero_demo.hdf5 --steps 30
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import libero_common as C
import numpy as np


def main(argv=None) -> int:
    import h5py
    from libero.libero import benchmark

    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--demos", type=int, default=2)
    args = p.parse_args(argv)
    suite = benchmark.get_benchmark(args.suite)(task_order_index=0)
    task = suite.get_task(args.task)
    init = suite.get_task_init_states(args.task)
    env = C.LiberoRGBD(C.bddl_path(task), {}, (64, 64))
    rng = np.random.default_rng(0)
    with h5py.File(args.out, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": task.language,
                                                 "problem_name": task.problem})
        data.attrs["bddl_file_name"] = "/authors/machine/" + task.bddl_file  # as published: a foreign path
        for d in range(args.demos):
            env.reset_to(init[d])
            states, actions = [], []
            for t in range(args.steps):
                a = C.NOOP_ACTION.copy() if t < 3 else np.concatenate([rng.uniform(-0.3, 0.3, 6), [-1.0]])
                states.append(env.env.get_sim_state())
                actions.append(a)
                env.step(a)
            g = data.create_group(f"demo_{d}")
            g.create_dataset("states", data=np.stack(states))
            g.create_dataset("actions", data=np.stack(actions))
    env.close()
    print(f"wrote {args.demos} demos of {args.steps} steps to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
