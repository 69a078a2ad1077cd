"""The CLI's interim main job: build the tiny policy and predict one chunk; save and reload it."""
import json

from sawam.cli import main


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
    assert main(["config", "tiny", "--set", "policy.colour=1"]) == 2
    assert "unknown config field 'policy.colour'" in capsys.readouterr().err
    assert main(["presets"]) == 0
    assert "robocasa" in capsys.readouterr().out
