"""nrusd repair: undo swaps, add unused data back and fill gaps in a traces layer (dissertation 3.4.2-3.4.4)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "repair rope traces: undo swaps (3.4.2), add unused data back (3.4.4), fill gaps (3.4.3)"
DESCRIPTION = """Repair the rope traces of /Capture/Traces in one pass:
  1. swaps (3.4.2): exchanges that show up as stretched segments (eq. 3.4) are
     undone, case-based (--swap-method case) or by brute force over permutations
     (--swap-method brute, capped by --swap-max-permutations);
  2. unused data (3.4.4, eq. 3.9): locations in /Capture/Unused that fit a gap's
     ends without stretching the rope, where the trace's velocity carries it
     (--unused-max-prediction-error), are added back, until none fit;
  3. gaps (3.4.3): gaps under --gap-small-gap frames are interpolated linearly,
     longer ones from neighbouring markers on the same rope (--gap-method
     constrained, the default, or the dissertation's recursive midpoint
     displacement, --gap-method midpoint); gaps at the ends of a trace are
     extrapolated.
The rope structure comes from the layer's nrusd:trace:rope and
nrusd:trace:orderAlongRope arrays ('nrusd track' writes them); rest lengths
from nrusd:trace:restLengthToNext, else the median segment lengths. The output
sublayers the input and holds the repaired /Capture/Traces (every sample's
provenance: measured, swapped, recovered-unused, linear, midpoint,
extrapolated) and /Capture/Unused with what is still unused.
Parameter files (--params, .toml or .json) take sections [swaps], [gaps], [unused].

examples:
  nrusd repair ropes_traces.usd -o ropes_repaired.usd
  nrusd repair ropes_traces.usd -o r.usd --swap-method brute --swap-alpha 0.1
  nrusd repair ropes_traces.usd -o r.usd --gap-method midpoint --params repair.toml
"""


# the repair option group, shared with 'nrusd rope': (params attribute and --params section, flag prefix, help title)
REPAIR_STAGES = (
    ("swaps", "swap_", "swap repair (3.4.2), flags --swap-*"),
    ("gaps", "gap_", "gap filling (3.4.3), flags --gap-*"),
    ("unused", "unused_", "adding unused data (3.4.4), flags --unused-*"),
)


def repair_param_classes() -> dict[str, type]:
    """The parameter class of each repair stage, keyed like :data:`REPAIR_STAGES` (imported lazily)."""
    from nrusd.repair.gaps import GapParams
    from nrusd.repair.swaps import SwapParams
    from nrusd.repair.unused import UnusedParams

    return {"swaps": SwapParams, "gaps": GapParams, "unused": UnusedParams}


def add_repair_args(parser: argparse.ArgumentParser) -> None:
    """The --swap-*, --gap-* and --unused-* flag groups of the three repair stages."""
    from nrusd.cli.common import add_parameter_args

    classes = repair_param_classes()
    for name, prefix, title in REPAIR_STAGES:
        add_parameter_args(parser, classes[name], title, prefix=prefix)


def repair_params_from_args(args: argparse.Namespace) -> dict:
    """{"swaps": SwapParams, "gaps": GapParams, "unused": UnusedParams} from defaults, --params sections and flags."""
    from nrusd.cli.common import parameters_from_args

    classes = repair_param_classes()
    return {name: parameters_from_args(classes[name], args, section=name, prefix=prefix)
            for name, prefix, _ in REPAIR_STAGES}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import add_output_arg, add_params_file_arg

    parser.add_argument("input", type=Path, help="traces layer (/Capture/Traces with rope structure)")
    add_output_arg(parser, "repaired traces layer")
    parser.add_argument("--swap-method", choices=["case", "brute"], default="case",
                        help="3.4.2 swap search: case-based (default) or brute force")
    add_repair_args(parser)
    add_params_file_arg(parser)


def run(args: argparse.Namespace) -> int:
    from nrusd.repair.gaps import fill_gaps
    from nrusd.repair.swaps import repair_swaps
    from nrusd.repair.unused import add_unused
    from nrusd.rope.structure import structure_from_per_trace, structure_to_per_trace
    from nrusd.capture.model import Provenance
    from nrusd.usd import (LayerProvenance, TRACES_PATH, UNUSED_PATH, check_output_path, open_stage,
                           read_markers, read_per_trace, read_traces, write_traces_layer)

    check_output_path(args.output)
    params = repair_params_from_args(args)
    stage = open_stage(args.input)
    traces = read_traces(stage, TRACES_PATH)
    structure = structure_from_per_trace(read_per_trace(stage, TRACES_PATH), traces.positions)
    unused = read_markers(stage, UNUSED_PATH, traces.meta) if stage.GetPrimAtPath(UNUSED_PATH) else None

    repaired, report = repair_swaps(traces, structure, params["swaps"], method=args.swap_method)
    repaired, remaining = add_unused(repaired, unused, structure, params["unused"])
    repaired = fill_gaps(repaired, structure, params["gaps"])

    provenance = LayerProvenance(
        tool="repair",
        parameters={**params, "swap_method": args.swap_method,
                    "result": {"swaps": report.n_swaps, "swap_candidates": report.n_candidates}},
        inputs=(str(args.input),),
    )
    write_traces_layer(args.output, repaired, provenance, sublayers=(str(args.input),), unused=remaining,
                       per_trace=structure_to_per_trace(structure, repaired.n_markers))
    for message in report.messages:
        sys.stderr.write(f"nrusd repair: {message}\n")
    codes = repaired.provenance
    n_recovered = int((codes == Provenance.RECOVERED_UNUSED).sum())
    n_filled = int(sum((codes == code).sum() for code in (Provenance.LINEAR, Provenance.MIDPOINT, Provenance.EXTRAPOLATED)))
    n_missing = int((codes == Provenance.MISSING).sum())
    print(f"nrusd repair: {structure.n_ropes} rope(s), {report.n_swaps} swap(s) undone, "
          f"{n_recovered} unused location(s) added back, {n_filled} sample(s) filled, {n_missing} still missing "
          f"-> {args.output}")
    return 0
