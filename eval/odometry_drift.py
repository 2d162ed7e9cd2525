"""Frontend measurements on simulated runs: odometry drift (wheels vs ICP + wheel prior), the
deskew benefit of the merger (also with the radar stamps shifted), the ICP's whole-turn yaw error with
deskew off / by wheels / by the true poses, and per-stage time per merged frame.

``python -m mmwave_slam.eval.odometry_drift --world thesis_corridor --robot thesis_3radar`` prints
the numbers quoted in docs/frontend.md. Poses (x m, y m, yaw rad) in the map frame of the world.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from mmwave_slam.backend.kinematics import WheelOdometry
from mmwave_slam.frontend.geometry import wrap_angle
from mmwave_slam.configs import ConfigError
from mmwave_slam.configs.robot import Robot
from mmwave_slam.frontend.config import FrontendConfig
from mmwave_slam.frontend.geometry import relative_pose, se2, se2_pose, transform_xy
from mmwave_slam.frontend.icp import IcpOdometry
from mmwave_slam.frontend.merge import Accumulator, Merger
from mmwave_slam.io.events import GroundTruthPose, RadarFrame


@dataclass
class Drift:
    """Error of one estimated trajectory against ground truth, both starting at the same pose."""

    path_length: float        # m travelled (ground truth)
    final_error: float        # m, position error at the end
    drift_per_metre: float    # final_error / path_length
    max_error: float          # m, largest position error along the way
    final_heading_error: float  # rad, |yaw error| at the end


@dataclass
class OdometryReport:
    duration: float
    keyframes: int
    merged_scans: int
    wheel: Drift
    icp: Drift
    icp_counts: dict
    merge_stats: str
    merge_ms: tuple[float, float]       # p50, p99 per merged frame
    icp_ms: tuple[float, float]         # p50, p99 per keyframe registration
    icp_ms_per_merged: float            # ICP time / merged frames


def ground_truth_at(run, t: np.ndarray) -> np.ndarray:
    """Ground-truth poses (N,3) at times ``t`` (s), linearly interpolated (yaw unwrapped)."""
    gt = np.array([(e.t, e.x, e.y, e.yaw) for e in run.of_type(GroundTruthPose)])
    yaw = np.unwrap(gt[:, 3])
    return np.column_stack([np.interp(t, gt[:, 0], gt[:, 1]), np.interp(t, gt[:, 0], gt[:, 2]),
                            np.interp(t, gt[:, 0], yaw)])


def drift(estimate: np.ndarray, truth: np.ndarray) -> Drift:
    """Drift of ``estimate`` (N,3, any start frame) after anchoring its first pose on ``truth``'s."""
    anchor = se2(truth[0]) @ np.linalg.inv(se2(estimate[0]))
    est = np.array([se2_pose(anchor @ se2(p)) for p in estimate])
    err = np.hypot(*(est[:, :2] - truth[:, :2]).T)
    length = float(np.sum(np.hypot(*np.diff(truth[:, :2], axis=0).T)))
    return Drift(length, float(err[-1]), float(err[-1] / max(length, 1e-9)), float(err.max()),
                 float(abs(wrap_angle(est[-1, 2] - truth[-1, 2]))))


def _percentiles(ms: list[float]) -> tuple[float, float]:
    if not ms:
        return (float("nan"), float("nan"))
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


class TruePoses:
    """Pose source for the merger and accumulator that answers with the ground truth (deskew and
    keyframe joining by the true motion) and passes every wheel message on to ``odometry``."""

    def __init__(self, run, odometry: WheelOdometry):
        self.run, self.odometry = run, odometry

    def add(self, msg) -> bool:
        return self.odometry.add(msg)

    def pose(self, t: float) -> np.ndarray:
        return ground_truth_at(self.run, np.array([t]))[0]


def odometry_drift(run, robot: Robot, config: FrontendConfig, backend_config=None, true_merge_poses: bool = False,
                   steps: list | None = None) -> OdometryReport:
    """Run merge -> accumulate -> ICP over a simulated run; drift of wheels and of ICP + wheel prior.
    ``true_merge_poses``: the merger and accumulator use :class:`TruePoses` (an oracle; the ICP prior
    stays the wheels'). ``steps``, when given, gets one ``(t1 s, wheel increment, IcpStep)`` per step."""
    from mmwave_slam.backend.config import load_backend_config

    kin = (backend_config or load_backend_config()).kinematics
    odo = WheelOdometry.from_robot(robot, kin)
    poses = TruePoses(run, odo) if true_merge_poses else odo
    merger = Merger(robot, config.merge, poses)
    acc = Accumulator(config.merge.accumulate, poses)
    icp = IcpOdometry(config.icp)
    merge_ms, icp_ms = [], []
    times, wheel_poses, icp_poses = [], [], []
    n_merged = 0
    events = iter(run.events)
    scans = merger.process(events)
    while True:
        t0 = time.perf_counter()
        scan = next(scans, None)
        if scan is None:
            break
        merge_ms.append((time.perf_counter() - t0) * 1e3)
        n_merged += 1
        key = acc.add(scan)
        if key is None:
            continue
        t1 = time.perf_counter()
        if icp.t is None:
            icp.register(key, np.zeros(3), np.zeros((3, 3)))
        else:
            wd, wc = odo.increment_with_covariance(icp.t, key.t)
            step = icp.register(key, wd, wc)
            if steps is not None:
                steps.append((key.t, wd, step))
        icp_ms.append((time.perf_counter() - t1) * 1e3)
        times.append(key.t)
        wheel_poses.append(odo.pose(key.t))
        icp_poses.append(icp.pose.copy())
    truth = ground_truth_at(run, np.array(times))
    return OdometryReport(run.duration_s, len(times), n_merged, drift(np.array(wheel_poses), truth),
                          drift(np.array(icp_poses), truth), dict(icp.counts), merger.stats.summary(),
                          _percentiles(merge_ms), _percentiles(icp_ms),
                          float(np.sum(icp_ms) / max(n_merged, 1)))


def shift_radar_stamps(events, shift_s: float) -> list:
    """``events`` (time-ordered) with every radar frame restamped ``shift_s`` s later, re-sorted: what
    the merge sees if the stamps were off the frames' sampling times by ``-shift_s``."""
    if shift_s == 0.0:
        return list(events)
    return sorted((replace(e, t=e.t + shift_s) if isinstance(e, RadarFrame) else e for e in events),
                  key=lambda e: e.t)


def deskew_benefit(run, world, robot: Robot, config: FrontendConfig, min_yaw_rate: float,
                   backend_config=None, stamp_shift: float = 0.0) -> dict[str, float]:
    """Point-to-wall distance (m) of merged points with and without deskew, over the merged scans
    taken while the true yaw rate exceeds ``min_yaw_rate`` (rad/s); each scan is placed with the true
    pose at its stamp. Points > 0.5 m from any wall (people, ghosts, clutter) are left out of the mean
    and counted. ``stamp_shift`` (s) restamps the radar frames first (:func:`shift_radar_stamps`)."""
    from mmwave_slam.backend.config import load_backend_config

    kin = (backend_config or load_backend_config()).kinematics
    events = shift_radar_stamps(run.events, stamp_shift)
    out: dict[str, float] = {}
    for deskew in (False, True):
        cfg = config.merge.model_copy(update={"deskew": deskew})
        scans = list(Merger(robot, cfg, WheelOdometry.from_robot(robot, kin)).process(events))
        t = np.array([s.t for s in scans])
        truth = ground_truth_at(run, t)
        rate = np.abs(np.gradient(truth[:, 2], t))
        dists = []
        for scan, pose, w in zip(scans, truth, rate):
            if w >= min_yaw_rate and len(scan):
                dists.append(world.clearance(transform_xy(se2(pose), scan.points)[:, :2]))
        d = np.concatenate(dists) if dists else np.zeros(0)
        near = d[d <= 0.5]
        key = "deskew" if deskew else "raw"
        out[f"{key}_mean"] = float(near.mean()) if len(near) else float("nan")
        out[f"{key}_median"] = float(np.median(near)) if len(near) else float("nan")
        out[f"{key}_far_share"] = float(1 - len(near) / max(len(d), 1))
        out["points"] = float(len(d))
        out["scans"] = float(len(dists))
    return out


def icp_turns(run, robot: Robot, config: FrontendConfig, mode: str) -> dict:
    """:func:`~mmwave_slam.eval.scale_check.turn_report` of the ICP steps (yaw summed over whole turns vs
    the truth) with the merge's motion compensation ``mode``: ``off`` (no deskew), ``wheels`` (the
    configured deskew by wheel odometry) or ``truth`` (:class:`TruePoses`); plus ``step_error_mean``
    (rad, > 0: ICP turned more), the mean ICP-minus-true yaw of the accepted steps turning >= 0.02 rad."""
    from mmwave_slam.eval.scale_check import StepTable, turn_report

    if mode not in ("off", "wheels", "truth"):
        raise ValueError(f"mode must be off, wheels or truth, got {mode!r}")
    cfg = config.model_copy(update={"merge": config.merge.model_copy(update={"deskew": mode != "off"})})
    rows: list = []
    odometry_drift(run, robot, cfg, true_merge_poses=mode == "truth", steps=rows)
    t = np.array([r[0] for r in rows])
    t0 = np.array([r[2].t0 for r in rows])
    truth = relative_pose(ground_truth_at(run, t0), ground_truth_at(run, t))
    tab = StepTable(t, np.array([r[1] for r in rows]), truth, np.array([r[2].delta for r in rows]),
                    np.array([r[2].covariance[2, 2] for r in rows]), np.array([r[2].ok for r in rows]))
    turning = tab.ok & (np.abs(tab.wheel[:, 2]) >= 0.02)
    step_err = (tab.icp[turning, 2] - tab.truth[turning, 2]) * np.sign(tab.wheel[turning, 2])
    return turn_report(tab) | {"step_error_mean": float(step_err.mean()) if turning.any() else float("nan"),
                               "turning_steps": int(turning.sum())}


def main(argv: list[str] | None = None) -> int:
    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.frontend.config import load_frontend_config
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    p = argparse.ArgumentParser(prog="python -m mmwave_slam.eval.odometry_drift", description=__doc__)
    p.add_argument("--world", default="thesis_corridor")
    p.add_argument("--robot", default="thesis_3radar")
    p.add_argument("--route", default="corridor")
    p.add_argument("--duration", type=float, default=130.0, help="s simulated")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--config", default=None, help="slam.yaml (default configs/slam.yaml)")
    p.add_argument("--deskew-yaw-rate", type=float, default=0.3,
                   help="rad/s: merged scans turning at least this fast enter the deskew measurement")
    p.add_argument("--stamp-shifts", default="",
                   help="comma-separated s: also measure deskew with the radar stamps shifted by each")
    p.add_argument("--turns", action="store_true",
                   help="also the ICP's whole-turn yaw error with deskew off / by wheels / by the true poses")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        robot, world = load_robot(args.robot), load_world(args.world)
        config = load_frontend_config(args.config)
        run = simulate(world, robot, args.duration, seed=args.seed, route=args.route)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report = odometry_drift(run, robot, config)
    desk = deskew_benefit(run, world, robot, config, args.deskew_yaw_rate)
    try:
        shifts = [float(x) for x in args.stamp_shifts.split(",") if x.strip()]
    except ValueError:
        print(f"error: --stamp-shifts wants numbers, got {args.stamp_shifts!r}", file=sys.stderr)
        return 2
    shifted = {x: deskew_benefit(run, world, robot, config, args.deskew_yaw_rate, stamp_shift=x)["deskew_mean"]
               for x in shifts}
    turns = {m: icp_turns(run, robot, config, m) for m in ("off", "wheels", "truth")} if args.turns else {}
    if args.json:
        print(json.dumps({"odometry": asdict(report), "deskew": desk, "turns": turns,
                          "deskew_mean_by_stamp_shift": {str(k): v for k, v in shifted.items()}}, indent=2))
        return 0
    print(f"{args.world} / {args.robot} / route {args.route}, {args.duration:.0f} s, seed {args.seed}: "
          f"{report.merged_scans} merged scans, {report.keyframes} keyframes")
    for name, d in (("wheel dead reckoning", report.wheel), ("ICP + wheel prior", report.icp)):
        print(f"  {name:22s} drift {100 * d.drift_per_metre:6.2f} % of {d.path_length:.1f} m "
              f"(final {d.final_error:.3f} m, max {d.max_error:.3f} m), final heading error "
              f"{np.degrees(d.final_heading_error):.2f} deg")
    print(f"  ICP steps {report.icp_counts}")
    print(f"  merge {report.merge_ms[0]:.2f} / {report.merge_ms[1]:.2f} ms p50/p99 per merged frame; "
          f"ICP {report.icp_ms[0]:.2f} / {report.icp_ms[1]:.2f} ms p50/p99 per keyframe "
          f"({report.icp_ms_per_merged:.2f} ms per merged frame)")
    print(f"  deskew (scans turning >= {args.deskew_yaw_rate} rad/s: {desk['scans']:.0f}, "
          f"{desk['points']:.0f} points): point-to-wall mean {desk['raw_mean'] * 100:.1f} -> "
          f"{desk['deskew_mean'] * 100:.1f} cm, median {desk['raw_median'] * 100:.1f} -> "
          f"{desk['deskew_median'] * 100:.1f} cm")
    for x, m in shifted.items():
        print(f"  deskew with radar stamps shifted {x * 1e3:+.0f} ms: point-to-wall mean {m * 100:.2f} cm")
    for m, rep in turns.items():
        print(f"  ICP whole-turn yaw error, deskew {m:6s}: {rep['count']} turns, mean {rep['error_mean']:+.4f} rad, "
              f"rms {rep['error_rms']:.4f} rad (> 0: the ICP turned more); per turning step "
              f"({rep['turning_steps']}) mean {rep['step_error_mean']:+.4f} rad")
    print(f"  merge: {report.merge_stats}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
