"""Write ``tests/fixtures/lerobot_rgbd/`` with LeRobot's own writer (``lerobot-dataset`` 0.4.x).

Run with the LeRobot environment (see ``scripts/lerobot/README.md``)::

    /work/lerobot-venv/bin/python scripts/lerobot/make_fixture.py [OUT]

The dataset is what a LeRobot user records for an RGB-D robot: ``LeRobotDataset.create`` with two cameras,
``add_frame`` per step and ``save_episode`` per episode, ``finalize`` at the end. It covers the depth
conventions LeRobot 0.4.x users bring (depth is a numeric feature there, stored as nested lists):

- ``observation.images.agentview``: video (LeRobot's default codec, libsvtav1), 24x32 RGB;
  ``observation.depth.agentview``: float32 metres, shape ``(H, W, 1)``, names [height, width, channels].
- ``observation.images.wrist``: image (PNG in parquet), 24x32 RGB;
  ``observation.depth.wrist``: uint16 millimetres, shape ``(H, W)``, names [height, width], 0 = no reading.

The values are a deterministic function of (camera, episode, frame, pixel), defined once in
``tests/formats/lerobot_fixture.py``, which the tests compare against.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(Path(__file__).resolve().parent / "tv_shim"), str(REPO)]  # torchvision stand-in (PyAV)

from ledataset.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from tests.formats.lerobot_fixture import (  # noqa: E402  (numpy only: the expected values, shared with the tests)
    FIXTURE,
    FPS,
    LENGTHS,
    TASKS,
    H,
    W,
    action,
    rgb,
    state,
    stored_depth,
)


def features() -> dict:
    img = {"shape": (H, W, 3), "names": ["height", "width", "channels"]}
    return {
        "observation.images.agentview": {"dtype": "video", **img},
        "observation.images.wrist": {"dtype": "image", **img},
        "observation.depth.agentview": {"dtype": "float32", "shape": (H, W, 1),
                                        "names": ["height", "width", "channels"]},
        "observation.depth.wrist": {"dtype": "uint16", "shape": (H, W), "names": ["height", "width"]},
        "observation.state": {"dtype": "float32", "shape": (9,), "names": [f"q{i}" for i in range(9)]},
        "action": {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
    }


def main(out: Path) -> None:
    if out.exists():
        shutil.rmtree(out)
    ds = LeRobotDataset.create("sawam/lerobot_rgbd", fps=FPS, features=features(), root=out, robot_type="panda",
                               use_videos=True, image_writer_threads=0)
    for e, n in enumerate(LENGTHS):
        for t in range(n):
            ds.add_frame({
                "observation.images.agentview": rgb("agentview", e, t),
                "observation.images.wrist": rgb("wrist", e, t),
                "observation.depth.agentview": stored_depth("agentview", e, t),
                "observation.depth.wrist": stored_depth("wrist", e, t),
                "observation.state": state(e, t),
                "action": action(e, t),
                "task": TASKS[e % len(TASKS)],
            })
        ds.save_episode()
    ds.finalize()
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"wrote {out}: {len(LENGTHS)} episodes, {sum(LENGTHS)} frames, {size / 1024:.0f} KiB")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else FIXTURE)
