"""TRC marker files (Motion Analysis Cortex, OpenSim), read as a stream of frame chunks.

Layout: ``PathFileType`` line; a line of header keys (``DataRate``, ``NumFrames``,
``NumMarkers``, ``Units``, ...) and a line of their values; ``Frame#``, ``Time``
and the marker names (one per X/Y/Z triple); the ``X1 Y1 Z1 ...`` line; then
one row per frame. Tab-separated usually, comma-separated in some exports.

* An empty triple, or (0, 0, 0) (OpenSim and Cortex write it for "not
  seen"), is a missing sample; coordinate triples beyond the named markers
  (Cortex appends unnamed trajectories) become markers ``unnamed_<k>``.
* TRC says its unit but not its up axis: Y is assumed (the OpenSim
  convention); pass ``--up-axis`` for a Z-up lab.
* Truncation: ``NumFrames`` larger than the rows present (pyomeca's
  markers.trc declares 652 frames and holds 93) is an error by default; with
  ``allow_truncated`` the complete rows are read and the shortfall is a
  warning in the conversions. A partial read is safe for TRC because every
  row carries its own frame number and time, so nothing is misplaced; an
  error is still the default so that a cut-off copy is never mistaken for
  the whole take.
"""
from __future__ import annotations

import io
import itertools
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from nrusd.capture.model import LabeledTraces
from nrusd.capture.readers import (
    FileHeader,
    block_from_dense,
    frame_numbers,
    iter_text_chunks,
    parse_rows,
)
from nrusd.capture.units import METRES_PER_UNIT, from_y_up, parse_unit
from nrusd.errors import CaptureFormatError, ParameterError
from nrusd.fileio import atomic_output

N_HEADER_LINES = 5  # PathFileType, keys, values, names, X1/Y1/Z1


def _header_lines(path: Path) -> list[str]:
    with open(path, encoding="utf-8", errors="replace") as handle:
        lines = [handle.readline() for _ in range(N_HEADER_LINES)]
    if not lines[0].startswith("PathFileType"):
        raise CaptureFormatError(f"{path}: not a TRC file (first line does not start with PathFileType)")
    if not lines[-1]:
        raise CaptureFormatError(f"{path}: TRC header is truncated (fewer than {N_HEADER_LINES} lines)")
    return [line.rstrip("\r\n") for line in lines]


def _header_values(path: Path, keys_line: str, values_line: str, delimiter: str) -> dict[str, str]:
    # some writers pad with empty fields (OpenSim: "100.0\t\t100.0"), so pair non-empty tokens
    keys = [token.strip() for token in keys_line.split(delimiter) if token.strip()]
    values = [token.strip() for token in values_line.split(delimiter) if token.strip()]
    header = dict(zip(keys, values))
    for key in ("DataRate", "NumFrames", "Units"):
        if key not in header:
            raise CaptureFormatError(f"{path}: TRC header has no {key}")
    return header


def open_trc(path: Path, *, chunk_frames: int | None = None):
    """FileHeader and RawBlock iterator for a TRC file (see the module docstring)."""
    lines = _header_lines(path)
    delimiter = "\t" if "\t" in lines[0] else ","
    values = _header_values(path, lines[1], lines[2], delimiter)
    try:
        rate = float(values["DataRate"])
        n_declared = int(float(values["NumFrames"]))
    except ValueError:
        raise CaptureFormatError(f"{path}: TRC header DataRate/NumFrames are not numbers") from None
    names = [token.strip() for token in lines[3].split(delimiter)[2::3]]
    while names and not names[-1]:
        names.pop()
    names = [name or f"unnamed_{i + 1}" for i, name in enumerate(names)]
    notes = []
    header = FileHeader(
        source_format="trc", rate=rate, units=parse_unit(values["Units"], str(path)), up_axis="Y",
        up_axis_reason="TRC does not say; assumed the OpenSim convention", marker_names=names,
        n_frames_declared=n_declared, notes=notes,
    )
    n_named = len(names)

    def blocks():
        n_zero = 0
        for rows, first_line, n_cut in iter_text_chunks(path, delimiter, N_HEADER_LINES, chunk_frames):
            table = parse_rows(rows, delimiter, str(path), first_line)
            if len(table) == 0:
                continue
            numbers = frame_numbers(table[:, 0], str(path), first_line)
            n_markers = (table.shape[1] - 2) // 3
            dense = table[:, 2 : 2 + 3 * n_markers].reshape(len(table), n_markers, 3)
            block, zeros = block_from_dense(str(path), numbers, table[:, 1], dense,
                                            zero_is_missing=True, n_dropped=n_cut)
            n_zero += zeros
            for k in range(len(header.marker_names), n_markers):
                header.marker_names.append(f"unnamed_{k + 1}")
            yield block
        if len(header.marker_names) > n_named:
            notes.append(f"{len(header.marker_names) - n_named} unnamed coordinate triples beyond the "
                         f"{n_named} named markers read as markers unnamed_<k>")
        if n_zero:
            notes.append(f"{n_zero} samples at exactly (0, 0, 0) read as missing (the TRC 'not seen' convention)")

    return header, blocks()


_DECIMALS = {"m": 7, "cm": 5, "mm": 4}  # 0.1 micrometre in every unit


def write_trc(
    path: str | os.PathLike,
    traces: LabeledTraces | Iterable[LabeledTraces],
    *,
    units: str = "mm",
    up_axis: str = "Y",
    n_frames: int | None = None,
) -> Path:
    """Write labeled traces as a tab-separated TRC file, atomically.

    Parameters
    ----------
    path : path-like
        Output ``.trc`` file.
    traces : LabeledTraces or iterable of LabeledTraces
        ``(F, M, 3)`` metres, Y up, NaN gaps (written as empty fields). An
        iterable of consecutive chunks with the same markers streams a long
        session to disk one chunk at a time.
    units : {"m", "cm", "mm"}
    up_axis : {"X", "Y", "Z"}
        Lab up axis of the written coordinates.
    n_frames : int or None
        ``NumFrames`` of the header; default: the frames written (a single
        LabeledTraces) -- give it for chunks.
    """
    if units not in METRES_PER_UNIT:
        raise ParameterError(f"units must be m, cm or mm, got {units!r}")
    chunks = iter([traces] if isinstance(traces, LabeledTraces) else traces)
    first = next(chunks, None)
    if first is None:
        raise ParameterError("write_trc needs at least one chunk of traces")
    path = Path(path)
    declared = n_frames if n_frames is not None else first.n_frames
    rate = first.rate
    coordinate = f"%.{_DECIMALS[units]}f"
    with atomic_output(path) as temp_path, open(temp_path, "w", newline="\n") as out:
        names = "\t\t\t".join(first.names)
        axes = "\t".join(f"X{k}\tY{k}\tZ{k}" for k in range(1, first.n_markers + 1))
        out.write(f"PathFileType\t4\t(X/Y/Z)\t{path.name}\n"
                  "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n"
                  f"{rate:g}\t{rate:g}\t{declared}\t{first.n_markers}\t{units}\t{rate:g}\t1\t{declared}\n"
                  f"Frame#\tTime\t{names}\t\t\n\t\t{axes}\n\n")
        frame = 0
        for chunk in itertools.chain([first], chunks):
            values = from_y_up(chunk.positions, up_axis).reshape(chunk.n_frames, -1) / METRES_PER_UNIT[units]
            numbers = np.arange(frame, frame + chunk.n_frames)
            table = np.column_stack([numbers + 1, numbers / rate, values])
            text = io.StringIO()
            np.savetxt(text, table, fmt=["%d", "%.6f"] + [coordinate] * values.shape[1], delimiter="\t")
            out.write(text.getvalue().replace("nan", ""))  # a gap is an empty field in TRC
            frame += chunk.n_frames
    return path
