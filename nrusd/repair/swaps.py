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
from nrusd.repair.stretch import check_alpha, is_stretched, segments_of_traces
from nrusd.rope.structure import RopeStructure

METHODS = ("case", "brute")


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


def _close_pass_events(positions: np.ndarray, columns: np.ndarray, min_dist: float, first: int) -> list[tuple[int, int, int, int]]:
    """(start, stop, x, y) episodes from ``first`` on where two traces' samples are closer than ``min_dist``."""
    events = []
    n_frames = positions.shape[0]
    chunk = max(1, 2_000_000 // max(len(columns) ** 2, 1))
    close_frames: dict[tuple[int, int], list[np.ndarray]] = {}
    upper = np.triu(np.ones((len(columns), len(columns)), bool), 1)
    for lo in range(first, n_frames, chunk):
        block = positions[lo : lo + chunk][:, columns]
        distance = np.linalg.norm(block[:, :, None] - block[:, None, :], axis=-1)
        f, i, j = np.nonzero((np.nan_to_num(distance, nan=np.inf) < min_dist) & upper)
        for key in set(zip(i.tolist(), j.tolist())):
            mask = (i == key[0]) & (j == key[1])
            close_frames.setdefault(key, []).append(lo + f[mask])
    for (i, j), frames in close_frames.items():
        frames = np.concatenate(frames)
        breaks = np.nonzero(np.diff(frames) > 1)[0]
        for start, stop in zip(np.r_[frames[0], frames[breaks + 1]], np.r_[frames[breaks], frames[-1]]):
            events.append((int(start), int(stop), int(columns[i]), int(columns[j])))
    return events


def _resume_events(present: np.ndarray, columns: np.ndarray, max_gap_len: int, first: int) -> list[tuple[int, int, int, int]]:
    """(frame, frame, x, -1) where trace x resumes, from ``first`` on, after a gap longer than ``max_gap_len``."""
    return [(gap.stop, gap.stop, int(columns[gap.column]), -1) for gap in find_gaps(present[:, columns])
            if gap.start > 0 and gap.length > max_gap_len and first <= gap.stop < present.shape[0]]


def _confirmed(positions: np.ndarray, structure: RopeStructure, alpha: float, frame: int, n_after: int,
               source: np.ndarray, target: np.ndarray) -> bool:
    """Whether moving columns ``source`` into ``target`` from ``frame`` leaves fewer stretched segment-frames
    over ``frame..frame + n_after`` than leaving them (one frame's evidence can be a passing glitch)."""
    window = positions[frame : frame + n_after + 1]
    trial = window.copy()
    trial[:, target] = window[:, source]
    return int(is_stretched(trial, structure, alpha).sum()) < int(is_stretched(window, structure, alpha).sum())


def _exchange_stop(positions: np.ndarray, structure: RopeStructure, alpha: float, frame: int,
                   source: np.ndarray, target: np.ndarray) -> int:
    """One past the last frame of the exchange from ``frame``: it lasts until the first frame where it would
    stretch more segments than the data as they are (the tracker swapped back), else to the end."""
    window = positions[frame:]
    trial = window.copy()
    trial[:, target] = window[:, source]
    worse = is_stretched(trial, structure, alpha).sum(axis=1) > is_stretched(window, structure, alpha).sum(axis=1)
    hits = np.nonzero(worse)[0]
    return frame + int(hits[0]) if len(hits) else positions.shape[0]


def _crossing_frame(positions: np.ndarray, a: int, b: int, first: int, detected: int) -> int:
    """The frame after ``a`` and ``b`` came closest within ``first..detected``: where their labels most likely crossed."""
    distance = np.linalg.norm(positions[first : detected + 1, a] - positions[first : detected + 1, b], axis=-1)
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
        self.structure, self.params = structure, params
        self.columns = np.concatenate(structure.ropes) if structure.ropes else np.zeros(0, np.int64)
        self.incident = segments_of_traces(structure, traces.n_markers)
        self.n_candidates = 0

    def candidates(self, first: int) -> list[tuple[int, int, int, int]]:
        present = self.provenance != Provenance.MISSING
        events = _close_pass_events(self.positions, self.columns, self.params.min_dist, first)
        events += _resume_events(present, self.columns, self.params.max_gap_len, first)
        return sorted(e for e in events if e[0] >= first)

    def try_event(self, event: tuple[int, int, int, int]) -> tuple[int, int, int] | None:
        start, stop, x, y = event
        partners = [y] if y >= 0 else [int(c) for c in self.columns if c != x]
        last = min(stop + self.params.n_after, self.positions.shape[0] - 1)
        for frame in range(start, last + 1):
            stretched = is_stretched(self.positions[frame], self.structure, self.params.alpha)
            if not stretched[self.incident[x]].any():
                continue
            for partner in partners:
                related = np.union1d(self.incident[x], self.incident[partner])
                if not stretched[self.incident[partner]].any():
                    continue  # rule (1): both markers' related segments stretched
                trial = self.positions[frame].copy()
                trial[[x, partner]] = trial[[partner, x]]
                after = is_stretched(trial, self.structure, self.params.alpha)
                corrected = stretched[related] & ~after[related]
                pair = np.array([x, partner])
                if corrected.any() and after[related].sum() < stretched[related].sum() and _confirmed(  # rule (2)
                        self.positions, self.structure, self.params.alpha, frame, self.params.n_after, pair, pair[::-1]):
                    # the stretch shows some frames after the labels crossed: exchange from the crossing on
                    first = frame if y < 0 else _crossing_frame(self.positions, x, partner, start, frame)
                    stop = _exchange_stop(self.positions, self.structure, self.params.alpha, frame, pair, pair[::-1])
                    _exchange(self.positions, self.provenance, slice(first, stop), pair, pair[::-1])
                    return first, x, partner
        return None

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
    pairs, _ = structure.segments()
    rope_of = structure.rope_of_trace(traces.n_markers)
    neighbours = [set() for _ in range(traces.n_markers)]
    for a, b in pairs:
        neighbours[a].add(int(b))
        neighbours[b].add(int(a))
    swaps, capped, n_candidates = [], [], 0
    for frame in range(traces.n_frames):
        stretched = is_stretched(positions[frame], structure, params.alpha)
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
        counts = is_stretched(trial, structure, params.alpha).sum(axis=1)
        n_moved = (perms != np.arange(len(involved))).sum(axis=1)
        # fewest stretched segments, then the fewest markers moved; the identity (permutation 0) wins ties
        best = int(np.lexsort((n_moved, counts))[0])
        source = involved[perms[best]]
        moved = source != involved
        if counts[best] < counts[0] and _confirmed(positions, structure, params.alpha, frame, params.n_after,
                                                   source[moved], involved[moved]):
            first = frame
            if moved.sum() == 2:  # a plain exchange: from where the two came closest, as in the case-based method
                a, b = involved[moved]
                first = _crossing_frame(positions, int(a), int(b), max(frame - params.n_after, 0), frame)
            stop = _exchange_stop(positions, structure, params.alpha, frame, source[moved], involved[moved])
            _exchange(positions, provenance, slice(first, stop), source[moved], involved[moved])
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
