"""Model-driven split of a cluster that no gap divides: parts pressed flush against each other.

Two blanks of the same height touching along a whole side leave no gap for the belt to show
through, so the depth image shows one 200 x 100 mm plate and the image split (split_touching)
finds nothing to cut. Only the models can tell where one part ends: a part's top-view footprint,
holes included, fits the cluster's footprint well only where a part really lies (a blank shifted
off its place puts solid where the scene has holes and holes where it is solid).

Greedy: for every model, resting pose and yaw, the footprint is correlated with the cluster's
occupancy raster over all xy offsets at once (FFT, all yaws of a resting pose in one batch); the
placement that explains the most cells with a score of at least MIN_SCORE is carved out (of a
footprint's tied offsets the middle one), and the search repeats on what is left while that is
still larger than any model. The pieces then go through the normal matching and
verification; carving only decides which pixels are matched together, never a pose.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import fft, ndimage

from perception.coarse import plane_frame
from perception.geometry import invert, transform_points
from perception.types import PartModel, Plane

CELL_MM = 2.0
YAW_STEP_DEG = 5.0
# (cells explained - holes covered) / footprint cells; a blank one cell (2 mm) off scores ~0.8
MIN_SCORE = 0.85
MAX_PARTS = 8  # carvings per cluster
FFT_WORKERS = 1  # one thread per FFT, as perception.sweep's (where the second process runs, it has the other core)


@dataclass(frozen=True)
class _Footprint:
    solid: np.ndarray  # (a, b) bool: cells the part covers seen from above
    holes: np.ndarray  # (a, b) bool: enclosed cells it leaves open (through-holes)
    carve: np.ndarray  # (a, b) bool: solid and holes grown by a cell, what a placement claims
    cells: int


@dataclass(frozen=True)
class _Batch:
    """The footprints of one resting pose at every yaw, and their kernels stacked for one FFT."""

    footprints: tuple[_Footprint, ...]
    kernels: np.ndarray  # (yaws, A, B) float32: +1 solid, -1 hole, 0 beyond a footprint's own (a, b)


def _footprint(xy: np.ndarray, yaw: float) -> _Footprint:
    c, s = np.cos(yaw), np.sin(yaw)
    r = xy @ np.array([[c, s], [-s, c]])
    ij = np.floor((r - r.min(axis=0)) / CELL_MM).astype(np.int64) + 1
    solid = np.zeros(tuple(ij.max(axis=0) + 2), dtype=bool)
    solid[ij[:, 0], ij[:, 1]] = True
    solid = ndimage.binary_closing(solid, border_value=0)  # sampling gaps, not holes
    filled = ndimage.binary_fill_holes(solid)
    carve = ndimage.binary_dilation(filled)
    return _Footprint(solid, filled & ~solid, carve, int(solid.sum()))


def prepare(model: PartModel) -> None:
    """Build the model's footprints now (model preparation), not on the first frame that carves."""
    _batches(model)


def _batches(model: PartModel) -> list[_Batch]:
    """The model's top-view footprints for every resting pose and yaw step, built once per model."""
    key = ("carve_batches", CELL_MM, YAW_STEP_DEG)
    cached = model.runtime.get(key)
    if cached is not None:
        return cached
    out = []
    for T_rest_part in model.stable_poses:
        xy = (model.points @ T_rest_part[:3, :3].T)[:, :2]
        xy -= xy.mean(axis=0)
        fps = tuple(_footprint(xy, yaw) for yaw in np.radians(np.arange(0.0, 360.0, YAW_STEP_DEG)))
        shape = np.max([fp.solid.shape for fp in fps], axis=0)
        kernels = np.zeros((len(fps), *shape), dtype=np.float32)
        for k, fp in enumerate(fps):
            a, b = fp.solid.shape
            kernels[k, :a, :b] = fp.solid.astype(np.float32) - fp.holes.astype(np.float32)
        out.append(_Batch(fps, kernels))
    model.runtime[key] = out
    return out


@dataclass(frozen=True)
class _Placement:
    explained: float
    score: float
    footprint: _Footprint
    offset: tuple[int, int]  # footprint cell (0, 0) sits on this raster cell


def _kernel_spectra(kernels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The kernels' rfft2 at the raster's shape (padding them with zeros)."""
    return fft.rfft2(kernels, s=shape, axes=(1, 2), workers=FFT_WORKERS)


def _explained(occupied_spectrum: np.ndarray, shape: tuple[int, int], kernel_spectra: np.ndarray) -> np.ndarray:
    """(yaws, H, W) cells explained (solid over occupied minus holes over occupied) with each
    kernel's cell (0, 0) on each raster cell; kernel_spectra from _kernel_spectra at `shape`.

    Circular correlation at the raster's own size: for an offset where the footprint lies wholly
    inside the raster (the only ones read), no index wraps. Solid and holes in one signed kernel,
    as the correlation is linear; the counts are whole, so rounding removes the FFT's noise.
    """
    corr = fft.irfft2(occupied_spectrum[None] * np.conj(kernel_spectra), s=shape, axes=(1, 2), workers=FFT_WORKERS)
    return np.rint(corr)


def _middle_of_best(explained: np.ndarray) -> tuple[int, int]:
    """The offset of most cells explained; of several tied ones, the one nearest their mean: a
    footprint that slides along a plateau of equal counts is best placed in the middle of it."""
    best = explained.max()
    ii, jj = np.nonzero(explained == best)
    if len(ii) == 1:
        return int(ii[0]), int(jj[0])
    k = int(np.argmin((ii - ii.mean()) ** 2 + (jj - jj.mean()) ** 2))
    return int(ii[k]), int(jj[k])


def _best_placement(
    occupied: np.ndarray, models: Sequence[PartModel], spectra: dict | None = None
) -> _Placement | None:
    """The placement that explains the most cells (at least MIN_SCORE of its footprint); of a
    footprint's tied offsets the middle one, of tied footprints the first.

    spectra: per batch, the footprints that fit this raster's shape, their kernels' spectra and
    where each lies wholly inside the raster; one carve() keeps it across its repeats (the
    raster's shape does not change there).
    """
    spectra = {} if spectra is None else spectra
    best = None
    h, w = occupied.shape
    spectrum = fft.rfft2(occupied)
    for model in models:
        for batch in _batches(model):
            if id(batch) not in spectra:
                spectra[id(batch)] = _fitting(batch, (h, w))
            fits, kernel_spectra, inside, cells = spectra[id(batch)]
            if not fits:
                continue
            # every footprint's best count at once; the offsets only for the one chosen
            explained = np.where(inside, _explained(spectrum, (h, w), kernel_spectra), -np.inf)
            most = explained.reshape(len(fits), -1).max(axis=1)
            eligible = np.flatnonzero(most >= MIN_SCORE * cells)
            if not len(eligible):
                continue
            e = eligible[np.argmax(most[eligible])]  # of tied footprints the first
            if best is not None and most[e] <= best.explained:
                continue
            fp = batch.footprints[fits[e]]
            i, j = _middle_of_best(explained[e, : h - fp.solid.shape[0] + 1, : w - fp.solid.shape[1] + 1])
            best = _Placement(float(most[e]), float(most[e]) / fp.cells, fp, (i, j))
    return best


def _fitting(batch: _Batch, shape: tuple[int, int]) -> tuple[list[int], np.ndarray | None, np.ndarray | None,
                                                              np.ndarray | None]:
    """The footprints of a batch that fit a raster of this shape, their kernels' spectra at it,
    (footprints, H, W) where each footprint's cell (0, 0) can go with the footprint wholly inside,
    and their cell counts."""
    h, w = shape
    fits = [k for k, fp in enumerate(batch.footprints) if fp.solid.shape[0] <= h and fp.solid.shape[1] <= w]
    if not fits:
        return fits, None, None, None
    inside = np.zeros((len(fits), h, w), dtype=bool)
    for n, k in enumerate(fits):
        a, b = batch.footprints[k].solid.shape
        inside[n, : h - a + 1, : w - b + 1] = True
    cells = np.array([batch.footprints[k].cells for k in fits])
    return fits, _kernel_spectra(batch.kernels[fits], shape), inside, cells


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
    spectra: dict = {}  # the footprints' spectra at this raster's shape, for every repeat
    for _ in range(MAX_PARTS):
        if not left.any() or extent_mm(points_base[left]) <= max_extent_mm:
            break
        occupied = np.zeros(shape, dtype=np.float32)
        occupied[ij[left, 0], ij[left, 1]] = 1.0
        placement = _best_placement(occupied, models, spectra)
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
