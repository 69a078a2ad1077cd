"""Re-render LIBERO demonstrations with RGB + metric depth. Runs in the LIBERO environment.

    scripts/libero/.venv/bin/python scripts/libero/regenerate_libero.py \
        --hdf5 LIBERO/libero_spatial/pick_up_the_black_bowl_..._demo.hdf5 --out rendered/spatial_task0.hdf5 \
        --image-size 256 --cameras wrist,agentview
    # then, in sawam's environment, into the project's dataset format:
    sawam regenerate --source rendered/spatial_task0.hdf5 --out data/libero_spatial_rgbd

Input: a published LIBERO HDF5 (``data/demo_N/{actions, states, obs/...}``, the instruction in
``data.attrs["problem_info"]``, the task in ``data.attrs["bddl_file_name"]``; its RGB-only images, stored
upside down, are ignored). Each demo is replayed as Cosmos-Policy regenerates LIBERO: reset, restore the
recorded first state, execute the recorded actions except no-ops (no arm motion and the gripper command of
the previous executed action), rendering RGB-D for every camera before each executed action. Demos whose
replay does not reach the goal are dropped (``--keep-failed`` keeps them, marked unsuccessful). Output layout:
see ``sawam.sim.regenerate.read_rendered_hdf5``; a JSON report of what was dropped is written beside it.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import libero_common as C
import numpy as np


def is_noop(action: np.ndarray, prev: np.ndarray | None, eps: float = 1e-4) -> bool:
    if prev is None:
        return bool(np.linalg.norm(action[:-1]) < eps)
    return bool(np.linalg.norm(action[:-1]) < eps and action[-1] == prev[-1])


def replay(env: C.LiberoRGBD, states: np.ndarray, actions: np.ndarray, skip_noops: bool) -> dict:
    env.reset_to(states[0])
    rec = {k: [] for k in ("actions", "proprio", "states")}
    rec.update(rgb={c: [] for c in env.cameras}, depth={c: [] for c in env.cameras},
               extrinsics={c: [] for c in env.cameras})
    prev, success, noops = None, False, 0
    for a in np.asarray(actions, dtype=np.float64):
        if skip_noops and is_noop(a, prev):
            noops += 1
            continue
        frame = env.observe()
        for c in env.cameras:
            rec["rgb"][c].append(frame["rgb"][c])
            rec["depth"][c].append(frame["depth"][c])
            rec["extrinsics"][c].append(frame["extrinsics"][c])
        rec["proprio"].append(frame["proprio"])
        rec["states"].append(frame["state"])
        rec["actions"].append(a.astype(np.float32))
        success = env.step(a) or success
        prev = a
    rec.update(success=success, noops=noops)
    return rec


def main(argv=None) -> int:
    import h5py

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hdf5", required=True, help="a LIBERO demonstration file")
    p.add_argument("--out", required=True, help="rendered HDF5 to write")
    p.add_argument("--cameras", default="wrist,agentview", help="sawam names or robosuite cameras")
    p.add_argument("--image-size", type=int, default=256)
    p.add_argument("--demos", help="demo indices (default: all)")
    p.add_argument("--keep-noops", action="store_true")
    p.add_argument("--keep-failed", action="store_true")
    args = p.parse_args(argv)

    cams = {c: C.CAMERAS.get(c, c) for c in args.cameras.split(",")}
    size = (args.image_size, args.image_size)
    report = {"source": args.hdf5, "kept": [], "dropped": [], "noops_dropped": 0}
    t0 = time.perf_counter()
    with h5py.File(args.hdf5, "r") as src, h5py.File(args.out, "w") as dst:
        data = src["data"]
        info = json.loads(data.attrs["problem_info"])
        instruction = info["language_instruction"].strip()
        bddl = C.find_bddl(str(data.attrs["bddl_file_name"]))
        env = C.LiberoRGBD(bddl, cams, size)
        names = sorted(data, key=lambda n: int(n.split("_")[-1]))
        if args.demos:
            names = [f"demo_{i}" for i in args.demos.split(",")]
        out = dst.create_group("data")
        out.attrs.update(instruction=instruction, task=Path(bddl).stem, cameras=json.dumps(list(cams)), fps=20,
                         source=str(args.hdf5), camera_map=json.dumps(cams))
        for name in names:
            rec = replay(env, data[name]["states"][()], data[name]["actions"][()], not args.keep_noops)
            if not rec["actions"] or (not rec["success"] and not args.keep_failed):
                report["dropped"].append({"demo": name, "reason": "replay did not succeed" if rec["actions"]
                                          else "every action is a no-op"})
                print(f"{name}: dropped ({report['dropped'][-1]['reason']})", flush=True)
                continue
            g = out.create_group(name)
            g.create_dataset("actions", data=np.stack(rec["actions"]))
            g.create_dataset("proprio", data=np.stack(rec["proprio"]))
            g.create_dataset("states", data=np.stack(rec["states"]))
            g.create_dataset("success", data=bool(rec["success"]))
            g.attrs["meta"] = json.dumps({"source_demo": name, "noops_dropped": rec["noops"],
                                          "libero_bddl": Path(bddl).name, "cameras": cams})
            obs = g.create_group("obs")
            k = g.create_group("intrinsics")
            for c, kk in env.intrinsics().items():
                k.create_dataset(c, data=kk)
                obs.create_dataset(f"{c}_rgb", data=np.stack(rec["rgb"][c]), compression="gzip", compression_opts=4)
                obs.create_dataset(f"{c}_depth", data=np.stack(rec["depth"][c]).astype(np.float32),
                                   compression="gzip", compression_opts=4)
                obs.create_dataset(f"{c}_extrinsics", data=np.stack(rec["extrinsics"][c]))
            report["kept"].append(name)
            report["noops_dropped"] += rec["noops"]
            print(f"{name}: {len(rec['actions'])} steps, success={rec['success']}, {rec['noops']} no-ops dropped",
                  flush=True)
        env.close()
    report["wall_s"] = time.perf_counter() - t0
    C.write_json(Path(args.out).with_suffix(".report.json"), report)
    print(f"{len(report['kept'])} kept, {len(report['dropped'])} dropped -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
