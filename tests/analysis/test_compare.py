"""sawam compare (sawam.analysis.compare): the pre-registered paired analysis over tasks and training seeds.

The synthetic records are evaluation reports in the format ``sawam eval`` writes (episode rows with run seed,
index and outcome), with outcomes chosen so that every figure is known by hand; the last test reads the real
records of the Meta-World pilot (results/metaworld_pilot) and recovers RESULTS.md's 7 vs 0, p = 0.016."""
import json
import shutil
from pathlib import Path

import pytest

from sawam.analysis.compare import compare, costs_markdown, load_runs, markdown, run_costs, spread
from sawam.cli import main

REPO = Path(__file__).resolve().parents[2]


def _report(path: Path, task: str, outcomes: list[bool]) -> None:
    """An eval report of ``outcomes`` on run seeds 100 and 101 (half the episodes each)."""
    half = len(outcomes) // 2
    rows = [{"seed": 100 + i // half, "index": i % half, "success": ok, "length": 10} for i, ok in enumerate(outcomes)]
    path.mkdir(parents=True, exist_ok=True)
    (path / f"eval_{task}.json").write_text(json.dumps({"task": task, "n_episodes": len(rows), "episodes": rows}))


def _write(root: Path, task: str, layout: str, seed: int, weights: str, successes: int, n: int = 10) -> None:
    _report(root / task / f"{layout}-s{seed}" / f"eval_{weights}", task, [i < successes for i in range(n)])


@pytest.fixture
def records(tmp_path):
    """Tasks p1, p2 (primary), c (control); seeds 0-2; SA-WAM ahead by 1, 2, 3 episodes of 10 per seed (mean
    over p1, p2), the averaged weights one episode better than the raw ones everywhere."""
    for s, lead in enumerate((1, 2, 3)):
        for task, base in (("p1", 3), ("p2", 5), ("c", 6)):
            for w, extra in (("raw", 0), ("ema", 1)):
                _write(tmp_path, task, "rgb_only", s, w, base + s % 2 + extra)
                _write(tmp_path, task, "sawam", s, w, base + s % 2 + extra + (lead if task != "c" else 0))
    return tmp_path


def test_the_primary_test_is_a_t_interval_over_seeds_of_the_task_mean(records):
    runs = load_runs(records, ["p1", "p2", "c"], ("sawam", "rgb_only"), ("raw", "ema"))
    assert len(runs) == 3 * 3 * 2 * 2
    r = compare(runs, "sawam", "rgb_only", ["p1", "p2"], ["c"], "raw")
    assert r["complete_seeds"] == [0, 1, 2] and r["d_per_seed"] == pytest.approx([0.1, 0.2, 0.3])
    # mean 0.2, sd 0.1, t(0.975, 2) = 4.3027: 0.2 +- 0.2484; t = 0.2 / (0.1 / sqrt 3) = 3.464, p = 0.0742
    assert r["primary"]["difference"] == pytest.approx(0.2)
    assert r["primary"]["ci95"] == pytest.approx([-0.0484, 0.4484], abs=1e-3)
    assert r["primary"]["p"] == pytest.approx(0.0742, abs=1e-3) and r["primary"]["supported"] is False
    rows = {t["task"]: t for t in r["tasks"]}
    # per task: SA-WAM's extra successes are episodes RGB-only failed (the first k succeed in both)
    assert (rows["p1"]["only_a"], rows["p1"]["only_b"], rows["p1"]["pairs"]) == (6, 0, 30)
    assert rows["p1"]["mcnemar_p"] == pytest.approx(2 * 0.5 ** 6)
    assert rows["c"]["role"] == "control" and rows["c"]["mcnemar_p"] == 1.0
    holm = sorted(t["holm_p"] for t in r["tasks"])  # 3 tests: the smallest p times 3, then running max
    assert holm[0] == pytest.approx(3 * 2 * 0.5 ** 6) and holm[-1] == 1.0


def test_seeds_missing_a_task_or_layout_stay_out_of_the_primary_test(records):
    shutil.rmtree(records / "p2" / "rgb_only-s2")
    r = compare(load_runs(records, ["p1", "p2"], ("sawam", "rgb_only"), ("raw",)), "sawam", "rgb_only",
                ["p1", "p2"])
    assert r["complete_seeds"] == [0, 1] and r["incomplete_seeds"] == [2]
    assert r["d_per_seed"] == pytest.approx([0.1, 0.2])
    assert r["primary"]["ci95"] is not None and r["primary"]["registered"] is False  # 2 of the 3 seeds
    assert "(preliminary: 2 of the 3 seeds the registered test needs)" in "\n".join(markdown(r))
    rows = {t["task"]: t for t in r["tasks"]}
    assert rows["p1"]["pairs"] == 30 and rows["p2"]["pairs"] == 20  # p1's seed 2 still counts per task


def test_the_spread_compares_the_weights_kinds_over_the_same_runs(records):
    s = spread(load_runs(records, ["p1", "p2", "c"], ("sawam", "rgb_only"), ("raw", "ema")))
    assert len(s["groups"]) == 6 and s["runs"] == 18
    assert s["success_difference"]["difference"] == pytest.approx(0.1)  # one episode of 10, every run
    assert s["mean_sd"]["raw"] == pytest.approx(s["mean_sd"]["ema"])
    # the same spread is not a lower one: the rule does not adopt the average, although it is better
    assert s["adopt"] == {"kind": "ema", "lower_spread": False, "not_worse": True, "adopted": False,
                          "registered": True}


def test_the_average_is_adopted_only_with_a_lower_spread_and_registered_only_with_every_seed(records):
    for task in ("p1", "p2", "c"):  # the average succeeds 5 of 10 in every run: spread 0, never worse by much
        for layout in ("sawam", "rgb_only"):
            for seed in range(3):
                _write(records, task, layout, seed, "ema", 5)
    s = spread(load_runs(records, ["p1", "p2", "c"], ("sawam", "rgb_only"), ("raw", "ema")))
    assert s["mean_sd"]["ema"] == 0 and s["mean_sd"]["raw"] > 0
    assert s["adopt"]["adopted"] is True and s["adopt"]["registered"] is True
    shutil.rmtree(records / "c" / "sawam-s2" / "eval_ema")  # one group with 2 seeds: computed, not registered
    s = spread(load_runs(records, ["p1", "p2", "c"], ("sawam", "rgb_only"), ("raw", "ema")))
    assert s["adopt"]["adopted"] is True and s["adopt"]["registered"] is False
    assert spread(load_runs(records, ["p1", "p2", "c"], ("sawam", "rgb_only"), ("raw", "ema")),
                  seeds=2)["adopt"]["registered"] is True


def test_the_command_writes_its_tables_and_refuses_unpaired_episodes(records, tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["compare", str(records), "--primary", "p1,p2", "--controls", "c", "--out", str(out)]) == 0
    text = (out / "compare.md").read_text()
    assert "+20.0 pp [t 95% -4.8, +44.8], p 0.0742: not supported." in text
    assert "Adopt ema: not adopted (mean sd not lower; success difference's upper bound above 0)." in text
    assert main(["compare", str(records), "--primary", "p1", "--seeds", "1"]) == 2
    assert json.loads((out / "compare.json").read_text())["comparisons"][1]["weights"] == "ema"
    _report(records / "p1" / "rgb_only-s0" / "eval_raw", "p1", [True] * 8)  # 8 episodes, not the 10 of sawam's
    assert main(["compare", str(records), "--primary", "p1,p2"]) == 2
    assert "p1 seed 0: sawam and rgb_only were evaluated on different episodes" in capsys.readouterr().err
    assert main(["compare", str(tmp_path / "none"), "--primary", "p1"]) == 2


def test_the_pilot_records_give_the_figures_results_md_quotes(tmp_path):
    task = "button-press-topdown"
    for layout in ("sawam", "rgb_only"):
        dest = tmp_path / task / f"{layout}-s0" / "eval_raw"
        dest.mkdir(parents=True)
        shutil.copy(REPO / "results" / "metaworld_pilot" / layout / f"eval_{task}.json", dest)
    r = compare(load_runs(tmp_path, [task], ("sawam", "rgb_only"), ("raw",)), "sawam", "rgb_only", [task])
    row = r["tasks"][0]
    assert (row["rates"]["sawam"][0], row["rates"]["rgb_only"][0]) == (0.56, 0.42)
    assert (row["only_a"], row["only_b"], round(row["mcnemar_p"], 3)) == (7, 0, 0.016)
    assert r["primary"]["ci95"] is None and r["primary"]["difference"] == pytest.approx(0.14)


def test_every_run_is_listed_with_its_costs_where_its_cell_records_them(records, tmp_path):
    cell = records / "p1" / "sawam-s1"
    (cell / "cost.json").write_text(json.dumps({"train_s": 1530, "eval_raw_s": 61, "eval_ema_s": 58}))
    (cell / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in (
        {"step": 10, "samples_per_s": 9.0}, {"step": 20, "samples_per_s": 20.0}, {"step": 20, "val_loss": 0.1},
        {"step": 30, "samples_per_s": 22.0})))
    runs = load_runs(records, ["p1", "c"], ("sawam", "rgb_only"), ("raw", "ema"))
    rows = {(r["task"], r["layout"], r["seed"]): r for r in run_costs(records, runs, ("raw", "ema"))}
    assert len(rows) == 2 * 2 * 3
    r = rows[("p1", "sawam", 1)]  # rgb_only has 3 + 1 of 10, sawam 2 more (seed 1's lead), the average one more
    assert r["successes"] == {"raw": [6, 10], "ema": [7, 10]}
    assert (r["train_min"], r["samples_per_s"], r["eval_s"]) == (25.5, 20.0, {"raw": 61, "ema": 58})
    assert "train_min" not in rows[("p1", "sawam", 0)]  # no cost.json: successes only
    lines = costs_markdown(list(rows.values()), ("raw", "ema"), ["p1", "c"], ("sawam", "rgb_only"))
    assert "| p1 | sawam | 1 | 60% (6/10) | 70% (7/10) | 25.5 min | 20.0 | 61 s + 58 s |" in lines
    assert lines[2] == "| p1 | sawam | 0 | 40% (4/10) | 50% (5/10) | - | - | - + - |"  # seed 0, p1, sawam first
    out = tmp_path / "report"
    assert main(["compare", str(records), "--primary", "p1", "--controls", "c", "--out", str(out)]) == 0
    assert "| p1 | sawam | 1 | 60% (6/10) | 70% (7/10) | 25.5 min | 20.0 | 61 s + 58 s |" in (
        out / "compare.md").read_text()
    assert len(json.loads((out / "compare.json").read_text())["runs"]) == 12
    (cell / "metrics.jsonl").write_text('{"step": 10, "samples_per_s": 9.0}\n{"step": 2')  # a line cut by a kill
    with pytest.raises(ValueError, match=r"sawam-s1/metrics.jsonl, line 2: not valid JSON"):
        run_costs(records, runs, ("raw", "ema"))
