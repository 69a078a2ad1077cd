"""torch.distributed plumbing for ``sawam train`` under torchrun (DDP, or FSDP for the 2B presets).

Single process when ``WORLD_SIZE`` is unset. Backend: NCCL on GPU, gloo on CPU. The global batch is
split evenly across ranks and accumulation steps, and every sample carries its own noise seed, so a
run on W ranks with global batch B follows the same trajectory as one process with batch B.

:class:`Parallel` is what the Trainer asks to wrap the trainable module and to save and restore it:
DDP with full (unsharded) checkpoints, or FSDP (``train.strategy = "fsdp"`` under torchrun) with sharded
ones (:mod:`sawam.train.fsdp`). Either restores either layout, in any world size.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as tdist
from torch import nn
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_state_dict,
    set_state_dict,
)
from torch.distributed.fsdp import FSDPModule
from torch.nn.parallel import DistributedDataParallel

from ..config import TrainConfig
from ..protocols import Trainable
from . import checkpoint as ckpt
from . import fsdp


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1


def resolve_device(requested: str | torch.device | None, local_rank: int, cuda_available: bool) -> torch.device:
    """The device of the process of ``local_rank``: ``requested`` without an index on CUDA (``--device cuda``)
    is ``cuda:LOCAL_RANK`` (one GPU per process, what ``torch.cuda.set_device`` needs); one with an index is
    kept; None is ``cuda:LOCAL_RANK`` when CUDA is available, else the CPU."""
    if requested is None:
        return torch.device("cuda", local_rank) if cuda_available else torch.device("cpu")
    dev = torch.device(requested)
    return torch.device("cuda", local_rank) if dev.type == "cuda" and dev.index is None else dev


def init_distributed(device: str | None = None) -> DistInfo:
    """Initialise the process group from torchrun's environment (no-op for a single process)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local, torch.cuda.is_available())
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not tdist.is_initialized():
        tdist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return DistInfo(rank, world, local, dev)


def wrap_model(trainable: Trainable, info: DistInfo, strategy: str, param_dtype: str = "bfloat16",
               reduce_dtype: str = "float32") -> nn.Module:
    """``trainable.trainable_module()`` under DDP, or sharded by FSDP (its ``fsdp_units``;
    :func:`sawam.train.fsdp.shard`); unchanged in a single process."""
    if not info.enabled:
        return trainable.trainable_module()
    if strategy == "fsdp":
        return fsdp.shard(trainable, param_dtype, reduce_dtype, device=info.device)
    ids = [info.device.index] if info.device.type == "cuda" else None
    return DistributedDataParallel(trainable.trainable_module(), device_ids=ids)


def no_sync(model: nn.Module, last_micro_step: bool):
    """Skip the gradient sync on all but the last accumulation micro-step: DDP's all-reduce (``no_sync``) or
    FSDP2's reduce-scatter (``set_requires_gradient_sync(False)`` on every FSDP unit in ``model``, back on
    when the context ends; the units keep their unsharded gradients until the last micro-step)."""
    if last_micro_step:
        return nullcontext()
    units = [m for m in model.modules() if isinstance(m, FSDPModule)]
    if units:
        return _gradient_sync_off(units)
    return model.no_sync() if hasattr(model, "no_sync") else nullcontext()


@contextmanager
def _gradient_sync_off(units: list[FSDPModule]):
    for unit in units:
        unit.set_requires_gradient_sync(False, recurse=False)
    try:
        yield
    finally:
        for unit in units:
            unit.set_requires_gradient_sync(True, recurse=False)


def _inner(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") else model


def full_state(model: nn.Module, optimizer: torch.optim.Optimizer, info: DistInfo) -> tuple[dict, dict]:
    """Unsharded CPU state dicts of the trainable module and its optimizer (collective when distributed)."""
    if not info.enabled:
        return model.state_dict(), optimizer.state_dict()
    return get_state_dict(_inner(model), optimizer, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def full_weights(model: nn.Module, info: DistInfo) -> dict[str, torch.Tensor]:
    """Unsharded copies of the trainable module's weights (collective when distributed; ``{}`` off rank 0 under
    FSDP): what it holds now, kept when its parameters change afterwards."""
    if not info.enabled:
        return {k: v.detach().clone() for k, v in model.state_dict().items()}
    return get_model_state_dict(_inner(model), options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def _by_name(optim_state: dict, model: nn.Module, optimizer: torch.optim.Optimizer) -> dict:
    """An optimizer state keyed by parameter index (``optimizer.state_dict()`` of a single process) re-keyed by
    parameter name, as ``set_state_dict`` needs; index i is the i-th parameter of ``optimizer``'s groups (the
    rule ``Optimizer.load_state_dict`` applies). A state already keyed by name is returned unchanged."""
    ids = [i for g in optim_state["param_groups"] for i in g["params"]]
    if not all(isinstance(i, int) for i in ids):
        return optim_state
    names = {id(p): n for n, p in _inner(model).named_parameters()}
    ours = [names[id(p)] for g in optimizer.param_groups for p in g["params"]]
    if len(ours) != len(ids):
        raise ValueError(f"the checkpoint's optimizer holds {len(ids)} parameters, this one {len(ours)}")
    name = dict(zip(ids, ours))
    return {"state": {name[i]: v for i, v in optim_state["state"].items()},
            "param_groups": [{**g, "params": [name[i] for i in g["params"]]} for g in optim_state["param_groups"]]}


def load_full_state(model: nn.Module, optimizer: torch.optim.Optimizer, model_state: dict, optim_state: dict,
                    info: DistInfo) -> None:
    """Load full (unsharded) state dicts; under DDP/FSDP ``optim_state`` may be keyed by index or by name."""
    if not info.enabled:
        model.load_state_dict(model_state)
        optimizer.load_state_dict(optim_state)
        return
    set_state_dict(_inner(model), optimizer, model_state_dict=model_state,
                   optim_state_dict=_by_name(optim_state, model, optimizer), options=StateDictOptions(full_state_dict=True))
    fsdp.shard_full_state(optimizer)  # the weight average, which set_state_dict leaves whole


@dataclass(frozen=True)
class Parallel:
    """How the Trainer wraps, checkpoints and restores the trainable module on this rank.

    ``sharded``: FSDP under torchrun (sharded checkpoints); otherwise DDP or a single process (full ones).
    """

    info: DistInfo
    strategy: str = "ddp"
    param_dtype: str = "bfloat16"
    reduce_dtype: str = "float32"

    @classmethod
    def from_config(cls, train: TrainConfig, info: DistInfo) -> "Parallel":
        return cls(info, train.strategy, train.fsdp_param_dtype, train.fsdp_reduce_dtype)

    @property
    def sharded(self) -> bool:
        return self.info.enabled and self.strategy == "fsdp"

    @property
    def rank0_loading(self) -> bool:
        """Whether the DiT is built on ``meta`` on every rank and filled from rank 0 when sharded (FSDP)."""
        return self.sharded

    def place(self, trainable: Trainable) -> None:
        """``trainable.place(device)``: everything on this rank's device; a module on ``meta`` (rank-0 loading)
        stays there until :meth:`wrap` shards it."""
        trainable.place(self.info.device)

    def wrap(self, trainable: Trainable) -> nn.Module:
        """The trainable module as this rank trains it (:func:`wrap_model`)."""
        return wrap_model(trainable, self.info, self.strategy, self.param_dtype, self.reduce_dtype)

    def save(self, run_dir: str | Path, step: int, model: nn.Module, optimizer: torch.optim.Optimizer,
             trainer_state: Mapping[str, Any], keep_last: int) -> tuple[Path, dict[str, torch.Tensor]]:
        """Write the checkpoint of ``step`` (collective); returns its folder and, on rank 0, the full model
        state (``{}`` on the other ranks under FSDP)."""
        if self.sharded:
            model_state = fsdp.full_model_state(model)
            return fsdp.save_sharded(run_dir, step, model, optimizer, trainer_state, keep_last), model_state
        model_state, optim_state = full_state(model, optimizer, self.info)
        path = ckpt.checkpoint_dir(run_dir, step)
        if self.info.is_main:
            path = ckpt.save_checkpoint(run_dir, step, model_state, optim_state, trainer_state, keep_last=keep_last)
        return path, model_state

    def load(self, path: str | Path, manifest: Mapping[str, Any], model: nn.Module,
             optimizer: torch.optim.Optimizer) -> dict[str, Any]:
        """Restore a verified checkpoint of either layout (collective); returns its trainer state."""
        if fsdp.is_sharded(manifest):
            return fsdp.load_sharded(path, manifest, _inner(model), optimizer)
        model_state, optim_state, state = ckpt.load_checkpoint(path, manifest)
        load_full_state(model, optimizer, model_state, optim_state, self.info)
        return state


def barrier(info: DistInfo) -> None:
    if info.enabled:
        tdist.barrier()


def all_mean(value: float, info: DistInfo) -> float:
    if not info.enabled:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=info.device if info.device.type == "cuda" else "cpu")
    tdist.all_reduce(t)
    return t.item() / info.world


def gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    """``obj`` of every rank, in rank order (``[obj]`` for a single process)."""
    if not info.enabled:
        return [obj]
    out: list[Any] = [None] * info.world
    tdist.all_gather_object(out, obj)
    return out


def shutdown(info: DistInfo) -> None:
    if info.enabled and tdist.is_initialized():
        tdist.destroy_process_group()
