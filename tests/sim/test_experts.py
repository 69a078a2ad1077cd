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



def test_expert_predict_chunk_is_its_next_action(lift_env):
    """The protocol's predict_chunk: the action select_action would take, as a 1x1x7 chunk, advancing the phase
    machine and the noise stream the same way; seed= / generator= draw the noise from their own streams."""
    import numpy as np
    import torch

    from sawam.sim.experts import ExpertPolicy

    lift_env.reset(seed=11)
    stepped, chunked = ExpertPolicy("Lift", noise=0.05, seed=4), ExpertPolicy("Lift", noise=0.05, seed=4)
    for e in (stepped, chunked):
        e.attach(lift_env)
    for _ in range(3):  # same env state for both: the expert reads the simulator only
        a, chunk = stepped.select_action(), chunked.predict_chunk(None)["actions"]
        assert chunk.shape == (1, 1, 7)
        np.testing.assert_array_equal(chunk[0, 0], a)
    assert stepped.t_phase == chunked.t_phase == 3
    by_seed = [ExpertPolicy("Lift", seed=0) for _ in range(2)]
    by_gen = [ExpertPolicy("Lift", seed=0) for _ in range(2)]
    for e in by_seed + by_gen:
        e.attach(lift_env)
    s = [e.predict_chunk(None, seed=9)["actions"] for e in by_seed]
    g = [e.predict_chunk(None, generator=[torch.Generator().manual_seed(9)])["actions"] for e in by_gen]
    np.testing.assert_array_equal(s[0], s[1])
    np.testing.assert_array_equal(g[0], g[1])
    assert not np.array_equal(s[0], g[0])  # numpy and torch streams differ; each is reproducible
    fresh = ExpertPolicy("Lift", seed=0)
    fresh.attach(lift_env)  # by_seed[0] used seed=9 once: its own stream is still at its first draw
    np.testing.assert_array_equal(by_seed[0].select_action(), fresh.select_action())
