"""Loop potential of a simulated log: which keyframe pairs truly see the same walls, what loops there would
buy, and what the loop verification makes of them (docs/backend.md "One radar: loops by what was seen").

``python -m mmwave_slam.eval.loop_potential LOG [--threshold 0.5]`` runs the SLAM pipeline on LOG (the
robot's own profile) and, with the log's ground truth:

* :func:`true_overlap`: for every query keyframe and every keyframe the loop search may match it with
  (``skip_keyframes`` / ``skip_distance`` older), the *true* fitness: the share of the query's local cloud
  (itself + ``submap_keyframes`` predecessors) within ``max_correspondence`` of the candidate's sequence
  submap (+- ``submap_keyframes``), both placed at the true poses; plus their true distance and heading;
* :func:`map_overlap`: the same against all older keyframes at once (a scan-to-map factor's best case);
* :func:`oracle_ate`: the keyframe ATE after adding the true relative pose of the pairs above a fitness
  threshold as loop factors (``sigma_floor`` sigmas) to the run's graph (batch LM): what loops could give;
* :func:`best_near_guess`: whether the registration objective prefers the truth near the guess at all;
* :func:`verify_pairs`: the loop verification (:func:`~mmwave_slam.backend.loop_verify.verify`, the
  profile's submap) of each query's best true pair from the graph's guess, and a registration started at
  the true pose: its verdict, fitness, RMSE and distance (m) from the truth.

Poses (x m, y m, yaw rad) in ``map`` (graph) or the world frame (truth); the truth is base_link at each
keyframe's time, interpolated. Reads the log twice (ground truth, then the pipeline); writes nothing but a
temporary graph.g2o.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from mmwave_slam.backend.config import LoopClosureConfig
from mmwave_slam.backend.g2o import read_g2o
from mmwave_slam.backend.keyframes import planar_xy
from mmwave_slam.backend.kinematics import relative_pose, wrap_angle
from mmwave_slam.backend.loop_closure import LoopCloser
from mmwave_slam.backend.loop_verify import register, register_starts, verify
from mmwave_slam.backend.pipeline import SlamPipeline
from mmwave_slam.eval.slam_config import load_slam_config, profile_path
from mmwave_slam.eval.trajectory import interpolate_poses, umeyama_2d
from mmwave_slam.frontend.icp import compose
from mmwave_slam.io.events import GroundTruthPose
from mmwave_slam.io.logs import open_log


@dataclass(frozen=True)
class Pairs:
    """Eligible (query, match) keyframe pairs: true ``fitness`` (share), true ``distance`` (m) and
    absolute relative ``heading`` (rad) of the two keyframes."""

    query: np.ndarray
    match: np.ndarray
    fitness: np.ndarray
    distance: np.ndarray
    heading: np.ndarray

    def best_per_query(self, threshold: float) -> list[tuple[int, int]]:
        """(query, match) with the highest fitness of each query, where it reaches ``threshold``."""
        out = []
        for q in np.unique(self.query):
            rows = np.flatnonzero(self.query == q)
            k = rows[np.argmax(self.fitness[rows])]
            if self.fitness[k] >= threshold:
                out.append((int(q), int(self.match[k])))
        return out


def _world(poses: np.ndarray, clouds: list[np.ndarray]) -> list[np.ndarray]:
    """Each cloud (N, 2, own frame) moved by its pose (K, 3) into the common frame."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return [xy @ np.array([[ci, -si], [si, ci]]).T + p[:2] for xy, ci, si, p in zip(clouds, c, s, poses)]


def true_overlap(poses, clouds: list[np.ndarray], travelled, cfg: LoopClosureConfig) -> Pairs:
    """True fitness of every eligible pair (module docstring) from true ``poses`` (K, 3), the keyframes'
    planar ``clouds`` (base_link) and their ``travelled`` path length (m); queries whose local cloud has
    fewer than ``cfg.min_points`` points are left out, as the loop search skips them."""
    poses, travelled = np.asarray(poses, dtype=np.float64), np.asarray(travelled, dtype=np.float64)
    n, w = len(poses), cfg.submap_keyframes
    world = _world(poses, clouds)
    trees = [cKDTree(np.concatenate(world[max(0, j - w): j + w + 1])) for j in range(n)]
    rows = []
    for i in range(n):
        local = np.concatenate(world[max(0, i - w): i + 1])
        matches = np.flatnonzero((np.arange(n) <= i - cfg.skip_keyframes) & (travelled <= travelled[i] - cfg.skip_distance))
        if len(local) < cfg.min_points:
            continue
        for j in matches:
            dist, _ = trees[j].query(local, distance_upper_bound=cfg.max_correspondence)
            rows.append((i, j, np.isfinite(dist).mean()))
    r = np.array(rows, dtype=np.float64).reshape(-1, 3)
    q, m = r[:, 0].astype(int), r[:, 1].astype(int)
    return Pairs(q, m, r[:, 2], np.hypot(*(poses[q, :2] - poses[m, :2]).T), np.abs(wrap_angle(poses[q, 2] - poses[m, 2])))


def map_overlap(poses, clouds: list[np.ndarray], travelled, cfg: LoopClosureConfig) -> tuple[np.ndarray, np.ndarray]:
    """(queries, true fitness) of each query's local cloud against *all* its eligible keyframes' points at once
    (what a scan-to-map factor on the older map could register against), true poses as :func:`true_overlap`."""
    poses, travelled = np.asarray(poses, dtype=np.float64), np.asarray(travelled, dtype=np.float64)
    n, w = len(poses), cfg.submap_keyframes
    world = _world(poses, clouds)
    queries, fitness = [], []
    for i in range(n):
        local = np.concatenate(world[max(0, i - w): i + 1])
        old = np.flatnonzero((np.arange(n) <= i - cfg.skip_keyframes) & (travelled <= travelled[i] - cfg.skip_distance))
        if len(local) < cfg.min_points or not len(old):
            continue
        dist, _ = cKDTree(np.concatenate([world[j] for j in old])).query(local, distance_upper_bound=cfg.max_correspondence)
        queries.append(i)
        fitness.append(float(np.isfinite(dist).mean()))
    return np.array(queries, dtype=np.int64), np.array(fitness)


def view_rank(pairs: Pairs, poses: np.ndarray, loops: list[tuple[int, int]], offset: float) -> np.ndarray:
    """For each (query, match) of ``loops``: the rank (0 = first) of ``match`` among the query's eligible
    pairs ordered by the distance of their *view points* (pose (+) (``offset`` m, 0) in ``poses``, (K, 3);
    ``offset`` 0 is the position gate's order): would a candidate rule on that distance propose it first?"""
    poses = np.asarray(poses, dtype=np.float64)
    view = poses[:, :2] + offset * np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])
    out = []
    for q, m in loops:
        cands = pairs.match[pairs.query == q]
        dist = np.hypot(*(view[cands] - view[q]).T)
        out.append(int(np.sum(dist < dist[cands == m][0])))
    return np.array(out, dtype=np.int64)


def keyframe_ate(values: gtsam.Values, truth: np.ndarray) -> float:
    """RMSE (m) of the keyframe positions in ``values`` (keys 0..K-1) after SE(2) alignment to ``truth``."""
    est = np.asarray(gtsam.utilities.extractPose2(values), dtype=np.float64).reshape(-1, 3)
    al = umeyama_2d(est, truth)
    c, s = np.cos(al.yaw), np.sin(al.yaw)
    xy = est[:, :2] @ np.array([[c, -s], [s, c]]).T + [al.x, al.y]
    return float(np.sqrt(np.mean(np.sum((xy - truth[:, :2]) ** 2, axis=1))))


def oracle_ate(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, truth: np.ndarray,
               loops: list[tuple[int, int]], sigmas) -> float:
    """Keyframe ATE (m) after batch LM on ``graph`` plus one loop factor per (query, match) at the true
    relative pose with ``sigmas`` (m, m, rad); the first pose is anchored at its initial value."""
    g = gtsam.NonlinearFactorGraph(graph)
    g.add(gtsam.PriorFactorPose2(0, initial.atPose2(0), gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-6, 1e-6, 1e-8]))))
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64))
    for q, m in loops:
        g.add(gtsam.BetweenFactorPose2(m, q, gtsam.Pose2(*relative_pose(truth[m], truth[q])), noise))
    return keyframe_ate(gtsam.LevenbergMarquardtOptimizer(g, initial).optimize(), truth)


def verify_pairs(closer: LoopCloser, loops: list[tuple[int, int]], truth: np.ndarray) -> list[dict]:
    """The loop closer's verification of each (query, match) from the graph's guess (its starts, its
    submap), and a single registration started at the true relative pose; errors (m) against the truth."""
    est, cfg, n = closer.graph.poses(), closer.config, len(closer.keyframes)
    travelled = np.asarray([kf.travelled for kf in closer.keyframes])
    out = []
    for q, m in loops:
        eligible = (np.arange(n) <= q - cfg.skip_keyframes) & (travelled <= travelled[q] - cfg.skip_distance)
        closer._targets.pop(m, None)                     # the submap of this query's eligible keyframes
        target = closer._target(m, eligible)
        query = closer.local_cloud(q)
        true_rel, guess = relative_pose(truth[m], truth[q]), relative_pose(est[m], est[q])
        reason, pose, _, fit, rmse = verify(query, target, closer._guesses(guess), cfg)
        from_truth, fit_t, rmse_t, _ = register(query, target, true_rel, cfg)
        out.append({"query": q, "match": m, "guess_error": float(np.hypot(*(guess[:2] - true_rel[:2]))),
                    "verdict": reason, "fitness": fit, "rmse": rmse, "error": float(np.hypot(*(pose[:2] - true_rel[:2]))),
                    "from_truth_error": float(np.hypot(*(from_truth[:2] - true_rel[:2]))),
                    "from_truth_yaw_error": float(abs(wrap_angle(from_truth[2] - true_rel[2]))),
                    "from_truth_fitness": fit_t, "from_truth_rmse": rmse_t})
    return out


def best_near_guess(closer: LoopCloser, loops: list[tuple[int, int]], truth: np.ndarray,
                    shifts=tuple(np.arange(-0.9, 0.91, 0.3)), yaws=tuple(np.radians(np.arange(-12, 12.1, 3)))) -> list[dict]:
    """Is the truth what the registration objective prefers? For each (query, match): registrations from a grid of
    starts around the graph's guess (``shifts`` m in x and y of the query frame x ``yaws`` rad, all refined),
    the distance (m) from the truth of the best-scoring one, and the best score (truncated MSE, m^2) among
    those ending within 0.1 m of the truth (NaN: none did)."""
    est, cfg, n = closer.graph.poses(), closer.config, len(closer.keyframes)
    travelled = np.asarray([kf.travelled for kf in closer.keyframes])
    out = []
    for q, m in loops:
        eligible = (np.arange(n) <= q - cfg.skip_keyframes) & (travelled <= travelled[q] - cfg.skip_distance)
        closer._targets.pop(m, None)
        target = closer._target(m, eligible)
        true_rel, guess = relative_pose(truth[m], truth[q]), relative_pose(est[m], est[q])
        starts = np.array([compose(guess, (dx, dy, 0.0)) + [0.0, 0.0, dyaw] for dx in shifts for dy in shifts for dyaw in yaws])
        poses, fit, _, score = register_starts(closer.local_cloud(q), target, starts,
                                               cfg.model_copy(update={"refine_starts": len(starts)}))
        err = np.hypot(*(poses[:, :2] - true_rel[:2]).T)
        b, at_truth = int(np.argmin(score)), err < 0.1
        out.append({"query": q, "match": m, "best_error": float(err[b]), "best_score": float(score[b]),
                    "best_fitness": float(fit[b]), "starts": len(starts), "at_truth": int(at_truth.sum()),
                    "truth_score": float(score[at_truth].min()) if at_truth.any() else float("nan")})
    return out


def run(log_path: str | Path, overrides: tuple = ()) -> tuple[SlamPipeline, np.ndarray]:
    """The finished pipeline on ``log_path`` (robot's profile with dotted ``overrides`` (key, value)) and the
    true pose of every keyframe (K, 3)."""
    log = open_log(log_path, None, None, recover=True)
    gt = np.array([(e.t, e.x, e.y, e.yaw) for e in log.events() if isinstance(e, GroundTruthPose)])
    if len(gt) < 2:
        raise ValueError(f"{log_path}: no ground truth to measure against")
    log = open_log(log_path, None, None, recover=True)
    cfg = load_slam_config(profile_path(log.robot), overrides)
    pipe = SlamPipeline(log.robot, cfg, np.random.default_rng(cfg.pipeline.seed))
    for event in log.events():
        pipe.process(event)
    pipe.finish()
    if len(pipe.backend.loops.keyframes) != len(pipe.updates):   # nodes are then not keyframes (keys, scans)
        raise ValueError(f"{log_path}: the reduced graph attached keyframes to nodes; measure with "
                         "--set backend.reduced_graph.enabled=false")
    t = np.array([kf.t for kf in pipe.backend.loops.keyframes])
    return pipe, interpolate_poses(gt[:, 0], gt[:, 1:], t)[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log")
    parser.add_argument("--threshold", type=float, default=0.5, help="true fitness of the pairs reported / added")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted slam config key set on top of the robot's profile (repeatable)")
    args = parser.parse_args(argv)
    pipe, truth = run(args.log, tuple(tuple(kv.split("=", 1)) for kv in args.set))
    closer = pipe.backend.loops
    cfg = closer.config
    clouds = [planar_xy(pipe.keyframe_scan(kf.key)) for kf in closer.keyframes]
    pairs = true_overlap(truth, clouds, [kf.travelled for kf in closer.keyframes], cfg)
    hi = pairs.fitness >= args.threshold
    print(f"{len(truth)} keyframes, {len(np.unique(pairs.query))} queries, {len(pairs.fitness)} eligible pairs; "
          f"true fitness >= {args.threshold}: {hi.sum()} pairs on {len(np.unique(pairs.query[hi]))} queries"
          + (f", true distance {pairs.distance[hi].min():.2f}-{pairs.distance[hi].max():.2f} m, relative heading "
             f"{np.degrees(pairs.heading[hi].min()):.0f}-{np.degrees(pairs.heading[hi].max()):.0f} deg" if hi.any() else ""))
    mq, mfit = map_overlap(truth, clouds, [kf.travelled for kf in closer.keyframes], cfg)
    mhi = mfit >= args.threshold
    print(f"against all eligible keyframes at once: {mhi.sum()} of {len(mq)} queries reach {args.threshold}"
          + (f" (keyframes {mq[mhi].min()}-{mq[mhi].max()})" if mhi.any() else ""))
    with tempfile.TemporaryDirectory() as tmp:
        closer.graph.to_g2o(Path(tmp) / "graph.g2o")
        graph, initial = read_g2o(Path(tmp) / "graph.g2o")
    print(f"keyframe ATE: graph re-optimized {oracle_ate(graph, initial, truth, [], cfg.sigma_floor):.4f} m")
    for thr in sorted({args.threshold, 0.6, 0.7}):
        loops = [(int(q), int(m)) for q, m, f in zip(pairs.query, pairs.match, pairs.fitness) if f >= thr]
        if loops:
            print(f"  + true loops of fitness >= {thr} ({len(loops)}): {oracle_ate(graph, initial, truth, loops, cfg.sigma_floor):.4f} m")
    best = pairs.best_per_query(args.threshold)
    est = closer.graph.poses()
    for offset in (0.0, 1.0, 2.0, 3.0):
        print(f"  rank of each query's best true pair among its candidates by view point (+{offset:.0f} m forward, "
              f"graph poses): {view_rank(pairs, est, best, offset).tolist()}")
    print("verification of each query's best true pair (submap: %s):" % cfg.submap)
    print("query match | guess err m | verdict fitness rmse err m | from truth: err m, yaw deg, fitness, rmse")
    for r in verify_pairs(closer, best, truth):
        print(f"{r['query']} {r['match']} | {r['guess_error']:.3f} | {r['verdict']} {r['fitness']:.2f} {r['rmse']:.3f} "
              f"{r['error']:.3f} | {r['from_truth_error']:.3f} {np.degrees(r['from_truth_yaw_error']):.1f} "
              f"{r['from_truth_fitness']:.2f} {r['from_truth_rmse']:.3f}")
    print("best-scoring registration of each pair from a grid around the guess (+-0.9 m x, y; +-12 deg):")
    print("query match | error of the best m, its fitness, score m^2 | starts ending at the truth (< 0.1 m), their best score")
    for r in best_near_guess(closer, best, truth):
        print(f"{r['query']} {r['match']} | {r['best_error']:.2f} {r['best_fitness']:.2f} {r['best_score']:.4f} | "
              f"{r['at_truth']}/{r['starts']} {r['truth_score']:.4f}")
    pipe.close()


if __name__ == "__main__":
    main()
