"""Closed-loop evaluator: expert ~100%, random ~0%, worker count does not change results, chunk queue,
videos with the predicted future, and a real SAWAMPolicy driven through the batch contract."""
import json

import numpy as np
import pytest

from sawam.sim.evaluate import EvalConfig, evaluate, wilson_interval
from sawam.sim.video import layout
from tests.sim.policies import ScriptedPolicy


def _outcomes(report):
    return [(r["seed"], r["index"], r["episode_seed"], r["success"], r["length"], r["final_state"])
            for r in report["episodes"]]


def test_wilson_interval():
    lo, hi = wilson_interval(50, 50)
    assert hi == 1.0 and 0.92 < lo < 0.94
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and 0.27 < hi < 0.29


def test_expert_succeeds_random_fails(tmp_path):
    out = tmp_path / "expert.json"
    rep = evaluate("expert", EvalConfig("Lift", episodes=2, seeds=(0, 1), out=str(out), progress=False))
    assert rep["success_rate"] == 1.0 and [p["success_rate"] for p in rep["per_seed"]] == [1.0, 1.0]
    saved = json.loads(out.read_text())
    assert saved["per_seed"][0]["ci95"][1] == 1.0 and len(saved["episodes"]) == 4
    assert all(r["renders"] == 0 for r in rep["episodes"])  # privileged expert: nothing rendered
    rnd = evaluate("random", EvalConfig("Lift", episodes=2, seeds=(0,), horizon=40, progress=False))
    assert rnd["success_rate"] == 0.0 and rnd["mean_length"] == 40


def test_worker_count_does_not_change_results(tmp_path):
    """Also with failure records (the expert gets the static predictor; a horizon of 30 steps after the grasp
    runs past its success, so records need steps after the episode ended): they change no outcome either."""
    from sawam.sim.records import iter_records

    cfg = dict(episodes=2, seeds=(5, 6), progress=False, image_size=(32, 32), failure_horizon=30)
    plain = evaluate("expert:0.2", EvalConfig("Lift", workers=1, **cfg))
    one = evaluate("expert:0.2", EvalConfig("Lift", workers=1, failure_records=str(tmp_path / "w1"), **cfg))
    two = evaluate("expert:0.2", EvalConfig("Lift", workers=2, failure_records=str(tmp_path / "w2"), **cfg))
    assert _outcomes(plain) == _outcomes(one) == _outcomes(two)
    assert len({r[4] for r in _outcomes(one)}) > 1  # noisy episodes differ from each other
    r1, r2 = list(iter_records(tmp_path / "w1")), list(iter_records(tmp_path / "w2"))
    assert len(r1) == len(r2) == 4 and [r.success for r in r1] == [r[3] for r in _outcomes(one)]
    for a, b in zip(r1, r2):
        assert a.meta == b.meta and a.meta["predictor"] == "static" and a.meta["steps"][1] - a.meta["steps"][0] == 30
        for k in ("pred_depth", "real_depth", "mask", "K", "cam_to_world"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert any(r.meta["due_after_end"] for r in r1)
    assert [e["object_error"] for e in one["episodes"]] == [e["object_error"] for e in two["episodes"]]


class ChunkPolicy(ScriptedPolicy):
    """Chunks of H small random actions; 'predicts' the current frame as the future (a stand-in world model)."""

    H = 6
    n_exec = 3

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)
        self.holes = []

    def predict_chunk(self, obs, return_future=False):
        self.holes.append(float(np.mean(obs["depth"]["agentview"] == 0)))
        assert obs["rgb"]["wrist"].shape == (1, 32, 32, 3) and obs["depth"]["wrist"].shape == (1, 32, 32)
        assert obs["proprio"].shape == (1, 9) and obs["instruction"] == "lift the red cube"
        out = {"actions": self.rng.uniform(-0.2, 0.2, (1, self.H, 7))}
        if return_future:
            out["future_rgb"] = {c: np.transpose(v, (0, 3, 1, 2)) for c, v in obs["rgb"].items()}
            out["future_depth"] = dict(obs["depth"])
        return out


def test_chunk_queue_renders_only_when_observing_and_writes_videos(tmp_path):
    import av

    cfg = EvalConfig("Lift", episodes=2, seeds=(0,), horizon=10, cameras=("wrist", "agentview"), image_size=(32, 32),
                     video_dir=str(tmp_path / "videos"), videos=1, perturb="depth_holes=0.2", progress=False)
    policy = ChunkPolicy()
    rep = evaluate(policy, cfg)
    assert 0.1 < np.mean(policy.holes) < 0.3  # the policy saw the perturbed depth
    with_video, without = rep["episodes"]
    assert without["renders"] == 4 and without["video"] is None  # ceil(10 / n_exec=3) observations
    assert with_video["renders"] == 10
    with av.open(with_video["video"]) as f:
        frames = [fr.to_ndarray(format="rgb24") for fr in f.decode(video=0)]
    assert len(frames) == 10
    lay = layout({"wrist": (32, 32), "agentview": (32, 32)}, with_future=True)  # 2 cameras x 4 tiles of 256 px
    assert frames[0].shape == (*lay.size, 3) and lay.tiles[("wrist", 0)][2:] == (256, 256)
    y, x, h, w = lay.tiles[("wrist", 2)]  # the predicted RGB: black (and grey text) until due, then the frame
    assert frames[0][y:y + h, x:x + w].mean() < 15 and frames[-1][y:y + h, x:x + w].mean() > 30


def test_sawam_policy_in_the_loop(tmp_path):
    pytest.importorskip("diffusers")
    from tests.helpers import saved_micro_policy

    folder, _ = saved_micro_policy(tmp_path / "policy")
    rep = evaluate(str(folder), EvalConfig("Lift", episodes=1, seeds=(0,), horizon=6, videos=1,
                                           video_dir=str(tmp_path / "v"), progress=False))
    ep = rep["episodes"][0]
    assert ep["length"] == 6 and ep["video"] and rep["config"]["image_size"] is None
    from sawam.policy import SAWAMPolicy
    from sawam.sim.episode import video_depth_ranges

    policy = SAWAMPolicy.from_pretrained(folder)  # the video's depth colours span the codec's bounds
    assert policy.codec.bounds and video_depth_ranges(policy) == dict(policy.codec.bounds)
    assert video_depth_ranges(ChunkPolicy()) == {}  # no codec: the video's stated default range


class StepPolicy(ScriptedPolicy):
    """Chunks of one action, its select_action: observed at every step."""

    cameras = ("wrist",)

    def reset(self, seed=None):
        self.seen = 0

    def select_action(self, obs):
        self.seen += 1
        assert obs["depth"]["wrist"].shape == (1, 32, 32) and obs["proprio"].shape == (1, 9)
        return np.zeros((1, 7), np.float32)

    def predict_chunk(self, obs, return_future=False):
        return {"actions": self.select_action(obs)[:, None]}


def test_select_action_policy_is_observed_every_step():
    policy = StepPolicy()
    rep = evaluate(policy, EvalConfig("Lift", episodes=1, seeds=(0,), horizon=5, cameras=("wrist",),
                                      image_size=(32, 32), progress=False))
    assert rep["episodes"][0]["renders"] == 5 and policy.seen == 5
