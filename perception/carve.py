"""Model-driven split of a cluster that no gap divides: parts pressed flush against each other.

Two blanks of the same height touching along a whole side leave no gap for the belt to show
through, so the depth image shows one 200 x 100 mm plate and the image split (split_touching)
finds nothing to cut. Only the models can tell where one part ends: a part's top-view footprint,
holes included, fits the cluster's footprint well only where a part really lies (a blank shifted
off its place puts solid where the scene has holes and holes where it is solid).

Greedy: for every model, resting pose and yaw, the footprint is correlated with the cluster's
occupancy raster over all xy offsets at once (FFT); the placement that explains the most cells
with a score of at least MIN_SCORE is carved out, and the search repeats on what is left while
that is still larger than any model. The pieces then go through the normal matching and
verification; carving only decides which pixels are matched together, never a pose.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.signal import fftconvolve

from perception.coarse import plane_frame
from perception.geometry import invert, transform_points
from perception.types import PartModel, Plane

CELL_MM = 2.0
YAW_STEP_DEG = 5.0
# (cells explained - holes covered) / footprint cells; a blank one cell (2 mm) off scores ~0.8
MIN_SCORE = 0.85
MAX_PARTS = 8  # carvings per cluster


@dataclass(frozen=True)
class _Footprint:
    solid: np.ndarray  # (a, b) bool: cells the part covers seen from above
    holes: np.ndarray  # (a, b) bool: enclosed cells it leaves open (through-holes)
    carve: np.ndarray  # (a, b) bool: solid and holes grown by a cell, what a placement claims
    cells: int


def _footprints(model: PartModel) -> list[_Footprint]:
    """The model's top-view footprint for every resting pose and yaw step, built once per model."""
    key = ("carve_footprints", CELL_MM, YAW_STEP_DEG)
    cached = model.runtime.get(key)
    if cached is not None:
        return cached
    out = []
    for T_rest_part in model.stable_poses:
        xy = (model.points @ T_rest_part[:3, :3].T)[:, :2]
        xy -= xy.mean(axis=0)
        for yaw in np.radians(np.arange(0.0, 360.0, YAW_STEP_DEG)):
            c, s = np.cos(yaw), np.sin(yaw)
            r = xy @ np.array([[c, s], [-s, c]])
            ij = np.floor((r - r.min(axis=0)) / CELL_MM).astype(np.int64) + 1
            solid = np.zeros(tuple(ij.max(axis=0) + 2), dtype=bool)
            solid[ij[:, 0], ij[:, 1]] = True
            solid = ndimage.binary_closing(solid, border_value=0)  # sampling gaps, not holes
            filled = ndimage.binary_fill_holes(solid)
            carve = ndimage.binary_dilation(filled)
            out.append(_Footprint(solid, filled & ~solid, carve, int(solid.sum())))
    model.runtime[key] = out
    return out


@dataclass(frozen=True)
class _Placement:
    explained: float
    score: float
    footprint: _Footprint
    offset: tuple[int, int]  # footprint cell (0, 0) sits on this raster cell


def _best_placement(occupied: np.ndarray, models: Sequence[PartModel]) -> _Placement | None:
    best = None
    for model in models:
        for fp in _footprints(model):
            if fp.solid.shape[0] > occupied.shape[0] or fp.solid.shape[1] > occupied.shape[1]:
                continue
            # correlation: flip the kernel for a convolution; 'valid' = footprint wholly inside
            on = fftconvolve(occupied, fp.solid[::-1, ::-1].astype(np.float32), mode="valid")
            over_holes = fftconvolve(occupied, fp.holes[::-1, ::-1].astype(np.float32), mode="valid")
            explained = on - over_holes
            k = int(np.argmax(explained))
            i, j = np.unravel_index(k, explained.shape)
            value = float(explained[i, j])
            score = value / fp.cells
            if score >= MIN_SCORE and (best is None or value > best.explained):
                best = _Placement(value, score, fp, (int(i), int(j)))
    return best


def carve(
    pixels: np.ndarray,
    points_base: np.ndarray,
    plane: Plane,
    models: Sequence[PartModel],
    extent_mm: Callable[[np.ndarray], float],
    max_extent_mm: float,
) -> list[np.ndarray]:
    """Split one cluster's pixels (with their base-frame points) into parts by model footprints.

    extent_mm: callable, points -> footprint extent (mm), the size test of the caller. Returns
    the carved pieces and, last, what is left (if anything); a single piece (the input) when no
    placement scores well enough.
    """
    T_base_plane = plane_frame(plane, points_base.mean(axis=0))
    xy = transform_points(invert(T_base_plane), points_base)[:, :2]
    origin = xy.min(axis=0) - CELL_MM
    ij = np.floor((xy - origin) / CELL_MM).astype(np.int64)
    shape = tuple(ij.max(axis=0) + 2)
    left = np.ones(len(pixels), dtype=bool)
    pieces = []
    for _ in range(MAX_PARTS):
        if not left.any() or extent_mm(points_base[left]) <= max_extent_mm:
            break
        occupied = np.zeros(shape, dtype=np.float32)
        occupied[ij[left, 0], ij[left, 1]] = 1.0
        placement = _best_placement(occupied, models)
        if placement is None:
            break
        fp, (oi, oj) = placement.footprint, placement.offset
        a, b = ij[:, 0] - oi, ij[:, 1] - oj
        inside = (a >= 0) & (a < fp.carve.shape[0]) & (b >= 0) & (b < fp.carve.shape[1])
        claimed = np.zeros(len(pixels), dtype=bool)
        claimed[inside] = fp.carve[a[inside], b[inside]]
        claimed &= left
        if not claimed.any():
            break
        pieces.append(pixels[claimed])
        left &= ~claimed
    if not pieces:
        return [pixels]
    if left.any():
        pieces.append(pixels[left])
    return pieces
