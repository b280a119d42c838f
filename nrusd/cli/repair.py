"""nrusd repair: undo swaps, add unused data back and fill gaps in a traces layer (dissertation 3.4.2-3.4.4)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "repair rope traces: undo swaps (3.4.2), add unused data back (3.4.4), fill gaps (3.4.3), in rounds"
DESCRIPTION = """Repair the rope traces of /Capture/Traces in rounds, as 'nrusd rope' does after tracking:
  1. swaps (3.4.2): exchanges that show up as stretched segments (eq. 3.4) are
     undone, case-based (--swap-method case) or by brute force over permutations
     (--swap-method brute, capped by --swap-max-permutations); a rope end's run
     that lies on a lost middle marker of its rope moves there;
  2. switches: a trace that went on with the marker it passed, or jumped to
     another marker, takes back its own marker from /Capture/Unused where that
     carries it on (the samples it gives up are unused data again); a run that
     a trace jumped onto and that bridges another trace's gap goes to that gap;
  3. unused data (3.4.4, eq. 3.9): locations in /Capture/Unused that fit a gap's
     ends without stretching the rope, where the trace's velocity carries it
     (--unused-max-prediction-error), are added back, until none fit; from the
     second round on, a trace lost for long is found again where its measured
     rope neighbours put it, at its rest lengths, for --unused-min-structure-run
     frames, and grows from there;
  4. gaps (3.4.3): gaps under --gap-small-gap frames are interpolated linearly,
     longer ones from neighbouring markers on the same rope (--gap-method
     constrained, the default, or the dissertation's recursive midpoint
     displacement, --gap-method midpoint); gaps at the ends of a trace are
     extrapolated;
  5. a check per rope of synthesized samples, nearby unused locations and
     stretching; rounds repeat until every rope converges, a round changes
     nothing, or --max-rounds. Convergence per rope is printed on stderr.
The rope structure comes from the layer's nrusd:trace:rope and
nrusd:trace:orderAlongRope arrays ('nrusd track' writes them); rest lengths
from nrusd:trace:restLengthToNext, else the median segment lengths. The output
sublayers the input and holds the repaired /Capture/Traces (every sample's
provenance: measured, swapped, recovered-unused, linear, midpoint,
extrapolated) and /Capture/Unused with what is still unused. Locations in
/Capture/Disputed ('nrusd track' puts there those its consensus trackers
contradicted each other on) are not added back, only counted as noise near
the ropes, and end up in /Capture/Unused.
Parameter files (--params, .toml or .json) take sections [rope] (the rounds),
[swaps], [gaps], [unused].

examples:
  nrusd repair ropes_traces.usd -o ropes_repaired.usd
  nrusd repair ropes_traces.usd -o r.usd --swap-method brute --swap-alpha 0.1
  nrusd repair ropes_traces.usd -o r.usd --gap-method midpoint --max-rounds 5 --params repair.toml
"""

# the fields of RopeParams that steer the repair rounds (the others steer tracking)
ROUND_FIELDS = ("swap_method", "max_rounds", "max_gap_share", "max_noise_share", "max_stretch_share")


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


def report_convergence(tool: str, rows: list[dict], rounds: int) -> None:
    """One stderr line per rope: converged or not after ``rounds``, with its shares (rows of ``check_ropes``)."""
    for row in rows:
        state = "converged" if row["converged"] else "NOT converged"
        sys.stderr.write(f"nrusd {tool}: rope {row['rope']} ({row['n_markers']} markers) {state} after "
                         f"{rounds} round(s): synthesized {row['gap_share']:.1%}, "
                         f"stretched {row['stretch_share']:.2%}, nearby unused {row['noise_share']:.2%}\n")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import add_output_arg, add_parameter_args, add_params_file_arg
    from nrusd.track.pipeline import RopeParams

    parser.add_argument("input", type=Path, help="traces layer (/Capture/Traces with rope structure)")
    add_output_arg(parser, "repaired traces layer")
    add_parameter_args(parser, RopeParams, "rounds (3.4)", only=ROUND_FIELDS)
    add_repair_args(parser)
    add_params_file_arg(parser)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from nrusd.capture.model import Provenance
    from nrusd.cli.common import parameters_from_args
    from nrusd.rope.structure import structure_from_per_trace, structure_to_per_trace
    from nrusd.track.pipeline import RopeParams, repair_ropes
    from nrusd.usd import (
        DISPUTED_PATH,
        TRACES_PATH,
        UNUSED_PATH,
        LayerProvenance,
        check_output_path,
        open_stage,
        read_markers,
        read_per_trace,
        read_traces,
        write_traces_layer,
    )

    check_output_path(args.output)
    nested = repair_params_from_args(args)
    params = dataclasses.replace(parameters_from_args(RopeParams, args, section="rope"), **nested)
    stage = open_stage(args.input)
    traces = read_traces(stage, TRACES_PATH)
    structure = structure_from_per_trace(read_per_trace(stage, TRACES_PATH), traces.positions)
    unused, disputed = (read_markers(stage, path, traces.meta) if stage.GetPrimAtPath(path) else None
                        for path in (UNUSED_PATH, DISPUTED_PATH))

    repaired = repair_ropes(traces, unused, structure, params, held_back=disputed)
    report = repaired.report
    provenance = LayerProvenance(
        tool="repair",
        parameters={**nested, **{name: getattr(params, name) for name in ROUND_FIELDS},
                    "result": {key: report[key] for key in ("rounds", "converged", "swaps", "moved_into_lost_middles",
                                                            "bridging_runs_moved", "switched_at_passes", "switched_at_jumps",
                                                            "recovered_unused", "stretching_samples_given_up",
                                                            "unused_left")}},
        inputs=(str(args.input),),
    )
    write_traces_layer(args.output, repaired.traces, provenance, sublayers=(str(args.input),), unused=repaired.unused,
                       per_trace=structure_to_per_trace(structure, repaired.traces.n_markers))
    for message in dict.fromkeys(m for row in report["per_round"] for m in row["messages"]):
        sys.stderr.write(f"nrusd repair: {message}\n")
    report_convergence("repair", report["per_round"][-1]["ropes"], report["rounds"])
    codes = repaired.traces.provenance
    n_filled = int(np.isin(codes, (Provenance.LINEAR, Provenance.MIDPOINT, Provenance.EXTRAPOLATED)).sum())
    n_missing = int((codes == Provenance.MISSING).sum())
    print(f"nrusd repair: {structure.n_ropes} rope(s), {int(repaired.converged.sum())} converged, "
          f"{report['swaps']} swap(s) undone, {report['recovered_unused']} unused location(s) added back, "
          f"{report['stretching_samples_given_up']} stretching sample(s) given up, "
          f"{n_filled} sample(s) filled, {n_missing} still missing -> {args.output}")
    return 0
