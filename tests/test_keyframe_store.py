"""The on-disk scan store and the pipeline's single copy of each keyframe scan
(docs/performance.md "Long runs"): lossless round trip, bounded cache, scans released from RAM,
and a grid that re-draws from a ray source instead of kept contributions."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.backend.keyframe_store import BYTES_PER_POINT, ScanStore
from mmwave_slam.backend.keyframes import planar_xy
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.mapping.config import load_mapping_config
from mmwave_slam.mapping.grid import OccupancyGrid


def _scan(rng: np.random.Generator, n: int, t: float = 1.5) -> MergedScan:
    pts = rng.normal(size=(n, 3))
    pts[:1, 0] = np.nan                                  # non-finite values survive the round trip
    snr = np.full(n, np.nan)
    return MergedScan(t, pts, rng.normal(size=(n, 3)), rng.integers(-1, 3, n), rng.normal(size=n), snr,
                      rng.random(n) < 0.3, rng.random(n) < 0.1)


def test_round_trip_is_bit_identical_and_cache_is_bounded(tmp_path):
    rng = np.random.default_rng(0)
    scans = [_scan(rng, n, 0.1 * k) for k, n in enumerate([5, 0, 17, 40])]
    store = ScanStore(tmp_path, cache=2)
    for k, s in enumerate(scans):
        store.put(k, s)
    assert store.nbytes == sum(len(s) for s in scans) * BYTES_PER_POINT
    assert len(store._cache) == 2 and len(store) == 4
    for k, s in reversed(list(enumerate(scans))):
        got = store.get(k)
        assert got.t == s.t
        for name in ("points", "origin", "radar", "doppler", "snr", "moving", "synthetic"):
            a, b = getattr(got, name), getattr(s, name)
            assert a.dtype == b.dtype and a.shape == b.shape
            assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    assert store.reads == 2                              # 3 and 2 were in the 2-scan cache; 1 and 0 had left it
    with pytest.raises(ValueError, match="already stored"):
        store.put(1, scans[1])
    with pytest.raises(KeyError):
        store.get(9)
    store.close()                                        # a given directory keeps its file
    assert (tmp_path / "scans.bin").stat().st_size == store.nbytes


def test_temporary_store_deletes_its_file():
    store = ScanStore()
    store.put(0, _scan(np.random.default_rng(1), 8))
    path = store.path
    assert path.is_file()
    store.close()
    assert not path.exists()


def test_grid_redraws_from_the_source_not_from_kept_contributions():
    rng = np.random.default_rng(2)
    cfg = load_mapping_config().grid
    scan = _scan(rng, 50)
    scan = MergedScan(0.0, np.abs(scan.points) + 0.5, np.zeros((50, 3)), np.zeros(50, dtype=int),
                      np.zeros(50), np.zeros(50))
    calls = []

    def rays():
        calls.append(1)
        return scan.origin, scan.points, np.ones(50, dtype=bool)

    grid = OccupancyGrid(cfg)
    grid.integrate_source((0.0, 0.0, 0.0), rays, cfg.radar, 0)
    assert len(calls) == 1 and set(vars(grid._keyframes[0])) == {"pose", "rays", "model"}
    assert grid.update_poses({0: (1.0, 0.5, 0.3)}) == [0]
    assert len(calls) == 3                               # old contribution recomputed and removed, new drawn
    fresh = OccupancyGrid(cfg)
    fresh.integrate(np.array([1.0, 0.5, 0.3]), scan, 0)
    np.testing.assert_allclose(grid.lookup(np.array([[1.5, 1.0], [2.5, 2.0], [3.0, 1.5]])),
                               fresh.lookup(np.array([[1.5, 1.0], [2.5, 2.0], [3.0, 1.5]])), atol=1e-12)
    grid.remove(0)
    assert np.abs(grid.log_odds()).max() < 1e-12


def test_pipeline_keeps_one_copy_of_each_scan_on_disk(tmp_path):
    from mmwave_slam.backend.pipeline import SlamPipeline
    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.eval.slam_config import load_slam_config
    from mmwave_slam.mapping.slam_map import SlamMap
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot = load_robot("thesis_3radar")
    run = simulate(load_world("thesis_corridor"), robot, 12.0, seed=1)
    cfg = load_slam_config()
    pipe = SlamPipeline(robot, cfg, np.random.default_rng(0))
    seen: dict[int, np.ndarray] = {}
    pipe.on_keyframe.append(lambda u: seen.__setitem__(u.key, planar_xy(u.keyframe.scan)))
    smap = SlamMap(cfg.mapping).attach(pipe)
    for ev in run.events:
        pipe.process(ev)
    pipe.finish()
    assert len(pipe.updates) > 10 and len(pipe.store) == len(pipe.frontend.candidates)
    assert all(u.keyframe.scan is None and u.keyframe.xy is None for u in pipe.updates)
    assert all(c.scan is None for c in pipe.frontend.candidates)
    for u in pipe.updates:                               # the stored scan is the one the listeners saw
        assert np.array_equal(planar_xy(pipe.keyframe_scan(u.key)), seen[u.key])
        assert np.array_equal(pipe.backend.loops.keyframe_xy(u.key), seen[u.key])
    assert smap.grid.shape[0] > 0 and smap.draws == len(pipe.updates)
    pipe.close()


def test_index_spills_and_finds_every_scan(tmp_path):
    """With 2-row chunks the store's index (offset, points, time per scan) lives in a scratch file:
    scans put in order (with gaps) and out of order all come back bit for bit; unknown ones do not."""
    rng = np.random.default_rng(4)
    order = [0, 1, 2, 5, 6, 9, 10, 11, 14, 20, 21, 3, 7]        # the last two below earlier ones
    scans = {k: _scan(rng, int(rng.integers(0, 12)), 0.1 * k) for k in order}
    store = ScanStore(tmp_path, cache=1, chunk=2)
    for k in order:
        store.put(k, scans[k])
    assert store._rows.ram_base > 0 and len(store) == len(order)
    assert all(k in store for k in order) and not any(k in store for k in (-1, 4, 8, 12, 19, 22))
    for k in reversed(order):
        got = store.get(k)
        assert got.t == scans[k].t
        for name in ("points", "origin", "radar", "doppler", "snr", "moving", "synthetic"):
            a, b = getattr(got, name), getattr(scans[k], name)
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    for k in (4, 13, 22):
        with pytest.raises(KeyError):
            store.get(k)
    with pytest.raises(ValueError, match="already stored"):
        store.put(5, scans[5])
    with pytest.raises(ValueError, match="already stored"):
        store.put(3, scans[3])
    store.close()
