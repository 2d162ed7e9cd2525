"""Uniform-grid index of planar points: nearest and k-nearest neighbours within a radius.

The ICP local map (a few thousand points, m) is indexed anew for every keyframe and queried a few
hundred times; scipy's ``cKDTree`` spends most of that in building the tree and in per-call
overhead. :class:`PlanarGrid` sorts the points into square cells (one counting sort, compiled) and
answers the same queries exactly: the same neighbours, distances computed with the same
arithmetic (``sqrt(dx*dx + dy*dy)``), kept only when strictly closer than the bound, as
``cKDTree.query(..., distance_upper_bound=r)``. :meth:`PlanarGrid.query` has ``cKDTree.query``'s
conventions (``inf`` distance and index ``n`` for a missing neighbour, neighbours sorted by
distance, ties by index), so code written against a KD-tree takes either.
"""

from __future__ import annotations

import math

import numpy as np

from mmwave_slam.jit import kernel

# The grid has at most this many cells per indexed point (plus a constant); sparse, wide maps get
# coarser cells instead of a huge empty array. Queries stay exact at any cell size.
_CELLS_PER_POINT = 4
_MIN_CELLS = 1024


class PlanarGrid:
    """Index of the finite rows of ``xy`` (N, 2) (m) on square cells of about ``cell`` m.

    Non-finite rows are never returned. ``cell`` is a speed knob only: about the query radius is
    a good choice; it is widened for maps that are large and sparse.
    """

    def __init__(self, xy: np.ndarray, cell: float):
        xy = np.ascontiguousarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"PlanarGrid needs (N, 2) points, got shape {xy.shape}")
        if not (cell > 0 and math.isfinite(cell)):
            raise ValueError(f"PlanarGrid cell must be a positive finite size (m), got {cell}")
        self.n = len(xy)
        self.origin, self.cell, self.shape, self.start, self.order, self.sorted_xy = _build(
            xy, float(cell), _CELLS_PER_POINT * len(xy) + _MIN_CELLS)

    def query(self, x: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf
              ) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest indexed points strictly within ``distance_upper_bound`` (m, finite) of
        each row of ``x`` (M, 2): distances (M,) for ``k == 1`` else (M, k), sorted ascending, ``inf``
        where missing, and indices into ``xy`` (``n`` where missing), as ``cKDTree.query``."""
        if not (distance_upper_bound > 0 and math.isfinite(distance_upper_bound)):
            raise ValueError(f"PlanarGrid.query needs a finite positive distance_upper_bound, got "
                             f"{distance_upper_bound}")
        if int(k) < 1:
            raise ValueError(f"PlanarGrid.query needs k >= 1, got {k}")
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 2)
        dist, idx = _knn(self.origin, self.cell, self.shape, self.start, self.order, self.sorted_xy,
                         x, int(k), float(distance_upper_bound), self.n)
        return (dist[:, 0], idx[:, 0]) if k == 1 else (dist, idx)


@kernel
def _build(xy, cell, max_cells):
    """Counting sort of the finite rows of ``xy`` into cells -> (origin (2,), cell size, (nx, ny),
    start (nx*ny + 1,) offsets into ``order`` per cell id ``ix * ny + iy``, order (n_finite,) row
    indices, sorted_xy (n_finite, 2) the rows in that order)."""
    n = xy.shape[0]
    finite = np.zeros(n, dtype=np.bool_)
    lo_x, lo_y, hi_x, hi_y = np.inf, np.inf, -np.inf, -np.inf
    for i in range(n):
        x, y = xy[i, 0], xy[i, 1]
        if np.isfinite(x) and np.isfinite(y):
            finite[i] = True
            lo_x, lo_y, hi_x, hi_y = min(lo_x, x), min(lo_y, y), max(hi_x, x), max(hi_y, y)
    origin = np.zeros(2)
    if lo_x > hi_x:                       # nothing finite: one empty cell
        return origin, cell, np.array([1, 1]), np.zeros(2, dtype=np.int64), np.zeros(0, dtype=np.int64), \
            np.zeros((0, 2))
    origin[0], origin[1] = lo_x, lo_y
    while ((hi_x - lo_x) / cell + 1.0) * ((hi_y - lo_y) / cell + 1.0) > max_cells:
        cell *= 2.0
    nx = int((hi_x - lo_x) / cell) + 1
    ny = int((hi_y - lo_y) / cell) + 1
    cid = np.full(n, -1, dtype=np.int64)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    for i in range(n):
        if finite[i]:
            ix = min(int((xy[i, 0] - lo_x) / cell), nx - 1)
            iy = min(int((xy[i, 1] - lo_y) / cell), ny - 1)
            cid[i] = ix * ny + iy
            start[cid[i] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(start[-1], dtype=np.int64)
    for i in range(n):                    # stable: rows of a cell keep their index order
        if cid[i] >= 0:
            order[fill[cid[i]]] = i
            fill[cid[i]] += 1
    sorted_xy = np.empty((len(order), 2))
    for j in range(len(order)):
        sorted_xy[j, 0], sorted_xy[j, 1] = xy[order[j], 0], xy[order[j], 1]
    return origin, cell, np.array([nx, ny]), start, order, sorted_xy


@kernel
def _knn(origin, cell, shape, start, order, sorted_xy, x, k, bound, n):
    """k nearest within ``bound`` (strict) of each row of ``x``: (dist (M, k), idx (M, k)); missing =
    (inf, n). One :func:`nearest_into` per row."""
    m = x.shape[0]
    dist = np.full((m, k), np.inf)
    idx = np.full((m, k), n, dtype=np.int64)
    best_d = np.empty(k)
    best_i = np.empty(k, dtype=np.int64)
    for q in range(m):
        found = nearest_into(origin, cell, shape, start, order, sorted_xy, x[q, 0], x[q, 1], k, bound,
                             best_d, best_i)
        for j in range(found):
            dist[q, j] = math.sqrt(best_d[j])
            idx[q, j] = best_i[j]
    return dist, idx


@kernel
def nearest_into(origin, cell, shape, start, order, sorted_xy, qx, qy, k, bound, best_d, best_i):
    """The k nearest indexed points strictly within ``bound`` (m) of (qx, qy), for other kernels:
    fills ``best_d[:found]`` (squared distances, ascending; ties by index) and ``best_i[:found]``
    (row indices) and returns ``found`` (<= k). The grid arrays are a :class:`PlanarGrid`'s
    (``origin, cell, shape, start, order, sorted_xy``). Cells are visited in rings around the
    query's cell, out to the bound plus one cell (rounding-safe), stopping once the bound or the
    k-th distance is below the distance of any cell not yet visited."""
    if not (np.isfinite(qx) and np.isfinite(qy)):
        return 0
    nx, ny = shape[0], shape[1]
    rings = int(math.ceil(bound / cell)) + 1
    fx, fy = (qx - origin[0]) / cell, (qy - origin[1]) / cell
    if fx < -rings or fy < -rings or fx >= nx + rings or fy >= ny + rings:
        return 0                      # no cell within reach
    bound2 = bound * bound
    slack = 1e-7 * cell               # margin lost to rounding of cell assignment (<< any cell)
    cx, cy = int(math.floor(fx)), int(math.floor(fy))
    found = 0
    for ring in range(rings + 1):
        for ix in range(max(cx - ring, 0), min(cx + ring, nx - 1) + 1):
            edge = ix == cx - ring or ix == cx + ring
            step = 1 if edge else 2 * ring
            iy = cy - ring
            while iy <= cy + ring:
                if 0 <= iy < ny:
                    c = ix * ny + iy
                    for j in range(start[c], start[c + 1]):
                        dx, dy = qx - sorted_xy[j, 0], qy - sorted_xy[j, 1]
                        d2 = dx * dx + dy * dy
                        if not d2 < bound2:
                            continue
                        i = order[j]
                        if found == k and (d2 > best_d[k - 1] or (d2 == best_d[k - 1] and i > best_i[k - 1])):
                            continue
                        pos = found if found < k else k - 1       # insertion sort by (distance, index)
                        while pos > 0 and (best_d[pos - 1] > d2 or (best_d[pos - 1] == d2 and best_i[pos - 1] > i)):
                            best_d[pos], best_i[pos] = best_d[pos - 1], best_i[pos - 1]
                            pos -= 1
                        best_d[pos], best_i[pos] = d2, i
                        found = min(found + 1, k)
                iy += max(step, 1)
        # distance from the query to the nearest cell not yet visited: stop once the bound or the
        # k-th distance is below it
        margin = min(fx - (cx - ring), cx + ring + 1 - fx, fy - (cy - ring), cy + ring + 1 - fy) * cell - slack
        if margin >= bound or (found == k and margin > 0.0 and best_d[k - 1] < margin * margin):
            break
    return found
