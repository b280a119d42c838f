"""nrusd animate: any tree swayed by an estimated wind field (dissertation 6.3.3, 6.4)."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = "animate a tree in a wind field: time-sampled branch curves"
DESCRIPTION = """Read a tree (a 'nrusd grow' layer's /Tree/Branches, or a rig's tree.usd /Capture/Tree at
rest) and a wind field (/Wind from 'nrusd wind'), add the k-epsilon turbulence of eq. 6.6
(V = v + alpha sqrt(k) N, N von Karman noise), sway the tree's damped spring hierarchy
in it with crown sheltering (6.3.3 "Tree Animation", "Tree effects on wind") and write:
  /Tree            Xform (default prim)
  /Tree/Branches   linear BasisCurves, one curve per branch, time-sampled points

The tree is centred on the wind field unless --no-align; --frames simulates more or
fewer frames than the field holds (its last frame is held).

examples:
  nrusd animate rig/tree.usd --wind wind.usd -o anim.usd
  nrusd animate tree.usd --wind wind.usd -o anim.usd --no-turbulence --frames 600
  nrusd animate tree.usd --wind wind.usd -o anim.usdc --seed 3 --alpha 1.2
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import (
        add_output_arg,
        add_parameter_args,
        add_params_file_arg,
        add_progress_arg,
    )
    from nrusd.tree.dynamics import BranchMaterial
    from nrusd.wind import ReplayParams, TurbulenceParams

    parser.add_argument("tree", type=Path, help="tree layer (/Tree/Branches or /Capture/Tree)")
    parser.add_argument("--wind", type=Path, required=True, metavar="WIND.usd", help="wind field layer (/Wind)")
    add_output_arg(parser, "animated tree layer")
    parser.add_argument("--frames", type=int, metavar="N", help="frames to simulate (default: the wind field's)")
    add_progress_arg(parser)
    add_params_file_arg(parser)
    add_parameter_args(parser, ReplayParams, "replay (6.3.3)")
    add_parameter_args(parser, TurbulenceParams, "turbulence noise (eq. 6.6)")
    add_parameter_args(parser, BranchMaterial, "branch biomechanics (6.3.3 Tree Animation)", prefix="material_")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from nrusd.cli.common import parameters_from_args, progress_bar
    from nrusd.errors import ParameterError, require
    from nrusd.tree.dynamics import BranchMaterial
    from nrusd.usd import (
        LayerProvenance,
        check_output_path,
        open_stage,
        read_tree_structure,
        read_wind_layer,
        write_animation_layer,
    )
    from nrusd.wind import ReplayParams, TurbulenceParams, animate_tree

    check_output_path(args.output)
    replay = parameters_from_args(ReplayParams, args, section="replay")
    turbulence = parameters_from_args(TurbulenceParams, args, section="turbulence")
    material = parameters_from_args(BranchMaterial, args, section="material", prefix="material_")
    require(args.frames is None or args.frames >= 1, ParameterError, f"--frames must be >= 1, got {args.frames}")
    tree = read_tree_structure(open_stage(args.tree))
    field = read_wind_layer(open_stage(args.wind))
    n_frames = field.n_frames if args.frames is None else args.frames
    with progress_bar(args, n_frames, "animate") as bar:
        sway = animate_tree(tree, field, replay, turbulence=turbulence, material=material, n_frames=n_frames,
                            progress=bar.update)
    provenance = LayerProvenance(tool="animate", inputs=(str(args.tree), str(args.wind)), parameters={
        "replay": replay, "turbulence": turbulence, "material": material, "frames": n_frames})
    write_animation_layer(args.output, tree, sway.positions, field.rate, provenance)
    amplitude = np.linalg.norm(sway.positions - tree.nodes[None], axis=-1).max()
    print(f"nrusd animate: {tree.n_nodes} nodes, {len(tree.branches())} branches, {n_frames} frames at "
          f"{field.rate:g} Hz, largest sway {amplitude:.3f} m -> {args.output}")
    return 0
