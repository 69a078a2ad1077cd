"""Latent cache: every training frame pre-encoded once by the frozen tokenizer, read back memory-mapped.

Training then reads ``latents`` (``B,C,T,h,w``, exactly what ``SAWAMPolicy.encode_latents`` returns) and the
low-dim arrays from the cache instead of decoding and encoding pixels. Folder layout::

    manifest.json     format, version, every fingerprint (below), episodes (lengths, success, instruction)
    latents.npy       float32|float16 memmap, "frame" kind:  D,N,S,C,h,w  (S = image slots per step:
                      rgb/c [, depth/c] for each camera c); "sample" kind: D,N,C,T,h,w (whole sequences)
    blank.npy         C,h,w the blank-frame latent ("frame" kind)
    actions.npy N,A   proprio.npy N,P   (float32, dataset units; N = total steps, episodes back to back)
    text_embeddings.safetensors   optional: a sawam.models.text_cache.TextEmbeddingCache of the instructions

D draws: with augmentation draw ``d`` of episode ``e`` uses ``draw_params(seeded_generator(seed, e, d))`` for
every frame of the episode, so a sample's current and future images (and all cameras) share one draw, as
Cosmos-Policy augments. Without augmentation D = 1 and the frames are the test-time centre crop.

Kinds (the slot encoder's ``cache_kind``, :mod:`sawam.models.slot_encoder`): ``tokenizer.mode="independent"``
encodes each image alone, so frames are cached once and sequences are assembled in layout order at read time
(vector slots get the blank latent, as ``encode_latents`` does). ``"sequence"`` encodes the slots in one causal
pass, so a frame's latent depends on everything before it: per-frame caching would be wrong, and whole
per-sample sequences are cached instead (T/S times larger).

Keys (``open`` refuses a mismatch and names it): the dataset (``source.fingerprint()`` when it has one, else
the sizes and mtimes of its files, else a hash of its content), ``tokenizer.fingerprint()``,
``codec.fingerprint()``, the config fields that change latents (image_size, tokenizer mode and blank value,
cameras, with_depth; for "sample" also the layout and action_horizon), the augmentation version and
crop area. A build writes into a temporary folder renamed into place at the end: never half-written
(not resumable: an interrupted build starts over).
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..depth import DepthCodec
from ..io import atomic_dir, read_json, write_json
from ..models.slot_encoder import slot_encoder
from ..transforms import ImageInputs
from . import augment as A
from .samples import build_vectors, future_index, transform_views
from .stats import dataset_fingerprint

FORMAT, VERSION = "sawam.latent_cache", 1
REBUILD = "sawam cache --policy POLICY_DIR --data {data} --out {out} [--draws N]"


def source_fingerprint(source) -> str:
    """The dataset's identity: its own ``fingerprint()`` if it has one, else the sizes + mtimes of the files
    under ``source.path`` (``sawam.data.stats.dataset_fingerprint``: hidden files and the stats JSON skipped),
    else (in-memory sources) a hash of every episode's content. The episode lengths are always included."""
    h = hashlib.sha256(json.dumps([int(n) for n in source.lengths()]).encode())
    own = getattr(source, "fingerprint", None)
    path = Path(str(getattr(source, "path", "") or "\0"))
    if own is not None:
        h.update(str(own() if callable(own) else own).encode())
    elif path.exists():
        h.update(dataset_fingerprint(path).encode())
    else:
        for i in range(len(source)):
            ep = source.episode(i)
            h.update(f"{ep.instruction}|{ep.success}".encode())
            for arr in [ep.actions, ep.proprio, *ep.rgb.values(), *ep.depth.values()]:
                h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()[:16]


def _keys(source, tokenizer, codec, cfg, kind: str, fp: str | None = None) -> dict[str, Any]:
    pc, tc = cfg.policy, cfg.tokenizer
    config = {"image_size": list(pc.image_size), "tokenizer.mode": tc.mode, "tokenizer.blank_value": tc.blank_value,
              "cameras": list(pc.cameras), "with_depth": pc.with_depth}
    if kind == "sample":
        config.update(layout=list(cfg.layout().names), action_horizon=pc.action_horizon)
    return {"dataset": fp or source_fingerprint(source), "tokenizer": tokenizer.fingerprint(),
            "codec": codec.fingerprint() if (pc.with_depth and codec is not None) else None,
            "augment_version": A.VERSION, "config": config}


def _frame_slots(cfg) -> list[str]:
    return [f"{k}/{c}" for c in cfg.policy.cameras for k in (("rgb", "depth") if cfg.policy.with_depth else ("rgb",))]


class LatentCache:
    """A built cache folder (module docstring). Use :meth:`build` / :meth:`open`; picklable (memory maps are
    reopened lazily in each DataLoader worker)."""

    def __init__(self, path: str | Path, manifest: dict, cfg) -> None:
        self.path, self.manifest, self.cfg = Path(path), manifest, cfg
        self.kind, self.n_draws = manifest["kind"], int(manifest["n_draws"])
        self.augmented, self.crop_area = bool(manifest["augment"]), float(manifest["crop_area"])
        eps = manifest["episodes"]
        self.lengths = np.asarray(eps["lengths"], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
        self.success, self.instructions = list(eps["success"]), list(eps["instruction"])
        self.layout = cfg.layout()
        self._slot = {n: i for i, n in enumerate(manifest["frame_slots"])}
        self._arrays: dict[str, np.ndarray] = {}

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_arrays": {}}

    def _array(self, name: str) -> np.ndarray:
        if name not in self._arrays:
            self._arrays[name] = np.load(self.path / f"{name}.npy", mmap_mode="r")
        return self._arrays[name]

    @property
    def text_embeddings_path(self) -> Path | None:
        name = self.manifest.get("text_embeddings")
        return self.path / name if name else None

    def depth_codec(self):
        """The ``DepthCodec`` the cache was built with (None without depth)."""
        return DepthCodec.from_dict(self.manifest["codec"]) if self.manifest.get("codec") else None

    # ------------------------------------------------------------------------------------------ reading
    def _locate(self, episode: int, t: int, draw: int) -> int:
        if not 0 <= episode < len(self.lengths):
            raise IndexError(f"episode {episode} out of range ({len(self.lengths)} episodes in the cache)")
        if not 0 <= t < self.lengths[episode]:
            raise IndexError(f"step {t} out of range for episode {episode} ({self.lengths[episode]} steps)")
        if not 0 <= draw < self.n_draws:
            raise IndexError(f"draw {draw} out of range (the cache holds {self.n_draws} draws)")
        return int(self.offsets[episode] + t)

    def sequence(self, episode: int, t: int, draw: int = 0) -> torch.Tensor:
        """``C,T,h,w`` float32: what ``SAWAMPolicy.encode_latents`` returns for sample ``(episode, t)`` seen
        through augmentation draw ``draw`` (vector slots hold the same placeholders)."""
        i, lat = self._locate(episode, t, draw), self._array("latents")
        if self.kind == "sample":
            return torch.from_numpy(np.array(lat[draw, i], dtype=np.float32))
        tf = self.offsets[episode] + future_index(t, int(self.lengths[episode]), self.cfg.policy.action_horizon)
        cur, fut, blank = lat[draw, i], lat[draw, int(tf)], self._array("blank")
        frames = [(fut if s.future else cur)[self._slot[f"{s.kind.value}/{s.camera}"]] if s.is_image else blank
                  for s in self.layout.slots]
        return torch.from_numpy(np.stack(frames, axis=1).astype(np.float32, copy=False))

    def vectors(self, episode: int, t: int, horizon: int) -> dict[str, Any]:
        """The sample's non-image keys (``sawam.data.samples.build_vectors``) from the cached arrays."""
        i0, n = int(self.offsets[episode]), int(self.lengths[episode])
        self._locate(episode, t, 0)
        return build_vectors(self._array("actions")[i0:i0 + n], self._array("proprio")[i0:i0 + n],
                             self.success[episode], self.instructions[episode], t, horizon)

    def check_compatible(self, lengths: Sequence[int], *, augment: bool, crop_area: float, cfg=None) -> None:
        """Refuse use by a dataset whose episodes, layout or augmentation setting differ from the cache's."""
        if cfg is not None and (cfg.layout() != self.layout or cfg.policy.image_size != self.cfg.policy.image_size):
            raise ValueError(f"latent cache {self.path} was opened for layout {self.layout} at "
                             f"{self.cfg.policy.image_size}, the dataset's config has {cfg.layout()} at "
                             f"{cfg.policy.image_size}; open it with the training config")
        if [int(n) for n in lengths] != self.lengths.tolist():
            raise ValueError(f"latent cache {self.path}: episode lengths differ from the dataset's; rebuild it")
        if augment and not self.augmented:
            raise ValueError(f"latent cache {self.path} holds the non-augmented view only; train without "
                             "augmentation (sawam train --set train.augment=false; Python: augment=False) or rebuild "
                             "it with augmentation (sawam cache --draws N)")
        if not augment and self.augmented:
            raise ValueError(f"latent cache {self.path} holds augmented draws, not the test-time centre crop; "
                             "read this split from pixels (latent_cache=None) or build a cache with --no-augment")
        if not math.isclose(crop_area, self.crop_area):
            raise ValueError(f"latent cache {self.path} was built with crop_area {self.crop_area}, not {crop_area}")

    # ------------------------------------------------------------------------------------------ open
    @classmethod
    def open(cls, out_dir: str | Path, *, source, tokenizer, codec, cfg) -> "LatentCache":
        """Open a built cache, refusing it (ValueError naming every difference and the rebuild command) when
        it was built from another dataset, tokenizer, depth codec or latent-changing config."""
        out_dir = Path(out_dir)
        rebuild = REBUILD.format(data=getattr(source, "path", "DATA"), out=out_dir)
        if not (out_dir / "manifest.json").is_file():
            raise FileNotFoundError(f"{out_dir}: no latent cache here (no manifest.json); build it: {rebuild}")
        man = read_json(out_dir / "manifest.json")
        if man.get("format") != FORMAT or man.get("version") != VERSION:
            raise ValueError(f"{out_dir}: cache format {man.get('format')!r} v{man.get('version')} is not "
                             f"{FORMAT!r} v{VERSION}; rebuild it: {rebuild}")
        want = _keys(source, tokenizer, codec, cfg, man["kind"])
        have, diffs = man["keys"], []
        for key in ("dataset", "tokenizer", "codec", "augment_version"):
            if have.get(key) != want[key]:
                what = {"dataset": "dataset (files or content changed)", "tokenizer": "tokenizer weights/config",
                        "codec": "depth codec", "augment_version": "augmentation code version"}[key]
                extra = ""
                if key == "codec" and codec is not None:
                    now = {k: v for k, v in codec.to_dict().items() if k != "stats"}
                    then = man.get("codec") or {}
                    extra = "; " + ", ".join(f"{k} {then.get(k)!r} -> {now[k]!r}" for k in now if then.get(k) != now[k])
                diffs.append(f"{what} fingerprint differs (cache {have.get(key)}, now {want[key]}{extra})")
        for k, v in want["config"].items():
            if have["config"].get(k) != v:
                diffs.append(f"config {k} differs (cache {have['config'].get(k)!r}, now {v!r})")
        kind = slot_encoder(cfg, tokenizer).cache_kind
        if man["kind"] != kind:
            diffs.append(f"cache kind {man['kind']!r} does not fit tokenizer.mode {cfg.tokenizer.mode!r} "
                         f"(which caches {kind!r})")
        if diffs:
            raise ValueError(f"latent cache {out_dir} is stale or was built for another setup: " + "; ".join(diffs)
                             + f". Rebuild it: {rebuild}")
        return cls(out_dir, man, cfg)

    # ------------------------------------------------------------------------------------------ build
    @classmethod
    def build(cls, source, policy_or_tokenizer_and_codec, cfg, out_dir: str | Path, *, n_draws: int = 1,
              augment: bool = True, seed: int = 0, crop_area: float = 0.9, batch_size: int = 64,
              dtype: str = "float32", text_cache=None, progress: bool = True) -> "LatentCache":
        """Encode every frame of ``source`` (a policy, or a ``(tokenizer, codec)`` pair) into ``out_dir``.

        ``n_draws`` augmented draws per frame (``augment=False``: the centre crop, ``n_draws`` must be 1);
        ``seed`` keys the draws (a ``TrainingDataset(seed=seed)`` reproduces them from pixels); ``batch_size``
        images per VAE call; ``text_cache`` (a ``TextEmbeddingCache``) gets every distinct instruction
        precomputed and saved as ``text_embeddings.safetensors`` inside the cache."""
        p = policy_or_tokenizer_and_codec
        tok, codec = (p.tokenizer, p.codec) if hasattr(p, "tokenizer") else tuple(p)
        pcfg = getattr(p, "cfg", None)
        if pcfg is not None and (pcfg.layout() != cfg.layout() or pcfg.policy.image_size != cfg.policy.image_size
                                 or pcfg.tokenizer.mode != cfg.tokenizer.mode):
            raise ValueError("the policy's config and cfg disagree on the layout, image size or tokenizer mode")
        if len(source) == 0:
            raise ValueError(f"{source.path}: the dataset has no episodes")
        if cfg.policy.with_depth and codec is None:
            raise ValueError("this config uses depth: pass a depth codec (or a policy that has one)")
        if n_draws < 1 or (not augment and n_draws != 1):
            raise ValueError(f"n_draws must be >= 1 (exactly 1 without augmentation), got {n_draws}")
        enc = slot_encoder(cfg, tok)
        kind, lengths, slots = enc.cache_kind, [int(n) for n in source.lengths()], _frame_slots(cfg)
        n_total, horizon = sum(lengths), cfg.policy.action_horizon
        shape = (n_draws, n_total, *enc.cache_row_shape())
        meta = {"lengths": lengths, "success": [], "instruction": []}
        t0, done, shown = time.perf_counter(), 0, 0.0
        root = Path(str(source.path))
        if root.is_dir() and root.resolve() in Path(out_dir).resolve().parents:
            raise ValueError(f"put the latent cache outside the dataset folder {root} (writing it there would "
                             "change the dataset's fingerprint)")
        fp = source_fingerprint(source)
        with atomic_dir(out_dir) as tmp:
            lat = np.lib.format.open_memmap(tmp / "latents.npy", mode="w+", dtype=np.dtype(dtype), shape=shape)
            acts, prop = None, None
            for e in range(len(source)):
                ep, off = source.episode(e), sum(lengths[:e])
                if ep.length != lengths[e]:
                    raise ValueError(f"episode {e} has {ep.length} steps, lengths() said {lengths[e]}")
                if acts is None:
                    acts = np.lib.format.open_memmap(tmp / "actions.npy", "w+", np.float32, (n_total, ep.actions.shape[1]))
                    prop = np.lib.format.open_memmap(tmp / "proprio.npy", "w+", np.float32, (n_total, ep.proprio.shape[1]))
                acts[off:off + ep.length], prop[off:off + ep.length] = ep.actions, ep.proprio
                meta["success"].append(bool(ep.success))
                meta["instruction"].append(ep.instruction)
                for d in range(n_draws):
                    par = A.draw_params(A.seeded_generator(seed, e, d)) if augment else A.AugmentParams.center(crop_area)
                    fstep = max(1, batch_size // len(slots))
                    pix = _episode_inputs(ep, cfg, codec, par, fstep)
                    step = enc.cache_steps(batch_size)
                    for s0 in range(0, ep.length, step):
                        steps = range(s0, min(ep.length, s0 + step))
                        z_ = enc.encode_cache_rows(pix, steps, [future_index(t, ep.length, horizon) for t in steps])
                        lat[d, off + s0: off + s0 + z_.shape[0]] = z_.cpu().numpy()
                done += ep.length
                if progress and (time.perf_counter() - shown > 2.0 or e + 1 == len(source)):
                    shown = time.perf_counter()
                    rate = done * n_draws / max(time.perf_counter() - t0, 1e-9)
                    print(f"[sawam cache] episode {e + 1}/{len(source)}: {done}/{n_total} steps x {n_draws} draws "
                          f"({rate:.1f} steps/s)", file=sys.stderr, flush=True)
            for arr in (lat, acts, prop):
                arr.flush()
            del lat, acts, prop
            blank = enc.cache_blank()
            if blank is not None:
                np.save(tmp / "blank.npy", blank.cpu().numpy().astype(dtype))
            man = {"format": FORMAT, "version": VERSION, "kind": kind, "n_draws": n_draws, "augment": bool(augment),
                   "seed": seed, "crop_area": crop_area, "dtype": dtype, "frame_slots": slots, "shape": list(shape),
                   "keys": _keys(source, tok, codec, cfg, kind, fp=fp), "episodes": meta, "source_path": str(source.path),
                   "codec": {k: v for k, v in codec.to_dict().items() if k != "stats"} if codec else None}
            if text_cache is not None:
                text_cache.precompute(sorted(set(meta["instruction"])))
                text_cache.save(tmp / "text_embeddings.safetensors")
                man.update(text_embeddings="text_embeddings.safetensors", text_fingerprint=text_cache.fingerprint)
            write_json(tmp / "manifest.json", man)
        return cls(out_dir, man, cfg)


def _episode_inputs(ep, cfg, codec, params, chunk: int) -> dict[str, torch.Tensor]:
    """Every frame of ``ep`` as model inputs ``T,3,h,w`` in [-1,1] per frame slot, through ``params``: the
    dataset's transform (``transform_views``) then the policy's image conversions (``ImageInputs``: the
    ones ``SAWAMPolicy.input_transform`` applies at inference)."""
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
