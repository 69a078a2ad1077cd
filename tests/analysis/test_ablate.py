"""``sawam ablate``'s pooling over training seeds and its table (numbers only; the end-to-end run is in
tests/test_demo.py)."""
import json

import pytest

from sawam.analysis.ablate import ablation_table, pooled_eval, run_differences, write_ablation
from sawam.experiment import DemoConfig
from sawam.intervals import excess_sd, mean_interval, welch_interval, wilson_interval


def _eval(wins_per_seed: list[int], episodes: int, mean_length: float) -> dict:
    per_seed = [{"seed": 100 + i, "episodes": episodes, "successes": k, "success_rate": k / episodes}
                for i, k in enumerate(wins_per_seed)]
    n, k = episodes * len(per_seed), sum(wins_per_seed)
    return {"success_rate": k / n, "ci95": list(wilson_interval(k, n)), "episodes": n, "mean_length": mean_length,
            "per_seed": per_seed}


def test_pooled_eval_sums_episodes_over_training_seeds():
    per_seed = {0: {"eval": _eval([3, 4], 10, 100.0)}, 2: {"eval": _eval([9, 8], 10, 50.0)}}
    ev = pooled_eval(per_seed)
    assert ev["n_episodes"] == 40 and ev["success_rate"] == 24 / 40
    assert ev["ci95"] == list(wilson_interval(24, 40))
    assert ev["mean_length"] == pytest.approx(75.0)  # episode-weighted
    assert [(p["train_seed"], p["seed"], p["successes"]) for p in ev["per_seed"]] == \
        [(0, 100, 3), (0, 101, 4), (2, 100, 9), (2, 101, 8)]
    assert [(p["train_seed"], p["successes"], p["n_episodes"]) for p in ev["per_train_seed"]] == [(0, 7, 20), (2, 17, 20)]


def test_table_shows_each_training_seed_when_there_are_several():
    per_seed = {0: {"eval": _eval([3, 4], 10, 100.0)}, 1: {"eval": _eval([9, 8], 10, 50.0)}}
    rows = {"rgb_only": {"metrics": {"loss": 0.5, "val_action_l1": 0.1}, "seeds": per_seed,
                         "eval": pooled_eval(per_seed)}}
    table = ablation_table(rows)
    assert "| rgb_only | none (RGB only) | 60% (24/40) | 45%-74% |" in table
    assert "per training seed |" in table.splitlines()[0] and "| 0: 35%, 1: 85% |" in table
    _, lo, hi = mean_interval([0.35, 0.85])  # -258% .. +378%: two runs say little, and the table says so
    assert lo < 0 and hi > 1 and "| 60% [0%, 100%] | 35% (" in table
    one = {"rgb_only": {"metrics": {"loss": 0.5}, "seeds": {0: per_seed[0]}, "eval": per_seed[0]["eval"]}}
    assert "per training seed" not in ablation_table(one)


def test_run_names_keep_seed_zero_and_suffix_the_others():
    assert DemoConfig().run_name(True) == "sawam" and DemoConfig().run_name(False) == "rgb_only"
    cfg = DemoConfig(train_seed=3)
    assert cfg.run_name(True, "linear") == "sawam_linear_seed3" and cfg.run_name(False) == "rgb_only_seed3"
    assert cfg.policy_config(True).seed == 3 and DemoConfig().policy_config(False).seed == 0


def test_across_runs_reports_the_mean_its_t_interval_and_the_spread_beyond_episodes():
    per_seed = {s: {"eval": _eval(k, 50, 100.0)} for s, k in [(0, [30, 28, 32]), (1, [20, 22, 18]), (2, [25, 26, 24])]}
    runs = pooled_eval(per_seed)["across_runs"]
    m, lo, hi = mean_interval([90 / 150, 60 / 150, 75 / 150])
    assert runs["runs"] == 3 and runs["mean"] == pytest.approx(m) and runs["ci95"] == pytest.approx([lo, hi])
    assert runs["sd"] == pytest.approx(0.1) and runs["excess_sd"] == pytest.approx(excess_sd([90, 60, 75], [150] * 3))
    assert 0.08 < runs["excess_sd"] < 0.1  # 10 points between runs, ~4 of them episode noise (in quadrature)


def test_differences_from_rgb_only_use_welch_over_training_runs(tmp_path):
    def row(wins):
        per_seed = {s: {"run": f"r{s}", "metrics": {"loss": 0.1}, "eval": _eval(w, 50, 90.0)}
                    for s, w in enumerate(wins)}
        return {"run": "r0", "metrics": {"loss": 0.1}, "seeds": per_seed, "eval": pooled_eval(per_seed)}
    rows = {"rgb_only": row([[20, 21, 19], [25, 24, 26], [15, 16, 14]]), "log": row([[30, 31, 29], [35, 34, 36]]),
            "linear": {"run": "x", "metrics": {}, "seeds": {0: {"run": "x", "metrics": {}, "eval": _eval([5], 50, 1.0)}},
                       "eval": _eval([5], 50, 1.0)}}
    (diff,) = run_differences(rows)  # linear has one run: no interval over runs
    d, lo, hi = welch_interval([90 / 150, 105 / 150], [60 / 150, 75 / 150, 45 / 150])
    assert diff["variant"] == "log" and diff["runs"] == [2, 3]
    assert diff["difference"] == pytest.approx(d) == pytest.approx(0.25) and diff["ci95"] == pytest.approx([lo, hi])
    assert diff["separated"] == (lo > 0)
    assert "paired" not in diff  # seeds 0, 1 against 0, 1, 2: nothing to match seed 2 with
    rows["log"] = row([[30, 31, 29], [35, 34, 36], [20, 21, 22]])
    (diff,) = run_differences(rows)
    m, plo, phi = mean_interval([90 / 150 - 60 / 150, 105 / 150 - 75 / 150, 63 / 150 - 45 / 150])
    assert diff["paired"]["pairs"] == 3 and diff["paired"]["difference"] == pytest.approx(m)
    assert diff["paired"]["ci95"] == pytest.approx([plo, phi]) and diff["paired"]["separated"]  # +20, +20, +12
    assert run_differences({"log": rows["log"]}) == []
    cfg = DemoConfig(out=str(tmp_path), eval_episodes=50, eval_seeds=(100, 101, 102))
    md = write_ablation(cfg, rows).read_text()
    assert "| log | rgb_only | 3 vs 3 | +17.3% |" in md
    assert json.loads((tmp_path / "ablation.json").read_text())["_differences"][0]["paired"]["difference"] == pytest.approx(0.52 / 3)
