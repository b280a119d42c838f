"""Plain CSV marker tables, and the Vicon Nexus "Trajectories" CSV export.

* **Plain CSV**: one header row, then one row per frame. A ``Frame`` and/or
  ``Time`` column (one of them is required: a table without either is not a
  capture), and three columns per marker named ``<name>_X``, ``<name>.x``,
  ``<name> X``, ``<name>:X`` or ``<name>[0]`` (Kinetics Toolkit; its ``[3]``
  homogeneous column is ignored). No unit and no up axis in the file: the
  unit is guessed from the capture volume and Y up is assumed.
* **Vicon Nexus**: ``Trajectories``, the rate, a row of marker names over
  their X columns, ``Frame,Sub Frame,X,Y,Z,...``, a row of units, the data,
  then a blank row before the next section. Vicon's lab frame is Z up.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from nrusd.capture.readers import (
    FileHeader,
    block_from_dense,
    frame_numbers,
    iter_text_chunks,
    marker_columns,
    parse_rows,
    read_first_line,
)
from nrusd.capture.units import parse_unit
from nrusd.errors import CaptureContentError, CaptureFormatError

_COORDINATE_COLUMN = re.compile(r"^(?P<name>.+?)(?:\[(?P<index>[0-3])\]|[\s_.:\-]?(?P<axis>[XYZxyz]))$")
FRAME_COLUMNS = ("frame", "frame#", "frames", "frame number")
TIME_COLUMNS = ("time", "time (s)", "time (seconds)", "time_s", "t", "seconds")
N_NEXUS_HEADER = 5  # Trajectories, rate, names, Frame/Sub Frame/X/Y/Z, units
NEXUS_SECTIONS = ("Devices", "Joints", "Model Outputs", "Segments", "Trajectories")


def open_plain_csv(path: Path, *, chunk_frames: int | None = None):
    """FileHeader and RawBlock iterator for a plain or Vicon Nexus CSV (see the module docstring)."""
    first_row = read_first_line(path)
    delimiter = ";" if first_row.count(";") > first_row.count(",") else ","
    if first_row.split(delimiter)[0].strip() in NEXUS_SECTIONS:
        return _open_nexus(path, delimiter, chunk_frames)
    return _open_table(path, first_row, delimiter, chunk_frames)


def _open_nexus(path: Path, delimiter: str, chunk_frames: int | None):
    """The Trajectories section of a Nexus export, wherever it starts (Devices may come first)."""
    with open(path, encoding="utf-8", errors="replace") as handle:
        for start, line in enumerate(handle):
            if line.split(delimiter)[0].strip().lstrip("\ufeff") == "Trajectories":
                break
        else:
            raise CaptureContentError(f"{path}: the Vicon Nexus export has no Trajectories section (zero markers)")
        lines = [line.rstrip("\r\n")] + [handle.readline().rstrip("\r\n") for _ in range(N_NEXUS_HEADER - 1)]
    if not lines[3].startswith("Frame"):
        raise CaptureFormatError(f"{path}: Vicon Nexus Trajectories header is truncated or malformed")
    try:
        rate = float(lines[1].split(delimiter)[0])
    except ValueError:
        raise CaptureFormatError(f"{path}: Vicon Nexus rate row is not a number") from None
    names_row, axes_row, units_row = (line.split(delimiter) for line in lines[2:5])
    columns = [c for c, axis in enumerate(axes_row) if axis.strip() == "X"]
    names = [names_row[c].strip() if c < len(names_row) and names_row[c].strip() else f"marker_{k + 1}"
             for k, c in enumerate(columns)]
    if not names:
        raise CaptureContentError(f"{path}: the Trajectories section has no marker columns (zero markers)")
    units = {units_row[c].strip() for c in columns if c < len(units_row) and units_row[c].strip()}
    if len(units) > 1:
        raise CaptureFormatError(f"{path}: marker columns mix units {sorted(units)}")
    header = FileHeader(
        source_format="csv", rate=rate, units=parse_unit(units.pop(), str(path)) if units else None,
        up_axis="Z", up_axis_reason="Vicon Nexus lab convention", marker_names=names,
        notes=["Vicon Nexus Trajectories CSV"],
    )
    index = np.array(columns)[:, None] + np.arange(3)
    return header, _blocks(path, delimiter, start + N_NEXUS_HEADER, chunk_frames, 0, None, index, stop_at_blank=True)


def _open_table(path: Path, first_row: str, delimiter: str, chunk_frames: int | None):
    cells = [cell.strip() for cell in first_row.split(delimiter)]
    lowered = [cell.lower() for cell in cells]
    frame_column = next((c for c, cell in enumerate(lowered) if cell in FRAME_COLUMNS), None)
    time_column = next((c for c, cell in enumerate(lowered) if cell in TIME_COLUMNS), None)
    shown = ", ".join(cells[:6]) + (", ..." if len(cells) > 6 else "")
    if frame_column is None and time_column is None:
        raise CaptureFormatError(f"{path}: not a capture CSV (no Frame or Time column among: {shown})")
    groups: dict[str, dict[int, int]] = {}
    n_ignored = 0
    for c, cell in enumerate(cells):
        match = _COORDINATE_COLUMN.match(cell)
        if c in (frame_column, time_column) or not match:
            continue
        component = int(match["index"]) if match["index"] is not None else "xyz".index(match["axis"].lower())
        if component == 3:
            n_ignored += 1
            continue
        groups.setdefault(match["name"].rstrip(), {})[component] = c
    names = [name for name, parts in groups.items() if len(parts) == 3]
    if not names:
        raise CaptureContentError(f"{path}: no marker columns (<name>_X/_Y/_Z or <name>[0..2]) among: {shown}")
    notes = []
    if n_ignored:
        notes.append(f"ignored {n_ignored} homogeneous [3] columns")
    incomplete = [name for name, parts in groups.items() if len(parts) != 3]
    if incomplete:
        notes.append(f"ignored columns of {len(incomplete)} names without all of x, y, z ({', '.join(incomplete[:3])})")
    header = FileHeader(
        source_format="csv", rate=None, units=None, up_axis="Y",
        up_axis_reason="a plain CSV does not say; assumed nrusd's convention", marker_names=names, notes=notes,
    )
    index = np.array([[groups[name][k] for k in range(3)] for name in names])
    return header, _blocks(path, delimiter, 1, chunk_frames, frame_column, time_column, index)


def _blocks(path, delimiter, n_header, chunk_frames, frame_column, time_column, index, stop_at_blank=False):
    """RawBlocks of a table whose marker ``m`` sits in columns ``index[m]`` (x, y, z)."""
    n_rows = 0
    for rows, first_line, n_cut in iter_text_chunks(path, delimiter, n_header, chunk_frames, stop_at_blank=stop_at_blank):
        table = parse_rows(rows, delimiter, str(path), first_line)
        if len(table) == 0:
            continue
        if frame_column is not None:
            numbers = frame_numbers(table[:, frame_column], str(path), first_line)
        else:
            numbers = n_rows + np.arange(len(table), dtype=np.int64)
        times = table[:, time_column] if time_column is not None else None
        n_rows += len(table)
        block, _ = block_from_dense(str(path), numbers, times, marker_columns(table, index), n_dropped=n_cut)
        yield block
