"""The whole rope chain (3.4, Fig. 3.2): tracking, repair rounds, convergence, reverse time, actor scenes."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nrusd.capture.model import Provenance
from nrusd.errors import ParameterError
from nrusd.track import RopeSelection, TrackParams, score_labeling, track_markers
from nrusd.track.pipeline import KEPT_CODES, RopeParams, reconstruct_ropes
from nrusd.eval.track_scenes import swinging_ropes
from test_track import measured_count


def rope_region(truth, n_rope_markers):
    rest = truth.positions[0, :n_rope_markers]
    return tuple(rest.min(0) - 0.05) + tuple(rest.max(0) + 0.05)


def test_chain_fills_every_rope_sample_and_keeps_every_location():
    frames, truth, ropes = swinging_ropes(12, 6.0, gap_rate=0.4, ghost_rate=10.0, jitter=0.0005)
    result = reconstruct_ropes(frames)
    assert result.structure.n_ropes == len(ropes)
    assert result.traces.present.all(), "a rope sample is left unfilled"
    assert measured_count(result.traces) + result.unused.n_points == frames.n_points
    synthesized = ~np.isin(result.traces.provenance, KEPT_CODES)
    assert synthesized.any() and set(np.unique(result.traces.provenance[synthesized])) <= Provenance.synthesized()
    labeling = result.report["labeling"]
    assert labeling["accuracy"] >= 0.999 and labeling["recall"] >= 0.99
    assert result.converged.all() and result.report["converged"] == [True] * len(ropes)
    # filled samples lie near the truth (the gap filler's quality is the repair tests' business)
    marker_of = score_labeling(track_markers(frames).source, frames.labels).marker_of_trace
    error = np.linalg.norm(result.traces.positions - truth.positions[:, marker_of], axis=2)
    assert np.median(error[synthesized]) < 0.03


def test_a_glint_that_shines_through_the_end_of_the_prefix_is_unused_data_not_a_rope():
    from nrusd.capture.model import UnlabeledFrames

    frames, _, ropes = swinging_ropes(3, 3.0)
    # a fixed spot 0.5 m beside the ropes shining from 0.6 s (half the 1 s prefix) into the first frame of motion
    spot = frames.positions.max(axis=0) + 0.5
    shining = range(60, 101)
    chunks = [frames.positions[frames.frame_offsets[f]:frames.frame_offsets[f + 1]] for f in range(frames.n_frames)]
    chunks = [np.vstack([c, spot]) if f in shining else c for f, c in enumerate(chunks)]
    labels = [frames.labels[frames.frame_offsets[f]:frames.frame_offsets[f + 1]] for f in range(frames.n_frames)]
    labels = [np.append(l, -1) if f in shining else l for f, l in enumerate(labels)]
    built = UnlabeledFrames.from_frames(chunks, frames.meta)
    with_glint = UnlabeledFrames(built.positions, built.frame_offsets, frames.meta, labels=np.concatenate(labels))
    result = reconstruct_ropes(with_glint)
    assert sorted(len(r) for r in result.structure.ropes) == sorted(len(r) for r in ropes)
    assert result.traces.n_markers == sum(len(r) for r in ropes)
    assert np.sum(np.all(result.unused.positions == spot, axis=1)) == len(shining)
    assert measured_count(result.traces) + result.unused.n_points == with_glint.n_points
    assert result.report["labeling"]["accuracy"] == 1.0


def test_strict_thresholds_report_non_convergence_per_rope():
    frames, _, ropes = swinging_ropes(14, 4.0, gap_rate=0.5)
    params = RopeParams(max_gap_share=0.0, max_rounds=3)
    result = reconstruct_ropes(frames, params)
    assert not result.converged.any()
    per_round = result.report["per_round"]
    assert 1 <= result.rounds == len(per_round) <= 3
    assert all(len(entry["ropes"]) == len(ropes) and not any(r["converged"] for r in entry["ropes"])
               for entry in per_round)


def test_chain_in_reverse_time_and_with_user_ropes():
    frames, truth, ropes = swinging_ropes(15, 4.0, stationary_at_end=True, gap_rate=0.3)
    result = reconstruct_ropes(frames, reverse=True)
    assert result.report["reverse"] and result.report["labeling"]["accuracy"] >= 0.999
    assert result.traces.present.all()
    ids = track_markers(frames, reverse=True).traces.ids
    user = {"ropes": [list(ids[:6]), list(ids[6:])]}
    mine = reconstruct_ropes(frames, reverse=True, user_ropes=user)
    assert [len(r) for r in mine.structure.ropes] == [6, len(ids) - 6]
    with pytest.raises(ParameterError, match="not both"):
        reconstruct_ropes(frames, user_ropes=user, rope_selection=RopeSelection(ids=(0,)))


def test_actor_scene_gives_rope_and_actor_traces_apart():
    frames, truth, ropes = swinging_ropes(13, 5.0, n_actor=8, gap_rate=0.3, ghost_rate=10.0, jitter=0.0005)
    n_rope = sum(len(r) for r in ropes)
    result = reconstruct_ropes(frames, rope_selection=RopeSelection(region=rope_region(truth, n_rope)))
    assert result.traces.n_markers == n_rope and result.actor_traces.n_markers == truth.n_markers - n_rope
    assert set(result.traces.ids).isdisjoint(result.actor_traces.ids)
    # temporary markers only steered the segmentation: none is left in the repaired rope
    assert not (result.traces.provenance == Provenance.TEMPORARY).any()
    n_actor = int((result.actor_traces.provenance == Provenance.MEASURED).sum())
    assert measured_count(result.traces) + n_actor + result.unused.n_points == frames.n_points
    assert result.report["labeling"]["accuracy"] >= 0.99


def test_rope_params_are_validated():
    with pytest.raises(ParameterError, match="swap_method"):
        RopeParams(swap_method="guess")
    with pytest.raises(ParameterError, match="max_rounds"):
        RopeParams(max_rounds=0)
    with pytest.raises(ParameterError, match="track"):
        RopeParams(track=None)


def test_simulated_dangling_ropes_struck_by_a_stick():
    from nrusd.capture.rigs import make_scene

    scene = make_scene("dangling-ropes", seed=1, duration=3.0)
    params = RopeParams(track=TrackParams(stationary_seconds=scene.stationary_frames / scene.rate))
    result = reconstruct_ropes(scene.frames, params)
    truth_ropes = sorted(tuple(r) for r in scene.structure.ropes)
    marker_of = score_labeling(track_markers(scene.frames, params.track).source, scene.frames.labels).marker_of_trace
    assert sorted(tuple(marker_of[r]) for r in result.structure.ropes) == truth_ropes
    # issue 3 targets 99.9 %. The stick throws rope tips into the next rope (3.6's failure case) and a
    # single tracker carries such a swap on; the consensus of three (TrackParams.consensus) does not
    assert result.report["labeling"]["accuracy"] >= 0.999
    assert result.report["labeling_tracker"]["accuracy"] >= 0.999
    assert result.report["labeling"]["recall"] >= 0.95
    single = reconstruct_ropes(scene.frames, dataclasses.replace(
        params, track=dataclasses.replace(params.track, consensus=False)))
    assert single.report["labeling"]["accuracy"] < result.report["labeling"]["accuracy"]


def test_the_bridged_consensus_labeling_disputes_a_latch_onto_a_lost_marker():
    from nrusd.capture.rigs import make_scene
    from nrusd.repair.gaps import GapParams

    # on this seed a trace of one rope loses its marker for good; the others' velocity-only labelings let
    # a trace of the next rope take that marker when they pass close, and no segment stretches; bridging
    # in the first labeling disputes the latch, and so does bridging the others once they lost the marker
    scene = make_scene("dangling-ropes", seed=14, duration=10.0)
    track = TrackParams(stationary_seconds=scene.stationary_frames / scene.rate)
    chain, tracker = {}, {}
    for first, when_lost in ((True, False), (False, False), (False, True)):
        params = RopeParams(track=dataclasses.replace(track, consensus_bridge=first, bridge_when_lost=when_lost),
                            gaps=GapParams(method="midpoint"))
        report = reconstruct_ropes(scene.frames, params).report
        chain[first, when_lost] = report["labeling"]["accuracy"]
        tracker[first, when_lost] = report["labeling_tracker"]["accuracy"]
    assert tracker[True, False] >= 0.999 and tracker[False, False] < 0.99 and tracker[False, True] >= 0.999
    # repair takes back part of the latch (the switches: 98.2 -> 99.3 %), not all of it
    assert chain[True, False] >= 0.999 and chain[False, False] < chain[True, False]


def _ten_seconds_of_dangling_ropes(seed: int):
    """(scene, RopeReconstruction) of the dangling-ropes rig, seed ``seed``, 10 s, midpoint gap filling."""
    from nrusd.capture.rigs import make_scene
    from nrusd.repair.gaps import GapParams

    scene = make_scene("dangling-ropes", seed=seed, duration=10.0)
    params = RopeParams(track=TrackParams(stationary_seconds=scene.stationary_frames / scene.rate),
                        gaps=GapParams(method="midpoint"))
    return scene, reconstruct_ropes(scene.frames, params)


def test_rope_traces_swapped_where_two_ropes_touch_are_exchanged_back():
    from nrusd.eval.traces import evaluate_traces

    # seed 20: a rope's end and the next rope's fourth marker swap where the ropes touch, so nothing
    # stretches there; the wrong run ends stretching, the end goes on in the unused data (98.51 % before)
    scene, result = _ten_seconds_of_dangling_ropes(20)
    assert result.report["labeling"]["accuracy"] >= 0.999 and result.report["switched_at_passes"] >= 2
    assert evaluate_traces(result.traces, scene.truth, result.structure)["stretch"]["stretched_where_truth_is_not"] == 0


def test_a_run_on_another_ropes_marker_moves_to_its_trace_found_again_where_the_run_leaves_off():
    # seed 26: three folded rope ends meet; a rope end's trace keeps the next rope's end for 31 frames,
    # while that end's own trace is lost 7 frames before and found again on it the frame after (99.725 %)
    _, result = _ten_seconds_of_dangling_ropes(26)
    assert result.report["labeling"]["accuracy"] >= 0.999 and result.report["bridging_runs_moved"] >= 1
