"""``sawam cache``: pre-encode a dataset with the frozen tokenizer (latent cache) and its instructions
(text embedding cache) once, before training.

    sawam cache --policy DIR | --preset P [--set k=v ...]  --data PATH --out DIR
                [--draws N | --no-augment] [--seed S] [--batch-size B] [--dtype float32|float16]
                [--codec depth_codec.json] [--mapping NAME] [--device cpu|cuda] [--no-text] [--quiet]

``--policy``: the tokenizer, depth codec and config of a saved policy folder (its DiT is not loaded).
``--preset``: the preset's tokenizer; the depth codec comes from ``--codec`` or is fitted on ``--data``
(streamed percentiles, the preset's depth mode); it is recorded in the cache manifest
(``LatentCache.depth_codec()``) so training can use exactly it. The text embeddings land in
``DIR/text_embeddings.safetensors``. Register with ``register(subparsers)``; heavy imports happen inside.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from ..overrides import add_set_flag, apply_overrides


def register(subparsers) -> None:
    p = subparsers.add_parser("cache", help="pre-encode a dataset into a latent cache (+ text embeddings)",
                              description="Encode every frame of a dataset once with the frozen tokenizer (and "
                                          "every instruction with the text encoder) into a cache folder that "
                                          "sawam train --latent-cache reads instead of pixels.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy", help="a saved policy folder, RUN/policy (tokenizer, depth codec and config)")
    src.add_argument("--preset", help="a named preset (its tokenizer; the codec is fitted on --data)")
    add_set_flag(p)
    p.add_argument("--data", required=True, help="a LeRobot v3 folder or an HDF5 file")
    p.add_argument("--mapping", help="HDF5 key-mapping preset (see sawam.formats.hdf5.HDF5Mapping.preset)")
    p.add_argument("--out", required=True, help="the cache folder to write (replaced atomically)")
    p.add_argument("--draws", type=int, default=1, help="augmented draws per frame")
    p.add_argument("--no-augment", action="store_true", help="cache the test-time centre crop instead")
    p.add_argument("--seed", type=int, default=0, help="seed of the augmentation draws (= the dataset seed)")
    p.add_argument("--batch-size", type=int, default=64, help="images per tokenizer call")
    p.add_argument("--dtype", choices=("float32", "float16"), default="float32", help="latent storage type")
    p.add_argument("--codec", help="a depth_codec.json to use with --preset")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--no-text", action="store_true", help="skip the text embedding cache")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_cache)


def open_source(path: str, cameras=None, mapping: str | None = None):
    """The EpisodeSource for ``path`` (``sawam.formats.dataset.open_dataset``: a LeRobot v3 folder or an HDF5 file;
    ``mapping`` names an ``HDF5Mapping`` preset)."""
    from ..formats.dataset import open_dataset

    kw = {"cameras": cameras}
    if mapping:
        from ..formats.hdf5 import HDF5Mapping

        kw["mapping"] = HDF5Mapping.preset(mapping)
    return open_dataset(path, **kw)


def _setup(args):
    """(cfg, tokenizer, codec or None) from --policy or --preset."""
    from ..config import SAWAMConfig, preset
    from ..depth import DepthCodec
    from ..io import read_json

    if args.policy:
        from ..models.tokenizer import WanTokenizer
        from ..policy import require_policy_folder

        root = require_policy_folder(args.policy, "--policy")
        cfg = apply_overrides(SAWAMConfig.from_dict(read_json(root / "config.json")), args.set)
        codec = DepthCodec.load(root / "depth_codec.json") if (root / "depth_codec.json").is_file() else None
        return cfg, WanTokenizer.from_pretrained(root / "tokenizer"), codec
    from ..models.tokenizer import build_tokenizer

    cfg = apply_overrides(preset(args.preset), args.set)
    cfg.require_pretrained(parts=("tokenizer",))  # latents of a random Wan2.1 VAE: only with from_scratch=true
    codec = DepthCodec.load(args.codec) if args.codec else None
    return cfg, build_tokenizer(cfg.tokenizer), codec


def _fit_codec(source, cfg):
    """The config's depth codec, its bounds streamed over every episode of ``source`` (constant memory)."""
    from ..depth_fit import depth_codec_for

    def depths(cam):
        for i in range(len(source)):
            yield source.episode(i).depth[cam]

    print(f"[sawam cache] fitting the depth codec ({cfg.policy.depth_mode}) on {len(source)} episodes")
    return depth_codec_for(cfg, {c: depths(c) for c in cfg.policy.cameras})


def cmd_cache(args) -> int:
    import torch

    from ..models.text_cache import InstructionEmbedder
    from .latent_cache import LatentCache

    t0 = time.perf_counter()
    cfg, tok, codec = _setup(args)
    source = open_source(args.data, cameras=list(cfg.policy.cameras), mapping=args.mapping)
    if cfg.policy.with_depth and codec is None:
        if args.policy:
            raise ValueError(f"{args.policy}: the config uses depth but the folder has no depth_codec.json")
        codec = _fit_codec(source, cfg)
    if codec is not None and codec.mode != cfg.policy.depth_mode:
        raise ValueError(f"depth codec mode {codec.mode!r} differs from the config's {cfg.policy.depth_mode!r}")
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    tok = tok.to(device)
    text = None if args.no_text else InstructionEmbedder(cfg.text, device).cache
    cache = LatentCache.build(source, (tok, codec), cfg, args.out, n_draws=args.draws, augment=not args.no_augment,
                              seed=args.seed, batch_size=args.batch_size, dtype=args.dtype, text_cache=text,
                              progress=not args.quiet)
    size = sum(f.stat().st_size for f in Path(args.out).iterdir() if f.is_file())
    summary = {"out": str(cache.path), "kind": cache.kind, "episodes": len(cache.lengths),
               "steps": int(cache.lengths.sum()), "draws": cache.n_draws, "augmented": cache.augmented,
               "latents_shape": cache.manifest["shape"], "bytes": size,
               "text_embeddings": str(cache.text_embeddings_path) if cache.text_embeddings_path else None,
               "seconds": round(time.perf_counter() - t0, 2)}
    print(json.dumps(summary, indent=2))
    return 0
