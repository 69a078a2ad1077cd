"""Serving on loopback: overhead (``speed``, default), and the server's bounds (``fuzz``, ``slow``, ``memory``).

    .venv/bin/python benchmarks/bench_serve.py [--mode speed] [--preset tiny] [--set KEY=VALUE ...]
                                               [--requests 200] [--clients 4] [--wire msgpack|json] [--future]
                                               [--device cpu] [--threads N]
    .venv/bin/python benchmarks/bench_serve.py --mode fuzz   [--per-category 200] [--max-seconds 300]
    .venv/bin/python benchmarks/bench_serve.py --mode slow   [--connections 90] [--timeout 1] [--flood 300]
    .venv/bin/python benchmarks/bench_serve.py --mode memory [--instructions 800] [--long 16] [--text-cache-mb 8]

One process: builds the preset (random weights; neither speed nor bounds depend on them) and starts uvicorn on
an ephemeral 127.0.0.1 port (never another address). ``speed`` times N in-process ``predict_chunk`` calls
alternating with N requests from one client (same seeds; the served chunk is checked bit-equal), then N
requests spread over ``--clients`` concurrent clients (the synthetic observation of ``sawam predict``, batch
1). ``fuzz`` sends the seeded malformed requests of ``tests/serve/fuzz_cases.py`` (at most ``--per-category``
each, stopping after ``--max-seconds``) and counts answers by class per category: the goal is no 5xx and a
named field on every 4xx. ``slow`` opens ``--connections`` sockets (a third idle, a third with headers that
never end, a third with a truncated body), waits ``--timeout`` + 2 s and counts the ones the server still
holds (goal 0), times a normal request meanwhile, then opens ``--flood`` more at once and counts those
refused. ``memory`` sends ``--instructions`` distinct instructions (batches of 16, one denoising step) and
``--long`` requests with a distinct 1 MiB instruction, and reports the process's RSS and the instruction
cache's size (goal: bounded). Every mode also runs against older servers (it passes only the limits the
server knows): ``PYTHONPATH=/path/to/other/src`` selects the code under test.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("sawam") is None:  # else PYTHONPATH (or an install) chose the sawam to measure
    sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(1, str(ROOT))  # tests.serve.fuzz_cases (numpy + msgpack only)


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, round(q / 100 * (len(xs) - 1))))]


def build(args):
    """The seeded random policy of ``--preset`` / ``--set`` and its synthetic observation."""
    import torch

    from sawam.config import preset
    from sawam.depth_fit import depth_codec_for
    from sawam.overrides import parse_overrides
    from sawam.policy import SAWAMPolicy
    from sawam.synthetic import synthetic_observation

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = preset(args.preset)
    cfg = cfg.replace(**parse_overrides(args.set)) if args.set else cfg
    codec = depth_codec_for(cfg, synthetic_observation(cfg, seed=1000, batch=4)["depth"])
    return SAWAMPolicy.build(cfg, codec=codec).to(args.device), synthetic_observation(cfg, seed=0)


def make_app(policy, **limits):
    """``create_app`` with the ``limits`` this server knows; returns (app, the names it did not know)."""
    from sawam.serve.server import create_app

    unknown = []
    while True:
        try:
            return create_app(policy, **limits), unknown
        except TypeError as e:  # an older server without that limit
            name = next((k for k in limits if repr(k) in str(e)), None)
            if name is None:
                raise
            unknown.append(name)
            limits.pop(name)


def server_line(srv_url: str) -> tuple[dict, str]:
    import httpx

    meta = httpx.get(f"{srv_url}/metadata").json()
    return meta, f"server protocol v{meta.get('protocol_version')}, sawam from {Path(sys.modules['sawam'].__file__).parent}"


def run_speed(args, policy, obs) -> int:
    import numpy as np
    import torch

    from sawam.client import PolicyClient
    from sawam.serve.protocol import PROTOCOL_VERSION, pack
    from sawam.serve.server import ServerThread, create_app

    cfg = policy.cfg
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

    req_bytes = len(pack({"v": PROTOCOL_VERSION, "obs": {**obs, "depth_unit": "m"}}, client.ctype))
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


def run_fuzz(args, policy, obs) -> int:
    import httpx

    from sawam.serve.server import ServerThread
    from tests.serve import fuzz_cases

    app, _ = make_app(policy)
    counts: dict[str, dict[str, int]] = {c: dict.fromkeys(("tried", "2xx", "4xx", "5xx", "4xx_no_field",
                                                           "no_answer"), 0) for c in fuzz_cases.CATEGORIES}
    examples: dict[str, str] = {}
    t0 = time.perf_counter()
    with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=60) as http:
        meta, line = server_line(srv.url)
        for category, method, path, headers, body in fuzz_cases.cases(meta, args.per_category, seed=args.seed):
            if time.perf_counter() - t0 > args.max_seconds:
                print(f"stopped after --max-seconds {args.max_seconds}")
                break
            c = counts[category]
            c["tried"] += 1
            try:
                r = http.request(method, path, content=body, headers=headers)
            except httpx.HTTPError as e:
                c["no_answer"] += 1
                examples.setdefault(category, f"no answer: {type(e).__name__}")
                continue
            cls = f"{r.status_code // 100}xx"
            c[cls if cls in c else "4xx"] += 1
            if r.status_code >= 500:
                examples.setdefault(category, f"{path} {r.status_code}: {r.text[:160]}")
            elif r.status_code >= 400:
                try:
                    named = bool(r.json()["error"].get("field"))
                except (ValueError, KeyError, TypeError, AttributeError):
                    named = False
                c["4xx_no_field"] += not named
        health = http.get("/health").json()
    print(f"fuzz: {line}; seed {args.seed}, at most {args.per_category} per category, "
          f"{time.perf_counter() - t0:.1f} s")
    print(f"{'category':10s} " + " ".join(f"{k:>12s}" for k in next(iter(counts.values()))))
    for cat, c in counts.items():
        print(f"{cat:10s} " + " ".join(f"{v:12d}" for v in c.values()))
    total = {k: sum(c[k] for c in counts.values()) for k in next(iter(counts.values()))}
    print(f"{'total':10s} " + " ".join(f"{v:12d}" for v in total.values()))
    print(f"server /health: errors_4xx {health['errors_4xx']} errors_5xx {health['errors_5xx']}")
    for cat, ex in examples.items():
        print(f"  first 5xx / no answer in {cat}: {ex}")
    return 1 if total["5xx"] or total["no_answer"] else 0


def _still_open(s: socket.socket) -> bool:
    """True while the server keeps ``s`` open (drains whatever it sent, e.g. a 408, without blocking)."""
    s.setblocking(False)
    try:
        while s.recv(65536):
            pass
        return False
    except BlockingIOError:
        return True
    except OSError:
        return False


def run_slow(args, policy, obs) -> int:
    import httpx

    from sawam.serve.protocol import MSGPACK, PROTOCOL_VERSION, pack
    from sawam.serve.server import ServerThread

    app, unknown = make_app(policy, header_timeout_s=args.timeout, body_timeout_s=args.timeout)
    body = pack({"v": PROTOCOL_VERSION, "seed": 0, "obs": {**obs, "depth_unit": "m"}}, MSGPACK)
    head = f"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: {MSGPACK}\r\nContent-Length: {len(body)}\r\n\r\n"
    kinds = {"idle": b"", "slow headers": b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Le",
             "truncated body": head.encode() + body[:100]}
    with ServerThread(app) as srv:
        _, line = server_line(srv.url)
        socks = {k: [] for k in kinds}
        for i in range(args.connections):
            kind = list(kinds)[i % len(kinds)]
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
            s.sendall(kinds[kind])
            socks[kind].append(s)
        t_open = time.perf_counter()
        lat = []
        for _ in range(5):  # a normal client meanwhile
            t = time.perf_counter()
            r = httpx.post(f"{srv.url}/act", content=body, headers={"Content-Type": MSGPACK}, timeout=60)
            lat.append((time.perf_counter() - t, r.status_code))
        time.sleep(max(0.0, args.timeout + 2.0 - (time.perf_counter() - t_open)))
        held = {k: sum(_still_open(s) for s in v) for k, v in socks.items()}
        waited = time.perf_counter() - t_open
        health = httpx.get(f"{srv.url}/health").json()  # before the flood fills the connection table
        flood = [socket.create_connection(("127.0.0.1", srv.port), timeout=10) for _ in range(args.flood)]
        time.sleep(args.timeout / 2)  # time to answer them, not to time them out
        refused = sum(not _still_open(s) for s in flood)
        for s in flood + [s for v in socks.values() for s in v]:
            s.close()
    print(f"slow: {line}; header/body timeout {args.timeout:g} s"
          + (f" (not supported by this server: {', '.join(unknown)})" if unknown else ""))
    for kind, n in held.items():
        print(f"{kind:15s}: {len(socks[kind]):3d} opened, {n:3d} still held {waited:.1f} s later")
    print(f"{'total':15s}: {args.connections:3d} opened, {sum(held.values()):3d} still held")
    print(f"normal requests meanwhile: statuses {[c for _, c in lat]}, p50 {1e3 * pct([t for t, _ in lat], 50):.1f} ms")
    print(f"flood of {args.flood} idle connections: {refused} refused at once, {args.flood - refused} held "
          f"(limit: {getattr(app.state, 'limits', None) and app.state.limits.max_connections or 'none'}); "
          f"server counters before the flood: header_timeouts {health.get('header_timeouts', 'n/a')}, "
          f"errors_4xx {health.get('errors_4xx')}")
    return 1 if sum(held.values()) else 0


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _cache_mb(cache) -> float:
    """Embedding + mask + instruction bytes of the rows ``cache`` holds (from its public texts and encoder)."""
    row = cache.encoder.max_tokens * (4 * cache.encoder.dim + 1)
    return sum(row + len(t.encode()) for t in cache.texts) / 2**20


def run_memory(args, policy, obs) -> int:
    import httpx
    import numpy as np

    from sawam.serve.protocol import MSGPACK, PROTOCOL_VERSION, pack
    from sawam.serve.server import ServerThread

    limits = {"text_cache_bytes": int(args.text_cache_mb * 2**20)} if args.text_cache_mb else {}
    app, unknown = make_app(policy, **limits)
    batch = 16
    rep = {k: ({c: np.repeat(np.asarray(x), batch, 0) for c, x in v.items()} if isinstance(v, dict) else
               np.repeat(np.asarray(v), batch, 0)) for k, v in obs.items() if k != "instruction"}
    statuses: dict[str, dict[int, int]] = {"distinct": {}, "long": {}}
    with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=120) as http:
        _, line = server_line(srv.url)
        cache = policy.text.cache
        post = lambda o: http.post("/act", content=pack({"v": PROTOCOL_VERSION, "seed": 0, "num_steps": 1,
                                                          "obs": {**o, "depth_unit": "m"}}, MSGPACK),
                                   headers={"Content-Type": MSGPACK})
        for _ in range(2):  # the model's batch-16 working set, so RSS growth below is what the server keeps
            post({**rep, "instruction": ["warm up"] * batch})
        rss0, t0 = _rss_mb(), time.perf_counter()
        marks, every = [], max(batch, args.instructions // 4 // batch * batch)
        for i in range(0, args.instructions, batch):
            texts = [f"instruction {j} of the benchmark: pick up object {j % 97}" for j in range(i, i + batch)]
            r = post({**rep, "instruction": texts})
            statuses["distinct"][r.status_code] = statuses["distinct"].get(r.status_code, 0) + 1
            if (i + batch) % every == 0:
                marks.append(f"{i + batch}: {_rss_mb():.0f} MiB / {len(cache)} cached")
        rss1, n1, mb1 = _rss_mb(), len(cache), _cache_mb(cache)
        for i in range(args.long):
            r = post({**obs, "instruction": f"{i} " + "x" * (1 << 20)})
            statuses["long"][r.status_code] = statuses["long"].get(r.status_code, 0) + 1
        rss2, n2, mb2 = _rss_mb(), len(cache), _cache_mb(cache)
    print(f"memory: {line}; text cache limit {args.text_cache_mb or 'default'} MiB"
          + (f" (not supported by this server: {', '.join(unknown)})" if unknown else "")
          + f"; {time.perf_counter() - t0:.1f} s")
    print(f"{args.instructions} distinct instructions (batches of {batch}): statuses {statuses['distinct']}; RSS "
          f"{rss0:.0f} -> {rss1:.0f} MiB (+{rss1 - rss0:.0f}); instruction cache {n1} entries, {mb1:.1f} MiB")
    print(f"  RSS after each quarter: {'; '.join(marks)}")
    print(f"{args.long} distinct 1 MiB instructions: statuses {statuses['long']}; RSS -> {rss2:.0f} MiB "
          f"(+{rss2 - rss1:.0f}); instruction cache {n2} entries, {mb2:.1f} MiB")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", default="speed", choices=["speed", "fuzz", "slow", "memory"])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    ap.add_argument("--requests", type=int, default=200, help="speed: requests per measurement")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--wire", default="msgpack", choices=["msgpack", "json"])
    ap.add_argument("--future", action="store_true", help="speed: also return the decoded future RGB-D")
    ap.add_argument("--per-category", type=int, default=200, help="fuzz: at most this many cases per category")
    ap.add_argument("--max-seconds", type=float, default=300.0, help="fuzz: stop after this long")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--connections", type=int, default=90, help="slow: slow / idle connections to open")
    ap.add_argument("--timeout", type=float, default=1.0, help="slow: the server's header and body timeouts")
    ap.add_argument("--flood", type=int, default=300, help="slow: idle connections opened at once afterwards")
    ap.add_argument("--instructions", type=int, default=800, help="memory: distinct instructions to send")
    ap.add_argument("--long", type=int, default=16, help="memory: requests with a distinct 1 MiB instruction")
    ap.add_argument("--text-cache-mb", type=float, default=0.0, help="memory: the server's cache bound (0: default)")
    args = ap.parse_args(argv)
    if min(args.connections, args.flood, args.per_category, args.instructions, args.long) < 0 or args.timeout <= 0:
        ap.error("counts must be >= 0 and --timeout > 0")
    policy, obs = build(args)
    return {"speed": run_speed, "fuzz": run_fuzz, "slow": run_slow, "memory": run_memory}[args.mode](args, policy, obs)


if __name__ == "__main__":
    sys.exit(main())
