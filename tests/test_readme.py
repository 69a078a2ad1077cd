"""The README's examples run as written: its Python block, and every CLI command its table names exists."""
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README.read_text(), flags=re.S)


def test_the_python_example_runs_as_written():
    (code,) = _blocks("python")
    scope: dict = {}
    exec(compile(code, str(README), "exec"), scope)  # noqa: S102 - the README is ours
    out, cfg = scope["out"], scope["cfg"]
    assert out["actions"].shape == (1, cfg.policy.action_horizon, cfg.policy.action_dim)
    assert set(out["future_depth"]) == set(cfg.policy.cameras)
    for cam in cfg.policy.cameras:  # decoded future depth is metric and inside that camera's fitted bounds
        lo, hi = scope["codec"].bounds[cam]
        d = out["future_depth"][cam]
        assert d.shape == (1, *cfg.policy.image_size)
        assert lo - 1e-5 <= float(d.min()) <= float(d.max()) <= hi + 1e-5


def test_every_cli_command_in_the_table_exists(capsys):
    from sawam.cli import build_parser

    parser = build_parser()
    named = sorted(set(re.findall(r"`sawam ([a-z][a-z-]*)", README.read_text())))
    assert len(named) > 10, named
    for name in named:  # `--help` exits 0 for a known command, 2 (argparse's error) for an unknown one
        with pytest.raises(SystemExit) as exit_:
            parser.parse_args([name, "--help"])
        assert exit_.value.code == 0, f"README names `sawam {name}`, which the CLI lacks"
    capsys.readouterr()


@pytest.mark.parametrize("block", _blocks("bash"))
def test_the_setup_and_test_commands_are_the_ci_ones(block):
    ci = (README.parent / ".ci" / "run").read_text()
    for line in block.splitlines():
        cmd = line.split("#")[0].strip()
        if cmd in ("./setup.sh", ".venv/bin/python -m pytest"):
            assert cmd in ci, f"{cmd} is in the README but CI does not run it"
