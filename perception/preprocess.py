"""Scene preprocessing: ROI crop, belt-plane removal, flying pixels, voxel grid, clustering.

Each stage is a function a test can call alone. The point stages take and return (N, 3) float64
arrays (or indices into them); segment_image works on the depth image, where mixed pixels,
flying pixels and outlines are easy to see.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import numba
import numpy as np
import open3d as o3d
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from perception.geometry import project, transform_points, voxel_ids
from perception.types import Camera, EdgeObservations, Plane

log = logging.getLogger(__name__)


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def pixel_indices(points_camera: np.ndarray, camera: Camera) -> np.ndarray:
    """Flat depth-image index of each camera point (its pixel), or -1 if it projects outside."""
    uv = np.rint(project(points_camera, camera)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    ok &= points_camera[:, 2] > 0
    return np.where(ok, uv[:, 1] * camera.width + uv[:, 0], -1)


def crop_to_roi(
    points_camera: np.ndarray,
    T_base_camera: np.ndarray,
    roi_min: tuple[float, float, float],
    roi_max: tuple[float, float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """Camera points -> base-frame points inside the axis-aligned ROI box, and their indices."""
    points = transform_points(T_base_camera, np.asarray(points_camera, dtype=np.float64))
    lo, hi = np.asarray(roi_min), np.asarray(roi_max)
    inside = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    return points[inside], inside


def dense_returns(
    pixels: np.ndarray, shape: tuple[int, int], window_px: int = 5, min_share: float = 0.5, regrow_px: int = 2
) -> np.ndarray:
    """Which of these pixels (flat indices, -1 = none) lie in a dense patch of them.

    With depth noise of the order of the belt-removal height (1.5 mm sigma against 1.5 mm), a sixth
    of the belt's returns survive the cut, scattered; clustered, they join the parts into segments
    of 200+ mm. A part's top face is nearly solid. Keep the pixels whose window is at least
    `min_share` filled, then regrow `regrow_px` into the other survivors so corners and thin edges
    of the part, whose windows are half belt, come back.
    """
    h, w = shape
    valid = pixels >= 0
    mask = np.zeros(h * w, dtype=bool)
    mask[pixels[valid]] = True
    mask = mask.reshape(h, w)
    share = ndimage.uniform_filter(mask.astype(np.float32), window_px, mode="constant")
    core = mask & (share >= min_share)
    if regrow_px > 0:
        core = mask & grown(core, regrow_px)
    keep = np.zeros(len(pixels), dtype=bool)
    keep[valid] = core.ravel()[pixels[valid]]
    return keep


def supported_returns(
    pixels: np.ndarray, depth: np.ndarray, tol_mm: float, min_neighbours: int = 2, slope_mm: float = 20.0
) -> np.ndarray:
    """Which returns (flat pixel indices into depth, -1 = none) a surface supports: at least
    `min_neighbours` of their 8 image neighbours lie within tol_mm of their own depth, or along
    one of the 4 directions through the pixel its depth lies between its two neighbours' (within
    tol_mm, those no more than slope_mm apart).

    A flying pixel (a decoding error anywhere along its ray) stands alone in depth among its
    neighbours. A surface's return has neighbours at its depth, even on a one-pixel line along an
    edge; on a wall seen at a grazing angle the depth changes by several mm a pixel, but steadily,
    so each return lies between the ones beside it (without that, the wall of a standing bracket
    went and its flange and base fell into two clusters). The image finds these with 8 lookups per
    return, where open3d's statistical filter on the voxels (k = 16 nearest in 3D) took 7-17 ms.
    """
    h, w = depth.shape
    flat = depth.ravel()
    valid = pixels >= 0
    v, u = np.divmod(np.where(valid, pixels, 0), w)
    z = flat[np.where(valid, pixels, 0)]

    def neighbour(dv: int, du: int) -> np.ndarray:
        vq, uq = v + dv, u + du
        inside = (vq >= 0) & (vq < h) & (uq >= 0) & (uq < w)
        return np.where(inside, flat[np.where(inside, vq * w + uq, 0)], np.nan)

    count = np.zeros(len(pixels), dtype=np.int8)
    between = np.zeros(len(pixels), dtype=bool)
    with np.errstate(invalid="ignore"):
        for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
            a, b = neighbour(-dv, -du), neighbour(dv, du)
            count += np.abs(a - z) < tol_mm
            count += np.abs(b - z) < tol_mm
            lo, hi = np.fmin(a, b), np.fmax(a, b)
            between |= (z >= lo - tol_mm) & (z <= hi + tol_mm) & (hi - lo <= slope_mm)
    return valid & ((count >= min_neighbours) | between)


def voxel_grid(points: np.ndarray, voxel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroid per occupied voxel and, for every input point, the index of its voxel.

    Averaging also cuts per-point noise by sqrt(points per voxel); the index lets a cluster of
    voxels be traced back to the pixels it came from.
    """
    if len(points) == 0:
        return points.reshape(0, 3), np.zeros(0, dtype=np.int64)
    keys = np.floor((points - points.min(axis=0)) / voxel_mm).astype(np.int64)
    _, inverse, counts = np.unique(voxel_ids(keys), return_inverse=True, return_counts=True)
    centroids = np.stack([np.bincount(inverse, points[:, k]) for k in range(3)], axis=1)
    return centroids / counts[:, None], inverse


def voxel_downsample(points: np.ndarray, voxel_mm: float) -> np.ndarray:
    return voxel_grid(points, voxel_mm)[0]


def statistical_inliers(points: np.ndarray, neighbors: int = 16, std_ratio: float = 2.5) -> np.ndarray:
    """Indices of the points whose mean distance to their k neighbours is not far above typical."""
    if len(points) <= neighbors:
        return np.arange(len(points))
    _, keep = _cloud(points).remove_statistical_outlier(nb_neighbors=neighbors, std_ratio=std_ratio)
    return np.asarray(keep, dtype=np.int64)


def remove_statistical_outliers(points: np.ndarray, neighbors: int = 16, std_ratio: float = 2.5) -> np.ndarray:
    return points[statistical_inliers(points, neighbors, std_ratio)]


def fit_plane(
    points: np.ndarray,
    distance_mm: float,
    seed: int,
    iterations: int = 400,
    expected: Plane | None = None,
    max_tilt_deg: float = 10.0,
) -> Plane:
    """Dominant plane by seeded RANSAC, refined by least squares on its inliers.

    If `expected` is given (the belt from calibration) and RANSAC finds something else, e.g. the
    top of a large flat part, the expected plane wins: a wrong belt plane would cut parts in half.
    """
    if len(points) < 3:
        if expected is None:
            raise ValueError("too few points to fit a plane")
        return expected
    inl = points[_ransac_plane_inliers(points, distance_mm, seed, iterations)]
    # Least squares on the inliers: centroid and smallest principal direction.
    centroid = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - centroid, full_matrices=False)
    normal = vt[2]
    reference = expected.normal if expected is not None else np.array([0.0, 0.0, 1.0])
    if normal @ reference < 0:
        normal = -normal
    plane = Plane(normal, float(-normal @ centroid))
    if expected is not None:
        tilt = np.degrees(np.arccos(np.clip(abs(normal @ expected.normal), -1, 1)))
        offset = abs(float(expected.signed_distance(centroid[None])[0]))
        if tilt > max_tilt_deg or offset > 5.0 * distance_mm:
            log.warning(
                "RANSAC plane (tilt %.1f deg, offset %.1f mm) is not the belt; using the expected plane",
                tilt,
                offset,
            )
            return expected
    return plane


def refine_plane(
    points: np.ndarray, plane: Plane, noise_mm: float, band_sigmas: float = 2.0, passes: int = 2
) -> Plane:
    """The plane refitted by least squares on the points within band_sigmas x noise_mm of it, in
    `passes` passes, each on the band around the plane the last one left.

    RANSAC's own refit uses the inliers of its hypothesis within the belt-removal distance; under
    1.5 mm of noise that band is one sigma wide and holds the fit near the hypothesis, which came
    out tilted by 0.08 deg (median of 15 time-of-flight singles, at most 0.16). Two sigma around
    the fit itself let it move: 0.01 deg. What stands above the belt must be out of `points`
    already (the caller masks the parts and their edge smear): the smear is one-sided, and
    within the band it lifted the plane by 0.09-0.23 mm (6 time-of-flight clutter scenes).
    """
    normal, d = plane.normal, plane.d
    band = band_sigmas * max(noise_mm, 1e-6)
    for _ in range(passes):
        near = points[np.abs(points @ normal + d) <= band]
        if len(near) < 3:
            return plane
        # centroid and scatter by matrix products (np.mean over the rows took most of the time)
        centroid = np.ones(len(near)) @ near / len(near)
        scatter = near.T @ near / len(near) - np.outer(centroid, centroid)
        _, vectors = np.linalg.eigh(scatter)  # its smallest axis first
        normal = vectors[:, 0] if vectors[:, 0] @ plane.normal > 0 else -vectors[:, 0]
        d = float(-normal @ centroid)
    return Plane(normal, d)


PLANE_SCORE_POINTS = 5000  # the hypotheses are scored on a seeded subset of this many points


def _ransac_plane_inliers(points: np.ndarray, distance_mm: float, seed: int, iterations: int) -> np.ndarray:
    """Indices of the inliers of the plane through 3 points that most of a seeded subset lies on.

    Our own RANSAC rather than open3d's segment_plane: that one runs its iterations on several
    threads drawing from one generator, so the same seed gave a different belt plane from run to
    run (a different cut, and everything after it). Vectorised over the hypotheses: ~4 ms.
    """
    rng = np.random.default_rng(seed)
    score_on = points[rng.choice(len(points), min(len(points), PLANE_SCORE_POINTS), replace=False)]
    a, b, c = (points[rng.integers(0, len(points), iterations)] for _ in range(3))
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-9  # collinear triplets define no plane
    normals, a = normals[ok] / norm[ok, None], a[ok]
    if len(normals) == 0:
        return np.arange(len(points))
    offsets = -np.einsum("ij,ij->i", normals, a)
    # float32 and count_nonzero: 2.6 ms for 400 hypotheses on 5000 points (a float64 bool sum took 15)
    d = score_on.astype(np.float32) @ normals.T.astype(np.float32)
    d += offsets.astype(np.float32)
    np.abs(d, out=d)
    counts = np.count_nonzero(d <= distance_mm, axis=0)
    best = int(np.argmax(counts))  # the first of equals: deterministic
    return np.flatnonzero(np.abs(points @ normals[best] + offsets[best]) <= distance_mm)


def above_plane(points: np.ndarray, plane: Plane, distance_mm: float) -> np.ndarray:
    """Indices of what stands above the plane; points on it or below it (belt, noise) go."""
    return np.flatnonzero(plane.signed_distance(points) > distance_mm)


def remove_plane(points: np.ndarray, plane: Plane, distance_mm: float) -> np.ndarray:
    return points[above_plane(points, plane, distance_mm)]


CLUSTER_CELLS_PER_LINK = 3  # cells per link distance, see cluster


def cluster(
    points: np.ndarray, distance_mm: float, min_points: int, plane: Plane | None = None
) -> list[np.ndarray]:
    """Euclidean clustering: connected components of the `distance_mm` neighbour graph.

    With a `plane`, distances are measured in the plane (the parts' footprints): seen from above,
    steep walls return almost nothing, so an L-bracket's flange top and its base would be two
    clusters 35 mm apart in 3D while their footprints touch.
    Returns index arrays into `points`, largest cluster first, clusters below `min_points` dropped.
    """
    if len(points) == 0:
        return []
    coords = points
    if plane is not None:
        coords = points - plane.signed_distance(points)[:, None] * plane.normal[None]
    # Points closer than a third of the link distance are linked anyway: one node per cell of that
    # size (its points' mean). Projected on the plane, a noisy sensor's 3-4 voxel layers fall into
    # one cell: time of flight had ~20 neighbour pairs per point, and this took half the time.
    # Measured against linking every point (58 frames, three sensors): the same clusters in 48, in
    # the others 1-3 fringe voxels of thousands fewer.
    keys = np.floor(coords / (distance_mm / CLUSTER_CELLS_PER_LINK)).astype(np.int64)
    _, node_of, size = np.unique(voxel_ids(keys), return_inverse=True, return_counts=True)
    nodes = np.stack([np.bincount(node_of, coords[:, k]) for k in range(3)], axis=1) / size[:, None]
    pairs = cKDTree(nodes).query_pairs(distance_mm, output_type="ndarray")
    n = len(nodes)
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, node_labels = connected_components(graph, directed=False)
    labels = node_labels[node_of]
    counts = np.bincount(labels)
    order = np.argsort(-counts, kind="stable")
    return [np.flatnonzero(labels == lab) for lab in order if counts[lab] >= min_points]




@dataclass(frozen=True, eq=False)
class SegmentImage:
    """A segment seen in the depth image."""

    foreground: np.ndarray  # flat pixel indices on the part (mixed pixels decided by height)
    core: np.ndarray  # flat pixel indices well inside the foreground: clean surface returns
    edges: EdgeObservations
    # the sensor's edge smear, seen at tall steps (> TALL_STEP_MM): returns 20-80 % of the way
    # down the step, and foreground pixels on the outline there (see estimate_edge_band_px)
    mixed_pixels: int = 0
    step_boundary: int = 0


# the 4-neighbour pairs (du, dv) an outline is looked for across, p = (u, v) and q = (u+du, v+dv)
PAIR_DIRECTIONS = ((1, 0), (-1, 0), (0, 1), (0, -1))
TALL_STEP_MM = 15.0  # a step this tall is far above any sensor's noise: its mixed pixels are smear


def estimate_depth_noise(depth: np.ndarray, row_step: int = 3) -> float:
    """1-sigma depth noise (mm) of a frame, from the data: robust spread of second differences.

    Along an image row, the depth of a smooth surface (mostly the belt) changes linearly, so
    z[i-1] - 2 z[i] + z[i+1] is noise only, with sigma * sqrt(6); steps and flying pixels are a
    small minority that the median ignores. Every `row_step`-th row is plenty (~3 ms).
    """
    D = np.asarray(depth, dtype=np.float64)[::row_step]
    if D.shape[1] < 3:
        return 0.0
    d2 = D[:, 2:] - 2.0 * D[:, 1:-1] + D[:, :-2]
    d2 = d2[np.isfinite(d2)]
    if d2.size < 100:
        return 0.0
    return float(1.4826 * np.median(np.abs(d2)) / np.sqrt(6.0))


def estimate_edge_band_px(segments: list[SegmentImage], min_boundary: int = 50) -> int | None:
    """How many pixels from a depth discontinuity the sensor's mixed pixels reach (>= 1).

    Mixed pixels per outline pixel at tall steps is the width of the smear in pixels; the band is
    one pixel (the pixels adjacent to the step, always left out) plus that width, rounded.
    None without enough tall steps in the frame to tell (detect.EdgeBandMemory then has it).
    """
    mixed = sum(s.mixed_pixels for s in segments)
    boundary = sum(s.step_boundary for s in segments)
    if boundary < min_boundary:
        return None
    return 1 + int(round(mixed / boundary))


def _shifted_pairs(shape: tuple[int, int], du: int, dv: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Slices selecting every pixel p and its neighbour q = p + (du, dv) inside an image."""
    ys = slice(max(0, -dv), shape[0] - max(0, dv))
    xs = slice(max(0, -du), shape[1] - max(0, du))
    return (ys, xs), (slice(ys.start + dv, ys.stop + dv), slice(xs.start + du, xs.stop + du))


def _neighbour_support(D: np.ndarray, tol_mm: float) -> np.ndarray:
    """How many of the 8 neighbours of each pixel lie within tol_mm of its depth (NaN: none)."""
    count = np.zeros(D.shape, dtype=np.int8)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            if du == 0 and dv == 0:
                continue
            p_sl, q_sl = _shifted_pairs(D.shape, du, dv)
            with np.errstate(invalid="ignore"):
                count[p_sl] += np.abs(D[q_sl] - D[p_sl]) < tol_mm
    return count


def segment_image(
    depth: np.ndarray,
    camera: Camera,
    T_base_camera: np.ndarray,
    plane: Plane,
    pixels: np.ndarray,
    jump_mm: float = 1.5,
    erode_px: int = 2,
    exclude: np.ndarray | None = None,
    smooth_px: int = 0,
) -> SegmentImage:
    """Foreground, clean core and silhouette edge observations of a segment (its pixels).

    Across a depth step real sensors return mixed pixels whose depth lies between foreground and
    background. Cutting them at the belt-removal height would put the outline at the foot of the
    smear; instead a pixel is foreground when it stands above half the local top height (the
    midpoint of the step, where a symmetric blur crosses the true edge).

    Edge observations: for each 4-neighbour pair (p foreground, q not) where q saw nothing, or q or
    the pixel a few steps beyond it (past a smeared step) saw something farther by more than
    `jump_mm`, the point halfway between the pixel centres, at the depth of the first clean
    return inward of p (p itself may be a mixed pixel partway down the step). The true edge lies
    between the two centres, so the midpoint is unbiased on average (though not along an edge
    near a simple pixel slope, where the pairs share one phase: see fine._interval_terms). With
    each point goes its pair's step, p to q. A closer q is an occluder, not the part's outline,
    and is skipped.
    """
    h, w = depth.shape
    empty = EdgeObservations(np.zeros((0, 3)))
    pixels = pixels[pixels >= 0]
    if len(pixels) == 0:
        return SegmentImage(pixels, pixels, empty)
    v, u = np.divmod(pixels, w)
    pad = 4 + smooth_px // 2  # a noisy sensor's steps are smeared wider
    u0, u1 = max(int(u.min()) - pad, 0), min(int(u.max()) + pad + 1, w)
    v0, v1 = max(int(v.min()) - pad, 0), min(int(v.max()) + pad + 1, h)
    mask = np.zeros((v1 - v0, u1 - u0), dtype=bool)
    mask[v - v0, u - u0] = True
    D = depth[v0:v1, u0:u1].astype(np.float64)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    rays_cam = np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy, np.ones(uu.shape)], axis=-1)
    # height above the belt of every window pixel (NaN where nothing came back)
    n_cam = T_base_camera[:3, :3].T @ plane.normal
    o_h = plane.signed_distance(T_base_camera[:3, 3][None])[0]
    height = o_h + D * (rays_cam @ n_cam)
    # Mixed pixels halfway down a tall step float in 3D, so the outlier filter and the clustering
    # drop some of them; pixels next to the segment are considered again here.
    near = ndimage.binary_dilation(mask, iterations=pad - 1)
    hm = np.where(near & np.isfinite(height), height, 0.0)
    size = max(3, smooth_px)
    # (beyond half a window from `near` every window is all zeros: the median there is 0)
    smoothed = median_filter(hm, size, grown(near, size // 2), fill=0.0)
    top = ndimage.maximum_filter(smoothed, size=2 * pad - 1)
    # a noisy sensor (smooth_px > 0): pixels are classified by their neighbourhood's median
    # height, or the outline frays by the noise and the maximum biases the top (and so the
    # midpoint) upwards: a 5 mm plate at 1.5 mm noise came out ~1.5 mm small all round
    classified = np.where(np.isfinite(height), smoothed, np.nan) if smooth_px > 0 else height
    with np.errstate(invalid="ignore"):
        fg = near & (classified > 0.5 * top) & (classified > jump_mm)
    if exclude is not None and len(exclude):
        # pixels of a touching neighbour (split off by split_touching) are not this segment's
        ev, eu = np.divmod(exclude[exclude >= 0], w)
        inside = (ev >= v0) & (ev < v1) & (eu >= u0) & (eu < u1)
        fg[ev[inside] - v0, eu[inside] - u0] = False
    uv_list, z_list = [], []
    reach = pad - 1  # look past the mixed pixels of a smeared step for the background
    if smooth_px > 0:
        # the steps are judged on the median depth too (no return counts as far away)
        # (only next to the foreground, inside `near`, is D read: the pairs p, q across the
        # outline, the returns inward of it, the core's neighbours)
        D = median_filter(np.where(np.isfinite(D), D, np.inf), smooth_px, grown(near, 1))
        D[~np.isfinite(D)] = np.nan
    Dpad = np.pad(D, reach, constant_values=np.nan)
    for du, dv in PAIR_DIRECTIONS:
        p_sl, q_sl = _shifted_pairs(fg.shape, du, dv)
        zp, zq = D[p_sl], D[q_sl]
        ys, xs = p_sl
        far = Dpad[
            ys.start + reach + reach * dv : ys.stop + reach + reach * dv,
            xs.start + reach + reach * du : xs.stop + reach + reach * du,
        ]
        with np.errstate(invalid="ignore"):
            if smooth_px > 0:
                # the classification already put the cut at the step's midpoint; across a step
                # smeared this wide the depth changes too little per pixel for the test below,
                # so only an occluder (q not lower than p) is skipped
                behind = np.isnan(zq) | ~(zq < zp)
            else:
                behind = np.isnan(zq) | (zq > zp + jump_mm) | ((far > zp + jump_mm) & ~(zq < zp - jump_mm))
            edge = fg[p_sl] & ~fg[q_sl] & behind
        yy, xx = np.nonzero(edge)
        # depth of the edge: p itself may be a mixed pixel halfway down the step, so take the
        # foreground return `reach` pixels inward, beyond the smear (or the nearest one there is)
        py, px = yy + ys.start, xx + xs.start
        z_edge = zp[yy, xx].copy()
        for k in range(1, reach + 1):
            iy = np.clip(py - k * dv, 0, fg.shape[0] - 1)
            ix = np.clip(px - k * du, 0, fg.shape[1] - 1)
            z_in = D[iy, ix]
            ok = fg[iy, ix] & np.isfinite(z_in)
            z_edge = np.where(ok, z_in, z_edge)
        uv_list.append(np.stack([px + u0 + du / 2.0, py + v0 + dv / 2.0], axis=1))
        z_list.append(z_edge)
    uv = np.concatenate(uv_list)
    z = np.concatenate(z_list)
    d_cam = np.stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy, np.ones(len(z))], axis=1)
    pair_steps = [(du / camera.fx, dv / camera.fy, 0.0) for du, dv in PAIR_DIRECTIONS]
    steps_cam = np.repeat(pair_steps, [len(zz) for zz in z_list], axis=0) * z[:, None]
    edges = EdgeObservations(transform_points(T_base_camera, d_cam * z[:, None]), steps_cam @ T_base_camera[:3, :3].T)
    core = ndimage.binary_erosion(fg, iterations=erode_px) if erode_px > 0 else fg
    core &= _neighbour_support(D, jump_mm) >= 5  # no flying pixels in the surface returns
    tall = top > TALL_STEP_MM
    with np.errstate(invalid="ignore"):
        mixed = near & tall & (height > 0.2 * top) & (height < 0.8 * top)
    boundary = fg & ~ndimage.binary_erosion(fg) & tall
    yy, xx = np.nonzero(fg)
    fg_flat = (yy + v0) * w + (xx + u0)
    yy, xx = np.nonzero(core)
    core_flat = (yy + v0) * w + (xx + u0)
    return SegmentImage(fg_flat, core_flat, edges, int(mixed.sum()), int(boundary.sum()))


def grown(mask: np.ndarray, r: int) -> np.ndarray:
    """The mask grown by r pixels in every direction, diagonals too: r dilations by a 3 x 3 square.

    Separable, and along each axis the OR of the mask shifted by 1..r pixels both ways: the same
    pixels as scipy's (2r+1)-square maximum filter, ~20x faster for the small r used here
    (0.4 ms against 8.8 for a 5 x 5 square over an 800 x 600 image)."""
    out = np.asarray(mask, dtype=bool)
    for axis in range(out.ndim):
        shifted_from = out
        out = shifted_from.copy()
        for k in range(1, min(r, shifted_from.shape[axis] - 1) + 1):
            later = [slice(None)] * out.ndim
            earlier = [slice(None)] * out.ndim
            later[axis], earlier[axis] = slice(k, None), slice(None, -k)
            out[tuple(later)] |= shifted_from[tuple(earlier)]
            out[tuple(earlier)] |= shifted_from[tuple(later)]
    return out


def median_filter(image: np.ndarray, size: int, where: np.ndarray | None = None, fill: float = np.nan) -> np.ndarray:
    """ndimage.median_filter(image, size) (same result, edges mirrored the same way), for images
    without NaN. With `where` ((H, W) bool) only those pixels are computed, the others are
    `fill`: a segment fills a fraction of its window.

    Each window's median comes out of a selection network (_median_network), compiled and run on
    64 windows at once, without a branch. A 5 x 5 median of every pixel of a 220 x 220 window took
    21 ms in scipy's rank filter, 12 as a numpy partition of the gathered windows, 8 this way (a
    time-of-flight segment takes two); a compiled quickselect or insertion sort took 20, their
    branches mispredicted."""
    r = size // 2
    padded = np.pad(np.asarray(image, dtype=np.float64), r, mode="symmetric")
    if where is None:
        where = np.ones(image.shape, dtype=bool)
    ys, xs = np.nonzero(where)
    width, network = _median_network(size)
    out = np.full(image.shape, fill, dtype=np.asarray(image).dtype)
    out[ys, xs] = _window_medians(padded, size, ys, xs, network, width)
    return out


def _batcher_pairs(n: int) -> list[tuple[int, int]]:
    """Batcher's odd-even merge sort of n (a power of two) wires: its compare-exchanges in order."""
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return pairs


@functools.cache
def _median_network(size: int) -> tuple[int, np.ndarray]:
    """(wires, (C, 2) compare-exchanges) that put the median of size * size values, padded with
    +inf to a power of two of wires, on wire size * size // 2: Batcher's sorting network pruned to
    the exchanges that wire depends on (153 of 191 for 5 x 5)."""
    m = size * size
    wires = 1 << max(m - 1, 1).bit_length()
    needed, kept = {m // 2}, []
    for i, j in reversed(_batcher_pairs(wires)):
        if i in needed or j in needed:
            kept.append((i, j))
            needed |= {i, j}
    return wires, np.array(kept[::-1], dtype=np.int64).reshape(-1, 2)


MEDIAN_CHUNK = 64  # windows run through the network together (their wires stay in L1)


@numba.njit(cache=True, nogil=True)
def _window_medians(padded, size, ys, xs, network, wires):
    """The median of the size x size window of `padded` whose top-left corner is each (ys, xs)."""
    m = size * size
    out = np.empty(len(ys))
    w = np.empty((wires, MEDIAN_CHUNK))
    for c0 in range(0, len(ys), MEDIAN_CHUNK):
        count = min(MEDIAN_CHUNK, len(ys) - c0)
        for p in range(count):
            n = 0
            for dy in range(size):
                for dx in range(size):
                    w[n, p] = padded[ys[c0 + p] + dy, xs[c0 + p] + dx]
                    n += 1
        for n in range(m, wires):
            for p in range(count):
                w[n, p] = np.inf
        for q in range(network.shape[0]):
            i, j = network[q, 0], network[q, 1]
            for p in range(count):  # (a select, not a branch: the loop vectorises)
                a, b = w[i, p], w[j, p]
                w[i, p] = a if a < b else b
                w[j, p] = b if a < b else a
        for p in range(count):
            out[c0 + p] = w[m // 2, p]
    return out


def split_touching(pixels: np.ndarray, shape: tuple[int, int], erode_px: int = 1, min_pixels: int = 200) -> list[np.ndarray]:
    """Split the pixels of one cluster into parts that only touch: image components after an
    erosion of `erode_px` (the belt seen through a sub-millimetre gap between two touching parts
    leaves a dotted line of background; the erosion cuts the single-pixel bridges along it).
    Every pixel then goes to the nearest component. Returns flat pixel index arrays, largest first;
    one array (the input) when nothing splits.
    """
    pixels = pixels[pixels >= 0]
    if len(pixels) == 0:
        return []
    h, w = shape
    v, u = np.divmod(pixels, w)
    v0, u0 = int(v.min()), int(u.min())
    mask = np.zeros((int(v.max()) - v0 + 1 + 2, int(u.max()) - u0 + 1 + 2), dtype=bool)
    mask[v - v0 + 1, u - u0 + 1] = True
    # no closing: it would fill the one-pixel gap lines; isolated dropouts do not cut a part anyway
    core = mask
    if erode_px > 0:  # (scipy erodes to nothing for iterations=0)
        core = ndimage.binary_erosion(mask, structure=ndimage.generate_binary_structure(2, 1), iterations=erode_px)
    labels, n = ndimage.label(core, structure=ndimage.generate_binary_structure(2, 1))
    if n <= 1:
        return [pixels]
    sizes = np.bincount(labels.ravel())
    keep = np.flatnonzero(sizes >= min_pixels)
    keep = keep[keep > 0]
    if len(keep) <= 1:
        return [pixels]
    lab = np.where(np.isin(labels, keep), labels, 0)
    _, (iy, ix) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
    own = lab[iy, ix][v - v0 + 1, u - u0 + 1]
    parts = [pixels[own == k] for k in keep]
    parts.sort(key=lambda a: -len(a))
    return parts
