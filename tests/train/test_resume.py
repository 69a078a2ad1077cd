"""`sawam train --resume` on damaged runs, with real tiny trainings (micro config, 4 steps, a checkpoint
every 2): a resume never restarts silently, refused checkpoints go to aside/, structural manifest damage
falls back, other data is refused, a failed first attempt can be rerun, metrics and temporaries are
cleaned. Every run is compared with the intact 4-step run it was copied from."""
import json
import os
import re
import shutil
from pathlib import Path

import pytest
import torch

from sawam.cli import main
from sawam.data.stats import DatasetStats, stats_path
from sawam.formats.lerobot import LeRobotWriter
from sawam.io import read_json, read_safetensors
from sawam.policy import SAWAMPolicy
from tests.formats.rgbd_episodes import make_episode
from tests.train.test_train import _sets


def _write(root, seeds):
    with LeRobotWriter(root, fps=20, rgb_storage="image") as w:
        for s in seeds:
            w.add_episode(make_episode(s, steps=12, size=32))
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("data") / "lift", range(4))


def _train(dataset, run, *extra, steps=4, new=False):
    where = ["--output-dir", str(run)] if new else ["--resume", str(run)]
    return main(["train", "--preset", "tiny", "--data", str(dataset), *where, "--quiet",
                 *_sets([f"train.max_steps={steps}"]), *extra])


@pytest.fixture(scope="module")
def base(dataset, tmp_path_factory):
    """An intact 4-step run (checkpoints at steps 2 and 4, policy/ at step 4)."""
    run = tmp_path_factory.mktemp("base") / "run"
    old = os.umask(0o022)
    try:
        assert _train(dataset, run, new=True) == 0
    finally:
        os.umask(old)
    return run


@pytest.fixture
def umask022():
    old = os.umask(0o022)
    yield
    os.umask(old)


@pytest.fixture
def run(base, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(base, dst)
    return dst


def _ckpt(run, step):
    return run / "checkpoints" / f"step-{step:08d}"


def _corrupt(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _weights(run, step):
    return read_safetensors(_ckpt(run, step) / "model.safetensors")


def _same_weights(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _metric_steps(run):
    return [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_every_checkpoint_corrupt_is_refused_and_nothing_changes(run, dataset, capsys):
    for step in (2, 4):
        _corrupt(_ckpt(run, step) / "model.safetensors")
    before = _snapshot(run)
    assert _train(dataset, run) == 2
    err = capsys.readouterr().err
    assert "cannot resume" in err and "step-00000004" in err and "step-00000002" in err
    assert err.count("checksum mismatch") == 2 and "--restart" in err
    assert _snapshot(run) == before  # policy/, checkpoints, metrics untouched; no aside/


def test_missing_checkpoints_folder_is_refused(run, dataset, capsys):
    shutil.rmtree(run / "checkpoints")
    policy = _snapshot(run / "policy")
    assert _train(dataset, run) == 2
    assert "has no checkpoint" in capsys.readouterr().err
    assert _snapshot(run / "policy") == policy and not (run / "checkpoints").exists()


def test_restart_moves_everything_aside_and_trains_from_step_0(run, base, dataset):
    for step in (2, 4):
        _corrupt(_ckpt(run, step) / "model.safetensors")
    before = _snapshot(run)
    assert _train(dataset, run, "--restart") == 0
    aside = run / "aside" / "restart"
    kept = _snapshot(aside)
    assert all(kept[name] == data for name, data in before.items())  # every earlier output, byte for byte
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-00000002", "step-00000004"]
    assert _same_weights(_weights(run, 4), _weights(base, 4))  # the same training from step 0
    assert read_json(run / "policy" / "training.json")["step"] == 4
    assert _metric_steps(run) == _metric_steps(base)


def test_corrupt_newest_goes_aside_and_the_resume_matches_the_intact_run(run, base, dataset, umask022):
    _corrupt(_ckpt(run, 4) / "model.safetensors")
    corrupt = _snapshot(_ckpt(run, 4))
    (run / "checkpoints" / ".step-00000006.1a2b3c4d.tmp").mkdir()  # what a kill mid-save leaves
    (run / ".policy.5e6f7a8b.tmp").mkdir()
    with pytest.warns(UserWarning) as caught:
        assert _train(dataset, run) == 0
    said = "\n".join(str(w.message) for w in caught)
    assert re.search("step-00000004.*checksum mismatch.*moved to", said)
    assert "dropped 3 row(s) logged after step 2" in said  # steps 3, 4 and the validation row of 4
    aside = run / "aside" / "step-00000004"
    assert {k: v for k, v in _snapshot(aside).items() if k != "why.txt"} == corrupt
    assert "checksum mismatch" in (aside / "why.txt").read_text()
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-00000002", "step-00000004"]
    assert _same_weights(_weights(run, 4), _weights(base, 4))
    assert _metric_steps(run) == _metric_steps(base)  # steps 3-4 logged once, not twice
    assert not (run / ".policy.5e6f7a8b.tmp").exists()
    policy = SAWAMPolicy.from_pretrained(run / "policy").denoiser.state_dict()  # the weight average (tiny preset)
    intact = SAWAMPolicy.from_pretrained(base / "policy").denoiser.state_dict()
    assert policy.keys() == intact.keys()
    for k in intact:
        torch.testing.assert_close(policy[k], intact[k], rtol=1e-5, atol=1e-6)
    for path in (run / "policy" / "model.safetensors", run / "policy" / "training.json", run / "metrics.jsonl"):
        assert path.stat().st_mode & 0o777 == 0o644, path  # re-written by this resume, under umask 022
    assert (run / "policy").stat().st_mode & 0o777 == 0o755


@pytest.mark.parametrize("damage", ["list", "no_files", "empty_files", "no_rng"])
def test_structural_manifest_damage_falls_back(run, base, dataset, damage):
    path = _ckpt(run, 4) / "trainer.json"
    manifest = read_json(path)
    if damage == "list":
        manifest = [manifest]
    elif damage == "no_files":
        del manifest["files"]
    elif damage == "empty_files":
        manifest["files"] = {}
    else:
        del manifest["trainer"]["rng"]
    path.write_text(json.dumps(manifest))
    with pytest.warns(UserWarning, match="step-00000004.*trainer.json"):
        assert _train(dataset, run) == 0
    assert (run / "aside" / "step-00000004").is_dir()
    assert _same_weights(_weights(run, 4), _weights(base, 4))


def test_policy_is_not_replaced_by_an_older_state(run, dataset):
    _corrupt(_ckpt(run, 4) / "optimizer.safetensors")
    policy = _snapshot(run / "policy")
    with pytest.warns(UserWarning, match="holds step 4; not replaced by step 3"):
        assert _train(dataset, run, "--max-steps", "3", steps=3) == 0
    assert _ckpt(run, 3).is_dir() and _snapshot(run / "policy") == policy


def test_other_data_is_refused_unless_allowed_and_keeps_the_run_normalisation(run, dataset, tmp_path, capsys):
    other = _write(tmp_path / "other", range(10, 14))
    files = ("stats.json", "normalization.json", "depth_codec.json")
    before = {f: (run / f).read_bytes() for f in files}
    assert _train(other, run, steps=6) == 2
    assert "not the data the run was trained on" in capsys.readouterr().err
    assert {f: (run / f).read_bytes() for f in files} == before and not _ckpt(run, 6).exists()
    assert _train(other, run, "--allow-other-data", steps=6) == 0
    assert _ckpt(run, 6).is_dir()
    assert {f: (run / f).read_bytes() for f in files} == before
    assert read_json(run / "policy" / "normalization.json") == read_json(run / "normalization.json")
    assert DatasetStats.load(stats_path(other)).normalization().to_dict() != read_json(run / "normalization.json")
    assert read_json(run / "dataset.json")["other_data"][0]["from_step"] == 4


def test_a_first_attempt_that_failed_before_its_first_checkpoint_can_be_rerun(dataset, base, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train(dataset, run, "--latent-cache", str(tmp_path / "no_cache"), new=True) == 2
    assert (run / "config.json").is_file() and not (run / "checkpoints").exists()
    assert _train(dataset, run) == 2  # --resume would have nothing to continue from
    assert "has no checkpoint" in capsys.readouterr().err
    assert _train(dataset, run, new=True) == 0  # the same command, fixed
    assert _same_weights(_weights(run, 4), _weights(base, 4))
    assert _train(dataset, run, new=True) == 2  # now it holds a run
    assert "already holds a run" in capsys.readouterr().err
