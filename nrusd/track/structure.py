"""Rope structure from the stationary prefix (3.4): which traces form a rope, in what order, how long.

At rest the markers of one rope are close to their neighbours, so
single-linkage clustering of the prefix mean positions (cut at
``rope_link_distance``, or into ``n_ropes`` clusters) separates the ropes;
vertical distances are weighted down (``hang_weight``) because ropes hang
along gravity during the prefix (3.3), which tells ropes apart that hang
as close together as their own markers. Along a rope the markers are ordered by a
minimum spanning path: the depth-first walk of the minimum spanning tree
from one end of its longest path, which follows the rope even when it
does not hang straight. The walk starts at the higher end (the anchored
end of a hanging rope). Rest segment lengths are the prefix distances
between consecutive markers (m-bar of 3.4.2).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.sparse.csgraph import depth_first_order, minimum_spanning_tree, shortest_path
from scipy.spatial.distance import pdist, squareform

from nrusd.capture.model import LabeledTraces
from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.rope.structure import RopeStructure
from nrusd.vectors import norms

UP_AXIS = 1  # Y up (DESIGN.md): the anchored end of a hanging rope is its highest marker


def rest_positions(traces: LabeledTraces, stationary_frames: int, *, at_end: bool = False) -> np.ndarray:
    """(M, 3) mean position of every trace over the stationary prefix (or suffix), metres; NaN if never seen."""
    require(1 <= stationary_frames <= traces.n_frames, ParameterError,
            f"stationary_frames must be 1..{traces.n_frames}, got {stationary_frames}")
    window = traces.positions[-stationary_frames:] if at_end else traces.positions[:stationary_frames]
    seen = np.isfinite(window[..., 0])
    total = np.where(seen[..., None], window, 0.0).sum(axis=0)
    counts = seen.sum(axis=0)
    return np.where(counts[:, None] > 0, total / np.maximum(counts, 1)[:, None], np.nan)


def rest_lengths_in_motion(structure: RopeStructure, positions: np.ndarray, quantile: float) -> RopeStructure:
    """The structure with each rest length raised to the ``quantile`` of its segment's chords in ``positions (F, M, 3)``.

    A rope does not stretch (3.4.2), so a segment's length is at least its
    chord in every frame; the prefix gives only the chord at rest, which is
    shorter where the rope hangs bent between two markers (the bottom of a
    U-shaped jump rope: 0.12 m for markers 0.20 m apart along it). A
    quantile below 1 leaves the rare wrong label out. Segments never seen
    with both markers keep their prefix length.
    """
    pairs, rest = structure.segments()
    if not len(pairs):
        return structure
    chords = norms(positions[:, pairs[:, 0]] - positions[:, pairs[:, 1]])  # (F, S), NaN in gaps
    seen = np.isfinite(chords).any(axis=0)
    in_motion = np.full(len(rest), -np.inf)
    if seen.any():
        in_motion[seen] = np.nanquantile(chords[:, seen], quantile, axis=0)
    sizes = [len(rope) - 1 for rope in structure.ropes]
    return RopeStructure(ropes=structure.ropes,
                         rest_lengths=tuple(np.split(np.maximum(rest, in_motion), np.cumsum(sizes)[:-1])))


def _hung(rest: np.ndarray, hang_weight: float) -> np.ndarray:
    """``rest (K, 3)`` with its vertical (Y) part scaled by ``hang_weight``."""
    return rest * np.where(np.arange(3) == UP_AXIS, hang_weight, 1.0)


def _spanning_tree(points: np.ndarray):
    """The minimum spanning tree of ``points (K, 3)`` as a symmetric sparse (K, K) matrix."""
    # coincident markers would vanish from a sparse graph; a tiny floor keeps every edge
    tree = minimum_spanning_tree(np.maximum(squareform(pdist(points)), 1e-12))
    return tree + tree.T


def _branches(points: np.ndarray) -> bool:
    """Whether the spanning tree of ``points (K, 3)`` has a marker with three or more neighbours: not one rope."""
    return len(points) > 3 and int(np.diff(_spanning_tree(points).tocsr().indptr).max()) > 2


# weight of the vertical part, on top of hang_weight, when a branching group is split into chains: such a group is
# not one rope, so ropes that hang along gravity (3.3) may be preferred more strongly than the grouping itself can
# (a U-shaped rope's bottom lies across). Dangling-ropes rig, markers 0.2 m along the ropes: ropes 0.08-0.15 m
# apart part into their ropes with it; without it, ropes 0.10 m apart show no step (both links 0.10 m after
# hang_weight) and ropes 0.08 m apart part into rows across them
CHAIN_HANG_WEIGHT = 0.25
# a split into chains must undo merges at least this many times as high as those it keeps: where the links along
# and across the ropes are as long (ties), a split is a guess
MIN_CHAIN_STEP = 1.1


def _chain_split(points: np.ndarray) -> np.ndarray | None:
    """(K,) part numbers from 1 splitting ``points (K, 3)`` by single linkage into chains, none of a single
    marker: of such splits, the one that undoes the merges most above those it keeps (the largest ratio
    of the two heights, at least :data:`MIN_CHAIN_STEP`); None if there is none."""
    tree = linkage(points, method="single")
    heights = np.maximum(tree[:, 2], 1e-12)  # ascending
    best, best_step = None, MIN_CHAIN_STEP
    for count in range(2, len(points) // 2 + 1):
        parts = fcluster(tree, count, criterion="maxclust")
        step = heights[-(count - 1)] / heights[-count]  # the lowest merge undone over the highest kept
        if (step > best_step and np.bincount(parts)[1:].min() >= 2
                and not any(_branches(points[parts == part]) for part in np.unique(parts))):
            best, best_step = parts, step
    return best


def _split_into_chains(scaled: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``labels (K,)`` with every group of ``scaled (K, 3)`` whose spanning tree branches split into chains
    (:func:`_chain_split`, the vertical part weighted by :data:`CHAIN_HANG_WEIGHT` more); a group that no
    split parts stays whole.

    Ropes hanging closer together than their markers are linked side by side, and their spanning tree
    branches where one rope joins the next (dangling-ropes rig with ropes 0.08-0.15 m apart and
    markers 0.2 m along them: one group of 25 markers). Two ropes joined end to end are a chain too,
    so the split is the one at the step from the links along the ropes to those across them.
    """
    labels = labels.copy()
    for group in np.unique(labels):
        members = np.nonzero(labels == group)[0]
        if not _branches(scaled[members]):
            continue
        parts = _chain_split(_hung(scaled[members], CHAIN_HANG_WEIGHT))
        if parts is not None:
            labels[members] = np.where(parts == 1, group, labels.max() + parts)
    return labels


def order_along_rope(rest: np.ndarray, hang_weight: float = 1.0) -> np.ndarray:
    """Order of ``rest (K, 3)`` marker positions along one rope by a minimum spanning path.

    ``hang_weight`` scales vertical distances as in :func:`group_ropes`: a
    rope hanging in a U (3.3, the jump rope on its hooks) has arms about as
    far apart as its markers; unweighted, its spanning tree branches across
    them and the walk jumps back and forth between the arms.

    Returns
    -------
    (K,) int64
        Indices into ``rest``, starting at the higher end of the tree's longest path.
    """
    if len(rest) <= 2:
        return np.argsort(-rest[:, UP_AXIS], kind="stable")
    tree = _spanning_tree(_hung(rest, hang_weight))
    # the two ends of the tree's longest path: farthest from any node, then farthest from that
    end_a = int(np.argmax(shortest_path(tree, directed=False, indices=0)))
    end_b = int(np.argmax(shortest_path(tree, directed=False, indices=end_a)))
    start = end_a if rest[end_a, UP_AXIS] >= rest[end_b, UP_AXIS] else end_b
    return depth_first_order(tree, start, directed=False, return_predecessors=False).astype(np.int64)


def group_ropes(rest: np.ndarray, n_ropes: int, link_distance: float, hang_weight: float = 1.0) -> np.ndarray:
    """(K,) int64 rope number of every marker by single linkage of rest positions ``rest (K, 3)``.

    ``hang_weight`` scales the vertical (Y) part of distances: below 1, a
    marker links to the one above or below it before one beside it, as on
    ropes that hang along gravity during the prefix (3.3) -- needed when
    ropes hang as close together as their own marker spacing. Without
    ``n_ropes``, a group cut at ``link_distance`` whose spanning tree
    branches is split into chains (:func:`_split_into_chains`).
    """
    if len(rest) == 1:
        return np.zeros(1, dtype=np.int64)
    scaled = _hung(rest, hang_weight)
    tree = linkage(scaled, method="single")
    if n_ropes:
        require(n_ropes <= len(rest), ParameterError, f"n_ropes={n_ropes} exceeds the {len(rest)} rope markers")
        labels = fcluster(tree, n_ropes, criterion="maxclust")
    else:
        labels = _split_into_chains(scaled, fcluster(tree, link_distance, criterion="distance"))
    return np.unique(labels, return_inverse=True)[1].astype(np.int64)


def structure_from_rest(rest: np.ndarray, columns: np.ndarray, params) -> RopeStructure:
    """Ropes over trace ``columns (K,)`` whose prefix means are ``rest (M, 3)`` (all columns).

    ``params`` (TrackParams) gives ``n_ropes``, ``rope_link_distance`` and
    ``hang_weight``. Ropes are numbered by the position of their first
    (anchored) marker, along x then z, so the numbering does not depend on
    trace numbering.
    """
    columns = np.asarray(columns, dtype=np.int64)
    require(len(columns) > 0, CaptureContentError, "no rope markers to build a rope structure from")
    points = rest[columns]
    require(bool(np.isfinite(points).all()), CaptureContentError,
            "a rope marker was never seen in the stationary prefix; its rest position is unknown")
    group = group_ropes(points, params.n_ropes, params.rope_link_distance, params.hang_weight)
    ropes = []
    for g in np.unique(group):
        members = np.nonzero(group == g)[0]
        ropes.append(columns[members[order_along_rope(points[members], params.hang_weight)]])
    ropes.sort(key=lambda rope: (round(float(rest[rope[0], 0]), 4), round(float(rest[rope[0], 2]), 4), int(rope[0])))
    return unbend_rest_lengths(RopeStructure.from_positions(ropes, rest), params.bent_rest_ratio)


def unbend_rest_lengths(structure: RopeStructure, ratio: float) -> RopeStructure:
    """The structure with the rest length of every segment bent at rest raised to its rope's median.

    A segment shorter at rest than ``ratio`` times the median segment of
    its rope (of three or more) hangs bent between its two markers, and its
    chord understates the rope between them: the lowest segment of the
    U-shaped jump rope (3.3) is 0.12 m at rest and reaches 0.20 m in
    motion, where the others are 0.25 m. Its chord as rest length would make
    eq. 3.4 call every straightening a stretch. 0 leaves all as they are.
    """
    if ratio <= 0:
        return structure
    lengths = []
    for rest in structure.rest_lengths:
        median = np.median(rest) if len(rest) >= 3 else 0.0
        lengths.append(np.where(rest < ratio * median, median, rest))
    return RopeStructure(ropes=structure.ropes, rest_lengths=tuple(lengths))


def infer_rope_structure(
    traces: LabeledTraces,
    stationary_frames: int,
    params,
    *,
    columns: np.ndarray | None = None,
    at_end: bool = False,
) -> RopeStructure:
    """Assign traces to ropes and order them along each rope from the stationary prefix (3.4).

    Parameters
    ----------
    traces : LabeledTraces
    stationary_frames : int
        Length of the stationary prefix (suffix with ``at_end``, for reverse time).
    params : TrackParams
        Uses ``n_ropes``, ``rope_link_distance`` and ``hang_weight``.
    columns : (K,) int, optional
        The trace columns that are rope markers (default: all).

    Returns
    -------
    RopeStructure
        Rest lengths are prefix distances between consecutive markers.
    """
    rest = rest_positions(traces, stationary_frames, at_end=at_end)
    columns = np.arange(traces.n_markers) if columns is None else np.asarray(columns, dtype=np.int64)
    return structure_from_rest(rest, columns, params)


def structure_from_ids(
    traces: LabeledTraces,
    rope_ids: list[list[int]],
    stationary_frames: int,
    *,
    rest_lengths: list[list[float]] | None = None,
    at_end: bool = False,
    bent_rest_ratio: float = 0.0,
) -> RopeStructure:
    """Ropes, order and optionally rest lengths given by the user, as lists of trace ids.

    Parameters
    ----------
    traces : LabeledTraces
    rope_ids : list of list of int
        Per rope, the trace ids in order from its first end.
    stationary_frames : int
        Prefix used for rest lengths the user does not give.
    rest_lengths : list of list of float, optional
        Per rope, the ``K_r - 1`` segment rest lengths in metres.
    bent_rest_ratio : float
        For prefix rest lengths: :func:`unbend_rest_lengths`' ratio.
    """
    column_of = {int(i): c for c, i in enumerate(traces.ids)}
    ropes = []
    for r, ids in enumerate(rope_ids):
        unknown = [i for i in ids if int(i) not in column_of]
        require(not unknown, ParameterError, f"rope {r}: trace ids {unknown} are not in the traces")
        ropes.append(np.array([column_of[int(i)] for i in ids], dtype=np.int64))
    if rest_lengths is not None:
        require(len(rest_lengths) == len(ropes), ParameterError,
                f"need rest lengths for {len(ropes)} ropes, got {len(rest_lengths)}")
        return RopeStructure(ropes=tuple(ropes), rest_lengths=tuple(np.asarray(l, float) for l in rest_lengths))
    rest = rest_positions(traces, stationary_frames, at_end=at_end)
    return unbend_rest_lengths(RopeStructure.from_positions(ropes, rest), bent_rest_ratio)


class StructuralEstimate:
    """Who steers a lost rope marker in eq. 3.10's ``N`` term (eq. 3.5-3.8), and its segments' last chords.

    For a lost marker ``i``: its two rope neighbours (``neighbours (M, 2)``,
    towards the anchored end and away from it, -1 for none), the marker
    beyond each (``beyond (M, 2)``), ``chords (M, 2)``, the length of each
    segment when both its markers were last found (eq. 3.5's
    ``||m_i^k - m_j^k||``; the rest length until then), and ``seen (M, 3)``,
    where each marker was last found; the tracker updates the last two.
    The estimate itself is
    :func:`nrusd.track.frame_loop._structural_estimate`.

    Parameters
    ----------
    structure : RopeStructure
        Ropes over the tracker's trace columns.
    n_traces : int
        All traces the tracker follows (rope and actor).
    alpha, beta : float
        Eq. 3.7 weights.
    emit_temporary : bool
        Output the bridged locations as temporary markers (3.4.5); otherwise
        they only steer the search and the trace keeps a gap.
    """

    def __init__(self, structure: RopeStructure, n_traces: int, alpha: float = 1.0, beta: float = 1.0,
                 *, emit_temporary: bool = False) -> None:
        self.emit_temporary = emit_temporary
        self.bridge_after = np.full(n_traces, -1, dtype=np.int64)  # gap frames before it steers; -1 never
        self.neighbours = np.full((n_traces, 2), -1, dtype=np.int64)
        self.beyond = np.full((n_traces, 2), -1, dtype=np.int64)
        self.chords = np.full((n_traces, 2), np.nan)
        for rope, rest in zip(structure.ropes, structure.rest_lengths):
            self.bridge_after[rope] = 0
            for place, column in enumerate(rope):
                for side, step in ((0, -1), (1, 1)):
                    if 0 <= place + step < len(rope):
                        self.neighbours[column, side] = rope[place + step]
                        self.chords[column, side] = rest[min(place, place + step)]
                    if 0 <= place + 2 * step < len(rope):
                        self.beyond[column, side] = rope[place + 2 * step]
        self.alpha, self.beta = alpha, beta
        self.seen = np.full((n_traces, 3), np.nan)

    def repeated(self, n_copies: int, after_frames: Sequence[int] | None = None) -> StructuralEstimate:
        """The same estimate (its chords, fresh sightings) over ``n_copies`` copies of the traces side by side.

        ``after_frames (n_copies,)``: per copy, the frames a trace is in a gap
        before the estimate steers its search (0 from the gap's start, -1
        never); 0 for all when None. ``bridge_after (M,)`` holds it per trace,
        -1 for the traces on no rope.
        """
        n_traces = len(self.bridge_after)
        copy = StructuralEstimate(RopeStructure(ropes=(), rest_lengths=()), n_copies * n_traces, self.alpha, self.beta,
                                  emit_temporary=self.emit_temporary)
        after = np.zeros(n_copies, dtype=np.int64) if after_frames is None else np.asarray(after_frames, dtype=np.int64)
        copy.bridge_after = np.where(np.tile(self.bridge_after >= 0, n_copies), np.repeat(after, n_traces), -1)
        shift = np.repeat(np.arange(n_copies) * n_traces, n_traces)[:, None]
        for name in ("neighbours", "beyond"):
            column = np.tile(getattr(self, name), (n_copies, 1))
            setattr(copy, name, np.where(column >= 0, column + shift, -1))
        copy.chords = np.tile(self.chords, (n_copies, 1))
        return copy
