"""nrusd rope: the whole rope chain, raw markers to repaired traces and rope curves (dissertation 3.4)."""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

HELP = "raw markers to repaired rope traces and Catmull-Rom rope curves (the whole ch. 3 chain)"
DESCRIPTION = """Run the whole rope chain of dissertation 3.4 (Fig. 3.2) on /Capture/Markers:
label the cloud into traces (3.4.1; 3.4.5 with an actor), infer the ropes from
the stationary prefix (or take them from --ropes), then repeat rounds of swap
repair (3.4.2), adding unused data back (3.4.4) and gap filling (3.4.3) until
gaps, noise and stretching of every rope fall below the thresholds or
--max-rounds is reached. Convergence per rope is printed on stderr and stored
in the layer's provenance.

The output layer sublayers the input and holds /Capture/Traces (repaired rope
traces with per-sample provenance), /Capture/Unused (locations in no trace),
/Capture/Ropes (BasisCurves, catmullRom, time-sampled) and, with an actor,
/Capture/Actor (the actor's traces).

--ropes FILE is JSON: {"ropes": [[id, id, ...], ...], "rest_lengths": [[m, ...], ...]}
with trace ids as 'nrusd track' numbers them (rest_lengths optional).
Parameter files (--params, .toml or .json) take sections [rope], [track],
[swaps], [gaps] and [unused].

examples:
  nrusd rope ropes_markers.usd -o ropes.usd
  nrusd rope drop_markers.usd -o drop.usd --reverse
  nrusd rope jump_markers.usd -o jump.usd --rope-region 1.2 0.4 -0.2 1.4 1.6 0.2
  nrusd rope ropes_markers.usd -o ropes.usd --swap-method brute --max-rounds 5 --swap-alpha 0.1
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import (
        add_output_arg,
        add_parameter_args,
        add_params_file_arg,
        add_progress_arg,
    )
    from nrusd.cli.repair import add_repair_args
    from nrusd.cli.track import add_rope_selection_args
    from nrusd.track import TrackParams
    from nrusd.track.pipeline import RopeParams

    parser.add_argument("input", type=Path, help="raw markers layer (/Capture/Markers)")
    add_output_arg(parser, "rope layer")
    parser.add_argument("--reverse", action="store_true",
                        help="track in reverse time; the stationary part is the end of the session (3.5)")
    add_rope_selection_args(parser)
    parser.add_argument("--ropes", type=Path, metavar="FILE", help="ropes, order and rest lengths as JSON (see above)")
    parser.add_argument("--rope-width", type=float, default=0.012, metavar="M",
                        help="rope diameter for the curves' widths, metres (default: 0.012)")
    add_parameter_args(parser, RopeParams, "iteration (3.4)")
    add_parameter_args(parser, TrackParams, "tracking (3.4.1)")
    add_repair_args(parser)
    add_params_file_arg(parser)
    add_progress_arg(parser)


def rope_params_from_args(args: argparse.Namespace):
    """RopeParams from defaults, the --params file's sections and the flags."""
    from nrusd.cli.common import parameters_from_args
    from nrusd.cli.repair import repair_params_from_args
    from nrusd.track import TrackParams
    from nrusd.track.pipeline import RopeParams

    nested = repair_params_from_args(args)
    nested["track"] = parameters_from_args(TrackParams, args, section="track")
    return dataclasses.replace(parameters_from_args(RopeParams, args, section="rope"), **nested)


def load_user_ropes(path: Path | None) -> dict | None:
    """The --ropes file as {"ropes": [[id, ...]], "rest_lengths": [[m, ...]] or absent}."""
    from nrusd.errors import ParameterError

    if path is None:
        return None
    if not path.is_file():
        raise ParameterError(f"{path}: ropes file not found")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ParameterError(f"{path}: not a valid JSON ropes file ({error})") from None
    ropes = data.get("ropes") if isinstance(data, dict) else None
    if not isinstance(ropes, list) or not ropes or not all(isinstance(r, list) and r for r in ropes):
        raise ParameterError(f'{path}: needs "ropes": a list of lists of trace ids')
    return {"ropes": ropes, "rest_lengths": data.get("rest_lengths")}


def write_rope_reconstruction(path: Path, input_path: Path, reconstruction, provenance, rope_width: float) -> Path:
    """One layer over the input: repaired traces, unused points, rope curves and actor traces."""
    import numpy as np

    from nrusd.rope.curves import rope_curves
    from nrusd.rope.structure import PER_TRACE_ROPE, structure_to_per_trace
    from nrusd.usd.rope import write_rope_layer

    traces, structure = reconstruction.traces, reconstruction.structure
    points, counts = rope_curves(traces, structure)
    per_trace = structure_to_per_trace(structure, traces.n_markers)
    per_trace["ropeConverged"] = np.array([reconstruction.converged[r] if r >= 0 else False
                                           for r in per_trace[PER_TRACE_ROPE]], dtype=np.int32)
    return write_rope_layer(path, points, counts, np.full(len(counts), rope_width), provenance, meta=traces.meta,
                            sublayers=(str(input_path),), traces=traces, per_trace=per_trace,
                            unused=reconstruction.unused, actor_traces=reconstruction.actor_traces)


def run(args: argparse.Namespace) -> int:
    from nrusd.cli.common import progress_bar
    from nrusd.cli.repair import report_convergence
    from nrusd.cli.track import (
        note_doubtful_ropes,
        read_input_markers,
        rope_selection_from_args,
    )
    from nrusd.errors import ParameterError, require
    from nrusd.track.pipeline import reconstruct_ropes
    from nrusd.usd import LayerProvenance, check_output_path

    check_output_path(args.output)
    require(args.rope_width > 0, ParameterError, f"--rope-width must be a positive length, got {args.rope_width}")
    params = rope_params_from_args(args)
    selection = rope_selection_from_args(args)
    user_ropes = load_user_ropes(args.ropes)
    frames = read_input_markers(args.input)
    with progress_bar(args, frames.n_frames, "rope") as bar:
        reconstruction = reconstruct_ropes(frames, params, rope_selection=selection, user_ropes=user_ropes,
                                           reverse=args.reverse, progress=bar.update)
    if user_ropes is None:
        note_doubtful_ropes("rope", reconstruction.structure)
    report = reconstruction.report
    summary = {key: report[key]
               for key in ("rounds", "converged", "swaps", "recovered_unused", "stretching_samples_given_up",
                           "disputed", "unused_left")}
    summary["ropes"] = report["per_round"][-1]["ropes"]
    provenance = LayerProvenance(
        tool="rope",
        parameters={"rope": params, "reverse": bool(args.reverse),
                    "rope_ids": list(selection.ids) if selection else [],
                    "rope_region": list(selection.region) if selection and selection.region else [],
                    "ropes_file": str(args.ropes or ""), "rope_width": args.rope_width,
                    "convergence": summary},
        inputs=(str(args.input),) + ((str(args.ropes),) if args.ropes else ()),
    )
    write_rope_reconstruction(args.output, args.input, reconstruction, provenance, args.rope_width)
    report_convergence("rope", summary["ropes"], report["rounds"])
    n_converged = int(sum(report["converged"]))
    print(f"nrusd rope: {reconstruction.structure.n_ropes} rope(s), {n_converged} converged, "
          f"{report['swaps']} swap(s) undone, {report['recovered_unused']} unused location(s) added back, "
          f"{report['stretching_samples_given_up']} stretching sample(s) given up -> {args.output}")
    return 0
