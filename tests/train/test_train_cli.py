"""`sawam train` as a user types it, at micro size: `--max-steps` on `--resume` extends a finished run exactly as
`--set train.max_steps` does (and the run's config records it); a resume with nothing left to train exits 2
saying so and writes nothing; the policy folder is named at the end; wrong `--set` values, data of another image
size, a run folder given to `--init`, and a validation split that one episode cannot give are usage errors
(exit 2, the flag or key named, nothing written)."""
import re
import shutil
from pathlib import Path

import pytest

from sawam.cli import build_parser, main
from sawam.config import RECONFIGURABLE
from sawam.formats.lerobot import LeRobotWriter
from sawam.io import read_json
from tests.formats.rgbd_episodes import make_episode
from tests.train.test_train import _sets


def _train(dataset, *args, steps=None):
    extra = [] if steps is None else ["--max-steps", str(steps)]
    return main(["train", "--data", str(dataset), "--quiet", *_sets(), *args, *extra])


def _files(folder):
    return {p.relative_to(folder).as_posix(): p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


def _code(fn, *args, **kw):
    try:
        return fn(*args, **kw)
    except SystemExit as e:  # argparse's usage errors
        return e.code


@pytest.fixture(scope="module")
def finished(dataset, tmp_path_factory):
    """A run trained to step 2 with --max-steps 2 (its config says max_steps 2)."""
    run = tmp_path_factory.mktemp("finished") / "run"
    assert _train(dataset, "-o", str(run), steps=2) == 0
    assert read_json(run / "config.json")["train"]["max_steps"] == 2
    return run


def test_max_steps_on_resume_extends_the_run_like_set(finished, dataset, tmp_path, capsys):
    by_flag, by_set = tmp_path / "flag", tmp_path / "set"
    shutil.copytree(finished, by_flag)
    shutil.copytree(finished, by_set)
    capsys.readouterr()
    assert _train(dataset, "--resume", str(by_flag), steps=4) == 0
    out = capsys.readouterr().out
    assert f"resumed {by_flag} at step 2" in out and f"policy written to {by_flag / 'policy'}" in out
    assert '"step": 4' in out
    assert main(["train", "--data", str(dataset), "--quiet", *_sets(["train.max_steps=4"]),
                 "--resume", str(by_set)]) == 0
    for run in (by_flag, by_set):
        assert (run / "checkpoints" / "step-00000004").is_dir()
        assert read_json(run / "policy" / "training.json")["step"] == 4
    assert read_json(by_flag / "config.json") == read_json(by_set / "config.json")
    assert read_json(by_flag / "config.json")["train"]["max_steps"] == 4


@pytest.mark.parametrize("steps", [None, 2, 1])
def test_a_resume_with_nothing_to_train_says_so_and_writes_nothing(finished, dataset, steps, capsys):
    before = _files(finished)
    assert _train(dataset, "--resume", str(finished), steps=steps) == 2
    err = capsys.readouterr().err
    want = steps if steps is not None else 2
    assert f"sawam train: error: --resume {finished}: already at step 2 >= train.max_steps = {want}, nothing to " \
           "train; extend the run with --max-steps N (N > 2)" in err
    assert _files(finished) == before


def test_max_steps_and_a_disagreeing_set_are_refused(finished, dataset, capsys):
    assert main(["train", "--data", str(dataset), "--resume", str(finished), "--max-steps", "5",
                 "--set", "train.max_steps=6"]) == 2
    assert "--max-steps 5 and --set train.max_steps=6 disagree" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--set", "train.max_steps=abc"], "sawam train: error: --set train.max_steps=abc: expected an integer"),
    (["--set", "train.val_fraction=half"], "sawam train: error: --set train.val_fraction=half: expected a number"),
    (["--set", "train.max_steps"], "sawam train: error: argument --set: expects KEY=VALUE"),
    (["--preset", "Tiny"], "sawam train: error: unknown preset 'Tiny' (did you mean 'tiny'?)"),
    (["--max-steps", "x"], "sawam train: error: argument --max-steps: invalid int value: 'x'"),
])
def test_wrong_values_are_usage_errors_and_write_nothing(dataset, tmp_path, argv, message, capsys):
    run = tmp_path / "run"
    assert _code(main, ["train", "--data", str(dataset), "-o", str(run), *argv]) == 2
    out, err = capsys.readouterr()
    assert message in err and out == "", err
    assert not run.exists()


def test_data_of_another_image_size_is_refused_unless_allowed(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train(dataset, "-o", str(run), "--set", "policy.image_size=[48, 48]", steps=1) == 2
    err = capsys.readouterr().err
    assert f"{dataset}: images are wrist 32x32, agentview 32x32 px, the config's policy.image_size is 48x48" in err
    assert "--allow-resize" in err and not run.exists()
    assert _train(dataset, "-o", str(run), "--set", "policy.image_size=[48, 48]", "--allow-resize", steps=1) == 0
    assert read_json(run / "config.json")["policy"]["image_size"] == [48, 48]


def test_a_run_folder_given_to_init_suggests_its_policy(finished, dataset, tmp_path, capsys):
    assert _train(dataset, "--init", str(finished), "-o", str(tmp_path / "ft"), steps=3) == 2
    err = capsys.readouterr().err
    assert f"--init {finished}: not a sawam policy folder ({finished / 'sawam.json'} is missing); did you mean " \
           f"{finished / 'policy'}?" in err
    assert not (tmp_path / "ft").exists()


def test_one_episode_needs_val_fraction_zero_and_the_message_says_so(tmp_path, capsys):
    data = tmp_path / "one"
    with LeRobotWriter(data, fps=20, rgb_storage="image") as w:
        w.add_episode(make_episode(0, steps=12, size=32))
    for fraction in ("0.25", "0.5"):  # 0.5 of one episode holds out none either: only 0 works
        assert _train(data, "-o", str(tmp_path / f"run{fraction}"), "--set", f"train.val_fraction={fraction}",
                      steps=1) == 2
        err = capsys.readouterr().err
        assert "a validation split needs 2 or more episodes" in err
        assert "sawam train --set train.val_fraction=0" in err and "(Python: val_fraction=0 or split='all')" in err
    assert _train(data, "-o", str(tmp_path / "run0"), "--set", "train.val_fraction=0", steps=1) == 0


def test_init_help_and_docs_list_the_keys_the_code_allows():
    """`train --init`'s help is generated from sawam.config.RECONFIGURABLE; docs/training.md lists the same."""
    allowed = {f"{r}*" if r.endswith(".") else r for r in RECONFIGURABLE}
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    init = next(a for a in sub.choices["train"]._actions if a.dest == "init")
    assert {k.strip() for k in re.search(r"may change (.*?); other", init.help).group(1).split(",")} == allowed
    doc = (Path(__file__).resolve().parents[2] / "docs" / "training.md").read_text()
    sentence = re.search(r"`--init` applies only overrides of (.*?)\n\(the codec", doc, flags=re.S).group(1)
    assert set(re.findall(r"`([^`]+)`", sentence)) == allowed


def test_a_camera_the_data_lacks_is_named_with_a_close_match(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train(dataset, "-o", str(run), "--set", 'policy.cameras=["Wrist", "agentview"]', steps=1) == 2
    err = capsys.readouterr().err
    assert f"{dataset} has no camera 'Wrist' (did you mean 'wrist'?); its cameras: wrist, agentview" in err
    assert "'policy.cameras=[\"wrist\", \"agentview\"]'" in err and not run.exists()
