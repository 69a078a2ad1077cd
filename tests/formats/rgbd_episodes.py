"""Tiny synthetic RGB-D episodes and robomimic-style HDF5 files for the dataset tests (no downloads)."""
from __future__ import annotations

import json

import h5py
import numpy as np

from sawam.formats.episode import Episode

CAMERAS = ("wrist", "agentview")
OBS_PREFIX = {"wrist": "robot0_eye_in_hand", "agentview": "agentview"}
INSTRUCTIONS = ("lift the red cube", "open the top drawer", "lift the red cube")


def make_episode(seed: int = 0, steps: int = 12, size: int = 32, cameras=CAMERAS, holes: bool = True) -> Episode:
    """Smooth moving gradients + a box (what a tabletop render looks like to a video codec), metric depth
    with 0 / NaN / inf holes, 9-D proprio, 7-D actions, intrinsics, extrinsics and simulator states."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    rgb, depth, intr, extr = {}, {}, {}, {}
    for c, cam in enumerate(cameras):
        frames, maps = [], []
        for t in range(steps):
            img = np.stack([60 + 120 * xx + 3 * t, 70 + 100 * yy + 25 * c, 90 + 60 * xx * yy + 2 * t + seed], -1)
            y0, x0 = (size // 4 + t) % (size // 2), size // 3
            img[y0:y0 + size // 4, x0:x0 + size // 4] = (190, 70, 60)
            frames.append(np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8))
            d = 0.35 + 0.5 * c + 0.9 * yy + 0.01 * t
            d[y0:y0 + size // 4, x0:x0 + size // 4] -= 0.1
            maps.append(d)
        d = np.stack(maps).astype(np.float32)
        if holes:
            d[:, 0, :3] = 0.0
            d[:, 1, 0] = np.nan
            d[:, 2, 0] = np.inf
        rgb[cam], depth[cam] = np.stack(frames), d
        intr[cam] = np.array([[40.0, 0, size / 2], [0, 40.0, size / 2], [0, 0, 1]])
        e = np.tile(np.eye(4), (steps, 1, 1))
        e[:, 0, 3] = np.linspace(0, 0.1, steps) + c
        extr[cam] = e
    return Episode(rgb=rgb, depth=depth, proprio=rng.normal(size=(steps, 9)).astype(np.float32),
                   actions=rng.uniform(-1, 1, (steps, 7)).astype(np.float32),
                   instruction=INSTRUCTIONS[seed % len(INSTRUCTIONS)], success=seed % 3 != 1, intrinsics=intr,
                   extrinsics=extr, states=rng.normal(size=(steps, 5)), meta={"seed": seed})


def assert_frames_match_episode(ds, index: int, steps) -> Episode:
    """``ds.frame(index, step)`` equals step ``step`` of ``ds.episode(index)`` in every camera and field."""
    ep = ds.episode(index)
    for step in steps:
        f = ds.frame(index, step)
        for cam in ds.cameras:
            np.testing.assert_array_equal(f.rgb[cam], ep.rgb[cam][step])
            np.testing.assert_array_equal(f.depth[cam], ep.depth[cam][step])
        np.testing.assert_array_equal(f.proprio, ep.proprio[step])
        np.testing.assert_array_equal(f.action, ep.actions[step])
    return ep


def make_episodes(n: int = 3, **kw) -> list[Episode]:
    return [make_episode(s, **kw) for s in range(n)]


def write_robomimic(path, episodes, *, flip: str | None = None, depth_scale: float = 1.0, image_suffix="_image",
                    prefix=OBS_PREFIX, attrs_instruction: str = "demo", depth_trailing_one: bool = True):
    """A raw robomimic-style file the way robosuite collection stores it: flipped images (``flip``),
    depth as T,H,W,1, proprio as separate robot0_* keys, instruction in ``ep_meta`` (RoboCasa style)."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "env_kwargs": {"control_freq": 20}})
        for i, ep in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=ep.actions.astype(np.float64))
            g.create_dataset("states", data=ep.states)
            obs = g.create_group("obs")
            for cam, img in ep.rgb.items():
                img = img[:, ::-1] if flip == "vertical" else img[:, ::-1, ::-1] if flip == "rot180" else img
                obs.create_dataset(prefix[cam] + image_suffix, data=img)
                d = ep.depth[cam]
                d = d[:, ::-1] if flip == "vertical" else d[:, ::-1, ::-1] if flip == "rot180" else d
                d = d[..., None] if depth_trailing_one else d
                obs.create_dataset(prefix[cam] + "_depth", data=d * depth_scale)
            obs.create_dataset("robot0_gripper_qpos", data=ep.proprio[:, :2])
            obs.create_dataset("robot0_eef_pos", data=ep.proprio[:, 2:5])
            obs.create_dataset("robot0_eef_quat", data=ep.proprio[:, 5:9])
            g.attrs["num_samples"] = ep.length
            if attrs_instruction == "demo":
                g.attrs["ep_meta"] = json.dumps({"lang": ep.instruction, "layout_id": 1})
    return path
