"""Serving overhead on loopback: requests/s and p50/p99 latency of ``POST /act`` vs in-process ``predict_chunk``.

    .venv/bin/python benchmarks/bench_serve.py [--preset tiny] [--set KEY=VALUE ...] [--requests 200]
                                               [--clients 4] [--wire msgpack|json] [--future] [--device cpu]
                                               [--threads N]

One process: builds the preset (random weights; the speed does not depend on them), starts uvicorn on an
ephemeral 127.0.0.1 port, then times N in-process ``predict_chunk`` calls alternating with N requests from one
client (same seeds; the served chunk is checked bit-equal), then N requests spread over ``--clients``
concurrent clients. Every call uses its own seed, the synthetic observation of ``sawam predict`` and batch 1.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import threading
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, round(q / 100 * (len(xs) - 1))))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--wire", default="msgpack", choices=["msgpack", "json"])
    ap.add_argument("--future", action="store_true", help="also return the decoded future RGB-D")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from sawam.cli import _parse_overrides
    from sawam.client import PolicyClient
    from sawam.config import preset
    from sawam.depth import DepthCodec
    from sawam.policy import SAWAMPolicy
    from sawam.serve.protocol import pack
    from sawam.serve.server import ServerThread, create_app
    from sawam.synthetic import synthetic_observation

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = preset(args.preset)
    cfg = cfg.replace(**_parse_overrides(args.set)) if args.set else cfg
    codec = None
    if cfg.policy.with_depth:
        codec = DepthCodec.fit(synthetic_observation(cfg, seed=1000, batch=4)["depth"], mode=cfg.policy.depth_mode)
    policy = SAWAMPolicy.build(cfg, codec=codec).to(args.device)
    obs = synthetic_observation(cfg, seed=0)
    n, kw = args.requests, {"return_future": args.future}

    with ServerThread(create_app(policy)) as srv:
        client = PolicyClient(srv.url, wire=args.wire)
        for i in range(args.warmup):
            policy.predict_chunk(obs, seed=i, **kw)
            client.predict_chunk(obs, seed=i, **kw)
        # in-process and served calls alternate, so a busy machine slows both alike
        local, seq, model = [], [], []
        for i in range(n):
            t = time.perf_counter()
            ref = policy.predict_chunk(obs, seed=i, **kw)["actions"]
            if args.device != "cpu":
                torch.cuda.synchronize()
            local.append(time.perf_counter() - t)
            t = time.perf_counter()
            got = client.predict_chunk(obs, seed=i, **kw)
            seq.append(time.perf_counter() - t)
            model.append(client.last_timing["model_ms"] / 1e3)
            assert np.array_equal(got["actions"], ref.cpu().numpy()), "served chunk differs from the in-process one"

        conc, errors, lock = [], [], threading.Lock()
        per = [n // args.clients + (k < n % args.clients) for k in range(args.clients)]

        def worker(k):
            with PolicyClient(srv.url, wire=args.wire) as c:
                for j in range(per[k]):
                    t = time.perf_counter()
                    try:
                        c.predict_chunk(obs, seed=j, **kw)
                    except Exception as e:  # noqa: BLE001 -- counted and reported
                        errors.append(e)
                    with lock:
                        conc.append(time.perf_counter() - t)

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(args.clients)]
        t0 = time.perf_counter()
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        conc_total = time.perf_counter() - t0
        client.close()

    req_bytes = len(pack({"v": 1, "obs": {**obs, "depth_unit": "m"}}, client.ctype))
    ms = lambda s: f"{1e3 * s:8.2f} ms"
    med_local, p50 = statistics.median(local), pct(seq, 50)
    print(f"policy: preset={cfg.name} image={cfg.policy.image_size[0]}x{cfg.policy.image_size[1]} "
          f"cameras={len(cfg.policy.cameras)} depth={cfg.policy.with_depth} chunk={cfg.policy.action_horizon}x"
          f"{cfg.policy.action_dim} future={args.future} device={args.device} torch_threads={torch.get_num_threads()} "
          f"wire={args.wire} request={req_bytes / 1024:.1f} KiB; N={n} per measurement")
    print(f"in-process predict_chunk : median {ms(med_local)}  p99 {ms(pct(local, 99))}  "
          f"=> {1 / med_local:7.1f} calls/s")
    print(f"served, 1 client         : p50 {ms(p50)}  p99 {ms(pct(seq, 99))}  => {n / sum(seq):7.1f} req/s "
          f"(server-side model time p50 {ms(pct(model, 50))})")
    print(f"served, {args.clients} clients        : p50 {ms(pct(conc, 50))}  p99 {ms(pct(conc, 99))}  "
          f"=> {n / conc_total:7.1f} req/s, errors {len(errors)}")
    print(f"serving overhead         : {1e3 * (p50 - med_local):+.2f} ms per request at p50 "
          f"(served p50 / in-process median = {p50 / med_local:.3f}x); HTTP + encoding alone "
          f"(latency - server model time, paired) p50 {ms(pct([a - b for a, b in zip(seq, model)], 50)).strip()}")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
