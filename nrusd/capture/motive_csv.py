"""OptiTrack Motive CSV exports, in both of Motive's layouts.

* **"CSV 1.1" row-typed** (unlabeled marker export): ``comment``/``info`` rows, a
  ``righthanded``/``lefthanded`` row, then one ``frame`` row per frame:
  ``frame, index, time, n_rigid, <11 fields per rigid body>, n_markers,
  (x, y, z, id, name) per marker``. Markers are a ragged point cloud; Motive's
  marker ids are trace fragments (it re-IDs a marker after a dropout), kept as
  labels ``Marker-<id>`` when asked. ``rigidbody`` rows are left out.
* **Labeled table** (Motive 1.2x/2.x/3.x): a ``Format Version,...`` line of
  key/value pairs (``Export Frame Rate``, ``Length Units``, ``Total Exported
  Frames``), then ``Type``, ``Name``, ``ID`` (``Parent``) rows, a
  ``Position``/``Rotation`` row and ``Frame, Time (Seconds), X, Y, Z, ...``.
  Only columns of type ``Marker`` (labeled and ``Unlabeled NNNN`` markers)
  are read; rigid bodies, bones and their solved markers are model outputs,
  not measurements, and are left out (said in the conversions).

Motive's default lab frame is Y up; neither layout says otherwise, so Y is
assumed (pass ``--up-axis`` for a Z-up calibration). A left-handed 1.1 export
is mirrored (z -> -z) into a right-handed frame.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from nrusd.capture.readers import (
    FileHeader,
    RawBlock,
    block_from_dense,
    frame_numbers,
    iter_text_chunks,
    marker_columns,
    parse_rows,
    read_first_line,
)
from nrusd.capture.units import parse_unit
from nrusd.errors import CaptureContentError, CaptureFormatError

RIGID_BODY_FIELDS = 11  # id, x, y, z, qx, qy, qz, qw, yaw, pitch, roll (Motive CSV 1.1 frame rows)
UP_REASON = "Motive's default lab frame; the export does not say"


def open_motive_csv(path: Path, *, chunk_frames: int | None = None):
    """FileHeader and RawBlock iterator for either Motive CSV layout (see the module docstring)."""
    if read_first_line(path).strip().startswith("Format Version"):
        return _open_table(path, chunk_frames)
    return _open_rows(path, chunk_frames)


def _open_rows(path: Path, chunk_frames: int | None):
    """The CSV 1.1 row-typed layout."""
    declared = None
    mirror = False
    n_header = 0
    with open(path, encoding="utf-8", errors="replace") as handle:
        for line in handle:
            fields = line.strip().split(",")
            kind = fields[0].lstrip("\ufeff")
            if kind == "frame":
                break
            n_header += 1
            if kind == "info" and len(fields) >= 3 and fields[1] == "framecount":
                declared = int(fields[2])
            elif kind == "lefthanded":
                mirror = True
            elif kind not in ("comment", "info", "righthanded", "rigidbody", ""):
                raise CaptureFormatError(f"{path}: line {n_header}: unknown Motive CSV row type {kind!r}")
    notes = ["Motive CSV 1.1: marker ids are Motive's trace fragments (re-IDed after each dropout), not true labels"]
    if mirror:
        notes.append("left-handed export mirrored to right-handed (z -> -z)")
    header = FileHeader(source_format="motiveCsv", rate=None, units=None, up_axis="Y", up_axis_reason=UP_REASON,
                        n_frames_declared=declared, notes=notes)
    column_of_id: dict[str, int] = {}

    def parse(rows: list[str], first_line: int, n_cut: int) -> RawBlock:
        numbers, times, counts, positions, labels = [], [], [], [], []
        for offset, row in enumerate(rows):
            fields = row.split(",")
            if fields[0] == "rigidbody":
                continue
            where = f"{path}: line {first_line + offset}"
            if fields[0] != "frame":
                raise CaptureFormatError(f"{where}: expected a frame row, found {fields[0]!r}")
            try:
                numbers.append(int(fields[1]))
                times.append(float(fields[2]))
                at = 4 + RIGID_BODY_FIELDS * int(fields[3])
                n_markers = int(fields[at])
                markers = fields[at + 1 : at + 1 + 5 * n_markers]
                if len(markers) < 5 * n_markers:
                    raise CaptureFormatError(f"{where}: frame row ends before its {n_markers} markers")
                xyz = np.array([markers[k : k + 3] for k in range(0, len(markers), 5)], dtype=np.float64)
            except (ValueError, IndexError):
                raise CaptureFormatError(f"{where}: malformed frame row") from None
            if n_markers and not np.isfinite(xyz).all():
                raise CaptureContentError(f"{where}: a marker coordinate is NaN or inf")
            counts.append(n_markers)
            positions.append(xyz.reshape(-1, 3))
            for marker_id in markers[3::5]:
                if marker_id not in column_of_id:
                    column_of_id[marker_id] = len(header.marker_names)
                    header.marker_names.append(f"Marker-{marker_id}")
                labels.append(column_of_id[marker_id])
        block_positions = np.concatenate(positions) if positions else np.zeros((0, 3))
        if mirror:
            block_positions = block_positions * np.array([1.0, 1.0, -1.0])
        return RawBlock(
            frame_numbers=np.asarray(numbers, dtype=np.int64), times=np.asarray(times),
            positions=block_positions, counts=np.asarray(counts, dtype=np.int64),
            labels=np.asarray(labels, dtype=np.int64), n_dropped=n_cut,
        )

    def blocks():
        for rows, first_line, n_cut in iter_text_chunks(path, ",", n_header, chunk_frames):
            yield parse(rows, first_line, n_cut)

    return header, blocks()


def _key_values(line: str) -> dict[str, str]:
    fields = [field.strip() for field in line.split(",")]
    return {fields[i]: fields[i + 1] for i in range(0, len(fields) - 1, 2) if fields[i]}


def _open_table(path: Path, chunk_frames: int | None):
    """The labeled table layout (Motive 1.2x and later)."""
    with open(path, encoding="utf-8", errors="replace") as handle:
        lines = []
        for line in handle:
            lines.append(line.rstrip("\r\n"))
            if line.startswith("Frame,"):
                break
            if len(lines) > 20:
                raise CaptureFormatError(f"{path}: Motive CSV header has no 'Frame,Time' row in its first 20 lines")
        else:
            raise CaptureFormatError(f"{path}: Motive CSV header is truncated (no 'Frame,Time' row)")
    settings = _key_values(lines[0].lstrip("\ufeff"))
    table_rows = [line.split(",") for line in lines[1:] if line.strip(", ")]
    axis_row, component_row = table_rows[-1], table_rows[-2] if len(table_rows) >= 2 else []
    labelled: dict[str, list[str]] = {}
    unlabelled = []
    for row in table_rows[:-2]:
        label = next((cell for cell in row[:2] if cell in ("Type", "Name", "ID", "Parent")), None)
        if label:
            labelled[label] = row
        else:
            unlabelled.append(row)
    for label, row in zip([k for k in ("Type", "Name", "ID") if k not in labelled], unlabelled):
        labelled[label] = row  # older exports write these rows without their label cell

    def cell(row: list[str], column: int) -> str:
        return row[column].strip() if column < len(row) else ""

    type_row, name_row = labelled.get("Type", []), labelled.get("Name", [])
    names: list[str] = []
    columns: list[int] = []
    n_left_out = 0
    # column of the file -> column of the parsed table (the text TimeCode column is dropped)
    numeric = {c: k for k, c in enumerate(c for c, name in enumerate(axis_row) if name.strip() != "TimeCode")}
    for c, axis in enumerate(axis_row):
        if c < 2 or c not in numeric:
            continue
        kind = cell(type_row, c) or "Marker"
        if kind != "Marker" or cell(component_row, c) != "Position":
            n_left_out += 1
            continue
        if axis.strip() not in ("X", "Y", "Z"):
            continue
        if axis.strip() == "X":
            if cell(axis_row, c + 1) != "Y" or cell(axis_row, c + 2) != "Z":
                raise CaptureFormatError(f"{path}: Motive marker column {c + 1} is not an X, Y, Z triple")
            names.append(cell(name_row, c) or f"marker_{len(names) + 1}")
            columns.append(numeric[c])
    if not names:
        raise CaptureContentError(f"{path}: the Motive export has no marker position columns (zero markers)")
    rate_text = settings.get("Export Frame Rate") or settings.get("Capture Frame Rate")
    declared = settings.get("Total Exported Frames")
    notes = []
    if n_left_out:
        notes.append(f"left out {n_left_out} columns that are not marker positions (rigid bodies, bones, qualities)")
    header = FileHeader(
        source_format="motiveCsv", rate=float(rate_text) if rate_text else None,
        units=parse_unit(settings["Length Units"], str(path)) if "Length Units" in settings else None,
        up_axis="Y", up_axis_reason=UP_REASON, marker_names=names,
        n_frames_declared=int(declared) if declared else None, notes=notes,
    )
    drop_timecode = len(numeric) != len(axis_row)
    index = np.array(columns)[:, None] + np.arange(3)

    def blocks():
        for rows, first_line, n_cut in iter_text_chunks(path, ",", len(lines), chunk_frames):
            if drop_timecode:
                rows = [",".join(f for c, f in enumerate(row.split(",")) if c in numeric) for row in rows]
            table = parse_rows(rows, ",", str(path), first_line)
            if len(table) == 0:
                continue
            block, _ = block_from_dense(str(path), frame_numbers(table[:, 0], str(path), first_line), table[:, 1],
                                        marker_columns(table, index), n_dropped=n_cut)
            yield block

    return header, blocks()
