"""Merged scans kept on disk instead of in RAM: an append-only file + an LRU cache of decoded scans.

The pipeline owns one :class:`ScanStore`; every keyframe candidate's scan
(:class:`~mmwave_slam.frontend.scan.MergedScan`, ``base_link`` at its time, m / m/s / dB) is
written once under its candidate index, and the loop closer's submaps, the map drawing and the
``frontend.npz`` writer read it back by index. The file is a plain concatenation of the scans'
arrays, each field in its own dtype (lossless: a scan read back is bit-identical to the one
written). The index (scan index, byte offset, points, time per scan) is a
:class:`~mmwave_slam.backend.spill_rows.SpillRows` table: its newest rows in RAM, older ones in a
scratch file, so the store's RAM is bounded on a run of any length. Scans put in increasing index
order (the pipeline's candidates) are found by bisection (per spilled chunk: its first index, one
float per ``chunk`` scans); an index put out of order is kept in a small dict. The file lives in
a temporary directory deleted by :meth:`ScanStore.close` (or at exit), or in a given directory.

Reads and writes take a lock: the graph worker thread reads while the frame path writes.
"""

from __future__ import annotations

import bisect
import tempfile
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from mmwave_slam.backend.spill_rows import SpillRows
from mmwave_slam.frontend.scan import MergedScan

FILE_NAME = "scans.bin"
#: field, dtype on disk, columns (0 = 1-D); a scan's arrays are cast to these when written
FIELDS = (("points", np.float64, 3), ("origin", np.float64, 3), ("radar", np.int64, 0),
          ("doppler", np.float64, 0), ("snr", np.float64, 0), ("moving", np.bool_, 0),
          ("synthetic", np.bool_, 0))
BYTES_PER_POINT = sum(np.dtype(d).itemsize * max(c, 1) for _, d, c in FIELDS)
DEFAULT_CACHE = 64   # decoded scans kept: > 2 x submap_keyframes + 1 (one submap) with room for the newest


class ScanStore:
    """Scans by integer index, on disk; ``cache`` most recently used ones decoded in memory."""

    def __init__(self, directory: str | Path | None = None, cache: int = DEFAULT_CACHE, chunk: int = 4096):
        if cache < 1:
            raise ValueError(f"cache must hold at least one scan, got {cache}")
        self._tmp = tempfile.TemporaryDirectory(prefix="mmwave-scans-") if directory is None else None
        folder = Path(self._tmp.name if self._tmp is not None else directory)
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / FILE_NAME
        self._fh = self.path.open("w+b")
        self._size = 0
        self._rows = SpillRows(4, chunk, prefix="mmwave-scan-index-")   # index, byte offset, points, t s
        self._last = -np.inf                  # largest index put in order
        self._chunk_first: list[float] = []   # first index of each spilled chunk of rows
        self._unordered: dict[int, tuple[int, int, float]] = {}   # an index put below an earlier one -> row
        self._cache: OrderedDict[int, MergedScan] = OrderedDict()
        self._capacity = cache
        self._lock = threading.Lock()
        self.reads = 0          # scans decoded from the file (cache misses)

    def __len__(self) -> int:
        return len(self._rows) + len(self._unordered)

    def __contains__(self, index: int) -> bool:
        with self._lock:
            return self._find(index) is not None

    @property
    def nbytes(self) -> int:
        """Bytes written to the file."""
        return self._size

    def put(self, index: int, scan: MergedScan) -> None:
        """Append ``scan`` under ``index`` (ValueError if the index is already stored)."""
        blob = b"".join(np.ascontiguousarray(getattr(scan, name), dtype=dt).tobytes() for name, dt, _ in FIELDS)
        with self._lock:
            if self._find(index) is not None:
                raise ValueError(f"scan {index} is already stored")
            self._fh.seek(self._size)
            self._fh.write(blob)
            if index > self._last:
                self._last = index
                self._rows.append((index, self._size, len(scan), float(scan.t)))
                while len(self._chunk_first) < self._rows.ram_base // self._rows.chunk:   # a chunk was spilled
                    self._chunk_first.append(float(self._rows.chunk_rows(len(self._chunk_first))[0, 0]))
            else:
                self._unordered[int(index)] = (self._size, len(scan), float(scan.t))
            self._size += len(blob)
            self._remember(index, scan)

    def get(self, index: int) -> MergedScan:
        """The scan stored under ``index`` (KeyError if none)."""
        with self._lock:
            if index in self._cache:
                self._cache.move_to_end(index)
                return self._cache[index]
            found = self._find(index)
            if found is None:
                raise KeyError(index)
            offset, n, t = found
            self._fh.flush()
            self._fh.seek(offset)
            raw = self._fh.read(n * BYTES_PER_POINT)
            if len(raw) != n * BYTES_PER_POINT:
                raise OSError(f"{self.path}: scan {index} is cut ({len(raw)} of {n * BYTES_PER_POINT} bytes)")
            arrays, pos = {}, 0
            for name, dt, cols in FIELDS:
                size = n * np.dtype(dt).itemsize * max(cols, 1)
                a = np.frombuffer(raw, dtype=dt, count=n * max(cols, 1), offset=pos)
                arrays[name] = a.reshape(n, cols) if cols else a
                pos += size
            scan = MergedScan(t, **arrays)
            self.reads += 1
            self._remember(index, scan)
            return scan

    def _find(self, index: int) -> tuple[int, int, float] | None:
        """(byte offset, points, t s) of scan ``index``, or None (the caller holds the lock)."""
        if index in self._unordered:
            return self._unordered[index]
        if index > self._last:
            return None
        rows = self._rows
        recent = rows.recent()
        if len(recent) and index >= recent[0, 0]:
            block = recent
        else:
            c = bisect.bisect_right(self._chunk_first, index) - 1
            if c < 0:
                return None
            block = rows.chunk_rows(c)
        k = int(np.searchsorted(block[:, 0], index))   # rows put in order are sorted by index
        if k == len(block) or block[k, 0] != index:
            return None
        return int(block[k, 1]), int(block[k, 2]), float(block[k, 3])

    def _remember(self, index: int, scan: MergedScan) -> None:
        self._cache[index] = scan
        self._cache.move_to_end(index)
        while len(self._cache) > self._capacity:
            self._cache.popitem(last=False)

    def close(self) -> None:
        """Close the file and delete it when it is in the store's own temporary directory."""
        with self._lock:
            self._cache.clear()
            self._rows.close()
            if not self._fh.closed:
                self._fh.close()
            if self._tmp is not None:
                self._tmp.cleanup()
