"""Atomic, pickle-free persistence: JSON and safetensors written to a temp file, fsynced, then renamed.

The JSON and folder helpers are torch-free (the simulator's evaluator writes its reports with them); torch and
safetensors load when a tensor file is read or written. A reader never sees a half-written file: either the old file or the complete new one is at the path.
The rename is made durable by fsyncing the parent folder too. Temporary files and folders are created
with the usual permissions (0666 / 0777 less the umask: 0644 / 0755 under the common umask 022), so
what one user writes another can read. Temporaries are named ``.<name>.<random>.tmp``;
:func:`recover_atomic` removes the ones an interrupted process left behind.
"""
from __future__ import annotations

import json
import os
import secrets
import shutil
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch


def fsync_dir(path: str | os.PathLike) -> None:
    """Make the entries of folder ``path`` (creations, renames) durable; a no-op where folders cannot be
    opened (Windows)."""
    if os.name != "posix":
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")


def _new_temp(path: Path, folder: bool) -> Path:
    """A fresh temporary file or folder beside ``path``, mode 0666 / 0777 less the umask (not 0600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = _temp_name(path)
        try:
            if folder:
                os.mkdir(tmp, 0o777)
            else:
                os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return tmp
        except FileExistsError:
            continue


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the same directory; on success it is fsynced, renamed onto ``path``
    and the rename made durable."""
    path = Path(path)
    tmp = _new_temp(path, folder=False)
    mode = tmp.stat().st_mode & 0o777  # 0666 less the umask
    try:
        yield tmp
        if tmp.stat().st_mode & 0o777 != mode:  # some writers (safetensors) recreate the file as 0600
            os.chmod(tmp, mode)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json(path: str | os.PathLike, data: Any, *, default: Any = None) -> None:
    """``data`` as indented JSON, atomically; ``default``: as :func:`json.dumps` (e.g. ``str`` for paths)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=False, default=default) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def read_jsonl(path: str | os.PathLike) -> list[Any]:
    """The rows of a JSON-lines file (``metrics.jsonl``); a row that does not parse is refused, naming the file
    and the line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}, line {i}: not valid JSON ({e})") from e
    return rows


def write_safetensors(path: str | os.PathLike, tensors: Mapping[str, torch.Tensor],
                      metadata: Mapping[str, str] | None = None) -> None:
    """Save contiguous CPU copies of ``tensors`` atomically (safetensors, never pickle)."""
    from safetensors.torch import save_file  # torch, lazily: the JSON half of this module is torch-free

    flat = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(flat, str(tmp), metadata=dict(metadata) if metadata else None)


def read_safetensors(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file  # torch, lazily (see write_safetensors)

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return load_file(str(path))
    except Exception as e:  # safetensors raises its own error types for truncated/corrupt headers
        raise ValueError(f"{path}: not a readable safetensors file ({e})") from e


@contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh temporary directory beside ``path``; on success it replaces ``path`` whole.

    An existing ``path`` is moved aside first and deleted only after the new one is in place, so an
    interruption leaves either the old directory or the new one (plus at most a stale ``.old``, which
    :func:`recover_atomic` puts back when ``path`` is missing). The new folder's entries and the parent's
    renames are fsynced.
    """
    path = Path(path)
    tmp = _new_temp(path, folder=True)
    try:
        yield tmp
        fsync_dir(tmp)
        old = path.with_name(f".{path.name}.old")
        if old.exists():
            shutil.rmtree(old)
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
        fsync_dir(path.parent)
        if old.exists():
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def recover_atomic(folder: str | os.PathLike) -> list[Path]:
    """Clean up after writes of :func:`atomic_path` / :func:`atomic_dir` in ``folder`` that a killed
    process left unfinished: every ``.<name>.*.tmp`` is removed; a ``.<name>.old`` is renamed back to
    ``<name>`` when ``<name>`` is missing (the kill came between the two renames), else removed.
    Call it only while no process writes into ``folder``. Returns the paths removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for entry in sorted(folder.iterdir()):
        name = entry.name
        if name.startswith(".") and name.endswith(".old") and len(name) > 5:
            final = folder / name[1:-len(".old")]
            if not final.exists():
                os.replace(entry, final)
                continue
        elif not (name.startswith(".") and name.endswith(".tmp")):
            continue
        shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
        removed.append(entry)
    if removed:
        fsync_dir(folder)
    return removed
