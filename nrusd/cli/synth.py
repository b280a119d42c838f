"""nrusd synth: a synthetic capture rig scene with ground truth, written as USD layers."""
from __future__ import annotations

import argparse
import ast
import dataclasses
from pathlib import Path

HELP = "simulate a rig scene (ropes, ribbon, trees) with artifacts and write markers + ground truth"
DESCRIPTION = """Simulate a synthetic capture scene and write into DIR:
  markers.usd  the raw unlabeled capture with optical artifacts (/Capture/Markers)
  truth.usd    the true traces: ids, rope membership and order along the rope
               (/Capture/Traces, nrusd:trace:rope / orderAlongRope), sublayering markers.usd
  curves.usd   rope scenes: the true centrelines as time-sampled catmullRom BasisCurves
               (/Capture/Ropes, ribbons with normals), sublayering truth.usd
Scenes run at 100 Hz and start with a stationary prefix of at least 1 s.
The same scene, seed and parameters always give the same files.

examples:
  nrusd synth --list
  nrusd synth dangling-ropes --seed 3 -o out/dangling
  nrusd synth jump-rope --duration 6 --gap-rate 0.5 --ghost-rate 3 -o out/jump
  nrusd synth ribbon --no-artifacts -o out/ribbon_clean
  nrusd synth dangling-ropes --scene-param n_ropes=3 --scene-param n_markers=6 -o out/three
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.capture.rigs import ArtifactParams
    from nrusd.cli.common import add_parameter_args, add_params_file_arg

    parser.add_argument("scene", nargs="?", help="scene name (see --list)")
    parser.add_argument("--list", action="store_true", help="list the scenes and exit")
    parser.add_argument("-o", "--output", type=Path, metavar="DIR",
                        help="output folder (created if absent; its parent must exist)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="seconds including the stationary prefix (default: the scene's)")
    parser.add_argument("--scene-param", action="append", default=[], metavar="NAME=VALUE",
                        help="a scene parameter, e.g. n_ropes=3 (repeatable)")
    parser.add_argument("--no-artifacts", action="store_true",
                        help="a perfectly clean capture (no gaps, ghosts, jitter, duplicates, dropped frames)")
    add_params_file_arg(parser)
    add_parameter_args(parser, ArtifactParams, "artifact parameters")


def _scene_params(items: list[str]) -> dict:
    from nrusd.errors import ParameterError

    params = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name.strip().isidentifier():
            raise ParameterError(f"--scene-param {item!r}: expected NAME=VALUE")
        try:
            params[name.strip()] = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            params[name.strip()] = text.strip()
    return params


def _artifacts(args: argparse.Namespace):
    from nrusd.capture.rigs import ArtifactParams
    from nrusd.cli.common import parameters_from_args
    from nrusd.errors import ParameterError

    if not args.no_artifacts:
        return parameters_from_args(ArtifactParams, args, section="artifacts")
    given = [item.name for item in dataclasses.fields(ArtifactParams) if getattr(args, item.name, None) is not None]
    if given:
        raise ParameterError(f"--no-artifacts cannot be combined with --{given[0].replace('_', '-')}")
    return ArtifactParams.none()


def _list_scenes() -> int:
    from nrusd.capture.rigs import SCENES

    for name in sorted(SCENES):
        doc = (SCENES[name].__doc__ or "").strip().splitlines()
        print(f"{name:16s} {doc[0] if doc else ''}")
    return 0


def run(args: argparse.Namespace) -> int:
    from nrusd.capture.rigs import RopeScene, make_scene
    from nrusd.errors import ParameterError
    from nrusd.eval.track_scenes import rig_rope_selection
    from nrusd.usd import LayerProvenance
    from nrusd.usd.truth import write_scene

    if args.list:
        return _list_scenes()
    if args.scene is None:
        raise ParameterError("name a scene (nrusd synth --list shows them)")
    if args.output is None:
        raise ParameterError("an output folder is required (-o DIR)")
    out_dir = args.output
    if out_dir.exists() and not out_dir.is_dir():
        raise ParameterError(f"{out_dir}: exists and is not a folder")
    if not out_dir.parent.is_dir():
        raise ParameterError(f"{out_dir}: parent folder {out_dir.parent} does not exist")
    artifacts = _artifacts(args)
    scene_params = _scene_params(args.scene_param)
    scene = make_scene(args.scene, args.seed, duration=args.duration, artifacts=artifacts, **scene_params)
    provenance = LayerProvenance(
        tool="synth",
        parameters={"scene": scene.name, "seed": scene.seed, "duration": scene.n_frames / scene.rate,
                    "sceneParameters": scene_params, "artifacts": artifacts},
    )
    created = not out_dir.exists()
    out_dir.mkdir(exist_ok=True)
    try:
        written = write_scene(scene, out_dir, provenance)
    except BaseException:
        if created and not any(out_dir.iterdir()):
            out_dir.rmdir()  # leave no trace of a failed run
        raise
    n_ghosts = int((scene.frames.labels == -1).sum())
    visible = scene.visible_samples()
    n_duplicates = int((scene.frames.labels >= 0).sum()) - int(visible.sum())
    print(f"nrusd synth: {scene.name} seed {scene.seed}: {scene.n_frames} frames at {scene.rate:g} Hz, "
          f"{scene.n_markers} markers, {scene.stationary_frames} stationary frames")
    print(f"nrusd synth: {scene.frames.n_points} raw points: {visible.mean():.1%} of marker samples seen, "
          f"{n_duplicates} split duplicates, {n_ghosts} ghost points")
    for path in written:
        print(f"nrusd synth: wrote {path}")
    selection = rig_rope_selection(scene) if isinstance(scene, RopeScene) else None
    if selection is not None:  # an actor or a wand: 'nrusd track' and 'nrusd rope' need the rope markers selected
        n_other = int((scene.rope_of_trace < 0).sum())
        region = " ".join(f"{value:.3f}" for value in selection.region)
        print(f"nrusd synth: {n_other} of the markers are not on a rope; select the rope in 'nrusd track' or "
              f"'nrusd rope' with --rope-region {region}")
    return 0
