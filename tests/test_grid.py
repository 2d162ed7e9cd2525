"""Log-odds occupancy grid: ray model, misses, margin, clamping, keyframe re-draw == full redraw."""

from __future__ import annotations

import numpy as np
import pytest

from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.io.events import LaserScan
from mmwave_slam.mapping.config import GridConfig, MappingConfig, RayModel, load_mapping_config
from mmwave_slam.mapping.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid, pack, ray_contribution, unpack

RES = 0.05
NO_MARGIN = GridConfig(radar=RayModel(free_margin=0.0))


def scan(points, origin=(0.0, 0.0, 0.5), moving=None) -> MergedScan:
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    n = len(pts)
    return MergedScan(0.0, pts, np.tile(origin, (n, 1)), np.zeros(n, dtype=int), np.zeros(n), np.zeros(n),
                      moving=None if moving is None else np.asarray(moving))


def centres(j, i=0):
    return np.column_stack([(np.asarray(j) + 0.5) * RES, np.full(len(np.atleast_1d(j)), (i + 0.5) * RES)])


def test_pack_round_trip_and_limit():
    i, j = np.array([-5, 0, 123456]), np.array([7, -2_000_000, 3])
    np.testing.assert_array_equal(np.column_stack(unpack(pack(i, j))), np.column_stack([i, j]))
    with pytest.raises(ValueError, match="too large"):
        pack(np.array([1 << 21]), np.array([0]))


def test_single_ray_frees_each_cell_once_and_marks_the_hit():
    cfg = NO_MARGIN
    cells, vals = ray_contribution(np.array([[0.025, 0.025]]), np.array([[1.025, 0.025]]), np.array([True]),
                                   cfg.radar, cfg)
    i, j = unpack(cells)
    assert set(i) == {0}
    got = dict(zip(j.tolist(), vals.tolist()))
    assert sorted(got) == list(range(21))                 # cells 0..19 crossed, 20 = the return
    assert all(got[k] == pytest.approx(cfg.l_free) for k in range(20))
    assert got[20] == pytest.approx(cfg.l_occupied)


def test_free_margin_keeps_cells_before_the_return():
    cfg = GridConfig(radar=RayModel(free_margin=0.1))
    cells, vals = ray_contribution(np.array([[0.025, 0.025]]), np.array([[1.025, 0.025]]), np.array([True]),
                                   cfg.radar, cfg)
    _, j = unpack(cells)
    # free samples stop 0.1 m before the return (x 0.925 m): cell 19 (0.95-1.0 m) is untouched
    assert 19 not in j and 18 in j and 20 in j


def test_radar_silence_does_not_clear_but_lidar_max_range_does():
    grid = OccupancyGrid(GridConfig(laser=RayModel(miss_clears=True, miss_range=2.0)))
    beams = np.array([1.0, np.inf, np.nan, 30.0])            # one return, three misses
    laser = LaserScan(0.0, "laser", 0.0, np.pi / 2, beams)
    grid.integrate_laser((0.0, 0.0, 0.0), laser, (0.025, 0.025, 0.0), range_max=20.0)   # rays on cell centres
    lo = grid.lookup(np.array([[0.5, 0.03], [0.03, 1.5], [-1.5, 0.03], [0.03, -1.9], [0.03, -2.5]]))
    assert lo[0] < 0 and lo[1] < 0 and lo[2] < 0 and lo[3] < 0      # the return and all misses free
    assert lo[4] == 0.0                                              # beyond miss_range: untouched
    assert grid.lookup(np.array([[1.03, 0.03]]))[0] > 0
    # the same miss for a radar ray model (miss_clears false) leaves the map untouched
    radar = OccupancyGrid(GridConfig(laser=RayModel(miss_clears=False)))
    radar.integrate_laser((0.0, 0.0, 0.0), LaserScan(0.0, "r", 0.0, 0.1, np.array([np.inf])), (0, 0, 0), 20.0)
    assert radar.shape == (0, 0) or not radar.log_odds().any()
    with pytest.raises(ValueError, match="miss_range"):
        RayModel(miss_clears=True)


def test_clamping_applies_at_read_time_only():
    cfg = GridConfig(l_max=2.0, radar=RayModel(free_margin=0.0))
    grid = OccupancyGrid(cfg)
    for k in range(5):                                    # 5 hits: sum 4.25, read as 2.0
        grid.integrate((0, 0, 0), scan([[1.025, 0.025, 0.5]], origin=(0.025, 0.025, 0.5)), k)
    hit = np.array([[1.03, 0.03]])
    assert grid.lookup(hit)[0] == pytest.approx(2.0)
    for k in range(3):                                    # removing 3 leaves 2 hits = 1.7, not 2.0 - 2.55
        grid.remove(k)
    assert grid.lookup(hit)[0] == pytest.approx(2 * cfg.l_occupied)
    assert grid.labels()[grid.labels() != UNKNOWN].size > 0


def test_moving_and_non_finite_points_are_counted_not_drawn():
    grid = OccupancyGrid(NO_MARGIN)
    s = scan([[1.0, 0.0, 0.5], [np.nan, 0.0, 0.5], [0.0, 1.0, 0.5]], moving=[False, False, True])
    grid.integrate((0, 0, 0), s)
    assert grid.dropped["moving"] == 1 and grid.dropped["non_finite"] == 1
    assert grid.lookup(np.array([[0.01, 1.01]]))[0] == 0.0
    with pytest.raises(ValueError, match="finite"):
        grid.integrate((np.nan, 0, 0), s)


def random_scan(rng: np.random.Generator, n: int = 60) -> MergedScan:
    ang = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(0.5, 3.0, n)
    pts = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(n, 0.5)])
    origins = np.where(rng.random(n)[:, None] < 0.5, [0.68, 0.0, 0.52], [0.28, 0.35, 0.52])
    return MergedScan(0.0, pts, origins, np.zeros(n, dtype=int), np.zeros(n), np.zeros(n))


def test_incremental_update_equals_full_redraw():
    rng = np.random.default_rng(42)
    cfg = load_mapping_config().grid
    scans = [random_scan(rng) for _ in range(12)]
    poses = {k: np.array([0.4 * k, 0.1 * k, 0.2 * k]) for k in range(12)}
    grid = OccupancyGrid(cfg)
    for k, s in enumerate(scans):
        grid.integrate(poses[k], s, k)
    moved = {k: poses[k] + [0.3, -0.2, 0.1] for k in (1, 4, 7)}             # loop closure moved these
    tiny = {k: poses[k] + [0.01, 0.0, 0.004] for k in (2, 9)}               # below 2 cm / 0.5 deg
    assert sorted(grid.update_poses({**moved, **tiny})) == [1, 4, 7]
    assert np.allclose(grid.pose(2), poses[2])                               # still drawn at the old pose
    fresh = OccupancyGrid(cfg)
    drawn = {**poses, **moved}
    for k, s in enumerate(scans):
        fresh.integrate(drawn[k], s, k)
    xs, ys = np.meshgrid(np.arange(-4, 10, RES) + RES / 2, np.arange(-4, 6, RES) + RES / 2)
    probe = np.column_stack([xs.ravel(), ys.ravel()])
    a, b = grid.lookup(probe), fresh.lookup(probe)
    assert np.abs(b).max() > 1.0                                             # the comparison is not vacuous
    np.testing.assert_allclose(a, b, atol=1e-9)
    # and it differs from the map before the update
    before = OccupancyGrid(cfg)
    for k, s in enumerate(scans):
        before.integrate(poses[k], s, k)
    assert np.abs(before.lookup(probe) - a).max() > 0.5


def test_wall_scan_gives_free_corridor_and_occupied_wall():
    # points along a wall at y = 1.0 seen from a radar at the origin
    x = np.linspace(-1.0, 1.0, 80)
    grid = OccupancyGrid(load_mapping_config().grid)
    grid.integrate((0, 0, 0), scan(np.column_stack([x, np.full(80, 1.0), np.full(80, 0.5)])))
    lab = grid.labels()
    i0, j0 = int(round(grid.origin[1] / RES)), int(round(grid.origin[0] / RES))
    row_wall, row_mid = int(np.floor(1.0 / RES)) - i0, int(np.floor(0.5 / RES)) - i0
    cols = np.arange(int(np.floor(-0.5 / RES)), int(np.floor(0.5 / RES))) - j0
    assert (lab[row_wall, cols] == OCCUPIED).mean() > 0.9
    assert (lab[row_mid, cols] == FREE).all()
    assert (lab[row_wall + 3, cols] == UNKNOWN).all()                       # behind the wall: never seen


def test_config_defaults_match_the_yaml():
    assert load_mapping_config() == MappingConfig()        # the yaml states the model's defaults
    cfg = load_mapping_config()
    assert cfg.grid.resolution == 0.05 and cfg.grid.radar.miss_clears is False
    assert cfg.export.occupied_thresh == 0.65 and cfg.export.free_thresh == 0.196


def test_stateless_draw_equals_the_keyframe_api_and_undraws_exactly():
    rng = np.random.default_rng(11)
    cfg = load_mapping_config().grid
    s, pose = random_scan(rng), np.array([0.5, -0.3, 0.4])
    keyed = OccupancyGrid(cfg)
    keyed.integrate_rays(pose, s.origin, s.points, np.ones(len(s), bool), cfg.radar, 7)
    free = OccupancyGrid(cfg)
    free.draw(pose, (s.origin, s.points, np.ones(len(s), bool)), cfg.radar, +1.0, count=True)
    assert np.array_equal(free._sum, keyed._sum) and free.dropped == keyed.dropped and free.keyframe_ids == []
    free.draw(pose, (s.origin, s.points, np.ones(len(s), bool)), cfg.radar, -1.0)
    assert np.abs(free._sum).max() < 1e-12 and free.dropped == keyed.dropped
    with pytest.raises(ValueError, match="finite"):
        free.draw([0.0, np.nan, 0.0], (s.origin, s.points, np.ones(len(s), bool)), cfg.radar)
    # the re-draw test, vectorized: 2 cm / 0.5 deg (inclusive) are not a move, yaw wraps
    drawn = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, np.pi - 0.001], [1.0, 1.0, 0.0]])
    new = np.array([[0.02, 0.0, 0.0], [0.0, 0.021, 0.0], [0.0, 0.0, -np.pi + 0.001], [1.0, 1.0, 0.0088]])
    assert keyed.moved(drawn, new).tolist() == [False, True, False, True]
    assert not keyed.moved(drawn[0], new[0]) and keyed.moved(drawn[1], new[1])
