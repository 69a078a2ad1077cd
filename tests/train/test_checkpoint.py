"""Checkpoints: exact round trip of weights, optimizer and RNG; keep-last-k; corrupt/partial/malformed refused
with the reason; set aside, never deleted."""
import json
import random

import numpy as np
import pytest
import torch

from sawam.io import read_json
from sawam.train.checkpoint import (
    CheckpointError,
    ResumeRefused,
    find_resume_point,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    own_cuda_state,
    require_resume_point,
    rng_state,
    save_checkpoint,
    set_aside,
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


TRAINER_STATE = {"step": int, "scheduler": dict, "rng": list}  # what sawam.train.loop requires


def _save(run, step, keep_last=3):
    model, opt = _trained()
    return save_checkpoint(run, step, model.state_dict(), opt.state_dict(),
                           {"step": step, "scheduler": {"last_epoch": step}, "rng": [rng_state()]}, keep_last=keep_last)


def _damage(manifest, how):
    if how == "list":
        return [manifest]
    if how == "no files":
        del manifest["files"]
    elif how == "empty files":
        manifest["files"] = {}
    elif how == "no optimizer file":
        del manifest["files"]["optimizer.safetensors"]
    elif how == "bad digest":
        manifest["files"]["model.safetensors"] = "abc"
    elif how == "path in files":
        manifest["files"]["../trainer.json"] = "0" * 64
    elif how == "step mismatch":
        manifest["step"] = 30
    elif how == "no rng":
        del manifest["trainer"]["rng"]
    elif how == "rng not a list":
        manifest["trainer"]["rng"] = {"python": 1}
    elif how == "short numpy rng":
        manifest["trainer"]["rng"][0]["numpy"] = [1, 2]
    elif how == "trainer step":
        manifest["trainer"]["step"] = 19
    elif how == "no trainer":
        del manifest["trainer"]
    elif how == "optimizer groups":
        manifest["optimizer"]["param_groups"] = "x"
    return manifest


@pytest.mark.parametrize("how, message", [
    ("list", "expected a JSON object, got list"), ("no files", r"missing key\(s\) \['files'\]"),
    ("empty files", "does not list model.safetensors"), ("no optimizer file", "does not list optimizer.safetensors"),
    ("bad digest", "must be a sha256 hex digest"), ("path in files", "not a plain file name"),
    ("step mismatch", "the folder says 20"), ("no rng", '"trainer" has no "rng"'),
    ("rng not a list", '"trainer.rng" must be list, got dict'), ("short numpy rng", r'"trainer.rng\[0\].numpy"'),
    ("trainer step", '"trainer.step" is 19'), ("no trainer", r"missing key\(s\) \['trainer'\]"),
    ("optimizer groups", '"param_groups" list'),
])
def test_structural_manifest_damage_is_refused_and_the_previous_one_used(tmp_path, how, message):
    _save(tmp_path, 10)
    path = _save(tmp_path, 20)
    manifest = read_json(path / "trainer.json")
    (path / "trainer.json").write_text(json.dumps(_damage(manifest, how)))
    with pytest.raises(CheckpointError, match=message):
        verify_checkpoint(path, TRAINER_STATE)
    point = find_resume_point(tmp_path, TRAINER_STATE)
    assert point.found[0].name == "step-00000010" and point.step == 10
    assert [r.path.name for r in point.refused] == ["step-00000020"] and "trainer.json" in point.refused[0].reason


def test_no_valid_checkpoint_raises_resume_refused_listing_each(tmp_path):
    with pytest.raises(ResumeRefused, match="has no checkpoint"):
        require_resume_point(tmp_path, TRAINER_STATE)
    for step in (10, 20):
        (_save(tmp_path, step) / "optimizer.safetensors").write_bytes(b"truncated")
    with pytest.raises(ResumeRefused, match=r"(?s)none of its 2.*step-00000020:.*checksum.*step-00000010:.*checksum"):
        require_resume_point(tmp_path, TRAINER_STATE, hint="pass --restart")
    assert len(list_checkpoints(tmp_path)) == 2  # nothing moved or deleted


def test_keep_last_never_counts_checkpoints_newer_than_the_one_saved(tmp_path):
    for step in (30, 40, 50):  # say, from a timeline a resume at step 10 abandoned
        _save(tmp_path, step)
    _save(tmp_path, 10, keep_last=2)
    _save(tmp_path, 20, keep_last=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == [f"step-000000{s}" for s in (10, 20, 30, 40, 50)]
    _save(tmp_path, 25, keep_last=2)
    assert [p.name for p in list_checkpoints(tmp_path)][:2] == ["step-00000020", "step-00000025"]


def test_saving_over_an_existing_checkpoint_sets_it_aside(tmp_path):
    old = _save(tmp_path, 10)
    (old / "model.safetensors").write_bytes(b"corrupt")
    _save(tmp_path, 10)
    verify_checkpoint(old, TRAINER_STATE)
    aside = tmp_path / "aside" / "step-00000010"
    assert (aside / "model.safetensors").read_bytes() == b"corrupt"
    assert "saved in its place" in (aside / "why.txt").read_text()
    moved = set_aside(tmp_path, old, "test")  # a second one of the same name gets a free name
    assert moved.name == "step-00000010.2" and not old.exists()


class _OneGPU:
    """Stands in for torch.cuda on a machine with one visible GPU (none can exist here): records the states
    restored, per device index; a device index past the visible count is the IndexError CUDA raises."""

    def __init__(self):
        self.restored = {}

    def is_available(self):
        return True

    def device_count(self):
        return 1

    def current_device(self):
        return 0

    def set_rng_state(self, state, device="cuda"):
        index = torch.device(device).index or 0 if not isinstance(device, int) else device
        if index >= 1:
            raise IndexError(f"device {index} of 1")
        self.restored[index] = state.tolist()

    def set_rng_state_all(self, states):
        for i, s in enumerate(states):
            self.set_rng_state(s, i)


def test_resuming_an_8_gpu_rng_state_with_one_visible_gpu_restores_only_its_own(monkeypatch):
    """A checkpoint saved with every one of 8 GPUs' CUDA generator states (the older layout), resumed by one
    process on one GPU: no IndexError, and its own GPU (index 0) gets entry 0; the new layout (one GPU's state
    per rank) is restored as it is."""
    random.seed(1)
    state = rng_state()
    fake = _OneGPU()
    monkeypatch.setattr(torch, "cuda", fake)
    saved = [[i] * 16 for i in range(8)]
    set_rng_state({**state, "cuda": saved})
    assert fake.restored == {0: saved[0]}
    set_rng_state({**state, "cuda": [7] * 16})
    assert fake.restored == {0: [7] * 16}
    assert own_cuda_state(saved, 3) == saved[3] and own_cuda_state(saved[:2], 5) is None
