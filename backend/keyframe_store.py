"""Merged scans kept on disk instead of in RAM: an append-only file + an LRU cache of decoded scans.

The pipeline owns one :class:`ScanStore`; every keyframe candidate's scan
(:class:`~mmwave_slam.frontend.scan.MergedScan`, ``base_link`` at its time, m / m/s / dB) is
written once under its candidate index, and the loop closer's submaps, the map drawing and the
``frontend.npz`` writer read it back by index. The file is a plain concatenation of the scans'
arrays, each field in its own dtype (lossless: a scan read back is bit-identical to the one
written); only the offsets (two int64 and one float64 per scan) stay in memory. The file lives in
a temporary directory deleted by :meth:`ScanStore.close` (or at exit), or in a given directory.

Reads and writes take a lock: the graph worker thread reads while the frame path writes.
"""

from __future__ import annotations

import tempfile
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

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

    def __init__(self, directory: str | Path | None = None, cache: int = DEFAULT_CACHE):
        if cache < 1:
            raise ValueError(f"cache must hold at least one scan, got {cache}")
        self._tmp = tempfile.TemporaryDirectory(prefix="mmwave-scans-") if directory is None else None
        folder = Path(self._tmp.name if self._tmp is not None else directory)
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / FILE_NAME
        self._fh = self.path.open("w+b")
        self._size = 0
        self._index: dict[int, tuple[int, int, float]] = {}     # index -> (byte offset, points, t s)
        self._cache: OrderedDict[int, MergedScan] = OrderedDict()
        self._capacity = cache
        self._lock = threading.Lock()
        self.reads = 0          # scans decoded from the file (cache misses)

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, index: int) -> bool:
        return index in self._index

    @property
    def nbytes(self) -> int:
        """Bytes written to the file."""
        return self._size

    def put(self, index: int, scan: MergedScan) -> None:
        """Append ``scan`` under ``index`` (ValueError if the index is already stored)."""
        blob = b"".join(np.ascontiguousarray(getattr(scan, name), dtype=dt).tobytes() for name, dt, _ in FIELDS)
        with self._lock:
            if index in self._index:
                raise ValueError(f"scan {index} is already stored")
            self._fh.seek(self._size)
            self._fh.write(blob)
            self._index[index] = (self._size, len(scan), float(scan.t))
            self._size += len(blob)
            self._remember(index, scan)

    def get(self, index: int) -> MergedScan:
        """The scan stored under ``index`` (KeyError if none)."""
        with self._lock:
            if index in self._cache:
                self._cache.move_to_end(index)
                return self._cache[index]
            offset, n, t = self._index[index]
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

    def _remember(self, index: int, scan: MergedScan) -> None:
        self._cache[index] = scan
        self._cache.move_to_end(index)
        while len(self._cache) > self._capacity:
            self._cache.popitem(last=False)

    def close(self) -> None:
        """Close the file and delete it when it is in the store's own temporary directory."""
        with self._lock:
            self._cache.clear()
            if not self._fh.closed:
                self._fh.close()
            if self._tmp is not None:
                self._tmp.cleanup()
