"""Writing one shard of a latent cache (:mod:`sawam.data.latent_cache`): episodes ``[e0, e1)``, every draw,
resumable.

A shard lives in ``OUT/shards/<plan>-<i>-of-<n>/`` (``plan``: 12 hex chars of the build's settings, so shards
of another build never mix). It is written in ``<that>.partial/``: ``latents.npy`` (``D, steps, *row``),
``actions.npy``, ``proprio.npy`` memory maps and ``progress.json``, rewritten atomically after each episode's
draws are flushed (so it never claims an episode not on disk). An interrupted shard resumes from the next
episode; a ``.partial`` of another plan is restarted, saying so. When done, ``blank.npy`` and ``shard.json``
(its episodes' success / instruction, largest |latent|) are written and the folder renamed to its final name.

Dtypes: the tokenizer encodes in float32 or under bfloat16 autocast (:func:`sawam.devices.encode_autocast`;
default :func:`sawam.devices.encode_dtype`: bfloat16 on CUDA, float32 elsewhere, the precision of every encode). :func:`to_storage` writes float16,
float32 or bfloat16 (its bits as uint16) and refuses a non-finite latent and, for float16, one beyond its
range (|z| > 65504, which would saturate to inf) naming the episode and draw; :func:`from_storage` reads
back float32, the training dtype.
"""
from __future__ import annotations

import math
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ..devices import encode_autocast
from ..io import fsync_dir, read_json, write_json
from ..transforms import ImageInputs
from . import augment as A
from .cache_plan import FLOAT16_MAX, StoragePlan, itemsize
from .samples import future_index, transform_views

SHARDS = "shards"


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def shard_name(plan_id: str, i: int, n: int) -> str:
    """The shard's folder, relative to the cache folder."""
    return f"{SHARDS}/{plan_id}-{i:05d}-of-{n:05d}"


def complete_shard(folder: Path, plan_id: str) -> dict | None:
    """``shard.json`` of a finished shard of ``plan_id`` in ``folder`` (None: absent, partial or another plan)."""
    f = folder / "shard.json"
    if not f.is_file():
        return None
    meta = read_json(f)
    return meta if meta.get("plan") == plan_id else None


def pending_note(folder: Path) -> str:
    """What is missing at ``folder`` (a shard not finished), for error messages."""
    prog = folder.with_name(folder.name + ".partial") / "progress.json"
    if prog.is_file():
        st = read_json(prog)
        e0, e1 = st["episodes"]
        return f"{folder.name} partial ({st['done']}/{e1 - e0} episodes; rerun its shard to resume)"
    return f"{folder.name} missing"


class ShardJob:
    """Encode episodes ``episodes = (e0, e1)`` of ``source`` into ``folder`` (module docstring).

    ``enc``: the slot encoder; ``steps_per_call``: time steps (cache rows) per tokenizer call; ``frame_chunk``:
    frames per image conversion; ``draws``: ``(n_draws, augment, seed, crop_area)``; ``label``: what the
    progress lines start with."""

    def __init__(self, source, enc, cfg, codec, folder: Path, *, plan_id: str, episodes: tuple[int, int],
                 draws: tuple[int, bool, int, float], steps_per_call: int, frame_chunk: int, storage_dtype: str,
                 encode_dtype: str, progress: bool = True, log: Callable[[str], None] = _stderr,
                 label: str = "") -> None:
        self.source, self.enc, self.cfg, self.codec, self.final = source, enc, cfg, codec, Path(folder)
        self.partial = self.final.with_name(self.final.name + ".partial")
        self.plan_id, (self.e0, self.e1) = plan_id, episodes
        self.n_draws, self.augment, self.seed, self.crop_area = draws
        self.step, self.frame_chunk = max(1, int(steps_per_call)), max(1, int(frame_chunk))
        self.storage_dtype, self.encode_dtype = storage_dtype, encode_dtype
        self.progress, self.log, self.label = progress, log, label  # label: "shard i/n: " in progress lines
        lengths = [int(n) for n in source.lengths()]
        self.lengths = lengths[self.e0:self.e1]
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        self.shape = (self.n_draws, int(self.offsets[-1]), *enc.cache_row_shape())

    def left_to_write(self) -> int:
        """Bytes of latents this shard still has to write (0 when complete; a partial one: its episodes left)."""
        if complete_shard(self.final, self.plan_id) is not None:
            return 0
        prog, done = self.partial / "progress.json", 0
        if prog.is_file():
            st = read_json(prog)
            done = int(st["done"]) if st.get("plan") == self.plan_id else 0
        return StoragePlan(int(self.offsets[-1] - self.offsets[done]), self.n_draws, tuple(self.enc.cache_row_shape()),
                           self.storage_dtype).latent_bytes

    # ------------------------------------------------------------------ state
    def _state(self) -> dict:
        """The partial shard's progress (a fresh one when there is none or it is of another plan)."""
        prog = self.partial / "progress.json"
        if prog.is_file():
            st = read_json(prog)
            if st.get("plan") == self.plan_id and list(st.get("episodes", ())) == [self.e0, self.e1]:
                if st["done"]:
                    self.log(f"[sawam cache] {self.final.name}: resuming after {st['done']}/{self.e1 - self.e0} "
                             "episodes")
                return st
            self.log(f"[sawam cache] {self.partial}: an interrupted shard of other settings; starting it over")
        elif self.partial.exists():
            self.log(f"[sawam cache] {self.partial}: interrupted before its first episode; starting it over")
        if self.partial.exists():
            shutil.rmtree(self.partial)
        self.partial.mkdir(parents=True)
        np.lib.format.open_memmap(self.partial / "latents.npy", mode="w+",
                                  dtype=storage_numpy_dtype(self.storage_dtype), shape=self.shape).flush()
        st = {"plan": self.plan_id, "episodes": [self.e0, self.e1], "done": 0, "success": [], "instruction": [],
              "max_abs": 0.0}
        write_json(self.partial / "progress.json", st)
        return st

    def _vectors(self, ep) -> tuple[np.ndarray, np.ndarray]:
        """The shard's ``steps,A`` actions and ``steps,P`` proprio memory maps (created on first use)."""
        out = []
        for name, dim in (("actions", ep.actions.shape[1]), ("proprio", ep.proprio.shape[1])):
            f = self.partial / f"{name}.npy"
            out.append(np.load(f, mmap_mode="r+") if f.is_file() else
                       np.lib.format.open_memmap(f, "w+", np.float32, (int(self.offsets[-1]), dim)))
        return out[0], out[1]

    # ------------------------------------------------------------------ run
    def run(self) -> dict:
        """Encode what is left; returns ``shard.json``'s content."""
        done = complete_shard(self.final, self.plan_id)
        if done is not None:
            self.log(f"[sawam cache] {self.final.name}: already complete")
            return done
        st = self._state()
        lat = np.load(self.partial / "latents.npy", mmap_mode="r+")
        acts = prop = None
        t0, shown, dev, encoded = time.perf_counter(), 0.0, self.enc.tokenizer.device, 0
        for k in range(st["done"], self.e1 - self.e0):
            e, ep = self.e0 + k, self.source.episode(self.e0 + k)
            if ep.length != self.lengths[k]:
                raise ValueError(f"{self.source.path}: episode {e} has {ep.length} steps, lengths() said "
                                 f"{self.lengths[k]}")
            if acts is None:
                acts, prop = self._vectors(ep)
            off = int(self.offsets[k])
            acts[off:off + ep.length], prop[off:off + ep.length] = ep.actions, ep.proprio
            peak = self._encode_episode(ep, e, lat, off, dev)
            for arr in (lat, acts, prop):
                arr.flush()
            st.update(done=k + 1, max_abs=max(st["max_abs"], peak))
            st["success"].append(bool(ep.success))
            st["instruction"].append(ep.instruction)
            write_json(self.partial / "progress.json", st)
            encoded += ep.length * self.n_draws
            if self.progress and (time.perf_counter() - shown > 2.0 or k + 1 == self.e1 - self.e0):
                shown = time.perf_counter()
                print(f"[sawam cache] {self.label}episode {k + 1}/{self.e1 - self.e0}: "
                      f"{off + ep.length}/{self.offsets[-1]} steps x {self.n_draws} draws "
                      f"({encoded / max(shown - t0, 1e-9):.1f} steps/s)", file=sys.stderr, flush=True)
        del lat, acts, prop
        return self._finish(st, dev)

    def _encode_episode(self, ep, e: int, lat: np.ndarray, off: int, dev) -> float:
        """Every draw of episode ``e`` into ``lat[:, off:off+len]``; the largest |latent| written."""
        horizon, peak = self.cfg.policy.action_horizon, 0.0
        for d in range(self.n_draws):
            par = A.draw_params(A.seeded_generator(self.seed, e, d)) if self.augment \
                else A.AugmentParams.center(self.crop_area)
            pix = episode_inputs(ep, self.cfg, self.codec, par, self.frame_chunk)
            for s0 in range(0, ep.length, self.step):
                steps = range(s0, min(ep.length, s0 + self.step))
                with encode_autocast(dev, self.encode_dtype):
                    z = self.enc.encode_cache_rows(pix, steps, [future_index(t, ep.length, horizon) for t in steps])
                rows, top = to_storage(z, self.storage_dtype, f"{self.source.path}: episode {e}, draw {d}")
                lat[d, off + s0: off + s0 + rows.shape[0]] = rows
                peak = max(peak, top)
        return peak

    def _finish(self, st: dict, dev) -> dict:
        with encode_autocast(dev, self.encode_dtype):
            blank = self.enc.cache_blank()
        if blank is not None:
            np.save(self.partial / "blank.npy", to_storage(blank, self.storage_dtype, f"{self.final.name}: blank")[0])
        meta = {**{k: v for k, v in st.items() if k != "done"}, "steps": int(self.offsets[-1]),
                "shape": list(self.shape), "blank": blank is not None}
        write_json(self.partial / "shard.json", meta)
        (self.partial / "progress.json").unlink()
        fsync_dir(self.partial)
        self.partial.replace(self.final)
        fsync_dir(self.final.parent)
        return meta


# ---------------------------------------------------------------------------------------------- dtypes
_NUMPY = {"float16": np.dtype(np.float16), "float32": np.dtype(np.float32), "bfloat16": np.dtype(np.uint16)}


def storage_numpy_dtype(name: str) -> np.dtype:
    """The numpy dtype a storage dtype is written as (bfloat16: its bits as uint16, numpy has no bfloat16)."""
    itemsize(name)  # refuses an unknown name
    return _NUMPY[name]


def to_storage(z: torch.Tensor, dtype: str, where: str) -> tuple[np.ndarray, float]:
    """Latents (any float tensor) -> (a numpy array in storage ``dtype``, the largest |z|); refuses NaN/inf
    and, for float16, values beyond its range (they would saturate to inf), naming ``where``."""
    z = z.detach().float().cpu()
    peak = float(z.abs().max()) if z.numel() else 0.0
    if not math.isfinite(peak):
        raise ValueError(f"{where}: the tokenizer returned NaN or inf latents")
    if dtype == "float16" and peak > FLOAT16_MAX:
        raise ValueError(f"{where}: latents reach |z| = {peak:.4g}, beyond float16's range ({FLOAT16_MAX:.0f}); "
                         "store them as --storage-dtype bfloat16 or float32")
    if dtype == "bfloat16":
        return z.to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16), peak
    return z.numpy().astype(storage_numpy_dtype(dtype)), peak


def from_storage(a: np.ndarray, dtype: str) -> torch.Tensor:
    """A stored block (memory-mapped slice) -> a float32 tensor of its own."""
    if dtype == "bfloat16":
        return torch.from_numpy(np.array(a, dtype=np.uint16).view(np.int16)).view(torch.bfloat16).float()
    return torch.from_numpy(np.array(a, dtype=np.float32))




def episode_inputs(ep, cfg, codec, params, chunk: int) -> dict[str, torch.Tensor]:
    """Every frame of ``ep`` as model inputs ``T,3,h,w`` in [-1,1] per frame slot, through ``params``: the
    dataset's transform (``transform_views``) then the policy's image conversions (``ImageInputs``: the
    ones ``SAWAMPolicy.input_transform`` applies at inference); ``chunk`` frames converted at a time."""
    pc, size, out = cfg.policy, tuple(cfg.policy.image_size), {}
    images = ImageInputs(cfg.layout(), size, codec if pc.with_depth else None)
    parts: dict[str, list[torch.Tensor]] = {}
    for s0 in range(0, ep.length, chunk):
        rgb = {c: torch.from_numpy(np.ascontiguousarray(ep.rgb[c][s0:s0 + chunk].transpose(0, 3, 1, 2)))
               for c in pc.cameras}
        dep = {c: torch.from_numpy(np.array(ep.depth[c][s0:s0 + chunk], dtype=np.float32)) for c in pc.cameras} \
            if pc.with_depth else {}
        rgb, dep = transform_views(rgb, dep, params, size)
        for c in pc.cameras:
            parts.setdefault(f"rgb/{c}", []).append(images.rgb(rgb[c]))
            if pc.with_depth:
                parts.setdefault(f"depth/{c}", []).append(images.depth(dep[c], c))
    for name, xs in parts.items():
        out[name] = torch.cat(xs)
    return out
