"""Adding unused data back into gaps (3.4.4, eq. 3.9)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_repair_stretch import make_swinging_ropes

from nrusd.capture.model import CaptureMeta, LabeledTraces, Provenance, UnlabeledFrames
from nrusd.errors import CaptureContentError, ParameterError
from nrusd.repair.unused import (
    UnusedParams,
    add_unused,
    add_unused_and_held_back,
    give_up_ambiguous_runs,
    give_up_stretching_runs,
    hand_over_bridging_runs,
    switch_at_jumps,
    switch_at_passes,
)
from nrusd.rope.structure import RopeStructure


def cloud(n_frames: int, points: dict[int, list[np.ndarray]], meta) -> UnlabeledFrames:
    frames = [np.array(points.get(f, []), float).reshape(-1, 3) for f in range(n_frames)]
    return UnlabeledFrames.from_frames(frames, meta)


@pytest.fixture(scope="module")
def ropes():
    return make_swinging_ropes(n_frames=200, seed=5)


def test_a_gap_is_refilled_from_its_unused_locations_and_ghosts_stay_unused(ropes):
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[50:70, 3] = np.nan
    traces = LabeledTraces.from_positions(positions, truth.meta)
    points = {f: [truth.positions[f, 3], truth.positions[f, 3] + [0.5, 0.0, 0.0]] for f in range(50, 70)}
    points[10] = [[3.0, 3.0, 3.0]]
    unused = cloud(truth.n_frames, points, truth.meta)
    filled, remaining = add_unused(traces, unused, structure)
    assert (filled.provenance[50:70, 3] == Provenance.RECOVERED_UNUSED).all()
    np.testing.assert_array_equal(filled.positions, truth.positions)
    assert remaining.n_points == 21  # the far ghosts only
    is_far = np.linalg.norm(remaining.positions - [3.0, 3.0, 3.0], axis=1) < 1e-12
    is_ghost = np.abs(remaining.positions[:, 0] - truth.positions[remaining.frame_of_point(), 3, 0] - 0.5) < 1e-12
    assert np.all(is_far | is_ghost) and is_far.sum() == 1


def test_an_unused_location_that_would_stretch_the_rope_is_not_taken(ropes):
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[100:105, 4] = np.nan  # the rope's last marker
    traces = LabeledTraces.from_positions(positions, truth.meta)
    # 2.9 cm from the previous sample, straight away from the neighbour: 0.229 m > 1.12 x 0.2 m
    outward = truth.positions[99, 4] - truth.positions[99, 3]
    ghost = truth.positions[99, 4] + 0.029 * outward / np.linalg.norm(outward)
    unused = cloud(truth.n_frames, {100: [ghost]}, truth.meta)
    no_gate = UnusedParams(max_prediction_error=np.inf)  # the stretch check alone decides here
    filled, remaining = add_unused(traces, unused, structure, no_gate)
    assert (filled.provenance[100:105, 4] == Provenance.MISSING).all()
    assert remaining.n_points == 1
    # a looser stretch tolerance accepts it
    filled, remaining = add_unused(traces, unused, structure, dataclasses.replace(no_gate, alpha=0.2))
    assert filled.provenance[100, 4] == Provenance.RECOVERED_UNUSED and remaining.n_points == 0


def test_a_location_goes_to_the_gap_end_nearest_to_it(ropes):
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[120, [1, 6]] = np.nan
    traces = LabeledTraces.from_positions(positions, truth.meta)
    unused = cloud(truth.n_frames, {120: [truth.positions[120, 6]]}, truth.meta)
    filled, remaining = add_unused(traces, unused, structure, UnusedParams(max_distance=2.0))
    assert filled.provenance[120, 6] == Provenance.RECOVERED_UNUSED
    assert filled.provenance[120, 1] == Provenance.MISSING and remaining.n_points == 0


def test_nothing_unused_changes_nothing(ropes):
    truth, structure = ropes
    same, remaining = add_unused(truth, None, structure)
    assert same is truth and remaining is None


def test_unused_frames_must_match_the_traces(ropes):
    truth, structure = ropes
    with pytest.raises(CaptureContentError, match="frames"):
        add_unused(truth, cloud(10, {0: [[0, 0, 0]]}, truth.meta), structure)


@pytest.mark.parametrize("changes", [{"alpha": 2.0}, {"max_distance": 0.0}, {"max_prediction_error": 0.0},
                                     {"max_rounds": 0}, {"max_fill_error": -0.01}, {"max_fill_error": np.nan},
                                     {"min_fill_run": 0}, {"min_pass_distance": -1.0}, {"pass_gain": 0.5}, {"taut_gain": 0.9},
                                     {"min_jump": 0.0}, {"whip_radius": np.inf}, {"min_structure_run": -1}])
def test_bad_unused_parameters_name_the_parameter(changes):
    with pytest.raises(ParameterError, match=next(iter(changes))):
        UnusedParams(**changes)


def test_an_unobserved_marker_does_not_take_its_missing_neighbours_location(ropes):
    # The failure of eq. 3.9 alone on the real rope DLO1/62: marker 4 unobserved for a while, its rope
    # neighbour 3 missing too (no eq. 3.4 veto), and another marker's locations unused 2 cm beside
    # marker 4 (there, the neighbour's). The constant-velocity gate (eq. 3.1, s = 2) refuses them.
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[60:80, 3] = np.nan
    positions[60:80, 4] = np.nan
    traces = LabeledTraces.from_positions(positions, truth.meta)
    offset = np.array([0.0, 0.0, 0.02])  # 2 cm: within max_distance (3 cm) of marker 4's previous sample
    near_4 = {f: [truth.positions[f, 4] + offset] for f in range(60, 80)}
    unused = cloud(truth.n_frames, near_4, truth.meta)
    ungated, _ = add_unused(traces, unused, structure, UnusedParams(max_prediction_error=np.inf))
    assert (ungated.provenance[60:80, 4] == Provenance.RECOVERED_UNUSED).all()  # the wrong locations, taken
    filled, remaining = add_unused(traces, unused, structure)
    assert (filled.provenance[60:80, 4] == Provenance.MISSING).all() and remaining.n_points == 20
    # the marker's own locations, where its velocity carries it, still pass the gate
    own = cloud(truth.n_frames, {f: [truth.positions[f, 4]] for f in range(60, 80)}, truth.meta)
    filled, remaining = add_unused(traces, own, structure)
    assert (filled.provenance[60:80, 4] == Provenance.RECOVERED_UNUSED).all() and remaining.n_points == 0
    np.testing.assert_array_equal(filled.positions[60:80, 4], truth.positions[60:80, 4])


def test_a_gap_end_takes_the_location_its_velocity_predicts_not_merely_the_nearest(ropes):
    # dangling-ropes seed 23: nearest to the neighbouring sample (eq. 3.9 alone), a gap end took another
    # rope's marker passing 1.2 cm from its own; its velocity (eq. 3.1, s = 2) tells the two apart
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[125:135, 4] = np.nan
    traces = LabeledTraces.from_positions(positions, truth.meta)
    decoy = truth.positions[124, 4] + [0.0, 0.0, 0.003]  # 3 mm from the last sample; the marker moves 9 mm
    own = truth.positions[125:135, 4]
    assert np.linalg.norm(decoy - truth.positions[124, 4]) < np.linalg.norm(own[0] - truth.positions[124, 4])
    points = {f: [truth.positions[f, 4]] for f in range(125, 135)}
    points[125].append(decoy)
    unused = cloud(truth.n_frames, points, truth.meta)
    ungated, _ = add_unused(traces, unused, structure, UnusedParams(max_prediction_error=np.inf))
    np.testing.assert_array_equal(ungated.positions[125, 4], decoy)  # eq. 3.9 alone: the nearer one
    filled, remaining = add_unused(traces, unused, structure)
    np.testing.assert_array_equal(filled.positions[125:135, 4], own)
    assert remaining.n_points == 1 and np.array_equal(remaining.positions[0], decoy)


def test_long_gaps_of_rope_neighbours_are_refilled_from_both_ends(ropes):
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[40:100, [2, 3]] = np.nan  # neighbours on one rope, 60 frames: 30 rounds from each end
    positions[60:62, 7] = np.nan  # and a short gap on the other rope
    traces = LabeledTraces.from_positions(positions, truth.meta)
    points = {f: [truth.positions[f, c] for c in (2, 3, 7) if np.isnan(positions[f, c, 0])] for f in range(40, 100)}
    unused = cloud(truth.n_frames, points, truth.meta)
    filled, remaining = add_unused(traces, unused, structure)
    assert remaining.n_points == 0
    np.testing.assert_array_equal(filled.positions, truth.positions)
    assert (filled.provenance[40:100, [2, 3]] == Provenance.RECOVERED_UNUSED).all()


def _hidden_then_back_elsewhere(truth, column: int, hidden: slice, back_from: int):
    """Traces with ``column`` missing from ``hidden.start`` on; its marker unseen in ``hidden``, unused after."""
    positions = truth.positions.copy()
    positions[hidden.start:, column] = np.nan
    points = {f: [truth.positions[f, column]] for f in range(back_from, truth.n_frames)}
    return LabeledTraces.from_positions(positions, truth.meta), points


def test_a_marker_back_after_a_hidden_stretch_is_found_inside_its_gap_along_the_fill(ropes):
    truth, structure = ropes
    middle = 2  # both rope neighbours present: the fill interpolates
    traces, points = _hidden_then_back_elsewhere(truth, middle, slice(60, 80), 80)
    points[120] = points[120] + [truth.positions[120, middle] + [0.05, 0.0, 0.0]]  # a ghost 5 cm off the fill
    unused = cloud(truth.n_frames, points, truth.meta)
    fill_only = UnusedParams(min_structure_run=0)  # the neighbours' distances would find it too
    # the gap runs to the end and the marker came back far from its last sighting: gap ends never reach it
    plain, left = add_unused(traces, unused, structure, fill_only)
    assert (plain.provenance[60:, middle] == Provenance.MISSING).all() and left.n_points == unused.n_points
    # a fill with the error of a midpoint estimate (1 cm) finds every sample of it, and not the ghost
    estimate = truth.positions + [0.0, 0.0, 0.01]
    found, left = add_unused(traces, unused, structure, fill_only, estimate=estimate)
    assert (found.provenance[80:, middle] == Provenance.RECOVERED_UNUSED).all()
    assert (found.provenance[60:80, middle] == Provenance.MISSING).all()
    np.testing.assert_array_equal(found.positions[80:, middle], truth.positions[80:, middle])
    assert left.n_points == 1 and np.allclose(left.positions[0], truth.positions[120, middle] + [0.05, 0, 0])
    # off by more than max_fill_error, it finds nothing
    far, _ = add_unused(traces, unused, structure, fill_only, estimate=truth.positions + [0.0, 0.0, 0.03])
    assert (far.provenance[60:, middle] == Provenance.MISSING).all()


def test_inside_a_gap_nothing_is_taken_where_it_is_ambiguous_or_the_fill_extrapolates(ropes):
    truth, structure = ropes
    middle, end = 2, 4
    traces, points = _hidden_then_back_elsewhere(truth, middle, slice(60, 80), 80)
    # a second location within reach of the fill in every frame: which one is the marker?
    twin = {f: p + [truth.positions[f, middle] + [0.0, 0.015, 0.0]] for f, p in points.items()}
    twins, _ = add_unused(traces, cloud(truth.n_frames, twin, truth.meta), structure, estimate=truth.positions)
    assert (twins.provenance[60:, middle] == Provenance.MISSING).all()
    # a rope end has one neighbour: its fill is an extrapolation and is not gone by (nor its neighbour, here)
    traces, points = _hidden_then_back_elsewhere(truth, end, slice(60, 80), 80)
    ends, _ = add_unused(traces, cloud(truth.n_frames, points, truth.meta), structure, estimate=truth.positions,
                         params=UnusedParams(min_structure_run=0))
    assert (ends.provenance[60:, end] == Provenance.MISSING).all()
    # runs shorter than min_fill_run are not taken
    traces, points = _hidden_then_back_elsewhere(truth, middle, slice(60, 80), 196)
    short, _ = add_unused(traces, cloud(truth.n_frames, points, truth.meta), structure, estimate=truth.positions)
    assert (short.provenance[60:, middle] == Provenance.MISSING).all()


def test_a_lost_rope_end_is_found_again_where_its_neighbour_says(ropes):
    # back far from its last sighting after 20 frames unseen, to the end of the take: no gap end reaches
    # it and its fill extrapolates, but it lies at its rest length from its found neighbour
    truth, structure = ropes
    end = 4
    traces, points = _hidden_then_back_elsewhere(truth, end, slice(60, 80), 80)
    points[150] = points[150] + [truth.positions[150, 3] + [0.0, 0.05, 0.0]]  # a ghost off the neighbour's shell
    found, left = add_unused(traces, cloud(truth.n_frames, points, truth.meta), structure)
    assert (found.provenance[80:, end] == Provenance.RECOVERED_UNUSED).all()
    assert (found.provenance[60:80, end] == Provenance.MISSING).all()
    np.testing.assert_array_equal(found.positions[80:, end], truth.positions[80:, end])
    assert left.n_points == 1
    # the neighbour found again from the unused data itself (not measured there) says as much
    provenance = traces.provenance.copy()
    provenance[40:, 3] = Provenance.RECOVERED_UNUSED
    found, _ = add_unused(traces.replace(provenance=provenance), cloud(truth.n_frames, points, truth.meta), structure)
    np.testing.assert_array_equal(found.positions[80:, end], truth.positions[80:, end])
    # a run shorter than min_structure_run is no evidence: a glint can sit on the shell that long
    traces, points = _hidden_then_back_elsewhere(truth, end, slice(60, 80), truth.n_frames - 19)
    short, _ = add_unused(traces, cloud(truth.n_frames, points, truth.meta), structure)
    assert (short.provenance[60:, end] == Provenance.MISSING).all()


def test_held_back_locations_are_found_again_as_a_run_on_a_lost_traces_shell_but_never_from_a_gap_end(ropes):
    truth, structure = ropes
    end = 4
    nothing = cloud(truth.n_frames, {}, truth.meta)
    # the end back elsewhere after 20 frames unseen, all its locations disputed by the trackers
    traces, points = _hidden_then_back_elsewhere(truth, end, slice(60, 80), 80)
    found, left, held = add_unused_and_held_back(traces, nothing, cloud(truth.n_frames, points, truth.meta), structure)
    assert (found.provenance[80:, end] == Provenance.RECOVERED_UNUSED).all()
    np.testing.assert_array_equal(found.positions[80:, end], truth.positions[80:, end])
    assert left.n_points == 0 and held.n_points == 0
    # seen all along from the gap's start: as unused data the gap end grows into it, held back it does not
    positions = truth.positions.copy()
    positions[60:, end] = np.nan
    traces = LabeledTraces.from_positions(positions, truth.meta)
    seen = cloud(truth.n_frames, {f: [truth.positions[f, end]] for f in range(60, truth.n_frames)}, truth.meta)
    grown, _ = add_unused(traces, seen, structure, from_structure=False)
    assert (grown.provenance[60:, end] == Provenance.RECOVERED_UNUSED).all()
    kept, left, held = add_unused_and_held_back(traces, nothing, seen, structure, from_structure=False)
    assert (kept.provenance[60:, end] == Provenance.MISSING).all() and held.n_points == seen.n_points


def test_the_repair_rounds_go_on_to_find_a_lost_end_by_its_neighbour_when_the_first_changes_nothing(ropes):
    # the first round finds lost traces by gap ends alone; that it changes nothing settles nothing
    from nrusd.track.pipeline import repair_ropes

    truth, structure = ropes
    end = 4
    traces, points = _hidden_then_back_elsewhere(truth, end, slice(60, 80), 80)
    repaired = repair_ropes(traces, cloud(truth.n_frames, points, truth.meta), structure)
    assert repaired.rounds >= 2 and repaired.report["per_round"][0]["recovered_unused"] == 0
    np.testing.assert_array_equal(repaired.traces.positions[80:, end], truth.positions[80:, end])
    assert (repaired.traces.provenance[80:, end] == Provenance.RECOVERED_UNUSED).all()


def test_a_rope_lost_from_its_anchored_end_down_is_found_again_from_the_point_it_hangs_from():
    truth, _ = make_swinging_ropes(n_frames=400, n_ropes=2, seed=3)
    keep = np.array([1, 2, 3, 4, 6, 7, 8, 9])  # not the markers at the fixed points: each rope hangs 0.2 m below one
    structure = RopeStructure((np.arange(4), np.arange(4, 8)), (np.full(3, 0.2), np.full(3, 0.2)))
    positions = truth.positions[:, keep].copy()
    positions[150:, :4] = np.nan  # rope 0 lost from frame 150, unseen for 20 frames, back far from where it was
    points = {f: list(truth.positions[f, keep[:4]]) for f in range(170, 400)}
    traces = LabeledTraces.from_positions(positions, truth.meta)
    found, _ = add_unused(traces, cloud(truth.n_frames, points, truth.meta), structure)
    recovered = found.provenance[170:, :4] == Provenance.RECOVERED_UNUSED
    assert recovered.mean() > 0.9 and (found.provenance[150:170, :4] == Provenance.MISSING).all()
    np.testing.assert_array_equal(found.positions[170:, :4][recovered], truth.positions[170:, keep[:4]][recovered])
    # hanging from a marker (the fixed one, found throughout), the end is found beside it as before
    with_top = truth.positions.copy()
    with_top[150:, 1:5] = np.nan
    found, _ = add_unused(LabeledTraces.from_positions(with_top, truth.meta), cloud(truth.n_frames, points, truth.meta),
                          RopeStructure((np.arange(5), np.arange(5, 10)), (np.full(4, 0.2), np.full(4, 0.2))))
    assert (found.provenance[170:, 1:5] == Provenance.RECOVERED_UNUSED).mean() > 0.9


def _two_short_ropes(location: np.ndarray, rival_lost: bool):
    """Two two-marker ropes hanging 0.28 m apart, both ends lost from frame 10 (rope B's with ``rival_lost``),
    and an unused ``location (3,)`` in frames 10-59: (traces, unused, structure)."""
    n_frames = 60
    meta = CaptureMeta(rate=100.0, source_format="synthetic")
    positions = np.zeros((n_frames, 4, 3))
    positions[:, 0], positions[:, 1] = [0.0, 2.0, 0.0], [0.0, 1.8, 0.0]
    positions[:, 2], positions[:, 3] = [0.28, 2.0, 0.0], [0.28, 1.8, 0.0]
    positions[10:, 1] = np.nan
    if rival_lost:
        positions[10:, 3] = np.nan
    structure = RopeStructure((np.array([0, 1]), np.array([2, 3])), (np.array([0.2]), np.array([0.2])))
    unused = cloud(n_frames, {f: [location] for f in range(10, n_frames)}, meta)
    return LabeledTraces.from_positions(positions, meta), unused, structure


def test_a_location_within_reach_of_another_ropes_lost_end_is_not_taken():
    # 0.199 m from rope A's anchor (on its end's shell) and 0.108 m from rope B's: it may be B's end
    location = np.array([0.19, 1.94, 0.0])
    traces, unused, structure = _two_short_ropes(location, rival_lost=True)
    found, left = add_unused(traces, unused, structure)
    assert (found.provenance[10:, 1] == Provenance.MISSING).all() and left.n_points == unused.n_points
    # with B's end found, nothing else could be there: A's end takes it
    traces, unused, structure = _two_short_ropes(location, rival_lost=False)
    found, left = add_unused(traces, unused, structure)
    assert (found.provenance[10:, 1] == Provenance.RECOVERED_UNUSED).all() and left.n_points == 0


def test_a_found_markers_split_duplicate_is_not_taken_for_its_lost_neighbour(ropes):
    # the rope's last marker lost; a duplicate of the marker two up sits on its shell around the marker between
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[50:, 4] = np.nan
    traces = LabeledTraces.from_positions(positions, truth.meta)
    duplicate = {f: [truth.positions[f, 2] + [0.005, 0.0, 0.0]] for f in range(50, truth.n_frames)}
    found, left = add_unused(traces, cloud(truth.n_frames, duplicate, truth.meta), structure)
    assert (found.provenance[50:, 4] == Provenance.MISSING).all() and left.n_points == truth.n_frames - 50


def test_a_gap_end_leaves_a_location_where_another_ropes_lost_end_would_be():
    # rope A's end would grow on to a location 1 mm on from its last sample; that location is also where rope
    # B's lost end hangs from B's measured anchor, and off A's own shell (0.15 m from A's anchor, rest 0.2 m)
    n_frames = 40
    meta = CaptureMeta(rate=100.0, source_format="synthetic")
    positions = np.full((n_frames, 4, 3), np.nan)
    path = np.column_stack([0.001 * np.arange(n_frames), np.full(n_frames, 1.8), np.zeros(n_frames)])
    positions[:, 0] = [0.0, 1.95, 0.0]
    positions[:20, 1] = path[:20]
    positions[:, 2] = [0.221, 1.8, 0.0]  # B's anchor: the path lies 0.182-0.201 m from it, on B's end's shell
    structure = RopeStructure((np.array([0, 1]), np.array([2, 3])), (np.array([0.2]), np.array([0.2])))
    unused = cloud(n_frames, {f: [path[f]] for f in range(20, n_frames)}, meta)
    no_seeds = UnusedParams(min_structure_run=0)
    found, left = add_unused(LabeledTraces.from_positions(positions, meta), unused, structure, no_seeds)
    assert (found.provenance[20:, 1] == Provenance.MISSING).all() and left.n_points == unused.n_points
    # with A's anchor unseen A's end has no shell to be off: it grows on (dangling-ropes seed 74)
    unanchored = positions.copy()
    unanchored[20:, 0] = np.nan
    found, left = add_unused(LabeledTraces.from_positions(unanchored, meta), unused, structure, no_seeds)
    assert (found.provenance[20:, 1] == Provenance.RECOVERED_UNUSED).all() and left.n_points == 0
    # with B's anchor unseen there is no other rope's end to be: A's end grows on
    positions[20:, 2] = np.nan
    found, left = add_unused(LabeledTraces.from_positions(positions, meta), unused, structure, no_seeds)
    assert (found.provenance[20:, 1] == Provenance.RECOVERED_UNUSED).all() and left.n_points == 0


def _hanging_rope(n_frames: int = 100):
    """Three markers hanging 0.2 m apart, the end drifting 1 mm per frame along x.

    Returns (meta, frame numbers (F,), the end's true path (F, 3), positions (F, 3, 3), structure).
    """
    t = np.arange(n_frames)
    meta = CaptureMeta(rate=100.0, source_format="synthetic")
    true_end = np.column_stack([0.001 * t, np.full(n_frames, 1.6), np.zeros(n_frames)])
    positions = np.zeros((n_frames, 3, 3))
    positions[:, 0, 1], positions[:, 1, 1] = 2.0, 1.8
    positions[:, 2] = true_end
    structure = RopeStructure((np.arange(3),), (np.array([0.2, 0.2]),))
    return meta, t, true_end, positions, structure


def _passing_marker_scene(marker_seen_after_the_run: bool):
    """A rope end that took a passing marker at frame 40 and lost it at 55, where it would stretch the rope.

    On :func:`_hanging_rope`, the passing marker starts where the end is at frame 40 and moves 1 cm
    per frame the other way, beyond eq. 3.4's limit from frame 55. Returns
    (traces, unused, structure, the end's true path (F, 3)).
    """
    meta, t, true_end, positions, structure = _hanging_rope()
    n_frames = len(t)
    passing = true_end[40] + np.column_stack([-0.01 * (t - 40), np.zeros(n_frames), np.zeros(n_frames)])
    positions[40:55, 2] = passing[40:55]
    positions[55:, 2] = np.nan
    points = {f: [true_end[f]] + ([passing[f]] if f >= 55 and marker_seen_after_the_run else []) for f in range(40, n_frames)}
    return LabeledTraces.from_positions(positions, meta), cloud(n_frames, points, meta), structure, true_end


def test_a_trace_switches_at_a_pass_to_its_marker_when_its_run_ends_stretching_the_rope():
    traces, unused, structure, true_end = _passing_marker_scene(marker_seen_after_the_run=True)
    switched, left, _, given_up = switch_at_passes(traces, unused, structure)
    np.testing.assert_array_equal(switched.positions[40:, 2], true_end[40:])
    assert (switched.provenance[40:, 2] == Provenance.RECOVERED_UNUSED).all()
    assert given_up[40:55, 2].all() and given_up.sum() == 15  # the passing marker's run is unused data again
    left_end = left.frame_of_point() >= 55
    assert left.n_points == 60 and np.allclose(left.positions[left_end, 0], -0.01 * np.arange(15, 60) + 0.04)
    np.testing.assert_array_equal(left.positions[~left_end], traces.positions[40:55, 2])
    np.testing.assert_array_equal(switched.positions[:40], traces.positions[:40])


def test_no_switch_where_the_run_just_ends_or_the_other_way_is_no_longer():
    # the passing marker hidden from frame 55: nothing shows the run was the wrong one
    traces, unused, structure, _ = _passing_marker_scene(marker_seen_after_the_run=False)
    switched, left, _, given_up = switch_at_passes(traces, unused, structure)
    assert not given_up.any() and left.n_points == unused.n_points
    np.testing.assert_array_equal(switched.positions, traces.positions)
    # the way through the unused data (60 frames) must last pass_gain times as long as the run it replaces (15)
    traces, unused, structure, _ = _passing_marker_scene(marker_seen_after_the_run=True)
    _, _, _, given_up = switch_at_passes(traces, unused, structure, UnusedParams(pass_gain=4.5))
    assert not given_up.any()


def test_a_run_that_ends_hidden_is_switched_at_the_pass_only_to_a_way_that_keeps_the_rope_taut():
    # the passing marker rises towards the middle marker, 1 cm per frame: the end's segment sags to 7 cm of its
    # 20 before the marker is hidden at frame 55, while the end's own way keeps it within 4 % of its rest length
    traces, unused, structure, true_end = _passing_marker_scene(marker_seen_after_the_run=False)
    positions = traces.positions.copy()
    positions[40:55, 2] = true_end[40] + 0.01 * np.arange(15)[:, None] * np.array([0.0, 1.0, 0.0])
    traces = LabeledTraces.from_positions(positions, traces.meta)
    switched, left, _, given_up = switch_at_passes(traces, unused, structure)
    np.testing.assert_array_equal(switched.positions[40:, 2], true_end[40:])
    assert given_up[40:55, 2].all() and given_up.sum() == 15
    np.testing.assert_array_equal(left.positions, positions[40:55, 2])
    # asked for a way 100 times tauter than the run (its own strain is 2-4 %, the run's up to 64 %): the run stays
    _, _, _, given_up = switch_at_passes(traces, unused, structure, UnusedParams(taut_gain=100.0))
    assert not given_up.any()


def _out_of_reach_scene(end_seen_until: int, end_hidden: tuple[int, ...] = ()):
    """A rope end whose trace took a passing marker at frame 40 and keeps it to frame 80, its rope's middle missing.

    Four markers hang 0.2 m apart; the third is missing from frame 30, so
    no segment of the end can stretch. The end drifts 1 mm per frame along
    x; the passing marker starts where the end is at frame 40 and moves 1 cm
    per frame the other way, out of the end's reach from the second marker
    (2 x 1.12 x 0.2 m) from frame 65. The end's own locations are unused
    from frame 40 to ``end_seen_until``, but in the frames ``end_hidden``.
    Returns (traces, unused, structure, the end's true path (F, 3)).
    """
    n_frames, t = 100, np.arange(100)
    meta = CaptureMeta(rate=100.0, source_format="synthetic")
    true_end = np.column_stack([0.001 * t, np.full(n_frames, 1.4), np.zeros(n_frames)])
    passing = true_end[40] + np.column_stack([-0.01 * (t - 40), np.zeros(n_frames), np.zeros(n_frames)])
    positions = np.zeros((n_frames, 4, 3))
    positions[:, 0, 1], positions[:, 1, 1], positions[:, 2, 1] = 2.0, 1.8, 1.6
    positions[30:, 2] = np.nan
    positions[:, 3] = true_end
    positions[40:80, 3] = passing[40:80]
    positions[80:, 3] = np.nan
    structure = RopeStructure((np.arange(4),), (np.array([0.2, 0.2, 0.2]),))
    points = {f: [true_end[f]] for f in range(40, end_seen_until) if f not in end_hidden}
    return LabeledTraces.from_positions(positions, meta), cloud(n_frames, points, meta), structure, true_end


def test_a_run_out_of_its_ropes_reach_is_switched_at_the_pass_to_a_way_that_fits():
    traces, unused, structure, true_end = _out_of_reach_scene(end_seen_until=100)
    switched, left, _, given_up = switch_at_passes(traces, unused, structure)
    np.testing.assert_array_equal(switched.positions[40:, 3], true_end[40:])
    assert given_up[40:80, 3].all() and given_up.sum() == 40  # the passing marker's whole run is unused data again
    assert left.n_points == 40
    np.testing.assert_array_equal(switched.positions[:40], traces.positions[:40])


def test_a_way_through_the_unused_data_goes_on_across_frames_its_marker_is_hidden():
    traces, unused, structure, true_end = _out_of_reach_scene(end_seen_until=100, end_hidden=(50, 51))
    switched, _, _, given_up = switch_at_passes(traces, unused, structure)
    assert given_up[40:80, 3].all()
    np.testing.assert_array_equal(switched.positions[[*range(40, 50), *range(52, 100)], 3],
                                  true_end[[*range(40, 50), *range(52, 100)]])
    assert (switched.provenance[50:52, 3] == Provenance.MISSING).all()  # a gap for 3.4.3, not a guess
    # hidden longer than CONTINUATION_HIDDEN frames, the way stops there: too short to replace the run
    traces, unused, structure, _ = _out_of_reach_scene(end_seen_until=100, end_hidden=(50, 51, 52))
    assert not switch_at_passes(traces, unused, structure).given_up.any()


def test_no_switch_where_the_way_through_the_unused_data_ends_before_the_run_leaves_reach():
    # the end hidden from frame 66: its way does not carry on past frame 65 for min_fill_run frames
    traces, unused, structure, _ = _out_of_reach_scene(end_seen_until=66)
    switched, left, _, given_up = switch_at_passes(traces, unused, structure)
    assert not given_up.any() and left.n_points == unused.n_points
    np.testing.assert_array_equal(switched.positions, traces.positions)


def _jumping_end_scene(other_seen_before: int):
    """A rope end whose trace jumps at frame 41 to another marker by the rope's middle (a fold), for 40 frames.

    The end's own locations from frame 41 on are unused, and so are the
    other marker's from ``other_seen_before`` frames before the jump.
    Returns (traces, unused, structure, the end's true path (F, 3)).
    """
    meta, t, true_end, positions, structure = _hanging_rope()
    n_frames = len(t)
    other = np.column_stack([0.15 - 0.0005 * t, np.full(n_frames, 1.8), np.zeros(n_frames)])  # 0.15 m from the middle
    positions[41:81, 2] = other[41:81]
    positions[81:, 2] = np.nan
    points = {f: ([true_end[f]] if f >= 41 else []) + ([other[f]] if 41 - other_seen_before <= f < 41 else [])
              for f in range(n_frames)}
    return LabeledTraces.from_positions(positions, meta), cloud(n_frames, points, meta), structure, true_end


def test_a_trace_that_jumps_to_another_marker_keeps_the_side_its_unused_data_carries_on():
    traces, unused, structure, true_end = _jumping_end_scene(other_seen_before=0)
    switched, left, _, given_up = switch_at_jumps(traces, unused, structure)
    np.testing.assert_array_equal(switched.positions[:, 2], true_end)
    assert (switched.provenance[41:, 2] == Provenance.RECOVERED_UNUSED).all()
    assert given_up[41:81, 2].all() and given_up.sum() == 40  # the other marker's run is unused data again
    np.testing.assert_array_equal(left.positions, traces.positions[41:81, 2])
    np.testing.assert_array_equal(left.frame_of_point(), np.arange(41, 81))
    np.testing.assert_array_equal(switched.positions[:, :2], traces.positions[:, :2])


def test_a_jump_is_left_where_the_run_before_it_does_not_go_on():
    # the end hidden after the jump, the other marker seen for the 41 frames before it (dangling-ropes
    # seed 58): that the later run's marker was in view before proves nothing about whose it is
    traces, unused, structure, _ = _jumping_end_scene(other_seen_before=41)
    keep = unused.frame_of_point() < 41
    unused = cloud(traces.n_frames, {f: [p] for f, p in zip(unused.frame_of_point()[keep], unused.positions[keep])},
                   traces.meta)
    switched, left, _, given_up = switch_at_jumps(traces, unused, structure)
    assert not given_up.any() and left.n_points == unused.n_points == 41
    np.testing.assert_array_equal(switched.positions, traces.positions)
    # nothing unused: the same
    _, _, _, given_up = switch_at_jumps(traces, cloud(traces.n_frames, {0: [[5.0, 5.0, 5.0]]}, traces.meta), structure)
    assert not given_up.any()
    # the end seen on after the jump: it takes its marker back, whatever was seen before
    _, _, _, given_up = switch_at_jumps(*_jumping_end_scene(other_seen_before=41)[:3])
    assert given_up[41:81, 2].all() and given_up.sum() == 40


def test_a_jump_gives_up_only_the_run_up_to_the_next_jump():
    # the trace holds the end up to frame 40, the other marker 41-80, the end again from 81: the middle run
    # is the wrong one and alone is given up, whichever jump finds it
    traces, _, structure, true_end = _jumping_end_scene(other_seen_before=0)
    positions = traces.positions.copy()
    positions[81:, 2] = true_end[81:]
    traces = LabeledTraces.from_positions(positions, traces.meta)
    points = {f: [true_end[f]] for f in range(41, 81)}
    switched, left, _, given_up = switch_at_jumps(traces, cloud(traces.n_frames, points, traces.meta), structure)
    np.testing.assert_array_equal(switched.positions[:, 2], true_end)
    assert given_up[41:81, 2].all() and given_up.sum() == 40
    np.testing.assert_array_equal(left.positions, traces.positions[41:81, 2])


def _stray_run_scene(end_unused_from: int = 31):
    """A rope end whose trace followed a stray marker from a pass at frame 30 to frame 60, then jumped back to the end.

    On :func:`_hanging_rope`, the stray starts where the end is at frame 30
    and drifts 2 mm per frame the other way (9 cm off by frame 60, more than
    ``min_jump``), then is hidden. The end's own locations are unused from
    ``end_unused_from`` to frame 60. Returns (traces, unused, structure, the
    end's true path (F, 3)).
    """
    meta, t, true_end, positions, structure = _hanging_rope()
    n_frames = len(t)
    stray = true_end[30] + np.column_stack([-0.002 * (t - 30), np.zeros(n_frames), np.zeros(n_frames)])
    positions[31:61, 2] = stray[31:61]
    points = {f: [true_end[f]] for f in range(end_unused_from, 61)}
    return LabeledTraces.from_positions(positions, meta), cloud(n_frames, points, meta), structure, true_end


def test_a_jump_back_to_the_marker_whose_way_rejoins_the_trace_gives_up_the_stray_run_before_it():
    traces, unused, structure, true_end = _stray_run_scene()
    switched, left, _, given_up = switch_at_jumps(traces, unused, structure)
    np.testing.assert_array_equal(switched.positions[:, 2], true_end)
    assert (switched.provenance[31:61, 2] == Provenance.RECOVERED_UNUSED).all()
    assert given_up[31:61, 2].all() and given_up.sum() == 30  # the stray's run is unused data again
    np.testing.assert_array_equal(left.positions, traces.positions[31:61, 2])
    np.testing.assert_array_equal(switched.positions[:, :2], traces.positions[:, :2])


def test_a_jump_is_left_where_the_way_back_does_not_rejoin_the_trace():
    # the end's locations unused only from frame 45: the way back ends there, off the stray's run, and proves nothing
    traces, unused, structure, _ = _stray_run_scene(end_unused_from=45)
    switched, left, _, given_up = switch_at_jumps(traces, unused, structure)
    assert not given_up.any() and left.n_points == unused.n_points == 16
    np.testing.assert_array_equal(switched.positions, traces.positions)
    # nor where the trace has no sample where the way would rejoin it
    traces, unused, structure, _ = _stray_run_scene()
    positions = traces.positions.copy()
    positions[30, 2] = np.nan
    _, _, _, given_up = switch_at_jumps(LabeledTraces.from_positions(positions, traces.meta), unused, structure)
    assert not given_up.any()


def test_a_continuation_goes_on_through_a_whip_where_only_one_location_is_near():
    # the end's path steps 2.5 cm back at frame 45: its constant-velocity prediction misses by more
    # than max_prediction_error twice, but its own location is the only one within whip_radius
    traces, unused, structure, true_end = _jumping_end_scene(other_seen_before=0)
    stepped = true_end + np.where(np.arange(len(true_end))[:, None] >= 45, [-0.025, 0.0, 0.0], 0.0)
    points = {f: [stepped[f]] for f in range(41, traces.n_frames)}
    unused = cloud(traces.n_frames, points, traces.meta)
    switched, _, _, given_up = switch_at_jumps(traces, unused, structure)
    np.testing.assert_array_equal(switched.positions[41:, 2], stepped[41:])
    _, _, _, given_up = switch_at_jumps(traces, unused, structure, UnusedParams(whip_radius=0.0))
    assert not given_up.any()  # the way on stops at the step, 4 frames: not enough to show which side is right


def _crossing_ends_scene():
    """Two ropes (anchor, end) whose ends cross at frame 40; the end traces swapped there.

    Rope A's end stays at (0.02, 1.82, 0); rope B's end passes it 1 cm away
    at frame 40, moving 4 mm per frame in x, and leaves eq. 3.4's reach of
    A's anchor at frame 69. A's trace holds B's end from frame 40 to 68,
    B's trace A's end from 40 on; B's end is unused from frame 69.
    Returns (traces, unused, structure, truth (F, 4, 3)).
    """
    n_frames, t = 100, np.arange(100)
    meta = CaptureMeta(rate=100.0, source_format="synthetic")
    truth = np.zeros((n_frames, 4, 3))
    truth[:, 0] = [0.0, 2.0, 0.0]
    truth[:, 1] = [0.02, 1.82, 0.0]
    truth[:, 2] = [0.12, 2.0, 0.0]
    truth[:, 3] = np.column_stack([0.02 + 0.004 * (t - 40), np.full(n_frames, 1.82), np.full(n_frames, 0.01)])
    truth[:35, 3] = np.nan  # B's end is seen from frame 35
    positions = truth.copy()
    positions[40:69, 1] = truth[40:69, 3]
    positions[69:, 1] = np.nan
    positions[40:, 3] = truth[40:, 1]
    structure = RopeStructure((np.array([0, 1]), np.array([2, 3])), (np.array([0.2]), np.array([0.21])))
    unused = cloud(n_frames, {f: [truth[f, 3]] for f in range(69, n_frames)}, meta)
    return LabeledTraces.from_positions(positions, meta), unused, structure, truth


def test_traces_swapped_where_two_ropes_touch_are_exchanged_back_at_the_pass():
    # dangling-ropes seed 20: the ropes touch, so no segment stretches and 3.4.2's test sees no swap; the
    # wrong run ends where B's end leaves A's reach, and B's end goes on in the unused data
    traces, unused, structure, truth = _crossing_ends_scene()
    switched, left, _, given_up = switch_at_passes(traces, unused, structure)
    np.testing.assert_array_equal(switched.positions, truth)
    assert (switched.provenance[69:, 3] == Provenance.RECOVERED_UNUSED).all()
    assert not given_up.any() and left.n_points == 0
    # B's end hidden after frame 75: 6 frames on are not twice the 29 frames exchanged
    short = cloud(traces.n_frames, {f: [truth[f, 3]] for f in range(69, 75)}, traces.meta)
    switched, _, _, _ = switch_at_passes(traces, short, structure)
    np.testing.assert_array_equal(switched.positions, traces.positions)


def _bridged_gap_scene():
    """Two 3-marker ropes 0.1 m apart moving at constant velocity; rope 0's end (trace 2) is lost in frames
    40-59 and rope 1's end (trace 5) jumps onto that marker for those frames, its own marker hidden.
    Returns (truth (F, 6, 3), tracked traces, structure)."""
    t = np.arange(100)[:, None]
    meta = CaptureMeta(rate=100.0, source_format="synthetic")
    base = np.array([[0.0, 2.0, 0.0], [0.0, 1.8, 0.0], [0.0, 1.6, 0.0]])
    positions = np.concatenate([base, base + [0.1, 0.0, 0.0]])[None] + 0.002 * t[:, :, None] * np.array([1.0, 0.0, 0.5])
    tracked = positions.copy()
    tracked[40:60, 2] = np.nan
    tracked[40:60, 5] = positions[40:60, 2]
    tracked[60:63, 5] = np.nan
    structure = RopeStructure((np.arange(3), np.arange(3, 6)), (np.array([0.2, 0.2]), np.array([0.2, 0.2])))
    return positions, LabeledTraces.from_positions(tracked, meta), structure


def test_a_run_that_bridges_another_traces_gap_moves_into_it():
    truth, traces, structure = _bridged_gap_scene()
    moved, n_moved = hand_over_bridging_runs(traces, structure)
    assert n_moved == 1
    np.testing.assert_array_equal(moved.positions[:, 2], truth[:, 2])
    assert (moved.provenance[40:60, 2] == Provenance.SWAPPED).all() and np.isnan(moved.positions[40:63, 5]).all()
    np.testing.assert_array_equal(moved.positions[:40], traces.positions[:40])


def test_a_run_that_one_side_of_a_longer_gap_carries_on_moves_into_it():
    # the marker was lost 10 frames before the other rope's end jumped onto it; its trace is found again
    # on it the frame after that end jumps back to its own marker: only the gap's later side carries on
    truth, traces, structure = _bridged_gap_scene()
    positions = traces.positions.copy()
    positions[30:40, 2] = np.nan
    positions[60:63, 5] = truth[60:63, 5]
    moved, n_moved = hand_over_bridging_runs(LabeledTraces.from_positions(positions, traces.meta), structure)
    assert n_moved == 1
    np.testing.assert_array_equal(moved.positions[40:, 2], truth[40:, 2])
    assert np.isnan(moved.positions[30:40, 2]).all() and (moved.provenance[40:60, 2] == Provenance.SWAPPED).all()
    np.testing.assert_array_equal(moved.positions[60:, 5], truth[60:, 5])
    assert np.isnan(moved.positions[40:60, 5]).all()
    # found again a frame later, the run does not carry it on there: kept
    hidden = positions.copy()
    hidden[60, 2] = np.nan
    assert hand_over_bridging_runs(LabeledTraces.from_positions(hidden, traces.meta), structure)[1] == 0
    # found again 3 cm off the run's way, the trace is on another marker, or the run is not its own: kept
    positions[60:, 2] += [0.03, 0.0, 0.0]
    same = LabeledTraces.from_positions(positions, traces.meta)
    moved, n_moved = hand_over_bridging_runs(same, structure)
    assert n_moved == 0
    np.testing.assert_array_equal(moved.positions, same.positions)


def test_a_run_that_is_its_traces_own_way_stays():
    # the same frames held by a trace that goes on smoothly into them: its own marker, whatever fits the gap
    truth, traces, structure = _bridged_gap_scene()
    positions = traces.positions.copy()
    positions[:, 5] = truth[:, 2] + [0.005, 0.0, 0.0]  # rope 1's end runs beside rope 0's the whole time
    traces = LabeledTraces.from_positions(positions, traces.meta)
    moved, n_moved = hand_over_bridging_runs(traces, structure)
    assert n_moved == 0
    np.testing.assert_array_equal(moved.positions, traces.positions)
    # a run that leaves the gap's way on one side is not the lost marker's either
    _, traces, _ = _bridged_gap_scene()
    positions = traces.positions.copy()
    positions[59, 5] += [0.03, 0.0, 0.0]
    assert hand_over_bridging_runs(LabeledTraces.from_positions(positions, traces.meta), structure)[1] == 0


def _found_again_scene(on_its_own_marker: bool = False):
    """A 3-marker rope moving at 1 cm/frame whose end's trace, lost at frame 40, is found again at 41 on another
    marker 1 cm from its prediction that moves at half the speed (for 19 frames); the end itself is hidden up to
    frame 44 and its locations from 45 on are unused. Returns (traces, unused, structure, the end's path)."""
    n_frames, t = 100, np.arange(100)
    meta = CaptureMeta(rate=100.0, source_format="synthetic")
    positions = np.stack([np.column_stack([0.01 * t, np.full(n_frames, y), np.zeros(n_frames)]) for y in (2.0, 1.8, 1.6)],
                         axis=1)
    true_end = positions[:, 2].copy()
    other = true_end[41] + np.column_stack([0.005 * (t - 41) - 0.008, np.full(n_frames, -0.006), np.zeros(n_frames)])
    positions[40, 2] = np.nan
    if not on_its_own_marker:
        positions[41:60, 2], positions[60:, 2] = other[41:60], np.nan
    points = {f: [(other if on_its_own_marker else true_end)[f]] for f in range(45, n_frames)}
    structure = RopeStructure((np.arange(3),), (np.array([0.2, 0.2]),))
    return LabeledTraces.from_positions(positions, meta), cloud(n_frames, points, meta), structure, true_end


def test_a_trace_found_again_near_its_way_on_another_marker_takes_back_its_own():
    # dangling-ropes seed 90: the run found again lies within the tracker's reach of the prediction, but its
    # marker moves off the way, while the end's own marker comes back on it
    traces, unused, structure, true_end = _found_again_scene()
    switched, left, _, given_up = switch_at_jumps(traces, unused, structure)
    np.testing.assert_array_equal(switched.positions[45:, 2], true_end[45:])
    assert np.isnan(switched.positions[40:45, 2]).all() and given_up[41:60, 2].all() and given_up.sum() == 19
    np.testing.assert_array_equal(left.positions, traces.positions[41:60, 2])
    # found again on its own marker, with another marker's way in the unused data: it stays
    traces, unused, structure, _ = _found_again_scene(on_its_own_marker=True)
    kept, _, _, given_up = switch_at_jumps(traces, unused, structure)
    assert not given_up.any()
    np.testing.assert_array_equal(kept.positions, traces.positions)


def test_held_back_locations_carry_a_switch_and_come_back_apart():
    # the end's own locations are held back (the consensus trackers disputed them): a switch may take them,
    # the samples it gives up are unused data, and what it does not take stays held back
    traces, held, structure, true_end = _found_again_scene()
    ghost = cloud(traces.n_frames, {10: [[5.0, 5.0, 5.0]]}, traces.meta)
    switched, left, held_left, given_up = switch_at_jumps(traces, ghost, structure, held_back=held)
    np.testing.assert_array_equal(switched.positions[45:, 2], true_end[45:])
    assert left.n_points == 1 + 19 and held_left.n_points == 0 and given_up.sum() == 19
    # held back but not taken: returned as held back
    far = cloud(traces.n_frames, {f: [true_end[f] + [0.0, 0.0, 1.0]] for f in range(45, 50)}, traces.meta)
    result = switch_at_jumps(traces, ghost, structure, held_back=far)
    assert result.held_back.n_points == 5 and result.unused.n_points == 1 and not result.given_up.any()


def _stretching_run_scene(wrong_start: int, wrong_stop: int, jump_at: int | None = None):
    """Three markers hang 0.2 m apart and swing 1 mm per frame along x; the middle trace holds a wrong run.

    The middle trace misses its marker from ``wrong_start`` to ``wrong_stop``
    and holds a ghost there instead: 5 cm beside the marker, and from frame
    50 on drifting 4 mm per frame towards the rope's far end, so that only
    its sample at frame 54 stretches a segment past (1 + alpha) x rest.
    With ``jump_at``, the middle trace has its own marker right up to that
    frame and jumps onto the ghost there (no gap between). Returns (traces, unused, structure, true positions (F, 3, 3)).
    """
    n_frames, t = 100, np.arange(100)
    meta = CaptureMeta(rate=100.0, source_format="synthetic")
    truth = np.zeros((n_frames, 3, 3))
    truth[..., 0] = 0.001 * t[:, None]
    truth[..., 1] = [2.0, 1.8, 1.6]
    positions = truth.copy()
    ghost = truth[:, 1] + [0.0, 0.0, 0.05]
    ghost[50:, 1] -= 0.004 * (t[50:] - 49)
    positions[wrong_start:wrong_stop, 1] = ghost[wrong_start:wrong_stop]
    if jump_at is None:
        positions[[wrong_start - 1, wrong_stop], 1] = np.nan  # gaps around the wrong run
    structure = RopeStructure((np.arange(3),), (np.array([0.2, 0.2]),))
    points = {f: [truth[f, 1]] for f in range(wrong_start, wrong_stop)}
    return LabeledTraces.from_positions(positions, meta), cloud(n_frames, points, meta), structure, truth


def test_a_run_on_another_ropes_lost_end_off_its_own_shell_is_given_up():
    # two ropes hanging 0.15 m apart, segments 0.2 m: rope B's end lies within reach of B's found fourth marker
    # but 0.25 m from rope A's fourth, off A's shell, though not beyond A's reach either (eq. 3.4 passes)
    heights = np.array([1.0, 0.8, 0.6, 0.4, 0.2])
    rope_a = np.column_stack([np.zeros(5), heights, np.zeros(5)])
    positions = np.tile(np.concatenate([rope_a, rope_a + [0.15, 0.0, 0.0]])[None], (40, 1, 1))
    structure = RopeStructure((np.arange(5), np.arange(5, 10)), (np.full(4, 0.2), np.full(4, 0.2)))
    meta = CaptureMeta(rate=100.0, source_format="synthetic")
    positions[:, 9] = np.nan  # rope B's end lost all along
    positions[:, 4] = np.nan
    positions[10:30, 4] = positions[0, 8] + [0.0, -0.2, 0.0]  # A's end trace on B's end for 20 frames
    unused = cloud(40, {}, meta)
    kept, left, _, given_up = give_up_ambiguous_runs(LabeledTraces.from_positions(positions, meta), unused, structure)
    assert given_up[10:30, 4].all() and given_up.sum() == 20 and left.n_points == 20
    assert np.isnan(kept.positions[:, 4]).all()
    # on its own marker the run stays: off rope B's reach (0.25 m from B's fourth marker) and on its own shell
    positions[10:30, 4] = rope_a[4]
    _, _, _, given_up = give_up_ambiguous_runs(LabeledTraces.from_positions(positions, meta), unused, structure)
    assert not given_up.any()
    # with rope B's end found, no lost trace may own the run
    positions[10:30, 4] = positions[0, 8] + [0.0, -0.2, 0.0]
    positions[:, 9] = rope_a[4] + [0.15, 0.0, 0.0]
    positions[10:30, 9] = np.nan
    positions[[9, 30], 9] = positions[0, 8] + [0.0, -0.2, 0.0]  # found a frame either side
    _, _, _, given_up = give_up_ambiguous_runs(LabeledTraces.from_positions(positions, meta), unused, structure)
    assert not given_up.any()


def test_the_shorter_of_two_runs_that_stretch_the_rope_is_given_up_whole():
    traces, unused, structure, truth = _stretching_run_scene(41, 55)
    assert (np.linalg.norm(traces.positions[:, 1] - traces.positions[:, 0], axis=-1) > 1.12 * 0.2).sum() == 1  # frame 54 only
    kept, left, _, given_up = give_up_stretching_runs(traces, unused, structure)
    assert given_up[41:55, 1].all() and given_up.sum() == 14  # the whole run, not just its stretching frame
    assert (kept.provenance[41:55, 1] == Provenance.MISSING).all()
    assert left.n_points == unused.n_points + 14  # nothing is lost: the run is unused data again
    np.testing.assert_array_equal(np.sort(left.positions[:, 2]), np.sort(np.concatenate([unused.positions[:, 2], traces.positions[41:55, 1, 2]])))
    np.testing.assert_array_equal(kept.positions[:41], traces.positions[:41])
    np.testing.assert_array_equal(kept.positions[:, [0, 2]], truth[:, [0, 2]])


def test_a_run_that_stretches_the_rope_after_a_jump_is_given_up_from_the_jump():
    traces, unused, structure, _ = _stretching_run_scene(41, 55, jump_at=41)
    kept, _, _, given_up = give_up_stretching_runs(traces, unused, structure)
    assert given_up[41:55, 1].all() and given_up.sum() == 14  # the marker's own samples before the 5 cm jump stay
    np.testing.assert_array_equal(kept.positions[:41, 1], traces.positions[:41, 1])


def test_runs_that_keep_the_rope_or_match_in_length_are_kept():
    traces, unused, structure, _ = _stretching_run_scene(41, 50)  # the ghost never drifts off: nothing stretches
    kept, left, _, given_up = give_up_stretching_runs(traces, unused, structure)
    assert not given_up.any() and left.n_points == unused.n_points
    np.testing.assert_array_equal(kept.positions, traces.positions)
    # a stretched segment between two runs of the same length: no evidence which is wrong
    positions = np.zeros((10, 2, 3))
    positions[:, 1, 1] = 0.3
    traces = LabeledTraces.from_positions(positions, traces.meta)
    two = RopeStructure((np.arange(2),), (np.array([0.2]),))
    assert not give_up_stretching_runs(traces, None, two).given_up.any()


def test_runs_break_at_gaps_and_jumps_and_a_runs_second_sample_goes_by_its_first():
    from nrusd.repair.unused import _runs_between_jumps

    x = 0.01 * np.arange(20.0)  # 1 cm per frame along x
    x[8:] += 0.05  # a 5 cm jump at frame 8, then on at the same speed
    x[12] += 0.06  # a one-frame glitch: out at 12, back at 13 (a jump from 12's lone sample)
    positions = np.zeros((20, 1, 3))
    positions[:, 0, 0] = x
    present = np.ones((20, 1), dtype=bool)
    present[16] = False  # a gap
    positions[16] = np.nan
    runs = _runs_between_jumps(positions, present, min_jump=0.04)[:, 0]
    expected = [0] * 8 + [1] * 4 + [2] + [3] * 3 + [-1] + [4] * 3
    assert [len(set(runs[np.array(expected) == k])) for k in range(5)] == [1] * 5  # each stretch one run
    assert len(set(runs[present[:, 0]])) == 5 and (runs[~present[:, 0]] == -1).all()  # and all different


def test_a_gap_end_of_a_fast_marker_takes_the_location_its_velocity_predicts_beyond_max_distance(ropes):
    # the rope end moves 35-38 mm a frame through frames 148-157, more than eq. 3.9's 3 cm from its last
    # sample; its constant-velocity prediction misses by under 2 mm (a fast rope: the jump rope rig turns at
    # 10-20 cm a frame)
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[148:158, 4] = np.nan
    traces = LabeledTraces.from_positions(positions, truth.meta)
    assert (np.linalg.norm(np.diff(truth.positions[147:159, 4], axis=0), axis=1) > UnusedParams().max_distance).all()
    points = {f: [truth.positions[f, 4]] for f in range(148, 158)}
    points[148].append(truth.positions[147, 4] + [0.0, 0.0, 0.02])  # a ghost nearer the last sample, off its way
    filled, remaining = add_unused(traces, cloud(truth.n_frames, points, truth.meta), structure)
    np.testing.assert_array_equal(filled.positions[148:158, 4], truth.positions[148:158, 4])
    assert remaining.n_points == 1


def test_structure_runs_link_steps_that_keep_their_velocity():
    from nrusd.repair.unused import _long_runs

    frames = np.arange(30)
    location = np.zeros((30, 3))
    location[:, 0] = 0.1 * frames  # 10 cm a frame, steady: a run however far each step goes
    location[20:, 0] += 0.05  # a 5 cm jump off that way at frame 20 breaks it
    column, index = np.zeros(30, dtype=np.int64), np.arange(30)
    kept_frames, _, _ = _long_runs(frames, column, index, location, max_step=0.04, min_run=15)
    np.testing.assert_array_equal(kept_frames, np.arange(20))
    turning = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.1, 0.0]])  # two 10 cm steps at a right angle
    assert not len(_long_runs(frames[:3], column[:3], index[:3], turning, 0.04, 2)[0])


def _carried_ropes():
    """:func:`make_swinging_ropes` carried along a 0.3 m sway: (truth, structure over markers 1-4 and 6-9).

    Markers 0 and 5, where the ropes hang from, are a hand's markers (on no rope): the ropes' ends keep
    0.2 m from them, but lie on no fixed sphere."""
    truth, _ = make_swinging_ropes(n_frames=400, n_ropes=2, seed=3)
    t = np.arange(truth.n_frames) / truth.rate
    sway = np.stack([0.3 * np.sin(1.3 * t), 0.05 * np.sin(0.7 * t), 0.2 * np.sin(0.9 * t)], axis=1)
    carried = truth.replace(positions=truth.positions + sway[:, None])
    structure = RopeStructure((np.arange(1, 5), np.arange(6, 10)), (np.full(3, 0.2), np.full(3, 0.2)))
    return carried, structure


def test_a_held_rope_end_lost_with_its_rope_is_found_again_beside_the_marker_holding_it():
    from nrusd.rope.structure import hanging_point

    truth, structure = _carried_ropes()
    assert hanging_point(truth.positions[:, 1], 0.2, 0.12) is None  # no fixed point to hang from
    positions = truth.positions.copy()
    positions[150:, 1:5] = np.nan  # rope 0 lost whole from frame 150, unseen for 20 frames, back far from there
    points = {f: list(truth.positions[f, 1:5]) for f in range(170, 400)}
    unused = cloud(truth.n_frames, points, truth.meta)
    found, _ = add_unused(LabeledTraces.from_positions(positions, truth.meta), unused, structure)
    recovered = found.provenance[170:, 1:5] == Provenance.RECOVERED_UNUSED
    assert recovered.mean() > 0.9 and (found.provenance[150:170, 1:5] == Provenance.MISSING).all()
    np.testing.assert_array_equal(found.positions[170:, 1:5][recovered], truth.positions[170:, 1:5][recovered])
    # the hand tracked apart (an actor's traces) holds it just as well; with no hand nothing holds it
    apart = LabeledTraces.from_positions(positions[:, 1:], truth.meta)
    shifted = RopeStructure((np.arange(4), np.arange(5, 9)), structure.rest_lengths)
    found, _ = add_unused(apart, unused, shifted, holders=truth.positions[:, [0]])
    assert (found.provenance[170:, :4] == Provenance.RECOVERED_UNUSED).mean() > 0.9
    alone, _ = add_unused(apart, unused, shifted)
    assert (alone.provenance[170:, :4] == Provenance.RECOVERED_UNUSED).mean() < 0.1


def test_a_held_point_is_the_marker_the_end_keeps_its_distance_to_from_the_grip_on():
    from nrusd.rope.structure import held_point

    truth, _ = _carried_ropes()
    end = truth.positions[:, 1].copy()
    end[:100] = [1.0, 1.0, 1.0]  # on a hook until frame 100, then in the hand
    holders = truth.positions[:, [6, 0, 8]]  # the other rope's markers and the hand
    held = held_point(end, holders, 0.2, 0.12)
    assert held.holder == 1 and held.grip == 100  # the hand, from the grip on
    assert abs(held.radius - 0.2) < 0.01
    # a marker that keeps 0.3 m from the end exactly, as a wrist might for a while: the nearer hand still wins
    steady = end + [0.3, 0.0, 0.0]
    assert held_point(end, np.concatenate([steady[:, None], holders], axis=1), 0.2, 0.12).holder == 2
    assert held_point(end, truth.positions[:, [6, 8]], 0.2, 0.12) is None  # no marker keeps its distance
