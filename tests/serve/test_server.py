"""The policy server in-process (fastapi TestClient): parity with the local policy, sessions, and every 4xx path."""
import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from sawam import SAWAMPolicy
from sawam.client import PolicyClient, PolicyServerError
from sawam.serve.protocol import JSON, MSGPACK, pack
from sawam.serve.server import create_app
from tests.helpers import codec_for, micro_config, synthetic_batch

TOKEN = "s3cret"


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
def obs(policy):
    return numpy_obs(synthetic_batch(policy.cfg, batch=1, future=False))


def numpy_obs(batch):
    conv = lambda v: v.numpy() if hasattr(v, "numpy") else v
    return {k: ({c: conv(x) for c, x in v.items()} if isinstance(v, dict) else conv(v)) for k, v in batch.items()}


@pytest.fixture(scope="module")
def http(policy):
    with TestClient(create_app(policy, token=TOKEN, max_body_bytes=200_000)) as tc:
        yield tc


@pytest.fixture()
def client(http):
    return PolicyClient(http_client=http, token=TOKEN)


def raw(obs, **fields):
    return {"v": 1, "obs": {**obs, "depth_unit": "m"}, **fields}


def post(http, payload, ctype=MSGPACK, token=TOKEN, path="/act"):
    headers = {"Content-Type": ctype, **({"Authorization": f"Bearer {token}"} if token else {})}
    return http.post(path, content=payload if isinstance(payload, bytes) else pack(payload, ctype), headers=headers)


def test_metadata_describes_the_policy(client, policy):
    meta = client.metadata()
    pc = policy.cfg.policy
    assert meta.cameras == pc.cameras and meta.image_size == pc.image_size and meta.with_depth
    assert (meta.action_dim, meta.proprio_dim, meta.action_horizon, meta.n_exec) == (7, 9, 8, 4)
    assert meta.depth_bounds_m == policy.codec.bounds and set(meta.depth_units) == {"m", "mm"}
    assert meta.max_body_bytes == 200_000 and meta.protocol_version == 1


@pytest.mark.parametrize("wire", ["msgpack", "json"])
def test_chunks_match_the_local_policy_bit_for_bit(http, policy, obs, wire):
    client = PolicyClient(http_client=http, token=TOKEN, wire=wire)
    for seed in (0, 7):
        got = client.predict_chunk(obs, seed=seed, return_future=True)
        ref = policy.predict_chunk(obs, seed=seed, return_future=True)
        assert got["actions"].dtype == np.float32 and np.array_equal(got["actions"], ref["actions"].numpy())
        assert np.array_equal(got["value"], ref["value"].numpy())
        for cam in policy.cfg.policy.cameras:
            assert np.array_equal(got["future_rgb"][cam], ref["future_rgb"][cam].numpy())
            assert np.array_equal(got["future_depth"][cam], ref["future_depth"][cam].numpy())
        assert np.array_equal(got["future_proprio"], ref["future_proprio"].numpy())
    mm = client.predict_chunk(obs, seed=7, return_future=True, future_depth_unit="mm")["future_depth"]["wrist"]
    assert np.abs(mm - ref["future_depth"]["wrist"].numpy()).max() <= 5e-4 + 1e-6  # rounded to whole millimetres


def test_select_action_sessions_follow_local_select_action(http, policy, obs):
    a, b = PolicyClient(http_client=http, token=TOKEN), PolicyClient(http_client=http, token=TOKEN)
    a.reset(seed=5)
    b.reset(seed=9)
    got_a, got_b = [], []
    for _ in range(6):  # interleaved sessions keep separate queues and noise streams
        got_a.append(a.select_action(obs))
        got_b.append(b.select_action(obs))
    for seed, got in ((5, got_a), (9, got_b)):
        policy.reset(seed=seed)
        ref = [policy.select_action(obs).numpy() for _ in range(6)]
        assert all(g.shape == (1, 7) and np.array_equal(g, r) for g, r in zip(got, ref))
    fresh = PolicyClient(http_client=http, token=TOKEN)  # a new session = a freshly loaded policy's stream
    policy.reset()
    assert np.array_equal(fresh.predict_chunk(obs)["actions"], policy.predict_chunk(obs)["actions"].numpy())


def test_real_sensor_depth_in_millimetres(client, policy, obs):
    mm = {c: np.round(d * 1000).astype(np.uint16) for c, d in obs["depth"].items()}
    metres = {c: np.where(d > 0, d.astype(np.float32) * np.float32(0.001), 0).astype(np.float32) for c, d in mm.items()}
    got = client.predict_chunk({**obs, "depth": mm}, seed=1)["actions"]  # uint16 -> unit "mm" declared by the client
    assert np.array_equal(got, policy.predict_chunk({**obs, "depth": metres}, seed=1)["actions"].numpy())
    holes = {c: np.where(np.isnan(d), 0, d).astype(np.float32) for c, d in obs["depth"].items()}
    nan = {c: np.where(d == 0, np.nan, d).astype(np.float32) for c, d in obs["depth"].items()}
    assert np.array_equal(client.predict_chunk({**obs, "depth": nan}, seed=1)["actions"],
                          client.predict_chunk({**obs, "depth": holes}, seed=1)["actions"])  # NaN holes masked like 0


def _bad_cases(obs):
    d = obs["depth"]["wrist"]
    p = obs["proprio"].copy()
    p[0, 2] = np.nan
    return {
        "missing camera": ({"rgb": {"wrist": obs["rgb"]["wrist"]}}, "obs.rgb has no camera 'agentview'"),
        "rgb dtype": ({"rgb": {**obs["rgb"], "wrist": obs["rgb"]["wrist"].astype(np.float32)}}, "expected uint8"),
        "rgb shape": ({"rgb": {**obs["rgb"], "wrist": obs["rgb"]["wrist"][:, :, :16]}}, r"rgb/wrist: expected 32x32"),
        "rgb rank": ({"rgb": {**obs["rgb"], "wrist": obs["rgb"]["wrist"][0]}}, "expected shape B,3,H,W"),
        "proprio NaN": ({"proprio": p}, "obs.proprio: contains NaN"),
        "proprio shape": ({"proprio": obs["proprio"][:, :5]}, r"expected shape \(1, 9\)"),
        "proprio dtype": ({"proprio": obs["proprio"].astype(np.int64)}, "obs.proprio: expected float32"),
        "depth size": ({"depth": {**obs["depth"], "wrist": d[:, :16, :16]}}, "matching rgb/wrist"),
        "depth missing": ({"depth": {"wrist": d}}, "obs.depth has no camera 'agentview'"),
        "uint16 as m": ({"depth": {c: v.astype(np.uint16) for c, v in obs["depth"].items()}}, "declare depth_unit='mm'"),
        "float as mm": ({"depth_unit": "mm"}, "'mm' needs uint16"),
        "no unit": ({"depth_unit": None}, "depth_unit must be declared"),
        "mm values in m": ({"depth": {c: v * 1000 for c, v in obs["depth"].items()}}, "wrong depth_unit"),
        "m values in mm": ({"depth_unit": "mm", "depth": {c: np.ceil(v).astype(np.uint16) for c, v in obs["depth"].items()}},
                           "wrong depth_unit"),
        "instruction": ({"instruction": ["a", "b"]}, "obs.instruction"),
        "unknown key": ({"colour": 1}, "unknown observation keys"),
        "batch": ({"proprio": np.zeros((2, 9), np.float32)}, r"expected shape \(1, 9\)"),
    }


def test_invalid_observations_get_422_naming_the_field(http, obs):
    for name, (change, message) in _bad_cases(obs).items():
        o = {**obs, "depth_unit": "m", **change}
        r = post(http, {"v": 1, "obs": {k: v for k, v in o.items() if v is not None}})
        assert r.status_code == 422, (name, r.text)
        assert r.json()["error"]["message"], name
        assert __import__("re").search(message, r.json()["error"]["message"]), (name, r.text)
        assert post(http, raw(obs, seed=0)).status_code == 200, name  # still serving


def test_malformed_bodies_tokens_and_sizes(http, policy, obs):
    ok = raw(obs, seed=0)
    cases = [
        (post(http, b'{"v": 1, "obs": ', JSON), 400, "not valid JSON"),
        (post(http, b"\xc1\xc1garbage", MSGPACK), 400, "not valid msgpack"),
        (post(http, pack({"v": 1, "obs": {**ok["obs"], "proprio": {"__ndarray__": 1, "dtype": "float32", "shape": [1, 9],
                                                                    "data": b"\0" * 5}}})), 400, "data bytes"),
        (post(http, pack({"v": 1, "obs": {**ok["obs"], "proprio": {"__ndarray__": 1, "dtype": "object", "shape": [1],
                                                                    "data": b"x"}}})), 422, "dtype 'object'"),
        (post(http, b"[1, 2]", JSON), 400, "must be a map"),
        (post(http, {**ok, "v": 2}), 400, "protocol version 2"),
        (post(http, {**ok, "sede": 1}), 422, "unknown request fields"),
        (post(http, {**ok, "mode": "step"}), 422, "mode 'step' takes no seed"),
        (post(http, {**ok, "seed": -1}), 422, "seed must be an int"),
        (post(http, {**ok, "num_steps": 10_000}), 422, "num_steps"),
        (post(http, {**ok, "session": "bad id!"}), 422, "session must be"),
        (post(http, pack(ok), "text/plain"), 415, "unsupported content type"),
        (post(http, ok, token=None), 401, "bearer token"),
        (post(http, ok, token="wrong"), 401, "bearer token"),
        (http.get("/metadata"), 401, "bearer token"),
        (post(http, {**ok, "obs": {**ok["obs"], "pad": np.zeros(300_000, np.uint8)}}), 413, "exceeds the limit"),
        (http.post("/act", content=iter([b"\0" * 100_000] * 3), headers={"Content-Type": MSGPACK,
                                                                         "Authorization": f"Bearer {TOKEN}"}),
         413, "exceeds the limit"),
    ]
    for i, (r, status, message) in enumerate(cases):
        assert r.status_code == status and message in r.json()["error"]["message"], (i, r.status_code, r.text)
    assert cases[12][0].headers["www-authenticate"] == "Bearer"
    r = post(http, ok)
    assert r.status_code == 200 and http.get("/health").json()["status"] == "ok"


def test_client_raises_server_errors(client, obs):
    with pytest.raises(PolicyServerError, match="no camera 'agentview'") as e:
        client.predict_chunk({**obs, "rgb": {"wrist": obs["rgb"]["wrist"]}})
    assert e.value.status == 422 and e.value.field == "obs.rgb/agentview"
    with pytest.raises(PolicyServerError, match="401"):
        PolicyClient(http_client=client.http, token="nope").predict_chunk(obs)


def test_sessions_are_bounded_and_expire(policy, obs):
    with TestClient(create_app(policy, max_sessions=2, session_ttl_s=3600)) as tc:
        for sid in ("a", "b", "c"):
            assert post(tc, {"v": 1, "mode": "step", "session": sid, "obs": {**obs, "depth_unit": "m"}}).status_code == 200
        assert list(tc.app.state.service.sessions) == ["b", "c"]  # least recently used dropped
        assert tc.get("/health").json()["sessions"] == 2
    with TestClient(create_app(policy, session_ttl_s=0.0)) as tc:
        first = PolicyClient(http_client=tc, session="first")
        first.select_action(obs)
        PolicyClient(http_client=tc, session="second").select_action(obs)
        assert list(tc.app.state.service.sessions) == ["second"]  # "first" idled past the ttl
    with TestClient(create_app(policy, max_pending=0)) as tc:
        r = post(tc, raw(obs, seed=0), token=None)
        assert r.status_code == 503 and "busy" in r.json()["error"]["message"]


def test_step_mode_refuses_a_batch_change_mid_chunk(http, obs):
    c = PolicyClient(http_client=http, token=TOKEN)
    c.select_action(obs)
    two = {**obs, "rgb": {k: np.repeat(v, 2, 0) for k, v in obs["rgb"].items()},
           "depth": {k: np.repeat(v, 2, 0) for k, v in obs["depth"].items()}, "proprio": np.repeat(obs["proprio"], 2, 0)}
    with pytest.raises(PolicyServerError, match="reset the session"):
        c.select_action(two)
    c.reset()
    assert c.select_action(two).shape == (2, 7)
