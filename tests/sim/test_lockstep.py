"""Lockstep evaluation (``EvalConfig.batch``): several envs share one policy and their chunks are predicted in one
batched call. The records (success, length, final simulator state hash, renders) must be those of the
one-episode-at-a-time path for the same seeds, in process and with worker processes, with a video (which asks
for the decoded future of one episode only) in the mix. The policy is a random-weight micro SAWAMPolicy (no
published weights here); its random actions make every episode's final state a sensitive fingerprint."""
import pytest

from sawam.sim.evaluate import EvalConfig, evaluate

pytest.importorskip("diffusers")


def _outcomes(report):
    return [(r["seed"], r["index"], r["episode_seed"], r["success"], r["length"], r["renders"], r["final_state"])
            for r in report["episodes_detail"]]


@pytest.fixture(scope="module")
def micro_policy(tmp_path_factory):
    from tests.helpers import saved_micro_policy

    folder, _ = saved_micro_policy(tmp_path_factory.mktemp("lockstep") / "policy")
    return str(folder)


def test_lockstep_matches_one_episode_at_a_time(micro_policy, tmp_path):
    common = dict(episodes=3, seeds=(0, 1), horizon=12, threads=1, videos=1, progress=False)
    one = evaluate(micro_policy, EvalConfig("Lift", video_dir=str(tmp_path / "one"), **common))
    batched = evaluate(micro_policy, EvalConfig("Lift", batch=4, video_dir=str(tmp_path / "batched"), **common))
    workers = evaluate(micro_policy, EvalConfig("Lift", batch=2, workers=2, video_dir=str(tmp_path / "w"), **common))
    assert len(one["episodes_detail"]) == 6
    assert len({r[-1] for r in _outcomes(one)}) == 6  # six different episodes
    assert _outcomes(batched) == _outcomes(one)
    assert _outcomes(workers) == _outcomes(one)
    videos = [r["video"] for r in batched["episodes_detail"] if r["video"]]
    assert len(videos) == 2  # the first episode of each seed, written while the other slots played without
    assert [r["renders"] for r in batched["episodes_detail"]][:3] == [12, 3, 3]  # a video renders every step
    assert batched["config"]["batch"] == 4


def test_lockstep_refuses_a_policy_without_per_sample_noise():
    class Chunks:
        def reset(self, seed=None):
            pass

        def predict_chunk(self, obs, return_future=False):
            raise AssertionError("must not be called")

    with pytest.raises(ValueError, match="per-sample noise generators.*batch 1"):
        evaluate(Chunks(), EvalConfig("Lift", episodes=1, seeds=(0,), horizon=4, batch=2, image_size=(32, 32),
                                      progress=False))


def test_batch_and_workers_are_validated():
    with pytest.raises(ValueError, match="batch must be >= 1"):
        EvalConfig("Lift", batch=0)
