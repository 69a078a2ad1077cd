"""Comparisons over training runs (:mod:`sawam.analysis.runs`): the numbers behind ``sawam ablate``'s and
``sawam robustness --group``'s across-run rows."""
import math

import pytest

from sawam.analysis.runs import across_runs, group_comparisons, groups_markdown, paired_run_difference, run_difference
from sawam.intervals import mean_interval, t_quantile


def test_across_runs_of_the_demo_recipe():
    """The three RGB-only runs of the demo recipe (RESULTS.md): 112, 94 and 56 of 150."""
    runs = across_runs([(112, 150), (94, 150), (56, 150)])
    m, lo, hi = mean_interval([112 / 150, 94 / 150, 56 / 150])
    assert runs["runs"] == 3 and runs["mean"] == pytest.approx(m) and runs["ci95"] == pytest.approx([lo, 1.0]) and hi > 1  # clipped
    assert runs["sd"] == pytest.approx(math.sqrt(sum((x - m) ** 2 for x in (112 / 150, 94 / 150, 56 / 150)) / 2))
    assert 0.17 < runs["excess_sd"] < runs["sd"] < 0.2  # about 19 points between runs, nearly all beyond episodes


def test_run_difference_clips_and_flags_separation():
    far = run_difference([0.9, 0.92, 0.91], [0.1, 0.12, 0.11])
    assert far["separated"] and far["difference"] == pytest.approx(0.8) and far["runs"] == [3, 3]
    near = run_difference([0.5, 0.7], [0.4, 0.8])
    assert not near["separated"] and near["ci95"] == [-1.0, 1.0]  # 2 + 2 runs this far apart: anything goes
    half = t_quantile(0.975, 1) * math.sqrt(0.02 / 2 + 0.08 / 2)  # Welch df = 1.47 > 1, so a bit narrower
    assert near["difference"] == pytest.approx(0.0) and half > 1


def test_paired_runs_remove_the_spread_the_pairs_share():
    """The three pairs of the demo recipe on seeds 203-208 (SA-WAM vs RGB-only, 300 episodes each): the runs
    spread by 20 points, the pairs' differences (+3.7, +12.7, +11.7) by 5, so pairing narrows the interval."""
    a, b = [236 / 300, 225 / 300, 150 / 300], [225 / 300, 187 / 300, 115 / 300]
    paired, welch = paired_run_difference(a, b), run_difference(a, b)
    m, lo, hi = mean_interval([x - y for x, y in zip(a, b)])
    assert paired["difference"] == pytest.approx(welch["difference"]) == pytest.approx(m)
    assert paired["ci95"] == pytest.approx([lo, hi]) and paired["pairs"] == 3
    assert hi - lo < (welch["ci95"][1] - welch["ci95"][0]) / 3
    with pytest.raises(ValueError, match="as many runs"):
        paired_run_difference([0.1, 0.2], [0.1, 0.2, 0.3])


def test_group_comparisons_skip_axes_a_group_lacks_and_render():
    cells = [{"axis": "nominal", "policy": p, "successes": k, "episodes": 20} for p, k in
             [("a", 10), ("b", 12), ("c", 4), ("d", 6)]] + [{"axis": "x", "policy": "a", "successes": 3, "episodes": 20},
                                                            {"axis": "x", "policy": "b", "skipped": "ignores text"}]
    rows = group_comparisons({"g": ["a", "b"], "h": ["c", "d"]}, ["nominal", "x"], cells)
    assert [r["axis"] for r in rows] == ["nominal"]  # on x, b has no result and h no cell
    (d,) = rows[0]["differences"]
    assert d["success"]["difference"] == pytest.approx(0.3) and "drop" not in d
    md = "\n".join(groups_markdown(rows, {"g": ["a", "b"], "h": ["c", "d"]}))
    assert "| nominal | g | 2 | 55% [" in md and "| nominal | g - h | +30.0 pp [" in md
    assert group_comparisons({}, ["nominal"], cells) == [] and groups_markdown([], {}) == []
