"""``sawam robustness``: the table's arithmetic, its validation, and the command end to end on the shipped Lift
SA-WAM checkpoint and the scripted expert (1 episode per cell, short horizon)."""
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite imports mujoco
pytest.importorskip("robosuite")

from sawam.analysis.robustness import RobustnessConfig, build_table, markdown_table, paired_comparisons  # noqa: E402
from sawam.intervals import mcnemar_exact  # noqa: E402
from sawam.sim.evaluate import wilson_interval  # noqa: E402
from sawam.sim.perturb import AXES  # noqa: E402
from sawam.sim.tasks import TASKS  # noqa: E402

SAWAM = Path(__file__).resolve().parents[2] / "src" / "sawam" / "assets" / "demo_lift" / "sawam" / "policy"


def _episodes(seeds, perturbation=None):
    return [{"index": i, "episode_seed": s, "success": True, "length": 10, "perturbation": perturbation}
            for i, s in enumerate(seeds)]


def test_table_rates_intervals_and_drops():
    cfg = RobustnessConfig("Lift", {"a": "expert", "b": "random"}, out="unused", axes=["camera", "language"],
                           episodes=10)
    axes = cfg.axis_table()
    assert list(axes) == ["nominal", "camera", "language"] and axes["camera"] == {"camera_pos": 0.03, "camera_rot": 3}
    cells = [{"axis": "nominal", "policy": "a", "successes": 8, "episodes": 10, "episodes_detail": _episodes([1, 2])},
             {"axis": "nominal", "policy": "b", "successes": 3, "episodes": 10, "episodes_detail": _episodes([1, 2])},
             {"axis": "camera", "policy": "a", "successes": 5, "episodes": 10, "episodes_detail": _episodes([1, 2])},
             {"axis": "camera", "policy": "b", "successes": 4, "episodes": 10, "episodes_detail": _episodes([1, 3])},
             {"axis": "language", "policy": "a", "skipped": "the policy ignores the instruction"},
             {"axis": "language", "policy": "b", "successes": 0, "episodes": 10,
              "episodes_detail": _episodes([1, 2], {"instruction": "x"})}]
    policies = {"a": {"spec": "expert", "conditions_on_text": False}, "b": {"spec": "random", "conditions_on_text": True}}
    table = build_table(cfg, axes, policies, cells)
    by = {(c["axis"], c["policy"]): c for c in table["cells"]}
    assert by["camera", "a"]["drop_pp"] == pytest.approx(30.0) and by["camera", "b"]["drop_pp"] == pytest.approx(-10.0)
    assert by["language", "b"]["drop_pp"] == pytest.approx(30.0) and by["nominal", "a"]["drop_pp"] == 0.0
    assert by["camera", "a"]["ci95"] == pytest.approx(list(wilson_interval(5, 10)))
    assert "success_rate" not in by["language", "a"]
    assert table["identical_episodes"] == {"nominal": True, "camera": False, "language": True}
    md = markdown_table(table)
    assert "| camera | camera_pos=0.03, camera_rot=3 | 50% [24%, 76%] (5/10) | +30 pp | 40% [17%, 69%] (4/10) | -10 pp |" in md
    assert "n/a (the policy ignores the instruction)" in md and "ignores the instruction: no language cell" in md
    assert "WARNING" in md and "['camera']" in md


def test_config_is_validated():
    with pytest.raises(ValueError, match="unknown robustness axes"):
        RobustnessConfig("Lift", {"a": "expert"}, out="x", axes=["weather"])
    with pytest.raises(ValueError, match="perturbs nothing"):
        RobustnessConfig("Lift", {"a": "expert"}, out="x", axis_specs={"camera": "camera_pos=0"})
    with pytest.raises(ValueError, match="nominal"):
        RobustnessConfig("Lift", {"a": "expert"}, out="x", axis_specs={"nominal": "light=0.2"})
    with pytest.raises(ValueError, match="policy name"):
        RobustnessConfig("Lift", {"a/b": "expert"}, out="x")
    with pytest.raises(ValueError, match="at least one policy"):
        RobustnessConfig("Lift", {}, out="x")
    with pytest.raises(ValueError, match="bad perturbation"):
        RobustnessConfig("Lift", {"a": "expert"}, out="x", axis_specs={"wind": "wind=3"})
    cfg = RobustnessConfig("Lift", {"a": "expert"}, out="x", axes=["layout"], axis_specs={"layout": "layout=0.04"})
    assert cfg.axis_table() == {"nominal": {}, "layout": {"layout": 0.04}}
    with pytest.raises(ValueError, match=r"group 'g': expected two or more .*\['c'\] unknown"):
        RobustnessConfig("Lift", {"a": "expert", "b": "random"}, out="x", groups={"g": ["a", "c"]})
    with pytest.raises(ValueError, match="group 'g': expected two or more"):
        RobustnessConfig("Lift", {"a": "expert", "b": "random"}, out="x", groups={"g": ["a", "a"]})


def test_cli_errors_name_the_option(tmp_path, capsys):
    from sawam.cli import main

    assert main(["robustness", "--policy", "expert", "--task", "Lift", "--axis", "camera", "--out",
                 str(tmp_path)]) == 2
    assert "--axis expects NAME:key=value" in capsys.readouterr().err
    assert main(["robustness", "--policy", "expert", "--policy", "expert", "--task", "Lift", "--out",
                 str(tmp_path)]) == 2
    assert "two policies named 'expert'" in capsys.readouterr().err
    assert main(["robustness", "--policy", "a=expert", "--policy", "b=random", "--task", "Lift", "--group", "ab",
                 "--out", str(tmp_path)]) == 2
    assert "--group expects distinct NAME=POLICY,POLICY" in capsys.readouterr().err
    assert main(["robustness", "--policy", "a=expert", "--policy", "b=random", "--task", "Lift", "--group",
                 "g=a,zz", "--out", str(tmp_path)]) == 2
    assert "group 'g'" in capsys.readouterr().err and not (tmp_path / "cells").exists()


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_robustness_end_to_end(tmp_path, capsys):
    """Both kinds of policy on every axis: the same episodes for both, the language cell skipped for the
    expert (it ignores text) and played with a paraphrase by SA-WAM, outputs written; a rerun reuses every
    cell, and a changed axis is recomputed (and only it)."""
    from PIL import Image

    from sawam.cli import main

    out = tmp_path / "rob"
    args = ["robustness", "--policy", f"sawam={SAWAM}", "--policy", "expert", "--task", "Lift", "--episodes", "1",
            "--horizon", "48", "--threads", "1", "--out", str(out), "--quiet"]
    assert main(args) == 0
    table = json.loads((out / "robustness.json").read_text())
    assert table["format"] == "sawam-robustness-v1" and list(table["axes"]) == ["nominal", *AXES]
    assert table["policies"]["sawam"]["conditions_on_text"] is True
    assert table["policies"]["expert"]["conditions_on_text"] is False
    by = {(c["axis"], c["policy"]): c for c in table["cells"]}
    assert len(by) == 2 * len(table["axes"])
    assert by["language", "expert"]["skipped"] and "successes" not in by["language", "expert"]
    assert by["language", "sawam"]["episodes_detail"][0]["perturbation"]["instruction"] in TASKS["Lift"].paraphrases
    assert by["nominal", "expert"]["successes"] == 1  # the expert lifts the cube in 42 steps
    assert all(table["identical_episodes"].values())
    lay = [by["layout", p]["episodes_detail"][0]["perturbation"]["objects"]["cube"] for p in ("sawam", "expert")]
    assert lay[0] == lay[1]
    ref = np.array([0.0, 0.0])  # Lift's table_offset (x, y)
    assert TASKS["Lift"].layout.outside_distance(np.array(lay[0][:2]) - ref) >= 0.03
    for c in table["cells"]:
        if "successes" in c:
            nominal = by["nominal", c["policy"]]["success_rate"]
            assert c["drop_pp"] == pytest.approx(100 * (nominal - c["success_rate"]))
            assert c["ci95"] == pytest.approx(list(wilson_interval(c["successes"], c["episodes"])))
            assert c["episodes_detail"][0]["length"] <= 48
    md = (out / "robustness.md").read_text()
    for axis in table["axes"]:
        assert f"| {axis} |" in md
    with Image.open(out / "robustness.png") as img:
        assert img.size[0] > 300 and img.size[1] > 200
    assert sorted(p.name for p in (out / "cells").iterdir()) == sorted(f"{p}__{a}.json" for p in ("sawam", "expert")
                                                                        for a in table["axes"])
    capsys.readouterr()

    assert main(args + ["--axis", "camera:camera_pos=0.05"]) == 0  # only the camera cells change settings
    again = json.loads((out / "robustness.json").read_text())
    assert again["cells_reused"] == 2 * len(table["axes"]) - 2
    assert again["axes"]["camera"] == {"camera_pos": 0.05}
    by2 = {(c["axis"], c["policy"]): c for c in again["cells"]}
    for key, c in by.items():
        if key[0] != "camera":
            assert by2[key] == c, key
    assert "cells reused" in capsys.readouterr().out


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_a_table_is_rebuilt_from_stored_cells_without_the_checkpoint(tmp_path, capsys):
    """Once every cell of a policy is stored (with whether it reads its instruction), a rerun rebuilds the table
    without loading the policy: the checkpoint may be gone. A cell without that field still needs it."""
    import shutil

    from sawam.cli import main

    ckpt, out = tmp_path / "ckpt", tmp_path / "rob"
    shutil.copytree(SAWAM, ckpt)
    args = ["robustness", "--policy", f"sawam={ckpt}", "--task", "Lift", "--episodes", "1", "--axes", "lighting",
            "--horizon", "16", "--threads", "1", "--out", str(out), "--quiet"]
    assert main(args) == 0
    first = json.loads((out / "robustness.json").read_text())
    shutil.rmtree(ckpt)
    assert main(args) == 0
    again = json.loads((out / "robustness.json").read_text())
    assert again["cells_reused"] == 2 and again["cells"] == first["cells"] and again["policies"] == first["policies"]
    assert all(c["conditions_on_text"] is True for c in again["cells"])
    cell = out / "cells" / "sawam__lighting.json"
    old = json.loads(cell.read_text())
    del old["conditions_on_text"]  # a cell written before the field existed
    cell.write_text(json.dumps(old))
    capsys.readouterr()
    assert main(args) == 2  # it must load the policy to know, and the folder is gone
    assert str(ckpt) in capsys.readouterr().err


def test_seeds_pool_into_one_table(tmp_path):
    """Two run seeds of the expert: each seed's folder holds its own table; the pooled cell is their sum (its
    interval over both seeds' episodes) and the episode rows of both seeds, in seed order."""
    from sawam.cli import main

    out = tmp_path / "pooled"
    assert main(["robustness", "--policy", "expert", "--task", "Lift", "--episodes", "1", "--seeds", "7,8",
                 "--axes", "lighting", "--horizon", "48", "--threads", "1", "--out", str(out), "--quiet"]) == 0
    seeds = [json.loads((out / f"seed-{s}" / "robustness.json").read_text()) for s in (7, 8)]
    pooled = json.loads((out / "robustness.json").read_text())
    assert [t["seed"] for t in seeds] == [7, 8] and pooled["seed"] == [7, 8] and pooled["episodes"] == 2
    for axis in ("nominal", "lighting"):
        parts = [next(c for c in t["cells"] if c["axis"] == axis) for t in seeds]
        cell = next(c for c in pooled["cells"] if c["axis"] == axis)
        k = sum(p["successes"] for p in parts)
        assert (cell["successes"], cell["episodes"]) == (k, 2)
        assert cell["ci95"] == pytest.approx(list(wilson_interval(k, 2)))
        assert [e["episode_seed"] for e in cell["episodes_detail"]] == [p["episodes_detail"][0]["episode_seed"]
                                                                       for p in parts]
    assert "run seeds 7, 8" in (out / "robustness.md").read_text()


def _cells(out: Path) -> dict[tuple[str, str], dict]:
    table = json.loads((out / "robustness.json").read_text())
    return {(c["axis"], c["policy"]): c for c in table["cells"]}


def _outcomes(cells: dict) -> dict:
    return {k: [(e["episode_seed"], e["success"], e["length"]) for e in c["episodes_detail"]] for k, c in cells.items()}


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_failure_records_resume_and_sawam_failure(tmp_path, capsys):
    """``--failure-records``: SA-WAM (world-model predictor) and the expert (static predictor), 2 episodes of
    run seed 300 on nominal and layout_mild with a 40-step budget. A first run without records writes none;
    asking for them re-plays those cells with the same outcomes and writes one record per episode carrying its
    success flag; later runs reuse the cells (with or without the option, the records are kept); a missing
    record re-plays only its cell, and a stale file there is removed; ``sawam failure`` reads the folders and
    gets the cells' errors, outcomes and AUC."""
    from sawam.analysis.robustness import records_dir
    from sawam.cli import main
    from sawam.sim.failure import roc_report
    from sawam.sim.records import iter_records

    out = tmp_path / "rob"
    args = ["robustness", "--policy", f"sawam={SAWAM}", "--policy", "expert", "--task", "Lift", "--episodes", "2",
            "--seed", "300", "--axis", "layout_mild:layout=0.03", "--axes", "layout_mild", "--horizon", "40",
            "--threads", "1", "--out", str(out), "--quiet"]
    assert main(args) == 0
    plain = _cells(out)
    assert not (out / "failure_records").exists() and not any("failure_records" in c for c in plain.values())

    assert main(args + ["--failure-records"]) == 0
    table = json.loads((out / "robustness.json").read_text())
    assert table["cells_reused"] == 0  # cells without records are played again
    cells = _cells(out)
    assert _outcomes(cells) == _outcomes(plain)  # asking for records changes no outcome
    for (axis, policy), c in cells.items():
        folder = records_dir(out, policy, axis)
        assert c["failure_records"]["dir"] == folder.relative_to(out).as_posix()
        recs = {Path(r.path.split("#")[0]).name: r for r in iter_records(folder)}
        assert sorted(recs) == sorted(c["failure_records"]["files"]) and len(recs) == 2
        for e in c["episodes_detail"]:
            r = recs[e["failure_record"]]
            assert r.success == e["success"] and r.meta["episode_seed"] == e["episode_seed"]
            assert r.meta["policy"] == (str(SAWAM) if policy == "sawam" else "expert")
            if e["object_error"] is None:
                assert math.isnan(r.error())
            else:
                assert r.error() == pytest.approx(e["object_error"], rel=1e-5)
                assert r.meta["predictor"] == ("world_model" if policy == "sawam" else "static")
    assert "failure records (`sawam failure --rollouts`): 8 in" in (out / "robustness.md").read_text()

    assert main(args + ["--failure-records"]) == 0
    assert json.loads((out / "robustness.json").read_text())["cells_reused"] == 4
    assert main(args) == 0  # without the option: reused as they are, records kept
    assert json.loads((out / "robustness.json").read_text())["cells_reused"] == 4 and _cells(out) == cells

    folder = records_dir(out, "expert", "layout_mild")
    gone = folder / cells["layout_mild", "expert"]["failure_records"]["files"][0]
    gone.unlink()
    stale = folder / "Lift_seed300_ep007.json"
    stale.write_text(json.dumps({"success": False, "object_error": 1.0}))
    assert main(args + ["--failure-records"]) == 0
    assert json.loads((out / "robustness.json").read_text())["cells_reused"] == 3
    assert gone.is_file() and not stale.exists() and _outcomes(_cells(out)) == _outcomes(cells)
    assert _cells(out)["layout_mild", "expert"]["failure_records"] == cells["layout_mild", "expert"]["failure_records"]
    capsys.readouterr()

    folders = [str(records_dir(out, p, a)) for a, p in cells]
    assert main(["failure", "--rollouts", *folders, "--out", str(tmp_path / "failure"), "--examples", "0"]) == 0
    rep = json.loads((tmp_path / "failure" / "results.json").read_text())
    rows = [e for c in cells.values() for e in c["episodes_detail"]]
    errors = [math.nan if e["object_error"] is None else e["object_error"] for e in rows]
    assert (rep["n"], rep["n_success"]) == (8, sum(e["success"] for e in rows))
    assert rep["n_finite"] == sum(math.isfinite(x) for x in errors)
    expect = roc_report(errors, [e["success"] for e in rows])  # the expert fails layout_mild's first episode
    assert rep["auc"] == pytest.approx(expect["auc"]) and rep["roc"]["n_failure"] == expect["n_failure"] >= 1


def test_paired_comparison_counts_discordant_episodes_and_mcnemar():
    """Only episodes both policies played (same seed and perturbation) are paired; p is the exact binomial tail."""
    def eps(wins):
        return [{"index": i, "episode_seed": s, "success": w, "length": 5, "perturbation": None}
                for i, (s, w) in enumerate(wins)]
    a = eps([(1, True), (2, True), (3, True), (4, False), (5, True), (9, True)])
    b = eps([(1, True), (2, False), (3, False), (4, True), (5, False), (7, False)])
    cells = [{"axis": "nominal", "policy": "a", "episodes_detail": a},
             {"axis": "nominal", "policy": "b", "episodes_detail": b}]
    (row,) = paired_comparisons(["nominal"], ["a", "b"], cells)
    assert (row["episodes"], row["only_a"], row["only_b"], row["both"]) == (5, 3, 1, 1)
    assert row["mcnemar_p"] == pytest.approx(2 * (1 + 4) / 16)  # 2 * P(Binomial(4, 1/2) <= 1)
    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(2, 2) == 1.0
    assert mcnemar_exact(17, 4) == pytest.approx(2 * sum(math.comb(21, i) for i in range(5)) / 2 ** 21)
    cfg = RobustnessConfig("Lift", {"a": "expert", "b": "random"}, out="unused", axes=[], episodes=6)
    policies = {"a": {"spec": "expert", "conditions_on_text": False}, "b": {"spec": "random", "conditions_on_text": False}}
    md = markdown_table(build_table(cfg, cfg.axis_table(), policies,
                                    [dict(c, successes=sum(e["success"] for e in c["episodes_detail"]), episodes=6)
                                     for c in cells]))
    assert "| nominal | a | b | 5 | 3 | 1 | 1 | 0.625 |" in md


def test_groups_compare_training_runs_per_axis():
    """Two groups of two 'training runs' each: per axis the group means, the drops and the Welch differences
    are those of the per-run rates; the table and the markdown carry them."""
    from sawam.analysis.runs import run_difference

    names = ["s0", "s1", "r0", "r1"]
    wins = {"nominal": [8, 6, 7, 5], "layout": [4, 4, 2, 1]}
    cfg = RobustnessConfig("Lift", dict.fromkeys(names, "expert"), out="unused", axes=["layout"], episodes=10,
                           groups={"rgbd": ["s0", "s1"], "rgb": ["r0", "r1"]})
    cells = [{"axis": a, "policy": n, "successes": k, "episodes": 10, "episodes_detail": _episodes(range(10))}
             for a, ks in wins.items() for n, k in zip(names, ks)]
    policies = {n: {"spec": "expert", "conditions_on_text": False} for n in names}
    table = build_table(cfg, cfg.axis_table(), policies, cells)
    nominal, layout = table["groups"]
    assert [r["axis"] for r in table["groups"]] == ["nominal", "layout"] and "mean_drop" not in nominal["groups"]["rgb"]
    assert nominal["groups"]["rgbd"]["mean"] == pytest.approx(0.7) and layout["groups"]["rgb"]["mean"] == pytest.approx(0.15)
    assert layout["groups"]["rgbd"]["mean_drop"] == pytest.approx(0.3) and layout["groups"]["rgb"]["mean_drop"] == pytest.approx(0.45)
    (d,) = layout["differences"]
    assert (d["a"], d["b"]) == ("rgbd", "rgb")
    for got, want in [(d["success"], run_difference([0.4, 0.4], [0.2, 0.1])),
                      (d["drop"], run_difference([0.4, 0.2], [0.5, 0.4]))]:
        assert got["difference"] == pytest.approx(want["difference"]) and got["ci95"] == pytest.approx(want["ci95"])
    assert d["drop"]["difference"] == pytest.approx(-0.15) and not d["drop"]["separated"]
    assert d["paired_success"]["pairs"] == 2 and d["paired_success"]["difference"] == pytest.approx(0.25)  # .2, .3
    pairs = [(r["axis"], r["a"], r["b"]) for r in table["paired"]]
    assert pairs == [(a, x, y) for a in ("nominal", "layout") for x, y in
                     [("s0", "s1"), ("s0", "r0"), ("s0", "r1"), ("s1", "r1")]]  # first vs each, then s1 with r1
    md = markdown_table(table)
    assert "groups: rgbd = s0, s1; rgb = r0, r1" in md and "| layout | rgbd | 2 | 40% [40%, 40%] | 0% (0%) | +30 pp |" in md
    assert "| layout | rgbd - rgb | +25.0 pp [" in md and table["group_members"] == {"rgbd": ["s0", "s1"], "rgb": ["r0", "r1"]}
    assert build_table(RobustnessConfig("Lift", {"a": "expert"}, out="u", axes=[]), {"nominal": {}}, {}, [])["groups"] == []
