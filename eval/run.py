"""``mmwave-slam run``: drive the SLAM pipeline over a log and write the output contract.

:func:`run_log` opens the log (bag, MCAP, CARMEN; damage part-way is kept and reported), feeds its
events to a :class:`~mmwave_slam.backend.pipeline.SlamPipeline` with a
:class:`~mmwave_slam.mapping.slam_map.SlamMap` attached, and :func:`write_outputs` writes
``trajectory.tum`` (keyframes), ``trajectory_scans.tum`` (every input scan), ``odometry.tum``,
``icp_odometry.tum``, ``ground_truth.tum`` (when the log has it), ``map.pgm/.yaml/.png``,
``graph.g2o`` (+ ``graph_factors.txt``: its factor kinds), ``frontend.npz`` (for ``reoptimize``) and ``metrics.json``. Trajectories are in the
SLAM ``map`` frame (the first keyframe's odometry pose); scoring aligns them (SE(2) Umeyama) to the
reference and draws the map at the aligned poses for precision / recall / F1 against the true world.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np

from mmwave_slam.backend.candidates import applied_step
from mmwave_slam.backend.g2o import write_g2o
from mmwave_slam.backend.graph import pose2
from mmwave_slam.backend.kinematics import relative_pose
from mmwave_slam.backend.pipeline import SlamPipeline
from mmwave_slam.configs import ConfigError
from mmwave_slam.configs.robot import Robot
from mmwave_slam.eval import trajectory as tr
from mmwave_slam.eval.run_metrics import accuracy_metrics, graph_failures, json_default, map_score, run_metrics
from mmwave_slam.eval.factor_consistency import FACTORS_NAME
from mmwave_slam.eval.frontend_cache import CACHE_NAME, frontend_hash, save_frontend
from mmwave_slam.eval.slam_config import SlamConfig, load_slam_config, profile_path
from mmwave_slam.frontend.icp import compose
from mmwave_slam.io.events import GroundTruthPose, LaserScan, RadarFrame
from mmwave_slam.io.carmen import match_nearest
from mmwave_slam.io.logs import Log, LogError, open_log
from mmwave_slam.mapping.slam_map import SlamMap


@dataclass
class RunContext:
    """Facts of the run the outputs need besides the pipeline (all times s, poses map/odom frame)."""

    log_path: str
    log_format: str
    robot: Robot
    config: SlamConfig
    metadata: dict
    duration_s: float
    wall_s: float
    events: int
    scan_t: np.ndarray
    scan_odom: np.ndarray
    gt_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gt: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    damage: str | None = None
    log_warnings: list = field(default_factory=list)
    reused_frontend: bool = False
    cpu_s: float | None = None      # process CPU time of the processing loop (s), None when not measured
    read_cpu_s: float | None = None  # of it: the main thread decoding the log (s)


def run_log(log_path: str | Path, out_dir: str | Path, robot: str | Path | Robot | None = None,
            config: str | Path | SlamConfig | None = None, topic_map: dict | None = None,
            reference: str | Path | None = None, progress: bool = True, max_duration: float | None = None,
            viz=None, overrides: tuple[tuple[str, str], ...] = (), pace: float | None = None) -> dict:
    """Run SLAM over a log and write every output into ``out_dir``; returns the metrics dict.

    ``reference``: optional ground truth outside the log (TUM file or CARMEN ``*.gfs.log``);
    ``max_duration`` (s) stops after that much data (a prefix run, reported); ``viz``: an
    :class:`~mmwave_slam.eval.viz.RerunLogger` (or None) fed every event. ``config`` None: the
    robot's own profile (``Robot.slam_config``, e.g. slam_lidar.yaml for CARMEN lasers);
    ``overrides``: dotted keys set on top of it; ``pace``: replay at that many times real time (1.0 =
    as the data was recorded, as a live run sees it; None = as fast as possible). Raises ConfigError / LogError for an unusable
    config, robot or log; damage part-way is reported, not raised.
    """
    if pace is not None and not pace > 0:
        raise ConfigError(f"pace must be > 0 (times real time), got {pace}")
    if isinstance(config, SlamConfig):
        cfg = config
    elif config is not None:
        cfg = load_slam_config(config, overrides)   # a bad config fails before the log is read
    log = open_log(log_path, robot, topic_map, recover=True)
    if log.robot is None:
        raise ConfigError(f"{log_path}: the log names no robot; pass --robot NAME|PATH")
    if config is None:
        cfg = load_slam_config(profile_path(log.robot), overrides)
    # paced = as a live run sees the data: the keyframe work may use the worker thread (pipeline.keyframe_worker)
    pipe = SlamPipeline(log.robot, cfg, np.random.default_rng(cfg.pipeline.seed), live=pace is not None)
    smap = SlamMap(cfg.mapping).attach(pipe)
    if viz is not None:
        viz.attach(pipe, smap)
    scan_sensor = _scan_sensor(log)
    gt, scan_t, n, t0, t_end, cut = [], [], 0, None, 0.0, False
    start, cpu_start = time.perf_counter(), time.process_time()
    bar = _bar(log.total if log.in_memory is None else len(log.in_memory), progress)
    events = _TimedIterator(log.events())   # streamed: a bag's events are decoded as they are consumed
    for event in events:
        if t0 is None:
            t0 = event.t
        if max_duration is not None and event.t > t0 + max_duration:
            cut = True
            break
        n += 1
        t_end = event.t
        if pace is not None:   # wait for the event's time at ``pace`` x real time, as a live source would deliver it
            ahead = start + (event.t - t0) / pace - time.perf_counter()
            if ahead > 0:
                time.sleep(ahead)
        if isinstance(event, GroundTruthPose):
            gt.append((event.t, event.x, event.y, event.yaw))
        elif isinstance(event, (RadarFrame, LaserScan)) and event.sensor == scan_sensor:
            scan_t.append(event.t)
        pipe.process(event)
        if viz is not None:
            viz.event(event)
        if bar is not None:
            bar.update(1)
    pipe.finish()
    if bar is not None:
        bar.close()
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    read_cpu = events.cpu_s
    frames_t = pipe.frontend.frames.t.copy() if scan_sensor is None else np.array(scan_t)
    ctx = RunContext(str(log_path), log.format, log.robot, cfg, dict(log.metadata), t_end - (t0 or 0.0), wall, n,
                     frames_t, _odom_at(pipe, frames_t), damage=str(log.damage) if log.damage else None,
                     log_warnings=list(log.warnings), cpu_s=cpu - read_cpu, read_cpu_s=read_cpu)
    if gt:
        arr = np.array(gt)
        ctx.gt_t, ctx.gt = arr[:, 0], arr[:, 1:]
    elif reference is not None:
        ctx.gt_t, ctx.gt = read_reference(reference, float(log.metadata.get("ipc_minus_logger_s", 0.0)))
    if cut:
        ctx.metadata["prefix_of_log_s"] = float(max_duration)
    if pace is not None:
        ctx.metadata["replay_pace"] = float(pace)
    ctx.metadata["keyframe_worker"] = "thread" if pipe.lag else "inline"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_frontend(out / CACHE_NAME, pipe.frontend.candidates, pipe.frontend.frames, ctx.scan_t, ctx.scan_odom,
                  frontend_hash(cfg, log.robot, log_path),
                  {"counts": dict(pipe.frontend.counts), "dropped": pipe.dropped(), "events": n,
                   "duration_s": ctx.duration_s, "frontend_wall_s": wall, "log_format": log.format,
                   "metadata": ctx.metadata, "damage": ctx.damage,
                   "wheel_calibration": pipe.frontend.calibration.report()}, scan_of=pipe.candidate_scan)
    try:
        return write_outputs(pipe, smap, ctx, out)
    finally:
        pipe.close()


class _TimedIterator:
    """Wraps an event iterator and sums the CPU time of the calling thread spent inside it (s):
    decoding the log, kept apart from the pipeline's own CPU in the metrics."""

    def __init__(self, events) -> None:
        self._it, self.cpu_s = iter(events), 0.0

    def __iter__(self) -> "_TimedIterator":
        return self

    def __next__(self):
        t = time.thread_time()
        try:
            return next(self._it)
        finally:
            self.cpu_s += time.thread_time() - t


def write_online_outputs(pipe: SlamPipeline, smap: SlamMap, robot: Robot, cfg: SlamConfig, out: str | Path,
                         source: str, duration_s: float, wall_s: float) -> dict:
    """Finish an online pipeline (the ``live`` runner's sink) and write the outputs of the contract
    for it into ``out``, as ``run`` does for a log; returns the metrics."""
    pipe.finish()
    frames_t = pipe.frontend.frames.t.copy()
    ctx = RunContext(source, "live", robot, cfg, {"source": "live"}, duration_s, wall_s, pipe.events,
                     frames_t, _odom_at(pipe, frames_t))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return write_outputs(pipe, smap, ctx, out)


def read_reference(path: str | Path, gfs_offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth from a TUM file or a CARMEN gfs log (its FLASER laser poses): times (s), poses
    (N, 3). A gfs log is stamped with the original log's logger time: ``gfs_offset`` (s, the log's
    median ipc - logger time, ``io.carmen.ipc_minus_logger``) moves it onto the ipc clock."""
    path = Path(path)
    if path.name.endswith((".gfs.log", ".gfs")):
        from mmwave_slam.io.carmen import read_gfs_poses

        t, x, y, yaw = read_gfs_poses(path)
        return t + gfs_offset, np.column_stack([x, y, yaw])
    return tr.read_tum(path)


def write_outputs(pipe: SlamPipeline, smap: SlamMap, ctx: RunContext, out: Path) -> dict:
    """Write every file of the contract (except ``frontend.npz``) for a finished pipeline; returns
    the metrics (also in ``metrics.json``)."""
    poses = pipe.final_poses or {}
    keys, kf_t, kf, kf_odom, mismatch = keyframe_arrays(pipe, poses)
    scans_t, scans = attach_to_keyframes(ctx.scan_t, ctx.scan_odom, kf_t, kf, kf_odom)
    odo_t, odo = _valid(pipe.frontend.frames.t.copy(), pipe.frontend.frames.odom.copy())
    icp_t, icp = icp_trajectory(pipe.frontend.candidates, ctx.config.frontend.icp.fuse_with_wheels)
    written = []
    for name, t, p in (("trajectory", kf_t, kf), ("trajectory_scans", scans_t, scans), ("odometry", odo_t, odo),
                       ("icp_odometry", icp_t, icp), ("ground_truth", ctx.gt_t, ctx.gt)):
        if len(t):
            tr.write_tum(out / f"{name}.tum", t, p)
            written.append(f"{name}.tum")
    if len(kf):
        values = gtsam.Values()
        for k, pose in pipe.backend.graph_poses({k: poses[k] for k in keys}).items():
            values.insert(k, pose2(pose))
        write_g2o(pipe.backend.graph.nonlinear_graph(robust=False), values, out / "graph.g2o")
        write_factor_kinds(pipe, dict(zip(keys, kf_t)), out / FACTORS_NAME)
        smap.on_poses_changed(poses)
        smap.save(out / "map")
        written += ["graph.g2o", FACTORS_NAME, "map.pgm", "map.yaml", "map.png"]
    metrics = run_metrics(pipe, ctx, kf_t, kf)
    metrics["graph_update_failures"] = graph_failures(pipe, mismatch)
    reduced = pipe.backend.reduced
    metrics["graph"] = {"nodes": len(pipe.backend.graph.keys), "factors": len(pipe.backend.graph.factors()),
                        "reduced_graph": dict(reduced.outcomes) if reduced is not None else None}
    metrics["map_redrawn_keyframes"] = smap.redrawn
    metrics["map_draws"] = smap.draws
    if len(ctx.gt_t) and len(kf):
        metrics["accuracy"] = accuracy_metrics(ctx, {"slam_keyframes": (kf_t, kf), "slam_scans": (scans_t, scans),
                                              "wheel_odometry": (odo_t, odo), "icp_odometry": (icp_t, icp)})
        world = ctx.metadata.get("world")
        if world and "slam_keyframes" in metrics["accuracy"] and "error" not in metrics["accuracy"]["slam_keyframes"]:
            metrics["map"] = map_score(smap, ctx, keys, kf_t, kf, world)
    metrics["files"] = written + ["metrics.json", CACHE_NAME]
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=json_default))
    return metrics


def write_factor_kinds(pipe: SlamPipeline, key_t: dict[int, float], path: Path) -> None:
    """The side file of ``graph.g2o`` (g2o has no factor kinds): ``VERTEX key t`` (graph key, time (s)
    of its keyframe; a reduced-graph node's is the keyframe that made it) and ``EDGE i j kind``, one per
    EDGE_SE2 of graph.g2o in the same order (``kind`` in ``backend.graph.KINDS``)."""
    graph = pipe.backend.graph
    reduced = pipe.backend.reduced
    lines = [f"# {FACTORS_NAME}: the factor kind of each EDGE_SE2 of graph.g2o (same order), graph key times (s)"]
    for key in graph.keys:
        kf_key = reduced.node_keyframe[key] if reduced is not None else key
        if kf_key in key_t:
            lines.append(f"VERTEX {key} {key_t[kf_key]:.9f}")
    lines += [f"EDGE {r.keys[0]} {r.keys[1]} {r.kind}" for r in graph.factors() if r.kind != "prior"]
    path.write_text("\n".join(lines) + "\n")


def keyframe_arrays(pipe: SlamPipeline, poses: dict) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray, dict]:
    """Keys, times (s), final poses (map) and odometry poses (odom) of exactly the keys in ``poses``
    (key -> (x, y, yaw)), sorted by key. Time and odometry come from the key's keyframe update, else
    from the keyframe selector (a keyframe whose update was lost after its graph update); keys with
    neither are left out. The last dict counts the mismatches (lists of keys)."""
    by_key = {u.key: u.keyframe for u in pipe.updates}
    selected = pipe.backend.selector.keyframes      # keyframe key = index (rebuilt from its row when read)
    keys, no_update, unknown = [], [], []
    for key in sorted(poses):
        if key in by_key:
            keys.append(key)
        elif 0 <= key < len(selected):
            keys.append(key)
            no_update.append(key)
        else:
            unknown.append(key)
    frames = [by_key[k] if k in by_key else selected[k] for k in keys]
    kf_t = np.array([f.t for f in frames], dtype=np.float64)
    kf = np.array([poses[k] for k in keys], dtype=np.float64).reshape(-1, 3)
    kf_odom = np.array([f.odom for f in frames], dtype=np.float64).reshape(-1, 3)
    mismatch = {"keys_without_update": no_update, "keys_without_keyframe": unknown,
                "updates_without_pose": sorted(k for k in by_key if k not in poses)}
    return keys, kf_t, kf, kf_odom, mismatch


def attach_to_keyframes(t, odom, kf_t, kf, kf_odom) -> tuple[np.ndarray, np.ndarray]:
    """Poses (map) at times ``t`` (s): the keyframe nearest in time moved by the odometry between its
    odometry pose and ``odom`` (N, 3, odom frame; rows with NaN are left out)."""
    t, odom = _valid(np.asarray(t, dtype=np.float64), np.asarray(odom, dtype=np.float64).reshape(-1, 3))
    if len(kf_t) == 0 or len(t) == 0:
        return np.zeros(0), np.zeros((0, 3))
    k = match_nearest(t, kf_t, np.inf)
    rel = relative_pose(kf_odom[k], odom)
    return t, tr.compose(kf[k], rel)


def icp_trajectory(candidates, fused_poses: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """ICP odometry without loops: the steps the frontend's ICP odometry moved by (wheel-fused when
    ``fused_poses``, ``frontend.icp.fuse_with_wheels``; wheels where ICP failed) chained from the
    first candidate's odometry pose. Times (s), poses (N, 3)."""
    if not candidates:
        return np.zeros(0), np.zeros((0, 3))
    poses = [np.asarray(candidates[0].odom, dtype=np.float64)]
    for cand in candidates[1:]:
        step = applied_step(cand.icp, fused_poses) if cand.icp is not None else cand.wheel_delta
        poses.append(compose(poses[-1], step))
    return np.array([c.t for c in candidates]), np.array(poses)


# --- internals ---------------------------------------------------------------------------------

def _scan_sensor(log: Log) -> str | None:
    """The sensor whose events are the 'input scans' of trajectory_scans.tum: the laser (or first
    radar) of a CARMEN log, one per laser line; None for other logs (merged frames are the scans)."""
    if log.format != "carmen" or log.robot is None:
        return None
    if log.robot.radars:
        return log.robot.radars[0].name
    return log.robot.lasers[0].name if log.robot.lasers else None


def _odom_at(pipe: SlamPipeline, t: np.ndarray) -> np.ndarray:
    out = np.full((len(t), 3), np.nan)
    for i, ti in enumerate(t):
        try:
            out[i] = pipe.frontend.odometry.pose(float(ti))
        except ValueError:
            pass
    return out


def _valid(t: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = p.reshape(-1, 3)
    ok = np.isfinite(p).all(axis=1) & np.isfinite(t)
    return t[ok], p[ok]


def _bar(total: int, progress: bool):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="ev", desc="slam", mininterval=1.0)


__all__ = ["run_log", "write_outputs", "keyframe_arrays", "read_reference", "attach_to_keyframes", "icp_trajectory",
           "RunContext", "LogError"]
