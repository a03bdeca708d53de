"""Model library: CAD mesh -> everything matching needs, cached on disk.

A PartModel holds surface samples with exact CAD normals (fine and coarse), FPFH of the coarse
samples, samples along the sharp convex edges (where silhouettes come from), the symmetry group,
the stable resting poses with a top-view template each, a grid of candidate faces for the fine
fit's exact closest-point queries (perception.closest), and an open3d raycasting scene of the mesh
for rendering the model in verification and for distances at any range.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import threading
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import ConvexHull, QhullError

from perception import closest
from perception.geometry import one_per_voxel, pose_error, symmetry_group
from perception.types import ModelSpec, PartModel

log = logging.getLogger(__name__)

# Bump when the cached content or its computation changes, so old caches are not reused.
CACHE_VERSION = 5
EDGE_ANGLE_DEG = 30.0  # dihedral angle above which a convex edge can show as a silhouette
EDGE_SPACING_MM = 0.25
MIN_STABLE_PROBABILITY = 0.05
QUERY_EDGE_MM = 5.0
SAMPLING_SEED = 0
TEMPLATE_CELL_RATIO = 0.5  # top-view template cell, as a share of the coarse voxel

_scene_lock = threading.Lock()


def mesh_scene(model: PartModel) -> o3d.t.geometry.RaycastingScene:
    """The model's raycasting scene in the part frame, built and committed once per model.

    open3d builds the BVH lazily on the first query, which is not safe to race; the dummy query
    under the lock commits it, after which concurrent read-only queries are fine.
    """
    scene = model.runtime.get("scene")
    if scene is not None:
        return scene
    with _scene_lock:
        scene = model.runtime.get("scene")
        if scene is None:
            # open3d's closest-point query misses the containing triangle for long slivers (CSG
            # meshes are full of them; measured up to 0.085 mm off on the blank); splitting edges
            # to <= 5 mm brings it to ~2 um. Ray casting is unaffected either way.
            verts, tris = trimesh.remesh.subdivide_to_size(
                np.asarray(model.vertices), np.asarray(model.triangles), max_edge=QUERY_EDGE_MM
            )
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32))
            )
            scene.compute_distance(o3d.core.Tensor(np.zeros((1, 3), dtype=np.float32)))
            model.runtime["scene"] = scene
    return scene


CLOSEST_PREFIX = "closest_"  # the closest-point grid's arrays in the model cache


def closest_grid(model: PartModel) -> closest.ClosestPointGrid:
    """The model's closest-point grid (perception.closest), from its cached arrays."""
    return model.runtime["closest"]


def rest_facet_normals(model: PartModel) -> np.ndarray:
    """Outward unit normals (part frame) of the convex hull's faces: what the part can lie on.

    Every hull triangle, not trimesh's facets: those are only the faces of two or more coplanar
    triangles, and a single-triangle face is as good to lie on.
    """
    return _rest_facets(model)[0]


def nearest_rest_facet(model: PartModel, down_part: np.ndarray) -> tuple[int, float]:
    """The rest facet whose outward normal is nearest to `down_part` (the belt's downward normal in
    the part frame, unit), and the cosine between them."""
    cos = rest_facet_normals(model) @ down_part
    facet = int(np.argmax(cos))
    return facet, float(cos[facet])


def rest_contacts(model: PartModel, facet: int) -> np.ndarray:
    """(K, 3) hull vertices (part frame) in the plane of one rest facet: where it touches the belt."""
    _, vertices, touches = _rest_facets(model)
    return vertices[touches[:, facet]]


CONTACT_MM = 0.01  # a hull vertex this close to a facet's plane lies in it


def _rest_facets(model: PartModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cached = model.runtime.get("rest_facets")
    if cached is None:
        hull = trimesh.Trimesh(np.asarray(model.vertices), np.asarray(model.triangles), process=False).convex_hull
        normals = np.asarray(hull.face_normals, dtype=np.float64)
        vertices = np.asarray(hull.vertices, dtype=np.float64)
        support = vertices @ normals.T  # (V, F): how far out along each facet normal
        touches = support >= support.max(axis=0, keepdims=True) - CONTACT_MM
        cached = (normals, vertices, touches)
        model.runtime["rest_facets"] = cached
    return cached


def _spec_key(spec: ModelSpec, mesh_bytes: bytes) -> str:
    params = {
        "version": CACHE_VERSION,
        "model_points": spec.model_points,
        "coarse_voxel_mm": spec.coarse_voxel_mm,
        "fine_voxel_mm": spec.fine_voxel_mm,
        "symmetry": [[list(map(float, a)), int(n)] for a, n in spec.symmetry],
        "edge_angle": EDGE_ANGLE_DEG,
        "edge_spacing": EDGE_SPACING_MM,
        "closest_grid": [closest.GRID_REACH_MM, closest.GRID_VOXEL_MM],
    }
    h = hashlib.sha256(mesh_bytes)
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()


def _fpfh(points: np.ndarray, normals: np.ndarray, voxel: float) -> np.ndarray:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
    )
    return np.asarray(feat.data).T.copy()


def _sharp_edges(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    angles = mesh.face_adjacency_angles
    sharp = (angles > np.radians(EDGE_ANGLE_DEG)) & mesh.face_adjacency_convex
    edges = mesh.face_adjacency_edges[sharp]
    faces = mesh.face_adjacency[sharp]
    a = mesh.vertices[edges[:, 0]]
    b = mesh.vertices[edges[:, 1]]
    length = np.linalg.norm(b - a, axis=1)
    pts, dirs, fn = [], [], []
    for i in range(len(edges)):
        n = max(1, int(np.ceil(length[i] / EDGE_SPACING_MM)))
        s = (np.arange(n) + 0.5) / n
        pts.append(a[i] + s[:, None] * (b[i] - a[i]))
        d = (b[i] - a[i]) / length[i]
        dirs.append(np.repeat(d[None], n, axis=0))
        fn.append(np.repeat(mesh.face_normals[faces[i]][None], n, axis=0))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 2, 3))
    return np.concatenate(pts), np.concatenate(dirs), np.concatenate(fn)


def _same_rest(A: np.ndarray, B: np.ndarray, group: tuple[np.ndarray, ...]) -> bool:
    """Two rest poses are the same if a symmetry maps one onto the other up to a yaw."""
    for S in group:
        R = A[:3, :3] @ (B @ S)[:3, :3].T  # rotation taking pose B @ S onto pose A, in rest frame
        if abs(R[2, 2] - 1.0) < 1e-6:  # a pure rotation about the rest z axis
            return True
    return False


def _stable_poses(
    mesh: trimesh.Trimesh, group: tuple[np.ndarray, ...]
) -> tuple[list[np.ndarray], list[float]]:
    """Resting poses on a plane: convex-hull facets the centre of mass projects into.

    Probability is the facet's solid angle seen from the centre of mass (the quasi-static estimate,
    without the topple graph). Poses equal under the symmetry group are merged.
    """
    com = np.asarray(mesh.center_mass)
    hull = mesh.convex_hull
    poses: list[np.ndarray] = []
    probs: list[float] = []
    for facet, normal in zip(hull.facets, hull.facets_normal, strict=True):
        tri = hull.vertices[hull.faces[facet]]
        # solid angle of the facet's triangles from the centre of mass (Van Oosterom-Strackee)
        a, b, c = tri[:, 0] - com, tri[:, 1] - com, tri[:, 2] - com
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb
        den += np.einsum("ij,ij->i", b, c) * la
        omega = float(np.abs(2 * np.arctan2(num, den)).sum())
        # rotate the facet normal onto -z: the facet is the face the part rests on
        z = -np.asarray(normal)
        x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R_part_rest = np.stack([x, y, z], axis=1)  # columns: rest axes in part coordinates
        R = R_part_rest.T
        com_r = R @ com
        try:
            support = ConvexHull((tri.reshape(-1, 3) @ R.T)[:, :2])
        except QhullError:
            continue
        # a x + b y + c <= 0 inside the support polygon
        if np.max(support.equations[:, :2] @ com_r[:2] + support.equations[:, 2]) > -1e-6:
            continue  # centre of mass outside the support polygon: it topples
        T = np.eye(4)
        T[:3, :3] = R
        # centre of mass above the rest origin, lowest point on z = 0
        T[:3, 3] = [-com_r[0], -com_r[1], -float(np.min(np.asarray(mesh.vertices) @ R[2]))]
        same = [i for i, p in enumerate(poses) if _same_rest(p, T, group)]
        if same:
            probs[same[0]] += omega / (4 * np.pi)
            continue
        poses.append(T)
        probs.append(omega / (4 * np.pi))
    order = np.argsort(probs)[::-1]
    total = float(sum(probs)) or 1.0
    return [poses[i] for i in order], [probs[i] / total for i in order]


def top_view_template(points: np.ndarray, normals: np.ndarray, T_rest_part: np.ndarray, cell: float) -> np.ndarray:
    """What a camera above sees of the part resting in T_rest_part: the highest sample per xy cell.

    Returned in the rest frame (the centre of mass above its origin).
    """
    p = points @ T_rest_part[:3, :3].T + T_rest_part[:3, 3]
    n = normals @ T_rest_part[:3, :3].T
    up = n[:, 2] > 0.25  # faces the sensor would return from, seen from above
    p = p[up]
    keys = np.floor(p[:, :2] / cell).astype(np.int64)
    order = np.lexsort((-p[:, 2], keys[:, 1], keys[:, 0]))
    k = keys[order]
    first = np.ones(len(k), dtype=bool)
    first[1:] = np.any(k[1:] != k[:-1], axis=1)
    return p[order][first]


def _build(spec: ModelSpec, mesh: trimesh.Trimesh) -> dict[str, np.ndarray]:
    pts, face_idx = trimesh.sample.sample_surface(mesh, spec.model_points, seed=SAMPLING_SEED)
    nrm = mesh.face_normals[face_idx]
    fine = one_per_voxel(pts, spec.fine_voxel_mm)
    coarse = one_per_voxel(pts, spec.coarse_voxel_mm)
    edge_p, edge_d, edge_n = _sharp_edges(mesh)
    group = symmetry_group(spec.symmetry)
    stable, probs = _stable_poses(mesh, group)
    hull = np.asarray(mesh.convex_hull.vertices)
    diameter = float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=2)))
    keep = [i for i, p in enumerate(probs) if p >= MIN_STABLE_PROBABILITY] or [0]
    stable = [stable[i] for i in keep]
    probs = [probs[i] for i in keep]
    templates = [top_view_template(pts, nrm, T, TEMPLATE_CELL_RATIO * spec.coarse_voxel_mm) for T in stable]
    arrays = {
        "vertices": np.asarray(mesh.vertices, dtype=np.float64),
        "triangles": np.asarray(mesh.faces, dtype=np.int32),
        "points": pts[fine],
        "normals": nrm[fine],
        "coarse_points": pts[coarse],
        "coarse_normals": nrm[coarse],
        "coarse_fpfh": _fpfh(pts[coarse], nrm[coarse], spec.coarse_voxel_mm),
        "edge_points": edge_p,
        "edge_dirs": edge_d,
        "edge_face_normals": edge_n,
        "diameter": np.array(diameter),
        "stable_poses": np.asarray(stable).reshape(-1, 4, 4),
        "stable_probabilities": np.asarray(probs, dtype=np.float64),
        "template_sizes": np.array([len(t) for t in templates], dtype=np.int64),
        "templates": np.concatenate(templates) if templates else np.zeros((0, 3)),
    }
    grid = closest.build(arrays["vertices"], arrays["triangles"], closest.GRID_REACH_MM, closest.GRID_VOXEL_MM)
    arrays.update(grid.arrays(CLOSEST_PREFIX))
    return arrays


def _assemble(spec: ModelSpec, arrays: dict[str, np.ndarray], key: str, source: str) -> PartModel:
    for a in arrays.values():
        a.setflags(write=False)
    sizes = arrays["template_sizes"]
    splits = np.split(arrays["templates"], np.cumsum(sizes)[:-1]) if len(sizes) else []
    for t in splits:
        t.setflags(write=False)
    model = PartModel(
        spec=spec,
        vertices=arrays["vertices"],
        triangles=arrays["triangles"],
        points=arrays["points"],
        normals=arrays["normals"],
        coarse_points=arrays["coarse_points"],
        coarse_normals=arrays["coarse_normals"],
        coarse_fpfh=arrays["coarse_fpfh"],
        edge_points=arrays["edge_points"],
        edge_dirs=arrays["edge_dirs"],
        edge_face_normals=arrays["edge_face_normals"],
        diameter=float(arrays["diameter"]),
        symmetry_group=symmetry_group(spec.symmetry),
        stable_poses=tuple(np.array(T) for T in arrays["stable_poses"]),
        stable_probabilities=tuple(float(p) for p in arrays["stable_probabilities"]),
        rest_templates=tuple(splits),
        mesh_hash=key,
        source=source,
    )
    model.runtime["closest"] = closest.ClosestPointGrid.from_arrays(arrays, CLOSEST_PREFIX)
    # the first query compiles (or loads from numba's cache) the query loop: here, not in a frame
    closest.closest_points(closest_grid(model), np.zeros((1, 3)))
    mesh_scene(model)
    near_symmetries(model)  # part of the model's preparation, not of matching
    return model


NEAR_SYMMETRY_MM = 1.0  # a half turn that leaves NEAR_SYMMETRY_SHARE % of the surface this close
NEAR_SYMMETRY_SHARE = 90.0
NEAR_SYMMETRY_SAMPLES = 3000


def near_symmetries(model: PartModel) -> tuple[np.ndarray, ...]:
    """Half turns about the part's principal axes that map it almost onto itself but are not
    declared symmetries (4x4, part frame): a plate with one chamfered corner, flipped, differs only
    at the corner. A pose is told from its turned twin only where the camera sees the difference.
    """
    cached = model.runtime.get("near_symmetries")
    if cached is not None:
        return cached
    pts = np.asarray(model.points)
    pts = pts[:: max(1, len(pts) // NEAR_SYMMETRY_SAMPLES)]
    # the exact surface centroid (area-weighted triangles), not the samples': a declared symmetry
    # axis must come out exactly where the recipe puts it; the axes from the uniform samples
    tri = np.asarray(model.vertices)[np.asarray(model.triangles)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    centre = (area[:, None] * tri.mean(axis=1)).sum(axis=0) / area.sum()
    _, axes = np.linalg.eigh(np.cov((pts - centre).T))
    found = []
    for axis in axes.T:
        R = 2.0 * np.outer(axis, axis) - np.eye(3)  # half turn about the axis
        S = np.eye(4)
        S[:3, :3] = R
        S[:3, 3] = centre - R @ centre
        t_mm, r_deg = pose_error(S, np.eye(4), model.symmetry_group)
        if t_mm < 0.5 and r_deg < 1.0:
            continue  # declared: the part looks the same, a pose and its twin are both right
        moved = (pts @ R.T + S[:3, 3]).astype(np.float32)
        d = mesh_scene(model).compute_distance(o3d.core.Tensor(moved)).numpy()
        # most of the surface lands back on itself (a corner feature is a few % of it)
        if float(np.percentile(d, NEAR_SYMMETRY_SHARE)) < NEAR_SYMMETRY_MM:
            found.append(S)
    out = tuple(found)
    model.runtime["near_symmetries"] = out
    return out


def load_model(spec: ModelSpec, cache_dir: Path) -> PartModel:
    """Prepare a part model, from `cache_dir` when the mesh bytes and parameters are unchanged.

    The cache file is written atomically, so concurrent processes never read half a file.
    """
    mesh_bytes = Path(spec.mesh_path).read_bytes()
    key = _spec_key(spec, mesh_bytes)
    cache_dir = Path(cache_dir)
    path = cache_dir / f"{spec.name}-{key[:20]}.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            log.debug("model %s from cache %s", spec.name, path)
            return _assemble(spec, arrays, key, "cache")
        except (OSError, ValueError, KeyError) as exc:
            log.warning("model cache %s unreadable (%s); rebuilding", path, exc)
    mesh = trimesh.load(Path(spec.mesh_path), force="mesh")
    arrays = _build(spec, mesh)
    cache_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cache_dir, suffix=".npz.tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    log.info("model %s built and cached at %s", spec.name, path)
    return _assemble(spec, arrays, key, "built")
