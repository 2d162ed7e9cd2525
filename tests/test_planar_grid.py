"""PlanarGrid (frontend/planar_grid.py), both layouts: the same neighbours and distances as scipy's cKDTree.
Run with MMWAVE_SLAM_NO_JIT=1 too."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mmwave_slam.frontend.planar_grid import PlanarGrid


def _same_as_kd_tree(xy: np.ndarray, queries: np.ndarray, cell: float, k: int, bound: float) -> None:
    d_grid, i_grid = PlanarGrid(xy, cell).query(queries, k=k, distance_upper_bound=bound)
    d_tree, i_tree = cKDTree(xy).query(queries, k=k, distance_upper_bound=bound)
    np.testing.assert_array_equal(d_grid, d_tree)
    np.testing.assert_array_equal(i_grid, i_tree)


@pytest.mark.parametrize("cell", [0.03, 0.1, 0.3, 2.0])
@pytest.mark.parametrize("k, bound", [(1, 0.5), (15, 0.3), (4, 3.0)])
def test_grid_queries_equal_the_kd_trees(cell, k, bound):
    rng = np.random.default_rng(11)
    wall = np.column_stack([rng.uniform(-6, 6, 1500), rng.normal(1.0, 0.02, 1500)])      # dense line
    xy = np.vstack([wall, rng.uniform(-6, 6, (300, 2))])
    queries = np.vstack([xy[:50] + rng.normal(0, 0.05, (50, 2)), rng.uniform(-8, 8, (100, 2)),
                         [[40.0, -40.0], [-6.0, 1.0]]])     # one far from everything
    _same_as_kd_tree(xy, queries, cell, k, bound)


def test_grid_edge_cases():
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 1, (40, 2))
    _same_as_kd_tree(xy, xy, 0.1, 60, 0.5)                   # k beyond the map: padded with (inf, n)
    exact = np.array([[0.5, 0.0], [0.0, 0.25]])               # distance == bound is outside (strict)
    _same_as_kd_tree(exact, np.zeros((1, 2)), 0.1, 2, 0.5)
    d, i = PlanarGrid(np.zeros((0, 2)), 0.1).query(np.ones((3, 2)), k=2, distance_upper_bound=1.0)
    assert d.shape == (3, 2) and np.all(np.isinf(d)) and np.all(i == 0)
    d, i = PlanarGrid(xy, 0.1).query(np.zeros((0, 2)), distance_upper_bound=1.0)
    assert d.shape == (0,) and i.shape == (0,)
    # non-finite rows are never neighbours; non-finite queries have none
    with_nan = np.vstack([xy, [[np.nan, 0.5], [0.5, np.inf]]])
    d, i = PlanarGrid(with_nan, 0.1).query(np.array([[0.5, 0.5], [np.nan, 0.0]]), k=50, distance_upper_bound=5.0)
    assert set(i[0][np.isfinite(d[0])]) == set(range(40)) and np.all(i[1] == len(with_nan))


def test_sparse_wide_map_gets_coarser_cells_and_stays_exact():
    rng = np.random.default_rng(4)
    xy = rng.uniform(-5000, 5000, (200, 2))
    grid = PlanarGrid(xy, 0.01)
    assert grid.cell > 0.01 and int(np.prod(grid.shape)) <= 4 * len(xy) + 1024
    _same_as_kd_tree(xy, rng.uniform(-5000, 5000, (50, 2)), 0.01, 3, 2000.0)


def test_grid_rejects_bad_input():
    with pytest.raises(ValueError, match="N, 2"):
        PlanarGrid(np.zeros((3, 3)), 0.1)
    with pytest.raises(ValueError, match="cell"):
        PlanarGrid(np.zeros((3, 2)), 0.0)
    with pytest.raises(ValueError, match="finite positive"):
        PlanarGrid(np.zeros((3, 2)), 0.1).query(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="k >= 1"):
        PlanarGrid(np.zeros((3, 2)), 0.1).query(np.zeros((1, 2)), k=0, distance_upper_bound=1.0)


@pytest.mark.parametrize("spread", [0.5, 5.0, 400.0])        # 400 m: a sparse cloud, widened cells
def test_reach_grid_nearest_equals_kdtree(spread):
    """The cell-list layout (reach > 0, loop verification): the nearest within the gate, ties to the lowest index."""
    rng = np.random.default_rng(int(spread))
    xy = rng.normal(0.0, spread, (300, 2))
    xy[::7] = np.round(xy[::7], 1)                             # points on exact cell borders (and duplicates)
    queries = np.concatenate([xy + rng.normal(0.0, 0.2, xy.shape), rng.uniform(-3 * spread, 3 * spread, (300, 2)),
                              [[1e300, -1e300]]])
    grid = PlanarGrid(xy, 0.3, reach=0.3)
    tree = cKDTree(xy)
    for gate in (0.3, 0.1):
        dist, idx = grid.query(queries, distance_upper_bound=gate)
        ref_dist, ref_idx = tree.query(queries, distance_upper_bound=gate)
        np.testing.assert_array_equal(idx == len(xy), ref_idx == len(xy))
        tie = idx != ref_idx                                    # equally near duplicates: the lowest index
        np.testing.assert_array_equal(xy[idx[tie]], xy[ref_idx[tie]])
        assert (idx[tie] < ref_idx[tie]).all()
        np.testing.assert_allclose(dist, ref_dist, rtol=1e-15)
    dist, idx = grid.query(np.array([[np.nan, 0.0], [0.0, np.inf]]), distance_upper_bound=0.3)    # (cKDTree refuses these)
    assert np.isinf(dist).all() and (idx == len(xy)).all()
    assert len(grid.order) <= 36 * len(xy)                       # every point listed in a few cells only
    with pytest.raises(ValueError):
        grid.query(queries, distance_upper_bound=0.31)                               # beyond the gate the grid was built for


def test_reach_grid_of_nothing_and_of_non_finite_points():
    for xy in (np.zeros((0, 2)), np.array([[np.nan, 1.0], [np.inf, 0.0]])):
        dist, idx = PlanarGrid(xy, 0.3, reach=0.3).query(np.array([[0.0, 1.0], [5.0, 5.0]]), distance_upper_bound=0.3)
        assert np.isinf(dist).all() and (idx == len(xy)).all()
    xy = np.array([[0.0, 0.0], [np.nan, 0.0], [0.1, 0.0]])      # a non-finite point is nobody's partner
    _, idx = PlanarGrid(xy, 0.3, reach=0.3).query(np.array([[0.04, 0.0], [0.09, 0.0]]), distance_upper_bound=0.3)
    np.testing.assert_array_equal(idx, [0, 2])
    with pytest.raises(ValueError):
        PlanarGrid(xy, 0.3, reach=-1.0)


@pytest.mark.parametrize("k", [1, 5])
def test_reach_grid_k_nearest_equal_the_kd_trees(k):
    rng = np.random.default_rng(5)
    xy = np.vstack([np.column_stack([rng.uniform(-3, 3, 400), rng.normal(0.5, 0.02, 400)]), rng.uniform(-3, 3, (100, 2))])
    queries = np.vstack([xy[:60] + rng.normal(0, 0.1, (60, 2)), rng.uniform(-4, 4, (60, 2))])
    for bound in (0.3, 0.17):
        d_grid, i_grid = PlanarGrid(xy, 0.3, reach=0.3).query(queries, k=k, distance_upper_bound=bound)
        d_tree, i_tree = cKDTree(xy).query(queries, k=k, distance_upper_bound=bound)
        np.testing.assert_array_equal(d_grid, d_tree)
        np.testing.assert_array_equal(i_grid, i_tree)


def test_kernel_arrays_check_the_bound_against_the_reach():
    grid = PlanarGrid(np.zeros((3, 2)), 0.3, reach=0.3)
    assert len(grid.arrays(0.3)) == 7
    for bound in (0.31, 0.0):
        with pytest.raises(ValueError, match="reach"):
            grid.arrays(bound)
    with pytest.raises(ValueError, match="reach"):
        PlanarGrid(np.zeros((3, 2)), 0.3).arrays(0.1)          # no reach: nearest_one does not apply
