"""nrusd track: label a raw markers layer into traces (dissertation 3.4.1; 3.4.5 with an actor)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "label raw markers into traces (stationary-prefix clustering + forward differencing)"
DESCRIPTION = """Label the unlabeled markers of /Capture/Markers into traces (dissertation 3.4.1):
the stationary prefix (about one second, --stationary-seconds) fixes the number
and rest positions of the markers; every later frame is labeled by
forward-differencing prediction (--order 1..3, or per trace with
--adaptive-order) and nearest assignment within --search-radius, the closest
trace keeping a shared location (--assignment conflicts: the traces sharing a
location share out their neighbourhoods instead). The rope
structure is then inferred from the prefix and a second pass is steered by it
(no match that stretches a rope, eq. 3.4; with --bridge-gaps, gaps bridged by
the rope neighbours, eq. 3.10) -- by default three variants of it (orders 2 and
3, both conflict rules; the first bridges gaps, --no-consensus-bridge: none;
the others a marker lost beyond --max-coast-frames, --no-bridge-when-lost:
never), keeping only the samples they agree on (--no-consensus: one).
Locations no trace takes go to /Capture/Unused, those the consensus trackers
contradicted each other on to /Capture/Disputed ('nrusd repair' holds them
back, as 'nrusd rope' does). The traces get static nrusd:trace:rope,
nrusd:trace:orderAlongRope and nrusd:trace:restLengthToNext arrays: the
prefix's rest lengths, raised to the chords the tracked markers show in
motion (--rest-quantile), so that 'nrusd track' then 'nrusd repair' does
what 'nrusd rope' does.

With an actor in the scene (3.4.5), select the rope markers at the prefix by
trace id (as a plain run numbers them) or by a box; rope traces then continue
through noise with temporary markers, and the actor's markers are traces with
rope index -1; a rope trace's run that keeps a lost actor marker's distances
to its body neighbours goes to that marker's trace (--rigid-tolerance). The
output layer sublayers the input.

examples:
  nrusd track ropes_markers.usd -o ropes_traces.usd
  nrusd track drop_markers.usd -o drop_traces.usd --reverse
  nrusd track jump_markers.usd -o jump_traces.usd --rope-region 1.2 0.4 -0.2 1.4 1.6 0.2
  nrusd track ropes_markers.usd -o t.usd --order 3 --search-radius 0.06 --params track.toml
"""

# the fields of RopeParams that steer the tracking stage (the others steer the repair rounds)
TRACKING_FIELDS = ("rest_quantile", "rigid_tolerance")


def add_rope_selection_args(parser: argparse.ArgumentParser) -> None:
    """``--rope-ids`` / ``--rope-region``: the rope markers of an actor scene (3.4.5, Fig. 3.6)."""
    group = parser.add_argument_group("rope / actor separation (3.4.5)")
    group.add_argument("--rope-ids", type=int, nargs="+", metavar="ID",
                       help="prefix trace ids of the rope markers (ids of a plain 'nrusd track' run)")
    group.add_argument("--rope-region", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                       help="box in metres around the rope markers at the stationary prefix")


def rope_selection_from_args(args: argparse.Namespace):
    """A RopeSelection, or None when neither --rope-ids nor --rope-region is given."""
    from nrusd.track import RopeSelection

    if not args.rope_ids and args.rope_region is None:
        return None
    return RopeSelection(ids=tuple(args.rope_ids or ()), region=tuple(args.rope_region) if args.rope_region else None)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.cli.common import (
        add_output_arg,
        add_parameter_args,
        add_params_file_arg,
        add_progress_arg,
    )
    from nrusd.track import TrackParams
    from nrusd.track.pipeline import RopeParams

    parser.add_argument("input", type=Path, help="raw markers layer (/Capture/Markers)")
    add_output_arg(parser, "traces layer")
    parser.add_argument("--reverse", action="store_true",
                        help="process in reverse time; the stationary part is the end of the session (3.5)")
    add_rope_selection_args(parser)
    add_parameter_args(parser, TrackParams, "tracking parameters (3.4.1)")
    add_parameter_args(parser, RopeParams, "rope structure and actor (3.4, 3.4.5)", only=TRACKING_FIELDS)
    add_params_file_arg(parser)
    add_progress_arg(parser)


# a rope whose longest rest segment is more than this many times its shortest was likely grouped across ropes
# (dangling-ropes rig, ropes 0.10-0.12 m apart with markers 0.2 m along them, before the grouping split branching
# groups into chains: one rope of 25 markers, 3.0-4.0 times); the rigs' and the real recordings' ropes stay within 1.38
UNEVEN_REST_RATIO = 2.5


def note_doubtful_ropes(tool: str, structure) -> None:
    """One line on stderr where the prefix grouping (3.4) looks wrong: ropes of a single marker among
    several, or a rope whose rest segments differ by more than ``UNEVEN_REST_RATIO`` times.

    Markers farther apart along a rope than the grouping links (vertically
    ``rope_link_distance / hang_weight``) come out as one-marker ropes;
    ropes hanging closer together than ``rope_link_distance`` come out as
    one rope, zigzagging between them. The user can say what the scene is.
    """
    single = sum(len(rope) == 1 for rope in structure.ropes)
    uneven = [r for r, rest in enumerate(structure.rest_lengths) if len(rest) and rest.max() > UNEVEN_REST_RATIO * rest.min()]
    if single and structure.n_ropes > 1:
        found = f"{single} of {structure.n_ropes} ropes hold a single marker"
    elif uneven:
        rest = structure.rest_lengths[uneven[0]]
        found = (f"rope {uneven[0]}'s rest segments range {rest.min():.3f}-{rest.max():.3f} m, as where ropes hang "
                 "closer together than their markers")
    else:
        return
    sys.stderr.write(f"nrusd {tool}: note: {found}; if that is not the scene, give --n-ropes, "
                     "--rope-link-distance, --hang-weight or --ropes\n")


def read_input_markers(path: Path):
    """The raw markers of ``path`` (/Capture/Markers) as UnlabeledFrames."""
    from nrusd.usd import MARKERS_PATH, open_stage, read_markers

    return read_markers(open_stage(path), MARKERS_PATH)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from nrusd.capture.model import Provenance
    from nrusd.cli.common import parameters_from_args, progress_bar
    from nrusd.rope.structure import PER_TRACE_ROPE, structure_to_per_trace
    from nrusd.track import TrackParams
    from nrusd.track.actor import combined_traces
    from nrusd.track.pipeline import RopeParams, label_rope_scene
    from nrusd.usd import LayerProvenance, check_output_path, write_traces_layer

    check_output_path(args.output)
    params = dataclasses.replace(parameters_from_args(RopeParams, args, section="rope"),
                                 track=parameters_from_args(TrackParams, args, section="track"))
    selection = rope_selection_from_args(args)
    frames = read_input_markers(args.input)
    with progress_bar(args, frames.n_frames, "track") as bar:
        labeled = label_rope_scene(frames, params, rope_selection=selection, reverse=args.reverse, progress=bar.update)
    traces, structure = labeled.tracked.traces, labeled.structure
    note_doubtful_ropes("track", structure)
    if labeled.actor is not None:
        traces, structure = combined_traces(traces, labeled.actor.traces, structure)
    per_trace = structure_to_per_trace(structure, traces.n_markers)
    provenance = LayerProvenance(
        tool="track",
        parameters={"track": params.track, "reverse": bool(args.reverse),
                    **{name: getattr(params, name) for name in TRACKING_FIELDS},
                    "rope_ids": list(selection.ids) if selection else [],
                    "rope_region": list(selection.region) if selection and selection.region else [],
                    "handed_to_actor": labeled.n_handed},
        inputs=(str(args.input),),
    )
    write_traces_layer(args.output, traces, provenance, sublayers=(str(args.input),), unused=labeled.unused,
                       disputed=labeled.disputed, per_trace=per_trace)
    n_measured = int((traces.provenance == Provenance.MEASURED).sum())
    sys.stderr.write(f"nrusd track: {structure.n_ropes} rope(s) of {[len(r) for r in structure.ropes]} markers"
                     f"{'' if selection is None else f', {int((per_trace[PER_TRACE_ROPE] < 0).sum())} actor markers'}\n")
    print(f"nrusd track: {traces.n_markers} traces, {n_measured} measured samples, {labeled.unused.n_points} unused "
          f"and {labeled.disputed.n_points} disputed of {frames.n_points} locations -> {args.output}")
    return 0
