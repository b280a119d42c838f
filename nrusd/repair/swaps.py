"""Swap repair (3.4.2): undo marker swaps that show up as rope stretching.

Two methods, as in the dissertation:

``case`` (case-based)
    Candidate swapping points are collected where (1) two provisional
    marker locations come closer than ``min_dist`` and (2) a trace resumes
    after a gap longer than ``max_gap_len``. The related segments (those
    containing a candidate marker) are checked with eq. 3.4 over the
    ``n_after`` frames that follow. Exchanging the two traces from a frame on
    is accepted only if (1) before the exchange both markers' related
    segments are stretched and (2) after it at least one of them is
    corrected -- and, so that a swap never makes things worse (our
    addition), fewer related segments are stretched than before and fewer
    segment-frames over the ``n_after`` frames from it.
``brute``
    Every frame with a stretched segment tries all permutations of the
    markers involved (the stretched segments' markers and their rope
    neighbours) and keeps the one with the fewest stretched segments (then
    the fewest markers moved) if it also lowers the stretched segment-frames
    over the ``n_after`` frames from it. The
    number of permutations grows as n!, so a frame needing more than
    ``max_permutations`` is skipped and reported.

Two extensions. Stretch is also tested across gaps: a span of two or three
segments whose inner markers are missing is stretched beyond (1 + alpha)
times the rest lengths it covers only if one of its ends is wrong. And a
rope end whose segment or span starts to stretch while the end of another
rope is lost may hand its run to that trace (the lost partner), if the run
fits the lost trace's segment there and leaves fewer segments stretched
over the ``n_after`` frames from it; the run moves back to where moving it
would stretch more than leaving it; where several lost ends fit, the
run goes to the one it carries on from, the least distance per frame
from that trace's last sample (dangling-ropes seed 66: 99.987 -> 100 %,
seeds 1-100 otherwise the same). A rope end that took the end of
another rope whose trace was lost passes every other test
(dangling-ropes seeds 26 and 28: 98.70 and 98.73 % -> 100 %). Where a rope
folds, a marker inside the rope can likewise carry on with its own rope's
end two or more places along, whose trace was lost (ribbon seed 23: 97.79
-> 99.98 %); a trace inside the rope hands its run only to a lost end of
its own rope that it is not next to (the segment it would take must be
there to check): to another rope's end, the tip-crossing case moved the
wrong trace.

An accepted exchange applies from the frame after the two markers came
closest (where the labels crossed) until the first frame where it would
stretch more segments than the data as they are (the tracker swapped back),
else to the end of the session. Measured samples that move to another trace get ``Provenance.SWAPPED``.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from nrusd.capture.model import LabeledTraces, Provenance
from nrusd.errors import ParameterError, require
from nrusd.repair.gaps import find_gaps
from nrusd.repair.stretch import are_segments_stretched, check_alpha
from nrusd.rope.structure import RopeStructure
from nrusd.vectors import norms

METHODS = ("case", "brute")
LOST = -2  # the partner of a stretch-onset event: any rope trace lost at that frame


@dataclass(frozen=True)
class SwapParams:
    """Parameters of swap repair (3.4.2)."""

    alpha: float = field(default=0.12, metadata={"help": "stretch tolerance of eq. 3.4: stretched = longer than (1 + alpha) x rest length"})  # eq. 3.4, [0.1, 0.15]
    min_dist: float = field(default=0.03, metadata={"help": "metres: two locations closer than this are a swap candidate (minDist)"})  # 3.4.2 minDist; about two 14 mm markers side by side
    max_gap_len: int = field(default=10, metadata={"help": "frames: a trace resuming after a longer gap is a swap candidate (maxGapLen)"})  # 3.4.2 maxGapLen; 0.1 s at 100 Hz
    n_after: int = field(default=10, metadata={"help": "frames checked for stretching after a candidate (N)"})  # 3.4.2 N; 0.1 s at 100 Hz
    max_permutations: int = field(default=40320, metadata={"help": "brute force: most permutations tried in one frame (8! by default)"})  # 3.4.2: brute force is O(n!)

    def __post_init__(self) -> None:
        check_alpha(self.alpha)
        require(np.isfinite(self.min_dist) and self.min_dist > 0, ParameterError,
                f"min_dist must be a positive distance in metres, got {self.min_dist!r}")
        for name in ("max_gap_len", "n_after"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 0, ParameterError, f"{name} must be a whole number of frames >= 0, got {value!r}")
        require(isinstance(self.max_permutations, int) and self.max_permutations >= 2, ParameterError,
                f"max_permutations must be a whole number >= 2, got {self.max_permutations!r}")


@dataclass(frozen=True)
class SwapReport:
    """What swap repair did.

    ``swaps`` rows are ``(frame, column_a, column_b)``: from ``frame`` on the
    two columns' data were exchanged (for a brute-force permutation of more
    than two markers, the first moved column and the column its data came from).
    """

    method: str
    swaps: np.ndarray  # (K, 3) int64 (frame, column, column)
    n_candidates: int
    n_capped_frames: int = 0
    messages: tuple[str, ...] = ()

    @property
    def n_swaps(self) -> int:
        return len(self.swaps)


# Sweep direction of the close-pass search: oblique, so markers lined up along a coordinate axis (a rope
# hanging straight down, ropes side by side) do not all project onto the same spot
_SWEEP_DIRECTION = np.array([1.0, 0.618, 0.382]) / np.linalg.norm([1.0, 0.618, 0.382])


def _close_pairs(positions: np.ndarray, columns: np.ndarray, min_dist: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames, i, j), i < j: pairs of ``columns`` (indices into it) whose samples are closer than ``min_dist``.

    Sweep and prune: within each frame the samples are sorted by their
    projection on one direction, and only pairs whose projections lie closer
    than ``min_dist`` (a necessary condition) have their distance computed;
    the k-th sorted neighbours are tried for k = 1, 2, ... until no frame has
    a pair that close.
    """
    projection = (positions @ _SWEEP_DIRECTION)[:, columns]  # NaN for a gap: sorted last, never close
    order = np.argsort(projection, axis=1)
    projection = np.take_along_axis(projection, order, axis=1)
    reach = min_dist * (1.0 + 1e-9) + 1e-12  # margin for rounding in the projection
    frames, first, second = [], [], []
    for k in range(1, len(columns)):
        f, s = np.nonzero(projection[:, k:] - projection[:, :-k] < reach)
        if not len(f):
            break  # the projections are sorted, so k + 1 apart they are farther still
        a, b = order[f, s], order[f, s + k]
        # the same distance as a full pairwise computation gives, bit for bit
        close = norms(positions[f, columns[a]] - positions[f, columns[b]]) < min_dist
        frames.append(f[close])
        first.append(np.minimum(a, b)[close])
        second.append(np.maximum(a, b)[close])
    if not frames:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(frames), np.concatenate(first), np.concatenate(second)


def _episodes(frames: np.ndarray, i: np.ndarray, j: np.ndarray, columns: np.ndarray) -> list[tuple[int, int, int, int]]:
    """(start, stop, x, y) runs of consecutive frames in which the pair ``columns[i], columns[j]`` is close."""
    if not len(frames):
        return []
    order = np.lexsort((frames, j, i))  # by pair, then in time
    frames, i, j = frames[order], i[order], j[order]
    # an episode ends where the pair changes or a frame is skipped
    is_end = np.r_[(np.diff(frames) != 1) | (np.diff(i) != 0) | (np.diff(j) != 0), True]
    stops = np.nonzero(is_end)[0]
    starts = np.r_[0, stops[:-1] + 1]
    return list(zip(frames[starts].tolist(), frames[stops].tolist(), columns[i[starts]].tolist(), columns[j[starts]].tolist()))


def _resume_events(present: np.ndarray, columns: np.ndarray, max_gap_len: int, first: int) -> list[tuple[int, int, int, int]]:
    """(frame, frame, x, -1) where trace x resumes, from ``first`` on, after a gap longer than ``max_gap_len``."""
    return [(gap.stop, gap.stop, int(columns[gap.column]), -1) for gap in find_gaps(present[:, columns])
            if gap.start > 0 and gap.length > max_gap_len and first <= gap.stop < present.shape[0]]


def _stretch_counts(positions: np.ndarray, pairs: np.ndarray, rest: np.ndarray, alpha: float, frames: slice,
                    source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame of ``frames``, stretched segments (eq. 3.4) among those the move touches: ((n,) as the data
    are, (n,) with columns ``source`` moved into ``target``). The other segments are the same either way."""
    column_of = np.arange(positions.shape[1])
    column_of[target] = source
    touched = np.isin(pairs, target).any(axis=1)
    pairs, rest = pairs[touched], rest[touched]
    window = positions[frames]
    return (are_segments_stretched(window, pairs, rest, alpha).sum(axis=1),
            are_segments_stretched(window, column_of[pairs], rest, alpha).sum(axis=1))


def _confirmed(positions: np.ndarray, pairs: np.ndarray, rest: np.ndarray, alpha: float, frame: int, n_after: int,
               source: np.ndarray, target: np.ndarray) -> bool:
    """Whether moving columns ``source`` into ``target`` from ``frame`` leaves fewer stretched segment-frames
    over ``frame..frame + n_after`` than leaving them (one frame's evidence can be a passing glitch)."""
    as_is, moved = _stretch_counts(positions, pairs, rest, alpha, slice(frame, frame + n_after + 1), source, target)
    return int(moved.sum()) < int(as_is.sum())


def _exchange_stop(positions: np.ndarray, pairs: np.ndarray, rest: np.ndarray, alpha: float, frame: int,
                   source: np.ndarray, target: np.ndarray) -> int:
    """One past the last frame of the exchange from ``frame``: it lasts until the first frame where it would
    stretch more segments than the data as they are (the tracker swapped back), else to the end."""
    as_is, moved = _stretch_counts(positions, pairs, rest, alpha, slice(frame, None), source, target)
    hits = np.nonzero(moved > as_is)[0]
    return frame + int(hits[0]) if len(hits) else positions.shape[0]


MAX_SPAN = 3  # segments a span test bridges: up to two markers missing between its ends


def _segments_and_spans(structure: RopeStructure) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rope segments and spans of 2..MAX_SPAN segments: ((S, 2) columns, (S,) rest lengths, (S,) bool is a span).

    A span is stretched beyond (1 + alpha) times the rest lengths it covers
    only where a segment on it is, or where the markers between are missing
    and its two ends cannot both be right (eq. 3.4 across a gap).
    """
    pairs, rest, is_span = [], [], []
    for rope, lengths in zip(structure.ropes, structure.rest_lengths):
        for width in range(1, MAX_SPAN + 1):
            for start in range(len(rope) - width):
                pairs.append((rope[start], rope[start + width]))
                rest.append(lengths[start:start + width].sum())
                is_span.append(width > 1)
    return (np.array(pairs, dtype=np.int64).reshape(-1, 2), np.array(rest, dtype=np.float64),
            np.array(is_span, dtype=bool))


def _exchange_start(positions: np.ndarray, pairs: np.ndarray, rest: np.ndarray, alpha: float, frame: int,
                    x: int, partner: int) -> int:
    """First frame of moving ``x``'s run into the lost ``partner`` up to ``frame``: back from ``frame`` while
    ``x`` has data, ``partner`` has none and the move stretches no more segments than the data as they are."""
    pair = np.array([x, partner])
    as_is, moved = _stretch_counts(positions, pairs, rest, alpha, slice(0, frame + 1), pair, pair[::-1])
    present = ~np.isnan(positions[: frame + 1, pair, 0])
    blocked = np.nonzero((moved > as_is) | ~present[:, 0] | present[:, 1])[0]
    return int(blocked[-1]) + 1 if len(blocked) else 0


def _jump_into(positions: np.ndarray, partner: int, x: int, first: int) -> float:
    """Distance per frame from ``partner``'s last sample before ``first`` to ``x``'s sample at ``first``, m
    (inf if ``partner`` has none): how well ``x``'s run from ``first`` would carry on ``partner``'s trace."""
    seen = np.nonzero(~np.isnan(positions[:first, partner, 0]))[0]
    if not len(seen):
        return np.inf
    return float(np.linalg.norm(positions[first, x] - positions[seen[-1], partner]) / (first - seen[-1]))


def _crossing_frame(positions: np.ndarray, a: int, b: int, first: int, detected: int) -> int:
    """The frame after ``a`` and ``b`` came closest within ``first..detected``: where their labels most likely crossed."""
    distance = norms(positions[first : detected + 1, a] - positions[first : detected + 1, b])
    if not np.isfinite(distance).any():
        return detected
    return min(first + int(np.nanargmin(distance)) + 1, detected)


def _exchange(positions: np.ndarray, provenance: np.ndarray, frames: slice, source: np.ndarray, target: np.ndarray) -> None:
    """Over ``frames``, move the data of columns ``source`` into columns ``target`` (a permutation)."""
    moved_positions = positions[frames, source].copy()
    moved_codes = provenance[frames, source].copy()
    moved_codes[moved_codes == Provenance.MEASURED] = Provenance.SWAPPED
    positions[frames, target] = moved_positions
    provenance[frames, target] = moved_codes


class _CaseRepair:
    def __init__(self, traces: LabeledTraces, structure: RopeStructure, params: SwapParams) -> None:
        self.positions = traces.positions.copy()
        self.provenance = traces.provenance.copy()
        self.params = params
        self.columns = np.concatenate(structure.ropes) if structure.ropes else np.zeros(0, np.int64)
        self.index_of = np.full(traces.n_markers, -1)
        self.index_of[self.columns] = np.arange(len(self.columns))
        self.pairs, self.rest, self.is_span = _segments_and_spans(structure)
        self.incident = [np.nonzero((self.pairs == c).any(axis=1))[0] for c in range(traces.n_markers)]
        self.rope_of = structure.rope_of_trace(traces.n_markers)
        self.is_end = np.zeros(traces.n_markers, dtype=bool)  # rope ends: one segment, the other side free
        for rope in structure.ropes:
            if len(rope) > 1:
                self.is_end[[rope[0], rope[-1]]] = True
        self.incidence = np.zeros((len(self.pairs), traces.n_markers))  # (S, M) 1 where a segment ends at a trace
        self.incidence[np.arange(len(self.pairs))[:, None], self.pairs] = 1.0
        # Per frame, worked out when an event first looks at it and again after an exchange through it:
        # (F, S) eq. 3.4 of every segment, (F, M) whether any segment of a trace is stretched
        self.stretched = np.zeros((traces.n_frames, len(self.pairs)), bool)
        self.is_touched = np.zeros((traces.n_frames, traces.n_markers), bool)
        self.is_known = np.zeros(traces.n_frames, bool)
        # (frames, i, j) close passes of columns[i] and columns[j]; an exchange relabels them, as the
        # distances between the samples stay the same
        self.close = _close_pairs(self.positions, self.columns, params.min_dist)
        self.n_candidates = 0

    def know_stretch(self, rows: np.ndarray) -> None:
        """Work out the stretch state of the frames ``rows`` (sorted) not known yet."""
        rows = rows[~self.is_known[rows]]
        if len(rows):
            stretched = are_segments_stretched(self.positions[rows], self.pairs, self.rest, self.params.alpha)
            self.stretched[rows] = stretched
            self.is_touched[rows] = stretched @ self.incidence > 0
            self.is_known[rows] = True

    def candidates(self, first: int) -> list[tuple[int, int, int, int]]:
        present = self.provenance != Provenance.MISSING
        frames, i, j = self.close
        later = frames >= first
        events = _episodes(frames[later], i[later], j[later], self.columns)
        events += _resume_events(present, self.columns, self.params.max_gap_len, first)
        events += self.stretch_onsets(present, first)
        events = sorted(e for e in events if e[0] >= first)
        if events:  # the frames the events will look at, in one go
            starts, stops = np.array([e[:2] for e in events]).T
            edges = np.zeros(self.positions.shape[0] + 1, np.int64)
            np.add.at(edges, starts, 1)
            np.add.at(edges, np.minimum(stops + self.params.n_after, self.positions.shape[0] - 1) + 1, -1)
            self.know_stretch(np.nonzero(np.cumsum(edges[:-1]) > 0)[0])
        return events

    def stretch_onsets(self, present: np.ndarray, first: int) -> list[tuple[int, int, int, int]]:
        """(frame, frame, x, LOST) where a segment or span of trace x starts to stretch, from ``first`` on, while
        a rope trace is lost: x may carry on with that trace's marker, which passed it while unseen by its own."""
        lost = ~present[:, self.columns].all(axis=1)
        self.know_stretch(np.nonzero(lost)[0][np.nonzero(lost)[0] >= first])
        touched = self.is_touched[:, self.columns] & lost[:, None]
        onset = touched.copy()
        onset[1:] &= ~touched[:-1]
        frames, index = np.nonzero(onset)
        keep = frames >= first
        return [(f, f, int(self.columns[k]), LOST) for f, k in zip(frames[keep].tolist(), index[keep].tolist())]

    def exchange(self, frames: slice, x: int, partner: int) -> None:
        """Exchange the data of columns ``x`` and ``partner`` over ``frames``, keeping the derived state."""
        pair = np.array([x, partner])
        _exchange(self.positions, self.provenance, frames, pair, pair[::-1])
        self.is_known[frames] = False
        close_frames, i, j = self.close
        inside = (close_frames >= frames.start) & (close_frames < frames.stop)
        relabel = np.arange(len(self.columns))
        relabel[self.index_of[pair]] = self.index_of[pair[::-1]]
        a, b = relabel[i[inside]], relabel[j[inside]]
        i[inside], j[inside] = np.minimum(a, b), np.maximum(a, b)

    def try_event(self, event: tuple[int, int, int, int]) -> tuple[int, int, int] | None:
        start, stop, x, y = event
        if y == LOST:
            return self.try_lost_partner(start, x)
        partners = np.array([y]) if y >= 0 else self.columns[self.columns != x]
        last = min(stop + self.params.n_after, self.positions.shape[0] - 1)
        alpha = self.params.alpha
        self.know_stretch(np.arange(start, last + 1))
        for frame in (start + np.nonzero(self.is_touched[start : last + 1, x])[0]).tolist():
            stretched = self.stretched[frame]
            for partner in partners[self.is_touched[frame, partners]].tolist():  # rule (1): both markers' related segments stretched
                related = np.union1d(self.incident[x], self.incident[partner])
                trial = self.positions[frame].copy()
                trial[[x, partner]] = trial[[partner, x]]
                after = are_segments_stretched(trial, self.pairs, self.rest, alpha)
                corrected = stretched[related] & ~after[related]
                pair = np.array([x, partner])
                if corrected.any() and after[related].sum() < stretched[related].sum() and _confirmed(  # rule (2)
                        self.positions, self.pairs, self.rest, alpha, frame, self.params.n_after, pair, pair[::-1]):
                    # the stretch shows some frames after the labels crossed: exchange from the crossing on
                    first = frame if y < 0 else _crossing_frame(self.positions, x, partner, start, frame)
                    stop = _exchange_stop(self.positions, self.pairs, self.rest, alpha, frame, pair, pair[::-1])
                    self.exchange(slice(first, stop), x, partner)
                    return first, x, partner
        return None

    def try_lost_partner(self, frame: int, x: int) -> tuple[int, int, int] | None:
        """Move the run of rope trace ``x`` stretched at ``frame`` into a lost rope end it fits, if that corrects
        the stretch (rules (1) and (2) of 3.4.2 with the lost trace's segment in place of its stretched one).

        A rope end may hand its run to any rope's lost end, a trace inside a
        rope only to its own rope's, and neither to the end next to it. An
        end its tracker finds again within ``n_after`` frames is not lost but
        hidden (dangling-ropes seed 98: the end flickered while a middle
        trace's neighbour went astray; moving that trace's run into it handed
        it the end's marker, 99.90 -> 99.50 %)."""
        alpha = self.params.alpha
        sample = self.positions[frame]
        found_soon = (~np.isnan(self.positions[frame + 1:frame + 1 + self.params.n_after, :, 0])).any(axis=0)
        lost = self.columns[np.isnan(sample[self.columns, 0]) & self.is_end[self.columns] & ~found_soon[self.columns]]
        if not self.is_end[x]:
            lost = lost[self.rope_of[lost] == self.rope_of[x]]
        fitting = []  # (jump, first, partner) of every lost end the run fits
        for partner in lost.tolist():
            neighbours = [int(n) for s in self.incident[partner] if not self.is_span[s] for n in self.pairs[s] if n != partner]
            if x in neighbours or np.isnan(sample[neighbours, 0]).any():
                continue  # the lost trace's segment must be there to check the move against
            related = np.union1d(self.incident[x], self.incident[partner])
            trial = sample.copy()
            trial[[x, partner]] = trial[[partner, x]]
            after = are_segments_stretched(trial, self.pairs, self.rest, alpha)
            pair = np.array([x, partner])
            if after[related].any() or not _confirmed(self.positions, self.pairs, self.rest, alpha, frame,
                                                      self.params.n_after, pair, pair[::-1]):
                continue
            first = _exchange_start(self.positions, self.pairs, self.rest, alpha, frame, x, partner)
            fitting.append((_jump_into(self.positions, partner, x, first), first, partner))
        if not fitting:
            return None
        # where the ends of several ropes meet, several lost ends fit: the run is the one it carries on from
        _, first, partner = min(fitting)
        pair = np.array([x, partner])
        stop = _exchange_stop(self.positions, self.pairs, self.rest, alpha, frame, pair, pair[::-1])
        self.exchange(slice(first, stop), x, partner)
        return first, x, partner

    def run(self) -> list[tuple[int, int, int]]:
        swaps: list[tuple[int, int, int]] = []
        events = self.candidates(0)
        self.n_candidates = len(events)
        position = 0
        while position < len(events):
            done = self.try_event(events[position])
            position += 1
            if done is not None:
                swaps.append(done)
                # labels after the swap changed: collect the later candidates afresh (frames only move on)
                events = self.candidates(done[0] + 1)
                self.n_candidates += len(events)
                position = 0
        return swaps


def _brute_force(traces: LabeledTraces, structure: RopeStructure, params: SwapParams):
    positions = traces.positions.copy()
    provenance = traces.provenance.copy()
    pairs, rest = structure.segments()
    rope_of = structure.rope_of_trace(traces.n_markers)
    neighbours = [set() for _ in range(traces.n_markers)]
    for a, b in pairs:
        neighbours[a].add(int(b))
        neighbours[b].add(int(a))
    swaps, capped, n_candidates = [], [], 0
    all_stretched = are_segments_stretched(positions, pairs, rest, params.alpha)  # (F, S), redone after each exchange
    for frame in range(traces.n_frames):
        stretched = all_stretched[frame]
        if not stretched.any():
            continue
        n_candidates += 1
        involved = set(pairs[stretched].ravel().tolist())
        for column in list(involved):
            involved |= neighbours[column]
        involved = np.array(sorted(c for c in involved if rope_of[c] >= 0 and not np.isnan(positions[frame, c, 0])))
        if math.factorial(len(involved)) > params.max_permutations:
            capped.append((frame, len(involved)))
            continue
        perms = np.array(list(itertools.permutations(range(len(involved)))))
        trial = np.repeat(positions[frame][None], len(perms), axis=0)
        trial[:, involved] = positions[frame, involved][perms]
        counts = are_segments_stretched(trial, pairs, rest, params.alpha).sum(axis=1)
        n_moved = (perms != np.arange(len(involved))).sum(axis=1)
        # fewest stretched segments, then the fewest markers moved; the identity (permutation 0) wins ties
        best = int(np.lexsort((n_moved, counts))[0])
        source = involved[perms[best]]
        moved = source != involved
        if counts[best] < counts[0] and _confirmed(positions, pairs, rest, params.alpha, frame, params.n_after,
                                                   source[moved], involved[moved]):
            first = frame
            if moved.sum() == 2:  # a plain exchange: from where the two came closest, as in the case-based method
                a, b = involved[moved]
                first = _crossing_frame(positions, int(a), int(b), max(frame - params.n_after, 0), frame)
            stop = _exchange_stop(positions, pairs, rest, params.alpha, frame, source[moved], involved[moved])
            _exchange(positions, provenance, slice(first, stop), source[moved], involved[moved])
            all_stretched[first:stop] = are_segments_stretched(positions[first:stop], pairs, rest, params.alpha)
            swaps.append((first, int(involved[moved][0]), int(source[moved][0])))
    messages = ()
    if capped:
        worst = max(n for _, n in capped)
        messages = (
            f"brute-force swap search skipped {len(capped)} frame(s) (first at frame {capped[0][0]}): up to {worst} markers "
            f"were involved, {worst}! = {math.factorial(worst)} permutations exceeds max_permutations={params.max_permutations}; "
            "use the case-based method or raise max_permutations",
        )
    return positions, provenance, swaps, n_candidates, len(capped), messages


def repair_swaps(
    traces: LabeledTraces,
    structure: RopeStructure,
    params: SwapParams = SwapParams(),
    method: str = "case",
) -> tuple[LabeledTraces, SwapReport]:
    """Detect and undo marker swaps (3.4.2).

    Parameters
    ----------
    traces : LabeledTraces
        ``(F, M, 3)`` metres, NaN gaps allowed.
    structure : RopeStructure
        Ropes, order and rest lengths (eq. 3.4's m-bar distances).
    params : SwapParams
    method : {"case", "brute"}

    Returns
    -------
    (LabeledTraces, SwapReport)
        Traces with swapped data exchanged back (moved measured samples are
        ``SWAPPED``), and what was done. Traces on no rope are untouched.
    """
    require(method in METHODS, ParameterError, f"swap method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "case":
        repair = _CaseRepair(traces, structure, params)
        swaps = repair.run()
        positions, provenance = repair.positions, repair.provenance
        report = SwapReport(method, np.array(swaps, np.int64).reshape(-1, 3), repair.n_candidates)
    else:
        positions, provenance, swaps, n_candidates, n_capped, messages = _brute_force(traces, structure, params)
        report = SwapReport(method, np.array(swaps, np.int64).reshape(-1, 3), n_candidates, n_capped, messages)
    return traces.replace(positions=positions, provenance=provenance), report


def move_ends_into_lost_middles(traces: LabeledTraces, structure: RopeStructure,
                                params: SwapParams = SwapParams()) -> tuple[LabeledTraces, int]:
    """Give a lost marker inside a rope the run its rope's end trace holds in its place (3.4.2, a fold).

    As a ribbon folds, the trace of its end can be found again on the
    marker two or more places along, whose own trace is lost: the two sit
    a segment from the marker between them, so nothing stretches. Where a
    rope end's run lies, in every frame that both rope neighbours of a lost
    marker of the same rope are present (and at least ``n_after`` frames),
    within eq. 3.4's limits of both, it is that marker's: a marker bound on
    both sides, where the end would have to fold exactly onto it. The run
    moves to the lost marker's trace (``Provenance.SWAPPED``); the end gets
    a gap for 3.4.3 and 3.4.4 (ribbon seed 3: 98.62 -> 99.99 %).

    Returns
    -------
    (LabeledTraces, number of samples moved)
    """
    positions, provenance = traces.positions.copy(), traces.provenance.copy()
    present = provenance != Provenance.MISSING
    limit = [(1.0 + params.alpha) * np.asarray(r, float) for r in structure.rest_lengths]
    n_moved = 0
    for rope, rope_limit in zip(structure.ropes, limit):
        if len(rope) < 4:
            continue
        for end in (rope[0], rope[-1]):
            for place in range(1, len(rope) - 1):
                lost = rope[place]
                before, after = rope[place - 1], rope[place + 1]
                if end in (before, after):
                    continue  # the end's own neighbour: its one segment is the lost marker's too
                both = present[:, before] & present[:, after]
                near = (norms(positions[:, end] - positions[:, before]) <= rope_limit[place - 1]) & (
                    norms(positions[:, end] - positions[:, after]) <= rope_limit[place])
                column = np.concatenate([[False], present[:, end], [False]])
                starts = np.nonzero(column[1:] & ~column[:-1])[0]
                stops = np.nonzero(~column[1:] & column[:-1])[0]
                for start, stop in zip(starts.tolist(), stops.tolist()):
                    run = slice(start, stop)
                    checked = both[run]
                    if (present[run, lost].any() or checked.sum() < params.n_after
                            or not near[run][checked].all()):
                        continue
                    positions[run, lost], provenance[run, lost] = positions[run, end], Provenance.SWAPPED
                    positions[run, end], provenance[run, end] = np.nan, Provenance.MISSING
                    present[run, lost], present[run, end] = True, False
                    n_moved += stop - start
    return traces.replace(positions=positions, provenance=provenance), n_moved
