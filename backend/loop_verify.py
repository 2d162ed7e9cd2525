"""Loop verification: planar point-to-line registration of a query cloud onto a candidate submap, and
the judgement of the result (fitness, RMSE, uniqueness, degeneracy).

:func:`verify` registers from several starts (:func:`register_starts`: coarse-to-fine Gauss-Newton with
Geman-McClure weights) and returns a reason ("accepted" or why not), the pose of the query in the
submap's frame (x m, y m, yaw rad), its covariance (point-to-line Hessian + floor) and the fitness
(share of query points with a partner within ``max_correspondence``; with ``fitness_over: visible``
only the points inside the submap scans' view, :mod:`.scan_view`). Used by :mod:`.loop_closure`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mmwave_slam.backend.config import LoopClosureConfig
from mmwave_slam.backend.kinematics import relative_pose, wrap_angle
from mmwave_slam.backend.loop_kernels import evaluate, gauss_newton, voxel_means
from mmwave_slam.backend.scan_view import ScanFans
from mmwave_slam.frontend.icp import line_normals, point_to_line_covariance
from mmwave_slam.frontend.planar_grid import PlanarGrid


@dataclass
class _Target:
    """A submap prepared for registration: points (M, 2), their nearest-neighbour grid (cells of
    ``max_correspondence`` listing every point within it: a query reads one cell), line normals, on-line mask and, when known, what its scans saw (``fans``,
    for the "visible" fitness)."""

    xy: np.ndarray
    grid: PlanarGrid
    normals: np.ndarray
    on_line: np.ndarray
    fans: ScanFans | None = None

    @classmethod
    def build(cls, xy: np.ndarray, cfg: LoopClosureConfig, fans: ScanFans | None = None) -> "_Target":
        xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
        normals, linearity = line_normals(xy, cKDTree(xy), xy, cfg.normal_neighbours, cfg.normal_radius)
        return cls(xy, PlanarGrid(xy, cfg.max_correspondence, reach=cfg.max_correspondence), np.ascontiguousarray(normals),
                   np.ascontiguousarray(linearity >= cfg.min_linearity), fans)


def _transform(source_xy: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Points (N, 2) moved by each of ``poses`` (S, 3) -> (S, N, 2)."""
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    x, y = source_xy[None, :, 0], source_xy[None, :, 1]
    return np.stack([x * c - y * s + poses[:, :1], x * s + y * c + poses[:, 1:2]], axis=-1)


def _points(source_xy: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(source_xy, dtype=np.float64).reshape(-1, 2)


def _gauss_newton(source_xy: np.ndarray, target: _Target, poses: np.ndarray, iterations: int,
                  cfg: LoopClosureConfig) -> np.ndarray:
    """``iterations`` damped, Geman-McClure weighted point-to-line Gauss-Newton steps from every
    pose (S, 3) (:func:`~.loop_kernels.gauss_newton`); a pose stops when its step is below
    ``cfg.convergence`` or it has < 3 line partners within ``max_correspondence``. Returns the poses (S, 3)."""
    poses = np.array(poses, dtype=np.float64).reshape(-1, 3)
    damping = cfg.point_sigma ** 2 / np.asarray(cfg.max_variance, dtype=np.float64)
    gate = float(cfg.max_correspondence)
    gauss_newton(_points(source_xy), target.xy, target.normals, target.on_line, *target.grid.arrays(gate), poses,
                 int(iterations), damping, float(cfg.point_sigma ** 2), gate, float(cfg.convergence))
    return poses


def _evaluate(source_xy: np.ndarray, target: _Target, poses: np.ndarray, gate: float):
    """Per pose (S, 3) (:func:`~.loop_kernels.evaluate`): distance (S, N; inf beyond ``gate``) and index
    (S, N; ``len(target.xy)`` beyond it) of each point's nearest target point, fitness (share of points
    with a partner within ``gate``), RMSE (m) of their errors (line residual on a line, else the
    distance), score (truncated mean squared error, m^2)."""
    source, poses = _points(source_xy), np.ascontiguousarray(poses, dtype=np.float64).reshape(-1, 3)
    s, n = len(poses), len(source)
    dist, idx = np.empty((s, n)), np.empty((s, n), dtype=np.int64)
    fitness, rmse, score = np.empty(s), np.empty(s), np.empty(s)
    evaluate(source, target.xy, target.normals, target.on_line, *target.grid.arrays(gate), poses, float(gate),
             dist, idx, fitness, rmse, score)
    return dist, idx, fitness, rmse, score


def register(source_xy: np.ndarray, target: _Target, guess, cfg: LoopClosureConfig
             ) -> tuple[np.ndarray, float, float, float]:
    """Planar point-to-line ICP (Gauss-Newton, Geman-McClure weights, damped along directions the
    scans leave unconstrained so the pose stays at the guess there) of ``source_xy`` (its frame)
    onto ``target`` from ``guess`` (source pose in the target frame, x, y, yaw).

    Returns (pose, fitness = share of points with a partner within ``max_correspondence``,
    rmse of their errors in m, score = truncated mean squared error in m^2).
    """
    pose = _gauss_newton(source_xy, target, np.asarray(guess)[None], cfg.max_iterations, cfg)
    _, _, fitness, rmse, score = _evaluate(source_xy, target, pose, cfg.max_correspondence)
    return pose[0], float(fitness[0]), float(rmse[0]), float(score[0])


def register_starts(source_xy: np.ndarray, target: _Target, guesses: np.ndarray, cfg: LoopClosureConfig
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Coarse-to-fine registration from several starts (S, 3): ``coarse_iterations`` steps from
    every start, then the first start and the ``refine_starts`` best scoring others (those within
    ``refine_ratio`` x the best coarse score) continue to ``max_iterations``. Returns poses (S, 3),
    fitness, rmse (m), score (m^2) per start (the unrefined starts keep their coarse result)."""
    return _register_starts(source_xy, target, guesses, cfg)[:4]


def _register_starts(source_xy: np.ndarray, target: _Target, guesses: np.ndarray, cfg: LoopClosureConfig):
    """:func:`register_starts` + the nearest-neighbour distances and indices (S x N each, as
    :func:`_evaluate`) at the returned poses (the covariance of the chosen one reuses them)."""
    guesses = np.asarray(guesses, dtype=np.float64).reshape(-1, 3)
    coarse, gate = min(cfg.coarse_iterations, cfg.max_iterations), cfg.max_correspondence
    poses = _gauss_newton(source_xy, target, guesses, coarse, cfg)
    dist, idx, fitness, rmse, score = _evaluate(source_xy, target, poses, gate)
    rest = cfg.max_iterations - coarse
    if rest > 0:
        others = 1 + np.argsort(score[1:], kind="stable")[: cfg.refine_starts]
        if cfg.refine_ratio is not None:       # a start this far behind is no competing solution
            others = others[score[others] <= cfg.refine_ratio * score.min()]
        fine = np.concatenate([[0], others]).astype(int)
        poses[fine] = _gauss_newton(source_xy, target, poses[fine], rest, cfg)
        dist[fine], idx[fine], fitness[fine], rmse[fine], score[fine] = _evaluate(source_xy, target, poses[fine], gate)
    return poses, fitness, rmse, score, (dist, idx)


def covariance(source_xy: np.ndarray, target: _Target, pose: np.ndarray, cfg: LoopClosureConfig,
               query: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Covariance (target frame, m^2 / rad^2) of the registered pose from the point-to-line Hessian
    of its correspondences (:func:`~mmwave_slam.frontend.icp.point_to_line_covariance`) + ``sigma_floor``;
    ``query``: the (distances, indices) of :func:`_evaluate` at ``pose`` (1 x N each) when already made."""
    pose = np.asarray(pose, dtype=np.float64)
    world = _transform(_points(source_xy), pose[None])[0]
    idx = (target.grid.query(world, distance_upper_bound=cfg.max_correspondence) if query is None else (query[0][0], query[1][0]))[1]
    line = idx < len(target.xy)
    line[line] = target.on_line[idx[line]]
    floor = np.diag(np.square(cfg.sigma_floor))
    if line.sum() < 3:
        return np.diag(cfg.max_variance) + floor
    return point_to_line_covariance(world[line], target.xy[idx[line]], target.normals[idx[line]], pose,
                                    cfg.point_sigma, cfg.max_variance) + floor


def degeneracy(cov: np.ndarray) -> tuple[float, np.ndarray]:
    """Ratio of the weakest to the strongest position information of ``cov`` (0 = unconstrained
    along one direction, 1 = isotropic) and that weakest direction (unit 2-vector, cov's frame)."""
    info = np.linalg.inv(np.asarray(cov)[:2, :2])
    vals, vecs = np.linalg.eigh(0.5 * (info + info.T))
    return float(vals[0] / vals[1]), vecs[:, 0]


def inflate_weak_direction(cov: np.ndarray, cfg: LoopClosureConfig) -> np.ndarray:
    """Corridor aliasing guard: when the position information is degenerate (ratio below
    ``degenerate_ratio``), raise the variance along the weak direction to ``weak_variance`` m^2
    (the match then constrains only the cross-corridor offset and the yaw)."""
    ratio, weak = degeneracy(cov)
    if ratio >= cfg.degenerate_ratio:
        return cov
    out = np.array(cov, dtype=np.float64)
    along = float(weak @ out[:2, :2] @ weak)
    out[:2, :2] += max(cfg.weak_variance - along, 0.0) * np.outer(weak, weak)
    return out


def verify(source_xy: np.ndarray, target_xy: np.ndarray | _Target, guesses: np.ndarray, cfg: LoopClosureConfig
           ) -> tuple[str, np.ndarray, np.ndarray | None, float, float]:
    """Register from every guess (the first is the preferred one; :func:`register_starts`) and judge.

    The first guess's solution is kept unless another scores clearly better (its score below
    ``ambiguity_ratio`` x the first's). Returns (reason, pose, covariance, fitness, rmse); reason is
    "accepted" or why not. Another solution almost as good (chosen score >= ``ambiguity_ratio`` x
    its score) that differs by more than ``ambiguity_chi2`` under the chosen one's covariance
    makes the match "ambiguous"; solutions spread along a direction the scans do not constrain
    (a corridor's axis) do not. A degenerate match has its weak direction inflated
    (:func:`inflate_weak_direction`); below ``min_degeneracy_ratio`` it is refused ("degenerate").
    """
    target = target_xy if isinstance(target_xy, _Target) else _Target.build(target_xy, cfg)
    poses, fit, rmses, scores, (dist, idx) = _register_starts(source_xy, target, guesses, cfg)
    best = 0 if scores.min() >= cfg.ambiguity_ratio * scores[0] else int(np.argmin(scores))
    pose, fitness, rmse, score = poses[best], float(fit[best]), float(rmses[best]), float(scores[best])
    if cfg.fitness_over == "visible" and target.fans is not None:
        fitness, visible = visible_fitness(source_xy, target, pose, cfg)
        if visible < cfg.min_visible:
            return "low_overlap", pose, None, fitness, rmse
    if fitness < cfg.min_fitness:
        return "poor_fitness", pose, None, fitness, rmse
    if rmse > cfg.max_rmse:
        return "high_rmse", pose, None, fitness, rmse
    cov = covariance(source_xy, target, pose, cfg, (dist[best:best + 1], idx[best:best + 1]))
    info = np.linalg.inv(cov)
    diff = poses - pose
    diff[:, 2] = wrap_angle(diff[:, 2])
    similar = (score >= cfg.ambiguity_ratio * scores) & (np.einsum("si,ij,sj->s", diff, info, diff) > cfg.ambiguity_chi2)
    similar[best] = False
    if similar.any():
        return "ambiguous", pose, None, fitness, rmse
    if degeneracy(cov)[0] < cfg.min_degeneracy_ratio:
        return "degenerate", pose, None, fitness, rmse
    return "accepted", pose, inflate_weak_direction(cov, cfg), fitness, rmse


def visible_fitness(source_xy: np.ndarray, target: _Target, pose: np.ndarray, cfg: LoopClosureConfig
                    ) -> tuple[float, float]:
    """(fitness, visible share) of ``source_xy`` at ``pose`` in the target frame: the share of the
    points inside the view of the target's scans (:class:`~mmwave_slam.backend.scan_view.ScanFans`,
    seen up to their hits + ``max_correspondence``) that have a partner within ``max_correspondence``,
    and the share of all points inside that view. A query point the submap could not have seen
    (beyond its walls, outside its field of view: a corridor driven the other way) does not count."""
    world = _transform(_points(source_xy), np.asarray(pose, dtype=np.float64)[None])[0]
    if len(world) == 0:
        return 0.0, 0.0
    dist, _ = target.grid.query(world, distance_upper_bound=cfg.max_correspondence)
    seen = target.fans.covers(world, cfg.view_beam_gap, cfg.max_correspondence) | np.isfinite(dist)
    return float(np.isfinite(dist[seen]).mean()) if seen.any() else 0.0, float(seen.mean())


def downsample(xy: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the mean) per occupied ``voxel`` x ``voxel`` m cell (cells in row-major order) of the
    finite points ``xy`` (N, 2) (:func:`~.loop_kernels.voxel_means`)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return xy
    if not np.isfinite(xy).all():
        raise ValueError("downsample needs finite points")
    return voxel_means(np.ascontiguousarray(xy), float(voxel))


def join_clouds(ref, poses, clouds: list[np.ndarray], voxel: float) -> np.ndarray:
    """Planar clouds (each (N, 2) in its pose's frame; ``poses`` (K, 3)) in the frame of pose ``ref``,
    joined and thinned by :func:`downsample` (``voxel`` m)."""
    if len(clouds) == 0:
        return np.zeros((0, 2))
    rel = relative_pose(ref, np.asarray(poses, dtype=np.float64).reshape(-1, 3))      # (K, 3), all in one call
    c, s = np.cos(rel[:, 2]), np.sin(rel[:, 2])
    rot = np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=1)   # (K, 2, 2)
    parts = [xy @ r.T + t for xy, r, t in zip(clouds, rot, rel[:, :2])]
    return downsample(np.concatenate(parts), voxel)
