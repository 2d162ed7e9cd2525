"""Read-only sequence views over a :class:`~mmwave_slam.backend.spill_rows.SpillRows` table.

A structure that used to keep one Python object per keyframe / factor / update in a list keeps one
float64 row per item in a ``SpillRows`` instead (old rows on disk, RAM bounded), and gives readers the
list they had as a view: :class:`RowSequence` turns row ``i`` back into the object (``make(i, row)``)
unless ``live(i)`` still has the original (e.g. the newest keyframe, an active factor);
:class:`FloatColumn` is a sequence of the floats of a one-column table that numpy reads as an array.
Iteration reads the table chunk by chunk (an end-of-run reader touches each spilled chunk once).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Callable, Generic, TypeVar

import numpy as np

from mmwave_slam.backend.spill_rows import SpillRows

T = TypeVar("T")


class RowSequence(Sequence, Generic[T]):
    """Item ``i`` = ``live(i)`` when that is not None, else ``make(i, row i)`` (a fresh object)."""

    def __init__(self, rows: SpillRows, make: Callable[[int, np.ndarray], T],
                 live: Callable[[int], T | None] | None = None):
        self._rows, self._make, self._live = rows, make, live

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, index):
        n = len(self._rows)
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(n))]
        index = int(index)
        if not -n <= index < n:
            raise IndexError(f"item {index} of {n}")
        index %= n
        got = self._live(index) if self._live is not None else None
        return got if got is not None else self._make(index, self._rows.row(index))

    def __iter__(self):
        rows, n = self._rows, len(self._rows)
        for start in range(0, n, rows.chunk):
            block = rows.array(start, min(n, start + rows.chunk))
            for k, row in enumerate(block):
                got = self._live(start + k) if self._live is not None else None
                yield got if got is not None else self._make(start + k, row.copy())


class FloatColumn(Sequence):
    """The floats of a one-column :class:`SpillRows` as a sequence; ``np.asarray`` gives them all."""

    def __init__(self, rows: SpillRows):
        if rows.width != 1:
            raise ValueError(f"FloatColumn needs a one-column table, got width {rows.width}")
        self._rows = rows

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, index):
        if isinstance(index, slice):
            start, stop, step = index.indices(len(self._rows))
            return self._rows.array(start, stop)[::step, 0].tolist() if step > 0 else \
                [self[i] for i in range(start, stop, step)]
        return float(self._rows.row(int(index))[0])

    def __iter__(self):
        return iter(self._rows.column(0).tolist())

    def __array__(self, dtype=None, copy=None):
        out = self._rows.column(0)
        return out if dtype is None else out.astype(dtype)
