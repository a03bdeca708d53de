"""Demo-cell scenes with ground truth, shared by the perception tests and the benchmark."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from drivers.types import CameraIntrinsics
from perception.geometry import invert, pose, project, rotation_about, transform_points
from perception.types import Camera, DetectParams, ModelSpec
from sim_drivers.sensor_model import PROFILES, SceneObject, render_frame

REPO = Path(__file__).resolve().parents[2]
MESHES = REPO / "configs" / "parts" / "meshes"

# configs/demo_cell.yaml
INTRINSICS = CameraIntrinsics(width=800, height=600, fx=1100.0, fy=1100.0, cx=400.0, cy=300.0)
CAMERA = Camera(800, 600, 1100.0, 1100.0, 400.0, 300.0)
T_BASE_CAMERA = pose(rotation_about((1, 0, 0), np.pi), (450.0, 0.0, 600.0))
STATION = np.array([450.0, 0.0, 0.0])
PITCH_MM = 300.0
BELT_ID = 99  # the belt is scenery, not a part, but it is not "nothing" either
DEMO_PARAMS = DetectParams(roi_min=(250.0, -170.0, -5.0), roi_max=(650.0, 170.0, 80.0))

BLANK = ModelSpec(
    name="blank_100x100x5",
    mesh_path=MESHES / "blank_100x100x5.stl",
    symmetry=(((0.0, 0.0, 1.0), 4), ((1.0, 0.0, 0.0), 2)),
    model_points=40000,
)
BRACKET = ModelSpec(
    name="l_bracket_80x50x40", mesh_path=MESHES / "l_bracket_80x50x40.stl", model_points=40000
)
SPECS = {s.name: s for s in (BLANK, BRACKET)}
# where each part rests on its natural face: the part frame's z=0 height above the belt
REST_HEIGHT = {BLANK.name: 2.5, BRACKET.name: 0.0}


def load_mesh(name: str) -> trimesh.Trimesh:
    return trimesh.load(SPECS[name].mesh_path, force="mesh")


def belt_object() -> SceneObject:
    belt = trimesh.creation.box(extents=(2000.0, 2000.0, 10.0))
    return SceneObject(np.asarray(belt.vertices), np.asarray(belt.faces), pose(t=(450.0, 0.0, -5.0)), BELT_ID)


def box_object(extents, T_world_object: np.ndarray, object_id: int) -> SceneObject:
    box = trimesh.creation.box(extents=extents)
    return SceneObject(np.asarray(box.vertices), np.asarray(box.faces), T_world_object, object_id)


def part_object(name: str, T_base_part: np.ndarray, object_id: int) -> SceneObject:
    mesh = load_mesh(name)
    return SceneObject(np.asarray(mesh.vertices), np.asarray(mesh.faces), T_base_part, object_id)


def resting_pose(name: str, x: float, y: float, yaw: float) -> np.ndarray:
    return pose(rotation_about((0, 0, 1), yaw), (x, y, REST_HEIGHT[name]))


@dataclass
class Scene:
    part: str
    T_base_part: np.ndarray
    points_camera: np.ndarray
    depth: np.ndarray
    object_id: np.ndarray
    objects: list[SceneObject]


def demo_scene(
    part: str,
    seed: int,
    profile: str = "structured_light",
    neighbours: bool = True,
    extra: list[SceneObject] | None = None,
) -> Scene:
    """One part at the station (+-25 mm, any yaw) and, like the belt, neighbours one pitch away."""
    rng = np.random.default_rng(seed)
    dx, dy = rng.uniform(-25.0, 25.0, size=2)
    yaw = rng.uniform(0.0, 2 * np.pi)
    T = resting_pose(part, STATION[0] + dx, STATION[1] + dy, yaw)
    objects = [belt_object(), part_object(part, T, 1)]
    if neighbours:
        for k, side in enumerate((-1.0, 1.0)):
            other = list(SPECS)[int(rng.integers(len(SPECS)))]
            Tn = resting_pose(
                other,
                STATION[0] + rng.uniform(-25, 25),
                STATION[1] + side * PITCH_MM + rng.uniform(-15, 15),
                rng.uniform(0, 2 * np.pi),
            )
            objects.append(part_object(other, Tn, 2 + k))
    objects += extra or []
    frame, ids = render_frame(objects, T_BASE_CAMERA, INTRINSICS, PROFILES[profile], rng)
    return Scene(part, T, frame.points, frame.depth, ids, objects)


def T_camera_base() -> np.ndarray:
    return invert(T_BASE_CAMERA)


def bench_outcomes(scene, holder, seed: int = 0, params: DetectParams | None = None):
    """Detect in a bench scene (sim_drivers.perception_bench) as the benchmark of that seed does
    (its RANSAC seeded with it too; with `params` instead of the benchmark's if given) and score
    it: (result, scored, outcome per ground-truth object id)."""
    from dataclasses import replace

    from perception.detect import detect
    from sim_drivers import perception_bench as pb

    params = replace(params or pb.DETECT_PARAMS, seed=seed)
    result = detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, params,
                    expected_plane=pb.BELT)
    scored = pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections], holder)
    outcomes = {t.object_id: outcome for t, (_, outcome, _) in zip(scene.parts, scored["per_part"], strict=True)}
    return result, scored, outcomes


def assert_every_part_found_and_nothing_else(scored: dict, outcomes: dict) -> None:
    """Every ground-truth part of a bench scene found right, and nothing accepted that is none."""
    assert set(outcomes.values()) == {"success"}, outcomes
    assert scored["false_positives"] == 0 and scored["distractors_accepted"] == 0


def without_top_corners(depth: np.ndarray, vertices: np.ndarray, T_base_part: np.ndarray,
                        radius_px: float = 24.0) -> np.ndarray:
    """The depth image (a copy) with no returns within radius_px (24: ~13 mm at 600 mm) of the part's
    four top bounding-box corners, at this pose: dark spots where a near-symmetric plate's
    chamfered corner, and the corners its half turns take it to, would show."""
    v = np.asarray(vertices)
    lo, hi = v.min(axis=0), v.max(axis=0)
    corners = np.array([[x, y, hi[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    out = np.array(depth, copy=True)
    vv, uu = np.mgrid[0 : out.shape[0], 0 : out.shape[1]]
    for u, w in project(transform_points(invert(T_BASE_CAMERA) @ T_base_part, corners), CAMERA):
        out[np.hypot(uu - u, vv - w) < radius_px] = np.nan
    return out


def camera_points(depth: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points of a depth image's returns (row-major)."""
    ok = np.isfinite(depth)
    vv, uu = np.nonzero(ok)
    z = np.asarray(depth[ok], dtype=np.float64)
    return np.stack([(uu - CAMERA.cx) / CAMERA.fx * z, (vv - CAMERA.cy) / CAMERA.fy * z, z], axis=1)
