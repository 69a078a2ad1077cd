"""The wire protocol alone: array encoding, decoding limits, observation validation, no torch on the client side."""
import ast
from pathlib import Path

import numpy as np
import pytest

from sawam.serve import protocol as P

SERVE = Path(P.__file__).parent


def meta(**kw):
    base = {"cameras": ("front",), "image_size": (16, 16), "with_depth": True, "depth_bounds_m": {"front": (0.3, 1.5)},
            "action_dim": 8, "proprio_dim": 8, "action_horizon": 3, "n_exec": 2, "action_space": "abs_eef_waypoint",
            "with_value": True, "num_steps": 5}
    return P.ServerMetadata(**{**base, **kw})


def observation(b=2, unit="mm"):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.4, 1.2, (b, 16, 16))
    depth[:, 0, 0] = 0
    return {"rgb": {"front": rng.integers(0, 256, (b, 16, 16, 3), dtype=np.uint8)},
            "depth": {"front": (depth * 1000).astype(np.uint16) if unit == "mm" else depth.astype(np.float32)},
            "depth_unit": unit, "proprio": rng.normal(size=(b, 8)).astype(np.float32), "instruction": "pick"}


@pytest.mark.parametrize("ctype", [P.MSGPACK, P.JSON])
def test_arrays_round_trip_exactly_in_both_encodings(ctype):
    tree = {"a": {d: (np.arange(24) % 7).astype(d).reshape(2, 3, 4) for d in P.DTYPES},
            "empty": np.zeros((0, 3), np.float32), "scalar": np.float32(1.5), "nested": [np.ones(2, np.int64), "x"],
            "nonfinite": np.array([np.nan, np.inf, -0.0], np.float32), "big_endian": np.arange(3, dtype=">f4")}
    back = P.unpack(P.pack(tree, ctype), ctype)
    for d in P.DTYPES:
        assert back["a"][d].dtype == np.dtype(d) and np.array_equal(back["a"][d], tree["a"][d])
        assert back["a"][d].flags.writeable
    assert back["empty"].shape == (0, 3) and back["scalar"] == 1.5 and back["nested"][1] == "x"
    assert np.array_equal(back["nonfinite"], tree["nonfinite"], equal_nan=True)
    assert back["big_endian"].dtype == np.float32 and back["big_endian"].tolist() == [0.0, 1.0, 2.0]


def test_decoding_refuses_anything_but_plain_arrays():
    with pytest.raises(TypeError, match="cannot travel"):
        P.pack({"x": np.array([object()])})
    bad = [({"__ndarray__": 1, "dtype": "object", "shape": [1], "data": b"x"}, 422, "dtype 'object'"),
           ({"__ndarray__": 1, "dtype": "uint8", "shape": [2, -1], "data": b""}, 400, r"ints in \[0, 2147483647\]"),
           ({"__ndarray__": 1, "dtype": "uint8", "shape": [0, 2**40], "data": b""}, 400, r"ints in \[0, 2147483647\]"),
           ({"__ndarray__": 1, "dtype": "uint8", "shape": [1] * 9, "data": b"x"}, 400, "at most 8"),
           ({"__ndarray__": 1, "dtype": "float32", "shape": [3], "data": b"1234"}, 400, "do not match"),
           ({"__ndarray__": 1, "dtype": "uint8", "shape": [3], "data": 12}, 400, "must be bytes")]
    for arr, status, msg in bad:
        with pytest.raises(P.ProtocolError, match=msg) as e:
            P.unpack(P.msgpack.packb({"obs": arr}), P.MSGPACK)
        assert e.value.status == status and e.value.field == "obs"
    with pytest.raises(P.ProtocolError, match="extension type") as e:
        P.unpack(P.msgpack.packb(P.msgpack.ExtType(1, b"x")), P.MSGPACK)
    assert e.value.status == 400
    with pytest.raises(P.ProtocolError, match="base64"):
        P.unpack(b'{"x": {"__ndarray__": 1, "dtype": "uint8", "shape": [1], "data": "**"}}', P.JSON)
    with pytest.raises(P.ProtocolError) as e:
        P.content_type_of("text/html")
    assert e.value.status == 415


def test_millimetre_depth_is_converted_and_holes_masked():
    m = meta()
    out = P.validate_observation(observation(unit="mm"), m)
    d = out["depth"]["front"]
    assert d.dtype == np.float32 and d[0, 0, 0] == 0.0 and 0.39 < d[0, 1, 1] < 1.21
    ref = P.validate_observation(observation(unit="m"), m)["depth"]["front"]
    assert np.abs(ref - d).max() < 1e-3
    obs = observation(unit="m")
    obs["depth"]["front"][0, 3, 3] = np.nan
    obs["depth"]["front"][1, 3, 3] = -np.inf
    d = P.validate_observation(obs, m)["depth"]["front"]
    assert d[0, 3, 3] == 0 and d[1, 3, 3] == 0 and np.isfinite(d).all()
    assert out["instruction"] == "pick" and out["rgb"]["front"].shape == (2, 16, 16, 3)


def test_validation_errors_name_field_and_expectation():
    m = meta()
    cases = [({"depth_unit": "cm"}, "obs.depth_unit", "'m' .* or 'mm'"),
             ({"rgb": {"side": np.zeros((2, 16, 16, 3), np.uint8)}}, "obs.rgb/front", "no camera 'front'"),
             ({"rgb": {"front": np.zeros((2, 8, 8, 3), np.uint8)}}, "obs.rgb/front", "16x16"),
             ({"depth": {"front": np.zeros((2, 16, 16), np.float32)}}, "obs.depth/front", "'mm' needs uint16"),
             ({"depth": {"front": np.full((2, 16, 16), 1, np.uint16)}}, "obs.depth/front", "wrong depth_unit"),
             ({"proprio": np.zeros((3, 8), np.float32)}, "obs.proprio", r"\(2, 8\)"),
             ({"instruction": 5}, "obs.instruction", "non-empty string")]
    for change, field, msg in cases:
        with pytest.raises(P.ProtocolError, match=msg) as e:
            P.validate_observation({**observation(), **change}, m)
        assert e.value.status == 422 and e.value.field == field
    resized = {**observation(unit="m"), "rgb": {"front": np.zeros((2, 3, 40, 40), np.uint8)},
               "depth": {"front": np.ones((2, 40, 40), np.float32)}}
    assert P.validate_observation(resized, meta(allow_resize=True))["depth"]["front"].shape == (2, 40, 40)
    with pytest.raises(P.ProtocolError, match="batch size 2 is outside"):
        P.validate_observation(observation(), meta(max_batch=1))
    without = {k: v for k, v in observation().items() if k not in ("depth", "depth_unit")}
    assert "depth" not in P.validate_observation(without, meta(with_depth=False))


def test_metadata_round_trips_and_plausibility_bound_matches_the_codec():
    from sawam.depth import MAX_PLAUSIBLE_METRES

    assert P.MAX_PLAUSIBLE_METRES == MAX_PLAUSIBLE_METRES
    m = meta()
    assert P.ServerMetadata.from_wire(P.unpack(P.pack(m.to_wire(), P.JSON), P.JSON)) == m


def test_client_side_modules_never_import_torch():
    """The files ``from sawam.client import PolicyClient`` loads import nothing but these (and each other);
    tests/serve/test_client.py imports them with torch unimportable."""
    allowed = {"__future__", "base64", "collections", "json", "math", "re", "dataclasses", "typing", "os", "uuid",
               "msgpack", "numpy", "httpx", "importlib", "types"}
    client_side = {"sawam.protocols", "sawam.observation", "sawam.batch", "sawam.serve", "sawam.serve.protocol",
                   "sawam.serve.client"}
    src = SERVE.parents[1]
    files = {"sawam": src / "sawam" / "__init__.py", "sawam.client": src / "sawam" / "client.py",
             "sawam.protocols": src / "sawam" / "protocols.py", "sawam.observation": src / "sawam" / "observation.py",
             "sawam.batch": src / "sawam" / "batch.py", "sawam.serve": SERVE / "__init__.py",
             "sawam.serve.protocol": SERVE / "protocol.py", "sawam.serve.client": SERVE / "client.py"}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        tree = ast.parse(path.read_text())
        typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
                       and isinstance(block.test, ast.Name) and block.test.id == "TYPE_CHECKING"
                       for n in ast.walk(block)}  # annotations only: never executed
        in_functions = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                        for n in ast.walk(f)}  # run only when called: torch there only if given tensors
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            if isinstance(node, ast.Import):
                mods = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                target = f"{base}.{node.module}" if node.module else base
                assert target in client_side, (module, target)
                continue
            elif isinstance(node, ast.ImportFrom):
                mods = [node.module.split(".")[0]]
            else:
                continue
            assert set(mods) <= allowed | ({"torch"} if id(node) in in_functions else set()), (module, mods)
