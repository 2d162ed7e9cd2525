"""ICP odometry: planar scan-to-local-map registration with kiss-icp, wheel prior, covariance.

Each keyframe scan (``MergedScan`` in ``base_link``) is flattened to z = 0 and registered with
kiss-icp's point-to-point ICP (``kiss_icp.registration.Registration``) against a kiss-icp voxel
hash map of the previous keyframes (:class:`~mmwave_slam.frontend.local_map.LocalMap`, which can be
re-placed at better poses: :meth:`IcpOdometry.replace_map`), starting from the wheel-odometry motion. The result is the
relative motion between keyframes (dx m, dy m, dyaw rad, in the frame of the earlier keyframe,
the convention of ``WheelOdometry.increment_with_covariance``) with a 3 x 3 covariance from the
point-to-line Hessian of the final correspondences: along a featureless corridor it is large
along the corridor axis. Bad registrations are flagged with a reason so the backend can fall
back to wheel odometry.

The per-keyframe work around kiss-icp's C++ alignment (flattening the scan, indexing the local map,
finding partners, fitting their lines, the point-to-line normal equations) runs as compiled kernels
(:mod:`mmwave_slam.jit`) on a :class:`~mmwave_slam.frontend.planar_grid.PlanarGrid` of the local map.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from kiss_icp.registration import Registration
from kiss_icp.voxelization import voxel_down_sample

from mmwave_slam.frontend.config import IcpConfig
from mmwave_slam.frontend.local_map import LocalMap
from mmwave_slam.frontend.geometry import pose_to_matrix4, relative_pose, se2_pose, wrap_angle, wrap_angle_scalar
from mmwave_slam.frontend.planar_grid import PlanarGrid, nearest_into
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.jit import kernel

#: Failure reasons of :class:`IcpStep` ("" = accepted).
REASONS = ("too_few_points", "poor_overlap", "wheel_disagreement", "doppler_disagreement")
# Keeps a zero wheel covariance (t0 == t1) invertible; far below any physical variance (m^2, rad^2).
_TINY_VARIANCE = 1e-12


@dataclass(frozen=True, eq=False)
class IcpStep:
    """One registration between keyframes at ``t0`` and ``t1`` (s).

    ``delta``/``covariance``: the ICP measurement (frame of the keyframe at t0); meaningful only
    when ``ok``. ``fused``/``fused_covariance``: ICP and wheels combined by information weight
    (the wheel increment when not ok). ``mahalanobis2``: squared distance ICP vs wheels.
    """

    t0: float
    t1: float
    ok: bool
    reason: str
    delta: np.ndarray
    covariance: np.ndarray
    wheel_delta: np.ndarray
    fused: np.ndarray
    fused_covariance: np.ndarray
    n_points: int
    n_correspondences: int
    inlier_ratio: float
    mahalanobis2: float


def compose(pose, delta) -> np.ndarray:
    """Planar pose ``pose`` moved by ``delta`` expressed in its own frame (yaw wrapped)."""
    x, y, yaw = (float(v) for v in pose)
    dx, dy, dyaw = (float(v) for v in delta)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([x + (c * dx - s * dy), y + (s * dx + c * dy), wrap_angle_scalar(yaw + dyaw)])


@kernel
def _planar_points(points, moving, max_range):
    """The static (not ``moving``), finite rows of ``points`` (N,3) within ``max_range`` (m) of the
    origin in the plane, flattened to z = 0: (M,3)."""
    out = np.empty((points.shape[0], 3))
    m = 0
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if moving[i] or not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            continue
        if math.hypot(x, y) <= max_range:
            out[m, 0], out[m, 1], out[m, 2] = x, y, 0.0
            m += 1
    return out[:m].copy()


def line_normals(map_xy: np.ndarray, tree, query: np.ndarray, k: int, radius: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (M,2) of lines fitted to the map points near each query point (M,2), and the
    linearity 1 - l_min/l_max of each fit (0 = no line, 1 = perfect line; 0 with < 3 neighbours).

    ``tree`` indexes ``map_xy`` (m): a :class:`~mmwave_slam.frontend.planar_grid.PlanarGrid` or a
    ``cKDTree``; the neighbours are its ``k`` nearest strictly within ``radius`` (m)."""
    k = min(k, len(map_xy))
    if k == 0 or len(query) == 0:
        return np.tile([1.0, 0.0], (len(query), 1)), np.zeros(len(query))
    _, idx = tree.query(query, k=k, distance_upper_bound=radius)
    return _fit_lines(np.ascontiguousarray(map_xy, dtype=np.float64),
                      np.ascontiguousarray(np.asarray(idx, dtype=np.int64).reshape(len(query), k)))


@kernel
def _fit_lines(map_xy, idx):
    """:func:`_fit_line` of each row of neighbour indices ``idx`` (M, k): (normals (M, 2), linearity (M,))."""
    m, k = idx.shape
    normals = np.empty((m, 2))
    linearity = np.empty(m)
    for q in range(m):
        normals[q, 0], normals[q, 1], linearity[q] = _fit_line(map_xy, idx[q], k)
    return normals, linearity


@kernel
def _fit_line(map_xy, idx, count):
    """Line fit to the map points ``idx[:count]`` (entries >= ``len(map_xy)`` = no neighbour): the
    eigenvector of the smaller eigenvalue of the 2 x 2 scatter, in closed form, as (n_x, n_y,
    linearity 1 - l_min/l_max); isotropic or empty: normal (1, 0); linearity 0 with < 3 points."""
    n_map = map_xy.shape[0]
    n, sx, sy = 0, 0.0, 0.0
    for j in range(count):
        i = idx[j]
        if i < n_map:
            n += 1
            sx += map_xy[i, 0]
            sy += map_xy[i, 1]
    scale = 1.0 / max(n, 1)
    mx, my = sx * scale, sy * scale
    a, b, c = 0.0, 0.0, 0.0                   # the 2 x 2 scatter [[a, b], [b, c]]
    for j in range(count):
        i = idx[j]
        if i < n_map:
            dx, dy = map_xy[i, 0] - mx, map_xy[i, 1] - my
            a += dx * dx
            b += dx * dy
            c += dy * dy
    a, b, c = a * scale, b * scale, c * scale
    mid, half = 0.5 * (a + c), math.hypot(0.5 * (a - c), b)
    low, high = mid - half, mid + half        # eigenvalues, closed form
    # eigenvector of ``low``: (b, low - a) or (low - c, b), whichever is the longer (better conditioned)
    v1x, v1y, v2x, v2y = b, low - a, low - c, b
    if v1x * v1x + v1y * v1y >= v2x * v2x + v2y * v2y:
        vx, vy = v1x, v1y
    else:
        vx, vy = v2x, v2y
    norm = math.hypot(vx, vy)
    linearity = 1.0 - low / high if n >= 3 and high > 0.0 else 0.0
    if norm > 0.0:
        return vx / norm, vy / norm, linearity
    return 1.0, 0.0, linearity                # isotropic: any


def point_to_line_covariance(source_world: np.ndarray, map_points: np.ndarray, normals: np.ndarray,
                             pose, point_sigma: float, max_variance) -> np.ndarray:
    """Covariance (3,3) of the pose (x, y, yaw; map frame) from point-to-line correspondences.

    ``source_world`` (N,2) are the aligned scan points, ``map_points`` (N,2) their partners,
    ``normals`` (N,2) the partners' line normals. The residual variance is the larger of the
    measured one and ``point_sigma**2`` (m^2); ``max_variance`` (3,) caps unconstrained directions.
    """
    hessian, _, rr = _line_system(_f64(source_world), _f64(map_points), _f64(normals),
                                  float(pose[0]), float(pose[1]), 0.0)
    dof = max(len(source_world) - 3, 1)
    sigma2 = max(point_sigma ** 2, rr / dof)
    return np.linalg.inv(hessian / sigma2 + np.diag(1.0 / np.asarray(max_variance, dtype=np.float64)))


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


@kernel
def _line_system(world, partners, normals, tx, ty, kernel_scale):
    """Normal equations of the point-to-line residuals r = n.(p - m) of points ``world`` (N,2)
    (map frame, pose translation (tx, ty) m) against ``partners`` (N,2) with ``normals`` (N,2):
    (H = J^T W J (3,3), g = J^T W r (3,), sum of r^2), J the derivatives by (t_x, t_y, yaw) and
    W the Geman-McClure weights (kernel_scale^2 / (kernel_scale^2 + r^2))^2, or 1 when
    ``kernel_scale`` is 0."""
    hessian = np.zeros((3, 3))
    grad = np.zeros(3)
    rr = 0.0
    k2 = kernel_scale * kernel_scale
    for i in range(world.shape[0]):
        nx, ny = normals[i, 0], normals[i, 1]
        px, py = world[i, 0], world[i, 1]
        r = nx * (px - partners[i, 0]) + ny * (py - partners[i, 1])
        jac = (nx, ny, -nx * (py - ty) + ny * (px - tx))
        w = 1.0
        if k2 > 0.0:
            w = k2 / (k2 + r * r)
            w = w * w
        for a in range(3):
            grad[a] += w * jac[a] * r
            for b in range(3):
                hessian[a, b] += w * jac[a] * jac[b]
        rr += r * r
    return hessian, grad, rr


def difference(a, b) -> np.ndarray:
    """``a - b`` of two increments in the same start frame, yaw wrapped."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    d[2] = wrap_angle(d[2])
    return d


def _mahalanobis2(diff: np.ndarray, cov: np.ndarray) -> float:
    return float(diff @ np.linalg.solve(cov, diff))


class IcpOdometry:
    """Keyframe-to-local-map ICP with a wheel prior. The pose starts at (0, 0, 0) (m, m, rad)."""

    def __init__(self, config: IcpConfig):
        self.config = config
        self.pose = np.zeros(3)
        self.t: float | None = None
        self.local_map = LocalMap(config.voxel_size, config.max_range, config.max_points_per_voxel,
                                  remember=config.replace_scans if config.replace_map else 0)
        self.registration = Registration(config.max_iterations, config.convergence, max_num_threads=1)
        self.counts = {r: 0 for r in ("accepted", *REASONS)}
        warm_kernels()

    def _planar(self, scan: MergedScan) -> np.ndarray:
        pts = _planar_points(np.ascontiguousarray(scan.points, dtype=np.float64),
                             np.ascontiguousarray(scan.moving, dtype=bool), self.config.max_range)
        return voxel_down_sample(pts, self.config.voxel_size * self.config.source_voxel_factor) if len(pts) else pts

    def register(self, scan: MergedScan, wheel_delta, wheel_cov,
                 doppler: tuple[np.ndarray, np.ndarray] | None = None, map_pose=None) -> IcpStep | None:
        """Register ``scan`` (``base_link`` at ``scan.t``); ``wheel_delta`` (3,) and ``wheel_cov`` (3,3)
        are the wheel increment since the previous keyframe (its frame). ``doppler`` optionally gives
        another increment and covariance over the same interval to check against. ``map_pose`` (3,),
        when given, replaces the fused pose as the pose (map frame) the scan enters the local map at and
        the next step starts from (an oracle for measurements, docs/frontend.md "ICP odometry").
        Returns None for the first scan (it only starts the map)."""
        cfg = self.config
        source = self._planar(scan)
        if self.t is None:
            self.local_map.update(source, self.pose, scan.t)
            self.t = scan.t
            return None
        wheel_delta = np.asarray(wheel_delta, dtype=np.float64)
        wheel_cov = np.asarray(wheel_cov, dtype=np.float64) + np.eye(3) * _TINY_VARIANCE
        guess = compose(self.pose, wheel_delta)
        delta, cov = wheel_delta, wheel_cov
        n_corr, ratio, m2, reason = 0, 0.0, np.nan, ""
        if len(source) < cfg.min_points or self.local_map.empty():
            reason = "too_few_points"
        else:
            aligned = se2_pose(self.registration.align_points_to_map(
                source, self.local_map.voxels, pose_to_matrix4(guess), cfg.max_correspondence, cfg.kernel))
            delta, cov, n_corr, ratio = self._measure(source, aligned)
            if n_corr < cfg.min_correspondences or ratio < cfg.min_inlier_ratio:
                reason = "poor_overlap"
            else:
                floor = np.diag(np.square(cfg.gate_floor))
                diff = difference(delta, wheel_delta)
                m2 = _mahalanobis2(diff, cov + wheel_cov + floor)
                if m2 > cfg.gate_chi2:
                    reason = "wheel_disagreement"
                elif doppler is not None and _mahalanobis2(
                        difference(delta, doppler[0]), cov + np.asarray(doppler[1]) + floor) > cfg.gate_chi2:
                    reason = "doppler_disagreement"
        ok = reason == ""
        if ok:
            fused_cov = np.linalg.inv(np.linalg.inv(cov) + np.linalg.inv(wheel_cov))
            fused = wheel_delta + fused_cov @ np.linalg.solve(cov, difference(delta, wheel_delta))
        else:
            fused, fused_cov = wheel_delta, wheel_cov
        self.counts["accepted" if ok else reason] += 1
        step = IcpStep(self.t, scan.t, ok, reason, delta, cov, wheel_delta, fused, fused_cov,
                       len(source), n_corr, ratio, m2)
        self.pose = (compose(self.pose, fused if (cfg.fuse_with_wheels or not ok) else delta) if map_pose is None
                     else np.asarray(map_pose, dtype=np.float64).copy())
        self.local_map.update(source, self.pose, scan.t)
        self.t = scan.t
        return step

    def replace_map(self, times, poses) -> bool:
        """Re-place the local map's scans after better poses (K, 3; any one frame, e.g. the backend's
        optimized keyframes) of the scans at ``times`` (K,; s): :meth:`LocalMap.replace` with
        ``replace_min_shift``. The current pose and the scans after the newest matched one stay.
        Returns whether the map was rebuilt."""
        return self.local_map.replace(times, poses, self.config.replace_min_shift)

    def _measure(self, source: np.ndarray, aligned: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Refine the kiss-icp pose ``aligned`` by point-to-line Gauss-Newton on the local map; return
        the increment from the previous pose, its covariance (that pose's frame), the number of
        correspondences and the share of scan points that have one."""
        cfg = self.config
        map_xy = np.ascontiguousarray(self.local_map.point_cloud()[:, :2])
        grid = PlanarGrid(map_xy, cfg.voxel_size)      # about max_points_per_voxel points a cell
        lines = _MapLines(map_xy, grid, cfg.normal_neighbours, cfg.normal_radius, cfg.min_linearity)
        source = np.ascontiguousarray(source[:, :2])
        pose = np.array(aligned, dtype=np.float64)
        for _ in range(cfg.refine_iterations):
            world, idx, use = lines.partners(source, pose, cfg.max_correspondence)
            part = idx[use]
            if len(part) < 3:
                break
            hessian, grad, _ = _line_system(world[use], map_xy[part], lines.normals[part], pose[0], pose[1],
                                            cfg.kernel)     # Geman-McClure weights, as kiss-icp
            damping = np.diag(cfg.point_sigma ** 2 / np.asarray(cfg.max_variance, dtype=np.float64))
            step = -np.linalg.solve(hessian + damping, grad)
            pose = pose + step
            pose[2] = wrap_angle(pose[2])
            if np.linalg.norm(step) < cfg.convergence:
                break
        world, idx, use = lines.partners(source, pose, cfg.max_correspondence)
        n_corr = int(np.count_nonzero(idx < len(map_xy)))
        delta = relative_pose(self.pose, pose)
        part = idx[use]
        if len(part) < 3:
            return delta, np.diag(cfg.max_variance).astype(float), n_corr, n_corr / max(len(source), 1)
        cov_map = point_to_line_covariance(world[use], map_xy[part], lines.normals[part], pose,
                                           cfg.point_sigma, cfg.max_variance)
        rot = np.eye(3)
        cp, sp = np.cos(self.pose[2]), np.sin(self.pose[2])
        rot[:2, :2] = [[cp, sp], [-sp, cp]]
        return delta, rot @ cov_map @ rot.T, n_corr, n_corr / len(source)

class _MapLines:
    """Line normals of local-map points (``map_xy`` (N,2) m, indexed by ``grid``), fitted only for the
    points that become ICP partners (a few hundred of the map's thousands) and cached; each fit is
    the one :func:`line_normals` gives for that point over the whole map."""

    def __init__(self, map_xy: np.ndarray, grid: PlanarGrid, k: int, radius: float, min_linearity: float):
        self.map_xy, self.grid, self.k, self.radius, self.min_linearity = map_xy, grid, k, radius, min_linearity
        self.normals = np.full((len(map_xy), 2), np.nan)
        self.linearity = np.zeros(len(map_xy))
        self.done = np.zeros(len(map_xy), dtype=bool)
        self.fitted = 0     # normals fitted so far (work counter, for tests)

    def partners(self, source: np.ndarray, pose: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scan points ``source`` (N,2) moved to ``pose`` (x, y, yaw; map frame), the index of each
        one's nearest map point strictly within ``gate`` m (len(map) = none) and the mask of those
        whose partner lies on a line (linearity >= min_linearity); fits the partners' missing lines."""
        g = self.grid
        world, idx, use, fitted = _partners(
            *g.arrays(), self.map_xy, source,
            math.cos(pose[2]), math.sin(pose[2]), float(pose[0]), float(pose[1]), float(gate), int(self.k),
            float(self.radius), float(self.min_linearity), self.normals, self.linearity, self.done)
        self.fitted += fitted
        return world, idx, use


@kernel
def _partners(origin, cell, shape, reach, start, order, sorted_xy, map_xy, source, c, s, tx, ty, gate, k, radius,
              min_linearity, normals, linearity, done):
    """Scan points ``source`` (N,2) moved by (cos c, sin s, tx, ty) into the map frame -> (world (N,2),
    nearest map point strictly within ``gate`` (N,) (``len(map_xy)`` = none), whether that partner
    lies on a line (N,), fits made). The grid arrays are a :class:`PlanarGrid`'s over ``map_xy``. A
    partner's line (its ``k`` nearest within ``radius``, :func:`_fit_line`) is fitted on first use
    into ``normals``, ``linearity`` and ``done`` (in place, the :class:`_MapLines` cache)."""
    n_map = map_xy.shape[0]
    m = source.shape[0]
    world = np.empty((m, 2))
    idx = np.full(m, n_map, dtype=np.int64)
    use = np.zeros(m, dtype=np.bool_)
    k = max(min(k, n_map), 1)
    near_d, near_i = np.empty(1), np.empty(1, dtype=np.int64)
    best_d, best_i = np.empty(k), np.empty(k, dtype=np.int64)
    fitted = 0
    for p in range(m):
        x, y = source[p, 0], source[p, 1]
        wx, wy = x * c + y * -s + tx, x * s + y * c + ty
        world[p, 0], world[p, 1] = wx, wy
        if nearest_into(origin, cell, shape, reach, start, order, sorted_xy, wx, wy, 1, gate, near_d, near_i) == 0:
            continue
        j = near_i[0]
        idx[p] = j
        if not done[j]:
            count = nearest_into(origin, cell, shape, reach, start, order, sorted_xy, map_xy[j, 0], map_xy[j, 1], k,
                                 radius, best_d, best_i)
            normals[j, 0], normals[j, 1], linearity[j] = _fit_line(map_xy, best_i, count)
            done[j] = True
            fitted += 1
        use[p] = linearity[j] >= min_linearity
    return world, idx, use, fitted


@functools.cache
def warm_kernels() -> None:
    """Load the ICP's compiled kernels (numba's on-disk cache; a compile on the very first run) on
    tiny inputs, once per process; :class:`IcpOdometry` calls it when built, so no keyframe pays
    for it (see :func:`mmwave_slam.frontend.geometry.warm_kernels`)."""
    xy = np.array([[0.0, 0.0], [1.0, 0.0]])
    grid = PlanarGrid(xy, 1.0)
    grid.query(xy, distance_upper_bound=1.0)
    normals, _ = line_normals(xy, grid, xy, 2, 2.0)
    point_to_line_covariance(xy, xy, normals, np.zeros(3), 0.1, (1.0, 1.0, 1.0))
    _MapLines(xy, grid, 2, 2.0, 0.5).partners(xy, np.zeros(3), 1.0)
    _planar_points(np.zeros((1, 3)), np.zeros(1, dtype=bool), 1.0)
