"""Training checkpoints that lose nothing: safetensors + JSON, atomic, verified, keep-last-k.

    <run>/checkpoints/step-00001000/
        model.safetensors       the trainable weights (full, unsharded)
        optimizer.safetensors   every optimizer state tensor, keyed "state/<param index>/<name>"
        trainer.json            step, optimizer hyper-parameters and scalar state, RNG states,
                                data-loader position, anything else the loop needs, and the
                                sha256 of both safetensors files (written last)

A checkpoint directory appears whole (written to a temporary directory, then renamed). On resume
each candidate is verified (manifest present and parseable, both files present, checksums match);
a corrupt or partial one is refused with a message naming what is wrong, and the previous one is used.
"""
from __future__ import annotations

import hashlib
import random
import shutil
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..io import atomic_dir, read_json, read_safetensors, write_json, write_safetensors

FORMAT = "sawam.train_checkpoint"
VERSION = 1
PREFIX = "step-"


class CheckpointError(ValueError):
    """A checkpoint that cannot be trusted (partial, corrupt, or from another format)."""


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _flatten_optimizer(state: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors, scalars = {}, {}
    for idx, entry in state["state"].items():
        for name, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state/{idx}/{name}"] = value
            else:
                scalars[f"{idx}/{name}"] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]) -> dict[str, Any]:
    def param_key(idx: str) -> int | str:  # plain optimizers key by index, full distributed state dicts by name
        return int(idx) if idx.isdigit() else idx

    state: dict[int | str, dict[str, Any]] = {}
    for key, value in tensors.items():
        _, idx, name = key.split("/", 2)
        state.setdefault(param_key(idx), {})[name] = value
    for key, value in meta["scalars"].items():
        idx, name = key.split("/", 1)
        state.setdefault(param_key(idx), {})[name] = value
    groups = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()} for g in meta["param_groups"]]
    return {"state": state, "param_groups": groups}


def rng_state() -> dict[str, Any]:
    """Python, numpy and torch (CPU, and CUDA when present) generator states, JSON-able."""
    np_state = np.random.get_state()
    out = {"python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
           "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
           "torch": torch.get_rng_state().tolist()}
    if torch.cuda.is_available():
        out["cuda"] = [s.tolist() for s in torch.cuda.get_rng_state_all()]
    return out


def set_rng_state(state: Mapping[str, Any]) -> None:
    v, internal, gauss = state["python"]
    random.setstate((v, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.tensor(s, dtype=torch.uint8) for s in state["cuda"]])


def checkpoint_dir(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"{PREFIX}{step:08d}"


def save_checkpoint(run_dir: str | Path, step: int, model_state: Mapping[str, torch.Tensor],
                    optimizer_state: Mapping[str, Any], trainer_state: Mapping[str, Any], keep_last: int = 3) -> Path:
    """Write one checkpoint atomically and prune all but the newest ``keep_last``."""
    path = checkpoint_dir(run_dir, step)
    opt_tensors, opt_meta = _flatten_optimizer(optimizer_state)
    with atomic_dir(path) as tmp:
        write_safetensors(tmp / "model.safetensors", model_state)
        write_safetensors(tmp / "optimizer.safetensors", opt_tensors)
        files = {name: _sha256(tmp / name) for name in ("model.safetensors", "optimizer.safetensors")}
        write_json(tmp / "trainer.json", {"format": FORMAT, "version": VERSION, "step": int(step), "files": files,
                                          "optimizer": opt_meta, "trainer": dict(trainer_state)})
    for old in list_checkpoints(run_dir)[:-keep_last]:
        shutil.rmtree(old, ignore_errors=True)
    return path


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Checkpoint folders by step, oldest first (temporary and stale folders excluded)."""
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX) and p.name[len(PREFIX):].isdigit())


def verify_checkpoint(path: str | Path) -> dict[str, Any]:
    """The parsed manifest of a complete, uncorrupted checkpoint; else :class:`CheckpointError`."""
    path = Path(path)
    manifest_path = path / "trainer.json"
    if not manifest_path.is_file():
        raise CheckpointError(f"{path}: incomplete checkpoint (no trainer.json)")
    try:
        manifest = read_json(manifest_path)
    except ValueError as e:
        raise CheckpointError(f"{manifest_path}: unreadable ({e})") from e
    if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise CheckpointError(f"{manifest_path}: not a sawam v{VERSION} training checkpoint")
    for name, digest in manifest["files"].items():
        f = path / name
        if not f.is_file():
            raise CheckpointError(f"{path}: {name} is missing")
        if _sha256(f) != digest:
            raise CheckpointError(f"{f}: checksum mismatch (corrupt or partially written)")
    return manifest


def latest_checkpoint(run_dir: str | Path) -> tuple[Path, dict[str, Any]] | None:
    """Newest checkpoint that verifies; corrupt ones are skipped with a warning naming them."""
    for path in reversed(list_checkpoints(run_dir)):
        try:
            return path, verify_checkpoint(path)
        except CheckpointError as e:
            warnings.warn(f"refusing checkpoint: {e}; falling back to the previous one", stacklevel=2)
    return None


def load_checkpoint(path: str | Path, manifest: Mapping[str, Any] | None = None
                    ) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """``(model_state, optimizer_state, trainer_state)`` of a verified checkpoint."""
    path = Path(path)
    manifest = manifest or verify_checkpoint(path)
    model_state = read_safetensors(path / "model.safetensors")
    optimizer_state = _unflatten_optimizer(read_safetensors(path / "optimizer.safetensors"), manifest["optimizer"])
    return model_state, optimizer_state, dict(manifest["trainer"])
