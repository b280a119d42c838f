"""C3D files: read through ezc3d (the pure-Python ``c3d`` package for files ezc3d refuses), write for round trips.

What the reader takes from the file (C3D User Guide, POINT group):

* markers: every POINT except those listed under ``POINT:ANGLES``, ``FORCES``,
  ``MOMENTS``, ``POWERS``, ``SCALARS``, ``REACTIONS`` or ``MODELED`` (Vicon stores
  joint angles, forces and model outputs as points);
* a sample is missing where ezc3d gives NaN or its residual is negative (the
  C3D "invalid" flag);
* ``POINT:UNITS`` (missing: guessed by the caller), ``POINT:RATE``, the header's
  first frame, and the up axis from ``POINT:Y_SCREEN`` (the lab axis drawn
  upwards; its sign is ignored because Qualisys writes ``-Z`` for a Z-up lab),
  else Z, the usual C3D lab frame;
* the camera count where the per-sample camera masks say (a lower bound: the
  format has 7 mask bits);
* truncation: ezc3d reads the complete frames of a cut-off file without a
  word, so the frame count is also taken from the raw header block; fewer
  frames than it declares is an error unless ``allow_truncated``.

ezc3d reads the whole file (peak memory about 12x the file size: 0.87 GB for
a 67 MB, 60,000-frame, 70-marker file; tools/bench_ingest.py); blocks of
``chunk_frames`` are cut from it. Streaming frame by frame with the ``c3d``
package was tried and left out: it disagrees with ezc3d on real files (all
samples invalid in C3D.ORG sample_30/marche281.c3d, different camera
bits), so a long session is bounded in memory only in the text formats.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nrusd.capture.model import LabeledTraces
from nrusd.capture.readers import FileHeader, block_from_dense
from nrusd.capture.units import METRES_PER_UNIT, from_y_up, parse_unit
from nrusd.errors import CaptureFormatError, ParameterError
from nrusd.fileio import atomic_output

NON_MARKER_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS", "MODELED")


def _values(group: dict, name: str) -> list:
    entry = group.get(name)
    if entry is None:
        return []
    value = entry["value"]
    return [str(v).strip() for v in value] if isinstance(value, list) else list(np.ravel(value))


def _labels(point: dict, n_points: int) -> list[str]:
    """POINT:LABELS, LABELS2, ... joined; blank or missing labels become ``point_<n>``."""
    names: list[str] = []
    for key in ["LABELS"] + [f"LABELS{i}" for i in range(2, 100)]:
        if key not in point:
            break
        names += _values(point, key)
    names = names[:n_points] + [""] * (n_points - len(names))
    return [name or f"point_{i + 1}" for i, name in enumerate(names)]


def _non_marker_labels(point: dict) -> set[str]:
    labels: set[str] = set()
    for group in NON_MARKER_GROUPS:
        labels.update(v for v in _values(point, group) if isinstance(v, str) and v)
    return labels


def _read_ezc3d(path: Path):
    """(positions (F, N, 3) with NaN gaps, POINT parameters, rate, first frame, camera masks (7, N, F))."""
    import ezc3d

    data = ezc3d.c3d(str(path))
    point = data["parameters"]["POINT"]
    points = data["data"]["points"]
    residuals = data["data"]["meta_points"]["residuals"]
    positions = np.transpose(points[:3], (2, 1, 0)).astype(np.float64)
    if residuals.size:
        positions[np.transpose(residuals[0] < 0)] = np.nan
    header = data["header"]["points"]
    masks = data["data"]["meta_points"]["camera_masks"]
    return positions, point, float(header["frame_rate"]), int(header["first_frame"]), masks


def _import_c3d_package(path: Path, why: str):
    try:
        import c3d
    except ImportError:
        raise CaptureFormatError(f"{path}: {why}, and the pure-Python package 'c3d' is not installed") from None
    return c3d


def _package_point_parameters(reader) -> dict:
    """The POINT parameters a ``c3d.Reader`` holds, in the dict layout ezc3d uses."""
    group = reader.get("POINT")
    point = {}
    for name in ("UNITS", "Y_SCREEN", *NON_MARKER_GROUPS):
        param = group.get(name) if group is not None else None
        if param is not None:
            point[name] = {"value": [param.string_value.strip()] if name in ("UNITS", "Y_SCREEN")
                           else [text.strip() for text in param.string_array.ravel()]}
    point["LABELS"] = {"value": [str(label).strip() for label in reader.point_labels]}
    return point


def _package_frames(frames: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(positions (F, N, 3) with NaN where the residual is negative, camera masks (7, N, F)) from c3d frames.

    Each frame from ``c3d.Reader.read_frames`` is (N, 5): x, y, z, residual, camera bits.
    """
    stacked = np.stack(frames).astype(np.float64)
    positions = stacked[:, :, :3].copy()
    positions[stacked[:, :, 3] < 0] = np.nan
    cameras = stacked[:, :, 4].astype(np.int64)
    masks = np.stack([(cameras >> bit) & 1 for bit in range(7)]).transpose(0, 2, 1).astype(bool)
    return positions, masks


def _read_c3d_package(path: Path, ezc3d_error: str):
    """The same as :func:`_read_ezc3d` through the pure-Python ``c3d`` package (SGI/MIPS files)."""
    c3d = _import_c3d_package(path, f"ezc3d cannot read this C3D ({ezc3d_error})")
    try:
        with open(path, "rb") as handle:
            reader = c3d.Reader(handle)
            frames = [points for _, points, _ in reader.read_frames(copy=True)]
            point = _package_point_parameters(reader)
            rate, first = float(reader.point_rate), int(reader.first_frame) - 1
    except Exception as error:  # the c3d package raises plain ValueError/struct.error on junk
        raise CaptureFormatError(f"{path}: not a readable C3D file ({ezc3d_error}; c3d package: {error})") from None
    if not frames:
        raise CaptureFormatError(f"{path}: the C3D file holds no frames")
    positions, masks = _package_frames(frames)
    return positions, point, rate, first, masks


def declared_frames(path: Path) -> int | None:
    """Frame count in the C3D header block (words 4 and 5: first and last frame), None if unknowable.

    Read from the raw bytes because ezc3d quietly shortens a truncated file
    and rewrites its header and POINT:FRAMES to match. The header words are
    16-bit: a last frame of 65535 means "more than fits", so None.
    """
    with open(path, "rb") as handle:
        head = handle.read(512)
        if len(head) < 10 or head[1] != 0x50:
            return None
        handle.seek((head[0] - 1) * 512 + 3)
        processor = handle.read(1)
    order = ">" if processor == bytes([86]) else "<"  # 84 Intel, 85 DEC (both little-endian words), 86 MIPS
    first, last = np.frombuffer(head[6:10], dtype=f"{order}u2")
    if last == 0xFFFF or last < first:
        return None
    return int(last) - int(first) + 1


def _file_header(path: Path, point: dict, rate: float, n_points: int, notes: list[str]) -> tuple[FileHeader, np.ndarray]:
    """The FileHeader of a C3D and the (N,) mask of its points that are markers."""
    names = _labels(point, n_points)
    non_markers = _non_marker_labels(point)
    keep = np.array([name not in non_markers for name in names], dtype=bool)
    if (~keep).any():
        notes.append(f"left out {int((~keep).sum())} non-marker points (POINT:ANGLES/FORCES/MOMENTS/POWERS/...)")
    units = _values(point, "UNITS")
    unit = parse_unit(units[0], str(path)) if units and units[0] else None
    screen = _values(point, "Y_SCREEN")
    if screen and screen[0] and screen[0][-1].upper() in "XYZ":
        up_axis, reason = screen[0][-1].upper(), f"POINT:Y_SCREEN = {screen[0]}"
    else:
        up_axis, reason = "Z", "C3D lab convention; the file has no POINT:Y_SCREEN"
    header = FileHeader(
        source_format="c3d", rate=rate, units=unit, up_axis=up_axis, up_axis_reason=reason,
        marker_names=[name for name, kept in zip(names, keep) if kept], n_frames_declared=declared_frames(path),
        notes=notes,
    )
    return header, keep


def _count_cameras(header: FileHeader, masks: np.ndarray) -> None:
    """Set the header's camera count from the (7, N, F) camera masks: the bits ever set."""
    header.camera_count = int(masks.any(axis=(1, 2)).sum()) if masks.size else 0
    if header.camera_count:
        header.notes.append(f"camera count {header.camera_count} from the C3D camera masks (the format records at most 7)")


def open_c3d(path: Path, *, chunk_frames: int | None = None):
    """FileHeader and RawBlock iterator for a C3D file (see the module docstring)."""
    notes: list[str] = []
    try:
        positions, point, rate, first, masks = _read_ezc3d(path)
    except Exception as error:  # ezc3d raises RuntimeError/IndexError/MemoryError with C++ texts
        message = " ".join(str(error).split())[:160] or type(error).__name__
        positions, point, rate, first, masks = _read_c3d_package(path, message)
        notes.append(f"read with the pure-Python c3d package (ezc3d: {message})")
    n_frames, n_points = positions.shape[:2]
    if n_frames == 0:
        raise CaptureFormatError(f"{path}: the C3D file holds no frames")
    header, keep = _file_header(path, point, rate, n_points, notes)
    _count_cameras(header, masks)
    markers = positions[:, keep]
    numbers = first + np.arange(n_frames, dtype=np.int64)

    def blocks():
        step = chunk_frames or n_frames
        for start in range(0, n_frames, step):
            block, _ = block_from_dense(str(path), numbers[start : start + step], None, markers[start : start + step])
            yield block

    return header, blocks()


def write_c3d(path: str | os.PathLike, traces: LabeledTraces, *, units: str = "mm", up_axis: str = "Z") -> Path:
    """Write labeled traces as a C3D file (for round trips and benchmarks), atomically.

    Parameters
    ----------
    path : path-like
        Output ``.c3d`` file.
    traces : LabeledTraces
        ``(F, M, 3)`` metres, Y up; NaN samples are written as missing (residual -1).
    units : {"m", "cm", "mm"}
        ``POINT:UNITS`` of the file; coordinates are scaled to it (stored as float32).
    up_axis : {"X", "Y", "Z"}
        Lab up axis of the file (``POINT:Y_SCREEN``); Y-up traces are rotated into it.
    """
    import ezc3d

    if units not in METRES_PER_UNIT:
        raise ParameterError(f"units must be m, cm or mm, got {units!r}")
    if up_axis not in ("X", "Y", "Z"):
        raise ParameterError(f"up_axis must be X, Y or Z, got {up_axis!r}")
    path = Path(path)
    positions = from_y_up(traces.positions, up_axis) / METRES_PER_UNIT[units]
    points = np.ones((4, traces.n_markers, traces.n_frames))
    points[:3] = np.transpose(positions, (2, 1, 0))
    data = ezc3d.c3d()
    data["parameters"]["POINT"]["RATE"]["value"] = [float(traces.rate)]
    data["parameters"]["POINT"]["LABELS"]["value"] = list(traces.names)
    data["data"]["points"] = points
    data.add_parameter("POINT", "UNITS", [units])
    data.add_parameter("POINT", "Y_SCREEN", [f"+{up_axis}"])
    data.add_parameter("POINT", "X_SCREEN", ["+Y" if up_axis == "X" else "+X"])
    with atomic_output(path) as temp_path:
        data.write(str(temp_path))
    return path
