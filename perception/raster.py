"""Depth rendering of a mesh by z-buffer rasterisation: what ray casting through the pixel centres
gives, without a ray per pixel.

A pixel's ray (x, y, 1) t (camera frame, t the camera depth) hits a triangle exactly when the
pixel centre lies inside the triangle's projection (a pinhole maps the triangle's plane to the
image projectively, edges to edges), and then t = (n . a) / (n . (x, y, 1)) for the plane through
vertex a with normal n. So each triangle is scanned over the pixel centres its projection holds,
row by row, and the nearest t kept: the same depth as the ray cast, in float64 rather than
open3d's float32. Over 120 random views of the blank, bracket and plate meshes (1.5 M pixels
hit) the same pixels were hit, at depths within 1.5e-3 mm but for one: there open3d's float32
test counted a triangle 6e-6 px outside its outline edge, in front of the part's far wall.
Rendering took 1.7 / 0.85 / 0.3 ms against open3d's 7.5 / 4.0 / 2.4 (blank, bracket, plate).
tests/perception/test_perception_raster.py holds the agreement.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# A pixel centre this far outside a triangle's edge (in edge-function units, px^2 scaled by the
# edge length) still counts as inside: centres on an edge shared by two triangles belong to both
# (the nearer depth wins, the same on the edge), so no crack opens between them.
INSIDE_EPS = 1e-9


def rasterize(
    vertices_camera: np.ndarray,
    triangles: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    u0: int,
    v0: int,
    shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (h, w) (camera z, mm, inf where no triangle) of the window whose top-left pixel is
    (u0, v0), and the index of the triangle seen at each pixel (-1 where none). Every vertex must
    lie in front of the camera (z > 0)."""
    h, w = shape
    depth = np.full((h, w), np.inf)
    seen = np.full((h, w), -1, dtype=np.int64)
    if h > 0 and w > 0 and len(triangles):
        _scan(np.ascontiguousarray(vertices_camera, dtype=np.float64), np.ascontiguousarray(triangles),
              fx, fy, cx, cy, u0, v0, depth, seen)
    return depth, seen


@numba.njit(cache=True, nogil=True)
def _scan(vc, tris, fx, fy, cx, cy, u0, v0, depth, seen):
    h, w = depth.shape
    n_v = vc.shape[0]
    pu = np.empty(n_v)
    pv = np.empty(n_v)
    for i in range(n_v):
        pu[i] = fx * vc[i, 0] / vc[i, 2] + cx
        pv[i] = fy * vc[i, 1] / vc[i, 2] + cy
    for k in range(tris.shape[0]):
        a, b, c = tris[k, 0], tris[k, 1], tris[k, 2]
        ax, ay, bx, by, qx, qy = pu[a], pv[a], pu[b], pv[b], pu[c], pv[c]
        area = (bx - ax) * (qy - ay) - (by - ay) * (qx - ax)
        if area == 0.0:
            continue  # seen edge-on: its neighbours hold the surface there
        s = 1.0 if area > 0.0 else -1.0
        # the plane n . X = n . A in the camera frame
        e1x, e1y, e1z = vc[b, 0] - vc[a, 0], vc[b, 1] - vc[a, 1], vc[b, 2] - vc[a, 2]
        e2x, e2y, e2z = vc[c, 0] - vc[a, 0], vc[c, 1] - vc[a, 1], vc[c, 2] - vc[a, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        nd = nx * vc[a, 0] + ny * vc[a, 1] + nz * vc[a, 2]
        # edge tolerances scaled by each edge's length, so the slack is a distance in pixels
        tol_a = INSIDE_EPS * math.hypot(qx - bx, qy - by)
        tol_b = INSIDE_EPS * math.hypot(ax - qx, ay - qy)
        tol_c = INSIDE_EPS * math.hypot(bx - ax, by - ay)
        r_lo = max(int(math.ceil(min(ay, by, qy) - 1e-9)), v0)
        r_hi = min(int(math.floor(max(ay, by, qy) + 1e-9)), v0 + h - 1)
        c_lo = max(int(math.ceil(min(ax, bx, qx) - 1e-9)), u0)
        c_hi = min(int(math.floor(max(ax, bx, qx) + 1e-9)), u0 + w - 1)
        if r_lo > r_hi or c_lo > c_hi:
            continue
        for v in range(r_lo, r_hi + 1):
            y = float(v)
            # the row's span: where the three edge functions are non-negative along it
            lo, hi = float(c_lo), float(c_hi)
            lo, hi = _clip_span(lo, hi, y, bx, by, qx, qy, s, tol_a)
            lo, hi = _clip_span(lo, hi, y, qx, qy, ax, ay, s, tol_b)
            lo, hi = _clip_span(lo, hi, y, ax, ay, bx, by, s, tol_c)
            if lo > hi:
                continue
            yn = (y - cy) / fy
            for u in range(int(math.ceil(lo)), int(math.floor(hi)) + 1):
                x = float(u)
                if (s * ((qx - bx) * (y - by) - (qy - by) * (x - bx)) < -tol_a
                        or s * ((ax - qx) * (y - qy) - (ay - qy) * (x - qx)) < -tol_b
                        or s * ((bx - ax) * (y - ay) - (by - ay) * (x - ax)) < -tol_c):
                    continue
                xn = (x - cx) / fx
                den = nx * xn + ny * yn + nz
                if den == 0.0:
                    continue
                t = nd / den
                if t > 0.0 and t < depth[v - v0, u - u0]:
                    depth[v - v0, u - u0] = t
                    seen[v - v0, u - u0] = k


@numba.njit(cache=True, nogil=True)
def _clip_span(lo, hi, y, px, py, qx, qy, s, tol):
    """[lo, hi] cut to the u where the edge function of the edge p -> q is >= -tol on row y:
    s ((qx - px)(y - py) - (qy - py)(u - px)) >= -tol, linear in u."""
    du = -(qy - py) * s  # d/du of the edge function
    base = s * ((qx - px) * (y - py) + (qy - py) * px)
    if du > 0.0:
        lo = max(lo, (-tol - base) / du - 1e-9)
    elif du < 0.0:
        hi = min(hi, (-tol - base) / du + 1e-9)
    elif base < -tol:
        hi = lo - 1.0  # a horizontal edge with the row on its outer side
    return lo, hi
