"""Episode <-> LeRobot v3 per-frame columns, and LeRobot-style per-episode / aggregated statistics.

Column layout per frame (``T`` rows per episode; see ``lerobot_schema`` for the keys):
    observation.state (P,) float32   action (D,) float32
    observation.images.<cam>         video (mp4, not in parquet) or image {bytes: PNG, path}
    observation.depth.<cam>          (H, W, 1) float32 metres, or uint16 millimetres; every hole is 0
                                     (LeRobot's no-reading value); reading: see ``lerobot_depth``
    sawam.extrinsics.<cam> (4, 4) float64   sawam.states (S,) float64        (when the episodes have them)
    timestamp float32 = frame_index / fps, frame_index, episode_index, index, task_index (int64)
"""
from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from ..depth import MAX_PLAUSIBLE_METRES, valid_mask
from .episode import Episode
from .lerobot_depth import spatial_size
from .lerobot_schema import (
    DEFAULT_FEATURES,
    DEPTH_PREFIX,
    EXTRINSICS_PREFIX,
    KEY_ACTION,
    KEY_EPISODE,
    KEY_FRAME,
    KEY_INDEX,
    KEY_SIM_STATES,
    KEY_STATE,
    KEY_TASK,
    KEY_TIMESTAMP,
    RGB_PREFIX,
    arrow_type,
)
from .lerobot_video import png_encode

DEPTH_STORAGES = ("float32", "uint16_mm")
MM_PER_M = 1000.0
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # LeRobot's DEFAULT_QUANTILES
DEPTH_NAMES = ["height", "width", "channels"]
DEPTH_UNIT_OF_STORAGE = {"float32": ("float32", "m"), "uint16_mm": ("uint16", "mm")}
# LeRobot's image sampling for statistics (compute_stats.estimate_num_samples / auto_downsample_height_width)
STAT_MIN_SAMPLES, STAT_MAX_SAMPLES, STAT_SAMPLE_POWER = 100, 10_000, 0.75
STAT_DOWNSAMPLE_ABOVE, STAT_DOWNSAMPLE_TARGET = 300, 150


def build_features(ep: Episode, rgb_storage: str, depth_storage: str) -> dict[str, dict]:
    """The non-default features of a dataset whose episodes look like ``ep``."""
    feats: dict[str, dict] = {}
    for cam, img in ep.rgb.items():
        h, w = img.shape[1:3]
        feats[RGB_PREFIX + cam] = {"dtype": "video" if rgb_storage == "video" else "image", "shape": [h, w, 3],
                                   "names": ["height", "width", "channels"]}
    for cam, d in ep.depth.items():
        dtype, unit = DEPTH_UNIT_OF_STORAGE[depth_storage]
        feats[DEPTH_PREFIX + cam] = {"dtype": dtype, "shape": [*d.shape[1:3], 1], "names": list(DEPTH_NAMES),
                                     "info": {"depth_unit": unit}}
    feats[KEY_STATE] = {"dtype": "float32", "shape": [ep.proprio.shape[1]],
                        "names": _names(ep.meta.get("proprio_names"), ep.proprio.shape[1], "state")}
    feats[KEY_ACTION] = {"dtype": "float32", "shape": [ep.actions.shape[1]],
                         "names": _names(ep.meta.get("action_names"), ep.actions.shape[1], "action")}
    for cam in ep.extrinsics:
        feats[EXTRINSICS_PREFIX + cam] = {"dtype": "float64", "shape": [4, 4], "names": ["row", "col"]}
    if ep.states is not None:
        feats[KEY_SIM_STATES] = {"dtype": "float64", "shape": [ep.states.shape[1]], "names": None}
    return feats


def _names(names: Any, n: int, stem: str) -> list[str]:
    if isinstance(names, (list, tuple)) and len(names) == n and all(isinstance(x, str) for x in names):
        return list(names)
    return [f"{stem}_{i}" for i in range(n)]


def check_matches(ep: Episode, features: dict[str, dict], where: str) -> None:
    """Every episode of a dataset must have the same keys and shapes as the first one."""
    want = {k: v for k, v in features.items() if k.startswith((RGB_PREFIX, DEPTH_PREFIX, EXTRINSICS_PREFIX))
            or k in (KEY_STATE, KEY_ACTION, KEY_SIM_STATES)}
    got = build_features(ep, "video", "float32")
    for key in [*want, *(k for k in got if k not in want)]:
        if key not in got:
            raise ValueError(f"{where}: missing {key} (the dataset's first episode has it, shape {want[key]['shape']})")
        if key not in want:
            raise ValueError(f"{where}: has {key}, which the dataset's first episode lacks (features: {sorted(want)})")
        shapes = [list(d[key]["shape"]) for d in (got, want)]
        if key.startswith(DEPTH_PREFIX):
            shapes = [list(spatial_size(x)) for x in shapes]
        if shapes[0] != shapes[1]:
            raise ValueError(f"{where}: {key} has shape {got[key]['shape']}, expected {want[key]['shape']}")


def _list_array(values: np.ndarray, inner_shape: tuple[int, ...], typ: pa.DataType) -> pa.Array:
    """``N, *inner_shape`` numpy -> nested arrow lists (one list level per inner dim)."""
    arr = pa.array(np.ascontiguousarray(values).ravel(), type=_leaf(typ))
    n = values.shape[0]
    sizes = [n, *inner_shape]
    for level in range(len(inner_shape), 0, -1):
        count = int(np.prod(sizes[:level]))
        step = sizes[level]
        arr = pa.ListArray.from_arrays(pa.array(np.arange(0, count * step + 1, step, dtype=np.int32)), arr)
    return arr


def _leaf(t: pa.DataType) -> pa.DataType:
    while pa.types.is_list(t):
        t = t.value_type
    return t


def depth_to_storage(d: np.ndarray, depth_storage: str, where: str) -> np.ndarray:
    """``T,H,W`` metres -> ``T,H,W,1`` as stored: float32 metres or uint16 millimetres, every hole 0."""
    return _depth_values(d, depth_storage, where)[..., None]


def _depth_values(d: np.ndarray, depth_storage: str, where: str) -> np.ndarray:
    ok = valid_mask(d)
    if depth_storage == "float32":
        return np.where(ok, d, 0).astype(np.float32)
    mm = np.where(ok, np.rint(np.where(ok, d, 0) * MM_PER_M), 0)
    if mm.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError(f"{where}: depth up to {d[ok].max():g} m does not fit uint16 millimetres (max 65.535 m)")
    return mm.astype(np.uint16)


def episode_table(ep: Episode, features: dict[str, dict], *, episode_index: int, first_index: int,
                  task_index: int, fps: int, depth_storage: str, where: str) -> pa.Table:
    """The parquet rows of one episode (video features excluded), columns in feature order."""
    t = ep.length
    features = {**features, **DEFAULT_FEATURES}
    cols: dict[str, pa.Array] = {}
    for key, ft in features.items():
        typ = arrow_type(ft)
        if typ is None:
            continue
        if key.startswith(RGB_PREFIX):
            cam = key[len(RGB_PREFIX):]
            data = [png_encode(img) for img in ep.rgb[cam]]
            paths = [f"frame-{k:06d}.png" for k in range(t)]
            cols[key] = pa.StructArray.from_arrays([pa.array(data, pa.binary()), pa.array(paths, pa.string())],
                                                   names=["bytes", "path"])
        elif key.startswith(DEPTH_PREFIX):
            d = depth_to_storage(ep.depth[key[len(DEPTH_PREFIX):]], depth_storage, f"{where}: {key}")
            d = d.reshape(t, *ft["shape"])  # [H, W, 1]; [H, W] when resuming a folder written that way
            cols[key] = _list_array(d, d.shape[1:], typ)
        elif key.startswith(EXTRINSICS_PREFIX):
            cols[key] = _list_array(ep.extrinsics[key[len(EXTRINSICS_PREFIX):]].astype(np.float64), (4, 4), typ)
        elif key in (KEY_STATE, KEY_ACTION, KEY_SIM_STATES):
            v = {KEY_STATE: ep.proprio, KEY_ACTION: ep.actions, KEY_SIM_STATES: ep.states}[key]
            v = v.astype(np.float32 if ft["dtype"] == "float32" else np.float64)
            cols[key] = _list_array(v, v.shape[1:], typ)
        elif key == KEY_TIMESTAMP:
            cols[key] = pa.array((np.arange(t) / fps).astype(np.float32))
        elif key == KEY_FRAME:
            cols[key] = pa.array(np.arange(t, dtype=np.int64))
        elif key == KEY_EPISODE:
            cols[key] = pa.array(np.full(t, episode_index, dtype=np.int64))
        elif key == KEY_INDEX:
            cols[key] = pa.array(np.arange(first_index, first_index + t, dtype=np.int64))
        elif key == KEY_TASK:
            cols[key] = pa.array(np.full(t, task_index, dtype=np.int64))
        else:
            raise ValueError(f"{where}: sawam does not write feature {key!r}")
    schema = pa.schema([(k, arrow_type(features[k])) for k in cols])
    return pa.table(cols, schema=schema)


def column_numpy(col: pa.ChunkedArray | pa.Array, inner_shape: tuple[int, ...], where: str) -> np.ndarray:
    """Nested list column -> ``N, *inner_shape`` numpy, checking every row has exactly that shape."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(arr.type, pa.ExtensionType):
        arr = arr.storage
    n = len(arr)
    if arr.null_count:
        raise ValueError(f"{where}: {arr.null_count} null rows")
    for _dim in inner_shape:
        if not any(f(arr.type) for f in (pa.types.is_list, pa.types.is_large_list, pa.types.is_fixed_size_list)):
            raise ValueError(f"{where}: expected a nested list of shape {inner_shape}, got type {arr.type}")
        if arr.null_count:
            raise ValueError(f"{where}: null entries inside rows")
        arr = arr.flatten()
    values = arr.to_numpy(zero_copy_only=False)
    want = n * int(np.prod(inner_shape, dtype=np.int64))
    if values.size != want:
        raise ValueError(f"{where}: shape mismatch: {values.size} values for {n} rows, expected shape "
                         f"({n}, {', '.join(map(str, inner_shape))})")
    return values.reshape(n, *inner_shape)


# ----------------------------------------------------------------------------- LeRobot statistics
def _stats(x: np.ndarray, axis, keepdims: bool) -> dict[str, np.ndarray]:
    """min/max (in ``x``'s dtype: integer features keep int64), mean/std, and LeRobot's quantiles."""
    xf = x.astype(np.float64, copy=False)
    out = {"min": np.min(x, axis=axis, keepdims=keepdims), "max": np.max(x, axis=axis, keepdims=keepdims),
           "mean": np.mean(xf, axis=axis, keepdims=keepdims), "std": np.std(xf, axis=axis, keepdims=keepdims)}
    for name, q in QUANTILES.items():  # LeRobot's histogram quantile is the inverse empirical CDF (to a bin)
        out[name] = np.quantile(xf, q, axis=axis, keepdims=keepdims, method="inverted_cdf")
    return out


def stat_sample_indices(t: int) -> np.ndarray:
    """The frames LeRobot samples from a ``t``-frame episode for image statistics."""
    n = max(min(STAT_MIN_SAMPLES, t), min(int(t ** STAT_SAMPLE_POWER), STAT_MAX_SAMPLES))
    return np.round(np.linspace(0, t - 1, n)).astype(int)


def _stat_images(img: np.ndarray) -> np.ndarray:
    """``T,H,W,3`` uint8 -> the sampled, downsampled frames as float64 in [0, 1] (LeRobot's image stats)."""
    h, w = img.shape[1:3]
    x = img[stat_sample_indices(len(img))]
    if max(h, w) >= STAT_DOWNSAMPLE_ABOVE:
        f = int((w if w > h else h) / STAT_DOWNSAMPLE_TARGET)
        x = x[:, ::f, ::f]
    return x.astype(np.float64) / 255.0


def _vector_stats(v: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's stats of a numeric ``T, *shape`` feature: per entry of the last axis over all others
    (``(T, D)`` -> per dimension; a ``(T, H, W, 1)`` depth map -> one value over all pixels)."""
    flat = v.reshape(-1, 1) if v.ndim == 1 else v.reshape(-1, v.shape[-1])
    return _stats(flat, 0, False)


def episode_stats(ep: Episode, features: dict[str, dict], fps: int, depth_storage: str = "float32",
                  where: str = "episode") -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's per-episode stats (``compute_episode_stats``) of the features sawam writes: images per
    channel in [0, 1] as ``(3, 1, 1)`` from LeRobot's frame sample, numeric features per last-axis entry
    in their stored values (depth: stored units, holes as 0, one value per camera), quantiles q01..q99."""
    t = ep.length
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in {**features, **DEFAULT_FEATURES}:
        if key.startswith(RGB_PREFIX):
            s = _stats(_stat_images(ep.rgb[key[len(RGB_PREFIX):]]), (0, 1, 2), False)
            s = {k: v.reshape(3, 1, 1) for k, v in s.items()}
        elif key.startswith(DEPTH_PREFIX):
            s = _vector_stats(depth_to_storage(ep.depth[key[len(DEPTH_PREFIX):]], depth_storage, where))
        elif key.startswith(EXTRINSICS_PREFIX):
            s = _vector_stats(ep.extrinsics[key[len(EXTRINSICS_PREFIX):]])
        elif key in (KEY_STATE, KEY_ACTION, KEY_SIM_STATES):
            v = {KEY_STATE: ep.proprio, KEY_ACTION: ep.actions, KEY_SIM_STATES: ep.states}[key]
            s = _vector_stats(v.astype(np.float32 if features[key]["dtype"] == "float32" else np.float64))
        elif key == KEY_TIMESTAMP:
            s = _vector_stats((np.arange(t) / fps).astype(np.float32))
        else:
            continue  # frame_index, episode_index, index, task_index: index_stats, by the writer
        s["count"] = np.array([t])
        out[key] = s
    return out


def index_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of an integer index column as LeRobot writes them: min/max int64, the rest float."""
    s = _vector_stats(np.asarray(values, np.int64))
    s["count"] = np.array([len(values)])
    return s


def aggregate_stats(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's ``aggregate_stats``: min of mins, max of maxes, count-weighted mean, pooled variance;
    quantiles as the count-weighted mean of episode quantiles (an approximation, as in LeRobot)."""
    out: dict[str, dict[str, np.ndarray]] = {}
    keys = {k for s in per_episode for k in s}
    for key in keys:
        items = [s[key] for s in per_episode if key in s]
        counts = np.array([float(s["count"][0]) for s in items])
        total = counts.sum()
        w = counts / total
        means = np.stack([np.asarray(s["mean"], np.float64) for s in items])
        var = np.stack([np.asarray(s["std"], np.float64) ** 2 for s in items])
        wb = w.reshape(-1, *([1] * (means.ndim - 1)))
        mean = (wb * means).sum(0)
        res = {"min": np.min(np.stack([np.asarray(s["min"]) for s in items]), 0),
               "max": np.max(np.stack([np.asarray(s["max"]) for s in items]), 0),
               "mean": mean, "std": np.sqrt((wb * (var + (means - mean) ** 2)).sum(0)),
               "count": np.array([int(total)])}
        for q in QUANTILES:
            if all(q in s for s in items):
                res[q] = (wb * np.stack([np.asarray(s[q], np.float64) for s in items])).sum(0)
        out[key] = res
    return out


def stats_to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def assert_metric_depth(d: np.ndarray, where: str, hint: str = "") -> None:
    """Raise if the valid depth cannot be metres (P98 above ``MAX_PLAUSIBLE_METRES``: millimetres?)."""
    ok = valid_mask(d)
    if not ok.any():
        return
    vals = d[ok]
    if vals.max() <= MAX_PLAUSIBLE_METRES:
        return
    p98 = float(np.percentile(vals, 98))
    if p98 > MAX_PLAUSIBLE_METRES:
        raise ValueError(f"{where}: depth P98 = {p98:g}, not plausible metres (expected <= {MAX_PLAUSIBLE_METRES:g} m;"
                         f" millimetres? divide by 1000){'; ' + hint if hint else ''}")
