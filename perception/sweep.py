"""Coarse poses found in the smeared heights themselves, for a segment no other start is near.

In time-of-flight clutter a bracket on its side is two smeared strips 50 mm up, and the
segmentation mixes them with a neighbour or splits them: the normal path's poses for such a
segment (centroid-aligned yaw search, FPFH + RANSAC) start 8-150 mm from the part, outside the
smeared fit's reach (measured: from 4 mm / 6 deg off it converges every time, from 6 mm / 10 deg
about half the time). So the poses are searched where segmentation does not matter:

- the heights above the belt the camera saw around the segment, all of them, binned BIN x BIN
  pixels;
- every rest face and turn of the model is a template: rendered from the camera at the segment,
  its height above the belt per binned pixel, blurred by the sensor's smear (in the image, where
  the smear is: a mixed pixel's return lies along its ray, so on the belt the blur would be
  stretched and pushed outward with the height, up to 8 mm at 100 mm off the axis);
- a template's squared height difference over its footprint is computed at every shift at once,
  as FFT correlations (the sum over the footprint of O^2, minus twice the correlation of the
  template within its footprint with O, plus that part's energy);
- the best placements whose footprint lies on the segment become starts for the normal fit and
  its verification (perception.detect), then for perception.smear.

Nothing is accepted here: a start is only a start, judged by the normal verification or the
smeared fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import scipy.fft
from scipy import ndimage

from perception.coarse import plane_frame, same_pose
from perception.geometry import (
    invert,
    pixel_directions,
    plane_depth,
    plane_in_camera,
    project,
    rotation_about,
    transform_points,
)
from perception.models import mesh_scene
from perception.types import Camera, PartModel, Plane

BIN = 3  # image pixels per swept pixel and axis (1.6 mm at the belt; a 5 mm strip is 3 of them)
YAW_STEP_DEG = 10.0  # with a bin, a start within 1 mm and 5 deg: inside the fit's reach
GROW_BINS = 1  # the footprint grown by this (a neighbour touching within a gap of 1 mm stays out)
TALL_MM = 15.0  # a face is swept only if the model stands this high on it (as smear.TALL_MM)
# A face is swept only if what the segment shows could be its top: the smear keeps ~78 % of a
# narrow strip's height, noise adds a few mm.
MIN_HEIGHT_SHARE, HEIGHT_SLACK_MM = 0.7, 6.0
MIN_ON_SEGMENT = 0.2  # share of a placement's footprint on the segment's own pixels
PLACEMENTS = 4  # distinct placements returned, best first
STANDS_OUT = 1.4  # the third-best misfit over the best's, below which only the best is fitted
SAME_MM, SAME_DEG = 4.0, 12.0  # placements this close are one (neighbouring turns of one peak)
SOURCE = "sweep"
# One thread per FFT: where the frame's second process runs (perception.ahead: the bench's default,
# opt-in in a cell), it keeps the other core busy. On time-of-flight clutter (seeds 0-2, 50 frames
# each, paired runs, two processes) one thread gave the same detections, about 1 % less wall time,
# and a lower median time a part in 6 of 7 pairs (by 1-7 %). One process was not measured.
FFT_WORKERS = 1


@dataclass(frozen=True)
class Placement:
    model: PartModel
    T_base_part: np.ndarray
    mse: float  # mean squared height difference over the footprint, mm^2


def binned_camera(camera: Camera, k: int = BIN) -> Camera:
    """The camera whose pixel (U, V) is the k x k block of pixels from (kU, kV)."""
    return Camera(camera.width // k, camera.height // k, camera.fx / k, camera.fy / k,
                  (camera.cx - (k - 1) / 2) / k, (camera.cy - (k - 1) / 2) / k)


@dataclass(frozen=True, eq=False)
class _View:
    """The binned heights above the belt in a window of the binned image."""

    camera: Camera  # binned
    u0: int
    v0: int
    heights: np.ndarray  # mm above the belt along the ray (belt depth minus depth)
    segment: np.ndarray  # bool: blocks holding one of the segment's pixels


def _view(depth, camera: Camera, T_base_camera, plane: Plane, segment_pixels, grow_bins: int) -> _View | None:
    cam = binned_camera(camera)
    v, u = np.divmod(np.asarray(segment_pixels), camera.width)
    if not len(v):
        return None
    U0, U1 = max(int(u.min()) // BIN - grow_bins, 0), min(int(u.max()) // BIN + grow_bins + 1, cam.width)
    V0, V1 = max(int(v.min()) // BIN - grow_bins, 0), min(int(v.max()) // BIN + grow_bins + 1, cam.height)
    fine = np.asarray(depth[V0 * BIN : V1 * BIN, U0 * BIN : U1 * BIN], dtype=np.float64)
    belt_fine = plane_depth(plane_in_camera(plane, T_base_camera), camera, U0 * BIN, V0 * BIN, fine.shape)
    blocks = (belt_fine - fine).reshape(V1 - V0, BIN, U1 - U0, BIN)
    seen = np.isfinite(blocks).sum(axis=(1, 3))
    with np.errstate(invalid="ignore"):
        heights = np.where(seen > 0, np.nansum(blocks, axis=(1, 3)) / np.maximum(seen, 1), 0.0)
    if not (seen > 0).any():
        return None
    # a block without returns (dropout at a wall) takes its nearest seen neighbour's height
    idx = ndimage.distance_transform_edt(seen == 0, return_distances=False, return_indices=True)
    heights = heights[idx[0], idx[1]]
    segment = np.zeros(heights.shape, dtype=bool)
    inside = (v // BIN >= V0) & (v // BIN < V1) & (u // BIN >= U0) & (u // BIN < U1)
    segment[v[inside] // BIN - V0, u[inside] // BIN - U0] = True
    return _View(cam, U0, V0, heights, segment)


@dataclass(frozen=True, eq=False)
class _Templates:
    """One rest face at every turn, rendered at one place: heights (K, n, n) above the belt,
    footprints (K, n, n), the window's corner in the binned image."""

    face: int
    thetas: np.ndarray
    heights: np.ndarray
    footprints: np.ndarray
    u0: int
    v0: int
    T_base_rest: np.ndarray  # where the rest frame's origin was put
    anchor_camera: np.ndarray  # (3,) the templates' height-weighted mean point, camera frame


def _face_top_and_radius(model: PartModel, face: int) -> tuple[float, float]:
    cache = model.runtime.setdefault("sweep_faces", {})
    if face not in cache:
        v = transform_points(model.stable_poses[face], model.vertices)
        cache[face] = (float(v[:, 2].max()), float(np.linalg.norm(v[:, :2], axis=1).max()))
    return cache[face]


def _render_face(model: PartModel, face: int, T_base_rest: np.ndarray, T_base_camera, cam: Camera,
                 plane: Plane) -> _Templates:
    """Every turn of the model on `face` about the rest origin at T_base_rest, raycast through
    the binned pixels of one window (one raycasting call for all turns)."""
    top, radius = _face_top_and_radius(model, face)
    T_camera_base = invert(T_base_camera)
    centre = transform_points(T_camera_base @ T_base_rest, np.zeros((1, 3)))
    near = max(float(centre[0, 2]) - top, 1.0)
    cu, cv = np.round(project(centre, cam)[0]).astype(int)
    # the model's reach in the image at its top, plus how far perspective pushes its top away
    # from its foot off the optical axis
    parallax = np.hypot(cu - cam.cx, cv - cam.cy) * top / near
    half = int(np.ceil(radius * max(cam.fx, cam.fy) / near + parallax)) + GROW_BINS + 1
    u0, v0 = cu - half, cv - half
    n = 2 * half + 1
    vv, uu = np.mgrid[v0 : v0 + n, u0 : u0 + n]
    d_cam = pixel_directions(cam, uu, vv)
    thetas = np.radians(np.arange(0.0, 360.0, YAW_STEP_DEG))
    rays = np.empty((len(thetas), len(d_cam), 6), dtype=np.float32)
    for k, theta in enumerate(thetas):
        T_part_camera = invert(T_camera_base @ T_base_rest @ rotation_about((0, 0, 1), theta) @ model.stable_poses[face])
        rays[k, :, :3] = T_part_camera[:3, 3]
        rays[k, :, 3:] = d_cam @ T_part_camera[:3, :3].T  # rotation keeps z = 1: t_hit is the depth
    t = mesh_scene(model).cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))["t_hit"].numpy().astype(np.float64)
    belt = plane_depth(plane_in_camera(plane, T_base_camera), cam, u0, v0, (n, n))
    t = t.reshape(len(thetas), n, n)
    hit = np.isfinite(t)
    t = np.where(hit, t, 0.0)
    heights = np.where(hit, belt[None] - t, 0.0)
    structure = np.ones((1, 2 * GROW_BINS + 1, 2 * GROW_BINS + 1), dtype=bool)
    footprints = ndimage.binary_dilation(hit, structure=structure).astype(np.float64)
    # the heights that dominate the correlation are what the shift found moves: their mean point
    w = heights**2
    depth_anchor = float((t * w).sum() / max(w.sum(), 1e-9))
    anchor = np.array([(cu - cam.cx) / cam.fx, (cv - cam.cy) / cam.fy, 1.0]) * depth_anchor
    return _Templates(face, thetas, heights, footprints, int(u0), int(v0), T_base_rest, anchor)


def height_misfit(heights: np.ndarray, footprints: np.ndarray, observed: np.ndarray, segment: np.ndarray,
                  sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """For templates (K, n, n) centred on every pixel (a, b) of an observation (h, w): the mean
    squared difference between the observed heights and the template's, blurred by sigma, over
    its footprint, and the share of the footprint on `segment`; both (K, h, w). Beyond the
    observation lies the belt (height 0)."""
    K, n, _ = heights.shape
    gh, gw = observed.shape
    half = n // 2
    # Over the footprint W, sum (O - Hb)^2 = corr(W, O^2) - 2 corr(W Hb, O) + sum W Hb^2. The blur
    # reaches beyond the footprint (grown by one bin, the blur is 2.5 sigma wide): summing Hb O
    # and Hb^2 over all of Hb instead rewarded a template for standing next to a tall neighbour
    # (a misfit of -58 mm^2 between two touching brackets, where neither was).
    blurred = ndimage.gaussian_filter(heights, (0.0, sigma, sigma), mode="constant", truncate=4.0)
    weighted = footprints * blurred
    energy = (weighted * blurred).sum(axis=(1, 2))
    # corners t from -half (centre on the first pixel) to g - half - 1 (on the last): the
    # negative ones wrap to the array's end, which must be padding
    shape = (scipy.fft.next_fast_len(gh + half + 1), scipy.fft.next_fast_len(gw + half + 1, real=True))
    f_o = scipy.fft.rfft2(observed.astype(np.float32), s=shape, workers=FFT_WORKERS)
    f_o2 = scipy.fft.rfft2((observed**2).astype(np.float32), s=shape, workers=FFT_WORKERS)
    f_seg = scipy.fft.rfft2(segment.astype(np.float32), s=shape, workers=FFT_WORKERS)
    f_h = scipy.fft.rfft2(weighted.astype(np.float32), s=shape, workers=FFT_WORKERS)
    f_w = np.conj(scipy.fft.rfft2(footprints.astype(np.float32), s=shape, workers=FFT_WORKERS))
    # correlation sum_x A(x) B(x + t) = irfft2(conj(F A) F B)
    ssd = scipy.fft.irfft2(f_w * f_o2 - 2.0 * np.conj(f_h) * f_o, s=shape, workers=FFT_WORKERS)
    on_segment = scipy.fft.irfft2(f_w * f_seg, s=shape, workers=FFT_WORKERS)
    rows = np.arange(-half, gh - half) % shape[0]
    cols = np.arange(-half, gw - half) % shape[1]
    area = footprints.sum(axis=(1, 2))[:, None, None]
    ssd = ssd[:, rows][:, :, cols] + energy[:, None, None]
    return ssd / area, on_segment[:, rows][:, :, cols] / area


def _face_placements(model: PartModel, tpl: _Templates, view: _View, sigma_bins: float,
                     T_base_camera: np.ndarray, plane: Plane) -> list[Placement]:
    """The best placement of every turn of one face."""
    misfit, on_segment = height_misfit(tpl.heights, tpl.footprints, view.heights, view.segment, sigma_bins)
    misfit = np.where(on_segment >= MIN_ON_SEGMENT, misfit, np.inf)
    K, n, _ = tpl.heights.shape
    flat = misfit.reshape(K, -1).argmin(axis=1)
    out = []
    for k in range(K):
        best = float(misfit[k].flat[flat[k]])
        if not np.isfinite(best):
            continue
        a, b = np.unravel_index(flat[k], misfit[k].shape)  # the template's centre on view pixel (a, b)
        du, dv = view.u0 + b - n // 2 - tpl.u0, view.v0 + a - n // 2 - tpl.v0  # binned pixels
        T = _shifted(tpl, (du, dv), view.camera, T_base_camera, plane) @ rotation_about((0, 0, 1), tpl.thetas[k]) \
            @ model.stable_poses[tpl.face]
        out.append(Placement(model, T, best))
    return out


def _shifted(tpl: _Templates, shift_px, cam: Camera, T_base_camera, plane: Plane) -> np.ndarray:
    """T_base_rest moved across the belt so that its anchor moves by shift_px in the image."""
    a = tpl.anchor_camera
    moved = np.array([a[0] + shift_px[0] * a[2] / cam.fx, a[1] + shift_px[1] * a[2] / cam.fy, a[2]])
    delta = T_base_camera[:3, :3] @ (moved - a)
    up = plane.normal / np.linalg.norm(plane.normal)
    T = tpl.T_base_rest.copy()
    T[:3, 3] += delta - (delta @ up) * up
    return T


def placements(
    models: list[PartModel],
    depth: np.ndarray,
    camera: Camera,
    T_base_camera: np.ndarray,
    plane: Plane,
    segment_pixels: np.ndarray,
    sigma_px: float,
) -> list[Placement]:
    """The best distinct placements of the models' tall rest faces over the segment, best first
    (sigma_px: the sensor's smear in image pixels)."""
    segment_pixels = np.asarray(segment_pixels)
    faces = [(m, f) for m in models for f in range(len(m.stable_poses)) if _face_top_and_radius(m, f)[0] >= TALL_MM]
    if not faces or len(segment_pixels) < 10:
        return []
    shown = _shown_height(depth, camera, T_base_camera, plane, segment_pixels)
    faces = [(m, f) for m, f in faces if _could_show(_face_top_and_radius(m, f)[0], shown)]
    if not faces:
        return []
    cam = binned_camera(camera)
    # the rest origin goes on the belt under the segment's middle
    v, u = np.divmod(segment_pixels, camera.width)
    mid = _on_belt(np.array([u.mean(), v.mean()]), camera, T_base_camera, plane)
    T_base_rest = plane_frame(plane, mid)
    templates = [(m, _render_face(m, f, T_base_rest, T_base_camera, cam, plane)) for m, f in faces]
    grow = max(t.heights.shape[1] for _, t in templates) // 2 + 1
    view = _view(depth, camera, T_base_camera, plane, segment_pixels, grow)
    if view is None:
        return []
    found: list[Placement] = []
    for m, tpl in templates:
        found += _face_placements(m, tpl, view, sigma_px / BIN, T_base_camera, plane)
    found.sort(key=lambda p: p.mse)
    out: list[Placement] = []
    for p in found:
        if not any(q.model is p.model and same_pose(q.T_base_part, p.T_base_part, p.model.symmetry_group,
                                                     SAME_MM, SAME_DEG) for q in out):
            out.append(p)
        if len(out) >= PLACEMENTS:
            break
    return out


def worth_fitting(placed: list[Placement]) -> list[Placement]:
    """The placements to fit from: all of them where the best stands out, else the best alone.

    On a distractor's top (a box, a cylinder) every turn of every face fits about equally badly.
    Measured on time-of-flight clutter (demo parts, seeds 0-1, 20 frames each): of 50 sweeps, the
    29 whose third-best misfit was within 1.23x of the best led to no part (41 of the 77 s their
    smeared path took); every sweep that led to a part had it at 1.61x or more (30 more frames a
    seed: 1.61x). A part that looks alike at every turn (nearly round) places alike too: its best
    placement is still fitted."""
    if len(placed) >= 3 and placed[2].mse < STANDS_OUT * placed[0].mse:
        return placed[:1]
    return placed


def _could_show(top_mm: float, shown_mm: float) -> bool:
    return MIN_HEIGHT_SHARE * top_mm <= shown_mm <= top_mm + HEIGHT_SLACK_MM


def _shown_height(depth, camera, T_base_camera, plane, segment_pixels) -> float:
    """How high the segment stands: the 98th percentile of its returns' heights above the belt."""
    v, u = np.divmod(segment_pixels, camera.width)
    z = np.asarray(depth, dtype=np.float64)[v, u]
    ok = np.isfinite(z)
    pc = pixel_directions(camera, u[ok], v[ok]) * z[ok, None]
    if not len(pc):
        return 0.0
    return float(np.percentile(plane.signed_distance(transform_points(T_base_camera, pc)), 98))


def _on_belt(uv: np.ndarray, camera: Camera, T_base_camera, plane: Plane) -> np.ndarray:
    """Where the ray through image point uv meets the belt (base frame)."""
    d = T_base_camera[:3, :3] @ pixel_directions(camera, uv[:1], uv[1:])[0]
    o = T_base_camera[:3, 3]
    s = -(plane.normal @ o + plane.d) / (plane.normal @ d)
    return o + s * d
