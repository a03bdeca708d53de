"""Benchmark the perception pipeline on demo-cell scenes with ground truth.

Run: .venv/bin/python tests/perception/bench_perception.py [--seeds 20] [--profile structured_light]
Prints per-scene errors and the median / p95 of errors and per-stage times.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from perception_scenes import BLANK, BRACKET, CAMERA, DEMO_PARAMS, T_BASE_CAMERA, demo_scene  # noqa: E402

from perception.detect import detect  # noqa: E402
from perception.geometry import pose_error  # noqa: E402
from perception.models import load_model  # noqa: E402
from perception.types import Plane  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--profile", default="structured_light")
    ap.add_argument("--strategy", default="auto")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument(
        "--legacy-order", action="store_true", help="also time crop -> voxel -> SOR -> plane -> cluster on the full ROI"
    )
    args = ap.parse_args()
    cache = Path(tempfile.gettempdir()) / "cellctl-perception-bench"
    models = [load_model(s, cache) for s in (BLANK, BRACKET)]
    by_name = {m.name: m for m in models}
    belt = Plane(np.array([0.0, 0.0, 1.0]), 0.0)
    from dataclasses import replace

    params = replace(DEMO_PARAMS, coarse_strategy=args.strategy)
    rows = []
    stage_ms: dict[str, list[float]] = {}
    for part in by_name:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            sc = demo_scene(part, seed, args.profile)
            t0 = time.perf_counter()
            res = detect(sc.points_camera, sc.depth, CAMERA, T_BASE_CAMERA, models, params, expected_plane=belt)
            wall = (time.perf_counter() - t0) * 1e3
            for k, v in res.timings_ms.items():
                stage_ms.setdefault(k, []).append(v)
            if res.detections:
                d = res.detections[0]
                et, er = pose_error(d.T_base_part, sc.T_base_part, by_name[part].symmetry_group)
                ok_type = d.part_name == part
            else:
                et = er = float("inf")
                ok_type = False
            rows.append((part, seed, ok_type, et, er, wall, len(res.detections), len(res.rejections)))
            if args.verbose or not ok_type or et > 0.1 or er > 0.1:
                rej = "; ".join(f"{r.best_part}: {r.reason}" for r in res.rejections)
                print(f"{part:20s} seed {seed:4d} type_ok={ok_type} t={et:.4f} mm r={er:.4f} deg {wall:.0f} ms {rej}")
    print(f"\nprofile {args.profile}, strategy {args.strategy}, {len(rows)} scenes")
    for part in by_name:
        r = [x for x in rows if x[0] == part]
        et = np.array([x[3] for x in r])
        er = np.array([x[4] for x in r])
        ok = sum(x[2] for x in r)
        print(
            f"{part:20s} type ok {ok}/{len(r)}  t mm median {np.median(et):.4f} p95 {np.percentile(et, 95):.4f} "
            f"max {et.max():.4f} | r deg median {np.median(er):.4f} p95 {np.percentile(er, 95):.4f} max {er.max():.4f}"
        )
    print("stage ms (median / p95 over scenes):")
    for k, v in stage_ms.items():
        print(f"  {k:10s} {np.median(v):7.1f} {np.percentile(v, 95):7.1f}")
    if args.legacy_order:
        legacy_order(args, params)


def legacy_order(args, params) -> None:
    """The textbook order on the whole ROI, for comparison with detect's belt-first order."""
    from perception import preprocess

    ms: dict[str, list[float]] = {}
    for seed in range(args.first_seed, args.first_seed + min(args.seeds, 5)):
        sc = demo_scene(BLANK.name, seed, args.profile)
        t = [time.perf_counter()]
        pts, _ = preprocess.crop_to_roi(sc.points_camera, T_BASE_CAMERA, params.roi_min, params.roi_max)
        t.append(time.perf_counter())
        vox = preprocess.voxel_downsample(pts, params.voxel_mm)
        t.append(time.perf_counter())
        vox = preprocess.remove_statistical_outliers(vox)
        t.append(time.perf_counter())
        plane = preprocess.fit_plane(vox, params.plane_distance_mm, params.seed, params.plane_iterations)
        left = preprocess.remove_plane(vox, plane, params.plane_distance_mm)
        t.append(time.perf_counter())
        preprocess.cluster(left, params.cluster_distance_mm, params.min_cluster_points, plane)
        t.append(time.perf_counter())
        for k, a, b in zip(("crop", "voxel", "outliers", "plane", "cluster"), t[:-1], t[1:], strict=True):
            ms.setdefault(k, []).append((b - a) * 1e3)
        ms.setdefault("total", []).append((t[-1] - t[0]) * 1e3)
    print("legacy order (crop -> voxel -> SOR -> plane -> cluster), median ms:")
    for k, v in ms.items():
        print(f"  {k:10s} {np.median(v):7.1f}")


if __name__ == "__main__":
    main()
