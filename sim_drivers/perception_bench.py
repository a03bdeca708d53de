"""Perception benchmark engine: simulated scans with known ground truth, cellctl vs a baseline.

Every scene is rendered once by the simulated scanner (sim_drivers.sensor_model) from the demo
cell's camera (600 mm above the belt, looking down, 800 x 600 px, f = 1100 px) and handed to both
methods, so the comparison is on identical data in the same run:

- ``cellctl``: perception.detect.detect, the controller's pipeline, with all recipes loaded;
- ``baseline``: the standard open3d recipe, single hypothesis: ROI crop, statistical outlier
  removal, voxel grid, RANSAC belt plane, DBSCAN clusters, then per cluster and model FPFH +
  RANSAC (100 k iterations, 0.999) + point-to-plane ICP, accepted by open3d fitness / inlier RMSE
  against the recipe's ``min_fitness`` / ``max_rmse``; the best-fitness model wins the cluster.

Scenes
- single: one part on one of its stable faces (drawn by stable-face probability), any yaw,
  +-25 mm around the scan station; part types in turn.
- clutter: 3-6 parts of up to 5 types plus 1-2 distractor objects (boxes / cylinders that are no
  recipe), placed one by one and slid towards the others until they touch (gap 0.3-1.0 mm, about
  one pixel at this range); everything stays inside the camera view and the ROI.

Scoring, per ground-truth part (the three rates add up to 1):
- success: an accepted detection of the right type with translation < 1 mm and rotation < 1 deg,
  symmetry-aware (minimum over the recipe's symmetry group);
- accepted_wrong: an accepted detection lies on the part (its centre within a third of the part's
  diameter) but has the wrong type or a larger error;
- rejected: no accepted detection lies on it.
Accepted detections on no part (distractors, belt, or a second detection of one part) are counted
separately as ``false_positives`` (``distractors_accepted`` for those on a distractor).
Errors (t, r, ADD, ADD-S) are over detections of the right type on a part, successes or not.
ADD is the mean model-point distance minimised over the symmetry group; ADD-S the mean
closest-point distance. ``ms_per_part`` is a frame's wall time divided by its ground-truth parts.

JSON report (``cell bench perception --json``), top level: ``profile``, ``scenes`` (all scenes),
``single_scenes``, ``clutter_scenes``, ``seed``, ``second_process`` (whether perception.ahead's
worker matched segments ahead: then the per-stage times add up both processes' work, while
``ms_per_part`` stays wall time), ``models``, ``model_prep_ms`` (once, not in the per-part
times; with the second process, its preparation too), ``wall_s``, ``machine_check_s`` ({before, after}:
seconds a fixed 10^7-step Python loop took before and after the scenes; how fast the machine
was, since a shared machine's speed varies by 2x and the times with it), ``criteria``,
``speedup_vs_baseline`` (baseline median ms per part / cellctl's), ``failures`` (up to 200
records per method: method, scene kind and index, part, outcome, errors, the pipeline's
rejection reasons), and ``methods``: per method (``cellctl``,
``baseline``) ``parts``, ``success_rate``, ``accepted_wrong_rate``, ``rejected_rate``,
``false_positives``, ``distractors_accepted``, ``rejected_truth_unsupported_rate`` (cellctl: the
share of parts that were rejected and whose true pose fails verification too),
``rejected_truth_ambiguous_rate`` (cellctl: rejected parts whose true pose verifies, but so does
a twin of it, near-symmetric or its half turn on the belt seen alike; the rest of
``rejected_rate`` are parts the data support and the pipeline missed), ``t_err_mm`` / ``r_err_deg`` / ``add_mm`` / ``adds_mm`` as {median, p95, max},
``ms_per_part`` / ``ms_per_frame`` as {median, p95}, ``cpu_ms_per_part`` (cellctl: this process's
CPU time per part, all its threads, {median, p95}: steadier than wall time where other machines
share the cores, so two versions compare by it in ``--one-process`` runs; the second process's
own is not in it), ``stages_ms`` (per stage, per frame,
{median, p95}), ``by_kind`` (single / clutter: the same rates and errors),
``by_part`` (per part type), ``rejection_reasons`` (cellctl: per criterion, how many
rejections of parts it failed; the most frequent ten).
"""

from __future__ import annotations

import json
import logging
import re
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import ConvexHull

from drivers.types import CameraIntrinsics
from perception.ahead import AheadWorker
from perception.detect import (
    AMBIGUOUS,
    OVERSIZE_RATIO,
    EdgeBandMemory,
    detect,
    prepare_models,
    segment_scene,
    verify_known_pose,
)
from perception.geometry import (
    OPEN3D_RANDOM,
    invert,
    pose,
    pose_error,
    rotation_about,
    transform_points,
)
from perception.models import load_model, mesh_scene
from perception.types import Camera, DetectParams, ModelSpec, PartModel, Plane
from sim_drivers.sensor_model import PROFILES, SceneObject, render_frame

log = logging.getLogger(__name__)
reg = o3d.pipelines.registration

# the demo cell (configs/demo_cell.yaml)
INTRINSICS = CameraIntrinsics(width=800, height=600, fx=1100.0, fy=1100.0, cx=400.0, cy=300.0)
CAMERA = Camera(800, 600, 1100.0, 1100.0, 400.0, 300.0)
T_BASE_CAMERA = pose(rotation_about((1, 0, 0), np.pi), (450.0, 0.0, 600.0))
STATION = np.array([450.0, 0.0, 0.0])
ROI_MIN, ROI_MAX = (270.0, -170.0, -5.0), (630.0, 170.0, 80.0)
DETECT_PARAMS = DetectParams(roi_min=ROI_MIN, roi_max=ROI_MAX, voxel_mm=1.0, cluster_distance_mm=3.0,
                             min_cluster_points=200, seed=0)
BELT = Plane(np.array([0.0, 0.0, 1.0]), 0.0)
BELT_ID = 99
DISTRACTOR_ID0 = 1000
# where clutter may lie: footprints inside this box stay in the image (+-218 x +-163 mm at the belt)
# and in the ROI, with margin for the perspective of tall parts
PLACE_MIN, PLACE_MAX = np.array([282.0, -140.0]), np.array([618.0, 140.0])
GRID_MM = 0.5
SUCCESS_MM, SUCCESS_DEG = 1.0, 1.0
ON_PART_RATIO = 1.0 / 3.0  # a detection whose centre is within diameter/3 of a part's is "on" it
ADD_POINTS = 2000
METHODS = ("cellctl", "baseline")


class BenchError(Exception):
    """A bad input (recipe or mesh) the command reports with exit code 2."""


@dataclass(frozen=True)
class BenchConfig:
    specs: tuple[ModelSpec, ...]
    scenes: int = 20  # single-part scenes
    clutter_scenes: int = 5
    profile: str = "structured_light"
    seed: int = 0
    baseline: bool = True
    second_process: bool = True  # perception.ahead's worker matches a cluttered frame's segments ahead
    cache_dir: Path = field(default_factory=lambda: Path(tempfile.gettempdir()) / "cellctl-bench-models")


@dataclass(frozen=True, eq=False)
class TruthObject:
    kind: str  # "part" or "distractor"
    name: str
    T_base_object: np.ndarray
    object_id: int
    centre: np.ndarray  # base frame: model centroid (parts) or box centre (distractors)


@dataclass(frozen=True, eq=False)
class BenchScene:
    index: int
    kind: str  # "single" or "clutter"
    truth: list[TruthObject]
    points_camera: np.ndarray
    depth: np.ndarray
    object_ids: np.ndarray | None = None  # (H, W) object truly hit per pixel (TruthObject.object_id)

    @property
    def parts(self) -> list[TruthObject]:
        return [t for t in self.truth if t.kind == "part"]


# --- inputs ----------------------------------------------------------------------------------------


def spec_from_mesh(path: Path) -> ModelSpec:
    """A model spec from a bare mesh (mm): default sampling and acceptance, no declared symmetry."""
    path = Path(path)
    check_mesh(path)
    return ModelSpec(name=path.stem, mesh_path=path.resolve(), model_points=40000)


def check_mesh(path: Path) -> trimesh.Trimesh:
    path = Path(path)
    if not path.is_file():
        raise BenchError(f"mesh not found: {path}")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise BenchError(f"mesh {path} unreadable: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise BenchError(f"mesh {path} has no triangles")
    return mesh


# --- scenes ----------------------------------------------------------------------------------------


class _Models:
    def __init__(self, specs: Sequence[ModelSpec], cache_dir: Path):
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise BenchError(f"two models share a name: {names}")
        self.models: list[PartModel] = [load_model(s, cache_dir) for s in specs]
        self.by_name = {m.name: m for m in self.models}
        self.meshes = {m.name: (np.asarray(m.vertices), np.asarray(m.triangles)) for m in self.models}
        self.centroid = {m.name: np.asarray(m.points).mean(axis=0) for m in self.models}
        rng = np.random.default_rng(0)
        self.add_points = {}
        for m in self.models:
            p = np.asarray(m.points)
            self.add_points[m.name] = p[rng.choice(len(p), min(ADD_POINTS, len(p)), replace=False)]


def _footprint_mask(xy: np.ndarray, dilate_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid cells (GRID_MM) covered by the convex hull of xy grown by dilate_mm, relative to the
    cell holding xy's origin: (mask, offset of the mask's [0, 0] cell)."""
    hull = ConvexHull(xy)
    eq = hull.equations  # unit normals: a x + b y + c <= 0 inside
    lo = np.floor((xy.min(axis=0) - dilate_mm) / GRID_MM).astype(int) - 1
    hi = np.ceil((xy.max(axis=0) + dilate_mm) / GRID_MM).astype(int) + 1
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    c = np.stack([gx.ravel(), gy.ravel()], axis=1) * GRID_MM
    inside = np.all(c @ eq[:, :2].T + eq[:, 2] <= dilate_mm, axis=1)
    return inside.reshape(gx.shape), lo


class _Belt:
    """Occupancy of the placement area, for sliding objects together until they touch."""

    def __init__(self) -> None:
        self.shape = tuple(np.ceil((PLACE_MAX - PLACE_MIN) / GRID_MM).astype(int) + 1)
        self.occ = np.zeros(self.shape, dtype=bool)

    def _window(self, mask: np.ndarray, lo: np.ndarray, centre: np.ndarray):
        start = np.round((centre - PLACE_MIN) / GRID_MM).astype(int) + lo
        end = start + np.array(mask.shape)
        if np.any(start < 0) or np.any(end > np.array(self.shape)):
            return None
        return (slice(start[0], end[0]), slice(start[1], end[1]))

    def free(self, mask, lo, centre) -> bool | None:
        w = self._window(mask, lo, centre)
        if w is None:
            return None  # outside the area
        return not np.any(self.occ[w] & mask)

    def put(self, mask, lo, centre) -> None:
        w = self._window(mask, lo, centre)
        self.occ[w] |= mask

    def slide_in(self, xy: np.ndarray, gap_mm: float, rng: np.random.Generator) -> np.ndarray | None:
        """Where to put an object of footprint xy (about its origin) so that it touches what is
        already on the belt with a gap of about gap_mm; None when it does not fit."""
        grown, lo_g = _footprint_mask(xy, gap_mm)
        if not self.occ.any():
            centre = STATION[:2] + rng.uniform(-20.0, 20.0, size=2)
            return centre if self.free(grown, lo_g, centre) else None
        cells = np.argwhere(self.occ)
        target = cells.mean(axis=0) * GRID_MM + PLACE_MIN
        for _ in range(24):
            a = rng.uniform(0, 2 * np.pi)
            d = np.array([np.cos(a), np.sin(a)])
            last = None
            for r in np.arange(260.0, -GRID_MM, -GRID_MM):
                c = target + r * d
                ok = self.free(grown, lo_g, c)
                if ok is None:
                    if last is not None:
                        break
                    continue
                if not ok:
                    break
                last = c
            else:
                last = None  # slid all the way to the centre without touching: nothing there
            if last is not None and not np.allclose(last, target + 260.0 * d):
                return last
        return None


def _resting_pose(model: PartModel, rng: np.random.Generator, xy_yaw: tuple[float, float, float]) -> np.ndarray:
    p = np.asarray(model.stable_probabilities)
    s = int(rng.choice(len(p), p=p / p.sum()))
    x, y, yaw = xy_yaw
    return pose(rotation_about((0, 0, 1), yaw), (x, y, 0.0)) @ model.stable_poses[s]


def _distractor(rng: np.random.Generator) -> trimesh.Trimesh:
    if rng.random() < 0.5:
        return trimesh.creation.box(extents=(rng.uniform(15, 60), rng.uniform(15, 60), rng.uniform(8, 35)))
    return trimesh.creation.cylinder(radius=rng.uniform(8, 25), height=rng.uniform(8, 35), sections=48)


def make_scene(index: int, kind: str, models: _Models, profile: str, seed: int) -> BenchScene:
    rng = np.random.default_rng([seed, index, 0 if kind == "single" else 1])
    belt = trimesh.creation.box(extents=(2000.0, 2000.0, 10.0))
    objects = [SceneObject(np.asarray(belt.vertices), np.asarray(belt.faces), pose(t=(450.0, 0.0, -5.0)), BELT_ID)]
    truth: list[TruthObject] = []
    names = list(models.by_name)
    if kind == "single":
        name = names[index % len(names)]
        m = models.by_name[name]
        x, y = STATION[:2] + rng.uniform(-25.0, 25.0, size=2)
        T = _resting_pose(m, rng, (x, y, rng.uniform(0, 2 * np.pi)))
        v, f = models.meshes[name]
        objects.append(SceneObject(v, f, T, 1))
        truth.append(TruthObject("part", name, T, 1, transform_points(T, models.centroid[name][None])[0]))
    else:
        belt_occ = _Belt()
        types = list(rng.choice(names, size=min(5, len(names)), replace=False))
        n_parts = int(rng.integers(3, 7))
        n_distractors = int(rng.integers(1, 3))
        plan = [("part", str(types[int(rng.integers(len(types)))])) for _ in range(n_parts)]
        plan += [("distractor", "") for _ in range(n_distractors)]
        order = rng.permutation(len(plan))
        for k in order:
            what, name = plan[k]
            if what == "part":
                m = models.by_name[name]
                T0 = _resting_pose(m, rng, (0.0, 0.0, rng.uniform(0, 2 * np.pi)))
                v, f = models.meshes[name]
            else:
                mesh = _distractor(rng)
                v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
                zmin = v[:, 2].min()
                T0 = pose(rotation_about((0, 0, 1), rng.uniform(0, 2 * np.pi)), (0.0, 0.0, -zmin))
            xy = transform_points(T0, v)[:, :2]
            at = belt_occ.slide_in(xy, rng.uniform(0.3, 1.0), rng)
            if at is None:
                continue
            T = pose(t=(at[0], at[1], 0.0)) @ T0
            mask, lo = _footprint_mask(transform_points(T0, v)[:, :2], 0.0)
            belt_occ.put(mask, lo, at)
            oid = len(objects) if what == "part" else DISTRACTOR_ID0 + len(objects)
            objects.append(SceneObject(v, f, T, oid))
            centre = (
                transform_points(T, models.centroid[name][None])[0] if what == "part" else T[:3, 3] + [0, 0, 0]
            )
            truth.append(TruthObject(what, name or f"distractor{oid}", T, oid, centre))
    frame, object_ids = render_frame(objects, T_BASE_CAMERA, INTRINSICS, PROFILES[profile], rng, frame_id=index)
    return BenchScene(index, kind, truth, frame.points, frame.depth, object_ids)


# --- the baseline ----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BaselineDetection:
    part_name: str
    T_base_part: np.ndarray
    fitness: float
    rmse_mm: float


def _timed(ms: dict[str, float], key: str, t0: float) -> float:
    t1 = time.perf_counter()
    ms[key] = ms.get(key, 0.0) + (t1 - t0) * 1e3
    return t1


def _baseline_targets(m: PartModel):
    """The model side of the baseline, built once per model (like any open3d user would)."""
    cached = m.runtime.get("baseline_targets")
    if cached is None:
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(m.coarse_points)))
        tgt.normals = o3d.utility.Vector3dVector(np.array(m.coarse_normals))
        f_tgt = reg.Feature()
        f_tgt.data = np.array(m.coarse_fpfh.T, order="C")
        fine_tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(m.points)))
        fine_tgt.normals = o3d.utility.Vector3dVector(np.array(m.normals))
        cached = m.runtime["baseline_targets"] = (tgt, f_tgt, fine_tgt)
    return cached


def _point_to_plane_rmse(source, target, icp) -> float:
    """RMS of the point-to-plane residuals of ICP's inlier correspondences. open3d's inlier_rmse
    is point to point, to the nearest of the model's samples: 0.53 mm at the true pose of a blank
    under 0.05 mm of noise, above every recipe's max_rmse (0.5 mm), which rejected the baseline's
    right poses along with its wrong ones."""
    pairs = np.asarray(icp.correspondence_set)
    if len(pairs) == 0:
        return float("inf")
    p = transform_points(np.asarray(icp.transformation), np.asarray(source.points)[pairs[:, 0]])
    q = np.asarray(target.points)[pairs[:, 1]]
    n = np.asarray(target.normals)[pairs[:, 1]]
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", p - q, n) ** 2)))


def baseline_detect(
    points_camera: np.ndarray, models: Sequence[PartModel], seed: int = 0
) -> tuple[list[BaselineDetection], dict[str, float]]:
    """The standard open3d recipe (open3d global-registration tutorial settings), single hypothesis.

    v = the recipe's coarse voxel: normals at 2v, FPFH at 5v / 100 nn, RANSAC distance 1.5v,
    3-point samples, edge-length 0.9 and distance 1.5v checkers, (100000, 0.999); then point-to-
    plane ICP against the model's fine samples with exact CAD normals at 0.4v... clamped to at
    least the 1 mm voxel, 50 iterations. Accept: fitness >= min_fitness, inlier rmse <= max_rmse,
    the rmse of the residuals ICP minimises (_point_to_plane_rmse).
    """
    ms: dict[str, float] = {}
    t = time.perf_counter()
    pts = transform_points(T_BASE_CAMERA, np.asarray(points_camera, dtype=np.float64))
    lo, hi = np.asarray(ROI_MIN), np.asarray(ROI_MAX)
    pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    t = _timed(ms, "crop", t)
    cloud, _ = cloud.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    t = _timed(ms, "outliers", t)
    cloud = cloud.voxel_down_sample(DETECT_PARAMS.voxel_mm)
    t = _timed(ms, "voxel", t)
    with OPEN3D_RANDOM:
        o3d.utility.random.seed(seed)
        _, belt_idx = cloud.segment_plane(distance_threshold=1.5, ransac_n=3, num_iterations=1000)
    objects = cloud.select_by_index(belt_idx, invert=True)
    t = _timed(ms, "plane", t)
    labels = np.asarray(objects.cluster_dbscan(eps=DETECT_PARAMS.cluster_distance_mm, min_points=10))
    t = _timed(ms, "cluster", t)
    obj_pts = np.asarray(objects.points)
    out: list[BaselineDetection] = []
    for k in range(labels.max() + 1 if len(labels) else 0):
        seg = obj_pts[labels == k]
        if len(seg) < DETECT_PARAMS.min_cluster_points:
            continue
        best: BaselineDetection | None = None
        for m in models:
            v = m.spec.coarse_voxel_mm
            t = time.perf_counter()
            src_full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(seg))
            src = src_full.voxel_down_sample(v)
            src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
            f_src = reg.compute_fpfh_feature(src, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
            tgt, f_tgt, fine_tgt = _baseline_targets(m)
            t = _timed(ms, "features", t)
            if len(src.points) < 4:
                continue
            with OPEN3D_RANDOM:
                o3d.utility.random.seed(seed)
                res = reg.registration_ransac_based_on_feature_matching(
                    src, tgt, f_src, f_tgt, False, 1.5 * v,
                    reg.TransformationEstimationPointToPoint(False), 3,
                    [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
                    reg.RANSACConvergenceCriteria(100000, 0.999),
                )
            t = _timed(ms, "ransac", t)
            icp = reg.registration_icp(
                src_full, fine_tgt, max(0.4 * v, DETECT_PARAMS.voxel_mm), res.transformation,
                reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=50),
            )
            t = _timed(ms, "icp", t)
            rmse = _point_to_plane_rmse(src_full, fine_tgt, icp)
            ok = icp.fitness >= m.spec.min_fitness and 0 < rmse <= m.spec.max_rmse_mm
            if ok and (best is None or icp.fitness > best.fitness):
                best = BaselineDetection(m.name, invert(np.asarray(icp.transformation)), float(icp.fitness), rmse)
        if best is not None:
            out.append(best)
    return out, ms


# --- scoring ---------------------------------------------------------------------------------------


def _add(models: _Models, name: str, T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    p = models.add_points[name]
    m = models.by_name[name]
    est = transform_points(T_est, p)
    add = min(float(np.linalg.norm(est - transform_points(T_true @ S, p), axis=1).mean()) for S in m.symmetry_group)
    # ADD-S against the exact mesh (closest point), not a sparse sample set
    q = transform_points(invert(T_true), est).astype(np.float32)
    adds = float(mesh_scene(m).compute_distance(o3d.core.Tensor(q)).numpy().mean())
    return add, adds


def score_scene(scene: BenchScene, dets: list[tuple[str, np.ndarray]], models: _Models) -> dict:
    """Match accepted detections (name, T_base_part) to the truth; see the module doc."""
    parts = scene.parts
    outcome = {id(p): ("rejected", None) for p in parts}
    records = []
    claimed: set[int] = set()
    false_pos = distractor_acc = 0
    for name, T in dets:
        centre = transform_points(T, models.centroid[name][None])[0]
        on, best_d = None, np.inf
        for obj in scene.truth:
            d = float(np.linalg.norm(centre - obj.centre))
            radius = ON_PART_RATIO * (models.by_name[obj.name].diameter if obj.kind == "part" else 60.0)
            if d < radius and d < best_d:
                on, best_d = obj, d
        if on is None or on.kind == "distractor" or id(on) in claimed:
            false_pos += 1
            distractor_acc += int(on is not None and on.kind == "distractor")
            continue
        claimed.add(id(on))
        rec = {"part": on.name, "detected_as": name}
        if name == on.name:
            et, er = pose_error(T, on.T_base_object, models.by_name[name].symmetry_group)
            add, adds = _add(models, name, T, on.T_base_object)
            rec.update(t_err_mm=et, r_err_deg=er, add_mm=add, adds_mm=adds)
            ok = et < SUCCESS_MM and er < SUCCESS_DEG
        else:
            ok = False
        outcome[id(on)] = ("success" if ok else "accepted_wrong", rec)
        records.append(rec)
    per_part = [(p.name, outcome[id(p)][0], outcome[id(p)][1]) for p in parts]
    return {"per_part": per_part, "errors": records, "false_positives": false_pos,
            "distractors_accepted": distractor_acc}


def _stats(x: Sequence[float], keys=("median", "p95", "max")) -> dict[str, float | None]:
    a = np.asarray([v for v in x if v is not None and np.isfinite(v)], dtype=float)
    if len(a) == 0:
        return {k: None for k in keys}
    f = {"median": lambda: np.median(a), "p95": lambda: np.percentile(a, 95), "max": lambda: a.max(),
         "mean": lambda: a.mean()}
    return {k: float(f[k]()) for k in keys}


def _summary(rows: list[dict]) -> dict:
    """rows: one per (scene, method): the score_scene dict + ms + n_parts + stages."""
    per_part = [pp for r in rows for pp in r["per_part"]]
    n = max(len(per_part), 1)
    errors = [e for r in rows for e in r["errors"] if "t_err_mm" in e]
    out = {
        "parts": len(per_part),
        "success_rate": sum(o == "success" for _, o, _ in per_part) / n,
        "accepted_wrong_rate": sum(o == "accepted_wrong" for _, o, _ in per_part) / n,
        "rejected_rate": sum(o == "rejected" for _, o, _ in per_part) / n,
        "false_positives": sum(r["false_positives"] for r in rows),
        "distractors_accepted": sum(r["distractors_accepted"] for r in rows),
        "t_err_mm": _stats([e["t_err_mm"] for e in errors]),
        "r_err_deg": _stats([e["r_err_deg"] for e in errors]),
        "add_mm": _stats([e["add_mm"] for e in errors]),
        "adds_mm": _stats([e["adds_mm"] for e in errors]),
        "ms_per_part": _stats([r["ms"] / max(r["n_parts"], 1) for r in rows], ("median", "p95")),
        "ms_per_frame": _stats([r["ms"] for r in rows], ("median", "p95")),
    }
    if rows and all("cpu_ms" in r for r in rows):
        out["cpu_ms_per_part"] = _stats([r["cpu_ms"] / max(r["n_parts"], 1) for r in rows], ("median", "p95"))
    if any("truth_unsupported" in r for r in rows):
        # rejected parts whose true pose fails verification too: the data do not support them;
        # or passes, but a near-symmetric twin of it too: the data cannot tell them apart
        out["rejected_truth_unsupported_rate"] = sum(r["truth_unsupported"] for r in rows) / n
        out["rejected_truth_ambiguous_rate"] = sum(r["truth_ambiguous"] for r in rows) / n
    return out


def _method_summary(rows: list[dict]) -> dict:
    out = _summary(rows)
    stages = sorted({k for r in rows for k in r["stages"]})
    out["stages_ms"] = {k: _stats([r["stages"].get(k, 0.0) for r in rows], ("median", "p95")) for k in stages}
    out["by_kind"] = {k: _summary([r for r in rows if r["kind"] == k]) for k in ("single", "clutter")
                      if any(r["kind"] == k for r in rows)}
    names = sorted({pp[0] for r in rows for pp in r["per_part"]})
    out["by_part"] = {}
    for name in names:
        sub = [{**r, "per_part": [pp for pp in r["per_part"] if pp[0] == name],
                "errors": [e for e in r["errors"] if e["part"] == name]} for r in rows]
        s = _summary(sub)
        # (the truth check counts per scene, not per part type)
        for k in ("ms_per_part", "cpu_ms_per_part", "ms_per_frame", "false_positives", "distractors_accepted",
                  "rejected_truth_unsupported_rate", "rejected_truth_ambiguous_rate"):
            s.pop(k, None)
        out["by_part"][name] = s
    reasons: dict[str, int] = {}
    for r in rows:
        for reason in r.get("reasons", []):
            for key in _criteria(reason):
                reasons[key] = reasons.get(key, 0) + 1
    out["rejection_reasons"] = dict(sorted(reasons.items(), key=lambda kv: (-kv[1], kv[0]))[:10])  # ties by name: reproducible
    return out


# --- the run ---------------------------------------------------------------------------------------


def run_bench(config: BenchConfig, progress=None) -> dict:
    """Render the scenes, run both methods on each, return the JSON-ready report."""
    if config.profile not in PROFILES:
        raise BenchError(f"unknown sensor profile {config.profile!r}; choose from {sorted(PROFILES)}")
    if not config.specs:
        raise BenchError("no part models given")
    t_models = time.perf_counter()
    models = _Models(config.specs, config.cache_dir)
    prepare_models(models.models)
    ahead = AheadWorker(models.models) if config.second_process else None
    if ahead is not None and not ahead.wait_ready():
        log.warning("the second process did not start; the bench runs in one")
        ahead.close()
        ahead = None  # (and the report says so: second_process false)
    model_ms = (time.perf_counter() - t_models) * 1e3
    try:
        return _run_scenes(config, models, model_ms, ahead, progress)
    finally:
        if ahead is not None:
            ahead.close()


def _run_scenes(config: BenchConfig, models: _Models, model_ms: float, ahead, progress) -> dict:
    rows: dict[str, list[dict]] = {m: [] for m in METHODS}
    failures: dict[str, list[dict]] = {m: [] for m in METHODS}
    plan = [("single", i) for i in range(config.scenes)] + [("clutter", i) for i in range(config.clutter_scenes)]
    # one camera through the run, as in a cell: a frame too plain to measure its smear takes the
    # band from the frames before
    band_memory = EdgeBandMemory()
    check_before = machine_check()
    t_run = time.perf_counter()
    for kind, i in plan:
        scene = make_scene(i, kind, models, config.profile, config.seed)
        params = DetectParams(**{**DETECT_PARAMS.__dict__, "seed": config.seed})
        t0, cpu0 = time.perf_counter(), time.process_time()
        try:
            res = detect(scene.points_camera, scene.depth, CAMERA, T_BASE_CAMERA, models.models, params,
                         expected_plane=BELT, ahead=ahead, band_memory=band_memory)
            dets = [(d.part_name, d.T_base_part) for d in res.detections]
            stages = {k: v for k, v in res.timings_ms.items() if k != "total"}
            reasons = [f"{r.best_part}: {r.reason}" for r in res.rejections]
        except Exception as exc:  # a crash is a benchmark finding, not the end of the run
            log.exception("cellctl crashed on %s scene %d", kind, i)
            dets, stages, reasons = [], {}, [f"crash: {type(exc).__name__}: {exc}"]
        ms, cpu_ms = (time.perf_counter() - t0) * 1e3, (time.process_time() - cpu0) * 1e3
        s = score_scene(scene, dets, models)
        unsupported, ambiguous = _truth_check(scene, s, models, params, band_memory.band_px)
        rows["cellctl"].append({**s, "ms": ms, "cpu_ms": cpu_ms, "n_parts": len(scene.parts), "stages": stages, "kind": kind,
                                "reasons": [r.split(": ", 1)[-1] for r in reasons],
                                "truth_unsupported": unsupported, "truth_ambiguous": ambiguous})
        _note_failures(failures["cellctl"], "cellctl", scene, s, reasons)
        if config.baseline:
            t0 = time.perf_counter()
            try:
                bdets, bms = baseline_detect(scene.points_camera, models.models, config.seed)
            except Exception:
                log.exception("baseline crashed on %s scene %d", kind, i)
                bdets, bms = [], {}
            ms_b = (time.perf_counter() - t0) * 1e3
            sb = score_scene(scene, [(d.part_name, d.T_base_part) for d in bdets], models)
            rows["baseline"].append({**sb, "ms": ms_b, "n_parts": len(scene.parts), "stages": bms, "kind": kind})
            _note_failures(failures["baseline"], "baseline", scene, sb, [])
        if progress:
            progress(kind, i, rows)
    report: dict = {
        "profile": config.profile,
        "scenes": len(plan),
        "single_scenes": config.scenes,
        "clutter_scenes": config.clutter_scenes,
        "seed": config.seed,
        "second_process": ahead is not None,
        "models": [m.name for m in models.models],
        "model_prep_ms": model_ms,
        "wall_s": time.perf_counter() - t_run,
        "machine_check_s": {"before": check_before, "after": machine_check()},
        "criteria": {"success_t_mm": SUCCESS_MM, "success_r_deg": SUCCESS_DEG, "on_part_ratio": ON_PART_RATIO},
        "methods": {m: _method_summary(r) for m, r in rows.items() if r},
        "failures": [f for m in failures.values() for f in m[:FAILURES_KEPT]],
    }
    c = report["methods"]["cellctl"]["ms_per_part"]["median"]
    b = report["methods"].get("baseline", {}).get("ms_per_part", {}).get("median")
    report["speedup_vs_baseline"] = (b / c) if (b and c) else None
    return report


MACHINE_CHECK_STEPS = 10**7


def machine_check() -> float:
    """Seconds a fixed pure-Python loop takes: how fast this machine was during the run. Shared
    machines vary (this loop took 0.22-0.85 s on one, and the bench's ms moved with it), so two
    runs' times compare only beside their checks."""
    t = time.perf_counter()
    for _ in range(MACHINE_CHECK_STEPS):
        pass
    return time.perf_counter() - t


FAILURES_KEPT = 200  # per method in the JSON (the baseline's used to crowd out the pipeline's)


def _truth_check(scene: BenchScene, scored: dict, models: _Models, params: DetectParams,
                 unmeasured_band_px: int | None = None) -> tuple[int, int]:
    """Of the scene's rejected parts: how many fail verification even at their true pose, and how
    many pass it there but cannot be told from a near-symmetric twin. The rest were missed.
    unmeasured_band_px: the edge band the detection had where the frame could not measure it."""
    rejected = [t for t, (_, outcome, _) in zip(scene.parts, scored["per_part"], strict=True) if outcome == "rejected"]
    if not rejected or scene.object_ids is None:
        return 0, 0
    largest = max(m.diameter for m in models.models)
    seg = segment_scene(scene.points_camera, scene.depth, CAMERA, T_BASE_CAMERA, params, BELT,
                        OVERSIZE_RATIO * largest, models.models, unmeasured_band_px)
    ids = scene.object_ids.ravel()
    verdicts = [verify_known_pose(models.by_name[t.name], t.T_base_object, np.flatnonzero(ids == t.object_id), seg,
                                  scene.depth, CAMERA, T_BASE_CAMERA, params) for t in rejected]
    ambiguous = sum(v.reason.startswith(AMBIGUOUS) for v in verdicts)
    return sum(not v.accepted for v in verdicts) - ambiguous, ambiguous


def _criteria(reason: str) -> set[str]:
    """The names of the criteria a rejection reason says failed ("inlier ratio 0.18 < 0.80;
    silhouette error 1.2 mm > 0.5 mm" -> {"inlier ratio", "silhouette error"})."""
    names = set()
    for part in reason.split("; "):
        head = re.split(r" [<>] ", part)[0].split(":")[0]
        names.add(re.sub(r"\s+", " ", re.sub(r"(?<![a-z])(inf|[-\d.]+)( ?mm)?", "", head)).strip(" :") or part)
    return names


def _note_failures(out: list[dict], method: str, scene: BenchScene, s: dict, reasons: list[str]) -> None:
    for name, outcome, rec in s["per_part"]:
        if outcome != "success":
            out.append({"method": method, "kind": scene.kind, "scene": scene.index, "part": name,
                        "outcome": outcome, **({k: v for k, v in rec.items() if k != "part"} if rec else {}),
                        **({"reasons": reasons[:4]} if reasons and method == "cellctl" else {})})
    if s["false_positives"]:
        out.append({"method": method, "kind": scene.kind, "scene": scene.index, "outcome": "false_positive",
                    "count": s["false_positives"], "on_distractor": s["distractors_accepted"]})


# --- printing --------------------------------------------------------------------------------------


def _f(x, nd=3) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def format_report(report: dict) -> str:
    lines = [f"perception bench: profile {report['profile']}, {report['single_scenes']} single + "
             f"{report['clutter_scenes']} clutter scenes, seed {report['seed']}, models {', '.join(report['models'])}"
             + ("" if report.get("second_process") else ", one process")]
    methods = report["methods"]
    hdr = (f"{'method':9s} {'parts':>5s} {'success':>8s} {'wrong':>7s} {'reject':>7s} {'FP':>3s} "
           f"{'t mm med/p95/max':>22s} {'r deg med/p95/max':>22s} {'ADD med':>8s} {'ADD-S med':>9s} "
           f"{'ms/part med/p95':>16s}")
    for kind in ("all", "single", "clutter"):
        rows = []
        for name, m in methods.items():
            s = m if kind == "all" else m["by_kind"].get(kind)
            if s is None:
                continue
            t, r = s["t_err_mm"], s["r_err_deg"]
            rows.append(
                f"{name:9s} {s['parts']:5d} {100 * s['success_rate']:7.1f}% {100 * s['accepted_wrong_rate']:6.1f}% "
                f"{100 * s['rejected_rate']:6.1f}% {s['false_positives']:3d} "
                f"{_f(t['median']):>6s}/{_f(t['p95']):>6s}/{_f(t['max'], 2):>7s} "
                f"{_f(r['median']):>6s}/{_f(r['p95']):>6s}/{_f(r['max'], 2):>7s} "
                f"{_f(s['add_mm']['median']):>8s} {_f(s['adds_mm']['median']):>9s} "
                f"{_f(s['ms_per_part']['median'], 0):>7s}/{_f(s['ms_per_part']['p95'], 0):>7s}"
            )
        if rows:
            lines += ["", f"[{kind}]", hdr, *rows]
    for name, m in methods.items():
        lines += ["", f"{name} stages, ms per frame median / p95:"]
        lines += [f"  {k:10s} {_f(v['median'], 1):>8s} {_f(v['p95'], 1):>8s}" for k, v in m["stages_ms"].items()]
        lines.append(f"  {'TOTAL':10s} {_f(m['ms_per_frame']['median'], 1):>8s} {_f(m['ms_per_frame']['p95'], 1):>8s}")
        if m["by_part"]:
            lines.append(f"{name} per part type: " + "; ".join(
                f"{p} {100 * s['success_rate']:.1f}% ok/{100 * s['accepted_wrong_rate']:.1f}% wrong "
                f"(t med {_f(s['t_err_mm']['median'])} mm, r med {_f(s['r_err_deg']['median'])} deg)"
                for p, s in m["by_part"].items()))
        if "rejected_truth_unsupported_rate" in m:
            unsupported, ambiguous = m["rejected_truth_unsupported_rate"], m.get("rejected_truth_ambiguous_rate", 0.0)
            lines.append(f"{name} rejected although the true pose verifies: "
                         f"{100 * (m['rejected_rate'] - unsupported - ambiguous):.1f}%; rejected, and the true "
                         f"pose fails verification too (the data do not support it): {100 * unsupported:.1f}%; "
                         f"rejected, and a twin of the true pose (near-symmetric, or seen alike half turned) "
                         f"verifies as well: {100 * ambiguous:.1f}%")
        if m.get("rejection_reasons"):
            lines.append(f"{name} rejection reasons: " + "; ".join(f"{k} x{v}" for k, v in m["rejection_reasons"].items()))
    cpu = methods.get("cellctl", {}).get("cpu_ms_per_part")
    if cpu is not None:
        lines += ["", f"cellctl CPU ms per part, this process (all its threads), median / p95: "
                      f"{_f(cpu['median'], 0)} / {_f(cpu['p95'], 0)}"
                      + ("" if not report.get("second_process") else " (the second process's own not counted)")]
    check = report.get("machine_check_s")
    if check is not None:
        lines.append(f"machine check: a {MACHINE_CHECK_STEPS:.0e}-step Python loop took {check['before']:.2f} s "
                     f"before the scenes, {check['after']:.2f} s after")
    sp = report.get("speedup_vs_baseline")
    lines += ["", f"speed-up vs baseline (median ms per part): {_f(sp, 2)}x"]
    return "\n".join(lines)


def write_json(report: dict, path: Path) -> None:
    Path(path).write_text(json.dumps(report, indent=2, default=float))
