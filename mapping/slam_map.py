"""The occupancy grid kept in step with the pose graph.

:class:`SlamMap` listens to a :class:`~mmwave_slam.backend.pipeline.SlamPipeline`: each new
keyframe's scan is drawn at its graph pose, and when the graph moves keyframes (a loop closed, or
the periodic refresh) only those that moved beyond the grid's thresholds are re-drawn
(:meth:`~mmwave_slam.mapping.grid.OccupancyGrid.moved`). Radar points are rays from their
radar (``config.grid.radar``); laser points (radar index -1) use ``config.grid.laser`` but carry
only their returns. Poses (x m, y m, yaw rad) of base_link in ``map``; scans in base_link.

Scans are not kept here: attached to a pipeline, the map reads a keyframe's scan from the
pipeline's scan store whenever it draws it (``SlamPipeline.keyframe_scan``); a scan given to
:meth:`SlamMap.add` directly is kept in memory. Nor does the grid keep anything per keyframe: the map
draws and undraws through the grid's stateless :meth:`~mmwave_slam.mapping.grid.OccupancyGrid.draw`
(recomputing a contribution from the scan to undo it) and keeps the pose each keyframe is drawn at
itself, so the map's RAM is the grid array (its area) and a bounded table, whatever the run's length
and however often the map is read.

Drawing is deferred: the listeners only record scans and poses, and the work is done when the
grid is read (:attr:`SlamMap.grid`, :meth:`SlamMap.save`). A reader therefore always sees every
keyframe at its newest pose (up to the grid's re-draw thresholds: a drawn keyframe moved by less
stays where it was drawn), while an offline run that reads the map once draws each keyframe
once instead of once per loop closure (docs/performance.md "Pipeline profile").

Per keyframe the map keeps one float64 row (x, y, yaw, state, drawn x, drawn y, drawn yaw) in a
:class:`~mmwave_slam.backend.spill_rows.SpillRows` table (old rows in a scratch file, RAM bounded on
a run of any length; a pose notification rewrites the rows it moves): the newest pose, the state
(not drawn yet / drawn / drawn and moved since) and the pose it is drawn at (NaN before its first
drawing). A read loads the rows from the oldest one with pending work on. Keys 0, 1, ... added in
order (the pipeline's) are their own row; another key gets a row through a small dict. Only scans
given to :meth:`SlamMap.add` directly are kept per key (in :attr:`SlamMap.scans`), and, until the
next read, the scan a drawn key recorded again was drawn with. Pending keyframes are drawn in row
order (= key order for the pipeline, as the insertion order before): first the moved ones
re-drawn, then the new ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from mmwave_slam.backend.spill_rows import SpillRows
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.mapping.config import MappingConfig
from mmwave_slam.mapping.grid import OccupancyGrid, Rays
from mmwave_slam.mapping.map_io import save_map


NEW, DRAWN, MOVED = 1.0, 2.0, 3.0   # row state: recorded not drawn / drawn / drawn, moved since (0: no keyframe)
POSE, STATE, DRAWN_AT = slice(0, 3), 3, slice(4, 7)   # row columns: newest pose, state, pose drawn at (NaN: never)
WIDTH = 7


class SlamMap:
    """An :class:`OccupancyGrid` of keyframes (key -> scan) that follows the graph's poses."""

    def __init__(self, config: MappingConfig | None = None, chunk: int = 4096):
        self.config = config or MappingConfig()
        self._grid = OccupancyGrid(self.config.grid)
        #: scans given to :meth:`add` directly (key -> callable); keys from the attached pipeline read its store
        self.scans: dict[int, Callable[[], MergedScan]] = {}
        self._pipeline = None
        self.redrawn = 0        # keyframes re-drawn at a moved pose (moved beyond the grid's thresholds)
        self.draws = 0          # keyframe drawings in total (new + re-drawn): the work done
        self._rows = SpillRows(WIDTH, chunk, prefix="mmwave-map-")   # per row: see POSE, STATE, DRAWN_AT
        self._seq = 0                           # keys 0 .. _seq - 1 are rows 0 .. _seq - 1
        self._other: dict[int, int] = {}        # any other key -> its row
        self._keys_of: dict[int, int] = {}      # row -> key for the rows in _other
        self._n_new = 0                         # rows in state NEW
        self._n_moved = 0                       # rows in state MOVED
        self._lo = 0                            # rows below are all DRAWN (flush reads from here)
        self._undraw: dict[int, Callable[[], MergedScan]] = {}   # drawn key recorded again -> the scan it is drawn with

    def attach(self, pipeline) -> "SlamMap":
        """Register this map's listeners on a SlamPipeline; returns self."""
        pipeline.on_keyframe.append(self.on_keyframe)
        pipeline.on_poses_changed.append(self.on_poses_changed)
        self._pipeline = pipeline
        return self

    @property
    def grid(self) -> OccupancyGrid:
        """The grid with every recorded keyframe drawn at its newest pose (pending work is done now)."""
        self.flush()
        return self._grid

    @property
    def pending(self) -> int:
        """Keyframes recorded but not drawn yet, plus drawn ones waiting for a pose update."""
        return self._n_new + self._n_moved

    def __len__(self) -> int:
        """Keyframes recorded."""
        return len(self._rows)

    def on_keyframe(self, update) -> None:
        """Record a new keyframe (a KeyframeUpdate: ``key``, ``pose``, ``keyframe.scan``); attached to
        a pipeline, its scan is read from the pipeline's store when drawn."""
        pipe = self._pipeline
        if pipe is not None and hasattr(pipe, "keyframe_scan"):
            self._record(update.key, update.pose)
            self.scans.pop(update.key, None)
        else:
            self.add(update.key, update.pose, update.keyframe.scan)

    def add(self, key: int, pose, scan: MergedScan | Callable[[], MergedScan]) -> None:
        """Record keyframe ``key``'s scan (or a callable returning it, called whenever it is drawn)
        at ``pose`` (replaces an earlier drawing of the same key)."""
        self._record(key, pose)
        self.scans[key] = scan if callable(scan) else (lambda s=scan: s)

    def _record(self, key: int, pose) -> None:
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        if not np.isfinite(pose).all():
            raise ValueError(f"keyframe pose must be finite, got {pose.tolist()}")
        row = self._row(key)
        if row is not None:                     # recorded before: newest pose, drawn (again) when read
            if key not in self._undraw and np.isfinite(self._rows.row(row)[DRAWN_AT]).all():
                self._undraw[key] = self._scan_of(key)    # its drawing is undone with the scan it was drawn with
            self._set_state(np.array([row]), NEW, pose[None])
            return
        row = len(self._rows)
        if key == row and not self._other:
            self._seq += 1
        else:
            self._other[key], self._keys_of[row] = row, key
        self._rows.append((pose[0], pose[1], pose[2], NEW, np.nan, np.nan, np.nan))
        self._n_new += 1

    def on_poses_changed(self, poses: dict[int, np.ndarray]) -> None:
        """Move the keyframes to new poses (unknown keys ignored); when drawn, only those that moved
        beyond the grid's thresholds are re-drawn."""
        if not poses or not len(self._rows):
            return
        keys = np.fromiter(poses.keys(), dtype=np.int64, count=len(poses))
        rows = np.where((keys >= 0) & (keys < self._seq), keys, -1)
        for i in np.flatnonzero(rows < 0) if self._other else ():
            rows[i] = self._other.get(int(keys[i]), -1)
        known = np.flatnonzero(rows >= 0)
        if known.size == 0:
            return
        new = np.array([np.asarray(poses[int(k)], dtype=np.float64).reshape(3) for k in keys[known]])
        self._set_state(rows[known], None, new)

    def flush(self) -> None:
        """Do the pending drawing: re-draw moved keyframes (those moved beyond the grid's thresholds
        since they were drawn, in row order), then draw the new ones (in row order)."""
        if not self.pending:
            return
        lo = self._lo
        table = self._rows.array(lo)
        grid = self._grid
        if self._n_moved:
            moved = np.flatnonzero(table[:, STATE] == MOVED)
            moved = moved[grid.moved(table[moved, DRAWN_AT], table[moved, POSE])]
            for r in moved:
                scan = self._scan_of(self._key(lo + r))()
                _draw(grid, table[r, DRAWN_AT], scan, self.config, -1.0)
                _draw(grid, table[r, POSE], scan, self.config, +1.0)
                table[r, DRAWN_AT] = table[r, POSE]
            self.redrawn += len(moved)
            self.draws += len(moved)
        new = np.flatnonzero(table[:, STATE] == NEW)
        for r in new:
            key = self._key(lo + r)
            if np.isfinite(table[r, DRAWN_AT]).all():      # drawn before (recorded again): undo that drawing
                _draw(grid, table[r, DRAWN_AT], self._undraw.pop(key, self._scan_of(key))(), self.config, -1.0)
            _draw(grid, table[r, POSE], self._scan_of(key)(), self.config, +1.0, first=True)
            table[r, DRAWN_AT] = table[r, POSE]
        self.draws += len(new)
        table[:, STATE] = np.where(table[:, STATE] > 0, DRAWN, 0.0)
        self._rows.assign(lo, table)
        self._n_new = self._n_moved = 0
        self._lo = len(self._rows)
        self._undraw.clear()

    def redraw(self, poses: dict[int, np.ndarray]) -> OccupancyGrid:
        """A new grid with every keyframe drawn at ``poses`` (keys missing there are left out);
        e.g. the poses aligned to a ground-truth frame for scoring."""
        grid = OccupancyGrid(self.config.grid)
        for r in range(len(self._rows)):
            key = self._key(r)
            if key in poses:
                _draw(grid, poses[key], self._scan_of(key)(), self.config, +1.0, first=True)
        return grid

    def drawn_pose(self, key: int) -> np.ndarray:
        """The pose (x, y, yaw) keyframe ``key`` is drawn at in :attr:`grid` now (pending work is not
        done: read :attr:`grid` first for the newest); KeyError for a key never drawn."""
        row = self._row(key)
        pose = None if row is None else self._rows.row(row)[DRAWN_AT]
        if pose is None or not np.isfinite(pose).all():
            raise KeyError(key)
        return pose

    @property
    def drawn_keys(self) -> list[int]:
        """Keys drawn in :attr:`grid` now, in row order (reads every row: for checks, not per frame)."""
        drawn = np.isfinite(self._rows.column(DRAWN_AT)).all(axis=1)
        return [self._key(r) for r in np.flatnonzero(drawn)]

    def save(self, stem: str | Path, grid: OccupancyGrid | None = None) -> Path:
        """Write ``<stem>.pgm/.yaml/.png`` (map_server) of this map (or ``grid``); returns the yaml path.
        Raises ValueError when nothing was drawn."""
        grid = grid or self.grid
        if grid.shape[0] == 0:
            raise ValueError("the map is empty: no keyframe was drawn")
        labels = grid.labels(self.config.export)
        return save_map(labels, grid.origin, grid.resolution, stem, self.config.export)

    # --- rows ---------------------------------------------------------------------------------

    def _row(self, key: int) -> int | None:
        if 0 <= key < self._seq:
            return int(key)
        return self._other.get(key)

    def _key(self, row: int) -> int:
        return int(row) if row < self._seq else self._keys_of[int(row)]

    def _scan_of(self, key: int) -> Callable[[], MergedScan]:
        if key in self.scans:
            return self.scans[key]
        pipe = self._pipeline
        return lambda: pipe.keyframe_scan(key)

    def _set_state(self, rows: np.ndarray, state: float | None, poses: np.ndarray) -> None:
        """Give ``rows`` their newest ``poses``; state NEW (a keyframe recorded again), or None: a
        pose update (NEW stays NEW, a drawn keyframe becomes MOVED)."""
        lo, hi = int(rows.min()), int(rows.max()) + 1
        block = self._rows.array(lo, hi)
        old = block[rows - lo, STATE]
        new = np.full(len(rows), state) if state is not None else np.where(old == NEW, NEW, MOVED)
        self._n_new += int(np.count_nonzero(new == NEW) - np.count_nonzero(old == NEW))
        self._n_moved += int(np.count_nonzero(new == MOVED) - np.count_nonzero(old == MOVED))
        block[rows - lo, POSE] = poses
        block[rows - lo, STATE] = new
        self._rows.assign(lo, block)
        self._lo = min(self._lo, lo)


def _draw(grid: OccupancyGrid, pose, scan: MergedScan, config: MappingConfig, sign: float,
          first: bool = False) -> None:
    """Add (``sign`` +1) or undo (-1) a keyframe scan's drawing at ``pose`` (the grid's stateless
    :meth:`~mmwave_slam.mapping.grid.OccupancyGrid.draw`); ``first``: its first drawing, whose dropped
    points are counted in ``grid.dropped``. A scan with laser points uses ``config.grid.laser``."""
    laser = bool((scan.radar < 0).any())
    if first and not laser and config.grid.skip_moving:
        grid.dropped["moving"] += int(np.count_nonzero(scan.moving))
    grid.draw(pose, _rays(scan, config), config.grid.laser if laser else config.grid.radar, sign, count=first)


def _rays(scan: MergedScan, config: MappingConfig) -> Rays:
    """Rays of a keyframe scan (base_link): radar points from their radar, moving ones skipped when
    ``skip_moving``; a scan with laser points (radar index -1) draws only those, never moving ones."""
    laser = scan.radar < 0
    if laser.any():
        keep = laser & ~scan.moving
    else:
        keep = ~np.asarray(scan.moving, dtype=bool) if config.grid.skip_moving else np.ones(len(scan), dtype=bool)
    return scan.origin[keep], scan.points[keep], np.ones(int(keep.sum()), dtype=bool)
