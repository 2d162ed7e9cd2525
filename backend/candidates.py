"""The frontend chain the SLAM pipeline drives: events -> merged scans -> keyframe candidates.

A *candidate* is one accumulated scan (:class:`~mmwave_slam.frontend.merge.Accumulator`, in
``base_link`` at its time) with the wheel (or log) odometry increment and the ICP step from the
previous candidate. ICP runs on every candidate, so the backend's keyframe spacing can change later
(``reoptimize``) without re-running the frontend: keyframe edges are compositions of candidate steps.

Odometry comes from :class:`~mmwave_slam.io.events.WheelSpeeds` (robots with encoders) or from
:class:`~mmwave_slam.io.events.OdometryPose` (log replay robots, e.g. CARMEN) through
:class:`PoseOdometry`, which offers the same interface. Increments are (dx m, dy m, dyaw rad) in the
frame of the earlier pose; covariances 3 x 3 in that frame.
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from mmwave_slam.backend.kinematics import compose_increments, relative_pose, wrap_angle
from mmwave_slam.configs.robot import Strict
from mmwave_slam.frontend.icp import IcpStep
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.io.events import LaserScan, OdometryPose
from pydantic import Field


class PoseOdometryConfig(Strict):
    """Noise of odometry read as poses from a log (no wheel rates to propagate)."""

    translation_variance: float = Field(0.01, gt=0, description="m^2 per m travelled")
    rotation_variance: float = Field(0.01, gt=0, description="rad^2 per rad turned")
    rotation_per_metre: float = Field(0.001, ge=0, description="rad^2 of yaw per m travelled")
    # 0 = the earlier model; a rotation in place then has only floor_variance of translation (1 mm),
    # which made iSAM2's Cholesky indeterminate on Intel-as-radar (docs/backend.md "Graph update failures")
    translation_per_radian: float = Field(0.0, ge=0, description="m^2 of translation per rad turned "
                                          "(Thrun et al. 2005 sect. 5.4 alpha_2; gmapping's rotation-to-translation term)")
    floor_variance: float = Field(1e-6, gt=0, description="m^2 / rad^2 on every diagonal entry")
    max_hold: float = Field(0.5, ge=0, description="s a query may extrapolate past the last pose (held)")


class PoseOdometry:
    """Dead reckoning read as poses (``odom`` frame) with the :class:`WheelOdometry` interface.

    Poses are interpolated linearly in time (yaw unwrapped); after the last pose it is held for
    ``max_hold`` s. Poses not after the previous one or not finite are dropped and counted.
    """

    def __init__(self, config: PoseOdometryConfig | None = None):
        self.config = config or PoseOdometryConfig()
        self.dropped: dict[str, int] = {"not_after_previous": 0, "non_finite": 0}
        self._t: list[float] = []
        self._p: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def t_start(self) -> float:
        self._require()
        return self._t[0]

    @property
    def t_end(self) -> float:
        self._require()
        return self._t[-1]

    def add(self, msg: OdometryPose) -> bool:
        """Consume one pose; False (counted) when dropped."""
        p = np.array([msg.x, msg.y, msg.yaw], dtype=np.float64)
        if not (np.isfinite(msg.t) and np.isfinite(p).all()):
            self.dropped["non_finite"] += 1
            return False
        if self._t and msg.t <= self._t[-1]:
            self.dropped["not_after_previous"] += 1
            return False
        if self._p:
            p[2] = self._p[-1][2] + wrap_angle(p[2] - self._p[-1][2])
        self._t.append(float(msg.t))
        self._p.append(p)
        return True

    def pose(self, t: float) -> np.ndarray:
        """Pose (x m, y m, yaw rad unwrapped) in ``odom`` at ``t`` (s); ValueError outside the data."""
        self._require()
        if not np.isfinite(t) or t < self._t[0] or t > self._t[-1] + self.config.max_hold:
            raise ValueError(f"no odometry at t={t:.6f} s: poses cover {self._t[0]:.6f}-{self._t[-1]:.6f} s")
        k = bisect_right(self._t, t) - 1
        if k >= len(self._t) - 1:
            return self._p[-1].copy()
        a = (t - self._t[k]) / (self._t[k + 1] - self._t[k])
        return (1 - a) * self._p[k] + a * self._p[k + 1]

    def increment_with_covariance(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """Increment t0 -> t1 (frame of the pose at t0) and a diagonal covariance growing with the
        path length and the rotation between the poses (frame of the pose at t0)."""
        if t1 < t0:
            raise ValueError(f"increment needs t1 >= t0, got {t0:.6f}, {t1:.6f}")
        p0, p1 = self.pose(t0), self.pose(t1)
        i0, i1 = bisect_right(self._t, t0), bisect_right(self._t, t1)
        path = np.vstack([p0, *self._p[i0:i1], p1])
        dist = float(np.hypot(*np.diff(path[:, :2], axis=0).T).sum())
        turn = float(np.abs(np.diff(path[:, 2])).sum())
        cfg = self.config
        var_xy = cfg.translation_variance * dist + cfg.translation_per_radian * turn + cfg.floor_variance
        var_yaw = cfg.rotation_variance * turn + cfg.rotation_per_metre * dist + cfg.floor_variance
        return relative_pose(p0, p1), np.diag([var_xy, var_xy, var_yaw])

    def _require(self) -> None:
        if not self._t:
            raise ValueError("no odometry pose received yet")


@dataclass(eq=False)
class Candidate:
    """A keyframe candidate: index, time (s), odometry pose in ``odom`` and its scan (base_link);
    for index > 0 the odometry increment + covariance and the ICP step from the previous candidate."""

    index: int
    t: float
    odom: np.ndarray
    scan: MergedScan
    wheel_delta: np.ndarray | None = None
    wheel_covariance: np.ndarray | None = None
    icp: IcpStep | None = None


def compose_with_covariance(d1, c1, d2, c2) -> tuple[np.ndarray, np.ndarray]:
    """Increment ``d1`` then ``d2`` (each in the frame of its own start) -> the whole increment and
    its first-order covariance, all in the frame of the first start (m, rad)."""
    d1, d2 = np.asarray(d1, dtype=np.float64), np.asarray(d2, dtype=np.float64)
    c, s = np.cos(d1[2]), np.sin(d1[2])
    out = compose_increments(d2[None, :], d1)[-1]
    j1 = np.array([[1.0, 0.0, -s * d2[0] - c * d2[1]], [0.0, 1.0, c * d2[0] - s * d2[1]], [0.0, 0.0, 1.0]])
    j2 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return out, j1 @ np.asarray(c1) @ j1.T + j2 @ np.asarray(c2) @ j2.T


def applied_step(step: IcpStep, fused_poses: bool) -> np.ndarray:
    """The increment the ICP odometry actually moved its pose (and placed the scan in its map) by:
    the wheel-fused step when ``fused_poses`` (``frontend.icp.fuse_with_wheels``) or the step failed
    (then ``fused`` is the wheel increment), the registration's ``delta`` otherwise."""
    return step.fused if (fused_poses or not step.ok) else step.delta


def chain_steps(candidates: list[Candidate]) -> tuple[np.ndarray, np.ndarray, IcpStep | None]:
    """The wheel increment/covariance from ``candidates[0]`` to ``candidates[-1]`` composed over
    the intermediate steps, and one ICP step for the whole span (ok only when every step was ok;
    the reason of the first failure otherwise; None when any step has no ICP).

    The span's ICP increment composes the steps' registration ``delta``s. A ``delta`` is measured
    from the pose where the ICP odometry put the previous scan, so the deltas chain into the
    registration's own relative pose only with ``frontend.icp.fuse_with_wheels: false`` (the
    default): with fusion on that pose is wheel-fused and the raw chain loses every correction
    (corridor 200 s: 1.73 m ATE), while the graph's wheel factor fuses the wheels again
    (docs/pipeline.md "Known limits")."""
    wd, wc = np.zeros(3), np.zeros((3, 3))
    idelta, icov = np.zeros(3), np.zeros((3, 3))
    fd, fc = np.zeros(3), np.zeros((3, 3))
    ok, reason, steps, missing = True, "", [], False
    for cand in candidates[1:]:
        wd, wc = compose_with_covariance(wd, wc, cand.wheel_delta, cand.wheel_covariance)
        if cand.icp is None or missing:
            missing = True
            continue
        steps.append(cand.icp)
        if ok and not cand.icp.ok:
            ok, reason = False, cand.icp.reason
        idelta, icov = compose_with_covariance(idelta, icov, cand.icp.delta, cand.icp.covariance)
        fd, fc = compose_with_covariance(fd, fc, cand.icp.fused, cand.icp.fused_covariance)
    if missing or not steps:
        return wd, wc, None
    if len(steps) == 1:
        return wd, wc, steps[0]
    wd = wd.copy()
    wd[2] = wrap_angle(wd[2])
    step = IcpStep(steps[0].t0, steps[-1].t1, ok, reason, idelta, icov, wd, fd, fc,
                   min(s.n_points for s in steps), min(s.n_correspondences for s in steps),
                   min(s.inlier_ratio for s in steps), max(s.mahalanobis2 for s in steps))
    return wd, wc, step


def laser_to_scan(scan: LaserScan, mount: np.ndarray, window: tuple[float, float]) -> MergedScan:
    """A planar laser scan -> MergedScan in ``base_link`` (``mount`` 4 x 4 base_link <- laser; ranges
    outside ``window`` m, NaN and inf are no-return beams). Radar index -1, Doppler/SNR NaN."""
    r = np.asarray(scan.ranges, dtype=np.float64)
    ok = np.isfinite(r) & (r >= window[0]) & (r <= window[1])
    ang = scan.angle_min + scan.angle_increment * np.flatnonzero(ok)
    local = np.column_stack([r[ok] * np.cos(ang), r[ok] * np.sin(ang), np.zeros(ok.sum())])
    pts = local @ mount[:3, :3].T + mount[:3, 3]
    n = len(pts)
    return MergedScan(scan.t, pts, np.broadcast_to(mount[:3, 3], (n, 3)).copy(), np.full(n, -1, dtype=int),
                      np.full(n, np.nan), np.full(n, np.nan))


@dataclass(eq=False)
class FrameRecord:
    """One merged frame (radar merge period or laser scan): time (s), odometry pose in ``odom``
    (None when the odometry could not give it), the candidate it went into, and stage wall times
    (ms) spent on it."""

    t: float
    odom: np.ndarray | None
    candidate: int
    latency: dict[str, float]


class FrameTable:
    """The merged frames of a run as growable columns (memory per frame: 8 + 24 + 8 bytes and 4 per
    stage, instead of a record and a dict): time (s), odometry pose in ``odom`` (NaN row = None),
    candidate index, and stage wall times (ms, float32; a stage's column is added on first use).
    Indexing or iterating yields :class:`FrameRecord` copies (``latency`` a fresh dict)."""

    def __init__(self, stages: tuple[str, ...] = (), capacity: int = 1024) -> None:
        self.stages: dict[str, int] = {s: i for i, s in enumerate(stages)}
        self._n = 0
        self._t = np.zeros(capacity)
        self._odom = np.zeros((capacity, 3))
        self._cand = np.zeros(capacity, dtype=np.int64)
        self._ms = np.zeros((capacity, len(stages)), dtype=np.float32)

    @classmethod
    def of(cls, frames, stages: tuple[str, ...] = ()) -> FrameTable:
        """A table of ``frames`` (FrameRecords or another table)."""
        out = cls(stages, max(len(frames), 1))
        for f in frames:
            out.append(f)
        return out

    def __len__(self) -> int:
        return self._n

    def append(self, rec: FrameRecord) -> int:
        """Add a frame; its row index."""
        if self._n == len(self._t):
            grow = len(self._t)
            self._t, self._cand = np.concatenate([self._t, np.zeros(grow)]), np.concatenate([self._cand, np.zeros(grow, np.int64)])
            self._odom = np.concatenate([self._odom, np.zeros((grow, 3))])
            self._ms = np.concatenate([self._ms, np.zeros((grow, self._ms.shape[1]), np.float32)])
        i = self._n
        self._n += 1
        self._t[i], self._cand[i] = rec.t, rec.candidate
        self._odom[i] = rec.odom if rec.odom is not None else np.nan
        self._ms[i] = 0.0
        for stage, ms in rec.latency.items():
            self.add_ms(i, stage, ms)
        return i

    def add_ms(self, row: int, stage: str, ms: float) -> None:
        """Add ``ms`` (wall ms) to ``stage`` of frame ``row``."""
        col = self.stages.get(stage)
        if col is None:
            col = self.stages[stage] = len(self.stages)
            self._ms = np.concatenate([self._ms, np.zeros((len(self._ms), 1), np.float32)], axis=1)
        self._ms[row, col] += ms

    def last_of(self, candidate: int) -> int | None:
        """Row of the last frame that went into ``candidate``, or None."""
        rows = np.flatnonzero(self._cand[: self._n] == candidate)
        return int(rows[-1]) if rows.size else None

    @property
    def t(self) -> np.ndarray:
        return self._t[: self._n]

    @property
    def odom(self) -> np.ndarray:
        """(N, 3) odometry poses, NaN rows where there was none."""
        return self._odom[: self._n]

    def latency_ms(self, stage: str) -> np.ndarray:
        """Wall ms of ``stage`` per frame (float64; zeros for a stage never booked)."""
        col = self.stages.get(stage)
        return self._ms[: self._n, col].astype(np.float64) if col is not None else np.zeros(self._n)

    def nbytes(self) -> int:
        return self._t.nbytes + self._odom.nbytes + self._cand.nbytes + self._ms.nbytes

    def _record(self, i: int) -> FrameRecord:
        odom = None if np.isnan(self._odom[i, 0]) else self._odom[i].copy()
        return FrameRecord(float(self._t[i]), odom, int(self._cand[i]),
                           {s: float(self._ms[i, c]) for s, c in self.stages.items()})

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self._record(i) for i in range(*index.indices(self._n))]
        if not -self._n <= index < self._n:
            raise IndexError(index)
        return self._record(index % self._n)

    def __iter__(self):
        return (self._record(i) for i in range(self._n))
