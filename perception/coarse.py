"""Coarse registration: pose hypotheses for one scene segment against one model.

Two sources, both cheap enough to run several times:
- stable-pose yaw search: the part lies on the belt on one of its stable faces, so only x, y and
  yaw are unknown; a grid over yaw scored against a top-view template finds them without features;
- FPFH + RANSAC (open3d), several seeded runs, for anything the stable poses do not explain.
Hypotheses go on to the fine stage and verification (perception.detect), which decide.
A pose here is T_base_part; RANSAC registers source = scene segment onto target = model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import open3d as o3d
from scipy import ndimage

from perception.geometry import (
    OPEN3D_RANDOM,
    invert,
    one_per_voxel,
    rotation_angle,
    transform_points,
)
from perception.types import PartModel, Plane

reg = o3d.pipelines.registration


@dataclass(frozen=True, eq=False)
class SceneFeatures:
    points: np.ndarray  # (M, 3) base frame, coarse voxel
    normals: np.ndarray  # (M, 3) oriented towards the camera
    fpfh: np.ndarray  # (M, 33)
    voxel_mm: float


@dataclass(frozen=True, eq=False)
class Hypothesis:
    T_base_part: np.ndarray
    score: float  # source-specific, higher is better
    source: str  # "yaw", "recentred", "ransac" or "sweep"


def _cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.require(points, np.float64, ["C", "W"])))
    if normals is not None:
        c.normals = o3d.utility.Vector3dVector(np.require(normals, np.float64, ["C", "W"]))
    return c


def scene_features(points_base: np.ndarray, camera_position_base: np.ndarray, voxel_mm: float) -> SceneFeatures:
    """Coarse-voxel samples of a segment with normals (towards the camera) and FPFH."""
    cloud = _cloud(points_base[one_per_voxel(points_base, voxel_mm)])
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel_mm, max_nn=30))
    cloud.orient_normals_towards_camera_location(camera_position_base)
    feat = reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel_mm, max_nn=100))
    return SceneFeatures(
        np.asarray(cloud.points), np.asarray(cloud.normals), np.asarray(feat.data).T.copy(), voxel_mm
    )


def plane_frame(plane: Plane, origin_hint: np.ndarray) -> np.ndarray:
    """T_base_plane: z along the plane normal, origin on the plane below `origin_hint`."""
    z = plane.normal / np.linalg.norm(plane.normal)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = origin_hint - plane.signed_distance(origin_hint[None])[0] * z
    return T


class _HeightRaster:
    """Top height per xy cell of a point set, dilated by one cell so lookups tolerate ~1 cell."""

    def __init__(self, points: np.ndarray, cell: float) -> None:
        self.cell = cell
        self.origin = points[:, :2].min(axis=0) - 2 * cell
        ij = np.floor((points[:, :2] - self.origin) / cell).astype(np.int64)
        shape = ij.max(axis=0) + 3
        top = np.full(shape, -np.inf)
        np.maximum.at(top, (ij[:, 0], ij[:, 1]), points[:, 2])
        self.top = ndimage.maximum_filter(top, size=3, mode="constant", cval=-np.inf)
        # the lowest top in the neighbourhood too: a lookup passes if it lies between them
        low = np.where(np.isfinite(top), top, np.inf)
        self.low = -ndimage.maximum_filter(-low, size=3, mode="constant", cval=-np.inf)
        # Lookups read flat copies with one sentinel cell all round (a top below everything, a low
        # above it): a point off the raster is clipped onto a sentinel and misses, so the yaw
        # search, which makes ~30k lookups a placement, needs no bounds test (~2x faster).
        self._padded_width = self.top.shape[1] + 2
        self._windows: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def _window(self, gate_z: float) -> tuple[np.ndarray, np.ndarray]:
        """Flat, padded (highest, lowest) height a point may have in each cell to hit it."""
        if gate_z not in self._windows:
            self._windows[gate_z] = (
                np.pad(self.top + gate_z, 1, constant_values=-np.inf).ravel(),
                np.pad(self.low - gate_z, 1, constant_values=np.inf).ravel(),
            )
        return self._windows[gate_z]

    def hit_share(self, points: np.ndarray, thetas: np.ndarray, centre_from: np.ndarray,
                  centre_to: np.ndarray, gate_z: float) -> np.ndarray:
        """(K,) share of `points` that land on a surface of the raster when turned about z by each
        theta with centre_from moved onto centre_to ((2,), or (K, 2): one per theta)."""
        thetas = np.asarray(thetas, dtype=np.float64)
        to = np.asarray(centre_to, dtype=np.float64).reshape(-1, 2)  # one centre, or one per placement
        highest, lowest = self._window(gate_z)
        return _hit_shares(np.ascontiguousarray(points, dtype=np.float64), np.cos(thetas), np.sin(thetas),
                           float(centre_from[0]), float(centre_from[1]), to, highest, lowest,
                           float(self.origin[0]), float(self.origin[1]), float(self.cell),
                           self.top.shape[0] + 1, self.top.shape[1] + 1, self._padded_width)


@numba.njit(cache=True, nogil=True)
def _hit_shares(points, cos_t, sin_t, from_x, from_y, to, highest, lowest, origin_x, origin_y, cell,
                last_x, last_y, width):
    """_HeightRaster.hit_share, one compiled pass per yaw (as numpy it built (K, N) arrays of
    coordinates and cells, a tenth of a cluttered frame). The same arithmetic in the same order,
    so the same cells: the padded index floor((v - origin) / cell) + 1, clipped to the sentinels."""
    n = points.shape[0]
    out = np.empty(len(cos_t))
    for k in range(len(cos_t)):
        c, s = cos_t[k], sin_t[k]
        tx, ty = (to[k, 0], to[k, 1]) if to.shape[0] > 1 else (to[0, 0], to[0, 1])
        hits = 0
        for i in range(n):
            x = points[i, 0] - from_x
            y = points[i, 1] - from_y
            u = min(max(math.floor(((c * x - s * y + tx) - origin_x) / cell) + 1.0, 0.0), last_x)
            v = min(max(math.floor(((s * x + c * y + ty) - origin_y) / cell) + 1.0, 0.0), last_y)
            at = int(u) * width + int(v)
            z = points[i, 2]
            if z <= highest[at] and z >= lowest[at]:
                hits += 1
        out[k] = hits / n if n else np.nan  # (as numpy's mean of nothing)
    return out


def warm_up() -> None:
    """Load the compiled lookup (numba: compiled once per clone, then loaded from its cache, which
    takes a few hundred ms the first time a process calls it)."""
    raster = _HeightRaster(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]), 1.0)
    raster.hit_share(np.zeros((1, 3)), np.zeros(1), np.zeros(2), np.zeros(2), 1.0)


def _rot_z(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros((len(theta), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def _f1(P: np.ndarray, M: np.ndarray, scene: _HeightRaster, template: _HeightRaster,
        thetas: np.ndarray, cP: np.ndarray, cM: np.ndarray, gate_z: float) -> np.ndarray:
    """F1 of segment-on-template and template-on-segment for the placements at each yaw."""
    return _harmonic_mean(template.hit_share(P, -thetas, cP, cM, gate_z), scene.hit_share(M, thetas, cM, cP, gate_z))


def _harmonic_mean(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """F1 of the two hit shares (segment on template, template on segment)."""
    return 2 * a * b / np.maximum(a + b, 1e-9)


RECENTRE_REACH_MM = 14.0
RECENTRED = "recentred"


def _f1_placed(P, M, scene, template, thetas, shifts, cP, cM, gate_z):
    """(K,) F1 of the placements at yaw thetas[k] moved by shifts[k] ((K, 2), plane xy)."""
    # the segment turned onto the template: p -> R(-theta) (p - cP - d) + cM
    back = np.einsum("kij,kj->ki", _rot_z(-thetas)[:, :2, :2], shifts)
    a = template.hit_share(P, -thetas, cP, cM - back, gate_z)
    return _harmonic_mean(a, scene.hit_share(M, thetas, cM, cP + shifts, gate_z))


def _f1_shifted(P, M, scene, template, theta, cP, cM, gate_z, shifts):
    """(K,) F1 of the placement at yaw theta moved by each of shifts ((K, 2), plane xy)."""
    return _f1_placed(P, M, scene, template, np.full(len(shifts), theta), shifts, cP, cM, gate_z)


def _recentred(P, M, scene, template, theta, cP, cM, gate_z, yaw_offsets, cell, shift=None,
               reach=RECENTRE_REACH_MM):
    """(F1, yaw, xy shift) of a placement moved to its best F1 within `reach` of `shift` (none:
    the centred placement), on a grid of two cells, then of one cell around its best, turned
    again after each.

    Centroids align only when the segment holds all of its part: of a bracket whose end went to
    its neighbour's segment, the centroid was 7 mm from the part's, and refinement from there
    stopped 6 mm off."""
    shift = np.zeros(2) if shift is None else np.asarray(shift, dtype=np.float64)
    for step, within in ((2 * cell, reach), (cell, 2 * cell)):
        g = np.arange(-within, within + 1e-9, step)
        shifts = shift + np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
        shift = shifts[int(np.argmax(_f1_shifted(P, M, scene, template, theta, cP, cM, gate_z, shifts)))]
        local = theta + yaw_offsets
        f_local = _f1(P, M, scene, template, local, cP + shift, cM, gate_z)
        best = int(np.argmax(f_local))
        theta = float(local[best])
    return float(f_local[best]), theta, shift


# The recentring's yaw grid is also scored moved off the centroid, on a grid this coarse within
# RECENTRE_REACH_MM: of a Z bracket standing on its end, 40 % of it in a neighbour's segment
# (structured-light clutter, seed 2), the true placement lay 6-10 mm off the centroid and scored
# F1 0.74-0.84 there, 0.21-0.35 centred at its yaw, which so was no peak of the centred grid; no
# peak recentred came within 3 mm and 5 deg of it (in one scene all were 180 deg off), and the
# segment was rejected. The peaks found so are tried only where the centred ones fail
# (perception.detect, OFF_CENTROID_MIN_F1).
SHIFT_GRID_MM = 5.0


def _shift_grid() -> np.ndarray:
    g = np.arange(-math.floor(RECENTRE_REACH_MM / SHIFT_GRID_MM), math.floor(RECENTRE_REACH_MM / SHIFT_GRID_MM) + 1)
    shifts = SHIFT_GRID_MM * np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    return shifts[np.linalg.norm(shifts, axis=1) <= RECENTRE_REACH_MM]


def _shifted_peaks(P, M, scene, template, thetas, cP, cM, gate_z) -> list[tuple[float, float, np.ndarray]]:
    """(F1, yaw, shift) at each peak over yaw of the best F1 over the shift grid."""
    shifts = _shift_grid()
    f1 = _f1_placed(P, M, scene, template, np.repeat(thetas, len(shifts)), np.tile(shifts, (len(thetas), 1)),
                    cP, cM, gate_z).reshape(len(thetas), len(shifts))
    at, best = f1.argmax(axis=1), f1.max(axis=1)
    peaks = np.flatnonzero((best >= np.roll(best, 1)) & (best > np.roll(best, -1)))
    return [(float(best[k]), float(thetas[k]), shifts[at[k]]) for k in peaks]


YAW_GRID_POINTS = 400  # points per side scored on the full yaw grid


def _sparse(points: np.ndarray) -> np.ndarray:
    step = max(1, len(points) // YAW_GRID_POINTS)
    return points[::step]


def _templates(model: PartModel, cell: float) -> list[tuple[_HeightRaster, np.ndarray, np.ndarray] | None]:
    """Per rest template (None if empty): its top-height raster, one point per coarse voxel and its
    xy centre; built once per model (they took ~7 ms of every segment's yaw search)."""
    key = ("yaw_templates", cell)
    cached = model.runtime.get(key)
    if cached is None:
        cached = [
            None if len(M_all) == 0 else
            (_HeightRaster(M_all, cell), M_all[one_per_voxel(M_all, model.spec.coarse_voxel_mm)], M_all[:, :2].mean(axis=0))
            for M_all in model.rest_templates
        ]
        model.runtime[key] = cached
    return cached


def yaw_hypotheses(
    points_base: np.ndarray,
    model: PartModel,
    plane: Plane,
    step_deg: float = 5.0,
    count: int = 4,
    gate_mm: float = 4.5,
    recentre: bool = False,
    off_centroid: bool = False,
) -> list[Hypothesis]:
    """Best (stable pose, yaw, xy) placements of the model on the plane under the segment.

    Both point sets go into top-height rasters; a placement is scored by the F1 of "segment point
    lands on the template" and "template point lands on the segment", so a template that is too
    large or too small for the segment scores low either way. xy comes from aligning centroids;
    yaw from a grid, then a finer local grid around every peak.
    recentre: each placement is then moved in xy to its best F1 (within RECENTRE_REACH_MM) and
    turned again there (_recentred), for a segment that holds only part of its part; those it
    moved or turned have the source RECENTRED, the others are the centred ones.
    off_centroid (with recentre): the peaks are those of the yaw grid scored moved over a grid of
    shifts within the reach too (_shifted_peaks), each recentred from its shift.
    """
    if len(points_base) < 10:
        return []
    T_base_plane = plane_frame(plane, points_base.mean(axis=0))
    P_all = transform_points(invert(T_base_plane), points_base)
    cP = P_all[:, :2].mean(axis=0)
    cell = model.spec.coarse_voxel_mm * 0.5
    scene = _HeightRaster(P_all, cell)
    P = P_all[one_per_voxel(P_all, model.spec.coarse_voxel_mm)]
    thetas = np.radians(np.arange(0.0, 360.0, step_deg))
    fine_offsets = np.radians(np.linspace(-step_deg / 2, step_deg / 2, 11))
    peaks_all: list[tuple[float, float, int, np.ndarray]] = []
    rasters = _templates(model, cell)
    P_sparse = _sparse(P)
    for s, entry in enumerate(rasters):
        if entry is None:
            continue
        template, M, cM = entry
        # the full yaw grid on a sparse subset finds the peaks; the local grid below uses all
        if recentre and off_centroid:
            peaks_all += [(f, th, s, d) for f, th, d in
                          _shifted_peaks(P_sparse, _sparse(M), scene, template, thetas, cP, cM, gate_mm)]
            continue
        f1 = _f1(P_sparse, _sparse(M), scene, template, thetas, cP, cM, gate_mm)
        # circular local maxima: one hypothesis per peak, not a plateau of neighbours
        peaks = np.flatnonzero((f1 >= np.roll(f1, 1)) & (f1 > np.roll(f1, -1)))
        peaks_all += [(float(f1[k]), float(thetas[k]), s, np.zeros(2)) for k in peaks]
    peaks_all.sort(key=lambda x: -x[0])
    found: list[tuple[float, float, int, np.ndarray, str]] = []
    for _, theta0, s, shift0 in peaks_all[:count]:
        template, M, cM = rasters[s]
        local = theta0 + fine_offsets
        f_local = _f1(P, M, scene, template, local, cP + shift0, cM, gate_mm)
        best = int(np.argmax(f_local))
        score, theta, shift = float(f_local[best]), float(local[best]), np.zeros(2)
        source = "yaw"
        if recentre:
            centred = not shift0.any()
            score, theta, shift = _recentred(P, M, scene, template, theta, cP, cM, gate_mm, fine_offsets, cell,
                                             shift0, RECENTRE_REACH_MM if centred else SHIFT_GRID_MM)
            if shift.any() or not centred or theta != float(local[best]):
                source = RECENTRED
        found.append((score, theta, s, shift, source))
    found.sort(key=lambda x: -x[0])
    out = []
    for score, theta, s, shift, source in found[:count]:
        cM = rasters[s][2]
        Rz = _rot_z(np.array([theta]))[0]
        T_plane_rest = np.eye(4)
        T_plane_rest[:3, :3] = Rz
        T_plane_rest[:2, 3] = cP + shift - Rz[:2, :2] @ cM
        out.append(Hypothesis(T_base_plane @ T_plane_rest @ model.stable_poses[s], score, source))
    return out


def ransac_hypotheses(
    features: SceneFeatures,
    model: PartModel,
    count: int = 3,
    iterations: int = 30000,
    seed: int = 0,
) -> list[Hypothesis]:
    """`count` independent FPFH + RANSAC runs (seeds seed, seed+1, ...).

    One run flips near-symmetric parts now and then; independent runs, each verified later,
    make it unlikely that every run flips the same way.
    """
    if len(features.points) < 10:
        return []
    v = features.voxel_mm
    src = _cloud(features.points, features.normals)
    tgt = _cloud(model.coarse_points, model.coarse_normals)
    f_src = reg.Feature()
    f_src.data = np.ascontiguousarray(features.fpfh.T)
    f_tgt = reg.Feature()
    f_tgt.data = np.ascontiguousarray(model.coarse_fpfh.T)
    out = []
    for i in range(count):
        with OPEN3D_RANDOM:
            o3d.utility.random.seed(seed + i)
            res = _ransac(src, tgt, f_src, f_tgt, v, iterations)
        # RANSAC estimates T_part_base (scene -> model); hypotheses are T_base_part
        out.append(Hypothesis(invert(np.asarray(res.transformation)), float(res.fitness), "ransac"))
    return out


def _ransac(src, tgt, f_src, f_tgt, v: float, iterations: int):
    return reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        f_src,
        f_tgt,
        False,  # flat parts have few distinctive features: a mutual filter leaves almost none
        1.5 * v,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
        reg.RANSACConvergenceCriteria(iterations, 0.999),
    )


def same_pose(A: np.ndarray, B: np.ndarray, group, trans_mm: float, rot_deg: float) -> bool:
    for S in group:
        BS = B @ S
        if (
            np.linalg.norm(A[:3, 3] - BS[:3, 3]) < trans_mm
            and np.degrees(rotation_angle(A[:3, :3].T @ BS[:3, :3])) < rot_deg
        ):
            return True
    return False
