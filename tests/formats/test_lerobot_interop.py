"""What sawam writes, loaded by LeRobot's own loader (``LeRobotDataset`` + ``delta_timestamps``, lerobot-dataset
0.4.x) through ``scripts/lerobot/check_sawam_output.py``.

Needs the separate LeRobot environment (``scripts/lerobot/README.md``): ``$SAWAM_LEROBOT_PYTHON`` or
``/work/lerobot-venv/bin/python``; skipped where it is absent (CI). The fixture-reading tests in
``test_lerobot_fixture.py`` run everywhere.
"""
import json
import os
import subprocess
import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from sawam.formats.lerobot import LeRobotDataset, LeRobotWriter

from . import lerobot_fixture as fx

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "lerobot" / "check_sawam_output.py"
LEROBOT_PYTHON = Path(os.environ.get("SAWAM_LEROBOT_PYTHON", "/work/lerobot-venv/bin/python"))
TIMEOUT_S = 300


@cache
def lerobot_available() -> bool:
    if not LEROBOT_PYTHON.is_file():
        return False
    probe = subprocess.run([str(LEROBOT_PYTHON), "-c", "import ledataset.datasets"], capture_output=True,
                           timeout=TIMEOUT_S, env={**os.environ, "PYTHONPATH": str(SCRIPT.parent / "tv_shim")})
    return probe.returncode == 0


pytestmark = pytest.mark.skipif(not lerobot_available(), reason=f"no LeRobot environment at {LEROBOT_PYTHON} "
                                "(set SAWAM_LEROBOT_PYTHON; see scripts/lerobot/README.md)")


def write_from_fixture(root: Path, **kw) -> dict:
    """sawam re-writes the LeRobot-written fixture; returns the EXPECT.json content (what sawam stored)."""
    src = LeRobotDataset(fx.FIXTURE)
    with LeRobotWriter(root, fps=src.fps, **kw) as w:
        for i in range(len(src)):
            w.add_episode(src.episode(i))
    ds = LeRobotDataset(root)
    frames, first = {}, 0
    mm = kw.get("depth_storage") == "uint16_mm"  # then LeRobot returns the stored millimetres
    for e, n in enumerate(ds.lengths()):
        ep = ds.episode(e, rgb=False)
        for t in (0, n - 1):
            depth = {f"observation.depth.{c}": (np.rint(d[t] * 1000) if mm else d[t])[..., None].tolist()
                     for c, d in ep.depth.items()}
            frames[str(first + t)] = {"observation.state": ep.proprio[t].tolist(), "action": ep.actions[t].tolist(),
                                      **depth}
        first += n
    return {"frames": frames, "depth_cameras": list(ds.depth_cameras)}


def run_check(root: Path, expect: dict, tmp_path: Path):
    path = tmp_path / "expect.json"
    path.write_text(json.dumps(expect))
    proc = subprocess.run([str(LEROBOT_PYTHON), str(SCRIPT), str(root), str(path)], capture_output=True, text=True,
                          timeout=TIMEOUT_S, env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"})
    report = json.loads(proc.stdout) if proc.stdout.strip().startswith("{") else None
    return proc, report


@pytest.mark.parametrize("kw", [{}, {"rgb_storage": "image", "depth_storage": "uint16_mm"}],
                         ids=["video_float32", "image_uint16"])
def test_lerobot_loads_what_sawam_writes(tmp_path, kw):
    root = tmp_path / "sawam_out"
    proc, report = run_check(root, write_from_fixture(root, **kw), tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert report["problems"] == [] and report["total_frames"] == sum(fx.LENGTHS)
    shapes = report["item_shapes"]
    for cam in fx.CAMERAS:  # what a LeRobot user gets: LeRobot's own depth shape, one step of history
        assert shapes[f"observation.depth.{cam}"] == [2, fx.H, fx.W, 1]
        assert shapes[f"observation.images.{cam}"] == [2, 3, fx.H, fx.W]
        assert report["plain_item_shapes"][f"observation.depth.{cam}"] == [fx.H, fx.W, 1]
    assert shapes["action"] == [3, 7] and report["first_frame_pads"]["observation.state_is_pad"] == [True, False]


def test_the_check_fails_on_a_wrong_value(tmp_path):
    root = tmp_path / "sawam_out"
    expect = write_from_fixture(root)
    expect["frames"]["0"]["action"][0] += 0.5
    proc, report = run_check(root, expect, tmp_path)
    assert proc.returncode == 1 and any("frame 0: action" in p for p in report["problems"]), proc.stdout[-2000:]


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
