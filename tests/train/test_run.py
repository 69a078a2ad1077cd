"""sawam.train.run: the dataset fingerprint (content, not file times), metrics truncation, restart set-aside.
The end-to-end behaviour with real trainings is in test_resume.py."""
import json
import os
import shutil

import pytest

from sawam.data.stats import compute_stats
from sawam.formats.dataset import open_dataset
from sawam.formats.lerobot import LeRobotWriter
from sawam.train import run as run_state
from tests.formats.rgbd_episodes import make_episode


def _stats(root, seeds):
    if not root.exists():
        with LeRobotWriter(root, fps=20, rgb_storage="image") as w:
            for s in seeds:
                w.add_episode(make_episode(s, steps=8, size=16))
    st = compute_stats(open_dataset(root))
    st.source = str(root)
    return st


def test_fingerprint_follows_the_content_not_the_place_or_file_times(tmp_path):
    a = _stats(tmp_path / "a", range(3))
    shutil.copytree(tmp_path / "a", tmp_path / "copy")
    for f in (tmp_path / "copy").rglob("*"):
        os.utime(f, (1e9, 1e9))  # copied and re-touched: same episodes
    same = _stats(tmp_path / "copy", range(3))
    other = _stats(tmp_path / "b", range(1, 4))
    assert run_state.stats_fingerprint(a) == run_state.stats_fingerprint(same)
    assert run_state.stats_fingerprint(a) != run_state.stats_fingerprint(other)
    run = tmp_path / "run"
    run.mkdir()
    run_state.write_dataset_record(run, a)
    assert run_state.check_dataset(run, same, tmp_path / "copy", allow_other=False)
    with pytest.raises(run_state.DatasetMismatch, match=r"(?s)--data .*b \(3 episodes.*not the data.*a \(3 episodes"):
        run_state.check_dataset(run, other, tmp_path / "b", allow_other=False)
    assert run_state.check_dataset(run, other, tmp_path / "b", allow_other=True) is False
    (run / run_state.DATASET_FILE).unlink()  # a run from before dataset.json: its stats.json is the record
    a.save(run / "stats.json")
    assert run_state.check_dataset(run, same, tmp_path / "copy", allow_other=False)


def test_truncate_metrics_drops_replayed_and_cut_rows(tmp_path):
    rows = [{"step": s, "loss": 1.0 / s} for s in (1, 2, 2, 3, 4)]
    text = "".join(json.dumps(r) + "\n" for r in rows) + '{"step": 5, "lo'  # killed mid-line
    (tmp_path / "metrics.jsonl").write_text(text)
    assert run_state.truncate_metrics(tmp_path, 2) == (2, 1)
    kept = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert kept == rows[:3]
    assert run_state.truncate_metrics(tmp_path, 2) == (0, 0)


def test_restart_moves_every_output_aside(tmp_path):
    for name in ("checkpoints/step-00000002", "policy", "tb"):
        (tmp_path / name).mkdir(parents=True)
    for name in ("config.json", "metrics.jsonl", "stats.json", "normalization.json", "dataset.json"):
        (tmp_path / name).write_text(name)
    assert run_state.training_outputs(tmp_path) == ["checkpoints/step-00000002", "policy/"]
    dest = run_state.restart(tmp_path)
    assert dest == tmp_path / "aside" / "restart"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["aside", "config.json"]
    assert sorted(p.name for p in dest.iterdir()) == sorted(
        ["checkpoints", "policy", "tb", "config.json", "metrics.jsonl", "stats.json", "normalization.json",
         "dataset.json", "why.txt"])
    (tmp_path / "policy").mkdir()
    assert run_state.restart(tmp_path).name == "restart.2"
