"""nrusd bake: rope or animated-tree curves to a game-engine bake (UsdSkel skinned tubes or a point cache)."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = "bake rope or animated-tree curves for game engines: skinned tube meshes (UsdSkel) or point caches"
DESCRIPTION = """Game engines import skeletal animation and point caches, not time-sampled curves.
Read a layer with time-sampled curves -- ropes (/Capture/Ropes from 'nrusd rope') or an
animated tree (/Tree/Branches from 'nrusd animate') -- sweep a tube along every curve
(2.4.2) and write, with --mode skel (default):
  ropes   /Ropes/Rope<i>            SkelRoot per rope
          /Ropes/Rope<i>/Skeleton   a joint chain at the rope's markers, or --joints-per-rope K
                                    evenly spaced arc-length stations; bind pose = frame 0
          /Ropes/Rope<i>/Skeleton/Motion   SkelAnimation (translations, twist-free rotations)
          /Ropes/Rope<i>/Tube       tube Mesh skinned to the chain (2 joints per vertex)
  tree    /Tree                     SkelRoot: Skeleton (one joint per node), Motion, Branches mesh
With --mode points each tube is a Mesh with time-sampled points instead (a point cache).

The bake is scored against the source curves: the largest and mean distance between
the skinned tube's centreline and the curve over all frames. The skinning is checked
against UsdSkel's own evaluation on the first, middle and last frames.

examples:
  nrusd bake ropes.usd -o ropes_skel.usdc
  nrusd bake ropes.usd -o ropes_skel.usd --joints-per-rope 24 --sides 6
  nrusd bake ropes.usd -o ropes_cache.usd --mode points --radius 0.008
  nrusd bake tree_animated.usd -o tree_skel.usdc
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import add_output_arg

    parser.add_argument("input", type=Path, help="layer with time-sampled /Capture/Ropes or /Tree/Branches curves")
    add_output_arg(parser, "bake layer")
    parser.add_argument("--mode", choices=("skel", "points"), default="skel",
                        help="skel: UsdSkel skinned tubes; points: time-sampled tube points (default: skel)")
    parser.add_argument("--radius", type=float, default=0.0, metavar="M",
                        help="tube radius in metres (default: half the curves' widths)")
    parser.add_argument("--sides", type=int, default=8, metavar="N",
                        help="vertices around each tube ring, >= 3 (default: 8)")
    parser.add_argument("--joints-per-rope", type=int, default=0, metavar="K",
                        help="K >= 2 joints per rope at evenly spaced arc-length stations (default: one per marker); "
                             "the error falls with the square of the joint spacing: on the demo's ropes max / mean "
                             "75 / 2.5 mm at the markers, 11 / 0.06 mm with K = 32")
    parser.add_argument("--ring-spacing", type=float, default=0.01, metavar="M",
                        help="ropes: largest distance between tube rings in metres (default: 0.01)")
    parser.add_argument("--rings-between", type=int, default=0, metavar="N",
                        help="trees: tube rings between consecutive nodes, >= 0; they bow with the joints' rotations "
                             "(default: 0)")


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from nrusd.deliver.bake import (
        BakeParams,
        bake_curves,
        measure_fidelity,
        pool_fidelity,
    )
    from nrusd.errors import LayerContentError, ParameterError, require
    from nrusd.fileio import removed_on_failure
    from nrusd.usd import LayerProvenance, check_output_path, open_stage
    from nrusd.usd.bake import read_bake_source, skinning_gap, write_bake_layer

    started = time.perf_counter()
    check_output_path(args.output)
    require(args.output.resolve() != args.input.resolve(), ParameterError, f"{args.output}: would overwrite the input")
    joints, spacing = args.joints_per_rope, args.ring_spacing
    for flag, value, ok in (("--sides", args.sides, args.sides >= 3),
                            ("--joints-per-rope", joints, joints == 0 or joints >= 2),
                            ("--radius", args.radius, np.isfinite(args.radius) and args.radius >= 0),
                            ("--ring-spacing", spacing, np.isfinite(spacing) and spacing > 0),
                            ("--rings-between", args.rings_between, args.rings_between >= 0)):
        require(bool(ok), ParameterError, f"{flag} {value} is out of range (see nrusd bake --help)")
    params = BakeParams(n_sides=args.sides, n_between=args.rings_between, joints_per_rope=args.joints_per_rope,
                        radius=args.radius, ring_spacing=args.ring_spacing)
    source = read_bake_source(open_stage(args.input))
    try:
        tubes = bake_curves(source.kind, source.points, source.curve_vertex_counts, source.widths, params)
    except LayerContentError as error:
        raise LayerContentError(f"{args.input}: {source.prim_path}: {error}") from None
    baked = time.perf_counter()

    provenance = LayerProvenance(tool="bake", inputs=(str(args.input),), parameters={
        "bake": params, "mode": args.mode, "source": source.prim_path})
    write_bake_layer(args.output, source.kind, tubes, args.mode, source.times, source.rate, provenance)
    written = time.perf_counter()
    fidelity = pool_fidelity([measure_fidelity(tube, skinned=args.mode == "skel") for tube in tubes])
    what = f"{len(tubes)} rope(s)" if source.kind == "ropes" else "1 tree"
    print(f"nrusd bake: {what}, {sum(t.n_joints for t in tubes)} joints, {sum(t.mesh.n_vertices for t in tubes)} "
          f"vertices, {len(source.times)} frames ({args.mode}) in {baked - started:.2f} s; written in "
          f"{written - baked:.2f} s, {args.output.stat().st_size / 1e6:.2f} MB -> {args.output}")
    print(f"nrusd bake: centreline error max {fidelity.max_error * 1e3:.3g} mm (frame {fidelity.worst_frame}), "
          f"mean {fidelity.mean_error * 1e3:.3g} mm; smallest tube radius "
          f"{min(t.ring_radii.min() for t in tubes) * 1e3:.3g} mm")
    if args.mode == "skel":
        frames = sorted({0, len(source.times) // 2, len(source.times) - 1})
        with removed_on_failure([args.output]):
            gap = skinning_gap(args.output, tubes, source.times, frames)
            require(gap < 1e-4, LayerContentError, f"{args.output}: UsdSkel's skinning differs from the bake's by "
                    f"{gap:.3g} m")
        print(f"nrusd bake: UsdSkel's skinning agrees to {gap:.1e} m on frames {', '.join(map(str, frames))}")
    return 0
