"""The simulator seam (sawam.sim.simulators): both simulators registered by name with their tasks, envs and experts
behind the one RGBDEnv protocol, and task names checked with hints that name the right simulator. Real robosuite and
Meta-World envs, no cameras (no rendering) except where a frame is read."""
import numpy as np
import pytest

from sawam.sim.simulators import SIMULATORS, RGBDEnv, Simulator, register, simulator


def test_both_simulators_are_registered_with_their_conventions():
    assert set(SIMULATORS) >= {"robosuite", "metaworld"}
    rs, mw = simulator("robosuite"), simulator("metaworld")
    assert (rs.action_dim, rs.proprio_dim, mw.action_dim, mw.proprio_dim) == (7, 9, 4, 4)
    assert "Lift" in rs.tasks() and "peg-insert-side" in mw.tasks()
    assert simulator(mw) is mw
    with pytest.raises(KeyError, match="no simulator 'gazebo'; simulators: robosuite, metaworld"):
        simulator("gazebo")
    with pytest.raises(ValueError, match="registered already"):
        register(rs)


def test_task_names_get_hints_that_name_the_simulator():
    rs, mw = simulator("robosuite"), simulator("metaworld")
    assert rs.check_task("Lift") == "Lift"
    with pytest.raises(KeyError, match=r"did you mean Lift\?"):
        rs.check_task("lift")
    with pytest.raises(KeyError, match=r"it is a metaworld task \(--sim metaworld\)"):
        rs.check_task("peg-insert-side")
    with pytest.raises(KeyError, match=r"it is a robosuite task \(--sim robosuite\)"):
        mw.check_task("Stack")
    with pytest.raises(KeyError, match="did you mean pick-place"):
        mw.check_task("pick-plac")


@pytest.mark.parametrize("name,task", [("robosuite", "Lift"), ("metaworld", "reach")])
def test_each_simulator_makes_an_env_and_an_expert_that_act_together(name, task):
    sim: Simulator = simulator(name)
    env = sim.make_env(task, cameras=("wrist",), image_size=(32, 32))
    try:
        assert isinstance(env, RGBDEnv)
        expert = sim.make_expert(task, noise=0.0)
        env.reset(seed=4)
        expert.reset(seed=4)
        expert.attach(env)
        frame = env.observe()
        assert frame.rgb["wrist"].shape == (32, 32, 3) and frame.proprio.shape == (sim.proprio_dim,)
        a = expert.select_action()
        assert a.shape == (sim.action_dim,) and np.all(np.abs(a) <= 1)
        env.step(a)
        meta = sim.episode_meta(env, seed=4)
        assert meta["sim"] == name and meta["task"] == task and meta["fps"] == sim.fps and meta["seed"] == 4
        assert len(meta["action_names"]) == sim.action_dim and meta["cameras"] == dict(env.cameras)
    finally:
        env.close()
