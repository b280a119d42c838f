"""nrusd grow: a tree layer from a tip-marker capture (particle flow, ch. 4) or from L-system rules (ch. 5)."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = "grow a tree (branches, leaves, shape variants) from tip markers or L-system rules"
DESCRIPTION = """Grow a tree and write the tree layer: /Tree (kind component) with a variant set
"shape"; in every variant Branches (BasisCurves base -> tip, widths from the pipe
model), BranchMesh (tube Mesh), Leaves (leaf Mesh prototypes instanced by a
PointInstancer, or plain Meshes with --mesh-leaves) and CapturedTips (guide points).

--method particle-flow (dissertation ch. 4) reads the raw, unlabeled tip capture
(/Capture/Markers, as written by nrusd ingest or nrusd synth), finds the
stationary tips (4.4), the dominant wind by PCA unless --wind is given (4.3), and
grows every shape preset by particle flow (4.5): reconstruction, excurrent,
decurrent, willow, wind-bent (Figs. 4.13-4.16). --shape picks the one shown.

--method lsystem (ch. 5) grows a tree from a branch library of L-system rules
placed by particles from a probability hemisphere, with growth levels, leaves,
flowers and fruits; given MARKERS, the hemisphere is fitted to the recorded crown.
Its variants are combined (the ch. 5 method), lsystem (a pure L-system) and dla.

examples:
  nrusd grow tips_markers.usd -o tree.usd --method particle-flow
  nrusd grow tips_markers.usd -o tree.usd --shape willow --bounding boxes --n-tips 300
  nrusd grow tips_markers.usd -o tree.usd --wind 1 0 0 --seed 7 --mesh-leaves
  nrusd grow -o tree.usd --method lsystem --sun-track --levels 4
  nrusd grow tips_markers.usd -o tree.usd --method lsystem --obstacle 0.3 0 -1 1.5 3 1
"""

METHODS = ("particle-flow", "lsystem")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import add_output_arg, add_parameter_args, add_params_file_arg, add_progress_arg
    from nrusd.tree.crown import SHAPE_PRESETS, FlowParams, TipParams
    from nrusd.tree.leaves import LeafParams
    from nrusd.tree.lsystem import LSystemParams
    from nrusd.tree.pipe import PipeParams

    parser.add_argument("markers", type=Path, nargs="?",
                        help="raw tip-marker layer with /Capture/Markers (required for particle-flow)")
    add_output_arg(parser, "tree layer")
    parser.add_argument("--method", choices=METHODS, default="particle-flow", help="how to grow (default: particle-flow)")
    parser.add_argument("--shape", help=f"variant shown: {', '.join(SHAPE_PRESETS)} for particle-flow "
                                        "(default: reconstruction); combined, lsystem, dla for lsystem (default: combined)")
    parser.add_argument("--wind", type=float, nargs=3, metavar=("X", "Y", "Z"),
                        help="dominant wind direction (the fan's direction, 4.3); default: PCA of the tip motion")
    parser.add_argument("--seed", type=int, default=0, help="random seed: same input and seed, same tree (default: 0)")
    parser.add_argument("--mesh-leaves", action="store_true", help="leaves as plain Meshes instead of a PointInstancer")
    parser.add_argument("--no-leaves", action="store_true", help="branches only")
    parser.add_argument("--no-tubes", action="store_true", help="no BranchMesh tubes, curves only")
    parser.add_argument("--obstacle", type=float, nargs=6, action="append", metavar="V",
                        help="lsystem: an obstacle box xmin ymin zmin xmax ymax zmax the crown grows around (5.3.3)")
    add_params_file_arg(parser)
    add_parameter_args(parser, TipParams, "stationary tips (4.4)")
    add_parameter_args(parser, FlowParams, "particle flow (4.5)")
    add_parameter_args(parser, LSystemParams, "L-system growth (ch. 5)")
    add_parameter_args(parser, PipeParams, "branch radii (pipe model)")
    add_parameter_args(parser, LeafParams, "leaves (4.6)")
    add_progress_arg(parser)


def _dress(tree, *, pipe, leaf_params, seed, with_leaves, with_tubes, tips=None, leaves=None, extra=None,
           curve_colours=None):
    """TreeGeometry for one variant: pipe-model radii (--tip-radius), tubes and leaves around a grown structure.

    ``leaves`` (Instances) are placed by :func:`place_leaves` when not given; ``extra`` adds more
    instance groups (Flowers, Fruits) beside them; ``with_leaves`` False drops all of them.
    """
    from nrusd.tree.leaves import place_leaves
    from nrusd.tree.pipe import with_pipe_radii
    from nrusd.tree.tubes import sweep_tubes
    from nrusd.usd.tree import TreeGeometry

    tree = with_pipe_radii(tree, pipe)
    instances = {}
    if with_leaves:
        instances["Leaves"] = leaves if leaves is not None else place_leaves(tree, leaf_params, seed=seed)
        instances.update(extra or {})
    tubes = sweep_tubes(tree, radii=tree.radius, n_sides=6, n_between=0) if with_tubes else None
    return TreeGeometry(tree=tree, instances=instances, tubes=tubes, captured_tips=tips, curve_colours=curve_colours)


def _read_tips(args, tip_params):
    from nrusd.tree.crown import find_stationary_tips
    from nrusd.usd import MARKERS_PATH, open_stage, read_markers

    frames = read_markers(open_stage(args.markers), MARKERS_PATH)
    return frames, find_stationary_tips(frames, tip_params)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from nrusd.cli.common import parameters_from_args
    from nrusd.errors import ParameterError
    from nrusd.tree import crown as particle_flow
    from nrusd.tree import lsystem
    from nrusd.tree.leaves import LeafParams
    from nrusd.tree.pipe import PipeParams
    from nrusd.usd import LayerProvenance, check_output_path
    from nrusd.usd.tree import write_tree_layer

    check_output_path(args.output)
    tip_params = parameters_from_args(particle_flow.TipParams, args, "tips")
    flow_params = parameters_from_args(particle_flow.FlowParams, args, "flow")
    lsystem_params = parameters_from_args(lsystem.LSystemParams, args, "lsystem")
    pipe = parameters_from_args(PipeParams, args, "pipe")
    leaf_params = parameters_from_args(LeafParams, args, "leaves")
    parameters = {"method": args.method, "seed": args.seed, "pipe": pipe, "leaves": leaf_params}
    # how every variant is dressed with radii, tubes and leaves
    dressing = {"pipe": pipe, "leaf_params": leaf_params, "seed": args.seed, "with_leaves": not args.no_leaves,
                "with_tubes": not args.no_tubes}
    rate = 24.0
    if args.method == "particle-flow":
        if args.markers is None:
            raise ParameterError("--method particle-flow needs the MARKERS layer of a tip capture")
        shape = args.shape or "reconstruction"
        if shape not in particle_flow.SHAPE_PRESETS:
            raise ParameterError(f"--shape {shape!r} is not one of {', '.join(particle_flow.SHAPE_PRESETS)}")
        frames, tips = _read_tips(args, tip_params)
        rate = frames.rate
        wind = np.array(args.wind, dtype=float) if args.wind else particle_flow.estimate_wind_direction(frames, tips)
        variants = {}
        for preset in particle_flow.SHAPE_PRESETS:
            crown = particle_flow.grow_crown(tips.positions, particle_flow.preset_params(flow_params, preset),
                                             wind_direction=wind, seed=args.seed)
            variants[preset] = _dress(crown.tree, **dressing, tips=tips.positions)
        parameters.update(tips=tip_params, flow=flow_params, wind=[float(v) for v in wind],
                          n_recorded_tips=tips.n_tips, n_noise_clusters=len(tips.noise))
        summary = (f"{tips.n_tips} recorded tips ({len(tips.noise)} noise clusters dropped), "
                   f"wind {np.round(wind, 2).tolist()}, {len(variants)} shape variants")
    else:
        shape = args.shape or "combined"
        obstacles = np.array(args.obstacle, dtype=float).reshape(-1, 2, 3) if args.obstacle else np.zeros((0, 2, 3))
        tips = None
        hemisphere = lsystem.default_hemisphere(lsystem_params)
        if args.markers is not None:
            frames, stationary = _read_tips(args, tip_params)
            rate, tips = frames.rate, stationary.positions
            hemisphere = lsystem.fit_hemisphere(tips, lsystem_params)
        results = lsystem.grow_comparison(lsystem_params, hemisphere, obstacles=obstacles, seed=args.seed,
                                          leaf_params=leaf_params)
        if shape not in results:
            raise ParameterError(f"--shape {shape!r} is not one of {', '.join(results)}")
        variants = {
            name: _dress(result.tree, **dressing, tips=tips, leaves=result.instances.get("Leaves"),
                         extra={k: v for k, v in result.instances.items() if k != "Leaves"},
                         curve_colours=result.curve_colours)
            for name, result in results.items()
        }
        parameters.update(lsystem=lsystem_params, obstacles=obstacles.tolist(), tips=tip_params)
        combined = results["combined"]
        summary = (f"{combined.n_particles} branch particles, {combined.n_rejected} rejected by obstacles, "
                   f"{combined.tree.n_nodes} nodes; variants {', '.join(results)}")
    provenance = LayerProvenance(tool="grow", parameters=parameters,
                                 inputs=(str(args.markers),) if args.markers is not None else ())
    write_tree_layer(args.output, variants, provenance, selection=shape, rate=rate, mesh_leaves=args.mesh_leaves)
    print(f"nrusd grow: {summary} -> {args.output} (shape {shape})")
    return 0
