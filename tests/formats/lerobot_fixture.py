"""What ``tests/fixtures/lerobot_rgbd/`` holds: a dataset written by LeRobot's own writer (``lerobot-dataset``
0.4.4, ``scripts/lerobot/make_fixture.py``), as functions of (camera, episode, frame).

numpy only: ``make_fixture.py`` imports this module from the LeRobot environment, where sawam is absent.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_rgbd"
H, W, FPS = 24, 32, 10
LENGTHS = (6, 5)
TASKS = ("lift the red cube", "open the drawer")
CAMERAS = ("agentview", "wrist")
WRIST_HOLE = (slice(0, 3), slice(0, 4))  # the wrist camera's no-reading corner (stored as 0)


def depth_m(cam: str, episode: int, frame: int) -> np.ndarray:
    """H,W float64 metres: a tilted plane moving with time; the wrist camera has a 0 (hole) corner."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    base = 0.6 if cam == "agentview" else 0.25
    d = base + 0.01 * yy + 0.002 * xx + 0.02 * frame + 0.1 * episode
    if cam == "wrist":
        d[WRIST_HOLE] = 0.0
    return d


def stored_depth(cam: str, episode: int, frame: int) -> np.ndarray:
    """As written: agentview float32 metres (H, W, 1), wrist uint16 millimetres (H, W)."""
    d = depth_m(cam, episode, frame)
    return d.astype(np.float32)[..., None] if cam == "agentview" else np.rint(d * 1000).astype(np.uint16)


def rgb(cam: str, episode: int, frame: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    c = 0 if cam == "agentview" else 40
    img = np.stack([40 + 5 * xx + 8 * frame, 60 + 6 * yy + c, 100 + 30 * episode + 0 * xx], -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def state(episode: int, frame: int) -> np.ndarray:
    return (np.arange(9) * 0.1 + frame * 0.01 + episode).astype(np.float32)


def action(episode: int, frame: int) -> np.ndarray:
    return (np.sin(np.arange(7) + frame + 10 * episode) * 0.5).astype(np.float32)
