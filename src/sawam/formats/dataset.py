"""Open a dataset path with the reader of its format (LeRobot v3 folder or robomimic-style HDF5 file)."""
from __future__ import annotations

from pathlib import Path

from .episode import EpisodeSource
from .hdf5 import HDF5Dataset
from .lerobot import LeRobotDataset
from .lerobot_schema import INFO_PATH


def open_dataset(path, **kw) -> EpisodeSource:
    """A LeRobot v3 folder -> ``LeRobotDataset``; a ``.hdf5``/``.h5`` file -> ``HDF5Dataset``.

    Keyword arguments go to the reader (``cameras=``; ``mapping=`` for HDF5, ignored for LeRobot).
    """
    p = Path(path)
    if p.is_dir():
        if not (p / INFO_PATH).is_file():
            raise FileNotFoundError(f"{p}: a folder without {INFO_PATH}, so not a LeRobot v3 dataset")
        kw.pop("mapping", None)
        return LeRobotDataset(p, **kw)
    if p.suffix.lower() in (".hdf5", ".h5"):
        return HDF5Dataset(p, **kw)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such dataset")
    raise ValueError(f"{p}: expected a LeRobot v3 folder or an .hdf5/.h5 file")
