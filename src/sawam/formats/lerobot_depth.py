"""The depth conventions of LeRobot v3 datasets: which feature holds a camera's depth, and how to read it.

A LeRobot user brings depth in one of these forms (``(H, W)`` is the paired RGB camera's size):

==========  ==========================================================  =====================================
storage     feature                                                     values
==========  ==========================================================  =====================================
``column``  ``observation.depth.<cam>``, numeric dtype, shape ``(H, W)``  float: metres, integer: millimetres
            / ``(H, W, 1)`` / ``(1, H, W)``, nested lists in parquet     (``info.depth_unit`` overrides); 0 =
            (LeRobot 0.4.x: ``add_frame`` of a float32 ``(H, W, 1)``)    no reading
``image``   ``observation.images.<cam>_depth`` (or ``observation.depth.  TIFF/PNG bytes in parquet, ``I;16``
            <cam>``), dtype ``image``, ``info.is_depth_map``, shape      millimetres or ``F`` metres, unit in
            ``(H, W, 1)`` (LeRobot >= 0.6)                               ``info.depth_unit``
``video``   the same key, dtype ``video``, ``info.is_depth_map``:        12-bit codes: ``video.depth_min`` ..
            LeRobot >= 0.6's depth stream (HEVC ``gray12le``)            ``video.depth_max`` metres, log with
                                                                         ``video.shift`` (``video.use_log``)
==========  ==========================================================  =====================================

LeRobot's quantiser (``lerobot.datasets.depth_utils``, restated): with ``QMAX = 4095``, log mode
``code = rint((log(d + shift) - log(d_min + shift)) / (log(d_max + shift) - log(d_min + shift)) * QMAX)``,
linear mode ``code = rint((d - d_min) / (d_max - d_min) * QMAX)``, clipped to ``0..QMAX``; decoding inverts
it and clips to ``[d_min, d_max]``. A sensor's 0 (no reading) lands on code 0, so sawam reads code 0 as a
hole; every other code is a depth in metres.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image

from .lerobot_schema import DEPTH_PREFIX, RGB_PREFIX

DEPTH_STORAGE_KINDS = ("column", "image", "video")
DEPTH_UNITS = ("m", "mm")
MM_PER_M = 1000.0
DEPTH_QMAX = 4095  # LeRobot's 12-bit depth codes
# LeRobot's DepthEncoderConfig defaults, used where info.json leaves a quantiser field out
DEFAULT_QUANT = {"depth_min": 0.01, "depth_max": 10.0, "shift": 3.5, "use_log": True}
DEPTH_VIDEO_PIX_FMT = "gray12le"
CAMERA_SUFFIXES = ("_depth", ".depth", "-depth")  # LeRobot names a camera's depth '<cam>_depth'
NUMERIC_DEPTH_DTYPES = ("float16", "float32", "float64", "uint8", "uint16", "uint32", "int16", "int32", "int64")


def is_depth_map(feature: dict) -> bool:
    """LeRobot's depth flag: ``info.is_depth_map``, or the legacy ``video.is_depth_map`` (in ``info`` or
    ``video_info``)."""
    info = feature.get("info") or {}
    video_info = feature.get("video_info")
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map")
                or (isinstance(video_info, dict) and video_info.get("video.is_depth_map")))


@dataclass(frozen=True)
class DepthQuantizer:
    """LeRobot's 12-bit depth quantiser (bounds and shift in metres)."""

    depth_min: float = DEFAULT_QUANT["depth_min"]
    depth_max: float = DEFAULT_QUANT["depth_max"]
    shift: float = DEFAULT_QUANT["shift"]
    use_log: bool = DEFAULT_QUANT["use_log"]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.depth_min) and math.isfinite(self.depth_max) and self.depth_min < self.depth_max):
            raise ValueError(f"need finite video.depth_min < video.depth_max, got {self.depth_min}, {self.depth_max}")
        if self.use_log and not self.depth_min + self.shift > 0:
            raise ValueError(f"log quantisation needs video.depth_min + video.shift > 0, got "
                             f"{self.depth_min} + {self.shift}")

    def _range(self) -> tuple[float, float]:
        if self.use_log:
            return math.log(self.depth_min + self.shift), math.log(self.depth_max + self.shift)
        return self.depth_min, self.depth_max

    def to_codes(self, metres: np.ndarray) -> np.ndarray:
        """``...`` depth [m] -> ``...`` uint16 codes in 0..4095; holes (0 / NaN / inf / negative) -> 0."""
        d = np.asarray(metres, np.float64)
        ok = np.isfinite(d) & (d > 0)
        lo, hi = self._range()
        x = np.log(np.where(ok, d, 1.0) + self.shift) if self.use_log else np.where(ok, d, 0.0)
        codes = np.clip(np.rint((x - lo) / (hi - lo) * DEPTH_QMAX), 0, DEPTH_QMAX)
        return np.where(ok, codes, 0).astype(np.uint16)

    def to_metres(self, codes: np.ndarray) -> np.ndarray:
        """``...`` codes -> ``...`` float32 metres; code 0 -> 0 (a hole)."""
        c = np.asarray(codes)
        lo, hi = self._range()
        x = c.astype(np.float64) * ((hi - lo) / DEPTH_QMAX) + lo
        d = np.clip(np.exp(x) - self.shift if self.use_log else x, self.depth_min, self.depth_max)
        return np.where(c == 0, 0.0, d).astype(np.float32)

    @classmethod
    def from_info(cls, info: dict, where: str) -> DepthQuantizer:
        kw = {}
        for name, default in DEFAULT_QUANT.items():
            value = info.get(f"video.{name}")
            if value is None:
                kw[name] = default
            elif name == "use_log":
                if not isinstance(value, bool):
                    raise ValueError(f"{where}: info 'video.use_log' must be true or false, got {value!r}")
                kw[name] = value
            elif isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{where}: info 'video.{name}' must be a number (metres), got {value!r}")
            else:
                kw[name] = float(value)
        try:
            return cls(**kw)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None


@dataclass(frozen=True)
class DepthSpec:
    """Where and how one camera's depth is stored. ``shape`` is the declared feature shape."""

    camera: str
    key: str
    storage: str  # one of DEPTH_STORAGE_KINDS
    dtype: str
    shape: tuple[int, ...]
    unit: str | None  # "m" / "mm"; None: from the decoded dtype (image storage without info.depth_unit)
    quantizer: DepthQuantizer | None = None

    @property
    def size(self) -> tuple[int, int]:
        return spatial_size(self.shape)

    def to_metres(self, raw: np.ndarray) -> np.ndarray:
        """Stored values (``T, *shape`` for columns, ``T,H,W`` decoded frames) -> ``T,H,W`` float32 metres."""
        raw = raw.reshape(raw.shape[0], *self.size)
        if self.storage == "video":
            return self.quantizer.to_metres(raw)
        unit = self.unit or ("m" if np.issubdtype(raw.dtype, np.floating) else "mm")
        d = raw.astype(np.float32, copy=False)
        return d / np.float32(MM_PER_M) if unit == "mm" else d


def spatial_size(shape) -> tuple[int, int]:
    """``(H, W)``, ``(H, W, 1)`` or ``(1, H, W)`` -> ``(H, W)``; anything else raises ValueError."""
    s = tuple(shape)
    if not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in s):
        raise ValueError(f"shape must be positive integers, got {list(s)}")
    if len(s) == 2:
        return s
    if len(s) == 3 and s[2] == 1:
        return s[0], s[1]
    if len(s) == 3 and s[0] == 1:
        return s[1], s[2]
    raise ValueError(f"expected shape [H, W], [H, W, 1] or [1, H, W], got {list(s)}")


def depth_camera(key: str, rgb_cameras) -> str | None:
    """The RGB camera a depth feature belongs to: ``observation.depth.<cam>`` or ``observation.images.<cam>``
    with a ``_depth`` suffix (``observation.images.front_depth`` -> ``front``); None when it names none."""
    for prefix in (DEPTH_PREFIX, RGB_PREFIX):
        if key.startswith(prefix):
            name = key[len(prefix):]
            break
    else:
        return None
    if prefix == DEPTH_PREFIX and name in rgb_cameras:
        return name
    for suffix in CAMERA_SUFFIXES:
        if name.endswith(suffix) and name[:-len(suffix)] in rgb_cameras:
            return name[:-len(suffix)]
    return None


def is_depth_feature(key: str, feature: dict) -> bool:
    return key.startswith(DEPTH_PREFIX) or (key.startswith(RGB_PREFIX) and is_depth_map(feature))


def depth_specs(features: dict[str, dict], rgb_sizes: dict[str, tuple[int, int]], where: str) -> dict[str, DepthSpec]:
    """camera -> :class:`DepthSpec` for every depth feature that names one of the RGB cameras ``rgb_sizes``
    (camera -> (H, W)). Raises ValueError naming ``where`` (info.json), the key and expected vs got."""
    out: dict[str, DepthSpec] = {}
    for key, ft in features.items():
        if not is_depth_feature(key, ft):
            continue
        cam = depth_camera(key, rgb_sizes)
        if cam is None:
            continue
        spec = _spec(cam, key, ft, f"{where}: {key}")
        if spec.size != tuple(rgb_sizes[cam]):
            raise ValueError(f"{where}: {key}: depth is {spec.size[0]}x{spec.size[1]} (shape {list(spec.shape)}), "
                             f"expected the size of {RGB_PREFIX}{cam}, {rgb_sizes[cam][0]}x{rgb_sizes[cam][1]}")
        if cam in out:
            raise ValueError(f"{where}: camera {cam!r} has two depth features, {out[cam].key} and {key}")
        out[cam] = spec
    return out


def unpaired_depth_keys(features: dict[str, dict], rgb_cameras) -> list[str]:
    """Depth features that name no RGB camera (sawam does not read them)."""
    return [k for k, ft in features.items() if is_depth_feature(k, ft) and depth_camera(k, rgb_cameras) is None]


def _spec(cam: str, key: str, ft: dict, where: str) -> DepthSpec:
    dtype = ft.get("dtype")
    try:
        shape = tuple(ft.get("shape") or ())
        spatial_size(shape)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None
    info = ft.get("info") or {}
    unit = info.get("depth_unit", info.get("sawam.depth_unit"))
    if unit is not None and unit not in DEPTH_UNITS:
        raise ValueError(f"{where}: info depth_unit must be one of {DEPTH_UNITS}, got {unit!r}")
    if dtype == "video":
        if not is_depth_map(ft):
            raise ValueError(f"{where}: a video depth feature must be LeRobot's 12-bit depth map "
                             "(info.is_depth_map true), got an unflagged video")
        return DepthSpec(cam, key, "video", dtype, shape, unit, DepthQuantizer.from_info(info, where))
    if dtype == "image":
        return DepthSpec(cam, key, "image", dtype, shape, unit)
    if dtype not in NUMERIC_DEPTH_DTYPES:
        raise ValueError(f"{where}: depth dtype must be one of {list(NUMERIC_DEPTH_DTYPES)}, 'image' or 'video', "
                         f"got {dtype!r}")
    return DepthSpec(cam, key, "column", dtype, shape, unit)


def decode_depth_image(data: bytes | None, size: tuple[int, int], where: str) -> np.ndarray:
    """TIFF/PNG bytes of one single-channel depth image -> ``H,W`` array in its stored dtype."""
    if data is None:
        raise ValueError(f"{where}: depth image bytes are missing (not embedded in the parquet file)")
    try:
        with Image.open(io.BytesIO(data)) as im:
            arr = np.asarray(im)
    except Exception as e:  # PIL raises several types for truncated / non-image data
        raise ValueError(f"{where}: depth image bytes are not a readable image ({e})") from e
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.shape != tuple(size):
        raise ValueError(f"{where}: depth image is {arr.shape}, expected a single-channel {size[0]}x{size[1]} image")
    return arr
