"""Sensor geometry: radar points to ``base_link``, range window and height band, planar poses.

Points are numpy arrays; a planar pose is ``(x m, y m, yaw rad)`` in REP-103. ``se2`` matrices are
3 x 3 homogeneous transforms parent <- child; ``pose_to_matrix4`` lifts a planar pose to the
4 x 4 transforms kiss-icp works with.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from mmwave_slam.configs.robot import Robot
from mmwave_slam.io.events import DOPPLER, SNR, X, Y, Z
from mmwave_slam.jit import kernel

#: Reasons a radar point is dropped by :meth:`RadarGeometry.apply` (keys of its counts).
DROP_REASONS = ("non_finite", "range", "height")


def wrap_angle(a):
    """Wrap angles (rad) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def wrap_angle_scalar(a: float) -> float:
    """:func:`wrap_angle` of one angle (rad) as a Python float (the same arithmetic, no numpy)."""
    return (float(a) + math.pi) % (2.0 * math.pi) - math.pi


def relative_pose(a, b) -> np.ndarray:
    """Pose ``b`` expressed in the frame of pose ``a`` (both (x, y, yaw) in one frame); yaw wrapped.
    Either may be a batch (..., 3); two single poses take scalar math (no numpy per component)."""
    if np.ndim(a) == 1 and np.ndim(b) == 1 and len(a) == 3 and len(b) == 3:
        ax, ay, ayaw = (float(v) for v in a)
        bx, by, byaw = (float(v) for v in b)
        c, s = math.cos(ayaw), math.sin(ayaw)
        dx, dy = bx - ax, by - ay
        return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle_scalar(byaw - ayaw)])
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
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se2_pose(matrix: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a 3 x 3 (or the planar part of a 4 x 4) homogeneous transform."""
    m = np.asarray(matrix, dtype=np.float64)
    return np.array([m[0, -1], m[1, -1], math.atan2(m[1, 0], m[0, 0])])


def pose_to_matrix4(pose) -> np.ndarray:
    """4 x 4 transform of the planar pose (x, y, yaw) (z = roll = pitch = 0)."""
    x, y, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def transform_xy(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 3 x 3 planar transform to the x, y of (N, >=2) points; other columns pass through."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[:, :2] = points[:, :2] @ matrix[:2, :2].T + matrix[:2, 2]
    return out


def transform_xy_blocks(matrices: np.ndarray, sizes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """:func:`transform_xy` of consecutive blocks of ``points`` (N, >=2): the first ``sizes[0]`` rows
    by ``matrices[0]`` (3 x 3 planar), the next ``sizes[1]`` by ``matrices[1]``, ... (sum(sizes) = N)."""
    matrices = np.ascontiguousarray(matrices, dtype=np.float64).reshape(-1, 3, 3)
    sizes = np.asarray(sizes, dtype=np.int64)
    if len(sizes) != len(matrices) or int(sizes.sum()) != len(points) or (sizes < 0).any():
        raise ValueError(f"transform_xy_blocks: {len(matrices)} matrices, blocks {sizes.tolist()} for "
                         f"{len(points)} points")
    out = np.array(points, dtype=np.float64, copy=True, order="C")
    _transform_blocks(matrices, sizes, out)
    return out


@kernel
def _transform_blocks(matrices, sizes, out):
    """In place: x, y of each block of rows of ``out`` moved by its planar matrix."""
    row = 0
    for f in range(sizes.shape[0]):
        r00, r01, t0 = matrices[f, 0, 0], matrices[f, 0, 1], matrices[f, 0, 2]
        r10, r11, t1 = matrices[f, 1, 0], matrices[f, 1, 1], matrices[f, 1, 2]
        for r in range(row, row + sizes[f]):
            x, y = out[r, 0], out[r, 1]
            out[r, 0] = r00 * x + r01 * y + t0
            out[r, 1] = r10 * x + r11 * y + t1
        row += sizes[f]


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
    point (M,) and the drop counts summed over the frames (reasons :data:`DROP_REASONS`).
    (:func:`transform_frames` with one geometry per frame.)
    """
    extrinsics, gates = stack_geometries(geometries)
    xyz, _, of, doppler, snr, counts = transform_frames(extrinsics, gates, np.arange(len(geometries)), frames,
                                                        planar)
    return xyz, np.column_stack([doppler, snr]), of, counts


def stack_geometries(geometries: list[RadarGeometry]) -> tuple[np.ndarray, np.ndarray]:
    """The tables :func:`transform_frames` takes: extrinsics (R, 4, 4) and gates (R, 4) = range
    window (lo, hi) m and height band (lo, hi) m of each geometry, in list order."""
    extrinsics = np.array([g.extrinsic for g in geometries], dtype=np.float64).reshape(-1, 4, 4)
    gates = np.array([(*g.range_window, *g.height_band) for g in geometries], dtype=np.float64).reshape(-1, 4)
    return extrinsics, gates


def transform_frames(extrinsics: np.ndarray, gates: np.ndarray, radar: np.ndarray, frames: list[np.ndarray],
                     planar: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Radar frames -> kept points in base_link, each frame then moved in the plane; one compiled
    pass over all points (a merge period holds one frame per radar or more).

    ``extrinsics``, ``gates``: the radars' tables (:func:`stack_geometries`); ``radar`` (F,) the
    table row of each frame; ``frames[i]`` (N_i x 5, ``io.events.POINT_COLUMNS``, radar frame);
    ``planar`` (F, 3, 3) the transform per frame applied to x, y after the extrinsic. Rows with a
    non-finite x, y, z or Doppler, outside the range window (radar-frame horizontal range) or the
    height band (base_link z) are dropped; a NaN SNR is kept ("unknown"). Returns the kept points
    (M, 3) m, the position of their radar (M, 3) m moved like the points (the ray origin), their
    radar row (M,), Doppler (M,) m/s, SNR (M,) dB and the drop counts (:data:`DROP_REASONS`).
    """
    move = np.ascontiguousarray(planar, dtype=np.float64).reshape(-1, 3, 3)
    if not len(radar) == len(frames) == len(move):
        raise ValueError(f"transform_frames: {len(radar)} radar rows, {len(frames)} frames and {len(move)} "
                         f"planar transforms; one of each per frame")
    if len(radar) and not (0 <= min(radar) and max(radar) < min(len(extrinsics), len(gates))):
        raise ValueError(f"transform_frames: radar rows {list(radar)} outside the {len(extrinsics)}-row tables")
    radar = np.asarray(radar, dtype=np.int64)
    pts = (np.concatenate(frames, dtype=np.float64).reshape(-1, 5) if len(frames) else np.zeros((0, 5)))
    sizes = np.array([len(f) for f in frames], dtype=np.int64)
    xyz, origin, row, doppler, snr, counts = _transform_frames(
        pts, sizes, radar, np.ascontiguousarray(extrinsics, dtype=np.float64), move,
        np.ascontiguousarray(gates, dtype=np.float64))
    return xyz, origin, row, doppler, snr, dict(zip(DROP_REASONS, (int(c) for c in counts)))


@kernel
def _transform_frames(pts, sizes, radar, ext, move, gates):
    """Kernel of :func:`transform_frames`: ``pts`` (P, 5) the frames one after the other
    (``sizes`` (F,) rows each); drop counts in the order of :data:`DROP_REASONS`."""
    n = pts.shape[0]
    xyz = np.empty((n, 3))
    origin = np.empty((n, 3))
    row_of = np.empty(n, dtype=np.int64)
    doppler = np.empty(n)
    snr = np.empty(n)
    counts = np.zeros(3, dtype=np.int64)
    full = np.empty((3, 4))
    m, row = 0, 0
    for f in range(sizes.shape[0]):
        e = radar[f]
        # the planar move after the extrinsic as one 3 x 4 transform (z is the extrinsic's exactly);
        # its last column is the radar position moved like the points
        for i in range(2):
            for j in range(4):
                full[i, j] = move[f, i, 0] * ext[e, 0, j] + move[f, i, 1] * ext[e, 1, j]
            full[i, 3] += move[f, i, 2]
        for j in range(4):
            full[2, j] = ext[e, 2, j]
        lo, hi, bottom, top = gates[e, 0], gates[e, 1], gates[e, 2], gates[e, 3]
        for r in range(row, row + sizes[f]):
            x, y, z, dop = pts[r, X], pts[r, Y], pts[r, Z], pts[r, DOPPLER]
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z) and np.isfinite(dop)):
                counts[0] += 1
                continue
            rng = math.hypot(x, y)
            if not (rng >= lo and rng <= hi):
                counts[1] += 1
                continue
            zb = full[2, 0] * x + full[2, 1] * y + full[2, 2] * z + full[2, 3]
            if not (zb >= bottom and zb <= top):
                counts[2] += 1
                continue
            xyz[m, 0] = full[0, 0] * x + full[0, 1] * y + full[0, 2] * z + full[0, 3]
            xyz[m, 1] = full[1, 0] * x + full[1, 1] * y + full[1, 2] * z + full[1, 3]
            xyz[m, 2] = zb
            origin[m, 0], origin[m, 1], origin[m, 2] = full[0, 3], full[1, 3], full[2, 3]
            row_of[m] = e
            doppler[m], snr[m] = dop, pts[r, SNR]
            m += 1
        row += sizes[f]
    return xyz[:m].copy(), origin[:m].copy(), row_of[:m].copy(), doppler[:m].copy(), snr[:m].copy(), counts


def robot_geometry(robot: Robot) -> dict[str, RadarGeometry]:
    """Every radar of ``robot`` by name, with its index in ``robot.radars``."""
    return {r.name: RadarGeometry(r.name, k, robot.extrinsic(r.name), tuple(r.range_window),
                                  tuple(r.height_band))
            for k, r in enumerate(robot.radars)}


@functools.cache
def warm_kernels() -> None:
    """Load this module's compiled kernels (numba's on-disk cache; a compile on the very first run)
    on tiny inputs, once per process. The frame path's owners (Merger, Accumulator) call it when
    built, so no frame pays for it: the first kernel a process runs costs ~0.5 s CPU of numba
    start-up, each further one a few ms."""
    apply_frames([], [], np.zeros((0, 3, 3)))
    transform_frames(np.zeros((0, 4, 4)), np.zeros((0, 4)), np.zeros(0, dtype=np.int64), [], np.zeros((0, 3, 3)))
    transform_xy_blocks(np.zeros((0, 3, 3)), np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
