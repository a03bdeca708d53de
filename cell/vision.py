"""The controller's view of perception: recipes in, the detection of the part at the station out.

Builds perception's model specs from the part recipes once (cached on disk by mesh hash), converts a
driver frame to plain arrays, runs the pipeline in a worker thread, and picks the detection at the
scan station (a neighbouring part at the image edge is someone else's turn).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cell.config import CellConfig, Recipe
from drivers.types import PointCloudFrame
from perception.ahead import AheadWorker
from perception.detect import DetectParams, EdgeBandMemory, detect, prepare_models
from perception.models import ModelSpec, load_model
from perception.types import Camera

log = logging.getLogger(__name__)


def model_spec(recipe: Recipe) -> ModelSpec:
    return ModelSpec(
        name=recipe.name,
        mesh_path=recipe.mesh_path,
        symmetry=tuple((tuple(g.axis), g.order) for g in recipe.symmetry),
        model_points=recipe.sampling.model_points,
        coarse_voxel_mm=recipe.sampling.coarse_voxel,
        fine_voxel_mm=recipe.sampling.fine_voxel,
        min_inlier_ratio=recipe.acceptance.min_inlier_ratio,
        max_free_space_violation=recipe.acceptance.max_free_space_violation,
        max_hidden_behind=recipe.acceptance.max_hidden_behind,
        min_normal_agreement=recipe.acceptance.min_normal_agreement,
        max_rmse_mm=recipe.acceptance.max_rmse,
        min_fitness=recipe.acceptance.min_fitness,
    )


@dataclass(frozen=True)
class StationMatch:
    """Outcome of matching one capture: the chosen detection (or None) and why."""

    detection: object | None  # perception.detect.Detection
    reason: str
    timings_ms: dict[str, float]
    wall_ms: float
    candidates: int


class Vision:
    def __init__(self, config: CellConfig):
        self.config = config
        cache_dir = Path(config.perception.cache_dir)
        started = time.perf_counter()
        self.models = [load_model(model_spec(r), cache_dir) for r in config.recipes.values()]
        prepare_models(self.models)
        self.ahead = self._second_process() if config.perception.second_process else None
        self.model_prep_ms = (time.perf_counter() - started) * 1000.0
        self.T_base_camera = config.frames.T_base_camera.matrix()
        p = config.perception
        self.params = DetectParams(
            roi_min=p.roi_min, roi_max=p.roi_max, voxel_mm=p.voxel,
            cluster_distance_mm=p.cluster_distance, min_cluster_points=p.min_cluster_points, seed=p.seed,
            rest_prior_sigma_mm=p.rest_prior_sigma,
        )
        self.station = np.asarray(config.frames.scan_station, dtype=float)
        self.band_memory = EdgeBandMemory()  # the camera's smear, from the frames that show it

    def _second_process(self) -> AheadWorker | None:
        try:
            return AheadWorker(self.models)
        except OSError as exc:  # no process to be had: matching is the same in one, only slower
            log.warning("perception.second_process: no second process (%s); matching in one", exc)
            return None

    def close(self) -> None:
        if self.ahead is not None:
            self.ahead.close()

    def symmetry_group(self, recipe_name: str) -> list[np.ndarray]:
        """The part-frame transforms under which the part looks the same (identity included)."""
        for model in self.models:
            if model.name == recipe_name:
                return [np.asarray(S, dtype=float) for S in model.symmetry_group]
        raise KeyError(recipe_name)

    async def match(self, frame: PointCloudFrame, attempt: int = 0) -> StationMatch:
        return await asyncio.to_thread(self._match_blocking, frame, attempt)

    def _match_blocking(self, frame: PointCloudFrame, attempt: int) -> StationMatch:
        i = frame.intrinsics
        camera = Camera(width=i.width, height=i.height, fx=i.fx, fy=i.fy, cx=i.cx, cy=i.cy)
        params = self.params
        if attempt:
            # a re-scan should not repeat the same random draws that just failed
            params = dataclasses.replace(params, seed=params.seed + 7919 * attempt)
        started = time.perf_counter()
        result = detect(frame.points, frame.depth, camera, self.T_base_camera, self.models, params, ahead=self.ahead,
                        band_memory=self.band_memory)
        wall_ms = (time.perf_counter() - started) * 1000.0
        chosen, reason = self._at_station(result)
        return StationMatch(chosen, reason, dict(result.timings_ms), wall_ms,
                            len(result.detections) + len(result.rejections))

    def _at_station(self, result) -> tuple[object | None, str]:
        if not result.detections:
            if result.rejections:
                nearest = result.rejections[0]
                return None, f"no pose accepted: {nearest.reason}"
            return None, "nothing found in the region of interest"
        # the part at the station is the one whose origin lies nearest the station along the belt
        def distance(d) -> float:
            return float(np.linalg.norm(d.T_base_part[:2, 3] - self.station[:2]))

        best = min(result.detections, key=distance)
        if distance(best) > self.config.cycle.index_distance / 2:
            return None, f"the nearest accepted part is {distance(best):.0f} mm from the station"
        return best, "accepted"
