"""The frontend half of the SLAM pipeline: time-ordered events -> keyframe candidates.

Per event: wheel speeds (or log odometry poses) feed the odometry; radar frames go to the
:class:`~mmwave_slam.frontend.merge.Merger`; a laser scan (CARMEN, lidar) is one merged frame by
itself. Each merged frame gets Doppler moving-point removal (radar points only), the optional
filter/upsampler, then joins the :class:`~mmwave_slam.frontend.merge.Accumulator`; every
accumulated scan is registered by ICP odometry and becomes a :class:`Candidate`. The odometry
increment of each candidate passes through the online wheel calibration
(:class:`~mmwave_slam.backend.calibration.WheelCalibration`, fed by the ICP steps and the Doppler
solves) before it is the ICP prior and the graph's wheel step.
Every frame and event that cannot be used is counted in :attr:`FrontendChain.drops` by reason.
Times in s, poses (x m, y m, yaw rad) in ``odom``.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import replace
from typing import Callable

import numpy as np

from mmwave_slam.backend.calibration import WheelCalibration
from mmwave_slam.backend.candidates import Candidate, FrameRecord, FrameTable, PoseOdometry, PoseOdometryConfig, laser_to_scan
from mmwave_slam.backend.config import KinematicsConfig
from mmwave_slam.backend.doppler_scale import DopplerSpeed, speed_given_yaw_rate
from mmwave_slam.backend.kinematics import WheelOdometry, increment_covariance
from mmwave_slam.configs.robot import Robot
from mmwave_slam.frontend.config import FrontendConfig
from mmwave_slam.frontend.doppler import ScanEgoMotion, flag_moving, radar_resolutions, scan_directions
from mmwave_slam.frontend.icp import IcpOdometry
from mmwave_slam.frontend.merge import Accumulator, Merger
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.frontend.upsample import upsample
from mmwave_slam.io.events import Event, GroundTruthPose, LaserScan, OdometryPose, RadarFrame, WheelSpeeds

#: Stages timed per merged frame (ms); the backend adds "graph" and "loop".
FRONTEND_STAGES = ("merge", "doppler", "upsample", "icp")


class FrontendChain:
    """Events -> :class:`Candidate` list (see the module docstring).

    The odometry source is the wheel encoders when the robot has them, else the log's odometry
    poses. ``rng`` drives the Doppler RANSAC and the upsampler's noise.
    """

    def __init__(self, robot: Robot, config: FrontendConfig, kinematics: KinematicsConfig,
                 pose_odometry: PoseOdometryConfig, rng: np.random.Generator):
        self.robot, self.config, self.rng = robot, config, rng
        self.source = "wheels" if robot.encoders is not None else "poses"
        self.odometry = (WheelOdometry.from_robot(robot, kinematics) if self.source == "wheels"
                         else PoseOdometry(pose_odometry))
        self.merger = Merger(robot, config.merge, self.odometry) if robot.radars else None
        self.accumulator = Accumulator(config.merge.accumulate, self.odometry)
        self.icp = IcpOdometry(config.icp)
        self.calibration = WheelCalibration(kinematics.calibration)
        self.lasers = {s.name: (s.mount.matrix(), s.range_window) for s in robot.lasers}
        self.resolutions = radar_resolutions(robot, config.doppler) if robot.radars else np.zeros(0)
        self.ego_motion = ScanEgoMotion(robot, config.doppler, self.resolutions) if robot.radars else None
        self.levers = self.ego_motion.levers if self.ego_motion is not None else np.zeros((0, 3))   # (R, 3) m
        sigma = kinematics.calibration.doppler_elevation_sigma
        self.doppler_speed = DopplerSpeed(robot, sigma) if robot.radars and sigma > 0 else None
        self.candidates: list[Candidate] = []
        self.frames = FrameTable(FRONTEND_STAGES)
        self.counts: Counter = Counter()      # events used, Doppler outcomes, upsampler totals
        self.drops: Counter = Counter()       # events / frames / candidates not used, by reason
        self._merge_ms = 0.0
        self._frames_in_candidate: list[int] = []
        #: called with each new merged frame's row before that frame can close a candidate (its ICP):
        #: the SLAM pipeline runs the previous keyframe's deferred graph work there
        self.on_frame: Callable[[int], None] | None = None
        self._warm_up(sigma)

    # --- events ------------------------------------------------------------------------------

    def process(self, event: Event) -> list[Candidate]:
        """Consume one event; returns the candidates it completed (usually none)."""
        start = time.perf_counter()
        scans: list[MergedScan] = []
        if isinstance(event, WheelSpeeds) or isinstance(event, OdometryPose):
            wanted = WheelSpeeds if self.source == "wheels" else OdometryPose
            if isinstance(event, wanted):
                self.counts["odometry_messages"] += int(self.odometry.add(event))
            else:
                self.counts[f"unused_{type(event).__name__}"] += 1
        elif isinstance(event, RadarFrame):
            if self.merger is None:
                self.drops["radar_frame_robot_has_no_radar"] += 1
            else:
                scans = self.merger.add(event)
        elif isinstance(event, LaserScan):
            if event.sensor not in self.lasers or self.robot.radars:
                self.drops["laser_scan_not_used"] += 1   # unknown laser, or it only fed the radars
            else:
                mount, window = self.lasers[event.sensor]
                scans = [laser_to_scan(event, mount, window)]
        elif isinstance(event, GroundTruthPose):
            self.counts["ground_truth_ignored"] += 1
        else:
            self.drops[f"unknown_event_{type(event).__name__}"] += 1
        if self.merger is not None and not isinstance(event, RadarFrame):
            scans += self.merger.advance(event.t)
        self._merge_ms += (time.perf_counter() - start) * 1e3
        return self._frames(scans)

    def finish(self) -> list[Candidate]:
        """End of data: close the open merge period and the open accumulation."""
        out = self._frames(self.merger.flush() if self.merger is not None else [])
        last = self.accumulator.flush()
        if last is not None:
            out += self._candidate(last, len(self.frames) - 1 if len(self.frames) else None)
        return out

    def dropped(self) -> dict[str, int]:
        """Every drop counter of the chain and the stages it drives, by reason (zeros omitted)."""
        out = Counter(self.drops)
        for reason, n in self.odometry.dropped.items():
            out[f"odometry_{reason}"] += n
        if self.merger is not None:
            for reason, n in self.merger.stats.frames_dropped.items():
                out[f"radar_frame_{reason}"] += n
            for reason, n in self.merger.stats.points_dropped.items():
                out[f"radar_point_{reason}"] += n
        out["merged_scan_no_odometry"] += self.accumulator.dropped
        return {k: int(v) for k, v in sorted(out.items()) if v}

    # --- internals ---------------------------------------------------------------------------

    def _frames(self, scans: list[MergedScan]) -> list[Candidate]:
        out: list[Candidate] = []
        for scan in scans:
            lat = {s: 0.0 for s in FRONTEND_STAGES}
            lat["merge"], self._merge_ms = self._merge_ms, 0.0
            t0 = time.perf_counter()
            scan = self._doppler(scan)
            t1 = time.perf_counter()
            scan, stats = upsample(scan, self.config.upsample, self.rng)
            self.counts["upsample_synthetic_points"] += stats.synthetic
            self.counts["upsample_outliers"] += stats.outliers
            t2 = time.perf_counter()
            lat["doppler"], lat["upsample"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3
            try:
                odom = self.odometry.pose(scan.t)
            except ValueError:
                odom = None
            row = self.frames.append(FrameRecord(scan.t, odom, len(self.candidates), lat))
            if self.on_frame is not None:
                self.on_frame(row)
            closed = self.accumulator.add(scan)
            if closed is not None:
                out += self._candidate(closed, row)
        return out

    def _doppler(self, scan: MergedScan) -> MergedScan:
        if not self.config.doppler.enabled or len(scan) == 0 or (scan.radar < 0).any():
            return scan
        wheel = self._wheel_rates(scan.t)
        prediction = wheel[0] if wheel is not None and self.config.doppler.wheel_prediction else None
        dirs = scan_directions(scan)
        fit = self.ego_motion(scan, self.rng, prediction, dirs)
        self.counts["doppler_ok" if fit.ok else "doppler_refused"] += 1
        self.counts["doppler_wheel_seeded"] += int(fit.predicted)   # the rest of the solves ran RANSAC
        self._calibrate_with_doppler(scan, fit, wheel, dirs)
        if not fit.ok:
            return scan
        self.counts["doppler_moving_points"] += int(fit.moving.sum())
        return flag_moving(scan, fit)

    def _warm_up(self, sigma: float) -> None:
        """Run the wheel covariance, the Doppler solve and the speed once on synthetic data (throwaway
        generator and elevation prior, no state touched), so that their compiled kernels
        (``mmwave_slam.jit``) are loaded now and not on the first merged frame (~0.3 s once per
        process, most of it numba's own start-up)."""
        if self.source == "wheels":
            cfg = self.odometry.config
            increment_covariance([0.01], [1.0], [1.0], self.odometry.wheel_radius, self.odometry.wheel_base,
                                 cfg.wheel_rate_noise_density, cfg.wheel_slip_variance, cfg.integrator)
        if self.ego_motion is None or not self.config.doppler.enabled:
            return
        n = 4 * len(self.levers)
        az, radar = np.linspace(-1.0, 1.0, n), np.arange(n) % len(self.levers)
        origin = self.levers[radar]
        scan = MergedScan(0.0, origin + np.column_stack([np.cos(az), np.sin(az), np.zeros(n)]), origin, radar,
                          -0.5 * np.cos(az), np.zeros(n))
        dirs = scan_directions(scan)
        fit = self.ego_motion(scan, np.random.default_rng(0), np.array([0.5, 0.0]), dirs)
        if self.doppler_speed is not None:
            fake = replace(fit, params=np.array([0.5, 0.0]), covariance=np.eye(2), inliers=np.ones(n, dtype=bool))
            DopplerSpeed(self.robot, sigma).speed(scan, fake, None, dirs)

    def _wheel_rates(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Raw odometry (v m/s, w rad/s) over the merge period ending at ``t`` and its 2 x 2 covariance;
        None when the odometry does not cover the period."""
        period = self.config.merge.period
        try:
            inc, inc_cov = self.odometry.increment_with_covariance(t - period, t)
        except ValueError:
            return None
        dx, dy, dyaw = inc.tolist()
        sign = 1.0 if dx > 0 else -1.0 if dx < 0 else dx        # numpy.sign: 0 at 0, NaN for NaN
        (c00, _, c02), _, (c20, _, c22) = inc_cov.tolist()
        wheel = np.array([math.hypot(dx, dy) * sign / period, dyaw / period])
        return wheel, np.array([[c00, c02], [c20, c22]]) / period ** 2

    def _calibrate_with_doppler(self, scan: MergedScan, fit, wheel_rates, dirs: np.ndarray) -> None:
        """Feed the Doppler (v, w) of the merge period ending at ``scan.t`` and the raw wheel (v, w) over
        the same period (``wheel_rates``, from :meth:`_wheel_rates`) to the wheel calibration; the Doppler
        speed is the elevation-corrected one (backend/doppler_scale.py) when the calibration will use it
        as a forward-speed sample. A refused joint solve (one radar: yaw rate unobservable) gives a
        speed-only sample with w = the wheels'. ``dirs``: the scan's unit directions."""
        cal = self.calibration.config
        wants_speed = cal.enabled and cal.doppler_translation
        if not fit.ok and not (wants_speed and cal.doppler_speed_only):
            return
        if wheel_rates is None:
            return
        wheel, wheel_cov = wheel_rates
        moving = wants_speed and abs(wheel[0]) >= cal.min_speed
        yaw_rate = None
        if not fit.ok:
            if not moving:
                return
            yaw_rate = float(wheel[1])
            fit = speed_given_yaw_rate(scan, self.levers, self.resolutions, yaw_rate, float(wheel_cov[1, 1]),
                                       self.config.doppler, self.rng,
                                       wheel[:1] if self.config.doppler.wheel_prediction else None, dirs)
            self.counts["doppler_speed_only_ok" if fit.ok else "doppler_speed_only_refused"] += 1
            self.counts["doppler_speed_only_wheel_seeded"] += int(fit.predicted)
            if not fit.ok:
                return
        params = fit.params if yaw_rate is None else np.array([fit.params[0], yaw_rate])
        cov = fit.covariance[:2, :2] if yaw_rate is None else np.diag([fit.covariance[0, 0], wheel_cov[1, 1]])
        if self.doppler_speed is not None and moving:
            speed = self.doppler_speed.speed(scan, fit, yaw_rate, dirs)
            params = params if speed is None else speed
        self.calibration.update_velocity(wheel, wheel_cov, params[:2], cov, scan.t, yaw=yaw_rate is None)

    def _candidate(self, scan: MergedScan, frame: int | None) -> list[Candidate]:
        try:
            odom = self.odometry.pose(scan.t)
            prev = self.candidates[-1] if self.candidates else None
            raw, raw_cov = (self.odometry.increment_with_covariance(prev.t, scan.t) if prev is not None
                            else (np.zeros(3), np.zeros((3, 3))))
        except ValueError:
            self.drops["candidate_no_odometry"] += 1
            return []
        kt, vt, _, _ = self.calibration.scales()
        delta, cov = self.calibration.apply(raw, raw_cov)   # ICP prior and graph wheel factor
        start = time.perf_counter()
        step = self.icp.register(scan, delta, cov)
        self.calibration.update(raw, raw_cov, step, scan.t)
        if frame is not None:
            self.frames.add_ms(frame, "icp", (time.perf_counter() - start) * 1e3)
        if step is not None:
            self.counts[f"icp_{'accepted' if step.ok else step.reason}"] += 1
        cand = Candidate(len(self.candidates), scan.t, odom, scan,
                         None if prev is None else delta, None if prev is None else cov, step,
                         None if prev is None else (float(kt), float(vt)))
        self.candidates.append(cand)
        return [cand]
