"""Generate the demo part meshes (binary STL, millimetres) with CSG booleans.

Run: python scripts/make_meshes.py   (needs trimesh + manifold3d: pip install -e '.[meshgen]')
The generated files are committed, so users never need to run this; it documents how they were made.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

OUT = Path(__file__).resolve().parents[1] / "configs" / "parts" / "meshes"


def _hole(diameter: float, length: float, xyz: tuple[float, float, float], axis: str = "z"):
    cyl = trimesh.creation.cylinder(radius=diameter / 2, height=length, sections=64)
    if axis == "x":
        cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    elif axis == "y":
        cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    cyl.apply_translation(xyz)
    return cyl


def _box(extents, center):
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(center)
    return box


def blank() -> trimesh.Trimesh:
    """100 x 100 x 5 mm blank, centre hole 20 mm, four 8 mm corner holes; origin at its centroid."""
    plate = _box((100, 100, 5), (0, 0, 0))
    holes = [_hole(20, 10, (0, 0, 0))] + [
        _hole(8, 10, (sx * 35, sy * 35, 0)) for sx in (-1, 1) for sy in (-1, 1)
    ]
    return plate.difference(trimesh.util.concatenate(holes), engine="manifold")


def l_bracket() -> trimesh.Trimesh:
    """80 x 50 mm base (5 mm) with a 40 mm flange at -x; origin at the base's bottom centre."""
    base = _box((80, 50, 5), (0, 0, 2.5))
    flange = _box((6, 50, 40), (-37, 0, 20))
    body = base.union(flange, engine="manifold")
    holes = [_hole(8, 12, (10, sy * 12, 2.5)) for sy in (-1, 1)] + [_hole(10, 12, (-37, 0, 27), "x")]
    return body.difference(trimesh.util.concatenate(holes), engine="manifold")


def _extrude(outline_xy, height: float) -> trimesh.Trimesh:
    """Prism over a polygon that is fanned from its first vertex (convex, counter-clockwise), from
    z = -height/2 to +height/2. No CSG: needs only trimesh."""
    p = np.asarray(outline_xy, dtype=float)
    n = len(p)
    verts = np.vstack([np.c_[p, np.full(n, -height / 2)], np.c_[p, np.full(n, height / 2)]])
    faces = []
    for i in range(1, n - 1):
        faces.append((0, i + 1, i))  # bottom, facing -z
        faces.append((n, n + i, n + i + 1))  # top, facing +z
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, n + j), (i, n + j, n + i)]
    mesh = trimesh.Trimesh(verts, np.asarray(faces), process=True)
    mesh.fix_normals()
    return mesh


def chamfered_plate() -> trimesh.Trimesh:
    """80 x 60 x 4 mm plate with one 10 mm corner chamfer; origin at its bounding-box centre.

    Near-symmetric: without the chamfer a half turn about z or a flip about x or y would map it
    onto itself; with it only the chamfer tells the poses apart (a test for flipped poses).
    """
    a, b, c = 40.0, 30.0, 10.0
    return _extrude([(-a, -b), (a, -b), (a, b - c), (a - c, b), (-a, b)], 4.0)


def stepped_block() -> trimesh.Trimesh:
    """70 x 45 mm block, 15 mm high with a 30 mm long step to 35 mm at one end (an L profile in x-z,
    45 mm deep along y); origin at its bounding-box centre. No symmetry, no holes: a solid part
    with a tall and a low top, of another character than the plates and the thin-flanged bracket
    (an untuned part: benched from the bare mesh, --mesh, with no recipe)."""
    profile = np.array([(-35, 0), (35, 0), (35, 35), (5, 35), (5, 15), (-35, 15)], dtype=float)
    cap = [(0, 1, 4), (0, 4, 5), (1, 2, 3), (1, 3, 4)]  # the L as two convex quads sharing 1-4
    return _prism_along_y(profile, cap, 45.0)


def z_bracket() -> trimesh.Trimesh:
    """A sheet-metal Z bracket, 3 mm thick: a 30 mm foot, a 25 mm web, a 20 mm top flange (47 mm in
    all along x), 40 mm deep along y; origin at its bounding-box centre. Thin faces everywhere (a
    3 mm edge is 5 pixels at the bench's 600 mm), and the flanges' lengths differ, so no half turn
    maps it onto itself: made late as an untuned part, benched from the bare mesh (--mesh)."""
    t = 3.0
    profile = np.array([(0, 0), (30, 0), (30, 25 - t), (47, 25 - t), (47, 25), (30 - t, 25), (30 - t, t), (0, t)],
                       dtype=float)
    # the Z as six triangles between its own corners (counter-clockwise in x-z)
    cap = [(0, 1, 6), (0, 6, 7), (1, 2, 6), (2, 5, 6), (2, 3, 4), (2, 4, 5)]
    return _prism_along_y(profile, cap, 40.0)


def _prism_along_y(profile: np.ndarray, cap: list[tuple[int, int, int]], depth: float) -> trimesh.Trimesh:
    """The x-z profile (triangulated by cap) extruded along y over depth, centred on its bounding box."""
    n = len(profile)
    verts = np.vstack([np.c_[profile[:, 0], np.full(n, y), profile[:, 1]] for y in (-depth / 2, depth / 2)])
    faces = cap + [(a + n, c + n, b + n) for a, b, c in cap]
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, n + i, j), (j, n + i, n + j)]
    mesh = trimesh.Trimesh(verts, np.asarray(faces), process=True)
    mesh.fix_normals()
    mesh.apply_translation(-mesh.bounding_box.centroid)
    return mesh


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for name, make in (
        ("blank_100x100x5", blank),
        ("l_bracket_80x50x40", l_bracket),
        ("chamfered_plate_80x60x4", chamfered_plate),
        ("stepped_block_70x45x35", stepped_block),
        ("z_bracket_47x40x25", z_bracket),
    ):
        mesh = make()
        assert mesh.is_watertight, name
        path = OUT / f"{name}.stl"
        mesh.export(path)
        print(f"{path.name}: {len(mesh.faces)} faces, extents {mesh.extents.round(2)} mm")


if __name__ == "__main__":
    main()
