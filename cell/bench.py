"""`cell bench perception`: the perception benchmark on simulated scans with known ground truth.

    cell bench perception [--recipe PATH | --mesh PATH]... [--scenes N] [--clutter N]
                          [--profile NAME] [--seed K] [--json PATH] [--no-baseline] [--one-process]

Renders scenes with the simulated scanner, runs the controller's pipeline and, on the same scenes
in the same run, the standard open3d baseline, and prints success / accepted-wrong / rejected
rates, pose errors, ADD / ADD-S, per-stage times and the speed-up. Without --recipe or --mesh it
uses the demo recipes in configs/parts/. See sim_drivers/perception_bench.py for the definitions.

The engine lives in sim_drivers (it needs the simulated scanner). The controller may not import the
twins (import-linter: only cell.wiring does), so it is loaded here with importlib.import_module,
lazily, at run time: the contract is about the controller's static dependencies, and this command
is a developer tool bolted onto the CLI, not part of the controller.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEMO_RECIPES = REPO / "configs" / "parts"
PROFILES = ("structured_light", "stereo", "tof")


def add_arguments(parser) -> None:
    parser.add_argument("--recipe", action="append", default=[], help="part recipe YAML (repeatable)")
    parser.add_argument("--mesh", action="append", default=[],
                        help="bare mesh in mm (repeatable): stable faces found from the mesh, no symmetry")
    parser.add_argument("--scenes", type=int, default=20, help="single-part scenes (default 20)")
    parser.add_argument("--clutter", type=int, default=None,
                        help="cluttered scenes of 3-6 touching parts + distractors (default scenes/4)")
    parser.add_argument("--profile", default="structured_light", choices=PROFILES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="write the full report as JSON here")
    parser.add_argument("--no-baseline", action="store_true", help="skip the open3d baseline (faster)")
    parser.add_argument("--one-process", action="store_true",
                        help="no second process matching a frame's segments ahead (to compare)")


def _engine():
    return importlib.import_module("sim_drivers.perception_bench")


def specs_from_args(args, engine) -> list:
    from cell.config_loader import ConfigError, load_recipe
    from cell.vision import model_spec

    specs = []
    recipes = [Path(p) for p in args.recipe]
    if not recipes and not args.mesh:
        recipes = sorted(DEMO_RECIPES.glob("*.yaml"))
    for path in recipes:
        if not path.is_file():
            raise engine.BenchError(f"recipe not found: {path}")
        try:
            recipe = load_recipe(path)
        except ConfigError as exc:
            raise engine.BenchError(f"recipe {path} invalid:\n{exc}") from exc
        except Exception as exc:  # unreadable YAML and the like
            raise engine.BenchError(f"recipe {path} unreadable: {exc}") from exc
        engine.check_mesh(recipe.mesh_path)
        specs.append(model_spec(recipe))
    for path in args.mesh:
        specs.append(engine.spec_from_mesh(Path(path)))
    return specs


def run(args) -> int:
    engine = _engine()
    try:
        specs = specs_from_args(args, engine)
        if args.scenes < 0 or (args.clutter is not None and args.clutter < 0):
            raise engine.BenchError("scene counts must be >= 0")
        clutter = args.clutter if args.clutter is not None else args.scenes // 4
        config = engine.BenchConfig(specs=tuple(specs), scenes=args.scenes, clutter_scenes=clutter,
                                    profile=args.profile, seed=args.seed, baseline=not args.no_baseline,
                                    second_process=not args.one_process)

        def progress(kind, i, rows):
            print(f"\r{kind} scene {i + 1}", end="", file=sys.stderr, flush=True)

        report = engine.run_bench(config, progress=progress if sys.stderr.isatty() else None)
    except engine.BenchError as exc:
        print(f"cell bench perception: {exc}", file=sys.stderr)
        return 2
    if sys.stderr.isatty():
        print(file=sys.stderr)
    print(engine.format_report(report))
    if args.json:
        engine.write_json(report, args.json)
        print(f"report written to {args.json}")
    return 0
