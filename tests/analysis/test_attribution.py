"""Input attribution on real robosuite Lift rollouts: a policy that reads only proprio (or only the wrist
camera) shows exactly that, the sampler-noise floor is measured, bad input is refused, and the CLI
writes its report for a real tiny SAWAMPolicy (random weights: no trained weights exist here)."""
import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite imports mujoco
pytest.importorskip("robosuite")

from sawam.analysis.attribution import attribute, input_names, markdown_table, record_observations, swap  # noqa: E402
from tests.sim.policies import ScriptedPolicy  # noqa: E402


class ProprioPolicy(ScriptedPolicy):
    """Deterministic chunks from the end-effector position only."""

    H = 6

    def reset(self, seed=None):
        pass

    def predict_chunk(self, obs):
        p = np.asarray(obs["proprio"], np.float64)[:, 2:5]
        a = np.concatenate([np.tanh(5 * p), np.zeros((1, 4))], axis=1)
        return {"actions": np.repeat(a[:, None], 6, axis=1)}


class WristPolicy(ScriptedPolicy):
    """Chunks from the wrist image's mean colour, plus seeded sampler noise."""

    H = 6

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)

    def predict_chunk(self, obs):
        m = np.asarray(obs["rgb"]["wrist"], np.float64).mean(axis=(1, 2)) / 255.0  # 1,3
        a = np.concatenate([m - 0.5, np.zeros((1, 4))], axis=1)[:, None] + 0.01 * self.rng.normal(size=(1, 6, 7))
        return {"actions": a}


@pytest.fixture(scope="module")
def env():
    from sawam.sim.env import SimEnv

    e = SimEnv("Lift", cameras=("wrist", "agentview"), image_size=(32, 32))
    yield e
    e.close()


def test_the_input_a_policy_reads_has_the_whole_spread_and_the_others_none(env):
    policy = ProprioPolicy()
    obs = record_observations(policy, env, seed=3, episodes=3, steps=[0, 4], n_exec=4)
    assert [sorted(o) for o in obs] == [[0, 4]] * 3
    res = attribute(policy, obs, n_exec=4)
    assert res.inputs == ["rgb/wrist", "rgb/agentview", "depth/wrist", "depth/agentview", "proprio"]
    assert res.spread > 1e-3 and res.floor == 0.0
    assert res.effect["proprio"] == pytest.approx(res.spread, rel=1e-12)
    assert all(res.effect[k] == 0.0 for k in res.inputs if k != "proprio")
    assert res.per_dim["proprio"][3:] == [0.0] * 4 and min(res.per_dim["proprio"][:3]) > 0
    table = markdown_table(res)
    assert "| `proprio` |" in table and "100%" in table and "t=4" in table


def test_a_camera_policy_and_the_sampler_noise_floor(env):
    policy = WristPolicy()
    res = attribute(policy, record_observations(policy, env, seed=3, episodes=3, steps=[0, 6], n_exec=4), n_exec=4)
    assert res.effect["rgb/agentview"] == 0.0 and res.effect["proprio"] == 0.0  # same sampler seed: identical
    assert 0.002 < res.floor < 0.02  # 0.01 * E|N1 - N2| = 0.0113 per element, up to sampling error
    assert res.effect["rgb/wrist"] > 0.0
    assert set(res.per_step["rgb/wrist"]) == {0, 6}


def test_swap_and_bad_input(env):
    env.reset(seed=0)
    a = env.observe().policy_obs(env.instruction)
    env.step(np.ones(7) * 0.5)
    b = env.observe().policy_obs(env.instruction)
    s = swap(a, b, "depth/wrist")
    assert s["depth"]["wrist"] is b["depth"]["wrist"] and s["depth"]["agentview"] is a["depth"]["agentview"]
    assert a["depth"]["wrist"] is not b["depth"]["wrist"] and s["rgb"] is not a["rgb"]  # a is not modified
    assert input_names(a)[-1] == "proprio"
    with pytest.raises(KeyError, match="input 'rgb/side' is not in both observations"):
        swap(a, b, "rgb/side")
    with pytest.raises(ValueError, match="need 2 or more, got 1"):
        attribute(ProprioPolicy(), [{0: a}], n_exec=2)
    with pytest.raises(ValueError, match="same steps"):
        attribute(ProprioPolicy(), [{0: a}, {1: b}], n_exec=2)
    with pytest.raises(TypeError, match=r"attribution \(it compares predicted chunks\): object is not a "
                                        r"sawam.protocols.Policy: it has no metadata, needs_observation, predict_chunk"):
        attribute(object(), [{0: a}, {0: b}], n_exec=2)


def test_cli_on_a_tiny_sawam_policy(tmp_path):
    pytest.importorskip("diffusers")
    from sawam.cli import main
    from tests.helpers import saved_micro_policy

    folder, cfg = saved_micro_policy(tmp_path / "policy")
    assert main(["attribution", "--policy", str(folder), "--task", "Lift", "--out", str(tmp_path / "attr"),
                 "--episodes", "2", "--steps", "0,4"]) == 0
    res = json.loads((tmp_path / "attr" / "results.json").read_text())
    assert res["inputs"] == ["rgb/wrist", "rgb/agentview", "depth/wrist", "depth/agentview", "proprio"]
    assert res["n_exec"] == cfg.policy.n_exec and res["steps"] == [0, 4]
    assert res["floor"] > 0 and all(np.isfinite(v) for v in res["effect"].values())
    assert "Effect of swapping one input" in (tmp_path / "attr" / "summary.md").read_text()
    assert main(["attribution", "--policy", str(folder), "--task", "Lift", "--out", str(tmp_path / "x"),
                 "--steps", ","]) == 2
