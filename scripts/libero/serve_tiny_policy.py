"""Serve a randomly initialised tiny SA-WAM policy (wrist + agentview, 32 px) for harness smoke tests.
Runs in sawam's environment: .venv/bin/python scripts/libero/serve_tiny_policy.py --port 8799
"""
from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    import numpy as np

    from sawam import SAWAMPolicy, preset
    from sawam.depth_fit import depth_codec_for
    from sawam.serve.server import ServerThread, create_app

    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, default=8799)
    p.add_argument("--seconds", type=float, default=600.0, help="stop after this long")
    args = p.parse_args(argv)
    cfg = preset("tiny").replace(**{"dit.num_layers": 2, "dit.num_heads": 2, "dit.head_dim": 32,
                                    "dit.text_embed_dim": 64, "dit.adaln_lora_dim": 16, "policy.image_size": (32, 32),
                                    "policy.action_horizon": 8, "policy.n_exec": 4, "tokenizer.vae.base_dim": 4})
    rng = np.random.default_rng(0)
    codec = depth_codec_for(cfg, {c: rng.uniform(0.05, 3.0, (2, 32, 32)).astype(np.float32) for c in cfg.policy.cameras})
    policy = SAWAMPolicy.build(cfg, codec=codec)
    with ServerThread(create_app(policy), port=args.port) as srv:
        print(f"serving a tiny policy at {srv.url}", flush=True)
        time.sleep(args.seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
