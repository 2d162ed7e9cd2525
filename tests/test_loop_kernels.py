"""The compiled loop-verification kernels against plain numpy / scipy references (backend/loop_kernels.py; their grid: tests/test_planar_grid.py;
the scan-context distance of backend/place_recognition.py). Run with MMWAVE_SLAM_NO_JIT=1 too."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mmwave_slam.backend.config import LoopClosureConfig
from mmwave_slam.backend.loop_kernels import voxel_means
from mmwave_slam.backend.loop_verify import _evaluate, _gauss_newton, _Target, downsample
from mmwave_slam.backend.place_recognition import shifted_distance
from mmwave_slam.frontend.geometry import wrap_angle


def _walls(rng):
    t = np.arange(0.0, 4.0, 0.05)
    walls = np.concatenate([np.column_stack([t, np.zeros_like(t)]), np.column_stack([np.zeros_like(t), t]),
                            np.column_stack([t, np.full_like(t, 2.5)]), np.column_stack([np.full_like(t, 4.0), t])])
    return walls + rng.normal(0.0, 0.01, walls.shape)


def _reference_step(source, target, pose, cfg):
    """One damped Geman-McClure point-to-line Gauss-Newton step in plain numpy (cKDTree partners);
    None when fewer than 3 line partners."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    world = np.column_stack([source[:, 0] * c - source[:, 1] * s + pose[0], source[:, 0] * s + source[:, 1] * c + pose[1]])
    dist, idx = cKDTree(target.xy).query(world, distance_upper_bound=cfg.max_correspondence)
    keep = np.isfinite(dist)
    keep[keep] = target.on_line[idx[keep]]
    if keep.sum() < 3:
        return None
    pts, nrm = world[keep], target.normals[idx[keep]]
    jac = np.column_stack([nrm, nrm[:, 1] * (pts[:, 0] - pose[0]) - nrm[:, 0] * (pts[:, 1] - pose[1])])
    r = np.einsum("nd,nd->n", nrm, pts - target.xy[idx[keep]])
    w = (cfg.point_sigma ** 2 / (cfg.point_sigma ** 2 + r ** 2)) ** 2
    hess = (jac * w[:, None]).T @ jac + np.diag(cfg.point_sigma ** 2 / np.asarray(cfg.max_variance)) * w.sum()
    step = -np.linalg.solve(hess, (jac * w[:, None]).T @ r)
    out = pose + step
    out[2] = wrap_angle(out[2])
    return out


def test_gauss_newton_kernel_equals_numpy_steps():
    """Every step of the kernel is the numpy normal-equation step (to rounding); a start without line
    partners stays where it is."""
    rng = np.random.default_rng(8)
    walls = _walls(rng)
    cfg = LoopClosureConfig(convergence=1e-300)
    target = _Target.build(walls, cfg)
    source = walls[::3] @ np.array([[np.cos(0.1), np.sin(0.1)], [-np.sin(0.1), np.cos(0.1)]]) + [0.2, -0.1]
    for start in ([0.0, 0.0, 0.0], [-0.1, 0.05, -0.05], [0.1, 0.2, 3.1]):
        ref = np.asarray(start, dtype=float)
        for n in range(1, 6):
            ref = _reference_step(source, target, ref, cfg)
            np.testing.assert_allclose(_gauss_newton(source, target, np.array([start]), n, cfg)[0], ref, atol=1e-12)
    far = np.array([[40.0, 40.0, 0.5]])
    np.testing.assert_array_equal(_gauss_newton(source, target, far, 5, cfg), far)
    np.testing.assert_array_equal(_gauss_newton(np.zeros((0, 2)), target, far, 5, cfg), far)


def test_evaluate_equals_numpy_scores():
    rng = np.random.default_rng(9)
    walls = _walls(rng)
    cfg = LoopClosureConfig()
    target = _Target.build(walls, cfg)
    source = walls[::2] + rng.normal(0.0, 0.05, walls[::2].shape)
    poses = np.array([[0.0, 0.0, 0.0], [0.2, -0.1, 0.05], [30.0, 0.0, 0.0]])
    gate = cfg.max_correspondence
    dist, idx, fitness, rmse, score = _evaluate(source, target, poses, gate)
    for k, (x, y, yaw) in enumerate(poses):
        c, s = np.cos(yaw), np.sin(yaw)
        world = source @ np.array([[c, s], [-s, c]]) + [x, y]
        d, i = cKDTree(target.xy).query(world, distance_upper_bound=gate)
        np.testing.assert_array_equal(idx[k], i)
        found = np.isfinite(d)
        safe = np.minimum(i, len(target.xy) - 1)
        line = found & target.on_line[safe]
        err = np.where(line, np.abs(np.einsum("nd,nd->n", target.normals[safe], world - target.xy[safe])),
                       np.where(found, d, gate))
        err = np.minimum(err, gate)
        assert fitness[k] == found.mean()
        np.testing.assert_allclose(score[k], np.mean(err ** 2), rtol=1e-12)
        if found.any():
            np.testing.assert_allclose(rmse[k], np.sqrt(np.mean(err[found] ** 2)), rtol=1e-12)
        else:
            assert np.isnan(rmse[k]) and score[k] == pytest.approx(gate ** 2)
    _, _, fitness, rmse, score = _evaluate(np.zeros((0, 2)), target, poses, gate)
    assert (fitness == 0).all() and np.isnan(rmse).all() and (score == gate ** 2).all()


def _unique_downsample(xy, voxel):
    """The np.unique voxel means the kernel replaced."""
    cells = np.floor(xy / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    code = cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]
    _, inverse, counts = np.unique(code, return_inverse=True, return_counts=True)
    sums = np.column_stack([np.bincount(inverse, xy[:, 0], len(counts)), np.bincount(inverse, xy[:, 1], len(counts))])
    return sums / counts[:, None]


@pytest.mark.parametrize("spread", [0.05, 2.0, 50.0])          # one cell, compact (one sweep), sparse (sort)
def test_downsample_equals_unique_bit_for_bit(spread):
    rng = np.random.default_rng(int(10 * spread))
    xy = rng.normal(0.0, spread, (700, 2)) + [-13.0, 7.0]
    xy[::5] = np.round(xy[::5], 1)
    np.testing.assert_array_equal(downsample(xy, 0.1), _unique_downsample(xy, 0.1))
    np.testing.assert_array_equal(voxel_means(xy, 0.1), _unique_downsample(xy, 0.1))
    assert downsample(np.zeros((0, 2)), 0.1).shape == (0, 2)
    with pytest.raises(ValueError):
        downsample(np.array([[0.0, np.nan]]), 0.1)


def _einsum_shifted_distance(query, entries):
    sectors = query.shape[1]
    idx = (np.arange(sectors)[None, :] - np.arange(sectors)[:, None]) % sectors
    rolled = query[:, idx].transpose(1, 0, 2)
    qn, en = np.linalg.norm(rolled, axis=1), np.linalg.norm(entries, axis=1)
    dot = np.einsum("hrs,mrs->mhs", rolled, entries)
    both = (qn[None] > 0) & (en[:, None] > 0)
    cos = np.divide(dot, qn[None] * en[:, None], out=np.zeros_like(dot), where=both)
    n = both.sum(axis=2)
    dist = np.where(n > 0, 1.0 - (cos * both).sum(axis=2) / np.maximum(n, 1), 1.0)
    best = np.argmin(dist, axis=1)
    return dist[np.arange(len(entries)), best], best


def test_shifted_distance_kernel_equals_einsum_form():
    rng = np.random.default_rng(11)
    for trial in range(50):
        query = np.log1p(rng.poisson(rng.uniform(0.05, 2.0), (12, 36)).astype(float))
        entries = np.log1p(rng.poisson(rng.uniform(0.05, 2.0), (6, 12, 36)).astype(float))
        entries[0] = np.roll(query, trial % 36, axis=1)
        entries[1] = 0.0                                         # empty entry: distance 1
        dist, shift = shifted_distance(query, entries)
        ref_dist, ref_shift = _einsum_shifted_distance(query, entries)
        np.testing.assert_allclose(dist, ref_dist, atol=1e-14)
        np.testing.assert_array_equal(shift, ref_shift)
        assert shift[0] == trial % 36 and dist[0] == pytest.approx(0.0, abs=1e-12) and dist[1] == 1.0
