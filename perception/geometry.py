"""Rigid transforms, pinhole projection and symmetry helpers shared by perception and the sim."""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence

import numba
import numpy as np

from perception.types import Camera, Generator, Plane


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


# open3d's RANSAC draws from one process-wide generator: seeding and drawing must not interleave
# between threads, or two concurrent detections would each lose their determinism.
OPEN3D_RANDOM = threading.Lock()


def one_per_voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    """Sorted indices of one point per occupied voxel: unlike centroids, the points stay on the
    surface they were sampled from."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    # np.unique on rows (axis=0) sorts structured views and took ~9 ms a part; on one integer per
    # voxel it finds the same first point of every voxel
    _, idx = np.unique(voxel_ids(np.floor(points / voxel).astype(np.int64)), return_index=True)
    return np.sort(idx)


def voxel_ids(keys: np.ndarray) -> np.ndarray:
    """(N, 3) integer voxel keys -> one integer per voxel (equal keys, equal integers)."""
    keys = keys - keys.min(axis=0)
    span = keys.max(axis=0) + 1
    return (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]


def invert(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def rotation_about(axis: Sequence[float], angle: float) -> np.ndarray:
    """4x4 rotation by `angle` (rad) about a unit axis through the origin (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)
    return T


def pose(R: np.ndarray | None = None, t: Sequence[float] | None = None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R[:3, :3]
    if t is not None:
        T[:3, 3] = t
    return T


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Small-motion update: xi = (rx, ry, rz, tx, ty, tz), rotation as a rotation vector."""
    angle = float(np.linalg.norm(xi[:3]))
    T = rotation_about(xi[:3], angle) if angle > 1e-15 else np.eye(4)
    T[:3, 3] = xi[3:]
    return T


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix; atan2 keeps it accurate near 0, where arccos is not."""
    R = R[:3, :3]
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arctan2(s, c))


def pixel_directions(camera: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Ray directions (N, 3) with z = 1 through pixel coordinates (u, v), so t_hit is depth."""
    d = np.empty((u.size, 3))
    d[:, 0] = (u.ravel() - camera.cx) / camera.fx
    d[:, 1] = (v.ravel() - camera.cy) / camera.fy
    d[:, 2] = 1.0
    return d


def plane_in_camera(plane: Plane, T_base_camera: np.ndarray) -> Plane:
    """A base-frame plane in the camera frame."""
    return Plane(T_base_camera[:3, :3].T @ plane.normal, plane.d + float(plane.normal @ T_base_camera[:3, 3]))


def plane_depth(plane_camera: Plane, camera: Camera, u0: int, v0: int, shape: tuple[int, int]) -> np.ndarray:
    """(h, w) depth (mm) at which each pixel of the window from (u0, v0) meets a camera-frame plane
    in front of the camera; inf where its ray does not."""
    vv, uu = np.mgrid[v0 : v0 + shape[0], u0 : u0 + shape[1]]
    n = plane_camera.normal
    dot = n[0] * (uu - camera.cx) / camera.fx + n[1] * (vv - camera.cy) / camera.fy + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dot < 0, -plane_camera.d / dot, np.inf)


def image_directions(camera: Camera) -> np.ndarray:
    """(H*W, 3) z = 1 ray directions of every pixel, row-major."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    return pixel_directions(camera, u, v)


def backproject(depth: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels of a depth image (NaN = no return) -> (N, 3) camera points and flat indices."""
    flat = depth.ravel()
    pixels = np.flatnonzero(np.isfinite(flat))
    z = flat[pixels].astype(np.float64)
    v, u = np.divmod(pixels, camera.width)
    points = np.empty((pixels.size, 3))
    points[:, 0] = (u - camera.cx) / camera.fx * z
    points[:, 1] = (v - camera.cy) / camera.fy * z
    points[:, 2] = z
    return points, pixels


def project(points_camera: np.ndarray, camera: Camera) -> np.ndarray:
    """(N, 3) camera points -> (N, 2) pixel coordinates (u, v)."""
    z = points_camera[:, 2]
    return np.stack(
        [camera.fx * points_camera[:, 0] / z + camera.cx, camera.fy * points_camera[:, 1] / z + camera.cy],
        axis=1,
    )


def symmetry_group(generators: Sequence[Generator], tol: float = 1e-6) -> tuple[np.ndarray, ...]:
    """Closure of the generator rotations (axes through the part origin), identity first.

    A generator (axis, n) contributes the rotation by 2*pi/n; the group is closed under products, so
    (z, 4) and (x, 2) give the 8 rotations of a square plate.
    """
    gens = [rotation_about(axis, 2 * np.pi / order) for axis, order in generators if order > 1]
    group = [np.eye(4)]
    frontier = [np.eye(4)]
    while frontier:
        new = []
        for g in frontier:
            for h in gens:
                cand = h @ g
                if not any(np.abs(cand - e).max() < tol for e in group):
                    group.append(cand)
                    new.append(cand)
        frontier = new
        if len(group) > 1000:
            raise ValueError("symmetry generators do not close into a finite group")
    return tuple(group)


def pose_error(
    T_est: np.ndarray, T_true: np.ndarray, symmetry_group: Sequence[np.ndarray] = ()
) -> tuple[float, float]:
    """Symmetry-aware error: translation of the part origin (mm) and rotation angle (deg).

    Minimum over the group elements S of the error between T_est and T_true @ S. Symmetry axes pass
    through the part origin, so the translation error does not depend on S.
    """
    group = list(symmetry_group) or [np.eye(4)]
    best_rot = np.inf
    best_trans = np.inf
    for S in group:
        T = T_true @ S
        rot = np.degrees(rotation_angle(T_est[:3, :3].T @ T[:3, :3]))
        if rot < best_rot:
            best_rot = rot
            best_trans = float(np.linalg.norm(T_est[:3, 3] - T[:3, 3]))
    return best_trans, float(best_rot)


def canonical_pose(T: np.ndarray, symmetry_group: Sequence[np.ndarray], reference: np.ndarray) -> np.ndarray:
    """The symmetric equivalent T @ S whose rotation is closest to `reference` (for stable output)."""
    best = T
    best_angle = np.inf
    for S in symmetry_group:
        cand = T @ S
        a = rotation_angle(reference[:3, :3].T @ cand[:3, :3])
        if a < best_angle:
            best, best_angle = cand, a
    return best


@numba.njit(cache=True, nogil=True)
def hull_candidates(p: np.ndarray) -> np.ndarray:
    """Mask of the 2D points not strictly inside the octagon of their extremes along x, y and the
    two diagonals (Akl-Toussaint): every vertex of their convex hull is among them, and qhull over
    the ~1 % of a footprint's points left takes a twentieth of the time it takes over all of them."""
    n = len(p)
    keep = np.ones(n, dtype=np.bool_)
    if n == 0:
        return keep
    # extremes in the order of their directions' angles (-90, -45, 0, ... 225 deg): counterclockwise
    # (the first of equal ones, as numpy's argmin and argmax)
    at = np.zeros(8, dtype=np.int64)
    for i in range(1, n):
        x, y = p[i, 0], p[i, 1]
        if y < p[at[0], 1]:
            at[0] = i
        if x - y > p[at[1], 0] - p[at[1], 1]:
            at[1] = i
        if x > p[at[2], 0]:
            at[2] = i
        if x + y > p[at[3], 0] + p[at[3], 1]:
            at[3] = i
        if y > p[at[4], 1]:
            at[4] = i
        if x - y < p[at[5], 0] - p[at[5], 1]:
            at[5] = i
        if x < p[at[6], 0]:
            at[6] = i
        if x + y < p[at[7], 0] + p[at[7], 1]:
            at[7] = i
    corners = np.empty((8, 2))
    m = 0
    for k in range(8):  # repeated corners dropped
        c = p[at[k]]
        if m == 0 or c[0] != corners[m - 1, 0] or c[1] != corners[m - 1, 1]:
            corners[m] = c
            m += 1
    if m > 1 and corners[m - 1, 0] == corners[0, 0] and corners[m - 1, 1] == corners[0, 1]:
        m -= 1
    if m < 3:
        return keep
    # inside by a margin far above rounding: left of every edge by more than `margin` of its length
    margin = 1e-9 * max(p[at[2], 0] - p[at[6], 0], p[at[4], 1] - p[at[0], 1])
    edge = np.empty((m, 3))
    for k in range(m):
        ex, ey = corners[(k + 1) % m, 0] - corners[k, 0], corners[(k + 1) % m, 1] - corners[k, 1]
        edge[k, 0], edge[k, 1], edge[k, 2] = ex, ey, margin * math.hypot(ex, ey)
    for i in range(n):
        x, y = p[i, 0], p[i, 1]
        for k in range(m):
            if edge[k, 0] * (y - corners[k, 1]) - edge[k, 1] * (x - corners[k, 0]) <= edge[k, 2]:
                break  # on or outside an edge
        else:
            keep[i] = False
    return keep
