"""Keyframe selection and the keyframe record the pose graph and loop closure share.

A keyframe is an accumulated scan (:class:`~mmwave_slam.frontend.scan.MergedScan` in
``base_link`` at its time) that the selector admits because the robot moved ``min_distance``
(m), turned ``min_rotation`` (rad) or waited ``max_interval`` (s) since the previous keyframe
(gmapping's linearUpdate / angularUpdate / temporalUpdate; thesis values 0.2 m, 0.2 rad, 0.5 s).
Poses are (x m, y m, yaw rad) in ``odom`` (wheel dead reckoning).

The selector keeps its keyframes as float64 rows (t, x, y, yaw, travelled) in a
:class:`~mmwave_slam.backend.spill_rows.SpillRows` table (old rows on disk: RAM bounded on a run of
any length) and only the newest :class:`Keyframe` object; :attr:`KeyframeSelector.keyframes` is a
read-only sequence that rebuilds an older keyframe from its row (no scan, ``xy`` None: by then the
pipeline has stored and released its scan).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mmwave_slam.backend.config import KeyframeConfig
from mmwave_slam.backend.kinematics import relative_pose
from mmwave_slam.backend.row_views import RowSequence
from mmwave_slam.backend.spill_rows import SpillRows
from mmwave_slam.frontend.scan import MergedScan


@dataclass(eq=False)
class Keyframe:
    """One graph node: its key (0, 1, ...), time (s), wheel-odometry pose in ``odom`` and scan.

    ``xy`` caches the planar scan points (N, 2) in ``base_link`` (moving points removed). A
    :class:`~mmwave_slam.backend.pipeline.SlamPipeline` sets ``scan`` and ``xy`` to None once the
    keyframe is delivered: the scan is then in its store (``SlamPipeline.keyframe_scan``).
    ``travelled`` is the wheel-odometry path length (m) from the first keyframe.
    """

    key: int
    t: float
    odom: np.ndarray
    scan: MergedScan | None = field(default=None, repr=False)
    travelled: float = 0.0
    xy: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.odom = np.asarray(self.odom, dtype=np.float64)
        if self.xy is None:
            self.xy = np.zeros((0, 2)) if self.scan is None else planar_xy(self.scan)


def planar_xy(scan: MergedScan) -> np.ndarray:
    """The planar points (N, 2) of a scan in ``base_link``, moving and non-finite points removed."""
    keep = ~scan.moving & np.isfinite(scan.points).all(axis=1)
    return scan.points[keep, :2].copy()


class KeyframeSelector:
    """Decides which accumulated scans become keyframes (see the module docstring)."""

    def __init__(self, config: KeyframeConfig | None = None, chunk: int = 4096):
        self.config = config or KeyframeConfig()
        self._rows = SpillRows(5, chunk, prefix="mmwave-keyframes-")   # t s, odom x, y, yaw, travelled m
        self._last: Keyframe | None = None
        #: every keyframe by key (read-only sequence; the newest is the object :meth:`offer` returned)
        self.keyframes = RowSequence(self._rows, _keyframe, self._live)
        self.skipped = 0

    def offer(self, t: float, odom_pose, scan: MergedScan | None = None) -> Keyframe | None:
        """Offer a scan at time ``t`` (s) with the wheel-odometry pose ``odom_pose`` (x, y, yaw).

        Returns the new :class:`Keyframe` when admitted, else None (counted in :attr:`skipped`).
        Raises ValueError when time goes backwards or the pose is not finite.
        """
        pose = np.asarray(odom_pose, dtype=np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)) or not np.isfinite(t):
            raise ValueError(f"keyframe pose must be 3 finite numbers at a finite time, got {pose} at {t}")
        last = self._last
        if last is None:
            return self._admit(t, pose, scan, 0.0)
        if t < last.t:
            raise ValueError(f"keyframe time went backwards: {t:.6f} s after {last.t:.6f} s")
        rel = relative_pose(last.odom, pose)
        cfg = self.config
        dist = float(np.hypot(rel[0], rel[1]))
        if (dist >= cfg.min_distance or abs(rel[2]) >= cfg.min_rotation
                or (cfg.max_interval is not None and t - last.t >= cfg.max_interval)):
            return self._admit(t, pose, scan, last.travelled + dist)
        self.skipped += 1
        return None

    def _admit(self, t: float, pose: np.ndarray, scan: MergedScan | None, travelled: float) -> Keyframe:
        kf = Keyframe(len(self._rows), float(t), pose, scan, travelled)
        self._rows.append((kf.t, *kf.odom, kf.travelled))
        self._last = kf
        return kf

    def _live(self, key: int) -> Keyframe | None:
        return self._last if self._last is not None and key == self._last.key else None


def _keyframe(key: int, row: np.ndarray) -> Keyframe:
    """An older keyframe rebuilt from its row (t, x, y, yaw, travelled): no scan, ``xy`` None."""
    kf = Keyframe(key, float(row[0]), row[1:4].copy(), None, float(row[4]))
    kf.xy = None   # type: ignore[assignment]
    return kf
