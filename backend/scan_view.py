"""What a set of planar scans saw: the fan between each scan's origin and its hits.

Loop verification asks how many query points have a partner in the candidate's submap. A query
point the submap's scans could not have seen (behind their hits, outside their field of view, in a
bearing gap of no-return beams) says nothing against the match; a point inside their view with no
partner does. :class:`ScanFans` answers "inside the view" per point.

Each scan is its keyframe's planar points in ``base_link`` (rays are taken from ``base_link``'s
origin: exact for a sensor mounted there, as the CARMEN laser; an approximation for an offset
sensor) and its pose (x m, y m, yaw rad) in the submap's frame. A bearing lies inside a scan's fan
when two hits adjacent in bearing bracket it no more than ``beam_gap`` rad apart (or one hit lies
within half of it); it is seen up to the farther of their ranges plus ``margin`` m. Bearings are
taken in the scan's own frame in (-pi, pi], so a 360 deg scan has an unseen sliver straight behind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ScanFans:
    """Per scan: pose in the submap frame (K, 3), hit bearings (rad, sorted) and ranges (m)."""

    poses: np.ndarray
    bearings: list[np.ndarray]
    ranges: list[np.ndarray]

    @classmethod
    def build(cls, poses: np.ndarray, scans: list[np.ndarray]) -> "ScanFans":
        """``poses`` (K, 3) of the scans in the submap frame, ``scans`` K arrays (N_k, 2) in their own frame."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        if len(poses) != len(scans):
            raise ValueError(f"{len(poses)} poses for {len(scans)} scans")
        bearings, ranges = [], []
        for xy in scans:
            xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
            b, r = np.arctan2(xy[:, 1], xy[:, 0]), np.hypot(xy[:, 0], xy[:, 1])
            order = np.argsort(b, kind="stable")
            bearings.append(b[order])
            ranges.append(r[order])
        return cls(poses, bearings, ranges)

    def covers(self, xy: np.ndarray, beam_gap: float, margin: float) -> np.ndarray:
        """Mask (N,) of the points ``xy`` (N, 2, submap frame) inside the view of at least one scan."""
        return self.covers_each(xy, beam_gap, margin).any(axis=0)

    def covers_each(self, xy: np.ndarray, beam_gap: float, margin: float) -> np.ndarray:
        """Mask (K, N): point n of ``xy`` (N, 2, submap frame) inside the view of scan k."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        seen = np.zeros((len(self.poses), len(xy)), dtype=bool)
        for k, (pose, b, r) in enumerate(zip(self.poses, self.bearings, self.ranges)):
            if len(b) == 0:
                continue
            c, s = np.cos(pose[2]), np.sin(pose[2])
            dx, dy = xy[:, 0] - pose[0], xy[:, 1] - pose[1]
            lx, ly = c * dx + s * dy, -s * dx + c * dy          # the points in the scan's frame
            bq, rq = np.arctan2(ly, lx), np.hypot(lx, ly)
            hi = np.clip(np.searchsorted(b, bq), 0, len(b) - 1)
            lo = np.clip(hi - 1, 0, len(b) - 1)
            bracket = (b[lo] <= bq) & (bq <= b[hi]) & (b[hi] - b[lo] <= beam_gap)
            near_lo, near_hi = np.abs(bq - b[lo]) <= beam_gap / 2, np.abs(bq - b[hi]) <= beam_gap / 2
            reach = np.where(bracket, np.maximum(r[lo], r[hi]),
                             np.where(near_lo & near_hi, np.maximum(r[lo], r[hi]), np.where(near_lo, r[lo], r[hi])))
            seen[k] = (bracket | near_lo | near_hi) & (rq <= reach + margin)
        return seen

    def open_towards(self, xy: np.ndarray, beam_gap: float, margin: float) -> np.ndarray:
        """Mask (K, N): point n of ``xy`` (N, 2, submap frame) lies within scan k's bearing span and no hit
        of scan k within ``beam_gap`` / 2 of its bearing is nearer than its range - ``margin`` (a line of
        sight; bearings with no return count as open: a long corridor's far end)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        open_ = np.zeros((len(self.poses), len(xy)), dtype=bool)
        for k, (pose, b, r) in enumerate(zip(self.poses, self.bearings, self.ranges)):
            if len(b) == 0:
                continue
            c, s = np.cos(pose[2]), np.sin(pose[2])
            dx, dy = xy[:, 0] - pose[0], xy[:, 1] - pose[1]
            bq = np.arctan2(-s * dx + c * dy, c * dx + s * dy)
            rq = np.hypot(dx, dy)
            lo = np.searchsorted(b, bq - beam_gap / 2)
            hi = np.searchsorted(b, bq + beam_gap / 2, side="right")
            idx = lo[:, None] + np.arange(max(int((hi - lo).max()), 1))[None]
            inside = idx < hi[:, None]
            nearest = np.where(inside, r[np.minimum(idx, len(b) - 1)], np.inf).min(axis=1)
            open_[k] = (b[0] <= bq) & (bq <= b[-1]) & (nearest >= rq - margin)
        return open_
