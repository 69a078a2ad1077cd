"""Checkpoints: exact round trip of weights, optimizer and RNG; keep-last-k; corrupt/partial refused."""
import random

import numpy as np
import pytest
import torch

from sawam.train.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
    verify_checkpoint,
)


def _trained():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.GELU(), torch.nn.Linear(8, 2))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, betas=(0.9, 0.99), weight_decay=0.1)
    for _ in range(3):
        opt.zero_grad()
        model(torch.randn(5, 4)).pow(2).mean().backward()
        opt.step()
    return model, opt


def test_round_trip_resumes_bit_exactly(tmp_path):
    model, opt = _trained()
    save_checkpoint(tmp_path, 3, model.state_dict(), opt.state_dict(), {"epoch": 1, "position": 7})
    x = torch.randn(5, 4)

    def step(m, o):
        o.zero_grad()
        m(x).pow(2).mean().backward()
        o.step()
        return [p.detach().clone() for p in m.parameters()]

    expected = step(model, opt)
    m2, o2 = _trained()  # same architecture; weights get overwritten
    for p in m2.parameters():
        p.data.add_(1.0)
    ms, os_, ts = load_checkpoint(latest_checkpoint(tmp_path)[0])
    m2.load_state_dict(ms)
    o2.load_state_dict(os_)
    assert ts == {"epoch": 1, "position": 7}
    got = step(m2, o2)
    assert all(torch.equal(a, b) for a, b in zip(expected, got))


def test_rng_state_round_trip():
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    state = rng_state()
    a = (random.random(), np.random.rand(), torch.rand(1).item())
    set_rng_state(state)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == a


def test_keep_last_and_corruption_fallback(tmp_path):
    model, opt = _trained()
    for step in (10, 20, 30, 40):
        save_checkpoint(tmp_path, step, model.state_dict(), opt.state_dict(), {"step": step}, keep_last=3)
    paths = list_checkpoints(tmp_path)
    assert [p.name for p in paths] == ["step-00000020", "step-00000030", "step-00000040"]
    # flip one byte of the newest weights: refused, the previous one is used
    f = paths[-1] / "model.safetensors"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        verify_checkpoint(paths[-1])
    with pytest.warns(UserWarning, match="step-00000040.*checksum mismatch"):
        path, manifest = latest_checkpoint(tmp_path)
    assert path.name == "step-00000030" and manifest["step"] == 30
    # a partial checkpoint (no manifest) is refused too
    (paths[1] / "trainer.json").unlink()
    with pytest.raises(CheckpointError, match="incomplete checkpoint"):
        verify_checkpoint(paths[1])
    with pytest.warns(UserWarning):
        assert latest_checkpoint(tmp_path)[0].name == "step-00000020"
