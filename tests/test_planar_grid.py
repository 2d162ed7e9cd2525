"""PlanarGrid (frontend/planar_grid.py): the same neighbours and distances as scipy's cKDTree."""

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
