"""Merge the radars: per-period merged scans in ``base_link``, deskewed by wheel odometry, and
keyframe scans accumulated from several merged scans.

This replaces the thesis's pointcloud_to_laserscan + laser-merger chain (thesis 4.2.4): no
virtual scanner at the robot centre; every point keeps the position of the radar that saw it.
Times in s, points in m, planar poses (x, y, yaw) from :class:`~mmwave_slam.backend.kinematics.WheelOdometry`
in ``odom``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Iterable, Iterator

import numpy as np

from mmwave_slam.configs.robot import Robot
from mmwave_slam.frontend.config import AccumulateConfig, MergeConfig
from mmwave_slam.frontend.geometry import (DROP_REASONS, RadarGeometry, robot_geometry, stack_geometries,
                                           transform_frames, transform_xy_blocks, warm_kernels)
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.io.events import Event, RadarFrame, WheelSpeeds

if TYPE_CHECKING:  # the odometry is passed in (backend.kinematics.WheelOdometry); no import at run time
    from mmwave_slam.backend.kinematics import WheelOdometry


@dataclass
class MergeStats:
    """What the merger saw and what it dropped (every dropped frame or point is counted)."""

    frames: dict[str, int] = field(default_factory=dict)          # accepted frames per radar
    silent_scans: dict[str, int] = field(default_factory=dict)    # merged scans a radar sent nothing to
    points_in: int = 0
    points_kept: int = 0
    points_dropped: dict[str, int] = field(default_factory=lambda: {r: 0 for r in DROP_REASONS})
    frames_dropped: dict[str, int] = field(default_factory=lambda: {
        "late": 0, "unknown_sensor": 0, "no_odometry": 0})
    scans: int = 0
    empty_scans: int = 0

    def summary(self) -> str:
        """One line for logs."""
        return (f"scans {self.scans} (empty {self.empty_scans}), frames {self.frames}, points "
                f"{self.points_kept}/{self.points_in} kept, dropped points {self.points_dropped}, "
                f"dropped frames {self.frames_dropped}, silent {self.silent_scans}")


class Merger:
    """Radar frames -> one :class:`MergedScan` per merge period.

    Period ``k`` covers ``[t0 + k P, t0 + (k+1) P)`` (``t0`` = first event time, ``P`` =
    ``config.period``) and its scan is stamped at the period's end, the merge time. With
    ``config.deskew`` each frame moves from the wheel-odometry pose at its own time to the pose at
    the merge time; its points' ``origin`` is the radar position at the frame time, expressed in
    ``base_link`` at the merge time (the true start of each ray). A frame older than the open period
    is dropped and counted (``stats.frames_dropped["late"]``); periods with no frames give empty scans.
    """

    def __init__(self, robot: Robot, config: MergeConfig, odometry: WheelOdometry):
        self.config = config
        self.odometry = odometry
        self.geometry: dict[str, RadarGeometry] = robot_geometry(robot)
        # the radars' extrinsics and gates as tables, row = RadarGeometry.index
        self._extrinsics, self._gates = stack_geometries(sorted(self.geometry.values(), key=lambda g: g.index))
        self.stats = MergeStats(frames={n: 0 for n in self.geometry}, silent_scans={n: 0 for n in self.geometry})
        self._start: float | None = None      # start of the open period
        self._pending: list[tuple[RadarFrame, RadarGeometry]] = []
        warm_kernels()

    @property
    def window(self) -> tuple[float, float] | None:
        """The open period ``(start, end)`` in s, or None before the first event."""
        if self._start is None:
            return None
        return self._start, self._start + self.config.period

    def advance(self, t: float) -> list[MergedScan]:
        """Close every period that ends at or before ``t`` (s) and return their scans."""
        if self._start is None:
            self._start = float(t)
            return []
        out = []
        while self._start + self.config.period <= t:
            out.append(self._close(self._start + self.config.period))
            self._start += self.config.period
        return out

    def add(self, frame: RadarFrame) -> list[MergedScan]:
        """Take one frame; returns the scans of the periods its time closed (maybe none)."""
        out = self.advance(frame.t)
        geo = self.geometry.get(frame.sensor)
        if geo is None:
            self.stats.frames_dropped["unknown_sensor"] += 1
        elif not math.isfinite(frame.t) or frame.t < self._start:
            self.stats.frames_dropped["late"] += 1
        else:
            self._pending.append((frame, geo))
        return out

    def flush(self) -> list[MergedScan]:
        """Close the open period (end of data) and return its scan, if it had frames."""
        if self._start is None or not self._pending:
            return []
        scan = self._close(self._start + self.config.period)
        self._start += self.config.period
        return [scan]

    def process(self, events: Iterable[Event]) -> Iterator[MergedScan]:
        """Run over a time-ordered event stream: wheel speeds feed the odometry, radar frames are
        merged; other events only advance the clock. Yields scans as periods close, then flushes."""
        for event in events:
            if isinstance(event, WheelSpeeds):
                self.odometry.add(event)
            if isinstance(event, RadarFrame):
                yield from self.add(event)
            else:
                yield from self.advance(event.t)
        yield from self.flush()

    def _close(self, t_merge: float) -> MergedScan:
        pending, self._pending = self._pending, []
        used, seen, moves = [], set(), []
        pose_m = None
        for frame, geo in pending:
            try:
                if self.config.deskew:
                    pose_m = self.odometry.pose(t_merge) if pose_m is None else pose_m
                    c, s, tx, ty = _relative_motion(pose_m, self.odometry.pose(frame.t))
                else:
                    c, s, tx, ty = 1.0, 0.0, 0.0, 0.0
            except ValueError:
                self.stats.frames_dropped["no_odometry"] += 1
                continue
            self.stats.frames[geo.name] += 1
            seen.add(geo.name)
            used.append((frame, geo))
            moves.append(((c, -s, tx), (s, c, ty), (0.0, 0.0, 1.0)))
        for name in self.geometry:
            if name not in seen:
                self.stats.silent_scans[name] += 1
        self.stats.scans += 1
        if not used:
            self.stats.empty_scans += 1
            return MergedScan.empty(t_merge)
        frames = [f.points for f, _ in used]
        xyz, origin, radar, doppler, snr, counts = transform_frames(
            self._extrinsics, self._gates, [g.index for _, g in used], frames, np.array(moves))
        self.stats.points_in += sum(len(p) for p in frames)
        self.stats.points_kept += len(xyz)
        for reason, n in counts.items():
            self.stats.points_dropped[reason] += n
        self.stats.empty_scans += int(len(xyz) == 0)
        return MergedScan(t_merge, xyz, origin, radar, doppler, snr)


def _relative_motion(a, b) -> tuple[float, float, float, float]:
    """(cos, sin, tx, ty) of the planar transform from the frame of pose ``b`` to that of ``a``
    (both (x, y, yaw) in one frame), i.e. of ``inv(se2(a)) @ se2(b)``, with scalar math (it runs
    once per radar frame)."""
    ca, sa = math.cos(a[2]), math.sin(a[2])
    dx, dy = float(b[0] - a[0]), float(b[1] - a[1])
    dyaw = float(b[2] - a[2])
    return math.cos(dyaw), math.sin(dyaw), ca * dx + sa * dy, -sa * dx + ca * dy


def _relative_se2(a, b) -> np.ndarray:
    """3 x 3 transform from the frame of planar pose ``b`` to that of ``a``: ``inv(se2(a)) @ se2(b)``."""
    c, s, tx, ty = _relative_motion(a, b)
    return np.array([[c, -s, tx], [s, c, ty], [0.0, 0.0, 1.0]])


class Accumulator:
    """Merged scans -> keyframe scans in ``base_link`` at the keyframe's (last scan's) time.

    A keyframe closes when it holds ``config.scans`` scans or when the wheel odometry between its
    first and its last scan exceeds ``max_distance`` (m), ``max_rotation`` (rad) or ``max_time`` (s).
    Scans whose time the odometry cannot give are dropped and counted in :attr:`dropped`.
    """

    def __init__(self, config: AccumulateConfig, odometry: WheelOdometry):
        self.config = config
        self.odometry = odometry
        self.dropped = 0
        self._scans: list[tuple[MergedScan, np.ndarray]] = []
        warm_kernels()

    def add(self, scan: MergedScan) -> MergedScan | None:
        """Take one merged scan; returns a keyframe scan when one closes, else None."""
        try:
            pose = self.odometry.pose(scan.t)
        except ValueError:
            self.dropped += 1
            return None
        self._scans.append((scan, pose))
        first_scan, first = self._scans[0]
        cfg = self.config
        if (len(self._scans) >= cfg.scans or np.hypot(*(pose[:2] - first[:2])) >= cfg.max_distance
                or abs(pose[2] - first[2]) >= cfg.max_rotation or scan.t - first_scan.t >= cfg.max_time):
            return self.flush()
        return None

    def flush(self) -> MergedScan | None:
        """Emit the keyframe collected so far (None when there is none)."""
        if not self._scans:
            return None
        scans, self._scans = self._scans, []
        last_scan, last = scans[-1]
        joined = MergedScan.concatenate(last_scan.t, [s for s, _ in scans])
        moves = np.array([_relative_se2(last, p) for _, p in scans])
        sizes = np.array([len(s) for s, _ in scans], dtype=np.int64)
        return replace(joined, points=transform_xy_blocks(moves, sizes, joined.points),
                       origin=transform_xy_blocks(moves, sizes, joined.origin))
