"""Read capture files (C3D, TRC, Motive CSV, plain CSV) into :class:`UnlabeledFrames`.

Every format module turns its file into a :class:`FileHeader` (what the file
says about itself) and an iterator of :class:`RawBlock` (frames in the file's
own units and axes). This module does the rest once for all formats
(DESIGN.md, "state once, enforce in the readers"):

* units: the file's, else guessed from the capture volume (and said so); absurd
  magnitudes are a ``wrong units?`` error;
* axes: the file's up axis (or the format's convention) rotated to Y up;
* frame numbers and timestamps: strictly increasing, skipped frame numbers
  become empty frames, the rate comes from the file or the timestamps;
* truncation: a file holding fewer frames than its header declares is an
  error unless ``allow_truncated`` (then a warning in ``meta.conversions``);
* labels kept (index into ``meta.marker_names``) or dropped.

Text formats are read in chunks of frames (:class:`CaptureStream`), so a long
session streams through in bounded memory; ezc3d reads a C3D file whole.
"""
from __future__ import annotations

import dataclasses
import importlib
import io
import itertools
import os
import re
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nrusd.capture import units as unit_conv
from nrusd.capture.model import (
    CaptureMeta,
    LabeledTraces,
    UnlabeledFrames,
    traces_from_labeled_frames,
)
from nrusd.errors import CaptureContentError, CaptureFormatError, ParameterError

DEFAULT_CHUNK_FRAMES = 10_000  # frames per block when streaming a text file


@dataclass
class FileHeader:
    """What a capture file says about itself, before its frames are read.

    ``marker_names`` may grow while blocks are read (Motive CSV 1.1 names a
    marker when it first appears); ``notes`` are the format reader's own
    conversions (points left out, conventions assumed).
    """

    source_format: str  # CaptureMeta.source_format: c3d, trc, motiveCsv, csv
    rate: float | None
    units: str | None  # the file's length unit, None if it does not say
    up_axis: str  # the file's up axis, or the format's convention
    up_axis_reason: str
    marker_names: list[str] = field(default_factory=list)
    n_frames_declared: int | None = None
    camera_count: int = 0
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class RawBlock:
    """Consecutive frames in the file's own units and axes, ragged as CSR.

    Parameters
    ----------
    frame_numbers : (n,) int64
        The file's frame numbers, strictly increasing.
    times : (n,) float64 or None
        Timestamps in seconds where the file has them.
    positions : (P, 3) float64
        Finite samples, frame after frame.
    counts : (n,) int64
        Samples per frame.
    labels : (P,) int64
        Index of each sample's marker in ``FileHeader.marker_names``.
    n_dropped : int
        Rows of the file that were cut off mid-row (a truncated last line).
    """

    frame_numbers: np.ndarray
    times: np.ndarray | None
    positions: np.ndarray
    counts: np.ndarray
    labels: np.ndarray
    n_dropped: int = 0


def block_from_dense(
    where: str,
    frame_numbers: np.ndarray,
    times: np.ndarray | None,
    dense: np.ndarray,
    *,
    zero_is_missing: bool = False,
    n_dropped: int = 0,
) -> tuple[RawBlock, int]:
    """A :class:`RawBlock` from ``(n, M, 3)`` samples where an all-NaN triple is a gap.

    A triple with only some coordinates NaN, or any inf, is malformed
    (CaptureContentError naming the frame and marker). With
    ``zero_is_missing`` an exact (0, 0, 0) is a gap too (OpenSim/Cortex write
    it for "not seen"); the number of such triples is returned.
    """
    dense = np.asarray(dense, dtype=np.float64)
    nan = np.isnan(dense)
    partial = nan.any(axis=2) & ~nan.all(axis=2)
    infinite = np.isinf(dense).any(axis=2)
    for bad, what in ((infinite, "an infinite coordinate"), (partial, "NaN in only some of x, y, z")):
        if bad.any():
            frame, marker = np.argwhere(bad)[0]
            raise CaptureContentError(
                f"{where}: frame {int(frame_numbers[frame])}, marker column {int(marker) + 1} has {what}"
            )
    present = ~nan.any(axis=2)
    n_zero = 0
    if zero_is_missing:
        zero = present & (dense == 0.0).all(axis=2)
        n_zero = int(zero.sum())
        present &= ~zero
    frame_index, marker_index = np.nonzero(present)
    block = RawBlock(
        frame_numbers=np.asarray(frame_numbers, dtype=np.int64),
        times=None if times is None else np.asarray(times, dtype=np.float64),
        positions=dense[frame_index, marker_index],
        counts=present.sum(axis=1).astype(np.int64),
        labels=marker_index.astype(np.int64),
        n_dropped=n_dropped,
    )
    return block, n_zero


def frame_numbers(column: np.ndarray, where: str, first_line: int) -> np.ndarray:
    """(n,) int64 frame numbers from a parsed text column; CaptureFormatError naming the line of a blank one."""
    if np.isnan(column).any():
        line = first_line + int(np.argmax(np.isnan(column)))
        raise CaptureFormatError(f"{where}: line {line}: row without a frame number")
    return column.astype(np.int64)


def marker_columns(table: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``(n, M, 3)`` samples at the columns ``index (M, 3)`` of a parsed ``(n, W)`` table.

    Columns beyond the table's width (every row of the chunk ended early) are NaN: gaps.
    """
    width = int(index.max()) + 1
    if table.shape[1] < width:
        table = np.pad(table, ((0, 0), (0, width - table.shape[1])), constant_values=np.nan)
    return table[:, index]


def read_first_line(path: str | os.PathLike) -> str:
    """The first line of a text capture file, without its line end or a UTF-8 byte-order mark."""
    with open(path, encoding="utf-8", errors="replace") as handle:
        return handle.readline().rstrip("\r\n").lstrip("\ufeff")


def check_input_file(path: str | os.PathLike) -> Path:
    """The path of an existing, non-empty regular file (CaptureFormatError otherwise)."""
    path = Path(path)
    if not path.exists():
        raise CaptureFormatError(f"{path}: no such file")
    if not path.is_file():
        raise CaptureFormatError(f"{path}: not a regular file")
    if path.stat().st_size == 0:
        raise CaptureFormatError(f"{path}: file is empty")
    return path


def _lazy_opener(module: str, function: str) -> Callable:
    """An opener that imports its format module on first use (the format modules import this one)."""

    def open_format(path: Path, chunk_frames: int | None):
        return getattr(importlib.import_module(module), function)(path, chunk_frames=chunk_frames)

    open_format.__name__ = function
    return open_format


# name -> opener(path, chunk_frames) -> (FileHeader, Iterator[RawBlock])
FORMATS: dict[str, Callable] = {
    "c3d": _lazy_opener("nrusd.capture.c3d", "open_c3d"),
    "trc": _lazy_opener("nrusd.capture.trc", "open_trc"),
    "motive-csv": _lazy_opener("nrusd.capture.motive_csv", "open_motive_csv"),
    "csv": _lazy_opener("nrusd.capture.plain_csv", "open_plain_csv"),
}


def detect_format(path: str | os.PathLike) -> str:
    """The FORMATS name for a file, from its suffix and, for .csv, its first line."""
    path = check_input_file(path)
    suffix = path.suffix.lower()
    if suffix in (".c3d", ".trc"):
        return suffix[1:]
    if suffix in (".csv", ".txt"):
        with open(path, "rb") as handle:
            first = handle.readline(4096).decode("utf-8", errors="replace").lstrip("\ufeff").strip()
        if first.startswith(("Format Version", "comment,", "info,")):
            return "motive-csv"
        return "csv"
    with open(path, "rb") as handle:
        head = handle.read(512)
    if len(head) >= 2 and head[1] == 0x50:  # C3D header word 1: parameter-section key 0x50
        return "c3d"
    raise CaptureFormatError(f"{path}: cannot tell the capture format from the name (use --format {'|'.join(FORMATS)})")


class CaptureStream:
    """A capture file read chunk by chunk, converted to metres and Y up.

    Iterating yields ``(start, frames)``: ``frames`` is an :class:`UnlabeledFrames`
    for frames ``start`` to ``start + frames.n_frames - 1`` of the session
    (time codes of the output). :attr:`meta` is final once iteration ends
    (marker names found late and truncation warnings are added by then).

    Parameters are those of :func:`read_capture`, plus ``chunk_frames``:
    frames per chunk for text formats (None: the whole file at once).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        fmt: str | None = None,
        units: str = "auto",
        up_axis: str = "auto",
        keep_labels: bool = False,
        progress: Callable[[int], None] | None = None,
        rate: float | None = None,
        allow_truncated: bool = False,
        chunk_frames: int | None = DEFAULT_CHUNK_FRAMES,
    ) -> None:
        unit_conv.check_unit_option(units)
        unit_conv.check_up_axis_option(up_axis)
        if fmt is not None and fmt not in FORMATS:
            raise ParameterError(f"unknown capture format {fmt!r} (expected one of {', '.join(FORMATS)})")
        if rate is not None and not (np.isfinite(rate) and rate > 0):
            raise ParameterError(f"rate must be a positive number of frames per second, got {rate!r}")
        if chunk_frames is not None and chunk_frames < 1:
            raise ParameterError(f"chunk_frames must be at least 1, got {chunk_frames!r}")
        self.path = check_input_file(path)
        self.fmt = fmt or detect_format(self.path)
        self.units_option, self.up_axis_option = units, up_axis
        self.keep_labels, self.progress, self.rate_option = keep_labels, progress, rate
        self.allow_truncated = allow_truncated
        self.header, self._blocks = FORMATS[self.fmt](self.path, chunk_frames)
        self.meta: CaptureMeta | None = None
        self.n_frames = 0
        self.n_points = 0

    def _resolve(self, first: RawBlock) -> tuple[str, str, list[str]]:
        """Unit, up axis and the conversion sentences, decided on the first block."""
        header = self.header
        sentences = []
        if self.units_option != "auto":
            unit = self.units_option
            said = f" (the file says {header.units})" if header.units and header.units != unit else ""
            sentences.append(f"units {unit} as given by --units{said}")
        elif header.units is not None:
            unit = header.units
        else:
            unit, sentence = unit_conv.guess_unit(first.positions)
            sentences.append(sentence + " from the first frames")
        if unit != "m":
            sentences.append(f"{unit} -> m (x {unit_conv.METRES_PER_UNIT[unit]:g})")
        elif self.units_option == "auto" and header.units == "m":
            sentences.append("units m as the file says: no scaling")
        if self.up_axis_option != "auto":
            up_axis, reason = self.up_axis_option, "given by --up-axis"
        else:
            up_axis, reason = header.up_axis, header.up_axis_reason
        sentences.append(unit_conv.axis_sentence(up_axis, reason))
        return unit, up_axis, sentences

    def _rate(self, first: RawBlock) -> tuple[float, str | None]:
        if self.rate_option is not None:
            return float(self.rate_option), f"rate {self.rate_option:g} Hz as given by --rate"
        if self.header.rate is not None:
            return float(self.header.rate), None
        if first.times is not None and len(first.times) >= 2:
            # per frame number, so that skipped frame numbers do not halve the rate
            step = float(np.median(np.diff(first.times) / np.maximum(np.diff(first.frame_numbers), 1)))
            if step > 0:
                rate = round(1.0 / step, 3)  # timestamps are printed to a few decimals
                return rate, f"rate {rate:g} Hz from the timestamps (the file does not state it)"
        raise CaptureContentError(
            f"{self.path}: the file gives no capture rate and no timestamps to derive it from (use --rate)"
        )

    def _check_order(self, block: RawBlock, next_number: int, last_time: float | None) -> float | None:
        """CaptureContentError unless frame numbers and timestamps rise strictly; the block's last time."""
        numbers, where = block.frame_numbers, str(self.path)
        steps = np.diff(numbers)
        if numbers[0] < next_number or (steps <= 0).any():
            bad = int(numbers[0]) if numbers[0] < next_number else int(numbers[1:][steps <= 0][0])
            raise CaptureContentError(f"{where}: frame numbers are not increasing (frame {bad} repeats or goes back)")
        if block.times is None:
            return last_time
        if not np.isfinite(block.times).all():
            raise CaptureContentError(f"{where}: a timestamp is NaN or inf")
        times = block.times if last_time is None else np.concatenate([[last_time], block.times])
        back = np.diff(times) <= 0
        if back.any():
            at = float(times[1:][back][0])
            raise CaptureContentError(f"{where}: timestamps are not increasing (time {at:g} s repeats or goes back)")
        return float(block.times[-1])

    def _held_until_sized(self) -> tuple[Iterator[RawBlock], list[RawBlock]]:
        """The remaining blocks, and the first ones held back until one has samples to guess the unit from.

        Only a unit guess needs samples; otherwise nothing is held.
        """
        blocks = iter(self._blocks)
        held: list[RawBlock] = []
        if self.units_option != "auto" or self.header.units is not None:
            return blocks, held
        for block in blocks:
            held.append(block)
            if len(block.positions):
                break
        return blocks, held

    def __iter__(self) -> Iterator[tuple[int, UnlabeledFrames]]:
        where = str(self.path)
        unit = up_axis = None
        base_meta = None
        next_number = first_number = None
        last_time = None
        n_dropped = n_numbered = 0
        own: list[str] = []
        blocks, held = self._held_until_sized()
        for block in itertools.chain(held, blocks):
            if len(block.frame_numbers) == 0:
                continue
            if unit is None:
                unit, up_axis, own = self._resolve(next((b for b in held if len(b.positions)), block))
                rate, rate_sentence = self._rate(block)
                if rate_sentence:
                    own.append(rate_sentence)
                first_number = next_number = int(block.frame_numbers[0])
                base_meta = CaptureMeta(
                    rate=rate, source_file=str(self.path.resolve()), source_format=self.header.source_format,
                    original_units=unit, original_up_axis=up_axis, camera_count=self.header.camera_count,
                    first_frame=first_number,
                )
            last_time = self._check_order(block, next_number, last_time)
            numbers = block.frame_numbers
            # skipped frame numbers become empty frames, so frame i stays time code i
            index = numbers - first_number
            start = int(next_number - first_number)
            n_frames = int(index[-1]) + 1 - start
            counts = np.zeros(n_frames, dtype=np.int64)
            counts[index - start] = block.counts
            positions_m = block.positions * unit_conv.METRES_PER_UNIT[unit]
            unit_conv.check_magnitudes(positions_m, unit, where)
            positions_m = unit_conv.to_y_up(positions_m, up_axis)
            n_dropped += block.n_dropped
            n_numbered += len(numbers)
            meta = dataclasses.replace(base_meta, marker_names=tuple(self.header.marker_names),
                                       conversions=tuple(self.header.notes) + tuple(own))
            frames = UnlabeledFrames(
                positions=positions_m,
                frame_offsets=np.concatenate([[0], np.cumsum(counts)]),
                meta=dataclasses.replace(meta, first_frame=first_number + start),
                labels=block.labels if self.keep_labels else None,
            )
            next_number = int(numbers[-1]) + 1
            self.n_frames = start + n_frames
            self.n_points += frames.n_points
            if self.progress is not None:
                self.progress(self.n_frames)
            yield start, frames
        if base_meta is None:
            raise CaptureContentError(f"{where}: the file holds no frames")
        sentences = list(self.header.notes) + own
        n_skipped = self.n_frames - n_numbered
        if n_skipped:
            sentences.append(f"{n_skipped} frame numbers missing from the file became empty frames")
        declared = self.header.n_frames_declared
        if n_dropped or (declared is not None and self.n_frames < declared):
            what = f"the header declares {declared} frames, the file holds {self.n_frames}" if declared else ""
            if n_dropped:
                what = ", ".join(filter(None, [what, f"{n_dropped} row(s) cut off mid-row"]))
            if not self.allow_truncated:
                raise CaptureFormatError(f"{where}: file is truncated ({what}; use --allow-truncated to read what is there)")
            sentences.append(f"WARNING: file is truncated ({what}): read the {self.n_frames} complete frames")
        if self.n_points == 0:
            raise CaptureContentError(f"{where}: no marker samples in any frame (zero markers, or every sample missing)")
        self.meta = dataclasses.replace(base_meta, marker_names=tuple(self.header.marker_names),
                                        camera_count=self.header.camera_count, conversions=tuple(sentences))


def read_capture(
    path: str | os.PathLike,
    *,
    fmt: str | None = None,
    units: str = "auto",
    up_axis: str = "auto",
    keep_labels: bool = False,
    progress: Callable[[int], None] | None = None,
    rate: float | None = None,
    allow_truncated: bool = False,
) -> UnlabeledFrames:
    """Read a whole capture file into metres, Y up.

    Parameters
    ----------
    path : path-like
        A C3D, TRC, Motive CSV or plain CSV file.
    fmt : {"c3d", "trc", "motive-csv", "csv"} or None
        None: from the suffix and, for .csv, the first line.
    units : {"auto", "m", "cm", "mm"}
        "auto": the file's unit, else guessed from the capture volume (said in
        ``meta.conversions``).
    up_axis : {"auto", "X", "Y", "Z"}
        "auto": the file's up axis (C3D ``POINT:Y_SCREEN``) or the format's convention.
    keep_labels : bool
        Set ``labels`` to each sample's index in ``meta.marker_names``.
    progress : callable(n_frames_done) or None
    rate : float or None
        Frames per second, overriding the file (needed for a CSV without a time column).
    allow_truncated : bool
        Read a file holding fewer frames than its header declares, with a
        warning in ``meta.conversions``, instead of failing.

    Returns
    -------
    UnlabeledFrames
        ``positions (P, 3)`` metres, Y up; one frame per frame number from the
        first to the last in the file.
    """
    stream = CaptureStream(path, fmt=fmt, units=units, up_axis=up_axis, keep_labels=keep_labels,
                           progress=progress, rate=rate, allow_truncated=allow_truncated)
    return collect_frames(stream)


def collect_frames(stream: CaptureStream) -> UnlabeledFrames:
    """Read all of ``stream`` into one :class:`UnlabeledFrames` with the final metadata."""
    chunks = [frames for _, frames in stream]
    offsets = [np.zeros(1, dtype=np.int64)]
    total = 0
    for frames in chunks:
        offsets.append(frames.frame_offsets[1:] + total)
        total += frames.n_points
    return UnlabeledFrames(
        positions=np.concatenate([frames.positions for frames in chunks]),
        frame_offsets=np.concatenate(offsets),
        meta=stream.meta,
        labels=np.concatenate([frames.labels for frames in chunks]) if stream.keep_labels else None,
    )


def file_traces(frames: UnlabeledFrames, source: str | os.PathLike) -> LabeledTraces:
    """``(F, M, 3)`` traces of a capture read with ``keep_labels``, one column per marker the file names.

    CaptureContentError naming ``source`` if the file names no markers (``--labeled`` needs them).
    """
    if not frames.meta.marker_names:
        raise CaptureContentError(f"{source}: --labeled asked for, but the file has no marker labels")
    return traces_from_labeled_frames(frames, n_markers=len(frames.meta.marker_names))


def parse_rows(lines: list[str], delimiter: str, where: str, first_line: int) -> np.ndarray:
    """``(n, W)`` float64 from text rows of numbers; an empty field is NaN.

    Rows are padded to the widest; ``W`` is that width. Fast path: numpy's
    C ``loadtxt`` after writing ``nan`` into the empty fields. ``first_line``
    is the file line number of ``lines[0]``, for the error message.
    """
    if not lines:
        return np.zeros((0, 0))
    widths = [line.count(delimiter) for line in lines]
    width = max(widths)
    text = "\n".join(line + delimiter * (width - n) for line, n in zip(lines, widths))
    # numbers hold no spaces, and some writers pad fields with them (Cortex: a field of " ")
    text = _fill_empty_fields(text.replace(" ", ""), delimiter)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.loadtxt(io.StringIO(text), delimiter=delimiter, ndmin=2, dtype=np.float64, comments=None)
    except ValueError as error:
        match = re.search(r"at row (\d+), column (\d+)", str(error))
        bad = re.search(r"string '([^']*)'", str(error))
        if match:
            line = first_line + int(match.group(1))  # loadtxt counts rows from 0
            value = f" {bad.group(1)!r}" if bad else ""
            raise CaptureFormatError(
                f"{where}: line {line}, field {match.group(2)}: not a number{value}"
            ) from None
        raise CaptureFormatError(f"{where}: lines {first_line}-{first_line + len(lines) - 1}: {error}") from None


def _fill_empty_fields(text: str, delimiter: str) -> str:
    """``nan`` in every empty field of ``text`` (plain str.replace: ~10x faster than a regex here)."""
    doubled, filled = delimiter * 2, f"{delimiter}nan{delimiter}"
    # two passes: replace() does not overlap, so a run of three delimiters needs the second
    text = text.replace(doubled, filled).replace(doubled, filled)
    text = text.replace(f"\n{delimiter}", f"\nnan{delimiter}").replace(f"{delimiter}\n", f"{delimiter}nan\n")
    if text.startswith(delimiter):
        text = "nan" + text
    if text.endswith(delimiter):
        text += "nan"
    return text


def iter_text_chunks(
    path: Path, delimiter: str, n_header_lines: int, chunk_frames: int | None, *, stop_at_blank: bool = False
) -> Iterator[tuple[list[str], int, int]]:
    """Data rows of a text capture after its header, ``chunk_frames`` rows at a time.

    Yields ``(rows, first_line, n_cut)``: rows without line ends (blank rows
    and rows of bare delimiters skipped), the file line number of the first
    row, and 1 if the file's last row was cut off mid-row (it has no line end
    and fewer fields than the row before it; that row is left out), else 0.
    With ``stop_at_blank`` the data end at the first blank row after them
    (Vicon Nexus CSV: the next section follows).
    """
    step = chunk_frames or float("inf")
    rows: list[str] = []
    first_line = n_header_lines + 1
    previous_fields = None
    rows_seen = False
    with open(path, encoding="utf-8", errors="replace") as handle:
        for _ in range(n_header_lines):
            handle.readline()
        for number, line in enumerate(handle, start=n_header_lines + 1):
            text = line.rstrip("\r\n")
            if not text.strip(delimiter + " \t"):
                if stop_at_blank and rows_seen:
                    break
                continue
            rows_seen = True
            if not line.endswith("\n") and previous_fields is not None and text.count(delimiter) < previous_fields:
                yield rows, first_line, 1
                return
            previous_fields = text.count(delimiter)
            if not rows:
                first_line = number
            rows.append(text)
            if len(rows) >= step:
                yield rows, first_line, 0
                rows = []
    yield rows, first_line, 0
