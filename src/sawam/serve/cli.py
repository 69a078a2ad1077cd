"""``sawam serve``: run the policy server (wired into ``sawam.cli`` through :func:`register`).

    sawam serve --policy DIR [--host 127.0.0.1] [--port 8777] [--token T | $SAWAM_SERVE_TOKEN]
                [--device cpu|cuda] [--dtype auto|bf16|fp16|fp32] [--allow-resize] [limits: --max-body-mb 32 --max-batch 16 --max-sessions 64
                 --request-timeout 30 ... (every field of sawam.serve.limits.ServerLimits, defaults there)]
    sawam serve --preset tiny                 a freshly initialised preset (random weights: to try the wire)

Binds to loopback by default. A non-loopback ``--host`` without a token is refused unless ``--insecure``.
Every limit and the port are checked before the policy loads: a bad value stops it with a message naming
the flag (``--max-sessions 0``, ``--max-body-mb nan``).
"""
from __future__ import annotations

import argparse
import ipaddress
import os
import sys
from dataclasses import fields

from ..config import INFERENCE_DTYPE_CHOICES as DTYPE_CHOICES
from .limits import FLAGS, MIB, MIB_FIELDS, ServerLimits, from_flags

LIMIT_HELP = {
    "max_body_bytes": "request size limit in MiB", "max_batch": "observations per request",
    "max_num_steps": "denoising steps a request may ask for", "max_instruction_chars": "characters per instruction",
    "max_sessions": "open sessions", "session_ttl_s": "seconds before an idle session expires",
    "session_min_idle_s": "a full session table evicts its least recently used session only after this many idle "
                          "seconds (else new sessions get 503)",
    "max_pending": "requests waiting for the model (then 503)", "max_connections": "open connections (then 503)",
    "header_timeout_s": "seconds for a connection to deliver its request headers (then 408, closed)",
    "idle_timeout_s": "seconds an idle keep-alive connection stays open",
    "body_timeout_s": "seconds for the request body to arrive after the headers (then 408)",
    "request_timeout_s": "seconds from headers to response, model included (then 504; the model stops)",
    "text_cache_entries": "instruction embeddings kept beyond the policy's cached ones (LRU)",
    "text_cache_bytes": "MiB of those instruction embeddings",
}


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``serve`` subcommand to ``sawam``'s subparsers; it runs :func:`cmd_serve`."""
    p = subparsers.add_parser("serve", help="serve a policy over HTTP (POST /act, /reset; GET /health, /metadata)",
                              description="Serve a saved policy over HTTP to a robot or a separate simulator "
                                          "(sawam.client.PolicyClient); every request is bounded by the limits "
                                          "below. docs/serving.md.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy", help="a saved policy folder (RUN/policy; SAWAMPolicy.save_pretrained)")
    src.add_argument("--preset", help="serve a freshly initialised preset instead (random weights)")
    p.add_argument("--from-scratch", action="store_true",
                   help="with --preset: allow the published architectures (2B DiT, Wan2.1 VAE) with random weights")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default: %(default)s, loopback only)")
    p.add_argument("--port", type=int, default=8777, help="TCP port")
    p.add_argument("--token", default=None, help="bearer token clients must send (default: $SAWAM_SERVE_TOKEN; "
                   "without one, a request that sends a token is refused with 401)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default="auto",
                   help="the DiT's inference precision (default auto: bf16 on CUDA, fp32 on CPU)")
    defaults = ServerLimits()
    for f in fields(ServerLimits):
        value = getattr(defaults, f.name)
        kind = float if f.name in MIB_FIELDS or isinstance(value, float) else int
        default = value / MIB if f.name in MIB_FIELDS else value
        p.add_argument(FLAGS[f.name], type=kind, default=default, help=f"{LIMIT_HELP[f.name]} (default: {default:g})")
    p.add_argument("--allow-resize", action="store_true",
                   help="accept images of any size (the policy resizes); default: exactly the policy's size")
    p.add_argument("--insecure", action="store_true", help="allow a non-loopback host without a token")
    p.add_argument("--log-level", default="info", help="uvicorn log level (debug, info, warning, error)")
    p.set_defaults(fn=cmd_serve)
    return p


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def load_policy(args):
    import torch

    from ..policy import SAWAMPolicy, require_policy_folder

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    dtype = getattr(args, "dtype", "auto")
    if args.policy:
        return SAWAMPolicy.from_pretrained(require_policy_folder(args.policy, "--policy")).for_inference(device, dtype)
    from ..config import preset
    from ..depth_fit import depth_codec_for
    from ..synthetic import synthetic_observation

    cfg = preset(args.preset)
    if getattr(args, "from_scratch", False):
        cfg = cfg.replace(from_scratch=True)
    cfg.require_pretrained()  # a paper preset needs dit_weights / tokenizer.weights, or --from-scratch
    codec = depth_codec_for(cfg, synthetic_observation(cfg, seed=1000, batch=4)["depth"])
    return SAWAMPolicy.build(cfg, codec=codec).for_inference(device, dtype)


def build_app(args):
    """The app ``cmd_serve`` would run (separate for tests)."""
    from .server import create_app

    token = args.token if args.token is not None else os.environ.get("SAWAM_SERVE_TOKEN") or None
    if not _is_loopback(args.host) and not token and not args.insecure:
        raise ValueError(f"refusing to serve on {args.host!r} without a token: set --token (or $SAWAM_SERVE_TOKEN), "
                         "bind to 127.0.0.1, or pass --insecure on a trusted network")
    limits = limits_from_args(args)
    policy = load_policy(args)
    return create_app(policy, token=token, limits=limits, allow_resize=args.allow_resize)


def limits_from_args(args) -> ServerLimits:
    """The parsed flags as :class:`ServerLimits`, checked (a ``ValueError`` names the bad flag)."""
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in [0, 65535], got {args.port}")
    return from_flags({name: getattr(args, flag[2:].replace("-", "_")) for name, flag in FLAGS.items()})


def cmd_serve(args) -> int:
    import uvicorn

    from .server import uvicorn_config

    app = build_app(args)
    meta = app.state.service.meta
    print(f"sawam serve: {meta.preset} cameras={','.join(meta.cameras)} image={meta.image_size[0]}x"
          f"{meta.image_size[1]} depth={meta.with_depth} chunk={meta.action_horizon}/{meta.n_exec} "
          f"action={meta.action_dim}-D {meta.action_space} on http://{args.host}:{args.port}", file=sys.stderr)
    uvicorn.Server(uvicorn_config(app, args.host, args.port, args.log_level)).run()
    return 0
