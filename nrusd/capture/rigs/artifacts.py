"""Optical capture artifacts laid over ground-truth marker paths (dissertation 2.3, 2.4.1, 3.3, 4.4).

A passive optical system does not see the truth: markers are occluded for
a few frames or for a long stretch (gaps, 3.3 and 3.4.3), transient
reflections appear as extra points (noise, 3.3), one marker is sometimes
reconstructed twice a few millimetres apart (split duplicates, 2.4.1),
every position carries sub-millimetre jitter, and whole frames are
occasionally dropped. :func:`observe_markers` turns complete traces into
the unlabeled cloud such a system would deliver, keeping the truth as
labels: each point's true marker column, -1 for ghosts, the original's
column for a split duplicate.

Marker swaps (about one per 1000 frames, 3.4.2) are made by the tracker,
not by the cameras, so they are no artifact of the rig.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nrusd.capture.model import LabeledTraces, UnlabeledFrames
from nrusd.errors import ParameterError, require


@dataclass(frozen=True)
class ArtifactParams:
    """How imperfect the synthetic capture is; :meth:`none` gives a perfectly clean one.

    Occlusion gap lengths are a mixture: most gaps are short (uniform over
    1..``gap_short_max`` frames, the "small gaps" that 3.4.3 fills by linear
    interpolation), a fraction ``gap_long_fraction`` is longer (log-normal
    with median ``gap_long_median`` frames, clipped below at
    ``gap_short_max + 1``): the large gaps that need midpoint displacement
    (3.4.3) or regression (2.5.3), some beyond 50 and 100 frames. Scenes may raise the gap
    rate where markers move fast (``blur_speed``, :func:`motion_blur_weight`).
    """

    # Defaults match gaps measured in the labeled real captures of shared/data (interior gaps of
    # ezc3d BTS and Vicon, kineticstoolkit sprint): 0.1-1.0 gaps per marker-second, 66-93 % of
    # them <= 5 frames, 0-8 % >= 50 frames; tests/test_rigs.py checks against those files.
    gap_rate: float = field(default=0.2, metadata={
        "help": "occlusion gaps started per marker-second"})  # 3.5: dangling ropes have "few gaps"
    gap_short_max: int = field(default=5, metadata={
        "help": "longest short gap in frames (short gaps are uniform over 1..this)"})  # issue 2: 1-5; 3.4.3: < 5 small
    gap_long_fraction: float = field(default=0.3, metadata={
        "help": "fraction of gaps longer than gap_short_max"})  # real captures: 7-34 %
    gap_long_median: float = field(default=25.0, metadata={
        "help": "median length of a longer gap in frames"})  # with sigma 1: a quarter of them >= 50 frames
    gap_long_sigma: float = field(default=1.0, metadata={
        "help": "log-normal sigma of longer gap lengths"})  # heavy tail: 100+ frame gaps (2.5.2 large gaps) occur
    blur_speed: float = field(default=4.0, metadata={
        "help": "marker speed (m/s) at which occlusions become twice as frequent (motion blur)"})  # 3.6; 4 cm/frame
    gaps_in_prefix: bool = field(default=False, metadata={
        "help": "allow occlusion gaps to start in the stationary prefix"})  # 3.4.1 counts markers in the prefix
    ghost_rate: float = field(default=1.0, metadata={
        "help": "ghost reflections started per second"})  # 3.3: noise from transient reflections
    ghost_lifetime_mean: float = field(default=8.0, metadata={
        "help": "mean ghost lifetime in frames (geometric)"})  # a glint lasts while a surface faces a camera
    ghost_spread: float = field(default=0.3, metadata={
        "help": "how far (m) a ghost may lie outside the markers' bounding box"})
    jitter_std: float = field(default=0.0005, metadata={
        "help": "standard deviation (m) of the jitter on each axis of every point"})  # issue 2: ~0.5 mm
    split_rate: float = field(default=0.02, metadata={
        "help": "split duplicate events started per marker-second"})  # 2.4.1: replicated recorded markers
    split_lifetime_mean: float = field(default=15.0, metadata={
        "help": "mean duration of a split duplicate in frames (geometric)"})  # 2.4.1 removes them per frame
    split_separation: tuple[float, float] = field(default=(0.002, 0.005), metadata={
        "help": "min and max distance (m) of a duplicate from its marker"})  # 2.4.1: "slightly different"
    empty_frame_rate: float = field(default=0.001, metadata={
        "help": "probability that a frame is dropped whole"})  # rare: a frame lost between cameras and host

    def __post_init__(self) -> None:
        for name in ("gap_rate", "ghost_rate", "split_rate", "jitter_std", "ghost_spread", "gap_long_sigma"):
            value = getattr(self, name)
            require(np.isfinite(value) and value >= 0, ParameterError, f"{name} must be >= 0, got {value!r}")
        for name in ("gap_long_fraction", "empty_frame_rate"):
            value = getattr(self, name)
            require(np.isfinite(value) and 0 <= value <= 1, ParameterError, f"{name} must be in [0, 1], got {value!r}")
        require(int(self.gap_short_max) == self.gap_short_max and self.gap_short_max >= 1, ParameterError,
                f"gap_short_max must be an integer >= 1, got {self.gap_short_max!r}")
        object.__setattr__(self, "gap_short_max", int(self.gap_short_max))  # 5.0 from a parameter file is 5
        require(self.blur_speed > 0, ParameterError, f"blur_speed must be > 0 m/s, got {self.blur_speed!r}")
        for name in ("gap_long_median", "ghost_lifetime_mean", "split_lifetime_mean"):
            value = getattr(self, name)
            require(np.isfinite(value) and value >= 1, ParameterError, f"{name} must be >= 1 frame, got {value!r}")
        separation = tuple(float(s) for s in self.split_separation)
        require(len(separation) == 2 and 0 <= separation[0] <= separation[1] and np.isfinite(separation[1]),
                ParameterError,
                f"split_separation must be (min, max) with 0 <= min <= max, got {self.split_separation!r}")
        object.__setattr__(self, "split_separation", separation)

    @classmethod
    def none(cls) -> ArtifactParams:
        """A perfectly clean capture: no gaps, ghosts, jitter, duplicates or dropped frames."""
        return cls(gap_rate=0.0, ghost_rate=0.0, jitter_std=0.0, split_rate=0.0, empty_frame_rate=0.0)


def draw_gap_lengths(n_gaps: int, params: ArtifactParams, rng: np.random.Generator) -> np.ndarray:
    """(n_gaps,) int64 occlusion lengths in frames from the short/long mixture of ``params``."""
    is_long = rng.random(n_gaps) < params.gap_long_fraction
    short = rng.integers(1, params.gap_short_max + 1, n_gaps)
    long_ = np.rint(params.gap_long_median * np.exp(params.gap_long_sigma * rng.standard_normal(n_gaps)))
    # a long gap is longer than any short one, else the mixture would blur into one mode
    long_ = np.maximum(long_, params.gap_short_max + 1)
    return np.where(is_long, long_, short).astype(np.int64)


def _draw_intervals(n_events: int, first: int, n_frames: int, lengths: np.ndarray,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Start frames in [first, n_frames) and exclusive stops clipped to the capture."""
    starts = rng.integers(first, n_frames, n_events) if n_frames > first else np.zeros(0, np.int64)
    return starts, np.minimum(starts + lengths[: len(starts)], n_frames)


def _expand_intervals(starts: np.ndarray, stops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(event index, frame) of every frame covered by the intervals [start, stop)."""
    lengths = stops - starts
    event = np.repeat(np.arange(len(starts)), lengths)
    first_of_event = np.repeat(np.cumsum(lengths) - lengths, lengths)
    return event, starts[event] + np.arange(len(event)) - first_of_event


def _interval_mask(rows: np.ndarray, starts: np.ndarray, stops: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(F, M) bool, True on frames [start, stop) of column ``rows``; vectorised with a difference array."""
    marks = np.zeros((shape[0] + 1, shape[1]), np.int64)
    np.add.at(marks, (starts, rows), 1)
    np.add.at(marks, (stops, rows), -1)
    return np.cumsum(marks, axis=0)[:-1] > 0


def _random_directions(n: int, rng: np.random.Generator) -> np.ndarray:
    directions = rng.standard_normal((n, 3))
    return directions / np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-12)


def occlusion_mask(
    n_frames: int,
    n_markers: int,
    rate: float,
    params: ArtifactParams,
    rng: np.random.Generator,
    *,
    stationary_frames: int = 0,
    occlusion_weight: np.ndarray | None = None,
) -> np.ndarray:
    """(F, M) bool, True where a marker is occluded.

    Gap starts are a Poisson process of ``params.gap_rate`` per marker-second,
    scaled by ``occlusion_weight``: per marker ``(M,)`` (e.g. more gaps at
    branch tips in high wind, 2.5.3) or per sample ``(F, M)`` (e.g. motion
    blur, :func:`motion_blur_weight`; drawn by thinning, Lewis & Shedler
    1979). Gaps start after the stationary prefix unless
    ``params.gaps_in_prefix``; overlapping gaps merge.
    """
    weight = np.ones(n_markers) if occlusion_weight is None else np.asarray(occlusion_weight, dtype=np.float64)
    require(weight.shape in ((n_markers,), (n_frames, n_markers), ()), ParameterError,
            f"occlusion_weight must have shape ({n_markers},) or ({n_frames}, {n_markers}), got {weight.shape}")
    require(bool(np.all(np.isfinite(weight) & (weight >= 0))), ParameterError,
            "occlusion_weight must be finite and >= 0")
    first = 0 if params.gaps_in_prefix else min(stationary_frames, n_frames)
    seconds = (n_frames - first) / rate
    peak = np.broadcast_to(weight, (n_markers,)) if weight.ndim < 2 else weight[first:].max(axis=0, initial=0.0)
    n_gaps = rng.poisson(params.gap_rate * seconds * peak)
    rows = np.repeat(np.arange(n_markers), n_gaps)
    starts, stops = _draw_intervals(len(rows), first, n_frames, draw_gap_lengths(len(rows), params, rng), rng)
    if weight.ndim == 2:  # thinning: keep a candidate start with probability weight / peak
        keep = rng.random(len(rows)) * peak[rows] < weight[starts, rows]
        rows, starts, stops = rows[keep], starts[keep], stops[keep]
    return _interval_mask(rows, starts, stops, (n_frames, n_markers))


def motion_blur_weight(positions: np.ndarray, rate: float, params: ArtifactParams) -> np.ndarray:
    """(F, M) occlusion weight ``1 + (speed / params.blur_speed)^2`` of true paths ``positions (F, M, 3)``.

    A fast marker smears across the camera images and is lost more often
    (3.6: "extremely fast movement" is where tracking fails); a marker at
    rest keeps the base gap rate.
    """
    require(len(positions) >= 2, ParameterError, "motion blur needs at least two frames")
    speed = np.linalg.norm(np.gradient(positions, axis=0), axis=-1) * rate
    return 1.0 + (speed / params.blur_speed) ** 2


def observe_markers(
    truth: LabeledTraces,
    params: ArtifactParams,
    rng: np.random.Generator,
    *,
    stationary_frames: int = 0,
    occlusion_weight: np.ndarray | None = None,
) -> UnlabeledFrames:
    """What the cameras deliver for complete ground-truth traces: an unlabeled, shuffled cloud.

    Parameters
    ----------
    truth : LabeledTraces
        Complete ``(F, M, 3)`` true marker paths in metres (no gaps).
    params : ArtifactParams
    rng : numpy Generator
        The only source of randomness, so a seed fixes the output.
    stationary_frames : int
        Length of the stationary prefix; occlusions start after it unless
        ``params.gaps_in_prefix``.
    occlusion_weight : (M,) or (F, M) float, optional
        Multiplier of the gap rate per marker or per sample (see :func:`occlusion_mask`).

    Returns
    -------
    UnlabeledFrames
        Points shuffled within each frame; ``labels`` = true marker column,
        -1 for ghost reflections, the original's column for split duplicates.
        A marker is visible in frame ``i`` exactly when a point with its
        label is there; jitter (``params.jitter_std``) is on every point.
    """
    require(not bool(np.isnan(truth.positions).any()), ParameterError, "ground-truth traces must have no gaps")
    n_frames, n_markers = truth.n_frames, truth.n_markers
    rate = truth.rate
    visible = ~occlusion_mask(n_frames, n_markers, rate, params, rng,
                              stationary_frames=stationary_frames, occlusion_weight=occlusion_weight)
    is_empty = rng.random(n_frames) < params.empty_frame_rate
    visible &= ~is_empty[:, None]

    frame_index, marker_index = np.nonzero(visible)
    chunks_frame = [frame_index]
    chunks_position = [truth.positions[frame_index, marker_index]]
    chunks_label = [marker_index]

    # split duplicates (2.4.1): a second reconstruction of a seen marker a few mm away, for a while
    n_splits = rng.poisson(params.split_rate * n_markers * n_frames / rate)
    split_marker = rng.integers(0, n_markers, n_splits)
    split_lengths = rng.geometric(1.0 / params.split_lifetime_mean, n_splits)
    starts, stops = _draw_intervals(n_splits, 0, n_frames, split_lengths, rng)
    lo, hi = params.split_separation
    offsets = _random_directions(n_splits, rng) * rng.uniform(lo, hi, n_splits)[:, None]
    event, split_frame = _expand_intervals(starts, stops)
    keep = visible[split_frame, split_marker[event]]
    event, split_frame = event[keep], split_frame[keep]
    chunks_frame.append(split_frame)
    chunks_position.append(truth.positions[split_frame, split_marker[event]] + offsets[event])
    chunks_label.append(split_marker[event])

    # ghost reflections (3.3 noise): a fixed spot near the scene that shines for a few frames
    n_ghosts = rng.poisson(params.ghost_rate * n_frames / rate)
    ghost_lengths = rng.geometric(1.0 / params.ghost_lifetime_mean, n_ghosts)
    starts, stops = _draw_intervals(n_ghosts, 0, n_frames, ghost_lengths, rng)
    flat = truth.positions.reshape(-1, 3)
    low, high = flat.min(axis=0) - params.ghost_spread, flat.max(axis=0) + params.ghost_spread
    spots = rng.uniform(low, high, (len(starts), 3))
    event, ghost_frame = _expand_intervals(starts, stops)
    keep = ~is_empty[ghost_frame]
    event, ghost_frame = event[keep], ghost_frame[keep]
    chunks_frame.append(ghost_frame)
    chunks_position.append(spots[event])
    chunks_label.append(np.full(len(event), -1, np.int64))

    point_frame = np.concatenate(chunks_frame)
    positions = np.concatenate(chunks_position)
    labels = np.concatenate(chunks_label).astype(np.int64)
    if params.jitter_std > 0:
        positions = positions + rng.normal(0.0, params.jitter_std, positions.shape)
    # shuffle within each frame: sort by frame, random order inside (the labeling is the tracker's job)
    order = np.lexsort((rng.random(len(point_frame)), point_frame))
    counts = np.bincount(point_frame, minlength=n_frames)
    return UnlabeledFrames(
        positions=positions[order],
        frame_offsets=np.concatenate([[0], np.cumsum(counts)]),
        meta=truth.meta,
        labels=labels[order],
    )
