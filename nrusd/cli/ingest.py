"""nrusd ingest: a capture file (C3D, TRC, Motive CSV, plain CSV) to the raw markers layer."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "read a capture file (C3D, TRC, Motive CSV, CSV) into a raw markers layer"
DESCRIPTION = """Read a capture file and write the raw markers layer: a UsdGeom.Points prim
/Capture/Markers with time-sampled, unlabeled points (count varying per frame),
in metres and Y up, with the capture metadata (NrCaptureAPI) and what the
reader converted. For labeled input, also write a traces layer
(/Capture/Traces) usable as ground truth.

examples:
  nrusd ingest walk.c3d -o walk_markers.usd
  nrusd ingest walk.c3d -o walk_markers.usd --labeled --traces walk_traces.usd
  nrusd ingest take.csv --format motive-csv -o take.usdc
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.capture.readers import FORMATS
    from nrusd.cli.common import add_output_arg, add_progress_arg

    parser.add_argument("input", type=Path, help="capture file")
    add_output_arg(parser, "raw markers layer")
    parser.add_argument("--format", choices=sorted(FORMATS), help="input format (default: from the file)")
    labels = parser.add_mutually_exclusive_group()
    labels.add_argument("--labeled", dest="labeled", action="store_true", default=None,
                        help="keep the source's marker labels and write a traces layer")
    labels.add_argument("--unlabeled", dest="labeled", action="store_false",
                        help="drop the source's marker labels (default)")
    parser.add_argument("--traces", type=Path, metavar="PATH",
                        help="traces layer for --labeled input (default: OUTPUT with _traces before the suffix)")
    parser.add_argument("--units", choices=["auto", "m", "cm", "mm"], default="auto",
                        help="length unit of the input (default: from the file, else guessed from magnitudes)")
    parser.add_argument("--up-axis", choices=["auto", "X", "Y", "Z"], default="auto",
                        help="up axis of the input (default: from the file or the format's convention)")
    add_progress_arg(parser)


def run(args: argparse.Namespace) -> int:
    from nrusd.capture.model import traces_from_labeled_frames
    from nrusd.capture.readers import read_capture
    from nrusd.errors import CaptureContentError
    from nrusd.usd import LayerProvenance, check_output_path, write_markers_layer, write_traces_layer

    check_output_path(args.output)
    traces_path = None
    if args.labeled:
        traces_path = check_output_path(args.traces or args.output.with_name(f"{args.output.stem}_traces{args.output.suffix}"))
    frames = read_capture(args.input, fmt=args.format, units=args.units, up_axis=args.up_axis,
                          keep_labels=bool(args.labeled))
    provenance = LayerProvenance(
        tool="ingest",
        parameters={"format": frames.meta.source_format, "units": args.units, "up_axis": args.up_axis,
                    "labeled": bool(args.labeled)},
        inputs=(str(args.input),),
    )
    traces = None
    if traces_path is not None:
        if frames.labels is None:
            raise CaptureContentError(f"{args.input}: --labeled asked for, but the file has no marker labels")
        traces = traces_from_labeled_frames(frames)
    write_markers_layer(args.output, frames, provenance)
    if traces is not None:
        try:
            write_traces_layer(traces_path, traces, provenance, sublayers=(str(args.output),))
        except BaseException:
            args.output.unlink(missing_ok=True)  # no half of a two-file output
            raise
    for sentence in frames.meta.conversions:
        sys.stderr.write(f"nrusd ingest: {sentence}\n")
    print(f"nrusd ingest: {frames.n_frames} frames, {frames.n_points} marker samples at {frames.rate:g} Hz -> {args.output}")
    if traces is not None:
        print(f"nrusd ingest: {traces.n_markers} labeled traces -> {traces_path}")
    return 0
