"""Reading LeRobot's nested-list depth: one 35-frame episode of an ``(H, W, 1)`` float32 depth column.

    .venv/bin/python benchmarks/bench_lerobot_depth.py [--size 224x224] [--frames 35] [--repeats 7]

The parquet file has the column exactly as LeRobot writes it (HF ``datasets`` ``Array3D``: list<list<list<float>>>
with the extension metadata, as in ``tests/fixtures/lerobot_rgbd``). Timed, round-robin in one process:

* ``sawam episode``: ``LeRobotDataset.episode(0, rgb=False)`` on the whole dataset folder (parquet read,
  bookkeeping checks, depth to metres, the metric check), what ``sawam stats`` and training do per episode;
* ``column_numpy``: the nested-list -> ``T,H,W,1`` array step alone (list offsets flattened by pyarrow);
* ``to_pylist reference``: ``np.asarray(column.to_pylist())``, the per-element Python-object path, for scale.
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from sawam.formats.lerobot import LeRobotDataset  # noqa: E402
from sawam.formats.lerobot_frames import column_numpy  # noqa: E402
from sawam.perf import interleaved  # noqa: E402

FIXTURE = REPO / "tests" / "fixtures" / "lerobot_rgbd"
KEY = "observation.depth.agentview"


def make_dataset(root: Path, h: int, w: int, frames: int) -> None:
    """The fixture's metadata, one episode of ``frames`` steps at ``h x w``, depth as LeRobot stores it."""
    shutil.copytree(FIXTURE / "meta", root / "meta")
    info = json.loads((root / "meta/info.json").read_text())
    f = info["features"]
    for k in list(f):
        if k.startswith("observation.images.") or k == "observation.depth.wrist":
            del f[k]
    f["observation.images.agentview"] = {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
    f[KEY]["shape"] = [h, w, 1]
    info.update(total_episodes=1, total_frames=frames, total_tasks=1, splits={"train": "0:1"}, video_path=None)
    (root / "meta/info.json").write_text(json.dumps(info))
    rng = np.random.default_rng(0)
    depth = (0.5 + rng.random((frames, h, w, 1))).astype(np.float32)
    offsets = [pa.array(np.arange(0, n * s + 1, s, dtype=np.int32)) for n, s in
               ((frames * h * w, 1), (frames * h, w), (frames, h))]
    col = pa.array(depth.ravel())
    for off in offsets:
        col = pa.ListArray.from_arrays(off, col)
    field = pa.field(KEY, col.type, metadata={b"ARROW:extension:name": b"datasets.features.features.Array3DExtensionType",
                                              b"ARROW:extension:metadata": json.dumps([[h, w, 1], "float32"]).encode()})
    image = pa.StructArray.from_arrays([pa.nulls(frames, pa.binary()), pa.nulls(frames, pa.string())], ["bytes", "path"])
    cols = {"observation.images.agentview": image, KEY: col,
            "observation.state": pa.array(list(rng.random((frames, 9)).astype(np.float32)), pa.list_(pa.float32(), 9)),
            "action": pa.array(list(rng.random((frames, 7)).astype(np.float32)), pa.list_(pa.float32(), 7)),
            "timestamp": pa.array((np.arange(frames) / info["fps"]).astype(np.float32)),
            "frame_index": pa.array(np.arange(frames)), "episode_index": pa.array(np.zeros(frames, np.int64)),
            "index": pa.array(np.arange(frames)), "task_index": pa.array(np.zeros(frames, np.int64))}
    schema = pa.schema([field if k == KEY else pa.field(k, v.type) for k, v in cols.items()])
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(list(cols.values()), schema=schema), root / "data/chunk-000/file-000.parquet")
    ep = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").slice(0, 1)
    keep = [c for c in ep.column_names if not c.startswith(("videos/", "stats/"))]
    ep = ep.select(keep).set_column(keep.index("length"), "length", pa.array([frames]))
    ep = ep.set_column(keep.index("dataset_to_index"), "dataset_to_index", pa.array([frames]))
    pq.write_table(ep, root / "meta/episodes/chunk-000/file-000.parquet")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="224x224")
    ap.add_argument("--frames", type=int, default=35)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(1)
    h, w = map(int, args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        make_dataset(root, h, w, args.frames)
        col = pq.read_table(root / "data/chunk-000/file-000.parquet", columns=[KEY])[KEY]

        def episode():
            ds = LeRobotDataset(root, cache_episodes=1)  # fresh: nothing cached between calls
            assert ds.episode(0, rgb=False).depth["agentview"].shape == (args.frames, h, w)

        times = interleaved({"sawam episode": episode,
                             "column_numpy": lambda: column_numpy(col, (h, w, 1), KEY),
                             "to_pylist reference": lambda: np.asarray(col.to_pylist(), np.float32)},
                            repeats=args.repeats)
    print(f"{args.frames} frames of {h}x{w}x1 float32 depth, 1 thread, median of {args.repeats}:")
    for name, t in times.items():
        print(f"  {name:22s} {statistics.median(t) * 1000:9.1f} ms")


if __name__ == "__main__":
    main()
