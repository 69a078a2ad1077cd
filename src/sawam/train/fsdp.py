"""FSDP2 for the 2B presets: per-block sharding in bf16 with float32 master weights, and sharded checkpoints.

Wrapping (:func:`shard`): ``fully_shard`` on each unit the policy names (``sawam.protocols.Trainable``:
``fsdp_units()``; for :class:`~sawam.policy.SAWAMPolicy` every DiT transformer block, then the DiT itself, its
patch and time embeddings and output head); nothing here knows what the units are. Each rank stores a 1/W slice of every parameter in float32:
the master weights AdamW updates, whose state is sharded and float32 too. A ``MixedPrecisionPolicy``
all-gathers the parameters in ``param_dtype`` (bf16) for the forward and backward of each block and
reduce-scatters the gradients in ``reduce_dtype`` (float32); the DiT's output is cast back to float32, so
the preconditioning and the loss are float32. Activation checkpointing is diffusers' per-block recompute
(``train.grad_checkpointing``), which runs inside each block's FSDP unit. Once sharded, the policy routes its
forward (``Trainable.sharded_forward``): SAWAMPolicy's DiT runs sawam's fused forward through per-module
methods registered with FSDP (``fast_dit.install_module_calls``: each block's part is a forward method of that
block, so its unit is all-gathered, resharded and reduce-scattered around it); ``train.compile=on`` then
compiles each block's part (``Trainable.compile_sharded``). Gradient accumulation
turns FSDP's gradient sync off on all but the last micro-step (``distributed.no_sync``:
``set_requires_gradient_sync``), which keeps each rank's unsharded float32 gradients until that step.

A sharded checkpoint (rank ``R`` writes ``shard-0000{R+1}-...``)::

    checkpoints/step-XXXXXXXX/
        shard-00001-model-00001-of-00001.safetensors   rank 0's slices of the weights ("model.<name>") and
        shard-00002-model-00001-of-00001.safetensors   of the AdamW state ("optim.<name>.<exp_avg|...>"),
        ...                                            each with its offsets in the safetensors header
        trainer.json   as a full checkpoint's (sawam.train.checkpoint): step, trainer state, the SHA-256
                       of every shard, the optimizer's param groups (by parameter name) and non-tensor
                       state; plus "sharded": the world size that wrote it

It is written by ``torch.distributed.checkpoint`` (DCP) with its safetensors writer (no pickle) into a
temporary folder that is renamed into place once every rank has written and rank 0 has hashed the
shards, and is read back by DCP under any world size: a single process reassembles full tensors.
"""
from __future__ import annotations

import warnings
from collections.abc import Mapping
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

import torch
import torch.distributed as tdist
import torch.distributed.checkpoint as dcp
from torch import nn
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_state_dict,
    set_model_state_dict,
    set_state_dict,
)
from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard
from torch.distributed.tensor import DTensor, distribute_tensor

from ..io import atomic_dir, write_json
from ..models.backbone import on_meta
from ..protocols import Trainable
from . import checkpoint as ckpt

DTYPES = {"bfloat16": torch.bfloat16, "float32": torch.float32}
SHARD_SUFFIX = ".safetensors"


def _dtype(name: str, field: str) -> torch.dtype:
    if name not in DTYPES:
        raise ValueError(f"train.{field} must be one of {sorted(DTYPES)}, got {name!r}")
    return DTYPES[name]


def shard(trainable: Trainable, param_dtype: str = "bfloat16", reduce_dtype: str = "float32",
          device: torch.device | str = "cpu") -> nn.Module:
    """``fully_shard`` each of ``trainable.fsdp_units()`` in order (in place) and return its trainable module.

    Every parameter of the trainable module must lie in a unit. Needs an initialised process group. The last
    unit's outputs are float32 whatever ``param_dtype`` is. Then ``trainable.sharded_forward()`` routes its
    forward through what FSDP gathers around, and a module built on ``meta`` (rank-0 loading) gets its shards
    allocated on ``device`` and filled from rank 0's weights (``take_deferred_weights``, :func:`load_from_rank0`).
    """
    module, units = trainable.trainable_module(), list(trainable.fsdp_units())
    prefixes = _unit_prefixes(module, units)
    outside = [n for n, _ in module.named_parameters() if not any(n.startswith(p) for p in prefixes)]
    if outside:
        raise ValueError(f"FSDP shards the units of {type(trainable).__name__}.fsdp_units() only; its trainable "
                         f"module {type(module).__name__} has parameters outside them: {outside[:5]}")
    param, reduce = _dtype(param_dtype, "fsdp_param_dtype"), _dtype(reduce_dtype, "fsdp_reduce_dtype")
    for unit in units[:-1]:
        fully_shard(unit, mp_policy=MixedPrecisionPolicy(param_dtype=param, reduce_dtype=reduce))
    fully_shard(units[-1], mp_policy=MixedPrecisionPolicy(param_dtype=param, reduce_dtype=reduce,
                                                          output_dtype=torch.float32))
    trainable.sharded_forward()
    if on_meta(module):
        load_from_rank0(module, units, trainable.take_deferred_weights(), device)
    return module


# ---------------------------------------------------------------------------------------------- rank-0 loading
def _unit_prefixes(module: nn.Module, units: list[nn.Module]) -> list[str]:
    """Each unit's key prefix in ``module``'s state dict (``""`` for ``module`` itself)."""
    names = {id(m): n for n, m in module.named_modules()}
    missing = [type(u).__name__ for u in units if id(u) not in names]
    if missing:
        raise ValueError(f"FSDP units {missing} are not submodules of {type(module).__name__}")
    return [f"{names[id(u)]}." if names[id(u)] else "" for u in units]


def load_from_rank0(module: nn.Module, units: list[nn.Module], tensors: Mapping[str, torch.Tensor] | None,
                    device: torch.device | str) -> None:
    """Allocate a sharded module's (built on ``meta``) shards on ``device`` and fill them with rank 0's full
    ``tensors`` (keyed as ``module``'s state dict; None on the other ranks), broadcast unit by unit
    (``set_model_state_dict`` with ``broadcast_from_rank0``): rank 0 reads one unit's tensors at a time (a key
    belongs to the innermost unit whose prefix it has) and every rank keeps only its slices, cast into the
    float32 shards, so no rank ever holds the full model. Collective."""
    rank = tdist.get_rank() if _distributed() else 0
    if rank == 0 and tensors is None:
        raise ValueError("rank-0 loading: rank 0 has no weights for the module built on the meta device")
    module.to_empty(device=device)
    options = StateDictOptions(full_state_dict=True, broadcast_from_rank0=True, strict=False)
    prefixes = _unit_prefixes(module, units)
    for unit, prefix in zip(units, prefixes):
        part: dict[str, torch.Tensor] = {}
        if rank == 0:
            inner = [q for q in prefixes if q != prefix and q.startswith(prefix)]  # deeper units' keys are theirs
            names = [k for k in tensors if k.startswith(prefix) and not any(k.startswith(q) for q in inner)]
            part = {k[len(prefix):]: tensors[k] for k in names}
        set_model_state_dict(unit, part, options=options)


def full_model_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The unsharded float32 weights on rank 0's CPU (``{}`` on the other ranks); collective."""
    return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def is_sharded(manifest: Mapping[str, Any]) -> bool:
    """Whether a verified checkpoint's manifest describes a sharded checkpoint."""
    return "sharded" in manifest


# ---------------------------------------------------------------------------------------------- helpers
def _distributed() -> bool:
    return tdist.is_available() and tdist.is_initialized()


@contextmanager
def _single_process_ok():
    """DCP warns whenever it runs without a process group; a single process is intended here."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is (disabled, )?unavailable or uninitialized")
        yield


def _rank_world() -> tuple[int, int]:
    return (tdist.get_rank(), tdist.get_world_size()) if _distributed() else (0, 1)


def _from_rank0(value: Any) -> Any:
    if not _distributed():
        return value
    box = [value]
    tdist.broadcast_object_list(box, src=0)
    return box[0]


def _shard_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(SHARD_SUFFIX))


def _digests(folder: Path) -> dict[str, str]:
    """SHA-256 of every shard in ``folder``, each rank hashing a share of them; collective."""
    rank, world = _rank_world()
    mine = {}
    for name in _shard_files(folder)[rank::world]:
        mine[name] = ckpt.sha256_file(folder / name)
    if not _distributed():
        return mine
    shares: list[dict[str, str]] = [{} for _ in range(world)]
    tdist.all_gather_object(shares, mine)
    return {k: v for share in shares for k, v in sorted(share.items())}


def _split_optimizer(optim_state: Mapping[str, Any]) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, Any]]:
    """``get_state_dict``'s optimizer state -> (tensors per parameter name, {"param_groups", "scalars"})."""
    tensors = {fqn: {k: v for k, v in st.items() if isinstance(v, torch.Tensor)} for fqn, st in
               optim_state["state"].items()}
    scalars = {f"{fqn}/{k}": v for fqn, st in optim_state["state"].items() for k, v in st.items()
               if not isinstance(v, torch.Tensor)}
    return tensors, {"param_groups": [dict(g) for g in optim_state["param_groups"]], "scalars": scalars}


def _join_optimizer(tensors: Mapping[str, Mapping[str, torch.Tensor]], meta: Mapping[str, Any]) -> dict[str, Any]:
    state = {fqn: dict(st) for fqn, st in tensors.items()}
    for key, value in meta["scalars"].items():
        fqn, name = key.rsplit("/", 1)
        state.setdefault(fqn, {})[name] = value
    groups = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()} for g in meta["param_groups"]]
    return {"state": state, "param_groups": groups}


# ---------------------------------------------------------------------------------------------- save / load
def save_sharded(run_dir: str | Path, step: int, model: nn.Module, optimizer: torch.optim.Optimizer,
                 trainer_state: Mapping[str, Any], keep_last: int = 3) -> Path:
    """Write the sharded checkpoint of ``step`` (collective: every rank calls it) and prune old ones.

    An existing folder of that step is moved to ``<run>/aside/`` first, as for a full checkpoint.
    """
    run_dir = Path(run_dir)
    path = ckpt.checkpoint_dir(run_dir, step)
    rank, world = _rank_world()
    if rank == 0 and path.exists():
        ckpt.set_aside(run_dir, path, f"a new checkpoint of step {step} was saved in its place")
    model_state, optim_state = get_state_dict(model, optimizer)
    tensors, optim_meta = _split_optimizer(optim_state)
    with (atomic_dir(path) if rank == 0 else nullcontext()) as tmp:
        tmp = Path(_from_rank0(str(tmp) if rank == 0 else None))
        with _single_process_ok():
            dcp.save({"model": model_state, "optim": tensors},
                     storage_writer=dcp.HuggingFaceStorageWriter(str(tmp), save_distributed=True),
                     no_dist=not _distributed())
        files = _digests(tmp)
        if rank == 0:
            write_json(tmp / "trainer.json", {
                "format": ckpt.FORMAT, "version": ckpt.VERSION, "step": int(step), "files": files,
                "optimizer": optim_meta, "trainer": dict(trainer_state), "sharded": {"world": world}})
    if _distributed():
        tdist.barrier()  # the folder is in place before anyone goes on
    if rank == 0:
        ckpt.prune_checkpoints(run_dir, step, keep_last)
    return path


def _flat_keys(target: Mapping[str, Mapping[str, Any]]) -> dict[str, tuple[int, ...]]:
    """DCP's flattened names (``model.<name>``, ``optim.<name>.<state>``) -> global shapes."""
    out = {f"model.{k}": tuple(v.shape) for k, v in target["model"].items()}
    out.update({f"optim.{fqn}.{k}": tuple(v.shape) for fqn, st in target["optim"].items() for k, v in st.items()})
    return out


def _check_against(path: Path, manifest: Mapping[str, Any], reader, target: Mapping[str, Any]) -> None:
    """Refuse a sharded checkpoint whose shards or tensors do not match what is being loaded, naming them."""
    listed = sorted(n for n in manifest["files"] if n.endswith(SHARD_SUFFIX))
    present = _shard_files(path)
    if listed != present or not listed:
        raise ckpt.CheckpointError(f"{path}: shards on disk {present} differ from trainer.json's files {listed}")
    saved = {k: tuple(m.size) for k, m in reader.read_metadata().state_dict_metadata.items()}
    want = _flat_keys(target)
    problems = [f"{what}: {names[:10]}" for what, names in (
        ("missing from the checkpoint", sorted(set(want) - set(saved))),
        ("not in the model/optimizer", sorted(set(saved) - set(want))),
        ("shape mismatch (checkpoint vs model)",
         [f"{k} {saved[k]} vs {want[k]}" for k in sorted(set(saved) & set(want)) if saved[k] != want[k]])) if names]
    if problems:
        raise ckpt.CheckpointError(f"{path}: does not match the model being trained: " + "; ".join(problems))


def _allocate_extra_state(tensors: dict[str, dict[str, torch.Tensor]], saved: Mapping[str, Any],
                          like: str = "exp_avg") -> None:
    """Per-parameter optimizer state the checkpoint holds beyond what a fresh optimizer allocates (the weight
    average, ``sawam.train.ema``), allocated like the parameter's AdamW first moment (same shape, dtype and
    sharding), so DCP can load into it. Entries of another shape are left for the check to refuse."""
    for key, meta in saved.items():
        if not key.startswith("optim."):
            continue
        fqn, name = key[len("optim."):].rsplit(".", 1)
        state = tensors.get(fqn)
        if state is None or name in state or like not in state or tuple(meta.size) != tuple(state[like].shape):
            continue
        state[name] = torch.empty_like(state[like])


def shard_full_state(optimizer: torch.optim.Optimizer) -> None:
    """After a full (unsharded) optimizer state was loaded into sharded parameters: every per-parameter entry that
    came in whole (``set_state_dict`` shards AdamW's moments but not the weight average) is sharded like its
    parameter, so the update never mixes a full tensor with a DTensor."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            if not isinstance(p, DTensor):
                continue
            state = optimizer.state.get(p, {})
            for name, value in list(state.items()):
                if isinstance(value, torch.Tensor) and not isinstance(value, DTensor) and value.shape == p.shape:
                    state[name] = distribute_tensor(value.to(p.to_local().device), p.device_mesh, p.placements)


def load_sharded(path: str | Path, manifest: Mapping[str, Any], model: nn.Module,
                 optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore a verified sharded checkpoint into ``model`` and ``optimizer`` (sharded or not: any world size,
    one process included; collective when distributed). Returns the manifest's trainer state."""
    path = Path(path)
    model_state, optim_state = get_state_dict(model, optimizer)  # allocates AdamW state when still empty
    tensors, _ = _split_optimizer(optim_state)
    reader = dcp.HuggingFaceStorageReader(str(path))
    _allocate_extra_state(tensors, reader.read_metadata().state_dict_metadata)
    target = {"model": model_state, "optim": tensors}
    _check_against(path, manifest, reader, target)
    with _single_process_ok():
        dcp.load(target, storage_reader=reader, no_dist=not _distributed())
    set_state_dict(model, optimizer, model_state_dict=model_state,
                   optim_state_dict=_join_optimizer(tensors, manifest["optimizer"]))
    return dict(manifest["trainer"])


def read_sharded(path: str | Path) -> dict[str, torch.Tensor]:
    """Every tensor of a sharded checkpoint reassembled whole on the CPU, by DCP name (``model.<name>``,
    ``optim.<name>.<exp_avg|exp_avg_sq|step>``); in one process, for inspection or export."""
    reader = dcp.HuggingFaceStorageReader(str(path))
    meta = reader.read_metadata().state_dict_metadata
    out = {k: torch.empty(tuple(m.size), dtype=m.properties.dtype) for k, m in meta.items()}
    with _single_process_ok():
        dcp.load(out, storage_reader=reader, no_dist=True)
    return out
