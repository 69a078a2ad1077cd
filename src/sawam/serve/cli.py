"""``sawam serve``: run the policy server (wired into ``sawam.cli`` through :func:`register`).

    sawam serve --policy DIR [--host 127.0.0.1] [--port 8777] [--token T | $SAWAM_SERVE_TOKEN]
                [--max-body-mb 32] [--device cpu|cuda] [--max-sessions 64] [--allow-resize]
    sawam serve --preset tiny                 a freshly initialised preset (random weights: to try the wire)

Binds to loopback by default. A non-loopback ``--host`` without a token is refused unless ``--insecure``.
"""
from __future__ import annotations

import argparse
import ipaddress
import os
import sys


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``serve`` subcommand to ``sawam``'s subparsers; it runs :func:`cmd_serve`."""
    p = subparsers.add_parser("serve", help="serve a policy over HTTP (POST /act, /reset; GET /health, /metadata)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy", help="a saved policy folder (SAWAMPolicy.save_pretrained)")
    src.add_argument("--preset", help="serve a freshly initialised preset instead (random weights)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default: loopback only)")
    p.add_argument("--port", type=int, default=8777)
    p.add_argument("--token", default=None, help="bearer token clients must send (default: $SAWAM_SERVE_TOKEN)")
    p.add_argument("--max-body-mb", type=float, default=32.0, help="request size limit in MiB")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--max-sessions", type=int, default=64)
    p.add_argument("--session-ttl", type=float, default=600.0, help="seconds before an idle session expires")
    p.add_argument("--max-batch", type=int, default=16)
    p.add_argument("--allow-resize", action="store_true",
                   help="accept images of any size (the policy resizes); default: exactly the policy's size")
    p.add_argument("--insecure", action="store_true", help="allow a non-loopback host without a token")
    p.add_argument("--log-level", default="info")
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

    from ..policy import SAWAMPolicy

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.policy:
        return SAWAMPolicy.from_pretrained(args.policy, device=device)
    from ..config import preset
    from ..depth import DepthCodec
    from ..synthetic import synthetic_observation

    cfg = preset(args.preset)
    codec = None
    if cfg.policy.with_depth:
        sample = synthetic_observation(cfg, seed=1000, batch=4)["depth"]
        codec = DepthCodec.fit(sample, mode=cfg.policy.depth_mode, fill=cfg.policy.depth_fill)
    return SAWAMPolicy.build(cfg, codec=codec).to(device)


def build_app(args):
    """The app ``cmd_serve`` would run (separate for tests)."""
    from .server import create_app

    token = args.token if args.token is not None else os.environ.get("SAWAM_SERVE_TOKEN") or None
    if not _is_loopback(args.host) and not token and not args.insecure:
        raise ValueError(f"refusing to serve on {args.host!r} without a token: set --token (or $SAWAM_SERVE_TOKEN), "
                         "bind to 127.0.0.1, or pass --insecure on a trusted network")
    if args.max_body_mb <= 0:
        raise ValueError("--max-body-mb must be positive")
    policy = load_policy(args)
    return create_app(policy, token=token, max_body_bytes=int(args.max_body_mb * (1 << 20)),
                      max_sessions=args.max_sessions, session_ttl_s=args.session_ttl, max_batch=args.max_batch,
                      allow_resize=args.allow_resize)


def cmd_serve(args) -> int:
    import uvicorn

    app = build_app(args)
    meta = app.state.service.meta
    print(f"sawam serve: {meta.preset} cameras={','.join(meta.cameras)} image={meta.image_size[0]}x"
          f"{meta.image_size[1]} depth={meta.with_depth} chunk={meta.action_horizon}/{meta.n_exec} "
          f"action={meta.action_dim}-D {meta.action_space} on http://{args.host}:{args.port}", file=sys.stderr)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, access_log=False)
    return 0
