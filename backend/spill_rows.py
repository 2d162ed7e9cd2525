"""An append-only table of fixed-width float64 rows whose old rows live in an anonymous scratch file.

A run keeps a few numbers for every merged frame, candidate, keyframe and factor to the end (its
outputs need a pose per scan, the factor list, the timings), but the online pipeline only reads or
changes the newest ones. :class:`SpillRows` holds the newest ``chunk`` to ``2 chunk`` rows in RAM
(rows at index ``>= ram_base`` can still be changed) and writes each older full chunk of ``chunk``
rows to a temporary file (8 bytes a value, lossless: a value read back is the float written). RAM per
table is then bounded by ``2 chunk x width x 8`` bytes whatever the run's length (allocated on the
first row). Reading a spilled row loads its chunk (one chunk cached: end-of-run readers go in order).
A caller that keeps its newest rows in its own form (e.g. Python lists for scalar reads) can write
full chunks straight to the file instead (:meth:`spill_chunk`) and use the table as its archive.

Integers (keys, indices, counts) are exact as float64 up to 2**53. Not thread-safe: a caller shared
by two threads takes its own lock.
"""

from __future__ import annotations

import tempfile

import numpy as np


class SpillRows:
    """Rows 0, 1, ... of ``width`` float64 values (see the module doc)."""

    def __init__(self, width: int, chunk: int = 4096, prefix: str = "mmwave-rows-"):
        if width < 1 or chunk < 1:
            raise ValueError(f"width and chunk must be >= 1, got {width}, {chunk}")
        self.width, self.chunk, self._prefix = int(width), int(chunk), prefix
        self._ram = np.zeros((0, self.width))   # 2 chunk rows once the first row comes
        self._n_ram = 0                   # rows in RAM, from index ``ram_base``
        self.ram_base = 0                 # rows in the file
        self._file = None
        self._cached: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return self.ram_base + self._n_ram

    @property
    def spilled_bytes(self) -> int:
        """Bytes in the scratch file."""
        return self.ram_base * self.width * 8

    @property
    def nbytes(self) -> int:
        """Bytes held in RAM (the in-memory rows' buffer and the cached chunk)."""
        return self._ram.nbytes + (self._cached[1].nbytes if self._cached else 0)

    def append(self, row) -> int:
        """Add one row (``width`` values); its index."""
        if self._n_ram == len(self._ram):
            self._make_room()
        self._ram[self._n_ram] = row
        self._n_ram += 1
        return len(self) - 1

    def extend(self, rows) -> None:
        """Add rows (an (N, width) array-like)."""
        rows = np.asarray(rows, dtype=np.float64).reshape(-1, self.width)
        i = 0
        while i < len(rows):
            if self._n_ram == len(self._ram):
                self._make_room()
            n = min(len(rows) - i, len(self._ram) - self._n_ram)
            self._ram[self._n_ram: self._n_ram + n] = rows[i: i + n]
            self._n_ram += n
            i += n

    def spill_chunk(self, rows) -> None:
        """Write one full chunk (a (chunk, width) array-like) straight to the scratch file as the next
        rows; only while no row is in RAM (a caller keeping its own newest rows, see the module doc)."""
        rows = np.asarray(rows, dtype=np.float64)
        if rows.shape != (self.chunk, self.width):
            raise ValueError(f"spill_chunk needs ({self.chunk}, {self.width}) rows, got {rows.shape}")
        if self._n_ram:
            raise ValueError(f"spill_chunk with {self._n_ram} rows in RAM: they would come after it")
        self._write(rows)
        self.ram_base += self.chunk

    def row(self, index: int) -> np.ndarray:
        """Row ``index`` (negative counts from the end) as a fresh array."""
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"row {index} of {n}")
        index %= n
        if index >= self.ram_base:
            return self._ram[index - self.ram_base].copy()
        c, r = divmod(index, self.chunk)
        return self.chunk_rows(c)[r].copy()

    def recent(self) -> np.ndarray:
        """The rows still in RAM (index ``ram_base`` on), as a writable view: changing it changes them."""
        return self._ram[: self._n_ram]

    def chunk_rows(self, c: int) -> np.ndarray:
        """Spilled chunk ``c`` (rows ``c chunk .. (c + 1) chunk - 1``), read-only."""
        if not 0 <= c < self.ram_base // self.chunk:
            raise IndexError(f"chunk {c} is not spilled ({self.ram_base // self.chunk} are)")
        if self._cached is None or self._cached[0] != c:
            if self._file is None:
                raise OSError("spilled rows: the table was closed, its scratch file is gone")
            size = self.chunk * self.width * 8
            self._file.seek(c * size)
            raw = self._file.read(size)
            if len(raw) != size:
                raise OSError(f"spilled rows: chunk {c} is cut ({len(raw)} of {size} bytes)")
            a = np.frombuffer(raw, dtype=np.float64).reshape(self.chunk, self.width)
            self._cached = (c, a)
        return self._cached[1]

    def array(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Rows ``start:stop`` as one (N, width) array (reads the spilled chunks they span)."""
        start, stop, _ = slice(start, stop).indices(len(self))
        if stop <= start:
            return np.zeros((0, self.width))
        parts = []
        i = start
        while i < min(stop, self.ram_base):
            c, r = divmod(i, self.chunk)
            take = min(self.chunk - r, stop - i)
            parts.append(self.chunk_rows(c)[r: r + take])
            i += take
        if stop > self.ram_base:
            parts.append(self._ram[max(start, self.ram_base) - self.ram_base: stop - self.ram_base])
        return np.concatenate(parts) if len(parts) > 1 else parts[0].copy()

    def column(self, j: int | slice) -> np.ndarray:
        """Column(s) ``j`` of every row."""
        return self.array()[:, j]

    def close(self) -> None:
        """Delete the scratch file (the spilled rows are gone afterwards)."""
        if self._file is not None:
            self._file.close()
            self._file = None
        self._cached = None

    def _make_room(self) -> None:
        """Allocate the RAM buffer (first row) or spill its older half."""
        if len(self._ram) == 0:
            self._ram = np.zeros((2 * self.chunk, self.width))
        else:
            self._spill()

    def _write(self, rows: np.ndarray) -> None:
        """Write ``chunk`` rows to the file at row ``ram_base``."""
        if self._file is None:
            self._file = tempfile.TemporaryFile(prefix=self._prefix)
        self._file.seek(self.ram_base * self.width * 8)
        self._file.write(np.ascontiguousarray(rows, dtype=np.float64).tobytes())

    def _spill(self) -> None:
        """Write the older half of the RAM buffer (one chunk) to the file."""
        self._write(self._ram[: self.chunk])
        self._ram[: self._n_ram - self.chunk] = self._ram[self.chunk: self._n_ram]
        self._n_ram -= self.chunk
        self.ram_base += self.chunk
