"""Rope structure (3.4): traces assigned to ropes, ordered along each rope, with rest segment lengths."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from nrusd.errors import ParameterError, require
from nrusd.vectors import norms


@dataclass(frozen=True)
class RopeStructure:
    """Ropes as ordered lists of trace columns.

    Parameters
    ----------
    ropes : tuple of (K_r,) int64
        For rope ``r``, the trace columns (indices into ``LabeledTraces``'
        marker axis) in order along the rope, from its anchored or first end.
    rest_lengths : tuple of (K_r - 1,) float64
        Rest length in metres of each segment between consecutive markers
        (from the stationary prefix, 3.4.1, or given by the user; the chain
        raises prefix lengths where a segment hangs bent at rest or shows
        longer chords in motion, :mod:`nrusd.track.structure`); the stretch
        test of eq. 3.4 compares against these.
    """

    ropes: tuple[np.ndarray, ...]
    rest_lengths: tuple[np.ndarray, ...]

    def __post_init__(self) -> None:
        ropes = tuple(np.asarray(r, dtype=np.int64) for r in self.ropes)
        rest = tuple(np.asarray(l, dtype=np.float64) for l in self.rest_lengths)
        require(len(ropes) == len(rest), ParameterError, "need one rest-length array per rope")
        for index, (rope, lengths) in enumerate(zip(ropes, rest)):
            require(rope.ndim == 1 and len(rope) >= 1, ParameterError, f"rope {index} has no markers")
            require(lengths.shape == (len(rope) - 1,), ParameterError,
                    f"rope {index}: {len(rope)} markers need {len(rope) - 1} rest lengths, got {lengths.shape}")
            require(bool(np.all(np.isfinite(lengths) & (lengths > 0))), ParameterError,
                    f"rope {index}: rest lengths must be positive")
        columns = np.concatenate(ropes) if ropes else np.zeros(0, np.int64)
        require(len(np.unique(columns)) == len(columns), ParameterError, "a trace belongs to at most one rope")
        object.__setattr__(self, "ropes", ropes)
        object.__setattr__(self, "rest_lengths", rest)

    @property
    def n_ropes(self) -> int:
        return len(self.ropes)

    def rope_of_trace(self, n_markers: int) -> np.ndarray:
        """(M,) int64 rope index of every trace column, -1 for traces on no rope (actor, noise)."""
        rope_of = np.full(n_markers, -1, dtype=np.int64)
        for index, rope in enumerate(self.ropes):
            rope_of[rope] = index
        return rope_of

    def segments(self) -> tuple[np.ndarray, np.ndarray]:
        """((S, 2) int64 trace-column pairs of consecutive markers, (S,) float64 rest lengths); read-only."""
        return self._segments

    def end_segments(self) -> tuple[np.ndarray, np.ndarray]:
        """((H,) int64 columns of both ends of the ropes of two or more markers, (H,) float64 their end rest lengths)."""
        longer = [(rope, rest) for rope, rest in zip(self.ropes, self.rest_lengths) if len(rope) > 1]
        return (np.array([c for rope, _ in longer for c in (rope[0], rope[-1])], dtype=np.int64),
                np.array([r for _, rest in longer for r in (rest[0], rest[-1])], dtype=np.float64))

    def first_segments(self) -> tuple[np.ndarray, np.ndarray]:
        """((H,) int64 anchored-end columns of the ropes of two or more markers, (H,) float64 their first rest lengths)."""
        longer = [(rope[0], rest[0]) for rope, rest in zip(self.ropes, self.rest_lengths) if len(rope) > 1]
        return np.array([e for e, _ in longer], dtype=np.int64), np.array([r for _, r in longer], dtype=np.float64)

    @cached_property
    def _segments(self) -> tuple[np.ndarray, np.ndarray]:
        pairs = [np.stack([rope[:-1], rope[1:]], axis=1) for rope in self.ropes if len(rope) > 1]
        if pairs:
            table = np.concatenate(pairs), np.concatenate([l for l in self.rest_lengths if len(l)])
        else:
            table = np.zeros((0, 2), np.int64), np.zeros(0)
        for array in table:
            array.setflags(write=False)
        return table

    @classmethod
    def from_positions(cls, ropes: list[np.ndarray], rest_positions: np.ndarray) -> RopeStructure:
        """Rest lengths from ``rest_positions (M, 3)``, e.g. stationary-prefix means (3.4.2, m-bar)."""
        lengths = [np.linalg.norm(np.diff(rest_positions[np.asarray(r)], axis=0), axis=1) for r in ropes]
        return cls(ropes=tuple(ropes), rest_lengths=tuple(lengths))


# share of an end's samples on its sphere: dangling and dropping rigs 1.000, jump rope 0.931, real ropes' first
# markers 0.30-0.66
HANGING_SHARE = 0.98
BELOW_PIVOT = 0.5  # radii a hanging end's samples lie below its fixed point (their median)


HELD_SHARE = 0.95  # share of an end's samples, from the grip on, at one distance from the marker holding it
MIN_HELD_SAMPLES = 100  # 1 s at 100 Hz: fewer shared samples are no evidence of a grip


class Held(NamedTuple):
    """A rope end's holder (:func:`held_point`): its column in ``holders``, the first frame it holds the end, the radius, m."""

    holder: int
    grip: int
    radius: float


def held_point(samples: np.ndarray, holders: np.ndarray, first_rest: float, alpha: float) -> Held | None:
    """The marker a rope end is held by (a hand, a wand's tip), or None if none holds it.

    ``samples (F, 3)`` are the end's samples, ``holders (F, A, 3)`` the
    markers on no rope (an actor's, a wand's), NaN where missing. A holder
    grips the end from frame ``g`` on if, of the frames from ``g`` on where
    both are seen (at least :data:`MIN_HELD_SAMPLES`), :data:`HELD_SHARE`
    keep the distance within ``alpha`` of its median over the later half of
    the take (3.3: the rope hangs apart from the actor in the prefix and is
    picked up after it) and that median is at most twice the end's rest
    length; of several holders the nearest wins, with the fewest joints
    between (jump rope rig seed 3: from the pick-up to 1.7 s after the
    prefix the wrist marker keeps within 0.235-0.262 m of the end, but over
    the take it ranges 0.58-1.20 of its median, where the finger marker
    keeps within 0.94-1.10). From ``g`` on the holder
    is a found marker one radius from the end whenever it is seen (jump rope
    rig: the nearest hand marker 0.248 m from each end, within 5.5 % once the
    rope is in the hands).
    """
    best = None
    for holder in range(holders.shape[1]):
        distance = norms(samples - holders[:, holder])
        frames = np.nonzero(np.isfinite(distance))[0]
        if len(frames) < MIN_HELD_SAMPLES:
            continue
        radius = float(np.median(distance[frames[len(frames) // 2:]]))
        if not 0 < radius <= 2.0 * first_rest:
            continue
        holds = np.abs(distance[frames] / radius - 1.0) <= alpha
        share_from = np.cumsum(holds[::-1])[::-1] / np.arange(len(frames), 0, -1)  # share from each frame on
        gripped = np.nonzero(share_from >= HELD_SHARE)[0]
        if not len(gripped) or len(frames) - gripped[0] < MIN_HELD_SAMPLES:
            continue
        grip = gripped[0] + int(np.argmax(holds[gripped[0]:]))  # the first sample held from there on
        if best is None or radius < best.radius:
            best = Held(holder, int(frames[grip]), radius)
    return best


def hanging_point(samples: np.ndarray, first_rest: float, alpha: float, min_swing: float | None = None,
                  rest: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
    """(centre (3,), radius) of the fixed point an anchored rope end hangs from, or None if it does not.

    ``samples (N, 3)`` are the end's found samples (NaN rows skipped). The
    least-squares sphere through them (algebraic fit) is taken if at least
    :data:`HANGING_SHARE` of them lie within ``alpha`` of its radius, its
    centre lies above them by half the radius or more (hanging along
    gravity, Y up), the radius is at most twice the rope's first rest length
    (a bar, hook or knot about a segment above the end) and the end swung
    ``min_swing`` metres (``alpha`` radii when None) from its mean: a still
    marker lies on any sphere through it, and a short arc on many. Given
    where the end hung at rest (``rest (3,)``, the stationary prefix), the
    centre is straight above it, as a free rope at rest hangs along gravity,
    and only the radius is fitted: an end swinging in one plane leaves the
    free sphere's centre undetermined across it (dangling-ropes seed 6: 0.13 m
    off, radius 0.237 m for 0.2 after 9 wrong samples of 341).
    """
    samples = samples[np.isfinite(samples).all(axis=1)]
    if len(samples) < 100:
        return None
    if rest is None:
        system = np.column_stack([2.0 * samples, np.ones(len(samples))])
        solution = np.linalg.lstsq(system, (samples ** 2).sum(axis=1), rcond=None)[0]
        centre = solution[:3]
        squared = solution[3] + centre @ centre
    else:
        # |x - rest|^2 = 2 r (y - rest_y) on the sphere of radius r about rest + (0, r, 0)
        offsets = samples - np.asarray(rest)
        rise = offsets[:, 1]
        lift = ((offsets ** 2).sum(axis=1) @ rise) / (2.0 * rise @ rise) if rise @ rise > 0 else 0.0
        squared = lift * abs(lift)  # <= 0: no point above the rest fits
        centre = np.asarray(rest) + [0.0, lift, 0.0]
    if squared <= 0:
        return None
    radius = float(np.sqrt(squared))
    on_sphere = np.abs(norms(samples - centre) / radius - 1.0) <= alpha
    above = centre[1] - np.median(samples[:, 1]) >= BELOW_PIVOT * radius
    swing = norms(samples - samples.mean(axis=0)).max()
    if (on_sphere.mean() >= HANGING_SHARE and above and swing >= (alpha * radius if min_swing is None else min_swing)
            and radius <= 2.0 * first_rest):
        return centre, radius
    return None


# Per-trace arrays of a traces layer (``nrusd:trace:<name>``, see nrusd.usd.points): the rope index
# and order along the rope as 'nrusd track' writes them, plus the rest length to the next marker.
PER_TRACE_ROPE = "rope"
PER_TRACE_ORDER = "orderAlongRope"
PER_TRACE_REST = "restLengthToNext"


def structure_to_per_trace(structure: RopeStructure, n_markers: int) -> dict[str, np.ndarray]:
    """(M,) arrays ``rope`` (-1 off the ropes), ``orderAlongRope`` (-1 off) and ``restLengthToNext`` (m, 0 at a rope's end).

    Every stage writes the rest lengths it worked with, so a reader of the
    layer (:func:`structure_from_per_trace`) checks stretch against those and
    not against the median chords of the traces (a jump rope's middle segment
    curves: its median chord is 0.20 m of 0.25).
    """
    order = np.full(n_markers, -1, dtype=np.int64)
    rest = np.zeros(n_markers, dtype=np.float64)
    for rope, lengths in zip(structure.ropes, structure.rest_lengths, strict=True):
        order[rope] = np.arange(len(rope))
        rest[rope[:-1]] = lengths
    return {PER_TRACE_ROPE: structure.rope_of_trace(n_markers), PER_TRACE_ORDER: order, PER_TRACE_REST: rest}


def structure_from_per_trace(per_trace: dict[str, np.ndarray], positions: np.ndarray | None = None) -> RopeStructure:
    """The RopeStructure stored in a traces layer's per-trace arrays.

    Rest lengths come from ``restLengthToNext`` when stored; otherwise they
    are the median length of each segment over the frames where both
    markers have a sample in ``positions (F, M, 3)`` (robust to the rare
    swapped or stretched frame).
    """
    require(PER_TRACE_ROPE in per_trace and PER_TRACE_ORDER in per_trace, ParameterError,
            f"the traces carry no rope structure (per-trace arrays {PER_TRACE_ROPE!r} and {PER_TRACE_ORDER!r})")
    rope_of = np.asarray(per_trace[PER_TRACE_ROPE], dtype=np.int64)
    order = np.asarray(per_trace[PER_TRACE_ORDER], dtype=np.int64)
    stored = per_trace.get(PER_TRACE_REST)
    ropes, lengths = [], []
    for index in np.unique(rope_of[rope_of >= 0]):
        members = np.nonzero(rope_of == index)[0]
        rope = members[np.argsort(order[members], kind="stable")]
        if stored is not None and np.all(np.asarray(stored)[rope[:-1]] > 0):
            rest = np.asarray(stored, dtype=np.float64)[rope[:-1]]
        else:
            require(positions is not None, ParameterError, "rest lengths are not stored; positions are needed to estimate them")
            segment = norms(positions[:, rope[1:]] - positions[:, rope[:-1]])
            seen = np.isfinite(segment).any(axis=0)
            require(bool(seen.all()), ParameterError,
                    f"rope {index}: a segment never has both markers present, so its rest length is unknown")
            rest = np.nanmedian(segment, axis=0)
        ropes.append(rope)
        lengths.append(rest)
    return RopeStructure(ropes=tuple(ropes), rest_lengths=tuple(lengths))
