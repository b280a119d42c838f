"""Separating rope markers from actor markers (dissertation 3.4.5).

The user selects the rope markers at the stationary prefix, by trace id or
by a box around them (Fig. 3.6). Every prefix trace is then tracked as in
3.4.1, but a rope trace that finds no provisional location is not given a
gap: it gets a temporary marker (``Provenance.TEMPORARY``) at

    F_j^i = alpha V_j^i + (1 - alpha) N_j^i,                      (eq. 3.10)

where ``V`` is the forward-differencing prediction (eq. 3.1-3.3), ``N`` the
structure-based estimate of 3.4.3 (eq. 3.5-3.8, from the neighbouring
markers on the same rope), and ``alpha`` one over the number of consecutive
temporary markers, so a trace lost for long leans on the rope's shape
rather than on its own stale velocity. The remaining (actor) traces come
out as traces of their own.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from nrusd.capture.model import LabeledTraces, Provenance, UnlabeledFrames
from nrusd.errors import ParameterError, require
from nrusd.rope.structure import RopeStructure
from nrusd.track.structure import StructuralEstimate, structure_from_rest
from nrusd.track.tracker import (
    TrackParams,
    TrackResult,
    agree_sources,
    assemble_result,
    in_forward_time,
    start_tracking,
    track_from_prefix,
)
from nrusd.vectors import norms


@dataclass(frozen=True)
class RopeSelection:
    """The user's choice of rope markers at the stationary prefix (Fig. 3.6).

    Parameters
    ----------
    ids : tuple of int
        Prefix trace ids (as ``nrusd track`` numbers them) of rope markers.
    region : (6,) float or None
        A box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` in metres; prefix
        traces whose mean lies inside are rope markers.
    """

    ids: tuple[int, ...] = ()
    region: tuple[float, float, float, float, float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", tuple(int(i) for i in self.ids))
        require(bool(self.ids) or self.region is not None, ParameterError,
                "a rope selection needs trace ids or a region")
        if self.region is not None:
            region = tuple(float(v) for v in self.region)
            require(len(region) == 6 and all(np.isfinite(region)), ParameterError,
                    f"rope region must be six numbers xmin ymin zmin xmax ymax zmax, got {self.region!r}")
            require(all(region[a] <= region[a + 3] for a in range(3)), ParameterError,
                    f"rope region: each min must not exceed its max, got {region}")
            object.__setattr__(self, "region", region)

    @classmethod
    def around(cls, points: np.ndarray, margin: float = 0.05) -> RopeSelection:
        """The box around ``points (N, 3)`` (the rope markers at rest), ``margin`` metres wider on every side,
        as a TD would draw it."""
        return cls(region=tuple(points.min(axis=0) - margin) + tuple(points.max(axis=0) + margin))

    def select(self, ids: np.ndarray, means: np.ndarray) -> np.ndarray:
        """(K,) bool: which prefix traces (``ids (K,)``, ``means (K, 3)``) are rope markers."""
        chosen = np.isin(ids, self.ids)
        unknown = sorted(set(self.ids) - set(int(i) for i in ids))
        require(not unknown, ParameterError, f"rope ids {unknown} are not prefix traces (ids 0..{len(ids) - 1})")
        if self.region is not None:
            lo, hi = np.asarray(self.region[:3]), np.asarray(self.region[3:])
            chosen |= np.all((means >= lo) & (means <= hi), axis=1)
        require(bool(chosen.any()), ParameterError, "the rope selection holds no marker of the stationary prefix")
        return chosen


@dataclass(frozen=True)
class SeparatedTracks:
    """Rope and actor traces of one session (3.4.5).

    ``rope`` and ``actor`` share the same ``unused`` data (locations in
    neither), so rope samples + actor samples + unused = every input location.
    ``structure`` indexes ``rope.traces`` columns.
    """

    rope: TrackResult
    actor: TrackResult
    structure: RopeStructure
    body_links: tuple[np.ndarray, np.ndarray] = (np.zeros((0, 2), dtype=np.int64), np.zeros(0))
    """((K, 2) actor-trace columns, (K,) metres): each actor trace's nearest actor traces in the prefix."""


# an actor marker's two nearest markers in the T pose are mostly on its own limb segment, so their
# distances hold while it moves (a body is piecewise rigid); both must hold to find a lost trace again
BODY_LINKS = 2


def combined_traces(rope: LabeledTraces, actor: LabeledTraces, structure: RopeStructure) -> tuple[LabeledTraces, RopeStructure]:
    """Rope and actor traces in one array ordered by id, and the rope structure (over ``rope``'s columns) over its columns."""
    ids = np.concatenate([rope.ids, actor.ids])
    order = np.argsort(ids, kind="stable")
    traces = LabeledTraces(
        positions=np.concatenate([rope.positions, actor.positions], axis=1)[:, order],
        provenance=np.concatenate([rope.provenance, actor.provenance], axis=1)[:, order],
        meta=rope.meta, ids=ids[order],
    )
    column_of = np.empty(len(ids), dtype=np.int64)
    column_of[order] = np.arange(len(ids))  # column of the k-th concatenated trace
    return traces, RopeStructure(ropes=tuple(column_of[r] for r in structure.ropes), rest_lengths=structure.rest_lengths)


def _body_links(means: np.ndarray, columns: np.ndarray, n_links: int = BODY_LINKS) -> tuple[np.ndarray, np.ndarray]:
    """Each actor trace's ``n_links`` nearest actor traces in the prefix: ((K, 2) columns, (K,) distances, m)."""
    if len(columns) < 2:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    k = min(n_links + 1, len(columns))
    distance, nearest = cKDTree(means[columns]).query(means[columns], k=k)
    pairs = np.column_stack([np.repeat(columns, k - 1), columns[nearest[:, 1:].ravel()]])
    return pairs, distance[:, 1:].ravel()


def track_rope_and_actor(
    frames: UnlabeledFrames,
    params: TrackParams,
    selection: RopeSelection,
    *,
    direction_weights: tuple[float, float] = (1.0, 1.0),
    reverse: bool = False,
    progress: Callable[[int], None] | None = None,
) -> SeparatedTracks:
    """Track rope markers through noise with temporary markers and the actor's markers as plain traces (3.4.5).

    With ``params.consensus`` the tracking runs for each of
    :meth:`TrackParams.consensus_variants` (in one lockstep pass) and keeps
    the samples all agree on (:func:`nrusd.track.tracker.agree_sources`).

    Parameters
    ----------
    frames : UnlabeledFrames
        Raw cloud of rope, actor and noise; the prefix is stationary (T pose, rope hanging).
    params : TrackParams
    selection : RopeSelection
        Which prefix traces are rope markers.
    direction_weights : (float, float)
        Eq. 3.7 ``alpha``, ``beta`` of the structural estimate ``N``.
    reverse : bool
        Process in reverse time (3.5); results are in forward time.
    progress : callable, optional

    Returns
    -------
    SeparatedTracks
    """
    work, permutation, n_prefix, clusters = start_tracking(frames, params, reverse)
    ids = np.arange(clusters.n_traces)
    is_rope = selection.select(ids, clusters.means)
    structure = structure_from_rest(clusters.means, np.nonzero(is_rope)[0], params)
    if progress is not None:
        progress(n_prefix)
    links = _body_links(clusters.means, np.nonzero(~is_rope)[0])
    runs = track_from_prefix(work, params.consensus_variants(), clusters.source, clusters.means,
                             temporary=StructuralEstimate(structure, clusters.n_traces, *direction_weights,
                                                          emit_temporary=True),
                             # among an actor's markers a lost rope trace finds look-alikes everywhere: found again
                             # only between two found neighbours (jump rope seeds 1-12: 9 -> 11 of 12 >= 99 %)
                             segments=structure.segments(), anchor_both_sides=True,
                             # an actor trace lost for long is found again where its prefix neighbours' distances
                             # hold (jump rope seeds 1-12: actor samples +10 %, rope seed 9 90.96 -> 100 %)
                             body_links=links,
                             # a rope end in a hand is anchored beside the hand's marker once it holds (jump rope
                             # seeds 1-8: the tracker's rope recall 0.430 -> 0.487, accuracy 99.956 % or better)
                             held_ends=(*structure.end_segments(), np.nonzero(~is_rope)[0]), progress=progress)
    source, temporary, is_temporary = runs[0]
    disputed = np.zeros(0, dtype=np.int64)
    if len(runs) > 1:
        source, disputed = agree_sources(np.stack([run[0] for run in runs]), work.n_points)
        # a rope trace keeps a marker in every frame (3.4.5): where the labelings disagree, the first
        # one's location stands in as a temporary marker, and the input location stays unused
        dropped = (source < 0) & (runs[0][0] >= 0) & is_rope[None, :]
        temporary, is_temporary = temporary.copy(), is_temporary | dropped
        temporary[dropped] = work.positions[runs[0][0][dropped]]
    rope_columns, actor_columns = np.nonzero(is_rope)[0], np.nonzero(~is_rope)[0]
    results = []
    for mine, theirs in ((rope_columns, actor_columns), (actor_columns, rope_columns)):
        used_elsewhere = np.zeros(work.n_points, dtype=bool)
        other = source[:, theirs]
        used_elsewhere[other[other >= 0]] = True
        result = assemble_result(work, source[:, mine], n_prefix, ids=ids[mine], temporary_positions=temporary[:, mine],
                                 is_temporary=is_temporary[:, mine], extra_used=used_elsewhere)
        result = replace(result, disputed=disputed)
        results.append(replace(in_forward_time(result, permutation, frames), disputed=permutation[disputed])
                       if reverse else result)
    column_in_rope = np.full(clusters.n_traces, -1, dtype=np.int64)
    column_in_rope[rope_columns] = np.arange(len(rope_columns))
    rope_structure = RopeStructure(ropes=tuple(column_in_rope[r] for r in structure.ropes),
                                   rest_lengths=structure.rest_lengths)
    column_in_actor = np.full(clusters.n_traces, -1, dtype=np.int64)
    column_in_actor[actor_columns] = np.arange(len(actor_columns))
    return SeparatedTracks(rope=results[0], actor=results[1], structure=rope_structure,
                           body_links=(column_in_actor[links[0]], links[1]))


def hand_rigid_runs_to_actor(
    rope: LabeledTraces,
    actor: LabeledTraces,
    body_links: tuple[np.ndarray, np.ndarray],
    tolerance: float,
    min_run: int,
) -> tuple[LabeledTraces, LabeledTraces, int]:
    """Give a lost actor trace the run of a rope trace that keeps to its body links (3.4.5).

    A rope trace lost near the actor can be found again on an actor marker
    whose own trace is lost: the ribbon's first marker hangs from the
    wand's tip, and as the wand turns while its middle marker is hidden,
    its trace stays behind. Where a rope trace's samples lie at the actor
    marker's distances from all its body-link neighbours that are present
    (at least two), each within ``tolerance`` of the distance in the prefix,
    for ``min_run`` frames in a row while the actor trace is missing, they
    are that marker: they move to the actor trace (``Provenance.SWAPPED``)
    and the rope trace gets a gap there for 3.4.3 and 3.4.4. A rigid body
    keeps those distances exactly; a rope marker hanging beside it does not
    (ribbon rig: the wand's middle marker 0.250 m from both ends throughout,
    the ribbon's first marker 0.12-0.15 m and 0.36-0.46 m from them).

    Returns
    -------
    (rope traces, actor traces, number of samples moved)
    """
    pairs, distance = body_links
    rope_positions, rope_provenance = rope.positions.copy(), rope.provenance.copy()
    actor_positions, actor_provenance = actor.positions.copy(), actor.provenance.copy()
    n_moved = 0
    for a in np.unique(pairs[:, 0]).tolist():
        links = np.nonzero(pairs[:, 0] == a)[0]
        neighbours, lengths = pairs[links, 1], distance[links]
        seen = ~np.isnan(actor_positions[:, neighbours, 0])  # (F, L)
        # frames the actor trace is missing in, with two links or more to check a rope sample by
        frames = np.nonzero(np.isnan(actor_positions[:, a, 0]) & (seen.sum(axis=1) >= 2))[0]
        if len(frames) < min_run:
            continue
        # (F, R): every present link's length from the rope sample within tolerance
        span = norms(rope_positions[frames, :, None] - actor_positions[frames][:, None, neighbours])
        holds = np.zeros((rope.n_frames, rope.n_markers), dtype=bool)
        holds[frames] = np.where(seen[frames, None, :], np.abs(span - lengths) <= tolerance * lengths, True).all(axis=2)
        for r in range(rope.n_markers):
            column = np.concatenate([[False], holds[:, r], [False]])
            starts, stops = np.nonzero(column[1:] & ~column[:-1])[0], np.nonzero(~column[1:] & column[:-1])[0]
            for start, stop in zip(starts.tolist(), stops.tolist()):
                if stop - start < min_run or not np.isnan(actor_positions[start:stop, a, 0]).all():
                    continue  # short, or the actor trace took another run meanwhile
                actor_positions[start:stop, a] = rope_positions[start:stop, r]
                actor_provenance[start:stop, a] = Provenance.SWAPPED
                rope_positions[start:stop, r] = np.nan
                rope_provenance[start:stop, r] = Provenance.MISSING
                n_moved += stop - start
    return (rope.replace(positions=rope_positions, provenance=rope_provenance),
            actor.replace(positions=actor_positions, provenance=actor_provenance), n_moved)
