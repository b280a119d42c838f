"""Marker data model shared by every stage (DESIGN.md, array conventions).

Two forms of the same capture, in metres, Y up, time first:

* :class:`UnlabeledFrames` -- the raw point cloud of dissertation 3.3,
  ``C = [f^1, ..., f^n]`` with a varying number of provisional marker
  locations per frame, stored ragged as CSR: ``positions (P, 3)`` plus
  ``frame_offsets (F + 1,)``.
* :class:`LabeledTraces` -- traces ``t_j`` (3.3) as a dense ``(F, M, 3)``
  array with NaN in x, y and z for a gap, plus a ``(F, M) uint8``
  :class:`Provenance` code per sample, so nothing synthesized is ever
  indistinguishable from what was measured.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from nrusd.errors import CaptureContentError, require


class Provenance(IntEnum):
    """Where a trace sample came from; stored as ``uint8`` beside every trace array."""

    MISSING = 0  # a gap: no sample, position is NaN
    MEASURED = 1  # a provisional marker location assigned by clustering (3.4.1)
    RECOVERED_UNUSED = 2  # an unused location added back into a gap (3.4.4, eq. 3.9)
    LINEAR = 3  # linear interpolation of a small gap (3.4.3, 2.5.2)
    MIDPOINT = 4  # recursive midpoint displacement (3.4.3, eq. 3.5-3.8)
    NEIGHBOUR = 5  # interpolated from neighbouring markers' motion (2.5.2)
    REGRESSION = 6  # learned from a neighbour by support vector regression (2.5.3)
    SPIKE_REPLACED = 7  # a popping artifact replaced by a smooth curve (2.5.1)
    TEMPORARY = 8  # temporary marker while separating rope from actor (3.4.5)
    SWAPPED = 9  # measured, but moved to another trace by swap repair (3.4.2)
    EXTRAPOLATED = 10  # beyond the first or last measured sample of a trace

    @classmethod
    def synthesized(cls) -> frozenset[Provenance]:
        """Codes of samples that were not measured at that trace and frame."""
        return frozenset(set(cls) - {cls.MISSING, cls.MEASURED, cls.SWAPPED})


@dataclass(frozen=True)
class CaptureMeta:
    """What is known about a recording and what the reader did to it.

    Stored on the capture prim through the ``NrCaptureAPI`` schema.
    """

    rate: float  # frames per second; becomes the layer's timeCodesPerSecond
    source_file: str = ""
    source_format: str = "unknown"  # c3d, trc, motiveCsv, csv, synthetic, usd
    original_units: str = "m"  # m, cm or mm
    original_up_axis: str = "Y"
    marker_names: tuple[str, ...] = ()
    camera_count: int = 0  # 0 where unknown
    first_frame: int = 0  # frame number of the first frame in the source
    conversions: tuple[str, ...] = ()  # what the reader converted, one sentence each

    def __post_init__(self) -> None:
        require(
            np.isfinite(self.rate) and self.rate > 0,
            CaptureContentError,
            f"capture rate must be a positive number of frames per second, got {self.rate!r}",
        )


def _check_positions(positions: np.ndarray, what: str, allow_nan: bool) -> None:
    if not allow_nan:
        require(bool(np.isfinite(positions).all()), CaptureContentError, f"{what}: coordinates contain NaN or inf")
        return
    nan = np.isnan(positions)
    x, y, z = nan[..., 0], nan[..., 1], nan[..., 2]
    require(bool(((x == y) & (y == z)).all()), CaptureContentError, f"{what}: a gap must be NaN in all of x, y and z")
    require(not bool(np.isinf(positions).any()), CaptureContentError, f"{what}: coordinates contain NaN or inf")


@dataclass(frozen=True)
class UnlabeledFrames:
    """Ragged unlabeled point cloud, one set of provisional marker locations per frame.

    Parameters
    ----------
    positions : (P, 3) float64
        All provisional marker locations of the session, in metres, Y up,
        frame after frame. Always finite.
    frame_offsets : (F + 1,) int64
        Frame ``i`` holds ``positions[frame_offsets[i]:frame_offsets[i + 1]]``;
        ``frame_offsets[0] == 0`` and ``frame_offsets[-1] == P``. Empty frames allowed.
    meta : CaptureMeta
    labels : (P,) int64 or None
        For labeled sources, the index of each point's marker in
        ``meta.marker_names`` (the truth a labeled capture carries); else None.
    """

    positions: np.ndarray
    frame_offsets: np.ndarray
    meta: CaptureMeta
    labels: np.ndarray | None = None

    def __post_init__(self) -> None:
        positions = np.ascontiguousarray(self.positions, dtype=np.float64)
        offsets = np.ascontiguousarray(self.frame_offsets, dtype=np.int64)
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "frame_offsets", offsets)
        require(
            positions.ndim == 2 and positions.shape[1] == 3,
            CaptureContentError,
            f"positions must have shape (P, 3), got {positions.shape}",
        )
        require(
            offsets.ndim == 1 and offsets.size >= 2,
            CaptureContentError,
            "a capture needs at least one frame (frame_offsets of length F + 1 >= 2)",
        )
        require(
            offsets[0] == 0 and offsets[-1] == len(positions) and bool(np.all(np.diff(offsets) >= 0)),
            CaptureContentError,
            "frame_offsets must rise from 0 to the number of points",
        )
        _check_positions(positions, "unlabeled frames", allow_nan=False)
        if self.labels is not None:
            labels = np.ascontiguousarray(self.labels, dtype=np.int64)
            object.__setattr__(self, "labels", labels)
            require(
                labels.shape == (len(positions),),
                CaptureContentError,
                f"labels must have shape ({len(positions)},), got {labels.shape}",
            )

    @property
    def n_frames(self) -> int:
        return len(self.frame_offsets) - 1

    @property
    def n_points(self) -> int:
        return len(self.positions)

    @property
    def rate(self) -> float:
        return self.meta.rate

    @property
    def counts(self) -> np.ndarray:
        """(F,) int64 number of provisional marker locations per frame."""
        return np.diff(self.frame_offsets)

    def frame(self, i: int) -> np.ndarray:
        """(n_i, 3) positions of frame ``i`` (a view)."""
        return self.positions[self.frame_offsets[i] : self.frame_offsets[i + 1]]

    def frame_of_point(self) -> np.ndarray:
        """(P,) int64 frame index of every point."""
        return np.repeat(np.arange(self.n_frames, dtype=np.int64), self.counts)

    def slice_frames(self, start: int, stop: int) -> UnlabeledFrames:
        """Frames ``start`` to ``stop - 1`` as a new capture whose first frame is ``start``."""
        lo, hi = self.frame_offsets[start], self.frame_offsets[stop]
        return UnlabeledFrames(
            positions=self.positions[lo:hi],
            frame_offsets=self.frame_offsets[start : stop + 1] - lo,
            meta=dataclasses.replace(self.meta, first_frame=self.meta.first_frame + start),
            labels=None if self.labels is None else self.labels[lo:hi],
        )

    def merge_order(self, other: UnlabeledFrames) -> np.ndarray:
        """(P + Q,) int: where :meth:`merged` takes each of its locations from this capture's then ``other``'s."""
        return np.argsort(np.concatenate([self.frame_of_point(), other.frame_of_point()]), kind="stable")

    def merged(self, other: UnlabeledFrames) -> UnlabeledFrames:
        """The locations of this capture and ``other`` (same frames) together, frame by frame, this one's first.

        Labels survive only where both captures carry them.
        """
        if other.n_points == 0:
            return self
        order = self.merge_order(other)
        labels = None if self.labels is None or other.labels is None else np.concatenate([self.labels, other.labels])[order]
        counts = self.counts + np.bincount(other.frame_of_point(), minlength=self.n_frames)
        return UnlabeledFrames(np.concatenate([self.positions, other.positions])[order],
                               np.concatenate([[0], np.cumsum(counts)]), self.meta, labels=labels)

    @classmethod
    def from_frames(cls, frames: list[np.ndarray], meta: CaptureMeta) -> UnlabeledFrames:
        """Build from a list of ``(n_i, 3)`` arrays, one per frame."""
        counts = np.array([len(f) for f in frames], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)])
        positions = np.concatenate([np.asarray(f, dtype=np.float64).reshape(-1, 3) for f in frames]) if frames else np.zeros((0, 3))
        return cls(positions=positions, frame_offsets=offsets, meta=meta)


@dataclass(frozen=True)
class LabeledTraces:
    """Labeled marker traces, time first (DESIGN.md, array conventions).

    Parameters
    ----------
    positions : (F, M, 3) float64
        Trace ``j`` at frame ``i`` in metres, Y up; NaN in all of x, y, z for a gap.
    provenance : (F, M) uint8
        :class:`Provenance` code of every sample; ``MISSING`` exactly where NaN.
    meta : CaptureMeta
    ids : (M,) int64
        Trace ids, unique; a physical marker keeps its id for the whole session.
    names : tuple of M str
        Marker names (the source's labels, or ``trace_<id>``).
    """

    positions: np.ndarray
    provenance: np.ndarray
    meta: CaptureMeta
    ids: np.ndarray = field(default=None)  # type: ignore[assignment]
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        positions = np.ascontiguousarray(self.positions, dtype=np.float64)
        require(
            positions.ndim == 3 and positions.shape[2] == 3,
            CaptureContentError,
            f"trace positions must have shape (F, M, 3), got {positions.shape}",
        )
        n_frames, n_markers = positions.shape[:2]
        require(n_frames >= 1, CaptureContentError, "traces need at least one frame")
        provenance = np.ascontiguousarray(self.provenance, dtype=np.uint8)
        require(
            provenance.shape == (n_frames, n_markers),
            CaptureContentError,
            f"provenance must have shape ({n_frames}, {n_markers}), got {provenance.shape}",
        )
        _check_positions(positions, "labeled traces", allow_nan=True)
        missing = np.isnan(positions[..., 0])
        require(
            bool(np.array_equal(missing, provenance == Provenance.MISSING)),
            CaptureContentError,
            "provenance must be MISSING exactly where a trace sample is NaN",
        )
        ids = np.arange(n_markers, dtype=np.int64) if self.ids is None else np.asarray(self.ids, dtype=np.int64)
        require(ids.shape == (n_markers,), CaptureContentError, f"ids must have shape ({n_markers},)")
        require(len(np.unique(ids)) == n_markers, CaptureContentError, "trace ids must be unique")
        names = tuple(self.names) if self.names else tuple(f"trace_{i}" for i in ids)
        require(len(names) == n_markers, CaptureContentError, f"need {n_markers} trace names, got {len(names)}")
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "provenance", provenance)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "names", names)

    @property
    def n_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def n_markers(self) -> int:
        return self.positions.shape[1]

    @property
    def rate(self) -> float:
        return self.meta.rate

    @property
    def present(self) -> np.ndarray:
        """(F, M) bool: the sample exists (measured or synthesized)."""
        return self.provenance != Provenance.MISSING

    def replace(self, **changes) -> LabeledTraces:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_positions(cls, positions: np.ndarray, meta: CaptureMeta, **kwargs) -> LabeledTraces:
        """Traces whose every finite sample is ``MEASURED`` and every NaN sample ``MISSING``."""
        positions = np.asarray(positions, dtype=np.float64)
        provenance = np.where(np.isnan(positions[..., 0]), Provenance.MISSING, Provenance.MEASURED).astype(np.uint8)
        return cls(positions=positions, provenance=provenance, meta=meta, **kwargs)


def frames_from_traces(traces: LabeledTraces, *, measured_only: bool = True) -> UnlabeledFrames:
    """Flatten traces into an unlabeled cloud, keeping each point's trace index as its label.

    Points within a frame are in trace order; shuffle them to strip the labeling.
    With ``measured_only`` the synthesized samples are left out.
    """
    keep = traces.provenance == Provenance.MEASURED if measured_only else traces.present
    frame_index, marker_index = np.nonzero(keep)
    counts = np.bincount(frame_index, minlength=traces.n_frames)
    return UnlabeledFrames(
        positions=traces.positions[frame_index, marker_index],
        frame_offsets=np.concatenate([[0], np.cumsum(counts)]),
        meta=traces.meta,
        labels=marker_index,
    )


def traces_from_labeled_frames(frames: UnlabeledFrames, n_markers: int | None = None) -> LabeledTraces:
    """Gather a labeled cloud (``frames.labels`` set) into ``(F, M, 3)`` traces.

    A label that occurs twice in one frame keeps its first point; unlabeled
    points (label -1) are left out.
    """
    require(frames.labels is not None, CaptureContentError, "the capture carries no marker labels")
    labels = frames.labels
    if n_markers is None:
        n_markers = max(len(frames.meta.marker_names), int(labels.max(initial=-1)) + 1)
    positions = np.full((frames.n_frames, n_markers, 3), np.nan)
    frame_index = frames.frame_of_point()
    keep = labels >= 0
    # assign in reverse so that the first point of a duplicated label wins
    order = np.nonzero(keep)[0][::-1]
    positions[frame_index[order], labels[order]] = frames.positions[order]
    names = frames.meta.marker_names if len(frames.meta.marker_names) == n_markers else ()
    return LabeledTraces.from_positions(positions, frames.meta, names=names)
