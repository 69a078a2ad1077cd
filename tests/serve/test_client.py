"""The HTTP client without a server: importable with torch unimportable (a simulator's environment), and its
protocol calls that are refused before any request."""
import subprocess
import sys

import pytest

from sawam.client import PolicyClient

# the installed package's client, imported normally with torch blocked: encode an RGB-D observation, put it on
# the wire in both encodings and read it back exactly
PROBE = """
import sys
sys.modules['torch'] = None  # any 'import torch' now raises ImportError
import numpy as np
import sawam.client
from sawam.client import PolicyClient, encode_observation
from sawam.protocols import Policy, PolicyMetadata  # torch-free too
from sawam.serve.protocol import JSON, MSGPACK, pack, unpack
rng = np.random.default_rng(0)
obs = {'rgb': {'wrist': rng.integers(0, 256, (2, 3, 8, 8), dtype=np.uint8)},
       'depth': {'wrist': rng.integers(1, 4000, (2, 8, 8)).astype(np.uint16)},
       'proprio': rng.normal(size=(2, 9)), 'instruction': ('pick', 'place')}
wire = encode_observation(obs)
assert wire['depth_unit'] == 'mm' and wire['proprio'].dtype == np.float32 and wire['instruction'] == ['pick', 'place']
for ctype in (MSGPACK, JSON):
    back = unpack(pack(wire, ctype), ctype)
    assert np.array_equal(back['rgb']['wrist'], obs['rgb']['wrist']) and back['rgb']['wrist'].dtype == np.uint8
    assert np.array_equal(back['depth']['wrist'], obs['depth']['wrist']) and back['depth']['wrist'].dtype == np.uint16
    assert np.array_equal(back['proprio'], obs['proprio'].astype(np.float32)) and back['depth_unit'] == 'mm'
assert not [m for m in sys.modules if m.split('.')[0] == 'torch' and sys.modules[m] is not None]
print('ok')
"""


def test_client_imports_and_encodes_without_torch():
    r = subprocess.run([sys.executable, "-c", PROBE], check=False, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stdout + r.stderr


def test_torch_is_really_blocked_in_the_probe():
    """The probe's block is effective: the same interpreter set-up refuses torch itself."""
    r = subprocess.run([sys.executable, "-c", "import sys; sys.modules['torch'] = None; import torch"],
                       check=False, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "import of torch halted" in r.stderr


def test_a_local_generator_is_refused_before_any_request():
    import torch

    client = PolicyClient("http://127.0.0.1:9")  # nothing listens there: a request would fail differently
    try:
        with pytest.raises(ValueError, match="a generator cannot travel to the server"):
            client.predict_chunk({}, generator=torch.Generator())
    finally:
        client.close()
