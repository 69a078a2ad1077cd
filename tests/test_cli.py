"""The top-level CLI: predict (build, save, reload), config and presets, the --set path as a user types it
(usage errors exit 2 with the command's prefix, naming the key, the expected type and the value), error messages
without Python reprs, close-match hints, and --help lines with defaults for every flag."""
import argparse
import json
import re

import pytest

from sawam.cli import build_parser, main


def test_predict_builds_saves_and_reloads(tmp_path, capsys):
    args = ["predict", "--preset", "tiny", "--set", "policy.image_size=[32,32]", "--set", "dit.num_layers=1",
            "--future", "--save", str(tmp_path / "pol")]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "actions [H=16, D=7]" in first and "future depth wrist" in first
    assert (tmp_path / "pol" / "model.safetensors").is_file()
    assert main(["predict", "--policy", str(tmp_path / "pol")]) == 0
    second = capsys.readouterr().out
    block = lambda text: text[text.index("actions"):text.index("value")]  # noqa: E731
    assert block(first) == block(second)  # same seed, same chunk after save/load


def test_config_and_errors(capsys):
    assert main(["config", "robocasa", "--set", "policy.with_depth=false"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["policy"]["with_depth"] is False and cfg["policy"]["cameras"] == ["wrist", "left", "right"]
    assert main(["presets"]) == 0
    assert "robocasa" in capsys.readouterr().out


def _usage_error(argv, capsys) -> str:
    """``sawam ARGV`` as a usage error: argparse's exit 2 or main's 2, stderr returned; nothing on stdout."""
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    assert code == 2 and out == "", (argv, code, out, err)
    return err


@pytest.mark.parametrize("pair, message", [
    ("train.max_steps=abc", "--set train.max_steps=abc: expected an integer"),
    ("train.max_steps=2.5", "--set train.max_steps=2.5: expected an integer"),
    ("train.lr=fast", "--set train.lr=fast: expected a number"),
    ("train.bf16=yes", "--set train.bf16=yes: expected true or false"),
    ("policy.image_size=64", "--set policy.image_size=64: expected a list of 2 integers"),
    ("policy.image_size=[64]", "--set policy.image_size=[64]: expected a list of 2 integers"),
    ("policy.cameras=[1]", "--set policy.cameras=[1]: expected a list of strings"),
    ("train.strategy=zero", "--set train.strategy=zero: expected one of 'ddp', 'fsdp'"),
])
def test_set_values_of_the_wrong_type_name_key_type_and_value(pair, message, capsys):
    err = _usage_error(["config", "tiny", "--set", pair], capsys)
    assert err.startswith("sawam config: error: ")
    assert message in err, err


def test_set_coerces_each_field_type(capsys):
    assert main(["config", "tiny", "--set", "train.max_steps=30", "--set", "train.lr=1", "--set", "train.bf16=false",
                 "--set", "policy.image_size=[32, 32]", "--set", "name=123", "--set", "policy.depth_mode=inverse",
                 "--set", "train.betas=[0, 0.5]", "--set", "text.path=null", "--set", "dit_weights=7"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["train"]["max_steps"] == 30 and cfg["train"]["bf16"] is False
    assert cfg["train"]["lr"] == 1.0 and isinstance(cfg["train"]["lr"], float)
    assert cfg["policy"]["image_size"] == [32, 32] and cfg["policy"]["depth_mode"] == "inverse"
    assert cfg["name"] == "123" and cfg["dit_weights"] == "7"  # string fields keep the text as typed
    assert cfg["train"]["betas"] == [0.0, 0.5] and all(isinstance(b, float) for b in cfg["train"]["betas"])
    assert cfg["text"]["path"] is None


@pytest.mark.parametrize("argv, message", [
    (["config", "tiny", "--set", "train.max_steps"], "sawam config: error: argument --set: expects KEY=VALUE"),
    (["config", "tiny", "--set", "policy.colour=1"], "sawam config: error: argument --set: unknown config field "
                                                     "'policy.colour'"),
    (["config", "tiny", "--set", "train.max_step=3"], "(did you mean 'train.max_steps'?)"),
    (["predict", "--set", "train.max_steps"], "sawam predict: error: argument --set"),
    (["config", "Tiny"], "sawam config: error: unknown preset 'Tiny' (did you mean 'tiny'?)"),
    (["predict", "--preset", "TINY"], "sawam predict: error: unknown preset 'TINY' (did you mean 'tiny'?)"),
])
def test_usage_errors_exit_2_with_the_prefix(argv, message, capsys):
    err = _usage_error(argv, capsys)
    assert message in err, err
    assert "\"unknown" not in err and "'unknown" not in err  # a KeyError's message, not its repr


def test_a_run_folder_given_as_policy_suggests_its_policy_folder(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["predict", "--preset", "tiny", "--set", "policy.image_size=[32,32]", "--set", "dit.num_layers=1",
                 "--save", str(run / "policy")]) == 0
    capsys.readouterr()
    (run / "config.json").write_text((run / "policy" / "config.json").read_text())  # as a training run has
    err = _usage_error(["predict", "--policy", str(run)], capsys)
    assert f"sawam predict: error: --policy {run}: not a sawam policy folder ({run / 'sawam.json'} is missing); " \
           f"did you mean {run / 'policy'}?" in err
    err = _usage_error(["serve", "--policy", str(run), "--port", "0"], capsys)
    assert f"sawam serve: error: --policy {run}: not a sawam policy folder" in err and "did you mean" in err


def _commands(parser):
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


OWN = ("presets", "config", "predict", "train", "train-tokenizer", "stats", "inspect", "convert", "cache", "serve")


@pytest.mark.parametrize("name", OWN)
def test_help_has_one_line_per_flag_and_shows_defaults(name, capsys):
    parser = _commands(build_parser())[name]
    assert parser.description, f"sawam {name} --help has no description"
    text = parser.format_help()
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"sawam {name}: {action.option_strings or action.dest} has no help line"
        shown = action.default not in (None, False, [], argparse.SUPPRESS)
        if action.option_strings and shown:
            flag = action.option_strings[-1]
            line = re.search(rf"^  (?:-\S+(?: \S+)?, )*{re.escape(flag)}\b.*?(?=\n  -|\n\n|\Z)", text,
                             flags=re.S | re.M).group(0)
            value = f"{action.default:g}" if isinstance(action.default, float) else str(action.default)
            assert "default" in line and value in line, (name, flag, line)
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0 and capsys.readouterr().out.strip()
