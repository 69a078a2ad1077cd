"""Lockstep evaluation (``EvalConfig.batch``): several envs share one policy and their chunks are predicted in one
batched call. What ``--batch`` guarantees (sawam.sim.lockstep): the same episodes, in the same order, with the same
episode seeds and per-episode noise streams as the one-episode-at-a-time path, in process and with worker processes,
with a video (which asks for the decoded future of one episode only) in the mix; a sawam policy's chunks equal the
batch-1 ones up to float rounding (a batched DiT forward may round differently from batch 1 on some CPUs, so the
trajectories, and the final simulator states, may then diverge); a policy whose math is batch-invariant by
construction (``Noisy``: per-sample float64 noise from per-sample generators) gives bit-identical records. The
sawam policy is a random-weight micro SAWAMPolicy (no published weights here)."""
import numpy as np
import pytest
import torch

from sawam.observation import Observation, ObservationError
from sawam.sim.evaluate import EvalConfig, evaluate
from tests.helpers import assert_matches_to_scale
from tests.sim.policies import ScriptedPolicy


def _outcomes(report):
    return [(r["seed"], r["index"], r["episode_seed"], r["success"], r["length"], r["renders"], r["final_state"])
            for r in report["episodes"]]


def _episodes(report):
    return [(r["seed"], r["index"], r["episode_seed"]) for r in report["episodes"]]


@pytest.fixture(scope="module")
def micro_policy(tmp_path_factory):
    pytest.importorskip("diffusers")
    from tests.helpers import saved_micro_policy

    folder, _ = saved_micro_policy(tmp_path_factory.mktemp("lockstep") / "policy")
    return str(folder)


class Recording:
    """A saved SAWAMPolicy that keeps every action chunk it returns, per episode seed (the seed its stream was
    reset to alone; the seed of the sample's generator in a batch)."""

    needs_observation = True

    def __init__(self, folder):
        from sawam.policy import SAWAMPolicy

        self.policy, self.chunks, self.seed_of, self.seed = SAWAMPolicy.from_pretrained(folder), {}, {}, None

    @property
    def metadata(self):
        return self.policy.metadata

    def noise_generator(self, seed=None):
        g = self.policy.noise_generator(seed)
        self.seed_of[id(g)] = seed
        return g

    def reset(self, seed=None):
        self.seed = seed
        self.policy.reset(seed=seed)

    def select_action(self, obs):
        raise AssertionError("the runner asks for chunks")

    def predict_chunk(self, obs, *, return_future=False, generator=None, **kw):
        out = self.policy.predict_chunk(obs, return_future=return_future, generator=generator, **kw)
        seeds = [self.seed] if generator is None else [self.seed_of[id(g)] for g in generator]
        for k, s in enumerate(seeds):
            self.chunks.setdefault(s, []).append(out["actions"][k].clone())
        return out


def test_lockstep_plays_the_same_episodes_with_chunks_equal_up_to_rounding(micro_policy, tmp_path):
    common = dict(episodes=3, seeds=(0, 1), horizon=12, threads=1, videos=1, progress=False)
    alone, together = Recording(micro_policy), Recording(micro_policy)
    one = evaluate(alone, EvalConfig("Lift", video_dir=str(tmp_path / "one"), **common))
    batched = evaluate(together, EvalConfig("Lift", batch=4, video_dir=str(tmp_path / "batched"), **common))
    workers = evaluate(micro_policy, EvalConfig("Lift", batch=2, workers=2, video_dir=str(tmp_path / "w"), **common))
    assert len(one["episodes"]) == one["n_episodes"] == 6
    assert len({r["final_state"] for r in one["episodes"]}) == 6  # six different episodes
    assert _episodes(batched) == _episodes(one) and _episodes(workers) == _episodes(one)
    assert len(set(alone.chunks)) == 6 and alone.chunks.keys() == together.chunks.keys()
    for s in alone.chunks:  # each first chunk: the same observation (seeded reset), the same noise; 4e-7 seen here
        assert_matches_to_scale(together.chunks[s][0], alone.chunks[s][0], rel=1e-4, what=f"episode seed {s}")
    firsts = [c[0] for c in alone.chunks.values()]
    assert all((a - firsts[0]).abs().max() > 1e-2 for a in firsts[1:])  # the tolerance is far below what differs
    for rep in (batched, workers):
        videos = [r["video"] for r in rep["episodes"] if r["video"]]
        assert len(videos) == 2  # the first episode of each seed, written while the other slots played without
    # a random policy lifts nothing in 12 steps: every episode runs to the horizon, so the renders are fixed
    assert [r["renders"] for r in batched["episodes"]][:3] == [12, 3, 3]  # a video renders every step
    assert batched["config"]["batch"] == 4


def test_lockstep_refuses_a_policy_without_per_sample_noise():
    class Chunks(ScriptedPolicy):  # a Policy, but not a Seedable one
        def predict_chunk(self, obs, return_future=False):
            raise AssertionError("must not be called")

    with pytest.raises(ValueError, match="per-sample noise generators.*batch 1"):
        evaluate(Chunks(), EvalConfig("Lift", episodes=1, seeds=(0,), horizon=4, batch=2, image_size=(32, 32),
                                      progress=False))


def test_batch_and_workers_are_validated():
    with pytest.raises(ValueError, match="batch must be >= 1"):
        EvalConfig("Lift", batch=0)


class Noisy(ScriptedPolicy):
    """A Seedable policy: chunks of small actions drawn from the episode's generator (its own stream, reset per
    episode, alone; ``generator[k]`` for sample ``k`` of a batch). It checks what it is given as a SAWAMPolicy
    does and keeps every sample, per episode seed, as a batch of one."""

    H, n_exec, cameras = 4, 2, ("wrist",)

    def __init__(self):
        self.seen = {}

    def noise_generator(self, seed=None):
        return torch.Generator().manual_seed(0 if seed is None else int(seed))

    def reset(self, seed=None):
        self.stream = self.noise_generator(seed)

    def predict_chunk(self, obs, *, return_future=False, seed=None, generator=None, num_steps=None):
        obs = Observation.from_mapping(obs, meta=self.metadata)
        gens = [self.stream] if generator is None else list(generator)
        for k, g in enumerate(gens):
            self.seen.setdefault(g.initial_seed(), []).append(obs.take(k))
        acts = [0.2 * torch.rand(self.H, 7, generator=g, dtype=torch.float64) - 0.1 for g in gens]
        return {"actions": torch.stack(acts).numpy()}


def test_lockstep_batches_the_rendered_observations_checked_once(monkeypatch):
    """Each rendered frame is checked once (its Observation is built when it is rendered); the batches of them
    are concatenated without another check, and each sample is the frame its episode rendered alone."""
    checks = []
    post_init, from_mapping = Observation.__post_init__, Observation.from_mapping.__func__

    def counted_post_init(self):
        checks.append("constructor")
        post_init(self)

    def counted_from_mapping(cls, obs, **kw):
        if not isinstance(obs, Observation):  # a mapping: the full check (an Observation: shapes against meta)
            checks.append("mapping")
        return from_mapping(cls, obs, **kw)

    monkeypatch.setattr(Observation, "__post_init__", counted_post_init)
    monkeypatch.setattr(Observation, "from_mapping", classmethod(counted_from_mapping))
    common = dict(episodes=3, seeds=(0,), horizon=7, progress=False)
    alone, batched = Noisy(), Noisy()
    one = evaluate(alone, EvalConfig("Lift", **common))
    assert checks == ["constructor"] * sum(r["renders"] for r in one["episodes"])
    checks.clear()
    together = evaluate(batched, EvalConfig("Lift", batch=3, **common))
    assert _outcomes(together) == _outcomes(one)  # exact: Noisy's math is per sample, batch-invariant by construction
    renders = sum(r["renders"] for r in together["episodes"])
    assert renders == 12 and checks == ["constructor"] * renders  # 3 episodes x ceil(7 / n_exec=2) chunks
    assert alone.seen.keys() == batched.seen.keys() and len(alone.seen) == 3
    for s in alone.seen:
        assert len(alone.seen[s]) == len(batched.seen[s]) == 4
        for a, b in zip(alone.seen[s], batched.seen[s]):
            assert a.instruction == b.instruction and a.cameras == b.cameras == ("wrist",)
            np.testing.assert_array_equal(a.rgb["wrist"], b.rgb["wrist"])
            np.testing.assert_array_equal(a.depth["wrist"], b.depth["wrist"])
            np.testing.assert_array_equal(a.proprio, b.proprio)


def test_concat_names_a_camera_of_another_size():
    def obs(size):
        return Observation(rgb={"wrist": np.zeros((1, *size, 3), np.uint8)}, depth={},
                           proprio=np.zeros((1, 9), np.float32), instruction="lift")

    both = Observation.concat([obs((8, 8)), obs((8, 8))])
    assert both.batch_size == 2 and both.rgb["wrist"].shape == (2, 8, 8, 3) and both.instruction == ("lift",) * 2
    with pytest.raises(ObservationError, match=r"observation 1\.rgb/wrist: images of \(8, 6\) pixels, the first "
                                               r"observation's are \(8, 8\)"):
        Observation.concat([obs((8, 8)), obs((8, 6))])
