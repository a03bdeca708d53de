"""A 3 mm sheet seen edge-on: the untuned Z bracket lying on its side shows the camera its Z profile,
strips 5 pixels wide. A stereo sensor's mixed pixels reach 3 pixels from a depth step, so the depth
comparison keeps none of them, and every such pose was rejected for want of visible pixels, the
true one too. There the pose is judged by its outline and surface fit (verify.outline_only), and
the camera must not see past the model farther than its mixed pixels reach from the surface it
saw: the bracket half turned 10 mm along its web, its foot where the top flange was, is caught by
that and by nothing else where neighbours hide the flange ends."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from perception_scenes import REPO, bench_outcomes

from perception import verify
from perception.types import Camera, Plane
from perception.verify import MIN_VISIBLE_PIXELS, Rendering, compare_depth

Z_BRACKET = REPO / "configs" / "parts" / "meshes" / "z_bracket_47x40x25.stl"
# single stereo scenes with the bracket on one of its sides (its two stable faces at 0.104 each)
ON_ITS_SIDE = {0: (36, 43, 58), 1: (20, 36, 38), 2: (4, 5, 19)}


@pytest.fixture(scope="module")
def z_bracket(model_cache):
    from sim_drivers import perception_bench as pb

    return pb._Models([pb.spec_from_mesh(Z_BRACKET)], model_cache)


def _strip_rendering(width_px: int = 5, length_px: int = 60, depth_mm: float = 500.0) -> Rendering:
    R = np.full((20, length_px + 10), np.inf)
    R[8 : 8 + width_px, 5 : 5 + length_px] = depth_mm
    return Rendering(0, 0, R, np.ones_like(R))


BELT = Plane(np.array([0.0, 0.0, -1.0]), 540.0)  # in the camera frame: 540 mm away, facing it
CAMERA = Camera(fx=500.0, fy=500.0, cx=35.0, cy=10.0, width=70, height=20)


def _observed(R: np.ndarray, belt_mm: float) -> np.ndarray:
    return np.where(np.isfinite(R), R, belt_mm)


def test_a_strip_narrower_than_the_band_leaves_the_depth_nothing_to_judge():
    rendering = _strip_rendering()
    observed = _observed(rendering.depth, 540.0)
    assert compare_depth(rendering, observed, CAMERA, 1.5, 1, BELT)["depth_core_pixels"] > MIN_VISIBLE_PIXELS
    scores = compare_depth(rendering, observed, CAMERA, 1.5, 3, BELT)
    assert scores["depth_core_pixels"] < MIN_VISIBLE_PIXELS
    assert scores["seen_past_share"] == 0.0


def test_the_camera_seeing_past_a_strip_counts_only_beyond_the_mixed_pixels():
    rendering = _strip_rendering()
    observed = _observed(rendering.depth, 540.0)
    # the sensor narrows the strip by a pixel each side: mixed pixels, not evidence against it
    observed[8, :] = observed[12, :] = 540.0
    assert compare_depth(rendering, observed, CAMERA, 1.5, 3, BELT)["seen_past_share"] == 0.0
    # the strip's last 20 pixels are not there at all: the camera saw the belt where the model is
    observed[8:13, 45:65] = 540.0
    share = compare_depth(rendering, observed, CAMERA, 1.5, 3, BELT)["seen_past_share"]
    # all but the 3 columns next to the end it saw (the band) count: 17 of 60 columns
    assert share == pytest.approx(17 / 60)


def _without_outline_judging(m):
    from perception import detect as D

    limits = D.frame_limits
    m.setattr(D, "frame_limits", lambda *a, **k: replace(limits(*a, **k), outline_judges_edges_only=False))


@pytest.mark.parametrize("seed", sorted(ON_ITS_SIDE))
def test_a_sheet_seen_edge_on_is_found_by_its_outline(z_bracket, monkeypatch, seed):
    from sim_drivers import perception_bench as pb

    def outcomes():
        found = []
        for index in ON_ITS_SIDE[seed]:
            result, _, by_object = bench_outcomes(pb.make_scene(index, "single", z_bracket, "stereo", seed), z_bracket,
                                                  seed)
            found.append((*by_object.values(), result))
        return found

    with monkeypatch.context() as m:
        _without_outline_judging(m)
        before = outcomes()
        assert any(o == "rejected" for o, _ in before), "precondition: rejected with the depth alone to judge"
        assert all(o != "accepted_wrong" for o, _ in before)
    after = outcomes()
    assert [o for o, _ in after].count("success") >= len(after) - 1, [o for o, _ in after]
    assert all(o != "accepted_wrong" for o, _ in after)
    judged_by_outline = [d for o, r in after if o == "success" for d in r.detections if d.scores["outline_only"]]
    assert judged_by_outline, "at least one was found on its outline alone"
    assert all(d.scores["depth_core_pixels"] < MIN_VISIBLE_PIXELS for d in judged_by_outline)


@pytest.mark.parametrize("index", [24, 27])
def test_judged_by_its_outline_a_sheet_is_never_accepted_half_turned(z_bracket, monkeypatch, index):
    """Stereo clutter, seed 0: beside neighbours that hide its flange ends, the bracket half turned
    about its web (10 mm off, 180 deg) has as good an outline as the truth (coverage 0.93 and
    0.99); only the camera seeing past its foot tells it."""
    from sim_drivers import perception_bench as pb

    def outcomes():
        return list(bench_outcomes(pb.make_scene(index, "clutter", z_bracket, "stereo", 0), z_bracket)[2].values())

    with monkeypatch.context() as m:
        m.setattr(verify, "_seen_past_share", lambda *args: 0.0)
        assert "accepted_wrong" in outcomes(), "precondition: accepted half turned on its outline alone"
    found = outcomes()
    assert "accepted_wrong" not in found and "success" in found, found
