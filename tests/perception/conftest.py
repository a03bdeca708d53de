from __future__ import annotations

import sys
from pathlib import Path

import pytest

# the shared scene helpers live next to the tests (tests/ is not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from perception_scenes import BLANK, BRACKET, REPO  # noqa: E402

from cell.config_loader import load_recipe  # noqa: E402
from cell.vision import model_spec  # noqa: E402
from perception.models import load_model  # noqa: E402
from perception.types import PartModel  # noqa: E402
from sim_drivers import perception_bench as pb  # noqa: E402


@pytest.fixture(scope="session")
def model_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("model-cache")


@pytest.fixture(scope="session")
def models(model_cache) -> dict[str, PartModel]:
    return {s.name: load_model(s, model_cache) for s in (BLANK, BRACKET)}


@pytest.fixture(scope="module")
def holder(model_cache):
    """The demo recipes, as `cell bench perception` loads them."""
    specs = [model_spec(load_recipe(p)) for p in sorted((REPO / "configs" / "parts").glob("*.yaml"))]
    return pb._Models(specs, model_cache)


@pytest.fixture(scope="module")
def z_bracket(model_cache):
    """The untuned Z bracket, benched from its bare mesh (`cell bench perception --mesh`)."""
    return pb._Models([pb.spec_from_mesh(REPO / "configs" / "parts" / "meshes" / "z_bracket_47x40x25.stl")],
                      model_cache)
