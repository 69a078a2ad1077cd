"""The simulation commands through their own parser."""
import json

import pytest

from sawam.sim.cli import _seeds, _size, build_parser, main


def test_parser_and_helpers():
    args = build_parser().parse_args(["eval", "--policy", "expert", "--task", "Lift", "--perturb", "depth_holes=0.1"])
    assert args.fn.__name__ == "cmd_eval" and args.workers == 1
    assert _seeds("3") == (0, 1, 2) and _seeds("195,196,197") == (195, 196, 197)
    assert _seeds("100,") == (100,)
    with pytest.raises(ValueError, match="--seeds expects"):
        _seeds("x")
    assert _size("128") == (128, 128) and _size("96x128") == (96, 128)
    assert build_parser().parse_args(["collect", "--task", "Lift"]).out is None  # -> data/Lift
    for cmd in ("collect", "regenerate", "libero-eval"):
        with pytest.raises(SystemExit):
            build_parser().parse_args([cmd])  # required arguments


def test_eval_command_writes_json(tmp_path, capsys):
    assert main(["eval", "--policy", "expert", "--task", "Lift", "--episodes", "1", "--seeds", "2", "--quiet",
                 "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "eval_Lift.json").read_text())
    assert report["success_rate"] == 1.0 and len(report["per_seed"]) == 2
    assert "seed 1: 1/1" in capsys.readouterr().out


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

    fake = tmp_path / "bare-python"  # a python that cannot see sawam (no site-packages, no editable install)
    fake.write_text(f"#!/bin/sh\nexec {sys.executable} -S \"$@\"\n")
    fake.chmod(0o755)
    base = ["libero-eval", "--suite", "libero_spatial", "--policy-url", "zero", "--out", str(tmp_path / "out")]
    with pytest.raises(ValueError, match=r"bare-python cannot import sawam\.sim\.libero_eval: install sawam"):
        main([*base, "--libero-python", str(fake)])
    assert main([*base, "--libero-python", sys.executable, "--trials", "1"]) == 1
    assert "has no LIBERO" in capfd.readouterr().err
