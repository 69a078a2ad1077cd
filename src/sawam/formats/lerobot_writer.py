"""Write Episodes as a LeRobot v3.0 dataset, durably one episode at a time (``LeRobotWriter``).

Crash safety. ``add_episode`` encodes the episode into its final form (parquet rows, one mp4 per camera)
inside ``<root>/.sawam_staging/episode-NNNNNN/``: written to a temporary folder, fsynced, then renamed,
so after it returns the episode survives a crash and an interrupted episode is never half-kept.
``finalize`` joins the staged episodes into new ``data/`` and ``videos/`` files (parquet row groups are
copied, videos are remuxed: no re-encoding), then commits by atomically replacing, in order,
``meta/tasks.parquet``, ``meta/episodes/...`` (the commit point), ``meta/stats.json`` and
``meta/info.json``. Files of an interrupted finalize are not referenced by the episodes table and are
deleted when the dataset is reopened with ``resume=True``, which then continues after the last complete
episode. Finalized files are never rewritten, so appending to a finished dataset is cheap.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..io import atomic_path, fsync_dir, read_json, write_json
from .episode import Episode
from .lerobot_frames import (
    DEPTH_STORAGES,
    aggregate_stats,
    build_features,
    check_matches,
    episode_stats,
    episode_table,
    index_stats,
    stats_to_json,
)
from .lerobot_schema import (
    DATA_PATH,
    DEFAULT_FEATURES,
    EP_INTRINSICS,
    EP_META,
    EP_SUCCESS,
    EPISODES_DIR,
    EPISODES_PATH,
    INFO_PATH,
    KEY_EPISODE,
    KEY_FRAME,
    KEY_INDEX,
    KEY_TASK,
    STAGING_DIR,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_PATH,
    chunk_file,
    empty_info,
    read_episodes_table,
    read_info,
    read_tasks,
    tasks_table,
)
from .lerobot_video import concat_videos, encode_video, video_info

RGB_STORAGES = ("video", "image")
SCHEMA_FILE = "schema.json"
EPISODE_FILE = "episode.json"
DATA_FILE = "data.parquet"
PARQUET_COMPRESSION = "zstd"


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


class LeRobotWriter:
    """Append :class:`Episode`s to a LeRobot v3 folder; see the module docstring for the guarantees.

    ``rgb_storage``: "video" (H.264 mp4, lossy; tolerance in docs/datasets.md) or "image" (PNG, exact).
    ``depth_storage``: "float32" (metres, exact; default) or "uint16_mm" (millimetres, 1 mm steps, 0 = hole).
    ``resume``: continue an existing folder (``fps`` must match; the storage options and features are the
    folder's). Every episode must have the cameras, depth, extrinsics and shapes of the first one.
    """

    def __init__(self, root, *, fps: int, robot_type: str = "panda", rgb_storage: str = "video",
                 resume: bool = False, depth_storage: str = "float32") -> None:
        if rgb_storage not in RGB_STORAGES:
            raise ValueError(f"rgb_storage must be one of {RGB_STORAGES}, got {rgb_storage!r}")
        if depth_storage not in DEPTH_STORAGES:
            raise ValueError(f"depth_storage must be one of {DEPTH_STORAGES}, got {depth_storage!r}")
        if int(fps) != fps or fps <= 0:
            raise ValueError(f"fps must be a positive integer (LeRobot stores it as int), got {fps!r}")
        self.root, self.fps, self.robot_type = Path(root), int(fps), robot_type
        self.rgb_storage, self.depth_storage = rgb_storage, depth_storage
        self.staging = self.root / STAGING_DIR
        self._features: dict | None = None
        self._tasks: list[str] = []
        self._rows: list[dict] = []  # committed meta/episodes rows (stats included)
        self._staged: list[dict] = []  # episode.json of each staged episode, in order
        self._frames = 0  # frames committed + staged
        if self.root.exists() and any(self.root.iterdir()):
            if not resume:
                raise ValueError(f"{self.root}: folder exists and is not empty; continue writing it (sawam collect "
                                 "--resume; Python: LeRobotWriter(..., resume=True)), or choose a new folder")
            self._recover()
        self.root.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ public
    @property
    def num_episodes(self) -> int:
        return len(self._rows) + len(self._staged)

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finalize()

    def add_episode(self, ep: Episode) -> int:
        """Stage one episode durably; returns its episode_index."""
        index = self.num_episodes
        where = f"{self.root}: episode {index}"
        ep.validate(where)
        features = self._features
        if features is None:
            if self.rgb_storage == "video":
                odd = {c: img.shape[1:3] for c, img in ep.rgb.items() if img.shape[1] % 2 or img.shape[2] % 2}
                if odd:
                    raise ValueError(f"{where}: video (yuv420p) needs even image sizes, got {odd}; "
                                     "store PNG frames (--rgb-storage image; Python: rgb_storage='image')")
            features = build_features(ep, self.rgb_storage, self.depth_storage)
        else:
            check_matches(ep, features, where)
        known = ep.instruction in self._tasks
        task_index = self._tasks.index(ep.instruction) if known else len(self._tasks)
        table = episode_table(ep, features, episode_index=index, first_index=self._frames,
                              task_index=task_index, fps=self.fps, depth_storage=self.depth_storage, where=where)
        stats = episode_stats(ep, features, self.fps, self.depth_storage, where)
        for key, col in ((KEY_FRAME, np.arange(ep.length)), (KEY_EPISODE, np.full(ep.length, index)),
                         (KEY_INDEX, np.arange(self._frames, self._frames + ep.length)),
                         (KEY_TASK, np.full(ep.length, task_index))):
            stats[key] = index_stats(col)
        record = {"episode_index": index, "length": ep.length, "dataset_from_index": self._frames,
                  "instruction": ep.instruction, "task_index": task_index, "success": bool(ep.success),
                  "intrinsics": {c: np.asarray(k, np.float64).ravel().tolist() for c, k in ep.intrinsics.items()},
                  "meta": json.dumps(ep.meta, default=_jsonable), "stats": stats_to_json(stats)}
        self.staging.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-episode-{index:06d}-", dir=self.staging))
        try:
            pq.write_table(table, tmp / DATA_FILE, compression=PARQUET_COMPRESSION)
            for key in (k for k, ft in features.items() if ft["dtype"] == "video"):
                encode_video(tmp / f"{key}.mp4", ep.rgb[key.split(".", 2)[2]], self.fps)
            (tmp / EPISODE_FILE).write_text(json.dumps(record))
            for f in tmp.iterdir():
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
            if self._features is None:  # the dataset's schema, durable before its first episode
                write_json(self.staging / SCHEMA_FILE, {"fps": self.fps, "robot_type": self.robot_type,
                                                        "rgb_storage": self.rgb_storage,
                                                        "depth_storage": self.depth_storage, "features": features})
            os.replace(tmp, self._episode_dir(index))
            fsync_dir(self.staging)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp)
        self._features = features
        if not known:
            self._tasks.append(ep.instruction)
        self._staged.append(record)
        self._frames += ep.length
        return index

    def finalize(self) -> None:
        """Join staged episodes into data/ and videos/ files and commit the meta files; idempotent."""
        if self._features is None or (not self._staged and self._meta_consistent()):
            return
        new_rows = [self._row(r) for r in self._staged]
        if not self._rows and not new_rows:
            return
        self._write_data_files(new_rows)
        for key in self._video_keys():
            self._write_video_files(key, new_rows)
        rows = self._rows + new_rows
        write_table_atomic(self.root / TASKS_PATH, tasks_table(self._tasks))
        self._write_episodes(rows)
        stats = aggregate_stats([{k: {s: np.asarray(v) for s, v in d.items()} for k, d in _row_stats(r).items()}
                                 for r in rows])
        write_json(self.root / STATS_PATH, stats_to_json(stats))
        write_json(self.root / INFO_PATH, self._info(rows))
        self._rows = rows
        for r in self._staged:
            shutil.rmtree(self._episode_dir(r["episode_index"]), ignore_errors=True)
        self._staged = []
        shutil.rmtree(self.staging, ignore_errors=True)

    # ------------------------------------------------------------------ internals
    def _episode_dir(self, index: int) -> Path:
        return self.staging / f"episode-{index:06d}"

    def _video_keys(self) -> list[str]:
        return [k for k, ft in (self._features or {}).items() if ft["dtype"] == "video"]

    def _task_index(self, text: str) -> int:
        if text not in self._tasks:
            self._tasks.append(text)
        return self._tasks.index(text)

    def _row(self, rec: dict) -> dict:
        """A meta/episodes row (file references are filled in while writing the files)."""
        row = {"episode_index": rec["episode_index"], "tasks": [rec["instruction"]], "length": rec["length"],
               "dataset_from_index": rec["dataset_from_index"],
               "dataset_to_index": rec["dataset_from_index"] + rec["length"],
               EP_SUCCESS: rec["success"], EP_META: rec["meta"],
               "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        for key in self._features:
            if key.startswith("observation.images."):
                cam = key[len("observation.images."):]
                row[EP_INTRINSICS + cam] = rec["intrinsics"].get(cam)
        for key, d in rec["stats"].items():
            for s, v in d.items():
                row[f"stats/{key}/{s}"] = v
        return row

    def _next_file(self, prefix: str) -> int:
        used = [r[f"{prefix}/chunk_index"] * self._chunks_size() + r[f"{prefix}/file_index"] for r in self._rows
                if f"{prefix}/chunk_index" in r]
        return max(used) + 1 if used else 0

    def _chunks_size(self) -> int:
        return empty_info(self.fps, None, {}, False)["chunks_size"]

    def _write_data_files(self, rows: list[dict]) -> None:
        limit = empty_info(self.fps, None, {}, False)["data_files_size_in_mb"] * 1024 ** 2
        n, writer, written = self._next_file("data"), None, 0
        try:
            for row in rows:
                src = self._episode_dir(row["episode_index"]) / DATA_FILE
                if writer is not None and written + src.stat().st_size > limit:
                    writer.close()
                    writer, n = None, n + 1
                if writer is None:
                    chunk, file = chunk_file(n, self._chunks_size())
                    path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    table = pq.read_table(src)
                    writer = pq.ParquetWriter(path, table.schema, compression=PARQUET_COMPRESSION)
                    written = 0
                else:
                    table = pq.read_table(src)
                writer.write_table(table, row_group_size=max(len(table), 1))  # one row group per episode
                written += src.stat().st_size
                row["data/chunk_index"], row["data/file_index"] = chunk_file(n, self._chunks_size())
        finally:
            if writer is not None:
                writer.close()

    def _write_video_files(self, key: str, rows: list[dict]) -> None:
        limit = empty_info(self.fps, None, {}, False)["video_files_size_in_mb"] * 1024 ** 2
        n = self._next_file(f"videos/{key}")
        groups, size = [[]], 0
        if not rows:
            return
        for row in rows:
            src = self._episode_dir(row["episode_index"]) / f"{key}.mp4"
            if groups[-1] and size + src.stat().st_size > limit:
                groups.append([])
                size = 0
            groups[-1].append((row, src))
            size += src.stat().st_size
        for g, group in enumerate(groups):
            chunk, file = chunk_file(n + g, self._chunks_size())
            path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            starts = concat_videos([src for _, src in group], path, self.fps)
            for (row, _), start in zip(group, starts):
                row.update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                            f"videos/{key}/from_timestamp": start,
                            f"videos/{key}/to_timestamp": start + row["length"] / self.fps})

    def _write_episodes(self, rows: list[dict]) -> None:
        names = list(dict.fromkeys(k for r in rows for k in r))
        cols = {}
        for name in names:
            values = [r.get(name) for r in rows]
            cols[name] = pa.array(values, type=pa.list_(pa.float64()) if name.startswith(EP_INTRINSICS) else None)
        write_table_atomic(self.root / EPISODES_PATH.format(chunk_index=0, file_index=0), pa.table(cols))

    def _info(self, rows: list[dict]) -> dict:
        info = empty_info(self.fps, self.robot_type, json.loads(json.dumps(self._features)), bool(self._video_keys()))
        for key in self._video_keys():
            first = rows[0]
            info["features"][key]["info"] = video_info(self.root / VIDEO_PATH.format(
                video_key=key, chunk_index=first[f"videos/{key}/chunk_index"],
                file_index=first[f"videos/{key}/file_index"]))
        info.update(total_episodes=len(rows), total_frames=int(sum(r["length"] for r in rows)),
                    total_tasks=len(self._tasks), splits={"train": f"0:{len(rows)}"})
        return info

    def _meta_consistent(self) -> bool:
        try:
            info = read_info(self.root)
        except (FileNotFoundError, ValueError):
            return False
        return info["total_episodes"] == len(self._rows) and (self.root / STATS_PATH).exists()

    def _recover(self) -> None:
        """Reopen an interrupted dataset: committed episodes, orphan cleanup, complete staged episodes."""
        if (self.root / INFO_PATH).exists():
            info = read_info(self.root)
            if info["fps"] != self.fps:
                raise ValueError(f"{self.root / INFO_PATH}: fps is {info['fps']}, the writer was given {self.fps}")
            self.robot_type = info.get("robot_type", self.robot_type)
            self._features = {k: v for k, v in info["features"].items() if k not in DEFAULT_FEATURES}
            for ft in self._features.values():
                if ft["dtype"] == "video":
                    ft.pop("info", None)  # rewritten from the first video file at finalize
            self._sync_storage_from_features()
        episode_files = sorted((self.root / EPISODES_DIR).glob("*/*.parquet"))
        if episode_files:
            table = read_episodes_table(self.root, columns=pq.read_schema(episode_files[0]).names)
            self._rows = table.to_pylist()
            if [r["episode_index"] for r in self._rows] != list(range(len(self._rows))):
                raise ValueError(f"{self.root}: committed episode indices are not 0..{len(self._rows) - 1}")
            self._tasks = read_tasks_file(self.root)
            self._frames = int(sum(r["length"] for r in self._rows))
        self._remove_orphans()
        if not self.staging.is_dir():
            return
        for tmp in self.staging.glob(".tmp-*"):
            shutil.rmtree(tmp, ignore_errors=True)  # an episode interrupted while being written
        if self._features is None and (self.staging / SCHEMA_FILE).exists():
            schema = read_json(self.staging / SCHEMA_FILE)
            if schema["fps"] != self.fps:
                raise ValueError(f"{self.staging / SCHEMA_FILE}: fps is {schema['fps']}, "
                                 f"the writer was given {self.fps}")
            self._features = schema["features"]
            self._sync_storage_from_features()
        for d in sorted(self.staging.glob("episode-*")):
            index = int(d.name.split("-")[1])
            if index < len(self._rows):  # committed by a finalize that stopped before cleaning up
                shutil.rmtree(d, ignore_errors=True)
                continue
            if index != self.num_episodes:
                raise ValueError(f"{d}: staged episode {index} does not follow episode {self.num_episodes - 1}")
            rec = json.loads((d / EPISODE_FILE).read_text())
            if self._task_index(rec["instruction"]) != rec["task_index"]:
                raise ValueError(f"{d}: task index {rec['task_index']} disagrees with the task list")
            self._staged.append(rec)
            self._frames += rec["length"]

    def _sync_storage_from_features(self) -> None:
        dtypes = {ft["dtype"] for k, ft in self._features.items() if k.startswith("observation.images.")}
        if dtypes:
            self.rgb_storage = "video" if "video" in dtypes else "image"
        ddt = {ft["dtype"] for k, ft in self._features.items() if k.startswith("observation.depth.")}
        if ddt:
            self.depth_storage = "uint16_mm" if "uint16" in ddt else "float32"

    def _remove_orphans(self) -> None:
        keep = set()
        for r in self._rows:
            keep.add(self.root / DATA_PATH.format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]))
            for key in self._video_keys():
                keep.add(self.root / VIDEO_PATH.format(video_key=key, chunk_index=r[f"videos/{key}/chunk_index"],
                                                       file_index=r[f"videos/{key}/file_index"]))
        for top in ("data", "videos"):
            for f in (self.root / top).rglob("*") if (self.root / top).is_dir() else []:
                if f.is_file() and f not in keep:
                    f.unlink()


def _row_stats(row: dict) -> dict[str, dict[str, list]]:
    out: dict[str, dict[str, list]] = {}
    for name, v in row.items():
        if name.startswith("stats/") and v is not None:
            key, stat = name[len("stats/"):].rsplit("/", 1)
            out.setdefault(key, {})[stat] = v
    return out


def read_tasks_file(root: Path) -> list[str]:
    path = Path(root) / TASKS_PATH
    try:
        return read_tasks(pq.read_table(path), str(path))
    except (pa.ArrowInvalid, OSError) as e:
        raise ValueError(f"{path}: not a readable parquet file ({e})") from e


def write_table_atomic(path: Path, table: pa.Table) -> None:
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
