"""Add unused data back into gaps (3.4.4, eq. 3.9).

A provisional location no trace took may still be a marker. Each gap is
worked on from its ends, where a sample exists in the neighbouring previous
or next frame: the unused location nearest that sample (eq. 3.9) fills the
gap frame if it is within ``max_distance``, lies within ``max_prediction_error``
of where the trace's own velocity over its last two samples carries it (eq.
3.1, s = 2; with a velocity, ``max_distance`` is measured from that
prediction too: a fast rope moves farther a frame, jump rope rig 10-20
cm), and puts no rope segment of the trace over the stretch limit
(eq. 3.4) -- nor itself out of reach of the nearest rope mates present on
either side, the limits of the segments between summed
(:class:`~nrusd.repair.stretch.RopeReach`): with a neighbour missing, a
segment test alone has nothing to veto with (dangling-ropes seed 74: a
39-frame run of the next rope's marker, 36 -> 27 stretched segment-frames).
A location goes to the gap end it is nearest to, each location once.
Rounds repeat until nothing more is added; the locations used leave the
unused set and get ``Provenance.RECOVERED_UNUSED``.

The prediction gate is an extension: eq. 3.9 alone lets a trace whose marker
is unobserved take its rope neighbour's location when the two are closer than
``max_distance`` and the neighbour is missing too (so eq. 3.4 cannot veto),
and then follow the neighbour for the rest of the gap -- 94 of 301 additions
on the real rope DLO1/62, where the anchor's two markers are 2.2 cm apart
(with the gate: 0 wrong of 784 over the 8 recordings, 2 seeds each, 'nrusd repair' on tracked traces).
Where the velocity is known, an end also takes only the location it predicts
best: nearest to the neighbouring sample alone, a gap end took the other
rope's marker crossing 1.2 cm from its own for 23 frames (dangling-ropes seed
23, 99.862 -> 99.975 %; seeds 1-40 otherwise unchanged or better).

Fast markers: with a velocity to go by, a gap end's candidates are
bounded about its prediction, not its last sample, and the runs that seed a trace found again (below)
link a step that keeps the velocity of the step before or after it, not
only one shorter than the bound (rigs, 10 s, with repair's second round
now always run: jump rope seeds 1-3 rope recall 0.420 -> 0.467, ribbon
seeds 1-5 0.949 -> 0.995, dangling ropes seeds 1-100 0.9227 -> 0.9238 and
88 -> 89 seeds at >= 99.9 %, real ropes unchanged at 100 %).

A second extension starts inside gaps: given the previous round's fill
(3.4.3), an unused location that sits on the fill of a marker between two
found rope neighbours, unambiguously, for ``min_fill_run`` frames in a row
is found again there, and grows out like a gap end. It finds markers that
were hidden for a while and came back elsewhere, which gap ends never
reach (dangling-ropes seeds 1-20: 785 found, none wrong; with what grows
from them, recall up 0.5 points on average and up to 2).

A third seeds from the rope itself (:func:`_on_structure`): a trace lost
for long beside a measured rope neighbour -- a rope end, or the second of
two lost neighbours -- has neither a gap end nor a fill to go by, but its
marker lies on the neighbours' shells, within ``(1 - alpha, 1 + alpha)``
rest lengths; the one unused location there, fitting no other lost trace,
for ``min_structure_run`` frames in a row, is found again and grows out
like a gap end; and gap ends no longer grow onto a location on another
rope's lost trace's shell and off their own (dangling-ropes seeds 1-100,
10 s: rope recall 0.815 -> 0.846, mean accuracy 99.984 -> 99.980 %;
ribbon 0.862 -> 0.900; real ropes 0.975 -> 0.993, still 100 % right).
A rope whose anchored end hangs from a fixed point (its samples on one
sphere about a point above it: :class:`_HangingAnchors`) has that point for
a neighbour found in every frame, so a rope lost from its end down is found
again too.

A fourth (:func:`switch_at_passes`) undoes a tracker's wrong turn where two
markers passed close: a trace whose run ends where its marker is still in
view but would stretch the rope goes back to the pass and takes the unused
way on from there, if that lasts much longer. A fifth
(:func:`switch_at_jumps`) splits a trace where its samples jump from one
marker to another and keeps the side the unused data carries on. A last
(:func:`give_up_stretching_runs`) gives the unused data the shorter of two
runs that still stretch the rope between them.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from nrusd.capture.model import CaptureMeta, LabeledTraces, Provenance, UnlabeledFrames
from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.repair.gaps import Gap, find_gaps
from nrusd.repair.stretch import RopeReach, check_alpha
from nrusd.rope.structure import RopeStructure, hanging_point, held_point
from nrusd.vectors import norms


@dataclass(frozen=True)
class UnusedParams:
    """Parameters of adding unused data (3.4.4)."""

    alpha: float = field(default=0.12, metadata={"help": "stretch tolerance of eq. 3.4 for an added location"})  # eq. 3.4, [0.1, 0.15]
    max_distance: float = field(default=0.03, metadata={"help": "metres: farthest an unused location may be from where the trace is expected in a gap frame (its constant-velocity prediction, without one its sample in the neighbouring frame)"})  # eq. 3.9 takes the nearest; bounded so a far ghost is not taken
    max_prediction_error: float = field(default=0.015, metadata={"help": "metres: farthest an unused location may be from the trace's constant-velocity prediction (eq. 3.1, s = 2); inf turns the gate off"})  # an acceleration of 150 m/s^2 at 100 Hz; below the tightest real marker spacing (2.2 cm, DLO1)
    max_rounds: int = field(default=10000, metadata={"help": "most passes over the gap ends"})  # 3.4.4 "until no more unused data is added"
    max_fill_error: float = field(default=0.02, metadata={"help": "metres: inside a gap, farthest an unused location may be from the previous round's fill to be found again there; 0 turns it off"})  # the midpoint fill's mean error on long rope gaps is about 2 cm (tools/bench_gapfill.py)
    min_pass_distance: float = field(default=0.03, metadata={"help": "metres: an unused location this close to a rope trace's sample is a pass (minDist of 3.4.2) where the trace may switch to it"})  # 3.4.2 minDist
    pass_gain: float = field(default=2.0, metadata={"help": "a trace switches at a pass to a continuation through the unused data this many times as long as its own run"})  # a wrong run ends soon; the true marker goes on
    taut_gain: float = field(default=2.0, metadata={"help": "a run that ends with its marker hidden switches at a pass only to a continuation that keeps its rope segments this many times nearer their rest lengths"})  # a hanging rope is taut: the wrong marker's segment sags or strains (dangling-ropes seed 9: 0.52 vs 0.12 mean strain)
    min_jump: float = field(default=0.04, metadata={"help": "metres: a rope trace's sample this far from its constant-velocity prediction is a jump to another marker's run"})  # TrackParams.search_radius: the tracker matches within it of the prediction
    whip_radius: float = field(default=0.08, metadata={"help": "metres: a continuation through the unused data goes on to the only location this near its prediction where none is within max_prediction_error"})  # a whipped ribbon's end accelerates up to 60 mm/frame^2 (ribbon rig)
    min_fill_run: int = field(default=5, metadata={"help": "frames: fewest consecutive gap frames such locations must cover, linked frame to frame within max_distance"})  # 3.4.3: gaps under 5 frames are small
    min_structure_run: int = field(default=20, metadata={"help": "frames: fewest consecutive gap frames a run of unused locations must fit a lost rope trace's segments to be found again there; 0 turns it off"})  # with no fill to go by, only a long run tells a marker from a glint (rig ghosts: geometric, mean 8 frames; 7 % last 20)

    def __post_init__(self) -> None:
        check_alpha(self.alpha)
        require(np.isfinite(self.max_distance) and self.max_distance > 0, ParameterError,
                f"max_distance must be a positive distance in metres, got {self.max_distance!r}")
        require(self.max_prediction_error > 0, ParameterError,
                f"max_prediction_error must be a positive distance in metres (or inf), got {self.max_prediction_error!r}")
        require(isinstance(self.max_rounds, int) and self.max_rounds >= 1, ParameterError,
                f"max_rounds must be a whole number >= 1, got {self.max_rounds!r}")
        require(np.isfinite(self.max_fill_error) and self.max_fill_error >= 0, ParameterError,
                f"max_fill_error must be a distance in metres >= 0, got {self.max_fill_error!r}")
        require(np.isfinite(self.min_pass_distance) and self.min_pass_distance >= 0, ParameterError,
                f"min_pass_distance must be a distance in metres >= 0, got {self.min_pass_distance!r}")
        require(np.isfinite(self.pass_gain) and self.pass_gain >= 1, ParameterError,
                f"pass_gain must be >= 1, got {self.pass_gain!r}")
        require(np.isfinite(self.taut_gain) and self.taut_gain >= 1, ParameterError,
                f"taut_gain must be >= 1, got {self.taut_gain!r}")
        require(np.isfinite(self.min_jump) and self.min_jump > 0, ParameterError,
                f"min_jump must be a positive distance in metres, got {self.min_jump!r}")
        require(np.isfinite(self.whip_radius) and self.whip_radius >= 0, ParameterError,
                f"whip_radius must be a distance in metres >= 0, got {self.whip_radius!r}")
        require(isinstance(self.min_fill_run, int) and self.min_fill_run >= 1, ParameterError,
                f"min_fill_run must be a whole number of frames >= 1, got {self.min_fill_run!r}")
        require(isinstance(self.min_structure_run, int) and self.min_structure_run >= 0, ParameterError,
                f"min_structure_run must be a whole number of frames >= 0, got {self.min_structure_run!r}")


def _gap_ends(present: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames, columns, reference frames) of missing samples next to a present one (both ends of every gap)."""
    left = ~present[1:] & present[:-1]  # missing at f, present at f - 1
    right = ~present[:-1] & present[1:]  # missing at f, present at f + 1
    f_left, c_left = np.nonzero(left)
    f_right, c_right = np.nonzero(right)
    return (np.concatenate([f_left + 1, f_right]), np.concatenate([c_left, c_right]),
            np.concatenate([f_left, f_right + 1]))


def _new_gap_ends(present: np.ndarray, frames: np.ndarray, columns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_gap_ends` that have one of the just-filled samples ``(frames, columns)`` as their reference,
    in the same order (ends whose previous frame is the reference first, each kind by frame, then column)."""
    order = np.lexsort((columns, frames))
    frames, columns = frames[order], columns[order]
    n_frames = present.shape[0]
    ends = []
    for step in (1, -1):  # the next frame (a gap's first sample), then the previous one (its last)
        target = frames + step
        inside = (target >= 0) & (target < n_frames)
        is_end = np.zeros(len(frames), bool)
        is_end[inside] = ~present[target[inside], columns[inside]]
        ends.append((target[is_end], columns[is_end], frames[is_end]))
    return tuple(np.concatenate(parts) for parts in zip(*ends))


def _points_in_frames(offsets: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(slots, points): for every entry of ``frames``, its index and each of the frame's points (CSR ``offsets``)."""
    counts = offsets[frames + 1] - offsets[frames]
    slots = np.repeat(np.arange(len(frames)), counts)
    ranks = np.arange(len(slots)) - np.repeat(np.cumsum(counts) - counts, counts)
    return slots, offsets[frames][slots] + ranks


def _prediction_error(positions: np.ndarray, frames: np.ndarray, columns: np.ndarray, references: np.ndarray,
                      candidates: np.ndarray) -> np.ndarray:
    """(N,) metres from ``candidates (N, 3)`` to the trace's constant-velocity prediction; NaN without one.

    The prediction for gap frame ``f`` from reference ``r`` (``f - 1`` or
    ``f + 1``) is ``2 m_r - m_(2r - f)``, eq. 3.1 with s = 2 run forwards or
    backwards in time; where the trace has no sample at ``2r - f`` there is no
    velocity to go by.
    """
    n_frames = len(positions)
    before = np.clip(2 * references - frames, 0, n_frames - 1)
    predicted = 2.0 * positions[references, columns] - positions[before, columns]  # eq. 3.1, s = 2
    error = norms(candidates - predicted)
    error[np.abs(2 * references - frames - before) > 0] = np.nan
    return error


def _along_fill(positions: np.ndarray, estimate: np.ndarray, locations: np.ndarray, location_frames: np.ndarray,
                pairs: np.ndarray, limit: np.ndarray, params: UnusedParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames, columns, indices into ``locations``): unused locations that carry rope traces through their gaps.

    3.4.4 grows a gap in from its ends, so a marker that was hidden for a
    while and came back elsewhere is lost for the rest of the gap. The
    previous round's fill ``estimate (F, M, 3)`` (3.4.3) says where it is
    when the fill is an interpolation between two rope neighbours present
    in the frame: such a gap sample takes the one location of
    ``locations (P, 3)`` (in frames ``location_frames (P,)``) within
    ``max_fill_error`` of its fill if the location is nearer that fill than
    to any other rope trace's sample or fill in the frame, puts no segment
    over ``limit`` (eq. 3.4), and such locations follow each other, each
    within ``max_distance`` of the last, for at least ``min_fill_run``
    frames. Each location goes to one trace.
    """
    empty = np.zeros(0, dtype=np.int64)
    present = ~np.isnan(positions[..., 0])
    n_present = np.zeros(present.shape, dtype=np.int64)
    for a, b in pairs:
        n_present[:, a] += present[:, b]
        n_present[:, b] += present[:, a]
    # the fill is an interpolation between two found neighbours, not an extrapolation
    frame_index, column = np.nonzero(~present & (n_present == 2) & ~np.isnan(estimate[..., 0]))
    if not len(frame_index) or not len(locations):
        return empty, empty, empty
    radius = params.max_fill_error
    # frames far apart along a fourth axis, so one tree answers every frame's queries
    separation = 10.0 * (radius + params.max_distance) + 1e3
    distance, nearest = cKDTree(np.column_stack([locations, location_frames * separation])).query(
        np.column_stack([estimate[frame_index, column], frame_index * separation]), k=2, distance_upper_bound=radius)
    alone = (distance[:, 0] <= radius) & ~(distance[:, 1] <= radius)  # one location in reach, not two
    frame_index, column, index = frame_index[alone], column[alone], nearest[alone, 0]
    location = locations[index]
    # the location's nearest rope trace in its frame, by sample or fill, must be this one
    on_rope = np.zeros(present.shape[1], dtype=bool)
    on_rope[pairs.ravel()] = True
    where = np.where(present[..., None], positions, estimate)
    owner_frame, owner = np.nonzero(~np.isnan(where[..., 0]) & on_rope[None, :])
    _, nearest_owner = cKDTree(np.column_stack([where[owner_frame, owner], owner_frame * separation])).query(
        np.column_stack([location, frame_index * separation]))
    keep = owner[nearest_owner] == column
    for s, (a, b) in enumerate(pairs):  # eq. 3.4 (corrected) against the two neighbours
        for own, other in ((a, b), (b, a)):
            at = np.nonzero(column == own)[0]
            keep[at[norms(location[at] - positions[frame_index[at], other]) > limit[s]]] = False
    frame_index, column, index, location = frame_index[keep], column[keep], index[keep], location[keep]
    if not len(column):
        return empty, empty, empty
    return _long_runs(frame_index, column, index, location, params.max_distance, params.min_fill_run)


def _long_runs(frame_index: np.ndarray, column: np.ndarray, index: np.ndarray, location: np.ndarray, max_step: float,
               min_run: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The samples ``(frame_index, column)`` taking ``location (N, 3)`` (``index`` into the unused data) that
    follow each other in consecutive frames of one column, each step within ``max_step`` long or of the
    step before or after it (a fast marker's steady motion), for at least ``min_run`` frames; (frames,
    columns, indices), by column and frame."""
    if not len(column):
        return frame_index, column, index
    order = np.lexsort((frame_index, column))
    frame_index, column, index, location = frame_index[order], column[order], index[order], location[order]
    follows = (column[1:] == column[:-1]) & (frame_index[1:] == frame_index[:-1] + 1)
    # a step is also linked where it keeps the velocity of the step before or after it (a fast rope moves
    # more than max_step a frame): eq. 3.1 with s = 2 run forwards or backwards
    change = np.where(follows[1:] & follows[:-1], norms(location[2:] - 2.0 * location[1:-1] + location[:-2]), np.inf)
    kept = np.minimum(np.concatenate([[np.inf], change]), np.concatenate([change, [np.inf]]))
    linked = follows & ((norms(location[1:] - location[:-1]) <= max_step) | (kept <= max_step))
    run = np.cumsum(np.concatenate([[True], ~linked])) - 1
    long_enough = np.bincount(run)[run] >= min_run
    return frame_index[long_enough], column[long_enough], index[long_enough]


# locations looked at beside a found neighbour for a lost trace's gap sample (a shell of eq. 3.4's width)
STRUCTURE_CANDIDATES = 8


def _lost_on_other_ropes(present: np.ndarray, rope_of: np.ndarray, frames: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(N, M) bool: the rope traces missing in ``frames (N,)`` on another rope than ``columns (N,)``'s."""
    return ~present[frames] & (rope_of[None, :] >= 0) & (rope_of[None, :] != rope_of[columns][:, None])


def _beside_anchors(anchors: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(F, M) bool: the samples with a rope neighbour in ``anchors (F, M)`` (segments ``pairs (S, 2)``)."""
    beside = np.zeros_like(anchors)
    for a, b in pairs:
        beside[:, a] |= anchors[:, b]
        beside[:, b] |= anchors[:, a]
    return beside


def _on_shells(positions: np.ndarray, anchors: np.ndarray, frames: np.ndarray, points: np.ndarray, pairs: np.ndarray,
               rest: np.ndarray, alpha: float) -> np.ndarray:
    """(N, M) bool: ``points (N, 3)`` in ``frames (N,)`` would keep every segment to a rope neighbour of trace
    ``m`` in ``anchors (F, M)`` within ``(1 - alpha, 1 + alpha)`` times its rest length, and ``m`` has such a neighbour.

    A rope hanging in motion keeps its chords near their rest length, so
    this shell is where a lost marker is; eq. 3.4 alone bounds it only from
    above.
    """
    own = np.concatenate([pairs[:, 0], pairs[:, 1]])  # (2S,): each segment seen from both of its ends
    other = np.concatenate([pairs[:, 1], pairs[:, 0]])
    length = np.concatenate([rest, rest])
    offset = points[:, None] - positions[frames[:, None], other]  # (N, 2S, 3), NaN where other is missing
    distance = norms(offset)
    known = anchors[frames[:, None], other]
    fit = known & ((1.0 - alpha) * length < distance) & (distance <= (1.0 + alpha) * length)
    ends = np.zeros((len(own), positions.shape[1]))  # (2S, M): which trace each seen segment belongs to
    ends[np.arange(len(own)), own] = 1.0
    n_known, n_fit = known @ ends, fit @ ends
    return (n_known > 0) & (n_fit == n_known)


def _on_structure(positions: np.ndarray, locations: np.ndarray, location_frames: np.ndarray,
                  anchors: _HangingAnchors, params: UnusedParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames, columns, indices into ``locations``): unused locations where a lost rope trace's segments hold.

    A rope trace lost for long has neither a gap end near its marker nor a
    fill between two found neighbours to go by (a rope end, or two lost
    neighbours in a row: dangling-ropes seed 9, where three markers of one
    rope were unused for up to 7 s while in view). Its found neighbours
    still say where it is, measured or found again themselves (anchored on
    measured ones alone, a rope lost from its end up stayed lost:
    dangling-ropes seed 5 over 30 s, an end's neighbour measured in 80 of
    471 frames and found again in 321). A gap sample of ``positions (F, M,
    3)`` takes the one location of ``locations (P, 3)`` (in frames
    ``location_frames (P,)``) on its shell (:func:`_on_shells`) if that
    location is on no other gap sample's shell there, within reach of no
    lost trace of another rope
    (:meth:`~nrusd.repair.stretch.RopeReach.within_reach`) and not beside a
    found rope marker (a pass or a split duplicate), and such locations
    follow each other, each within ``min_jump`` of the last, for at least
    ``min_structure_run`` frames (or each keeping the velocity of the step
    before or after it, :func:`_long_runs`). What follows grows from there like a gap end.
    The fixed points ropes hang from (``anchors``) count as found rope
    markers, and a rope's top is found beside its fixed point whatever is
    lost below the top of another rope lost whole (:meth:`_HangingAnchors.unplaced`).
    """
    empty = np.zeros(0, dtype=np.int64)
    reach = anchors.reach
    pairs, rest = reach.segments
    if params.min_structure_run == 0 or not len(locations) or not len(pairs):
        return empty, empty, empty
    positions = anchors.extended(positions)
    present = ~np.isnan(positions[..., 0])
    asking = ~present & _beside_anchors(present, pairs)  # gap samples beside a found rope neighbour
    asking[:, anchors.n_markers:] = False  # an anchor is where it is, or unseen
    offered = np.nonzero(asking.any(axis=1)[location_frames])[0]
    if not len(offered):
        return empty, empty, empty
    high = (1.0 + params.alpha) * rest
    separation = 10.0 * high.max() + 1e3  # frames far apart along a fourth axis: one tree for every frame
    tree = cKDTree(np.column_stack([locations[offered], location_frames[offered] * separation]))
    near = []  # (frame, column, location) of locations within a segment's limit of a found neighbour
    crowded = np.zeros_like(asking)  # every candidate slot taken: no place to pick a marker from
    for s, (a, b) in enumerate(pairs):
        for own, other in ((a, b), (b, a)):
            frame_index = np.nonzero(asking[:, own] & present[:, other])[0]
            _, nearby = tree.query(np.column_stack([positions[frame_index, other], frame_index * separation]),
                                   k=STRUCTURE_CANDIDATES, distance_upper_bound=high[s])
            crowded[frame_index[nearby[:, -1] < len(offered)], own] = True
            slot, rank = np.nonzero(nearby < len(offered))
            near.append(np.stack([frame_index[slot], np.full(len(slot), own), offered[nearby[slot, rank]]]))
    frame_index, column, index = np.unique(np.concatenate(near, axis=1), axis=1)
    shells = _on_shells(positions, present, frame_index, locations[index], pairs, rest, params.alpha)
    fits = shells[np.arange(len(index)), column] & ~crowded[frame_index, column]
    # on no other gap sample's shell, and the only location on this one's
    rope_of = reach.rope_of
    others = asking[frame_index] & shells
    others[np.arange(len(index)), column] = False
    fits &= ~others.any(axis=1)
    frame_index, column, index = frame_index[fits], column[fits], index[fits]
    sample = frame_index * positions.shape[1] + column
    _, which, count = np.unique(sample, return_inverse=True, return_counts=True)
    alone = count[which.ravel()] == 1
    # nor within reach of a lost trace of another rope: a rope end that fits a neighbouring rope's lost end
    # (but below the top of a rope lost whole nothing is placed yet, and its end, 1.1 m from the point the rope
    # hangs from, would keep every top near it lost; a marker lower down does wait for that rope: dangling-ropes
    # seed 6 over 60 s, a rope's third marker took the next rope's second for 900 frames)
    rival = _lost_on_other_ropes(present, rope_of, frame_index, column)
    rival &= ~(anchors.unplaced(present)[frame_index] & anchors.is_top[column][:, None])
    alone &= ~(rival & reach.within_reach(positions, frame_index, locations[index])).any(axis=1)
    # nor at a pass of a found rope marker, or its split duplicate (dangling-ropes seed 1)
    offset = np.where((rope_of >= 0)[None, :, None], positions[frame_index] - locations[index][:, None], np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a frame with no rope marker found: nothing is near
        near_found = np.nanmin(norms(offset), axis=1)
    alone &= ~(near_found <= params.min_pass_distance)
    frame_index, column, index = frame_index[alone], column[alone], index[alone]
    return _long_runs(frame_index, column, index, locations[index], params.min_jump, params.min_structure_run)


class _HangingAnchors:
    """The points rope ends hang from or are held by, as rope markers, for 3.4.4's structure seeds.

    A rope lost from its anchored end down has no found marker to be found
    again by (dangling-ropes seed 6 over 60 s: two whole ropes lost within
    the first 10 s and unused for the remaining 50 while in view), and a
    wholly lost rope is within reach of every location, so no other rope's
    lost marker is found beside it either. Where the end hangs from a fixed
    point (:func:`nrusd.rope.structure.hanging_point`), that point is the rope's marker 0 and
    the sphere's radius its first rest length; a top is then found beside
    it and the rope grows down from there (dangling-ropes seeds 1-100, 10 s:
    rope recall 0.8724 -> 0.8743, every label the same; seeds 1-8 over 60 s:
    0.542 -> 0.548, accuracy within 0.001 points). A rope end held by a
    marker on no rope (``holders``: a hand, a wand's tip;
    :func:`nrusd.rope.structure.held_point`) has that marker beside it
    likewise, wherever it is seen from the grip on (jump rope rig seeds 1-3,
    10 s: rope recall 0.467 -> 0.69, every label right).
    """

    def __init__(self, positions: np.ndarray, structure: RopeStructure, alpha: float,
                 holders: np.ndarray | None = None):
        self.n_markers = n_markers = positions.shape[1]
        ropes, lengths, paths = [], [], []  # paths (F, 3) of the anchors, columns n_markers + k
        for rope, rest in zip(structure.ropes, structure.rest_lengths):
            if len(rope) > 1:
                hanging = hanging_point(positions[:, rope[0]], float(rest[0]), alpha)
                if hanging is not None:
                    paths.append(np.broadcast_to(hanging[0], positions.shape[::2]))
                    rope, rest = np.concatenate([[n_markers + len(paths) - 1], rope]), np.concatenate([[hanging[1]], rest])
                elif holders is not None and holders.shape[1]:
                    rope, rest = self._held_ends(positions, rope, rest, holders, alpha, paths)
            ropes.append(rope)
            lengths.append(rest)
        self.paths = np.stack(paths, axis=1) if paths else np.zeros((len(positions), 0, 3))
        n_all = n_markers + len(paths)
        self.reach = RopeReach(RopeStructure(ropes=tuple(ropes), rest_lengths=tuple(lengths)), n_all, alpha)
        self.is_top = np.zeros(n_all, dtype=bool)  # (M + A,): the markers beside a fixed or holding point
        self.is_top[[rope[1] for rope in self.reach.ropes if rope[0] >= n_markers]] = True

    def _held_ends(self, positions: np.ndarray, rope: np.ndarray, rest: np.ndarray, holders: np.ndarray, alpha: float,
                   paths: list) -> tuple[np.ndarray, np.ndarray]:
        """``rope``/``rest`` with the markers holding its ends added before and after it (their paths to ``paths``)."""
        for at_start in (True, False):
            end, first_rest = (rope[0], rest[0]) if at_start else (rope[-1], rest[-1])
            held = held_point(positions[:, end], holders, float(first_rest), alpha)
            if held is None:
                continue
            path = holders[:, held.holder].copy()
            path[:held.grip] = np.nan
            paths.append(path)
            column, radius = [self.n_markers + len(paths) - 1], [held.radius]
            rope = np.concatenate([column, rope] if at_start else [rope, column])
            rest = np.concatenate([radius, rest] if at_start else [rest, radius])
        return rope, rest

    def unplaced(self, present: np.ndarray) -> np.ndarray:
        """(F, M + A) bool: the markers below the top of a rope that hangs from (or is held by) a point and is lost
        whole in ``present (F, M + A)``: found again from the top down, they are no top's rival before."""
        unplaced = np.zeros_like(present)
        for rope in self.reach.ropes:
            if rope[0] >= self.n_markers:  # hangs from a fixed point or is held
                markers = rope[rope < self.n_markers]
                unplaced[:, markers[1:]] = ~present[:, markers].any(axis=1)[:, None]
        return unplaced

    def extended(self, positions: np.ndarray) -> np.ndarray:
        """(F, M + A, 3): ``positions (F, M, 3)`` with the A anchors (fixed points everywhere, holders where seen)."""
        return np.concatenate([positions, self.paths], axis=1)


def add_unused(
    traces: LabeledTraces,
    unused: UnlabeledFrames | None,
    structure: RopeStructure,
    params: UnusedParams = UnusedParams(),
    *,
    estimate: np.ndarray | None = None,
    from_structure: bool = True,
    holders: np.ndarray | None = None,
) -> tuple[LabeledTraces, UnlabeledFrames | None]:
    """Fill gap samples from unused provisional locations (3.4.4, eq. 3.9).

    :func:`add_unused_and_held_back` with nothing held back.

    Parameters
    ----------
    traces : LabeledTraces
        ``(F, M, 3)`` metres with NaN gaps.
    unused : UnlabeledFrames or None
        Locations no trace took, over the same ``F`` frames.
    structure : RopeStructure
        For the stretch check; traces on no rope get no check.
    params : UnusedParams
    estimate : (F, M, 3) float, optional
        A fill of the same traces (the previous round's, 3.4.3): unused
        locations along it inside a gap are found again first
        (:func:`_along_fill`) and grow out from there like gap ends.
    from_structure : bool
        Find lost traces again where their rope neighbours put them
        (:func:`_on_structure`, unless ``params.min_structure_run`` is 0).
    holders : (F, A, 3) float, optional
        Markers on no rope that may hold a rope's end (an actor's, tracked
        apart, 3.4.5), besides the traces on no rope in ``traces``.

    Returns
    -------
    (LabeledTraces, UnlabeledFrames or None)
        Traces with recovered samples (``RECOVERED_UNUSED``) and the locations still unused.
    """
    if unused is None or unused.n_points == 0:
        return traces, unused
    traces, unused, _ = add_unused_and_held_back(traces, unused, None, structure, params, estimate=estimate,
                                                 from_structure=from_structure, holders=holders)
    return traces, unused


def add_unused_and_held_back(
    traces: LabeledTraces,
    unused: UnlabeledFrames,
    held_back: UnlabeledFrames | None,
    structure: RopeStructure,
    params: UnusedParams = UnusedParams(),
    *,
    estimate: np.ndarray | None = None,
    from_structure: bool = True,
    holders: np.ndarray | None = None,
) -> tuple[LabeledTraces, UnlabeledFrames, UnlabeledFrames | None]:
    """:func:`add_unused`, with ``held_back`` locations found again only as runs on a lost trace's shell.

    The consensus trackers' disputed locations (:func:`nrusd.track.tracker.agree_sources`)
    are where the trackers contradicted each other, so no gap end grows into
    them by its prediction (eq. 3.9) and no fill finds them: an exchange the
    trackers disagreed on would come back with them. A run of them alone on
    one lost trace's shell for ``params.min_structure_run`` frames
    (:func:`_on_structure`) is evidence of its own, and what grows from there
    is as for any structure seed (dangling-ropes seeds 1-100, 10 s: rope
    recall 0.924 -> 0.937, 89 -> 90 seeds >= 99.9 %, none worse; the worst
    99.717 % and no stretch either way; grown into from gap ends as well,
    recall 0.946 but 80 seeds). Returns the traces, the locations still
    unused and those still held back.
    """
    require(unused.n_frames == traces.n_frames, CaptureContentError,
            f"unused points span {unused.n_frames} frames but the traces {traces.n_frames}")
    held = np.zeros(unused.n_points, dtype=bool)  # (P,) over the merged locations: held back
    if held_back is not None and held_back.n_points:
        held = np.concatenate([held, np.ones(held_back.n_points, dtype=bool)])[unused.merge_order(held_back)]
        unused = unused.merged(held_back)
    positions = traces.positions.copy()
    provenance = traces.provenance.copy()
    reach = RopeReach(structure, traces.n_markers, params.alpha)
    pairs, rest = reach.segments
    available = np.ones(unused.n_points, bool)
    location_frames = unused.frame_of_point()
    limit = (1.0 + params.alpha) * rest

    def take(frames: np.ndarray, columns: np.ndarray, points: np.ndarray) -> None:
        positions[frames, columns] = unused.positions[points]
        provenance[frames, columns] = Provenance.RECOVERED_UNUSED
        available[points] = False

    if estimate is not None and params.max_fill_error > 0 and len(pairs):
        spare = np.nonzero(available & ~held)[0]
        frames, columns, index = _along_fill(positions, estimate, unused.positions[spare], location_frames[spare],
                                             pairs, limit, params)
        take(frames, columns, spare[index])
    present = provenance != Provenance.MISSING
    anchors = None
    if from_structure:
        off_rope = positions[:, structure.rope_of_trace(traces.n_markers) < 0]
        anchors = _HangingAnchors(positions, structure, params.alpha,
                                  off_rope if holders is None else np.concatenate([off_rope, holders], axis=1))
    frames, columns, references = _gap_ends(present)
    while True:
        growable = available & ~held
        _grow_from_ends(positions, provenance, present, growable, unused, frames, columns, references, reach, params)
        available &= growable | held
        if anchors is None:
            break
        # lost traces found again where their found neighbours say, then grown like gap ends, until none is
        spare = np.nonzero(available)[0]
        frames, columns, index = _on_structure(positions, unused.positions[spare], location_frames[spare], anchors,
                                               params)
        if not len(frames):
            break
        take(frames, columns, spare[index])
        present[frames, columns] = True
        frames, columns, references = _new_gap_ends(present, frames, columns)
    return (traces.replace(positions=positions, provenance=provenance), _subset(unused, available & ~held),
            None if held_back is None else _subset(unused, available & held))


def _grow_from_ends(positions: np.ndarray, provenance: np.ndarray, present: np.ndarray, available: np.ndarray,
                    unused: UnlabeledFrames, frames: np.ndarray, columns: np.ndarray, references: np.ndarray,
                    reach: RopeReach, params: UnusedParams) -> None:
    """Eq. 3.9 from the gap ends ``(frames, columns)`` next to ``references``, round after round until nothing
    is added; updates the arrays in place (``available (P,)`` marks the unused locations not yet taken).

    Only the first round looks at every given end. An end that is not
    filled in a round never is later: its candidates only lose locations to
    other ends, its prediction only gains a sample to go by, and a rope
    neighbour once present only vetoes more; so later rounds look only at
    the ends that the samples just added are the reference of.
    """
    offsets = unused.frame_offsets
    measured = provenance == Provenance.MEASURED
    pairs, rest = reach.segments
    rope_of = reach.rope_of
    anchored = _beside_anchors(measured, pairs)
    for _ in range(params.max_rounds):
        slot, point = _points_in_frames(offsets, frames)
        keep = available[point]
        slot, point = slot[keep], point[keep]
        distance = norms(unused.positions[point] - positions[references[slot], columns[slot]])
        error = _prediction_error(positions, frames[slot], columns[slot], references[slot], unused.positions[point])
        # eq. 3.9's distance from where the trace is expected: where its velocity carries it if it has one (a
        # fast marker moves farther than max_distance a frame), else (and with the gate off, as the seed has
        # it) its sample in the neighbouring frame
        by_velocity = ~np.isnan(error) & np.isfinite(params.max_prediction_error)
        near = np.where(by_velocity, error, distance) <= params.max_distance
        near &= ~(error > params.max_prediction_error)  # no velocity to go by: the candidate passes
        slot, point, distance, error, known = slot[near], point[near], distance[near], error[near], by_velocity[near]
        # an end with a velocity to go by takes no candidate but the one it predicts best (with the gate on)
        best = np.full(len(frames), np.inf)
        np.minimum.at(best, slot[known], error[known])
        keep = ~known | (error <= best[slot])
        # nor a location on a lost trace of another rope's shell and off its own: at a pass of two ropes'
        # markers, with its own hidden, an end took the other's and followed it (dangling-ropes seeds 5, 52).
        # An end with no measured rope neighbour has no shell to be off (dangling-ropes seed 74: a rope's end,
        # its neighbour lost, could not take its own marker back beside another rope's lost one)
        frame_index, column = frames[slot], columns[slot]
        rival = _lost_on_other_ropes(present, rope_of, frame_index, column)
        asked = np.nonzero(keep & rival.any(axis=1) & anchored[frame_index, column])[0]
        shells = _on_shells(positions, measured, frame_index[asked], unused.positions[point[asked]], pairs, rest,
                            params.alpha)
        keep[asked] &= ~((rival[asked] & shells).any(axis=1) & ~shells[np.arange(len(asked)), column[asked]])
        slot, point, distance = slot[keep], point[keep], distance[keep]
        added_frames, added_columns = [], []
        for index in np.argsort(distance, kind="stable").tolist():  # eq. 3.9: nearest pairs first, each used once
            frame, column, p = int(frames[slot[index]]), int(columns[slot[index]]), int(point[index])
            if not available[p] or present[frame, column]:
                continue
            if reach.fits(positions, frame, column, unused.positions[p]):
                positions[frame, column] = unused.positions[p]
                provenance[frame, column] = Provenance.RECOVERED_UNUSED
                present[frame, column] = True
                available[p] = False
                added_frames.append(frame)
                added_columns.append(column)
        if not added_frames:
            break
        frames, columns, references = _new_gap_ends(present, np.array(added_frames), np.array(added_columns))


def _by_frame(frames: np.ndarray, positions: np.ndarray, n_frames: int, meta: CaptureMeta) -> UnlabeledFrames:
    """Locations ``positions (N, 3)`` in frames ``frames (N,)`` as unused data, frame by frame (stable)."""
    order = np.argsort(frames, kind="stable")
    counts = np.bincount(frames, minlength=n_frames)
    return UnlabeledFrames(positions[order], np.concatenate([[0], np.cumsum(counts)]), meta)


def _subset(unused: UnlabeledFrames, keep: np.ndarray) -> UnlabeledFrames:
    """The locations of ``unused`` where ``keep (P,)`` is True."""
    frame_of = unused.frame_of_point()[keep]
    return UnlabeledFrames(
        positions=unused.positions[keep],
        frame_offsets=np.concatenate([[0], np.cumsum(np.bincount(frame_of, minlength=unused.n_frames))]),
        meta=unused.meta,
        labels=None if unused.labels is None else unused.labels[keep],
    )


class Switched(NamedTuple):
    """Result of :func:`switch_at_passes` and :func:`switch_at_jumps`."""

    traces: LabeledTraces  # new samples RECOVERED_UNUSED
    unused: UnlabeledFrames | None  # the locations still unused, with the samples the traces gave up
    held_back: UnlabeledFrames | None  # the held-back locations not taken
    given_up: np.ndarray  # (F, M) bool: where the given-up samples were


# frames a continuation at a pass may go on across, the marker hidden (dangling-ropes seed 61: a way whipped onto
# the next rope's end while its own was hidden for 2 frames, 99.85 -> 99.99 %); 3.4.3's small gaps are under 5
# frames, but a constant-velocity way over more drifts beyond max_prediction_error where ropes swing. Not for
# the ways of switch_at_jumps: a way across hidden frames outlasted a found-again run on the rope's next marker
# (dangling-ropes seed 9: 99.78 -> 98.00 %)
CONTINUATION_HIDDEN = 2


class _Switcher:
    """Rope traces and the unused data they may switch to, with their eq. 3.4 and eq. 3.1 checks (3.4.2 with 3.4.4).

    ``unused`` here holds the unused and the held-back locations together, frame by frame;
    ``is_held (P,)`` tells them apart.
    """

    def __init__(self, traces: LabeledTraces, unused: UnlabeledFrames, held_back: UnlabeledFrames | None,
                 structure: RopeStructure, params: UnusedParams):
        held_back = held_back if held_back is not None else _subset(unused, np.zeros(unused.n_points, dtype=bool))
        self.is_held = np.concatenate([np.zeros(unused.n_points, bool),
                                       np.ones(held_back.n_points, bool)])[unused.merge_order(held_back)]
        self.traces, self.unused, self.params = traces, unused.merged(held_back), params
        self.positions = traces.positions.copy()
        self.provenance = traces.provenance.copy()
        self.present = self.provenance != Provenance.MISSING
        self.given_up = np.zeros(traces.provenance.shape, dtype=bool)
        self.given_up_frames: list[np.ndarray] = []  # frames and locations of the samples given up, in order
        self.given_up_positions: list[np.ndarray] = []
        self.available = np.ones(self.unused.n_points, dtype=bool)
        self.on_rope = structure.rope_of_trace(traces.n_markers) >= 0
        self.reach = RopeReach(structure, traces.n_markers, params.alpha)

    def fits(self, frame: int, col: int, point: np.ndarray) -> bool:
        return self.reach.fits(self.positions, frame, col, point)

    def locations(self, frame: int) -> range:
        """Indices of the unused locations in ``frame``."""
        return range(self.unused.frame_offsets[frame], self.unused.frame_offsets[frame + 1])

    def predicted(self, frame: int, col: int) -> np.ndarray:
        """(3,) where ``col``'s samples at ``frame - 2`` and ``frame - 1`` carry it (eq. 3.1, s = 2)."""
        return 2.0 * self.positions[frame - 1, col] - self.positions[frame - 2, col]

    def carried(self, frame: int, col: int, within: int = 4, since: int | None = None) -> np.ndarray:
        """(3,) where the last two samples of ``col`` before ``since`` (default ``frame``), both at most
        ``within`` frames before it (3.4.3's small gaps), carry it at ``frame`` at constant velocity
        (eq. 3.1, s = 2); NaN without two."""
        since = frame if since is None else since
        back = np.nonzero(self.present[max(since - within, 0):since, col])[0] + max(since - within, 0)
        if len(back) < 2:
            return np.full(3, np.nan)
        a, b = back[-1], back[-2]
        return self.positions[a, col] + (frame - a) / (a - b) * (self.positions[a, col] - self.positions[b, col])

    def continuation(self, frame: int, col: int, first: int, reach: float | None = None,
                     since: int | None = None, across_hidden: int = 0) -> list[int]:
        """Unused locations that carry ``col`` on from ``frame``, starting with ``first``; -1 where it is hidden.

        Frame after frame, the location nearest the constant-velocity
        prediction (eq. 3.1, s = 2) within ``max_prediction_error`` and
        ``reach`` (default ``max_distance``, eq. 3.9) of the last one; or
        else, the marker hidden for up to ``across_hidden`` frames, such a location
        after them (prediction and reach carried over the hidden frames); or
        else the only location within ``whip_radius`` of the prediction.
        Each puts no segment over the limit (eq. 3.4). The way starts from
        the samples before ``since`` (default ``frame``; see :meth:`carried`).
        """
        params, locations = self.params, self.unused.positions
        reach = params.max_distance if reach is None else reach
        since = frame if since is None else since
        chain, point = [first], locations[first]
        velocity = point - self.carried(frame - 1, col, since=since)  # per frame
        g, n_frames = frame + 1, self.traces.n_frames
        while g < n_frames:
            lead, best = 1, self._on_way(g, col, point + velocity, point, reach)
            while best < 0 and lead <= across_hidden and g + lead < n_frames:
                lead += 1  # hidden at g .. g + lead - 2
                best = self._on_way(g + lead - 1, col, point + lead * velocity, point, lead * reach)
            if best < 0:  # a whip: the velocity changes faster than the gate, but only one location is near
                lead = 1
                near = [p for p in self.locations(g) if np.linalg.norm(locations[p] - point - velocity) <= params.whip_radius]
                if len(near) == 1 and self.available[near[0]] and self.fits(g, col, locations[near[0]]):
                    best = near[0]
            if best < 0:
                break
            chain += [-1] * (lead - 1) + [best]
            velocity = (locations[best] - point) / lead
            point = locations[best]
            g += lead
        return chain

    def _on_way(self, g: int, col: int, predicted: np.ndarray, previous: np.ndarray, reach: float) -> int:
        """The available location in frame ``g`` nearest ``predicted`` within ``max_prediction_error``, within
        ``reach`` of ``previous`` and fitting the rope (eq. 3.4); -1 if none."""
        locations = self.unused.positions
        best, best_error = -1, self.params.max_prediction_error
        for p in self.locations(g):
            error = np.linalg.norm(locations[p] - predicted)
            if (self.available[p] and error <= best_error and np.linalg.norm(locations[p] - previous) <= reach
                    and self.fits(g, col, locations[p])):
                best, best_error = p, error
        return best

    def way_back(self, frame: int, col: int) -> tuple[list[int], bool]:
        """Unused locations that carry ``col``'s samples at ``frame`` and ``frame + 1`` back in time from ``frame - 1``
        (eq. 3.1, s = 2, run backwards; each location as :meth:`_on_way` takes it), latest first; and whether,
        where the way ends, it carries on to ``col``'s own sample there within ``max_prediction_error``."""
        locations = self.unused.positions
        point = self.positions[frame, col]
        velocity = point - self.positions[frame + 1, col]  # per frame, backwards
        chain, g = [], frame - 1
        while g >= 0:
            best = self._on_way(g, col, point + velocity, point, self.params.max_distance)
            if best < 0:
                break
            chain.append(best)
            velocity, point = locations[best] - point, locations[best]
            g -= 1
        miss = np.linalg.norm(self.positions[g, col] - point - velocity) if g >= 0 else np.nan
        return chain, bool(miss <= self.params.max_prediction_error)  # False for NaN: no sample to rejoin

    def longest_continuation(self, frame: int, col: int, radius: float, reach: float | None = None,
                             hidden: int = 0, across_hidden: int = 0) -> tuple[int, list[int]]:
        """The longest :meth:`continuation` (``across_hidden`` passed on) of ``col``'s samples before ``frame``
        from a location within ``radius`` of where they carry it that fits the rope, starting at ``frame`` or
        up to ``hidden`` frames later (the marker hidden meanwhile): (its first frame, its locations)."""
        start, best = frame, []
        for g in range(frame, min(frame + hidden + 1, self.traces.n_frames)):
            locations = np.asarray(self.locations(g), dtype=np.int64)
            predicted = self.carried(g, col, since=frame)
            near = self.available[locations] & (norms(self.unused.positions[locations] - predicted) <= radius)
            for p in locations[near].tolist():
                if self.fits(g, col, self.unused.positions[p]):
                    chain = self.continuation(g, col, p, reach, since=frame, across_hidden=across_hidden)
                    if len(chain) > len(best):
                        start, best = g, chain
        return start, best

    def switch(self, col: int, give_up: np.ndarray, rows: np.ndarray, chain: list[int]) -> None:
        """``col`` gives up its samples in frames ``give_up`` and takes the unused locations ``chain`` in frames ``rows``.

        The chain stops short of a sample of ``col`` that it does not give up.
        """
        chain = np.asarray(chain, dtype=np.int64)
        free = ~self.present[rows, col] | np.isin(rows, give_up)
        if not free.all():
            rows, chain = rows[:np.argmin(free)], chain[:np.argmin(free)]
        rows, chain = rows[chain >= 0], chain[chain >= 0]  # the marker hidden: a gap
        give_up = give_up[self.present[give_up, col]]
        self.given_up[give_up, col] = True
        self.given_up_frames.append(give_up)
        self.given_up_positions.append(self.positions[give_up, col])
        self.positions[give_up, col] = np.nan
        self.provenance[give_up, col] = Provenance.MISSING
        self.present[give_up, col] = False
        self.positions[rows, col] = self.unused.positions[chain]
        self.provenance[rows, col] = Provenance.RECOVERED_UNUSED
        self.present[rows, col] = True
        self.available[chain] = False

    def exchange(self, a: int, b: int, rows: np.ndarray) -> None:
        """Traces ``a`` and ``b`` exchange their samples in frames ``rows`` (3.4.2's swap)."""
        for values in (self.positions, self.provenance, self.present):
            values[rows, a], values[rows, b] = values[rows, b].copy(), values[rows, a].copy()

    def result(self, held_back: UnlabeledFrames | None) -> Switched:
        """The traces, the unused locations not taken with the samples given up, the held-back ones not taken
        (None if ``held_back`` is), and the given-up mask."""
        left = _subset(self.unused, self.available & ~self.is_held)
        held_left = None if held_back is None else _subset(self.unused, self.available & self.is_held)
        if self.given_up_frames:
            left = left.merged(_by_frame(np.concatenate(self.given_up_frames), np.concatenate(self.given_up_positions),
                                         self.unused.n_frames, self.unused.meta))
        return Switched(self.traces.replace(positions=self.positions, provenance=self.provenance), left, held_left,
                        self.given_up)


def _switcher(traces: LabeledTraces, unused: UnlabeledFrames | None, held_back: UnlabeledFrames | None,
              structure: RopeStructure, params: UnusedParams) -> _Switcher | None:
    """A :class:`_Switcher`, or None where there is nothing to switch to or no rope segment to check."""
    n_locations = (0 if unused is None else unused.n_points) + (0 if held_back is None else held_back.n_points)
    if unused is None or n_locations == 0 or not len(structure.segments()[0]):
        return None
    return _Switcher(traces, unused, held_back, structure, params)


def _mean_to_end(values: np.ndarray) -> np.ndarray:
    """(N,): the mean of ``values (N,)`` from each index to the end, skipping NaN (NaN where all are)."""
    seen = ~np.isnan(values)
    total, count = np.cumsum(np.where(seen, values, 0.0)[::-1])[::-1], np.cumsum(seen[::-1])[::-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / count


def _keeps_rope_tauter(switcher: _Switcher, col: int, frame: int, end: int, chain: list[int]) -> bool:
    """Whether the way ``chain`` from ``frame`` keeps ``col``'s rope segments ``taut_gain`` times nearer their rest
    lengths than its run does up to ``end`` (mean :meth:`RopeReach.strain` over the frames each is seen)."""
    rows = np.arange(frame, end)
    way = np.asarray(chain[: end - frame])
    seen = way >= 0  # -1: hidden
    reach, positions = switcher.reach, switcher.positions
    run = reach.strain(positions, rows, col, positions[rows, col])
    other = reach.strain(positions, rows[seen], col, switcher.unused.positions[way[seen]])
    run, other = run[~np.isnan(run)], other[~np.isnan(other)]
    return len(run) > 0 and len(other) > 0 and switcher.params.taut_gain * other.mean() < run.mean()


def _switch_to_unused_at_pass(switcher: _Switcher, tree: cKDTree, separation: float, col: int, frames: np.ndarray,
                              end: int, stop: int | None = None, tauter: bool = False) -> bool:
    """:func:`switch_at_passes` through an unused location that the run of ``col`` up to ``end`` passed in ``frames``.

    With ``stop``, the run is out of its rope's reach at ``end`` and goes on to
    ``stop``: a continuation that carries on ``min_fill_run`` frames past
    ``end`` (fitting the rope there, where the run did not) replaces it up to ``stop``.
    With ``tauter``, the continuation must also :func:`_keeps_rope_tauter`.
    """
    params, positions = switcher.params, switcher.positions
    frames = frames[(frames >= 2) & switcher.present[frames, col]]
    if not len(frames):
        return False
    passes = tree.query_ball_point(np.column_stack([positions[frames, col], frames * separation]),
                                   params.min_pass_distance)
    for frame, near in zip(frames.tolist(), passes):
        predicted = switcher.predicted(frame, col)
        for first in near:
            point = switcher.unused.positions[first]
            if not (switcher.available[first] and np.linalg.norm(point - predicted) <= params.max_prediction_error
                    and switcher.fits(frame, col, point)):
                continue
            chain = switcher.continuation(frame, col, first, across_hidden=CONTINUATION_HIDDEN)
            outlasts = len(chain) >= end - frame + params.min_fill_run
            outlasts = outlasts and (not tauter or _keeps_rope_tauter(switcher, col, frame, end, chain))
            if outlasts and (stop is not None or len(chain) >= params.pass_gain * (end - frame)):
                switcher.switch(col, np.arange(frame, end if stop is None else stop),
                                np.arange(frame, frame + len(chain)), chain)
                return True
    return False


def _exchange_at_pass(switcher: _Switcher, col: int, start: int, end: int) -> bool:
    """:func:`switch_at_passes` by exchanging with another rope trace that the run of ``col`` passed."""
    params, positions, present = switcher.params, switcher.positions, switcher.present
    n_frames = len(positions)
    passes = []  # (distance, frame, other trace): each trace's velocity carries it to the other's sample
    for frame in range(max(start, 2), end):
        others = np.nonzero(present[frame] & switcher.on_rope)[0]
        distance = norms(positions[frame, others] - positions[frame, col])
        for other, d in zip(others.tolist(), distance.tolist()):
            if (other != col and d <= params.min_pass_distance
                    and np.linalg.norm(positions[frame, other] - switcher.predicted(frame, col)) <= params.min_jump
                    and np.linalg.norm(positions[frame, col] - switcher.carried(frame, other)) <= params.min_jump):
                passes.append((d, frame, other))
    # the exchange runs to where col is found again: a trace found again is anchored by its rope (3.4.5)
    found_again = end + int(np.argmax(present[end:, col])) if present[end:, col].any() else n_frames
    for _, frame, other in sorted(passes):  # the closest pass first: where the two crossed
        rows = np.arange(frame, found_again)
        switcher.exchange(col, other, rows)
        chain = []
        if (all(switcher.fits(g, col, positions[g, col]) for g in rows if present[g, col])
                and all(switcher.fits(g, other, positions[g, other]) for g in range(frame, end))):
            chain = switcher.longest_continuation(end, other, params.max_prediction_error,
                                                  across_hidden=CONTINUATION_HIDDEN)[1]
        if len(chain) >= params.min_fill_run and len(chain) >= (params.pass_gain - 1) * (end - frame):
            switcher.switch(other, np.zeros(0, dtype=np.int64), np.arange(end, end + len(chain)), chain)
            return True
        switcher.exchange(col, other, rows)  # undone
    return False


def _runs_across_small_gaps(present: np.ndarray, small_gap: int = 4) -> list[tuple[int, int]]:
    """(start, stop) of the runs of ``present (F,)``, joined across gaps of up to ``small_gap`` frames (3.4.3's small gaps)."""
    frames = np.nonzero(present)[0]
    if not len(frames):
        return []
    breaks = np.nonzero(np.diff(frames) > small_gap + 1)[0]
    return list(zip(frames[np.concatenate([[0], breaks + 1])].tolist(), (frames[np.concatenate([breaks, [-1]])] + 1).tolist()))


def switch_at_passes(
    traces: LabeledTraces,
    unused: UnlabeledFrames | None,
    structure: RopeStructure,
    params: UnusedParams = UnusedParams(),
    *,
    held_back: UnlabeledFrames | None = None,
) -> Switched:
    """Let a rope trace follow the marker it passed, where that carries it much further (3.4.2 with 3.4.4).

    Where two markers pass close, a tracker can go on with the wrong one:
    a rope end follows another rope's end whose own trace was lost, no
    segment stretches, and its own marker's locations are left unused. It
    shows afterwards: the wrong run ends soon (the other marker moves away,
    eq. 3.4 refuses it) and the trace is lost, while its marker goes on in
    the unused data. Such a run, ending at ``end`` where the marker is still
    in view but would stretch the rope, is undone at a pass:

    - at a frame ``f`` where an unused location lies within
      ``min_pass_distance`` of the trace's sample, the trace's continuation
      through the unused data from that location
      (:meth:`_Switcher.continuation`, across up to ``CONTINUATION_HIDDEN``
      frames its marker is hidden) replaces its run from ``f`` if it
      lasts at least ``pass_gain`` times as long and ``min_fill_run``
      frames longer;
    - else, at the frame ``f`` where another rope trace's sample lies
      closest, within that distance, and each trace's velocity carries it
      to within ``min_jump`` of the other's sample (the other's last two
      samples may lie up to 4 frames back), the two exchange their samples from ``f`` up to where the
      trace is found again (3.4.2's swap), if every exchanged sample fits
      its new rope (eq. 3.4) and the other trace then goes on from ``end``
      through the unused data (across hidden frames likewise) for
      ``min_fill_run`` frames, and ``pass_gain - 1`` times the exchanged run. Where the two ropes touch, no segment
      stretches and 3.4.2's stretch test sees no swap (dangling-ropes seeds
      20 and 55: 98.51 and 99.69 -> 100 %).

    A run that ends where its marker is hidden (no location at ``end``
    within the gates of :meth:`_Switcher.continuation`) proves nothing by
    its end, but its rope may: at a pass from which the run strains its
    rope by more than ``alpha`` on average (:meth:`RopeReach.strain`, as
    the call finds the samples), a continuation as above replaces it only
    if it also keeps the trace's segments ``taut_gain`` times nearer their
    rest lengths than the run did from there. A hanging rope is taut, and
    another rope's marker seldom keeps a segment's length as the trace's
    own does (dangling-ropes seed 9: a rope end on the next rope's end for
    31 frames, mean strain 0.52 against its own marker's 0.12; 99.78 ->
    99.92 %; without the strain test, at least six other seeds lost up to
    0.34 points).

    A run that goes on, but leaves its rope's reach where the markers
    between are missing (:meth:`RopeReach.out_of_reach`), is refuted there
    too: at a pass before that frame, a continuation through the unused data
    that carries on ``min_fill_run`` frames past it -- fitting the rope
    where the run did not -- replaces the run up to its end (runs joined
    across gaps of up to 4 frames). Its run need not end: the wrong marker
    may stay in view (dangling-ropes seed 74: a rope end on the next rope's
    marker for 263 frames, its own marker unused; 98.42 -> 99.83 %, 27 -> 0
    stretched segment-frames).

    ``held_back`` locations (the consensus trackers' disputed ones, which
    3.4.4 does not add back) may carry a trace on too: a continuation is
    checked by velocity frame after frame, not guessed by nearest neighbour
    as the trackers did (dangling-ropes seed 90).

    Returns
    -------
    Switched
        The traces (new samples ``RECOVERED_UNUSED``), the locations still
        unused with the samples the traces gave up (unused data again), the
        held-back locations not taken, and where the given-up samples were.
    """
    switcher = _switcher(traces, unused, held_back, structure, params)
    if switcher is None:
        return Switched(traces, unused, held_back, np.zeros(traces.provenance.shape, dtype=bool))
    positions, present = switcher.positions, switcher.present
    separation = 10.0 * params.max_distance + 1e3
    locations = switcher.unused
    tree = cKDTree(np.column_stack([locations.positions, locations.frame_of_point() * separation]))

    def going_on(end: int, col: int) -> np.ndarray:
        """(N, 3): the locations at ``end`` where the run of ``col`` that stops there would go on."""
        points = locations.frame(end)
        return points[(norms(points - switcher.predicted(end, col)) <= params.max_prediction_error)
                      & (norms(points - positions[end - 1, col]) <= params.max_distance)]

    # every rope sample's strain as the call finds it, to tell where a run that ends hidden may have strayed
    strain = switcher.reach.strains(positions)
    # runs of three or more samples that stop before the session does, at frame `end`
    end_frame, end_column = np.nonzero(present[2:-1] & present[1:-2] & present[:-3] & ~present[3:]
                                       & switcher.on_rope[None, :])
    for end, col in zip((end_frame + 3).tolist(), end_column.tolist()):
        if present[end, col] or not present[end - 1, col]:
            continue  # changed by an exchange
        start = end - int(np.argmin(present[end - 1::-1, col])) if not present[:end, col].all() else 0
        run, there = np.arange(start, end), going_on(end, col)
        if len(there) and not any(switcher.fits(end, col, point) for point in there):  # refuted: it would stretch
            if not _switch_to_unused_at_pass(switcher, tree, separation, col, run, end):
                _exchange_at_pass(switcher, col, start, end)
        elif not len(there):  # hidden: passes from which the run strains its rope by more than alpha on average
            straining = run[_mean_to_end(strain[run, col]) > params.alpha]
            _switch_to_unused_at_pass(switcher, tree, separation, col, straining, end, tauter=True)
    out_of_reach = switcher.reach.out_of_reach(positions) & switcher.on_rope[None, :]
    for col in np.nonzero(out_of_reach.any(axis=0))[0].tolist():
        for start, stop in _runs_across_small_gaps(present[:, col]):
            refuted_at = start + np.nonzero(out_of_reach[start:stop, col])[0]
            if len(refuted_at) and not switcher.reach.fits(positions, refuted_at[0], col, positions[refuted_at[0], col]):
                _switch_to_unused_at_pass(switcher, tree, separation, col, np.arange(start, refuted_at[0]),
                                          int(refuted_at[0]), stop)
    return switcher.result(held_back)


# frames a marker may stay hidden after its trace was found again on another marker near its way (dangling-ropes
# seed 90: 5); a constant-velocity path over the gap and these frames holds within max_prediction_error
FOUND_AGAIN_HIDDEN = 6


def switch_at_jumps(
    traces: LabeledTraces,
    unused: UnlabeledFrames | None,
    structure: RopeStructure,
    params: UnusedParams = UnusedParams(),
    *,
    held_back: UnlabeledFrames | None = None,
) -> Switched:
    """Split a rope trace where it jumps from one marker to another, where its marker goes on in the unused data.

    A marker does not jump: a sample more than ``min_jump`` from the
    trace's constant-velocity prediction (eq. 3.1, s = 2; the tracker
    matches within ``TrackParams.search_radius`` of it) starts another
    marker's run. It arises where 3.4.4 grows a gap from both ends and the
    two growths meet on different markers, or where a lost trace is found
    again on the marker two along as a ribbon folds. A trace's identity
    comes from the stationary prefix and flows forward in time, so the run
    after the jump is the suspect: if the run before it goes on through
    the unused data (:meth:`_Switcher.continuation`, from a location within
    ``whip_radius`` of the prediction and unbounded by ``max_distance``: the
    velocity is known) for ``min_fill_run`` frames, the trace gives up the
    run after the jump, up to a gap or the next jump, and takes that
    continuation. A run before the jump that does not go on proves nothing:
    the trace's marker may just be hidden (dangling-ropes seed 58: taking
    the later run's way back through the unused data instead gave up 21
    right samples). But where the later run's way back through the unused
    data (:meth:`_Switcher.way_back`, ``min_fill_run`` frames or more)
    carries on to the trace's own sample before it, the run before the jump
    is the stray one: the trace followed another marker from a pass, its
    own marker went on unused, and the two growths of 3.4.4 across a gap
    met on different markers. The trace gives up the run before the jump
    back to where the way rejoins it and takes the way (dangling-ropes
    seeds 31 and 100: a trace on the next rope's end for 40 frames from a
    pass 1.2 cm off both markers; 99.97 and 99.80 -> 100 %).

    A trace found again after a small gap on a sample near its way (within
    ``min_jump``) may still be on another marker: where a continuation from
    the samples before the gap (starting up to ``FOUND_AGAIN_HIDDEN`` frames
    later, each location within ``max_prediction_error`` of the way) leaves
    the found-again run's sample off that way and lasts at least as long as
    the run, the trace gives up the run and takes the continuation
    (dangling-ropes seed 90: a rope end found again 1.2 cm from its
    prediction on the next rope's end, its own marker back 5 frames later
    on its way; 99.57 -> 100 %).

    Returns
    -------
    Switched
        As :func:`switch_at_passes`; ``held_back`` likewise.
    """
    switcher = _switcher(traces, unused, held_back, structure, params)
    if switcher is None:
        return Switched(traces, unused, held_back, np.zeros(traces.provenance.shape, dtype=bool))
    positions, present = switcher.positions, switcher.present
    # samples f - 2 .. f + 1 present, and the one at f far from where f - 2 and f - 1 carry the trace
    inside = present[:-3] & present[1:-2] & present[2:-1] & present[3:] & switcher.on_rope[None, :]
    jump_frame, jump_column = np.nonzero(inside)
    jump_frame = jump_frame + 2
    miss = norms(positions[jump_frame, jump_column] - 2.0 * positions[jump_frame - 1, jump_column]
                 + positions[jump_frame - 2, jump_column])
    jumps = [(frame, col, True) for frame, col in zip(jump_frame[miss > params.min_jump].tolist(),
                                                       jump_column[miss > params.min_jump].tolist())]
    # a trace found again after a small gap near where its last two samples carry it: a run to hold against
    # the unused data on that way (found again farther off, it is the tracker's call: treating it as a jump
    # cost dangling-ropes seeds 13, 26, 35, 57 and 95 up to 0.35 points)
    found_frame, found_column = np.nonzero(~present[1:-2] & present[2:-1] & present[3:] & switcher.on_rope[None, :])
    for frame, col in zip((found_frame + 2).tolist(), found_column.tolist()):
        if np.linalg.norm(positions[frame, col] - switcher.carried(frame, col)) <= params.min_jump:  # False for NaN
            jumps.append((frame, col, False))
    jumps.sort()
    is_jump = np.zeros(present.shape, dtype=bool)
    for frame, col, jumped in jumps:
        is_jump[frame, col] = jumped
    for frame, col, jumped in jumps:
        if not present[frame, col]:
            continue  # given up at an earlier jump
        # the run after the jump, up to a gap or the next jump
        later = present[frame:, col] & ~is_jump[frame:, col]
        later[0] = True
        length = int(np.argmin(later)) if not later.all() else len(later)
        if jumped:
            start, chain = switcher.longest_continuation(frame, col, params.whip_radius, reach=np.inf)
        else:  # the way on stays within the prediction gate where the run leaves it, and outlasts the run
            start, chain = switcher.longest_continuation(frame, col, params.max_prediction_error, reach=np.inf,
                                                         hidden=FOUND_AGAIN_HIDDEN)
            off_way = np.linalg.norm(positions[start, col] - switcher.carried(start, col, since=frame))
            if not (present[start, col] and off_way > params.max_prediction_error) or len(chain) < length:
                continue
        if len(chain) >= params.min_fill_run:
            switcher.switch(col, frame + np.arange(length), start + np.arange(len(chain)), chain)
        elif jumped and present[frame + 1, col]:  # the run before the jump goes nowhere: was it the stray one?
            back, rejoins = switcher.way_back(frame, col)
            if rejoins and len(back) >= params.min_fill_run:
                rows = np.arange(frame - len(back), frame)
                switcher.switch(col, rows, rows, back[::-1])
    return switcher.result(held_back)


def hand_over_bridging_runs(
    traces: LabeledTraces,
    structure: RopeStructure,
    params: UnusedParams = UnusedParams(),
) -> tuple[LabeledTraces, int]:
    """Give a rope trace's gap the other trace's run that carries it on, where that run is not the other's own way.

    Where two ropes touch, a trace can jump onto another rope's marker
    whose own trace lost it, and no segment stretches (3.4.2 sees nothing).
    Once 3.4.4 finds that marker again beside the run, it shows:

    - the trace of the marker has a gap whose two sides carry it (eq. 3.1,
      s = 2, forward from before the gap and backward from after it) to
      within ``max_prediction_error`` of the run's first and last samples,
      while the run's trace enters and leaves it by a jump (more than
      ``min_jump`` off its own prediction) or a gap, and the run is present
      over the whole gap (dangling-ropes seed 42);
    - or one side of the gap carries the trace to within
      ``max_prediction_error`` of the run's sample next to it, the run
      (:func:`_runs_between_jumps`) leaves its trace there by a jump or a gap
      and starts or ends inside the gap, and it fits the gap's rope
      (:meth:`RopeReach.within_reach`) throughout: the marker was lost
      earlier than the run, its trace found again where the run leaves off
      (3-rope dangling-ropes seed 7: a rope end on the next rope's end for
      46 frames, whose trace resumes on it the next frame).

    The run moves to the gap (``Provenance.SWAPPED``) and its trace gets
    a gap for 3.4.3 and 3.4.4.

    Returns
    -------
    (LabeledTraces, int)
        The traces and the number of runs moved.
    """
    positions, provenance = traces.positions.copy(), traces.provenance.copy()
    present = provenance != Provenance.MISSING
    n_frames = traces.n_frames
    columns = np.concatenate(structure.ropes) if structure.ropes else np.zeros(0, dtype=np.int64)
    reach = RopeReach(structure, traces.n_markers, params.alpha)

    def carried_to(col: int, frame: int, step: int) -> np.ndarray | None:
        """(3,) where ``col``'s two samples on the side ``-step`` of ``frame`` carry it there; None without them."""
        one, two = frame - step, frame - 2 * step
        if not (0 <= two < n_frames and present[one, col] and present[two, col]):
            return None
        return 2.0 * positions[one, col] - positions[two, col]

    def enters_by_jump(col: int, frame: int, step: int) -> bool:
        """Whether ``col`` reaches its sample at ``frame`` from the side ``-step`` by a gap or a jump."""
        carried = carried_to(col, frame, step)
        return carried is None or bool(np.linalg.norm(positions[frame, col] - carried) > params.min_jump)

    def move(rows: slice, col: int, other: int) -> None:
        codes = provenance[rows, other]
        positions[rows, col] = positions[rows, other]
        provenance[rows, col] = np.where(codes == Provenance.MEASURED, Provenance.SWAPPED, codes)
        positions[rows, other], provenance[rows, other] = np.nan, Provenance.MISSING
        present[rows, col], present[rows, other] = True, False

    def bridging(col: int, start: int, stop: int) -> int:
        """A rope trace whose run over the whole gap ``start..stop`` of ``col`` both sides carry on; -1 if none."""
        forward, backward = carried_to(col, start, 1), carried_to(col, stop - 1, -1)
        if forward is None or backward is None:
            return -1
        others = columns[present[start:stop, columns].all(axis=0) & (columns != col)]
        carried = ((norms(positions[start, others] - forward) <= params.max_prediction_error)
                   & (norms(positions[stop - 1, others] - backward) <= params.max_prediction_error))
        for other in others[carried].tolist():
            if enters_by_jump(other, start, 1) and enters_by_jump(other, stop - 1, -1):
                return other
        return -1

    def carrying_on(col: int, start: int, stop: int) -> tuple[int, slice] | None:
        """A rope trace's run inside the gap ``start..stop`` of ``col`` that one side carries on, and its frames."""
        for side, step in ((start, 1), (stop - 1, -1)):
            carried = carried_to(col, side, step)
            if carried is None:
                continue
            others = columns[present[side, columns] & (columns != col)]
            for other in others[norms(positions[side, others] - carried) <= params.max_prediction_error].tolist():
                frames = np.nonzero(runs[:, other] == runs[side, other])[0]
                first, last = int(frames[0]), int(frames[-1])
                inside = start <= first and last < stop and (first, last) != (start, stop - 1)  # not all of it
                if (inside and enters_by_jump(other, side, step)
                        and reach.within_reach(positions, frames, positions[frames, other])[:, col].all()):
                    return other, slice(first, last + 1)
        return None

    n_moved = 0
    runs = _runs_between_jumps(positions, present, params.min_jump)
    for gap in find_gaps(present[:, columns]):
        col, start, stop = int(columns[gap.column]), gap.start, gap.stop
        if present[start:stop, col].any():
            continue  # filled by an earlier move
        other = bridging(col, start, stop)
        found = (other, slice(start, stop)) if other >= 0 else carrying_on(col, start, stop)
        if found is not None:
            move(found[1], col, found[0])
            runs = _runs_between_jumps(positions, present, params.min_jump)
            n_moved += 1
    return traces.replace(positions=positions, provenance=provenance), n_moved


def _runs_between_jumps(positions: np.ndarray, present: np.ndarray, min_jump: float) -> np.ndarray:
    """(F, M) int64: a run number for each present sample of ``positions (F, M, 3)``, -1 elsewhere.

    A run is a stretch of consecutive samples in one trace, broken by a gap or
    by a jump: a sample more than ``min_jump`` from where the run's last two
    samples carry it (eq. 3.1, s = 2), or from the run's one sample so far.
    """
    n_frames, n_markers = present.shape
    # a sample starts a run unless it lies within min_jump of where the run carries it: from the previous
    # sample alone where that one starts the run, else from the two before (NaN: a gap before)
    after_start, after_two = present.copy(), present.copy()
    after_start[1:] &= ~(norms(positions[1:] - positions[:-1]) <= min_jump)
    after_two[2:] &= ~(norms(positions[2:] - 2.0 * positions[1:-1] + positions[:-2]) <= min_jump)
    starts = after_two
    while True:  # each pass settles one more sample of every chain of consecutive run starts
        settled = after_two.copy()
        settled[1:] = np.where(starts[:-1], after_start[1:], after_two[1:])
        if np.array_equal(settled, starts):
            break
        starts = settled
    numbers = np.cumsum(starts.T.ravel()).reshape(n_markers, n_frames).T - 1
    return np.where(present, numbers, -1)


# share of a run's frames beside a found rope neighbour that it lies on its trace's shell, below which a run
# another rope's lost trace may own is given up; dangling-ropes seeds 13 and 86: the wrong runs 0.29 and 0.43,
# the right ones 0.95-1.00
AMBIGUOUS_SHELL_SHARE = 0.8


def give_up_ambiguous_runs(
    traces: LabeledTraces,
    unused: UnlabeledFrames,
    structure: RopeStructure,
    params: UnusedParams = UnusedParams(),
) -> Switched:
    """Give the unused data a rope trace's run that another rope's lost trace may own and its own rope disowns.

    Where two ropes' ends hang close and both their markers' traces are lost,
    one trace may take the other rope's marker and keep it for tens of frames
    without stretching its rope (dangling-ropes seed 86: marker 19's trace
    on marker 14 for 44 frames; seed 13: marker 4's on marker 9 for 31). A run
    (a trace's samples between gaps) is given up when, throughout and a
    frame either side, a trace of another rope is lost, some marker of that
    rope is found and the run is within its reach
    (:meth:`RopeReach.within_reach`), and the run lies on its own trace's
    shell (:func:`_on_shells`: every found rope neighbour's segment within
    ``alpha`` of rest) in fewer than :data:`AMBIGUOUS_SHELL_SHARE` of its
    frames beside a found neighbour: a hanging rope keeps its chords near
    rest. The runs most off their shells go first, and a run given up no
    longer counts against its neighbours' shells.

    Returns
    -------
    Switched
        As :func:`give_up_stretching_runs`.
    """
    positions = traces.positions.copy()
    present = traces.provenance != Provenance.MISSING
    reach = RopeReach(structure, traces.n_markers, params.alpha)
    pairs, rest = reach.segments
    rope_of = reach.rope_of

    def shell_share(run: Gap) -> float:
        """Share of the run's frames beside a found rope neighbour on its shell (1 where it has none)."""
        t, frames = run.column, np.arange(run.start, run.stop)
        ends = (pairs == t).any(axis=1)
        neighbours, lengths = pairs[ends].sum(axis=1) - t, rest[ends]  # the other end of each of t's segments
        known = present[frames][:, neighbours]  # (N, K)
        beside = known.any(axis=1)
        if not beside.any():
            return 1.0
        distance = norms(positions[frames, t][:, None] - positions[frames][:, neighbours])
        fits = ((1.0 - params.alpha) * lengths < distance) & (distance <= (1.0 + params.alpha) * lengths)
        return float((fits | ~known).all(axis=1)[beside].mean())  # as _on_shells, for t alone

    def owned_elsewhere(run: Gap) -> bool:
        """Whether another rope's trace, lost throughout, has a found rope mate and reaches the run throughout."""
        t, frames = run.column, np.arange(run.start, run.stop)
        lost = ~present[max(run.start - 1, 0):run.stop + 1].any(axis=0)
        rivals = np.nonzero(lost & (rope_of >= 0) & (rope_of != rope_of[t]))[0]
        if not len(rivals):
            return False
        within = reach.within_reach(positions, frames, positions[frames, t])
        for u in rivals:
            rope_mates = (rope_of == rope_of[u]) & (np.arange(len(rope_of)) != u)
            if present[frames][:, rope_mates].any(axis=1).all() and within[:, u].all():
                return True
        return False

    runs = [run for run in find_gaps(~present) if rope_of[run.column] >= 0]  # samples between gaps
    suspects = sorted((share, k) for k, run in enumerate(runs)
                      if (share := shell_share(run)) < AMBIGUOUS_SHELL_SHARE and owned_elsewhere(run))
    given_up = np.zeros(present.shape, dtype=bool)
    for _, k in suspects:
        run = runs[k]
        if shell_share(run) < AMBIGUOUS_SHELL_SHARE and owned_elsewhere(run):
            given_up[run.start:run.stop, run.column] = True
            present[run.start:run.stop, run.column] = False
            positions[run.start:run.stop, run.column] = np.nan
    return _give_up(traces, unused, given_up)


def _give_up(traces: LabeledTraces, unused: UnlabeledFrames | None, given_up: np.ndarray) -> Switched:
    """The traces without the samples ``given_up (F, M)`` and the unused data with them (a :class:`Switched`)."""
    positions, provenance = traces.positions.copy(), traces.provenance.copy()
    positions[given_up], provenance[given_up] = np.nan, Provenance.MISSING
    frame, column = np.nonzero(given_up)
    dropped = _by_frame(frame, traces.positions[frame, column], traces.n_frames, traces.meta)
    return Switched(traces.replace(positions=positions, provenance=provenance),
                    dropped if unused is None else unused.merged(dropped), None, given_up)


def give_up_stretching_runs(
    traces: LabeledTraces,
    unused: UnlabeledFrames | None,
    structure: RopeStructure,
    params: UnusedParams = UnusedParams(),
) -> Switched:
    """Give the unused data the shorter of two runs that stretch the rope between them (eq. 3.4, 3.4.2's premise).

    A rope does not stretch, so of two rope mates farther apart than their
    reach (:meth:`RopeReach.violations`: a stretched segment, or mates whose
    markers between are all missing), one holds a location that is not its
    marker's. Swaps (3.4.2) and the switches undo that where another trace or
    the unused data explains it; what is left is a run that neither explains
    -- a ghost, or another rope's marker taken for a few frames inside a gap
    (dangling-ropes seed 10: 14 frames of the next rope's marker, one of them
    stretched). Of the two runs (:func:`_runs_between_jumps`) the shorter is
    given up, whole: a wrong choice carries on until a gap or a jump ends it,
    and the longer run is the better evidence of its marker. Runs of equal
    length are both kept; the check repeats until nothing is given up.

    Returns
    -------
    Switched
        The traces, the unused locations with the given-up samples, no
        held-back locations, and where the given-up samples were.
    """
    positions = traces.positions.copy()
    present = traces.provenance != Provenance.MISSING
    reach = RopeReach(structure, traces.n_markers, params.alpha)
    given_up = np.zeros(present.shape, dtype=bool)
    while True:
        runs = _runs_between_jumps(positions, present, params.min_jump)
        length = np.bincount(runs[present])
        shorter = [np.zeros(0, dtype=np.int64)]
        for rows, a, b in reach.violations(positions):
            run_a, run_b = runs[rows, a], runs[rows, b]
            shorter += [run_a[length[run_a] < length[run_b]], run_b[length[run_b] < length[run_a]]]
        drop = np.isin(runs, np.concatenate(shorter))  # runs are -1 where absent
        if not drop.any():
            break
        given_up |= drop
        positions[drop], present[drop] = np.nan, False
    return _give_up(traces, unused, given_up)
