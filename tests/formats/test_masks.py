"""Mask files beside a dataset: written / read / attached, and used by the Table II masked metrics."""
import math

import numpy as np
import pytest

from sawam.formats.masks import attach_masks, mask_file, masks_root, read_episode_masks, write_episode_masks

LABELS = {"background": 0, "arm": 1, "gripper": 2, "target": 3}


def test_write_read_attach(tmp_path):
    lab = np.zeros((5, 8, 8), np.uint8)
    lab[:, :2] = 1
    lab[:, 2:3] = 2
    lab[:, 5:, 5:] = 3
    path = write_episode_masks(tmp_path, 4, {"wrist": lab, "agentview": lab[:, ::-1].copy()}, LABELS, task="Lift")
    assert path == mask_file(tmp_path, 4) == tmp_path / "masks" / "episode_000004.npz"
    assert masks_root(tmp_path / "x.hdf5") == tmp_path / "x.hdf5.masks"
    got = read_episode_masks(tmp_path, 4)
    np.testing.assert_array_equal(got["labels"]["wrist"], lab)
    np.testing.assert_array_equal(got["masks"]["wrist"], lab > 0)
    np.testing.assert_array_equal(got["target_masks"]["wrist"], lab == 3)
    assert got["meta"]["task"] == "Lift" and read_episode_masks(tmp_path, 0) is None

    class Ep:
        length, meta = 5, {}

    class Src:
        path = str(tmp_path)

    ep = attach_masks(Src(), 4, Ep())
    assert set(ep.meta["masks"]) == {"wrist", "agentview"} and ep.meta["masks"]["wrist"].shape == (5, 8, 8)
    ep.length = 6
    ep.meta = {}
    with pytest.raises(ValueError, match="6"):
        attach_masks(Src(), 4, ep)
    with pytest.raises(ValueError, match="uint8"):
        write_episode_masks(tmp_path, 0, {"wrist": lab.astype(bool)}, LABELS)


def test_worldmodel_reads_masks_beside_the_dataset(tmp_path):
    """The Table II masked metrics come from the mask files when the episodes carry none themselves."""
    from sawam.analysis.worldmodel import evaluate_world_model
    from tests.analysis.test_worldmodel import MemorySource, Oracle, _episodes
    from tests.helpers import micro_config

    cfg = micro_config()
    eps = _episodes(n=2, size=32)
    for i, ep in enumerate(eps):
        labels = {c: (np.asarray(m, bool) * 3).astype(np.uint8) for c, m in ep.meta.pop("masks").items()}
        write_episode_masks(tmp_path, i, labels, LABELS)
    src = MemorySource(eps)
    src.path = str(tmp_path)
    res = evaluate_world_model(Oracle(cfg, eps[1]), src, steps=[(1, 2), (1, 5)], crop_view=False, batch_size=2)
    for c in cfg.policy.cameras:
        m = res.cameras[c]
        assert m["psnr_m_n"] == 2 and m["psnr_m"] == math.inf and res.depth_masked[c]["n"] > 0
