"""Detection: depth frame in, verified part types and poses out.

    crop -> belt plane -> flying pixels -> voxel grid -> clusters (footprints) -> segment in the image
    -> per segment and model: coarse hypotheses -> quick refinement -> verification
    -> fine refinement of the best -> final verification -> best verified (part, pose)

Everything is deterministic for a fixed `DetectParams.seed`.

The frame also says how noisy the sensor is (SensorNoise): the depth noise from the image's
second differences, the reach of mixed pixels from the smear at tall steps. Verification scales
with it: the depth tolerance is at least 3 sigma of the noise, the rmse limit at least 2.5 sigma of
a segment point, and mixed pixels within the edge band of a rendered step are not see-through.
The RANSAC fallback runs only for models whose yaw search explains the segment at all
(DetectParams.ransac_min_yaw_score), and not at all on a frame whose depth noise makes FPFH's
normals noise (DetectParams.ransac_max_noise_mm: time of flight); a segment no model's yaw
search explains at all (DetectParams.min_footprint_f1) is rejected without refining anything
(UNEXPLAINED): most distractors, and slivers of parts.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from perception import ahead as ahead_mod
from perception import carve, coarse, fine, preprocess, smear, sweep, verify
from perception.geometry import (
    canonical_pose,
    hull_candidates,
    invert,
    pose,
    rotation_angle,
    transform_points,
)
from perception.models import mesh_scene, near_symmetries
from perception.types import (
    Camera,
    Detection,
    DetectionResult,
    DetectParams,
    EdgeObservations,
    PartModel,
    Plane,
    Rejection,
)

log = logging.getLogger(__name__)

PLANE_SAMPLES = 20000  # RANSAC on a seeded subsample: the belt has hundreds of thousands of returns
SURFACE_VOXEL_MM = 2.0  # the fine stage's surface residuals: plenty for height and tilt
QUICK_GATES = (4.0, 2.0)
RANSAC_GATES = (8.0, 4.0, 2.0)  # RANSAC hypotheses start farther off than the yaw search's
FINE_GATES = (2.0, 1.0)
FAST_GATES = QUICK_GATES + FINE_GATES[-1:]
# When match_segment tries RANSAC's hypotheses (its `ransac`): where no yaw hypothesis verifies,
# not in this call (the caller's last resort), or only they
RANSAC_FALLBACK, RANSAC_LATER, RANSAC_ONLY = "fallback", "later", "only"
FINE_TRIES = 2  # accepted quick poses given the full refinement, best first
SAME_POSE_MM, SAME_POSE_DEG = 1.0, 1.0
# The fit through the smear (_FrameMatcher._polish_accepted) moved the normal path's poses of
# time-of-flight brackets by up to 0.85 mm and 0.8 deg, towards the truth (bench seeds 0 and 2,
# clutter); a move beyond this is a disagreement, not a polish
POLISH_AGREE_MM, POLISH_AGREE_DEG = 1.5, 1.5
# Nor is a polish taken where the returns, through the polish's own blur, favour the pose it
# started from (smear.evidence: the likelihood under the sensor's noise, where the fit minimises a
# robust cost 3 sigma wide): a Z bracket on its hull face in time-of-flight clutter (seed 1, scene
# 22) was polished from 0.09 deg off to 1.03 deg, the likelihood 22 nats against.
POLISH_MIN_NATS = 0.0
# Nor where its prediction explains less than this share of the returns (the smeared judgement
# itself asks 0.90): of 169 polishes taken in time-of-flight clutter (demo parts seed 0, Z bracket
# seed 2), all explained 0.975 or more but two, and both turned the part away from the truth: a Z
# bracket tilted on its hull face (seed 2, scene 39) from 0.05 to 1.01 deg off at 0.900, accepted
# wrong, and one from 0.15 to 0.32 deg at 0.937.
POLISH_MIN_INLIER_RATIO = 0.95
OVERSIZE_RATIO = 1.3  # a footprint beyond 1.3 x the largest model diameter cannot be one part
UNEXPLAINED = "no model's top view explains the footprint"  # how that rejection's reason starts
# A recentred placement is refined only where the model's top view explains the segment's
# footprint this well: a segment holding 30 % of a part, all inside the model's footprint, scores
# 0.46 (F1 = 2r / (1 + r)). The recentred starts that were accepted scored 0.49-0.94 (structured
# light seed 2, stereo seed 1); distractors' 0.25-0.43 in most of their segments: on structured
# light seed 2, 25 segments whose best recentred F1 was below 0.45 took 82 % of the recentring's
# time, and none was accepted.
RECENTRED_MIN_F1 = 0.45
# ... and, scored moved off the centroid too (a search of a few hundred placements more), only
# those this good: a segment holding half of its part scores 0.67. There a distractor's segment
# reached 0.53, and a 321-pixel quarter of a Z bracket standing on its end 0.55, refined 2.9 mm off
# and accepted (stereo clutter, seed 1, scene 34); the standing brackets found so scored 0.70-0.86.
# That search runs only where the centred peaks' recentred placements reached RECENTRED_MIN_F1: it
# raised a segment's best F1 by at most 0.21 (0.41 to 0.62; Z brackets in structured-light clutter,
# seed 2), and it cost time-of-flight clutter ~50 ms a frame where it ran on every segment there
# (seed 2, where it found nothing; the first pass's best F1 was 0.24 at the median).
OFF_CENTROID_MIN_F1 = 0.65
FLYING_PIXEL_TOL = 2.0  # a return's neighbours agree with it within this many belt-removal distances
NOISY_SENSOR_MM, NOISY_SMOOTH_PX = 1.0, 5  # depth noise above which segments are classified smoothed
# Below this depth noise the outline is sharper than a pixel (EdgeObservations.sharp): structured
# light (0.05 mm) cuts a step within the pixel. At stereo's 0.5 mm the outline is blurred over about
# a pixel, and bounding its pairs to their intervals made brackets worse (rotation p95 0.066 ->
# 0.074 deg, 25 singles), so there the midpoints are fitted as before.
SHARP_OUTLINE_NOISE_MM = 0.2
BAND_MEMORY_FRAMES = 25  # EdgeBandMemory: the median of the bands this many frames measured
# The surface returns used for fitting keep this far from the outline: mixed pixels of a smeared
# tall step (2 mm sigma) pull the fit (a bracket on its side came out 1.4 mm / 1.8 deg off).
CORE_ERODE_PX, NOISY_CORE_ERODE_PX = 2, 5
MIN_SEGMENT_POINTS = 10  # block-averaged core points a segment needs
THIN_CORE_ERODE_PX = 0  # ... and the core's erosion on a noisy sensor where the usual one leaves fewer


class _Timer:
    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    def add(self, key: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.ms[key] = self.ms.get(key, 0.0) + (t1 - t0) * 1e3
        return t1


@dataclass(frozen=True, eq=False)
class SceneSegment:
    """A cluster ready for matching."""

    index: int
    points: np.ndarray  # (N, 3) base frame, 1 voxel centroids of the clean core returns
    surface: np.ndarray  # (M, 3) sparser subset for the fine stage's surface residuals
    pixels: np.ndarray  # flat pixel indices of the foreground
    edges: EdgeObservations
    cluster_points: int  # voxels in the cluster
    # 1-sigma of a `surface` point per mm of depth noise: sqrt(mean(1 / pixels in its block)). A
    # full block of b x b pixels gives 1 / b; the blocks a 3 mm wall's top edge cuts hold 1-6.
    surface_noise_gain: float


@dataclass(frozen=True, eq=False)
class Candidate:
    model: PartModel
    T_base_part: np.ndarray
    verdict: verify.Verdict
    source: str
    refinement: fine.FineResult | None = None

    @property
    def quality(self) -> float:
        if self.refinement is not None and self.refinement.abandoned:
            return -np.inf  # never verified: below every pose that was
        return verify.quality(self.verdict.scores)


@dataclass(frozen=True)
class SensorNoise:
    """What the frame itself says about the sensor (perception.preprocess.estimate_*).

    depth_mm: 1-sigma depth noise; edge_band_px: how far mixed pixels reach from a depth step.
    (A segment surface point's sigma is the segment's own: SceneSegment.surface_noise_gain.)
    """

    depth_mm: float = 0.0
    edge_band_px: int = 1
    band_measured: bool = False  # edge_band_px from this frame's tall steps, not from frames before


class EdgeBandMemory:
    """The sensor's edge band as the frames before measured it, for a frame with too few tall steps
    to measure its own: one camera's smear is the same in every frame, and a frame that shows only
    low steps or slopes says nothing about it. On time of flight a Z bracket tilted on its hull
    face showed 42-49 outline pixels at tall steps, under the 50 the estimate needs; judged with a
    band of 1, its mixed pixels counted as see-through, and 27 of 200 single scenes were rejected
    with the true pose failing too. Keep one per camera (a vision station, a bench run)."""

    def __init__(self, frames: int = BAND_MEMORY_FRAMES):
        self._bands: deque[int] = deque(maxlen=frames)

    def remember(self, band_px: int) -> None:
        self._bands.append(int(band_px))

    @property
    def band_px(self) -> int | None:
        """The median of the bands measured on the last frames that could, or None before any."""
        if not self._bands:
            return None
        return int(round(float(np.median(self._bands))))


@dataclass
class SceneSegmentation:
    segments: list[SceneSegment]
    plane: Plane
    timings_ms: dict[str, float] = field(default_factory=dict)
    noise: SensorNoise = field(default_factory=SensorNoise)


def segment_scene(
    points_camera: np.ndarray,
    depth: np.ndarray,
    camera: Camera,
    T_base_camera: np.ndarray,
    params: DetectParams,
    expected_plane: Plane | None = None,
    max_extent_mm: float = np.inf,
    models: Sequence[PartModel] = (),
    unmeasured_band_px: int | None = None,
) -> SceneSegmentation:
    """Preprocessing up to clean, image-aware segments.

    unmeasured_band_px: the sensor's edge band where this frame's tall steps are too few to
    measure it (EdgeBandMemory.band_px); None: 1, as for a sensor without smear.

    A cluster larger than max_extent_mm is split in the image where the belt shows between
    touching parts, and what is still too large is carved by the models' footprints
    (perception.carve) when `models` are given.

    Order: the belt plane goes before the voxel grid and the outlier filter, because the belt is
    most of the ROI (~90 % of ~440 k returns in the demo cell). Fitting the plane on a seeded
    subsample and dropping the belt with one dot product per return costs a few ms; voxelising and
    outlier-filtering the whole ROI first costs ~0.5 s (tests/perception/bench_perception.py
    --legacy-order). The ROI box is then applied to the few returns left above the belt.
    """
    timer = _Timer()
    t = time.perf_counter()
    pts_cam = np.asarray(points_camera, dtype=np.float64)
    rng = np.random.default_rng(params.seed)
    n_sample = min(len(pts_cam), PLANE_SAMPLES)
    sample_idx = np.sort(rng.choice(len(pts_cam), n_sample, replace=False))
    sample, in_roi = preprocess.crop_to_roi(pts_cam[sample_idx], T_base_camera, params.roi_min, params.roi_max)
    t = timer.add("crop", t)
    plane = preprocess.fit_plane(
        sample, params.plane_distance_mm, params.seed, params.plane_iterations, expected=expected_plane
    )
    # signed height in the camera frame: n_c . p + d_c, one dot product per return
    n_cam = T_base_camera[:3, :3].T @ plane.normal
    d_cam = plane.d + float(plane.normal @ T_base_camera[:3, 3])
    above = np.flatnonzero(pts_cam @ n_cam + d_cam > params.plane_distance_mm)
    t = timer.add("plane", t)
    cam_depth = np.asarray(depth, dtype=np.float64)
    noise_mm = preprocess.estimate_depth_noise(cam_depth)
    noisy = noise_mm > NOISY_SENSOR_MM
    if noisy:
        # most of what survives the belt cut is scattered belt noise (a sixth of the belt at 1.5 mm
        # sigma): dropping it in the image first leaves a third as many returns to transform
        dense = preprocess.dense_returns(preprocess.pixel_indices(pts_cam[above], camera), cam_depth.shape)
        above = above[dense]
    t = timer.add("noise", t)
    pts, idx = preprocess.crop_to_roi(pts_cam[above], T_base_camera, params.roi_min, params.roi_max)
    pix = preprocess.pixel_indices(pts_cam[above[idx]], camera)
    t = timer.add("crop", t)

    if not noisy:
        # (the dense-returns test above already dropped what stands alone on a noisy sensor)
        # Flying pixels go here, or they join a part's cluster from far off in the plane and its
        # segment reaches out to them: without any filter a bracket in stereo clutter (bench
        # seed 0 scene 18) was lost that way. This replaces open3d's statistical filter on the
        # voxels, 7 ms a frame (structured light) and 17 (stereo), for ~2.5.
        supported = preprocess.supported_returns(pix, cam_depth, FLYING_PIXEL_TOL * params.plane_distance_mm)
        pts, pix = pts[supported], pix[supported]
    t = timer.add("outliers", t)
    if noisy:
        # RANSAC's refit on its hypothesis' inliers (within plane_distance_mm, here about one sigma)
        # is held near that hypothesis; on the quieter sensors that band spans 3 sigma (stereo) to
        # 30 (structured light), and the belt came out within 0.007 deg
        plane = _refined_belt(plane, sample, pts_cam[sample_idx[in_roi]], pix, camera, cam_depth.shape, noise_mm)
    t = timer.add("plane", t)
    voxel_mm = _grouping_voxel_mm(params)
    centroids, voxel_of = preprocess.voxel_grid(pts, voxel_mm)
    t = timer.add("voxel", t)
    # a surface seen from above covers (voxel)^-2 voxels: the minimum cluster keeps its area
    min_points = max(int(round(params.min_cluster_points * (params.voxel_mm / voxel_mm) ** 2)), 1)
    clusters = preprocess.cluster(centroids, params.cluster_distance_mm, min_points, plane)
    t = timer.add("cluster", t)

    label = np.full(len(centroids), -1, dtype=np.int64)
    for k, c in enumerate(clusters):
        label[c] = k
    pixel_label = label[voxel_of]
    segments = []
    seg_images = []
    # a cluster larger than any model is touching parts (or clutter): split it in the image
    pieces: list[tuple[int, np.ndarray, np.ndarray | None, int]] = []
    for k, c in enumerate(clusters):
        pk = pix[pixel_label == k]
        parts = [pk]
        if _footprint_extent(centroids[c], plane) > max_extent_mm:
            parts = _split_oversize(pk, cam_depth, camera, T_base_camera, plane, params, max_extent_mm)
            parts = [q for part in parts for q in _carve_oversize(part, cam_depth, camera, T_base_camera, plane,
                                                                  models, max_extent_mm)]
        for j, part in enumerate(parts):
            others = np.concatenate([q for i, q in enumerate(parts) if i != j]) if len(parts) > 1 else None
            pieces.append((k, part, others, len(c) if len(parts) == 1 else len(part)))
    for _k, part_pix, others, n_points in pieces:
        built = build_segment(len(segments), part_pix, others, n_points, cam_depth, camera, T_base_camera, plane, params,
                              noise_mm)
        if built is None:
            continue
        segment, seg_img = built
        seg_images.append(seg_img)
        segments.append(segment)
    t = timer.add("segment", t)
    band = preprocess.estimate_edge_band_px(seg_images)
    noise = SensorNoise(noise_mm, band if band is not None else (unmeasured_band_px or 1), band is not None)
    timer.add("noise", t)
    return SceneSegmentation(segments, plane, timer.ms, noise)


def _explains_more(a: smear.Outcome, b: smear.Outcome) -> bool:
    return a.verdict.scores["smear_inlier_ratio"] > b.verdict.scores["smear_inlier_ratio"]


def _explains_its_piece(found: Candidate) -> bool:
    """Does a part carved out through the smear explain the recipe's share of its piece?"""
    return found.verdict.scores["fitness"] >= found.model.spec.min_fitness


BELT_MASK_PX = 8  # returns this close to a part's are not belt: its edge smear reaches ~4 px


def _refined_belt(plane: Plane, sample: np.ndarray, sample_camera: np.ndarray, part_pixels: np.ndarray,
                  camera: Camera, shape: tuple[int, int], noise_mm: float) -> Plane:
    """The belt refitted on the plane sample's belt returns (preprocess.refine_plane): those at
    least BELT_MASK_PX from every return above the belt (part_pixels, flat indices), since the
    smear at a part's edge lies on one side of the belt only."""
    # in blocks of BELT_MASK_PX (a block next to one holding a part's return is not belt): the mask
    # of a 600 x 800 image shrinks to 75 x 100 before it is grown
    b = BELT_MASK_PX
    rows, cols = -(-shape[0] // b), -(-shape[1] // b)
    v, u = np.divmod(part_pixels[part_pixels >= 0], shape[1])
    near_parts = np.zeros((rows, cols), dtype=bool)
    near_parts[v // b, u // b] = True
    near_parts = preprocess.grown(near_parts, 1)
    pix = preprocess.pixel_indices(sample_camera, camera)
    pv, pu = np.divmod(np.maximum(pix, 0), shape[1])
    belt = (pix >= 0) & ~near_parts[pv // b, pu // b]
    return preprocess.refine_plane(sample[belt], plane, noise_mm)


def _grouping_voxel_mm(params: DetectParams) -> float:
    """Voxel of the clustering: half the cluster distance.

    Only grouping uses these voxels (the segments' points come from the depth image), and
    neighbouring voxels half the link distance apart stay linked. Finer costs time for nothing:
    1 mm voxels instead of 1.5 mm gave the same segments in 50 single and 10 cluttered scenes at
    15 ms more per frame (structured light), and 35 ms more at 0.5 mm noise, where a surface
    straddles two voxel layers.
    """
    return params.cluster_distance_mm / 2.0


def build_segment(
    index: int,
    pixels: np.ndarray,
    others: np.ndarray | None,
    n_points: int,
    depth: np.ndarray,
    camera: Camera,
    T_base_camera: np.ndarray,
    plane: Plane,
    params: DetectParams,
    noise_mm: float = 0.0,
) -> tuple[SceneSegment, preprocess.SegmentImage] | None:
    """A segment from its pixels (None when too little of it is clean surface).

    others: pixels of touching pieces, where this segment's outline cannot be observed.
    noise_mm: the frame's depth noise; above NOISY_SENSOR_MM pixels are classified smoothed.
    """
    noisy = noise_mm > NOISY_SENSOR_MM

    def imaged(erode_px: int) -> preprocess.SegmentImage:
        return preprocess.segment_image(
            depth, camera, T_base_camera, plane, pixels, jump_mm=params.plane_distance_mm, exclude=others,
            smooth_px=NOISY_SMOOTH_PX if noisy else 0, erode_px=erode_px,
        )

    seg_img = imaged(NOISY_CORE_ERODE_PX if noisy else CORE_ERODE_PX)
    points = _block_average(depth, camera, T_base_camera, seg_img.core, params.voxel_mm)
    if len(points) < MIN_SEGMENT_POINTS and noisy:
        # nothing of it is wider than the core's erosion: a 3 mm sheet on its side on time of flight
        # (strips 5 pixels wide, 40 mm up) was no segment at all, 16 % of a Z bracket's single scenes.
        # Its foreground is a segment still: the normal path fails on its blended returns, and the
        # smeared fit, which predicts the blend, judges it.
        seg_img = imaged(THIN_CORE_ERODE_PX)
        points = _block_average(depth, camera, T_base_camera, seg_img.core, params.voxel_mm)
    if len(points) < MIN_SEGMENT_POINTS:
        return None
    # all of them: the outline coverage needs them one pixel apart
    edges = replace(seg_img.edges, sharp=noise_mm < SHARP_OUTLINE_NOISE_MM)
    surface, counts = _blocks(depth, camera, T_base_camera, seg_img.core, SURFACE_VOXEL_MM)
    gain = float(np.sqrt(np.mean(1.0 / counts))) if len(counts) else 1.0
    return SceneSegment(index, points, surface, seg_img.foreground, edges, n_points, gain), seg_img


def _pixel_points(depth: np.ndarray, camera: Camera, T_base_camera: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    z = depth.ravel()[pixels]
    ok = np.isfinite(z)
    v, u = np.divmod(pixels[ok], camera.width)
    z = z[ok]
    pts = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)
    return pts @ T_base_camera[:3, :3].T + T_base_camera[:3, 3]


SPLIT_ERODE_PX = (1, 2, 3)  # ever deeper cuts while a piece is still larger than any model


def _carve_oversize(pixels, depth, camera, T_base_camera, plane, models, max_extent_mm) -> list[np.ndarray]:
    """A piece the image split left larger than any model: carve it by the models' footprints
    (carve.carve returns a piece that is small enough as it is)."""
    if not models:
        return [pixels]
    pixels = pixels[np.isfinite(depth.ravel()[pixels])]  # aligned with the points below

    def extent(points):
        return _footprint_extent(points[:: max(1, len(points) // 3000)], plane)

    points = _pixel_points(depth, camera, T_base_camera, pixels)
    return carve.carve(pixels, points, plane, models, extent, max_extent_mm)


def _split_oversize(pixels, depth, camera, T_base_camera, plane, params, max_extent_mm) -> list[np.ndarray]:
    """Touching parts: split in the image, cutting deeper only the pieces still too large."""
    todo, done = [pixels], []
    for erode in SPLIT_ERODE_PX:
        nxt = []
        for pk in todo:
            for piece in preprocess.split_touching(pk, depth.shape, erode, params.min_cluster_points):
                pts = _pixel_points(depth, camera, T_base_camera, piece[:: max(1, len(piece) // 3000)])
                (nxt if _footprint_extent(pts, plane) > max_extent_mm else done).append(piece)
        todo = nxt
        if not todo:
            break
    return done + todo


def _block_average(
    depth: np.ndarray, camera: Camera, T_base_camera: np.ndarray, pixels: np.ndarray, cell_mm: float
) -> np.ndarray:
    """Mean 3D point of each b x b pixel block (b ~ cell_mm on the part), in the base frame.

    Averaging neighbouring pixels averages noise along each ray, whatever the surface orientation.
    A 3D voxel grid does not: with noise of the order of the voxel, a surface straddles two voxel
    layers whose centroids sit above and below it (measured rmse 0.7 mm for 0.5 mm noise).
    """
    return _blocks(depth, camera, T_base_camera, pixels, cell_mm)[0]


def _blocks(
    depth: np.ndarray, camera: Camera, T_base_camera: np.ndarray, pixels: np.ndarray, cell_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """_block_average's points, and how many pixels each averages."""
    if len(pixels) == 0:
        return np.zeros((0, 3)), np.ones(0, dtype=np.int64)
    z = depth.ravel()[pixels]
    b = max(1, int(round(cell_mm * camera.fx / float(np.median(z)))))
    v, u = np.divmod(pixels, camera.width)
    pts = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)
    key = (v // b) * (camera.width // b + 1) + (u // b)
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    mean = np.stack([np.bincount(inverse, pts[:, k]) for k in range(3)], axis=1) / counts[:, None]
    return mean @ T_base_camera[:3, :3].T + T_base_camera[:3, 3], counts


def _footprint_extent(points: np.ndarray, plane: Plane) -> float:
    """Largest distance between two points of the segment's footprint in the plane.

    Comparable with a model's diameter whatever the part's yaw (an axis-aligned box diagonal is
    up to sqrt(2) larger for a square part turned 45 degrees, which rejected good parts).
    """
    if len(points) < 3:
        return 0.0
    T = coarse.plane_frame(plane, points.mean(axis=0))
    p = ((points - T[:3, 3]) @ T[:3, :3])[:, :2]
    try:
        q = p[hull_candidates(p)]
        hull = q[ConvexHull(q).vertices]
    except QhullError:  # degenerate (collinear) footprint
        return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))
    return float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=2)))


NOISE_TOLERANCE_SIGMAS = 3.0  # depth inliers within 3 sigma of the measured noise (at least the param)
EDGE_HEIGHT_STEPS = 2.0  # outline lower than 2 x the belt-removal height cannot show as an edge
NOISE_RMSE_SIGMAS = 3.2  # segment rmse allowed up to 3.2 sigma of its surface points (at least the recipe's);
# true poses of brackets at 1.5 mm noise measured 2.3-3 sigma of a full block, mixed pixels along
# the tall flange. The sigma is the segment's own (SceneSegment.surface_noise_gain), not a full
# block's: a Z bracket standing on its end shows the camera 3 mm strips, whose blocks hold a few
# pixels each, and its true pose measured 0.55-0.57 mm rmse at 0.5 mm stereo noise, 4.2-4.6 full
# blocks' sigma. Over its own sigma, true poses measured (80 single scenes each) at most 1.75
# (stereo: Z bracket; demo parts 1.45) and 2.81 (time of flight: demo parts; Z bracket 2.09).


# A noisy sensor's outline (mixed pixels smeared over ~2 mm at 1.5 mm noise) is neither as sharp
# nor as complete as the limits for a fine sensor assume: measured at the true poses, the across-edge
# error is 0.45-0.66 mm and coverage within 1 mm 0.3-0.9. Above NOISY_SENSOR_MM the limits widen
# to what the true poses show; what keeps a flipped pose out there is the model lying behind the
# part's own observed surface (recipe max_hidden_behind), not the outline.
NOISY_EDGE_ERROR_SIGMAS = 0.47  # silhouette error limit 0.7 mm at 1.5 mm noise
NOISY_COVERAGE_GATE_SIGMAS = 1.33  # an outline sample is covered by an edge within 2 mm
NOISY_MIN_COVERAGE = 0.6
# The fit's rotation sigma is more optimistic above NOISY_SENSOR_MM, where the fit's points are
# block averages and the smear correlates the outline: at the 0.15 deg of DetectParams, chamfered
# plates in time-of-flight clutter were accepted 1.16-1.45 deg off holding 0.132-0.138 (seeds 0-1,
# 40 frames; the rest of them at most 0.11). No demo part in 200 single and 150 cluttered
# time-of-flight frames is lost at 0.12. (Not everywhere: on stereo a thin Z bracket's poses,
# 0.13 deg off at p95, hold 0.12-0.15, and 0.12 rejected 14 % of 200 single scenes more.)
NOISY_ROTATION_SIGMA_DEG = 0.12
SUPPORT_GAP_SIGMAS = 1.0  # the support gap allowed grows to 1 sigma of the depth noise
REST_TILT_DEG_PER_MM = 0.3  # tilt allowed per mm of depth noise on top of the param
# A normal from the depth scatters by ~8 deg per mm of noise (median; measured 0.4 deg at 0.05 mm,
# 4-5 deg at 0.5 mm, 11-13 deg at 1.5 mm): a pixel agrees within 20 deg per mm, at least 5 deg
NORMAL_DEG_PER_MM = 20.0
MIN_NORMAL_LIMIT_DEG = 5.0


def _outline_limits(params: DetectParams, noise: SensorNoise) -> tuple[float, float, float]:
    """Silhouette error limit, minimum coverage and coverage gate for this sensor."""
    if noise.depth_mm <= NOISY_SENSOR_MM:
        return params.max_silhouette_error_mm, params.min_silhouette_coverage, 1.0
    return (
        max(params.max_silhouette_error_mm, NOISY_EDGE_ERROR_SIGMAS * noise.depth_mm),
        min(params.min_silhouette_coverage, NOISY_MIN_COVERAGE),
        max(1.0, NOISY_COVERAGE_GATE_SIGMAS * noise.depth_mm),
    )


def _rest(params: DetectParams, plane: Plane | None) -> dict:
    """The fine fit's rest prior: the part lies on the belt (fine._rest_prior)."""
    return {"belt": plane, "rest_sigma_mm": params.rest_prior_sigma_mm}


def frame_limits(params: DetectParams, noise: SensorNoise | None = None) -> verify.Limits:
    """The verification limits for a frame with this measured noise (the rmse floor is each
    segment's: segment_limits)."""
    noise = noise or SensorNoise()
    max_edge_error, min_coverage, coverage_gate = _outline_limits(params, noise)
    return verify.Limits(
        tolerance_mm=max(params.depth_tolerance_mm, NOISE_TOLERANCE_SIGMAS * noise.depth_mm),
        max_truncation=params.max_truncation,
        max_silhouette_error_mm=max_edge_error,
        min_silhouette_coverage=min_coverage,
        coverage_gate_mm=coverage_gate,
        min_edge_height_mm=EDGE_HEIGHT_STEPS * params.plane_distance_mm,
        edge_band_px=noise.edge_band_px,
        max_support_gap_mm=max(params.max_support_gap_mm, SUPPORT_GAP_SIGMAS * noise.depth_mm),
        max_rotation_sigma_deg=(min(params.max_rotation_sigma_deg, NOISY_ROTATION_SIGMA_DEG)
                                if noise.depth_mm > NOISY_SENSOR_MM else params.max_rotation_sigma_deg),
        max_rest_tilt_deg=params.max_rest_tilt_deg + REST_TILT_DEG_PER_MM * noise.depth_mm,
        normal_limit_deg=max(MIN_NORMAL_LIMIT_DEG, NORMAL_DEG_PER_MM * noise.depth_mm),
        outline_judges_edges_only=noise.depth_mm <= NOISY_SENSOR_MM,
    )


def segment_limits(params: DetectParams, noise: SensorNoise | None, segment: SceneSegment) -> verify.Limits:
    """frame_limits, with the rmse floor of this segment's surface points (NOISE_RMSE_SIGMAS)."""
    limits = frame_limits(params, noise)
    depth_mm = (noise or SensorNoise()).depth_mm
    return replace(limits, rmse_floor_mm=NOISE_RMSE_SIGMAS * depth_mm * segment.surface_noise_gain)


def _verify(model, fit, T_base_camera, depth, camera, segment, params, plane=None, noise=None, blocked=None):
    """Verify a refined pose (fit: a fine.FineResult, or a bare 4x4 pose, as for a known truth).
    A fit abandoned in its first gate is rejected unrendered (_abandoned)."""
    refinement = None if isinstance(fit, np.ndarray) else fit
    if refinement is not None and refinement.abandoned:
        return _abandoned(model, refinement)
    T = fit if refinement is None else refinement.T_base_part
    return verify.verify(
        model, T, T_base_camera, depth, camera, segment.surface, segment_limits(params, noise, segment), segment.edges,
        plane=plane, blocked=blocked,
        rotation_sigma_deg=None if refinement is None else float(np.degrees(np.max(refinement.sigma_mm[:3]))),
    )


# A start's fit is abandoned when its first gate holds less of the segment's surface than this share
# of the recipe's min_fitness. Not min_fitness itself: the two count different points (the fit's
# front-facing matches within the gate; the fitness every segment point within the depth tolerance,
# wider than the gate on time of flight), and two brackets touching in one time-of-flight segment
# each verified at fitness 0.5 from starts whose first gate held 0.46-0.48 of the surface
# (tests/perception/test_perception_sweep.py, the two touching brackets: at 1.0 one is lost to the
# smeared fit).
ABANDON_FITNESS_SHARE = 0.8


def _abandoned(model: PartModel, fit: fine.FineResult) -> verify.Verdict:
    """The rejection of a fit that ended its first gate explaining too little of the segment's
    surface to reach the recipe's min_fitness (ABANDON_FITNESS_SHARE of it). In 60 cluttered frames
    of the three sensors (seed 1: 16 structured light, 16 stereo, 12 time of flight; seed 2: 16
    structured light) no pose of the normal path was accepted whose first gate held less than 0.86
    of the surface, and 304 of the 786 refinements of starts that failed held less than 0.4."""
    share = fit.first_gate_share
    limit = _min_first_gate_share(model)
    # (the benchmark counts rejections by the words before the number: "first-gate surface share")
    reason = (f"first-gate surface share {share:.2f} < {limit:.2f} ({ABANDON_FITNESS_SHARE} x the recipe's "
              f"min_fitness): the start was abandoned unverified")
    return verify.Verdict(False, reason, {"first_gate_share": share})


def _min_first_gate_share(model: PartModel) -> float:
    """What a start's fit must hold of the surface after its first gate to be refined further."""
    return ABANDON_FITNESS_SHARE * model.spec.min_fitness


def _fit_limits(model: PartModel) -> dict:
    """fine.refine's limits for a start's fit."""
    return {"min_first_gate_share": _min_first_gate_share(model)}


def _surroundings(
    pixels: np.ndarray, shape: tuple[int, int], reach_px: int
) -> tuple[tuple[slice, slice], np.ndarray, np.ndarray]:
    """The image window around these pixels grown by reach_px, and in that window the masks of
    the pixels themselves and of everything within reach_px of them (themselves included)."""
    h, w = shape
    v, u = np.divmod(pixels, w)
    v0, v1 = max(int(v.min()) - reach_px, 0), min(int(v.max()) + reach_px + 1, h)
    u0, u1 = max(int(u.min()) - reach_px, 0), min(int(u.max()) + reach_px + 1, w)
    mask = np.zeros((v1 - v0, u1 - u0), dtype=bool)
    mask[v - v0, u - u0] = True
    return (slice(v0, v1), slice(u0, u1)), mask, ndimage.binary_dilation(mask, iterations=reach_px)


AMBIGUITY_MARGIN = 0.01  # quality a pose must beat its near-symmetric twin by to be told from it
# A twin is first refined this many iterations per gate; only one that comes within the margin
# and this slack is refined to the end. Measured over 126 twins (three sensors, single and clutter
# scenes of the chamfered plate): 3 iterations reach the 10-iteration quality within 0.003.
TWIN_SCREEN_ITERATIONS = 3
TWIN_SCREEN_SLACK = 0.02
VIEW_TWIN_MARGIN = 0.05  # quality the half turn a camera sees alike must beat the pose by to replace it
AMBIGUOUS = verify.AMBIGUOUS


def _disambiguate(best, segment, depth, camera, T_base_camera, params, plane, noise, blocked):
    """A near-symmetric part (models.near_symmetries): is the pose told from its turned twins?

    Each twin is refined and verified like the pose. A twin that verifies clearly better replaces
    it; one that verifies about as well means the feature that tells them apart (a chamfered
    corner, say) is not seen, and the part is rejected: a half-turned part loaded into the die is
    a crash, a rejection only a re-scan. Returns (the candidate, the twins tried).
    """
    twins = []

    def twin_of(T: np.ndarray, iterations: int) -> Candidate | None:
        r = fine.refine(segment.surface, segment.edges, best.model, T, T_base_camera, FINE_GATES, iterations,
                        **_rest(params, plane))
        if coarse.same_pose(r.T_base_part, best.T_base_part, best.model.symmetry_group, SAME_POSE_MM, SAME_POSE_DEG):
            return None  # the refinement went back: the data decide
        v = _verify(best.model, r, T_base_camera, depth, camera, segment, params, plane, noise, blocked)
        return Candidate(best.model, r.T_base_part, v, "near-symmetry", r)

    def seen_alike(T: np.ndarray) -> np.ndarray | None:
        tolerance = frame_limits(params, noise).tolerance_mm
        return verify.seen_alike_half_turn(best.model, T, plane, camera, T_base_camera, tolerance)

    def as_it_lies(T: np.ndarray) -> Candidate:
        v = _verify(best.model, T, T_base_camera, depth, camera, segment, params, plane, noise, blocked)
        return Candidate(best.model, T, v, "near-symmetry")

    # each twin from the pose as it stands then (a twin that replaced it is turned in its stead)
    makers = [lambda T, S=S: T @ S for S in near_symmetries(best.model)] + [seen_alike]
    evidence_frame = _evidence_frame(depth, camera, T_base_camera, plane, noise)
    for make in makers:
        start = make(best.T_base_part)
        if start is None:
            continue
        twin = twin_of(start, TWIN_SCREEN_ITERATIONS)
        if twin is not None and twin.quality >= best.quality - AMBIGUITY_MARGIN - TWIN_SCREEN_SLACK:
            twin = twin_of(twin.T_base_part, 10)  # a close call: refined to the end
        if make is seen_alike:
            # the half turn is judged where it lies too: on time of flight a stepped block's refit
            # from its true pose (0.26 mm off) ran away (quality -0.27), while the truth, as it
            # lay, verified as well as the half-turned pose accepted (0.930 against 0.932)
            unrefined = as_it_lies(start)
            twin = unrefined if twin is None or unrefined.quality > twin.quality else twin
        if twin is None:
            continue
        twins.append(twin)
        if twin.quality < best.quality - AMBIGUITY_MARGIN:
            continue  # the data tell them apart
        # a half turn the camera sees alike replaces the pose only when the data prefer it by far: a
        # stepped block on time of flight was accepted half turned at 0.927 against the truth's 0.916
        margin = VIEW_TWIN_MARGIN if make is seen_alike else AMBIGUITY_MARGIN
        # the returns where the twin differs are asked only about a near-symmetric twin: one the
        # camera sees alike differs in under a tenth of the pixels, and there the prediction's own
        # errors decide (a stepped block on time of flight, scene 188, favoured half turned)
        favoured = _favoured(best, twin, margin, None if make is seen_alike else evidence_frame, blocked)
        if favoured is best:
            continue
        if favoured is twin:
            best = twin  # its twins are checked in turn below (a group: the loop sees them all)
            continue
        # a twin the depth explains as well is a rival even when a limit rejects it: a chamfered
        # plate flipped on time of flight was accepted because its true twin (quality 0.94 against
        # 0.93) missed the outline limit by a hundredth of a millimetre
        turn = "half turned on the belt" if make is seen_alike else "turned by a near-symmetry"
        reason = (f"{AMBIGUOUS}: {turn} the pose explains the scene as well (quality "
                  f"{twin.quality:.3f} vs {best.quality:.3f}); the feature that tells them apart is not seen")
        ambiguous = verify.Verdict(False, reason, dict(best.verdict.scores), best.verdict.rendering)
        return Candidate(best.model, best.T_base_part, ambiguous, best.source, best.refinement), twins
    return best, twins


def _evidence_frame(depth, camera, T_base_camera, plane, noise) -> smear.Frame | None:
    """The frame smear.evidence compares predictions in (None without a measured noise or belt)."""
    if noise is None or noise.depth_mm <= 0 or plane is None:
        return None
    return smear.Frame(depth, camera, T_base_camera, plane, noise.depth_mm, noise.edge_band_px)


def _favoured(best: Candidate, twin: Candidate, margin: float, frame: smear.Frame | None,
              blocked: np.ndarray | None) -> Candidate | None:
    """Of an accepted pose and a twin that verifies about as well, the one the data favour, or None.

    With a frame, where the two predictions differ (a chamfered corner here or there) the returns
    decide when their likelihood ratio is decisive (smear.evidence) and verification does not say
    otherwise: a favoured twin must verify, and the pose is not kept against a twin that verified
    better by more than the margin. Else the twin replaces the pose only if it verified better by
    the margin.
    """
    if frame is not None:
        told = smear.evidence(best.model, best.T_base_part, twin.T_base_part, frame, blocked)
        if told.decisive and told.nats > 0 and twin.quality <= best.quality + margin:
            return best
        if told.decisive and told.nats < 0 and twin.verdict.accepted:
            return twin
        if told.decisive:
            return None  # the returns and the verification disagree: neither is trusted
    if twin.verdict.accepted and twin.quality > best.quality + margin:
        return twin
    return None


def match_segment(
    segment: SceneSegment,
    depth: np.ndarray,
    camera: Camera,
    T_base_camera: np.ndarray,
    models: Sequence[PartModel],
    params: DetectParams,
    plane: Plane,
    noise: SensorNoise | None = None,
    blocked: np.ndarray | None = None,
    starts: Sequence[tuple[PartModel, coarse.Hypothesis]] | None = None,
    ransac: str = RANSAC_FALLBACK,
) -> tuple[Candidate | None, list[Candidate], dict[str, float]]:
    """Best verified candidate over all models (or None), every verified candidate, and timings.

    A segment whose footprint is larger than every model is rejected before any matching (reason
    starts with "segment larger"): it is clutter, touching parts, or a belt the plane removal did
    not catch, and matching it would only cost time. So is one whose footprint no model's top view
    explains (every yaw F1 below params.min_footprint_f1; reason starts with UNEXPLAINED).
    blocked: (H, W) bool image, the other segments' foreground (_others), where this one's
    outline cannot show; read only by indexing (perception.ahead.Reads can watch it).
    starts: coarse poses found elsewhere (perception.sweep's), refined and verified instead of the
    yaw search's and RANSAC's.
    ransac (with coarse_strategy "auto"): RANSAC_FALLBACK tries RANSAC's hypotheses where no yaw
    hypothesis verifies; RANSAC_LATER leaves them to a later call with RANSAC_ONLY, which tries
    only them (the frame matcher's last resort for a segment nothing else resolves). Neither
    tries them on a frame too noisy for them (ransac_applies).
    """
    timer = _Timer()
    cam_pos = T_base_camera[:3, 3]
    t = time.perf_counter()
    # Next to a touching neighbour the fine fit can come out biased (a bracket on its side rolled
    # 1.0-1.2 deg about its long axis in stereo clutter). That used to be kept out by checking every
    # pixel there, without the edge band, which rejected 18 % of stereo clutter parts that were
    # right; the rest checks (lying flat on a face, resting on the belt) now catch the roll itself.
    extent = _footprint_extent(segment.points, plane)
    largest = max((m.diameter for m in models), default=0.0)
    if extent > OVERSIZE_RATIO * largest:
        return None, [], {"oversize_mm": extent}
    features: dict[float, coarse.SceneFeatures] = {}

    def features_for(model: PartModel) -> coarse.SceneFeatures:
        # normals and FPFH are only needed by RANSAC, the fallback
        v = model.spec.coarse_voxel_mm
        if v not in features:
            features[v] = coarse.scene_features(segment.points, cam_pos, v)
        return features[v]

    use_yaw = params.coarse_strategy != "ransac" and starts is None
    yaw = {
        m.name: coarse.yaw_hypotheses(segment.points, m, plane, params.yaw_step_deg, params.yaw_hypotheses)
        if use_yaw
        else []
        for m in models
    }
    t = timer.add("coarse", t)
    best_f1 = max((h.score for hs in yaw.values() for h in hs), default=0.0)
    if use_yaw and best_f1 < params.min_footprint_f1:
        # no model's top view explains the footprint at all: a distractor, a sliver of a part.
        # Measured on 12 cluttered frames of each sensor (seed 0): matching distractors' segments
        # took 0.5 / 0.7 / 0.9 s a frame (structured light / stereo / time of flight), most of
        # them below this, and no segment below it was accepted (the lowest accepted: 0.32). The
        # one pose refined from below it known to verify was wrong: a 775-pixel end of a bracket
        # (F1 0.05), 0.76 mm and 2.1 deg off (test_perception_clutter, stereo seed 1 scene 22)
        return None, [], {**timer.ms, "unexplained_f1": best_f1}

    candidates: list[Candidate] = []

    def refined(model: PartModel, T: np.ndarray, gates: tuple[float, ...], source: str, start: bool = True) -> Candidate:
        """The pose refined through `gates` (10 iterations each) and verified. A start (not a pose
        verified already) may be abandoned after the first gate (_abandoned)."""
        nonlocal t
        r = fine.refine(segment.surface, segment.edges, model, T, T_base_camera, gates, 10, **_rest(params, plane),
                        **(_fit_limits(model) if start else {}))
        t = timer.add("fine", t)
        verdict = _verify(model, r, T_base_camera, depth, camera, segment, params, plane, noise, blocked)
        t = timer.add("verify", t)
        return Candidate(model, r.T_base_part, verdict, source, r)

    def told_from_twins(cand: Candidate) -> tuple[Candidate, list[Candidate]]:
        nonlocal t
        told, twins = _disambiguate(cand, segment, depth, camera, T_base_camera, params, plane, noise, blocked)
        t = timer.add("disambiguate", t)
        return told, twins

    if starts is not None:
        # each refined straight through to the finest gate, as the fast path's: the quick gates'
        # pose of a standing bracket 0.5 mm off was held to 0.17 deg (> 0.15), the finer one is not
        for m, h in starts:
            cand = refined(m, h.T_base_part, FAST_GATES, h.source)
            candidates.append(cand)
            if cand.verdict.accepted:
                told, twins = told_from_twins(cand)
                return (told if told.verdict.accepted else None), [*candidates, *twins], timer.ms
        return None, candidates, timer.ms

    if params.coarse_strategy == "auto" and not ransac_applies(params, noise):
        if ransac == RANSAC_ONLY:
            return None, [], timer.ms
        ransac = RANSAC_LATER  # (and there is no later: the frame matcher queues no last resort)
    ransac_only = ransac == RANSAC_ONLY and params.coarse_strategy == "auto"
    top = max(((h, m) for m in models for h in yaw[m.name][:1]), key=lambda hm: hm[0].score, default=None)
    fast: Candidate | None = None
    if top is not None and not ransac_only:
        # fast path: the best top-view placement refined straight through to the finest gate and
        # verified once; most parts end here (saves a verification and a refinement restart)
        fast = refined(top[1], top[0].T_base_part, FAST_GATES, top[0].source)
        if fast.verdict.accepted and fast.quality >= params.early_accept_quality:
            fast, twins = told_from_twins(fast)
            return (fast if fast.verdict.accepted else None), [fast, *twins], timer.ms

    def try_hypotheses(model: PartModel, hyps: list[coarse.Hypothesis], gates: tuple[float, ...]) -> None:
        nonlocal t
        done: list[np.ndarray] = []
        for h in hyps:
            if fast is not None and h is top[0]:
                # the fast path refined this start already, through a finer gate: its candidate
                # stands for it. Refined again through the quick gates, it verified in none of the
                # 70 segments whose fast path failed in 32 cluttered frames of the three sensors
                done.append(fast.T_base_part)
                candidates.append(fast)
                continue
            r = fine.refine(segment.surface, segment.edges, model, h.T_base_part, T_base_camera, gates, 8,
                            **_rest(params, plane), **_fit_limits(model))
            t = timer.add("fine", t)
            if any(coarse.same_pose(r.T_base_part, d, model.symmetry_group, SAME_POSE_MM, SAME_POSE_DEG) for d in done):
                continue
            done.append(r.T_base_part)
            verdict = _verify(model, r, T_base_camera, depth, camera, segment, params, plane, noise, blocked)
            t = timer.add("verify", t)
            cand = Candidate(model, r.T_base_part, verdict, h.source, r)
            candidates.append(cand)
            if verdict.accepted and cand.quality >= params.early_accept_quality:
                return

    # cheap screen: a model whose top view explains the segment much worse than the best is skipped
    screened = [m for m in models if yaw[m.name] and yaw[m.name][0].score >= params.screen_ratio * best_f1]
    for m in [] if ransac_only else screened:
        try_hypotheses(m, yaw[m.name], QUICK_GATES)
    if params.coarse_strategy != "auto" or not any(c.verdict.accepted for c in candidates):
        for m in models:
            if m not in screened and not ransac_only:
                try_hypotheses(m, yaw[m.name], QUICK_GATES)
            if ransac == RANSAC_LATER and params.coarse_strategy == "auto":
                continue  # RANSAC is the caller's last resort for this segment
            if use_yaw and (yaw[m.name][0].score if yaw[m.name] else 0.0) < params.ransac_min_yaw_score:
                continue  # cheap rejection: the model does not explain the footprint at all
            feats = features_for(m)
            t = timer.add("features", t)
            hyps = coarse.ransac_hypotheses(feats, m, params.ransac_hypotheses, params.ransac_iterations, params.seed)
            t = timer.add("coarse", t)
            try_hypotheses(m, hyps, RANSAC_GATES)

    accepted = sorted((c for c in candidates if c.verdict.accepted), key=lambda c: -c.quality)
    if not accepted:
        return None, candidates, timer.ms
    finals = []
    for quick in accepted[:FINE_TRIES]:
        final = refined(quick.model, quick.T_base_part, FINE_GATES, quick.source, start=False)
        if final.verdict.accepted:
            final, twins = told_from_twins(final)
            finals += [final, *twins]
            return (final if final.verdict.accepted else None), candidates + finals, timer.ms
        finals.append(final)
        # a pose the full refinement cannot keep verified sat in a local fit (measured: a bracket
        # on its side 3.7 mm along its length); it is never kept, the next best is tried instead
        log.info("fine refinement lost verification of a %s pose: %s", quick.model.name, final.verdict.reason)
    return None, candidates + finals, timer.ms


def ransac_applies(params: DetectParams, noise: SensorNoise | None) -> bool:
    """Are FPFH + RANSAC's hypotheses tried on a frame of this noise (DetectParams.ransac_max_noise_mm)?"""
    return noise is None or noise.depth_mm <= params.ransac_max_noise_mm


def _rejection(segment: SceneSegment, cands: list[Candidate], ms: dict) -> Rejection:
    # the reason comes from a candidate that failed: a quick pose that verified and then lost it in
    # the full refinement must not be reported as "ok"
    failed = [c for c in cands if not c.verdict.accepted] or cands
    top = max(failed, key=lambda c: c.quality, default=None)
    if "oversize_mm" in ms:
        reason = f"segment larger than any model: {ms['oversize_mm']:.0f} mm footprint"
    elif "unexplained_f1" in ms:
        reason = (f"{UNEXPLAINED}: the best footprint F1 of any model in any stable pose is "
                  f"{ms['unexplained_f1']:.2f}")
    else:
        reason = top.verdict.reason if top else "no pose hypothesis"
    return Rejection(
        cluster_index=segment.index,
        reason=reason,
        best_part=top.model.name if top else None,
        scores=dict(top.verdict.scores) if top else {},
    )


def _detection(segment: SceneSegment, best: Candidate, ms: dict, T_camera_base: np.ndarray) -> Detection:
    T = canonical_pose(best.T_base_part, best.model.symmetry_group, np.eye(4))
    scores = dict(best.verdict.scores)
    scores["quality"] = best.quality
    if best.refinement is not None:
        r = best.refinement
        scores["fine_iterations"] = float(r.iterations)
        scores["contour_rmse_mm"] = r.contour_rmse_mm
        scores["sigma_t_mm"] = float(np.linalg.norm(r.sigma_mm[3:]))
        scores["sigma_r_deg"] = float(np.degrees(np.linalg.norm(r.sigma_mm[:3])))
    return Detection(
        part_name=best.model.name,
        T_base_part=T,
        T_camera_part=T_camera_base @ T,
        scores=scores,
        cluster_points=segment.cluster_points,
        timings_ms=ms,
    )


CLAIMED_SHARE = 0.6  # a segment mostly inside an accepted part's silhouette is a fragment of it
CLAIM_MARGIN_PX = 2  # an accepted part claims its silhouette grown by the edge band and this
MAX_DERIVED_PIECES = 24  # per frame: pieces cut, left over or joined, beyond the clusters
JOIN_REACH_PX = 24  # a rejected segment tries joining fragments this close in the image
JOIN_TRIES = 2  # ... the smallest ones first, at most this many
CARVE_MIN_FITNESS = 0.6  # a rejected pose explaining this share of its segment ...
CARVE_MIN_INLIERS = 0.6  # ... and seen where it predicts surface: its silhouette carves the segment
JOIN_MIN_FITNESS = 0.95  # share of a joined segment the accepted part explains: one part, nothing else
JOIN_MIN_SHARE = 0.6  # ... or the share of each joined fragment it claims (and the rest is matched again)
TRIM_SHARE = 0.1  # a rejected segment this much claimed by parts found since is matched without them
# a part found on a segment that holds less than half of what the camera sees of it (pixels where the
# rendered part agrees with the depth, no part claims, and another segment has) waits for the rest of
# the frame: the segment holding the rest may find it better
FRAGMENT_SHARE = 0.5
# another unclaimed segment this much inside the silhouette of a part found is a piece of it
# (_FrameMatcher._with_its_fragments)
FRAGMENT_INSIDE_SHARE = 0.5
# ... and refitted with them only where they hold this share of the union or more: on time of
# flight (seed 0, 20 cluttered frames) 17 parts found had such fragments, all slivers of 13 % or
# less, and refitted none moved 0.5 mm; the two Z brackets the refit is for had 43-47 %
FRAGMENTS_MIN_ADDED = 0.25


def _share_claimed(pixels: np.ndarray, claimed: np.ndarray) -> float:
    return float(claimed.ravel()[pixels].mean()) if len(pixels) else 1.0


def _found_already(pixels: np.ndarray, claimed: np.ndarray) -> bool:
    """Are these pixels mostly inside the silhouettes of the parts accepted so far?"""
    return _share_claimed(pixels, claimed) >= CLAIMED_SHARE


def _silhouette_mask(rendering: verify.Rendering, shape: tuple[int, int], grow_px: int) -> np.ndarray:
    """(H, W) bool: the rendered model's silhouette grown by grow_px pixels."""
    out = np.zeros(shape, dtype=bool)
    hit = np.pad(np.isfinite(rendering.depth), grow_px)
    if not hit.any():
        return out
    if grow_px > 0:
        hit = ndimage.binary_dilation(hit, iterations=grow_px)
    u0, v0 = rendering.u0 - grow_px, rendering.v0 - grow_px
    h, w = shape
    a0, b0 = max(v0, 0), max(u0, 0)
    a1, b1 = min(v0 + hit.shape[0], h), min(u0 + hit.shape[1], w)
    if a1 > a0 and b1 > b0:
        out[a0:a1, b0:b1] = hit[a0 - v0 : a1 - v0, b0 - u0 : b1 - u0]
    return out


def _unclaimed_pieces(pixels: np.ndarray, claimed: np.ndarray, min_pixels: int) -> list[np.ndarray]:
    """Connected pieces (largest first) of the pixels no accepted part explains."""
    rest = pixels[~claimed.ravel()[pixels]]
    if len(rest) < min_pixels:
        return []
    pieces = preprocess.split_touching(rest, claimed.shape, 0, min_pixels)
    return [p for p in pieces if len(p) >= min_pixels]


def _cut_pieces(pixels: np.ndarray, shape: tuple[int, int], min_pixels: int, depth_from: int) -> tuple[list[np.ndarray], int]:
    """Touching parts in one segment: the first erosion depth (from SPLIT_ERODE_PX[depth_from] on)
    that cuts it into several pieces, and the index of the next depth to try on those pieces."""
    for k in range(depth_from, len(SPLIT_ERODE_PX)):
        pieces = preprocess.split_touching(pixels, shape, SPLIT_ERODE_PX[k], min_pixels)
        if len(pieces) > 1:
            return pieces, k + 1
    return [], len(SPLIT_ERODE_PX)


def _labels_near(pixels: np.ndarray, labels: np.ndarray, reach_px: int) -> set[int]:
    """Other segment labels within reach_px of these pixels."""
    window, own, grown = _surroundings(pixels, labels.shape, reach_px)
    return {int(k) for k in np.unique(labels[window][grown & ~own]) if k != 0}


def _foreground_labels(segments: Sequence[SceneSegment], shape: tuple[int, int]) -> np.ndarray:
    """(H, W) int image: segment index + 1 on each segment's foreground, 0 elsewhere (later,
    smaller pieces win overlaps)."""
    labels = np.zeros(shape, dtype=np.int32)
    for segment in segments:
        labels.ravel()[segment.pixels] = segment.index + 1
    return labels


def _others(labels: np.ndarray, segment: SceneSegment) -> np.ndarray:
    """(H, W) bool: the foreground of every segment but this one (where its outline cannot show)."""
    return (labels != 0) & (labels != segment.index + 1)


@dataclass
class _Work:
    segment: SceneSegment
    cut_depth: int = 0  # next SPLIT_ERODE_PX index to try when it is rejected
    carved: bool = False  # a piece carved by a near miss's silhouette is not carved again
    claimed_px: int = 0  # of its pixels, those accepted parts claimed when it was made
    deferred: bool = False  # matched again after the rest of the frame: it held a fragment of its part
    ransac_only: bool = False  # rejected otherwise: RANSAC's hypotheses, the last resort


def _smear_frame(depth, camera, T_base_camera, seg: SceneSegmentation) -> smear.Frame | None:
    """The frame for perception.smear, or None when its sensor does not smear tall steps enough."""
    noise = seg.noise
    if not smear.applies(noise.edge_band_px, noise.depth_mm > NOISY_SENSOR_MM):
        return None
    return smear.Frame(depth, camera, T_base_camera, seg.plane, noise.depth_mm, noise.edge_band_px)


class _FrameMatcher:
    """Matches the segments of one frame, and what it learns from them.

    Clusters are not parts: touching parts merge into one, a tall part's top can come apart from
    its base (the wall between hides the belt). So, per segment, best first:
    - accepted: the part claims its silhouette; what of the segment it leaves is matched again;
      unless the segment holds less than FRAGMENT_SHARE of what is seen of the part: then it is
      matched again after the rest of the frame, and accepted then (unless claimed by then);
    - rejected, and claimed TRIM_SHARE or more by parts found since: matched again without them;
    - rejected: it is cut in the image at ever deeper erosions, and the pieces are matched; a
      segment that does not cut is tried joined with a nearby fragment (on a sensor that smears
      tall steps, the union through the smear too), then carved by the
      silhouette of its best pose if that pose explains most of it; on a sensor that smears
      tall steps it is then fitted through the smear (perception.smear, from its best poses or
      perception.sweep's, which are first refined and verified as the normal path's are), and
      carved at that fit if the fit sees through nowhere; last, it is refined from the yaw
      search's placements moved to their best xy (_match_recentred);
    - mostly claimed by an accepted part: a fragment of it, dropped.
    """

    def __init__(self, seg, depth, camera, T_base_camera, models, params, timings, ahead=None):
        self.seg, self.camera, self.T_base_camera = seg, camera, T_base_camera
        self.ahead: ahead_mod.AheadWorker | None = ahead
        # segments whose first match the second process may have made (with the labels then)
        self.offered: dict[int, tuple[SceneSegment, np.ndarray]] = {}
        self.first_ahead: dict[int, tuple[SceneSegment, np.ndarray]] = {}  # ... and made
        self.depth = np.asarray(depth, dtype=np.float64)
        self.models, self.params, self.timings = models, params, timings
        self.labels = _foreground_labels(seg.segments, self.depth.shape)
        self.claimed = np.zeros(self.depth.shape, dtype=bool)
        self.reach_px = seg.noise.edge_band_px + CLAIM_MARGIN_PX
        self.tolerance_mm = frame_limits(params, seg.noise).tolerance_mm
        self.later: list[_Work] = []
        self.by_label = {s.index + 1: s for s in seg.segments}
        self.next_index = len(seg.segments)
        self.derived = 0
        self.joined: set[frozenset[int]] = set()
        self.accepted: list[tuple[SceneSegment, Candidate, dict]] = []
        self.rejected: list[tuple[SceneSegment, list[Candidate], dict]] = []
        # segments rejected by everything but RANSAC, which runs on them once the queue is empty
        self.ransac_later: list[_Work] = []
        # in the second process: what its task read of the other segments' foreground
        self.reads: ahead_mod.Reads | None = None

    def run(self) -> None:
        self._offer_first_matches()
        try:
            queue = [_Work(s) for s in self.seg.segments]
            while queue:
                work = queue.pop(0)
                if _found_already(work.segment.pixels, self.claimed):
                    continue  # a fragment of a part already found (a flange seen apart from its base)
                queue[0:0] = self._match(work)
                if not queue:
                    queue, self.later = self.later, []
                if not queue:
                    queue, self.ransac_later = self._last_resorts(), []
        finally:
            if self.ahead is not None:
                self.ahead.end_frame()
        self.rejected = [r for r in self.rejected if not _found_already(r[0].pixels, self.claimed)]
        self._polish_accepted()

    def _first_ransac(self) -> str:
        return RANSAC_LATER if self.params.coarse_strategy == "auto" else RANSAC_FALLBACK

    def _offer_first_matches(self) -> None:
        """The frame for the second process (perception.ahead), and its clusters' first matches."""
        if self.ahead is None:
            return
        self.ahead.begin_frame((self.seg, self.depth, self.camera, self.T_base_camera, self.params,
                                self._first_ransac()))
        self._offer(self.seg.segments)

    def _offer(self, segments: Sequence[SceneSegment], cut_depth: int = 0) -> None:
        """Let the second process match these queued segments from the last one back, while this
        one works from the first: a segment's first match, and its fit through the smear where
        that match rejects it, depend only on the frame and on where the other segments are
        (_ahead_first_match). One segment alone it could not match before this one does.
        cut_depth: their works' (_Work.cut_depth)."""
        if self.ahead is None or len(segments) < 2:
            return
        labels = self.labels.copy()
        for s in segments:
            self.offered[s.index] = (s, labels)
        self.ahead.offer(_ahead_first_match, [s.index for s in reversed(segments)], (list(segments), labels, cut_depth))

    def _from_ahead(self, task: int, segment: SceneSegment, labels: np.ndarray):
        """The second process's result of `task` on a segment offered with `labels`, or None. It
        stands only where every other segment's foreground is what it was then (`blocked`, in
        match_segment) in the box of it the task read: a piece cut since from a segment that
        overlapped this one would be new outline where this one's cannot show."""
        out = self.ahead.take(task)
        if out is None:
            return None
        result, timings, box = out
        if not ahead_mod.same_inside(box, _others(self.labels, segment), _others(labels, segment)):
            return None
        for k, v in timings.items():
            if k in self.timings:
                self.timings[k] += v
        return result

    def _first_match(self, segment: SceneSegment, ransac: str):
        """_match_segment(segment, ransac=ransac), from the second process where it did it."""
        offered = self.offered.pop(segment.index, None)
        if offered is not None and offered[0] is segment:
            out = self._from_ahead(segment.index, segment, offered[1])
            if out is not None:
                self.first_ahead[segment.index] = offered
                return out
        return self._match_segment(segment, ransac=ransac)

    def _first_smeared(self, segment: SceneSegment, cands: list[Candidate]) -> Candidate | None:
        """_match_smeared(segment, cands) after the first match: from the second process where
        that match was its own (so `cands` are the ones it fitted from)."""
        offered = self.first_ahead.pop(segment.index, None)
        if offered is not None and offered[0] is segment:
            out = self._from_ahead(ahead_mod.FOLLOW_UP + segment.index, segment, offered[1])
            if out is not None:
                return out[0]
        return self._match_smeared(segment, cands)

    def _polish_accepted(self) -> None:
        """On a sensor that smears tall steps, every part the normal path accepted is fitted once
        more through the smear (smear.polish). The polished pose replaces the normal fit's where
        the prediction explains the part (smear.judge) and lies within POLISH_AGREE of it; farther
        than that the outline and the smeared heights disagree about where the part is, and it is
        rejected (a re-scan), since either may be the wrong one."""
        frame = _smear_frame(self.depth, self.camera, self.T_base_camera, self.seg)
        if frame is None:
            return
        t = time.perf_counter()
        kept = []
        for segment, best, ms in self.accepted:
            polished = best if best.source == smear.SOURCE else self._polished(segment, best, frame)
            if polished.verdict.accepted:
                kept.append((segment, polished, ms))
            else:
                self.rejected.append((segment, [polished], ms))
        self.accepted = kept
        self.timings["polish"] += (time.perf_counter() - t) * 1e3

    def _polished(self, segment: SceneSegment, best: Candidate, frame: smear.Frame) -> Candidate:
        blocked = _others(self.labels, segment)
        f = smear.polish(best.model, best.T_base_part, frame, blocked)
        if f is None or smear.judge(f.scores, frame.noise_mm):
            return best  # not a part the smear judges, or one its prediction does not explain
        # the part's centroid, not its origin: a CAD file may put the origin anywhere
        centroid = best.model.points.mean(axis=0)[None]
        shift_mm = float(np.linalg.norm(transform_points(f.T_base_part, centroid)
                                        - transform_points(best.T_base_part, centroid)))
        turn_deg = float(np.degrees(rotation_angle(best.T_base_part[:3, :3].T @ f.T_base_part[:3, :3])))
        scores = {**best.verdict.scores, "polish_shift_mm": shift_mm, "polish_turn_deg": turn_deg,
                  "smear_inlier_ratio": f.scores["smear_inlier_ratio"]}
        if shift_mm > POLISH_AGREE_MM or turn_deg > POLISH_AGREE_DEG:
            reason = (f"outline and smeared heights disagree: the fit through the smear moved the part "
                      f"{shift_mm:.2f} mm and {turn_deg:.2f} deg (at most {POLISH_AGREE_MM} mm and "
                      f"{POLISH_AGREE_DEG} deg)")
            return replace(best, verdict=replace(best.verdict, accepted=False, reason=reason, scores=scores))
        if f.scores["smear_inlier_ratio"] < POLISH_MIN_INLIER_RATIO:
            return best  # the prediction explains the part too poorly to move it
        if smear.evidence(best.model, f.T_base_part, best.T_base_part, frame, blocked, f.sigma_px).nats < POLISH_MIN_NATS:
            return best  # the returns favour the pose the polish started from
        return replace(best, T_base_part=f.T_base_part, verdict=replace(best.verdict, scores=scores))

    def _last_resorts(self) -> list[_Work]:
        """RANSAC's work on the segments rejected by everything else, but for those parts found
        since claim TRIM_SHARE or more of (the pieces of them left over were matched on their own)."""
        return [replace(w, ransac_only=True) for w in self.ransac_later
                if self._claimed_px(w.segment.pixels) - w.claimed_px < TRIM_SHARE * len(w.segment.pixels)]

    def _match_by_ransac(self, work: _Work) -> list[_Work]:
        best, cands, ms = self._match_segment(work.segment, ransac=RANSAC_ONLY)
        for segment, rejected_cands, _ in self.rejected:
            if segment is work.segment:
                rejected_cands.extend(cands)  # its rejection lists every candidate it had
        if best is None:
            return []
        self.rejected = [r for r in self.rejected if r[0] is not work.segment]
        return self._accept_or_wait(work, best, ms)

    def _match(self, work: _Work) -> list[_Work]:
        """Match one segment; returns the work it gives rise to.

        A queued segment tries RANSAC's hypotheses last (_last_resorts): most segments the yaw
        search's do not resolve are several parts, or a part and a distractor, which the cuts,
        joins and carves below resolve, and RANSAC, which registers a segment onto one model,
        found nothing on them. Tried first (as match_segment's fallback) it took 8-23 % of a
        cluttered frame."""
        if work.ransac_only:
            return self._match_by_ransac(work)
        segment = work.segment
        later = self._first_ransac()
        best, cands, ms = self._first_match(segment, later)
        if best is not None:
            return self._accept_or_wait(work, best, ms)
        trimmed = self._trimmed(work)
        if trimmed is not None:
            return trimmed
        if "oversize_mm" not in ms:
            pieces, next_depth = _cut_pieces(segment.pixels, self.depth.shape, self.params.min_cluster_points,
                                             work.cut_depth)
            built = self._build(pieces, segment.pixels)
            if built:  # the pieces stand for the segment: no rejection for it
                return self._works(built, next_depth)
            rest = self._join(segment)
            if rest is not None:
                return rest
            if not work.carved:
                rest = self._carve_by_best(segment, cands)
                if rest is not None:
                    return rest
            smeared = self._first_smeared(segment, cands)
            if smeared is not None:
                cands = [*cands, smeared]
                if smeared.verdict.accepted:
                    return self._accept_rest(segment, smeared, ms, segment.pixels)
                if not work.carved:
                    rest = self._carve_by_smeared(segment, smeared, ms)
                    if rest is not None:
                        return rest
            recentred = self._match_recentred(segment)
            if recentred is not None:
                return self._accept_or_wait(work, recentred, ms)
        self.rejected.append((segment, cands, ms))
        if (later == RANSAC_LATER and ransac_applies(self.params, self.seg.noise) and "oversize_mm" not in ms
                and "unexplained_f1" not in ms):
            self.ransac_later.append(work)
        return []

    def _accept_or_wait(self, work: _Work, found: Candidate, ms: dict) -> list[_Work]:
        """Accept the part found on the work's segment (the work of what it leaves), or, the first
        time its segment holds too little of it, put the work off until the queue is empty."""
        # a part that would wait is refitted with its fragments first: the rest of it is most often
        # in them (the segmentation cut it in several), and it does not wait for each of them to
        # fail alone (time of flight, seed 2, scene 3: an L bracket in 8 segments, 5 s of a 7 s frame)
        waits = not work.deferred and self._seen_mostly_elsewhere(work.segment, found)
        whole = self._with_its_fragments(work.segment, found, holding_most=waits)
        if whole is None and waits:
            self.later.append(replace(work, deferred=True))
            return []
        if whole is not None:
            segment, refitted, refit_ms = whole
            return self._accept_rest(segment, refitted, refit_ms, segment.pixels)
        return self._accept_rest(work.segment, found, ms, work.segment.pixels)

    def _with_its_fragments(self, segment: SceneSegment, found: Candidate, holding_most: bool = False
                            ) -> tuple[SceneSegment, Candidate, dict] | None:
        """The part found on a segment that holds only some of it, fitted again from its pose on
        that segment together with the other unclaimed segments its silhouette holds most of
        (FRAGMENT_INSIDE_SHARE: pieces of the same part) where they add FRAGMENTS_MIN_ADDED of the
        union or more, and accepted there; or None (no such fragments, or not accepted on the
        union: then the pose found stands, as before).

        A fragment's outline is blocked for the segment beside it (where its own outline cannot
        show), so a fit on one piece has only that piece's outline: structured light clutter,
        seed 2, cut two Z brackets in two, and on one piece each was accepted 1.1 and 1.3 mm
        along its web, every criterion passed (outline error 0.20-0.32 mm, coverage 0.92-0.96).
        Refitted on both pieces from there, each came to the truth.

        holding_most: only where the union then holds FRAGMENT_SHARE or more of what is seen of
        the part refitted (_seen_mostly_elsewhere)."""
        rendering = found.verdict.rendering
        if rendering is None:
            return None
        inside = _silhouette_mask(rendering, self.claimed.shape, 0).ravel()
        fragments = []
        for label in np.unique(self.labels.ravel()[np.flatnonzero(inside)]):
            other = self.by_label.get(int(label))
            if other is None or other is segment or _found_already(other.pixels, self.claimed):
                continue
            if inside[other.pixels].mean() >= FRAGMENT_INSIDE_SHARE:
                fragments.append(other)
        if not fragments:
            return None
        union = np.unique(np.concatenate([segment.pixels, *(f.pixels for f in fragments)]))
        union = union[~self.claimed.ravel()[union]]
        if np.isin(union, segment.pixels, assume_unique=True).mean() > 1.0 - FRAGMENTS_MIN_ADDED:
            return None
        saved = self.labels.ravel()[union].copy()
        built = self._build([union], union)
        if built:
            start = coarse.Hypothesis(found.T_base_part, found.quality, found.source)
            refitted, _, refit_ms = self._match_segment(built[0], [(found.model, start)])
            if refitted is not None and not (holding_most and self._seen_mostly_elsewhere(built[0], refitted)):
                return built[0], refitted, refit_ms
        self.labels.ravel()[union] = saved
        return None

    def _seen_mostly_elsewhere(self, segment: SceneSegment, found: Candidate) -> bool:
        """Is less than FRAGMENT_SHARE of what the camera sees of the part found in its segment?
        Seen: pixels of its rendering within the depth tolerance of the observed depth, and not
        claimed by a part found already. (Stereo clutter: a bracket's 775-pixel end, left over
        beside its neighbour, was matched before the segment holding the other 5651 pixels it was
        seen at, and accepted 0.76 mm and 2.1 deg off.)"""
        rendering = found.verdict.rendering
        if rendering is None:
            return False
        v, u = np.nonzero(_silhouette_mask(rendering, self.depth.shape, 0))
        seen = np.abs(self.depth[v, u] - rendering.depth[v - rendering.v0, u - rendering.u0]) < self.tolerance_mm
        flat = v * self.depth.shape[1] + u
        seen &= ~self.claimed.ravel()[flat]
        own = np.zeros(self.depth.size, dtype=bool)
        own[segment.pixels] = True
        return np.count_nonzero(seen & own[flat]) < FRAGMENT_SHARE * np.count_nonzero(seen)

    def _claimed_px(self, pixels: np.ndarray) -> int:
        return int(np.count_nonzero(self.claimed.ravel()[pixels]))

    def _works(self, segments: list[SceneSegment], cut_depth: int = 0, carved: bool = False) -> list[_Work]:
        self._offer(segments, cut_depth)
        return [_Work(s, cut_depth, carved, self._claimed_px(s.pixels)) for s in segments]

    def _trimmed(self, work: _Work) -> list[_Work] | None:
        """A rejected segment that parts accepted since it was made claim TRIM_SHARE or more of:
        the work of its unclaimed pieces, or None. A cut leaves a part's end in its neighbour's
        piece, and once the part is found there that end only pulls the neighbour's fit off."""
        pixels = work.segment.pixels
        # a piece's foreground is what segment_image makes of its pixels, claimed ones among them
        # at times (a time-of-flight piece trimmed again and again grew back the same 109 pixels)
        if self._claimed_px(pixels) - work.claimed_px < TRIM_SHARE * len(pixels):
            return None
        t = time.perf_counter()
        rest = _unclaimed_pieces(pixels, self.claimed, self.params.min_cluster_points)
        self.timings["claim"] += (time.perf_counter() - t) * 1e3
        return self._works(self._build(rest, pixels), work.cut_depth, work.carved)

    def _match_recentred(self, segment: SceneSegment) -> Candidate | None:
        """The part found from the yaw search's placements moved to their best xy (coarse's
        recentre), or None: a segment that holds only part of its part puts the centroids apart.
        A placement the recentring leaves where it was has been refined already. If none of them
        verifies, from the peaks of the yaw grid scored moved off the centroid too (coarse's
        off_centroid) that are new and explain the footprint well (OFF_CENTROID_MIN_F1). Tried
        first, they lost an L bracket in stereo clutter that the centred peaks had found."""
        placed = self._recentred_placements(segment, off_centroid=False)
        starts = _new_starts(placed, RECENTRED_MIN_F1, [])
        best = self._match_segment(segment, starts)[0] if starts else None
        if best is not None or max((h.score for _, h in placed), default=0.0) < RECENTRED_MIN_F1:
            return best  # (below it, see OFF_CENTROID_MIN_F1)
        more = _new_starts(self._recentred_placements(segment, off_centroid=True), OFF_CENTROID_MIN_F1, starts)
        return self._match_segment(segment, more)[0] if more else None

    def _recentred_placements(self, segment: SceneSegment, off_centroid: bool) -> list[tuple[PartModel, coarse.Hypothesis]]:
        t = time.perf_counter()
        placed = [(m, h) for m in self.models
                  for h in coarse.yaw_hypotheses(segment.points, m, self.seg.plane, self.params.yaw_step_deg,
                                                 self.params.yaw_hypotheses, recentre=True, off_centroid=off_centroid)]
        self.timings["coarse"] += (time.perf_counter() - t) * 1e3
        return placed

    def _match_smeared(self, segment: SceneSegment, cands: list[Candidate]) -> Candidate | None:
        """On a sensor that smears tall steps, a segment rejected by the normal path is fitted and
        judged by predicting the smear (perception.smear): from its best poses, then, if none
        passes, from placements swept over the smeared heights (perception.sweep; in clutter the
        segment may mix a part's strips with a neighbour's, or hold half of them, and no start
        of the normal path is near it). Not when the normal path found a near-symmetric twin
        that explains it as well: the smear makes the feature that tells them apart harder to
        see, not easier."""
        frame = _smear_frame(self.depth, self.camera, self.T_base_camera, self.seg)
        if frame is None or any(c.verdict.reason.startswith(AMBIGUOUS) for c in cands):
            return None
        blocked = self._blocked(segment)
        t = time.perf_counter()
        ranked = sorted(cands, key=lambda c: -c.quality)
        out = smear.match([(c.model, c.T_base_part) for c in ranked], frame, blocked, segment.pixels)
        self.timings["smear"] += (time.perf_counter() - t) * 1e3
        if out is None or not out.verdict.accepted:
            t = time.perf_counter()
            placed = sweep.worth_fitting(sweep.placements(self.models, self.depth, self.camera, self.T_base_camera,
                                                          self.seg.plane, segment.pixels,
                                                          smear.first_sigma_px(frame.edge_band_px)))
            self.timings["sweep"] += (time.perf_counter() - t) * 1e3
            sharp = self._match_placed(segment, placed)
            if sharp is not None:
                return sharp
            t = time.perf_counter()
            swept = smear.match([(p.model, p.T_base_part) for p in placed], frame, blocked, segment.pixels)
            # of two that fail, the one that explains more is the one to carve at (a part and a
            # distractor's top in one segment: from the normal path's starts the fit saw through the
            # distractor, 0.32 of the returns explained; from the sweep's it did not, 0.45, and
            # carved there the part was found)
            if swept is not None and (out is None or swept.verdict.accepted or _explains_more(swept, out)):
                out = swept
            self.timings["sweep"] += (time.perf_counter() - t) * 1e3
        if out is None:
            return None
        return Candidate(out.model, out.T_base_part, out.verdict, smear.SOURCE)

    def _match_placed(self, segment: SceneSegment, placed: list[sweep.Placement]) -> Candidate | None:
        """The part found by the normal fit and verification from the sweep's placements, or None.

        Where the part shows more than thin strips, a placement is a start for the normal path
        too: in a segment of two touching brackets, each tilted on the hull face across its
        flanges, the yaw search centres both on the pair, and the smeared fit counts the other's
        returns against either (0.18 explained); from the sweep's placement the normal fit came
        within 0.3 mm."""
        if not placed:
            return None
        best, _, _ = self._match_segment(segment, [(p.model, coarse.Hypothesis(p.T_base_part, -p.mse, sweep.SOURCE))
                                                   for p in placed])
        return best

    def _match_segment(self, segment: SceneSegment, starts=None, ransac: str = RANSAC_FALLBACK):
        """match_segment on this frame. The pieces and unions tried on the way (carves, joins) have
        RANSAC as their fallback: they are not queued, so they have no last resort, and a bracket
        of two fragments in stereo clutter (seed 2, scene 27) was found only through RANSAC's
        hypotheses on their union."""
        best, cands, ms = match_segment(
            segment, self.depth, self.camera, self.T_base_camera, self.models, self.params, self.seg.plane,
            self.seg.noise, self._blocked(segment), starts, ransac,
        )
        for k, v in ms.items():
            if k in self.timings:
                self.timings[k] += v
        return best, cands, ms

    def _blocked(self, segment: SceneSegment):
        """The other segments' foreground, where this one's outline cannot show; watched by
        self.reads in the second process."""
        blocked = _others(self.labels, segment)
        return blocked if self.reads is None else self.reads.watch(blocked)

    def _accept(self, segment: SceneSegment, best: Candidate, ms: dict) -> None:
        self.claimed |= _silhouette_mask(best.verdict.rendering, self.claimed.shape, self.reach_px)
        self.accepted.append((segment, best, ms))

    def _accept_rest(self, segment: SceneSegment, best: Candidate, ms: dict, pixels: np.ndarray) -> list[_Work]:
        """Accept the part, and the work of the pieces of `pixels` it leaves unclaimed."""
        t = time.perf_counter()
        self._accept(segment, best, ms)
        rest = _unclaimed_pieces(pixels, self.claimed, self.params.min_cluster_points)
        self.timings["claim"] += (time.perf_counter() - t) * 1e3
        return self._works(self._build(rest, pixels))

    def _build(self, pieces: list[np.ndarray], whole: np.ndarray) -> list[SceneSegment]:
        """Segments for pieces of `whole` (the rest of it is where their outline cannot show)."""
        t = time.perf_counter()
        built = []
        for piece in pieces:
            if self.derived >= MAX_DERIVED_PIECES:
                break
            others = np.setdiff1d(whole, piece, assume_unique=True)
            b = build_segment(self.next_index, piece, others if len(others) else None, len(piece), self.depth,
                              self.camera, self.T_base_camera, self.seg.plane, self.params, self.seg.noise.depth_mm)
            self.derived += 1
            if b is None:
                continue
            self.labels.ravel()[piece] = self.next_index + 1
            self.by_label[self.next_index + 1] = b[0]
            self.next_index += 1
            built.append(b[0])
        self.timings["segment"] += (time.perf_counter() - t) * 1e3
        return built

    def _join(self, segment: SceneSegment) -> list[_Work] | None:
        """A rejected segment joined with a nearby unclaimed fragment: accepted together?

        Returns None if not, else the work of what the part leaves of the union (a distractor
        touching one fragment: in stereo clutter a bracket on its back came apart into its flange
        and its base, and the base's segment had a distractor's top in it)."""
        near = _labels_near(segment.pixels, self.labels, JOIN_REACH_PX)
        # only fragments that failed alone: a segment that may be a part by itself is left to be one
        rejected = {r[0].index + 1 for r in self.rejected}
        candidates = [self.by_label[k] for k in near if k in rejected and k != segment.index + 1]
        candidates = [c for c in candidates if not _found_already(c.pixels, self.claimed)]
        for other in sorted(candidates, key=lambda c: len(c.pixels))[:JOIN_TRIES]:
            key = frozenset((segment.index, other.index))
            if key in self.joined or self.derived >= MAX_DERIVED_PIECES:
                continue
            self.joined.add(key)
            union = self._unclaimed_union(segment, other)
            saved = self.labels.ravel()[union].copy()
            built = self._build([union], union)
            if not built:
                continue
            best, cands, ms = self._match_segment(built[0])
            if best is None:
                # a tall part in two fragments neither of which the sweep places it on (time of
                # flight: a bracket standing on its flange, its 80 mm top apart from its 10 mm base)
                smeared = self._match_smeared(built[0], cands)
                best = smeared if smeared is not None and smeared.verdict.accepted else None
            if best is not None and (best.verdict.scores["fitness"] >= JOIN_MIN_FITNESS
                                     or self._explains_both(best, segment, other)):
                return self._accept_rest(built[0], best, ms, union)
            self.labels.ravel()[union] = saved  # not one part: the two stay what they were
        return None

    def _unclaimed_union(self, a: SceneSegment, b: SceneSegment) -> np.ndarray:
        """The pixels of two fragments that no part found claims. A fragment's foreground may
        hold the edge of a part found beside it: in stereo clutter 140 pixels of a blank put a
        bracket's two joined fragments 1.3 x beyond the largest model, and the union was never
        matched."""
        union = np.union1d(a.pixels, b.pixels)
        return union[~self.claimed.ravel()[union]]

    def _carve_by_best(self, segment: SceneSegment, cands: list[Candidate]) -> list[_Work] | None:
        """A rejected segment whose best pose explains most of it, but not all: a touching part's
        pixels the cuts could not separate pull the fit off (in stereo clutter a tipped bracket
        4.5 mm along, next to a bracket on its side). The pixels inside that pose's silhouette and
        those outside are matched again as segments of their own. Kept only if a part is accepted
        in one of them (else the segment is rejected as it was, once); returns None then, or the
        work of what that part leaves of the segment."""
        near = [c for c in cands if c.verdict.rendering is not None
                and c.verdict.scores.get("fitness", 0.0) >= CARVE_MIN_FITNESS
                and c.verdict.scores.get("inlier_ratio", 0.0) >= CARVE_MIN_INLIERS]
        if not near:
            return None
        best = max(near, key=lambda c: c.quality)
        # holes filled: what the pose sees through its holes is not a neighbour (a box the size of
        # a blank, carved by the blank's silhouette, became a blank without its hole outlines)
        mask = ndimage.binary_fill_holes(_silhouette_mask(best.verdict.rendering, self.claimed.shape, self.reach_px))
        inside = mask.ravel()[segment.pixels]
        min_pixels = self.params.min_cluster_points
        if (~inside).sum() < min_pixels or inside.sum() < min_pixels:
            return None  # the pose covers the segment (carving would change nothing), or misses it
        saved = self.labels.ravel()[segment.pixels].copy()
        # the part inside first; if it is still pulled off, the neighbour outside may be a part
        # whose claim takes its last pixels from the inside piece
        for piece, other in ((inside, ~inside), (~inside, inside)):
            built = self._build([segment.pixels[piece]], segment.pixels)
            found, _, ms = self._match_segment(built[0]) if built else (None, [], {})
            if found is not None:
                self._accept(built[0], found, ms)
                rest = segment.pixels[other & ~self.claimed.ravel()[segment.pixels]]
                if len(rest) < min_pixels:
                    return []
                return self._works(self._build([rest], segment.pixels), len(SPLIT_ERODE_PX), carved=True)
        self.labels.ravel()[segment.pixels] = saved
        return None

    def _carve_by_smeared(self, segment: SceneSegment, smeared: Candidate, ms: dict) -> list[_Work] | None:
        """A smeared fit that sees through nowhere but leaves returns of its segment unexplained:
        the segment may hold a neighbour's top beside the part (time-of-flight clutter: a
        bracket's strip segmented together with a distractor's). The pixels within the fit's
        silhouette, grown by the claim margin, are judged again through the smear as a segment
        of their own, the rest as another segment (whose smear the fit leaves out, as any other
        segment's, where the model does not lie: grown by the smear's reach instead, the piece
        kept the touching distractor's edge, and a true pose explained 0.88 of it). Kept only
        if the part is accepted there and explains most of its piece; returns None otherwise,
        else the work of what it leaves of the segment.

        The piece is the fit's own silhouette, so the smeared judgement alone can pass on it
        where there is no part: a fit on a distractor's top passed it (0.94 of the returns
        explained) while explaining 0.18 of the piece's pixels. Nor is a piece that a part
        already found mostly claims carved (that part was found a second time, 2.6 mm off)."""
        scores = smeared.verdict.scores
        if smeared.verdict.rendering is None or scores.get("smear_see_through", 1.0) > smear.MAX_SEE_THROUGH:
            return None
        inside = _silhouette_mask(smeared.verdict.rendering, self.claimed.shape, self.reach_px).ravel()[segment.pixels]
        min_pixels = self.params.min_cluster_points
        if (~inside).sum() < min_pixels or inside.sum() < min_pixels:
            return None  # nothing beyond the part's reach to leave out, or the part misses it
        if _found_already(segment.pixels[inside], self.claimed):
            return None  # the fit lies on a part already found: the piece is a fragment of it
        saved = self.labels.ravel()[segment.pixels].copy()
        built = self._build([segment.pixels[inside]], segment.pixels)
        found = self._match_smeared(built[0], [smeared]) if built else None
        if found is None or not found.verdict.accepted or not _explains_its_piece(found):
            self.labels.ravel()[segment.pixels] = saved
            return None
        self._accept(built[0], found, ms)
        rest = segment.pixels[~inside & ~self.claimed.ravel()[segment.pixels]]
        if len(rest) < min_pixels:
            return []
        return self._works(self._build([rest], segment.pixels), len(SPLIT_ERODE_PX), carved=True)

    def _explains_both(self, best: Candidate, a: SceneSegment, b: SceneSegment) -> bool:
        """Are both fragments mostly this part? A pose that verifies on the union while one of
        them lies outside it has not joined anything."""
        mask = _silhouette_mask(best.verdict.rendering, self.claimed.shape, self.reach_px)
        return all(_share_claimed(s.pixels, mask) >= JOIN_MIN_SHARE for s in (a, b))


def _new_starts(placed, min_f1: float, tried) -> list[tuple[PartModel, coarse.Hypothesis]]:
    """The recentred placements scoring min_f1 or more and not the same pose as one tried, best
    first."""
    starts = [(m, h) for m, h in placed if h.source == coarse.RECENTRED and h.score >= min_f1
              and not any(m is m2 and coarse.same_pose(h.T_base_part, h2.T_base_part, m.symmetry_group,
                                                       SAME_POSE_MM, SAME_POSE_DEG) for m2, h2 in tried)]
    return sorted(starts, key=lambda mh: -mh[1].score)


MATCH_STAGES = ("features", "coarse", "fine", "verify", "disambiguate", "claim", "smear", "sweep", "polish")


def _ahead_first_match(index, models, seg, depth, camera, T_base_camera, params, ransac, segments, labels, cut_depth):
    """Task `index` of perception.ahead's second process: the first match of the queued segment
    `index` (one of `segments`, offered with the frame's `labels` then and their works'
    `cut_depth`), as the frame matcher makes it, with its stage times and the box of the other
    segments' foreground it read (perception.ahead.Reads). Where that match rejects
    the segment on a sensor that smears tall steps and the segment does not cut into pieces, the
    follow-up task is fitting it through the smear (_ahead_smeared_match), which the matcher does
    next unless the segment joins or carves. (A segment that cuts is matched as its pieces: its
    smeared fit had kept the worker from them.)"""
    segment = next(s for s in segments if s.index == index)
    matcher = _ahead_matcher(seg, depth, camera, T_base_camera, models, params, labels)
    best, cands, ms = matcher._match_segment(segment, ransac=ransac)
    follow_up = None
    if (best is None and "oversize_mm" not in ms and _smear_frame(depth, camera, T_base_camera, seg) is not None
            and not _cut_pieces(segment.pixels, depth.shape, params.min_cluster_points, cut_depth)[0]):
        follow_up = (ahead_mod.FOLLOW_UP + index, _ahead_smeared_match, (segment, labels, cands))
    return ((best, cands, ms), ms, matcher.reads.box), follow_up


def _ahead_smeared_match(task, models, seg, depth, camera, T_base_camera, params, ransac, segment, labels, cands):
    """Follow-up task of _ahead_first_match: the segment fitted through the smear from its first
    match's candidates (_FrameMatcher._match_smeared), with its stage times and reads' box."""
    matcher = _ahead_matcher(seg, depth, camera, T_base_camera, models, params, labels)
    smeared = matcher._match_smeared(segment, cands)
    return ((smeared,), matcher.timings, matcher.reads.box), None


def _ahead_matcher(seg, depth, camera, T_base_camera, models, params, labels) -> _FrameMatcher:
    matcher = _FrameMatcher(seg, depth, camera, T_base_camera, models, params, _stage_times())
    matcher.labels = labels
    matcher.reads = ahead_mod.Reads()
    return matcher


def _stage_times() -> dict[str, float]:
    return dict.fromkeys(MATCH_STAGES, 0.0)


def prepare_models(models: Sequence[PartModel]) -> None:
    """Build what matching would otherwise build on first use: each model's raycasting scene and
    its carving footprints (~1 s for the two demo parts, which the first cluttered frame paid),
    and the compiled silhouette test, rasteriser, median filter, yaw lookup, the fit's robust scale
    and nearest-neighbour grid, the smeared fit's normal equations, and the footprint's hull
    candidates (numba: compiled once, then loaded from its cache). This is model preparation,
    timed apart from the frames."""
    preprocess.median_filter(np.zeros((4, 4)), 3)
    coarse.warm_up()
    fine.warm_up()
    smear.warm_up()
    hull_candidates(np.zeros((3, 2)))
    for model in models:
        mesh_scene(model)
        carve.prepare(model)
        fine.silhouette_edges(model, np.array([0.0, 0.0, 1000.0]))
        verify.render_model(model, pose(t=(0.0, 0.0, 1000.0)), Camera(64, 48, 50.0, 50.0, 32.0, 24.0))


def detect(
    points_camera: np.ndarray,
    depth: np.ndarray,
    camera: Camera,
    T_base_camera: np.ndarray,
    models: Sequence[PartModel],
    params: DetectParams,
    *,
    expected_plane: Plane | None = None,
    ahead: ahead_mod.AheadWorker | None = None,
    band_memory: EdgeBandMemory | None = None,
) -> DetectionResult:
    """Find every modelled part in one frame.

    points_camera: (N, 3) mm, camera frame, the valid returns of `depth` ((H, W) mm, NaN = none).
    expected_plane: the belt in the base frame from calibration; guards the RANSAC plane.
    ahead: a second process for these models (perception.ahead), which matches the frame's
    clusters ahead of this one: the same detections, sooner. Stage times then add up both
    processes' work; `total` is the wall time.
    band_memory: the camera's edge band from the frames before (EdgeBandMemory), for a frame that
    cannot measure its own; this frame's is added to it where it can.
    Detections come best first: the most completely seen part (highest inlier ratio, fitness)
    is the one to pick first.
    """
    t_start = time.perf_counter()
    largest = max((m.diameter for m in models), default=np.inf)
    seg = segment_scene(points_camera, depth, camera, T_base_camera, params, expected_plane, OVERSIZE_RATIO * largest,
                        models, None if band_memory is None else band_memory.band_px)
    if band_memory is not None and seg.noise.band_measured:
        band_memory.remember(seg.noise.edge_band_px)
    timings = {k: 0.0 for k in ("crop", "plane", "outliers", "voxel", "cluster", "segment", "noise")}
    timings.update(seg.timings_ms)
    timings.update(_stage_times())
    matcher = _FrameMatcher(seg, depth, camera, T_base_camera, models, params, timings, ahead)
    matcher.run()
    rejections = [_rejection(segment, cands, ms) for segment, cands, ms in matcher.rejected]
    T_camera_base = invert(T_base_camera)
    detections = [_detection(segment, best, ms, T_camera_base) for segment, best, ms in matcher.accepted]
    detections.sort(key=lambda d: -(d.scores["inlier_ratio"] * d.scores["fitness"] * (1 - d.scores["truncation"])))
    timings["total"] = (time.perf_counter() - t_start) * 1e3
    return DetectionResult(detections, rejections, timings)


def verify_known_pose(
    model: PartModel,
    T_base_part: np.ndarray,
    pixels: np.ndarray,
    seg: SceneSegmentation,
    depth: np.ndarray,
    camera: Camera,
    T_base_camera: np.ndarray,
    params: DetectParams,
) -> verify.Verdict:
    """Would a known pose (a ground truth) pass verification on the segment holding most of these
    pixels? For benchmarks: a part rejected although its true pose passes is the pipeline's miss;
    one whose true pose fails too is a part the data do not support (every thin face a mixed pixel).
    A true pose that passes is then told from its twins as a found pose is (_disambiguate: a
    near-symmetric part's, and the half turn on the belt where the camera sees it alike): the
    verdict's reason starts with AMBIGUOUS when a twin explains the data as well."""
    pixels = np.asarray(pixels)
    if not seg.segments or not len(pixels):
        return verify.Verdict(False, "no segment", {})
    segment = max(seg.segments, key=lambda s: int(np.isin(s.pixels, pixels).sum()))
    blocked = _others(_foreground_labels(seg.segments, depth.shape), segment)
    depth = np.asarray(depth, dtype=np.float64)
    verdict = _verify(model, T_base_part, T_base_camera, depth, camera, segment, params, seg.plane, seg.noise, blocked)
    frame = _smear_frame(depth, camera, T_base_camera, seg)
    if not verdict.accepted and frame is not None:
        # as detection does after the normal path: judged through the sensor's smear
        smeared = smear.known_pose(model, T_base_part, frame, blocked, segment.pixels)
        return verdict if smeared is None else smeared
    if not verdict.accepted:
        return verdict
    truth = Candidate(model, T_base_part, verdict, "truth")
    told, _ = _disambiguate(truth, segment, depth, camera, T_base_camera, params, seg.plane, seg.noise, blocked)
    if told.T_base_part is not T_base_part:
        return verify.Verdict(False, "a twin explains the data better than the true pose",
                              dict(told.verdict.scores))
    return told.verdict

