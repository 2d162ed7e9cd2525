"""The pose graph's factor records: live objects for the factors it holds, one spilled row for every factor.

Every factor :class:`~mmwave_slam.backend.graph.PoseGraph` was given gets a :class:`FactorRecord` (id
0, 1, ... in order). While the factor is queued, in iSAM2 or queued for removal, its record (with the
gtsam factor objects) is kept in :attr:`FactorLog.live`; once it is out of the graph for good (removed
by an update, discarded by a rollback or before its update) only its row in a
:class:`~mmwave_slam.backend.spill_rows.SpillRows` table remains: kind, keys, measurement and
covariance (lossless float64). A long run's reduced graph replaces a fused edge per attached keyframe,
so RAM now grows with the factors the graph holds, not with every factor it ever had. A live record
is small too (slots: id, kind, keys, the gtsam objects, slot, flags, ~0.25 kB): its measurement and
covariance are read back from its row when asked (the online path never asks).
:attr:`FactorLog.records` is the old ``records`` list as a read-only sequence: item ``id`` is the live
record, or one rebuilt from its row (``factor``, ``gaussian``, ``slot`` None, ``active`` False).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from mmwave_slam.backend.row_views import RowSequence
from mmwave_slam.backend.spill_rows import SpillRows

KINDS = ("prior", "wheel", "icp", "doppler", "loop", "odometry")
#: row layout: kind index, key i, key j (NaN for a prior), measured (x, y, yaw), covariance (9, row-major), robust
WIDTH = 16


@dataclass(eq=False, slots=True)
class FactorRecord:
    """A factor the graph holds or held: ``kind`` in :data:`KINDS`, keys, ``slot`` in iSAM2 (None
    until updated); its measurement (x, y, yaw) and covariance in gtsam's tangent (m^2, rad^2) are
    read from its row (:attr:`measured`, :attr:`covariance`: fresh arrays)."""

    id: int
    kind: str
    keys: tuple[int, ...]
    robust: bool
    factor: gtsam.NonlinearFactor | None        # None once removed from iSAM2 (memory freed)
    gaussian: gtsam.NonlinearFactor | None
    slot: int | None = None
    active: bool = True
    rows: SpillRows | None = field(default=None, repr=False)

    @property
    def measured(self) -> np.ndarray:
        return self.rows.row(self.id)[3:6]

    @property
    def covariance(self) -> np.ndarray:
        return self.rows.row(self.id)[6:15].reshape(3, 3)


def _row(kind: str, keys: tuple[int, ...], measured, covariance, robust: bool) -> tuple[float, ...]:
    """The row of a factor (a tuple: one conversion when it is written into the table)."""
    j = keys[1] if len(keys) > 1 else np.nan
    return (KINDS.index(kind), keys[0], j, *np.reshape(measured, 3).tolist(), *np.reshape(covariance, 9).tolist(),
            robust)


class FactorLog:
    """Factor records by id (see the module doc)."""

    def __init__(self, chunk: int = 4096):
        self._rows = SpillRows(WIDTH, chunk, prefix="mmwave-factors-")
        self.live: dict[int, FactorRecord] = {}    # id -> record of a factor still queued / in iSAM2, in id order
        self.records = RowSequence(self._rows, self._record, self.live.get)

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, kind, keys, measured, covariance, robust, factor, gaussian) -> FactorRecord:
        """A new record with the next id (live)."""
        rec = FactorRecord(len(self._rows), kind, keys, bool(robust), factor, gaussian, rows=self._rows)
        self._rows.append(_row(kind, keys, measured, covariance, robust))
        self.live[rec.id] = rec
        return rec

    def get(self, factor_id: int) -> FactorRecord | None:
        """The live record ``factor_id`` (None when it is out of the graph for good or unknown)."""
        return self.live.get(factor_id)

    def drop(self, rec: FactorRecord) -> None:
        """The factor is out of the graph for good: forget its objects (its row stays)."""
        rec.active = False
        rec.factor = rec.gaussian = None
        self.live.pop(rec.id, None)

    def _record(self, index: int, row: np.ndarray) -> FactorRecord:
        """A record rebuilt from its row (the factor is out of the graph)."""
        keys = (int(row[1]),) if np.isnan(row[2]) else (int(row[1]), int(row[2]))
        return FactorRecord(index, KINDS[int(row[0])], keys, bool(row[15]), None, None, None, False, self._rows)

    def close(self) -> None:
        """Delete the scratch file of the spilled rows."""
        self._rows.close()
