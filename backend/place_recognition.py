"""Place recognition for planar radar scans: a 2-D scan context (Kim and Kim, IROS 2018).

A descriptor is a ``rings x sectors`` polar grid around the scan origin (``base_link``, out to
``max_radius`` m); each cell holds ``log1p(point count)``. Its *ring key* (the mean of each
ring) does not change when the robot turns, so it retrieves candidates by nearest neighbour
whatever the heading; the full descriptor then re-ranks them with the column-shifted cosine
distance, whose best shift also estimates the yaw between the two scans. Neither depends on
the pose estimate, so a revisit is found however far the estimate has drifted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmwave_slam.jit import kernel


@dataclass(frozen=True)
class PlaceMatch:
    """A database entry close to a query: its key, scan-context distance (0 = identical, 1 =
    unrelated) and the yaw (rad) of the query in the entry's frame implied by the best shift."""

    key: int
    distance: float
    yaw: float


def scan_context(xy: np.ndarray, rings: int, sectors: int, max_radius: float) -> np.ndarray:
    """(rings, sectors) descriptor of planar points ``xy`` (N, 2; m, scan frame): log(1 + points
    per cell); points beyond ``max_radius`` are ignored. Sector 0 starts at yaw -pi, sectors run CCW."""
    return np.log1p(scan_counts(xy, rings, sectors, max_radius).astype(np.float64))


def scan_counts(xy: np.ndarray, rings: int, sectors: int, max_radius: float) -> np.ndarray:
    """Points per (ring, sector) cell of :func:`scan_context` (int64)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    r = np.hypot(xy[:, 0], xy[:, 1])
    keep = np.isfinite(r) & (r < max_radius)
    ring = (r[keep] / max_radius * rings).astype(int)
    sector = ((np.arctan2(xy[keep, 1], xy[keep, 0]) + np.pi) / (2 * np.pi) * sectors).astype(int) % sectors
    return np.bincount(ring * sectors + sector, minlength=rings * sectors).reshape(rings, sectors)


def ring_key(desc: np.ndarray) -> np.ndarray:
    """Rotation-invariant key: the mean of each ring, scaled to unit length (zeros stay zero)."""
    key = np.asarray(desc).mean(axis=-1)
    norm = np.linalg.norm(key, axis=-1, keepdims=True)
    return np.divide(key, norm, out=np.zeros_like(key), where=norm > 0)


def shifted_distance(query: np.ndarray, entries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scan-context distance of ``query`` (R, S) to each of ``entries`` (M, R, S) over all column
    shifts: the mean over columns non-empty in both of 1 - cosine similarity (1 when none are).

    Returns the best distance (M,) and the best shift (M,) in sectors (the first of equal ones):
    ``query`` rolled by ``shift`` columns matches the entry, i.e. the query frame is turned by
    ``+shift`` sectors (CCW) in the entry's frame.
    """
    query = np.ascontiguousarray(query, dtype=np.float64)
    entries = np.ascontiguousarray(entries, dtype=np.float64).reshape(-1, *query.shape)
    dist, shift = np.empty(len(entries)), np.empty(len(entries), dtype=np.int64)
    _shifted_distance(query, entries, dist, shift)
    return dist, shift


@kernel
def _shifted_distance(query, entries, dist, shift):
    """:func:`shifted_distance` into ``dist`` and ``shift`` (M,)."""
    rings, sectors = query.shape
    qn, en = np.empty(sectors), np.empty(sectors)     # column norms of the query and of one entry
    for c in range(sectors):
        qn[c] = math.sqrt(np.sum(query[:, c] ** 2))
    for m in range(len(entries)):
        e = entries[m]
        for c in range(sectors):
            en[c] = math.sqrt(np.sum(e[:, c] ** 2))
        best, best_shift = np.inf, 0
        for h in range(sectors):                 # query column (c - h) mod S meets entry column c
            total, both = 0.0, 0
            for c in range(sectors):
                q = (c - h) % sectors
                if qn[q] > 0 and en[c] > 0:
                    dot = 0.0
                    for r in range(rings):
                        dot += query[r, q] * e[r, c]
                    total += dot / (qn[q] * en[c])
                    both += 1
            d = 1.0 - total / both if both > 0 else 1.0
            if d < best:
                best, best_shift = d, h
        dist[m], shift[m] = best, best_shift


class PlaceDatabase:
    """Scan contexts of past keyframes, searched by ring key then by shifted distance. A keyframe's
    descriptor is kept as its cell counts (uint16, 2 bytes a cell instead of 8; uint32 if a cell
    ever holds more): the float64 descriptor is re-made from them at a query, bit for bit."""

    def __init__(self, rings: int, sectors: int, max_radius: float):
        if rings < 2 or sectors < 4 or not max_radius > 0:
            raise ValueError(f"scan context needs rings >= 2, sectors >= 4, max_radius > 0; got "
                             f"{rings}, {sectors}, {max_radius}")
        self.rings, self.sectors, self.max_radius = rings, sectors, max_radius
        shifted_distance(np.ones((rings, sectors)), np.ones((1, rings, sectors)))   # load the kernel now, not at a query
        self._keys: list[int] = []
        self._desc: list[np.ndarray] = []
        # keys and ring keys as arrays, valid in the first len(self) rows (grown by doubling: a query
        # reads them without converting a list that grows with the run)
        self._key_rows = np.zeros(16, dtype=np.int64)
        self._ring = np.zeros((16, rings))

    def __len__(self) -> int:
        return len(self._keys)

    def describe(self, xy: np.ndarray) -> np.ndarray:
        """The descriptor of planar points (N, 2) with this database's grid."""
        return scan_context(xy, self.rings, self.sectors, self.max_radius)

    def add(self, key: int, xy: np.ndarray) -> np.ndarray:
        """Store the descriptor of keyframe ``key`` built from points ``xy`` (its frame); returns it."""
        counts = scan_counts(xy, self.rings, self.sectors, self.max_radius)
        desc = np.log1p(counts.astype(np.float64))
        self._keys.append(int(key))
        self._desc.append(counts.astype(np.uint16 if counts.max(initial=0) < 2**16 else np.uint32))
        n = len(self._keys) - 1
        if n == len(self._ring):
            self._ring = np.concatenate([self._ring, np.zeros_like(self._ring)])
            self._key_rows = np.concatenate([self._key_rows, np.zeros_like(self._key_rows)])
        self._ring[n], self._key_rows[n] = ring_key(desc), key
        return desc

    def query(self, xy: np.ndarray, allowed=None, prefilter: int = 10, max_distance: float = 1.0,
              limit: int = 3) -> list[PlaceMatch]:
        """Best matches (at most ``limit``, distance <= ``max_distance``) for points ``xy``.

        ``allowed(keys) -> bool mask`` restricts the entries (for example: not the last N);
        the ``prefilter`` nearest ring keys are re-ranked by :func:`shifted_distance`.
        """
        if not self._keys:
            return []
        keys = self._key_rows[: len(self._keys)]
        mask = np.ones(len(keys), dtype=bool) if allowed is None else np.asarray(allowed(keys), dtype=bool)
        if not mask.any():
            return []
        desc = self.describe(xy)
        cand = np.flatnonzero(mask)
        ring_dist = np.linalg.norm(self._ring[cand] - ring_key(desc), axis=1)
        cand = cand[np.argsort(ring_dist, kind="stable")[:prefilter]]
        entries = np.log1p(np.stack([self._desc[i] for i in cand]).astype(np.float64))
        dist, shift = shifted_distance(desc, entries)
        order = np.argsort(dist, kind="stable")
        return [PlaceMatch(int(keys[cand[i]]), float(dist[i]), float(shift[i] * 2 * np.pi / self.sectors))
                for i in order[:limit] if dist[i] <= max_distance]
