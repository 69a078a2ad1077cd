"""LeRobot v3.0 on-disk schema: paths, feature keys, ``info.json`` and the arrow types of each feature.

This mirrors what ``lerobot`` (``CODEBASE_VERSION = "v3.0"``) writes and what its loader enforces, without
depending on it (``lerobot`` needs Python >= 3.12 and another torch). See ``docs/datasets.md``.

Layout (``{chunk:03d}``/``{file:03d}`` indices; at most ``chunks_size`` files per chunk folder)::

    meta/info.json                      codebase_version, fps, totals, path templates, features
    meta/stats.json                     per feature: min/max/mean/std/count (+ q01..q99 for vectors)
    meta/tasks.parquet                  task_index (int64) indexed by the task string (pandas index)
    meta/episodes/chunk-000/file-000.parquet   one row per episode (lengths, file refs, stats/...)
    data/chunk-XXX/file-YYY.parquet     one row per frame, one row group per episode
    videos/<video_key>/chunk-XXX/file-YYY.mp4  episodes back to back, frame k of an episode at
                                        from_timestamp + k / fps
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..io import read_json

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
SAWAM_STATS_PATH = "meta/sawam_stats.json"  # sawam's DatasetStats (see sawam.data.stats)
STAGING_DIR = ".sawam_staging"  # durable, not yet finalized episodes of an open LeRobotWriter

DEFAULT_CHUNK_SIZE = 1000  # files per chunk folder
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 500
TIMESTAMP_TOLERANCE_S = 1e-4  # LeRobotDataset(tolerance_s=1e-4): frame timestamps must match to this

# per-frame feature keys
KEY_STATE = "observation.state"  # proprio, float32 (P,)
KEY_ACTION = "action"  # float32 (D,)
RGB_PREFIX = "observation.images."  # + camera: "video" (mp4) or "image" (PNG bytes in parquet), (H, W, 3)
DEPTH_PREFIX = "observation.depth."  # + camera: numeric depth in parquet, (H, W, 1) as sawam writes it; the
# conventions read (this one, LeRobot >= 0.6's depth-map video/images) are in lerobot_depth
EXTRINSICS_PREFIX = "sawam.extrinsics."  # + camera: float64 (4, 4) camera-to-world, OpenCV axes
KEY_SIM_STATES = "sawam.states"  # float64 (S,) simulator states
KEY_INDEX, KEY_EPISODE, KEY_FRAME, KEY_TIMESTAMP, KEY_TASK = (
    "index", "episode_index", "frame_index", "timestamp", "task_index")
# per-episode extra columns of meta/episodes (LeRobot ignores columns it does not know)
EP_SUCCESS = "sawam/success"
EP_INTRINSICS = "sawam/intrinsics/"  # + camera: 9 float64, row-major 3x3 K (null when unknown)
EP_META = "sawam/meta"  # JSON text of Episode.meta

DEFAULT_FEATURES: dict[str, dict] = {
    KEY_TIMESTAMP: {"dtype": "float32", "shape": [1], "names": None},
    KEY_FRAME: {"dtype": "int64", "shape": [1], "names": None},
    KEY_EPISODE: {"dtype": "int64", "shape": [1], "names": None},
    KEY_INDEX: {"dtype": "int64", "shape": [1], "names": None},
    KEY_TASK: {"dtype": "int64", "shape": [1], "names": None},
}
INFO_KEYS = ("codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
             "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
             "features")
EPISODE_COLUMNS = ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                   "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index")
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")  # under videos/<key>/
IMAGE_ARROW_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # HF datasets Image()
NUMERIC_DTYPES = {"bool": pa.bool_(), "int8": pa.int8(), "int16": pa.int16(), "int32": pa.int32(),
                  "int64": pa.int64(), "uint8": pa.uint8(), "uint16": pa.uint16(), "uint32": pa.uint32(),
                  "uint64": pa.uint64(), "float16": pa.float16(), "float32": pa.float32(), "float64": pa.float64()}


def chunk_file(n: int, chunks_size: int = DEFAULT_CHUNK_SIZE) -> tuple[int, int]:
    """The n-th file (0-based) of a stream -> (chunk_index, file_index)."""
    return n // chunks_size, n % chunks_size


def arrow_type(feature: dict) -> pa.DataType | None:
    """The parquet column type of a feature, as HF ``datasets`` stores it (None for ``video``: not in parquet).

    shape (1,) -> scalar; (n,) -> list (``Sequence``); (h, w) -> list<list> (``Array2D``), ...
    """
    dtype = feature["dtype"]
    if dtype == "video":
        return None
    if dtype == "image":
        return IMAGE_ARROW_TYPE
    if dtype == "string":
        return pa.string()
    if dtype not in NUMERIC_DTYPES:
        raise ValueError(f"feature dtype {dtype!r} is not supported (expected one of {sorted(NUMERIC_DTYPES)}, "
                         "'image', 'video' or 'string')")
    t = NUMERIC_DTYPES[dtype]
    shape = list(feature["shape"])
    if shape == [1]:
        return t
    for _ in shape:
        t = pa.list_(t)
    return t


def types_compatible(actual: pa.DataType, expected: pa.DataType) -> bool:
    """Whether HF ``datasets`` can cast a stored column to the feature's type (list vs fixed/large list ok)."""
    if isinstance(actual, pa.ExtensionType):
        actual = actual.storage_type
    if pa.types.is_struct(expected):
        return pa.types.is_struct(actual) and {f.name for f in actual} >= {f.name for f in expected}
    listy = (pa.types.is_list, pa.types.is_large_list, pa.types.is_fixed_size_list)
    if any(f(expected) for f in listy):
        return any(f(actual) for f in listy) and types_compatible(actual.value_type, expected.value_type)
    if pa.types.is_string(expected):
        return pa.types.is_string(actual) or pa.types.is_large_string(actual)
    return actual == expected


def tasks_table(tasks: list[str]) -> pa.Table:
    """``meta/tasks.parquet`` exactly as ``pandas.DataFrame({"task_index": ...}, index=tasks).to_parquet()``.

    LeRobot reads it with ``pd.read_parquet`` and looks tasks up by the (unnamed) index, so the pandas
    metadata that turns ``__index_level_0__`` back into the index is required.
    """
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    meta = {"index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                         "numpy_type": "int64", "metadata": None},
                        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                         "numpy_type": "object", "metadata": None}],
            "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    return table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})


def read_tasks(table: pa.Table, where: str) -> list[str]:
    """Task strings ordered by task_index, from a tasks table written by LeRobot or by :func:`tasks_table`."""
    if "task_index" not in table.column_names:
        raise ValueError(f"{where}: no 'task_index' column (columns: {table.column_names})")
    def is_text(c: str) -> bool:
        t = table.schema.field(c).type
        return pa.types.is_string(t) or pa.types.is_large_string(t)

    text_cols = [c for c in table.column_names if c != "task_index" and is_text(c)]
    if not text_cols:
        raise ValueError(f"{where}: no task text column (expected the pandas index '__index_level_0__' or 'task')")
    col = "task" if "task" in text_cols else text_cols[0]
    idx = table.column("task_index").to_pylist()
    text = table.column(col).to_pylist()
    if sorted(idx) != list(range(len(idx))):
        raise ValueError(f"{where}: task_index must be 0..{len(idx) - 1} without gaps, got {sorted(idx)[:10]}")
    out = [""] * len(idx)
    for i, t in zip(idx, text):
        out[i] = t
    return out


def empty_info(fps: int, robot_type: str | None, features: dict[str, dict], has_video: bool) -> dict[str, Any]:
    return {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": 0, "total_frames": 0,
            "total_tasks": 0, "chunks_size": DEFAULT_CHUNK_SIZE,
            "data_files_size_in_mb": DEFAULT_DATA_FILE_SIZE_IN_MB,
            "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB, "fps": int(fps), "splits": {},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if has_video else None,
            "features": {**features, **DEFAULT_FEATURES}}


def read_info(root) -> dict:
    """``meta/info.json`` of a LeRobot v3 folder, with the fields LeRobot requires checked."""
    path = Path(root) / INFO_PATH
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; {root} is not a LeRobot dataset folder")
    info = read_json(path)
    missing = [k for k in INFO_KEYS if k not in info]
    if missing:
        raise ValueError(f"{path}: missing keys {missing} (LeRobot v3 info.json needs {list(INFO_KEYS)})")
    version = str(info["codebase_version"])
    if not version.startswith("v3."):
        raise ValueError(f"{path}: codebase_version {version!r}; only LeRobot v3.x is supported "
                         "(convert v2.1 datasets with lerobot's convert_dataset_v21_to_v30 first)")
    problem = fps_problem(info["fps"])
    if problem:
        raise ValueError(f"{path}: field 'fps' {problem}")
    return info


def fps_problem(fps: Any) -> str | None:
    """Why ``fps`` is not what LeRobot stores (a positive integer), or None."""
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or fps <= 0 or fps != int(fps):
        return f"must be a positive integer (frames per second), got {fps!r}"
    return None


def rgb_size(feature: dict, where: str) -> tuple[int, int]:
    """``(H, W)`` of an RGB camera feature, whose shape must be ``[H, W, 3]`` (LeRobot's names
    height, width, channels); ``where`` names info.json and the feature in the error."""
    shape = feature.get("shape")
    ok = isinstance(shape, (list, tuple)) and len(shape) == 3 and shape[2] == 3 and all(
        isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in shape)
    if not ok:
        raise ValueError(f"{where}: RGB feature shape must be [H, W, 3], got {shape!r}")
    return int(shape[0]), int(shape[1])


def read_episodes_table(root, columns: list[str] | None = None) -> pa.Table:
    """All ``meta/episodes/*/*.parquet`` rows, sorted by episode_index (``stats/`` columns only if asked)."""
    files = sorted((Path(root) / EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{Path(root) / EPISODES_DIR}: no episode metadata parquet files")
    tables = []
    for f in files:
        try:
            names = pq.read_schema(f).names
            cols = [c for c in names if not c.startswith("stats/")] if columns is None else \
                [c for c in columns if c in names]
            tables.append(pq.read_table(f, columns=cols))
        except (pa.ArrowInvalid, OSError) as e:
            raise ValueError(f"{f}: not a readable parquet file ({e}); truncated?") from e
    table = pa.concat_tables(tables, promote_options="permissive") if len(tables) > 1 else tables[0]
    if KEY_EPISODE not in table.column_names:
        raise ValueError(f"{files[0]}: no 'episode_index' column")
    return table.take(pc.sort_indices(table, [(KEY_EPISODE, "ascending")]))
