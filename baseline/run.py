"""Run the particle-filter baseline over a log and write the output contract of ``run``.

Input: a CARMEN log (LaserScan + OdometryPose events; beams of the robot's laser) or a bag /
simulated run with radar frames and wheel speeds (merged by :class:`frontend.merge.Merger`, beams
as pointcloud_to_laserscan, wheel dead reckoning). Particles start at the first odometry pose, so
``map`` and ``odom`` coincide at the start. Output in ``out``: ``trajectory.tum`` (best particle at
its updates), ``odometry.tum`` (the odometry at every scan), ``ground_truth.tum`` (when the log or
``ground_truth`` gives it), ``map.pgm/.yaml/.png`` (best particle's map), ``metrics.json``.
"""

from __future__ import annotations

import json
import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from mmwave_slam.baseline import beams as beams_mod
from mmwave_slam.baseline.config import BaselineConfig
from mmwave_slam.baseline.particle_filter import ParticleFilter
from mmwave_slam.configs.robot import Robot
from mmwave_slam.eval import trajectory as traj
from mmwave_slam.io.events import GroundTruthPose, LaserScan, OdometryPose, RadarFrame, WheelSpeeds
from mmwave_slam.io.logs import Log, LogError
from mmwave_slam.mapping.config import ExportConfig
from mmwave_slam.mapping.grid import FREE, OCCUPIED, UNKNOWN
from mmwave_slam.mapping.map_io import save_map

LATENCY_PERCENTILES = (50, 95, 99)


@dataclass(frozen=True, eq=False)
class Scan:
    """One filter input: beams and the odometry pose (x, y, yaw in odom) at their time."""

    beams: beams_mod.Beams
    odom: np.ndarray


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB; Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def laser_scans(log: Log, robot: Robot, dropped: dict[str, int],
                slam_config: str | Path | None = None) -> Iterator[Scan]:
    """Scans of a laser log with the odometry at each scan time: the log's odometry poses
    (interpolated), else wheel dead reckoning from its wheel speeds."""
    odo = [e for e in log.events((OdometryPose,))]     # a first pass over the odometry topics only
    wheels = [e for e in log.events((WheelSpeeds,))] if len(odo) < 2 else []
    if len(odo) < 2 and len(wheels) < 2:
        raise LogError(f"{log.path}: needs odometry poses or wheel speeds for the baseline")
    if len(odo) >= 2:
        t_odo = np.array([e.t for e in odo])
        p_odo = np.array([(e.x, e.y, e.yaw) for e in odo])
    else:
        from mmwave_slam.backend.config import load_backend_config
        from mmwave_slam.backend.kinematics import WheelOdometry

        wheel_odo = WheelOdometry.from_robot(robot, load_backend_config(slam_config).kinematics)
        for w in wheels:
            wheel_odo.add(w)
    mounts = {s.name: (s.mount.x, s.mount.y, s.mount.yaw) for s in robot.lasers}
    for e in log.events((LaserScan,)):   # then the scans, streamed
        if e.sensor not in mounts:
            dropped["unknown_sensor"] = dropped.get("unknown_sensor", 0) + 1
            continue
        if len(odo) >= 2:
            pose, gap = traj.interpolate_poses(t_odo, p_odo, [e.t])
            ok, pose = bool(np.isfinite(gap[0])), pose[0]
        else:
            try:
                pose, ok = wheel_odo.pose(e.t), True
            except ValueError:
                ok = False
        if not ok:
            dropped["no_odometry"] = dropped.get("no_odometry", 0) + 1
            continue
        yield Scan(beams_mod.from_laser(e, mounts[e.sensor]), pose)


def radar_scans(log: Log, robot: Robot, config: BaselineConfig, dropped: dict[str, int],
                slam_config: str | Path | None = None) -> Iterator[Scan]:
    """Merged radar scans (frontend merger, deskewed by wheel odometry) as beams."""
    from mmwave_slam.backend.config import load_backend_config
    from mmwave_slam.backend.kinematics import WheelOdometry
    from mmwave_slam.frontend.config import load_frontend_config
    from mmwave_slam.frontend.merge import Merger

    odometry = WheelOdometry.from_robot(robot, load_backend_config(slam_config).kinematics)
    merger = Merger(robot, load_frontend_config(slam_config).merge, odometry)
    skip_moving = True
    for merged in merger.process(log.events()):
        try:
            pose = odometry.pose(merged.t)
        except ValueError:
            dropped["no_odometry"] = dropped.get("no_odometry", 0) + 1
            continue
        yield Scan(beams_mod.from_merged(merged, config.beams, skip_moving), pose)


def _ground_truth(log: Log, ground_truth: str | Path | None) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, poses) of the log's GroundTruthPose events, or of a TUM file / gfs log given."""
    if ground_truth is not None:
        path = Path(ground_truth)
        if path.suffix == ".tum":
            return traj.read_tum(path)
        from mmwave_slam.io import carmen

        t, x, y, th = carmen.read_gfs_poses(path)
        return t + float(log.metadata.get("ipc_minus_logger_s", 0.0)), np.column_stack([x, y, th])
    gt = list(log.events((GroundTruthPose,)))
    if not gt:
        return None
    return np.array([e.t for e in gt]), np.array([(e.x, e.y, e.yaw) for e in gt])


def uses_laser(log: Log) -> bool:
    """Whether the baseline maps this log with its laser scans (else with its merged radar scans)."""
    return bool(log.robot is not None and log.robot.lasers) and log.has_events(LaserScan)


def gmapping_labels(occupancy: np.ndarray, occ_thresh: float) -> np.ndarray:
    """Trinary labels as slam_gmapping publishes them: occupied when hits / visits > ``occ_thresh``,
    free when visited otherwise, unknown when never visited (NaN)."""
    out = np.full(occupancy.shape, UNKNOWN, dtype=np.int8)
    seen = np.isfinite(occupancy)
    out[seen] = FREE
    out[seen & (occupancy > occ_thresh)] = OCCUPIED
    return out


def _latency(ms: list[float]) -> dict[str, float]:
    if not ms:
        return {f"p{q}": float("nan") for q in LATENCY_PERCENTILES} | {"max": float("nan")}
    a = np.asarray(ms)
    return {f"p{q}": float(np.percentile(a, q)) for q in LATENCY_PERCENTILES} | {"max": float(a.max())}


def run_baseline(log: Log, config: BaselineConfig, out: str | Path, particles: int | None = None,
                 max_scans: int | None = None, ground_truth: str | Path | None = None,
                 progress: bool = True, slam_config: str | Path | None = None, viz=None) -> dict:
    """Filter the whole log (or its first ``max_scans`` scans), write the outputs into ``out`` and
    return the metrics (also in ``metrics.json``). Raises LogError when the log has no usable scans."""
    robot = log.robot
    if robot is None:
        raise LogError(f"{log.path}: no robot given or recorded; pass --robot")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dropped: dict[str, int] = {}
    has_laser = uses_laser(log)
    if has_laser:
        scans = laser_scans(log, robot, dropped, slam_config)
    elif log.has_events(RadarFrame):
        scans = radar_scans(log, robot, config, dropped, slam_config)
    else:
        raise LogError(f"{log.path}: no laser scans or radar frames to map with")
    rng = np.random.default_rng(config.seed)
    pf = ParticleFilter(config, rng, particles, clears_misses=has_laser)
    t_scan, odom = [], []
    wall0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=max_scans, unit="scan", desc=f"baseline {pf.n}p", leave=False)
    for scan in scans:
        if max_scans is not None and len(t_scan) >= max_scans:
            break
        if not t_scan:
            pf.poses[:] = scan.odom
        pf.process(scan.beams.t, scan.odom, scan.beams)
        if viz is not None:  # eval.viz.RerunLogger: particles, best pose, its beams
            viz.particles(scan.beams.t, pf.poses, pf.best(), scan.beams)
        t_scan.append(scan.beams.t)
        odom.append(scan.odom)
        if bar is not None:
            bar.update(1)
            if pf.stats.updates and bar.n % 50 == 0:
                bar.set_postfix(updates=pf.stats.updates, resampled=pf.stats.resamplings)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - wall0
    if not t_scan:
        raise LogError(f"{log.path}: no scan had odometry ({dropped})")
    t_est, est = pf.trajectory()
    traj.write_tum(out / "trajectory.tum", t_est, est)
    traj.write_tum(out / "odometry.tum", np.array(t_scan), np.array(odom))
    occ, origin = pf.occupancy()
    export = ExportConfig()
    if occ.size:
        save_map(gmapping_labels(occ, config.maps.occ_thresh), origin, pf.res, out / "map", export)
    duration = float(t_scan[-1] - t_scan[0])
    st = pf.stats
    metrics: dict = {
        "log": str(log.path), "robot": robot.name, "particles": pf.n, "seed": config.seed,
        "scans": st.scans, "scans_dropped": dropped, "duration_s": duration, "wall_time_s": wall,
        "real_time_factor": duration / wall if wall > 0 else float("nan"),
        "update_latency_ms": _latency(st.latencies_ms), "peak_rss_mb": peak_rss_mb(),
        "updates": st.updates, "resamplings": st.resamplings,
        "matches_accepted": st.matches_accepted, "matches_rejected": st.matches_rejected,
        "map_patches": pf.maps.slots_in_use, "map_storage_mb": pf.maps.nbytes() / 2**20,
        "patch_copies": pf.maps.copies,
        "neff_mean": float(np.mean(st.neff)) if st.neff else float("nan"),
    }
    gt = _ground_truth(log, ground_truth)
    if gt is not None:
        traj.write_tum(out / "ground_truth.tum", *gt)
        for name, (t, p) in {"ate": (t_est, est), "odometry_ate": (np.array(t_scan), np.array(odom))}.items():
            try:
                res = traj.ate(traj.associate(t, p, gt[0], gt[1], config.evaluation.max_dt), "first")
            except traj.TrajectoryError as exc:
                metrics[f"{name}_error"] = str(exc)
                continue
            metrics[f"{name}_rmse_m"] = res.translation.rmse
            metrics[f"{name}_max_m"] = res.translation.max
            metrics[f"{name}_rot_rmse_rad"] = res.rotation.rmse
            metrics[f"{name}_matched"] = res.matched
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float) + "\n")
    return metrics


def summary(metrics: dict) -> list[str]:
    """A one-screen summary of a run's metrics."""
    lat = metrics["update_latency_ms"]
    lines = [f"baseline: {metrics['particles']} particles, {metrics['scans']} scans over {metrics['duration_s']:.1f} s "
             f"of data in {metrics['wall_time_s']:.1f} s wall (real-time factor {metrics['real_time_factor']:.2f})",
             f"updates {metrics['updates']}, resamplings {metrics['resamplings']}, matches accepted "
             f"{metrics['matches_accepted']} / rejected {metrics['matches_rejected']}",
             f"update latency ms: p50 {lat['p50']:.1f}  p95 {lat['p95']:.1f}  p99 {lat['p99']:.1f}  max {lat['max']:.1f}",
             f"peak RSS {metrics['peak_rss_mb']:.0f} MiB; map patches {metrics['map_patches']} "
             f"({metrics['map_storage_mb']:.1f} MiB), copied on write {metrics['patch_copies']}"]
    if metrics["scans_dropped"]:
        lines.append(f"scans dropped: {metrics['scans_dropped']}")
    if "ate_rmse_m" in metrics:
        lines.append(f"ATE RMSE {metrics['ate_rmse_m']:.3f} m (max {metrics['ate_max_m']:.3f} m, "
                     f"{metrics['ate_matched']} poses); odometry {metrics.get('odometry_ate_rmse_m', float('nan')):.3f} m")
    return lines
