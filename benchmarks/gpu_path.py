"""The whole user path of ``benchmarks/gpu_check.sh``, through the commands a user runs, on one device:

1. data: a small LeRobot v3 dataset of the tiny preset's cameras (tests/formats/rgbd_episodes.py);
2. cache: ``sawam cache`` of its clips (the latent cache and the text-embedding cache);
3. train: one ``torchrun`` (1 process: NCCL on a GPU, gloo on the CPU) ``sawam train --device D`` of a few
   steps from that cache, a checkpoint every step, then ``--resume`` for one step more;
4. serve: ``sawam serve --policy RUN/policy --device D`` in the background, waited on until uvicorn reports
   startup complete (its own log line, then ``/health``), one ``/act`` request through ``sawam.client``,
   then stopped (SIGINT, waited on);
5. plan: ``sawam plan --preset robocasa --gpus 1 --gpu-memory 80`` when the command exists (skipped with a
   note otherwise), printed next to the peak memory gpu_check measured.

The sharded checkpoint layout (DCP) is saved and restored in gpu_check's FSDP phase (a 1-process group cannot
make the trainer shard: it trains unwrapped and writes full checkpoints). Each step's seconds are reported;
a failing command stops the check with its output.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the tiny preset at the size of tests/helpers.MICRO: seconds per command on a CPU
TINY_SETS = {"dit.num_layers": 2, "dit.num_heads": 2, "dit.head_dim": 32, "dit.text_embed_dim": 64,
             "dit.adaln_lora_dim": 16, "policy.image_size": [32, 32], "policy.action_horizon": 8,
             "policy.n_exec": 4, "tokenizer.vae.base_dim": 4, "text.max_tokens": 16}
TRAIN_SETS = {"train.batch_size": 2, "train.max_steps": 2, "train.checkpoint_every": 1, "train.val_fraction": 0.0,
              "train.num_workers": 0, "train.log_every": 1, "train.warmup_steps": 1, "train.decay_until": 10}


def _env() -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1",
            "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), str(ROOT)])}


def _sawam(*args: str) -> list[str]:
    return [sys.executable, "-m", "sawam.cli", *args]


def _sets(sets: dict) -> list[str]:
    return [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]


def _run(cmd: list[str], what: str, timeout: float = 300) -> tuple[str, float]:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=_env(), cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        raise RuntimeError(f"{what} failed (exit {out.returncode}): {' '.join(cmd)}\n{out.stderr[-3000:]}")
    return out.stdout + out.stderr, time.perf_counter() - t0


def write_data(folder: Path, episodes: int = 3, steps: int = 12, size: int = 32) -> Path:
    from sawam.formats.lerobot import LeRobotWriter

    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from tests.formats.rgbd_episodes import make_episodes

    with LeRobotWriter(folder, fps=20, rgb_storage="image") as w:
        for ep in make_episodes(episodes, steps=steps, size=size):
            w.add_episode(ep)
    return folder


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_once(policy: Path, device: str, obs: dict, timeout: float = 240) -> dict:
    """Start ``sawam serve``, wait for uvicorn's startup line, check /health, send one /act, stop it."""
    from sawam.client import PolicyClient

    port = _free_port()
    t0 = time.perf_counter()
    proc = subprocess.Popen(_sawam("serve", "--policy", str(policy), "--device", device, "--port", str(port)),
                            env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    try:
        for line in proc.stderr:  # the server's own log: synchronise on its startup event
            lines.append(line)
            if "Application startup complete" in line or "Uvicorn running on" in line:
                break
            if time.perf_counter() - t0 > timeout:
                raise RuntimeError(f"sawam serve did not start within {timeout:.0f} s:\n{''.join(lines[-20:])}")
        else:
            raise RuntimeError(f"sawam serve exited (code {proc.wait()}) before starting:\n{''.join(lines[-20:])}")
        started = time.perf_counter() - t0
        with PolicyClient(f"http://127.0.0.1:{port}") as client:
            health = client.health()
            t1 = time.perf_counter()
            out = client.predict_chunk(obs, seed=0)
            act_s = time.perf_counter() - t1
        actions = out["actions"]
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return {"start_s": started, "act_s": act_s, "health": health, "actions_shape": list(actions.shape),
            "exit_code": proc.returncode}


def plan(gpu_memory: float = 80.0) -> dict:
    """``sawam plan`` for the RoboCasa preset on 1 GPU, or a note when the command does not exist."""
    probe = subprocess.run(_sawam("plan", "--help"), env=_env(), cwd=ROOT, capture_output=True, text=True)
    if probe.returncode != 0:
        return {"ran": False, "note": "sawam plan is not available in this checkout: planner step skipped"}
    out, s = _run(_sawam("plan", "--preset", "robocasa", "--gpus", "1", "--gpu-memory", f"{gpu_memory:g}"),
                  "sawam plan")
    return {"ran": True, "s": s, "output": out.strip()}


def run_path(work: Path, device: str, tiny: bool) -> dict:
    """Steps 1-4 (see the module docstring) in ``work``; returns each one's figures."""
    from sawam import preset
    from sawam.synthetic import synthetic_observation

    sets = TINY_SETS if tiny else {}
    data = write_data(work / "data")
    cache = work / "cache"
    _, cache_s = _run(_sawam("cache", "--preset", "tiny", *_sets(sets), "--data", str(data), "--out", str(cache),
                             "--draws", "1"), "sawam cache")
    frames = int(sum(json.loads((cache / "manifest.json").read_text())["episodes"]["lengths"]))  # steps cached
    run = work / "run"
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "1", "-m",
                "sawam.cli", "train"]
    common = ["--preset", "tiny", "--data", str(data), "--latent-cache", str(cache), "--device", device, "--quiet"]
    _, train_s = _run([*torchrun, *common, "--output-dir", str(run), *_sets({**sets, **TRAIN_SETS})],
                      "torchrun sawam train")
    resumed, resume_s = _run([*torchrun, *common, "--resume", str(run),
                              *_sets({**sets, **TRAIN_SETS, "train.max_steps": 3})], "sawam train --resume")
    steps = sorted(p.name for p in (run / "checkpoints").glob("step-*"))
    served = serve_once(run / "policy", device, synthetic_observation(preset("tiny").replace(**sets), seed=0))
    return {"cache": {"s": cache_s, "frames": frames, "draws": 1},
            "train": {"s": train_s, "resume_s": resume_s, "checkpoints": steps, "resumed": "resumed" in resumed,
                      "backend": "nccl" if device.startswith("cuda") else "gloo"},
            "serve": served}
