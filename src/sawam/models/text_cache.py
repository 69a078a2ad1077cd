"""Per-instruction text-embedding cache, the lazily built encoder, and what a policy holds.

Each distinct instruction is encoded once; a cache file (safetensors, keyed by the encoder's fingerprint)
lets a policy whose instructions are all cached run without ever loading its text encoder (T5-11B).
"""
from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open

from sawam.devices import to_device
from sawam.io import read_safetensors, write_safetensors

from .text import TextEncoder, _check_texts, build_text_encoder

# --------------------------------------------------------------------------------------------------
# cache


DEFAULT_MAX_ENTRIES = 4096
DEFAULT_MAX_BYTES = 256 << 20


class TextEmbeddingCache:
    """Embeds each distinct instruction once and keeps ``(emb, mask)`` rows in memory, on CPU.

    ``get(texts)`` returns ``emb (N, max_tokens, dim) float32`` and ``mask (N, max_tokens) bool`` in the
    order of ``texts`` (duplicates allowed); only instructions not yet cached reach ``encoder.encode``.
    ``n_encoded`` counts the instructions this cache has sent to the encoder.

    Bounded: rows read by :meth:`load` or encoded by :meth:`precompute` (a dataset's instructions) are
    *pinned*, never evicted, so a policy whose instructions are all cached never loads its encoder. Rows
    that :meth:`get` adds for new instructions (e.g. a server's clients) live in an LRU of at most
    ``max_entries`` rows and ``max_bytes`` (embedding + mask + UTF-8 instruction bytes); past either the
    least recently used go (``n_evicted`` counts them) and are re-encoded if asked for again. ``nbytes``:
    the bytes of all rows held.

    On disk (``save``/``load``): one safetensors file with tensors ``emb (K, max_tokens, dim)`` float32 and
    ``mask (K, max_tokens)`` bool for the ``K`` cached instructions, and string metadata ``format``,
    ``version``, ``fingerprint`` (the encoder's), ``texts`` (JSON list of the K instructions, row order),
    ``dim``, ``max_tokens``, ``encoder`` (class name, informational).
    """

    FORMAT = "sawam.text_embedding_cache"
    VERSION = "1"

    def __init__(self, encoder: TextEncoder, *, max_entries: int = DEFAULT_MAX_ENTRIES,
                 max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        if not callable(getattr(encoder, "encode", None)):
            raise TypeError(f"{type(encoder).__name__} has no encode(); expected a TextEncoder")
        self.encoder = encoder
        self.n_encoded = self.n_evicted = self.nbytes = 0
        self._rows: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}  # insertion (= file row) order
        self._lru: OrderedDict[str, int] = OrderedDict()  # unpinned rows -> bytes, least recent first
        self._lru_bytes = 0
        self.set_limits(max_entries, max_bytes)
        # fingerprint of a loaded file, checked against a lazy encoder only once it must encode
        self._file_fingerprint: str | None = None

    def set_limits(self, max_entries: int, max_bytes: int) -> None:
        """Bound the unpinned rows (see class docstring); evicts at once when over the new bounds."""
        for name, v in (("max_entries", max_entries), ("max_bytes", max_bytes)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"TextEmbeddingCache {name} must be an int >= 0, got {v!r}")
        self.max_entries, self.max_bytes = max_entries, max_bytes
        self._evict()

    @property
    def fingerprint(self) -> str:
        if self._file_fingerprint is not None and not getattr(self.encoder, "is_loaded", True):
            return self._file_fingerprint
        return self.encoder.fingerprint

    def __len__(self) -> int:
        return len(self._rows)

    def __contains__(self, text: object) -> bool:
        return text in self._rows

    @property
    def texts(self) -> list[str]:
        """Cached instructions in insertion (= file row) order."""
        return list(self._rows)

    @property
    def pinned(self) -> list[str]:
        """Instructions that are never evicted (loaded or precomputed), in insertion order."""
        return [t for t in self._rows if t not in self._lru]

    def precompute(self, texts: Sequence[str]) -> int:
        """Encode the distinct ``texts`` not cached yet and pin all of them; returns how many were encoded."""
        texts = _check_texts(texts)
        todo = [t for t in dict.fromkeys(texts) if t not in self._rows]
        for text in dict.fromkeys(texts):
            if text in self._lru:  # already held by the LRU: pin it
                self._lru_bytes -= self._lru.pop(text)
        self._keep(self._encode(todo), pinned=True)
        return len(todo)

    def get(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """``emb (N, max_tokens, dim) float32``, ``mask (N, max_tokens) bool`` for ``texts`` in order
        (fresh tensors: modifying them does not touch the cache)."""
        texts = _check_texts(texts)
        if not texts:
            return (torch.zeros(0, self.encoder.max_tokens, self.encoder.dim, dtype=torch.float32),
                    torch.zeros(0, self.encoder.max_tokens, dtype=torch.bool))
        rows = {t: self._rows[t] for t in dict.fromkeys(texts) if t in self._rows}
        for t in rows:
            if t in self._lru:
                self._lru.move_to_end(t)
        new = self._encode([t for t in dict.fromkeys(texts) if t not in rows])
        rows.update(new)  # this call is served even when the bounds cannot keep all of its rows
        self._keep(new, pinned=False)
        picked = [rows[t] for t in texts]
        return torch.stack([r[0] for r in picked]), torch.stack([r[1] for r in picked])

    def _encode(self, todo: list[str]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """``{text: (emb max_tokens,dim, mask max_tokens)}`` for ``todo`` (each row its own storage)."""
        if not todo:
            return {}
        if self._file_fingerprint is not None and self._file_fingerprint != self.encoder.fingerprint:
            raise ValueError(f"cached text embeddings were computed by encoder fingerprint {self._file_fingerprint!r}, "
                             f"the current encoder's is {self.encoder.fingerprint!r}: they cannot be mixed")
        emb, mask = self.encoder.encode(todo)
        t, d = self.encoder.max_tokens, self.encoder.dim
        if tuple(emb.shape) != (len(todo), t, d) or emb.dtype != torch.float32:
            raise RuntimeError(f"{type(self.encoder).__name__}.encode returned emb {tuple(emb.shape)} "
                               f"{emb.dtype}, expected {(len(todo), t, d)} float32")
        if tuple(mask.shape) != (len(todo), t) or mask.dtype != torch.bool:
            raise RuntimeError(f"{type(self.encoder).__name__}.encode returned mask {tuple(mask.shape)} "
                               f"{mask.dtype}, expected {(len(todo), t)} bool")
        self.n_encoded += len(todo)
        emb, mask = emb.detach().cpu(), mask.cpu()
        # clones: a row view would keep its whole batch alive after the other rows are evicted
        return {text: (emb[i].clone(), mask[i].clone()) for i, text in enumerate(todo)}

    def _keep(self, rows: dict[str, tuple[torch.Tensor, torch.Tensor]], pinned: bool) -> None:
        for text, (emb, mask) in rows.items():
            size = _row_bytes(text, emb, mask)
            self._rows[text] = (emb, mask)
            self.nbytes += size
            if not pinned:
                self._lru[text] = size
                self._lru_bytes += size
        self._evict()

    def _evict(self) -> None:
        while self._lru and (len(self._lru) > self.max_entries or self._lru_bytes > self.max_bytes):
            text, size = self._lru.popitem(last=False)
            del self._rows[text]
            self._lru_bytes -= size
            self.nbytes -= size
            self.n_evicted += 1

    def save(self, path: str | os.PathLike) -> None:
        """Write all cached rows to one safetensors file, atomically (see class docstring)."""
        texts = self.texts
        t, d = self.encoder.max_tokens, self.encoder.dim
        if texts:
            emb = torch.stack([self._rows[x][0] for x in texts])
            mask = torch.stack([self._rows[x][1] for x in texts])
        else:
            emb, mask = torch.zeros(0, t, d, dtype=torch.float32), torch.zeros(0, t, dtype=torch.bool)
        metadata = {"format": self.FORMAT, "version": self.VERSION, "fingerprint": self.fingerprint,
                    "texts": json.dumps(texts, ensure_ascii=False), "dim": str(d), "max_tokens": str(t),
                    "encoder": type(self.encoder).__name__}
        write_safetensors(path, {"emb": emb, "mask": mask}, metadata=metadata)

    @classmethod
    def load(cls, path: str | os.PathLike, encoder: TextEncoder, *, max_entries: int = DEFAULT_MAX_ENTRIES,
             max_bytes: int = DEFAULT_MAX_BYTES) -> "TextEmbeddingCache":
        """Read a file written by :meth:`save` for use with ``encoder`` (its rows pinned; the bounds are for
        the rows :meth:`get` adds later).

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: the file is truncated/corrupt or not a sawam text cache (message names the file),
                or it was written by an encoder with another fingerprint (message names both).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"text embedding cache {str(path)!r}: no such file")
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
        except Exception as e:  # truncated or garbage header
            raise ValueError(f"text embedding cache {str(path)!r} is not a readable safetensors file ({e})") from e
        if meta.get("format") != cls.FORMAT:
            raise ValueError(f"{str(path)!r} is not a sawam text embedding cache "
                             f"(metadata format={meta.get('format')!r})")
        if meta.get("version") != cls.VERSION:
            raise ValueError(f"text embedding cache {str(path)!r} has version {meta.get('version')!r}; "
                             f"this sawam reads version {cls.VERSION!r}")
        lazy = not getattr(encoder, "is_loaded", True)  # a lazy encoder is checked when it first encodes
        theirs = meta.get("fingerprint")
        ours = theirs if lazy else encoder.fingerprint
        if theirs != ours:
            raise ValueError(
                f"text embedding cache {str(path)!r} was computed by encoder fingerprint {theirs!r}, but the "
                f"current encoder's fingerprint is {ours!r}; it is stale: delete it and recompute")
        try:
            texts = json.loads(meta.get("texts", ""))
        except json.JSONDecodeError as e:
            raise ValueError(f"text embedding cache {str(path)!r}: metadata 'texts' is not JSON ({e})") from e
        if not isinstance(texts, list) or not all(isinstance(t, str) for t in texts) or \
                len(set(texts)) != len(texts):
            raise ValueError(f"text embedding cache {str(path)!r}: metadata 'texts' is not a list of "
                             "distinct strings")
        tensors = read_safetensors(path)  # names the file on errors
        emb, mask = tensors.get("emb"), tensors.get("mask")
        k, t, d = len(texts), encoder.max_tokens, encoder.dim
        if emb is None or mask is None or tuple(emb.shape) != (k, t, d) or emb.dtype != torch.float32 \
                or tuple(mask.shape) != (k, t) or mask.dtype != torch.bool:
            got = {name: (tuple(v.shape), str(v.dtype)) for name, v in tensors.items()}
            raise ValueError(f"text embedding cache {str(path)!r}: expected emb {(k, t, d)} float32 and mask "
                             f"{(k, t)} bool, found {got}")
        if emb.masked_fill(mask[..., None], 0.0).any():
            raise ValueError(f"text embedding cache {str(path)!r}: padded positions are not zero (corrupt)")
        cache = cls(encoder, max_entries=max_entries, max_bytes=max_bytes)
        cache._file_fingerprint = theirs
        cache._keep({text: (emb[i], mask[i]) for i, text in enumerate(texts)}, pinned=True)
        return cache


def _row_bytes(text: str, emb: torch.Tensor, mask: torch.Tensor) -> int:
    return len(text.encode("utf-8", "surrogatepass")) + emb.nelement() * emb.element_size() + mask.nelement()


class LazyTextEncoder:
    """A :class:`TextEncoder` that builds the real one on first use, so a policy whose instructions
    are all cached never loads T5-11B. ``dim`` and ``max_tokens`` come from the config."""

    def __init__(self, kind: str, path: str | os.PathLike | None, max_tokens: int, dim: int,
                 device: str | torch.device = "cpu") -> None:
        self.kind, self.path, self.max_tokens, self.dim, self.device = kind, path, max_tokens, dim, device
        self._encoder: TextEncoder | None = None

    @property
    def is_loaded(self) -> bool:
        return self._encoder is not None

    @property
    def encoder(self) -> TextEncoder:
        if self._encoder is None:
            enc = build_text_encoder(self.kind, self.path, self.max_tokens, device=self.device)
            if enc.dim != self.dim:
                raise ValueError(f"text encoder {self.kind!r} gives {enc.dim}-d embeddings, the config says {self.dim}")
            self._encoder = enc
        return self._encoder

    @property
    def fingerprint(self) -> str:
        return self.encoder.fingerprint

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encoder.encode(texts)


class InstructionEmbedder:
    """What a policy holds: instruction strings -> ``B,max_tokens,dim`` embeddings on a device.

    Every distinct instruction is encoded once (:class:`TextEmbeddingCache`); the encoder is built
    only when an instruction is not cached yet (:class:`LazyTextEncoder`). ``cfg`` is a
    ``sawam.config.TextConfig``.
    """

    def __init__(self, cfg: Any, device: str | torch.device = "cpu") -> None:
        self.cfg = cfg
        self.cache = TextEmbeddingCache(LazyTextEncoder(cfg.kind, cfg.path, cfg.max_tokens, cfg.dim, device))

    def __call__(self, texts: Sequence[str], device: str | torch.device) -> torch.Tensor:
        emb, _ = self.cache.get(texts)
        return to_device(emb, device)  # to CUDA through pinned memory (T5: ~2 MB a sample)

    def save(self, path: str | os.PathLike) -> None:
        """Write the cached embeddings (nothing when empty)."""
        if len(self.cache):
            self.cache.save(path)

    def load(self, path: str | os.PathLike) -> None:
        """Replace the cache by the file's (same bounds)."""
        old = self.cache
        self.cache = TextEmbeddingCache.load(path, old.encoder, max_entries=old.max_entries, max_bytes=old.max_bytes)

