"""Per-step segmentation masks kept beside a dataset (format ``sawam-masks-v1``; numpy only).

The dataset writers (LeRobot v3, HDF5) serialise ``Episode.meta`` as JSON, so ``T,H,W`` arrays cannot
travel in it; ``sawam collect --masks`` writes them beside the data instead, one file per episode:

    <dataset>/masks/episode_<index:06d>.npz      (HDF5 file ``x.hdf5``: ``x.hdf5.masks/episode_<index:06d>.npz``)
        labels.<camera>   T,H,W uint8   segmentation labels per step (0 = background)
        meta              ()  str JSON  {"format": "sawam-masks-v1", "labels": {"background": 0, "arm": 1,
                                         "gripper": 2, "target": 3}, "cameras": [...], "length": T, ...}

:func:`attach_masks` loads an episode's file into ``episode.meta``: ``"masks"[camera]`` = the union of robot,
gripper and target (``T,H,W`` uint8 0/1, the Table II mask read by :func:`sawam.analysis.worldmodel.episode_masks`),
``"target_masks"[camera]`` = the target object alone, ``"mask_labels"[camera]`` = the raw labels.
"""
from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "sawam-masks-v1"
MASKS_DIR = "masks"


def masks_root(dataset: str | os.PathLike) -> Path:
    """Folder of a dataset's mask files: ``<folder>/masks`` or ``<file>.masks``."""
    p = Path(dataset)
    return p / MASKS_DIR if p.is_dir() or not p.suffix else p.with_name(p.name + "." + MASKS_DIR)


def mask_file(dataset: str | os.PathLike, index: int) -> Path:
    return masks_root(dataset) / f"episode_{int(index):06d}.npz"


def write_episode_masks(dataset: str | os.PathLike, index: int, labels: Mapping[str, np.ndarray],
                        label_names: Mapping[str, int], **meta: Any) -> Path:
    """Write episode ``index``'s label maps (``{camera: T,H,W}`` uint8) atomically; returns the file."""
    arrays, length = {}, None
    for cam, lab in labels.items():
        a = np.asarray(lab)
        if a.ndim != 3 or a.dtype != np.uint8:
            raise ValueError(f"labels[{cam!r}] must be T,H,W uint8, got {a.shape} {a.dtype}")
        if length is not None and a.shape[0] != length:
            raise ValueError(f"labels[{cam!r}] has {a.shape[0]} steps, expected {length}")
        length = a.shape[0]
        arrays[f"labels.{cam}"] = a
    if not arrays:
        raise ValueError("no cameras to write masks for")
    path = mask_file(dataset, index)
    path.parent.mkdir(parents=True, exist_ok=True)
    info = {"format": FORMAT, "labels": dict(label_names), "cameras": list(labels), "length": length, **meta}
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(info)), **arrays)
    os.replace(tmp, path)
    return path


def read_episode_masks(dataset: str | os.PathLike, index: int) -> dict[str, Any] | None:
    """``{"labels": {cam: T,H,W uint8}, "masks": {cam: union}, "target_masks": {cam: target}, "meta": {...}}``,
    or None when the episode has no mask file."""
    path = mask_file(dataset, index)
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: not a {FORMAT} file (format {meta.get('format')!r})")
        labels = {k[len("labels."):]: z[k] for k in z.files if k.startswith("labels.")}
    target = int(meta["labels"]["target"])
    background = int(meta["labels"].get("background", 0))
    return {"labels": labels, "meta": meta,
            "masks": {c: (v != background).astype(np.uint8) for c, v in labels.items()},
            "target_masks": {c: (v == target).astype(np.uint8) for c, v in labels.items()}}


def attach_masks(source, index: int, episode):
    """Fill ``episode.meta["masks"]`` / ``["target_masks"]`` / ``["mask_labels"]`` from the dataset's mask file
    (when it has one and the episode carries no masks yet); checks the step count. Returns the episode."""
    meta = episode.meta if episode.meta is not None else {}
    if isinstance(meta.get("masks"), Mapping) or not getattr(source, "path", None):
        return episode
    got = read_episode_masks(source.path, index)
    if got is None:
        return episode
    for cam, lab in got["labels"].items():
        if lab.shape[0] != episode.length:
            raise ValueError(f"{mask_file(source.path, index)}: {cam} has {lab.shape[0]} steps, the episode "
                             f"{episode.length}")
    meta.update(masks=got["masks"], target_masks=got["target_masks"], mask_labels=got["labels"])
    episode.meta = meta
    return episode
