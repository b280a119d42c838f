"""Tracking (3.4.1), forward differencing (eq. 3.1-3.2), rope structure (3.4) and actor separation (3.4.5).

Most tests use ``nrusd.eval.track_scenes.swinging_ropes``, a small
deterministic scene whose truth is known exactly (ropes side by side as close
as their own marker spacing, swinging after a stationary prefix, with optional
gaps, ghosts, jitter and a rigid actor).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nrusd.capture.model import CaptureMeta, LabeledTraces, Provenance, UnlabeledFrames
from nrusd.errors import CaptureContentError, ParameterError
from nrusd.eval.track_scenes import (
    RATE,
    real_rope_capture,
    rig_rope_selection,
    swinging_ropes,
)
from nrusd.rope.structure import RopeStructure
from nrusd.track import (
    RopeSelection,
    TrackParams,
    cluster_stationary_prefix,
    forward_difference_weights,
    infer_rope_structure,
    match_source,
    predict_positions,
    score_labeling,
    structure_from_ids,
    track_markers,
    track_rope_and_actor,
)
from nrusd.track.actor import combined_traces
from nrusd.track.forward_difference import predict_series
from nrusd.track.structure import (
    StructuralEstimate,
    order_along_rope,
    rest_lengths_in_motion,
    unbend_rest_lengths,
)
from nrusd.track.tracker import (
    CAPTURED_CODES,
    agree_on,
    track_from_prefix,
)


def measured_count(traces: LabeledTraces) -> int:
    return int(np.isin(traces.provenance, CAPTURED_CODES).sum())


# ---------------------------------------------------------------- forward differencing (eq. 3.1-3.2)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_forward_difference_is_exact_for_polynomials_of_degree_below_order(order):
    t = np.arange(20.0)[:, None]
    coefficients = np.array([[0.3, -1.0, 2.0], [0.05, 0.2, -0.1], [0.001, 0.002, 0.003]])
    series = sum(coefficients[d] * t ** d for d in range(order))
    predicted = predict_series(series, order)
    np.testing.assert_allclose(predicted[order:], series[order:], atol=1e-9)
    # one degree more is not followed: the prediction errs
    steeper = series + 0.01 * t ** order
    assert np.abs(predict_series(steeper, order)[order:] - steeper[order:]).max() > 1e-3


def test_forward_difference_weights_are_the_corrected_binomial_ones():
    np.testing.assert_array_equal(forward_difference_weights(1), [1.0])
    np.testing.assert_array_equal(forward_difference_weights(2), [2.0, -1.0])
    np.testing.assert_array_equal(forward_difference_weights(3), [3.0, -3.0, 1.0])
    with pytest.raises(ParameterError, match="order"):
        forward_difference_weights(4)


def test_predict_positions_uses_each_traces_own_order():
    rng = np.random.default_rng(3)
    history = rng.normal(size=(3, 4, 3))
    history[2, 0] = np.nan  # beyond trace 0's order: must not leak in
    predicted = predict_positions(history, np.array([2, 3, 1, 0]))
    np.testing.assert_allclose(predicted[0], 2 * history[0, 0] - history[1, 0])
    np.testing.assert_allclose(predicted[1], 3 * history[0, 1] - 3 * history[1, 1] + history[2, 1])
    np.testing.assert_allclose(predicted[2], history[0, 2])
    assert np.isnan(predicted[3]).all()
    # a history without NaN takes the one-contraction path: the same predictions
    history[2, 0] = 5.0
    again = predict_positions(history, np.array([2, 3, 1, 0]))
    np.testing.assert_allclose(again[:3], predicted[:3])
    assert np.isnan(again[3]).all()


# ---------------------------------------------------------------- first round (3.4.1)


def test_prefix_clustering_finds_every_marker_and_sends_short_clusters_to_unused():
    frames, truth, _ = swinging_ropes(1, 2.0)
    prefix = int(RATE)
    # a ghost that sits still for 10 frames of the prefix: a cluster below minPoints
    chunks = [np.concatenate([frames.frame(i), [[5.0, 5.0, 5.0]]]) if i < 10 else frames.frame(i)
              for i in range(frames.n_frames)]
    noisy = UnlabeledFrames.from_frames(chunks, frames.meta)
    clusters = cluster_stationary_prefix(noisy, prefix, np.full(3, 0.02), min_points=25)
    assert clusters.n_traces == truth.n_markers
    np.testing.assert_allclose(np.sort(clusters.means, axis=0), np.sort(truth.positions[0], axis=0), atol=1e-9)
    ghost_points = noisy.frame_offsets[:10] + noisy.counts[:10] - 1
    assert set(ghost_points) <= set(clusters.unused)
    # nothing lost: every prefix location is in a kept trace or unused
    n_in_traces = int((clusters.source >= 0).sum())
    assert n_in_traces + len(clusters.unused) == noisy.frame_offsets[prefix]


def test_split_duplicate_in_the_prefix_is_one_trace_and_its_copy_is_unused():
    frames, truth, _ = swinging_ropes(1, 2.0)
    prefix = int(RATE)
    # marker 0 reconstructed twice, 3 mm apart, in 80 of the 100 prefix frames (2.4.1 split duplicate)
    copy = truth.positions[0, 0] + [0.003, 0.0, 0.0]
    chunks = [np.concatenate([frames.frame(i), [copy]]) if 10 <= i < 90 else frames.frame(i)
              for i in range(frames.n_frames)]
    split = UnlabeledFrames.from_frames(chunks, frames.meta)
    copies = split.frame_offsets[10:90] + split.counts[10:90] - 1
    both = cluster_stationary_prefix(split, prefix, np.full(3, 0.02), min_points=25)
    assert both.n_traces == truth.n_markers + 1
    merged = cluster_stationary_prefix(split, prefix, np.full(3, 0.02), min_points=25, duplicate_distance=0.008)
    assert merged.n_traces == truth.n_markers
    np.testing.assert_allclose(np.sort(merged.means, axis=0), np.sort(truth.positions[0], axis=0), atol=1e-9)
    assert set(copies) <= set(merged.unused)
    assert int((merged.source >= 0).sum()) + len(merged.unused) == split.frame_offsets[prefix]


def test_prefix_that_is_not_stationary_is_refused():
    frames, _, _ = swinging_ropes(1, 2.0)
    moving = UnlabeledFrames(frames.positions + frames.frame_of_point()[:, None] * 0.05, frames.frame_offsets, frames.meta)
    with pytest.raises(CaptureContentError, match="stationary"):
        cluster_stationary_prefix(moving, 100, np.full(3, 0.02), min_points=50)


# ---------------------------------------------------------------- second round (3.4.1, Fig. 3.3)


def test_clean_capture_is_labeled_perfectly_and_ids_are_stable():
    frames, truth, _ = swinging_ropes(2, 4.0)
    result = track_markers(frames)
    scores = score_labeling(result.source, frames.labels)
    assert scores.accuracy == 1.0 and scores.recall == 1.0
    assert sorted(scores.marker_of_trace) == list(range(truth.n_markers))
    # each trace follows one marker: its samples equal that marker's true path
    np.testing.assert_allclose(result.traces.positions, truth.positions[:, scores.marker_of_trace], atol=1e-12)
    assert result.unused.n_points == 0
    again = track_markers(frames)
    np.testing.assert_array_equal(again.source, result.source)


def test_noisy_capture_keeps_every_location_and_labels_accurately():
    frames, truth, ropes = swinging_ropes(4, 6.0, gap_rate=0.3, ghost_rate=20.0, jitter=0.0005)
    result = track_markers(frames)
    used = result.source[result.source >= 0]
    assert len(np.unique(used)) == len(used), "a location went to two traces"
    assert len(used) + result.unused.n_points == frames.n_points
    assert set(used).isdisjoint(result.unused_source)
    np.testing.assert_array_equal(match_source(result.traces, frames), result.source)
    scores = score_labeling(result.source, frames.labels)
    assert scores.accuracy >= 0.999
    assert scores.recall >= 0.95  # plain 3.4.1 loses some markers after gaps; 3.4.4 adds them back
    # ghosts are not taken: they end up in the unused data
    assert (result.unused.labels == -1).sum() >= 0.95 * (frames.labels == -1).sum()
    assert set(np.unique(result.traces.provenance)) <= {Provenance.MEASURED, Provenance.MISSING}


def test_shared_location_stays_with_the_closest_trace():
    meta = CaptureMeta(rate=RATE)
    # two still markers 3 cm apart; in the last frame only one location, 1 cm from marker 0
    still = [np.array([[0.0, 1.0, 0.0], [0.03, 1.0, 0.0]])] * 20
    frames = UnlabeledFrames.from_frames(still + [np.array([[0.01, 1.0, 0.0]])], meta)
    result = track_markers(frames, TrackParams(stationary_seconds=0.2, search_radius=0.04))
    last = result.source[-1]
    closest = int(np.argmin(np.abs(result.traces.positions[0, :, 0] - 0.01)))
    assert last[closest] == frames.n_points - 1
    assert last[1 - closest] == -1
    assert result.traces.provenance[-1, 1 - closest] == Provenance.MISSING


def test_structure_steered_tracking_keeps_accuracy_and_bridging_adds_recall():
    frames, _, _ = swinging_ropes(5, 6.0, gap_rate=0.6, ghost_rate=5.0, jitter=0.0005, amplitude=0.8, tempo=2.0)
    plain = track_markers(frames)
    structure = infer_rope_structure(plain.traces, plain.stationary_frames, TrackParams())
    plain_scores = score_labeling(plain.source, frames.labels)
    gated = score_labeling(track_markers(frames, structure=structure).source, frames.labels)
    bridged = score_labeling(track_markers(frames, TrackParams(bridge_gaps=True), structure=structure).source,
                             frames.labels)
    assert gated.accuracy >= max(plain_scores.accuracy, 0.999)
    assert bridged.recall > plain_scores.recall and bridged.accuracy >= 0.999


def test_reverse_time_tracks_a_session_that_comes_to_rest():
    frames, _, _ = swinging_ropes(6, 4.0, stationary_at_end=True, gap_rate=0.2)
    result = track_markers(frames, reverse=True)
    assert result.reverse and result.stationary_slice == slice(frames.n_frames - 100, frames.n_frames)
    scores = score_labeling(result.source, frames.labels)
    assert scores.accuracy >= 0.999 and scores.recall >= 0.97
    # results are in forward time: a trace sample at frame i is a location of frame i
    frame_of = frames.frame_of_point()
    rows, cols = np.nonzero(result.source >= 0)
    np.testing.assert_array_equal(frame_of[result.source[rows, cols]], rows)
    forward = score_labeling(track_markers(frames).source, frames.labels)
    assert forward.recall < scores.recall


def test_bad_parameters_and_empty_captures_are_refused():
    for bad in ({"gamma": (0.02, 0.02)}, {"order": 4}, {"search_radius": -1.0}, {"assignment": "greedy"},
                {"stationary_seconds": 0.0}, {"hang_weight": 0.0}, {"fold_lookback": -1}):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            TrackParams(**bad)
    meta = CaptureMeta(rate=RATE)
    empty = UnlabeledFrames(np.zeros((0, 3)), np.zeros(11, dtype=np.int64), meta)
    with pytest.raises(CaptureContentError, match="no marker"):
        track_markers(empty)


def test_optimal_assignment_is_as_accurate_on_noisy_data():
    frames, _, _ = swinging_ropes(7, 4.0, gap_rate=0.3, ghost_rate=20.0, jitter=0.0005)
    scores = score_labeling(track_markers(frames, TrackParams(assignment="optimal")).source, frames.labels)
    assert scores.accuracy >= 0.999 and scores.recall >= 0.97


# ---------------------------------------------------------------- rope structure (3.4)


# ropes as close as their markers: told their number, or by default (side by side they link into one group,
# whose spanning tree branches where one rope joins the next, and is cut there: _split_into_chains)
@pytest.mark.parametrize("spacing, params, isotropic_too", [
    (0.2, TrackParams(), False), (0.12, TrackParams(n_ropes=4), False), (0.12, TrackParams(), True)])
def test_structure_separates_ropes_hanging_as_close_as_their_markers(spacing, params, isotropic_too):
    frames, truth, ropes = swinging_ropes(8, 3.0, n_ropes=4, n_markers=5, spacing=spacing, rope_gap=spacing)
    result = track_markers(frames)
    structure = infer_rope_structure(result.traces, result.stationary_frames, params)
    marker_of = score_labeling(result.source, frames.labels).marker_of_trace
    found = sorted(tuple(marker_of[r]) for r in structure.ropes)
    assert found == sorted(tuple(r) for r in ropes)  # right ropes, ordered from the anchor
    for lengths in structure.rest_lengths:
        np.testing.assert_allclose(lengths, spacing, atol=1e-9)
    # isotropic grouping cannot tell this grid apart, but for the split of a branching group, which
    # weights the vertical on its own (CHAIN_HANG_WEIGHT)
    isotropic = infer_rope_structure(result.traces, result.stationary_frames,
                                     dataclasses.replace(params, hang_weight=1.0))
    assert (sorted(tuple(marker_of[r]) for r in isotropic.ropes) == found) == isotropic_too


@pytest.mark.parametrize("n_markers, params", [
    (8, TrackParams()), (5, TrackParams()),
    # markers farther apart along a rope than the default grouping links vertically (0.32 m) come out ropes of
    # their own ('nrusd track' notes it); the number of ropes (0.5 m apart, with a lower hang weight) groups them
    (3, TrackParams(n_ropes=5)), (2, TrackParams(n_ropes=5, hang_weight=0.25))])
def test_the_dangling_ropes_rigs_structure_is_found_for_its_marker_count(n_markers, params):
    from nrusd.capture.rigs import make_scene

    # five 1 m ropes 0.2 m apart, their markers 0.14 m (8) to 0.5 m (2) apart along each
    scene = make_scene("dangling-ropes", seed=2, duration=2.0, n_markers=n_markers)
    result = track_markers(scene.frames, TrackParams(stationary_seconds=scene.stationary_frames / scene.rate))
    structure = infer_rope_structure(result.traces, result.stationary_frames, params)
    marker_of = score_labeling(result.source, scene.frames.labels).marker_of_trace
    assert sorted(tuple(marker_of[r]) for r in structure.ropes) == sorted(tuple(r) for r in scene.structure.ropes)
    if params.n_ropes:  # by the default link distance alone, at least one marker is a rope of its own
        alone = infer_rope_structure(result.traces, result.stationary_frames, TrackParams())
        assert min(len(rope) for rope in alone.ropes) == 1


def test_order_along_a_curled_rope_follows_the_rope_not_height():
    angle = np.linspace(0, 1.5 * np.pi, 9)  # a rope lying in a three-quarter circle, anchored high
    rest = np.stack([np.cos(angle), 1.0 + np.sin(angle) * 0.3 + 0.5 * (angle == 0), np.sin(angle)], axis=1)
    shuffled = np.random.default_rng(0).permutation(9)
    order = order_along_rope(rest[shuffled])
    np.testing.assert_array_equal(shuffled[order], np.arange(9))


def test_structure_from_user_ids_checks_the_ids():
    frames, _, _ = swinging_ropes(9, 2.0)
    result = track_markers(frames)
    ids = result.traces.ids
    structure = structure_from_ids(result.traces, [list(ids[:4]), list(ids[4:])], result.stationary_frames,
                                   rest_lengths=None)
    assert structure.n_ropes == 2 and len(structure.rest_lengths[1]) == len(ids) - 5
    with pytest.raises(ParameterError, match="not in the traces"):
        structure_from_ids(result.traces, [[999]], result.stationary_frames)


# ---------------------------------------------------------------- actor separation (3.4.5)


def test_actor_markers_come_out_as_their_own_traces_and_ropes_get_temporary_markers():
    frames, truth, ropes = swinging_ropes(10, 5.0, n_actor=8, gap_rate=0.3, ghost_rate=10.0, jitter=0.0005)
    n_rope = sum(len(r) for r in ropes)
    rope_rest = truth.positions[0, :n_rope]
    region = tuple(rope_rest.min(0) - 0.05) + tuple(rope_rest.max(0) + 0.05)
    separated = track_rope_and_actor(frames, TrackParams(), RopeSelection(region=region))
    rope_marker = score_labeling(separated.rope.source, frames.labels).marker_of_trace
    actor_marker = score_labeling(separated.actor.source, frames.labels).marker_of_trace
    assert sorted(rope_marker) == list(range(n_rope))
    assert sorted(actor_marker) == list(range(n_rope, truth.n_markers))
    assert set(separated.rope.traces.ids).isdisjoint(separated.actor.traces.ids)
    # rope traces never have a gap after the prefix: temporary markers instead
    after = separated.rope.traces.provenance[100:]
    assert (after == Provenance.TEMPORARY).any() and not (after == Provenance.MISSING).any()
    assert not (separated.actor.traces.provenance == Provenance.TEMPORARY).any()
    # nothing lost: rope + actor + unused = every location
    n_taken = int((separated.rope.source >= 0).sum() + (separated.actor.source >= 0).sum())
    assert n_taken + separated.rope.unused.n_points == frames.n_points
    assert set(separated.rope.disputed) <= set(separated.rope.unused_source)  # consensus: contested ones stay unused
    for part in (separated.rope, separated.actor):
        assert score_labeling(part.source, frames.labels).accuracy >= 0.99
    combined, structure = combined_traces(separated.rope.traces, separated.actor.traces, separated.structure)
    assert combined.n_markers == truth.n_markers and structure.n_ropes == len(ropes)


def _pendulum_rope(hidden: dict[int, tuple[int, int]], seconds: float = 4.0, n_markers: int = 5,
                   spacing: float = 0.2, bar_moved_at: float | None = None) -> UnlabeledFrames:
    """A straight rope swinging as a pendulum from 1 s on, labeled; ``hidden`` = {marker: (first, stop) frames}.

    With ``bar_moved_at`` (s) the point it hangs from slides 0.5 m along x over the next second.
    """
    t = np.arange(int(seconds * RATE)) / RATE
    ramp = np.clip(t - 1.0, 0.0, 0.5) / 0.5
    theta = ramp * ramp * (3 - 2 * ramp) * 0.8 * np.sin(2 * np.pi * 0.6 * (t - 1.0))  # rad; the end peaks at 3 m/s
    along = np.stack([np.sin(theta), -np.cos(theta), np.zeros_like(t)], axis=-1)  # (F, 3)
    slide = np.zeros_like(t) if bar_moved_at is None else 0.5 * np.clip(t - bar_moved_at, 0.0, 1.0)
    bar = np.array([0.0, 2.0, 0.0]) + slide[:, None] * np.array([1.0, 0.0, 0.0])  # (F, 3)
    positions = bar[:, None, :] + along[:, None, :] * spacing * np.arange(1, n_markers + 1)[:, None]
    chunks, labels = [], []
    for i in range(len(t)):
        seen = [m for m in range(n_markers) if not hidden.get(m, (0, 0))[0] <= i < hidden.get(m, (0, 0))[1]]
        chunks.append(positions[i, seen])
        labels.append(np.array(seen, dtype=np.int64))
    built = UnlabeledFrames.from_frames(chunks, CaptureMeta(rate=RATE))
    return UnlabeledFrames(built.positions, built.frame_offsets, built.meta, labels=np.concatenate(labels))


def test_a_lost_rope_end_is_found_again_where_its_found_neighbours_put_it():
    from nrusd.track.pipeline import label_ropes

    # the two lowest markers hide one after the other for a second while the rope's end swings 1.3 m across:
    # the end was last seen when its neighbour was already hidden, so eq. 3.5 had no chord from that sighting,
    # and the neighbour's eq. 3.7 direction pointed at the end's stale estimate; the neighbour was found
    # again 53 frames after it reappeared, the end never
    frames = _pendulum_rope({3: (140, 240), 4: (142, 240)})
    params = TrackParams(consensus=False, bridge_gaps=True)
    tracked, structure = label_ropes(frames, params)
    assert [len(r) for r in structure.ropes] == [5]
    column_of = score_labeling(tracked.source, frames.labels).marker_of_trace.argsort()
    for marker in (3, 4):
        source = tracked.source[245:, column_of[marker]]
        assert (source >= 0).all() and (frames.labels[source] == marker).all(), marker


def test_every_consensus_labeling_finds_a_marker_lost_for_long_again_by_its_rope():
    from nrusd.track.pipeline import label_ropes

    # the labelings that go by velocity alone have lost a marker hidden for a second while the rope swings:
    # from max_coast_frames into the gap eq. 3.10 steers them too, and the consensus keeps the marker
    frames = _pendulum_rope({3: (140, 240), 4: (142, 240)})
    for late, found_again in ((True, True), (False, False)):
        tracked, _ = label_ropes(frames, TrackParams(bridge_when_lost=late))
        column_of = score_labeling(tracked.source, frames.labels).marker_of_trace.argsort()
        for marker in (3, 4):
            source = tracked.source[245:, column_of[marker]]
            assert ((source >= 0).all() and (frames.labels[source] == marker).all()) == found_again, (late, marker)


def test_the_structural_estimate_steps_from_a_found_neighbour_along_found_markers_only():
    from nrusd.track.frame_loop import _structural_estimate

    rope = RopeStructure.from_positions([np.arange(5)], np.array([[0.0, -0.2 * k, 0.0] for k in range(5)]))
    estimate = StructuralEstimate(rope, 5)
    assert estimate.neighbours[2].tolist() == [1, 3] and estimate.beyond[2].tolist() == [0, 4]
    assert estimate.neighbours[0].tolist() == [-1, 1] and estimate.beyond[4].tolist() == [2, -1]
    assert np.allclose(estimate.chords[2], 0.2) and np.isnan(estimate.chords[0, 0])
    located = np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0], [0.1, -0.5, 0.0], [0.0, -0.6, 0.0], [0.0, -0.8, 0.0]])
    seen = located + np.array([0.05, 0.0, 0.0])  # where each was last found

    def estimated(t: int, found: np.ndarray) -> np.ndarray:
        out = np.empty(3)
        _structural_estimate(t, located, found, estimate.neighbours, estimate.beyond, estimate.chords, seen,
                             np.full((5, 4), np.nan), 1.0, 1.0, out)
        return out

    def step(start: np.ndarray, way: np.ndarray) -> np.ndarray:
        return start + 0.2 * way / np.linalg.norm(way)

    # marker 2 lost, the neighbour towards the anchor (1) lost as well: it steps its chord from marker 3
    # (eq. 3.8) towards its own prediction blended with the rope's way up from marker 4 to 3 (eq. 3.7)
    found = np.array([True, False, False, True, True])
    assert np.allclose(estimated(2, found), step(located[3], (located[2] - located[3]) + (located[3] - located[4])))
    # found on both sides: from the anchor side, towards the marker across, not along the rope
    found[1] = True
    assert np.allclose(estimated(2, found), step(located[1], (located[2] - located[1]) + (located[3] - located[1])))
    # the anchored end steps towards where it was last found, not towards its prediction
    found = np.array([False, True, True, True, True])
    assert np.allclose(estimated(0, found), step(located[1], (seen[0] - located[1]) + (located[1] - located[2])))
    # a found neighbour with nothing found beyond it: towards its prediction only
    found = np.array([False, False, False, True, False])
    assert np.allclose(estimated(2, found), step(located[3], located[2] - located[3]))
    # no neighbour found: unknown, whatever the estimates of the neighbours
    found = np.array([True, False, False, False, True])
    assert np.isnan(estimated(2, found)).all()


def test_rope_selection_is_validated():
    with pytest.raises(ParameterError, match="ids or a region"):
        RopeSelection()
    with pytest.raises(ParameterError, match="min"):
        RopeSelection(region=(1, 1, 1, 0, 0, 0))
    frames, _, _ = swinging_ropes(11, 2.0)
    with pytest.raises(ParameterError, match="not prefix traces"):
        track_rope_and_actor(frames, TrackParams(), RopeSelection(ids=(500,)))


# ---------------------------------------------------------------- real rope motion


def test_real_ropes_are_labeled_accurately(shared_data):
    from nrusd.repair.gaps import GapParams
    from nrusd.track.pipeline import RopeParams, reconstruct_ropes

    files = sorted((shared_data / "deform-rope").glob("DLO*/eval/*.npz"))
    assert files
    params = RopeParams(gaps=GapParams(method="midpoint"))  # labeling does not depend on the filler; this one is fast
    for path in files:
        frames = real_rope_capture(path)
        result = reconstruct_ropes(frames, params)
        n_markers = np.load(path)["positions"].shape[1]
        name = f"{path.parent.parent.name}/{path.name}"
        assert [len(r) for r in result.structure.ropes] == [n_markers], name
        labeling = result.report["labeling"]
        # consensus labeling (TrackParams.consensus) leaves what its trackers contradict each other on
        # unused: accuracy is the target (issue 3), recall the price (0.92-1.0 on these files)
        assert labeling["accuracy"] >= 0.999 and labeling["recall"] >= 0.9, (name, labeling)


def test_a_rope_trace_long_in_a_gap_beside_missing_neighbours_does_not_take_the_next_marker(shared_data):
    from nrusd.repair.gaps import GapParams
    from nrusd.track.pipeline import RopeParams, reconstruct_ropes

    # this recording with these artifacts loses three neighbouring markers near its end; one trace,
    # 6 frames into its gap, lies within reach of the next marker along, whose own trace is lost;
    # in the tracker the anchor alone prevents it (without the labelings that bridge gaps, which also
    # would); repair then gives up the run it took, which stretches the rope
    frames = real_rope_capture(shared_data / "deform-rope" / "DLO1" / "eval" / "61.npz", 2)
    reports = {}
    for anchor in (TrackParams().anchor_after_frames, 10):
        track = TrackParams(anchor_after_frames=anchor, consensus_bridge=False, bridge_when_lost=False)
        reports[anchor] = reconstruct_ropes(frames, RopeParams(track=track, gaps=GapParams(method="midpoint"))).report
    anchored, unanchored = reports[TrackParams().anchor_after_frames], reports[10]
    assert anchored["labeling_tracker"]["accuracy"] == 1.0 > unanchored["labeling_tracker"]["accuracy"]
    assert anchored["labeling"]["accuracy"] == 1.0 and anchored["stretching_samples_given_up"] == 0
    assert unanchored["labeling"]["accuracy"] == 1.0 and unanchored["stretching_samples_given_up"] > 0
    assert reconstruct_ropes(frames, RopeParams(gaps=GapParams(method="midpoint"))).report["labeling"]["accuracy"] == 1.0


# ---------------------------------------------------------------- extensions: adaptive order, U-shaped ropes


def accelerating_marker(acceleration: float, n_frames: int = 200):
    """One marker still for a second, then moving with constant ``acceleration`` (m/s^2) along x."""
    t = np.maximum(np.arange(n_frames) - int(RATE), 0) / RATE
    positions = np.stack([0.5 * acceleration * t ** 2, np.ones_like(t), np.zeros_like(t)], axis=1)
    return UnlabeledFrames.from_frames([p[None] for p in positions], CaptureMeta(rate=RATE))


def test_adaptive_order_follows_an_acceleration_that_velocity_extrapolation_misses():
    # order 2 misses a constant acceleration by a dt^2 = 2 cm per frame, beyond the 1.5 cm neighbourhood;
    # order 3 follows it exactly, and the adaptive choice finds order 3 from the residuals
    frames = accelerating_marker(200.0)
    fixed = TrackParams(search_radius=0.015, max_coast_frames=0)
    velocity = track_markers(frames, fixed)
    adaptive = track_markers(frames, dataclasses.replace(fixed, order=3, adaptive_order=True))
    assert (velocity.source[100:] < 0).mean() > 0.5
    assert (adaptive.source >= 0).all()
    # held still, the adaptive tracker keeps the same perfect labeling as the fixed one
    still = swinging_ropes(2, 3.0)[0]
    scores = score_labeling(track_markers(still, TrackParams(order=3, adaptive_order=True)).source, still.labels)
    assert scores.accuracy == 1.0 and scores.recall == 1.0
    with pytest.raises(ParameterError, match="order_residual_decay"):
        TrackParams(order_residual_decay=0.0)


# The jump-rope rig's ten rope markers at rest (make_scene("jump-rope", seed=1), mm): a U hanging
# from hooks 0.3 m apart, arms closing in towards a 0.12 m bottom chord, markers 0.25 m apart along it
U_SHAPED_ROPE = np.array([[0.143, 1.5, 0.8], [0.134, 1.25, 0.8], [0.122, 1.001, 0.8], [0.103, 0.751, 0.8],
                          [0.061, 0.505, 0.8], [-0.061, 0.505, 0.8], [-0.103, 0.751, 0.8], [-0.122, 1.001, 0.8],
                          [-0.134, 1.25, 0.8], [-0.143, 1.5, 0.8]])


def test_order_along_a_rope_hanging_in_a_u_does_not_zig_zag_across_its_arms():
    rest = U_SHAPED_ROPE
    shuffled = np.random.default_rng(1).permutation(len(rest))
    order = order_along_rope(rest[shuffled], hang_weight=TrackParams().hang_weight)
    along = shuffled[order]
    assert list(along) in (list(range(len(rest))), list(range(len(rest)))[::-1])
    # without the vertical weighting the spanning tree branches across the arms
    isotropic = shuffled[order_along_rope(rest[shuffled])]
    assert list(isotropic) not in (list(range(len(rest))), list(range(len(rest)))[::-1])


def test_a_segment_bent_at_rest_gets_its_ropes_median_rest_length():
    rope = RopeStructure.from_positions([np.arange(10)], U_SHAPED_ROPE)
    chords = rope.rest_lengths[0]
    assert chords[4] < 0.13 and np.all(np.delete(chords, 4) > 0.24)  # the U's bottom chord
    unbent = unbend_rest_lengths(rope, TrackParams().bent_rest_ratio).rest_lengths[0]
    assert unbent[4] == pytest.approx(np.median(chords)) and unbent[4] == pytest.approx(0.25, abs=0.002)
    np.testing.assert_array_equal(np.delete(unbent, 4), np.delete(chords, 4))
    np.testing.assert_array_equal(unbend_rest_lengths(rope, 0.0).rest_lengths[0], chords)
    short = RopeStructure.from_positions([np.arange(3)], U_SHAPED_ROPE[3:6])  # two segments: no median to go by
    np.testing.assert_array_equal(unbend_rest_lengths(short, 0.9).rest_lengths[0], short.rest_lengths[0])
    with pytest.raises(ParameterError, match="bent_rest_ratio"):
        TrackParams(bent_rest_ratio=1.0)


def test_rest_lengths_rise_to_the_chords_a_rope_shows_in_motion_and_never_fall():
    rope = RopeStructure(ropes=(np.arange(4),), rest_lengths=(np.array([0.1, 0.2, 0.2]),))
    positions = np.zeros((200, 4, 3))
    positions[:, 1, 1] = np.linspace(0.1, 0.15, 200)  # segment 0 shows chords up to 0.15 m
    positions[:, 2, 1] = positions[:, 1, 1] + 0.1  # segment 1 only 0.1 m: its rest stays 0.2
    positions[:, 3] = np.nan  # segment 2 never seen
    raised = rest_lengths_in_motion(rope, positions, 0.99).rest_lengths[0]
    assert raised[0] == pytest.approx(np.quantile(positions[:, 1, 1], 0.99))
    np.testing.assert_array_equal(raised[1:], [0.2, 0.2])


def test_jump_rope_structure_is_the_true_rope_order():
    from nrusd.capture.rigs import make_scene

    scene = make_scene("jump-rope", seed=1, duration=2.0)
    separated = track_rope_and_actor(scene.frames, TrackParams(stationary_seconds=scene.stationary_frames / scene.rate),
                                     rig_rope_selection(scene))
    marker_of = score_labeling(separated.rope.source, scene.frames.labels).marker_of_trace
    found = marker_of[separated.structure.ropes[0]]
    truth = scene.structure.ropes[0]
    assert list(found) in (list(truth), list(truth[::-1]))


def test_a_rope_end_held_by_the_actor_is_found_again_beside_the_hand_marker():
    from nrusd.capture.rigs import make_scene

    # the turning rope loses its markers one by one within 4 s; its ends stay on spheres about the hands
    scene = make_scene("jump-rope", seed=1, duration=10.0)
    separated = track_rope_and_actor(scene.frames, TrackParams(stationary_seconds=scene.stationary_frames / scene.rate),
                                     rig_rope_selection(scene))
    labels, source = scene.frames.labels, separated.rope.source
    scores = score_labeling(source, labels)
    assert scores.accuracy > 0.999
    for end in scene.structure.ropes[0][[0, -1]]:
        own = source[500:, list(scores.marker_of_trace).index(end)]
        seen = (labels == end) & (scene.frames.frame_of_point() >= 500)
        assert (labels[own[own >= 0]] == end).sum() > 0.5 * seen.sum()  # 0.64 and 0.99 (0.13 and less unheld)


def separated_jump_rope(seed: int):
    """(rope, actor) labeling accuracy of a 10 s jump-rope rig scene separated with the default parameters."""
    from nrusd.capture.rigs import make_scene

    scene = make_scene("jump-rope", seed=seed, duration=10.0)
    separated = track_rope_and_actor(scene.frames, TrackParams(stationary_seconds=scene.stationary_frames / scene.rate),
                                     rig_rope_selection(scene))
    return tuple(score_labeling(part.source, scene.frames.labels).accuracy for part in (separated.rope, separated.actor))


def chain_on_rig(name: str, seed: int):
    """(scene, RopeReconstruction): a 10 s rig scene with an actor through the default chain (midpoint filler)."""
    from nrusd.capture.rigs import make_scene
    from nrusd.repair.gaps import GapParams
    from nrusd.track.pipeline import RopeParams, reconstruct_ropes

    scene = make_scene(name, seed=seed, duration=10.0)
    params = RopeParams(track=TrackParams(stationary_seconds=scene.stationary_frames / scene.rate),
                        gaps=GapParams(method="midpoint"))
    return scene, reconstruct_ropes(scene.frames, params, rope_selection=rig_rope_selection(scene))


def test_the_jump_rope_chain_leaves_no_segment_stretched_where_the_truth_is_not():
    from nrusd.eval.traces import evaluate_traces

    # seed 2: the U's bottom chord (0.12 m) as rest length refused its markers as the rope opened, and
    # the fill between two found neighbours then stretched the next segment for 32 frames
    scene, result = chain_on_rig("jump-rope", 2)
    scores = evaluate_traces(result.traces, scene.truth, result.structure)
    assert scores["stretch"]["stretched_where_truth_is_not"] == 0
    assert result.report["labeling"]["accuracy"] >= 0.99


def test_a_lost_trace_dropped_for_want_of_anchors_anchors_no_one():
    from nrusd.track.frame_loop import _drop_unanchored

    # a rope 0-1-2: trace 0 not found this frame, traces 1 and 2 lost for long and matched; with both
    # sides needed (actor scenes) 1 lacks its second anchor, and without 1, 2 has none
    pairs = np.array([[0, 1], [1, 2]])
    point_of = np.array([-1, 0, 1])
    is_lost = np.array([False, True, True])
    anchors_needed = np.array([1, 2, 1])
    no_links, no_limits, no_pivots = np.zeros((0, 2), np.int64), np.zeros((0, 2)), np.full((3, 4), np.nan)
    _drop_unanchored(point_of, is_lost, pairs, anchors_needed, np.zeros((2, 3)), no_links, no_limits, no_pivots)
    assert point_of.tolist() == [-1, -1, -1]
    # found together next to a found neighbour, they anchor each other
    point_of = np.array([2, 0, 1])
    _drop_unanchored(point_of, is_lost, pairs, anchors_needed, np.zeros((3, 3)), no_links, no_limits, no_pivots)
    assert point_of.tolist() == [2, 0, 1]
    # the end lost for long and found alone: the fixed point it hangs from anchors it
    is_lost = np.array([True, False, False])
    for pivots, kept in ((no_pivots, -1), (np.array([[0.0, 1.0, 0.0, 0.2]] + 2 * [[np.nan] * 4]), 0)):
        point_of = np.array([0, -1, -1])
        _drop_unanchored(point_of, is_lost, pairs, np.array([1, 1, 1]), np.zeros((1, 3)), no_links, no_limits, pivots)
        assert point_of.tolist() == [kept, -1, -1]


def test_a_rope_end_is_refused_off_the_sphere_about_its_fixed_point():
    from nrusd.track.frame_loop import _drop_off_pivot

    # end 0 hangs 0.2 m below (0, 1, 0); trace 1 has no fixed point and may go anywhere
    pivots = np.array([[0.0, 1.0, 0.0, 0.2], [np.nan] * 4])
    locations = np.array([[0.0, 0.8, 0.0], [0.0, 0.6, 0.0], [0.0, 0.78, 0.0]])
    unheld = np.full(2, -1)
    for end_at, kept in ((0, 0), (2, 2), (1, -1)):  # on it, within 0.15 of its radius, a segment off it
        point_of = np.array([end_at, 1 if end_at != 1 else 0])
        _drop_off_pivot(point_of, locations, pivots, 0.15, np.zeros(2, dtype=np.int64), 10, unheld)
        assert point_of[0] == kept and point_of[1] >= 0
    # an end held by trace 1 may leave the sphere: a hand's marker is no joint the end swings about
    point_of = np.array([1, 0])
    _drop_off_pivot(point_of, locations, pivots, 0.15, np.zeros(2, dtype=np.int64), 10, np.array([1, -1]))
    assert point_of[0] == 1
    # refused in a row beyond patience, the point is given up and the location kept
    refused = np.array([10, 0])
    _drop_off_pivot(point_of, locations, pivots, 0.15, refused, 10, unheld)
    assert point_of[0] == 1 and pivots[0, 3] == -np.inf


def test_a_rope_end_whose_fixed_point_moves_is_kept_once_the_point_is_given_up():
    from nrusd.track.pipeline import label_ropes

    # the bar the rope hangs from slides away 5 s in: the end leaves the sphere fitted before and is refused;
    # after max_coast_frames refusals in a row the point is given up and the end, still coasting, found again
    # (before, it was lost for good)
    frames = _pendulum_rope({}, seconds=12.0, bar_moved_at=5.0)
    tracked, _ = label_ropes(frames, TrackParams())
    scores = score_labeling(tracked.source, frames.labels)
    assert scores.accuracy == 1.0
    end = tracked.source[:, scores.marker_of_trace.argsort()[0]]
    assert (end < 0).sum() <= TrackParams().max_coast_frames + 2 and (end[:500] >= 0).all()


def test_the_fixed_point_a_swinging_end_hangs_from_is_straight_above_where_it_rested():
    from nrusd.rope.structure import hanging_point

    rest, radius = np.array([0.3, 1.0, -0.2]), 0.2
    pivot = rest + [0.0, radius, 0.0]
    rng = np.random.default_rng(4)
    angle = 0.6 * np.sin(np.linspace(0.0, 12.0, 400))  # rad: a swing in one plane, 0.11 m either way
    arc = pivot + radius * np.stack([np.sin(angle), -np.cos(angle), np.zeros_like(angle)], axis=1)
    samples = arc + rng.normal(0.0, 0.001, arc.shape)
    centre, fitted = hanging_point(samples, 0.2, 0.15, min_swing=0.1, rest=rest)
    assert np.linalg.norm(centre - pivot) < 0.005 and abs(fitted - radius) < 0.005
    # straight above the rest, a short stretch of the swing fixes the point as well
    centre, _ = hanging_point(samples[:120], 0.2, 0.15, min_swing=0.05, rest=rest)
    assert np.linalg.norm(centre - pivot) < 0.01
    # a short swing is not trusted, an end whose rest is not below the sphere's centre hangs from no fixed point,
    # and one moved along a line is on no sphere
    assert hanging_point(samples[:20].repeat(6, axis=0), 0.2, 0.15, min_swing=0.1, rest=rest) is None
    assert hanging_point(samples, 0.2, 0.15, min_swing=0.1, rest=rest + [0.15, 0.0, 0.0]) is None
    line = rest + np.linspace(0.0, 0.3, 400)[:, None] * np.array([1.0, 0.0, 0.0])
    assert hanging_point(line, 0.2, 0.15, min_swing=0.1, rest=rest) is None


def test_a_rope_lost_whole_while_it_swings_is_found_again_from_its_end_on_its_fixed_points_sphere():
    from nrusd.track.pipeline import label_ropes

    # every marker hides for a second, the end comes back first, its neighbours 0.2 s later, all far from
    # where they were last seen: before, no lost marker had a found neighbour to be found beside, and the
    # rope came back 35 frames late
    hidden = {0: (300, 400)} | {marker: (300, 420) for marker in range(1, 5)}
    frames = _pendulum_rope(hidden, seconds=8.0)
    tracked, _ = label_ropes(frames, TrackParams())
    scores = score_labeling(tracked.source, frames.labels)
    assert scores.accuracy == 1.0
    column_of = scores.marker_of_trace.argsort()
    for marker in range(5):
        assert (tracked.source[425:, column_of[marker]] >= 0).mean() >= 0.99, marker


@pytest.mark.parametrize("seed", [1, 11, 22])
def test_the_wand_whipping_the_ribbon_leaves_its_labels_right(seed):
    from nrusd.eval.traces import evaluate_traces

    # seed 1: the wand whips the ribbon's last three markers out of reach one after the other; the end
    # trace was found again on the marker beside it, anchored by that marker's trace, which was itself
    # dropped in the same frame (94.98 % before). Seeds 11 and 22: the end found again on the marker two
    # along, and a wand marker held by the first marker's trace, until switch_at_jumps and
    # give_up_stretching_runs undid them (96.00 % and 99.80 % before); since eq. 3.10's N steps from
    # found neighbours, the tracker keeps those ends itself
    scene, result = chain_on_rig("ribbon", seed)
    assert result.report["labeling"]["accuracy"] >= 0.999
    assert evaluate_traces(result.traces, scene.truth, result.structure)["stretch"]["stretched_where_truth_is_not"] == 0


def test_lost_jump_rope_traces_are_found_again_only_between_found_neighbours():
    # seed 6: a rope trace lost at 10 m/s was found again on the marker two places along the U-shaped
    # rope (its chord passes the stretch gate) with one neighbour found: 91.8 % before both were required
    assert separated_jump_rope(6)[0] >= 0.99


def test_frame_search_finds_the_nearest_free_location_within_the_radius_as_a_kd_tree_does():
    from scipy.spatial import cKDTree

    from nrusd.track.frame_loop import _nearest_claims

    rng = np.random.default_rng(12)
    locations, predicted = rng.uniform(0, 0.5, (60, 3)), rng.uniform(0, 0.5, (40, 3))
    radius = np.full(40, 0.06)
    for taken in (np.zeros(60, dtype=bool), rng.random(60) < 0.3):
        traces, points, distances = _nearest_claims(locations, predicted, radius, np.arange(40), taken)
        free = np.nonzero(~taken)[0]
        distance, nearest = cKDTree(locations[free]).query(predicted, distance_upper_bound=0.06)
        within = np.nonzero(np.isfinite(distance))[0]
        assert 0 < len(within) < len(predicted)  # some within the radius, some not
        np.testing.assert_array_equal(traces, within)
        np.testing.assert_array_equal(points, free[nearest[within]])
        np.testing.assert_allclose(distances, distance[within], atol=1e-12)


def test_frame_search_breaks_ties_by_location_index_and_reaches_the_radius_exactly():
    from nrusd.track.frame_loop import _nearest_claims

    # locations 0 and 3 lie as far from trace 0 on either side (3 first in x), 1 exactly one radius along x
    # from trace 1, 2 one radius along y from trace 2
    locations = np.array([[0.28125, 0.0, 0.0], [0.5625, 0.5, 0.5], [1.0, 0.5625, 0.5], [0.21875, 0.0, 0.0]])
    predicted = np.array([[0.25, 0.0, 0.0], [0.5, 0.5, 0.5], [1.0, 0.5, 0.5], [np.nan, 0.0, 0.0]])
    radius = np.full(4, 0.0625)  # exact in binary, as are the offsets
    traces, points, _ = _nearest_claims(locations, predicted, radius, np.arange(4), np.zeros(4, dtype=bool))
    np.testing.assert_array_equal(traces, [0, 1, 2])  # a trace with no prediction claims nothing
    np.testing.assert_array_equal(points, [0, 1, 2])  # the lower index of two locations as near
    taken = np.array([True, False, False, False])
    traces, points, _ = _nearest_claims(locations, predicted, radius, np.arange(4), taken)
    assert points[0] == 3


def test_conflict_assignment_gives_the_losing_trace_another_location_in_its_neighbourhood():
    meta = CaptureMeta(rate=RATE)
    # two still markers 3 cm apart; the last frame's locations: one both traces are nearest to,
    # and one that only trace 1's neighbourhood holds
    still = [np.array([[0.0, 1.0, 0.0], [0.03, 1.0, 0.0]])] * 20
    frames = UnlabeledFrames.from_frames(still + [np.array([[0.014, 1.0, 0.0], [0.065, 1.0, 0.0]])], meta)
    params = TrackParams(stationary_seconds=0.2, search_radius=0.04)
    first = int(np.argmin(track_markers(frames, params).traces.positions[0, :, 0]))
    nearest = track_markers(frames, params).source[-1]
    assert nearest[first] == frames.n_points - 2 and nearest[1 - first] == -1  # Fig. 3.3: a gap
    shared = track_markers(frames, dataclasses.replace(params, assignment="conflicts")).source[-1]
    assert shared[first] == frames.n_points - 2 and shared[1 - first] == frames.n_points - 1


def test_consensus_keeps_only_what_every_labeling_agrees_on_and_loses_nothing():
    # ropes hanging as close as their markers, swung fast: the variants go wrong at different frames
    frames, _, _ = swinging_ropes(18, 4.0, gap_rate=0.5, ghost_rate=20.0, jitter=0.0005, tempo=3.0, spacing=0.12,
                                  rope_gap=0.12)
    params = TrackParams()
    results = [track_markers(frames, variant) for variant in params.consensus_variants()]
    assert len(results) == 3 and len(TrackParams(consensus=False).consensus_variants()) == 1
    agreed = agree_on(results, frames)
    kept = agreed.source >= 0
    for result in results:
        np.testing.assert_array_equal(result.source[kept], agreed.source[kept])
    assert kept.sum() < min((result.source >= 0).sum() for result in results)  # the variants do disagree here
    # nothing lost: every location is in a trace or unused; the disputed ones are among the unused
    assert kept.sum() + agreed.unused.n_points == frames.n_points
    assert len(agreed.disputed) and set(agreed.disputed) <= set(agreed.unused_source)
    # a disputed location was given to two traces, or its trace got another location in some labeling
    sources = np.stack([result.source for result in results])
    for location in agreed.disputed[:20]:
        variant, frame, column = np.nonzero(sources == location)
        others = sources[:, frame[0], column[0]]
        assert len(set(column)) > 1 or len(set(others[others >= 0])) > 1
    scores = [score_labeling(result.source, frames.labels).accuracy for result in results]
    assert score_labeling(agreed.source, frames.labels).accuracy >= max(scores)


@pytest.mark.parametrize("reverse", [False, True])
def test_lockstep_consensus_equals_the_variants_tracked_one_by_one(reverse):
    # the variants share one pass (stacked traces); each must label exactly as it does alone
    frames, _, _ = swinging_ropes(18, 3.0, gap_rate=0.5, ghost_rate=20.0, jitter=0.0005, tempo=3.0, spacing=0.12,
                                  rope_gap=0.12)
    if reverse:
        frames = UnlabeledFrames.from_frames([frames.frame(i) for i in range(frames.n_frames)][::-1], frames.meta)
    for params in (TrackParams(), TrackParams(order=3, adaptive_order=True), TrackParams(assignment="optimal")):
        alone = agree_on([track_markers(frames, variant, reverse=reverse) for variant in params.consensus_variants()],
                         frames)
        together = track_markers(frames, params, reverse=reverse, consensus=True)
        np.testing.assert_array_equal(together.source, alone.source)
        np.testing.assert_array_equal(together.disputed, alone.disputed)
        assert together.unused.n_points == alone.unused.n_points


def test_lockstep_variants_must_differ_only_in_order_and_rule():
    frames, _, _ = swinging_ropes(1, 1.5)
    clusters_source = np.zeros((10, 1), dtype=np.int64)
    with pytest.raises(ParameterError, match="may differ only in order and assignment"):
        track_from_prefix(frames, [TrackParams(), TrackParams(search_radius=0.05)], clusters_source, np.zeros((1, 3)))


def test_a_stretched_segment_is_resolved_by_exchanging_two_folded_neighbours_when_that_fits_the_rope():
    from nrusd.track.frame_loop import _exchange_folded

    # a straight rope 0 - 1 - 2 - 3 - 4 with 0.1 m segments, each trace predicted at its own marker;
    # traces 2 and 3 took each other's marker (a fold passed them), so segment (1, 2) reads 0.2 m
    locations = np.array([[0.1 * k, 1.0, 0.0] for k in range(5)] + [[0.9, 1.0, 0.0]])
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    limits = np.full(4, (1.15 * 0.1) ** 2)
    segments_of = np.array([[0, -1], [0, 1], [1, 2], [2, 3], [3, -1]])
    predicted = locations[:5]
    point_of = np.array([0, 1, 3, 2, 4])
    _exchange_folded(point_of, locations, predicted, pairs, limits, segments_of)
    np.testing.assert_array_equal(point_of, [0, 1, 2, 3, 4])
    # no exchange where it would stretch the neighbour's outer segment: trace 4 holds a far location
    point_of = np.array([0, 1, 3, 2, 5])
    _exchange_folded(point_of, locations, predicted, pairs, limits, segments_of)
    np.testing.assert_array_equal(point_of, [0, 1, 3, 2, 5])


def test_a_rope_end_folded_onto_its_neighbour_is_exchanged_back_though_the_marker_above_looks_likelier_wrong():
    from nrusd.track.frame_loop import _exchange_folded

    # rope 0 - 1 - 2 - 3 - 4, 0.1 m segments; the end marker 4 folded up 8 cm beside marker 3 and the two
    # traces took each other's marker: segment (2, 3) reads 0.128 m. Trace 2 misses its prediction by 1 cm,
    # traces 3 and 4 none (each follows the marker it took), so trace 2 is the first suspect; exchanging it
    # with trace 1 does not fit, exchanging trace 3 with the end does (dangling-ropes, one rope, seed 3)
    locations = np.array([[0.0, 1.0, 0.0], [0.1, 1.0, 0.0], [0.2, 1.0, 0.0], [0.3, 1.0, 0.0], [0.3, 1.08, 0.0]])
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    limits = np.full(4, (1.15 * 0.1) ** 2)
    segments_of = np.array([[0, -1], [0, 1], [1, 2], [2, 3], [3, -1]])
    point_of = np.array([0, 1, 2, 4, 3])
    predicted = locations[point_of] + [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    exchanged = _exchange_folded(point_of, locations, predicted, pairs, limits, segments_of)
    np.testing.assert_array_equal(point_of, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(exchanged, [[3, 4]])


def test_a_folds_exchange_moves_back_to_where_the_two_markers_came_closest():
    from nrusd.track.frame_loop import _backdate_exchange

    # two traces 0.1 m apart that close in to 1 cm at frame 4 and part again: their labels crossed there,
    # the fold's exchange came at frame 9
    gap = np.array([0.1, 0.08, 0.06, 0.03, 0.01, 0.02, 0.04, 0.06, 0.08])
    positions = np.concatenate([np.column_stack([np.zeros(9), np.ones(9), np.zeros(9)]),
                                np.column_stack([gap, np.ones(9), np.zeros(9)])])
    initial = np.column_stack([np.arange(9), 9 + np.arange(9)]).astype(np.int64)
    history = np.arange(12, dtype=np.float64).reshape(2, 2, 3)
    n_history, residual = np.array([2, 1]), np.array([[1.0, 2.0], [3.0, 4.0]])
    source = initial.copy()
    _backdate_exchange(9, 0, 1, source, positions, history, n_history, residual, 30, 0.04)
    np.testing.assert_array_equal(source[:5], initial[:5])
    np.testing.assert_array_equal(source[5:], initial[5:, ::-1])
    np.testing.assert_array_equal(history, np.arange(12, dtype=np.float64).reshape(2, 2, 3)[:, ::-1])
    np.testing.assert_array_equal(n_history, [1, 2])
    np.testing.assert_array_equal(residual, [[2.0, 1.0], [4.0, 3.0]])
    # never closer than 1 cm, or the closest frame beyond the lookback or behind a gap: the exchange stays at frame 9
    for closest, lookback, missing_at in ((0.01, 30, None), (0.04, 3, None), (0.04, 30, 6)):
        source = initial.copy()
        if missing_at is not None:
            source[missing_at, 1] = -1
        expected = source.copy()
        _backdate_exchange(9, 0, 1, source, positions, history.copy(), n_history.copy(), residual.copy(), lookback,
                           closest)
        np.testing.assert_array_equal(source, expected)


def test_a_single_rope_whose_end_folds_onto_its_neighbour_keeps_its_labels():
    from nrusd.capture.rigs import make_scene
    from nrusd.repair.gaps import GapParams
    from nrusd.track.pipeline import RopeParams, reconstruct_ropes

    # the end marker folds up past its neighbour at frame 254 and the rope stretches above them from frame 272:
    # 96.17 % when the tracker dropped the marker above instead, 98.76 % when it exchanged the two at frame 272
    scene = make_scene("dangling-ropes", seed=3, n_ropes=1)
    params = RopeParams(track=TrackParams(stationary_seconds=scene.stationary_frames / scene.rate),
                        gaps=GapParams(method="midpoint"))
    result = reconstruct_ropes(scene.frames, params)
    assert result.report["labeling"]["accuracy"] >= 0.999


def test_star_shortcut_gives_the_hungarian_assignment_whenever_it_applies():
    from scipy.optimize import linear_sum_assignment

    from nrusd.track.frame_loop import _assign_stars

    rng = np.random.default_rng(5)
    n_applied = 0
    for _ in range(400):
        n_rows, n_cols = rng.integers(1, 6, size=2)
        cost = rng.uniform(0.0, 0.04, (n_rows, n_cols))
        allowed = rng.random((n_rows, n_cols)) < 0.3
        stars = _assign_stars(cost, allowed)
        if stars is None:
            continue
        n_applied += 1
        big = 1.0 + float(cost[allowed].sum())
        rows, cols = linear_sum_assignment(np.where(allowed, cost, big))
        good = allowed[rows, cols]
        assert sorted(zip(*stars)) == sorted(zip(rows[good], cols[good]))
    assert n_applied > 100  # the shortcut is the common case, and was checked on it


def test_lost_actor_traces_are_found_again_where_their_body_links_hold():
    # seed 9: the hands' actor traces were lost at 10 m/s and never found again, so both rope-end traces
    # took the free hand markers beside them (rope 90.96 %); with body links both hands come back
    rope, actor = separated_jump_rope(9)
    assert rope >= 0.99 and actor >= 0.99


def _turning_wand(n_frames: int = 100):
    """(actor traces (F, 3, 3), rope traces (F, 2, 3)): a wand of three markers 0.25 m apart turning about its
    handle, and a rope hanging 0.15 m below its tip; rope trace 0 holds the wand's middle marker in frames 20-59,
    while the wand's middle trace is lost, rope trace 1 the rope's next marker throughout."""
    t = np.arange(n_frames)
    angle = 0.02 * t
    along = np.column_stack([np.cos(angle), np.sin(angle), np.zeros(n_frames)])
    wand = np.stack([k * 0.25 * along + [0.0, 1.3, 0.0] for k in range(3)], axis=1)
    rope = np.stack([wand[:, 2] + [0.0, -0.15, 0.0], wand[:, 2] + [0.0, -0.30, 0.0]], axis=1)
    actor_positions, rope_positions = wand.copy(), rope.copy()
    actor_positions[20:60, 1] = np.nan
    rope_positions[20:60, 0] = wand[20:60, 1]
    meta = CaptureMeta(rate=100.0)
    return (LabeledTraces.from_positions(actor_positions, meta), LabeledTraces.from_positions(rope_positions, meta),
            wand, rope)


def test_a_rope_run_that_keeps_a_lost_actor_markers_body_links_goes_to_that_marker():
    from nrusd.track.actor import hand_rigid_runs_to_actor

    # ribbon seed 22: the ribbon's first trace, lost by the wand's tip, was found again on the wand's middle
    # marker, whose trace the turning wand had left behind (94.08 % before)
    actor, rope, wand, truth = _turning_wand()
    links = (np.array([[0, 1], [0, 2], [1, 0], [1, 2], [2, 1], [2, 0]]), np.array([0.25, 0.5, 0.25, 0.25, 0.25, 0.5]))
    rope_after, actor_after, n_moved = hand_rigid_runs_to_actor(rope, actor, links, 0.03, 5)
    assert n_moved == 40
    np.testing.assert_array_equal(actor_after.positions, wand)
    assert (actor_after.provenance[20:60, 1] == Provenance.SWAPPED).all()
    assert np.isnan(rope_after.positions[20:60, 0]).all() and (rope_after.provenance[20:60, 0] == Provenance.MISSING).all()
    np.testing.assert_array_equal(rope_after.positions[:, 1], truth[:, 1])  # the rope marker beside the wand stays
    # off with no tolerance; and a run shorter than min_run stays where it is
    assert hand_rigid_runs_to_actor(rope, actor, links, 0.0, 5)[2] == 0
    assert hand_rigid_runs_to_actor(rope, actor, links, 0.03, 41)[2] == 0


def test_rope_markers_lost_while_in_view_are_found_again_by_their_rope_neighbours():
    # seed 27: rope ends and second-to-last markers lost by the tracker stayed unused for seconds while in view
    # (recall 0.850); found again where their measured neighbours put them, they are kept (0.93), and rightly
    _, result = chain_on_rig("dangling-ropes", 27)
    assert result.report["labeling"]["accuracy"] >= 0.999
    assert result.report["labeling"]["recall"] >= 0.92
