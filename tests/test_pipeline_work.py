"""Work-count regression tests of the pipeline speed-ups (docs/performance.md "Pipeline profile"):
deferred map drawing, ICP line normals fitted only at partners, Cramer minimal solves. No timing."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from mmwave_slam.frontend.doppler import _minimal_solves
from mmwave_slam.frontend.icp import _MapLines, line_normals
from mmwave_slam.frontend.planar_grid import PlanarGrid
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.mapping.config import load_mapping_config
from mmwave_slam.mapping.slam_map import SlamMap

RES = 0.05


def _scan(rng: np.random.Generator, n: int = 60) -> MergedScan:
    ang = rng.uniform(-1.2, 1.2, n)
    r = rng.uniform(0.8, 3.0, n)
    pts = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(n, 0.5)])
    origin = np.tile([0.3, 0.0, 0.5], (n, 1))
    return MergedScan(0.0, pts, origin, np.zeros(n, dtype=int), np.zeros(n), np.zeros(n))


def _probe() -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(-4, 10, RES) + RES / 2, np.arange(-4, 6, RES) + RES / 2)
    return np.column_stack([xs.ravel(), ys.ravel()])


def test_deferred_map_draws_each_keyframe_once_and_equals_a_fresh_drawing():
    rng = np.random.default_rng(3)
    cfg = load_mapping_config()
    scans = [_scan(rng) for _ in range(10)]
    poses = {k: np.array([0.4 * k, 0.1 * k, 0.15 * k]) for k in range(10)}
    smap = SlamMap(cfg)
    for k, s in enumerate(scans):
        smap.add(k, poses[k], s)
    for shift in (0.1, 0.2, 0.3):                      # three loop closures move every keyframe
        smap.on_poses_changed({k: p + [shift, -shift, 0.05] for k, p in poses.items()})
    assert smap.draws == 0 and smap.pending == 10     # nothing drawn before the map is read
    final = {k: p + [0.3, -0.3, 0.05] for k, p in poses.items()}
    grid = smap.grid
    assert smap.draws == 10 and smap.redrawn == 0 and smap.pending == 0
    fresh = smap.redraw(final)
    a, b = grid.lookup(_probe()), fresh.lookup(_probe())
    assert np.abs(b).max() > 1.0
    np.testing.assert_allclose(a, b, atol=1e-9)
    # a pose change after the read re-draws only the keyframes that moved beyond the threshold
    smap.on_poses_changed({2: final[2] + [0.5, 0.0, 0.0], 3: final[3] + [0.005, 0.0, 0.0]})
    _ = smap.grid
    assert smap.redrawn == 1 and smap.draws == 11
    _ = smap.grid
    np.testing.assert_allclose(smap.drawn_pose(2), final[2] + [0.5, 0.0, 0.0])


def test_map_lines_fit_only_partners_and_match_the_full_fit():
    rng = np.random.default_rng(5)
    x = rng.uniform(-3, 3, 400)
    map_xy = np.vstack([np.column_stack([x[:200], np.full(200, 1.0)]), np.column_stack([np.full(200, 2.0), x[200:]])])
    map_xy += rng.normal(0, 0.01, map_xy.shape)
    full_n, full_lin = line_normals(map_xy, cKDTree(map_xy), map_xy, 15, 0.3)
    lines = _MapLines(map_xy, PlanarGrid(map_xy, 0.1), 15, 0.3, 0.8)
    source = map_xy[rng.integers(0, len(map_xy), 50)] + rng.normal(0, 0.005, (50, 2))
    _, idx, use = lines.partners(source, np.zeros(3), 0.5)
    assert lines.fitted == len(np.unique(idx)) < len(map_xy)
    np.testing.assert_array_equal(use, full_lin[idx] >= 0.8)
    np.testing.assert_array_equal(lines.normals[idx], full_n[idx])
    lines.partners(source, np.zeros(3), 0.5)            # cached: no new fits
    assert lines.fitted == len(np.unique(idx))


def test_cramer_minimal_solves_match_lu_and_drop_singular_sets():
    rng = np.random.default_rng(7)
    am, bm = rng.normal(size=(200, 2, 2)), rng.normal(size=(200, 2))
    am[5] = [[1.0, 2.0], [2.0, 4.0]]                    # singular
    x = _minimal_solves(am, bm)
    keep = np.ones(200, bool)
    keep[5] = False
    assert len(x) == 199
    np.testing.assert_allclose(x, np.linalg.solve(am[keep], bm[keep][..., None])[..., 0], rtol=1e-8, atol=1e-8)
    a3, b3 = rng.normal(size=(20, 3, 3)), rng.normal(size=(20, 3))
    np.testing.assert_allclose(_minimal_solves(a3, b3), np.linalg.solve(a3, b3[..., None])[..., 0])


def _fed_map(chunk: int, scans: list, poses: dict) -> SlamMap:
    """A map attached to a stand-in pipeline (scans read through ``keyframe_scan``), fed 30 keyframes
    with a pose notification every 5, read once half-way, plus a key of its own and a re-added key."""
    from types import SimpleNamespace

    pipe = SimpleNamespace(on_keyframe=[], on_poses_changed=[], keyframe_scan=lambda k: scans[k])
    smap = SlamMap(load_mapping_config(), chunk=chunk).attach(pipe)
    for k in range(30):
        smap.on_keyframe(SimpleNamespace(key=k, pose=poses[k], keyframe=None))
        if k % 5 == 4:
            shift = np.array([0.02, -0.01, 0.004]) * k
            smap.on_poses_changed({j: poses[j] + shift for j in range(k + 1)} | {77: np.zeros(3)})
        if k == 15:
            _ = smap.grid                                  # draw the first 16, the rest stay pending
    smap.add(100, np.array([1.0, 2.0, 0.3]), scans[3])     # not a pipeline key: its own row
    smap.add(4, poses[4] + [0.3, 0.0, 0.0], scans[4])      # a drawn key given again: drawn anew
    smap.on_poses_changed({100: np.array([1.1, 2.0, 0.3])})
    return smap


def test_map_rows_spill_and_draw_the_same_grid():
    """With 2-row chunks the map's per-keyframe rows (newest pose, state) live mostly in a scratch
    file; the grid, the poses it draws at and the work counts equal those of the in-RAM map."""
    rng = np.random.default_rng(8)
    scans = [_scan(rng) for _ in range(30)]
    poses = {k: np.array([0.3 * k, 0.05 * k, 0.1 * k]) for k in range(30)}
    small, big = _fed_map(2, scans, poses), _fed_map(4096, scans, poses)
    assert small._rows.ram_base > 0 and len(small) == 31 and small.pending == big.pending > 0
    a, b = small.grid, big.grid
    assert np.array_equal(a._sum, b._sum) and small.drawn_keys == big.drawn_keys
    assert all(np.array_equal(small.drawn_pose(k), big.drawn_pose(k)) for k in small.drawn_keys)
    assert (small.draws, small.redrawn) == (big.draws, big.redrawn) and small.pending == 0
    final = {j: poses[j] + np.array([0.02, -0.01, 0.004]) * 29 for j in range(30)}
    final[4], final[100] = poses[4] + [0.3, 0.0, 0.0], np.array([1.1, 2.0, 0.3])
    fresh = small.redraw(final)
    assert sorted(small.drawn_keys) == sorted(final)
    np.testing.assert_allclose(a.lookup(_probe()), fresh.lookup(_probe()), atol=1e-9)
    np.testing.assert_allclose(small.drawn_pose(4), final[4])
    np.testing.assert_allclose(small.drawn_pose(100), final[100])
    np.testing.assert_allclose(small.drawn_pose(20), final[20])     # pending since the read: drawn at its newest pose
    assert set(small.scans) == {100, 4}                   # the pipeline's keys keep no per-key reader
