"""nrusd skeleton: labeled branch-marker traces to a skinned UsdSkel tree (dissertation 2.4)."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = "build the MST tree skeleton of labeled branch traces as UsdSkel, with skinned branch tubes"
DESCRIPTION = """Read labeled traces (/Capture/Traces, from 'nrusd ingest --labeled', the tracker,
or a rig's truth.usd), merge split duplicates (2.4.1 step 1), connect the
markers by a minimum spanning tree from the trunk base (2.4.1) and write:
  /Tree            SkelRoot (default prim)
  /Tree/Skeleton   one joint per marker, named after it; bind transforms at the
                   markers' representative positions (rest pose or time average)
  /Tree/Skeleton/Motion   SkelAnimation replaying the captured motion (gaps
                   interpolated in time for playback, held at the ends)
  /Tree/Branches   tube Mesh swept along the skeleton's chains (taper by the pipe
                   model, normals, UVs), skinned to the joints

--repair first repairs the motion (2.5): popping artifacts, small gaps from the
nearest neighbours, and markers missing over 40% of their trace by support
vector regression from their skeleton neighbour, trained on --train-frames
(the low-wind phase; default: the frames where every marker was seen). The
repaired traces, with a provenance code per sample, go to --repaired.

--cost paper is the cost of 2.4.1 (alpha |p| + beta |mean| + gamma |sigma|);
--cost improved adds rigidity, motion correlation, a root-outward term and a
forward-growth term, grown by Prim's algorithm from the root.

examples:
  nrusd synth tree-branches --seed 1 -o rig
  nrusd skeleton rig/truth.usd -o skeleton.usd --cost improved
  nrusd skeleton traces.usd -o skeleton.usda --root branch000 --representative mean
  nrusd skeleton traces.usd -o skeleton.usd --repair --train-frames 200 2000
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import add_output_arg, add_parameter_args, add_params_file_arg
    from nrusd.repair.tree_motion import TreeRepairParams
    from nrusd.tree.skeleton import SkeletonParams

    parser.add_argument("input", type=Path, help="layer with labeled traces at /Capture/Traces")
    add_output_arg(parser, "skeleton layer")
    parser.add_argument("--root", metavar="MARKER", help="name of the trunk-base marker (default: the lowest at rest)")
    parser.add_argument("--tip-radius", type=float, default=0.003, metavar="M",
                        help="branch radius at the tips in metres; the pipe model thickens towards the root (default: 0.003)")
    repair = parser.add_argument_group("motion repair (2.5)")
    repair.add_argument("--repair", action="store_true", help="repair spikes and gaps before replaying the motion")
    repair.add_argument("--train-frames", type=int, nargs=2, metavar=("START", "STOP"),
                        help="frames START..STOP-1 to learn large-gap regressions from (the low-wind phase)")
    repair.add_argument("--repaired", type=Path, metavar="PATH",
                        help="repaired traces layer (default: OUTPUT with _repaired before the suffix)")
    add_params_file_arg(parser)
    add_parameter_args(parser, SkeletonParams, "skeleton parameters (2.4.1)")
    add_parameter_args(parser, TreeRepairParams, "motion repair parameters (2.5)", prefix="repair_")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from nrusd.cli.common import parameters_from_args
    from nrusd.errors import CaptureContentError, ParameterError, require
    from nrusd.fileio import removed_on_failure
    from nrusd.repair.tree_motion import TreeRepairParams, repair_tree_motion
    from nrusd.tree.skeleton import SkeletonParams, estimate_skeleton, merge_duplicate_traces
    from nrusd.tree.tubes import sweep_tubes
    from nrusd.usd import (
        TRACES_PATH,
        LayerProvenance,
        check_output_path,
        create_stage,
        open_stage,
        read_traces,
        save_stage,
        write_traces_layer,
    )
    from nrusd.usd.skel import define_skeleton

    check_output_path(args.output)
    repaired_path = None
    if args.repair:
        repaired_path = check_output_path(
            args.repaired or args.output.with_name(f"{args.output.stem}_repaired{args.output.suffix}"))
    params = parameters_from_args(SkeletonParams, args, section="skeleton")
    repair_params = parameters_from_args(TreeRepairParams, args, section="repair", prefix="repair_")
    require(args.tip_radius > 0, ParameterError, f"--tip-radius must be positive, got {args.tip_radius}")
    traces = read_traces(open_stage(args.input), TRACES_PATH)
    require(traces.n_markers >= 2, CaptureContentError,
            f"{args.input}: a skeleton needs at least 2 traces, {TRACES_PATH} has {traces.n_markers}")
    require(traces.present.any(), CaptureContentError, f"{args.input}: {TRACES_PATH} has no samples")
    traces, _ = merge_duplicate_traces(traces, params.duplicate_distance)
    root = None
    if args.root is not None:
        require(args.root in traces.names, ParameterError, f"--root {args.root}: no such marker in {args.input}")
        root = traces.names.index(args.root)
    skeleton = estimate_skeleton(traces, params, root=root)
    if args.repair:
        if args.train_frames is None:
            training = traces.present.all(axis=1)
        else:
            start, stop = args.train_frames
            require(0 <= start < stop <= traces.n_frames, ParameterError,
                    f"--train-frames {start} {stop}: need 0 <= START < STOP <= {traces.n_frames}")
            training = np.zeros(traces.n_frames, dtype=bool)
            training[start:stop] = True
        traces, report = repair_tree_motion(traces, skeleton.parent, training, repair_params)

    tree = skeleton.joint_tree()
    tubes = sweep_tubes(tree, tip_radius=args.tip_radius)  # nodes are joints, so tube joint indices are joint indices

    parameters = {"skeleton": params, "root": traces.names[skeleton.root], "tipRadius": args.tip_radius}
    if args.repair:
        parameters.update(repair=repair_params, trainFrames=args.train_frames or "complete frames")
    provenance = LayerProvenance(tool="skeleton", parameters=parameters, inputs=(str(args.input),))
    stage = create_stage(args.output, rate=traces.rate, start=0, end=traces.n_frames - 1, provenance=provenance,
                         default_prim="Tree", root_type="SkelRoot")
    define_skeleton(stage, list(traces.names), skeleton.parent, skeleton.root, skeleton.rest, traces.positions, tubes)
    save_stage(stage, args.output)
    if repaired_path is not None:
        with removed_on_failure([args.output]):
            write_traces_layer(repaired_path, traces, provenance, sublayers=(str(args.input),))
        print(f"nrusd skeleton: repaired {report.n_spikes} spike(s), {report.n_small_gap_samples} small-gap and "
              f"{report.n_regression_samples} regression sample(s); {report.n_still_missing} still missing -> "
              f"{repaired_path}")
    print(f"nrusd skeleton: {traces.n_markers} joints from {traces.names[skeleton.root]}, "
          f"{len(tree.branches())} branches, {tubes.n_faces} tube faces, {traces.n_frames} frames -> {args.output}")
    return 0
