"""The sensor's edge band (how far its mixed pixels reach from a depth step) is measured on a
frame's tall steps. A frame with too few of them says nothing about it: on time of flight the
untuned Z bracket, tilted on its hull face, shows 42-49 outline pixels at tall steps where the
estimate needs 50. Judged with a band of one pixel, its mixed pixels counted as see-through and
the true pose failed. The band the frames before measured (detect.EdgeBandMemory) stands in."""

from __future__ import annotations

import pytest

from perception.detect import OVERSIZE_RATIO, EdgeBandMemory, segment_scene

# time-of-flight single scenes (seed 0) of the bracket on its hull face, too plain to measure
PLAIN = (2, 8)
MEASURED = 3  # ... and one whose tall steps measure the band


def test_the_memory_is_the_median_of_the_last_bands_measured():
    memory = EdgeBandMemory(frames=3)
    assert memory.band_px is None
    for band in (8, 9, 16, 8):  # the first drops out
        memory.remember(band)
    assert memory.band_px == 9


def _segmentation(z_bracket, index: int, unmeasured_band_px=None):
    from sim_drivers import perception_bench as pb

    scene = pb.make_scene(index, "single", z_bracket, "tof", 0)
    return scene, segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS,
                                pb.BELT, OVERSIZE_RATIO * z_bracket.models[0].diameter, z_bracket.models,
                                unmeasured_band_px)


def test_a_frame_too_plain_to_measure_takes_the_band_it_is_given(z_bracket):
    _, measured = _segmentation(z_bracket, MEASURED, unmeasured_band_px=3)
    assert measured.noise.band_measured and measured.noise.edge_band_px > 3  # its own, not the one given
    for index in PLAIN:
        _, plain = _segmentation(z_bracket, index)
        assert not plain.noise.band_measured and plain.noise.edge_band_px == 1
        _, given = _segmentation(z_bracket, index, measured.noise.edge_band_px)
        assert given.noise.edge_band_px == measured.noise.edge_band_px


@pytest.mark.parametrize("index", PLAIN)
def test_with_the_band_of_the_frames_before_a_plain_frame_s_part_is_found(z_bracket, index):
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    def detected(memory):
        scene = pb.make_scene(index, "single", z_bracket, "tof", 0)
        result = D.detect(*_frame(pb, z_bracket, index), z_bracket.models, pb.DETECT_PARAMS, expected_plane=pb.BELT,
                          band_memory=memory)
        scored = pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections], z_bracket)
        return scored["per_part"][0][1], result

    alone, result = detected(EdgeBandMemory())
    assert alone == "rejected", "precondition: rejected with a band of one pixel"
    assert any("free-space violation" in r.reason for r in result.rejections), [r.reason for r in result.rejections]
    memory = EdgeBandMemory()
    D.detect(*_frame(pb, z_bracket, MEASURED), z_bracket.models, pb.DETECT_PARAMS, expected_plane=pb.BELT,
             band_memory=memory)
    assert memory.band_px is not None and memory.band_px > 1  # the measurable frame taught it
    before = memory.band_px
    found, _ = detected(memory)
    assert found == "success"
    assert memory.band_px == before  # a frame that cannot measure teaches nothing


def _frame(pb, z_bracket, index: int):
    scene = pb.make_scene(index, "single", z_bracket, "tof", 0)
    return scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA


ON_ITS_SIDE = (1, 16, 27)  # time-of-flight single scenes (seed 0) of the bracket on a side


def test_a_sheet_on_its_side_is_a_segment_and_the_smeared_fit_finds_it(z_bracket, monkeypatch):
    """Seen edge-on the sheet is strips 5 pixels wide, 40 mm up: nothing of it survives the noisy
    sensor's 5-pixel core erosion, and it was no segment at all (not even a rejection). Its
    foreground is one now, and through the smear it is found."""
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    def outcomes():
        memory = EdgeBandMemory()
        D.detect(*_frame(pb, z_bracket, MEASURED), z_bracket.models, pb.DETECT_PARAMS, expected_plane=pb.BELT,
                 band_memory=memory)
        found = []
        for index in ON_ITS_SIDE:
            scene = pb.make_scene(index, "single", z_bracket, "tof", 0)
            result = D.detect(*_frame(pb, z_bracket, index), z_bracket.models, pb.DETECT_PARAMS,
                              expected_plane=pb.BELT, band_memory=memory)
            scored = pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections], z_bracket)
            found.append((scored["per_part"][0][1], result))
        return found

    with monkeypatch.context() as m:
        m.setattr(D, "THIN_CORE_ERODE_PX", D.NOISY_CORE_ERODE_PX)
        before = outcomes()
        assert all(o == "rejected" and not r.rejections for o, r in before), "precondition: no segment at all"
    after = outcomes()
    assert [o for o, _ in after].count("success") >= len(after) - 1, [o for o, _ in after]
    assert all(o != "accepted_wrong" for o, _ in after)
    assert all("smear_pixels" in d.scores for o, r in after if o == "success" for d in r.detections)  # smeared
