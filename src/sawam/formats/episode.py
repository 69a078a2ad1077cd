"""One episode interface for every dataset format (LeRobot v3, robomimic-style HDF5, collected sims).

An :class:`Episode` holds whole per-step arrays in memory (one demonstration is tens of MB);
datasets are read lazily one episode at a time through :class:`EpisodeSource`.

Per step (``T`` steps):
    rgb[camera]         T,H,W,3 uint8, top-down (row 0 is the top of the image)
    depth[camera]       T,H,W float32 metres; holes are 0 / NaN / inf (``valid_mask``)
    proprio             T,P float32
    actions             T,D float32 (action t is applied after observing step t)
Per episode:
    instruction         the task text
    success             did the episode reach the goal (demonstrations: True)
    intrinsics[camera]  3,3 float64 pinhole K, when known
    extrinsics[camera]  T,4,4 float64 camera-to-world (OpenCV convention: x right, y down, z forward), when known
    states              T,S float64 simulator states, when recorded (replay / re-rendering)
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..depth import MAX_PLAUSIBLE_METRES, valid_mask


@dataclass
class Episode:
    rgb: dict[str, np.ndarray]
    proprio: np.ndarray
    actions: np.ndarray
    instruction: str
    depth: dict[str, np.ndarray] = field(default_factory=dict)
    success: bool = True
    intrinsics: dict[str, np.ndarray] = field(default_factory=dict)
    extrinsics: dict[str, np.ndarray] = field(default_factory=dict)
    states: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    def __len__(self) -> int:
        return self.length

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.rgb)

    def valid_mask(self, camera: str) -> np.ndarray:
        return valid_mask(self.depth[camera])

    def validate(self, where: str = "episode") -> "Episode":
        """Check shapes, dtypes and values; errors name ``where`` (file / episode), the key and the expectation."""
        t = self.length
        if t == 0:
            raise ValueError(f"{where}: empty episode (0 steps)")
        _expect(self.actions, (t, None), np.floating, f"{where}: actions")
        _expect(self.proprio, (t, None), np.floating, f"{where}: proprio")
        for name, arr in (("actions", self.actions), ("proprio", self.proprio)):
            bad = ~np.isfinite(arr)
            if bad.any():
                steps = np.unique(np.nonzero(bad)[0])[:5].tolist()
                raise ValueError(f"{where}: {name} has NaN/inf at steps {steps}")
        if not self.rgb:
            raise ValueError(f"{where}: no camera images")
        for cam, img in self.rgb.items():
            _expect(img, (t, None, None, 3), np.uint8, f"{where}: rgb/{cam}")
        for cam, d in self.depth.items():
            if cam not in self.rgb:
                raise ValueError(f"{where}: depth/{cam} has no matching rgb/{cam}")
            _expect(d, (t, *self.rgb[cam].shape[1:3]), np.floating, f"{where}: depth/{cam}")
            ok = valid_mask(d)
            if ok.any():
                p98 = float(np.percentile(d[ok], 98))
                if p98 > MAX_PLAUSIBLE_METRES:
                    raise ValueError(f"{where}: depth/{cam} has P98 = {p98:g}, not plausible metres "
                                     f"(> {MAX_PLAUSIBLE_METRES:g}); millimetres? divide by 1000")
        for cam, k in self.intrinsics.items():
            _expect(k, (3, 3), np.floating, f"{where}: intrinsics/{cam}")
        for cam, e in self.extrinsics.items():
            _expect(e, (t, 4, 4), np.floating, f"{where}: extrinsics/{cam}")
        if self.states is not None:
            _expect(self.states, (t, None), np.floating, f"{where}: states")
        if not isinstance(self.instruction, str) or not self.instruction.strip():
            raise ValueError(f"{where}: instruction must be a non-empty string, got {self.instruction!r}")
        return self


def _expect(arr: Any, shape: Sequence[int | None], kind: type, what: str) -> None:
    if not isinstance(arr, np.ndarray):
        raise TypeError(f"{what}: expected a numpy array, got {type(arr).__name__}")
    if not np.issubdtype(arr.dtype, kind):
        raise TypeError(f"{what}: expected dtype {kind.__name__}, got {arr.dtype}")
    ok = arr.ndim == len(shape) and all(w is None or a == w for a, w in zip(arr.shape, shape))
    if not ok:
        want = ",".join("*" if w is None else str(w) for w in shape)
        raise ValueError(f"{what}: expected shape ({want}), got {arr.shape}")


class EpisodeSource(Protocol):
    """A dataset read one episode at a time (LeRobot v3 folder, HDF5 file, ...)."""

    path: str

    def __len__(self) -> int: ...

    def episode(self, index: int) -> Episode: ...

    def lengths(self) -> list[int]:
        """Steps per episode, read from metadata without decoding images."""
        ...

    @property
    def cameras(self) -> tuple[str, ...]: ...

    @property
    def has_depth(self) -> bool: ...


def iter_episodes(source: EpisodeSource) -> Iterator[Episode]:
    for i in range(len(source)):
        yield source.episode(i)
