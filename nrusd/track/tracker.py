"""Second round of clustering: forward-differencing tracking (dissertation 3.4.1, Fig. 3.3).

After the stationary prefix has fixed the number and rest positions of the
markers (:mod:`nrusd.track.clustering`), every later frame is labeled by
predicting each trace's location with forward differencing of order ``s``
(eq. 3.1-3.2, :mod:`nrusd.track.forward_difference`), searching the
neighbourhood of the prediction, and assigning the nearest provisional
location (the frame loop is compiled: :mod:`nrusd.track.frame_loop`). A location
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
refused, unless trading locations with the suspect's neighbour on the
other side fits the rope (two neighbours swapped as it folded, 3.4.2:
dangling-ropes seed 12 98.8 -> 99.98 %); a trace in a gap for longer than
the small gaps of 3.4.3 (``anchor_after_frames``) is found again only next to a found
neighbour; and (``bridge_gaps``) a trace in a gap is searched for at eq.
3.10's blend of its velocity and its rope neighbours (3.4.5 without
temporary markers) -- by default from the gap's start only in the first of
the consensus labelings (``consensus_bridge``), whose finds then contradict
the others' latches, and in the others once velocity alone has lost the
marker (``bridge_when_lost``). Once a rope's end has swung about the
fixed point it hangs from (a bar or hook: its samples on one sphere about
a point straight above where it hung at rest), that point is one more
rope neighbour: the end is refused off its sphere (a rope whose traces
slid one marker along it keeps every segment's length), is anchored by
it, is found again anywhere on it when the rope is lost from its end
down, and gives its neighbour eq. 3.7's second direction.
A trace found again restarts its differences from that sample.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from nrusd.capture.model import LabeledTraces, Provenance, UnlabeledFrames
from nrusd.errors import CaptureContentError, ParameterError, require
from nrusd.rope.structure import (
    HELD_SHARE,
    MIN_HELD_SAMPLES,
    RopeStructure,
    hanging_point,
    held_point,
)
from nrusd.track.clustering import PrefixClusters, cluster_stationary_prefix
from nrusd.track.forward_difference import MAX_ORDER, weight_table
from nrusd.track.frame_loop import track_frames
from nrusd.track.structure import StructuralEstimate
from nrusd.vectors import norms

# samples that are an input location, as measured or moved unchanged by repair (swaps 3.4.2, unused data 3.4.4)
CAPTURED_CODES = (Provenance.MEASURED, Provenance.SWAPPED, Provenance.RECOVERED_UNUSED)

ASSIGNMENTS = ("nearest", "conflicts", "optimal")  # the order of nrusd.track.frame_loop's rule codes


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
    anchor_after_frames: int = field(
        default=4,  # 3.4.3: gaps under 5 frames are small; beyond them the prediction alone is not trusted
        metadata={"help": "frames in a gap after which a rope trace is found again only next to a found rope "
                          "neighbour (with the rope structure; an actor's trace, after max_coast_frames, only where the "
                          "distances to its nearest actor markers in the prefix hold)"})
    fold_lookback: int = field(
        default=30,  # 0.3 s at 100 Hz: a rope end folded onto its neighbour stretched the rope 18 frames after they passed
        metadata={"help": "frames back a fold's exchange of two rope neighbours may move, to where they came closest "
                          "(3.4.2: the stretch shows after the swap)"})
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
        # eq. 3.10 in every tracker of the consensus: dangling-ropes seeds 1-100, rope recall 0.872 -> 0.920 but
        # 94 -> 83 seeds >= 99.9 %: trackers that all bridge share their wrong finds, and the consensus keeps them
        default=False,
        metadata={"help": "steer the search for a marker in a gap by its rope neighbours (eq. 3.10)"})
    consensus_bridge: bool = field(
        default=True,  # dangling-ropes seeds 1-20: 16 -> 18 of 20 at >= 99.9 %, worst 97.24 -> 98.51 % (tools/bench_track.py)
        metadata={"help": "with consensus: the first labeling bridges gaps (eq. 3.10), so a lost marker it finds again "
                          "and another labeling gave to a wrong trace is disputed, not kept"})
    bridge_when_lost: bool = field(
        # dangling-ropes seeds 1-100 at 10 s: rope recall 0.874 -> 0.921, 94 -> 90 seeds >= 99.9 % (worst 99.636 ->
        # 99.717 %); seeds 1-8 at 60 s: recall 0.548 -> 0.884, accuracy 99.899 % or better. From 5 frames: 82 seeds,
        # from 30: 88
        default=True,
        metadata={"help": "with the rope structure: eq. 3.10 steers the search for a rope marker in a gap for longer "
                          "than max_coast_frames in every labeling, not only those that bridge gaps (velocity alone "
                          "has lost it by then)"})
    stretch_gate: float = field(
        default=0.15,  # eq. 3.4 alpha, [0.1, 0.15]: a rope does not stretch, so such a match is wrong
        metadata={"help": "eq. 3.4: refuse a match that stretches a rope segment beyond (1 + this) x rest; 0 = off"})
    bent_rest_ratio: float = field(
        default=0.6,  # the jump rope's lowest segment is 0.49 of the others at rest; straight ropes' are all alike
        metadata={"help": "a segment shorter at rest than this share of its rope's median segment hangs bent: its rest "
                          "length is the median (a U-shaped rope); 0 = prefix lengths as they are"})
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
        require(self.anchor_after_frames >= 0, ParameterError,
                f"anchor_after_frames must be >= 0, got {self.anchor_after_frames}")
        require(self.max_coast_frames >= 0, ParameterError, f"max_coast_frames must be >= 0, got {self.max_coast_frames}")
        require(self.fold_lookback >= 0, ParameterError, f"fold_lookback must be >= 0, got {self.fold_lookback}")
        require(np.isfinite(self.stationary_seconds) and self.stationary_seconds > 0, ParameterError,
                f"stationary_seconds must be positive, got {self.stationary_seconds}")
        require(self.assignment in ASSIGNMENTS, ParameterError,
                f"assignment must be one of {', '.join(ASSIGNMENTS)}, got {self.assignment!r}")
        require(np.isfinite(self.stretch_gate) and self.stretch_gate >= 0, ParameterError,
                f"stretch_gate must be >= 0, got {self.stretch_gate}")
        require(np.isfinite(self.bent_rest_ratio) and 0 <= self.bent_rest_ratio < 1, ParameterError,
                f"bent_rest_ratio must be in [0, 1), got {self.bent_rest_ratio}")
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
        different frames. With ``consensus_bridge`` the first of them bridges
        gaps (eq. 3.10): it finds a lost marker again by its rope neighbours
        where the others, going by velocity alone, can give that marker to a
        trace of another rope that passed close (a latch); there the
        labelings contradict each other.
        """
        if not self.consensus:
            return (self,)
        other_order = 3 if self.order == 2 else 2
        other_rule = "conflicts" if self.assignment == "nearest" else "nearest"
        first = replace(self, bridge_gaps=self.bridge_gaps or self.consensus_bridge)
        return (first, replace(self, order=other_order), replace(self, assignment=other_rule))

    def bridge_start(self) -> int:
        """Frames into a gap from which eq. 3.10 steers a rope trace: 0 with ``bridge_gaps``, -1 never."""
        if self.bridge_gaps:
            return 0
        return self.max_coast_frames if self.bridge_when_lost else -1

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


# parameters the variants of one lockstep pass may differ in; the loop shares all the others
VARIANT_FIELDS = ("order", "assignment", "bridge_gaps")


def _check_variants(variants: Sequence[TrackParams]) -> None:
    require(len(variants) >= 1, ParameterError, "tracking needs at least one parameter set")
    shared = [replace(v, **{name: getattr(variants[0], name) for name in VARIANT_FIELDS}) for v in variants]
    require(all(v == shared[0] for v in shared), ParameterError,
            f"trackers run together may differ only in {' and '.join(VARIANT_FIELDS)}")


PIVOT_REFIT_CHUNKS = 5  # a fit every 5 % of the take: 20 per rope end, each from at most PIVOT_SAMPLES
PIVOT_SAMPLES = 1000
PIVOT_SWING = 0.5  # first rest lengths an end swings before its sphere is trusted; dangling-ropes rig: within 4 s


def _fit_pivots(pivots: np.ndarray, holder: np.ndarray, ends: np.ndarray, rests: np.ndarray, source: np.ndarray,
                positions: np.ndarray, at_rest: np.ndarray, alpha: float) -> None:
    """Refit, in place, the fixed point ``pivots (N, 4)`` of every rope end in ``ends`` (NaN where it fails).

    From the end's found samples in motion so far (``source (F, N)`` into
    ``positions``, the prefix left out), at most :data:`PIVOT_SAMPLES` of
    them evenly spread, and where it hung in the prefix (``at_rest (N,
    3)``). A short arc fits a sphere too tight (dangling-ropes seed 74, 2.4 s
    in: radius 0.11 m for 0.2), so the fit is redone as the end swings on;
    a point the tracker gave up (radius -inf) stays given up, and an end
    with a ``holder (N,)`` has its point there (:func:`_find_holders`).
    """
    for end, rest in zip(ends, rests):
        if pivots[end, 3] == -np.inf or holder[end] >= 0:  # given up (nrusd.track.frame_loop._drop_off_pivot), or held
            continue
        found = source[:, end][source[:, end] >= 0]
        found = found[::max(1, len(found) // PIVOT_SAMPLES)]
        hanging = hanging_point(positions[found], float(rest), alpha, min_swing=PIVOT_SWING * rest, rest=at_rest[end])
        pivots[end] = np.nan if hanging is None else (*hanging[0], hanging[1])


RECENT_FRAMES = 4 * MIN_HELD_SAMPLES  # the frames an end's holder search looks at first


def _steady_lately(source: np.ndarray, positions: np.ndarray, recent: np.ndarray, end: int, candidates: np.ndarray,
                   rest: float, alpha: float) -> np.ndarray:
    """(K,) bool: the ``candidates`` that keep their distance to rope trace ``end`` over its ``recent`` found frames.

    As :func:`nrusd.rope.structure.held_point` asks of a holder from its
    grip on: :data:`~nrusd.rope.structure.HELD_SHARE` of the frames both
    are found in within ``alpha`` of the median distance, at most twice
    ``rest``. A first test over few frames, so that the full one looks at
    only a hand's markers.
    """
    rows = source[recent][:, candidates]  # (R, K)
    seen = rows >= 0
    distance = np.where(seen, norms(positions[source[recent, end]][:, None] - positions[np.maximum(rows, 0)]), np.nan)
    steady = seen.any(axis=0)
    median = np.full(len(candidates), np.inf)
    median[steady] = np.nanmedian(distance[:, steady], axis=0)
    holds = np.abs(distance / median - 1.0) <= alpha
    return steady & (median <= 2.0 * rest) & (holds.sum(axis=0) >= HELD_SHARE * seen.sum(axis=0))


def _find_holders(holder: np.ndarray, held_radius: np.ndarray, pivots: np.ndarray, ends: np.ndarray, rests: np.ndarray,
                  candidates: np.ndarray, n_traces: int, source: np.ndarray, positions: np.ndarray, alpha: float) -> None:
    """Give, in place, each rope end in ``ends`` that hangs from no fixed point the trace holding it, if one does.

    ``holder (N,)``/``held_radius (N,)`` as in
    :func:`nrusd.track.frame_loop.track_frames`; ``candidates (M,)`` the
    columns of the traces on no rope (an actor's) in each labeling's block of
    M. From the end's found samples so far
    (``source (F, N)``, at most :data:`PIVOT_SAMPLES` of them evenly
    spread), if it was found :data:`~nrusd.rope.structure.MIN_HELD_SAMPLES`
    times in the last :data:`RECENT_FRAMES`, among the candidates within
    twice its rest length of its last sample and steady about it lately
    (:func:`_steady_lately`),
    :func:`nrusd.rope.structure.held_point` finds the holder: a rope
    end carried by a hand has no fixed point to hang from. The search goes
    on while the end is held, as a nearer holder needs longer to show its
    grip (jump rope rig seed 3: the wrist marker holds from 0.65 s after the
    prefix, the finger from 1 s, and only the finger holds throughout).
    """
    first_recent = max(len(source) - RECENT_FRAMES, 0)
    recently_found = (source[first_recent:, ends] >= 0).T  # (H, R)
    for end, rest, found in zip(ends, rests, recently_found):
        if holder[end] < 0 and np.isfinite(pivots[end, 3]):  # hangs from a fixed point
            continue
        recent = np.nonzero(found)[0][-MIN_HELD_SAMPLES:] + first_recent
        if len(recent) < MIN_HELD_SAMPLES:
            continue
        near = candidates + end - end % n_traces  # in the end's labeling
        last = source[recent[-1], near]
        near = near[(last >= 0) & (norms(positions[last] - positions[source[recent[-1], end]]) <= 2.0 * rest)]
        if len(near):
            near = near[_steady_lately(source, positions, recent, end, near, rest, alpha)]
        if not len(near):
            continue
        found = np.nonzero(source[:, end] >= 0)[0]
        found = found[::max(1, len(found) // PIVOT_SAMPLES)]
        samples = positions[source[found, end]]
        rows = source[found][:, near]
        holders = np.where((rows >= 0)[..., None], positions[np.maximum(rows, 0)], np.nan)
        held = held_point(samples, holders, float(rest), alpha)
        if held is not None:
            holder[end], held_radius[end] = near[held.holder], held.radius


def track_from_prefix(
    frames: UnlabeledFrames,
    variants: Sequence[TrackParams],
    initial_source: np.ndarray,
    initial_means: np.ndarray,
    *,
    temporary: StructuralEstimate | None = None,
    segments: tuple[np.ndarray, np.ndarray] | None = None,
    anchor_both_sides: bool = False,
    body_links: tuple[np.ndarray, np.ndarray] | None = None,
    bridge_starts: Sequence[int] | None = None,
    hanging_ends: tuple[np.ndarray, np.ndarray] | None = None,
    held_ends: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
    """Label every frame after the prefix by forward-differencing prediction (second round, 3.4.1).

    Several trackers that differ only in prediction order and conflict rule
    (:meth:`TrackParams.consensus_variants`) run in lockstep: their traces
    are stacked side by side and every frame is predicted, searched and
    gated for all of them at once, each keeping its own state and its own
    claims on the frame's locations. The result of each is the same as
    tracking with it alone; the per-frame cost is shared. The frame loop
    itself is compiled (:func:`nrusd.track.frame_loop.track_frames`).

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
    temporary : StructuralEstimate, optional
        Bridges its rope traces through gaps by predicting
        ``F = alpha V + (1 - alpha) N`` (eq. 3.10), and outputs those
        locations as temporary markers if it says so (3.4.5).
    segments : ((S, 2) int, (S,) float), optional
        Rope segments as trace-column pairs and their rest lengths, metres;
        a match that would stretch one beyond ``1 + stretch_gate`` times
        its rest length (eq. 3.4) is refused.
    anchor_both_sides : bool
        A rope trace found again after ``anchor_after_frames`` needs both
        rope neighbours found (one at a rope end), not just one.
    body_links : ((K, 2) int, (K,) float), optional
        Pairs of traces on no rope (an actor's) and their prefix distances,
        metres: such a trace lost for ``max_coast_frames`` is found again
        only where the distances to all its linked traces are within
        ``stretch_gate`` of the prefix's (both ways: a body does not
        stretch or shrink); without links it is not found again.
    bridge_starts : sequence of int, optional
        Per variant, the frames into a gap from which ``temporary`` steers a
        rope trace (:meth:`TrackParams.bridge_start`); 0 for all when None.
    hanging_ends : ((H,) int, (H,) float), optional
        Rope end trace columns and their first segments' rest lengths, metres:
        once an end has swung about a fixed point it hangs from
        (:func:`_fit_pivots`, every :data:`PIVOT_REFIT_CHUNKS` hundredths
        of the take), a location off that sphere is refused and the point
        anchors the end (:func:`nrusd.track.frame_loop._drop_off_pivot`).
    held_ends : ((H,) int, (H,) float, (K,) int), optional
        Rope end trace columns, their end segments' rest lengths, metres,
        and the columns of the traces that may hold them (an actor's): an
        end without a fixed point, once a trace keeps its distance to it
        (:func:`_find_holders`, every hundredth of the take), is anchored
        on that sphere about the trace wherever the trace is found.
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
    order_of = np.repeat([v.order for v in variants], n_traces).astype(np.int64)  # (V M,) each stacked trace's order s
    max_order = int(order_of.max())
    rules = np.array([ASSIGNMENTS.index(v.assignment) for v in variants], dtype=np.int64)
    source = np.full((n_frames, n_all), -1, dtype=np.int64)
    source[:n_prefix] = np.tile(initial_source, n_variants)
    emit = temporary is not None and temporary.emit_temporary
    temporary_positions = np.full((n_frames if emit else 0, n_all, 3), np.nan)
    is_temporary = np.zeros((n_frames if emit else 0, n_all), dtype=bool)
    # Seed the history with the prefix's last samples; the prefix is stationary, so its mean fills gaps.
    history = np.empty((max_order, n_all, 3))
    for w in range(1, max_order + 1):
        row = initial_source[max(n_prefix - w, 0)]
        history[w - 1] = np.tile(np.where((row >= 0)[:, None], frames.positions[np.maximum(row, 0)], initial_means),
                                 (n_variants, 1))
    n_history, gap_length, n_temporary = order_of.copy(), np.zeros(n_all, np.int64), np.zeros(n_all, np.int64)
    residual = np.zeros((max_order, n_all))  # running mean squared miss of each order (adaptive_order), m^2
    temporary = (temporary or StructuralEstimate(RopeStructure(ropes=(), rest_lengths=()), n_traces)).repeated(
        n_variants, bridge_starts)
    pairs, limits = np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    if segments is not None and len(segments[0]) and params.stretch_gate > 0:
        # squared limits, compared with squared lengths; the pairs repeat in every variant's block
        pairs = np.concatenate([segments[0] + v * n_traces for v in range(n_variants)]).astype(np.int64)
        limits = np.tile(((1.0 + params.stretch_gate) * segments[1]) ** 2, n_variants)
    segments_of = np.full((n_all, 2), -1, dtype=np.int64)  # the (at most two) rope segments at each trace
    for e, (a, b) in enumerate(pairs):
        for t in (a, b):
            segments_of[t, int(segments_of[t, 0] >= 0)] = e
    links, link_limits = np.zeros((0, 2), dtype=np.int64), np.zeros((0, 2))
    if body_links is not None and len(body_links[0]):
        links = np.concatenate([body_links[0] + v * n_traces for v in range(n_variants)]).astype(np.int64)
        tolerance = params.stretch_gate
        link_limits = np.tile(np.column_stack([((1 - tolerance) * body_links[1]) ** 2,
                                               ((1 + tolerance) * body_links[1]) ** 2]), (n_variants, 1))
    n_segments = (segments_of >= 0).sum(axis=1)
    anchors_needed = n_segments if anchor_both_sides else np.minimum(n_segments, 1)
    n_links = np.bincount(links.ravel(), minlength=n_all)
    anchors_needed = np.where(n_segments > 0, anchors_needed, n_links)
    table = weight_table(max_order)
    pivots = np.full((n_all, 4), np.nan)  # (centre, radius) of the fixed point each rope end hangs from
    refused = np.zeros(n_all, dtype=np.int64)  # each end's locations refused off that sphere in a row
    ends, end_rests = (np.zeros(0, dtype=np.int64), np.zeros(0)) if hanging_ends is None else hanging_ends
    ends = np.concatenate([np.asarray(ends, dtype=np.int64) + v * n_traces for v in range(n_variants)])
    end_rests = np.tile(end_rests, n_variants)
    at_rest = np.tile(initial_means, (n_variants, 1))
    holder, held_radius = np.full(n_all, -1, dtype=np.int64), np.full(n_all, np.nan)  # each end's holder, its distance
    held, held_rests, may_hold = np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0, dtype=np.int64)
    if held_ends is not None:
        held = np.concatenate([np.asarray(held_ends[0], dtype=np.int64) + v * n_traces for v in range(n_variants)])
        held_rests, may_hold = np.tile(held_ends[1], n_variants), np.asarray(held_ends[2], dtype=np.int64)
    step = max(1, (n_frames - n_prefix) // 100)
    for chunk, start in enumerate(range(n_prefix, n_frames, step)):
        stop = min(start + step, n_frames)
        if len(pairs) and chunk % PIVOT_REFIT_CHUNKS == PIVOT_REFIT_CHUNKS - 1:
            _fit_pivots(pivots, holder, ends, end_rests, source[n_prefix:start], frames.positions, at_rest,
                        params.stretch_gate)
        if len(pairs) and len(held) and len(may_hold):
            _find_holders(holder, held_radius, pivots, held, held_rests, may_hold, n_traces, source[n_prefix:start],
                          frames.positions, params.stretch_gate)
        track_frames(start, stop, frames.positions, frames.frame_offsets, history, n_history, gap_length, n_temporary,
                     residual, params.adaptive_order, order_of, table, rules, n_traces,
                     params.search_radius, params.search_radius * params.gap_radius_growth, params.max_coast_frames,
                     params.anchor_after_frames, params.fold_lookback,
                     params.order_residual_decay, pairs, limits, segments_of, anchors_needed, links, link_limits,
                     pivots, params.stretch_gate, refused, holder, held_radius, temporary.bridge_after, emit,
                     temporary.neighbours, temporary.beyond, temporary.chords, temporary.seen,
                     temporary.alpha, temporary.beta, source, temporary_positions, is_temporary)
        if progress is not None and stop - start == step:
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
    # the trace each labeling gives each location (a labeling takes a location at most once)
    trace_of = np.full((len(sources), n_points), -1, dtype=np.int64)
    columns = np.broadcast_to(np.arange(sources.shape[2]), sources.shape[1:])
    for labeling, source in zip(trace_of, sources):
        labeling[source[source >= 0]] = columns[source >= 0]
    first, last = np.where(trace_of >= 0, trace_of, sources.shape[2]).min(axis=0), trace_of.max(axis=0)
    contradicted |= (last >= 0) & (first != last)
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
    if progress is not None:
        progress(n_prefix)
    variants = params.consensus_variants() if consensus else (params,)
    bridge_starts = [variant.bridge_start() for variant in variants]
    if structure is not None and max(bridge_starts) >= 0:
        bridge = StructuralEstimate(structure, clusters.n_traces)
    runs = track_from_prefix(work, variants, clusters.source, clusters.means, temporary=bridge,
                             segments=segments, bridge_starts=bridge_starts,
                             hanging_ends=None if structure is None else structure.first_segments(),
                             progress=progress)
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
