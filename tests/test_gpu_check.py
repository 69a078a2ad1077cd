"""benchmarks/gpu_check.sh: its CPU dry run (``--tiny``: the RoboCasa layout at tiny size) runs every phase
the GPU check runs -- build, 5-step chunk, training step with gradient checkpointing, a 1-process FSDP
step with a DCP save and exact restore, and the user path: ``sawam cache``, a 1-process ``torchrun`` ``sawam
train`` with its resume, ``sawam serve`` answering one ``/act`` -- and writes its JSON without touching
BENCHMARKS.md. Timings are not asserted (benchmarks only)."""
import json
import math
import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_dry_run(tmp_path):
    before = (ROOT / "BENCHMARKS.md").read_bytes()
    out = tmp_path / "check.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GPU_CHECK_TIMEOUT": "590", "PYTHON": str(ROOT / ".venv" / "bin" / "python")
           if (ROOT / ".venv" / "bin" / "python").exists() else "python3"}
    env.pop("OUT", None)
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--tiny", "--device", "cpu",
                           "--repeats", "2", "--train-repeats", "1", "--json", str(out)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["tiny"] and r["preset"] == "robocasa" and r["build"]["slots"] == 17 and r["flops"]["tokens"] == 68
    assert r["chunk"]["actions_shape"] == [1, 32, 7] and r["chunk"]["actions_finite"]
    assert r["train"]["grad_checkpointing"] and all(math.isfinite(v) for v in r["train"]["losses"])
    assert r["fsdp"]["ok"] and r["fsdp"]["weights_changed"] and len(r["fsdp"]["losses"]) == 2
    assert r["flops"]["chunk"] == 5 * r["flops"]["step"] > 0 and r["peak"]["flops"] > 0
    assert all(r[k]["peak_gib"] > 0 for k in ("build", "chunk", "train", "fsdp"))
    assert r["fsdp"]["dcp"] == {**r["fsdp"]["dcp"], "moved": True, "restored": True}
    path = r["path"]
    assert path["cache"]["frames"] > 0 and path["train"]["backend"] == "gloo" and path["train"]["resumed"]
    assert path["train"]["checkpoints"] == ["step-00000001", "step-00000002", "step-00000003"]
    assert path["serve"]["health"]["status"] == "ok" and path["serve"]["actions_shape"] == [1, 8, 7]
    assert r["plan"]["ran"] or "skipped" in r["plan"]["note"]
    assert "| chunk (predict_chunk, 5 steps, B=1) |" in proc.stdout and "-> ok" in proc.stdout
    assert "Memory planner" in proc.stdout and "`sawam serve` up in" in proc.stdout
    assert (ROOT / "BENCHMARKS.md").read_bytes() == before
