"""How a robomimic-style HDF5 file maps onto :class:`~sawam.formats.episode.Episode`: the key mapping, its presets
and the conventions the reader (:mod:`sawam.formats.hdf5`) and the writer (:mod:`sawam.formats.hdf5_write`) share
(image flips, demo order, attribute text). See :mod:`sawam.formats.hdf5` for the file layout.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, fields, replace

import h5py
import numpy as np

DEPTH_UNITS = ("m", "mm", "normalized-robosuite")
GENERIC_PROPRIO_KEY = "proprio"  # write_hdf5's one key for proprio whose names name no obs keys
MAPPING_ATTR = "sawam_mapping"  # data/ attribute: the HDF5Mapping (JSON) write_hdf5 wrote the file with
FLIP_MODES = ("vertical", "rot180")
COSMOS_PROPRIO = ("robot0_gripper_qpos", "robot0_eef_pos", "robot0_eef_quat")  # 2 + 3 + 4 = 9-D
DEFAULT_INSTRUCTION_SOURCES = ("demo_attr:instruction", "demo_attr:ep_meta:lang",
                               "file_attr:problem_info:language_instruction", "file_attr:instruction")


@dataclass
class HDF5Mapping:
    """How a robomimic-style file maps onto :class:`Episode` (see the module docstring for the layout).

    ``cameras``: sawam camera name -> obs key prefix. ``flip_images`` flips RGB and depth on read (and
    back on write): ``flip_mode`` "vertical" (robosuite's OpenGL convention) or "rot180" (LIBERO, as
    Cosmos-Policy/OpenVLA preprocess it). ``instruction_sources`` are tried in order:
    ``demo_attr:NAME[:JSON_KEY...]``, ``file_attr:NAME[:JSON_KEY...]`` (on ``data`` then the file root),
    ``filename`` (LIBERO file names) or ``env_name`` (robosuite ``env_args``); ``instruction`` is the
    constant used when none yields text. ``proprio_dims`` split proprio back into keys when writing.
    """

    cameras: dict[str, str] = field(default_factory=lambda: {"wrist": "robot0_eye_in_hand", "agentview": "agentview"})
    image_suffix: str = "_image"
    depth_suffix: str = "_depth"
    proprio_keys: tuple[str, ...] = COSMOS_PROPRIO
    proprio_dims: tuple[int, ...] | None = (2, 3, 4)
    action_key: str = "actions"
    states_key: str | None = "states"
    flip_images: bool = False
    flip_mode: str = "vertical"
    depth_unit: str = "m"
    depth_near: float | None = None
    depth_far: float | None = None
    instruction_sources: tuple[str, ...] = DEFAULT_INSTRUCTION_SOURCES
    instruction: str | None = None
    fps: int | None = None  # None: env_args.env_kwargs.control_freq, else 20
    filter_key: str | None = None  # e.g. "train": only the demos listed in mask/train

    def __post_init__(self) -> None:
        self.proprio_keys = tuple(self.proprio_keys)
        self.instruction_sources = tuple(self.instruction_sources)
        self.proprio_dims = tuple(self.proprio_dims) if self.proprio_dims is not None else None
        if self.depth_unit not in DEPTH_UNITS:
            raise ValueError(f"depth_unit must be one of {DEPTH_UNITS}, got {self.depth_unit!r}")
        if self.flip_mode not in FLIP_MODES:
            raise ValueError(f"flip_mode must be one of {FLIP_MODES}, got {self.flip_mode!r}")
        if self.proprio_dims is not None and len(self.proprio_dims) != len(self.proprio_keys):
            raise ValueError(f"proprio_dims {self.proprio_dims} must have one entry per proprio key "
                             f"{self.proprio_keys}")
        near, far = self.depth_near, self.depth_far
        if near is not None and far is not None and not 0 < near < far:
            raise ValueError(f"need 0 < depth_near < depth_far, got {near}, {far}")

    @classmethod
    def preset(cls, name: str, **overrides) -> HDF5Mapping:
        if name not in PRESETS:
            raise KeyError(f"HDF5 mapping preset {name!r} is unknown; presets: {sorted(PRESETS)}")
        return replace(cls(**PRESETS[name]), **overrides)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_file(cls, path) -> HDF5Mapping | None:
        """The mapping ``write_hdf5`` recorded in the file (``data.attrs["sawam_mapping"]``), or None."""
        with h5py.File(path, "r") as f:
            text = text_value(f["data"].attrs.get(MAPPING_ATTR)) if "data" in f else None
        if not text:
            return None
        try:
            d = json.loads(text)
            return cls(**{k: v for k, v in d.items() if k in {f.name for f in fields(cls)}})
        except (ValueError, TypeError) as e:
            raise ValueError(f"{path}: data attribute {MAPPING_ATTR!r} is not a valid mapping ({e})") from e

    @classmethod
    def keep_names(cls, path, base: HDF5Mapping | None = None) -> HDF5Mapping:
        """``base`` with one camera per ``obs/<prefix><image_suffix>`` key of the first demo, named as
        its prefix (no renaming); ``base`` unchanged when the file has no such key."""
        base = base or cls()
        with h5py.File(path, "r") as f:
            demos = sorted(f["data"].keys(), key=demo_sort_key) if "data" in f else []
            obs = f["data"][demos[0]].get("obs") if demos else None
            keys = sorted(obs.keys()) if obs is not None else []
        sfx = base.image_suffix
        cams = {k[:-len(sfx)]: k[:-len(sfx)] for k in keys if k.endswith(sfx) and len(k) > len(sfx)}
        return replace(base, cameras=cams) if cams else base

    def image_key(self, cam: str) -> str:
        return self.cameras[cam] + self.image_suffix

    def depth_key(self, cam: str) -> str:
        return self.cameras[cam] + self.depth_suffix


PRESETS: dict[str, dict] = {
    "robosuite": dict(flip_images=True, flip_mode="vertical", depth_unit="normalized-robosuite",
                      instruction_sources=DEFAULT_INSTRUCTION_SOURCES + ("env_name",)),
    "libero": dict(cameras={"wrist": "eye_in_hand", "agentview": "agentview"}, image_suffix="_rgb",
                   proprio_keys=("robot_states",), proprio_dims=(9,), flip_images=True, flip_mode="rot180",
                   instruction_sources=DEFAULT_INSTRUCTION_SOURCES + ("filename",), fps=20),
    "robocasa": dict(cameras={"wrist": "robot0_eye_in_hand", "left": "robot0_agentview_left",
                              "right": "robot0_agentview_right"}, fps=20),
}


def flip_frames(arr: np.ndarray, mapping: HDF5Mapping) -> np.ndarray:
    """Flip ``T,H,W[,C]`` frames (an involution: the same call undoes it)."""
    if not mapping.flip_images:
        return arr
    out = arr[:, ::-1] if mapping.flip_mode == "vertical" else arr[:, ::-1, ::-1]
    return np.ascontiguousarray(out)


def demo_sort_key(name: str) -> tuple:
    """Demo groups in numeric order (``demo_2`` before ``demo_10``), names without a number last."""
    m = re.search(r"(\d+)$", name)
    return (0, int(m.group(1)), name) if m else (1, 0, name)


def text_value(value) -> str | None:
    """An HDF5 attribute value as text (bytes decoded, 1-element arrays unwrapped); None when it is not text."""
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray) and value.size == 1:
        return text_value(value.item())
    return value if isinstance(value, str) else None


__all__ = ["COSMOS_PROPRIO", "DEFAULT_INSTRUCTION_SOURCES", "DEPTH_UNITS", "FLIP_MODES", "GENERIC_PROPRIO_KEY",
           "MAPPING_ATTR", "PRESETS", "HDF5Mapping", "demo_sort_key", "flip_frames", "text_value"]
