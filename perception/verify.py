"""Verification: does the depth image agree with the model rendered at the candidate pose?

Fitness from ICP only says that the scene points lie near *some* model surface; a part flipped
about a near-symmetry or shifted along an edge can score well on it. Rendering the mesh from the
camera at the candidate pose and comparing per pixel with what the camera measured catches both:
- inlier: the camera saw a surface where the model says one is (|observed - rendered| <= tol);
- free-space violation: the camera saw *farther* than the model surface, i.e. it looked through
  material the model claims is there. One such pixel is hard evidence against the pose;
- occluded: something is in front of the model (counted against the inlier ratio, so a heavily
  occluded part is not picked before a fully visible one). When that something is not another
  segment (`blocked`), it is the part's own surface: the model then lies behind what the camera saw
  of the part (hidden_behind_ratio), which a flip about a near-symmetry does and the true pose does
  only in the noise tail.
Pixels next to rendered depth discontinuities are left out: there, sub-pixel pose error and the
sensor's mixed pixels decide the outcome, not the pose.
Depth agreement is blind to small in-plane errors of flat parts (a plate 2 mm off still agrees on
98 % of its pixels), so the outline is checked too: the observed silhouette must lie on the
model's (silhouette error) and the model's outer silhouette must have been seen (coverage).
Plus, from the segment: fitness (share of its points the model explains) and rmse.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import ConvexHull, QhullError

from perception import closest, neighbours, raster
from perception.coarse import plane_frame, same_pose
from perception.fine import outline_sides, silhouette_edges
from perception.geometry import (
    invert,
    plane_depth,
    plane_in_camera,
    project,
    rotation_about,
    transform_points,
)
from perception.models import closest_grid, mesh_scene, near_symmetries, nearest_rest_facet
from perception.preprocess import grown
from perception.types import Camera, EdgeObservations, ModelSpec, PartModel, Plane

AMBIGUOUS = "ambiguous"  # how the reason of a pose not told from a rival (a near-symmetric twin) starts
MIN_VISIBLE_PIXELS = 100
# Surface normals are compared from the depth itself: a 5x5 box mean, then depth slopes over +-2
# pixels. The same operator runs on the observed and on the rendered depth, so what it does to a
# crease or a chamfer it does to both, and only a real difference of orientation remains.
NORMAL_BOX_PX = 5
NORMAL_STEP_PX = 2
NORMAL_SAMPLE_PX = 2  # compared on every second pixel of every second row
MIN_NORMAL_PIXELS = 30  # fewer compared normals (a flange seen end-on) say too little to judge by
GRAZING_COS = 0.2  # rendered pixels steeper than ~78 deg: a sensor returns little from them
CLEAR_VIEW_COS = 0.5  # faces within 60 deg of the viewing ray return reliably


@dataclass(frozen=True, eq=False)
class Rendering:
    u0: int  # window origin in image pixels (may be negative: the model can leave the image)
    v0: int
    depth: np.ndarray  # (h, w) mm, inf where the model is not hit
    cos_incidence: np.ndarray | None  # (h, w); None when rendered for depth alone


@dataclass(frozen=True)
class Verdict:
    accepted: bool
    reason: str
    scores: dict[str, float]
    rendering: Rendering | None = None  # the model as the camera sees it at the pose


@dataclass(frozen=True)
class Limits:
    """What the sensor allows beyond the recipe's own thresholds (ModelSpec). perception.detect
    derives them from the frame's measured noise; the defaults judge nothing but the recipe."""

    tolerance_mm: float = 1.5  # |observed - rendered| of a depth inlier
    max_truncation: float = 0.02  # share of the model outside the image
    max_silhouette_error_mm: float = np.inf
    min_silhouette_coverage: float = 0.0
    coverage_gate_mm: float = 1.0  # an outline sample is covered by an observed edge this close
    min_edge_height_mm: float = 0.0  # outline lower than this above the belt is not asked for
    edge_band_px: int = 1  # how far the sensor's mixed pixels reach from a depth step
    rmse_floor_mm: float = 0.0  # the recipe's max_rmse is raised to this (the noise alone)
    max_support_gap_mm: float = np.inf
    max_rotation_sigma_deg: float = np.inf
    max_rest_tilt_deg: float = np.inf
    normal_limit_deg: float = 10.0  # a seen normal agrees within this
    # a pose whose model shows the sensor nothing beyond its mixed pixels is judged by its outline
    # (verify.outline_only)
    outline_judges_edges_only: bool = False


def render_window(
    model: PartModel, T_camera_part: np.ndarray, camera: Camera, margin_px: int = 2
) -> tuple[int, int, tuple[int, int]] | None:
    """The window render_model renders in: (u0, v0, (h, w)), the projection of the model's bounding
    box grown by margin_px, not clipped to the image (within twice its size each way); None when
    the box reaches behind the camera or projects wholly outside that."""
    lo, hi = model.vertices.min(axis=0), model.vertices.max(axis=0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cc = transform_points(T_camera_part, corners)
    if np.any(cc[:, 2] <= 1.0):
        return None
    uv = project(cc, camera)
    limit = np.array([2 * camera.width, 2 * camera.height])
    u0, v0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - margin_px, -limit)
    u1, v1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + margin_px + 1, limit + [camera.width, camera.height])
    if u1 <= u0 or v1 <= v0:  # a wild hypothesis projecting far outside the image
        return None
    return int(u0), int(v0), (int(v1 - v0), int(u1 - u0))


def render_model(
    model: PartModel, T_camera_part: np.ndarray, camera: Camera, margin_px: int = 2, incidence: bool = True
) -> Rendering:
    """The mesh at T_camera_part as the camera's pixel centres see it: its depth (and the
    incidence of each pixel's ray) over render_window's window.

    The window is not clipped to the image, so hits outside it measure truncation. Rasterised
    (perception.raster): the same depths as casting a ray through every pixel centre, 4-8 times
    faster (it was a third of verification). incidence=False: depth alone (the smeared fit renders
    ~9 times a part and never looks at the surface angle).
    """
    window = render_window(model, T_camera_part, camera, margin_px)
    if window is None:
        return Rendering(0, 0, np.full((0, 0), np.inf), np.zeros((0, 0)))
    u0, v0, shape = window
    vertices = transform_points(T_camera_part, model.vertices)
    depth, seen = raster.rasterize(vertices, model.triangles, camera.fx, camera.fy, camera.cx, camera.cy, u0, v0, shape)
    if not incidence:
        return Rendering(u0, v0, depth, None)
    hit = seen >= 0
    vv, uu = np.nonzero(hit)
    ray = np.empty((len(vv), 3))  # (x, y, 1) of each hit pixel's ray
    ray[:, 0] = (uu + u0 - camera.cx) / camera.fx
    ray[:, 1] = (vv + v0 - camera.cy) / camera.fy
    ray[:, 2] = 1.0
    # the model's triangle normals (part frame) turned into the camera frame, one per hit pixel
    normals = (closest_grid(model).triangle_normals @ T_camera_part[:3, :3].T)[seen[hit]]
    cos_inc = np.zeros(shape)
    cos_inc[hit] = np.abs(np.einsum("ij,ij->i", normals, ray)) / np.linalg.norm(ray, axis=1)
    return Rendering(u0, v0, depth, cos_inc)


def compare_depth(
    rendering: Rendering,
    depth: np.ndarray,
    camera: Camera,
    tolerance_mm: float,
    edge_band_px: int = 1,
    plane_camera: Plane | None = None,
    blocked: np.ndarray | None = None,
    normal_limit_deg: float = Limits.normal_limit_deg,
) -> dict[str, float]:
    """Per-pixel agreement of a rendering with the observed depth image (NaN = no return).

    Pixels adjacent to a rendered depth discontinuity are always left out. With an edge band of
    more than one pixel (a sensor whose mixed pixels reach farther, see
    preprocess.estimate_edge_band_px), the next ring of pixels is left out too, and pixels up to
    `edge_band_px` from a discontinuity where the camera saw something above the belt
    (`plane_camera`, the belt in the camera frame): a mixed return lies between the part and what
    is behind it, while a wrong pose that claims material where the camera saw the belt farther
    in is still counted against.
    Without the plane the band is not widened.
    blocked: (H, W) bool, the pixels of other segments; an occluded pixel elsewhere counts as the
    part's own surface in front of the model (hidden_behind_ratio).
    normal_agreement: share of the depth inliers away from rendered steps whose surface normal,
    from the observed depth, is within normal_limit_deg of the rendered one (normal_pixels of them;
    normal_error_deg their median angle). It sees what depth within tolerance does not: a face
    turned while its points stay close.
    """
    R = rendering.depth
    h, w = R.shape
    hit = np.isfinite(R)
    total = int(hit.sum())
    # image part of the window
    iu0, iv0 = max(rendering.u0, 0), max(rendering.v0, 0)
    iu1, iv1 = min(rendering.u0 + w, camera.width), min(rendering.v0 + h, camera.height)
    inside = np.zeros_like(hit)
    if iu1 > iu0 and iv1 > iv0:
        inside[iv0 - rendering.v0 : iv1 - rendering.v0, iu0 - rendering.u0 : iu1 - rendering.u0] = True
    in_view = int((hit & inside).sum())
    truncation = 1.0 - in_view / total if total else 1.0
    # leave out pixels at rendered depth discontinuities (silhouette and internal steps)
    Rf = np.where(hit, R, np.inf)
    step = np.zeros_like(hit)
    for axis in (0, 1):
        with np.errstate(invalid="ignore"):
            dz = np.abs(np.diff(Rf, axis=axis))
        jump = ~(dz <= tolerance_mm)  # inf - inf is nan, counts as a jump
        if axis == 0:
            step[1:] |= jump
            step[:-1] |= jump
        else:
            step[:, 1:] |= jump
            step[:, :-1] |= jump
    observed = np.full((h, w), np.nan)
    others = np.zeros((h, w), dtype=bool)
    if iu1 > iu0 and iv1 > iv0:
        window = (slice(iv0 - rendering.v0, iv1 - rendering.v0), slice(iu0 - rendering.u0, iu1 - rendering.u0))
        observed[window] = depth[iv0:iv1, iu0:iu1]
        if blocked is not None:
            others[window] = blocked[iv0:iv1, iu0:iu1]
    judgeable = _judgeable(hit & inside & (rendering.cos_incidence > GRAZING_COS), step,
                           edge_band_px if plane_camera is not None else 1)
    if edge_band_px > 1 and plane_camera is not None and step.any():
        # (grown: diagonal neighbours are as close to an edge)
        band = grown(step, edge_band_px - 1) & ~step
        belt = plane_depth(plane_camera, camera, rendering.u0, rendering.v0, (h, w))
        with np.errstate(invalid="ignore"):
            above_belt = observed < belt - tolerance_mm
        # the first ring goes whatever was seen there: such a sensor's edges wander by a pixel
        # (a thin flange seen end-on had 9 % of its pixels there); the outline checks, not this
        # one, judge sub-millimetre shifts
        ring = grown(step, 1) & ~step
        step |= ring | (band & above_belt)
    core = hit & inside & ~step & (rendering.cos_incidence > GRAZING_COS)
    seen = core & np.isfinite(observed)
    # normals only from depth inliers: one speckle return in a box tilts its mean by tens of degrees,
    # and where the depth disagrees the inlier ratio already judges the pose
    agreeing = np.where(np.abs(observed - R) <= tolerance_mm, observed, np.nan)
    n_seen = int(seen.sum())
    diff = (observed - R)[seen]
    inl = np.abs(diff) <= tolerance_mm
    in_front = diff < -tolerance_mm
    n_core = int(core.sum())
    scores = {
        "visible_pixels": float(n_seen),
        "inlier_ratio": float(inl.mean()) if n_seen else 0.0,
        "free_space_violation": float((diff > tolerance_mm).mean()) if n_seen else 1.0,
        "occluded_ratio": float(in_front.mean()) if n_seen else 0.0,
        "hidden_behind_ratio": float((in_front & ~others[seen]).mean()) if n_seen else 0.0,
        "missing_ratio": 1.0 - n_seen / n_core if n_core else 1.0,
        "depth_rmse_mm": float(np.sqrt(np.mean(diff[inl] ** 2))) if inl.any() else float("inf"),
        "truncation": float(truncation),
        "depth_core_pixels": float(judgeable),
    }
    if edge_band_px > 1 and judgeable < MIN_VISIBLE_PIXELS:  # only an outline-only pose is judged by it
        scores["seen_past_share"] = _seen_past_share(hit & inside, observed, R, tolerance_mm, edge_band_px)
    # the operator's support (4 px) must not reach a rendered depth step: across one the box mixes
    # two surfaces, and the observed side of it also the sensor's mixed pixels
    reach = NORMAL_BOX_PX // 2 + NORMAL_STEP_PX
    clear = ~grown(step, reach)
    sampled = np.zeros_like(clear)
    sampled[::NORMAL_SAMPLE_PX, ::NORMAL_SAMPLE_PX] = True  # neighbours share most of their support
    angles = normal_differences(
        agreeing, np.where(hit, R, np.nan), seen & clear & sampled, rendering.u0, rendering.v0, camera
    )
    angles = angles[np.isfinite(angles)]
    scores["normal_pixels"] = float(angles.size)
    scores["normal_error_deg"] = float(np.median(angles)) if angles.size else float("inf")
    scores["normal_agreement"] = float((angles <= normal_limit_deg).mean()) if angles.size else 0.0
    return scores


def _seen_past_share(model_pixels, observed, R, tolerance_mm: float, edge_band_px: int) -> float:
    """Share of the model's rendered pixels with a return where the camera saw past the model (the
    belt, a lower neighbour), farther than the sensor's mixed pixels reach from every pixel where it
    saw the model's surface: no edge smear explains those."""
    with np.errstate(invalid="ignore"):
        returned = model_pixels & np.isfinite(observed)
        on_surface = returned & (np.abs(observed - R) <= tolerance_mm)
        past = returned & (observed - R > tolerance_mm) & ~grown(on_surface, edge_band_px)
    n = int(returned.sum())
    return float(past.sum()) / n if n else 1.0


def _judgeable(pixels: np.ndarray, step: np.ndarray, edge_band_px: int) -> int:
    """How many of these rendered pixels the depth comparison keeps whatever the camera saw there:
    those beyond the sensor's mixed pixels from every rendered step (compare_depth leaves out the
    first ring always, the rest of the band where the return lies above the belt)."""
    reach = max(edge_band_px - 1, 1) if edge_band_px > 1 else 0
    near_step = grown(step, reach) if reach else step
    return int((pixels & ~near_step).sum())


def _box_means(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean depth of the NORMAL_BOX_PX box around every pixel of the window, and whether all of the
    box is valid (both 0 / False where the box leaves the window)."""
    h, w = depth.shape
    k, r = NORMAL_BOX_PX, NORMAL_BOX_PX // 2
    mean = np.zeros((h, w))
    full = np.zeros((h, w), dtype=bool)
    if h < k or w < k:
        return mean, full
    valid = np.isfinite(depth)
    sums = np.zeros((h + 1, w + 1))
    counts = np.zeros((h + 1, w + 1))
    sums[1:, 1:] = np.where(valid, depth, 0.0).cumsum(0).cumsum(1)
    counts[1:, 1:] = valid.cumsum(0).cumsum(1)
    inner = (slice(r, h - r), slice(r, w - r))
    mean[inner] = (sums[k:, k:] - sums[:-k, k:] - sums[k:, :-k] + sums[:-k, :-k]) / k**2
    full[inner] = (counts[k:, k:] - counts[:-k, k:] - counts[k:, :-k] + counts[:-k, :-k]) > k**2 - 0.5
    return mean, full


def depth_normals(depth: np.ndarray, mask: np.ndarray, u0: int, v0: int, camera: Camera) -> np.ndarray:
    """(N, 3) unit surface normals (camera frame, towards the camera) at the pixels of `mask` in a
    depth window whose pixel (0, 0) is image pixel (u0, v0); NaN where the operator's support is not
    all surface.

    Slopes of the box-averaged depth over +-NORMAL_STEP_PX: the box cuts the sensor noise by its
    width and the step lengthens the baseline, so 0.5 mm of noise gives ~4 deg per pixel at
    0.55 mm pixels instead of ~40.
    """
    h, w = depth.shape
    s = NORMAL_STEP_PX
    mean, full = _box_means(depth)
    zu = np.zeros((h, w))
    zv = np.zeros((h, w))
    zu[:, s:-s] = (mean[:, 2 * s :] - mean[:, : -2 * s]) / (2 * s)  # depth change per pixel along u
    zv[s:-s] = (mean[2 * s :] - mean[: -2 * s]) / (2 * s)
    ok = np.zeros((h, w), dtype=bool)
    ok[s:-s, s:-s] = (
        full[s:-s, s:-s] & full[s:-s, 2 * s :] & full[s:-s, : -2 * s] & full[2 * s :, s:-s] & full[: -2 * s, s:-s]
    )
    v, u = np.nonzero(mask)
    z, gu, gv = mean[v, u], zu[v, u], zv[v, u]
    xr = (u + u0 - camera.cx) / camera.fx
    yr = (v + v0 - camera.cy) / camera.fy
    # P = z (xr, yr, 1): dP/du = gu (xr, yr, 1) + z (1/fx, 0, 0), dP/dv = gv (xr, yr, 1) + z (0, 1/fy, 0);
    # their cross product, written out
    a = z / camera.fx
    b = z / camera.fy
    n = np.stack([-gu * b, -gv * a, gu * xr * b + gv * yr * a + a * b], axis=-1)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    n = -n  # towards the camera: negative z
    n[~ok[v, u]] = np.nan
    return n


def normal_differences(
    observed: np.ndarray, rendered: np.ndarray, mask: np.ndarray, u0: int, v0: int, camera: Camera
) -> np.ndarray:
    """Angle (deg) between observed and rendered surface normals at the window pixels in `mask`,
    NaN where either is not computable (the operator's support crosses a missing return)."""
    a = depth_normals(observed, mask, u0, v0, camera)
    b = depth_normals(rendered, mask, u0, v0, camera)
    cos = np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def segment_fit(
    model: PartModel, T_base_part: np.ndarray, segment_points_base: np.ndarray, tolerance_mm: float
) -> dict[str, float]:
    """How much of the segment the model explains (fitness) and how tightly (rmse, exact mesh)."""
    q = transform_points(invert(T_base_part), segment_points_base)
    grid = closest_grid(model)
    if tolerance_mm <= grid.reach_mm:
        d = closest.closest_points(grid, q)[2]  # (inf beyond the reach: outliers either way)
    else:
        d = mesh_scene(model).compute_distance(o3d.core.Tensor(q.astype(np.float32))).numpy().astype(np.float64)
    inl = d <= tolerance_mm
    return {
        "fitness": float(inl.mean()) if len(d) else 0.0,
        "rmse_mm": float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf"),
    }


def silhouette_agreement(
    model: PartModel,
    T_base_part: np.ndarray,
    T_base_camera: np.ndarray,
    edges: EdgeObservations,
    gate_mm: float = 3.0,
    blocked: np.ndarray | None = None,
    camera: Camera | None = None,
    plane: Plane | None = None,
    min_edge_height_mm: float = 0.0,
    coverage_gate_mm: float = 1.0,
) -> dict[str, float]:
    """How well the observed outline matches the model's silhouette at the pose.

    silhouette_error_mm: robust sigma (1.4826 x median) of the across-edge distance from the
    observed edge points to the model silhouette, over those within `gate_mm` of it (observed
    edges elsewhere come from ragged returns of grazing walls, not from the outline). Depth
    agreement alone accepts a plate shifted by 2 mm (2 % of its area sees belt); its outline is
    then 1-2 mm off, which this catches.
    silhouette_coverage: share of the model's outer silhouette (where it borders the background,
    next to a clearly visible face) with an observed edge point within coverage_gate_mm, so a model feature
    the scene does not show, a hole in a plate without holes, counts against the pose.
    blocked (with camera): (H, W) bool image of the pixels where something other than this
    segment stands above the belt (a touching neighbour, an occluder). Outline that borders such
    pixels cannot show as an edge, so it is left out of the coverage (a hole of the model over
    solid scene still counts: that scene is this segment's own foreground, not blocked).
    plane (base frame), min_edge_height_mm: outline lower than this above the belt is left out of
    the coverage too; where a tilted part meets the belt its side rises too little above it for a
    depth step to show (the belt removal itself cuts returns 1.5 mm above the belt).
    """
    T_part_base = invert(T_base_part)
    cam = transform_points(T_part_base, T_base_camera[:3, 3][None])[0]
    e, m, idx = silhouette_edges(model, cam)
    if len(e) == 0 or len(edges.points) == 0:
        return {"silhouette_error_mm": float("inf"), "silhouette_coverage": 0.0, "silhouette_matched": 0.0}
    b = transform_points(T_part_base, edges.points)
    d, j = neighbours.nearest_within(neighbours.radius_grid(e, gate_mm), b, gate_mm)
    ok = np.isfinite(d)
    across = np.abs(np.einsum("ij,ij->i", m[j[ok]], b[ok] - e[j[ok]]))
    # coverage counts outer silhouette whose visible face is seen clearly (< 60 deg incidence):
    # a steeper face may return too little for its outline to show where the model has it
    v = cam[None] - e
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    front_cos = np.max(np.einsum("ijk,ik->ij", model.edge_face_normals[idx], v), axis=1)
    plus, minus = outline_sides(model, cam, e, m)
    outer = (plus | minus) & (front_cos > CLEAR_VIEW_COS)
    if plane is not None and min_edge_height_mm > 0.0:
        outer &= plane.signed_distance(transform_points(T_base_part, e)) >= min_edge_height_mm
    if blocked is not None and camera is not None and outer.any():
        outer &= ~_borders_blocked(e, m, plus, T_base_part, T_base_camera, blocked, camera)
    covered = np.zeros(0, dtype=bool)
    if outer.any():
        T_camera_part = invert(T_base_camera) @ T_base_part
        outline_camera = transform_points(T_camera_part, e[outer])
        z0 = float(np.median(outline_camera[:, 2]))
        seen_at = _ray_coordinates(transform_points(T_camera_part, b), z0)
        model_at = _ray_coordinates(outline_camera, z0)
        d_back, _ = neighbours.nearest_within(neighbours.radius_grid(seen_at, coverage_gate_mm), model_at,
                                              coverage_gate_mm)
        covered = np.isfinite(d_back)
    return {
        "silhouette_error_mm": float(1.4826 * np.median(across)) if ok.any() else float("inf"),
        "silhouette_coverage": float(covered.mean()) if outer.any() else 0.0,
        "silhouette_matched": float(ok.mean()),
    }


# An observed edge point takes the depth of the surface a few pixels inward of the step (the step's
# own pixels may be mixed), which on a sloped face is up to ~1 mm off the outline's depth while its
# place in the image is within half a pixel. Coverage therefore weighs depth this much less.
COVERAGE_DEPTH_WEIGHT = 1.0 / 3.0


def _ray_coordinates(points_camera: np.ndarray, z0: float) -> np.ndarray:
    """(N, 3): the image position scaled to mm at depth z0, and the depth weighted by
    COVERAGE_DEPTH_WEIGHT (a coverage gate g then admits g across the ray and g / weight along it)."""
    z = points_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        lateral = points_camera[:, :2] / z[:, None] * z0
    return np.column_stack([lateral, z * COVERAGE_DEPTH_WEIGHT])


BLOCKED_PROBE_PX = (2.0, 4.0)  # where beyond the outline a touching neighbour would show


def _borders_blocked(e, m, plus, T_base_part, T_base_camera, blocked, camera) -> np.ndarray:
    """Silhouette samples (part frame) with a blocked pixel a few pixels out, or a few pixels in.

    Out: a touching neighbour hides the edge. In: the part's own surface there went to another
    segment (a bracket's flange top, merged with a distractor it touches at the same height), so
    this segment cannot end there; the depth comparison still judges those pixels, which it sees
    whatever segment they are in.
    """
    T_camera_part = invert(T_base_camera) @ T_base_part
    out_dir = np.where(plus[:, None], m, -m)
    ec = transform_points(T_camera_part, e)
    px_mm = np.maximum(ec[:, 2], 1.0) / camera.fx  # one pixel at the sample's depth
    h, w = blocked.shape
    hit = np.zeros(len(e), dtype=bool)
    for k in (*BLOCKED_PROBE_PX, *(-k for k in BLOCKED_PROBE_PX)):
        q = transform_points(T_camera_part, e + out_dir * (k * px_mm)[:, None])
        uv = np.rint(project(q, camera)).astype(np.int64)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (q[:, 2] > 0)
        hit[ok] |= blocked[uv[ok, 1], uv[ok, 0]]
    return hit


def judge(scores: dict[str, float], spec: ModelSpec, limits: Limits = Limits()) -> Verdict:
    """Accept only if every threshold of the recipe and every limit holds; the reason names each
    failed one. The recipe's max_rmse is raised to limits.rmse_floor_mm, the rmse the sensor's noise
    alone gives the segment's points."""
    failures = []
    max_rmse = max(spec.max_rmse_mm, limits.rmse_floor_mm)
    by_outline = outline_only(scores, limits)
    if not by_outline:
        failures += _depth_failures(scores, spec)
    elif scores["seen_past_share"] > spec.max_free_space_violation:
        failures.append(f"seen past the model beyond its edges {scores['seen_past_share']:.3f} > "
                        f"{spec.max_free_space_violation:.3f}")
    gap = scores.get("support_gap_mm", 0.0)
    if gap < -limits.max_support_gap_mm:
        failures.append(f"model below the belt by {-gap:.1f} mm")
    elif gap > limits.max_support_gap_mm:
        failures.append(f"model above the belt by {gap:.1f} mm")
    if scores.get("rest_tilt_deg", 0.0) > limits.max_rest_tilt_deg:
        failures.append(f"lies on no face: tilted {scores['rest_tilt_deg']:.2f} deg > {limits.max_rest_tilt_deg:.2f} deg")
    if scores.get("rotation_sigma_deg", 0.0) > limits.max_rotation_sigma_deg:
        failures.append(
            f"pose weakly held by the data: rotation sigma {scores['rotation_sigma_deg']:.2f} deg > "
            f"{limits.max_rotation_sigma_deg:.2f} deg"
        )
    if not by_outline and scores.get("hidden_behind_ratio", 0.0) > spec.max_hidden_behind:
        failures.append(
            f"model behind the observed surface {scores['hidden_behind_ratio']:.3f} > {spec.max_hidden_behind:.3f}"
        )
    if scores.get("normal_pixels", 0.0) >= MIN_NORMAL_PIXELS and scores["normal_agreement"] < spec.min_normal_agreement:
        failures.append(f"normal agreement {scores['normal_agreement']:.2f} < {spec.min_normal_agreement:.2f}")
    if scores["rmse_mm"] > max_rmse:
        failures.append(f"rmse {scores['rmse_mm']:.3f} mm > {max_rmse:.3f} mm")
    if scores["fitness"] < spec.min_fitness:
        failures.append(f"fitness {scores['fitness']:.2f} < {spec.min_fitness:.2f}")
    if scores["truncation"] > limits.max_truncation:
        failures.append(f"truncated at the image border {scores['truncation']:.2f} > {limits.max_truncation:.2f}")
    if scores.get("silhouette_error_mm", 0.0) > limits.max_silhouette_error_mm:
        failures.append(
            f"silhouette error {scores['silhouette_error_mm']:.2f} mm > {limits.max_silhouette_error_mm:.2f} mm"
        )
    if scores.get("silhouette_coverage", 1.0) < limits.min_silhouette_coverage:
        failures.append(
            f"silhouette coverage {scores['silhouette_coverage']:.2f} < {limits.min_silhouette_coverage:.2f}"
        )
    return Verdict(not failures, "; ".join(failures) if failures else "ok", scores)


def outline_only(scores: dict[str, float], limits: Limits) -> bool:
    """Is this pose judged by its outline and surface fit alone? Where the model shows the sensor
    nothing but edges (under MIN_VISIBLE_PIXELS beyond its mixed pixels: a 3 mm sheet seen edge-on
    is 5 pixels wide, a 3-pixel band eats it from both sides), on a sensor whose outline is sharp
    enough to judge by (Limits.outline_judges_edges_only), and where the outline was judged."""
    return (limits.outline_judges_edges_only and "silhouette_coverage" in scores and "seen_past_share" in scores
            and scores.get("depth_core_pixels", np.inf) < MIN_VISIBLE_PIXELS)


def _depth_failures(scores: dict[str, float], spec: ModelSpec) -> list[str]:
    failures = []
    if scores.get("visible_pixels", 0.0) < MIN_VISIBLE_PIXELS:
        failures.append(f"only {scores.get('visible_pixels', 0):.0f} model pixels visible < {MIN_VISIBLE_PIXELS}")
    if scores["inlier_ratio"] < spec.min_inlier_ratio:
        failures.append(f"inlier ratio {scores['inlier_ratio']:.2f} < {spec.min_inlier_ratio:.2f}")
    if scores["free_space_violation"] > spec.max_free_space_violation:
        failures.append(
            f"free-space violation {scores['free_space_violation']:.3f} > {spec.max_free_space_violation:.3f}"
        )
    return failures


def quality(scores: dict[str, float]) -> float:
    """One number to rank verified candidates: agreement, explained segment, no see-through."""
    if scores.get("outline_only"):
        return scores["fitness"] * scores["silhouette_coverage"]
    return scores["inlier_ratio"] * scores["fitness"] * (1.0 - 4.0 * scores["free_space_violation"])


def verify(
    model: PartModel,
    T_base_part: np.ndarray,
    T_base_camera: np.ndarray,
    depth: np.ndarray,
    camera: Camera,
    segment_points_base: np.ndarray,
    limits: Limits = Limits(),
    edges: EdgeObservations | None = None,
    plane: Plane | None = None,
    blocked: np.ndarray | None = None,
    rotation_sigma_deg: float | None = None,
) -> Verdict:
    """Render, compare, fit and judge one candidate pose.

    plane: the belt in the base frame; with limits.edge_band_px > 1 it lets compare_depth tell
    mixed pixels at depth steps from see-through, and the pose must rest on it (support_gap), flat
    on a face (rest_tilt). blocked: see silhouette_agreement. rotation_sigma_deg: the fine fit's
    1-sigma rotation uncertainty, judged against limits.max_rotation_sigma_deg.
    """
    T_camera_part = invert(T_base_camera) @ T_base_part
    plane_camera = None if plane is None else plane_in_camera(plane, T_base_camera)
    rendering = render_model(model, T_camera_part, camera)
    scores = compare_depth(rendering, depth, camera, limits.tolerance_mm, limits.edge_band_px, plane_camera, blocked,
                           limits.normal_limit_deg)
    scores.update(segment_fit(model, T_base_part, segment_points_base, limits.tolerance_mm))
    if rotation_sigma_deg is not None:
        scores["rotation_sigma_deg"] = rotation_sigma_deg
    if plane is not None:
        scores["support_gap_mm"] = support_gap(model, T_base_part, plane)
        scores["rest_tilt_deg"] = rest_tilt(model, T_base_part, plane)
    if edges is not None:
        scores.update(silhouette_agreement(model, T_base_part, T_base_camera, edges, blocked=blocked, camera=camera,
                                           plane=plane, min_edge_height_mm=limits.min_edge_height_mm,
                                           coverage_gate_mm=limits.coverage_gate_mm))
    scores["outline_only"] = float(outline_only(scores, limits))
    return dataclasses.replace(judge(scores, model.spec, limits), rendering=rendering)


def support_gap(model: PartModel, T_base_part: np.ndarray, plane: Plane) -> float:
    """Height (mm) of the model's lowest point above the belt at this pose; negative below it.

    A part rests on the belt, so its lowest point is on it (the belt plane is fitted from ~10^5
    returns, far finer than any one pose). A pose that sinks material into the belt is impossible
    however well its visible surface agrees: an L-bracket turned upside down about its base keeps
    the base where it was and hides the flange under the belt, where the camera cannot see it
    missing. One that floats has slid along a biased surface (a bracket on its side seen through
    2 mm of edge smear came out 4 mm off, 2 mm high) or lies on something else.
    """
    return float(plane.signed_distance(transform_points(T_base_part, model.vertices)).min())


def rest_tilt(model: PartModel, T_base_part: np.ndarray, plane: Plane) -> float:
    """Angle (deg) between the belt and the nearest face the part can lie flat on, at this pose.

    Lowest point on the belt is not enough: a bracket on its side rolled 1.2 deg about its long
    axis still touches it (support gap -0.4 mm), but lies on no face. On a belt a part lies flat.
    """
    down = -(T_base_part[:3, :3].T @ plane.normal)  # the belt's downward normal, part frame
    _, cos = nearest_rest_facet(model, down)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


# Seen from above, a part can show the same surface half turned about the belt normal without
# being near-symmetric: the stepped block (a 70 x 45 x 15 mm slab with a 20 mm step at one end)
# standing on its step shows a flat 70 x 45 rectangle either way, the overhang or the step beneath
# it. The half turn through the centre of its footprint is tried as a twin where its rendering
# agrees with the pose's over all but VIEW_TWIN_DIFFERS of their pixels (within the depth
# tolerance); one that differs more the verification tells apart anyway.
VIEW_TWIN_DIFFERS = 0.1
SAME_TURN_MM, SAME_TURN_DEG = 1.0, 1.0  # a half turn this close to the pose is the pose (a declared symmetry)
NEAR_TWIN_REACH_MM, NEAR_TWIN_REACH_DEG = 5.0, 5.0  # ... this close to a near-symmetric twin's start, that twin


TOP_BAND_MM = 1.0  # the model's top: its vertices within this of its highest above the belt


def seen_alike_half_turn(model: PartModel, T_base_part: np.ndarray, plane: Plane, camera: Camera,
                         T_base_camera: np.ndarray, tolerance_mm: float) -> np.ndarray | None:
    """The pose's half turn on the belt (half_turned_on_belt) where it is a twin to try: not the pose
    itself under a declared symmetry, not a near-symmetric twin's start (tried as that twin: a
    chamfered plate's half turn is its turn about z), and seen alike by the camera (rendered_alike).
    None otherwise. The cheap tests go first: the rendering is only for what is left.

    Turned through the centre of its footprint first, then through the centre of its top: a Z
    bracket standing on its foot shows a camera its top flange, 22 mm above a foot the noise of
    time of flight hides; turned through its footprint the flange lands where the foot was, turned
    through the flange's own centre only the foot moves (accepted so, 23 mm off, in 2 of 50 frames)."""
    group = model.symmetry_group
    for about_top in (False, True):
        turned = half_turned_on_belt(model, T_base_part, plane, about_top)
        if same_pose(turned, T_base_part, group, SAME_TURN_MM, SAME_TURN_DEG):
            continue
        if any(same_pose(turned, T_base_part @ S, group, NEAR_TWIN_REACH_MM, NEAR_TWIN_REACH_DEG)
               for S in near_symmetries(model)):
            continue
        if rendered_alike(model, T_base_part, turned, camera, T_base_camera, tolerance_mm, plane):
            return turned
    return None


def half_turned_on_belt(model: PartModel, T_base_part: np.ndarray, plane: Plane, about_top: bool = False) -> np.ndarray:
    """The pose turned half about the belt normal through the area centroid of its footprint (the
    convex hull of the model seen along the normal; about_top: of its top, the vertices within
    TOP_BAND_MM of its highest): where that outline is centrally symmetric, it maps onto itself."""
    verts = transform_points(T_base_part, np.asarray(model.vertices))
    if about_top:
        height = plane.signed_distance(verts)
        verts = verts[height >= height.max() - TOP_BAND_MM]
    T_base_plane = plane_frame(plane, verts.mean(axis=0))
    xy = transform_points(invert(T_base_plane), verts)[:, :2]
    try:
        hull = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):  # an outline with no area (a mesh of one flat face, on edge): nothing turns
        return T_base_part
    x, y = hull[:, 0], hull[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    centre = np.array([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()]) / (3 * cross.sum())
    pivot = transform_points(T_base_plane, np.array([[centre[0], centre[1], 0.0]]))[0]
    H = rotation_about(plane.normal, np.pi)
    H[:3, 3] = pivot - H[:3, :3] @ pivot
    return H @ T_base_part


def rendered_alike(model: PartModel, T_a: np.ndarray, T_b: np.ndarray, camera: Camera, T_base_camera: np.ndarray,
                    tolerance_mm: float, plane: Plane | None = None) -> bool:
    """Do the two poses look the same to the camera: their depths within tolerance_mm over all but
    VIEW_TWIN_DIFFERS of the pixels either hits? With the belt (plane), each is seen over it: a
    pixel one pose misses shows the belt, so a foot within the tolerance of it looks like the belt."""
    T_camera_base = invert(T_base_camera)
    a, b = (render_model(model, T_camera_base @ T, camera, incidence=False) for T in (T_a, T_b))
    if not a.depth.size or not b.depth.size:
        return False
    u0, v0 = min(a.u0, b.u0), min(a.v0, b.v0)
    u1 = max(a.u0 + a.depth.shape[1], b.u0 + b.depth.shape[1])
    v1 = max(a.v0 + a.depth.shape[0], b.v0 + b.depth.shape[0])
    da, db = np.full((v1 - v0, u1 - u0), np.inf), np.full((v1 - v0, u1 - u0), np.inf)
    for r, d in ((a, da), (b, db)):
        d[r.v0 - v0 : r.v0 - v0 + r.depth.shape[0], r.u0 - u0 : r.u0 - u0 + r.depth.shape[1]] = r.depth
    hit = np.isfinite(da) | np.isfinite(db)
    if plane is not None:
        belt = plane_depth(plane_in_camera(plane, T_base_camera), camera, u0, v0, da.shape)
        da, db = np.minimum(da, belt), np.minimum(db, belt)
    with np.errstate(invalid="ignore"):
        differ = hit & ~(np.abs(da - db) <= tolerance_mm)
    return np.count_nonzero(differ) <= VIEW_TWIN_DIFFERS * np.count_nonzero(hit)
