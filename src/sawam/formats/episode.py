"""One episode interface for every dataset format (LeRobot v3, robomimic-style HDF5, collected sims).

An :class:`Episode` holds whole per-step arrays in memory (one demonstration is tens of MB);
datasets are read lazily one episode at a time through :class:`EpisodeSource`, and one step at a time as a
:class:`Frame` (``EpisodeSource.frame``: the two steps a training sample shows, without decoding the episode).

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

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..depth import MAX_PLAUSIBLE_METRES, valid_mask


@dataclass(frozen=True)
class Frame:
    """One step of an episode, as a reader gives it (views into the episode's arrays where it holds them)::

        rgb[camera]    H,W,3 uint8, top-down
        depth[camera]  H,W float32 metres (holes 0 / NaN / inf); empty without depth
        proprio        P float32
        action         D float32 (applied after observing this step)

    Not checked here: :func:`sawam.data.samples.frame_observation` checks it as an
    :class:`~sawam.observation.Observation` against a config."""

    rgb: Mapping[str, np.ndarray]
    depth: Mapping[str, np.ndarray]
    proprio: np.ndarray
    action: np.ndarray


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

    def frame(self, step: int) -> Frame:
        """Step ``step`` (``0 <= step < length``) as a :class:`Frame` of views (no copy)."""
        if not 0 <= step < self.length:
            raise IndexError(f"step {step} is outside the episode (0..{self.length - 1})")
        return Frame(rgb={c: v[step] for c, v in self.rgb.items()}, depth={c: v[step] for c, v in self.depth.items()},
                     proprio=self.proprio[step], action=self.actions[step])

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
    """A dataset read one episode at a time (LeRobot v3 folder, HDF5 file, :class:`EpisodeList` in memory).

    Readers subclass it (``class Reader(EpisodeSource)``) and so inherit the default :meth:`frame`."""

    path: str

    def __len__(self) -> int: ...

    def episode(self, index: int, *, rgb: bool = True) -> Episode:
        """Episode ``index``. ``rgb=False``: the caller reads no image, so a reader may skip decoding them
        (``Episode.rgb`` is then empty); everything else is read and checked as with ``rgb=True``."""
        ...

    def lengths(self) -> list[int]:
        """Steps per episode, read from metadata without decoding images."""
        ...

    @property
    def cameras(self) -> tuple[str, ...]: ...

    @property
    def has_depth(self) -> bool: ...

    def frame(self, episode: int, step: int) -> Frame:
        """Step ``step`` of episode ``episode``, equal to ``self.episode(episode).frame(step)``.

        This default decodes the episode once per call and indexes it (views): right where the episode is
        in memory; a reader that can read one step (``LeRobotDataset``, ``HDF5Dataset``) overrides it."""
        return self.episode(episode).frame(step)


class EpisodeList(EpisodeSource):
    """Episodes held in memory as an :class:`EpisodeSource` (``episodes``: the list, read as given)."""

    def __init__(self, episodes: Sequence[Episode], path: str = "memory://episodes") -> None:
        self.episodes, self.path = list(episodes), path

    def __len__(self) -> int:
        return len(self.episodes)

    def episode(self, index: int, *, rgb: bool = True) -> Episode:
        return self.episodes[index]

    def lengths(self) -> list[int]:
        return [e.length for e in self.episodes]

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.episodes[0].cameras if self.episodes else ()

    @property
    def has_depth(self) -> bool:
        return bool(self.episodes) and bool(self.episodes[0].depth)


def iter_episodes(source: EpisodeSource) -> Iterator[Episode]:
    for i in range(len(source)):
        yield source.episode(i)
