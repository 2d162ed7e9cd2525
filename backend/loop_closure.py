"""Loop closure: candidates, scan-matching verification, robust insertion and outlier removal.

After each graph update, :meth:`LoopCloser.search` looks for keyframes the newest one revisits:

* **pose candidates**: past keyframes whose estimated position lies within the newest pose's
  uncertainty (Mahalanobis gate on x, y with the iSAM2 marginal covariance plus
  ``search_radius``), skipping the last ``skip_keyframes`` keyframes and ``skip_distance`` metres;
* **place candidates**: past keyframes whose scan context (:mod:`.place_recognition`) is close,
  whatever their estimated pose (found after large drift).

Each candidate is verified by registering the newest keyframe's local cloud (itself and its
``submap_keyframes`` predecessors, in its frame) against the candidate's submap (the candidate
and its neighbours on both sides, in the candidate's frame) with planar point-to-line ICP
(:func:`register`) from several starts. It is accepted on fitness (share of points with a partner within
``max_correspondence``), inlier RMSE and uniqueness (no distinct solution of similar fitness:
a corridor seen from two places along it). An accepted loop enters iSAM2 with the configured
robust kernel; when its Gaussian chi2 after re-optimization exceeds ``residual_chi2`` it is
removed again. Every candidate leaves a :class:`LoopRecord` (accepted or why not).
Poses are (x m, y m, yaw rad) in ``map``.
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from dataclasses import dataclass
from itertools import zip_longest
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from mmwave_slam.backend.config import LoopClosureConfig
from mmwave_slam.backend.graph import GraphUpdateError, PoseGraph
from mmwave_slam.backend.keyframes import Keyframe
from mmwave_slam.backend.kinematics import relative_pose, wrap_angle
from mmwave_slam.backend.place_recognition import PlaceDatabase
from mmwave_slam.frontend.icp import compose, line_normals, point_to_line_covariance

#: Outcomes of a candidate.
REASONS = ("accepted", "too_few_points", "poor_fitness", "high_rmse", "ambiguous", "degenerate",
           "inconsistent", "graph_update_failed")


@dataclass(eq=False)
class LoopRecord:
    """One loop candidate: ``query`` revisits ``match`` (keys), found by ``source`` ("pose" or
    "place"). ``delta``/``covariance``: the query's pose in the match's frame when registered;
    ``chi2``: the loop factor's Gaussian chi2 after insertion (NaN if never inserted)."""

    query: int
    match: int
    source: str
    reason: str
    delta: np.ndarray | None = None
    covariance: np.ndarray | None = None
    fitness: float = 0.0
    rmse: float = float("nan")
    factor_id: int | None = None
    chi2: float = float("nan")

    @property
    def accepted(self) -> bool:
        return self.reason == "accepted"


@dataclass
class _Target:
    """A submap prepared for registration: points (M, 2), KD-tree, line normals, on-line mask."""

    xy: np.ndarray
    tree: cKDTree
    normals: np.ndarray
    on_line: np.ndarray

    @classmethod
    def build(cls, xy: np.ndarray, cfg: LoopClosureConfig) -> "_Target":
        tree = cKDTree(xy)
        normals, linearity = line_normals(xy, tree, xy, cfg.normal_neighbours, cfg.normal_radius)
        return cls(xy, tree, normals, linearity >= cfg.min_linearity)


def _transform(source_xy: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Points (N, 2) moved by each of ``poses`` (S, 3) -> (S, N, 2)."""
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    x, y = source_xy[None, :, 0], source_xy[None, :, 1]
    return np.stack([x * c - y * s + poses[:, :1], x * s + y * c + poses[:, 1:2]], axis=-1)


def _residuals(source_xy: np.ndarray, target: _Target, poses: np.ndarray, gate: float):
    """For each pose (S, 3): scan points in the target frame (S, N, 2), partner index, on-line mask,
    point-to-line residual (0 off lines), per-point error (line residual, else point distance,
    capped at the gate), found mask, partner normals (S, N, 2); one KD-tree query for all poses."""
    world = _transform(source_xy, poses)
    dist, idx = target.tree.query(world.reshape(-1, 2), distance_upper_bound=gate)
    dist, idx = dist.reshape(world.shape[:2]), idx.reshape(world.shape[:2])
    found = np.isfinite(dist)
    safe = np.minimum(idx, len(target.xy) - 1)
    line = found & target.on_line[safe]
    normals = target.normals[safe]
    resid = np.where(line, np.einsum("snd,snd->sn", normals, world - target.xy[safe]), 0.0)
    err = np.where(line, np.abs(resid), np.where(found, dist, gate))
    return world, safe, line, resid, np.minimum(err, gate), found, normals


def _gauss_newton(source_xy: np.ndarray, target: _Target, poses: np.ndarray, iterations: int,
                  cfg: LoopClosureConfig) -> np.ndarray:
    """``iterations`` damped, Geman-McClure weighted point-to-line Gauss-Newton steps from every
    pose (S, 3) at once; a pose stops when its step is below ``cfg.convergence`` or it has < 3 line partners."""
    poses = np.array(poses, dtype=np.float64).reshape(-1, 3)
    damping = np.diag(cfg.point_sigma ** 2 / np.asarray(cfg.max_variance, dtype=np.float64))
    s2 = cfg.point_sigma ** 2
    active = np.ones(len(poses), dtype=bool)
    for _ in range(iterations):
        if not active.any():
            break
        world, _, line, resid, _, _, n = _residuals(source_xy, target, poses[active], cfg.max_correspondence)
        lever = world - poses[active, None, :2]
        jac = np.stack([n[..., 0], n[..., 1], -n[..., 0] * lever[..., 1] + n[..., 1] * lever[..., 0]], axis=-1)
        w = np.where(line, (s2 / (s2 + resid ** 2)) ** 2, 0.0)
        ok = line.sum(axis=1) >= 3
        hess = np.einsum("sni,sn,snj->sij", jac, w, jac) + damping[None] * w.sum(axis=1)[:, None, None]
        hess[~ok] = np.eye(3)
        step = -np.linalg.solve(hess, np.einsum("sni,sn->si", jac, w * resid)[..., None])[..., 0]
        step[~ok] = 0.0
        moved = poses[active] + step
        moved[:, 2] = wrap_angle(moved[:, 2])
        poses[active] = moved
        still = ok & (np.linalg.norm(step, axis=1) >= cfg.convergence)
        active[np.flatnonzero(active)[~still]] = False
    return poses


def _scores(source_xy: np.ndarray, target: _Target, poses: np.ndarray, gate: float
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pose (S, 3): fitness (share of points with a partner within ``gate``), RMSE (m) of their
    errors, score (truncated mean squared error, m^2)."""
    _, _, _, _, err, found, _ = _residuals(source_xy, target, poses, gate)
    if err.shape[1] == 0:
        return np.zeros(len(poses)), np.full(len(poses), np.nan), np.full(len(poses), gate ** 2)
    n = found.sum(axis=1)
    rmse = np.sqrt(np.divide((err ** 2 * found).sum(axis=1), n, out=np.full(len(poses), np.nan), where=n > 0))
    return found.mean(axis=1), rmse, np.mean(err ** 2, axis=1)


def register(source_xy: np.ndarray, target: _Target, guess, cfg: LoopClosureConfig
             ) -> tuple[np.ndarray, float, float, float]:
    """Planar point-to-line ICP (Gauss-Newton, Geman-McClure weights, damped along directions the
    scans leave unconstrained so the pose stays at the guess there) of ``source_xy`` (its frame)
    onto ``target`` from ``guess`` (source pose in the target frame, x, y, yaw).

    Returns (pose, fitness = share of points with a partner within ``max_correspondence``,
    rmse of their errors in m, score = truncated mean squared error in m^2).
    """
    pose = _gauss_newton(source_xy, target, np.asarray(guess)[None], cfg.max_iterations, cfg)
    fitness, rmse, score = _scores(source_xy, target, pose, cfg.max_correspondence)
    return pose[0], float(fitness[0]), float(rmse[0]), float(score[0])


def register_starts(source_xy: np.ndarray, target: _Target, guesses: np.ndarray, cfg: LoopClosureConfig
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Coarse-to-fine registration from several starts (S, 3): ``coarse_iterations`` steps from
    every start, then the first start and the ``refine_starts`` best scoring others continue to
    ``max_iterations``. Returns poses (S, 3), fitness, rmse (m), score (m^2) per start (the
    unrefined starts keep their coarse result)."""
    guesses = np.asarray(guesses, dtype=np.float64).reshape(-1, 3)
    coarse = min(cfg.coarse_iterations, cfg.max_iterations)
    poses = _gauss_newton(source_xy, target, guesses, coarse, cfg)
    fitness, rmse, score = _scores(source_xy, target, poses, cfg.max_correspondence)
    rest = cfg.max_iterations - coarse
    if rest > 0:
        others = 1 + np.argsort(score[1:], kind="stable")[: cfg.refine_starts]
        fine = np.concatenate([[0], others]).astype(int)
        poses[fine] = _gauss_newton(source_xy, target, poses[fine], rest, cfg)
        fitness[fine], rmse[fine], score[fine] = _scores(source_xy, target, poses[fine], cfg.max_correspondence)
    return poses, fitness, rmse, score


def covariance(source_xy: np.ndarray, target: _Target, pose: np.ndarray, cfg: LoopClosureConfig
               ) -> np.ndarray:
    """Covariance (target frame, m^2 / rad^2) of the registered pose from the point-to-line Hessian
    of its correspondences (:func:`~mmwave_slam.frontend.icp.point_to_line_covariance`) + ``sigma_floor``."""
    world, idx, line, _, _, _, _ = _residuals(source_xy, target, np.asarray(pose)[None], cfg.max_correspondence)
    world, idx, line = world[0], idx[0], line[0]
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
    poses, fit, rmses, scores = register_starts(source_xy, target, guesses, cfg)
    best = 0 if scores.min() >= cfg.ambiguity_ratio * scores[0] else int(np.argmin(scores))
    pose, fitness, rmse, score = poses[best], float(fit[best]), float(rmses[best]), float(scores[best])
    if fitness < cfg.min_fitness:
        return "poor_fitness", pose, None, fitness, rmse
    if rmse > cfg.max_rmse:
        return "high_rmse", pose, None, fitness, rmse
    cov = covariance(source_xy, target, pose, cfg)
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


def downsample(xy: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the mean) per occupied ``voxel`` x ``voxel`` m cell (cells in row-major order)."""
    if len(xy) == 0:
        return xy
    cells = np.floor(xy / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    code = cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]
    _, inverse, counts = np.unique(code, return_inverse=True, return_counts=True)
    sums = np.column_stack([np.bincount(inverse, xy[:, 0], len(counts)), np.bincount(inverse, xy[:, 1], len(counts))])
    return sums / counts[:, None]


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


class LoopCloser:
    """Finds, verifies and inserts loop closures into a :class:`PoseGraph` (see module docstring).

    Work per search is bounded: at most ``max_candidates`` verifications, best first (pose
    candidates by Mahalanobis distance, place candidates by scan-context distance, a keyframe
    found by both first; neighbours of a chosen candidate skipped), each on a cached submap
    (at most ``target_cache`` kept, built once from the graph poses of their first use)."""

    def __init__(self, graph: PoseGraph, config: LoopClosureConfig | None = None):
        self.graph = graph
        self.config = cfg = config or LoopClosureConfig()
        self.places = PlaceDatabase(cfg.rings, cfg.sectors, cfg.max_radius)
        self.keyframes: list[Keyframe] = []
        self.records: list[LoopRecord] = []
        self.searches = 0
        self.sparse = 0           # searches skipped: too few points in the local cloud
        self.verified: list[int] = []   # candidates verified per search (<= max_candidates)
        self.target_builds = 0
        self._travelled: list[float] = []
        self._targets: OrderedDict[int, _Target] = OrderedDict()
        # planar points of the newest keyframes read through ``stored_xy`` (the windows of
        # add_keyframe / search: 2 x submap_keyframes + 1 of them, LRU)
        self._xy_cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._next_search = 0
        #: planar points (N, 2) of a keyframe whose ``xy`` was released (set by the pipeline's store)
        self.stored_xy: Callable[[int], np.ndarray] | None = None

    def keyframe_xy(self, key: int) -> np.ndarray:
        """Planar points (N, 2) of keyframe ``key`` in its frame: its ``xy``, else from ``stored_xy``."""
        xy = self.keyframes[key].xy
        if xy is not None:
            return xy
        if key in self._xy_cache:
            self._xy_cache.move_to_end(key)
            return self._xy_cache[key]
        if self.stored_xy is None:
            raise KeyError(f"keyframe {key} has no points in memory and the loop closer no store")
        xy = self._xy_cache[key] = self.stored_xy(key)
        if len(self._xy_cache) > 2 * self.config.submap_keyframes + 1:
            self._xy_cache.popitem(last=False)
        return xy

    def add_keyframe(self, kf: Keyframe, cloud: np.ndarray | None = None) -> None:
        """Register a keyframe (keys must come in order 0, 1, ...) and store its scan context (of
        ``cloud``, (N, 2) in its frame, default :meth:`local_cloud` on wheel odometry)."""
        if kf.key != len(self.keyframes):
            raise ValueError(f"keyframe {kf.key} out of order: expected key {len(self.keyframes)}")
        self.keyframes.append(kf)
        self._travelled.append(kf.travelled)
        self.places.add(kf.key, self.local_cloud(kf.key, odometry=True) if cloud is None else cloud)

    def local_cloud(self, key: int, odometry: bool = False) -> np.ndarray:
        """Planar points (N, 2) of keyframe ``key`` and its predecessors, in its frame (their
        relative poses from wheel odometry, or from the current graph estimate)."""
        lo = max(0, key - self.config.submap_keyframes)
        return self._join(range(lo, key + 1), key, odometry)

    def submap(self, key: int) -> np.ndarray:
        """Planar points (N, 2) of keyframe ``key`` and its neighbours on both sides, in its frame."""
        k = self.config.submap_keyframes
        return self._join(range(max(0, key - k), min(len(self.keyframes), key + k + 1)), key, False)

    def search(self, key: int | None = None, query_xy: np.ndarray | None = None) -> list[LoopRecord]:
        """Search loops for keyframe ``key`` (default the newest, already in the updated graph) with
        ``query_xy`` ((N, 2) in its frame, default :meth:`local_cloud`); inserts accepted loops and
        returns the records of this search."""
        cfg = self.config
        key = len(self.keyframes) - 1 if key is None else key
        if not cfg.enabled or key < self._next_search:
            return []
        kf = self.keyframes[key]
        n = len(self.keyframes)
        eligible = (np.arange(n) <= key - cfg.skip_keyframes) & (
            np.asarray(self._travelled) <= kf.travelled - cfg.skip_distance)
        if not eligible.any():
            return []
        self._next_search = key + cfg.min_interval
        self.searches += 1
        query_xy = self.local_cloud(key) if query_xy is None else query_xy
        if len(query_xy) < cfg.min_points:
            self.sparse += 1
            return []
        chosen = self._budget(self._pose_candidates(key, eligible), self._place_candidates(query_xy, eligible))
        self.verified.append(len(chosen))
        out = [self._try(key, match, guess, source, query_xy) for match, guess, source in chosen]
        if any(r.accepted for r in out):
            self._next_search = key + max(cfg.min_interval, cfg.interval_after_loop)
        self.records.extend(out)
        return out

    def register_to(self, key: int, query_xy: np.ndarray, guess) -> tuple[str, np.ndarray, np.ndarray | None, float, float]:
        """Verify ``query_xy`` ((N, 2) in its own frame) on keyframe ``key``'s submap from ``guess``
        (its pose in ``key``'s frame) with :func:`verify` and the search's starts, graph untouched.
        Returns (reason, pose, covariance, fitness, rmse) as :func:`verify`; a submap still missing
        later neighbours is built but not cached."""
        cfg = self.config
        if len(query_xy) < cfg.min_points:
            return "too_few_points", np.asarray(guess, dtype=np.float64), None, 0.0, float("nan")
        if key + cfg.submap_keyframes < len(self.keyframes):
            target = self._target(key)
        else:
            xy = self.submap(key)
            target = _Target.build(xy, cfg) if len(xy) >= cfg.min_points else None
        if target is None:
            return "too_few_points", np.asarray(guess, dtype=np.float64), None, 0.0, float("nan")
        return verify(query_xy, target, self._guesses(np.asarray(guess, dtype=np.float64)), cfg)

    def counts(self) -> dict[str, int]:
        """Candidates per outcome (every reason listed, zeros included)."""
        found = Counter(r.reason for r in self.records)
        return {reason: int(found.get(reason, 0)) for reason in REASONS}

    def work(self) -> dict[str, float]:
        """Loop-search work: searches, verifications (total, max and mean per search), submaps built."""
        v = np.asarray(self.verified, dtype=float)
        return {"searches": self.searches, "sparse": self.sparse, "verified": int(v.sum()),
                "max_verified_per_search": int(v.max()) if v.size else 0,
                "mean_verified_per_search": float(v.mean()) if v.size else 0.0,
                "submaps_built": self.target_builds}

    # --- internals ---------------------------------------------------------------------------

    def _join(self, keys, frame: int, odometry: bool) -> np.ndarray:
        keys = list(keys)
        if odometry:
            poses = np.array([self.keyframes[k].odom for k in keys])
        else:
            poses = self.graph.poses()[keys]
        return join_clouds(poses[keys.index(frame)], poses, [self.keyframe_xy(k) for k in keys], self.config.voxel_size) \
            if keys else np.zeros((0, 2))

    def _target(self, key: int) -> _Target | None:
        """The cached registration target of keyframe ``key``'s submap (None: too few points)."""
        if key in self._targets:
            self._targets.move_to_end(key)
            return self._targets[key]
        xy = self.submap(key)
        target = _Target.build(xy, self.config) if len(xy) >= self.config.min_points else None
        self.target_builds += 1
        self._targets[key] = target
        if len(self._targets) > self.config.target_cache:
            self._targets.popitem(last=False)
        return target

    def _pose_candidates(self, key: int, eligible: np.ndarray) -> list[tuple[int, np.ndarray, str]]:
        cfg = self.config
        if cfg.max_pose_candidates == 0:
            return []
        poses = self.graph.poses()[: len(eligible)]
        here = poses[key]
        cov = self.graph.marginal_covariance(key, world=True)[:2, :2] + np.eye(2) * cfg.search_radius ** 2
        diff = poses[:, :2] - here[:2]
        d2 = np.einsum("ni,ij,nj->n", diff, np.linalg.inv(cov), diff)
        d2[~eligible] = np.inf
        best = [int(i) for i in np.argsort(d2)[: cfg.max_pose_candidates] if d2[i] <= cfg.gate_chi2]
        return [(i, relative_pose(poses[i], here), "pose") for i in best]

    def _place_candidates(self, query_xy: np.ndarray, eligible: np.ndarray) -> list[tuple[int, np.ndarray, str]]:
        cfg = self.config
        if cfg.max_place_candidates == 0:
            return []
        matches = self.places.query(query_xy, allowed=lambda keys: eligible[keys], prefilter=cfg.ring_key_candidates,
                                    max_distance=cfg.max_descriptor_distance, limit=cfg.max_place_candidates)
        return [(m.key, np.array([0.0, 0.0, m.yaw]), "place") for m in matches]

    def _budget(self, pose: list, place: list) -> list[tuple[int, np.ndarray, str]]:
        """At most ``max_candidates``, best first: keyframes found by both (pose guess), then pose
        and place candidates alternately (each list is best first); a candidate within
        ``submap_keyframes`` of a chosen one is skipped (its submap is mostly the same)."""
        place_keys = {k for k, _, _ in place}
        both = [c for c in pose if c[0] in place_keys]
        rest = [c for c in pose if c[0] not in place_keys]
        others = [c for c in place if c[0] not in {k for k, _, _ in pose}]
        order = both + [c for pair in zip_longest(rest, others) for c in pair if c is not None]
        chosen: list = []
        for cand in order:
            if len(chosen) >= self.config.max_candidates:
                break
            if all(abs(cand[0] - c[0]) > self.config.submap_keyframes for c in chosen):
                chosen.append(cand)
        return chosen

    def _guesses(self, guess: np.ndarray) -> np.ndarray:
        cfg = self.config
        out = [compose(guess, (shift, 0.0, 0.0)) + np.array([0.0, 0.0, dyaw])
               for dyaw in cfg.yaw_guesses for shift in cfg.shift_guesses]
        out = np.array(out)
        out[:, 2] = wrap_angle(out[:, 2])
        return out

    def _try(self, key: int, match: int, guess: np.ndarray, source: str, query_xy: np.ndarray) -> LoopRecord:
        target = self._target(match)
        if target is None:
            return LoopRecord(key, match, source, "too_few_points")
        reason, pose, cov, fitness, rmse = verify(query_xy, target, self._guesses(guess), self.config)
        rec = LoopRecord(key, match, source, reason, pose, cov, fitness, rmse)
        return self.insert(rec) if reason == "accepted" else rec

    def insert(self, rec: LoopRecord) -> LoopRecord:
        """Add a verified loop (``rec.delta``: pose of ``rec.query`` in ``rec.match``'s frame,
        ``rec.covariance`` in that frame) to the graph behind the robust kernel, re-optimize, and
        remove it again when its Gaussian chi2 exceeds ``residual_chi2`` (reason "inconsistent")."""
        graph = self.graph
        rec.factor_id = graph.add_between(rec.match, rec.query, rec.delta, rec.covariance, "loop")
        try:
            graph.update(graph.config.loop_iterations)
        except GraphUpdateError:   # rolled back without the loop (counted in graph.update_failures)
            rec.reason = "graph_update_failed"
            return rec
        rec.chi2 = graph.factor_chi2(rec.factor_id)
        rec.reason = "accepted"
        if rec.chi2 > self.config.residual_chi2:
            graph.remove_factor(rec.factor_id)
            graph.update(graph.config.loop_iterations)
            rec.reason = "inconsistent"
        return rec
