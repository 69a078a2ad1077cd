"""Load a dataset written by sawam with LeRobot's own loader (``lerobot-dataset`` 0.4.x) and check it.

    /work/lerobot-venv/bin/python scripts/lerobot/check_sawam_output.py ROOT EXPECT.json

``EXPECT.json`` (written by the sawam side, ``tests/formats/test_lerobot_interop.py``) holds, per checked
global frame index, the values sawam stored: ``{"frames": {"<index>": {"observation.state": [...],
"action": [...], "observation.depth.<cam>": H x W x 1 nested list}}, "depth_cameras": [...]}``.

The script builds ``LeRobotDataset(repo_id, root=ROOT, delta_timestamps=...)`` (video decoded with PyAV,
through ``tv_shim``), reads every frame, compares the checked ones with ``EXPECT.json`` and prints a JSON
report of what the loader says: totals, camera keys, feature shapes, each item's tensor shapes and the
``*_is_pad`` masks at the episode edges. Exit status 0 only if everything matches.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent / "tv_shim"))  # torchvision stand-in (PyAV)

import numpy as np  # noqa: E402
import torch  # noqa: E402
from ledataset.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

ATOL = 1e-6  # values are float32 copies: exact up to float32 -> float64 JSON round trip


def delta_timestamps(meta, fps: int) -> dict[str, list[float]]:
    """One step of history for every camera and depth feature, three steps of actions."""
    dt = 1.0 / fps
    keys = [k for k in meta.features if k.startswith(("observation.images.", "observation.depth."))]
    return {**{k: [-dt, 0.0] for k in keys}, "observation.state": [-dt, 0.0], "action": [0.0, dt, 2 * dt]}


def check(root: Path, expect: dict) -> tuple[dict, list[str]]:
    plain = LeRobotDataset("sawam/check", root=root, video_backend="pyav")
    fps = int(plain.meta.fps)
    deltas = delta_timestamps(plain.meta, fps)
    ds = LeRobotDataset("sawam/check", root=root, video_backend="pyav", delta_timestamps=deltas)
    problems: list[str] = []
    report = {"root": str(root), "total_episodes": ds.meta.total_episodes, "total_frames": ds.meta.total_frames,
              "fps": fps, "camera_keys": ds.meta.camera_keys, "video_keys": ds.meta.video_keys,
              "features": {k: {"dtype": v["dtype"], "shape": list(v["shape"])} for k, v in ds.meta.features.items()},
              "delta_timestamps": deltas}
    items = [ds[i] for i in range(len(ds))]  # every frame: videos decoded at each timestamp (tolerance 1e-4 s)
    report["item_shapes"] = {k: list(v.shape) for k, v in items[0].items() if isinstance(v, torch.Tensor)}
    report["plain_item_shapes"] = {k: list(v.shape) for k, v in plain[0].items() if isinstance(v, torch.Tensor)}
    for cam in expect["depth_cameras"]:
        key = f"observation.depth.{cam}"
        want = tuple(ds.meta.features[key]["shape"])
        if tuple(plain[0][key].shape) != want:
            problems.append(f"{key}: LeRobot returns shape {tuple(plain[0][key].shape)}, feature shape {want}")
    for idx, values in expect["frames"].items():
        item = plain[int(idx)]
        for key, ref in values.items():
            got = item[key].numpy().astype(np.float64)
            ref = np.asarray(ref, np.float64)
            if got.shape != ref.shape or not np.allclose(got, ref, rtol=0, atol=ATOL):
                problems.append(f"frame {idx}: {key}: LeRobot's value differs from what sawam stored "
                                f"(shapes {got.shape} vs {ref.shape})")
    first_of_episode = items[0]
    report["first_frame_pads"] = {k: v.tolist() for k, v in first_of_episode.items() if k.endswith("_is_pad")}
    last = items[int(ds.meta.episodes["length"][0]) - 1]
    report["last_frame_of_episode_0_pads"] = {k: v.tolist() for k, v in last.items() if k.endswith("_is_pad")}
    if not first_of_episode["observation.state_is_pad"].tolist() == [True, False]:
        problems.append("the first frame's history should be padded: observation.state_is_pad != [True, False]")
    if not last["action_is_pad"].tolist() == [False, True, True]:
        problems.append("the last frame's future actions should be padded: action_is_pad != [False, True, True]")
    return report, problems


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    report, problems = check(Path(argv[0]), json.loads(Path(argv[1]).read_text()))
    report["problems"] = problems
    print(json.dumps(report, indent=1))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
