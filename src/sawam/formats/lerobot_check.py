"""Check a folder against the rules LeRobot's v3 loader (``lerobot.datasets.LeRobotDataset``) relies on.

``lerobot`` cannot be a dependency (another torch, torchvision), so this re-states what its loader does and
assumes; ``scripts/lerobot/check_sawam_output.py`` runs LeRobot's own loader on sawam's output where the
separate LeRobot environment exists (``scripts/lerobot/README.md``).

Rules (each violation is reported with the file and the expectation):
 1. info.json: every v3 key, ``codebase_version`` v3.x, integer fps, the default features with their
    dtypes, no '/' in feature names, ``splits == {"train": "0:N"}``, totals equal to the episodes table.
 2. data parquet columns == the non-video features (HF ``datasets`` refuses extra or missing columns when
    casting to the declared features) with castable arrow types.
 3. meta/episodes: rows 0..N-1, contiguous ``dataset_from_index``/``dataset_to_index``, file references
    that exist, ``videos/<key>/*`` columns for each video feature.
 4. frames: per episode ``length`` rows, ``index`` = from..to-1, ``frame_index`` = 0..length-1,
    ``timestamp`` = frame_index / fps within 1e-4 s (LeRobot's ``tolerance_s``), ``task_index`` < total_tasks.
 5. tasks.parquet: task_index 0..K-1 and the pandas index metadata ``pd.read_parquet`` restores.
 6. videos: stream fps == info fps, size == feature shape, and for each episode ``length`` frames at
    from_timestamp + k/fps (within 1e-4 s), which is what ``decode_video_frames`` asserts.
 7. stats.json: min/max/mean/std/count for each feature it lists, images per channel as (3, 1, 1)
    (LeRobot's ``aggregate_stats`` asserts that shape for image keys).
 8. what sawam's reader needs (``sawam_feature_problems``, the reader's own messages): RGB cameras
    ``[H, W, 3]``, depth features in a convention ``lerobot_depth`` reads, of their camera's size.
"""
from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq

from ..io import read_json
from .lerobot_depth import depth_camera, depth_specs, is_depth_feature, is_depth_map, spatial_size
from .lerobot_schema import (
    DEFAULT_FEATURES,
    EPISODE_COLUMNS,
    INFO_KEYS,
    INFO_PATH,
    RGB_PREFIX,
    STATS_PATH,
    TASKS_PATH,
    TIMESTAMP_TOLERANCE_S,
    arrow_type,
    fps_problem,
    read_episodes_table,
    read_tasks,
    rgb_size,
    types_compatible,
)
from .lerobot_video import frame_times


def check_lerobot_v3(root, *, decode_videos: bool = True) -> list[str]:
    """All schema problems of the LeRobot v3 folder ``root`` (empty list: it should load in LeRobot)."""
    root = Path(root)
    problems: list[str] = []
    try:
        info = read_json(root / INFO_PATH)
    except (FileNotFoundError, ValueError) as e:
        return [str(e)]
    where = str(root / INFO_PATH)
    missing = [k for k in INFO_KEYS if k not in info]
    if missing:
        return [f"{where}: missing keys {missing}"]
    if not str(info["codebase_version"]).startswith("v3."):
        problems.append(f"{where}: codebase_version {info['codebase_version']!r}, expected 'v3.0'")
    if fps_problem(info["fps"]) or not isinstance(info["fps"], int):
        problems.append(f"{where}: field 'fps' must be a positive integer (LeRobot stores an int), "
                        f"got {info['fps']!r}")
    feats = info["features"]
    for key, ft in DEFAULT_FEATURES.items():
        if key not in feats or feats[key]["dtype"] != ft["dtype"] or list(feats[key]["shape"]) != [1]:
            problems.append(f"{where}: default feature {key!r} must be {ft['dtype']} shape [1], got {feats.get(key)}")
    for key, ft in feats.items():
        if "/" in key:
            problems.append(f"{where}: feature name {key!r} contains '/'")
        if not {"dtype", "shape", "names"} <= set(ft):
            problems.append(f"{where}: feature {key!r} needs dtype, shape and names, got {sorted(ft)}")
        if ft.get("dtype") in ("video", "image") and len(ft.get("shape", [])) != 3:
            problems.append(f"{where}: visual feature {key!r} must have 3 dims (h, w, c), got {ft.get('shape')}")
    if problems:
        return problems
    problems += sawam_feature_problems(where, feats)
    video_keys = [k for k, ft in feats.items() if ft["dtype"] == "video"]
    if video_keys and not info["video_path"]:
        problems.append(f"{where}: video features {video_keys} but video_path is null")
    try:
        table = read_episodes_table(root)
        tasks = read_tasks(pq.read_table(root / TASKS_PATH), str(root / TASKS_PATH))
    except (FileNotFoundError, ValueError, OSError) as e:
        return problems + [str(e)]
    rows = table.to_pylist()
    n = len(rows)
    ep_where = f"{root}/meta/episodes"
    for col in EPISODE_COLUMNS + tuple(f"videos/{k}/{c}" for k in video_keys
                                       for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")):
        if col not in table.column_names:
            problems.append(f"{ep_where}: column {col!r} is missing")
    if problems:
        return problems
    if [r["episode_index"] for r in rows] != list(range(n)):
        problems.append(f"{ep_where}: episode_index must be 0..{n - 1}")
    expect = {"total_episodes": n, "total_frames": int(sum(r["length"] for r in rows)), "total_tasks": len(tasks)}
    for k, v in expect.items():
        if info[k] != v:
            problems.append(f"{where}: {k} = {info[k]}, expected {v}")
    if info["splits"] != {"train": f"0:{n}"}:
        problems.append(f"{where}: splits = {info['splits']}, expected {{'train': '0:{n}'}}")
    start = 0
    for r in rows:
        if r["dataset_from_index"] != start or r["dataset_to_index"] != start + r["length"]:
            problems.append(f"{ep_where}: episode {r['episode_index']}: dataset_from/to_index = "
                            f"{r['dataset_from_index']}/{r['dataset_to_index']}, "
                            f"expected {start}/{start + r['length']}")
        start += r["length"]
        if len(r["tasks"] or []) == 0 or any(t not in tasks for t in r["tasks"]):
            problems.append(f"{ep_where}: episode {r['episode_index']}: tasks {r['tasks']} not all in tasks.parquet")
    problems += _check_tasks_pandas(root / TASKS_PATH)
    problems += _check_data(root, info, rows, len(tasks))
    if decode_videos:
        for key in video_keys:
            problems += video_problems(root, info, rows, key)
    problems += _check_stats(root / STATS_PATH, feats)
    return problems


def validate_lerobot_v3(root, *, decode_videos: bool = True) -> None:
    """Raise ValueError listing every problem :func:`check_lerobot_v3` finds."""
    problems = check_lerobot_v3(root, decode_videos=decode_videos)
    if problems:
        raise ValueError(f"{root}: not a valid LeRobot v3 dataset:\n  " + "\n  ".join(problems))


def sawam_feature_problems(where: str, feats: dict[str, dict]) -> list[str]:
    """What sawam's reader refuses in the features: RGB cameras not ``[H, W, 3]`` and depth features it
    cannot read (see ``sawam.formats.lerobot_depth``); the reader raises the same messages."""
    problems, sizes = [], {}
    for key, ft in feats.items():
        if key.startswith(RGB_PREFIX) and ft.get("dtype") in ("video", "image") and not is_depth_feature(key, ft):
            try:
                sizes[key[len(RGB_PREFIX):]] = rgb_size(ft, f"{where}: {key}")
            except ValueError as e:
                problems.append(str(e))
    for key, ft in feats.items():
        if is_depth_feature(key, ft) and depth_camera(key, sizes) is not None:
            try:
                depth_specs({key: ft}, sizes, where)
            except ValueError as e:
                problems.append(str(e))
    return problems


def _check_tasks_pandas(path: Path) -> list[str]:
    meta = pq.read_schema(path).metadata or {}
    try:
        index_cols = json.loads(meta[b"pandas"])["index_columns"]
    except (KeyError, ValueError):
        return [f"{path}: no pandas metadata; pd.read_parquet would not restore the task strings as the index"]
    names = pq.read_schema(path).names
    if not index_cols or not all(isinstance(c, str) and c in names for c in index_cols):
        return [f"{path}: pandas index_columns {index_cols} do not name a stored column"]
    return []


def _check_data(root: Path, info: dict, rows: list[dict], n_tasks: int) -> list[str]:
    problems: list[str] = []
    feats = info["features"]
    expected = {k: arrow_type(ft) for k, ft in feats.items() if ft["dtype"] != "video"}
    files = sorted((root / "data").glob("*/*.parquet"))
    referenced = {root / info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
                  for r in rows}
    for f in sorted(referenced - set(files)):
        problems.append(f"{f}: referenced by meta/episodes but missing")
    for f in sorted(set(files) - referenced):
        problems.append(f"{f}: not referenced by any episode (LeRobot would load its rows anyway)")
    by_file: dict[Path, list[dict]] = {}
    for r in rows:
        by_file.setdefault(root / info["data_path"].format(chunk_index=r["data/chunk_index"],
                                                           file_index=r["data/file_index"]), []).append(r)
    fps = info["fps"]
    for f, eps in by_file.items():
        if not f.is_file():
            continue
        schema = pq.read_schema(f)
        cols = set(schema.names)
        if cols != set(expected):
            problems.append(f"{f}: columns differ from the non-video features: extra {sorted(cols - set(expected))}, "
                            f"missing {sorted(set(expected) - cols)}")
        for k in cols & set(expected):
            if not types_compatible(schema.field(k).type, expected[k]):
                problems.append(f"{f}: column {k!r} has type {schema.field(k).type}, feature wants {expected[k]}")
        t = pq.read_table(f, columns=["episode_index", "frame_index", "index", "timestamp", "task_index"])
        ep = t["episode_index"].to_numpy()
        for r in eps:
            m = ep == r["episode_index"]
            fi, idx = t["frame_index"].to_numpy()[m], t["index"].to_numpy()[m]
            ts, ti = t["timestamp"].to_numpy()[m].astype(np.float64), t["task_index"].to_numpy()[m]
            w = f"{f}: episode {r['episode_index']}"
            if m.sum() != r["length"]:
                problems.append(f"{w}: {m.sum()} rows, meta/episodes says length {r['length']}")
                continue
            if not np.array_equal(fi, np.arange(r["length"])):
                problems.append(f"{w}: frame_index is not 0..{r['length'] - 1}")
            if not np.array_equal(idx, np.arange(r["dataset_from_index"], r["dataset_to_index"])):
                problems.append(f"{w}: index is not dataset_from_index..dataset_to_index-1")
            if np.any(np.abs(ts - fi / fps) > TIMESTAMP_TOLERANCE_S):
                problems.append(f"{w}: timestamp != frame_index / fps (tolerance {TIMESTAMP_TOLERANCE_S:g} s)")
            if np.any((ti < 0) | (ti >= n_tasks)):
                problems.append(f"{w}: task_index outside 0..{n_tasks - 1}")
    return problems


def video_problems(root: Path, info: dict, rows: list[dict], key: str) -> list[str]:
    """Cheap container check of video feature ``key`` (packets only, nothing decoded): each referenced file
    exists and opens, its stream has info.json's fps and size (12-bit for a depth map), and each episode
    has ``length`` frames at ``from_timestamp + k / fps``."""
    problems: list[str] = []
    ft = info["features"][key]
    fps, depth = info["fps"], is_depth_map(ft)
    try:
        size = list(spatial_size(ft["shape"]) if depth else ft["shape"][:2])
    except ValueError as e:
        return [f"{root / INFO_PATH}: {key}: {e}"]
    by_file: dict[Path, list[dict]] = {}
    for r in rows:
        path = root / info["video_path"].format(video_key=key, chunk_index=r[f"videos/{key}/chunk_index"],
                                                file_index=r[f"videos/{key}/file_index"])
        by_file.setdefault(path, []).append(r)
    for path, eps in by_file.items():
        if not path.is_file():
            problems.append(f"{path}: video referenced by meta/episodes is missing")
            continue
        try:
            with av.open(str(path)) as c:
                s = c.streams.video[0]
                if round(float(s.average_rate or s.base_rate)) != fps:
                    problems.append(f"{path}: stream fps {s.average_rate}, info.json fps {fps}")
                if [s.height, s.width] != size:
                    problems.append(f"{path}: frames are {s.height}x{s.width}, feature {key} has shape {ft['shape']}")
                if depth and "12" not in (s.pix_fmt or ""):
                    problems.append(f"{path}: depth map {key} has pixel format {s.pix_fmt}, expected 12-bit "
                                    "codes (gray12le)")
            times = frame_times(path)
        except (av.error.FFmpegError, IndexError) as e:
            problems.append(f"{path}: unreadable video of {key} ({e}); truncated or not an mp4?")
            continue
        for r in eps:
            t0, t1 = r[f"videos/{key}/from_timestamp"], r[f"videos/{key}/to_timestamp"]
            want = t0 + np.arange(r["length"]) / fps
            seg = times[(times >= t0 - TIMESTAMP_TOLERANCE_S) & (times < t1 - TIMESTAMP_TOLERANCE_S)]
            w = f"{path}: episode {r['episode_index']}"
            if len(seg) != r["length"]:
                problems.append(f"{w}: {len(seg)} frames in [{t0:.4f}, {t1:.4f}) s, expected length {r['length']}")
            elif np.any(np.abs(seg - want) > TIMESTAMP_TOLERANCE_S):
                problems.append(f"{w}: frame timestamps are not from_timestamp + k / fps "
                                f"(+-{TIMESTAMP_TOLERANCE_S:g} s)")
    return problems


def _check_stats(path: Path, feats: dict) -> list[str]:
    if not path.exists():
        return [f"{path}: missing (LeRobot loads None, and policies that normalise fail)"]
    stats = read_json(path)
    problems = []
    for key, s in stats.items():
        if key not in feats:
            problems.append(f"{path}: stats for unknown feature {key!r}")
        elif not {"min", "max", "mean", "std", "count"} <= set(s):
            problems.append(f"{path}: {key} needs min/max/mean/std/count, has {sorted(s)}")
        elif feats[key]["dtype"] in ("video", "image") and np.shape(s["mean"]) != (3, 1, 1):
            problems.append(f"{path}: image stats of {key} must have shape (3, 1, 1), got {np.shape(s['mean'])}")
    return problems
