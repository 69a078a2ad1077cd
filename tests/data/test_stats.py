"""Dataset statistics: equal to a numpy reference, streaming, cached next to the dataset."""
import os

import numpy as np
import pytest

from sawam.data import stats as S
from sawam.depth import DepthCodec
from sawam.formats.episode import Episode, EpisodeList
from sawam.formats.hdf5 import HDF5Dataset, write_hdf5
from sawam.formats.lerobot import LeRobotDataset, LeRobotWriter
from sawam.normalize import Normalization
from tests.formats.rgbd_episodes import make_episodes


class ListSource(EpisodeList):
    """An in-memory EpisodeSource that records how it is read."""

    def __init__(self, episodes, path="mem"):
        super().__init__(episodes, path)
        self.calls = []

    def episode(self, i, *, rgb=True):
        self.calls.append((i, rgb))
        return super().episode(i, rgb=rgb)

    cameras = ("wrist", "agentview")
    has_depth = True


def test_stats_equal_numpy_reference():
    eps = make_episodes(3)
    src = ListSource(eps)
    st = S.compute_stats(src)
    assert src.calls == [(0, False), (1, False), (2, False)]  # one pass, one episode at a time, no images
    acts, prop = np.concatenate([e.actions for e in eps]), np.concatenate([e.proprio for e in eps])
    for got, ref in ((st.action, acts), (st.proprio, prop)):
        ref = ref.astype(np.float64)
        np.testing.assert_array_equal(got.min, ref.min(0))
        np.testing.assert_array_equal(got.max, ref.max(0))
        np.testing.assert_allclose(got.mean, ref.mean(0), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got.std, ref.std(0), rtol=1e-12)
        np.testing.assert_allclose(got.q01, np.quantile(ref, 0.01, axis=0), rtol=1e-12)  # exact below 100k steps
        np.testing.assert_allclose(got.q99, np.quantile(ref, 0.99, axis=0), rtol=1e-12)
        assert got.count == 36
    assert st.n_episodes == 3 and st.n_steps == 36
    for cam in ("wrist", "agentview"):
        d = np.concatenate([e.depth[cam] for e in eps])
        ok = np.isfinite(d) & (d > 0)
        p2, p98 = np.percentile(d[ok], [2, 98])
        assert st.depth[cam]["p_lo"] == pytest.approx(p2, rel=2e-3)
        assert st.depth[cam]["p_hi"] == pytest.approx(p98, rel=2e-3)
        assert st.depth[cam]["valid_fraction"] == pytest.approx(ok.mean(), rel=1e-12)
        assert st.depth[cam]["min"] == pytest.approx(d[ok].min()) and st.depth[cam]["max"] == pytest.approx(d[ok].max())
        fit = DepthCodec.fit({cam: (e.depth[cam] for e in eps)})  # the same streaming estimate
        assert st.depth_codec().bounds[cam] == pytest.approx(fit.bounds[cam], rel=1e-12)


def test_reservoir_quantiles_beyond_capacity():
    rng = np.random.default_rng(1)
    steps, k = 40_000, 4_000
    eps = []
    for _ in range(20):
        a = rng.standard_normal((steps // 20, 2)).astype(np.float32)
        eps.append(Episode(rgb={}, proprio=a.copy(), actions=a, instruction="x"))
    ref = np.concatenate([e.actions for e in eps]).astype(np.float64)
    errors = []  # rank error of each estimate: the fraction of the data below it, minus q
    for seed in range(5):
        st = S.compute_stats(ListSource(eps), reservoir=k, seed=seed)
        for q, got in ((0.01, st.action.q01), (0.99, st.action.q99)):
            errors += [(ref[:, d] <= got[d]).mean() - q for d in range(2)]
        np.testing.assert_allclose(st.action.std, ref.std(0), rtol=1e-10)  # moments stay exact
    sigma = np.sqrt(0.01 * 0.99 / k)  # sampling theory of a quantile from k uniform samples
    errors = np.array(errors)
    assert np.sqrt(np.mean(errors ** 2)) < 1.5 * sigma and np.abs(errors).max() < 5 * sigma
    assert abs(errors.mean()) < sigma  # unbiased


def test_save_load_normalization_and_codec(tmp_path):
    st = S.compute_stats(ListSource(make_episodes(2)), depth_mode="inverse")
    st.save(tmp_path / "s.json")
    back = S.DatasetStats.load(tmp_path / "s.json")
    assert back.to_dict() == st.to_dict()
    norm = back.normalization()
    assert isinstance(norm, Normalization)
    assert norm.action.low == tuple(st.action.min) and norm.proprio.high == tuple(st.proprio.max)
    codec = back.depth_codec()
    assert codec.mode == "inverse" and codec.bounds["wrist"] == (st.depth["wrist"]["p_lo"], st.depth["wrist"]["p_hi"])
    assert back.depth_codec("log").mode == "log"
    (tmp_path / "bad.json").write_text('{"action": 1}')
    with pytest.raises(ValueError, match="bad.json: not a sawam dataset statistics"):
        S.DatasetStats.load(tmp_path / "bad.json")


def test_nan_and_empty_sources():
    eps = make_episodes(2)
    eps[1].proprio[5, 0] = np.nan
    with pytest.raises(ValueError, match=r"mem: episode 1: proprio has NaN/inf at steps \[5\]"):
        S.compute_stats(ListSource(eps))
    with pytest.raises(ValueError, match="no episodes"):
        S.compute_stats(ListSource([]))


def test_load_or_compute_caches_next_to_dataset(tmp_path, monkeypatch):
    eps = make_episodes(2)
    h5 = tmp_path / "demo.hdf5"
    write_hdf5(h5, eps)
    root = tmp_path / "lr"
    with LeRobotWriter(root, fps=10) as w:
        for e in eps:
            w.add_episode(e)
    for src, where in ((HDF5Dataset(h5), tmp_path / "demo.hdf5.sawam_stats.json"),
                       (LeRobotDataset(root), root / "meta/sawam_stats.json")):
        st = S.load_or_compute_stats(src)
        assert where.is_file() and S.stats_path(src.path) == where
        with monkeypatch.context() as m:
            m.setattr(S, "compute_stats", lambda *a, **k: pytest.fail("should have loaded the saved stats"))
            again = S.load_or_compute_stats(src)
        assert again.to_dict() == st.to_dict()
    ds = LeRobotDataset(root)
    stamp = root / "data/chunk-000/file-000.parquet"
    os.utime(stamp, ns=(stamp.stat().st_atime_ns, stamp.stat().st_mtime_ns + 10**9))  # the dataset changed
    calls = []
    real = S.compute_stats
    monkeypatch.setattr(S, "compute_stats", lambda *a, **k: calls.append(1) or real(*a, **k))
    S.load_or_compute_stats(ds)
    assert calls == [1]
