"""nrusd ingest: a capture file (C3D, TRC, Motive CSV, plain CSV) to the raw markers layer."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "read a capture file (C3D, TRC, Motive CSV, CSV) into a raw markers layer"
DESCRIPTION = """Read a capture file and write the raw markers layer: a UsdGeom.Points prim
/Capture/Markers with time-sampled, unlabeled points (count varying per frame),
in metres and Y up, with the capture metadata (NrCaptureAPI) and what the
reader converted (printed on stderr too). For labeled input, also write a
traces layer (/Capture/Traces) usable as ground truth.

Long sessions are written as USD value clips (one clip layer per chunk of
frames in OUTPUT_clips/ beside OUTPUT, stitched into OUTPUT with
UsdUtils.StitchClips; the traces layer likewise) so that memory stays
bounded: with --chunk-frames N, or automatically for inputs over 64 MiB.
Text formats (TRC, CSV) are streamed chunk by chunk; ezc3d reads a C3D whole.

A file holding fewer frames than its header declares is an error; with
--allow-truncated its complete frames are read and the shortfall is a
WARNING among the conversions.

examples:
  nrusd ingest walk.c3d -o walk_markers.usd
  nrusd ingest walk.c3d -o walk_markers.usd --labeled --traces walk_traces.usd
  nrusd ingest take.csv --format motive-csv -o take.usdc
  nrusd ingest lab.trc -o lab.usd --up-axis Z          # a Z-up Cortex lab (TRC does not say)
  nrusd ingest session.trc -o session.usd --chunk-frames 10000
  nrusd ingest cut.trc -o cut.usd --allow-truncated    # read what a cut-off file holds
"""

AUTO_CHUNK_BYTES = 64 * 2**20  # above this input size the markers are written as value clips


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nrusd.capture.readers import DEFAULT_CHUNK_FRAMES, FORMATS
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
    parser.add_argument("--rate", type=float, metavar="HZ",
                        help="capture rate, overriding the file (needed for a CSV without a time column)")
    parser.add_argument("--allow-truncated", action="store_true",
                        help="read a file holding fewer frames than its header declares (with a warning) "
                             "instead of failing")
    parser.add_argument("--chunk-frames", type=int, metavar="N",
                        help=f"write the markers as value clips of N frames each (default: clips of "
                             f"{DEFAULT_CHUNK_FRAMES} frames for inputs over {AUTO_CHUNK_BYTES // 2**20} MiB, "
                             f"else one layer; 0 = always one layer)")
    add_progress_arg(parser)


def _chunk_frames(args: argparse.Namespace) -> int | None:
    """Frames per clip, or None for a single layer."""
    from nrusd.capture.readers import DEFAULT_CHUNK_FRAMES
    from nrusd.errors import ParameterError

    if args.chunk_frames is not None:
        if args.chunk_frames < 0:
            raise ParameterError(f"--chunk-frames must be 0 or more, got {args.chunk_frames}")
        return args.chunk_frames or None
    if args.input.is_file() and args.input.stat().st_size > AUTO_CHUNK_BYTES:
        return DEFAULT_CHUNK_FRAMES
    return None


def _ingest_whole(args, stream, provenance, traces_path):
    """One markers layer (and traces layer); returns (n_frames, n_points, meta, n_traces or None)."""
    from nrusd.capture.readers import collect_frames, file_traces
    from nrusd.fileio import removed_on_failure
    from nrusd.usd import write_markers_layer, write_traces_layer

    frames = collect_frames(stream)
    traces = file_traces(frames, args.input) if traces_path is not None else None
    write_markers_layer(args.output, frames, provenance)
    if traces is not None:
        with removed_on_failure([args.output]):
            write_traces_layer(traces_path, traces, provenance, sublayers=(str(args.output),))
    return frames.n_frames, frames.n_points, frames.meta, traces.n_markers if traces is not None else None


def _ingest_clips(args, stream, provenance, traces_path):
    """Markers (and traces) as value clips, one chunk of the stream in memory at a time."""
    from nrusd.usd.clips import write_capture_clips

    meta = write_capture_clips(stream, args.output, provenance, traces_path)
    return stream.n_frames, stream.n_points, meta, len(meta.marker_names) if traces_path else None


def run(args: argparse.Namespace) -> int:
    from nrusd.capture.readers import DEFAULT_CHUNK_FRAMES, CaptureStream
    from nrusd.cli.common import progress_bar
    from nrusd.errors import ParameterError
    from nrusd.usd import LayerProvenance, check_output_path
    from nrusd.usd.clips import clip_folder

    check_output_path(args.output)
    traces_path = None
    if args.labeled:
        traces_path = check_output_path(args.traces or args.output.with_name(f"{args.output.stem}_traces{args.output.suffix}"))
        if traces_path.resolve() == args.output.resolve():
            raise ParameterError(f"{traces_path}: the traces layer must differ from the markers layer")
    chunk_frames = _chunk_frames(args)
    stream = CaptureStream(args.input, fmt=args.format, units=args.units, up_axis=args.up_axis,
                           keep_labels=bool(args.labeled), rate=args.rate, allow_truncated=args.allow_truncated,
                           chunk_frames=chunk_frames or DEFAULT_CHUNK_FRAMES)
    provenance = LayerProvenance(
        tool="ingest",
        parameters={"format": stream.fmt, "units": args.units, "up_axis": args.up_axis,
                    "labeled": bool(args.labeled), "rate": args.rate or 0.0,
                    "allow_truncated": args.allow_truncated, "chunk_frames": chunk_frames or 0},
        inputs=(str(args.input),),
    )
    ingest = _ingest_clips if chunk_frames else _ingest_whole
    with progress_bar(args, stream.header.n_frames_declared, "ingest") as bar:
        stream.progress = lambda n_done: bar.update(n_done - bar.n)
        n_frames, n_points, meta, n_traces = ingest(args, stream, provenance, traces_path)
    for sentence in meta.conversions:
        sys.stderr.write(f"nrusd ingest: {sentence}\n")
    clips = f" (value clips in {clip_folder(args.output)})" if chunk_frames else ""
    print(f"nrusd ingest: {n_frames} frames, {n_points} marker samples at {meta.rate:g} Hz -> {args.output}{clips}")
    if n_traces is not None:
        clips = f" (value clips in {clip_folder(traces_path)})" if chunk_frames else ""
        print(f"nrusd ingest: {n_traces} labeled traces -> {traces_path}{clips}")
    return 0
