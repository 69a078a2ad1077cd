"""Shared simulation fixtures: small (64 px, two cameras) envs, built once per test session."""
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

pytest.importorskip("robosuite")
pytest.importorskip("mujoco")


@pytest.fixture(scope="session")
def lift_env():
    from sawam.sim.env import SimEnv

    env = SimEnv("Lift", cameras=("wrist", "agentview", "side"), image_size=(64, 64))
    yield env
    env.close()
