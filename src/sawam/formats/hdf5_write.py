"""Write Episodes as a robomimic-style HDF5 file (the layout ``sawam.formats.hdf5`` reads), atomically."""
from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import h5py
import numpy as np

from ..depth import valid_mask
from ..io import atomic_path
from .episode import Episode
from .hdf5_mapping import MAPPING_ATTR, HDF5Mapping, flip_frames


def write_hdf5(path, episodes: Iterable[Episode], mapping: HDF5Mapping | None = None, *,
               compression: str | None = "gzip") -> None:
    """Write episodes as a robomimic-style file, atomically (a temporary file renamed onto ``path``).

    RGB/depth are flipped back if ``mapping.flip_images``; depth is written in ``mapping.depth_unit``
    (float32 metres, uint16 millimetres, or float32 normalised z); proprio is split by ``proprio_dims``.
    """
    m = mapping or HDF5Mapping()
    path = Path(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        total, n = 0, 0
        for i, ep in enumerate(episodes):
            where = f"{path}: episode {i}"
            ep.validate(where)
            g = data.create_group(f"demo_{i}")
            g.create_dataset(m.action_key, data=ep.actions)
            if ep.states is not None and m.states_key:
                g.create_dataset(m.states_key, data=ep.states)
            obs = g.create_group("obs")
            for cam, img in ep.rgb.items():
                if cam not in m.cameras:
                    raise KeyError(f"{where}: camera {cam!r} has no obs key in the mapping {sorted(m.cameras)}")
                obs.create_dataset(m.image_key(cam), data=flip_frames(img, m), chunks=(1, *img.shape[1:]),
                                   compression=compression)
            for cam, d in ep.depth.items():
                obs.create_dataset(m.depth_key(cam), data=_from_metres(flip_frames(d, m), m, where),
                                   chunks=(1, *d.shape[1:]), compression=compression)
            dims = m.proprio_dims or ((ep.proprio.shape[1],) if len(m.proprio_keys) == 1 else None)
            if dims is None or sum(dims) != ep.proprio.shape[1]:
                raise ValueError(f"{where}: proprio has {ep.proprio.shape[1]} dims; mapping.proprio_dims {dims} "
                                 f"must split it into {list(m.proprio_keys)}")
            for key, a, b in zip(m.proprio_keys, np.cumsum((0,) + tuple(dims))[:-1], np.cumsum(dims)):
                obs.create_dataset(key, data=ep.proprio[:, a:b])
            for cam, k in ep.intrinsics.items():
                g.create_dataset(f"camera/{cam}/intrinsics", data=np.asarray(k, np.float64))
            for cam, e in ep.extrinsics.items():
                g.create_dataset(f"camera/{cam}/extrinsics", data=np.asarray(e, np.float64))
            g.attrs.update(num_samples=ep.length, instruction=ep.instruction, success=bool(ep.success),
                           sawam_meta=json.dumps(ep.meta, default=_jsonable))
            total, n = total + ep.length, n + 1
        data.attrs.update(total=total, env_args=json.dumps({"env_name": "", "type": 1,
                                                            "env_kwargs": {"control_freq": m.fps or 20}}),
                          **{MAPPING_ATTR: json.dumps(m.to_dict())})
        if n == 0:
            raise ValueError(f"{path}: no episodes to write")


def _jsonable(x):
    return x.tolist() if hasattr(x, "tolist") else str(x)


def _from_metres(d: np.ndarray, m: HDF5Mapping, where: str) -> np.ndarray:
    """Metres -> the mapping's depth unit: float32 m, uint16 mm (0 = hole) or robosuite's normalised z."""
    if m.depth_unit == "m":
        return d.astype(np.float32)
    ok = valid_mask(d)
    if m.depth_unit == "mm":
        mm = np.where(ok, np.rint(np.where(ok, d, 0) * 1000.0), 0)
        if mm.max(initial=0) > 65535:
            raise ValueError(f"{where}: depth beyond 65.535 m does not fit uint16 millimetres")
        return mm.astype(np.uint16)
    if m.depth_near is None or m.depth_far is None:
        raise ValueError(f"{where}: depth_unit 'normalized-robosuite' needs depth_near and depth_far")
    near, far = float(m.depth_near), float(m.depth_far)
    z = (1.0 - near / np.where(ok, d, far)) / (1.0 - near / far)
    return z.astype(np.float32)
