"""The wheel odometry's message history, with old messages spilled to an anonymous scratch file.

:class:`~mmwave_slam.backend.kinematics.WheelOdometry` answers ``pose(t)`` at any past time (the run's
outputs query every merged frame's time at the end), so it keeps every message: time (s), wheel rates
(left, right rad/s) and the integrated pose at it (x, y m, yaw rad, ``odom``). The newest ``keep`` to
``2 keep`` messages stay in flat ``array('d')`` buffers (the frame path's queries are recent: scalar
access, no numpy; no Python object per value, so the heap is not left full of holes when they spill);
the older ones go to a :class:`~mmwave_slam.backend.spill_rows.SpillRows` file in chunks of ``keep``
rows of six float64 (48 bytes a message, lossless: a value read back is the float written;
``SpillRows.spill_chunk``, so the table holds no RAM copy of them), and only each chunk's first time
stays in RAM. Reading an old message loads its chunk (one chunk cached: the end-of-run queries come
in time order).
"""

from __future__ import annotations

from array import array
from bisect import bisect_right

import numpy as np

from mmwave_slam.backend.spill_rows import SpillRows

ROW = 6   # t, w_left, w_right, x, y, yaw (float64 each)


class WheelHistory:
    """Messages by index 0, 1, ... (see the module doc); times strictly increasing (the caller checks)."""

    def __init__(self, keep: int = 16384):
        if keep < 1:
            raise ValueError(f"keep must be at least 1 message, got {keep}")
        self.keep = keep
        self.t = array("d")                             # recent messages' times, from index ``base``
        self._w = array("d")                            # their rates, 2 per message
        self._p = array("d")                            # their poses, 3 per message
        self.spilled = SpillRows(ROW, keep, prefix="mmwave-wheels-")   # messages 0 .. base - 1
        self._chunk_t0: list[float] = []                # first time of each spilled chunk
        self._cached: tuple[int, tuple[np.ndarray, np.ndarray]] | None = None

    def __len__(self) -> int:
        return self.base + len(self.t)

    @property
    def base(self) -> int:
        """Messages spilled to the file (the index of ``t[0]``)."""
        return self.spilled.ram_base

    @property
    def first_t(self) -> float:
        return self._chunk_t0[0] if self._chunk_t0 else self.t[0]

    @property
    def spilled_bytes(self) -> int:
        """Bytes in the scratch file."""
        return self.spilled.spilled_bytes

    def append(self, t: float, w: tuple[float, float], p: tuple[float, float, float]) -> None:
        """Add message (time s, rates rad/s, pose at it); spills the oldest ``keep`` once ``2 keep`` are held."""
        self.t.append(t)
        self._w.extend(w)
        self._p.extend(p)
        if len(self.t) >= 2 * self.keep:
            self._spill()

    def bisect(self, t: float) -> int:
        """Number of messages with time <= ``t`` (``bisect_right`` over every message time)."""
        if self.t and t >= self.t[0]:
            return self.base + bisect_right(self.t, t)
        c = bisect_right(self._chunk_t0, t) - 1
        if c < 0:
            return 0
        return c * self.keep + int(np.searchsorted(self._chunk(c)[0], t, side="right"))

    def time(self, k: int) -> float:
        return self.t[k - self.base] if k >= self.base else self._row(k)[0]

    def rates(self, k: int) -> tuple[float, float]:
        if k >= self.base:
            i = 2 * (k - self.base)
            return self._w[i], self._w[i + 1]
        r = self._row(k)
        return r[1], r[2]

    def pose(self, k: int) -> tuple[float, float, float]:
        if k >= self.base:
            i = 3 * (k - self.base)
            return self._p[i], self._p[i + 1], self._p[i + 2]
        r = self._row(k)
        return r[3], r[4], r[5]

    def last_pose(self) -> tuple[float, float, float]:
        """Pose at the newest message (at least one must be held)."""
        p = self._p
        return p[-3], p[-2], p[-1]

    def times(self, i0: int, i1: int) -> list[float]:
        """Times of messages ``i0 <= k < i1``."""
        if i0 >= self.base:
            return self.t[i0 - self.base: i1 - self.base].tolist()
        return [self.time(k) for k in range(i0, i1)]

    def close(self) -> None:
        """Delete the scratch file (the spilled messages are gone afterwards)."""
        self.spilled.close()
        self._cached = None

    # --- internals ---------------------------------------------------------------------------

    def _spill(self) -> None:
        n = self.keep
        rows = np.column_stack([np.frombuffer(self.t, count=n), np.frombuffer(self._w, count=2 * n).reshape(n, 2),
                                np.frombuffer(self._p, count=3 * n).reshape(n, 3)])
        self.spilled.spill_chunk(rows)
        self._chunk_t0.append(self.t[0])
        del self.t[:n], self._w[:2 * n], self._p[:3 * n]

    def _chunk(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """Spilled chunk ``c``: its times and rows (arrays)."""
        if self._cached is None or self._cached[0] != c:
            a = self.spilled.chunk_rows(c)
            self._cached = (c, (a[:, 0].copy(), a))
        return self._cached[1]

    def _row(self, k: int) -> list[float]:
        return self._chunk(k // self.keep)[1][k % self.keep].tolist()
