"""Exact closest points on a part's mesh, from a grid of candidate faces built once per model.

The fine fit asks, on every iteration, for the closest mesh point and its face normal of every
scene point. open3d's query (on the mesh split to 5 mm edges, which it needs to be exact; see
models.mesh_scene) costs 1.2-1.7 us a point and holds the GIL: 32 ms a frame on time-of-flight
single parts, a third of the fine stage. Here a grid of 1 mm voxels around the model lists, for each
voxel, every face that can hold the closest point of some point inside it, and a compiled loop
tests only those: 2.7-3.2 ms for 20k points about the demo parts (open3d: 25-29 ms), the same
distances within 2e-5 mm (open3d's float32), and a brute-force search's within 1e-9 mm.

Which faces a voxel lists. With c the voxel centre, h its half diagonal and p any point inside,
|d_T(p) - d_T(c)| <= h for every triangle T, so only triangles with d_T(c) <= min_T d_T(c) + 2h can
be closest to p. The list is sorted by d_T(c), and the query stops once d_T(c) - |p - c| exceeds the
best distance found. CAD meshes split their planar faces into slivers (the demo blank: 1312
triangles, 326 planar faces), so a voxel over a face would list a dozen of them; where the
projection of c onto a planar face lies inside it and at least h from its boundary, the projection
of every p in the voxel does too, and the whole face is one entry: the plane. Voxels farther than
the reach from the mesh list nothing (a point there is farther than any correspondence gate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numba
import numpy as np
import trimesh

GRID_VOXEL_MM = 1.0
# The widest gate the fine fit uses is 8 mm (RANSAC's hypotheses), and verification's depth
# inliers reach 3 sigma of the measured noise (4.5 mm on time of flight). Points farther than this from the mesh report no
# closest point (distance inf).
GRID_REACH_MM = 8.5
# A plane entry's triangle reaches the plane's distance from the voxel centre within this (mm):
# the centre projects inside the face.
_ON_PLANE_MM = 1e-6
_ROUNDING_MM = 1e-5  # above float32's rounding of centre_mm (1e-6 mm at the reach)

# one row per triangle: a, b - a, c - a, then |ab|^2, ab.ac, |ac|^2 (Ericson's region test needs
# only the two dot products of the point with ab and ac beyond these)
_A, _AB, _AC, _E = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


@dataclass(frozen=True, eq=False)
class ClosestPointGrid:
    origin: np.ndarray  # (3,) corner of voxel (0, 0, 0), part frame, mm
    voxel_mm: float
    shape: np.ndarray  # (3,) voxels per axis, int64
    reach_mm: float
    start: np.ndarray  # (V + 1,) int64: voxel v lists entries[start[v]:start[v + 1]]
    entries: np.ndarray  # int32: a triangle index, or -1 - facet for a whole planar face
    centre_mm: np.ndarray  # float32: each entry's distance from its voxel's centre (ascending)
    triangles: np.ndarray  # (F, 12) float64, rows as _A, _AB, _AC, _E
    triangle_normals: np.ndarray  # (F, 3) unit, outward as the mesh winds
    facet_of: np.ndarray  # (F,) int64: the planar face each triangle belongs to
    facets: np.ndarray  # (G, 4) float64: unit normal n and offset o of each face's plane n.x = o

    def arrays(self, prefix: str) -> dict[str, np.ndarray]:
        """The grid as named arrays (for the model cache)."""
        return {prefix + f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str) -> ClosestPointGrid:
        values = {f.name: arrays[prefix + f.name] for f in fields(cls)}
        return cls(**{**values, "voxel_mm": float(values["voxel_mm"]), "reach_mm": float(values["reach_mm"])})


def closest_points(grid: ClosestPointGrid, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For (N, 3) points in the part frame: the closest mesh points (N, 3), the normals of the faces
    they lie on (N, 3) and the distances (N,). Exact for every point within grid.reach_mm of the
    mesh; a point farther away may get distance inf, its point and normal NaN."""
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.empty((len(p), 7))
    _query(p, grid.origin, grid.voxel_mm, grid.shape, grid.start, grid.entries, grid.centre_mm,
           grid.triangles, grid.triangle_normals, grid.facets, out)
    return out[:, :3], out[:, 3:6], out[:, 6]


def build(vertices: np.ndarray, triangles: np.ndarray, reach_mm: float = GRID_REACH_MM,
          voxel_mm: float = GRID_VOXEL_MM) -> ClosestPointGrid:
    """The grid of a mesh (part frame, mm). Takes 0.1-3 s for the demo parts."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(triangles, dtype=np.int64)
    tri = _triangle_rows(V, F)
    normals = np.cross(tri[:, _AB], tri[:, _AC])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    facet_of, facets, boundary_start, boundary = _planar_faces(V, F, normals)
    h = 0.5 * voxel_mm * math.sqrt(3.0)
    origin = V.min(axis=0) - reach_mm - voxel_mm
    shape = np.ceil((V.max(axis=0) + reach_mm + voxel_mm - origin) / voxel_mm).astype(np.int64)
    start, cand, cand_mm = _candidates(tri, origin, float(voxel_mm), shape, float(reach_mm), h)
    start, entries, centre_mm = _merge_planar_faces(
        start, cand, cand_mm, origin, float(voxel_mm), shape, h, facet_of, facets, boundary_start, boundary
    )
    return ClosestPointGrid(
        origin=origin, voxel_mm=float(voxel_mm), shape=shape, reach_mm=float(reach_mm), start=start,
        entries=entries, centre_mm=centre_mm.astype(np.float32), triangles=tri, triangle_normals=normals,
        facet_of=facet_of, facets=facets,
    )


def _triangle_rows(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    a = V[F[:, 0]]
    ab = V[F[:, 1]] - a
    ac = V[F[:, 2]] - a
    rows = np.empty((len(F), 12))
    rows[:, _A], rows[:, _AB], rows[:, _AC] = a, ab, ac
    rows[:, 9] = np.einsum("ij,ij->i", ab, ab)
    rows[:, 10] = np.einsum("ij,ij->i", ab, ac)
    rows[:, 11] = np.einsum("ij,ij->i", ac, ac)
    return rows


def _planar_faces(V: np.ndarray, F: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, ...]:
    """The mesh's planar faces (trimesh's facets: coplanar neighbours; every other triangle alone):
    which face each triangle is in, each face's plane (G, 4), and its boundary segments (edges
    used by one of its triangles only) as (G + 1,) offsets into (B, 6) rows of two end points."""
    mesh = trimesh.Trimesh(V, F, process=False)
    groups = [np.asarray(g, dtype=np.int64) for g in mesh.facets]
    alone = np.ones(len(F), dtype=bool)
    for g in groups:
        alone[g] = False
    groups += [np.array([k]) for k in np.flatnonzero(alone)]
    facet_of = np.empty(len(F), dtype=np.int64)
    facets = np.empty((len(groups), 4))
    starts, segments = [0], []
    for i, g in enumerate(groups):
        facet_of[g] = i
        area_weighted = np.cross(V[F[g, 1]] - V[F[g, 0]], V[F[g, 2]] - V[F[g, 0]]).sum(axis=0)
        n = area_weighted / np.linalg.norm(area_weighted)
        facets[i, :3] = n
        facets[i, 3] = float(np.mean(V[F[g].ravel()] @ n))
        edges = np.sort(np.concatenate([F[g][:, [0, 1]], F[g][:, [1, 2]], F[g][:, [2, 0]]]), axis=1)
        unique, count = np.unique(edges, axis=0, return_counts=True)
        once = unique[count == 1]
        segments.append(np.hstack([V[once[:, 0]], V[once[:, 1]]]))
        starts.append(starts[-1] + len(once))
    return facet_of, facets, np.asarray(starts, dtype=np.int64), np.ascontiguousarray(np.concatenate(segments))


@numba.njit(cache=True, nogil=True, inline="always")
def _on_triangle(px, py, pz, t):
    """Closest point on triangle row t to (px, py, pz), and its squared distance (Ericson,
    Real-Time Collision Detection 5.1.5: the Voronoi region of a vertex, an edge or the inside)."""
    ax, ay, az = t[0], t[1], t[2]
    bx, by, bz = t[3], t[4], t[5]
    cx, cy, cz = t[6], t[7], t[8]
    e00, e01, e11 = t[9], t[10], t[11]
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = bx * apx + by * apy + bz * apz
    d2 = cx * apx + cy * apy + cz * apz
    d3, d4 = d1 - e00, d2 - e01  # the same products from vertex b
    d5, d6 = d1 - e01, d2 - e11  # and from vertex c
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    if d1 <= 0.0 and d2 <= 0.0:
        v, w = 0.0, 0.0
    elif d3 >= 0.0 and d4 <= d3:
        v, w = 1.0, 0.0
    elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v, w = d1 / e00, 0.0
    elif d6 >= 0.0 and d5 <= d6:
        v, w = 0.0, 1.0
    elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        v, w = 0.0, d2 / e11
    elif va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        s = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        v, w = 1.0 - s, s
    else:
        den = 1.0 / (va + vb + vc)
        v, w = vb * den, vc * den
    qx = ax + v * bx + w * cx
    qy = ay + v * by + w * cy
    qz = az + v * bz + w * cz
    return qx, qy, qz, (px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2


@numba.njit(cache=True, nogil=True)
def _candidates(tri, origin, voxel, shape, reach, h):
    """Per voxel (CSR): the triangles that can be closest to a point in it, with their distances
    from its centre. Three passes over each triangle's box grown by reach + 3h (beyond it a
    triangle is farther than reach + h + 2h from the centre): the nearest distance of every voxel,
    then the count, then the lists."""
    grow = reach + 3.0 * h
    nv = shape[0] * shape[1] * shape[2]
    nearest = np.full(nv, np.inf)
    nt = tri.shape[0]
    lo = np.empty((nt, 3), np.int64)
    hi = np.empty((nt, 3), np.int64)
    for k in range(nt):
        for d in range(3):
            a = tri[k, d]
            mn = min(a, a + tri[k, 3 + d], a + tri[k, 6 + d]) - grow
            mx = max(a, a + tri[k, 3 + d], a + tri[k, 6 + d]) + grow
            lo[k, d] = max(0, int(math.floor((mn - origin[d]) / voxel)))
            hi[k, d] = min(shape[d] - 1, int(math.floor((mx - origin[d]) / voxel)))
    count = np.zeros(nv, np.int64)
    start = np.zeros(nv + 1, np.int64)
    fill = np.zeros(nv, np.int64)
    out_tri = np.zeros(0, np.int32)
    out_mm = np.zeros(0, np.float64)
    for stage in range(3):
        if stage == 2:
            for v in range(nv):
                start[v + 1] = start[v] + count[v]
            fill[:] = start[:-1]
            out_tri = np.empty(start[nv], np.int32)
            out_mm = np.empty(start[nv], np.float64)
        for k in range(nt):
            t = tri[k]
            for ix in range(lo[k, 0], hi[k, 0] + 1):
                x = origin[0] + (ix + 0.5) * voxel
                for iy in range(lo[k, 1], hi[k, 1] + 1):
                    y = origin[1] + (iy + 0.5) * voxel
                    for iz in range(lo[k, 2], hi[k, 2] + 1):
                        v = (ix * shape[1] + iy) * shape[2] + iz
                        if stage > 0 and nearest[v] > reach + h:
                            continue  # no point of this voxel is within reach of the mesh
                        z = origin[2] + (iz + 0.5) * voxel
                        d = math.sqrt(_on_triangle(x, y, z, t)[3])
                        if stage == 0:
                            nearest[v] = min(nearest[v], d)
                        elif d <= nearest[v] + 2.0 * h + 1e-9:
                            if stage == 1:
                                count[v] += 1
                            else:
                                out_tri[fill[v]] = k
                                out_mm[fill[v]] = d
                                fill[v] += 1
    return start, out_tri, out_mm


@numba.njit(cache=True, nogil=True, inline="always")
def _to_segment(px, py, pz, s):
    dx, dy, dz = s[3] - s[0], s[4] - s[1], s[5] - s[2]
    length2 = dx * dx + dy * dy + dz * dz
    u = 0.0
    if length2 > 0.0:
        u = min(1.0, max(0.0, ((px - s[0]) * dx + (py - s[1]) * dy + (pz - s[2]) * dz) / length2))
    return math.sqrt((px - s[0] - u * dx) ** 2 + (py - s[1] - u * dy) ** 2 + (pz - s[2] - u * dz) ** 2)


@numba.njit(cache=True, nogil=True)
def _merge_planar_faces(start, cand, cand_mm, origin, voxel, shape, h, facet_of, facets, boundary_start, boundary):
    """Replace a voxel's triangles of one planar face by the face's plane where the centre projects
    inside the face at least h from its boundary; sort every voxel's entries by distance."""
    nv = start.shape[0] - 1
    new_start = np.zeros(nv + 1, np.int64)
    entries = np.empty(cand.shape[0], np.int32)
    centre_mm = np.empty(cand.shape[0], np.float64)
    pos = 0
    for v in range(nv):
        new_start[v] = pos
        s, e = start[v], start[v + 1]
        if s == e:
            continue
        x = origin[0] + (v // (shape[1] * shape[2]) + 0.5) * voxel
        y = origin[1] + ((v // shape[2]) % shape[1] + 0.5) * voxel
        z = origin[2] + (v % shape[2] + 0.5) * voxel
        for j in range(s, e):
            g = facet_of[cand[j]]
            first = True
            for i in range(s, j):
                if facet_of[cand[i]] == g:
                    first = False
                    break
            if not first:
                continue  # this face was handled at its first triangle
            above = facets[g, 0] * x + facets[g, 1] * y + facets[g, 2] * z - facets[g, 3]
            inside = False
            for i in range(j, e):
                if facet_of[cand[i]] == g and abs(cand_mm[i] - abs(above)) < _ON_PLANE_MM:
                    inside = True
                    break
            clear = inside
            if inside:
                fx, fy, fz = x - above * facets[g, 0], y - above * facets[g, 1], z - above * facets[g, 2]
                for b in range(boundary_start[g], boundary_start[g + 1]):
                    if _to_segment(fx, fy, fz, boundary[b]) < h + _ON_PLANE_MM:
                        clear = False
                        break
            if clear:
                entries[pos] = -1 - g
                centre_mm[pos] = abs(above)
                pos += 1
            else:
                for i in range(j, e):
                    if facet_of[cand[i]] == g:
                        entries[pos] = cand[i]
                        centre_mm[pos] = cand_mm[i]
                        pos += 1
        order = np.argsort(centre_mm[new_start[v]:pos], kind="mergesort")
        entries[new_start[v]:pos] = entries[new_start[v]:pos][order]
        centre_mm[new_start[v]:pos] = centre_mm[new_start[v]:pos][order]
    new_start[nv] = pos
    return new_start, entries[:pos].copy(), centre_mm[:pos].copy()


@numba.njit(cache=True, nogil=True)
def _query(p, origin, voxel, shape, start, entries, centre_mm, tri, tri_normals, facets, out):
    for i in range(p.shape[0]):
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        for c in range(6):
            out[i, c] = np.nan
        out[i, 6] = np.inf
        fx, fy, fz = (px - origin[0]) / voxel, (py - origin[1]) / voxel, (pz - origin[2]) / voxel
        if not (0.0 <= fx < shape[0] and 0.0 <= fy < shape[1] and 0.0 <= fz < shape[2]):
            continue  # (NaN coordinates land here too)
        ix, iy, iz = int(fx), int(fy), int(fz)
        v = (ix * shape[1] + iy) * shape[2] + iz
        off = math.sqrt((fx - ix - 0.5) ** 2 + (fy - iy - 0.5) ** 2 + (fz - iz - 0.5) ** 2) * voxel
        best = np.inf
        for j in range(start[v], start[v + 1]):
            if centre_mm[j] - off > best + _ROUNDING_MM:
                break  # every later entry is farther from p than the best
            k = entries[j]
            if k < 0:
                g = -1 - k
                above = facets[g, 0] * px + facets[g, 1] * py + facets[g, 2] * pz - facets[g, 3]
                if abs(above) < best:
                    best = abs(above)
                    out[i, 0] = px - above * facets[g, 0]
                    out[i, 1] = py - above * facets[g, 1]
                    out[i, 2] = pz - above * facets[g, 2]
                    out[i, 3], out[i, 4], out[i, 5] = facets[g, 0], facets[g, 1], facets[g, 2]
            else:
                qx, qy, qz, d2 = _on_triangle(px, py, pz, tri[k])
                d = math.sqrt(d2)
                if d < best:
                    best = d
                    out[i, 0], out[i, 1], out[i, 2] = qx, qy, qz
                    out[i, 3], out[i, 4], out[i, 5] = tri_normals[k, 0], tri_normals[k, 1], tri_normals[k, 2]
        out[i, 6] = best
