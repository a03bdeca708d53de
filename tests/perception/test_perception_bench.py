"""The benchmark engine (sim_drivers.perception_bench) and `cell bench perception`.

A handful of scenes only: these check the report's shape, the scoring and that the pipeline beats
the open3d baseline on success, with margins that hold over seeds. No wall-clock asserts.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import open3d as o3d
import pytest
from perception_scenes import BLANK, BRACKET, REPO, camera_points, without_top_corners

from cell.config_loader import load_recipe
from cell.vision import model_spec
from perception.geometry import invert, transform_points
from sim_drivers import perception_bench as pb

STATS3 = {"median", "p95", "max"}


@pytest.fixture(scope="module")
def report(model_cache):
    config = pb.BenchConfig(specs=(BLANK, BRACKET), scenes=4, clutter_scenes=1, seed=3, cache_dir=model_cache)
    return pb.run_bench(config)


def test_report_shape(report, tmp_path):
    assert report["profile"] == "structured_light"
    assert report["scenes"] == 5 and report["seed"] == 3
    assert set(report["methods"]) == {"cellctl", "baseline"}
    for m in report["methods"].values():
        for k in ("success_rate", "accepted_wrong_rate", "rejected_rate"):
            assert 0.0 <= m[k] <= 1.0
        assert m["success_rate"] + m["accepted_wrong_rate"] + m["rejected_rate"] == pytest.approx(1.0)
        assert set(m["t_err_mm"]) == STATS3 and set(m["r_err_deg"]) == STATS3
        assert set(m["ms_per_part"]) == {"median", "p95"}
        assert m["ms_per_part"]["median"] > 0
        assert set(m["by_kind"]) == {"single", "clutter"}
        assert set(m["by_part"]) == {BLANK.name, BRACKET.name}
        assert m["stages_ms"]
    assert {"crop", "plane", "voxel", "outliers", "cluster", "segment", "coarse", "fine", "verify"} <= set(
        report["methods"]["cellctl"]["stages_ms"]
    )
    assert report["speedup_vs_baseline"] > 0
    cpu = report["methods"]["cellctl"]["cpu_ms_per_part"]
    assert set(cpu) == {"median", "p95"} and cpu["median"] > 0
    assert "cpu_ms_per_part" not in report["methods"]["baseline"]  # (timed apart: wall only)
    assert set(report["machine_check_s"]) == {"before", "after"} and min(report["machine_check_s"].values()) > 0
    text = pb.format_report(report)
    assert "CPU ms per part" in text and "machine check" in text
    path = tmp_path / "bench.json"
    pb.write_json(report, path)
    assert json.loads(path.read_text())["methods"]["cellctl"]["success_rate"] == report["methods"]["cellctl"]["success_rate"]
    assert "cellctl" in pb.format_report(report)


def test_pipeline_beats_baseline_on_single_parts(report):
    ours = report["methods"]["cellctl"]["by_kind"]["single"]
    base = report["methods"]["baseline"]["by_kind"]["single"]
    assert ours["success_rate"] >= 0.75  # 4/4 measured on seeds 0-3
    assert ours["accepted_wrong_rate"] == 0.0
    assert ours["success_rate"] > base["success_rate"]
    assert report["methods"]["cellctl"]["distractors_accepted"] == 0


def test_scoring_counts_wrong_rejected_and_false_positives(models):
    holder = pb._Models.__new__(pb._Models)
    holder.models = list(models.values())
    holder.by_name = dict(models)
    holder.centroid = {k: np.asarray(v.points).mean(axis=0) for k, v in models.items()}
    holder.add_points = {k: np.asarray(v.points)[:500] for k, v in models.items()}
    T = np.eye(4)
    T[:3, 3] = (450.0, 0.0, 2.5)
    part = pb.TruthObject("part", BLANK.name, T, 1, T[:3, 3].copy())
    far = np.eye(4)
    far[:3, 3] = (300.0, 100.0, 10.0)
    box = pb.TruthObject("distractor", "distractor9", far, 1001, far[:3, 3].copy())
    scene = pb.BenchScene(0, "clutter", [part, box], np.zeros((0, 3)), np.zeros((1, 1)))

    ok = pb.score_scene(scene, [(BLANK.name, T)], holder)
    assert ok["per_part"][0][1] == "success" and ok["false_positives"] == 0
    shifted = T.copy()
    shifted[0, 3] += 2.0
    wrong = pb.score_scene(scene, [(BLANK.name, shifted), (BRACKET.name, far)], holder)
    assert wrong["per_part"][0][1] == "accepted_wrong"
    assert wrong["false_positives"] == 1 and wrong["distractors_accepted"] == 1
    assert pb.score_scene(scene, [], holder)["per_part"][0][1] == "rejected"
    # a symmetric equivalent (quarter turn of the blank) is the same pose
    quarter = T.copy()
    quarter[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert pb.score_scene(scene, [(BLANK.name, quarter)], holder)["per_part"][0][1] == "success"


def test_clutter_scene_places_touching_parts_and_distractors(models, model_cache):
    holder = pb._Models((BLANK, BRACKET), model_cache)
    scene = pb.make_scene(0, "clutter", holder, "structured_light", seed=5)
    assert 3 <= len(scene.parts) <= 6
    assert any(t.kind == "distractor" for t in scene.truth)
    xy = np.array([t.centre[:2] for t in scene.truth])
    assert np.all((xy > pb.PLACE_MIN) & (xy < pb.PLACE_MAX))
    assert np.isfinite(scene.depth).mean() > 0.5


def _cli_args(**kw):
    from cell import bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    argv = []
    for k, v in kw.items():
        for item in v if isinstance(v, list) else [v]:
            argv += [f"--{k.replace('_', '-')}", str(item)]
    return p.parse_args(argv)


def test_cli_bad_paths_exit_2(tmp_path, capsys):
    from cell import bench

    assert bench.run(_cli_args(recipe=str(tmp_path / "nope.yaml"))) == 2
    assert "recipe not found" in capsys.readouterr().err
    assert bench.run(_cli_args(mesh=str(tmp_path / "nope.stl"))) == 2
    assert "mesh not found" in capsys.readouterr().err
    junk = tmp_path / "junk.stl"
    junk.write_text("not a mesh")
    assert bench.run(_cli_args(mesh=str(junk))) == 2


def test_cli_mesh_only_runs(tmp_path, capsys):
    from cell import bench

    out = tmp_path / "r.json"
    args = _cli_args(mesh=str(BRACKET.mesh_path), scenes=1, clutter=0, json=str(out))
    args.no_baseline = True
    assert bench.run(args) == 0
    r = json.loads(out.read_text())
    assert r["models"] == ["l_bracket_80x50x40"] and "baseline" not in r["methods"]
    assert r["methods"]["cellctl"]["parts"] == 1


def test_split_touching_cuts_a_dotted_gap():
    from perception.preprocess import split_touching

    h, w = 60, 100
    mask = np.zeros((h, w), dtype=bool)
    mask[10:50, 10:50] = True
    mask[10:50, 51:90] = True
    mask[10:50:3, 50] = True  # the gap is bridged every third row (mixed / missed pixels)
    pieces = split_touching(np.flatnonzero(mask.ravel()), (h, w), erode_px=1, min_pixels=200)
    assert len(pieces) == 2
    assert sum(len(p) for p in pieces) == mask.sum()
    whole = np.zeros((h, w), dtype=bool)
    whole[10:50, 10:90] = True
    assert len(split_touching(np.flatnonzero(whole.ravel()), (h, w), erode_px=1, min_pixels=200)) == 1


def test_the_truth_check_tells_a_missed_part_from_one_the_data_do_not_support(model_cache):
    """Scored with nothing accepted, every part counts as rejected; the check then asks whether
    its true pose would have passed verification."""
    holder = pb._Models((BLANK, BRACKET), model_cache)
    params = pb.DETECT_PARAMS
    plain = pb.make_scene(0, "single", holder, "structured_light", 0)
    assert pb._truth_check(plain, pb.score_scene(plain, [], holder), holder, params) == (0, 0)
    # time of flight, a bracket on its side: the camera sees the narrow edges of its plates, and
    # 2 mm of edge smear turns every pixel of them into a mixed one. The normal verification fails
    # its true pose, the smeared prediction passes it (perception.smear): a miss, if rejected
    thin = pb.make_scene(21, "single", holder, "tof", 0)
    (truth,) = thin.parts
    assert truth.name == BRACKET.name and abs(truth.T_base_object[2, 1]) > 0.99, "precondition: on its side"
    assert pb._truth_check(thin, pb.score_scene(thin, [], holder), holder, params) == (0, 0)
    # a 4 mm plate under 1.5 mm of noise, the belt cut 1.5 mm up: its outline is not in the data
    plate = model_spec(load_recipe(REPO / "configs" / "parts" / "extra" / "chamfered_plate_80x60x4.yaml"))
    low = pb._Models((plate,), model_cache)
    unseen = pb.make_scene(0, "single", low, "tof", 0)
    assert pb._truth_check(unseen, pb.score_scene(unseen, [], low), low, params) == (1, 0)


def _corners_unseen(scene: pb.BenchScene, model) -> pb.BenchScene:
    """The scene with no returns within 13 mm of the part's four top corners (dark spots, say)."""
    import dataclasses

    (part,) = scene.parts
    depth = without_top_corners(np.asarray(scene.depth, dtype=np.float32), model.vertices, part.T_base_object)
    return dataclasses.replace(scene, depth=depth, points_camera=camera_points(depth))


def test_the_truth_check_tells_a_part_whose_twin_verifies_as_well(model_cache):
    """A plate with one chamfered corner on time of flight: the 10 mm chamfer is smeared into the
    belt, and the pose turned by its near-symmetry verifies about as well as the truth. Where the
    corners show, the returns there tell the truth apart (smear.evidence); with no returns around
    the corners, that part is neither missed nor unsupported by the data: it is ambiguous."""
    plate = model_spec(load_recipe(REPO / "configs" / "parts" / "extra" / "chamfered_plate_80x60x4.yaml"))
    holder = pb._Models((plate,), model_cache)
    for index in (1, 2):
        scene = pb.make_scene(index, "single", holder, "tof", 0)
        assert pb._truth_check(scene, pb.score_scene(scene, [], holder), holder, pb.DETECT_PARAMS) == (0, 0)
    hidden = _corners_unseen(pb.make_scene(1, "single", holder, "tof", 0), holder.models[0])
    assert pb._truth_check(hidden, pb.score_scene(hidden, [], holder), holder, pb.DETECT_PARAMS) == (0, 1)


def test_the_baseline_judges_a_pose_by_the_residuals_its_icp_minimises(holder):
    """ICP from the true pose of a blank (structured light, 0.05 mm of noise): open3d's inlier_rmse,
    point to point to the nearest of the model's samples, is above the recipe's max_rmse, so a
    baseline gated on it rejected its right poses too. The point-to-plane rmse is the noise."""
    scene = pb.make_scene(0, "single", holder, "structured_light", 0)
    (part,) = scene.parts
    model = holder.by_name[part.name]
    points = transform_points(pb.T_BASE_CAMERA, scene.points_camera)
    points = points[points[:, 2] > 1.5]  # above the belt (z = 0)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, _, target = pb._baseline_targets(model)
    reg = o3d.pipelines.registration
    icp = reg.registration_icp(source, target, 1.2, invert(part.T_base_object),
                               reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=50))
    assert icp.inlier_rmse > model.spec.max_rmse_mm, "precondition: point to point, the samples' spacing shows"
    assert pb._point_to_plane_rmse(source, target, icp) < 0.1
