"""A real uvicorn server on an ephemeral loopback port: a bounded load test, client disconnects, slow clients,
deadlines, the CLI. Nothing waits on a clock: tests hold the model on an event (``Guard``), read sockets until
the server closes them, or wait for a server counter; the timeouts they use are generous upper bounds."""
import argparse
import json
import socket
import threading
import time

import httpx
import numpy as np
import pytest

from sawam.client import PolicyClient, PolicyServerError
from sawam.serve.cli import build_app, register
from sawam.serve.protocol import MSGPACK, pack
from sawam.serve.server import ServerThread, create_app
from tests.helpers import numpy_obs, synthetic_batch

N_CLIENTS, N_REQUESTS = 4, 6


@pytest.fixture(scope="module")
def observations(policy):
    return [numpy_obs(synthetic_batch(policy.cfg, batch=1, seed=s, future=False)) for s in range(3)]


class Guard:
    """Wraps predict_chunk and records the most calls ever in flight at once; with a ``gate`` every call
    waits for that event (the test opens it) before running the model."""

    def __init__(self, fn, gate: threading.Event | None = None):
        self.fn, self.gate, self.active, self.peak, self.calls = fn, gate, 0, 0, 0
        self.cond = threading.Condition()

    def __call__(self, *a, **kw):
        with self.cond:
            self.active += 1
            self.calls += 1
            self.peak = max(self.peak, self.active)
            self.cond.notify_all()
        try:
            if self.gate is not None and not self.gate.wait(120):
                raise RuntimeError("the test never opened the gate")
            return self.fn(*a, **kw)
        finally:
            with self.cond:
                self.active -= 1
                self.cond.notify_all()

    def wait(self, calls: int | None = None, idle: bool = False) -> None:
        """Block until ``calls`` model calls have started (or, ``idle``, none is running)."""
        with self.cond:
            assert self.cond.wait_for(lambda: (calls is None or self.calls >= calls) and (not idle or not self.active),
                                      timeout=120)


def wait_for_counter(url: str, name: str, value: int) -> dict:
    """Poll ``/health`` until counter ``name`` reaches ``value`` (the server's own record of an event)."""
    end = time.monotonic() + 60
    while (health := httpx.get(f"{url}/health").json())[name] < value:
        assert time.monotonic() < end, (name, health)
        time.sleep(0.01)
    return health


def read_until_closed(s: socket.socket) -> bytes:
    """Everything the server sends until it closes the connection (a generous bound against hanging)."""
    s.settimeout(60)
    data = b""
    while chunk := s.recv(65536):
        data += chunk
    return data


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
    """Before: a 0.3 s model delay raced a 0.1 s client timeout and a 0.8 s sleep; now the model is held on an
    event while clients vanish, so the order of events is fixed on any machine."""
    body = pack({"v": 2, "seed": 0, "obs": {**observations[0], "depth_unit": "m"}}, MSGPACK)
    gate = threading.Event()
    guard = Guard(policy.predict_chunk, gate)
    policy.predict_chunk = guard
    try:
        with ServerThread(create_app(policy)) as srv:
            head = (f"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: {MSGPACK}\r\n"
                    f"Content-Length: {len(body)}\r\n\r\n")
            _raw_http(srv.port, head, body[: len(body) // 3]).close()  # gone while uploading
            wait_for_counter(srv.url, "disconnects", 1)
            gone = _raw_http(srv.port, head, body)
            guard.wait(calls=1)  # its model call started (and holds at the gate)
            gone.close()  # gone while the model runs
            with pytest.raises(httpx.TimeoutException):  # a client that gives up waiting for the held model
                httpx.post(f"{srv.url}/act", content=body, headers={"Content-Type": MSGPACK}, timeout=0.5)
            gate.set()
            with PolicyClient(srv.url) as c:  # queued behind both abandoned requests, then served
                got = c.predict_chunk(observations[0], seed=0)["actions"]
                assert c.health()["status"] == "ok" and c.health()["errors_5xx"] == 0
    finally:
        del policy.predict_chunk
    assert np.array_equal(got, policy.predict_chunk(observations[0], seed=0)["actions"].numpy())
    assert guard.peak == 1 and guard.calls == 3


def test_slow_and_idle_connections_are_closed_after_their_timeouts(policy, observations):
    """Before: idle sockets, headers that never end and a truncated body were held as long as the client liked
    (here: until the 60 s read bound, failing the test)."""
    body = pack({"v": 2, "seed": 0, "obs": {**observations[0], "depth_unit": "m"}}, MSGPACK)
    app = create_app(policy, header_timeout_s=0.5, body_timeout_s=0.5)
    with ServerThread(app) as srv:
        def connect(data: bytes) -> socket.socket:
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=60)
            s.sendall(data)
            return s

        idle = [connect(b"") for _ in range(3)]
        slow = [connect(b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Le") for _ in range(3)]
        head = f"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: {MSGPACK}\r\nContent-Length: {len(body)}\r\n\r\n"
        truncated = [connect(head.encode() + body[:100]) for _ in range(3)]
        assert all(read_until_closed(s) == b"" for s in idle)  # closed without a word: they never asked
        for s in slow:
            reply = read_until_closed(s)
            assert reply.startswith(b"HTTP/1.1 408") and b"--header-timeout" in reply, reply
        for s in truncated:
            status, _, rest = read_until_closed(s).partition(b"\r\n")
            err = json.loads(rest.split(b"\r\n\r\n", 1)[1])["error"]
            assert status.startswith(b"HTTP/1.1 408") and err["field"] == "body" and "100 of" in err["message"], err
        health = httpx.get(f"{srv.url}/health").json()
        assert health["header_timeouts"] == 6 and health["errors_4xx"] == 3
        with PolicyClient(srv.url) as c:
            assert np.array_equal(c.predict_chunk(observations[0], seed=0)["actions"],
                                  policy.predict_chunk(observations[0], seed=0)["actions"].numpy())
    for s in idle + slow + truncated:
        s.close()


def test_open_connections_are_capped(policy):
    app = create_app(policy, max_connections=4, idle_timeout_s=60, header_timeout_s=60)
    with ServerThread(app) as srv:
        held = []
        for _ in range(4):  # each completes a request, so the server has surely counted it, then idles
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=60)
            s.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
            assert s.recv(65536).startswith(b"HTTP/1.1 200")
            held.append(s)
        extra = socket.create_connection(("127.0.0.1", srv.port), timeout=60)
        reply = read_until_closed(extra)
        assert reply.startswith(b"HTTP/1.1 503") and b"at most 4 open connections" in reply, reply
        for s in held:
            s.close()
        end = time.monotonic() + 60  # once the server has seen the closes, a new connection is served again
        while (r := httpx.get(f"{srv.url}/health")).status_code == 503:
            assert time.monotonic() < end
            time.sleep(0.01)
        assert r.json()["connections_refused"] >= 1 and r.json()["status"] == "ok"


def test_a_request_past_its_deadline_gets_504_and_stops_the_model(policy, observations):
    """Before: a request held the single worker as long as it ran (batch 16, 64 steps, future: ~15 s)."""
    obs = observations[0]
    gate = threading.Event()
    guard = Guard(policy.predict_chunk, gate)
    steps = []
    counter = policy.denoiser.register_forward_hook(lambda *a: steps.append(threading.current_thread().name))
    policy.predict_chunk = guard
    outcomes = {}
    try:
        with ServerThread(create_app(policy, request_timeout_s=1.0)) as srv, PolicyClient(srv.url) as c:
            c.reset(seed=3)

            def held():  # runs into the gate: the worker holds it past its deadline
                try:
                    c.select_action(obs)
                except PolicyServerError as e:
                    outcomes["held"] = e

            t = threading.Thread(target=held)
            t.start()
            guard.wait(calls=1)
            queued = httpx.post(f"{srv.url}/act", content=pack({"v": 2, "seed": 0, "obs": {**obs, "depth_unit": "m"}}),
                                headers={"Content-Type": MSGPACK}, timeout=60)  # waits behind it, past its deadline
            assert queued.status_code == 504 and "deadline of 1 s" in queued.json()["error"]["message"]
            assert "held" not in outcomes  # its model call runs (held at the gate): the answer waits for it
            gate.set()  # the held call goes on to the model, which stops at its first denoising step
            t.join(60)
            assert outcomes["held"].status == 504 and "session is unchanged" in outcomes["held"].message
            guard.wait(idle=True)
            assert guard.calls == 1 and not [n for n in steps if n.startswith("sawam-model")]
            assert c.health()["deadline_exceeded"] == 2
            got = [c.select_action(obs) for _ in range(2)]  # the session is as it was before the aborted request
    finally:
        del policy.predict_chunk
        counter.remove()
    policy.reset(seed=3)
    assert all(np.array_equal(g, policy.select_action(obs).numpy()) for g in got)


def test_a_full_queue_answers_503(policy, observations):
    body = pack({"v": 2, "seed": 0, "obs": {**observations[0], "depth_unit": "m"}})
    gate = threading.Event()
    guard = Guard(policy.predict_chunk, gate)
    policy.predict_chunk = guard
    try:
        with ServerThread(create_app(policy, max_pending=1)) as srv:
            first = {}
            t = threading.Thread(target=lambda: first.update(r=httpx.post(
                f"{srv.url}/act", content=body, headers={"Content-Type": MSGPACK}, timeout=60)))
            t.start()
            guard.wait(calls=1)
            r = httpx.post(f"{srv.url}/act", content=body, headers={"Content-Type": MSGPACK}, timeout=60)
            assert r.status_code == 503 and "server busy" in r.json()["error"]["message"]
            gate.set()
            t.join(60)
            assert first["r"].status_code == 200
    finally:
        del policy.predict_chunk


def test_cli_serve_loads_a_saved_policy(policy, observations, tmp_path):
    path = policy.save_pretrained(tmp_path / "pol")
    parser = argparse.ArgumentParser(prog="sawam")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["serve", "--policy", str(path), "--token", "t", "--max-body-mb", "1", "--device", "cpu",
                              "--request-timeout", "5", "--max-num-steps", "8", "--header-timeout", "2.5",
                              "--text-cache-mb", "0.5"])
    assert (args.host, args.port, args.fn.__name__) == ("127.0.0.1", 8777, "cmd_serve")
    app = build_app(args)
    assert app.state.service.meta.max_body_bytes == 1 << 20
    lim = app.state.limits
    assert (lim.request_timeout_s, lim.max_num_steps, lim.header_timeout_s, lim.text_cache_bytes) == (5, 8, 2.5, 1 << 19)
    assert lim.max_sessions == 64 and lim.body_timeout_s == 30
    with ServerThread(app) as srv, PolicyClient(srv.url, token="t") as c:
        assert c.metadata.cameras == policy.cfg.policy.cameras
        assert np.array_equal(c.predict_chunk(observations[1], seed=4)["actions"],
                              policy.predict_chunk(observations[1], seed=4)["actions"].numpy())
    exposed = parser.parse_args(["serve", "--policy", str(path), "--host", "0.0.0.0"])
    with pytest.raises(ValueError, match="without a token"):
        build_app(exposed)


@pytest.mark.parametrize("flags, message", [
    (["--max-sessions", "0"], r"max_sessions \(--max-sessions\) must be an integer >= 1, got 0"),
    (["--max-batch", "0"], r"--max-batch\) must be an integer >= 1, got 0"),
    (["--max-body-mb", "nan"], "--max-body-mb must be a finite number of MiB > 0, got nan"),
    (["--max-body-mb", "-1"], "--max-body-mb must be a finite number of MiB > 0"),
    (["--session-ttl", "inf"], r"--session-ttl\) must be a finite number"),
    (["--request-timeout", "0"], r"--request-timeout\) must be > 0 seconds"),
    (["--max-pending", "0"], r"--max-pending\) must be an integer >= 1"),
    (["--port", "70000"], r"--port must be in \[0, 65535\]"),
])
def test_cli_checks_its_settings_before_loading_the_policy(flags, message, tmp_path):
    """Before: --max-sessions 0 made every request a 500, --max-batch 0 a 422, --max-body-mb nan a raw
    ValueError from int(); now each stops the start with a message naming the flag (the policy folder does
    not exist: loading it would raise FileNotFoundError instead)."""
    parser = argparse.ArgumentParser(prog="sawam")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["serve", "--policy", str(tmp_path / "missing"), *flags])
    with pytest.raises(ValueError, match=message):
        build_app(args)
