"""Training checkpoints that lose nothing: safetensors + JSON, atomic, verified, keep-last-k.

    <run>/checkpoints/step-00001000/
        model.safetensors       the trainable weights (full, unsharded)
        optimizer.safetensors   every optimizer state tensor, keyed "state/<param index>/<name>"
        trainer.json            step, optimizer hyper-parameters and scalar state, RNG states,
                                data-loader position, anything else the loop needs, and the
                                sha256 of both safetensors files (written last)
    <run>/aside/step-00000900/  a checkpoint that failed verification, moved here with why.txt

A checkpoint directory appears whole (written to a temporary directory, then renamed). On resume
each candidate is verified: the manifest is a JSON object with every required key of the right type,
its step matches the folder, it lists both safetensors files with a sha256 each, both are present and
match. :func:`find_resume_point` returns the newest checkpoint that verifies and every newer one it
refused with the reason; the caller moves those aside (:func:`set_aside`, never deleted) or, when none
verifies, refuses to resume (:class:`ResumeRefused`) rather than starting over. Keep-last-k counts only
checkpoints at or before the step just saved, so a refused or stale newer one never pushes a new one out.
"""
from __future__ import annotations

import hashlib
import os
import random
import re
import shutil
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..io import atomic_dir, fsync_dir, read_json, read_safetensors, write_json, write_safetensors

FORMAT = "sawam.train_checkpoint"
VERSION = 1
PREFIX = "step-"
FILES = ("model.safetensors", "optimizer.safetensors")
ASIDE = "aside"  # <run>/aside/: refused checkpoints and the outputs a restart replaced, never deleted
_SHA256 = re.compile(r"[0-9a-f]{64}")
_RNG_LENGTHS = {"python": 3, "numpy": 5}


class CheckpointError(ValueError):
    """A checkpoint that cannot be trusted (partial, corrupt, or from another format)."""


def sha256_file(path: Path) -> str:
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
    """This process's Python, numpy and torch CPU generator states and, with CUDA, its own GPU's (the current
    device, ``cuda:LOCAL_RANK``; not every visible GPU's), JSON-able. Training draws nothing from the CUDA
    generator (noise comes from CPU generators seeded per sample), so that state is restored as a courtesy."""
    np_state = np.random.get_state()
    out = {"python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
           "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
           "torch": torch.get_rng_state().tolist()}
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state().tolist()
    return out


def own_cuda_state(saved: Any, device_index: int) -> list[int] | None:
    """The saved CUDA generator state of GPU ``device_index``: ``saved`` itself (one GPU's bytes, what
    :func:`rng_state` writes), or from an older checkpoint's list of every visible GPU's, entry ``device_index``;
    None when that list has no such entry (a run saved with fewer GPUs than this index)."""
    if not saved or not isinstance(saved[0], list):
        return list(saved) if saved else None
    return saved[device_index] if device_index < len(saved) else None


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore :func:`rng_state`'s states; the CUDA one only into this process's own GPU, whatever number of
    GPUs the run was saved with (a state saved for another GPU count is not an error)."""
    v, internal, gauss = state["python"]
    random.setstate((v, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    if "cuda" in state and torch.cuda.is_available():
        own = own_cuda_state(state["cuda"], torch.cuda.current_device())
        if own is not None:
            torch.cuda.set_rng_state(torch.tensor(own, dtype=torch.uint8))


def checkpoint_dir(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"{PREFIX}{step:08d}"


def save_checkpoint(run_dir: str | Path, step: int, model_state: Mapping[str, torch.Tensor],
                    optimizer_state: Mapping[str, Any], trainer_state: Mapping[str, Any], keep_last: int = 3) -> Path:
    """Write one checkpoint atomically and prune all but the newest ``keep_last`` of those at or before
    ``step`` (newer ones, from a timeline a resume abandoned, are never counted nor deleted here)."""
    path = checkpoint_dir(run_dir, step)
    opt_tensors, opt_meta = _flatten_optimizer(optimizer_state)
    if path.exists():  # never replaced silently: the user may want the old one
        set_aside(run_dir, path, f"a new checkpoint of step {step} was saved in its place")
    with atomic_dir(path) as tmp:
        write_safetensors(tmp / "model.safetensors", model_state)
        write_safetensors(tmp / "optimizer.safetensors", opt_tensors)
        files = {name: sha256_file(tmp / name) for name in FILES}
        write_json(tmp / "trainer.json", {"format": FORMAT, "version": VERSION, "step": int(step), "files": files,
                                          "optimizer": opt_meta, "trainer": dict(trainer_state)})
    prune_checkpoints(run_dir, step, keep_last)
    return path


def prune_checkpoints(run_dir: str | Path, step: int, keep_last: int) -> None:
    """Keep-last-k among the checkpoints at or before ``step``: newer ones (a timeline a resume abandoned) are
    neither counted nor deleted. Full and sharded checkpoints share this rule."""
    for old in [p for p in list_checkpoints(run_dir) if step_of(p) <= step][:-keep_last]:
        shutil.rmtree(old, ignore_errors=True)


def step_of(path: str | Path) -> int:
    """The step a ``step-XXXXXXXX`` checkpoint folder is named after."""
    return int(Path(path).name[len(PREFIX):])


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Checkpoint folders by step, oldest first (temporary and stale folders excluded)."""
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX) and p.name[len(PREFIX):].isdigit())


def _expect(ok: bool, where: Path, what: str) -> None:
    if not ok:
        raise CheckpointError(f"{where}: {what}")


def _type(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_rng(states: Any, where: Path) -> None:
    """``trainer.rng``: a non-empty list (one per rank) of :func:`rng_state` dicts."""
    _expect(isinstance(states, list) and len(states) > 0, where,
            f'"trainer.rng" must be a non-empty list (one RNG state per rank), got {_type(states)}')
    for i, st in enumerate(states):
        _expect(isinstance(st, dict) and {"python", "numpy", "torch"} <= st.keys(), where,
                f'"trainer.rng[{i}]" must hold "python", "numpy" and "torch" states')
        for key, n in _RNG_LENGTHS.items():
            _expect(isinstance(st[key], list) and len(st[key]) == n, where,
                    f'"trainer.rng[{i}].{key}" must be a list of {n}, got {_type(st[key])}')
        _expect(isinstance(st["torch"], list) and len(st["torch"]) > 0, where,
                f'"trainer.rng[{i}].torch" must be a non-empty list of bytes')


def _check_files(files: Any, where: Path, required: tuple[str, ...] = FILES) -> None:
    _expect(isinstance(files, dict), where, f'"files" must map file name -> sha256, got {_type(files)}')
    for name in required:
        _expect(name in files, where, f'"files" does not list {name} (every saved file needs its checksum)')
    for name, digest in files.items():
        _expect(isinstance(name, str) and name not in ("", ".", "..") and "/" not in name and "\\" not in name,
                where, f'"files" names {name!r}, not a plain file name')
        _expect(isinstance(digest, str) and bool(_SHA256.fullmatch(digest)), where,
                f'"files.{name}" must be a sha256 hex digest, got {digest!r}')


def _check_manifest(manifest: Any, path: Path, required: Mapping[str, type]) -> None:
    """Structure of a parsed trainer.json; ``required``: keys of ``manifest["trainer"]`` -> type."""
    where = path / "trainer.json"
    _expect(isinstance(manifest, dict), where, f"expected a JSON object, got {_type(manifest)}")
    _expect(manifest.get("format") == FORMAT and manifest.get("version") == VERSION, where,
            f"not a sawam v{VERSION} training checkpoint (format {manifest.get('format')!r}, "
            f"version {manifest.get('version')!r})")
    missing = [k for k in ("step", "files", "optimizer", "trainer") if k not in manifest]
    _expect(not missing, where, f"missing key(s) {missing}")
    _expect(_is_int(manifest["step"]), where, f'"step" must be an integer, got {_type(manifest["step"])}')
    if path.name.startswith(PREFIX) and path.name[len(PREFIX):].isdigit():
        _expect(manifest["step"] == step_of(path), where, f'"step" is {manifest["step"]}, the folder says {step_of(path)}')
    _check_files(manifest["files"], where, () if "sharded" in manifest else FILES)  # shards: sawam.train.fsdp
    opt = manifest["optimizer"]
    _expect(isinstance(opt, dict) and isinstance(opt.get("param_groups"), list) and isinstance(opt.get("scalars"), dict)
            and all(isinstance(g, dict) for g in opt["param_groups"]), where,
            '"optimizer" must hold a "param_groups" list of objects and a "scalars" object')
    trainer = manifest["trainer"]
    _expect(isinstance(trainer, dict), where, f'"trainer" must be an object, got {_type(trainer)}')
    for key, typ in required.items():
        _expect(key in trainer, where, f'"trainer" has no "{key}"')
        ok = _is_int(trainer[key]) if typ is int else isinstance(trainer[key], typ)
        _expect(ok, where, f'"trainer.{key}" must be {typ.__name__}, got {_type(trainer[key])}')
    if "step" in trainer:
        _expect(trainer["step"] == manifest["step"], where,
                f'"trainer.step" is {trainer["step"]!r}, "step" is {manifest["step"]}')
    if "rng" in trainer:
        _check_rng(trainer["rng"], where)


def verify_checkpoint(path: str | Path, required: Mapping[str, type] | None = None) -> dict[str, Any]:
    """The parsed manifest of a complete, uncorrupted checkpoint; else :class:`CheckpointError` naming the
    file and what is wrong. ``required``: keys ``manifest["trainer"]`` must hold, with their types."""
    path = Path(path)
    manifest_path = path / "trainer.json"
    if not manifest_path.is_file():
        raise CheckpointError(f"{path}: incomplete checkpoint (no trainer.json)")
    try:
        manifest = read_json(manifest_path)
    except ValueError as e:
        raise CheckpointError(f"{manifest_path}: unreadable ({e})") from e
    _check_manifest(manifest, path, required or {})
    for name, digest in manifest["files"].items():
        f = path / name
        if not f.is_file():
            raise CheckpointError(f"{path}: {name} is missing")
        if sha256_file(f) != digest:
            raise CheckpointError(f"{f}: checksum mismatch (corrupt or partially written)")
    return manifest


def latest_checkpoint(run_dir: str | Path, required: Mapping[str, type] | None = None
                      ) -> tuple[Path, dict[str, Any]] | None:
    """Newest checkpoint that verifies; corrupt ones are skipped with a warning naming them (and left in
    place: :func:`find_resume_point` is what a resume uses)."""
    point = find_resume_point(run_dir, required)
    for refusal in point.refused:
        warnings.warn(f"refusing checkpoint: {refusal.reason}; falling back to the previous one", stacklevel=2)
    return point.found


@dataclass(frozen=True)
class Refusal:
    """A checkpoint that failed verification and why."""

    path: Path
    reason: str


@dataclass(frozen=True)
class ResumePoint:
    """``found``: the newest verified checkpoint ``(path, manifest)`` or None; ``refused``: every newer one
    that failed verification, newest first (all of them when ``found`` is None)."""

    found: tuple[Path, dict[str, Any]] | None
    refused: tuple[Refusal, ...]

    @property
    def step(self) -> int:
        return int(self.found[1]["step"]) if self.found else 0


class ResumeRefused(CheckpointError):
    """The run has no checkpoint that verifies: resuming would silently start over, so it is refused."""


def find_resume_point(run_dir: str | Path, required: Mapping[str, type] | None = None) -> ResumePoint:
    """Verify the run's checkpoints newest first, down to the first that verifies (read-only)."""
    refused = []
    for path in reversed(list_checkpoints(run_dir)):
        try:
            return ResumePoint((path, verify_checkpoint(path, required)), tuple(refused))
        except CheckpointError as e:
            refused.append(Refusal(path, str(e)))
    return ResumePoint(None, tuple(refused))


def require_resume_point(run_dir: str | Path, required: Mapping[str, type] | None = None,
                         hint: str = "") -> ResumePoint:
    """:func:`find_resume_point`, or :class:`ResumeRefused` listing every checkpoint refused and why (or
    saying there is none) when nothing verifies. Changes nothing on disk."""
    point = find_resume_point(run_dir, required)
    if point.found is None:
        raise resume_refused(run_dir, point, hint)
    return point


def resume_refused(run_dir: str | Path, point: ResumePoint, hint: str = "") -> ResumeRefused:
    """The error for a run with no checkpoint that verifies: every one refused and why, or that there is none."""
    run_dir = Path(run_dir)
    if point.refused:
        lines = "\n".join(f"  {r.path.name}: {r.reason}" for r in point.refused)
        what = f"none of its {len(point.refused)} checkpoint(s) verifies, so nothing was changed:\n{lines}"
    else:
        what = f"it has no checkpoint ({run_dir / 'checkpoints'} is missing or empty), so nothing was changed"
    return ResumeRefused(f"cannot resume {run_dir}: {what}" + (f"\n{hint}" if hint else ""))


def free_aside_path(run_dir: str | Path, name: str) -> Path:
    """``<run>/aside/<name>``, or ``<name>.2``, ``<name>.3`` ... when taken (``aside/`` is created)."""
    folder = Path(run_dir) / ASIDE
    folder.mkdir(parents=True, exist_ok=True)
    dest, n = folder / name, 1
    while dest.exists():
        n += 1
        dest = folder / f"{name}.{n}"
    return dest


def set_aside(run_dir: str | Path, item: str | Path, reason: str) -> Path:
    """Move ``item`` (a refused checkpoint, or any run output being replaced) into ``<run>/aside/`` under a
    free name, with ``why.txt`` beside its contents (folders) or ``<name>.why.txt`` (files). Returns the new
    path. Nothing is deleted: the user decides."""
    item = Path(item)
    dest = free_aside_path(run_dir, item.name)
    os.replace(item, dest)
    note = dest / "why.txt" if dest.is_dir() else dest.with_name(dest.name + ".why.txt")
    note.write_text(f"{item} was moved here: {reason}\n")
    fsync_dir(dest.parent)
    fsync_dir(item.parent)
    return dest


def load_checkpoint(path: str | Path, manifest: Mapping[str, Any] | None = None
                    ) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """``(model_state, optimizer_state, trainer_state)`` of a verified checkpoint."""
    path = Path(path)
    manifest = manifest or verify_checkpoint(path)
    model_state = read_safetensors(path / "model.safetensors")
    optimizer_state = _unflatten_optimizer(read_safetensors(path / "optimizer.safetensors"), manifest["optimizer"])
    return model_state, optimizer_state, dict(manifest["trainer"])
