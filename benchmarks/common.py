"""Shared pieces of the benchmark scripts: thread pinning, the machine description, synthetic inputs,
and writing a script's section of BENCHMARKS.md (between its own markers, so sections by other people
and other scripts are left alone) plus a JSON copy under benchmarks/results/."""
from __future__ import annotations

import json
import os
import platform
import re
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np  # noqa: E402, I001
import torch  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
BENCHMARKS_MD = ROOT / "BENCHMARKS.md"


def parse_ints(text: str) -> list[int]:
    return [int(x) for x in str(text).split(",") if x.strip()]


def set_threads(n: int) -> int:
    """Pin intra-op threads (the machine is shared: fixed threads make runs comparable)."""
    torch.set_num_threads(int(n))
    return torch.get_num_threads()


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    m = re.search(r"^flags\s*:\s*(.*)$", text, re.M)
    return set(m.group(1).split()) if m else set()


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    name = platform.processor() or platform.machine()
    try:
        m = re.search(r"^model name\s*:\s*(.*)$", Path("/proc/cpuinfo").read_text(), re.M)
        name = m.group(1).strip() if m else name
    except OSError:
        pass
    flags = _cpu_flags()
    import diffusers

    info = {"cpu": name, "logical_cpus": os.cpu_count(), "torch": torch.__version__,
            "diffusers": diffusers.__version__, "python": platform.python_version(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "amx_bf16": "amx_bf16" in flags, "avx512_bf16": "avx512_bf16" in flags,
            "torch_threads": torch.get_num_threads(), "load_avg_at_start": os.getloadavg()[0],
            "date": time.strftime("%Y-%m-%d %H:%M")}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def machine_line(info: dict[str, Any]) -> str:
    gpu = f", GPU {info['gpu']}" if "gpu" in info else ""
    isa = ", AMX-BF16" if info["amx_bf16"] else ""
    return (f"{info['cpu']} ({info['logical_cpus']} logical CPUs, {info['cpu_capability']}{isa}){gpu}; torch "
            f"{info['torch']}, diffusers {info['diffusers']}; load average {info['load_avg_at_start']:.1f} at start")


def command_line() -> str:
    script = Path(sys.argv[0]).resolve()
    shown = script.relative_to(ROOT) if script.is_relative_to(ROOT) else script
    return " ".join([".venv/bin/python", str(shown), *sys.argv[1:]])


# ---------------------------------------------------------------------------------------- inputs

def synthetic_obs(cfg, batch: int = 1, seed: int = 0) -> dict[str, Any]:
    """One valid observation batch for ``cfg``: uint8 RGB, metric depth with a few holes, proprio, text."""
    rng = np.random.default_rng(seed)
    pc = cfg.policy
    h, w = pc.image_size
    obs: dict[str, Any] = {
        "rgb": {c: torch.from_numpy(rng.integers(0, 256, (batch, 3, h, w), dtype=np.uint8)) for c in pc.cameras},
        "proprio": torch.from_numpy(rng.uniform(-1, 1, (batch, pc.proprio_dim)).astype(np.float32)),
        "instruction": ["put the red cube in the bowl"] * batch,
    }
    if pc.with_depth:
        depth = {}
        for c in pc.cameras:
            d = rng.uniform(0.2, 2.0, (batch, h, w)).astype(np.float32)
            d[:, :2, :2] = 0.0
            depth[c] = torch.from_numpy(d)
        obs["depth"] = depth
    return obs


def build_policy(cfg, obs: dict[str, Any] | None = None):
    """A seeded random policy for ``cfg`` (depth codec fitted on ``obs``, or on a synthetic batch)."""
    from sawam import SAWAMPolicy
    from sawam.depth_fit import depth_codec_for

    codec = None
    if cfg.policy.with_depth:
        obs = obs or synthetic_obs(cfg, 2)
        codec = depth_codec_for(cfg, {c: obs["depth"][c].numpy() for c in cfg.policy.cameras})
    return SAWAMPolicy.build(cfg, codec=codec)


def latent_batch(policy, batch: int, seed: int = 0) -> dict[str, Any]:
    """A training batch carrying ``latents`` (what a latent cache serves) for ``policy``."""
    cfg, lay = policy.cfg, policy.layout
    g = torch.Generator().manual_seed(seed)
    c, h, w = policy.latent_frame_shape
    pc = cfg.policy
    return {"latents": torch.randn(batch, c, len(lay), h, w, generator=g),
            "proprio": torch.rand(batch, pc.proprio_dim, generator=g) * 2 - 1,
            "future_proprio": torch.rand(batch, pc.proprio_dim, generator=g) * 2 - 1,
            "actions": torch.rand(batch, pc.action_horizon, pc.action_dim, generator=g) * 2 - 1,
            "value": torch.rand(batch, generator=g) * 2 - 1,
            "instruction": ["put the red cube in the bowl"] * batch}


# ---------------------------------------------------------------------------------------- output

def ms(seconds: float) -> str:
    v = seconds * 1e3
    return f"{v:.1f}" if v >= 10 else f"{v:.2f}"


def table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)


def write_json(name: str, data: Any) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(data, indent=2, default=str) + "\n")
    return path


def update_markdown(key: str, body: str) -> Path:
    """Replace this script's results in BENCHMARKS.md: the text between ``<!-- results:KEY -->`` and
    ``<!-- /results:KEY -->`` (appended at the end of the file when the markers are missing)."""
    begin, end = f"<!-- results:{key} -->", f"<!-- /results:{key} -->"
    text = BENCHMARKS_MD.read_text() if BENCHMARKS_MD.exists() else "# Benchmarks\n"
    block = f"{begin}\n{body.strip()}\n{end}"
    if begin in text and end in text:
        a, b = text.index(begin), text.index(end) + len(end)
        text = text[:a] + block + text[b:]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    BENCHMARKS_MD.write_text(text)
    return BENCHMARKS_MD
