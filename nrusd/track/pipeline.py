"""The whole rope chain (dissertation 3.4, Fig. 3.2): track, repair, iterate until the ropes converge.

One pass labels the cloud (3.4.1, or 3.4.5 with an actor), then rounds of
repair run on the rope traces: swaps (3.4.2), switches at passes to the
unused data and unused data added back into gaps (3.4.4), gaps filled
(3.4.3), and a check of gaps, noise and stretching per rope. "The process
iterates until gaps, noise and rope stretching fall below acceptable
standards or the algorithm fails to converge" (3.4): a round that changes
nothing is a fixed point, so the loop also stops there.

Order within a round: 3.4.4 fills gap locations (``m_x^i = ⊥``), so unused
data is added before the gaps are filled; each new round starts from the
measured and recovered samples again (the previous round's fill is
dropped), so better swap repair and new additions reshape the fill.

Without an actor the rope structure comes from the stationary prefix (its
first round of clustering), or the user's ropes are mapped onto the prefix
traces; the second round is then steered by it (gap bridging with eq. 3.10
and the stretch gate of eq. 3.4, see :func:`track_markers`) -- by default
three variants of it in one lockstep pass, keeping only the samples they
agree on (``TrackParams.consensus``). A rope does not stretch (3.4.2), so
before repair the rest lengths the prefix gave rise to the chords the
tracked markers show in motion (``rest_quantile``; lengths the user gives
are kept).

The chain is two stages, each a command of its own: :func:`label_rope_scene`
('nrusd track': labels, structure, unused and disputed locations) and
:func:`repair_ropes` ('nrusd repair': the rounds); :func:`reconstruct_ropes`
('nrusd rope') runs both, so the stages one by one give what it gives.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from nrusd.capture.model import LabeledTraces, Provenance, UnlabeledFrames
from nrusd.errors import ParameterError, require
from nrusd.repair.gaps import GapParams, fill_gaps
from nrusd.repair.stretch import is_stretched
from nrusd.repair.swaps import METHODS as SWAP_METHODS
from nrusd.repair.swaps import SwapParams, move_ends_into_lost_middles, repair_swaps
from nrusd.repair.unused import (
    UnusedParams,
    add_unused_and_held_back,
    give_up_ambiguous_runs,
    give_up_stretching_runs,
    hand_over_bridging_runs,
    switch_at_jumps,
    switch_at_passes,
)
from nrusd.rope.structure import RopeStructure
from nrusd.track.actor import (
    RopeSelection,
    hand_rigid_runs_to_actor,
    track_rope_and_actor,
)
from nrusd.track.structure import (
    infer_rope_structure,
    rest_lengths_in_motion,
    structure_from_ids,
)
from nrusd.track.tracker import (
    CAPTURED_CODES,
    TrackParams,
    TrackResult,
    assemble_result,
    match_source,
    score_labeling,
    start_tracking,
    track_markers,
    unused_frames,
)

# Samples a round keeps: what was measured or recovered from the input; fills are redone each round.
KEPT_CODES = CAPTURED_CODES


@dataclass(frozen=True)
class RopeParams:
    """Parameters of the whole rope chain; the nested stages keep their own parameter classes."""

    track: TrackParams = TrackParams()
    swaps: SwapParams = SwapParams()
    gaps: GapParams = GapParams()
    unused: UnusedParams = UnusedParams()
    swap_method: str = field(
        default="case",  # 3.4.2: brute force is O(n!) per stretched frame
        metadata={"help": "3.4.2 swap search: case (candidates near close passes and long gaps) or brute"})
    max_rounds: int = field(
        default=3,  # 3.4: "some data ... required two or three rounds of processing"
        metadata={"help": "3.4: most rounds of swaps / unused data / gaps / check"})
    max_gap_share: float = field(
        default=0.1,  # beyond a tenth synthesized, a rope is more estimate than capture
        metadata={"help": "a rope converges when at most this share of its samples is synthesized"})
    max_noise_share: float = field(
        default=0.01,  # unused locations at a rope's filled samples, per rope sample: data it may still miss
        metadata={"help": "... and at most this many unused locations lie at its filled samples per rope sample"})
    rest_quantile: float = field(
        default=0.99,  # a rope does not stretch (3.4.2); the top 1 % of chords may hold a wrong label
        metadata={"help": "rest lengths the prefix gives are raised to this quantile of the tracked chords "
                          "(a rope bent between two markers at rest); 0 = the prefix's alone; user lengths are kept"})
    rigid_tolerance: float = field(
        default=0.03,  # a rigid body keeps its distances to marker jitter (~1 mm in 0.25 m); a rope marker beside it moves 25 %
        metadata={"help": "3.4.5: a rope trace's run that keeps a lost actor marker's prefix distances to its body-link "
                          "neighbours within this share is that marker's, and goes to its trace; 0 = off"})
    max_stretch_share: float = field(
        default=0.001,  # eq. 3.4: stretching is the symptom of swaps; allow one segment-frame in 1000
        metadata={"help": "... and at most this share of its segment-frames is stretched (eq. 3.4)"})

    def __post_init__(self) -> None:
        for name, kind in (("track", TrackParams), ("swaps", SwapParams), ("gaps", GapParams), ("unused", UnusedParams)):
            require(isinstance(getattr(self, name), kind), ParameterError, f"{name} must be a {kind.__name__}")
        require(self.swap_method in SWAP_METHODS, ParameterError,
                f"swap_method must be one of {', '.join(SWAP_METHODS)}, got {self.swap_method!r}")
        require(isinstance(self.max_rounds, int) and self.max_rounds >= 1, ParameterError,
                f"max_rounds must be a whole number >= 1, got {self.max_rounds!r}")
        for name in ("max_gap_share", "max_noise_share", "max_stretch_share", "rest_quantile", "rigid_tolerance"):
            value = getattr(self, name)
            require(np.isfinite(value) and 0 <= value <= 1, ParameterError, f"{name} must be in [0, 1], got {value!r}")


@dataclass(frozen=True)
class RopeReconstruction:
    """Result of :func:`reconstruct_ropes`.

    Parameters
    ----------
    traces : LabeledTraces
        Repaired rope traces (every rope marker has a sample in every frame
        unless a gap could not be filled); provenance says what was measured.
    unused : UnlabeledFrames
        Input locations in no trace (rope or actor).
    structure : RopeStructure
        Ropes over ``traces`` columns.
    actor_traces : LabeledTraces or None
        Actor markers as traces of their own (3.4.5), unrepaired.
    rounds : int
        Repair rounds run.
    converged : (R,) bool
        Per rope: gaps, noise and stretching fell below the thresholds.
    report : dict
        Per-round and per-rope figures (JSON-ready).
    """

    traces: LabeledTraces
    unused: UnlabeledFrames
    structure: RopeStructure
    actor_traces: LabeledTraces | None
    rounds: int
    converged: np.ndarray
    report: dict


def _drop_fills(traces: LabeledTraces) -> LabeledTraces:
    """The traces with only measured and recovered samples; synthesized ones become gaps again."""
    keep = np.isin(traces.provenance, KEPT_CODES)
    return traces.replace(positions=np.where(keep[..., None], traces.positions, np.nan),
                          provenance=np.where(keep, traces.provenance, Provenance.MISSING).astype(np.uint8))


def _noise_near_ropes(traces: LabeledTraces, unused: UnlabeledFrames, structure: RopeStructure, radius: float) -> np.ndarray:
    """(R,) number of unused locations within ``radius`` of a rope marker's synthesized sample, same frame.

    Such a location may be the marker itself, which tracking and 3.4.4 did
    not dare to take; unused points near measured samples (split duplicates,
    2.4.1) are not counted, the rope misses nothing there.
    """
    counts = np.zeros(structure.n_ropes, dtype=np.int64)
    if unused.n_points == 0:
        return counts
    rope_of = structure.rope_of_trace(traces.n_markers)
    synthesized = traces.present & ~np.isin(traces.provenance, KEPT_CODES)
    frame_index, column = np.nonzero(synthesized & (rope_of >= 0)[None, :])
    if not len(frame_index):
        return counts
    # frames far apart along a fourth axis, so one tree answers every frame's query
    separation = 10.0 * radius + 1e3
    samples = np.column_stack([traces.positions[frame_index, column], frame_index * separation])
    unused_frame = unused.frame_of_point()
    nearby = np.isin(unused_frame, frame_index)  # only frames with a synthesized sample can count
    queries = np.column_stack([unused.positions[nearby], unused_frame[nearby] * separation])
    distance, nearest = cKDTree(samples).query(queries, distance_upper_bound=radius)
    near = nearest < len(samples)
    np.add.at(counts, rope_of[column[nearest[near]]], 1)
    return counts


def check_ropes(traces: LabeledTraces, unused: UnlabeledFrames, structure: RopeStructure, params: RopeParams) -> list[dict]:
    """Per rope: shares of synthesized samples, nearby unused locations and stretched segment-frames.

    Returns one dict per rope with ``gap_share``, ``noise_share``,
    ``stretch_share``, ``missing`` (samples still unfilled) and ``converged``.
    """
    stretched = is_stretched(traces.positions, structure, params.swaps.alpha)  # (F, S)
    noise = _noise_near_ropes(traces, unused, structure, params.track.search_radius)
    rows, first = [], 0
    for index, rope in enumerate(structure.ropes):
        codes = traces.provenance[:, rope]
        n_samples = codes.size
        n_segments = len(rope) - 1
        stretch_share = float(stretched[:, first:first + n_segments].mean()) if n_segments else 0.0
        first += n_segments
        row = {
            "rope": index,
            "n_markers": int(len(rope)),
            "gap_share": float((~np.isin(codes, KEPT_CODES)).mean()),
            "missing": int((codes == Provenance.MISSING).sum()),
            "noise_share": float(noise[index] / n_samples),
            "stretch_share": stretch_share,
        }
        row["converged"] = bool(row["gap_share"] <= params.max_gap_share and row["noise_share"] <= params.max_noise_share
                                and row["stretch_share"] <= params.max_stretch_share and row["missing"] == 0)
        rows.append(row)
    return rows


def label_ropes(
    frames: UnlabeledFrames,
    params: TrackParams = TrackParams(),
    *,
    user_ropes: dict | None = None,
    reverse: bool = False,
    progress: Callable[[int], None] | None = None,
) -> tuple[TrackResult, RopeStructure]:
    """Label a rope scene steered by the rope structure of its stationary prefix (3.4, 3.4.1).

    The structure (ropes, marker order, rest lengths) is inferred from the
    prefix traces of the first round of clustering, or the user's ropes are
    mapped onto them; the second round then tracks steered by it. With
    ``params.consensus`` it runs each of :meth:`TrackParams.consensus_variants`
    (in one lockstep pass) and keeps the samples they agree on
    (:func:`nrusd.track.tracker.agree_sources`).

    Parameters
    ----------
    frames : UnlabeledFrames
    params : TrackParams
    user_ropes : dict, optional
        ``{"ropes": [[trace id, ...], ...], "rest_lengths": [[m, ...], ...]}`` instead of inferring;
        trace ids are the prefix cluster numbers, as ``nrusd track`` numbers its traces.
    reverse : bool
    progress : callable, optional
        Told about the frames tracked.

    Returns
    -------
    (TrackResult, RopeStructure)
        The labeling and the structure over its columns.
    """
    work, _, n_prefix, clusters = start_tracking(frames, params, reverse)
    prefix = assemble_result(work.slice_frames(0, n_prefix), clusters.source, n_prefix).traces  # in processing order
    if user_ropes is not None:
        structure = structure_from_ids(prefix, user_ropes["ropes"], n_prefix, rest_lengths=user_ropes.get("rest_lengths"),
                                       bent_rest_ratio=params.bent_rest_ratio)
    else:
        structure = infer_rope_structure(prefix, n_prefix, params)
    steered = track_markers(frames, params, reverse=reverse, structure=structure, consensus=True, progress=progress)
    if user_ropes is None:
        steered, structure = drop_prefix_glints(steered, structure, frames, params.gamma)
    return steered, structure


def drop_prefix_glints(tracked: TrackResult, structure: RopeStructure, frames: UnlabeledFrames,
                       gamma: tuple[float, float, float]) -> tuple[TrackResult, RopeStructure]:
    """The labeling without the prefix traces that are a rope of their own and never move.

    A glint (3.3's noise: a fixed spot that shines for a while) that lasts
    minPoints frames of the stationary prefix passes 3.4.1's first round of
    clustering and, far from every rope, becomes a one-marker rope; it stays
    where it shone (dangling-ropes seed 56: 39 ghost locations, one of them
    in motion; 99.81 % labeling accuracy). A trace that is a rope of its own
    and keeps within 3.4.1's ``gamma`` of its prefix position throughout is
    no rope: its locations go to the unused data; the other traces keep their ids.
    """
    positions = tracked.traces.positions
    at_rest = np.nanmean(positions[tracked.stationary_slice], axis=0)  # (M, 3)
    moved = np.abs(positions - at_rest) > np.asarray(gamma)  # False where NaN
    glints = [int(rope[0]) for rope in structure.ropes if len(rope) == 1 and not moved[:, rope[0]].any()]
    if not glints:
        return tracked, structure
    keep = np.setdiff1d(np.arange(tracked.traces.n_markers), glints)
    column_of = np.full(tracked.traces.n_markers, -1, dtype=np.int64)
    column_of[keep] = np.arange(len(keep))
    kept = [(column_of[rope], lengths) for rope, lengths in zip(structure.ropes, structure.rest_lengths)
            if column_of[rope[0]] >= 0]
    traces, source = tracked.traces, tracked.source[:, keep]
    is_used = np.zeros(frames.n_points, dtype=bool)
    is_used[source[source >= 0]] = True
    unused, unused_source = unused_frames(frames, is_used)
    traces = traces.replace(positions=traces.positions[:, keep], provenance=traces.provenance[:, keep],
                            ids=traces.ids[keep], names=tuple(traces.names[c] for c in keep) if traces.names else ())
    result = replace(tracked, traces=traces, unused=unused, source=source, unused_source=unused_source)
    return result, RopeStructure(ropes=tuple(r for r, _ in kept), rest_lengths=tuple(l for _, l in kept))


@dataclass(frozen=True)
class LabeledRopeScene:
    """Result of :func:`label_rope_scene`: the chain's tracking stage, ready for :func:`repair_ropes`.

    Parameters
    ----------
    tracked : TrackResult
        The rope traces as tracked (3.4.5's temporary markers kept) and the
        locations they left.
    structure : RopeStructure
        Ropes over the rope traces' columns, rest lengths raised to the
        chords in motion (``RopeParams.rest_quantile``).
    actor : TrackResult or None
        The actor's traces (3.4.5).
    n_handed : int
        Rope samples handed to actor traces (:func:`hand_rigid_runs_to_actor`).
    unused : UnlabeledFrames
        The left locations that repair may add back.
    disputed : UnlabeledFrames
        The left locations the consensus trackers contradicted each other on:
        held back from repair.
    """

    tracked: TrackResult
    structure: RopeStructure
    actor: TrackResult | None
    n_handed: int
    unused: UnlabeledFrames
    disputed: UnlabeledFrames


def label_rope_scene(
    frames: UnlabeledFrames,
    params: RopeParams = RopeParams(),
    *,
    rope_selection: RopeSelection | None = None,
    user_ropes: dict | None = None,
    reverse: bool = False,
    progress: Callable[[int], None] | None = None,
) -> LabeledRopeScene:
    """The tracking stage of :func:`reconstruct_ropes` ('nrusd track'): labels, rope structure, what is left.

    Without an actor, :func:`label_ropes`; with one (``rope_selection``),
    :func:`track_rope_and_actor`, and rope runs that keep a lost actor
    marker's body-link distances go to its trace. Rest lengths then rise to
    the tracked chords (unless the user gave them), and the left locations
    are split into those repair may take and the disputed ones.
    """
    require(rope_selection is None or user_ropes is None, ParameterError,
            "give either a rope selection (actor scene) or the ropes themselves, not both")
    if rope_selection is not None:
        separated = track_rope_and_actor(frames, params.track, rope_selection, reverse=reverse,
                                         direction_weights=(params.gaps.alpha, params.gaps.beta), progress=progress)
        rope, actor, n_handed = hand_rigid_runs_to_actor(separated.rope.traces, separated.actor.traces,
                                                         separated.body_links, params.rigid_tolerance,
                                                         params.unused.min_fill_run)
        tracked, structure = replace(separated.rope, traces=rope), separated.structure
        actor = replace(separated.actor, traces=actor)
    else:
        tracked, structure = label_ropes(frames, params.track, user_ropes=user_ropes, reverse=reverse, progress=progress)
        actor, n_handed = None, 0
    # A rope does not stretch (3.4.2): its rest lengths are at least the chords its markers show in motion
    # (3.4.5's temporary markers left out)
    if params.rest_quantile > 0 and not (user_ropes or {}).get("rest_lengths"):
        structure = rest_lengths_in_motion(structure, _drop_fills(tracked.traces).positions, params.rest_quantile)
    # Locations the consensus trackers contradict each other on stay out of 3.4.4: added back by
    # nearest neighbour they repeat the ambiguity that split the trackers (measured on the real
    # rope DLO1/62: 94 of the 301 locations 3.4.4 added back went to the wrong trace; since then 3.4.4's own
    # prediction gate, UnusedParams.max_prediction_error, refuses those too)
    is_disputed = np.isin(tracked.unused_source, tracked.disputed)
    unused, _ = unused_frames(tracked.unused, is_disputed)
    disputed, _ = unused_frames(tracked.unused, ~is_disputed)
    return LabeledRopeScene(tracked=tracked, structure=structure, actor=actor, n_handed=n_handed,
                            unused=unused, disputed=disputed)


@dataclass(frozen=True)
class RopeRepair:
    """Result of :func:`repair_ropes`: the repaired traces, what is still unused, and the rounds' figures."""

    traces: LabeledTraces
    unused: UnlabeledFrames
    rounds: int
    converged: np.ndarray  # (R,) bool
    report: dict


def repair_ropes(
    traces: LabeledTraces,
    unused: UnlabeledFrames | None,
    structure: RopeStructure,
    params: RopeParams = RopeParams(),
    *,
    held_back: UnlabeledFrames | None = None,
    holders: np.ndarray | None = None,
) -> RopeRepair:
    """Rounds of repair until the ropes converge (3.4, Fig. 3.2's loop; items 4-7 of issue 3).

    Each round: swaps (3.4.2), rope ends moved into lost middles and runs
    that bridge another trace's gap moved into it, switches at passes and
    jumps to the unused data, unused data added back (3.4.4; from the second
    round on, lost traces are also found again by their rope neighbours),
    gaps filled (3.4.3), then :func:`check_ropes`. It stops when every rope
    converges, when a round after the first changes nothing (the first does
    not look for lost traces by their rope neighbours), or after ``params.max_rounds``;
    each new round starts from the measured and recovered samples again.
    Where it would stop, the runs that still stretch a rope are given up to
    the unused data (:func:`~nrusd.repair.unused.give_up_stretching_runs`), as
    a last resort once the rules that explain a stretch have had their say,
    and another round follows; so does one where a run now carries a lost
    trace on from a side that 3.4.4 found in this round
    (:func:`~nrusd.repair.unused.hand_over_bridging_runs`). After the last round, runs that another
    rope's lost trace may own and their own rope disowns are given up too
    (:func:`~nrusd.repair.unused.give_up_ambiguous_runs`) and the gaps filled again.

    Parameters
    ----------
    traces : LabeledTraces
        (F, M) traces; synthesized samples are dropped first.
    unused : UnlabeledFrames or None
        Locations in no trace, offered to the traces.
    structure : RopeStructure
    params : RopeParams
        Its ``track`` part only sets the radius of the noise check.
    held_back : UnlabeledFrames, optional
        Locations 3.4.4 finds again only as runs on a lost trace's shell
        (the consensus trackers' disputed ones,
        :func:`~nrusd.repair.unused.add_unused_and_held_back`), open to the
        switches, counted in the noise check and kept in the result's unused data.
    holders : (F, A, 3) float, optional
        Markers on no rope that may hold a rope's end (the actor's, tracked
        apart); the traces on no rope in ``traces`` count too (3.4.4).

    Returns
    -------
    RopeRepair
    """
    traces = _drop_fills(traces)
    nothing = UnlabeledFrames(np.zeros((0, 3)), np.zeros(traces.n_frames + 1, dtype=np.int64), traces.meta)
    unused = nothing if unused is None else unused
    held_back = nothing if held_back is None else held_back
    rounds_report, n_swaps, n_recovered, n_moved_into_middles, n_bridging, n_given_up = [], 0, 0, 0, 0, 0
    n_switched = {"switched_at_passes": 0, "switched_at_jumps": 0}
    checks, rounds, estimate = [], 0, None
    for rounds in range(1, params.max_rounds + 1):
        before = traces.provenance.copy()
        traces, swap_report = repair_swaps(traces, structure, params.swaps, method=params.swap_method)
        traces, n_folded = move_ends_into_lost_middles(traces, structure, params.swaps)
        traces, n_bridged = hand_over_bridging_runs(traces, structure, params.unused)
        switched_traces = {}
        for name, switch in (("switched_at_passes", switch_at_passes), ("switched_at_jumps", switch_at_jumps)):
            # given-up samples are unused data again; held-back locations may be taken by velocity
            switched = switch(traces, unused, structure, params.unused, held_back=held_back)
            same = ((switched.traces.positions == traces.positions)
                    | (np.isnan(switched.traces.positions) & np.isnan(traces.positions)))
            switched_traces[name] = int((~same.all(axis=(0, 2))).sum())  # traces changed
            traces, unused, held_back = switched.traces, switched.unused, switched.held_back
        n_before = unused.n_points + held_back.n_points
        # lost traces are found again by their rope neighbours once a round of switches has had its say: a
        # rope end on the marker two along must first go back to its own, else that marker looks lost (ribbon seed 11)
        traces, unused, held_back = add_unused_and_held_back(traces, unused, held_back, structure, params.unused,
                                                             estimate=estimate, from_structure=rounds > 1,
                                                             holders=holders)
        added = n_before - unused.n_points - held_back.n_points
        kept = traces
        traces = fill_gaps(traces, structure, params.gaps)
        checks = check_ropes(traces, unused.merged(held_back), structure, params)
        # the first round finds no lost trace by its rope neighbours: nothing changing there settles nothing
        unchanged = (rounds > 1 and swap_report.n_swaps == 0 and n_folded == 0 and n_bridged == 0 and added == 0
                     and not any(switched_traces.values())
                     and np.array_equal(before, kept.provenance))
        stopping = all(row["converged"] for row in checks) or unchanged or rounds == params.max_rounds
        n_stretching = 0
        if stopping:  # the rules above have settled; what still stretches the rope, none of them explains
            kept, unused, _, given_up = give_up_stretching_runs(kept, unused, structure, params.unused)
            n_stretching = int(given_up.sum())
            if n_stretching:
                traces = fill_gaps(kept, structure, params.gaps)
                checks = check_ropes(traces, unused.merged(held_back), structure, params)
        n_swaps += swap_report.n_swaps
        n_moved_into_middles += n_folded
        n_bridging += n_bridged
        n_recovered += added
        n_given_up += n_stretching
        for name, count in switched_traces.items():
            n_switched[name] += count
        rounds_report.append({"round": rounds, "swaps": swap_report.n_swaps, "swap_candidates": swap_report.n_candidates,
                              "moved_into_lost_middles": n_folded, "bridging_runs_moved": n_bridged,
                              "recovered_unused": added, "stretching_samples_given_up": n_stretching,
                              **switched_traces, "ropes": checks,
                              "messages": list(swap_report.messages)})
        # a run that 3.4.4 found the other side of only now may carry a lost trace on: another round moves it
        n_bridging_found = hand_over_bridging_runs(kept, structure, params.unused)[1] if stopping else 0
        if stopping and not ((n_stretching or n_bridging_found) and rounds < params.max_rounds):
            break  # else another round: 3.4.4 may give the given-up locations to the traces they fit
        estimate = traces.positions
        traces = _drop_fills(traces)
    # after the rounds: a run on another rope's lost marker that its own rope disowns stretches nothing, so no rule saw it
    kept, unused, _, ambiguous = give_up_ambiguous_runs(kept, unused, structure, params.unused)
    n_ambiguous = int(ambiguous.sum())
    if n_ambiguous:
        traces = fill_gaps(kept, structure, params.gaps)
        checks = check_ropes(traces, unused.merged(held_back), structure, params)
    unused = unused.merged(held_back)
    converged = np.array([row["converged"] for row in checks], dtype=bool)
    report = {
        "rounds": rounds,
        "swaps": n_swaps,
        "moved_into_lost_middles": n_moved_into_middles,
        "bridging_runs_moved": n_bridging,
        "recovered_unused": n_recovered,
        "stretching_samples_given_up": n_given_up,
        "ambiguous_samples_given_up": n_ambiguous,
        **n_switched,
        "unused_left": int(unused.n_points),
        "converged": converged.tolist(),
        "per_round": rounds_report,
    }
    return RopeRepair(traces=traces, unused=unused, rounds=rounds, converged=converged, report=report)


def reconstruct_ropes(
    frames: UnlabeledFrames,
    params: RopeParams = RopeParams(),
    *,
    rope_selection: RopeSelection | None = None,
    user_ropes: dict | None = None,
    reverse: bool = False,
    progress: Callable[[int], None] | None = None,
) -> RopeReconstruction:
    """Reconstruct rope motion from an unlabeled cloud (3.4, Fig. 3.2; items 1-9 of issue 3).

    Parameters
    ----------
    frames : UnlabeledFrames
        Raw cloud, metres; stationary at the start (at the end with ``reverse``).
    params : RopeParams
    rope_selection : RopeSelection, optional
        For scenes with an actor (3.4.5): which prefix traces are rope markers.
    user_ropes : dict, optional
        ``{"ropes": [[trace id, ...], ...], "rest_lengths": [[m, ...], ...]}``
        (rest lengths optional) instead of inferring the structure; ids as
        ``nrusd track`` numbers the prefix traces. Not with ``rope_selection``.
    reverse : bool
        Track in reverse time (3.5, the dropping rope).
    progress : callable, optional
        Called with numbers of frames tracked.

    Returns
    -------
    RopeReconstruction
    """
    labeled = label_rope_scene(frames, params, rope_selection=rope_selection, user_ropes=user_ropes, reverse=reverse,
                               progress=progress)
    # 3.4.5: temporary markers only carry the segmentation through noise; the rope itself
    # is then rebuilt by repairing swaps and gaps and adding unused data
    structure, actor, disputed = labeled.structure, labeled.actor, labeled.disputed
    repaired = repair_ropes(labeled.tracked.traces, labeled.unused, structure, params, held_back=disputed,
                            holders=None if actor is None else actor.traces.positions)
    report = {
        "reverse": bool(reverse),
        "n_ropes": structure.n_ropes,
        "n_rope_markers": int(sum(len(r) for r in structure.ropes)),
        "n_actor_markers": 0 if actor is None else int(actor.traces.n_markers),
        "handed_to_actor": labeled.n_handed,
        "disputed": int(disputed.n_points),
        **repaired.report,
    }
    if frames.labels is not None:
        report["labeling"] = score_labeling(match_source(repaired.traces, frames), frames.labels).as_dict()
        report["labeling_tracker"] = score_labeling(labeled.tracked.source, frames.labels).as_dict()
    return RopeReconstruction(traces=repaired.traces, unused=repaired.unused, structure=structure,
                              actor_traces=None if actor is None else actor.traces, rounds=repaired.rounds,
                              converged=repaired.converged, report=report)
