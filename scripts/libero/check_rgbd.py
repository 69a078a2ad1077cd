"""Check LIBERO RGB-D from sawam's renderer against MuJoCo ray casts (intrinsics, extrinsics, depth in metres).
Runs in the LIBERO environment; exits non-zero when a camera's depth disagrees with the ray casts.

    scripts/libero/.venv/bin/python scripts/libero/check_rgbd.py --suite libero_spatial --task 0
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import libero_common as C
import numpy as np


def main(argv=None) -> int:
    from libero.libero import benchmark

    p = argparse.ArgumentParser()
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--image-size", type=int, default=64)
    args = p.parse_args(argv)
    suite = benchmark.get_benchmark(args.suite)(task_order_index=0)
    task = suite.get_task(args.task)
    env = C.LiberoRGBD(C.bddl_path(task), C.CAMERAS, (args.image_size,) * 2)
    env.reset_to(suite.get_task_init_states(args.task)[0])
    for _ in range(C.NUM_WARMUP):
        env.step(C.NOOP_ACTION)
    frame, k = env.observe(), env.intrinsics()
    R = C.load_render_module()
    n = args.image_size
    v, u = np.mgrid[2:n:max(1, n // 9), 2:n:max(1, n // 9)]
    pix = np.stack([u.ravel(), v.ravel()], 1)
    ok = True
    for cam in env.cameras:
        ray = R.raycast_depth(env.env.sim.model._model, env.env.sim.data._data, k[cam], frame["extrinsics"][cam], pix)
        hit = np.isfinite(ray)
        err = np.abs(ray[hit] - frame["depth"][cam][pix[hit, 1], pix[hit, 0]])
        good = float(np.mean(err < 0.005)) if hit.any() else 0.0
        print(f"{cam}: {hit.sum()} rays, median |depth - ray| = {np.median(err) * 1000:.3f} mm, "
              f"{good:.0%} within 5 mm; depth {frame['depth'][cam].min():.3f}..{frame['depth'][cam].max():.3f} m")
        ok &= good > 0.95
    env.close()
    print("RGB-D check", "passed" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
