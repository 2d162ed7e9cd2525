"""Uniform-grid index of planar points: nearest and k-nearest neighbours within a radius.

The ICP local map (a few thousand points, m) is indexed anew for every keyframe and queried a few
hundred times; scipy's ``cKDTree`` spends most of that in building the tree and in per-call
overhead. :class:`PlanarGrid` sorts the points into square cells (one counting sort, compiled) and
answers the same queries exactly: the same neighbours, distances computed with the same
arithmetic (``sqrt(dx*dx + dy*dy)``), kept only when strictly closer than the bound, as
``cKDTree.query(..., distance_upper_bound=r)``. :meth:`PlanarGrid.query` has ``cKDTree.query``'s
conventions (``inf`` distance and index ``n`` for a missing neighbour, neighbours sorted by
distance, ties by index), so code written against a KD-tree takes either.

With ``reach`` > 0 (loop verification's submaps, :mod:`mmwave_slam.backend.loop_verify`) each cell
lists every point within ``reach`` m of its square (a point is listed in the ~9-12 cells around it),
so a query within ``reach`` reads only its own cell: fewer, cheaper steps per query for indexes
asked tens of thousands of times with one gate. Kernels ask either layout with :func:`nearest_into`.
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
    a good choice; it is widened for maps that are large and sparse. ``reach`` (m, >= 0): each cell
    also lists the points within ``reach`` of it, so queries with a bound up to ``reach`` read one
    cell (answers are the same either way; 0 = every point in its own cell only).
    """

    def __init__(self, xy: np.ndarray, cell: float, reach: float = 0.0):
        xy = np.ascontiguousarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"PlanarGrid needs (N, 2) points, got shape {xy.shape}")
        if not (cell > 0 and math.isfinite(cell)):
            raise ValueError(f"PlanarGrid cell must be a positive finite size (m), got {cell}")
        if not (reach >= 0 and math.isfinite(reach)):
            raise ValueError(f"PlanarGrid reach must be a finite size >= 0 (m), got {reach}")
        self.n, self.reach = len(xy), float(reach)
        self.origin, self.cell, self.shape, self.start, self.order, self.sorted_xy = _build(
            xy, float(cell), self.reach, _CELLS_PER_POINT * len(xy) + _MIN_CELLS)

    def query(self, x: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf
              ) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest indexed points strictly within ``distance_upper_bound`` (m, finite) of
        each row of ``x`` (M, 2): distances (M,) for ``k == 1`` else (M, k), sorted ascending, ``inf``
        where missing, and indices into ``xy`` (``n`` where missing), as ``cKDTree.query``. A grid
        with ``reach`` > 0 answers bounds up to it (ValueError beyond)."""
        if not (distance_upper_bound > 0 and math.isfinite(distance_upper_bound)):
            raise ValueError(f"PlanarGrid.query needs a finite positive distance_upper_bound, got "
                             f"{distance_upper_bound}")
        if 0 < self.reach < distance_upper_bound:
            raise ValueError(f"PlanarGrid.query: distance_upper_bound {distance_upper_bound} m beyond the "
                             f"grid's reach {self.reach} m")
        if int(k) < 1:
            raise ValueError(f"PlanarGrid.query needs k >= 1, got {k}")
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 2)
        dist, idx = _knn(*self.arrays(), x, int(k), float(distance_upper_bound), self.n)
        return (dist[:, 0], idx[:, 0]) if k == 1 else (dist, idx)

    def arrays(self, bound: float | None = None) -> tuple:
        """The grid as kernels take it, for :func:`nearest_into` / :func:`nearest_one`: (origin (2,) m,
        cell m, shape (nx, ny), reach m, start, order, sorted_xy (m)). ``bound`` (m): the queries'
        bound, checked against the reach (:func:`nearest_one` needs ``0 < bound <= reach``)."""
        if bound is not None and not 0 < bound <= self.reach:
            raise ValueError(f"PlanarGrid: bound {bound} m outside (0, {self.reach}] (the grid's reach)")
        return self.origin, self.cell, self.shape, self.reach, self.start, self.order, self.sorted_xy


@kernel
def _build(xy, cell, reach, max_cells):
    """Counting sort of the finite rows of ``xy`` into cells, each row into every cell within ``reach``
    m of it (its own only for 0) -> (origin (2,), cell size, (nx, ny), start (nx*ny + 1,) offsets into
    ``order`` per cell id ``ix * ny + iy``, order row indices, sorted_xy (len(order), 2) the rows in
    that order). The grid covers the rows and ``reach`` around them."""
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
    pad = reach * (1.0 + 1e-6)            # a hair more than the reach: rounding never loses a partner
    lo_x, lo_y, hi_x, hi_y = lo_x - pad, lo_y - pad, hi_x + pad, hi_y + pad
    origin[0], origin[1] = lo_x, lo_y
    while ((hi_x - lo_x) / cell + 1.0) * ((hi_y - lo_y) / cell + 1.0) > max_cells:
        cell *= 2.0
    nx = int((hi_x - lo_x) / cell) + 1
    ny = int((hi_y - lo_y) / cell) + 1
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    order = np.empty(0, dtype=np.int64)
    fill = start[:-1].copy()
    for write in range(2):                # count, then write; stable: a cell's rows in index order
        if write:
            for c in range(nx * ny):
                start[c + 1] += start[c]
            fill = start[:-1].copy()
            order = np.empty(start[-1], dtype=np.int64)
        for i in range(n):
            if not finite[i]:
                continue
            px, py = xy[i, 0], xy[i, 1]
            i0, i1 = max(int(math.floor((px - pad - lo_x) / cell)), 0), min(int((px + pad - lo_x) / cell), nx - 1)
            j0, j1 = max(int(math.floor((py - pad - lo_y) / cell)), 0), min(int((py + pad - lo_y) / cell), ny - 1)
            for ix in range(i0, i1 + 1):
                dx = max(lo_x + ix * cell - px, 0.0, px - lo_x - (ix + 1) * cell)
                for iy in range(j0, j1 + 1):
                    dy = max(lo_y + iy * cell - py, 0.0, py - lo_y - (iy + 1) * cell)
                    if pad > 0.0 and dx * dx + dy * dy > pad * pad:
                        continue
                    c = ix * ny + iy
                    if write:
                        order[fill[c]] = i
                        fill[c] += 1
                    else:
                        start[c + 1] += 1
    sorted_xy = np.empty((len(order), 2))
    for j in range(len(order)):
        sorted_xy[j, 0], sorted_xy[j, 1] = xy[order[j], 0], xy[order[j], 1]
    return origin, cell, np.array([nx, ny]), start, order, sorted_xy


@kernel
def _knn(origin, cell, shape, reach, start, order, sorted_xy, x, k, bound, n):
    """k nearest within ``bound`` (strict) of each row of ``x``: (dist (M, k), idx (M, k)); missing =
    (inf, n). One :func:`nearest_into` per row."""
    m = x.shape[0]
    dist = np.full((m, k), np.inf)
    idx = np.full((m, k), n, dtype=np.int64)
    best_d = np.empty(k)
    best_i = np.empty(k, dtype=np.int64)
    for q in range(m):
        found = nearest_into(origin, cell, shape, reach, start, order, sorted_xy, x[q, 0], x[q, 1], k, bound,
                             best_d, best_i)
        for j in range(found):
            dist[q, j] = math.sqrt(best_d[j])
            idx[q, j] = best_i[j]
    return dist, idx


@kernel
def nearest_into(origin, cell, shape, reach, start, order, sorted_xy, qx, qy, k, bound, best_d, best_i):
    """The k nearest indexed points strictly within ``bound`` (m) of (qx, qy), for other kernels:
    fills ``best_d[:found]`` (squared distances, ascending; ties by index) and ``best_i[:found]``
    (row indices) and returns ``found`` (<= k). The grid arrays are a :class:`PlanarGrid`'s
    (:meth:`PlanarGrid.arrays`). A bound up to the grid's ``reach`` reads the query's cell only;
    otherwise cells are visited in rings around the query's cell, out to the bound plus one cell
    (rounding-safe), stopping once the bound or the k-th distance is below the distance of any cell
    not yet visited."""
    if not (np.isfinite(qx) and np.isfinite(qy)):
        return 0
    nx, ny = shape[0], shape[1]
    if bound <= reach:                # the cell lists every point within reach of it
        fx, fy = (qx - origin[0]) / cell, (qy - origin[1]) / cell
        if not (0.0 <= fx < nx and 0.0 <= fy < ny):
            return 0                  # off the grid: farther than reach from every point
        return _scan_cell(start, order, sorted_xy, int(fx) * ny + int(fy), qx, qy, k, bound * bound, 0,
                          best_d, best_i)
    if reach > 0.0:                   # rings over cells that list points more than once
        raise ValueError("nearest_into: bound beyond the reach of the grid")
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
                    found = _scan_cell(start, order, sorted_xy, ix * ny + iy, qx, qy, k, bound2, found,
                                       best_d, best_i)
                iy += max(step, 1)
        # distance from the query to the nearest cell not yet visited: stop once the bound or the
        # k-th distance is below it
        margin = min(fx - (cx - ring), cx + ring + 1 - fx, fy - (cy - ring), cy + ring + 1 - fy) * cell - slack
        if margin >= bound or (found == k and margin > 0.0 and best_d[k - 1] < margin * margin):
            break
    return found


@kernel
def nearest_one(origin, cell, shape, reach, start, order, sorted_xy, qx, qy, bound):
    """The nearest indexed point strictly within ``bound`` (m) of (qx, qy) on a grid with ``reach`` >=
    ``bound`` (:meth:`PlanarGrid.arrays` checks that; beyond it use :func:`nearest_into`), for other
    kernels: (row index, squared distance m^2), (-1, bound^2) when none; the lowest index of equally
    near ones. Reads the query's cell only, best kept in registers (the hot path of loop
    verification: no check or fallback here, they cost ~20 % of its time)."""
    best, best_d2 = -1, bound * bound
    fx, fy = (qx - origin[0]) / cell, (qy - origin[1]) / cell
    if not (0.0 <= fx < shape[0] and 0.0 <= fy < shape[1]):     # off the grid (or NaN): none within reach
        return best, best_d2
    c = int(fx) * shape[1] + int(fy)
    for j in range(start[c], start[c + 1]):                    # a cell's rows ascend: strict < keeps the lowest
        dx, dy = qx - sorted_xy[j, 0], qy - sorted_xy[j, 1]
        d2 = dx * dx + dy * dy
        if d2 < best_d2:
            best, best_d2 = order[j], d2
    return best, best_d2


@kernel
def _scan_cell(start, order, sorted_xy, c, qx, qy, k, bound2, found, best_d, best_i):
    """Cell ``c``'s points strictly within sqrt(``bound2``) of (qx, qy) merged into the ``found``
    best so far (``best_d`` squared distances ascending, ties by index, ``best_i``); returns the new
    count (<= k)."""
    for j in range(start[c], start[c + 1]):
        dx, dy = qx - sorted_xy[j, 0], qy - sorted_xy[j, 1]
        d2 = dx * dx + dy * dy
        if not d2 < bound2:
            continue
        i = order[j]
        if found == k and (d2 > best_d[k - 1] or (d2 == best_d[k - 1] and i >= best_i[k - 1])):
            continue
        pos = found if found < k else k - 1       # insertion sort by (distance, index)
        while pos > 0 and (best_d[pos - 1] > d2 or (best_d[pos - 1] == d2 and best_i[pos - 1] > i)):
            best_d[pos], best_i[pos] = best_d[pos - 1], best_i[pos - 1]
            pos -= 1
        best_d[pos], best_i[pos] = d2, i
        found = min(found + 1, k)
    return found
