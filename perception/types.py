"""Perception's own value types: plain numbers and numpy arrays, never driver types.

Units: millimetres, seconds, radians. Poses are 4x4 float64 matrices named T_<to>_<from>.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

Generator = tuple[tuple[float, float, float], int]  # (unit axis through the part origin, order)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: z forward, x right, y down; pixel (u, v) has its centre at (u, v)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class ModelSpec:
    """What the controller knows about a part from its recipe."""

    name: str
    mesh_path: Path
    symmetry: tuple[Generator, ...] = ()
    model_points: int = 30000
    coarse_voxel_mm: float = 3.0
    fine_voxel_mm: float = 1.0
    min_inlier_ratio: float = 0.8
    max_free_space_violation: float = 0.03
    max_hidden_behind: float = 0.03
    min_normal_agreement: float = 0.9
    max_rmse_mm: float = 0.5
    min_fitness: float = 0.5


@dataclass(frozen=True, eq=False)
class PartModel:
    """A CAD model prepared for matching. Arrays are read-only views; share one PartModel freely."""

    spec: ModelSpec
    vertices: np.ndarray  # (V, 3) mesh, part frame
    triangles: np.ndarray  # (F, 3) int32
    points: np.ndarray  # (N, 3) fine surface samples (about fine_voxel_mm apart)
    normals: np.ndarray  # (N, 3) exact CAD face normals of `points`
    coarse_points: np.ndarray  # (M, 3) samples at coarse_voxel_mm, for features
    coarse_normals: np.ndarray  # (M, 3)
    coarse_fpfh: np.ndarray  # (M, 33) FPFH of the coarse samples
    edge_points: np.ndarray  # (E, 3) samples along sharp mesh edges (silhouette candidates)
    edge_dirs: np.ndarray  # (E, 3) unit edge direction
    edge_face_normals: np.ndarray  # (E, 2, 3) normals of the two faces meeting at the edge
    diameter: float  # largest distance between two vertices, mm
    symmetry_group: tuple[np.ndarray, ...]  # closure of the generators, 4x4, identity first
    stable_poses: tuple[np.ndarray, ...]  # T_rest_part: part resting on the plane z=0 of `rest`
    stable_probabilities: tuple[float, ...]
    rest_templates: tuple[np.ndarray, ...]  # per stable pose: top-view points in the rest frame
    mesh_hash: str
    source: str = "built"  # "built" or "cache"
    # derived objects that cannot live in the npz (the raycasting scene), owned by this model
    runtime: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.spec.name


@dataclass(frozen=True)
class DetectParams:
    roi_min: tuple[float, float, float]  # crop box in the base frame, mm
    roi_max: tuple[float, float, float]
    voxel_mm: float = 1.0  # block size of a segment's points (grouping uses cluster_distance_mm / 2)
    cluster_distance_mm: float = 3.0
    min_cluster_points: int = 200  # in voxel_mm voxels, i.e. 200 mm^2 of footprint seen
    seed: int = 0
    # tuning; the defaults suit the demo cell. The recipe's acceptance thresholds are in ModelSpec.
    plane_distance_mm: float = 1.5  # belt removal; also the smallest depth step taken as an edge
    plane_iterations: int = 400
    yaw_step_deg: float = 5.0
    yaw_hypotheses: int = 4  # per model, from the stable-pose yaw search
    ransac_hypotheses: int = 3  # per model, independent FPFH + RANSAC runs
    ransac_iterations: int = 30000
    # the RANSAC fallback runs only for models whose best top-view score (yaw F1) reaches this:
    # below it the model explains the segment's footprint so badly (a distractor, a fragment)
    # that RANSAC has never turned it into a verified pose, and the fallback costs ~0.3-1.5 s
    ransac_min_yaw_score: float = 0.25
    # a segment on which no model's yaw search reaches this F1 is rejected before any pose is
    # refined on it (detect.UNEXPLAINED); 0 matches every segment
    min_footprint_f1: float = 0.25
    # "auto": RANSAC only when no yaw hypothesis verifies; "all": both always; "ransac": RANSAC only
    coarse_strategy: Literal["auto", "all", "ransac"] = "auto"
    screen_ratio: float = 0.8  # skip models whose top-view score is below this share of the best
    early_accept_quality: float = 0.85  # stop trying a model's hypotheses after one this good
    depth_tolerance_mm: float = 1.5  # |observed - rendered| of a verification inlier (~3 sigma)
    max_truncation: float = 0.02  # share of the model silhouette allowed outside the image
    max_silhouette_error_mm: float = 0.5  # robust across-edge distance, outline to model
    min_silhouette_coverage: float = 0.8  # share of the model silhouette the camera saw as edges
    # a part rests on the belt: its lowest point within this of the fitted plane (inf: not checked)
    max_support_gap_mm: float = 0.5
    # the fit's own 1-sigma rotation uncertainty (from its normal matrix, ~5-10x optimistic as the
    # noise is correlated): a pose the data holds this loosely slid along a weak direction (on a
    # noisy sensor at most perception.detect.NOISY_ROTATION_SIGMA_DEG)
    max_rotation_sigma_deg: float = 0.15
    # and lies flat on one of its faces: tilt from the nearest (plus 0.3 deg per mm of noise)
    max_rest_tilt_deg: float = 0.5
    # the fine fit holds the rest facet's contact points on the belt with this 1-sigma (0: off)
    rest_prior_sigma_mm: float = 0.02
    # FPFH + RANSAC's hypotheses (coarse_strategy "auto") are left out of a frame whose depth noise
    # (1 sigma, as the frame shows it) is above this: FPFH describes the surface by its normals,
    # and at time of flight's 1.5 mm those are noise. Measured there: of 135 hypotheses in 16
    # cluttered frames (seed 2) 1 came within 10 mm and 10 deg of a part; left out, the benchmark's
    # 50 cluttered frames of each of seeds 0-2 found the same parts, and seed 1 took 321-330 ms a
    # part instead of 358-376 (p95 904-980 instead of 1094-1107). inf: always tried
    ransac_max_noise_mm: float = 1.0


@dataclass(frozen=True, eq=False)
class Plane:
    """n . x + d = 0 with |n| = 1 and n pointing towards the camera (the free side)."""

    normal: np.ndarray
    d: float

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.d


@dataclass(frozen=True, eq=False)
class EdgeObservations:
    """Where a segment ends in the depth image: points (base frame) halfway between the last pixel
    on the part and the first one off it, at the part's depth.

    steps: for each point, the vector from its pair's first pixel to the second (one pixel along a
    row or a column, at the point's depth). sharp: the sensor resolves a step within a pixel, so
    the edge lies somewhere between the two pixel centres, not scattered about their midpoint
    (fine.refine then bounds it to that interval, and leaves out edges beside a face seen at
    grazing incidence, which such a sensor returns in part).
    """

    points: np.ndarray  # (K, 3)
    steps: np.ndarray | None = None  # (K, 3), base frame
    sharp: bool = False


@dataclass(frozen=True, eq=False)
class Detection:
    part_name: str
    T_base_part: np.ndarray
    T_camera_part: np.ndarray
    scores: dict[str, float]  # inlier_ratio, free_space_violation, rmse_mm, fitness, ...
    cluster_points: int
    timings_ms: dict[str, float]


@dataclass(frozen=True)
class Rejection:
    cluster_index: int
    reason: str
    best_part: str | None
    scores: dict[str, float]


@dataclass(frozen=True)
class DetectionResult:
    detections: list[Detection]  # best first: the most completely seen part is picked first
    rejections: list[Rejection]
    timings_ms: dict[str, float] = field(default_factory=dict)
