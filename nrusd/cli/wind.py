"""nrusd wind: a wind field estimated from labeled tip traces (dissertation 6.3.3, eq. 6.1-6.8)."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = "estimate a gridded wind field (velocity + k-epsilon tke) from labeled tip-marker traces"
DESCRIPTION = """Read labeled tip traces (/Capture/Traces, from 'nrusd ingest --labeled', the tracker or a
rig's truth.usd), invert the drag on every tip (6.3.3, eq. 6.1-6.5: F_wind = m s'' + c s' + k s,
the wind relative to the moving tip plus the tip's velocity), interpolate the tip
estimates onto a 10 x 10 x 10 grid over the capture volume (linear inside the tips' hull,
nearest outside), average every cell over 5 frames, run the k-epsilon budget
(eq. 6.7, 6.8) and write:
  /Wind   NrWindField (default prim): dimensions, origin, spacing, time-sampled vel (m/s)
          and tke (m^2/s^2), cells x-fastest

The first --rest-frames frames must be the still prefix (the rest pose). With --tree
(the captured tree: a rig's tree.usd or a 'nrusd grow' layer) every tip's m, c, k and
its effective area come from the tree's spring hierarchy and crown sheltering, and
the result is the free wind; without it all tips share --tip-mass, --sway-frequency
and --tip-area.

examples:
  nrusd synth tree-tips --seed 1 -o rig
  nrusd wind rig/truth.usd --tree rig/tree.usd -o wind.usd
  nrusd wind traces.usd -o wind.usda --sway-frequency 2.5 --resolution 12
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import (
        add_output_arg,
        add_parameter_args,
        add_params_file_arg,
        add_progress_arg,
    )
    from nrusd.tree.dynamics import BranchMaterial
    from nrusd.wind import EstimateParams, GridParams, TurbulenceParams

    parser.add_argument("input", type=Path, help="layer with labeled tip traces at /Capture/Traces")
    add_output_arg(parser, "wind field layer")
    parser.add_argument("--tree", type=Path, metavar="TREE.usd",
                        help="the captured tree (/Tree/Branches or /Capture/Tree) to derive the tips' dynamics from")
    parser.add_argument("--max-marker-distance", type=float, default=0.05, metavar="M",
                        help="with --tree: farthest a marker may rest from a tree node, metres (default: 0.05)")
    add_progress_arg(parser)
    add_params_file_arg(parser)
    add_parameter_args(parser, EstimateParams, "drag inversion (6.3.3, eq. 6.1-6.5)")
    add_parameter_args(parser, GridParams, "wind grid (6.3.3)")
    add_parameter_args(parser, TurbulenceParams, "k-epsilon turbulence (eq. 6.6-6.8)")
    add_parameter_args(parser, BranchMaterial, "branch biomechanics (6.3.3 Tree Animation)", prefix="material_")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from nrusd.cli.common import parameters_from_args, progress_bar
    from nrusd.errors import CaptureContentError, ParameterError, require
    from nrusd.tree.dynamics import BranchMaterial, build_branch_modes
    from nrusd.usd import (
        TRACES_PATH,
        LayerProvenance,
        check_output_path,
        open_stage,
        read_traces,
        read_tree_structure,
        write_wind_layer,
    )
    from nrusd.wind import (
        EstimateParams,
        GridParams,
        TurbulenceParams,
        estimate_capture_wind,
        evolve_tke,
        grid_tip_wind,
    )
    from nrusd.wind.estimate import nearest_tree_nodes, rest_positions

    check_output_path(args.output)
    estimate = parameters_from_args(EstimateParams, args, section="estimate")
    grid = parameters_from_args(GridParams, args, section="grid")
    turbulence = parameters_from_args(TurbulenceParams, args, section="turbulence")
    material = parameters_from_args(BranchMaterial, args, section="material", prefix="material_")
    require(args.max_marker_distance > 0, ParameterError,
            f"--max-marker-distance must be positive, got {args.max_marker_distance}")
    traces = read_traces(open_stage(args.input), TRACES_PATH)
    require(traces.n_markers >= 1, CaptureContentError, f"{args.input}: {TRACES_PATH} has no traces")
    require(bool(np.isfinite(traces.positions).any()), CaptureContentError, f"{args.input}: {TRACES_PATH} has no samples")
    modes = marker_node = None
    inputs = (str(args.input),)
    if args.tree is not None:
        tree = read_tree_structure(open_stage(args.tree))
        modes = build_branch_modes(tree, material, traces.rate)
        rest = rest_positions(traces.positions, estimate.rest_frames)
        marker_node = nearest_tree_nodes(tree.nodes, rest, args.max_marker_distance)
        inputs += (str(args.tree),)
    tip_wind, _ = estimate_capture_wind(traces.positions, traces.rate, estimate, modes=modes,
                                        marker_node=marker_node, material=material)
    with progress_bar(args, traces.n_frames, "wind grid") as bar:
        field = grid_tip_wind(traces.positions, tip_wind, traces.rate, grid, progress=bar.update)
    with progress_bar(args, traces.n_frames, "k-epsilon") as bar:
        field = evolve_tke(field, turbulence, progress=bar.update)
    provenance = LayerProvenance(tool="wind", inputs=inputs, parameters={
        "estimate": estimate, "grid": grid, "turbulence": turbulence, "material": material,
        "dynamics": "tree model" if modes is not None else "defaults"})
    write_wind_layer(args.output, field, provenance)
    speed = np.linalg.norm(field.velocity, axis=-1)
    n_estimates = int(np.isfinite(tip_wind).all(axis=-1).sum())
    print(f"nrusd wind: {n_estimates} tip estimates from {traces.n_markers} traces, "
          f"{'x'.join(map(str, field.dimensions))} cells, {field.n_frames} frames, "
          f"peak mean speed {float(speed.mean(axis=(1, 2, 3)).max()):.2f} m/s -> {args.output}")
    return 0
