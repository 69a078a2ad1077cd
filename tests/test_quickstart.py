"""docs/quickstart.md's walk runs: its commands, parsed out of the markdown, at a tiny size, in order, in a
fresh folder: collect -> inspect -> train -> resume -> (resume again: nothing to train, exit 2) -> eval ->
serve (a real `sawam serve` process) -> the client block against it.

The tiny variant changes only sizes (SHRINK): one episode, 2 + 1 training steps of a one-layer DiT at batch 2
without validation, one short evaluation episode per seed. `--seeds 100` becomes `--seeds 100,101`, a list under
both meanings of `--seeds` (before the eval change: a count or a list; after: a list). Collect's defaults became
64 px, wrist + agentview in the simulation branch; where the parser still has the older ones, they are given
explicitly, so this test runs on either side of that merge."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from sawam.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "quickstart.md"
TINY_SETS = ["dit.num_layers=1", "train.batch_size=2", "train.val_fraction=0", "train.checkpoint_every=1",
             "train.log_every=1", "diffusion.num_steps=2"]
SHRINK = {  # (command, flag) -> the tiny value
    ("collect", "--episodes"): "1",
    ("train", "--max-steps"): None,  # 300 -> 2, 600 -> 3: see _shrink
    ("eval", "--episodes"): "1",
    ("eval", "--seeds"): "100,101",
}

pytest.importorskip("robosuite")


def _commands() -> list[list[str]]:
    text = DOC.read_text()
    lines = [ln for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S) for ln in block.splitlines()]
    return [shlex.split(ln.split(" #")[0]) for ln in lines if ln.startswith("sawam ")]


def _client_code() -> str:
    (code,) = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    return code


def _collect_defaults() -> tuple:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    acts = {a.dest: a.default for a in sub.choices["collect"]._actions}
    return tuple(acts["image_size"]), acts["cameras"]


def _shrink(argv: list[str]) -> list[str]:
    cmd, out = argv[1], list(argv)
    for i, flag in enumerate(out[:-1]):
        if (cmd, flag) in SHRINK:
            new = SHRINK[(cmd, flag)]
            out[i + 1] = new if new is not None else {"300": "2", "600": "3"}[out[i + 1]]
        if cmd == "train" and flag == "--set" and out[i + 1].startswith("tokenizer.weights="):
            out[i + 1] = f"tokenizer.weights={ROOT / out[i + 1].partition('=')[2]}"
    if cmd == "train" and "--resume" not in out:
        out += [a for kv in TINY_SETS for a in ("--set", kv)]
    if cmd == "collect" and _collect_defaults() != ((64, 64), "wrist,agentview"):
        out += ["--image-size", "64", "--cameras", "wrist,agentview"]  # the older defaults (before the sim change)
    if cmd == "eval":
        out += ["--horizon", "10"]
    return out


def _serve(argv: list[str], env: dict):
    """Start ``sawam serve`` on a free port; the port is read from its log line (an event, not a sleep)."""
    proc = subprocess.Popen([sys.executable, "-m", "sawam.cli", *argv[1:], "--port", "0"], env=env,
                            stderr=subprocess.PIPE, text=True)
    seen, lines = threading.Event(), []

    def read():
        for line in proc.stderr:
            lines.append(line)
            if "Uvicorn running on" in line:
                seen.set()
        seen.set()

    threading.Thread(target=read, daemon=True).start()
    return proc, seen, lines


def test_the_quickstart_walk_runs_at_tiny_size(tmp_path, monkeypatch, capsys):
    cmds = _commands()
    assert [c[1] for c in cmds] == ["collect", "inspect", "train", "train", "eval", "serve"], cmds
    monkeypatch.chdir(tmp_path)
    for argv in cmds[:-1]:
        assert main(_shrink(argv)[1:]) == 0, argv
    out = capsys.readouterr().out
    assert "policy written to runs/lift/policy" in out and "resumed runs/lift at step 2" in out
    assert (tmp_path / "data" / "lift_sheet.png").is_file() and (tmp_path / "runs/lift/eval/eval_Lift.json").is_file()
    resume = next(c for c in cmds if "--resume" in c)
    assert main(_shrink(resume)[1:]) == 2  # again: nothing left to train
    assert "already at step 3 >= train.max_steps = 3, nothing to train" in capsys.readouterr().err

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), str(ROOT)]), "OMP_NUM_THREADS": "1",
           "HF_HUB_OFFLINE": "1"}
    env.pop("SAWAM_SERVE_TOKEN", None)
    proc, seen, lines = _serve(cmds[-1], env)
    try:
        assert seen.wait(180) and proc.poll() is None, "".join(lines)[-3000:]
        url = re.search(r"Uvicorn running on (http://\S+)", "".join(lines)).group(1)
        scope: dict = {}
        exec(compile(_client_code().replace("http://127.0.0.1:8777", url), str(DOC), "exec"), scope)  # noqa: S102
        assert scope["action"].shape == (7,) and tuple(scope["meta"].cameras) == ("wrist", "agentview")
    finally:
        proc.terminate()
        proc.wait(30)
