"""What the training tests share: a small RGB-D LeRobot dataset written once per test module."""
import pytest

from sawam.formats.lerobot import LeRobotWriter
from tests.formats.rgbd_episodes import make_episodes


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """4 synthetic RGB-D episodes of 12 steps at 32x32 (PNG RGB), as `sawam train --data` reads them."""
    root = tmp_path_factory.mktemp("data") / "lift"
    with LeRobotWriter(root, fps=20, rgb_storage="image") as w:
        for ep in make_episodes(4, steps=12, size=32):
            w.add_episode(ep)
    return root
