"""Sensor geometry: radar points to ``base_link``, range window and height band, planar poses.

Points are numpy arrays; a planar pose is ``(x m, y m, yaw rad)`` in REP-103. ``se2`` matrices are
3 x 3 homogeneous transforms parent <- child; ``pose_to_matrix4`` lifts a planar pose to the
4 x 4 transforms kiss-icp works with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmwave_slam.configs.robot import Robot
from mmwave_slam.io.events import DOPPLER, SNR, X, Z

#: Reasons a radar point is dropped by :meth:`RadarGeometry.apply` (keys of its counts).
DROP_REASONS = ("non_finite", "range", "height")


def wrap_angle(a):
    """Wrap angles (rad) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def relative_pose(a, b) -> np.ndarray:
    """Pose ``b`` expressed in the frame of pose ``a`` (both (x, y, yaw) in one frame); yaw wrapped."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])], axis=-1)


def compose_increments(increments: np.ndarray, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Chain increments ``(..., N, 3)`` from ``start`` -> poses ``(..., N + 1, 3)`` (vectorized).

    Headings are a cumulative sum; each step's displacement is rotated by the heading it starts
    from and summed. Yaw is not wrapped (it stays continuous); wrap with :func:`wrap_angle`.
    """
    inc = np.asarray(increments, dtype=np.float64)
    if inc.ndim == 2:
        return _compose_chain(inc, np.asarray(start, dtype=np.float64).reshape(3))
    start = np.broadcast_to(np.asarray(start, dtype=np.float64), inc.shape[:-2] + (3,))
    yaw = start[..., 2:3] + np.concatenate(
        [np.zeros(inc.shape[:-2] + (1,)), np.cumsum(inc[..., 2], axis=-1)], axis=-1)
    c, s = np.cos(yaw[..., :-1]), np.sin(yaw[..., :-1])
    dx = c * inc[..., 0] - s * inc[..., 1]
    dy = s * inc[..., 0] + c * inc[..., 1]
    zero = np.zeros(inc.shape[:-2] + (1,))
    x = start[..., 0:1] + np.concatenate([zero, np.cumsum(dx, axis=-1)], axis=-1)
    y = start[..., 1:2] + np.concatenate([zero, np.cumsum(dy, axis=-1)], axis=-1)
    return np.stack([x, y, yaw], axis=-1)


def _compose_chain(inc: np.ndarray, start: np.ndarray) -> np.ndarray:
    """:func:`compose_increments` of one chain (N, 3): the same arithmetic, without the batch
    broadcasting (it is called per wheel message and per odometry query)."""
    out = np.empty((len(inc) + 1, 3))
    out[0] = start
    yaw = out[:, 2]
    yaw[1:] = start[2] + np.cumsum(inc[:, 2])
    yaw[0] = start[2] + 0.0
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    out[1:, 0] = start[0] + np.cumsum(c * inc[:, 0] - s * inc[:, 1])
    out[1:, 1] = start[1] + np.cumsum(s * inc[:, 0] + c * inc[:, 1])
    out[0, :2] = start[:2] + 0.0
    return out


def se2(pose) -> np.ndarray:
    """3 x 3 homogeneous transform of the planar pose (x, y, yaw)."""
    x, y, yaw = (float(v) for v in pose)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se2_pose(matrix: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a 3 x 3 (or the planar part of a 4 x 4) homogeneous transform."""
    m = np.asarray(matrix, dtype=np.float64)
    return np.array([m[0, -1], m[1, -1], np.arctan2(m[1, 0], m[0, 0])])


def pose_to_matrix4(pose) -> np.ndarray:
    """4 x 4 transform of the planar pose (x, y, yaw) (z = roll = pitch = 0)."""
    out = np.eye(4)
    m = se2(pose)
    out[:2, :2] = m[:2, :2]
    out[:2, 3] = m[:2, 2]
    return out


def transform_xy(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 3 x 3 planar transform to the x, y of (N, >=2) points; other columns pass through."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[:, :2] = points[:, :2] @ matrix[:2, :2].T + matrix[:2, 2]
    return out


@dataclass(frozen=True)
class RadarGeometry:
    """One radar's mounting and the part of its data that is kept.

    ``extrinsic`` is 4 x 4 base_link <- radar; ``range_window`` (m) applies to the horizontal range
    in the radar frame (as the thesis's pointcloud_to_laserscan did); ``height_band`` (m) to z in
    base_link (height above the floor).
    """

    name: str
    index: int
    extrinsic: np.ndarray
    range_window: tuple[float, float]
    height_band: tuple[float, float]

    @property
    def origin(self) -> np.ndarray:
        """Position (3,) of the radar in base_link, m."""
        return self.extrinsic[:3, 3].copy()

    def apply(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
        """Radar-frame points (N x 5, ``io.events.POINT_COLUMNS``) -> kept points in base_link.

        Returns ``(xyz (M,3) m in base_link, columns (M,2) doppler m/s and snr dB, drop counts)``.
        Rows with a non-finite x, y, z or Doppler are dropped (a NaN SNR is kept: "unknown").
        (:func:`apply_frames` of this one frame with no planar motion.)
        """
        xyz, cols, _, counts = apply_frames([self], [points], np.eye(3)[None])
        return xyz, cols, counts


def apply_frames(geometries: list[RadarGeometry], frames: list[np.ndarray], planar: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """:meth:`RadarGeometry.apply` of several radar frames at once, each then moved in the plane.

    ``frames[i]`` (N_i x 5, radar frame of ``geometries[i]``); ``planar`` (F, 3, 3) a transform per
    frame applied to x, y in base_link after the extrinsic (the deskew to the merge time). Returns
    the kept points (M, 3) m, their (doppler, snr) columns (M, 2), the frame index of each kept
    point (M,) and the drop counts summed over the frames (reasons :data:`DROP_REASONS`). One set
    of array operations for all frames (a merge period holds one frame per radar or more).
    """
    sizes = [len(f) for f in frames]
    pts = np.concatenate([np.asarray(f, dtype=np.float64).reshape(-1, 5) for f in frames]) if frames else np.zeros((0, 5))
    of = np.repeat(np.arange(len(frames)), sizes)
    ext = np.array([g.extrinsic for g in geometries]).reshape(-1, 4, 4)
    # per frame: the planar move after the extrinsic as one 3 x 4 transform (z is the extrinsic's exactly)
    move = np.asarray(planar, dtype=np.float64).reshape(-1, 3, 3)
    full = ext[:, :3, :].copy()
    full[:, :2, :] = np.einsum("fij,fjk->fik", move[:, :2, :2], ext[:, :2, :])
    full[:, :2, 3] += move[:, :2, 2]
    window = np.array([g.range_window for g in geometries], dtype=np.float64).reshape(-1, 2)[of]
    band = np.array([g.height_band for g in geometries], dtype=np.float64).reshape(-1, 2)[of]
    finite = np.isfinite(pts[:, X:DOPPLER + 1]).all(axis=1)            # x, y, z and Doppler
    rng = np.hypot(pts[:, 0], pts[:, 1])
    in_range = (rng >= window[:, 0]) & (rng <= window[:, 1])
    per_point = full[of]
    xyz = np.einsum("nij,nj->ni", per_point[:, :, :3], pts[:, X:Z + 1]) + per_point[:, :, 3]
    with np.errstate(invalid="ignore"):
        in_band = (xyz[:, 2] >= band[:, 0]) & (xyz[:, 2] <= band[:, 1])
    keep = finite & in_range & in_band
    n_finite = int(np.count_nonzero(finite))
    n_range = int(np.count_nonzero(finite & in_range))
    counts = {"non_finite": len(pts) - n_finite, "range": n_finite - n_range, "height": n_range - int(np.count_nonzero(keep))}
    kept = pts[keep]
    return xyz[keep], kept[:, [DOPPLER, SNR]], of[keep], counts


def robot_geometry(robot: Robot) -> dict[str, RadarGeometry]:
    """Every radar of ``robot`` by name, with its index in ``robot.radars``."""
    return {r.name: RadarGeometry(r.name, k, robot.extrinsic(r.name), tuple(r.range_window),
                                  tuple(r.height_band))
            for k, r in enumerate(robot.radars)}
