"""Compiled kernels of loop verification: point-to-line Gauss-Newton from several starts, the
fitness / RMSE / score of a registration, and the voxel thinning of the clouds it registers.

A loop submap holds a few hundred points and a query cloud ~150; the registration asks for the
nearest submap point of every query point tens of times per start. The submap is indexed by a
:class:`~mmwave_slam.frontend.planar_grid.PlanarGrid` (the ICP local map's index) and the kernels ask
it with :func:`~mmwave_slam.frontend.planar_grid.nearest_one` (the same answer as a KD-tree: the
closest point at a distance below the gate, the lowest index of equally close ones). The loops over
starts, iterations and points run as :func:`mmwave_slam.jit.kernel` functions.

All points are planar (x m, y m); poses are (x m, y m, yaw rad) of the query cloud in the submap's
frame. A query point that is not finite has no neighbour; a submap point that is not finite is nobody's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmwave_slam.frontend.planar_grid import PlanarGrid, nearest_one
from mmwave_slam.jit import kernel

@kernel
def _wrap(a):
    """Angle (rad) wrapped to [-pi, pi), as :func:`~mmwave_slam.frontend.geometry.wrap_angle`."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@kernel
def gauss_newton(source, xy, normals, on_line, origin, cell, shape, reach, start, order, sorted_xy, poses, iterations,
                 damping, s2, gate, convergence):
    """Damped, Geman-McClure weighted point-to-line Gauss-Newton of ``source`` (N, 2) onto ``xy`` (M, 2;
    ``origin`` .. ``sorted_xy``: its :class:`PlanarGrid`'s arrays, :meth:`PlanarGrid.arrays`, reach >= ``gate``) from every row of ``poses`` (S, 3), in place: at most ``iterations`` steps per start; a start
    stops when its step (norm of dx, dy, dyaw) is below ``convergence`` or it has < 3 partners on a line
    (``on_line``, with unit ``normals`` (M, 2)) within ``gate`` m. Weights s2 / (s2 + r^2) squared
    (``s2`` = point sigma^2, m^2, r the point-to-line residual); the diagonal of the normal equations is
    raised by ``damping`` (3,) x the weight sum, so directions no line constrains stay where they are."""
    for s in range(len(poses)):
        x, y, yaw = poses[s, 0], poses[s, 1], poses[s, 2]
        for _ in range(iterations):
            c, sn = math.cos(yaw), math.sin(yaw)
            h00 = h01 = h02 = h11 = h12 = h22 = g0 = g1 = g2 = wsum = 0.0
            count = 0
            for n in range(len(source)):
                wx = source[n, 0] * c - source[n, 1] * sn + x
                wy = source[n, 0] * sn + source[n, 1] * c + y
                j, _ = nearest_one(origin, cell, shape, reach, start, order, sorted_xy, wx, wy, gate)
                if j < 0 or not on_line[j]:
                    continue
                a0, a1 = normals[j, 0], normals[j, 1]
                a2 = a1 * (wx - x) - a0 * (wy - y)
                r = a0 * (wx - xy[j, 0]) + a1 * (wy - xy[j, 1])
                w = (s2 / (s2 + r * r)) ** 2
                h00 += w * a0 * a0
                h01 += w * a0 * a1
                h02 += w * a0 * a2
                h11 += w * a1 * a1
                h12 += w * a1 * a2
                h22 += w * a2 * a2
                g0 += w * a0 * r
                g1 += w * a1 * r
                g2 += w * a2 * r
                wsum += w
                count += 1
            if count < 3:
                yaw = _wrap(yaw)
                break
            h00 += damping[0] * wsum
            h11 += damping[1] * wsum
            h22 += damping[2] * wsum
            # Cholesky of the (positive definite) normal matrix, then step = -H^-1 g
            l00 = math.sqrt(h00)
            l10, l20 = h01 / l00, h02 / l00
            l11 = math.sqrt(h11 - l10 * l10)
            l21 = (h12 - l20 * l10) / l11
            l22 = math.sqrt(h22 - l20 * l20 - l21 * l21)
            z0 = g0 / l00
            z1 = (g1 - l10 * z0) / l11
            z2 = (g2 - l20 * z0 - l21 * z1) / l22
            d2 = -z2 / l22
            d1 = -(z1 + l21 * d2) / l11
            d0 = -(z0 + l10 * d1 + l20 * d2) / l00
            x, y, yaw = x + d0, y + d1, _wrap(yaw + d2)
            if math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < convergence:
                break
        poses[s, 0], poses[s, 1], poses[s, 2] = x, y, yaw


@kernel
def evaluate(source, xy, normals, on_line, origin, cell, shape, reach, start, order, sorted_xy, poses, gate,
             dist, idx, fitness, rmse, score):
    """Per pose (S, 3) of ``source`` (N, 2): the nearest point of ``xy`` (M, 2; ``origin`` .. ``sorted_xy``:
    its :class:`PlanarGrid`'s arrays, reach >= ``gate``) within ``gate`` of each point
    (``dist`` (S, N), inf when none; ``idx`` (S, N), len(xy) when none), the ``fitness`` (share of points
    with one), ``rmse`` (m) of their errors (point-to-line residual on a line, else the distance; NaN
    without partners) and ``score`` (mean over all points of the squared error, gate^2 without a
    partner; gate^2 for an empty ``source``), written into the given arrays."""
    m = len(xy)
    for s in range(len(poses)):
        c, sn = math.cos(poses[s, 2]), math.sin(poses[s, 2])
        found, sq_found, sq_all = 0, 0.0, 0.0
        for n in range(len(source)):
            wx = source[n, 0] * c - source[n, 1] * sn + poses[s, 0]
            wy = source[n, 0] * sn + source[n, 1] * c + poses[s, 1]
            j, d2 = nearest_one(origin, cell, shape, reach, start, order, sorted_xy, wx, wy, gate)
            if j < 0:
                dist[s, n], idx[s, n] = np.inf, m
                sq_all += gate * gate
                continue
            d = math.sqrt(d2)
            dist[s, n], idx[s, n] = d, j
            err = abs(normals[j, 0] * (wx - xy[j, 0]) + normals[j, 1] * (wy - xy[j, 1])) if on_line[j] else d
            err = min(err, gate)
            found += 1
            sq_found += err * err
            sq_all += err * err
        fitness[s] = found / len(source) if len(source) else 0.0
        rmse[s] = math.sqrt(sq_found / found) if found else np.nan
        score[s] = sq_all / len(source) if len(source) else gate * gate


@kernel
def voxel_means(xy, voxel):
    """One point (the mean, summed in input order) per occupied ``voxel`` x ``voxel`` m cell of the
    finite points ``xy`` (N, 2), cells in row-major order of (floor(x / voxel), floor(y / voxel))."""
    n = len(xy)
    cx, cy = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    for i in range(n):
        cx[i], cy[i] = int(math.floor(xy[i, 0] / voxel)), int(math.floor(xy[i, 1] / voxel))
    code = (cx - cx.min()) * (cy.max() - cy.min() + 1) + (cy - cy.min())
    cell = np.empty(n, dtype=np.int64)            # cell number of each point, cells in code order
    span = code.max() + 1
    if span <= 16 * n + 4096:                     # compact cloud: number the occupied codes in one sweep
        number = np.zeros(span, dtype=np.int64)
        for i in range(n):
            number[code[i]] = 1
        k = 0
        for c in range(span):
            if number[c]:
                number[c] = k
                k += 1
        for i in range(n):
            cell[i] = number[code[i]]
        k -= 1
    else:                                         # sparse: sort (any order within a cell: sums run in input order)
        order = np.argsort(code)
        k = -1
        for r in range(n):
            if r == 0 or code[order[r]] != code[order[r - 1]]:
                k += 1
            cell[order[r]] = k
    sums, counts = np.zeros((k + 1, 2)), np.zeros(k + 1)
    for i in range(n):
        sums[cell[i], 0] += xy[i, 0]
        sums[cell[i], 1] += xy[i, 1]
        counts[cell[i]] += 1.0
    for c in range(k + 1):
        sums[c, 0] /= counts[c]
        sums[c, 1] /= counts[c]
    return sums


_warm = False


def warm_up() -> None:
    """Run every kernel once on a few points, so that loading their compiled code (and numba's first
    dispatch, ~0.3 s CPU once per process) happens now, at set-up, not in the first loop search."""
    global _warm
    if _warm:
        return
    xy = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.3, 0.0]])
    grid = PlanarGrid(xy, 0.3, reach=0.3)
    grid.query(xy, distance_upper_bound=0.3)
    normals, on_line, poses = np.tile([0.0, 1.0], (4, 1)), np.ones(4, dtype=bool), np.zeros((1, 3))
    gauss_newton(xy, xy, normals, on_line, *grid.arrays(0.3), poses, 1, np.ones(3), 0.0025, 0.3, 1e-4)
    evaluate(xy, xy, normals, on_line, *grid.arrays(0.3), poses, 0.3, np.empty((1, 4)), np.empty((1, 4), dtype=np.int64),
             np.empty(1), np.empty(1), np.empty(1))
    voxel_means(xy, 0.1)
    _warm = True
