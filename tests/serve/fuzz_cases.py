"""Malformed requests for the policy server, by category, seeded and bounded (tests/serve and
benchmarks/bench_serve.py --mode fuzz). numpy, msgpack and json only: the benchmark also aims them at
older servers.

Each case is ``(category, method, path, headers, body)``; a server passes when it answers every one below
500 with a JSON error naming a field (or 2xx where the mutation happens to be valid).
"""
from __future__ import annotations

import base64
import json
from collections.abc import Iterator

import msgpack
import numpy as np

MSGPACK, JSON = "application/x-msgpack", "application/json"
CATEGORIES = ("nesting", "seeds", "fields", "arrays", "bytes", "keys", "text", "sessions")
JUNK = [None, True, 1.5, float("nan"), -1, 2**70, "", "x" * 300, [], [1, [2]], {}, {"a": {"b": 1}}]


def junk(ctype: str) -> list:
    """:data:`JUNK` that ``ctype`` can carry (msgpack has no ints past 64 bits)."""
    return [j for j in JUNK if ctype == JSON or not (type(j) is int and j >= 2**64)]


def array(a: np.ndarray, binary: bool = True) -> dict:
    data = np.ascontiguousarray(a).tobytes()
    return {"__ndarray__": 1, "dtype": a.dtype.name, "shape": list(a.shape),
            "data": data if binary else base64.b64encode(data).decode()}


def observation(meta: dict, binary: bool = True) -> dict:
    """A valid batch-1 observation for the server's ``/metadata`` (``meta``), already in wire form."""
    h, w = meta["image_size"]
    rng = np.random.default_rng(0)
    obs = {"rgb": {c: array(rng.integers(0, 256, (1, 3, h, w), dtype=np.uint8), binary) for c in meta["cameras"]},
           "proprio": array(rng.uniform(-1, 1, (1, meta["proprio_dim"])).astype(np.float32), binary),
           "instruction": "pick up the block"}
    if meta["with_depth"]:
        lo, hi = next(iter(meta["depth_bounds_m"].values()), (0.2, 2.0))
        obs["depth"] = {c: array(rng.uniform(lo, hi, (1, h, w)).astype(np.float32), binary) for c in meta["cameras"]}
        obs["depth_unit"] = "m"
    return obs


def encode(obj, ctype: str) -> bytes:
    if ctype == JSON:
        return json.dumps(obj).encode()
    return msgpack.packb(obj, use_bin_type=True)


def _request(meta: dict, v: int, ctype: str, **fields) -> dict:
    return {"v": v, "obs": observation(meta, binary=ctype == MSGPACK), **fields}


def _nested(depth: int, kind: str, ctype: str) -> bytes:
    """``depth`` levels of one-element lists or maps, as raw bytes (packers refuse to nest this deep)."""
    if ctype == JSON:
        return (b"[" * depth + b"null" + b"]" * depth) if kind == "list" else \
            (b'{"a":' * depth + b"null" + b"}" * depth)
    return (b"\x91" * depth if kind == "list" else b"\x81\xa1a" * depth) + b"\xc0"


def _in_obs(inner: bytes, v: int, ctype: str) -> bytes:
    """``{"v": v, "obs": {"rgb": <inner>}}`` around raw bytes."""
    if ctype == JSON:
        return b'{"v": %d, "obs": {"rgb": ' % v + inner + b"}}"
    return b"\x82" + msgpack.packb("v") + msgpack.packb(v) + msgpack.packb("obs") + b"\x81" + \
        msgpack.packb("rgb") + inner


def _nesting(meta, v, rng) -> Iterator[tuple]:
    for depth in (40, 100, 500, 1000, 5000):
        for kind in ("list", "map"):
            for ctype in (JSON, MSGPACK):
                inner = _nested(depth, kind, ctype)
                yield "/act", ctype, inner
                yield "/act", ctype, _in_obs(inner, v, ctype)
                yield "/reset", ctype, inner


def _seeds(meta, v, rng) -> Iterator[tuple]:
    values = [2**63 - 1, 2**63, 2**64, 2**70, -1, 0, 1.5, "1", True, [1], {"a": 1}, None]
    for ctype in (JSON, MSGPACK):
        for s in values:
            if ctype == MSGPACK and type(s) is int and s >= 2**64:
                continue  # msgpack has no such ints
            yield "/reset", ctype, encode({"v": v, "seed": s, "session": "not-issued"}, ctype)
            yield "/session", ctype, encode({"v": v, "seed": s}, ctype)
            yield "/act", ctype, encode(_request(meta, v, ctype, seed=s), ctype)
            yield "/act", ctype, encode(_request(meta, v, ctype, num_steps=s), ctype)


def _fields(meta, v, rng) -> Iterator[tuple]:
    names = ["v", "obs", "mode", "session", "seed", "return_future", "num_steps", "future_depth_unit", "extra"]
    for ctype in (JSON, MSGPACK):
        for name in names:
            for j in junk(ctype):
                yield "/act", ctype, encode({**_request(meta, v, ctype), name: j}, ctype)
                if name in ("v", "seed", "session", "extra"):
                    yield "/reset", ctype, encode({"v": v, name: j}, ctype)


def _arrays(meta, v, rng) -> Iterator[tuple]:
    cam = meta["cameras"][0]
    good = array(np.zeros((1, 3, *meta["image_size"]), np.uint8))
    bad_arrays = [
        {**good, "dtype": "object"}, {**good, "dtype": ["uint8"]}, {**good, "shape": [0, 2**40]},
        {**good, "shape": [2**40, 2**40]}, {**good, "shape": [1, 3, -1, 4]}, {**good, "shape": [1.5]},
        {**good, "shape": "1,3"}, {**good, "shape": [1] * 40}, {**good, "data": b"\0"}, {**good, "data": 5},
        {**good, "shape": [1, 3, 0, 0], "data": b""}, {**good, "dtype": "float32"},
        {"__ndarray__": 1}, array(np.zeros((1, 3, 1, 1), np.uint8)), array(np.zeros((2, 3, 5, 5), np.uint8)),
    ]
    for ctype in (JSON, MSGPACK):
        for bad in bad_arrays:
            if ctype == JSON:
                bad = {k: (base64.b64encode(x).decode() if isinstance(x, bytes) else x) for k, x in bad.items()}
            req = _request(meta, v, ctype)
            req["obs"]["rgb"][cam] = bad
            yield "/act", ctype, encode(req, ctype)
            req = _request(meta, v, ctype)
            req["obs"]["proprio"] = bad
            yield "/act", ctype, encode(req, ctype)
        for key in ("rgb", "depth", "depth_unit", "proprio", "instruction"):
            for j in junk(ctype):
                req = _request(meta, v, ctype)
                req["obs"][key] = j
                yield "/act", ctype, encode(req, ctype)
            req = _request(meta, v, ctype)
            req["obs"].pop(key, None)
            yield "/act", ctype, encode(req, ctype)


def _bytes(meta, v, rng) -> Iterator[tuple]:
    for ctype in (JSON, MSGPACK):
        valid = encode(_request(meta, v, ctype, seed=0), ctype)
        for _ in range(12):
            yield "/act", ctype, rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8).tobytes()
            yield "/act", ctype, valid[: int(rng.integers(1, len(valid)))]
            flip = bytearray(valid)
            flip[int(rng.integers(0, len(flip)))] ^= 0xFF
            yield "/act", ctype, bytes(flip)
        yield "/act", ctype, b""
        yield "/reset", ctype, b"\xff\xfe"
        yield "/act", ctype, b"[1] [2]" if ctype == JSON else msgpack.packb({}) + msgpack.packb({})
    for weird in ("text/plain", "application/x-msgpack; charset=utf-8", "*/*", "application/json;;", ""):
        yield "/act", weird, encode(_request(meta, v, MSGPACK, seed=0), MSGPACK)


def _keys(meta, v, rng) -> Iterator[tuple]:
    obs = observation(meta)
    for key in (1, b"obs", -1, 2.5, None, True):
        for top in (True, False):
            body = {"v": v, "obs": obs}
            if top:
                body[key] = 1
            else:
                body["obs"] = {**obs, key: 1}
            try:
                yield "/act", MSGPACK, msgpack.packb(body, use_bin_type=True, strict_types=False)
            except (TypeError, ValueError):
                continue
    yield "/act", MSGPACK, msgpack.packb({"v": v, "obs": obs, b"x": 1, "y": 2}, use_bin_type=True)
    many = b"\xdc\xff\xff" + b"\x80" * 65535  # a 65535-item list of empty maps: the value budget, not a crash
    yield "/act", MSGPACK, b"\x82" + msgpack.packb("v") + msgpack.packb(v) + msgpack.packb("obs") + many
    yield "/act", JSON, b'{"obs": [' + b"{}," * 200_000 + b"{}]}"


def _text(meta, v, rng) -> Iterator[tuple]:
    texts = ["", "\x00", "a" * 1001, "a" * 100_000, ["a", "b", "c"], [1], [""], ["a"] * 17, "é" * 1000, ["\u2603"]]
    for ctype in (JSON, MSGPACK):
        for t in texts:
            req = _request(meta, v, ctype)
            req["obs"]["instruction"] = t
            yield "/act", ctype, encode(req, ctype)
    req = _request(meta, v, JSON)
    req["obs"]["instruction"] = "LONE"
    yield "/act", JSON, encode(req, JSON).replace(b'"LONE"', b'"\\ud800 lone surrogate"')
    body = encode(_request(meta, v, MSGPACK), MSGPACK)
    yield "/act", MSGPACK, body.replace(msgpack.packb("pick up the block"), b"\xb1" + b"\xff" * 17)  # bad UTF-8


def _sessions(meta, v, rng) -> Iterator[tuple]:
    for ctype in (JSON, MSGPACK):
        for s in ["robot-1", "default", "a" * 129, "bad id!", "", "../../etc", "\u2603", 5, [], None]:
            yield "/act", ctype, encode(_request(meta, v, ctype, session=s), ctype)
            yield "/act", ctype, encode(_request(meta, v, ctype, session=s, mode="step"), ctype)
            yield "/reset", ctype, encode({"v": v, "session": s}, ctype)


GENERATORS = {"nesting": _nesting, "seeds": _seeds, "fields": _fields, "arrays": _arrays, "bytes": _bytes,
              "keys": _keys, "text": _text, "sessions": _sessions}


def cases(meta: dict, per_category: int, seed: int = 0, version: int | None = None) -> Iterator[tuple]:
    """At most ``per_category`` cases of each category (evenly spread over its full list), as
    ``(category, method, path, headers, body)``; ``version`` defaults to the server's protocol version."""
    v = meta.get("protocol_version", 1) if version is None else version
    for name in CATEGORIES:
        rng = np.random.default_rng(seed)
        full = list(GENERATORS[name](meta, v, rng))
        pick = np.unique(np.linspace(0, len(full) - 1, min(per_category, len(full))).round().astype(int))
        for i in pick:
            path, ctype, body = full[i]
            yield name, "POST", path, {"Content-Type": ctype}, body
    if per_category:
        yield "sessions", "DELETE", "/session", {"X-Sawam-Session": "never-issued"}, b""
