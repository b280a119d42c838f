"""Second round of clustering: forward-differencing tracking (dissertation 3.4.1, Fig. 3.3).

After the stationary prefix has fixed the number and rest positions of the
markers (:mod:`nrusd.track.clustering`), every later frame is labeled by
predicting each trace's location with forward differencing of order ``s``
(eq. 3.1-3.2, :mod:`nrusd.track.forward_difference`), searching the
neighbourhood of the prediction (a distance matrix, or a KD-tree for large
frames), and assigning the nearest provisional location. A location
claimed by several traces stays with the closest trace; the others get a
gap. Locations no trace takes are unused data (3.4.4 may add them back later).

Two options go beyond the seed and are off by default, because on the
rigs they do not beat it (``tools/bench_track.py --accuracy``):
``adaptive_order`` picks per trace and frame the order 1..s whose recent
predictions erred least, and ``assignment="conflicts"`` lets the traces
that claim a shared location share out their neighbourhoods by a Hungarian
assignment among themselves, instead of giving all but the closest a gap.

Given the rope structure (from the prefix clusters, :func:`nrusd.track.pipeline.label_ropes`),
the second round goes beyond the seed, using only the seed's own
assumptions: a match that would stretch a rope segment (eq. 3.4) is
refused; a trace lost for long is found again only next to a found
neighbour; and optionally (``bridge_gaps``) a trace in a gap is searched
for at eq. 3.10's blend of its velocity and its rope neighbours (3.4.5
without temporary markers).
A trace found again restarts its differences from that sample.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Protocol, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from nrusd.capture.model import LabeledTraces, Provenance, UnlabeledFrames
from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.rope.structure import RopeStructure
from nrusd.track.clustering import (
    PrefixClusters,
    cluster_stationary_prefix,
    keep_closest,
)
from nrusd.track.forward_difference import MAX_ORDER, weight_table
from nrusd.track.structure import StructuralEstimate

# samples that are an input location, as measured or moved unchanged by repair (swaps 3.4.2, unused data 3.4.4)
CAPTURED_CODES = (Provenance.MEASURED, Provenance.SWAPPED, Provenance.RECOVERED_UNUSED)

ASSIGNMENTS = ("nearest", "conflicts", "optimal")
# Beyond two frames of dead reckoning an acceleration term only amplifies the
# jitter of the last samples, so a trace in a gap extrapolates at most its velocity.
COAST_ORDER = 2


@dataclass(frozen=True)
class TrackParams:
    """Parameters of clustering and tracking (3.4.1) and of rope-structure inference (3.4)."""

    gamma: tuple[float, float, float] = field(
        default=(0.02, 0.02, 0.02),  # 3.4.1 gamma: allowed movement per axis during the prefix, m
        metadata={"help": "3.4.1 gamma: max movement of a marker along x, y, z during the stationary prefix, metres"})
    min_points: int = field(
        default=0,  # 3.4.1 minPoints; 0 = a quarter of the prefix frames, the ratio of Fig. 4.9
        metadata={"help": "3.4.1 minPoints: locations a prefix trace needs to be kept; 0 = a quarter of the prefix"})
    duplicate_distance: float = field(
        default=0.008,  # 2.4.1 split duplicates lie "slightly" apart (rigs: 2-5 mm); markers (>= 9 mm) cannot be closer
        metadata={"help": "of two prefix traces closer than this (metres), only the fuller is kept (split duplicates, "
                          "2.4.1); 0 = keep both"})
    order: int = field(
        default=2,  # eq. 3.1-3.2 s; 2 = constant velocity, the most robust to jitter at 100 Hz
        metadata={"help": "eq. 3.1-3.2: forward-differencing order s (1 hold, 2 velocity, 3 acceleration); "
                          "with adaptive_order the highest order a trace may use"})
    adaptive_order: bool = field(
        default=False,  # 3.4.1 fixes s per session; per-trace choice is an extension (see order_residual_decay)
        metadata={"help": "choose per trace and frame the order 1..order whose recent predictions erred least"})
    order_residual_decay: float = field(
        default=0.3,  # newest residual's weight: the mean spans about the last 3 frames (30 ms at 100 Hz)
        metadata={"help": "with adaptive_order: weight of the newest squared prediction residual in the running mean"})
    search_radius: float = field(
        default=0.04,  # Fig. 3.3 neighbourhood of D_j^i, m; half the ~8 cm marker spacing of a rope
        metadata={"help": "Fig. 3.3: radius of the neighbourhood searched around a predicted location, metres"})
    gap_radius_growth: float = field(
        default=0.1,  # the prediction drifts while a trace coasts through a gap; grow the neighbourhood
        metadata={"help": "growth of the search radius per frame a trace has been in a gap (fraction)"})
    max_coast_frames: int = field(
        default=10,  # 0.1 s at 100 Hz; beyond it a lost trace waits where it was last seen
        metadata={"help": "frames a trace in a gap keeps extrapolating its velocity before holding still"})
    stationary_seconds: float = field(
        default=1.0,  # 3.4.1: "stationary for approximately one second"
        metadata={"help": "3.4.1: length of the stationary prefix, seconds"})
    assignment: str = field(
        default="nearest",  # Fig. 3.3; measured best on the dangling-ropes rig (tools/bench_track.py)
        metadata={"help": "nearest (Fig. 3.3 rule, the seed's: a shared location stays with the closest trace), "
                          "conflicts (the traces sharing a location share out their neighbourhoods by a "
                          "Hungarian assignment) or optimal (Hungarian assignment of all traces)"})
    consensus: bool = field(
        default=True,  # extension, see agree_on; 14 dangling-ropes runs: accuracy 98.45 % -> 99.86 %, recall 86 -> 79 %
        metadata={"help": "steered pass (3.4): label with three variants of the second round and keep only the "
                          "samples they agree on; the others become unused data for 3.4.4"})
    bridge_gaps: bool = field(
        default=False,  # eq. 3.10 for every rope trace in a gap: more recall, but measured less accurate on the rigs
        metadata={"help": "steer the search for a marker in a gap by its rope neighbours (eq. 3.10)"})
    stretch_gate: float = field(
        default=0.15,  # eq. 3.4 alpha, [0.1, 0.15]: a rope does not stretch, so such a match is wrong
        metadata={"help": "eq. 3.4: refuse a match that stretches a rope segment beyond (1 + this) x rest; 0 = off"})
    hang_weight: float = field(
        default=0.5,  # 3.3: ropes hang vertically in the prefix, so vertical neighbours link first
        metadata={"help": "weight of vertical distance when grouping prefix markers into ropes (1 = isotropic)"})
    n_ropes: int = field(
        default=0,  # 3.4: number of ropes; 0 = split where markers are farther apart than rope_link_distance
        metadata={"help": "number of ropes in the scene; 0 = infer from rope_link_distance"})
    rope_link_distance: float = field(
        default=0.16,  # m, after hang_weight: vertical neighbours up to 0.32 m apart, side by side up to 0.16 m
        metadata={"help": "largest rest distance between neighbouring markers on one rope, metres"})

    def __post_init__(self) -> None:
        gamma = tuple(float(g) for g in np.atleast_1d(self.gamma))
        require(len(gamma) == 3 and all(np.isfinite(g) and g > 0 for g in gamma), ParameterError,
                f"gamma must be three positive lengths in metres, got {self.gamma!r}")
        object.__setattr__(self, "gamma", gamma)
        require(self.min_points >= 0, ParameterError, f"min_points must be >= 0, got {self.min_points}")
        require(np.isfinite(self.duplicate_distance) and self.duplicate_distance >= 0, ParameterError,
                f"duplicate_distance must be a length >= 0, got {self.duplicate_distance}")
        require(1 <= self.order <= MAX_ORDER, ParameterError, f"order must be 1..{MAX_ORDER}, got {self.order}")
        require(np.isfinite(self.order_residual_decay) and 0 < self.order_residual_decay <= 1, ParameterError,
                f"order_residual_decay must be in (0, 1], got {self.order_residual_decay}")
        require(np.isfinite(self.search_radius) and self.search_radius > 0, ParameterError,
                f"search_radius must be a positive length, got {self.search_radius}")
        require(np.isfinite(self.gap_radius_growth) and self.gap_radius_growth >= 0, ParameterError,
                f"gap_radius_growth must be >= 0, got {self.gap_radius_growth}")
        require(self.max_coast_frames >= 0, ParameterError, f"max_coast_frames must be >= 0, got {self.max_coast_frames}")
        require(np.isfinite(self.stationary_seconds) and self.stationary_seconds > 0, ParameterError,
                f"stationary_seconds must be positive, got {self.stationary_seconds}")
        require(self.assignment in ASSIGNMENTS, ParameterError,
                f"assignment must be one of {', '.join(ASSIGNMENTS)}, got {self.assignment!r}")
        require(np.isfinite(self.stretch_gate) and self.stretch_gate >= 0, ParameterError,
                f"stretch_gate must be >= 0, got {self.stretch_gate}")
        require(np.isfinite(self.hang_weight) and self.hang_weight > 0, ParameterError,
                f"hang_weight must be positive, got {self.hang_weight}")
        require(self.n_ropes >= 0, ParameterError, f"n_ropes must be >= 0, got {self.n_ropes}")
        require(np.isfinite(self.rope_link_distance) and self.rope_link_distance > 0, ParameterError,
                f"rope_link_distance must be a positive length, got {self.rope_link_distance}")

    def consensus_variants(self) -> tuple[TrackParams, ...]:
        """The parameter sets whose labelings :func:`agree_on` combines (just ``self`` without ``consensus``).

        ``self``, the same with the neighbouring order (3 for 2, else 2) and
        the same with the other conflict rule (``conflicts`` for ``nearest``,
        else ``nearest``): variants whose rare wrong choices (3.6) fall on
        different frames.
        """
        if not self.consensus:
            return (self,)
        other_order = 3 if self.order == 2 else 2
        other_rule = "conflicts" if self.assignment == "nearest" else "nearest"
        return (self, replace(self, order=other_order), replace(self, assignment=other_rule))

    def stationary_frame_count(self, rate: float, n_frames: int) -> int:
        """Frames in the stationary prefix at ``rate`` Hz, at least 1 and at most ``n_frames``."""
        return int(min(max(round(self.stationary_seconds * rate), 1), n_frames))

    def min_points_for(self, n_prefix: int) -> int:
        """minPoints for a prefix of ``n_prefix`` frames (resolves the 0 default)."""
        return self.min_points if self.min_points else max(1, n_prefix // 4)


@dataclass(frozen=True)
class TrackResult:
    """Labeled traces and what was left over.

    Parameters
    ----------
    traces : LabeledTraces
        One trace per prefix cluster, provenance MEASURED or MISSING (and
        TEMPORARY for rope traces tracked through an actor scene, 3.4.5).
        Trace ids are the prefix cluster numbers: unique, and a marker keeps
        its id for the whole session.
    unused : UnlabeledFrames
        Every input location in no trace (noise, ghosts, missed markers),
        with the input's labels if it had any;
        ``traces`` measured samples + ``unused.n_points == frames.n_points``.
    stationary_frames : int
        Length of the stationary prefix (at the end of the session when ``reverse``).
    source : (F, M) int64
        Index into the input ``frames.positions`` of every measured sample; -1 elsewhere.
    unused_source : (U,) int64
        Index into the input ``frames.positions`` of every unused location.
    reverse : bool
        The session was processed in reverse time (3.5): the prefix is the last frames.
    disputed : (D,) int64
        Indices into the input of unused locations that :func:`agree_on`'s
        labelings contradict each other on (a subset of ``unused_source``).
    """

    traces: LabeledTraces
    unused: UnlabeledFrames
    stationary_frames: int
    source: np.ndarray
    unused_source: np.ndarray
    reverse: bool = False
    disputed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def stationary_slice(self) -> slice:
        """The frames of the stationary prefix (or suffix, in reverse time)."""
        n = self.traces.n_frames
        return slice(n - self.stationary_frames, n) if self.reverse else slice(0, self.stationary_frames)


class TemporaryMarkerModel(Protocol):
    """What the tracker needs to keep traces alive with temporary markers (3.4.5)."""

    enabled: np.ndarray  # (M,) bool: traces bridged through gaps by eq. 3.10
    emit_temporary: bool  # output the bridged locations as temporary markers (else they stay gaps)

    def observe(self, located: np.ndarray, matched: np.ndarray) -> None:
        """Called every frame with the (M, 3) locations and the (M,) mask of traces that found one."""

    def estimate(self, located: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """(len(rows), 3) structure-based location N (eq. 3.5-3.8) of traces ``rows``; NaN where unknown.

        ``located`` (M, 3) holds this frame's locations where found, the predictions elsewhere.
        """

    def repeated(self, n_copies: int) -> TemporaryMarkerModel:
        """The same model, fresh, over ``n_copies`` copies of the traces stacked side by side (lockstep variants)."""


@dataclass
class _TrackState:
    """Per-trace state carried from frame to frame."""

    history: np.ndarray  # (S, M, 3): history[w - 1] = location w frames ago (measured, or predicted in a gap)
    n_history: np.ndarray  # (M,) int: how many history rows hold a location
    gap_length: np.ndarray  # (M,) int: frames since the last measured location
    n_temporary: np.ndarray  # (M,) int: consecutive temporary markers (3.4.5)
    residual: np.ndarray | None = None  # (S, M): running mean squared miss of the order-(s + 1) prediction, m^2


def reverse_frames(frames: UnlabeledFrames) -> tuple[UnlabeledFrames, np.ndarray]:
    """The capture in reverse time order (3.5) and, per reversed point, its index in ``frames``."""
    frame_of_point = frames.frame_of_point()
    permutation = np.argsort(-frame_of_point, kind="stable")
    reversed_frames = UnlabeledFrames(
        positions=frames.positions[permutation],
        frame_offsets=np.concatenate([[0], np.cumsum(frames.counts[::-1])]),
        meta=frames.meta,
        labels=None if frames.labels is None else frames.labels[permutation],
    )
    return reversed_frames, permutation


def unused_frames(frames: UnlabeledFrames, is_used: np.ndarray) -> tuple[UnlabeledFrames, np.ndarray]:
    """The locations of ``frames`` where ``is_used`` (P,) is False, as a capture, and their indices."""
    index = np.nonzero(~is_used)[0]
    counts = np.bincount(frames.frame_of_point()[index], minlength=frames.n_frames)
    unused = UnlabeledFrames(
        positions=frames.positions[index],
        frame_offsets=np.concatenate([[0], np.cumsum(counts)]),
        meta=frames.meta,
        labels=None if frames.labels is None else frames.labels[index],
    )
    return unused, index


def _predict_adaptive(state: _TrackState, table: np.ndarray, max_coast_frames: int):
    """Every order's prediction (eq. 3.1-3.2) and, per trace, that of the order that erred least lately.

    An extension of 3.4.1, where one order ``s`` serves the whole session: a
    rope hanging still is best held (order 1), a swinging one extrapolated
    (order 2), a struck one needs its acceleration (order 3) -- and in one
    session each marker passes through all three. The order whose running
    mean squared miss (``state.residual``) is smallest is used; orders
    beyond a trace's history, beyond :data:`COAST_ORDER` in a gap, and any
    but 1 after ``max_coast_frames`` of gap are not eligible; ties go to the higher order.

    Returns
    -------
    candidates : (S, M, 3) float64
        ``candidates[s - 1]`` is the order-``s`` prediction (eq. 3.1-3.2).
    predicted : (M, 3) float64
        The chosen prediction of every trace.
    """
    n_orders, n_traces = state.residual.shape
    candidates = np.einsum("sw,wmk->smk", table[1:], state.history)
    limit = np.minimum(state.n_history, n_orders)
    coasting = state.gap_length > 0
    limit[coasting] = np.minimum(limit[coasting], COAST_ORDER)
    limit[state.gap_length > max_coast_frames] = 1
    eligible = np.arange(1, n_orders + 1)[:, None] <= limit[None, :]
    # ties go to the higher order: every order predicts alike for a still marker, and
    # at the onset of motion (equal misses so far) the higher order follows it sooner
    orders = n_orders - np.argmin(np.where(eligible, state.residual, np.inf)[::-1], axis=0)
    return candidates, candidates[orders - 1, np.arange(n_traces)]


def _update_residuals(state: _TrackState, candidates: np.ndarray, current: np.ndarray, matched: np.ndarray,
                      decay: float) -> None:
    """Fold this frame's miss of every order's prediction into ``state.residual``, in place.

    Only traces found in this frame and the previous one count: across a gap
    the history holds predictions, and their miss says nothing about the order.
    """
    followed = matched & (state.gap_length == 0)
    if not followed.any():
        return
    miss = candidates[:, followed] - current[None, followed]
    valid = np.arange(1, len(candidates) + 1)[:, None] <= state.n_history[None, followed]
    old = state.residual[:, followed]
    state.residual[:, followed] = np.where(valid, (1 - decay) * old + decay * np.einsum("smk,smk->sm", miss, miss), old)


class FrameLocations:
    """One frame's locations, searched for the nearest free one to each prediction (Fig. 3.3 neighbourhoods).

    A frame of a rope session holds tens of locations: a distance matrix
    against the predictions costs less than building a KD-tree, so frames
    with up to :attr:`DENSE_PAIRS` trace-location pairs are searched densely
    and larger ones with ``scipy.spatial.cKDTree``.
    """

    # measured, build + one query (cdist vs cKDTree): 25 vs 72 us at 55 traces x 60 locations, 140 vs 172 us
    # at 200 x 200, 289 vs 166 us at 300 x 300 (one core, Dec 2026)
    DENSE_PAIRS = 60_000

    def __init__(self, locations: np.ndarray, n_traces: int) -> None:
        self.locations = locations
        self.tree = None
        if len(locations) * n_traces > self.DENSE_PAIRS:
            # one leaf, no balancing: the fastest tree to build for one query round
            self.tree = cKDTree(locations, leafsize=64, balanced_tree=False, compact_nodes=False)

    def nearest(self, predicted: np.ndarray, bound: float, taken: np.ndarray | None = None):
        """(distance, index) of the nearest location not ``taken`` to each of ``predicted (Q, 3)``.

        Where none lies within ``bound`` metres the distance is inf and the
        index ``len(locations)``, as ``cKDTree.query`` reports it.
        """
        n_locations = len(self.locations)
        if self.tree is None:
            squared = cdist(predicted, self.locations, "sqeuclidean")
            if taken is not None:
                squared[:, taken] = np.inf
            nearest = np.argmin(squared, axis=1)
            distance = np.sqrt(np.maximum(squared[np.arange(len(predicted)), nearest], 0.0))
            outside = ~(distance <= bound)
            distance[outside], nearest[outside] = np.inf, n_locations
            return distance, nearest
        if taken is None:
            return self.tree.query(predicted, distance_upper_bound=bound)
        k = min(4, n_locations)  # the nearest free location is among the few nearest
        distance, nearest = self.tree.query(predicted, k=k, distance_upper_bound=bound)
        distance, nearest = distance.reshape(len(predicted), k), nearest.reshape(len(predicted), k)
        free = nearest < n_locations
        free[free] = ~taken[nearest[free]]
        first = np.argmax(free, axis=1)
        rows = np.arange(len(predicted))
        found = free[rows, first]
        return np.where(found, distance[rows, first], np.inf), np.where(found, nearest[rows, first], n_locations)


def _match_nearest(frame: FrameLocations, predicted: np.ndarray, radius: np.ndarray,
                   candidates: np.ndarray | None = None, taken: np.ndarray | None = None, resolve: bool = False):
    """Fig. 3.3: each candidate trace takes its nearest location within its radius; conflicts go to the closest.

    ``candidates`` (default all traces) are the traces that search;
    locations already ``taken`` are skipped. With ``resolve`` (``assignment
    = "conflicts"``, an extension of Fig. 3.3) a trace that loses a shared
    location may still take another one in its neighbourhood: the traces
    claiming shared locations are given the locations within their radii
    that no other trace claims by a minimum-total-distance (Hungarian)
    assignment among themselves only.
    Returns (trace indices, location indices) of the matches.
    """
    if candidates is not None:
        predicted, radius = predicted[candidates], radius[candidates]
    distance, nearest = frame.nearest(predicted, float(radius.max()), taken)
    ok = distance <= radius
    trace_index = np.nonzero(ok)[0] if candidates is None else candidates[ok]
    return _settle_claims(frame, trace_index, nearest[ok], distance[ok], predicted[ok], radius[ok], taken, resolve)


def _settle_claims(frame: FrameLocations, trace_index: np.ndarray, point_index: np.ndarray, distance: np.ndarray,
                   predicted: np.ndarray, radius: np.ndarray, taken: np.ndarray | None, resolve: bool):
    """Fig. 3.3's conflict rule on claims ``trace_index -> point_index`` (C,) at ``distance`` from ``predicted (C, 3)``.

    See :func:`_match_nearest`; returns the (trace indices, location indices) that stand.
    """
    claims = np.bincount(point_index, minlength=1)
    if claims.max(initial=0) <= 1:
        return trace_index, point_index  # no location claimed twice (the usual frame)
    if not resolve:
        keep = keep_closest(point_index, distance)
        return trace_index[keep], point_index[keep]
    shared = claims[point_index] > 1
    alone = np.zeros(len(frame.locations), dtype=bool)
    alone[point_index[~shared]] = True
    if taken is not None:
        alone |= taken
    rivals = trace_index[shared]
    offset = frame.locations[None, :, :] - predicted[shared][:, None, :]
    cost = np.sqrt(np.einsum("ijk,ijk->ij", offset, offset))
    allowed = (cost <= radius[shared][:, None]) & ~alone[None, :]
    # a disallowed pair costs more than any set of allowed ones, so it is chosen only when forced (and then dropped)
    rows, cols = linear_sum_assignment(np.where(allowed, cost, 1.0 + cost[allowed].sum()))
    good = allowed[rows, cols]
    return (np.concatenate([trace_index[~shared], rivals[rows[good]]]),
            np.concatenate([point_index[~shared], cols[good]]))


def _match_optimal(frame: FrameLocations, predicted: np.ndarray, radius: np.ndarray,
                   candidates: np.ndarray | None = None, taken: np.ndarray | None = None):
    """Minimum-total-distance one-to-one assignment within the same neighbourhoods (Hungarian)."""
    candidates = np.arange(len(predicted)) if candidates is None else candidates
    locations = frame.locations
    cost = np.linalg.norm(predicted[candidates, None, :] - locations[None, :, :], axis=2)
    allowed = cost <= radius[candidates, None]
    if taken is not None:
        allowed &= ~taken[None, :]
    # out-of-neighbourhood pairs cost more than any allowed set of pairs, so they are taken only when forced
    big = 1.0 + float(cost[allowed].sum()) if allowed.any() else 1.0
    rows, cols = linear_sum_assignment(np.where(allowed, cost, big))
    ok = allowed[rows, cols]
    return candidates[rows[ok]], cols[ok]


def _drop_stretched(point_of: np.ndarray, locations: np.ndarray, predicted: np.ndarray, pairs: np.ndarray,
                    limit: np.ndarray, only: np.ndarray | None = None) -> None:
    """Undo assignments that would stretch a rope segment (eq. 3.4), in place.

    Of the two ends of a stretched segment, the one farther from its
    prediction loses its location (it is the likelier wrong match); with
    ``only``, just those traces may lose theirs (the other end was accepted before).
    """
    a, b = pairs[:, 0], pairs[:, 1]
    both = (point_of[a] >= 0) & (point_of[b] >= 0)
    if not both.any():
        return
    a, b, limit = a[both], b[both], limit[both]
    pa, pb = locations[point_of[a]], locations[point_of[b]]
    stretched = np.einsum("ij,ij->i", pa - pb, pa - pb) > limit
    if not stretched.any():
        return
    a, b, pa, pb = a[stretched], b[stretched], pa[stretched], pb[stretched]
    miss_a = np.einsum("ij,ij->i", pa - predicted[a], pa - predicted[a])
    miss_b = np.einsum("ij,ij->i", pb - predicted[b], pb - predicted[b])
    if only is None:
        suspect = np.where(miss_a >= miss_b, a, b)
    else:  # pairs of two earlier-accepted ends were checked before and are not stretched
        suspect = np.where(np.isin(a, only), a, b)
    point_of[suspect] = -1


def _drop_unanchored(point_of: np.ndarray, is_lost: np.ndarray, pairs: np.ndarray) -> None:
    """A trace lost for long may only take a location next to a found rope neighbour, in place.

    Its prediction has drifted, so a location near it is as likely another
    lost marker; a found neighbour (checked by the stretch gate) anchors it.
    A trace on no rope (an actor's) has no anchor and stays lost: measured on
    the jump rope (seeds 1-3), letting actor traces re-acquire raised their
    coverage from 75-88 % to 94-97 % but their accuracy fell to 98.5 % on one seed.
    """
    candidates = is_lost & (point_of >= 0)
    if not candidates.any():
        return
    found = point_of >= 0
    anchors = (np.bincount(pairs[:, 0], found[pairs[:, 1]], minlength=len(point_of))
               + np.bincount(pairs[:, 1], found[pairs[:, 0]], minlength=len(point_of)))
    point_of[candidates & (anchors == 0)] = -1


# parameters the variants of one lockstep pass may differ in; the loop shares all the others
VARIANT_FIELDS = ("order", "assignment")


def _check_variants(variants: Sequence[TrackParams]) -> None:
    require(len(variants) >= 1, ParameterError, "tracking needs at least one parameter set")
    shared = [replace(v, **{name: getattr(variants[0], name) for name in VARIANT_FIELDS}) for v in variants]
    require(all(v == shared[0] for v in shared), ParameterError,
            f"trackers run together may differ only in {' and '.join(VARIANT_FIELDS)}")


def _match_variants(frame: FrameLocations, predicted: np.ndarray, radius: np.ndarray, rules: tuple[str, ...],
                    n_traces: int) -> tuple[np.ndarray, np.ndarray]:
    """Fig. 3.3 for ``len(rules)`` variants' stacked traces at once: (trace indices, location indices).

    Trace ``v * n_traces + j`` is trace ``j`` of variant ``v``; each variant
    may take a location once. One nearest-location search serves every
    variant; where two traces of a variant claim one location, that
    variant's rule settles it (:func:`_settle_claims`); the optimal rule
    runs on its own (:func:`_match_optimal`).
    """
    distance, nearest = frame.nearest(predicted, float(radius.max()))
    ok = distance <= radius
    trace_index, point_index, distance = np.nonzero(ok)[0], nearest[ok], distance[ok]
    variant = trace_index // n_traces
    key = variant * len(frame.locations) + point_index
    shared = np.bincount(key)[key] > 1
    own_rule = [v for v, rule in enumerate(rules) if rule == "optimal" or (rule == "conflicts" and shared[variant == v].any())]
    if not (shared.any() or own_rule):
        return trace_index, point_index
    by_own_rule = np.zeros(len(rules), dtype=bool)
    by_own_rule[own_rule] = True
    by_own_rule = by_own_rule[variant]
    # the nearest rule of Fig. 3.3, for every variant at once: of the traces sharing a location, the closest keeps it
    contested = np.nonzero(shared & ~by_own_rule)[0]
    keep = ~shared & ~by_own_rule
    keep[contested[keep_closest(key[contested], distance[contested])]] = True
    traces, points = [trace_index[keep]], [point_index[keep]]
    for v in own_rule:
        if rules[v] == "optimal":
            t, q = _match_optimal(frame, predicted, radius, np.arange(v * n_traces, (v + 1) * n_traces))
        else:
            mine = variant == v
            t = trace_index[mine]
            t, q = _settle_claims(frame, t, point_index[mine], distance[mine], predicted[t], radius[t], None, resolve=True)
        traces.append(t)
        points.append(q)
    return np.concatenate(traces), np.concatenate(points)


def _match_one(rule: str, frame: FrameLocations, predicted: np.ndarray, radius: np.ndarray, candidates: np.ndarray,
               taken: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ``candidates``' matches by one variant's assignment ``rule``, skipping ``taken`` locations."""
    if rule == "optimal":
        return _match_optimal(frame, predicted, radius, candidates, taken)
    return _match_nearest(frame, predicted, radius, candidates, taken, resolve=rule == "conflicts")


def track_from_prefix(
    frames: UnlabeledFrames,
    variants: Sequence[TrackParams],
    initial_source: np.ndarray,
    initial_means: np.ndarray,
    *,
    temporary: TemporaryMarkerModel | None = None,
    segments: tuple[np.ndarray, np.ndarray] | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
    """Label every frame after the prefix by forward-differencing prediction (second round, 3.4.1).

    Several trackers that differ only in prediction order and conflict rule
    (:meth:`TrackParams.consensus_variants`) run in lockstep: their traces
    are stacked side by side and every frame is predicted, searched and
    gated for all of them at once, each keeping its own state and its own
    claims on the frame's locations. The result of each is the same as
    tracking with it alone; the per-frame cost is shared.

    Parameters
    ----------
    frames : UnlabeledFrames
        The capture, in processing order.
    variants : sequence of TrackParams
        The trackers; they may differ only in :data:`VARIANT_FIELDS`.
    initial_source : (n_prefix, M) int64
        Prefix labeling from the first round (-1 for a gap).
    initial_means : (M, 3) float64
        Prefix mean of every trace, metres (stands in for prefix gaps).
    temporary : TemporaryMarkerModel, optional
        Bridges its ``enabled`` traces through gaps by predicting
        ``F = alpha V + (1 - alpha) N`` (eq. 3.10), and outputs those
        locations as temporary markers if it says so (3.4.5).
    segments : ((S, 2) int, (S,) float), optional
        Rope segments as trace-column pairs and their rest lengths, metres;
        a match that would stretch one beyond ``1 + stretch_gate`` times
        its rest length (eq. 3.4) is refused.
    progress : callable, optional
        Called with the number of frames done since the last call.

    Returns
    -------
    list of (source, temporary_positions, is_temporary), one per variant
        ``source (F, M) int64``: index into ``frames.positions`` of every
        measured sample, -1 elsewhere; ``temporary_positions (F, M, 3)``
        temporary markers (3.4.5), NaN elsewhere, and ``is_temporary (F, M)``
        bool, both None unless ``temporary`` emits them.
    """
    _check_variants(variants)
    params = variants[0]
    n_prefix, n_traces = initial_source.shape
    n_variants, n_frames = len(variants), frames.n_frames
    n_all = n_variants * n_traces
    order_of = np.repeat([v.order for v in variants], n_traces)  # (V M,) each stacked trace's order s
    max_order = int(order_of.max())
    rules = tuple(v.assignment for v in variants)
    source = np.full((n_frames, n_all), -1, dtype=np.int64)
    source[:n_prefix] = np.tile(initial_source, n_variants)
    emit = temporary is not None and temporary.emit_temporary
    temporary_positions = np.full((n_frames, n_all, 3), np.nan) if emit else None
    is_temporary = np.zeros((n_frames, n_all), dtype=bool) if emit else None
    # Seed the history with the prefix's last samples; the prefix is stationary, so its mean fills gaps.
    history = np.empty((max_order, n_all, 3))
    for w in range(1, max_order + 1):
        row = initial_source[max(n_prefix - w, 0)]
        history[w - 1] = np.tile(np.where((row >= 0)[:, None], frames.positions[np.maximum(row, 0)], initial_means),
                                 (n_variants, 1))
    state = _TrackState(history=history, n_history=order_of.copy(), gap_length=np.zeros(n_all, np.int64),
                        n_temporary=np.zeros(n_all, np.int64),
                        residual=np.zeros((max_order, n_all)) if params.adaptive_order else None)
    table = weight_table(max_order)
    if temporary is not None:
        temporary = temporary.repeated(n_variants)
    enabled = temporary.enabled if temporary is not None else np.zeros(n_all, dtype=bool)
    gate = None
    if segments is not None and len(segments[0]) and params.stretch_gate > 0:
        # squared limits, compared with squared lengths; the pairs repeat in every variant's block
        pairs = np.concatenate([segments[0] + v * n_traces for v in range(n_variants)])
        gate = (pairs, np.tile(((1.0 + params.stretch_gate) * segments[1]) ** 2, n_variants))
    offsets, positions = frames.frame_offsets, frames.positions
    step = max(1, (n_frames - n_prefix) // 100)
    base_radius = np.full(n_all, params.search_radius)
    growth = params.search_radius * params.gap_radius_growth
    for i in range(n_prefix, n_frames):
        lo, hi = offsets[i], offsets[i + 1]
        locations = positions[lo:hi]
        gap_length = state.gap_length
        in_gap = gap_length > 0
        if state.residual is not None:
            candidates, predicted = _predict_adaptive(state, table, params.max_coast_frames)
        else:
            orders = np.minimum(state.n_history, order_of)
            if in_gap.any():
                orders[in_gap] = np.minimum(orders[in_gap], COAST_ORDER)
                orders[gap_length > params.max_coast_frames] = 1
            # eq. 3.1-3.2 per trace; the history is always finite here and every order >= 1
            predicted = np.einsum("ms,smk->mk", table[orders], state.history)
        # the prediction drifts while a trace coasts through a gap: its neighbourhood grows
        radius = base_radius + growth * np.minimum(gap_length, params.max_coast_frames) if in_gap.any() else base_radius
        point_of = np.full(n_all, -1, dtype=np.int64)  # this frame's location of each trace
        frame = None
        if hi > lo:
            frame = FrameLocations(locations, n_all)
            trace_index, point_index = _match_variants(frame, predicted, radius, rules, n_traces)
            point_of[trace_index] = point_index
            if gate is not None:
                _drop_stretched(point_of, locations, predicted, *gate)
                _drop_unanchored(point_of, gap_length > params.max_coast_frames, gate[0])
        matched = point_of >= 0
        current = np.where(matched[:, None], locations[point_of], np.nan) if frame is not None else np.full((n_all, 3), np.nan)
        next_history = predicted
        need = enabled & ~matched
        if need.any():
            state.n_temporary[need] += 1
            # eq. 3.10 with alpha = 1 / (consecutive temporaries) is F = V on a gap's first frame,
            # which already found nothing; blend, and search again, from the second frame on
            rows = np.nonzero(need & (state.n_temporary > 1))[0]
            if len(rows):
                alpha = 1.0 / state.n_temporary[rows, None]
                located = np.where(matched[:, None], current, predicted)
                structural = temporary.estimate(located, rows)
                blend = np.where(np.isfinite(structural), alpha * predicted[rows] + (1 - alpha) * structural,
                                 predicted[rows])
                next_history = predicted.copy()
                next_history[rows] = blend
                # a blend close to V would only repeat the search that failed
                moved = np.einsum("ij,ij->i", blend - predicted[rows], blend - predicted[rows]) > (0.25 * radius[rows]) ** 2
                retry = rows[moved]
                if frame is not None and len(retry):
                    found_by = []
                    for v in np.unique(retry // n_traces):
                        block = slice(v * n_traces, (v + 1) * n_traces)
                        taken = np.zeros(hi - lo, dtype=bool)
                        taken[point_of[block][matched[block]]] = True
                        trace_index, point_index = _match_one(rules[v], frame, next_history, radius,
                                                              retry[retry // n_traces == v], taken)
                        point_of[trace_index] = point_index
                        found_by.append(trace_index)
                    if gate is not None:
                        _drop_stretched(point_of, locations, next_history, *gate, only=np.concatenate(found_by))
                        _drop_unanchored(point_of, gap_length > params.max_coast_frames, gate[0])
                    found = retry[point_of[retry] >= 0]
                    matched[found] = True
                    current[found] = locations[point_of[found]]
            if emit:
                still = need & ~matched
                temporary_positions[i, still] = next_history[still]
                is_temporary[i, still] = True
        if temporary is not None:
            temporary.observe(current, matched)
        source[i] = np.where(matched, lo + point_of, -1)
        if state.residual is not None:
            _update_residuals(state, candidates, current, matched, params.order_residual_decay)
        state.n_temporary[matched] = 0
        state.history[1:] = state.history[:-1]
        state.history[0] = np.where(matched[:, None], current, next_history)
        # a trace found again after a gap restarts its differences: the predicted samples
        # in its history would give it a false velocity
        state.n_history = np.where(matched & in_gap, 1, np.minimum(state.n_history + 1, order_of))
        state.gap_length = np.where(matched, 0, gap_length + 1)
        if progress is not None and (i - n_prefix) % step == step - 1:
            progress(step)
    blocks = [slice(v * n_traces, (v + 1) * n_traces) for v in range(n_variants)]
    return [(source[:, b], None if not emit else temporary_positions[:, b], None if not emit else is_temporary[:, b])
            for b in blocks]


def assemble_result(
    frames: UnlabeledFrames,
    source: np.ndarray,
    n_prefix: int,
    *,
    ids: np.ndarray | None = None,
    temporary_positions: np.ndarray | None = None,
    is_temporary: np.ndarray | None = None,
    extra_used: np.ndarray | None = None,
) -> TrackResult:
    """Traces and unused data from a labeling ``source (F, M)`` of ``frames`` (in processing order).

    ``extra_used`` (P,) bool marks locations that belong to traces kept elsewhere (e.g. actor traces)
    so they are not counted as unused here.
    """
    present = source >= 0
    positions = np.full(source.shape + (3,), np.nan)
    positions[present] = frames.positions[source[present]]
    provenance = np.where(present, Provenance.MEASURED, Provenance.MISSING).astype(np.uint8)
    if is_temporary is not None:
        positions[is_temporary] = temporary_positions[is_temporary]
        provenance[is_temporary] = Provenance.TEMPORARY
    is_used = np.zeros(frames.n_points, dtype=bool) if extra_used is None else extra_used.copy()
    is_used[source[present]] = True
    unused, unused_source = unused_frames(frames, is_used)
    traces = LabeledTraces(positions=positions, provenance=provenance, meta=frames.meta, ids=ids)
    return TrackResult(traces=traces, unused=unused, stationary_frames=n_prefix, source=source,
                       unused_source=unused_source)


def _contradicted(sources: np.ndarray, n_points: int) -> np.ndarray:
    """Input locations that labelings ``sources (V, F, M)`` contradict each other on.

    A location is contradicted when two labelings give it to different
    traces, or give its trace a different location in that frame; a
    labeling that leaves the trace a gap there does not contradict.
    """
    present = sources >= 0
    highest = sources.max(axis=0)
    lowest = np.where(present, sources, n_points).min(axis=0)
    split = (highest >= 0) & (lowest != highest)  # (F, M): two labelings, two locations
    contradicted = np.zeros(n_points, dtype=bool)
    contradicted[sources[present & split[None]]] = True
    variant, frame, column = np.nonzero(present)
    location = sources[variant, frame, column]
    first_trace = np.full(n_points, -1, dtype=np.int64)
    first_trace[location[::-1]] = column[::-1]  # the trace the first labeling to take it gave it to
    contradicted[location[first_trace[location] != column]] = True
    return np.nonzero(contradicted)[0]


def agree_on(results: list[TrackResult], frames: UnlabeledFrames) -> TrackResult:
    """The labeling that every one of ``results`` (of the same ``frames``, same prefix) gives.

    A deliberate extension of 3.4.1: a forward-differencing tracker goes
    wrong where markers pass close or a lost trace is found again (3.6),
    and a wrong choice carries on as a swap for many frames. Trackers that
    differ in prediction order or conflict rule make such choices at
    different frames, so a sample all of them give to the same trace is
    rarely wrong; a location they disagree on is left to the unused data,
    which 3.4.4 adds back where the rope structure supports it.

    Parameters
    ----------
    results : list of TrackResult
        Labelings of ``frames`` whose prefix clusters (trace columns) are the same.
    frames : UnlabeledFrames
        The capture, in forward time.

    Returns
    -------
    TrackResult
        Measured samples only where all ``results`` agree; every other
        location is unused, and those they contradict each other on are ``disputed``.
    """
    require(len({result.source.shape for result in results}) == 1, ParameterError,
            "labelings to combine must follow the same prefix traces")
    source, disputed = agree_sources(np.stack([result.source for result in results]), frames.n_points)
    first = results[0]
    return replace(assemble_result(frames, source, first.stationary_frames), reverse=first.reverse, disputed=disputed)


def agree_sources(sources: np.ndarray, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """The samples all labelings ``sources (V, F, M)`` share, and the locations they contradict each other on.

    Returns
    -------
    source : (F, M) int64
        ``sources[0]`` where every labeling gives the same location, -1 elsewhere.
    disputed : (D,) int64
        Indices (< ``n_points``) of locations two labelings give to different
        traces, or whose trace another labeling gives another location.
    """
    source = np.where((sources == sources[0]).all(axis=0), sources[0], -1)
    return source, _contradicted(sources, n_points)


def in_forward_time(result: TrackResult, permutation: np.ndarray, frames: UnlabeledFrames) -> TrackResult:
    """Turn a result computed on :func:`reverse_frames` output back into forward time."""
    source = result.source[::-1]
    source = np.where(source >= 0, permutation[np.maximum(source, 0)], -1)
    traces = result.traces.replace(positions=result.traces.positions[::-1],
                                   provenance=result.traces.provenance[::-1], meta=frames.meta)
    is_used = np.ones(frames.n_points, dtype=bool)
    is_used[permutation[result.unused_source]] = False
    unused, unused_source = unused_frames(frames, is_used)
    return TrackResult(traces=traces, unused=unused, stationary_frames=result.stationary_frames, source=source,
                       unused_source=unused_source, reverse=True)


def check_trackable(frames: UnlabeledFrames) -> None:
    """Refuse captures that cannot be tracked, with a message naming the problem."""
    require(frames.n_points > 0, CaptureContentError, "the capture has no marker locations in any frame")
    require(frames.n_frames >= 2, CaptureContentError, "tracking needs at least two frames")


def start_tracking(
    frames: UnlabeledFrames, params: TrackParams, reverse: bool
) -> tuple[UnlabeledFrames, np.ndarray | None, int, PrefixClusters]:
    """Check the capture, reverse it if asked (3.5) and cluster its stationary prefix (3.4.1, first round).

    Returns
    -------
    (work, permutation, n_prefix, clusters)
        The capture in processing order; per point of ``work`` its index in
        ``frames`` (None when not reversed); the number of prefix frames; the
        prefix traces.
    """
    check_trackable(frames)
    work, permutation = reverse_frames(frames) if reverse else (frames, None)
    n_prefix = params.stationary_frame_count(frames.rate, frames.n_frames)
    clusters = cluster_stationary_prefix(work, n_prefix, np.asarray(params.gamma), params.min_points_for(n_prefix),
                                         params.duplicate_distance)
    return work, permutation, n_prefix, clusters


def track_markers(
    frames: UnlabeledFrames,
    params: TrackParams = TrackParams(),
    *,
    reverse: bool = False,
    structure: RopeStructure | None = None,
    consensus: bool = False,
    progress: Callable[[int], None] | None = None,
) -> TrackResult:
    """Label an unlabeled capture into marker traces (3.4.1: both rounds of clustering).

    Parameters
    ----------
    frames : UnlabeledFrames
        The raw point cloud, metres. Its first ``params.stationary_seconds``
        (its last, with ``reverse``) must be stationary.
    params : TrackParams
    reverse : bool
        Process in reverse time (3.5, e.g. a rope that drops and comes to rest);
        the result is still in forward time.
    structure : RopeStructure, optional
        Ropes over the prefix traces (as numbered by a previous run on the same
        input): bridges gaps (eq. 3.10) and refuses stretching matches (eq. 3.4).
    consensus : bool
        Track with each of ``params.consensus_variants()`` (in one lockstep
        pass) and keep the samples they all agree on (:func:`agree_sources`);
        the locations they contradict each other on are the result's ``disputed``.
    progress : callable, optional
        Called with the number of frames processed since the last call.

    Returns
    -------
    TrackResult
    """
    work, permutation, n_prefix, clusters = start_tracking(frames, params, reverse)
    bridge = segments = None
    if structure is not None:
        # Deliberate extension of the seed: 3.4.1 lets a trace jump to a marker of another rope
        # and leaves a trace in a gap to its own stale velocity. With the rope structure known
        # (from the prefix clusters, or the user) stretching matches are refused, and with bridge_gaps
        # the search for a trace in a gap follows eq. 3.10 as in 3.4.5 -- the trace keeps a gap,
        # no temporary marker, for 3.4.3 to fill.
        require(all(int(r.max(initial=-1)) < clusters.n_traces for r in structure.ropes), ParameterError,
                f"the rope structure names trace columns beyond the {clusters.n_traces} prefix traces")
        segments = structure.segments()
        if params.bridge_gaps:
            bridge = StructuralEstimate(structure, clusters.n_traces)
    if progress is not None:
        progress(n_prefix)
    variants = params.consensus_variants() if consensus else (params,)
    runs = track_from_prefix(work, variants, clusters.source, clusters.means, temporary=bridge,
                             segments=segments, progress=progress)
    source, disputed = runs[0][0], np.zeros(0, dtype=np.int64)
    if len(runs) > 1:
        source, disputed = agree_sources(np.stack([run[0] for run in runs]), work.n_points)
    result = replace(assemble_result(work, source, n_prefix), disputed=disputed)
    if not reverse:
        return result
    return replace(in_forward_time(result, permutation, frames), disputed=np.sort(permutation[disputed]))


@dataclass(frozen=True)
class LabelingScores:
    """Labeling accuracy against the true marker of every input location.

    ``accuracy`` is the share of measured trace samples that come from the
    true marker their trace stands for (each trace stands for the marker
    supplying most of its samples); ``recall`` is the share of the true
    markers' locations that ended up in their marker's trace.
    """

    accuracy: float
    recall: float
    n_measured: int
    n_correct: int
    marker_of_trace: np.ndarray  # (M,) int64, -1 for a trace of ghosts only

    def as_dict(self) -> dict:
        return {"accuracy": self.accuracy, "recall": self.recall, "n_measured": self.n_measured,
                "n_correct": self.n_correct}


def score_labeling(source: np.ndarray, labels: np.ndarray) -> LabelingScores:
    """Score a labeling ``source (F, M)`` (indices into the input) against ``labels (P,)`` (-1 ghost)."""
    present = source >= 0
    trace_of_sample = np.broadcast_to(np.arange(source.shape[1]), source.shape)[present]
    label_of_sample = labels[source[present]]
    n_labels = int(max(labels.max(initial=-1), label_of_sample.max(initial=-1))) + 2
    votes = np.zeros((source.shape[1], n_labels), dtype=np.int64)
    np.add.at(votes, (trace_of_sample, label_of_sample + 1), 1)  # column 0 counts ghosts
    marker_of_trace = votes.argmax(axis=1) - 1
    correct = (label_of_sample == marker_of_trace[trace_of_sample]) & (label_of_sample >= 0)
    n_measured = int(present.sum())
    n_true = int((labels >= 0).sum())
    return LabelingScores(
        accuracy=float(correct.sum() / n_measured) if n_measured else 0.0,
        recall=float(correct.sum() / n_true) if n_true else 0.0,
        n_measured=n_measured,
        n_correct=int(correct.sum()),
        marker_of_trace=marker_of_trace,
    )


def match_source(traces: LabeledTraces, frames: UnlabeledFrames) -> np.ndarray:
    """(F, M) int64 index into ``frames.positions`` of every trace sample copied from the input, -1 elsewhere.

    Repairs move input locations between traces (swaps, 3.4.2) and from the
    unused data into traces (3.4.4) without changing them, so an exact
    match of frame and coordinates recovers where each sample came from.
    """
    copied = np.isin(traces.provenance, CAPTURED_CODES)
    frame_index, column = np.nonzero(copied)
    keys = np.concatenate([
        np.column_stack([frames.frame_of_point().astype(np.float64), frames.positions]),
        np.column_stack([frame_index.astype(np.float64), traces.positions[frame_index, column]]),
    ])
    is_input = np.arange(len(keys)) < frames.n_points
    # sort input and trace rows together: a copied sample lands next to the input row it equals
    order = np.lexsort(keys.T[::-1])
    ordered = keys[order]
    new_group = np.concatenate([[True], np.any(ordered[1:] != ordered[:-1], axis=1)])
    group = np.cumsum(new_group) - 1
    input_of_group = np.full(group[-1] + 1 if len(group) else 0, -1, dtype=np.int64)
    input_rows = is_input[order]
    input_of_group[group[input_rows]] = order[input_rows]
    source = np.full(traces.provenance.shape, -1, dtype=np.int64)
    found = input_of_group[group[~input_rows]]
    trace_rows = order[~input_rows] - frames.n_points
    source[frame_index[trace_rows], column[trace_rows]] = found
    return source
