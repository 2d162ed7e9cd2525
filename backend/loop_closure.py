"""Loop closure: candidates, scan-matching verification, robust insertion and outlier removal.

After each graph update, :meth:`LoopCloser.search` looks for keyframes the newest one revisits:

* **pose candidates**: past keyframes whose estimated position lies within the newest pose's
  uncertainty (Mahalanobis gate on x, y with the iSAM2 marginal covariance plus
  ``search_radius``), skipping the last ``skip_keyframes`` keyframes and ``skip_distance`` metres;
* **place candidates**: past keyframes whose scan context (:mod:`.place_recognition`) is close,
  whatever their estimated pose (found after large drift).

Each candidate is verified by registering the newest keyframe's local cloud (itself and its
``submap_keyframes`` predecessors, in its frame) against the candidate's submap (the candidate
and its neighbours on both sides, plus with ``submap: space`` the keyframes near it in space,
:meth:`LoopCloser.submap_keys`; in the candidate's frame) with planar point-to-line ICP
(:func:`.loop_verify.register`) from several starts. It is accepted on fitness (share of points
with a partner within ``max_correspondence``), inlier RMSE and uniqueness (no distinct solution of similar fitness:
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

from mmwave_slam.backend.config import LoopClosureConfig
from mmwave_slam.backend.graph import GraphUpdateError, PoseGraph
from mmwave_slam.backend.keyframes import Keyframe
from mmwave_slam.backend.kinematics import relative_pose, wrap_angle
from mmwave_slam.backend.loop_kernels import warm_up
from mmwave_slam.backend.loop_verify import _Target, join_clouds, verify
from mmwave_slam.backend.place_recognition import PlaceDatabase
from mmwave_slam.backend.scan_view import ScanFans

#: Outcomes of a candidate.
REASONS = ("accepted", "too_few_points", "low_overlap", "poor_fitness", "high_rmse", "ambiguous", "degenerate",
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
        if cfg.enabled:
            warm_up()     # load the compiled verification kernels now, not in the first search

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

    def submap(self, key: int, eligible: np.ndarray | None = None) -> np.ndarray:
        """Planar points (N, 2) of keyframe ``key``'s submap (:meth:`submap_keys`), in its frame."""
        return self._join(self.submap_keys(key, eligible), key, False)

    def submap_keys(self, key: int, eligible: np.ndarray | None = None) -> list[int]:
        """Keys of keyframe ``key``'s submap: its ``submap_keyframes`` neighbours on both sides and, with
        ``submap: space``, the ``eligible`` keyframes (mask over keys; default all) of any time whose graph
        position lies within ``submap_radius`` m of it, thinned to one per ``submap_cell`` m cell and
        heading quadrant and at most ``submap_max_keyframes`` of those, nearest first (with ``submap_span``
        only those at most that many keys from the candidate: its own pass, whose poses relative to it rest
        on a short odometry chain, not on other passes not yet tied by loops); with
        ``submap_line_of_sight`` only those with a line of sight to the candidate's position in their scan
        (:meth:`ScanFans.open_towards`: not a room behind a wall, not facing away). A place driven the
        other way before then meets the scans that looked at it."""
        cfg = self.config
        n = len(self.keyframes)
        keys = set(range(max(0, key - cfg.submap_keyframes), min(n, key + cfg.submap_keyframes + 1)))
        if cfg.submap == "space":
            poses = self.graph.poses()[:n]
            dist = np.hypot(*(poses[:, :2] - poses[key, :2]).T)
            near = dist <= cfg.submap_radius
            if cfg.submap_span is not None:            # only the candidate's own pass: a short odometry chain
                near &= np.abs(np.arange(n) - key) <= cfg.submap_span
            if eligible is not None:
                near[: len(eligible)] &= eligible
                near[len(eligible):] = False
            cand = np.flatnonzero(near)
            cand = cand[np.argsort(dist[cand], kind="stable")]
            cell = np.floor(poses[cand, :2] / cfg.submap_cell).astype(np.int64)
            quadrant = np.floor(np.mod(poses[cand, 2], 2 * np.pi) / (np.pi / 2)).astype(np.int64) % 4
            _, first = np.unique(np.column_stack([cell, quadrant]), axis=0, return_index=True)
            cand = np.array(sorted(set(cand[np.sort(first)].tolist()) - keys), dtype=np.int64)
            cand = cand[np.argsort(dist[cand], kind="stable")]
            if cfg.submap_line_of_sight and len(cand):    # only scans with a free view of the candidate
                fans = ScanFans.build(poses[cand], [self.keyframe_xy(int(k)) for k in cand])
                cand = cand[fans.open_towards(poses[key, :2], cfg.view_beam_gap, 0.0)[:, 0]]
            keys.update(int(k) for k in cand[: cfg.submap_max_keyframes])
        return sorted(keys)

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
        out = [self._try(key, match, guess, source, query_xy, eligible) for match, guess, source in chosen]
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

    def _target(self, key: int, eligible: np.ndarray | None = None) -> _Target | None:
        """The cached registration target of keyframe ``key``'s submap (None: too few points); a spatial
        submap keeps the keyframes ``eligible`` at its first use."""
        if key in self._targets:
            self._targets.move_to_end(key)
            return self._targets[key]
        keys = self.submap_keys(key, eligible)
        xy = self._join(keys, key, False)
        fans = self._fans(key, keys) if self.config.fitness_over == "visible" else None
        target = _Target.build(xy, self.config, fans) if len(xy) >= self.config.min_points else None
        self.target_builds += 1
        self._targets[key] = target
        if len(self._targets) > self.config.target_cache:
            self._targets.popitem(last=False)
        return target

    def _fans(self, key: int, keys: list[int]) -> ScanFans:
        """The view of the scans of keyframes ``keys`` (a submap of ``key``), in ``key``'s frame (graph poses)."""
        poses = self.graph.poses()[keys]
        ref = poses[keys.index(key)]
        return ScanFans.build(np.array([relative_pose(ref, p) for p in poses]), [self.keyframe_xy(j) for j in keys])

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
        """The verification starts (S, 3) around ``guess`` (query pose in the match's frame): moved by
        each of ``shift_guesses`` m along its own x, turned by each of ``yaw_guesses`` rad (yaw-major)."""
        cfg = self.config
        shift = np.tile(np.asarray(cfg.shift_guesses, dtype=np.float64), len(cfg.yaw_guesses))
        dyaw = np.repeat(np.asarray(cfg.yaw_guesses, dtype=np.float64), len(cfg.shift_guesses))
        x, y, yaw = (float(v) for v in guess)
        return np.column_stack([x + np.cos(yaw) * shift, y + np.sin(yaw) * shift,
                                wrap_angle(wrap_angle(yaw) + dyaw)])

    def _try(self, key: int, match: int, guess: np.ndarray, source: str, query_xy: np.ndarray,
             eligible: np.ndarray | None = None) -> LoopRecord:
        target = self._target(match, eligible)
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
