"""A real uvicorn server on an ephemeral loopback port: a bounded load test, client disconnects, the CLI."""
import argparse
import socket
import threading
import time

import httpx
import numpy as np
import pytest
import torch

from sawam import SAWAMPolicy
from sawam.client import PolicyClient
from sawam.serve.cli import build_app, register
from sawam.serve.protocol import MSGPACK, pack
from sawam.serve.server import ServerThread, create_app
from tests.helpers import codec_for, micro_config, synthetic_batch

N_CLIENTS, N_REQUESTS = 4, 6


def numpy_obs(batch):
    conv = lambda v: v.numpy() if hasattr(v, "numpy") else v
    return {k: ({c: conv(x) for c, x in v.items()} if isinstance(v, dict) else conv(v)) for k, v in batch.items()}


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Intra-op threads spin-wait: on a shared 2-core runner one thread is several times faster."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def policy():
    cfg = micro_config()
    return SAWAMPolicy.build(cfg, codec=codec_for(cfg, synthetic_batch(cfg, batch=4, future=False)))


@pytest.fixture(scope="module")
def observations(policy):
    return [numpy_obs(synthetic_batch(policy.cfg, batch=1, seed=s, future=False)) for s in range(3)]


class Guard:
    """Wraps predict_chunk and records the most calls ever in flight at once."""

    def __init__(self, fn, delay: float = 0.0):
        self.fn, self.delay, self.active, self.peak, self.calls = fn, delay, 0, 0, 0
        self.lock = threading.Lock()

    def __call__(self, *a, **kw):
        with self.lock:
            self.active += 1
            self.calls += 1
            self.peak = max(self.peak, self.active)
        try:
            time.sleep(self.delay)
            return self.fn(*a, **kw)
        finally:
            with self.lock:
                self.active -= 1


def test_concurrent_clients_match_the_local_policy(policy, observations):
    jobs = [(i % len(observations), 100 + i) for i in range(N_REQUESTS)]
    ref_chunks = {(o, s): policy.predict_chunk(observations[o], seed=s)["actions"].numpy() for o, s in jobs}
    ref_steps = {}
    for seed in (1, 2):
        policy.reset(seed=seed)
        ref_steps[seed] = [policy.select_action(observations[0]).numpy() for _ in range(N_REQUESTS)]
    guard = Guard(policy.predict_chunk)
    policy.predict_chunk = guard
    errors, results = [], {}
    try:
        with ServerThread(create_app(policy)) as srv:
            def chunk_client(k):
                with PolicyClient(srv.url, timeout=60) as c:
                    results[k] = [(job, c.predict_chunk(observations[job[0]], seed=job[1])["actions"]) for job in jobs]

            def step_client(k, seed):
                with PolicyClient(srv.url, timeout=60) as c:
                    c.reset(seed=seed)
                    results[k] = [c.select_action(observations[0]) for _ in range(N_REQUESTS)]

            def run(fn, *args):
                try:
                    fn(*args)
                except Exception as e:  # noqa: BLE001 -- collected, asserted empty
                    errors.append(e)

            threads = [threading.Thread(target=run, args=(chunk_client, k)) for k in range(N_CLIENTS - 2)]
            threads += [threading.Thread(target=run, args=(step_client, f"step{s}", s)) for s in (1, 2)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(timeout=120)
            health = httpx.get(f"{srv.url}/health").json()
    finally:
        del policy.predict_chunk
    assert not errors, errors
    for k in range(N_CLIENTS - 2):
        assert len(results[k]) == N_REQUESTS
        for job, actions in results[k]:
            assert np.array_equal(actions, ref_chunks[job]), job
    for seed in (1, 2):
        assert all(np.array_equal(g, r) for g, r in zip(results[f"step{seed}"], ref_steps[seed]))
    assert guard.peak == 1  # model calls never overlapped
    assert guard.calls == (N_CLIENTS - 2) * N_REQUESTS + 2 * (-(-N_REQUESTS // policy.cfg.policy.n_exec))
    assert health["errors_4xx"] == health["errors_5xx"] == 0


def _raw_http(port: int, head: str, body: bytes) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.sendall(head.encode() + body)
    return s


def test_server_survives_clients_disconnecting_mid_request(policy, observations):
    body = pack({"v": 1, "seed": 0, "obs": {**observations[0], "depth_unit": "m"}}, MSGPACK)
    guard = Guard(policy.predict_chunk, delay=0.3)
    policy.predict_chunk = guard
    try:
        with ServerThread(create_app(policy)) as srv:
            head = (f"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: {MSGPACK}\r\n"
                    f"Content-Length: {len(body)}\r\n\r\n")
            _raw_http(srv.port, head, body[: len(body) // 3]).close()  # gone while uploading
            _raw_http(srv.port, head, body).close()  # gone while the model runs
            with pytest.raises(httpx.TimeoutException):  # a client that gives up waiting
                httpx.post(f"{srv.url}/act", content=body, headers={"Content-Type": MSGPACK}, timeout=0.1)
            time.sleep(0.8)
            with PolicyClient(srv.url) as c:
                got = c.predict_chunk(observations[0], seed=0)["actions"]
                assert c.health()["status"] == "ok"
    finally:
        del policy.predict_chunk
    assert np.array_equal(got, policy.predict_chunk(observations[0], seed=0)["actions"].numpy())
    assert guard.peak == 1


def test_cli_serve_loads_a_saved_policy(policy, observations, tmp_path):
    path = policy.save_pretrained(tmp_path / "pol")
    parser = argparse.ArgumentParser(prog="sawam")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["serve", "--policy", str(path), "--token", "t", "--max-body-mb", "1", "--device", "cpu"])
    assert (args.host, args.port, args.fn.__name__) == ("127.0.0.1", 8777, "cmd_serve")
    app = build_app(args)
    assert app.state.service.meta.max_body_bytes == 1 << 20
    with ServerThread(app) as srv, PolicyClient(srv.url, token="t") as c:
        assert c.metadata().cameras == policy.cfg.policy.cameras
        assert np.array_equal(c.predict_chunk(observations[1], seed=4)["actions"],
                              policy.predict_chunk(observations[1], seed=4)["actions"].numpy())
    exposed = parser.parse_args(["serve", "--policy", str(path), "--host", "0.0.0.0"])
    with pytest.raises(ValueError, match="without a token"):
        build_app(exposed)
