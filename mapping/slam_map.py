"""The occupancy grid kept in step with the pose graph.

:class:`SlamMap` listens to a :class:`~mmwave_slam.backend.pipeline.SlamPipeline`: each new
keyframe's scan is drawn at its graph pose, and when the graph moves keyframes (a loop closed, or
the periodic refresh) only those that moved beyond the grid's thresholds are re-drawn
(:meth:`~mmwave_slam.mapping.grid.OccupancyGrid.update_poses`). Radar points are rays from their
radar (``config.grid.radar``); laser points (radar index -1) use ``config.grid.laser`` but carry
only their returns. Poses (x m, y m, yaw rad) of base_link in ``map``; scans in base_link.

Scans are not kept here: attached to a pipeline, the map reads a keyframe's scan from the
pipeline's scan store whenever it draws it (``SlamPipeline.keyframe_scan``); a scan given to
:meth:`SlamMap.add` directly is kept in memory. The grid keeps no per-keyframe contribution either
(it recomputes it from the scan to re-draw), so the map's memory is the grid and a pose per keyframe.

Drawing is deferred: the listeners only record scans and poses, and the work is done when the
grid is read (:attr:`SlamMap.grid`, :meth:`SlamMap.save`). A reader therefore always sees every
keyframe at its newest pose, while an offline run that reads the map once draws each keyframe
once instead of once per loop closure (docs/performance.md "Pipeline profile").
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.mapping.config import MappingConfig
from mmwave_slam.mapping.grid import OccupancyGrid, Rays
from mmwave_slam.mapping.map_io import save_map


class SlamMap:
    """An :class:`OccupancyGrid` of keyframes (key -> scan) that follows the graph's poses."""

    def __init__(self, config: MappingConfig | None = None):
        self.config = config or MappingConfig()
        self._grid = OccupancyGrid(self.config.grid)
        self.scans: dict[int, Callable[[], MergedScan]] = {}   # key -> its scan (read when drawn)
        self._pipeline = None
        self.redrawn = 0        # keyframes re-drawn at a moved pose (update_poses)
        self.draws = 0          # keyframe drawings in total (new + re-drawn): the work done
        self._new: dict[int, np.ndarray] = {}      # key -> pose: recorded, not drawn yet
        self._moved: dict[int, np.ndarray] = {}    # key -> newest pose of a drawn keyframe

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
        return len(self._new) + len(self._moved)

    def on_keyframe(self, update) -> None:
        """Record a new keyframe (a KeyframeUpdate: ``key``, ``pose``, ``keyframe.scan``); attached to
        a pipeline, its scan is read from the pipeline's store when drawn."""
        pipe = self._pipeline
        if pipe is not None and hasattr(pipe, "keyframe_scan"):
            self.add(update.key, update.pose, lambda k=update.key: pipe.keyframe_scan(k))
        else:
            self.add(update.key, update.pose, update.keyframe.scan)

    def add(self, key: int, pose, scan: MergedScan | Callable[[], MergedScan]) -> None:
        """Record keyframe ``key``'s scan (or a callable returning it, called whenever it is drawn)
        at ``pose`` (replaces an earlier drawing of the same key)."""
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        if not np.isfinite(pose).all():
            raise ValueError(f"keyframe pose must be finite, got {pose.tolist()}")
        self.scans[key] = scan if callable(scan) else (lambda s=scan: s)
        self._moved.pop(key, None)
        self._new[key] = pose.copy()

    def on_poses_changed(self, poses: dict[int, np.ndarray]) -> None:
        """Move the keyframes to new poses (unknown keys ignored); when drawn, only those that moved
        beyond the grid's thresholds are re-drawn."""
        for key, pose in poses.items():
            if key not in self.scans:
                continue
            pose = np.asarray(pose, dtype=np.float64).reshape(3).copy()
            if key in self._new:
                self._new[key] = pose
            else:
                self._moved[key] = pose

    def flush(self) -> None:
        """Do the pending drawing: re-draw moved keyframes, then draw the new ones."""
        if self._moved:
            moved, self._moved = self._moved, {}
            n = len(self._grid.update_poses(moved))
            self.redrawn += n
            self.draws += n
        if self._new:
            new, self._new = self._new, {}
            for key, pose in new.items():
                _draw(self._grid, key, pose, self.scans[key], self.config)
            self.draws += len(new)

    def redraw(self, poses: dict[int, np.ndarray]) -> OccupancyGrid:
        """A new grid with every keyframe drawn at ``poses`` (keys missing there are left out);
        e.g. the poses aligned to a ground-truth frame for scoring."""
        grid = OccupancyGrid(self.config.grid)
        for key, scan in self.scans.items():
            if key in poses:
                _draw(grid, key, poses[key], scan, self.config)
        return grid

    def save(self, stem: str | Path, grid: OccupancyGrid | None = None) -> Path:
        """Write ``<stem>.pgm/.yaml/.png`` (map_server) of this map (or ``grid``); returns the yaml path.
        Raises ValueError when nothing was drawn."""
        grid = grid or self.grid
        if grid.shape[0] == 0:
            raise ValueError("the map is empty: no keyframe was drawn")
        labels = grid.labels(self.config.export)
        return save_map(labels, grid.origin, grid.resolution, stem, self.config.export)


def _draw(grid: OccupancyGrid, key: int, pose, scan: Callable[[], MergedScan], config: MappingConfig) -> None:
    """Draw keyframe ``key`` at ``pose``; the grid calls back for the rays when it re-draws it."""
    first = scan()
    laser = bool((first.radar < 0).any())
    if not laser and config.grid.skip_moving:
        grid.dropped["moving"] += int(np.count_nonzero(first.moving))
    grid.integrate_source(pose, lambda: _rays(scan(), config), config.grid.laser if laser else config.grid.radar,
                          key)


def _rays(scan: MergedScan, config: MappingConfig) -> Rays:
    """Rays of a keyframe scan (base_link): radar points from their radar, moving ones skipped when
    ``skip_moving``; a scan with laser points (radar index -1) draws only those, never moving ones."""
    laser = scan.radar < 0
    if laser.any():
        keep = laser & ~scan.moving
    else:
        keep = ~np.asarray(scan.moving, dtype=bool) if config.grid.skip_moving else np.ones(len(scan), dtype=bool)
    return scan.origin[keep], scan.points[keep], np.ones(int(keep.sum()), dtype=bool)
