"""The nearest of a small set of points within a radius, from a grid of cells, compiled.

The fine fit matches the scene's outline points to the model's silhouette samples on every
iteration, and finds the silhouette again whenever the view has moved: a scipy cKDTree built and
queried each time took a quarter of the fit (about 0.45 ms to build over ~2000 samples and 0.6 ms
to query ~2000 points). Only neighbours within the correspondence gate count, so cells as wide as
the gate hold every candidate in the 27 cells about a query's own: built by one counting sort and
queried in one compiled pass. On silhouettes of the demo parts (1500-2400 samples, 1500 outline
points within 1 mm of them) building and querying take half the k-d tree's time.

The answer is cKDTree.query(k=1, distance_upper_bound=radius)'s: the distance (inf beyond the
radius) and the index of the nearest point (len(points) beyond it). Of points exactly as near, the
lowest index is returned (cKDTree returns one of them, by its tree's order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

MAX_CELLS = 1 << 21  # cells are widened beyond the radius to keep the table within this


@dataclass(frozen=True, eq=False)
class RadiusGrid:
    points: np.ndarray  # (N, 3) float64
    origin: np.ndarray  # (3,) corner of cell (0, 0, 0), one cell below the points' minimum
    cell_mm: float
    shape: np.ndarray  # (3,) cells per axis, int64
    start: np.ndarray  # (C + 1,) int64: cell c holds order[start[c]:start[c + 1]]
    order: np.ndarray  # (N,) int64: point indices by cell, ascending within a cell


def radius_grid(points: np.ndarray, radius_mm: float) -> RadiusGrid:
    """The grid for queries within radius_mm (or less) of points."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if radius_mm <= 0.0:
        raise ValueError(f"radius must be positive, got {radius_mm}")
    if len(pts) == 0:
        return RadiusGrid(pts.reshape(0, 3), np.zeros(3), radius_mm, np.ones(3, dtype=np.int64),
                          np.zeros(2, dtype=np.int64), np.zeros(0, dtype=np.int64))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    cell = float(radius_mm)
    # a margin cell on each side, so that every neighbour cell of a point's own is inside the table
    shape = np.floor((hi - lo) / cell).astype(np.int64) + 3
    while int(np.prod(shape)) > MAX_CELLS:
        cell *= 2.0
        shape = np.floor((hi - lo) / cell).astype(np.int64) + 3
    origin = lo - cell
    start, order = _counting_sort(pts, origin, cell, shape)
    return RadiusGrid(pts, origin, cell, shape, start, order)


def nearest_within(grid: RadiusGrid, queries: np.ndarray, radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(distance, index) of each query's nearest grid point closer than radius_mm; (inf, N) where
    none is. radius_mm must not exceed the radius the grid was built for."""
    if radius_mm > grid.cell_mm:
        raise ValueError(f"a query radius of {radius_mm} mm is beyond the grid's {grid.cell_mm} mm cells")
    q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    dist = np.full(len(q), np.inf)
    index = np.full(len(q), len(grid.points), dtype=np.int64)
    if len(grid.points):
        _query(grid.points, grid.origin, grid.cell_mm, grid.shape, grid.start, grid.order, q, radius_mm, dist, index)
    return dist, index


@numba.njit(cache=True, nogil=True)
def _counting_sort(pts, origin, cell, shape):
    n = len(pts)
    ny, nz = shape[1], shape[2]
    key = np.empty(n, dtype=np.int64)
    start = np.zeros(shape[0] * ny * nz + 1, dtype=np.int64)
    for i in range(n):
        ix = int(math.floor((pts[i, 0] - origin[0]) / cell))
        iy = int(math.floor((pts[i, 1] - origin[1]) / cell))
        iz = int(math.floor((pts[i, 2] - origin[2]) / cell))
        key[i] = (ix * ny + iy) * nz + iz
        start[key[i] + 1] += 1
    for c in range(1, len(start)):
        start[c] += start[c - 1]
    fill = start[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for i in range(n):  # ascending i: each cell lists its points in ascending order
        order[fill[key[i]]] = i
        fill[key[i]] += 1
    return start, order


@numba.njit(cache=True, nogil=True)
def _query(pts, origin, cell, shape, start, order, q, radius, dist, index):
    nx, ny, nz = shape[0], shape[1], shape[2]
    r2 = radius * radius
    for k in range(len(q)):
        qx, qy, qz = q[k, 0], q[k, 1], q[k, 2]
        cx = int(math.floor((qx - origin[0]) / cell))
        cy = int(math.floor((qy - origin[1]) / cell))
        cz = int(math.floor((qz - origin[2]) / cell))
        best, best_i = r2, -1
        for ix in range(max(cx - 1, 0), min(cx + 2, nx)):
            for iy in range(max(cy - 1, 0), min(cy + 2, ny)):
                for iz in range(max(cz - 1, 0), min(cz + 2, nz)):
                    c = (ix * ny + iy) * nz + iz
                    for s in range(start[c], start[c + 1]):
                        i = order[s]
                        dx, dy, dz = pts[i, 0] - qx, pts[i, 1] - qy, pts[i, 2] - qz
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < best or (d2 == best and best_i >= 0 and i < best_i):
                            best, best_i = d2, i
        if best_i >= 0:
            dist[k] = math.sqrt(best)
            index[k] = best_i
