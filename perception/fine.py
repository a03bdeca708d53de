"""Fine registration: robust Gauss-Newton on surface and silhouette residuals against the CAD model.

Seen from a camera above a belt, a flat part shows its top faces and almost nothing of its walls.
Point-to-plane ICP on those faces fixes height, roll and pitch but leaves x, y and yaw free up to
the slack of the outline. The silhouette carries them: every pixel pair where the segment ends in
the depth image is an edge observation (the edge lies between the two pixel centres), and the
model's silhouette edges for the current pose are known exactly from the mesh. So each iteration
minimises, with exact CAD normals and robust (Cauchy) weights,
  - surface: n . (T p - c), c the closest mesh point to the scene point p (source = scene),
  - contour: m . (T b - e), e the nearest model silhouette-edge sample to the scene edge point b,
    m the edge normal perpendicular to the viewing ray (so edge depth errors do not leak in).
Both residuals have the point-to-plane form, so one 6x6 normal equation solves them together.
A sharp outline (structured light) is fitted at the finest gate by each pair's interval instead of
its midpoint (_interval_terms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import open3d as o3d
from scipy.special import ndtr

from perception import closest, neighbours
from perception.geometry import invert, se3_exp, transform_points
from perception.models import closest_grid, mesh_scene, nearest_rest_facet, rest_contacts
from perception.types import EdgeObservations, PartModel, Plane

# A silhouette edge: one adjacent face looks towards the camera, the other is turned away or so
# grazing (beyond ~78 deg) that sensors return nothing from it.
FRONT_FACING_COS = 0.2
CAUCHY_K = 2.5
ALIGNED_TAN = 0.05  # edges within ~3 deg of the pixel grid get less than full weight
ALIGNED_FLOOR = 0.05
# Stop once every component of a step is below this share of the pose's formal 1-sigma: with
# 0.5 mm noise the robust reweighting keeps moving the pose by ~1e-4 mm and the absolute
# tolerance ran 14-27 iterations, against 9-13 without noise.
STOP_SIGMA_RATIO = 0.1


@dataclass(frozen=True, eq=False)
class FineResult:
    T_base_part: np.ndarray
    iterations: int
    surface_rmse_mm: float
    contour_rmse_mm: float
    surface_inliers: int
    contour_inliers: int
    sigma_mm: np.ndarray  # (6,) 1-sigma of (rx, ry, rz [rad], tx, ty, tz [mm]) from the normal matrix
    converged: bool
    # share of the surface points within the first gate at its end, and whether the fit stopped
    # there for holding less than refine's min_first_gate_share
    first_gate_share: float = float("nan")
    abandoned: bool = False


def _formal_sigma(H: np.ndarray) -> np.ndarray:
    """1-sigma of (rx, ry, rz [rad], tx, ty, tz [mm]) from the normal matrix (inf if singular)."""
    try:
        return np.sqrt(np.clip(np.diag(np.linalg.inv(H)), 0.0, None))
    except np.linalg.LinAlgError:
        return np.full(6, np.inf)


def silhouette_edges(
    model: PartModel, camera_in_part: np.ndarray, check_visibility: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Model edge samples that form the silhouette seen from `camera_in_part`, with their image-plane
    normal m (unit, perpendicular to the edge and to the viewing ray), both in the part frame, and
    their indices into model.edge_points (the ones beside a face seen at grazing incidence too:
    beside_a_grazing_face tells them)."""
    e = model.edge_points
    if len(e) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    # (one compiled pass over every sample: the numpy version, at 3.7-4.8k samples a model, took
    # 60 % of the call, called ~6 times a fit)
    cam = np.asarray(camera_in_part, dtype=np.float64)
    idx = np.flatnonzero(_silhouette_candidates(e, model.edge_face_normals, cam, False, _cosines()))
    # (the rest compiled too: as numpy its dozen small steps cost as much as the ray cast)
    m, rays, dist = _edge_normals_and_rays(e, model.edge_dirs, idx, cam)
    if check_visibility and len(idx):
        t = mesh_scene(model).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        visible = t > dist - 0.05  # nothing of the part in front of the edge
        idx, m = idx[visible], m[visible]
    return e[idx], m, idx


@numba.njit(cache=True, nogil=True)
def _edge_normals_and_rays(e, edge_dirs, idx, cam):
    """For the samples idx: the image-plane normal m = d x v / |d x v| (v the unit vector to the
    camera, d the edge direction), the ray from the camera towards each (float32, as open3d casts
    them) and the distance to it."""
    n = len(idx)
    m = np.empty((n, 3))
    rays = np.empty((n, 6), dtype=np.float32)
    dist = np.empty(n)
    for k in range(n):
        i = idx[k]
        vx, vy, vz = cam[0] - e[i, 0], cam[1] - e[i, 1], cam[2] - e[i, 2]
        r = math.sqrt(vx * vx + vy * vy + vz * vz)
        vx, vy, vz = vx / r, vy / r, vz / r
        dist[k] = r
        rays[k, 0], rays[k, 1], rays[k, 2] = cam[0], cam[1], cam[2]
        rays[k, 3], rays[k, 4], rays[k, 5] = -vx, -vy, -vz
        dx, dy, dz = edge_dirs[i, 0], edge_dirs[i, 1], edge_dirs[i, 2]
        mx, my, mz = dy * vz - dz * vy, dz * vx - dx * vz, dx * vy - dy * vx
        # (summed in the order numpy's einsum sums three products: the same normals to the bit)
        norm = max(math.sqrt((mx * mx + mz * mz) + my * my), 1e-12)
        m[k, 0], m[k, 1], m[k, 2] = mx / norm, my / norm, mz / norm
    return m, rays, dist


def _cosines() -> np.ndarray:
    """The silhouette test's cosines, read when called: numba would freeze module globals when it
    compiles (a test varies GRAZING_COS)."""
    return np.array([FRONT_FACING_COS, GRAZING_COS, PARTLY_SEEN_COS])


@numba.njit(cache=True, nogil=True)
def _silhouette_candidates(e, face_normals, cam, leave_out_grazing, cosines):
    """Samples with one adjacent face towards the camera and one turned away (and, with
    leave_out_grazing, neither face at grazing incidence: beside_a_grazing_face). cosines:
    FRONT_FACING_COS, GRAZING_COS, PARTLY_SEEN_COS."""
    front, grazing, partly = cosines[0], cosines[1], cosines[2]
    out = np.zeros(e.shape[0], dtype=np.bool_)
    for i in range(e.shape[0]):
        vx, vy, vz = cam[0] - e[i, 0], cam[1] - e[i, 1], cam[2] - e[i, 2]
        r = math.sqrt(vx * vx + vy * vy + vz * vz)
        vx, vy, vz = vx / r, vy / r, vz / r
        c1 = face_normals[i, 0, 0] * vx + face_normals[i, 0, 1] * vy + face_normals[i, 0, 2] * vz
        c2 = face_normals[i, 1, 0] * vx + face_normals[i, 1, 1] * vy + face_normals[i, 1, 2] * vz
        if (c1 > front) == (c2 > front):
            continue
        if leave_out_grazing and (grazing < c1 <= partly or grazing < c2 <= partly):
            continue
        out[i] = True
    return out


# Between these cosines of the incidence a face is partly returned (structured light fades out
# between 70 and 85 deg); FRONT_FACING_COS, between them, calls it seen or turned away.
GRAZING_COS, PARTLY_SEEN_COS = 0.1, 0.35


def beside_a_grazing_face(model: PartModel, camera_in_part: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Which silhouette samples (indices into model.edge_points) border a face seen at grazing
    incidence (cos in (GRAZING_COS, PARTLY_SEEN_COS]).

    A sensor returns some of such a face, so the outline seen there lies anywhere across the
    face's projection, not on the edge. Measured in structured-light clutter (seeds 0-1): lines
    beside faces at cos 0.11-0.18 (called turned away) were seen 0.04-0.24 mm beyond the edge, one
    beside a face at 0.23 (called seen) 0.42 mm short of it, a third to two thirds of their pairs
    outside their interval; lines beside faces at cos below 0.07 within 0.02 mm.
    """
    # of silhouette samples, the ones the grazing rule of _silhouette_candidates drops
    cam = np.asarray(camera_in_part, dtype=np.float64)
    return ~_silhouette_candidates(model.edge_points[idx], model.edge_face_normals[idx], cam, True, _cosines())


# a scene outline point this much nearer a left-out silhouette edge than any kept one is that
# edge's (a corner where the two meet, or a start a millimetre off, leaves it between them)
LEFT_OUT_NEARER = 0.5


def _outline_of_a_left_out_edge(left_out_grid, b: np.ndarray, dist_kept: np.ndarray, gate: float) -> np.ndarray:
    """Which scene outline points b are a left-out edge's, not the kept edge dist_kept away.

    Matched to the next edge instead, they pull the fit: a Z bracket on its side shows its 3 mm
    top edges beside walls at grazing incidence, and the outline along them was matched to the
    edge across the sheet, inside the 4 mm first gate; it pulled the fit 3.25 mm off even from
    the true pose (structured light clutter, seed 0, scene 16). Not every point nearest a
    left-out edge, though: an L bracket seen past its walls had 896 of its 1367 points so, most
    of them between a left-out and a kept edge, and without them its fit from a start 1.6 mm off
    stayed there (seed 0, scene 10)."""
    dist_left_out, _ = neighbours.nearest_within(left_out_grid, b, gate)
    return dist_left_out < LEFT_OUT_NEARER * dist_kept


def outer_silhouette(model: PartModel, camera_in_part: np.ndarray, e: np.ndarray, m: np.ndarray, step_mm: float = 0.3) -> np.ndarray:
    """Which silhouette samples border the background (the ray just beside them misses the part).

    The others are internal: the part occludes itself there, which a belt-height foreground test
    does not see as an outline.
    """
    plus, minus = outline_sides(model, camera_in_part, e, m, step_mm)
    return plus | minus


def outline_sides(
    model: PartModel, camera_in_part: np.ndarray, e: np.ndarray, m: np.ndarray, step_mm: float = 0.3
) -> tuple[np.ndarray, np.ndarray]:
    """For each silhouette sample: does the ray just beside it on the +m side (and on the -m side)
    miss the part? The side that misses is where the background shows."""
    if len(e) == 0:
        return np.zeros(0, dtype=bool), np.zeros(0, dtype=bool)
    miss = []
    for sign in (1.0, -1.0):
        target = e + sign * step_mm * m
        rays = np.empty((len(e), 6), dtype=np.float32)
        rays[:, :3] = camera_in_part
        rays[:, 3:] = target - camera_in_part
        miss.append(~np.isfinite(mesh_scene(model).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()))
    return miss[0], miss[1]


def _phase_weight(edge_dirs_part: np.ndarray, T_part_base: np.ndarray, T_base_camera: np.ndarray) -> np.ndarray:
    """Down-weight silhouette points on edges that run almost along a pixel row or column.

    Along such an edge every pixel pair sees the edge at the same sub-pixel phase, so their
    quantisation errors (up to half a pixel) are one shared error, not independent ones; counted
    as independent they would pull the pose by up to a quarter pixel. Along an edge at angle a to
    the pixel grid the phase advances by tan(a) per pixel, so the weight grows with tan(a).
    """
    R_camera_part = (T_part_base[:3, :3] @ T_base_camera[:3, :3]).T
    d = edge_dirs_part @ R_camera_part.T
    a, b = np.abs(d[:, 0]), np.abs(d[:, 1])
    tan_a = np.minimum(a, b) / np.maximum(np.maximum(a, b), 1e-12)
    return np.clip(tan_a / ALIGNED_TAN, ALIGNED_FLOOR, 1.0)


# A sharp outline (EdgeObservations.sharp): the edge lies uniformly between its pair's pixel
# centres, blurred by s. Along an edge near a low-order pixel slope (45 deg, atan 1/3, ...) the
# pairs repeat the same few sub-pixel phases, so their midpoints share one error and pull the pose
# by up to a quarter pixel: brackets in structured light turned 0.03-0.09 deg about the vertical
# with a noise-free depth image, and within 0.003-0.014 deg when fitted to the true edge crossings.
# The interval likelihood gives the phases no pull while they are within their pairs.
SHARP_BLUR_FLOOR = 0.15  # the blur s is at least this share of the median half-interval
# A weak pull to the midpoints keeps the step defined where every interval is satisfied (the
# likelihood is flat there); 0.02 and 0.2 gave the same errors within 0.001 mm / 0.001 deg on
# average (35 brackets in structured-light clutter).
MIDPOINT_SHARE = 0.02


def _interval_terms(d: np.ndarray, half: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Newton terms (residual, weight) of -log P(d), d the model edge's offset from a pair midpoint.

    The edge lies uniformly within +-half of the midpoint (the pair's interval along the edge
    normal), blurred by a Gaussian whose s is what the residuals' robust scale sigma leaves after
    the quantisation. The density is log-concave, so its second derivative c lies in [0, 1/s^2];
    returned as (g / c, c) for _accumulate: the gradient g and the curvature c.
    """
    quantisation = float(np.mean(half**2)) / 3.0
    s = float(np.sqrt(max(sigma**2 - quantisation, (SHARP_BLUR_FLOOR * float(np.median(half))) ** 2, 1e-12)))
    a = (half - d) / s
    b = (-half - d) / s
    pa = np.exp(-0.5 * a * a) / np.sqrt(2.0 * np.pi)
    pb = np.exp(-0.5 * b * b) / np.sqrt(2.0 * np.pi)
    inside = ndtr(a) - ndtr(b)
    excess = np.abs(d) - half
    far = inside < 1e-6  # beyond the interval by ~5 s: the Gaussian tail, in closed form
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        g = (pa - pb) / (s * inside)
        c = (a * pa - b * pb) / (s * s * inside) + g * g
    g = np.where(far, np.sign(d) * excess / s**2, g)
    c = np.clip(np.where(far, 1.0 / s**2, c), 0.0, 1.0 / s**2)
    # robust as the midpoint model: the pull beyond the interval falls off as Cauchy's
    robust = 1.0 / (1.0 + (np.maximum(excess, 0.0) / (CAUCHY_K * s)) ** 2)
    midpoint = MIDPOINT_SHARE / (1.0 + (d / (CAUCHY_K * sigma)) ** 2) / (half**2 / 3.0 + s * s)
    g = robust * g + midpoint * d
    c = robust * c + midpoint
    return g / c, c


# Below this many residuals numba's median is quicker than numpy's (about 15 us against 80 at 2000,
# numpy's call overhead), above it slower (115 against 93 at 6000). Both are exact order
# statistics: the same scale to the bit.
COMPILED_MEDIAN_MAX = 4000


def _robust_scale(r: np.ndarray, floor: float) -> float:
    if r.size < 10:
        return floor
    mad = _median_absolute_deviation(r) if r.size <= COMPILED_MEDIAN_MAX else np.median(np.abs(r - np.median(r)))
    return max(1.4826 * float(mad), floor)


@numba.njit(cache=True, nogil=True)
def _median_absolute_deviation(r):
    return np.median(np.abs(r - np.median(r)))


def warm_up() -> None:
    """Load the fit's compiled kernels from numba's cache (~0.4 s each, the first call in a process)."""
    _robust_scale(np.zeros(16), 1.0)
    neighbours.nearest_within(neighbours.radius_grid(np.zeros((1, 3)), 1.0), np.zeros((1, 3)), 1.0)


def _jacobian(q: np.ndarray, n: np.ndarray) -> np.ndarray:
    # d r / d (omega, tau) for q' = q + omega x q + tau: (q x n, n), the cross product written out
    # into J (np.cross and np.hstack cost a fifth more, on every iteration of every fit)
    J = np.empty((len(q), 6))
    J[:, 0] = q[:, 1] * n[:, 2] - q[:, 2] * n[:, 1]
    J[:, 1] = q[:, 2] * n[:, 0] - q[:, 0] * n[:, 2]
    J[:, 2] = q[:, 0] * n[:, 1] - q[:, 1] * n[:, 0]
    J[:, 3:] = n
    return J


def _normal_equations(J: np.ndarray, r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ r


def _accumulate(q: np.ndarray, n: np.ndarray, r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return _normal_equations(_jacobian(q, n), r, w)


def _rest_prior(model: PartModel, belt: Plane, T_base_part: np.ndarray, sigma_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Normal equations of "the rest facet lies on the belt": for each contact point v of the facet
    whose normal is nearest the belt's downward normal, its height above the belt is a residual.

    What a conveyor gives for free: a part on a belt lies on one of its faces. From above, the
    data of a part on its side (thin walls, mixed pixels) hold its roll and height weakly; the
    fit then tilts it by ~1 deg next to a neighbour. The contact points as a whole carry one
    sigma of height (their weights share 1/sigma^2), and the facet's extent sets the tilt it holds.
    In the fit's parametrisation the scene (and the belt with it) moves: q' = q + w x q + t.
    """
    R_pb = T_base_part[:3, :3].T
    n_part = R_pb @ belt.normal  # belt normal in the part frame (up, towards the camera)
    d_part = float(belt.normal @ T_base_part[:3, 3] + belt.d)
    facet, _ = nearest_rest_facet(model, -n_part)
    v = rest_contacts(model, facet)
    r = v @ n_part + d_part  # height of each contact point above the belt
    w = np.full(len(v), 1.0 / (sigma_mm**2 * len(v)))
    return _accumulate(v, np.broadcast_to(-n_part, v.shape), r, w)


# The silhouette seen from the camera changes only when the view does: once the camera, in the part
# frame, has moved less than this since the silhouette was found, it is reused (0.5 mm at 600 mm is
# 0.05 deg of view; the later iterations move far less, and finding it is ~0.8 ms a step). 2 mm made
# the time-of-flight fine stage 11 % faster with the same single-part errors, but lost a bracket
# in structured-light clutter whose fit starts 5 mm off.
SILHOUETTE_REUSE_MM = 0.5

# The fit uses at most this many edge observations (bounded time on clutter); verification uses
# them all, as its coverage test needs them about a pixel apart along the outline
MAX_FIT_EDGES = 6000

COARSE_GATE_STRIDE = 3
# A wider gate only brings the pose into the next one's basin: it stops once a step moves the part
# by less than this share of the gate (0.04 mm at 4 mm); the finest still converges to
# STOP_SIGMA_RATIO. At 0.02 the single-part errors were the same to 1e-4 mm with a quarter fewer
# iterations, but brackets in clutter whose fits start 5 mm off and drift ~0.1 mm a step were lost
# (bench seed 0: structured light scene 5, stereo scene 14); 0.01 keeps them, and on 30 singles
# takes 259 -> 199 iterations (structured light), 1203 -> 1149 (time of flight).
WIDE_GATE_STOP_SHARE = 0.01
COARSE_GATE_MIN_POINTS = 1500  # below this every point is used at every gate


def _largest_motion_mm(xi: np.ndarray, reach_mm: float) -> float:
    """A bound on how far the step (omega, tau) moves any point of the part: |tau| + |omega| r, r
    (reach_mm) the farthest vertex from the part origin (which a CAD file may put anywhere)."""
    return float(np.linalg.norm(xi[3:]) + np.linalg.norm(xi[:3]) * reach_mm)


def refine(
    surface_points_base: np.ndarray,
    edges: EdgeObservations | None,
    model: PartModel,
    T_base_part: np.ndarray,
    T_base_camera: np.ndarray,
    gates_mm: tuple[float, ...] = (4.0, 2.0, 1.0),
    max_iterations: int = 12,
    surface_floor_mm: float = 0.005,
    contour_floor_mm: float = 0.05,
    tolerance: float = 2e-6,
    belt: Plane | None = None,
    rest_sigma_mm: float = 0.0,
    min_first_gate_share: float = 0.0,
) -> FineResult:
    """Robust Gauss-Newton from T_base_part through a schedule of correspondence gates.

    belt (base frame) and rest_sigma_mm > 0: the part lies on the belt, so the contact points of
    the rest facet nearest to the belt's orientation are held on it, each with 1-sigma
    rest_sigma_mm (see _rest_prior).
    min_first_gate_share: with more than one gate, a fit that ends the first one holding less than
    this share of the surface points within it stops there (FineResult.abandoned): the narrower
    gates only tighten a pose within their reach, they do not bring in what lies beyond it.
    """
    grid = closest_grid(model)
    if max(gates_mm, default=0.0) > grid.reach_mm:
        raise ValueError(f"a correspondence gate of {max(gates_mm)} mm is beyond the closest-point grid's {grid.reach_mm} mm")
    T_part_base = invert(T_base_part)
    p_src = np.ascontiguousarray(surface_points_base, dtype=np.float64)
    it_total = 0
    converged = False
    H = np.eye(6)
    s_rmse = c_rmse = 0.0
    s_in = c_in = 0
    edge_points = edges.points if edges is not None else np.zeros((0, 3))
    # a sharp outline is fitted by its pairs' intervals at the finest gate (_interval_terms)
    sharp = edges is not None and edges.sharp
    edge_steps = edges.steps if sharp else None
    if len(edge_points) > MAX_FIT_EDGES:
        every = int(np.ceil(len(edge_points) / MAX_FIT_EDGES))
        edge_points = edge_points[::every]
        edge_steps = edge_steps[::every] if edge_steps is not None else None
    silhouette_from = np.full(3, np.inf)
    reach_mm = float(np.linalg.norm(model.vertices, axis=1).max())  # see _largest_motion_mm
    first_gate_share = float("nan")
    abandoned = False
    for k, gate in enumerate(gates_mm):
        converged = False
        # the wider gates only bring the pose into the basin: a third of the points do that as well
        # (measured: same final pose, ~25 % less time per part); the last gate uses them all
        finest = k == len(gates_mm) - 1
        stride = 1 if finest else COARSE_GATE_STRIDE
        p_gate = p_src[::stride] if len(p_src) > COARSE_GATE_MIN_POINTS else p_src
        e_gate = edge_points[::stride] if len(edge_points) > COARSE_GATE_MIN_POINTS else edge_points
        steps_gate = edge_steps if finest else None  # (the finest gate takes every edge point)
        for _ in range(max_iterations):
            it_total += 1
            cam = transform_points(T_part_base, T_base_camera[:3, 3][None])[0]
            Htot = np.zeros((6, 6))
            gtot = np.zeros(6)
            H_sigma = np.zeros((6, 6))  # as Htot, with the midpoint model's contour weights
            # surface: exact closest point on the mesh and its face normal (d inf beyond the
            # grid's reach, which is wider than any gate)
            q = transform_points(T_part_base, p_gate)
            c, n, d = closest.closest_points(grid, q)
            ok = d < gate
            ok[ok] = np.einsum("ij,ij->i", n[ok], cam[None] - c[ok]) > 0.0  # a camera never sees a back face
            s_in = int(ok.sum())
            if s_in >= 6:
                r = np.einsum("ij,ij->i", n[ok], q[ok] - c[ok])
                sigma = _robust_scale(r, surface_floor_mm)
                w = 1.0 / (1.0 + (r / (CAUCHY_K * sigma)) ** 2) / sigma**2
                Hs, gs = _accumulate(q[ok], n[ok], r, w)
                Htot += Hs
                gtot += gs
                H_sigma += Hs
                s_rmse = float(np.sqrt(np.mean(r**2)))
            # contour: scene silhouette points against the model's silhouette edges for this pose
            if len(e_gate):
                if np.linalg.norm(cam - silhouette_from) > SILHOUETTE_REUSE_MM:
                    e, m, sil_idx = silhouette_edges(model, cam)
                    left_out_grid = None
                    if sharp:  # a sharp outline beside a grazing face is left out (beside_a_grazing_face)
                        left_out = beside_a_grazing_face(model, cam, sil_idx)
                        if left_out.any():
                            left_out_grid = neighbours.radius_grid(e[left_out], max(gates_mm))
                            e, m, sil_idx = e[~left_out], m[~left_out], sil_idx[~left_out]
                    silhouette_from = cam
                    # cells as wide as the widest gate serve every gate of the schedule
                    sil_grid = neighbours.radius_grid(e, max(gates_mm)) if len(e) else None
                if len(e):
                    b = transform_points(T_part_base, e_gate)
                    dist, j = neighbours.nearest_within(sil_grid, b, gate)
                    okc = np.isfinite(dist)
                    if left_out_grid is not None:
                        okc &= ~_outline_of_a_left_out_edge(left_out_grid, b, dist, gate)
                    c_in = int(okc.sum())
                    if c_in >= 6:
                        mm = m[j[okc]]
                        rc = np.einsum("ij,ij->i", mm, b[okc] - e[j[okc]])
                        sigma = _robust_scale(rc, contour_floor_mm)
                        w = 1.0 / (1.0 + (rc / (CAUCHY_K * sigma)) ** 2) / sigma**2
                        phase = _phase_weight(model.edge_dirs[sil_idx[j[okc]]], T_part_base, T_base_camera)
                        Jc = _jacobian(b[okc], mm)
                        Hc, gc = _normal_equations(Jc, rc, w * phase)
                        H_sigma += Hc
                        if steps_gate is not None:
                            # each pair's interval along the edge normal: half its step, projected
                            st = steps_gate[okc] @ T_part_base[:3, :3].T
                            half = 0.5 * np.abs(np.einsum("ij,ij->i", mm, st))
                            r_eff, w_eff = _interval_terms(rc, half, sigma)
                            Hc, gc = _normal_equations(Jc, r_eff, w_eff * phase)
                        Htot += Hc
                        gtot += gc
                        c_rmse = float(np.sqrt(np.mean(rc**2)))
            if belt is not None and rest_sigma_mm > 0.0 and np.any(Htot):
                Hr, gr = _rest_prior(model, belt, invert(T_part_base), rest_sigma_mm)
                Htot += Hr
                gtot += gr
                H_sigma += Hr
            if not np.any(Htot):
                break
            # the pose's formal sigma, and the stop below, read the data as the midpoint model
            # does: the interval likelihood is flat inside, and its curvature says nothing of that
            H = H_sigma
            # Levenberg damping keeps a nearly unobservable direction from jumping
            damped = Htot + 1e-9 * np.trace(Htot) * np.eye(6)
            xi = -np.linalg.solve(damped, gtot)
            T_part_base = se3_exp(xi) @ T_part_base
            if np.linalg.norm(xi[:3]) < tolerance and np.linalg.norm(xi[3:]) < tolerance * 100:
                converged = True
                break
            if k < len(gates_mm) - 1 and _largest_motion_mm(xi, reach_mm) < WIDE_GATE_STOP_SHARE * gate:
                break  # well inside the next gate's reach: that gate goes on from here
            resolvable = _formal_sigma(H_sigma + 1e-9 * np.trace(H_sigma) * np.eye(6))
            if np.all(np.abs(xi) < STOP_SIGMA_RATIO * resolvable):
                # steps far below what the data can resolve: noise being chased
                converged = True
                break
        if k == 0:
            first_gate_share = s_in / len(p_gate) if len(p_gate) else 0.0
            if len(gates_mm) > 1 and first_gate_share < min_first_gate_share:
                abandoned = True
                break
    sigma6 = _formal_sigma(H)
    return FineResult(
        T_base_part=invert(T_part_base),
        iterations=it_total,
        surface_rmse_mm=s_rmse,
        contour_rmse_mm=c_rmse,
        surface_inliers=s_in,
        contour_inliers=c_in,
        sigma_mm=sigma6,
        converged=converged,
        first_gate_share=first_gate_share,
        abandoned=abandoned,
    )
