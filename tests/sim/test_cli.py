"""The simulation commands as a user types them (``sawam.cli.main``): exit codes, the messages naming the flag, and
nothing written where nothing should be."""
import argparse
import json
import subprocess
import sys

import pytest

from sawam.cli import main as sawam
from sawam.experiment import seed_list as _seeds
from sawam.sim.cli import build_parser, main
from sawam.sim.evaluate import episode_count, episode_rows

SIM_COMMANDS = ("collect", "eval", "regenerate", "robustness", "libero-eval")


def test_parser_and_helpers():
    args = build_parser().parse_args(["eval", "--policy", "expert", "--task", "Lift", "--perturb", "depth_holes=0.1"])
    assert args.fn.__name__ == "cmd_eval" and args.workers == 1 and args.seeds == (0, 1, 2)
    assert _seeds("100") == (100,) and _seeds("100,") == (100,) and _seeds("195,196,197") == (195, 196, 197)
    assert _seeds("0-2") == (0, 1, 2) and _seeds("0-2,10") == (0, 1, 2, 10)
    for bad in ("x", "", "2-1", "1,1", "0-2,2", "-1"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected distinct non-negative seeds"):
            _seeds(bad)
    collect = build_parser().parse_args(["collect", "--task", "Lift"])
    assert collect.out is None and collect.image_size == (64, 64) and collect.cameras == "wrist,agentview"
    for cmd in ("collect", "regenerate", "libero-eval"):
        with pytest.raises(SystemExit):
            build_parser().parse_args([cmd])  # required arguments


def _subparsers():
    return next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices


def test_help_shows_one_line_and_the_default_of_every_flag(capsys):
    for name in SIM_COMMANDS:
        parser = _subparsers()[name]
        for action in parser._actions:
            assert action.help, f"sawam {name} {action.option_strings}: no help"
        with pytest.raises(SystemExit) as e:
            sawam([name, "--help"])
        assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--cameras CAMERAS comma-separated cameras: robosuite wrist (robot0_eye_in_hand), agentview, side " \
           "(sideview; frontview for PickPlace); metaworld wrist (gripperPOV), agentview (corner2)" in text
    assert "(default: wrist,agentview)" in text and "(default: 64)" in text and "(default: 50)" in text
    assert "episodes per seed" in text and "(default: 0,1,2)" in text and "global sawam --threads" in text


@pytest.mark.parametrize("argv, flag", [
    (["collect", "--task", "Lift", "--episodes", "0"], "--episodes"),
    (["collect", "--task", "Lift", "--episodes", "-2"], "--episodes"),
    (["eval", "--policy", "expert", "--task", "Lift", "--seeds", "2-1"], "--seeds"),
    (["eval", "--policy", "expert", "--task", "Lift", "--episodes", "0"], "--episodes"),
    (["eval", "--policy", "expert", "--task", "Lift", "--batch", "0"], "--batch"),
])
def test_usage_errors_exit_2_naming_the_flag_and_write_nothing(argv, flag, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        sawam(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"sawam {argv[0]}: error: argument {flag}" in err
    assert list(tmp_path.iterdir()) == []  # collect's default data/Lift was not made


@pytest.mark.parametrize("command", ["collect", "eval"])
def test_an_unknown_task_is_named_with_the_one_meant(command, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = [command, "--task", "lift", "--episodes", "1", "--quiet"] + (["--policy", "expert"] if command == "eval" else [])
    assert sawam(argv) == 2
    err = capsys.readouterr().err
    assert f"sawam {command}: error: unknown task 'lift' (did you mean 'Lift'?); tasks: ['Lift'," in err
    assert list(tmp_path.iterdir()) == []


def test_eval_videos_without_out_is_refused_before_anything_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert sawam(["eval", "--policy", "expert", "--task", "Lift", "--episodes", "1", "--videos", "1"]) == 2
    err = capsys.readouterr().err
    assert "sawam eval: error: --videos 1 needs --out DIR" in err and "eval Lift" not in err  # no progress bar
    assert list(tmp_path.iterdir()) == []


def test_eval_names_a_run_folder_given_for_its_policy_before_the_simulator(tmp_path, capsys):
    """A training run's layout (RUN/config.json, RUN/policy/sawam.json); the hint needs no weights."""
    run = tmp_path / "run"
    (run / "policy").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "policy" / "sawam.json").write_text("{}")
    assert sawam(["eval", "--policy", str(run), "--task", "Lift", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert f"sawam eval: error: {run}: not a sawam policy folder ({run / 'sawam.json'} is missing); did you mean " \
           f"{run / 'policy'}?" in err
    assert "eval Lift" not in err  # checked before the progress bar (and the simulator)
    assert sawam(["eval", "--policy", str(tmp_path / "nothing"), "--task", "Lift", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "not a sawam policy folder" in err and "eval Lift" not in err


@pytest.fixture(scope="module")
def micro_folder(tmp_path_factory):
    pytest.importorskip("diffusers")
    from tests.helpers import saved_micro_policy

    folder, cfg = saved_micro_policy(tmp_path_factory.mktemp("cli") / "policy")
    assert cfg.policy.image_size == (32, 32) and cfg.policy.cameras == ("wrist", "agentview")
    return str(folder)


def test_eval_refuses_another_image_size_or_missing_cameras_unless_asked(micro_folder, tmp_path, capsys):
    base = ["eval", "--policy", micro_folder, "--task", "Lift", "--episodes", "1", "--seeds", "4", "--horizon", "2",
            "--quiet"]
    assert sawam([*base, "--image-size", "48"]) == 2
    err = capsys.readouterr().err
    assert "sawam eval: error: image size (--image-size) 48x48: the policy takes 32x32 images" in err
    assert "--allow-resize" in err
    assert sawam([*base, "--cameras", "front"]) == 2
    err = capsys.readouterr().err
    assert "cameras (--cameras) ['front']: the policy reads cameras ['wrist', 'agentview']" in err
    assert sawam([*base, "--image-size", "48", "--allow-resize", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "eval_Lift.json").read_text())
    assert report["config"]["image_size"] == [48, 48] and report["config"]["seeds"] == [4]


def test_eval_command_writes_json(tmp_path, capsys):
    assert main(["eval", "--policy", "expert", "--task", "Lift", "--episodes", "1", "--seeds", "2,3", "--quiet",
                 "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "eval_Lift.json").read_text())
    assert report["success_rate"] == 1.0 and [p["seed"] for p in report["per_seed"]] == [2, 3]
    assert report["n_episodes"] == 2 and [r["seed"] for r in report["episodes"]] == [2, 3]
    assert [p["n_episodes"] for p in report["per_seed"]] == [1, 1]
    assert "seed 3: 1/1" in capsys.readouterr().out
    old = {"episodes": 2, "episodes_detail": report["episodes"]}  # a report written before the rename
    assert episode_count(old) == episode_count(report) == 2 and episode_rows(old) == episode_rows(report)
    assert main(["eval", "--policy", "expert", "--task", "Lift", "--episodes", "1", "--seeds", "100", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "seed 100: 1/1" in captured.out and "results not saved (no --out DIR)" in captured.err


def test_simulator_commands_drop_only_robosuite_s_known_import_notices():
    code = ("import logging, sawam.sim.env, robosuite; "
            "logging.getLogger('robosuite_logs').warning('another warning')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert "WARNING" in done.stderr and "another warning" in done.stderr
    for notice in ("private macro file", "robosuite_models", "mink"):
        assert notice not in done.stderr


def test_collect_and_regenerate_commands(tmp_path, capsys):
    from sawam.formats.lerobot import LeRobotDataset

    assert main(["collect", "--task", "Lift", "--episodes", "1", "--out", str(tmp_path / "d"), "--cameras", "wrist",
                 "--image-size", "32", "--tail", "2", "--quiet", "--masks"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 1
    assert (tmp_path / "d" / "masks" / "episode_000000.npz").is_file()
    assert main(["regenerate", "--source", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--image-size", "48x32",
                 "--cameras", "agentview", "--quiet"]) == 0
    ep = LeRobotDataset(tmp_path / "r").episode(0)
    assert ep.depth["agentview"].shape[1:] == (48, 32) and ep.meta["task"] == "Lift"


def test_libero_eval_runs_the_installed_harness_module(tmp_path, capfd):
    """The command runs ``python -m sawam.sim.libero_eval`` (the package, never the repository's scripts/) in the
    named python; a python without sawam is refused by name. This environment has sawam but no LIBERO: the
    harness itself then stops with its own message, which shows it was the package module that ran."""
    import sys

    fake = tmp_path / "bare-python"  # a python that cannot see sawam (no site-packages, editable install or PYTHONPATH)
    fake.write_text(f"#!/bin/sh\nexec {sys.executable} -I -S \"$@\"\n")
    fake.chmod(0o755)
    base = ["libero-eval", "--suite", "libero_spatial", "--policy-url", "zero", "--out", str(tmp_path / "out")]
    with pytest.raises(ValueError, match=r"bare-python cannot import sawam\.sim\.libero_eval: install sawam"):
        main([*base, "--libero-python", str(fake)])
    assert main([*base, "--libero-python", sys.executable, "--trials", "1"]) == 1
    assert "has no LIBERO" in capfd.readouterr().err
