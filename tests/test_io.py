"""sawam.io: atomic writes create files/folders with the usual permissions, fsync the parent folder,
and what a killed writer leaves is cleaned up (or put back)."""
import os
import stat
import subprocess
import sys

import pytest
import torch

from sawam.io import atomic_dir, read_json, read_jsonl, read_safetensors, recover_atomic, write_json, write_safetensors


@pytest.fixture
def umask022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(path) -> int:
    return path.stat().st_mode & 0o777


def test_files_and_folders_are_readable_by_others(tmp_path, umask022):
    write_json(tmp_path / "a.json", {"x": 1})
    write_safetensors(tmp_path / "w.safetensors", {"w": torch.arange(6.0)})  # safetensors itself creates 0600
    with atomic_dir(tmp_path / "folder") as tmp:
        write_json(tmp / "inner.json", [1, 2])
    assert _mode(tmp_path / "a.json") == 0o644
    assert _mode(tmp_path / "w.safetensors") == 0o644
    assert _mode(tmp_path / "folder") == 0o755 and _mode(tmp_path / "folder" / "inner.json") == 0o644
    assert read_json(tmp_path / "folder" / "inner.json") == [1, 2]
    assert torch.equal(read_safetensors(tmp_path / "w.safetensors")["w"], torch.arange(6.0))


def test_a_stricter_umask_is_respected(tmp_path):
    old = os.umask(0o077)
    try:
        write_json(tmp_path / "private.json", {})
    finally:
        os.umask(old)
    assert _mode(tmp_path / "private.json") == 0o600


def test_the_rename_is_made_durable(tmp_path, monkeypatch):
    """os.fsync is wrapped (still called) to record which folders were fsynced."""
    real, synced = os.fsync, []

    def spy(fd):
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            synced.append((st.st_dev, st.st_ino))
        return real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    parent = tmp_path / "run"
    parent.mkdir()
    key = (parent.stat().st_dev, parent.stat().st_ino)
    write_json(parent / "a.json", {})
    assert key in synced
    synced.clear()
    with atomic_dir(parent / "policy") as tmp:
        write_json(tmp / "b.json", {})
    assert key in synced


def test_recover_atomic_removes_temporaries_and_puts_back_an_orphaned_old(tmp_path):
    (tmp_path / ".step-00000006.1a2b3c4d.tmp").mkdir()
    (tmp_path / ".step-00000006.1a2b3c4d.tmp" / "model.safetensors").write_bytes(b"partial")
    (tmp_path / ".metrics.jsonl.99aa.tmp").write_text("{}")
    (tmp_path / ".policy.old").mkdir()  # killed between the two renames: the old policy is the only copy
    (tmp_path / ".policy.old" / "config.json").write_text("{}")
    (tmp_path / "cfg").mkdir()
    (tmp_path / ".cfg.old").mkdir()  # cfg is in place: the stale .old goes
    (tmp_path / "keep.json").write_text("{}")
    removed = recover_atomic(tmp_path)
    assert sorted(p.name for p in removed) == [".cfg.old", ".metrics.jsonl.99aa.tmp", ".step-00000006.1a2b3c4d.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg", "keep.json", "policy"]
    assert (tmp_path / "policy" / "config.json").read_text() == "{}"


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    from sawam.io import atomic_path

    write_json(tmp_path / "a.json", {"v": 1})
    with pytest.raises(RuntimeError, match="writer died"):
        with atomic_path(tmp_path / "a.json") as tmp:
            tmp.write_text('{"v": 2, "trunc')
            raise RuntimeError("writer died")
    assert read_json(tmp_path / "a.json") == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_a_failed_folder_write_leaves_the_old_folder_whole(tmp_path):
    with atomic_dir(tmp_path / "policy") as tmp:
        write_json(tmp / "config.json", {"step": 1})
    with pytest.raises(RuntimeError, match="export died"):
        with atomic_dir(tmp_path / "policy") as tmp:
            write_json(tmp / "config.json", {"step": 2})
            raise RuntimeError("export died")
    assert read_json(tmp_path / "policy" / "config.json") == {"step": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy"]


def test_readers_name_the_file_and_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"absent\.json: no such file"):
        read_json(tmp_path / "absent.json")
    (tmp_path / "bad.json").write_text('{"a": ')
    with pytest.raises(ValueError, match=r"bad\.json: not valid JSON"):
        read_json(tmp_path / "bad.json")
    (tmp_path / "w.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}")
    with pytest.raises(ValueError, match=r"w\.safetensors: not a readable safetensors file"):
        read_safetensors(tmp_path / "w.safetensors")
    with pytest.raises(FileNotFoundError, match=r"none\.safetensors: no such file"):
        read_safetensors(tmp_path / "none.safetensors")
    (tmp_path / "m.jsonl").write_text('{"step": 1}\n\n{"step": 2}\n{"step": 3')  # a blank line, a cut last line
    with pytest.raises(ValueError, match=r"m\.jsonl, line 4: not valid JSON"):
        read_jsonl(tmp_path / "m.jsonl")
    (tmp_path / "m.jsonl").write_text('{"step": 1}\n\n{"step": 2}\n')
    assert read_jsonl(tmp_path / "m.jsonl") == [{"step": 1}, {"step": 2}]
    with pytest.raises(FileNotFoundError, match=r"none\.jsonl: no such file"):
        read_jsonl(tmp_path / "none.jsonl")


def test_safetensors_takes_views_and_tensors_with_gradients(tmp_path):
    w = torch.arange(12.0, requires_grad=True).view(3, 4)
    write_safetensors(tmp_path / "w.safetensors", {"t": w.t(), "g": w * 2}, metadata={"format": "sawam"})
    back = read_safetensors(tmp_path / "w.safetensors")
    assert torch.equal(back["t"], w.detach().t()) and torch.equal(back["g"], w.detach() * 2)
    assert not back["g"].requires_grad


def test_json_half_and_the_evaluator_load_without_torch(tmp_path):
    """The evaluator writes its reports with sawam.io and runs scripted experts without torch; tensors load it."""
    probe = f"""
import sys
sys.modules['torch'] = None
import sawam.sim.evaluate
from sawam.io import read_json, write_json
write_json({str(tmp_path / 'r.json')!r}, {{'p': __import__('pathlib').Path('x')}}, default=str)
assert read_json({str(tmp_path / 'r.json')!r}) == {{'p': 'x'}}
print('ok')
"""
    r = subprocess.run([sys.executable, "-c", probe], check=False, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stdout + r.stderr
