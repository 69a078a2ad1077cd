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


@pytest.mark.parametrize("task", ["Lift", "Stack", "PickPlaceCan"])
@pytest.mark.parametrize("axis", ["robot_init", "layout"])
def test_expert_solves_perturbed_initial_states(task, axis):
    """The robustness axes that move the initial state keep the task solvable: the privileged expert still
    succeeds from the perturbed robot posture / object layout (so a policy's drop there is the policy's)."""
    from sawam.sim.env import SimEnv
    from sawam.sim.experts import make_expert
    from sawam.sim.perturb import AXES, Perturbation, parse_perturbations

    env = SimEnv(task, cameras=None)
    expert = make_expert(task, noise=0.05)
    try:
        for i in range(2):
            s = episode_seed(0, i)
            Perturbation(parse_perturbations(AXES[axis]), s).reset_env(env)
            expert.reset(seed=s)
            expert.attach(env)
            ok = False
            for _ in range(env.horizon):
                ok = env.step(expert.select_action())[2]
                if ok:
                    break
            assert ok, f"{task} expert failed under {axis} on episode {i} (phase {expert.phase})"
    finally:
        env.close()

