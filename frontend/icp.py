"""ICP odometry: planar scan-to-local-map registration with kiss-icp, wheel prior, covariance.

Each keyframe scan (``MergedScan`` in ``base_link``) is flattened to z = 0 and registered with
kiss-icp's point-to-point ICP (``kiss_icp.registration.Registration``) against a kiss-icp voxel
hash map of the previous keyframes, starting from the wheel-odometry motion. The result is the
relative motion between keyframes (dx m, dy m, dyaw rad, in the frame of the earlier keyframe,
the convention of ``WheelOdometry.increment_with_covariance``) with a 3 x 3 covariance from the
point-to-line Hessian of the final correspondences: along a featureless corridor it is large
along the corridor axis. Bad registrations are flagged with a reason so the backend can fall
back to wheel odometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from kiss_icp.voxelization import voxel_down_sample
from scipy.spatial import cKDTree

from mmwave_slam.frontend.config import IcpConfig
from mmwave_slam.frontend.geometry import compose_increments, pose_to_matrix4, relative_pose, se2_pose, wrap_angle
from mmwave_slam.frontend.scan import MergedScan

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
    out = compose_increments(np.asarray(delta, dtype=np.float64)[None, :], pose)[-1]
    out[2] = wrap_angle(out[2])
    return out


def line_normals(map_xy: np.ndarray, tree: cKDTree, query: np.ndarray, k: int, radius: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (M,2) of lines fitted to the map points near each query point (M,2), and the
    linearity 1 - l_min/l_max of each fit (0 = no line, 1 = perfect line; 0 with < 3 neighbours)."""
    k = min(k, len(map_xy))
    dist, idx = tree.query(query, k=k, distance_upper_bound=radius)
    dist, idx = dist.reshape(len(query), k), idx.reshape(len(query), k)
    valid = np.isfinite(dist)
    pts = map_xy[np.minimum(idx, len(map_xy) - 1)]
    count = valid.sum(axis=1)
    w = valid / np.maximum(count, 1)[:, None]
    mean = np.einsum("mk,mkd->md", w, pts)
    centred = (pts - mean[:, None, :]) * valid[..., None]
    scale = 1.0 / np.maximum(count, 1)
    a = np.einsum("mk,mk->m", centred[..., 0], centred[..., 0]) * scale     # the 2 x 2 scatter [[a, b], [b, c]]
    b = np.einsum("mk,mk->m", centred[..., 0], centred[..., 1]) * scale
    c = np.einsum("mk,mk->m", centred[..., 1], centred[..., 1]) * scale
    mid, half = 0.5 * (a + c), np.hypot(0.5 * (a - c), b)
    low, high = mid - half, mid + half                                      # eigenvalues, closed form
    # eigenvector of ``low``: (b, low - a) or (low - c, b), whichever is the longer (better conditioned)
    v1 = np.column_stack([b, low - a])
    v2 = np.column_stack([low - c, b])
    vec = np.where((np.einsum("md,md->m", v1, v1) >= np.einsum("md,md->m", v2, v2))[:, None], v1, v2)
    norm = np.hypot(vec[:, 0], vec[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        normals = np.where((norm > 0)[:, None], vec / norm[:, None], np.array([1.0, 0.0]))   # isotropic: any
        linearity = np.where((count >= 3) & (high > 0), 1.0 - low / high, 0.0)
    return normals, linearity


def point_to_line_covariance(source_world: np.ndarray, map_points: np.ndarray, normals: np.ndarray,
                             pose, point_sigma: float, max_variance) -> np.ndarray:
    """Covariance (3,3) of the pose (x, y, yaw; map frame) from point-to-line correspondences.

    ``source_world`` (N,2) are the aligned scan points, ``map_points`` (N,2) their partners,
    ``normals`` (N,2) the partners' line normals. The residual variance is the larger of the
    measured one and ``point_sigma**2`` (m^2); ``max_variance`` (3,) caps unconstrained directions.
    """
    jac = _line_jacobian(source_world, pose, normals)
    resid = np.einsum("nd,nd->n", normals, source_world - map_points)
    dof = max(len(resid) - 3, 1)
    sigma2 = max(point_sigma ** 2, float(resid @ resid) / dof)
    info = jac.T @ jac / sigma2 + np.diag(1.0 / np.asarray(max_variance, dtype=np.float64))
    return np.linalg.inv(info)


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
        self.local_map = VoxelHashMap(config.voxel_size, config.max_range, config.max_points_per_voxel)
        self.registration = Registration(config.max_iterations, config.convergence, max_num_threads=1)
        self.counts = {r: 0 for r in ("accepted", *REASONS)}

    def _planar(self, scan: MergedScan) -> np.ndarray:
        keep = ~scan.moving & np.isfinite(scan.points).all(axis=1)
        xy = scan.points[keep, :2]
        xy = xy[np.hypot(xy[:, 0], xy[:, 1]) <= self.config.max_range]
        pts = np.column_stack([xy, np.zeros(len(xy))])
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
            self.local_map.update(source, pose_to_matrix4(self.pose))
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
                source, self.local_map, pose_to_matrix4(guess), cfg.max_correspondence, cfg.kernel))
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
        self.local_map.update(source, pose_to_matrix4(self.pose))
        self.t = scan.t
        return step

    def _measure(self, source: np.ndarray, aligned: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Refine the kiss-icp pose ``aligned`` by point-to-line Gauss-Newton on the local map; return
        the increment from the previous pose, its covariance (that pose's frame), the number of
        correspondences and the share of scan points that have one."""
        cfg = self.config
        map_xy = self.local_map.point_cloud()[:, :2]
        tree = cKDTree(map_xy, balanced_tree=False, compact_nodes=False)   # ~2x cheaper build, same answers
        lines = _MapLines(map_xy, tree, cfg.normal_neighbours, cfg.normal_radius, cfg.min_linearity)
        damping = np.diag(cfg.point_sigma ** 2 / np.asarray(cfg.max_variance, dtype=np.float64))
        pose = np.array(aligned, dtype=np.float64)
        for _ in range(cfg.refine_iterations):
            world, idx, use = self._correspond(source, pose, tree, lines)
            n, part = lines.normals[idx[use]], map_xy[idx[use]]
            if len(part) < 3:
                break
            jac = _line_jacobian(world[use], pose, n)
            resid = np.einsum("nd,nd->n", n, world[use] - part)
            weight = (cfg.kernel ** 2 / (cfg.kernel ** 2 + resid ** 2)) ** 2   # Geman-McClure, as kiss-icp
            step = -np.linalg.solve(jac.T @ (weight[:, None] * jac) + damping, jac.T @ (weight * resid))
            pose = pose + step
            pose[2] = wrap_angle(pose[2])
            if np.linalg.norm(step) < cfg.convergence:
                break
        world, idx, use = self._correspond(source, pose, tree, lines)
        n_corr = int(np.count_nonzero(idx < len(map_xy)))
        delta = relative_pose(self.pose, pose)
        if np.count_nonzero(use) < 3:
            return delta, np.diag(cfg.max_variance).astype(float), n_corr, n_corr / max(len(source), 1)
        cov_map = point_to_line_covariance(world[use], map_xy[idx[use]], lines.normals[idx[use]], pose,
                                           cfg.point_sigma, cfg.max_variance)
        rot = np.eye(3)
        cp, sp = np.cos(self.pose[2]), np.sin(self.pose[2])
        rot[:2, :2] = [[cp, sp], [-sp, cp]]
        return delta, rot @ cov_map @ rot.T, n_corr, n_corr / len(source)

    def _correspond(self, source: np.ndarray, pose: np.ndarray, tree: cKDTree, lines: "_MapLines"
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scan points in the map frame, index of each one's nearest map point (len(map) = none
        within the gate) and the mask of those whose partner lies on a line."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        world = source[:, :2] @ np.array([[c, s], [-s, c]]) + pose[:2]
        _, idx = tree.query(world, distance_upper_bound=self.config.max_correspondence)
        found = idx < len(lines.map_xy)
        use = np.zeros(len(idx), dtype=bool)
        use[found] = lines.on_line(idx[found])
        return world, idx, use


class _MapLines:
    """Line normals of local-map points, fitted only for the points that become ICP partners
    (a few hundred of the map's thousands) and cached; each fit is the one :func:`line_normals`
    gives for that point over the whole map."""

    def __init__(self, map_xy: np.ndarray, tree: cKDTree, k: int, radius: float, min_linearity: float):
        self.map_xy, self.tree, self.k, self.radius, self.min_linearity = map_xy, tree, k, radius, min_linearity
        self.normals = np.full((len(map_xy), 2), np.nan)
        self.linearity = np.zeros(len(map_xy))
        self.done = np.zeros(len(map_xy), dtype=bool)
        self.fitted = 0     # normals fitted so far (work counter, for tests)

    def on_line(self, idx: np.ndarray) -> np.ndarray:
        """Whether map points ``idx`` lie on a line (linearity >= min_linearity); fits missing normals."""
        todo = np.unique(idx[~self.done[idx]])
        if len(todo):
            self.normals[todo], self.linearity[todo] = line_normals(self.map_xy, self.tree, self.map_xy[todo],
                                                                    self.k, self.radius)
            self.done[todo] = True
            self.fitted += len(todo)
        return self.linearity[idx] >= self.min_linearity


def _line_jacobian(world: np.ndarray, pose: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N,3) derivatives of point-to-line residuals n.(R p + t - m) by (t_x, t_y, yaw)."""
    lever = world - np.asarray(pose[:2])
    return np.column_stack([normals[:, 0], normals[:, 1],
                            -normals[:, 0] * lever[:, 1] + normals[:, 1] * lever[:, 0]])
