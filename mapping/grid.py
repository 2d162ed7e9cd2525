"""Log-odds occupancy grid drawn from keyframes, with vectorized ray casting.

Frames and units: the grid lives in the ``map`` frame, rows = y (row 0 = lowest y), columns = x;
cell ``(i, j)`` covers ``[j res, (j+1) res) x [i res, (i+1) res)`` in global cell indices, so two
grids of one resolution share cell boundaries. Poses are ``(x m, y m, yaw rad)`` of ``base_link``
in ``map``; scans are in ``base_link``.

Ray model (per sensor, :class:`~mmwave_slam.mapping.config.RayModel`): a ray from the sensor to a
return frees the cells it crosses up to ``free_margin`` before the return (never the return's own
cell) and adds ``l_occupied`` at the return's cell. A ray without a return frees space only when
``miss_clears`` (a lidar max-range beam, up to ``miss_range``); a radar reports no misses and its
silence is not free space (``miss_clears: false``).

Drawing: every drawing goes through the stateless :meth:`OccupancyGrid.draw` (rays at a pose, added
with sign +1 or subtracted with -1); the grid keeps nothing of it. A keyframe's contribution (sparse
cells + summed log-odds, ~2-5x the size of the scan) is never kept: to move a keyframe, its
contribution at the old pose is recomputed from the rays (the same deterministic computation, so the
same cells and values) and subtracted, and the new one added, when it moved by more than
``pose_threshold`` / ``angle_threshold`` (:meth:`OccupancyGrid.moved`).

Keyframe ids: the convenience API (:meth:`OccupancyGrid.integrate`, ``integrate_rays``,
``integrate_source``, ``remove``, ``update_poses``, ``keyframe_ids``, ``pose``) keeps per id the pose
it is drawn at and a ray source (~300 B a keyframe, in RAM): the rays given to ``integrate_rays``, or a
callable (``integrate_source``) that rebuilds them, e.g. from a keyframe store on disk. A caller with
many keyframes keeps those itself and calls :meth:`OccupancyGrid.draw` (the SLAM map keeps them in a
scratch-file table, :class:`~mmwave_slam.mapping.slam_map.SlamMap`). The grid stores the
UNCLAMPED sum of all contributions; ``l_min`` / ``l_max`` clamp it when it is read. The sum is
therefore independent of the order of integration and removal, and an incremental update equals a
full redraw exactly (up to float rounding). The price: a cell seen free very often needs as many
hits to turn occupied again (the static-world assumption; moving points are dropped upstream by
the Doppler check, ``skip_moving``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.io.events import LaserScan
from mmwave_slam.mapping.config import ExportConfig, GridConfig, RayModel

UNKNOWN, FREE, OCCUPIED = -1, 0, 1          # values of the int8 label grids
_OFF = 1 << 21                              # cell indices are packed as (i + _OFF) << 22 | (j + _OFF)
_GROW_CELLS = 64                            # allocation chunk when the grid grows (cells per side)


def pack(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Pack global cell indices (|i|, |j| < 2**21) into one int64 key per cell."""
    i, j = np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64)
    if i.size and (np.abs(i).max() >= _OFF or np.abs(j).max() >= _OFF):
        raise ValueError(f"cell index beyond +-{_OFF}: the map is too large for its resolution")
    return ((i + _OFF) << 22) | (j + _OFF)


def unpack(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pack`: (i, j) global cell indices."""
    return (key >> 22) - _OFF, (key & ((1 << 22) - 1)) - _OFF


def se2_apply(pose, xy: np.ndarray) -> np.ndarray:
    """Points (N,2) in base_link -> map, with pose (x, y, yaw) of base_link in map."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return xy @ np.array([[c, s], [-s, c]]) + np.asarray(pose[:2], dtype=np.float64)


def ray_contribution(origins: np.ndarray, ends: np.ndarray, hit: np.ndarray, model: RayModel,
                     config: GridConfig) -> tuple[np.ndarray, np.ndarray]:
    """Log-odds contribution of rays ``origins -> ends`` ((N,2) m, map frame).

    ``hit[k]`` says ray k ended at a return; for a miss ``ends`` only gives the direction. Returns
    unique packed cell keys and the summed log-odds per cell. Each ray frees a cell at most once.
    """
    res = config.resolution
    d = ends - origins
    length = np.hypot(d[:, 0], d[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(length[:, None] > 0, d / length[:, None], 0.0)
    if model.miss_clears:
        free_len = np.where(hit, np.maximum(length - model.free_margin, 0.0), model.miss_range or 0.0)
    else:
        free_len = np.where(hit, np.maximum(length - model.free_margin, 0.0), 0.0)
    step = res * config.step_fraction
    n = np.ceil(free_len / step).astype(np.int64)
    total = int(n.sum())
    ray = np.repeat(np.arange(len(n)), n)
    start = np.cumsum(n) - n
    t = (np.arange(total) - np.repeat(start, n)) * step
    p = origins[ray] + unit[ray] * t[:, None]
    ci, cj = np.floor(p[:, 1] / res).astype(np.int64), np.floor(p[:, 0] / res).astype(np.int64)
    hi, hj = np.floor(ends[:, 1] / res).astype(np.int64), np.floor(ends[:, 0] / res).astype(np.int64)
    # a straight ray enters each cell once: a cell repeats only in consecutive samples of one ray
    new = np.ones(total, dtype=bool)
    new[1:] = (ci[1:] != ci[:-1]) | (cj[1:] != cj[:-1]) | (ray[1:] != ray[:-1])
    own = hit[ray] & (ci == hi[ray]) & (cj == hj[ray])          # never free the return's own cell
    keep = new & ~own
    keys = np.concatenate([pack(ci[keep], cj[keep]), pack(hi[hit], hj[hit])])
    vals = np.concatenate([np.full(int(keep.sum()), config.l_free), np.full(int(hit.sum()), config.l_occupied)])
    cells, inverse = np.unique(keys, return_inverse=True)
    return cells, np.bincount(inverse, weights=vals, minlength=len(cells))


Rays = tuple[np.ndarray, np.ndarray, np.ndarray]     # origins (N,2|3), ends (N,2|3) m base_link, hit (N,) bool


@dataclass(eq=False)
class _Keyframe:
    pose: np.ndarray                    # (3,) pose it is drawn at
    rays: Callable[[], Rays]            # the keyframe's rays, unfiltered (filtered on every use)
    model: RayModel


class OccupancyGrid:
    """A growable log-odds grid built from keyframes (see the module docstring for the model)."""

    def __init__(self, config: GridConfig | None = None):
        self.config = config or GridConfig()
        self.resolution = self.config.resolution
        self._sum = np.zeros((0, 0))
        self._i0 = 0
        self._j0 = 0
        self._keyframes: dict[int, _Keyframe] = {}
        self._next_id = 0
        #: points not drawn, by reason (every dropped point is counted)
        self.dropped = {"non_finite": 0, "moving": 0, "max_range": 0}

    # --- geometry of the array ---------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) cells."""
        return self._sum.shape  # type: ignore[return-value]

    @property
    def origin(self) -> tuple[float, float]:
        """Map-frame corner (x0, y0) m of cell (0, 0), the lower-left corner of the grid."""
        return self._j0 * self.resolution, self._i0 * self.resolution

    @property
    def keyframe_ids(self) -> list[int]:
        return list(self._keyframes)

    def pose(self, keyframe_id: int) -> np.ndarray:
        """The pose (x, y, yaw) keyframe ``keyframe_id`` is currently drawn at."""
        return self._keyframes[keyframe_id].pose.copy()

    def _ensure(self, i: np.ndarray, j: np.ndarray) -> None:
        h, w = self.shape
        lo_i, hi_i, lo_j, hi_j = int(i.min()), int(i.max()), int(j.min()), int(j.max())
        if h and lo_i >= self._i0 and hi_i < self._i0 + h and lo_j >= self._j0 and hi_j < self._j0 + w:
            return
        if h:
            lo_i, hi_i = min(lo_i, self._i0), max(hi_i, self._i0 + h - 1)
            lo_j, hi_j = min(lo_j, self._j0), max(hi_j, self._j0 + w - 1)
        lo_i, lo_j = lo_i - _GROW_CELLS, lo_j - _GROW_CELLS
        new = np.zeros((hi_i + _GROW_CELLS - lo_i + 1, hi_j + _GROW_CELLS - lo_j + 1))
        if h:
            new[self._i0 - lo_i:self._i0 - lo_i + h, self._j0 - lo_j:self._j0 - lo_j + w] = self._sum
        self._sum, self._i0, self._j0 = new, lo_i, lo_j

    def _filter(self, rays: Rays, model: RayModel, count: bool) -> Rays:
        """Rays as float64 (N,2) with non-finite ones and returns beyond ``model.max_range`` removed
        (counted in :attr:`dropped` when ``count``: the first drawing of a keyframe)."""
        origins = np.asarray(rays[0], dtype=np.float64)[:, :2]
        ends = np.asarray(rays[1], dtype=np.float64)[:, :2]
        hit = np.asarray(rays[2], dtype=bool)
        ok = np.isfinite(origins).all(axis=1) & np.isfinite(ends).all(axis=1)
        far = np.zeros_like(ok)
        if model.max_range is not None:
            far = ok & hit & (np.hypot(*(ends - origins).T) > model.max_range)
        if count:
            self.dropped["non_finite"] += int(np.count_nonzero(~ok))
            self.dropped["max_range"] += int(np.count_nonzero(far))
        ok &= ~far
        return origins[ok], ends[ok], hit[ok]

    def draw(self, pose, rays: Rays, model: RayModel, sign: float = 1.0, count: bool = False) -> None:
        """Add (``sign`` +1) or subtract (-1) the contribution of ``rays`` (base_link, as for
        :meth:`integrate_rays`) drawn at ``pose`` (x m, y m, yaw rad in ``map``), computed now.

        The stateless primitive every drawing goes through: the grid remembers nothing of it, so a
        caller that keeps its keyframes' poses elsewhere (:class:`~mmwave_slam.mapping.slam_map.SlamMap`)
        undraws one by calling it again with the same rays, model and pose and ``sign=-1``. ``count``:
        count the dropped rays in :attr:`dropped` (the first drawing of a keyframe only).
        """
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        if not np.isfinite(pose).all():
            raise ValueError(f"keyframe pose must be finite, got {pose.tolist()}")
        origins, ends, hit = self._filter(rays, model, count)
        cells, values = ray_contribution(se2_apply(pose, origins), se2_apply(pose, ends), hit, model, self.config)
        if len(cells) == 0:
            return
        i, j = unpack(cells)
        self._ensure(i, j)
        self._sum[i - self._i0, j - self._j0] += sign * values     # keys are unique per keyframe

    def moved(self, drawn: np.ndarray, new: np.ndarray) -> np.ndarray:
        """Whether keyframes drawn at poses ``drawn`` ((N, 3) or (3,)) moved to ``new`` more than
        ``pose_threshold`` m or turned more than ``angle_threshold`` rad: those are re-drawn."""
        drawn, new = np.asarray(drawn, dtype=np.float64), np.asarray(new, dtype=np.float64)
        dyaw = np.abs((new[..., 2] - drawn[..., 2] + np.pi) % (2 * np.pi) - np.pi)
        near = np.hypot(new[..., 0] - drawn[..., 0], new[..., 1] - drawn[..., 1]) <= self.config.pose_threshold
        return ~(near & (dyaw <= self.config.angle_threshold))

    def _apply(self, kf: _Keyframe, sign: float, count: bool = False) -> None:
        """Add (sign +1) or subtract (-1) the contribution of ``kf`` at ``kf.pose``, computed now."""
        self.draw(kf.pose, kf.rays(), kf.model, sign, count)

    # --- integration -------------------------------------------------------------------------
    def integrate_rays(self, pose, origins: np.ndarray, ends: np.ndarray, hit: np.ndarray,
                       model: RayModel, keyframe_id: int | None = None) -> int:
        """Draw rays (base_link (N,2) m) of one keyframe at ``pose``; returns its id.

        Rays with a non-finite coordinate, or whose return lies beyond ``model.max_range``, are
        dropped and counted in :attr:`dropped`. Re-using an id replaces that keyframe. The kept
        rays stay in memory for re-drawing (use :meth:`integrate_source` to keep them elsewhere).
        """
        kept = self._filter((origins, ends, hit), model, count=True)
        return self._add(pose, lambda: kept, model, keyframe_id, count=False)

    def integrate_source(self, pose, rays: Callable[[], Rays], model: RayModel,
                         keyframe_id: int | None = None) -> int:
        """Draw a keyframe whose rays (base_link, as for :meth:`integrate_rays`) ``rays()`` returns;
        the grid keeps only the callable and calls it again whenever the keyframe is re-drawn or
        removed (it must return the same rays every time). Returns the keyframe's id."""
        return self._add(pose, rays, model, keyframe_id, count=True)

    def _add(self, pose, rays: Callable[[], Rays], model: RayModel, keyframe_id: int | None, count: bool) -> int:
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        if not np.isfinite(pose).all():
            raise ValueError(f"keyframe pose must be finite, got {pose.tolist()}")
        if keyframe_id is None:
            keyframe_id = self._next_id
        if keyframe_id in self._keyframes:
            self.remove(keyframe_id)
        self._next_id = max(self._next_id, keyframe_id + 1)
        kf = _Keyframe(pose.copy(), rays, model)
        self._apply(kf, +1.0, count)
        self._keyframes[keyframe_id] = kf
        return keyframe_id

    def integrate(self, pose, scan: MergedScan, keyframe_id: int | None = None) -> int:
        """Draw a merged (keyframe) scan at ``pose`` (x, y, yaw of base_link in map); returns its id.

        Every point is a ray from its true radar origin (``scan.origin``); points flagged moving
        are skipped when ``skip_moving`` (counted in :attr:`dropped`).
        """
        keep = np.ones(len(scan), dtype=bool)
        if self.config.skip_moving:
            keep = ~np.asarray(scan.moving, dtype=bool)
            self.dropped["moving"] += int(np.count_nonzero(~keep))
        return self.integrate_rays(pose, scan.origin[keep], scan.points[keep], np.ones(int(keep.sum()), bool),
                                   self.config.radar, keyframe_id)

    def integrate_laser(self, pose, scan: LaserScan, sensor_pose, range_max: float,
                        keyframe_id: int | None = None) -> int:
        """Draw a planar laser scan; ``sensor_pose`` (x, y, yaw) of the laser in base_link.

        Beams with a non-finite range or a range >= ``range_max`` (m) are misses: they free space
        up to ``laser.miss_range`` only when ``laser.miss_clears``.
        """
        r = np.asarray(scan.ranges, dtype=np.float64)
        angle = scan.angle_min + scan.angle_increment * np.arange(len(r)) + sensor_pose[2]
        hit = np.isfinite(r) & (r < range_max)
        reach = np.where(hit, r, 1.0)
        origin = np.asarray(sensor_pose[:2], dtype=np.float64)
        ends = origin + reach[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
        return self.integrate_rays(pose, np.broadcast_to(origin, ends.shape), ends, hit, self.config.laser,
                                   keyframe_id)

    def remove(self, keyframe_id: int) -> None:
        """Subtract a keyframe's contribution and forget it (KeyError if unknown)."""
        self._apply(self._keyframes.pop(keyframe_id), -1.0)

    def update_poses(self, poses: dict[int, object]) -> list[int]:
        """Move keyframes to new poses (id -> (x, y, yaw)); re-draws only those that moved more than
        ``pose_threshold`` m or turned more than ``angle_threshold`` rad from the pose they are drawn
        at. Returns the re-drawn ids. Unknown ids raise KeyError."""
        redrawn = []
        for kid, new in poses.items():
            kf = self._keyframes[kid]
            new = np.asarray(new, dtype=np.float64).reshape(3)
            if not self.moved(kf.pose, new):
                continue
            self._apply(kf, -1.0)
            kf.pose = new.copy()
            self._apply(kf, +1.0)
            redrawn.append(kid)
        return redrawn

    # --- reading -----------------------------------------------------------------------------
    def log_odds(self) -> np.ndarray:
        """(H, W) log-odds clamped to [l_min, l_max]; 0 = never observed (or balanced)."""
        return np.clip(self._sum, self.config.l_min, self.config.l_max)

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Clamped log-odds at map-frame points (N,2) m; 0 outside the grid."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        i = np.floor(xy[:, 1] / self.resolution).astype(np.int64) - self._i0
        j = np.floor(xy[:, 0] / self.resolution).astype(np.int64) - self._j0
        h, w = self.shape
        ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        out = np.zeros(len(xy))
        out[ok] = np.clip(self._sum[i[ok], j[ok]], self.config.l_min, self.config.l_max)
        return out

    def probability(self) -> np.ndarray:
        """(H, W) occupancy probability 1 - 1 / (1 + exp(l))."""
        return 1.0 / (1.0 + np.exp(-self.log_odds()))

    def labels(self, export: ExportConfig | None = None) -> np.ndarray:
        """(H, W) int8 trinary map: OCCUPIED where p > occupied_thresh, FREE where p < free_thresh,
        else UNKNOWN (map_server's trinary rule)."""
        export = export or ExportConfig()
        return probability_labels(self.probability(), export)


def probability_labels(p: np.ndarray, export: ExportConfig) -> np.ndarray:
    """Trinary int8 labels of an occupancy-probability grid (map_server thresholds)."""
    out = np.full(p.shape, UNKNOWN, dtype=np.int8)
    out[p > export.occupied_thresh] = OCCUPIED
    out[p < export.free_thresh] = FREE
    return out
