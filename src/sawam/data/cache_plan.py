"""What a latent cache build will write, and how its latents are stored: shards, storage estimate, dtypes.

* Shards: ``shard_ranges(lengths, n)`` splits the episodes into ``n`` contiguous ranges of about equal step
  counts, a function of the episode lengths only, so every process (``--shard i/n``, or ``torchrun`` rank ``i``
  of ``n``: :func:`shard_from_env`) computes the same split and writes a disjoint slice.
* Storage: :class:`StoragePlan` is samples x draws x bytes per sample (one row of ``cache_row_shape()``) plus
  the float32 actions/proprio; :func:`check_disk` refuses a build past the free disk before anything is written.
* Dtypes: the names. Latents are stored as ``float16`` (the ``sawam cache`` default), ``float32`` or
  ``bfloat16``; the tokenizer encodes in ``float32`` or under ``bfloat16`` autocast. The conversions live in
  :mod:`sawam.data.cache_build`. Standard library only: the command line imports it to parse.
"""
from __future__ import annotations

import bisect
import itertools
import math
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..config import ENCODE_DTYPES

STORAGE_DTYPES = ("float16", "float32", "bfloat16")
ITEMSIZE = {"float16": 2, "float32": 4, "bfloat16": 2}
FLOAT16_MAX = 65504.0  # the largest finite float16


class NotEnoughDisk(RuntimeError):
    """The build needs more bytes than the disk under the cache folder has free."""


# ---------------------------------------------------------------------------------------------- shards
def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n``."""
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise ValueError(f"--shard must be I/N (e.g. 0/4), got {text!r}") from None
    if not 0 <= i < n:
        raise ValueError(f"--shard {text}: need 0 <= I < N")
    return i, n


def shard_from_env(environ: Mapping[str, str] = os.environ) -> tuple[int, int] | None:
    """``(RANK, WORLD_SIZE)`` under torchrun with more than one process, else None."""
    world = int(environ.get("WORLD_SIZE", "1"))
    return (int(environ.get("RANK", "0")), world) if world > 1 else None


def shard_ranges(lengths: Sequence[int], n: int) -> list[tuple[int, int]]:
    """``n`` contiguous, non-empty episode ranges ``[e0, e1)`` covering every episode, each cut at the episode
    boundary nearest to ``k/n`` of the total steps (so the shards hold about equal steps)."""
    e = len(lengths)
    if not 1 <= n <= e:
        raise ValueError(f"cannot split {e} episodes into {n} shards (need 1 <= shards <= episodes)")
    ends = list(itertools.accumulate(int(x) for x in lengths))
    cuts = [0]
    for k in range(1, n):
        target = ends[-1] * k / n
        j = bisect.bisect_left(ends, target)  # episode j is the first to end at or past the target
        best = j if j > 0 and target - ends[j - 1] <= ends[j] - target else j + 1  # the nearer cut
        cuts.append(min(max(best, cuts[-1] + 1), e - (n - k)))
    cuts.append(e)
    return list(zip(cuts[:-1], cuts[1:]))


# ---------------------------------------------------------------------------------------------- storage
def itemsize(name: str) -> int:
    """Bytes per stored latent value."""
    if name not in ITEMSIZE:
        raise ValueError(f"storage dtype must be one of {STORAGE_DTYPES}, got {name!r}")
    return ITEMSIZE[name]


@dataclass(frozen=True)
class StoragePlan:
    """Bytes a cache (or one shard of it) takes: ``steps`` samples x ``draws`` x one latent row of
    ``row_shape`` in ``storage_dtype``, plus ``vector_dims`` float32 values (actions + proprio) per step."""

    steps: int
    draws: int
    row_shape: tuple[int, ...]
    storage_dtype: str
    vector_dims: int = 0

    @property
    def bytes_per_sample(self) -> int:
        return math.prod(self.row_shape) * itemsize(self.storage_dtype)

    @property
    def latent_bytes(self) -> int:
        return self.steps * self.draws * self.bytes_per_sample

    @property
    def total_bytes(self) -> int:
        return self.latent_bytes + self.steps * self.vector_dims * 4

    def describe(self) -> str:
        return (f"{self.steps:,} samples x {self.draws} draws x {self.bytes_per_sample:,} B per sample "
                f"({self.storage_dtype}, row {list(self.row_shape)}) = {human_bytes(self.latent_bytes)} of latents, "
                f"{human_bytes(self.total_bytes)} in all")


def human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1000.0
    raise AssertionError("unreachable")


def check_disk(folder: str | Path, need: int, what: str) -> int:
    """Refuse (:class:`NotEnoughDisk`) when ``need`` bytes exceed the free space under ``folder`` (its
    nearest existing ancestor); returns the free bytes."""
    p = Path(folder).resolve()
    while not p.exists():
        p = p.parent
    free = int(shutil.disk_usage(p).free)
    if need > free:
        raise NotEnoughDisk(f"{what} needs {human_bytes(need)} but {p} has {human_bytes(free)} free; free space, "
                            "pick another --out, store float16 (--storage-dtype float16) or use fewer --draws")
    return free


__all__ = ["ENCODE_DTYPES", "FLOAT16_MAX", "ITEMSIZE", "STORAGE_DTYPES", "NotEnoughDisk", "StoragePlan",
           "check_disk", "human_bytes", "itemsize", "parse_shard", "shard_from_env", "shard_ranges"]
