"""The footprint search of perception.carve: its batched FFT correlation against the sum it stands
for, and the placement it finds for a footprint stamped into a raster."""

from __future__ import annotations

import numpy as np
import pytest

from perception import carve


def _brute_explained(occupied: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Cells explained at every offset where the kernel lies wholly inside the raster."""
    a, b = kernel.shape
    h, w = occupied.shape
    out = np.zeros((h - a + 1, w - b + 1))
    for i in range(h - a + 1):
        for j in range(w - b + 1):
            out[i, j] = float((occupied[i : i + a, j : j + b] * kernel).sum())
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("raster", [(37, 29), (12, 29)])  # the second is shorter than the batch's padding
def test_the_batched_correlation_is_the_sum_over_each_footprint(seed, raster):
    rng = np.random.default_rng(seed)
    occupied = (rng.random(raster) < 0.6).astype(np.float32)
    # kernels of different sizes in one zero-padded batch, with holes (-1) inside the solid (+1)
    sizes = [(9, 7), (14, 5), (6, 13)]
    batch = np.zeros((len(sizes), 14, 13), dtype=np.float32)
    for k, (a, b) in enumerate(sizes):
        batch[k, :a, :b] = np.where(rng.random((a, b)) < 0.2, -1.0, 1.0)
    fits = [k for k, (a, b) in enumerate(sizes) if a <= raster[0] and b <= raster[1]]
    explained = carve._explained(np.fft.rfft2(occupied), occupied.shape,
                                 carve._kernel_spectra(batch[fits], occupied.shape))
    for e, k in zip(explained, fits, strict=True):
        a, b = sizes[k]
        expected = _brute_explained(occupied, batch[k, :a, :b])
        np.testing.assert_array_equal(e[: expected.shape[0], : expected.shape[1]], expected)


def test_a_stamped_footprint_is_found_where_it_was_stamped(models):
    blank = models["blank_100x100x5"]
    batches = carve._batches(blank)
    fp = batches[0].footprints[3]  # the first resting pose turned by 15 degrees
    occupied = np.zeros((fp.solid.shape[0] + 40, fp.solid.shape[1] + 25), dtype=np.float32)
    occupied[17 : 17 + fp.solid.shape[0], 9 : 9 + fp.solid.shape[1]] = fp.solid
    placement = carve._best_placement(occupied, [blank])
    assert placement is not None
    assert placement.score == pytest.approx(1.0)
    assert placement.explained == fp.cells
    assert placement.offset == (17, 9)


def test_of_tied_offsets_the_middle_one_is_taken():
    explained = np.zeros((5, 9))
    explained[2, 3:8] = 7.0  # a footprint sliding along a plateau of equal counts
    explained[4, 0] = 6.0
    assert carve._middle_of_best(explained) == (2, 5)
    explained[0, 0] = 8.0
    assert carve._middle_of_best(explained) == (0, 0)


def test_prepared_models_carve_their_first_frame_without_building_footprints(model_cache, monkeypatch):
    """Model preparation builds the footprints, so the first cluttered frame does not pay for them."""
    from perception_scenes import REPO

    from cell.config_loader import load_recipe
    from cell.vision import model_spec
    from perception.detect import prepare_models
    from perception.models import load_model

    models = [load_model(model_spec(load_recipe(p)), model_cache)
              for p in sorted((REPO / "configs" / "parts").glob("*.yaml"))]
    for m in models:
        m.runtime.pop(("carve_batches", carve.CELL_MM, carve.YAW_STEP_DEG), None)
    prepare_models(models)

    def built(*_args):
        raise AssertionError("a footprint was built on a frame")

    monkeypatch.setattr(carve, "_footprint", built)
    for m in models:
        assert len(carve._batches(m)) == len(m.stable_poses)
