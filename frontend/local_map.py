"""The ICP odometry's local map: a kiss-icp voxel hash map that remembers which scan went in where.

:class:`LocalMap` wraps ``kiss_icp.mapping.VoxelHashMap`` (voxel edge, radius ``max_range`` about the
newest scan's pose, at most ``max_points_per_voxel`` points per voxel, the first ones kept) and keeps
each inserted scan (planar points in ``base_link`` at z = 0) with its time (s) and pose (x m, y m,
yaw rad; the odometry's own frame) as long as the scan can still have points in the map. With that
history :meth:`LocalMap.replace` rebuilds the map with the scans at better poses - the backend's
optimized keyframe poses (docs/frontend.md "Why the ICP over-rotates turns"): the scans are
re-inserted in their original order with the original removal of far points, so a re-placement with
the poses unchanged gives the same map.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from kiss_icp.mapping import VoxelHashMap

from mmwave_slam.frontend.geometry import pose_to_matrix4, relative_pose, wrap_angle


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Poses ``b`` (N, 3; each in the frame of the pose ``a`` (N, 3) of its row) -> the frame the ``a`` are in."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack([a[:, 0] + c * b[:, 0] - s * b[:, 1], a[:, 1] + s * b[:, 0] + c * b[:, 1],
                            wrap_angle(a[:, 2] + b[:, 2])])


class LocalMap:
    """Voxel hash map of the recent scans plus the scans themselves (see the module docstring).

    A scan is forgotten once a later scan's pose is farther than 2 x ``max_range`` from it (all of
    its points, within ``max_range`` of its own pose, were then removed from the map) or when more than
    ``remember`` newer scans are kept; a rebuild holds only the kept scans' points. ``remember`` 0: no
    scan is kept (the plain voxel map; :meth:`replace` then has nothing to move).
    """

    def __init__(self, voxel_size: float, max_range: float, max_points_per_voxel: int, remember: int = 100):
        self.max_range, self.remember = float(max_range), int(remember)
        self.voxels = VoxelHashMap(voxel_size, max_range, max_points_per_voxel)
        self.times: list[float] = []
        self.scans: list[np.ndarray] = []       # (M, 3) base_link points, z = 0
        self.poses: list[np.ndarray] = []       # (3,) each scan's pose
        self.rebuilds = 0                       # work counter (tests, metrics)

    def empty(self) -> bool:
        return self.voxels.empty()

    def point_cloud(self) -> np.ndarray:
        """The map's points (N, 3), odometry frame."""
        return self.voxels.point_cloud()

    def update(self, points: np.ndarray, pose, t: float) -> None:
        """Insert scan ``points`` (M, 3; base_link) taken at time ``t`` (s) at ``pose`` (3,), drop the
        map's points farther than ``max_range`` from that pose and forget the scans that can have
        none left."""
        pose = np.asarray(pose, dtype=np.float64).copy()
        self.voxels.update(points, pose_to_matrix4(pose))
        if not self.remember:
            return
        self.times.append(float(t))
        self.scans.append(points)
        self.poses.append(pose)
        xy = np.array(self.poses)
        keep = np.hypot(xy[:, 0] - pose[0], xy[:, 1] - pose[1]) <= 2.0 * self.max_range
        keep[:-self.remember] = False
        if not keep.all():
            idx = np.flatnonzero(keep).tolist()
            self.times = [self.times[i] for i in idx]
            self.scans = [self.scans[i] for i in idx]
            self.poses = [self.poses[i] for i in idx]

    def replace(self, times: Sequence[float], poses: np.ndarray, min_shift: float = 0.0) -> bool:
        """Re-place the remembered scans after better poses ``poses`` (K, 3; any one frame) of the
        scans taken at ``times`` (K,; s, matched exactly against the scans' times, the others ignored).

        The newest matched scan keeps its pose (the given poses are moved rigidly onto it), so the
        scans after it and the odometry's current pose do not move. Every other scan moves with the
        newest matched scan at or before it (the oldest matched one for the scans before all of
        them): its pose relative to that scan is kept. The map is rebuilt when some scan moves by more
        than ``min_shift`` (m; its position, plus ``max_range`` x its yaw change: the largest
        displacement of one of its points). Returns whether it was rebuilt."""
        index = {t: i for i, t in enumerate(self.times)}
        match = {index[float(t)]: k for k, t in enumerate(times) if float(t) in index}   # scan -> row of poses
        if not match:
            return False
        hit = np.array(sorted(match))
        given = np.asarray(poses, dtype=np.float64).reshape(-1, 3)[[match[i] for i in hit]]
        old = np.array(self.poses)
        anchor = old[hit[-1]]
        # the matched scans' new poses: the given ones moved rigidly so that the anchor keeps its pose
        placed = _compose(np.tile(anchor, (len(hit), 1)), relative_pose(given[-1], given))
        ref = np.maximum(np.searchsorted(hit, np.arange(len(old)), side="right") - 1, 0)
        moved = _compose(placed[ref], relative_pose(old[hit[ref]], old))
        d = relative_pose(old, moved)
        shift = np.hypot(d[:, 0], d[:, 1]) + self.max_range * np.abs(d[:, 2])
        if not shift.max() > min_shift:
            return False
        self.voxels.clear()
        for points, pose in zip(self.scans, moved):
            self.voxels.update(points, pose_to_matrix4(pose))
        self.poses = list(moved)
        self.rebuilds += 1
        return True
