"""The stretch test of eq. 3.4: a rope segment longer than (1 + alpha) times its rest length.

The printed eq. 3.4 reads ``||m_x - m_y|| > alpha ||m̄_x - m̄_y||`` with alpha in
[0.1, 0.15], which would call almost every segment stretched; the intent
(DESIGN.md) is a length error tolerance, so a segment is stretched when it is
longer than ``(1 + alpha)`` times its rest length.
"""
from __future__ import annotations

import numpy as np

from nrusd.errors import ParameterError, require
from nrusd.rope.structure import RopeStructure
from nrusd.vectors import norms


def check_alpha(alpha: float, name: str = "alpha") -> None:
    """Raise ParameterError unless ``alpha`` is a usable stretch tolerance (eq. 3.4, [0.1, 0.15] typical)."""
    require(np.isfinite(alpha) and 0 < alpha < 1, ParameterError,
            f"{name} must be a stretch tolerance in (0, 1) (eq. 3.4 uses 0.1-0.15), got {alpha!r}")


def segment_lengths(positions: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Lengths of rope segments.

    Parameters
    ----------
    positions : (..., M, 3) float
        Marker positions in metres; NaN for a gap.
    pairs : (S, 2) int
        Trace columns of the two markers of each segment (``RopeStructure.segments``).

    Returns
    -------
    (..., S) float
        Segment lengths in metres; NaN where either marker is missing.
    """
    return norms(positions[..., pairs[:, 0], :] - positions[..., pairs[:, 1], :])


def stretch_ratios(positions: np.ndarray, structure: RopeStructure) -> np.ndarray:
    """(..., S) float: segment length over rest length (NaN where a marker is missing)."""
    pairs, rest = structure.segments()
    return segment_lengths(positions, pairs) / rest


def is_stretched(positions: np.ndarray, structure: RopeStructure, alpha: float) -> np.ndarray:
    """(..., S) bool: eq. 3.4 (corrected): segment longer than (1 + alpha) x rest length.

    A segment with a missing marker is not stretched.
    """
    return are_segments_stretched(positions, *structure.segments(), alpha)


def are_segments_stretched(positions: np.ndarray, pairs: np.ndarray, rest: np.ndarray, alpha: float) -> np.ndarray:
    """:func:`is_stretched` for segments already listed by ``RopeStructure.segments``.

    Parameters
    ----------
    positions : (..., M, 3) float
        Marker positions in metres; NaN for a gap.
    pairs : (S, 2) int
        Trace columns of each segment's two markers.
    rest : (S,) float
        Rest lengths in metres.
    alpha : float
        Stretch tolerance of eq. 3.4.

    Returns
    -------
    (..., S) bool
        Longer than ``(1 + alpha)`` x rest length; False where a marker is missing
        (a NaN ratio compares False).
    """
    return segment_lengths(positions, pairs) / rest > 1.0 + alpha


def _mean_strain(lengths: np.ndarray, rests: np.ndarray) -> np.ndarray:
    """(...,): mean ``|length / rest - 1|`` over the last axis of ``lengths (..., 2)``, skipping NaN; NaN for none."""
    errors = np.abs(lengths / rests - 1.0)
    seen = ~np.isnan(errors)
    total = np.where(seen, errors, 0.0)
    with np.errstate(invalid="ignore"):  # numpy's reduction over an axis of two is slow: added by hand
        return (total[..., 0] + total[..., 1]) / (seen[..., 0].astype(np.float64) + seen[..., 1])


class RopeReach:
    """Eq. 3.4 along a rope: a marker lies within the sum of its segments' limits of every other marker.

    A rope does not stretch (3.4.2), so a location for trace ``k`` can be no
    farther from rope mate ``j`` than ``(1 + alpha)`` times the rest lengths
    between them; with the neighbours in between missing, the segment test
    alone has nothing to veto with.
    """

    def __init__(self, structure: RopeStructure, n_markers: int, alpha: float):
        check_alpha(alpha)
        self.segments = structure.segments()
        self.ropes = structure.ropes
        self.rope_of = structure.rope_of_trace(n_markers)
        self.index_of = np.full(n_markers, -1, dtype=np.int64)
        for rope in structure.ropes:
            self.index_of[rope] = np.arange(len(rope))
        # (K_r + 1,) metres: the farthest marker k may be from marker 0 along rope r
        self.reach = [np.concatenate([[0.0], np.cumsum((1.0 + alpha) * rest)]) for rest in structure.rest_lengths]
        self.rest_lengths = structure.rest_lengths

    def strain(self, positions: np.ndarray, frames: np.ndarray, column: int, points: np.ndarray) -> np.ndarray:
        """(N,): mean ``|length / rest - 1|`` of the segments that ``points (N, 3)``, as ``column``'s samples in
        ``frames (N,)``, would make with its rope neighbours present in ``positions (F, M, 3)``; NaN with neither
        present (or ``column`` on no rope)."""
        rope_index = self.rope_of[column]
        if rope_index < 0:
            return np.full(len(frames), np.nan)
        rope, rest, k = self.ropes[rope_index], self.rest_lengths[rope_index], self.index_of[column]
        sides = np.full((len(frames), 2), np.nan)  # segment lengths to the neighbour before and after
        if k > 0:
            sides[:, 0] = norms(points - positions[frames, rope[k - 1]])
        if k + 1 < len(rope):
            sides[:, 1] = norms(points - positions[frames, rope[k + 1]])
        rests = np.array([rest[k - 1] if k > 0 else np.nan, rest[k] if k + 1 < len(rope) else np.nan])
        return _mean_strain(sides, rests)

    def strains(self, positions: np.ndarray) -> np.ndarray:
        """(F, M): :meth:`strain` of every sample of ``positions (F, M, 3)`` where it is."""
        out = np.full(positions.shape[:2], np.nan)
        if not self.ropes:
            return out
        columns = np.concatenate(self.ropes)  # every rope in a row: a segment across two ropes has NaN rest
        rests = np.concatenate([np.r_[rest, np.nan] for rest in self.rest_lengths])[:-1]
        along = np.take(positions, columns, axis=1)
        lengths = norms(along[:, 1:] - along[:, :-1])  # (F, N - 1)
        nothing = np.full((len(positions), 1), np.nan)
        sides = np.stack([np.hstack([nothing, lengths]), np.hstack([lengths, nothing])], axis=-1)  # (F, N, 2)
        out[:, columns] = _mean_strain(sides, np.stack([np.r_[np.nan, rests], np.r_[rests, np.nan]], axis=-1))
        return out

    def fits(self, positions: np.ndarray, frame: int, column: int, point: np.ndarray) -> bool:
        """Whether ``point (3,)`` as ``column``'s sample in ``frame`` is within reach of the nearest present
        rope mate on either side in ``positions (F, M, 3)`` (NaN for a gap)."""
        rope_index = self.rope_of[column]
        if rope_index < 0:
            return True
        rope, reach, k = self.ropes[rope_index], self.reach[rope_index], self.index_of[column]
        row = positions[frame]
        for step in (-1, 1):
            j = k + step
            while 0 <= j < len(rope) and row[rope[j], 0] != row[rope[j], 0]:  # NaN: missing, look further
                j += step
            if 0 <= j < len(rope):
                offset = point - row[rope[j]]
                if offset @ offset > (reach[k] - reach[j]) ** 2:
                    return False
        return True

    def within_reach(self, positions: np.ndarray, frames: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(N, M) bool: :meth:`fits` for ``points (N, 3)`` in ``frames (N,)`` as every trace's sample at once
        (True for traces on no rope, and on a side with no rope mate present)."""
        within = np.ones((len(points), len(self.rope_of)), dtype=bool)
        for rope, reach in zip(self.ropes, self.reach):
            present = ~np.isnan(positions[frames][:, rope, 0])  # (N, K)
            order = np.arange(len(rope))
            # the nearest present mate before and after each marker along the rope, -1 for none
            before = np.maximum.accumulate(np.where(present, order, -1), axis=1)
            before = np.concatenate([np.full((len(points), 1), -1), before[:, :-1]], axis=1)
            after = np.minimum.accumulate(np.where(present, order, len(rope))[:, ::-1], axis=1)[:, ::-1]
            after = np.concatenate([after[:, 1:], np.full((len(points), 1), len(rope))], axis=1)
            for mate in (before, np.where(after < len(rope), after, -1)):
                anchor = positions[frames[:, None], rope[np.maximum(mate, 0)]]  # (N, K, 3)
                distance = norms(points[:, None] - anchor)
                within[:, rope] &= (mate < 0) | (distance <= np.abs(reach[order] - reach[np.maximum(mate, 0)]))
        return within

    def violations(self, positions: np.ndarray, adjacent: bool = True) -> list[tuple[np.ndarray, int, int]]:
        """(frames, column a, column b): rope mates of ``positions (F, M, 3)`` (NaN for a gap) farther
        apart than their reach, every marker between them missing; with ``adjacent``, stretched
        segments (eq. 3.4) too."""
        present = ~np.isnan(positions[..., 0])
        found = []
        for rope, reach in zip(self.ropes, self.reach):
            for j in range(len(rope) - 1):
                between_missing = np.ones(len(positions), dtype=bool)
                for k in range(j + 1, len(rope)):
                    both = present[:, rope[j]] & present[:, rope[k]] & between_missing
                    if adjacent or k > j + 1:
                        distance = norms(positions[both, rope[j]] - positions[both, rope[k]])
                        rows = np.nonzero(both)[0][distance > reach[k] - reach[j]]
                        if len(rows):
                            found.append((rows, int(rope[j]), int(rope[k])))
                    between_missing &= ~present[:, rope[k]]
        return found

    def out_of_reach(self, positions: np.ndarray) -> np.ndarray:
        """(F, M) bool: samples of ``positions (F, M, 3)`` farther from a rope mate than its reach, where
        every marker between the two is missing (a segment's own stretch, eq. 3.4, is 3.4.2's to judge)."""
        out = np.zeros(positions.shape[:2], dtype=bool)
        for rows, a, b in self.violations(positions, adjacent=False):
            out[rows, a] = out[rows, b] = True
        return out


# successive over-relaxation of the projections: plain Gauss-Seidel (1.0) creeps onto a near-taut chain's
# limits and was still 1e-4 over them after 200 sweeps where the fixed ends leave 2 mm of slack over three segments
# (dangling-ropes seed 81); 1.5 settles such chains within 1000 sweeps
OVER_RELAXATION = 1.5


def limit_stretch(positions: np.ndarray, movable: np.ndarray, structure: RopeStructure, max_stretch: float,
                  max_sweeps: int = 1000) -> None:
    """Pull ``movable`` samples in so no rope segment is longer than ``(1 + max_stretch)`` x rest (eq. 3.4), in place.

    Each stretched segment is projected back onto its limit, sweep after
    sweep over all segments (Gauss-Seidel, as position-based dynamics
    enforces lengths), only in the frames where one is stretched: the
    correction is shared between two movable ends and taken whole by the one
    movable end otherwise; a segment whose ends are both fixed keeps its
    length (a measured stretch is the data's). Each limit is a convex set, so
    the sweeps settle wherever the fixed samples leave room; each projection
    goes ``OVER_RELAXATION`` times the excess, a little inside the limit, so
    that they settle in few sweeps.

    Parameters
    ----------
    positions : (F, M, 3) float
        Metres, NaN for a gap; changed in place.
    movable : (F, M) bool
        Samples that may move (synthesized ones); the others stay where they are.
    structure : RopeStructure
    max_stretch : float
        Eq. 3.4 alpha.
    max_sweeps : int
        Most sweeps over the segments.
    """
    check_alpha(max_stretch, "max_stretch")
    pairs, rest = structure.segments()
    can_move = movable.any(axis=0)[pairs].any(axis=1)  # segments whose two ends are fixed throughout keep their length
    pairs, rest = pairs[can_move], rest[can_move]
    if not len(pairs):
        return
    # a hair inside the limit: a sample pulled exactly onto it could round to just beyond
    limit = (1.0 + max_stretch) * rest * (1.0 - 1e-9)
    frames = np.nonzero((np.nan_to_num(segment_lengths(positions, pairs), nan=0.0) > limit).any(axis=1))[0]
    if not len(frames):
        return
    points, weights = positions[frames], movable[frames].astype(np.float64)
    for _ in range(max_sweeps):
        changed = False
        for (a, b), most in zip(pairs, limit):
            offset = points[:, a] - points[:, b]
            length = norms(offset)
            total = weights[:, a] + weights[:, b]
            over = (np.nan_to_num(length, nan=0.0) > most) & (total > 0)
            if not over.any():
                continue
            changed = True
            excess = OVER_RELAXATION * ((length[over] - most) / (length[over] * total[over]))[:, None] * offset[over]
            points[over, a] -= weights[over, a, None] * excess
            points[over, b] += weights[over, b, None] * excess
        if not changed:
            break
    positions[frames] = points
