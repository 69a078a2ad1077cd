"""`sawam train` end to end on a tiny LeRobot v3 dataset the test writes: run directory contents, exact
resume after SIGKILL, and 2-process DDP (gloo) = 1 process with the same global batch."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from sawam.cli import main
from sawam.io import read_json, read_safetensors
from sawam.policy import SAWAMPolicy
from tests.helpers import MICRO

SETS = [f"{k}={list(v) if isinstance(v, tuple) else v}".replace("(", "[").replace(")", "]") for k, v in MICRO.items()]
SETS += ["train.batch_size=4", "train.warmup_steps=2", "train.decay_until=10", "train.checkpoint_every=2",
         "train.val_every=2", "train.val_batches=1", "train.log_every=1", "train.num_workers=0",
         "train.val_fraction=0.25", "train.lr=0.001"]
REPO = Path(__file__).resolve().parents[2]


def _sets(extra=()):
    return [a for kv in [*SETS, *extra] for a in ("--set", kv)]


def _cmd(dataset, run, steps, *extra):
    where = ["--resume", str(run)] if "--resume" in extra else ["--output-dir", str(run)]
    extra = [e for e in extra if e != "--resume"]
    return [sys.executable, "-m", "sawam.cli", "train", "--preset", "tiny", "--data", str(dataset), *where,
            "--quiet", *_sets([f"train.max_steps={steps}"]), *extra]


def _env():
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
            "PYTHONPATH": os.pathsep.join([str(REPO / "src"), str(REPO)])}  # this checkout's sawam first


def _final_weights(run, step):
    return read_safetensors(Path(run) / "checkpoints" / f"step-{step:08d}" / "model.safetensors")


def test_train_writes_a_complete_run(dataset, tmp_path, capsys):
    """Without the weight average the policy is the last checkpoint's weights (with it: tests/train/test_ema.py)."""
    run = tmp_path / "run"
    assert main(["train", "--preset", "tiny", "--data", str(dataset), "--output-dir", str(run), "--quiet",
                 *_sets(["train.max_steps=4", "train.ema_decay=0"])]) == 0
    for name in ("config.json", "stats.json", "normalization.json", "depth_codec.json", "metrics.jsonl"):
        assert (run / name).is_file(), name
    assert read_json(run / "config.json")["train"]["max_steps"] == 4
    assert [p.name for p in sorted((run / "checkpoints").iterdir())] == ["step-00000002", "step-00000004"]
    rows = [line for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("val_action_l1" in r for r in rows) and any("samples_per_s" in r for r in rows)
    policy = SAWAMPolicy.from_pretrained(run / "policy")
    weights = _final_weights(run, 4)
    assert all(torch.equal(policy.denoiser.state_dict()[k], v) for k, v in weights.items())
    assert main(["train", "--preset", "tiny", "--data", str(dataset), "--output-dir", str(run), *_sets()]) == 2
    assert "already holds a run" in capsys.readouterr().err


def test_sigkill_then_resume_equals_an_uninterrupted_run(dataset, tmp_path):
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    subprocess.run(_cmd(dataset, ref, 6), check=True, env=_env(), cwd=REPO, capture_output=True)
    proc = subprocess.Popen(_cmd(dataset, killed, 6), env=_env(), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    marker = killed / "checkpoints" / "step-00000002" / "trainer.json"
    deadline = time.time() + 300
    while not marker.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert marker.exists() and not (killed / "checkpoints" / "step-00000006").exists()
    out = subprocess.run(_cmd(dataset, killed, 6, "--resume"), check=True, env=_env(), cwd=REPO,
                         capture_output=True, text=True)
    assert "resumed" in out.stdout
    a, b = _final_weights(ref, 6), _final_weights(killed, 6)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_two_process_ddp_matches_one_process(dataset, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    subprocess.run(_cmd(dataset, one, 3), check=True, env=_env(), cwd=REPO, capture_output=True)
    cmd = _cmd(dataset, two, 3)
    ddp = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", *cmd[1:]]
    subprocess.run(ddp, check=True, env=_env(), cwd=REPO, capture_output=True)
    a, b = _final_weights(one, 3), _final_weights(two, 3)
    worst = max((a[k] - b[k]).abs().max().item() for k in a)
    assert worst < 1e-5, worst
    assert sorted(p.name for p in (two / "checkpoints").iterdir()) == ["step-00000002", "step-00000003"]
