"""``sawam ablate``'s pooling over training seeds and its table (numbers only; the end-to-end run is in
tests/test_demo.py)."""
import pytest

from sawam.analysis.ablate import ablation_table, pooled_eval
from sawam.experiment import DemoConfig
from sawam.intervals import wilson_interval


def _eval(wins_per_seed: list[int], episodes: int, mean_length: float) -> dict:
    per_seed = [{"seed": 100 + i, "episodes": episodes, "successes": k, "success_rate": k / episodes}
                for i, k in enumerate(wins_per_seed)]
    n, k = episodes * len(per_seed), sum(wins_per_seed)
    return {"success_rate": k / n, "ci95": list(wilson_interval(k, n)), "episodes": n, "mean_length": mean_length,
            "per_seed": per_seed}


def test_pooled_eval_sums_episodes_over_training_seeds():
    per_seed = {0: {"eval": _eval([3, 4], 10, 100.0)}, 2: {"eval": _eval([9, 8], 10, 50.0)}}
    ev = pooled_eval(per_seed)
    assert ev["episodes"] == 40 and ev["success_rate"] == 24 / 40
    assert ev["ci95"] == list(wilson_interval(24, 40))
    assert ev["mean_length"] == pytest.approx(75.0)  # episode-weighted
    assert [(p["train_seed"], p["seed"], p["successes"]) for p in ev["per_seed"]] == \
        [(0, 100, 3), (0, 101, 4), (2, 100, 9), (2, 101, 8)]
    assert [(p["train_seed"], p["successes"], p["episodes"]) for p in ev["per_train_seed"]] == [(0, 7, 20), (2, 17, 20)]


def test_table_shows_each_training_seed_when_there_are_several():
    per_seed = {0: {"eval": _eval([3, 4], 10, 100.0)}, 1: {"eval": _eval([9, 8], 10, 50.0)}}
    rows = {"rgb_only": {"metrics": {"loss": 0.5, "val_action_l1": 0.1}, "seeds": per_seed,
                         "eval": pooled_eval(per_seed)}}
    table = ablation_table(rows)
    assert "| rgb_only | none (RGB only) | 60% (24/40) | 45%-74% |" in table
    assert table.splitlines()[0].endswith("per training seed |") and "| 0: 35%, 1: 85% |" in table
    one = {"rgb_only": {"metrics": {"loss": 0.5}, "seeds": {0: per_seed[0]}, "eval": per_seed[0]["eval"]}}
    assert "per training seed" not in ablation_table(one)


def test_run_names_keep_seed_zero_and_suffix_the_others():
    assert DemoConfig().run_name(True) == "sawam" and DemoConfig().run_name(False) == "rgb_only"
    cfg = DemoConfig(train_seed=3)
    assert cfg.run_name(True, "linear") == "sawam_linear_seed3" and cfg.run_name(False) == "rgb_only_seed3"
    assert cfg.policy_config(True).seed == 3 and DemoConfig().policy_config(False).seed == 0
