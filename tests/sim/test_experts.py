"""Each scripted expert succeeds on a few seeded episodes (rates over 50 episodes: docs/simulation.md)."""
import pytest

from sawam.sim.collect import run_expert_episode
from sawam.sim.evaluate import episode_seed


@pytest.mark.parametrize("task", ["Lift", "Stack", "PickPlaceCan"])
def test_expert_succeeds(task):
    from sawam.sim.env import SimEnv
    from sawam.sim.experts import make_expert

    env = SimEnv(task, cameras=None)
    expert = make_expert(task, noise=0.05)
    try:
        for i in range(2):
            ok, steps, _ = run_expert_episode(env, expert, episode_seed(0, i), render=False, tail=0)
            assert ok, f"{task} expert failed on episode {i} after {steps} steps (phase {expert.phase})"
            assert steps < env.horizon
    finally:
        env.close()


def test_seeded_reset_is_deterministic(lift_env):
    import numpy as np

    lift_env.reset(seed=11)
    a = lift_env.get_state()
    lift_env.reset(seed=12)
    assert not np.allclose(a, lift_env.get_state())
    lift_env.reset(seed=11)
    np.testing.assert_array_equal(a, lift_env.get_state())
