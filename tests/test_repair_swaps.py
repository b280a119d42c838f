"""Swap repair (3.4.2), both methods, on ropes whose tips cross and get their labels exchanged."""
from __future__ import annotations

import numpy as np
import pytest

from nrusd.capture.model import CaptureMeta, LabeledTraces, Provenance
from nrusd.errors import ParameterError
from nrusd.repair.stretch import is_stretched
from nrusd.repair.swaps import SwapParams, move_ends_into_lost_middles, repair_swaps
from nrusd.rope.structure import RopeStructure

N_FRAMES = 120


def crossing_ropes():
    """Two 3-marker ropes 0.15 m apart whose tips swing into each other at frame 60 and straight back.

    Returns (truth, structure, frame at which the tips are closest).
    """
    theta = np.clip(0.39 - 0.04 * np.abs(np.arange(N_FRAMES) - 60), -0.2, None)
    positions = np.zeros((N_FRAMES, 6, 3))
    for rope, (x, sign) in enumerate(((0.0, 1.0), (0.15, -1.0))):
        positions[:, 3 * rope] = [x, 0.0, 0.0]
        positions[:, 3 * rope + 1] = [x, -0.2, 0.0]
        positions[:, 3 * rope + 2] = np.stack([x + sign * 0.2 * np.sin(theta), -0.2 - 0.2 * np.cos(theta),
                                               np.full(N_FRAMES, 0.002 * rope)], axis=1)
    structure = RopeStructure.from_positions([np.arange(3), np.arange(3, 6)], positions[0])
    closest = int(np.argmin(np.linalg.norm(positions[:, 2] - positions[:, 5], axis=1)))
    return LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0)), structure, closest


def swapped_after(traces: LabeledTraces, frame: int, a: int, b: int) -> LabeledTraces:
    positions = traces.positions.copy()
    positions[frame:, [a, b]] = positions[frame:, [b, a]]
    return LabeledTraces.from_positions(positions, traces.meta)


@pytest.mark.parametrize("method", ["case", "brute"])
def test_a_swap_after_a_close_pass_is_undone(method):
    truth, structure, closest = crossing_ropes()
    tracked = swapped_after(truth, closest + 1, 2, 5)
    assert is_stretched(tracked.positions, structure, 0.12).any()
    repaired, report = repair_swaps(tracked, structure, SwapParams(), method=method)
    assert report.n_swaps == 1
    # exchanged back from just after the closest approach, where the labels crossed
    assert report.swaps[0, 0] == closest + 1
    assert set(report.swaps[0, 1:]) == {2, 5}
    assert not is_stretched(repaired.positions, structure, 0.12).any()
    np.testing.assert_allclose(repaired.positions, truth.positions)
    moved = repaired.provenance == Provenance.SWAPPED
    assert moved[closest + 1 :, [2, 5]].all() and moved.sum() == 2 * (N_FRAMES - closest - 1)


@pytest.mark.parametrize("method", ["case", "brute"])
def test_clean_traces_are_left_alone(method):
    truth, structure, _ = crossing_ropes()
    repaired, report = repair_swaps(truth, structure, method=method)
    assert report.n_swaps == 0
    np.testing.assert_array_equal(repaired.positions, truth.positions)
    assert (repaired.provenance == Provenance.MEASURED).all()


def test_case_method_finds_a_swap_when_a_trace_resumes_after_a_long_gap():
    truth, structure, closest = crossing_ropes()
    tracked = swapped_after(truth, 90, 2, 5)
    positions = tracked.positions.copy()
    positions[70:90, 2] = np.nan  # trace 2 lost for 20 frames, then picks up the other tip
    tracked = LabeledTraces.from_positions(positions, truth.meta)
    params = SwapParams(min_dist=0.001)  # no close-pass candidates: only the resume-after-gap case remains
    repaired, report = repair_swaps(tracked, structure, params, method="case")
    assert report.n_swaps == 1 and report.swaps[0].tolist() == [90, 2, 5]
    np.testing.assert_allclose(repaired.positions[90:], truth.positions[90:])


def test_a_genuine_stretch_without_a_partner_is_not_swapped():
    truth, structure, _ = crossing_ropes()
    positions = truth.positions.copy()
    positions[60:, 2] += [0.0, -0.1, 0.0]  # the tip pulled away: stretched, but no swap explains it
    tracked = LabeledTraces.from_positions(positions, truth.meta)
    for method in ("case", "brute"):
        repaired, report = repair_swaps(tracked, structure, method=method)
        assert report.n_swaps == 0
        np.testing.assert_array_equal(repaired.positions, tracked.positions)


def test_brute_force_reports_the_permutation_cap():
    truth, structure, closest = crossing_ropes()
    tracked = swapped_after(truth, closest + 1, 2, 5)
    repaired, report = repair_swaps(tracked, structure, SwapParams(max_permutations=6), method="brute")
    assert report.n_swaps == 0 and report.n_capped_frames > 0
    assert "max_permutations=6" in report.messages[0] and "skipped" in report.messages[0]


@pytest.mark.parametrize("changes", [{"alpha": 0.0}, {"min_dist": -1.0}, {"max_gap_len": -1}, {"n_after": 1.5},
                                     {"max_permutations": 1}])
def test_bad_swap_parameters_name_the_parameter(changes):
    with pytest.raises(ParameterError, match=next(iter(changes))):
        SwapParams(**changes)


def test_unknown_method_is_a_parameter_error():
    truth, structure, _ = crossing_ropes()
    with pytest.raises(ParameterError, match="swap method"):
        repair_swaps(truth, structure, method="guess")


@pytest.mark.parametrize("method", ["case", "brute"])
def test_a_swap_the_tracker_undid_itself_is_repaired_only_while_it_lasted(method):
    truth, structure, closest = crossing_ropes()
    positions = truth.positions.copy()
    positions[closest + 1 : 100, [2, 5]] = positions[closest + 1 : 100, [5, 2]]  # swapped, then swapped back at 100
    repaired, report = repair_swaps(LabeledTraces.from_positions(positions, truth.meta), structure, method=method)
    assert report.n_swaps == 1
    np.testing.assert_allclose(repaired.positions, truth.positions)
    assert (repaired.provenance[100:] == Provenance.MEASURED).all()


def test_close_pass_search_finds_exactly_the_pairs_closer_than_min_dist():
    from nrusd.repair.swaps import _close_pairs

    rng = np.random.default_rng(4)
    positions = rng.uniform(-0.1, 0.1, (300, 12, 3))
    # four markers stacked straight down 2.5 cm apart and two side by side: lined up along the axes
    positions[:, :4] = rng.normal(0, 0.002, (300, 1, 3)) + np.arange(4)[:, None] * [0.0, -0.025, 0.0]
    positions[:, 4:6] = [0.0, 0.3, 0.0] + np.arange(2)[:, None] * [0.029, 0.0, 0.0] + rng.normal(0, 0.0005, (300, 2, 3))
    positions[rng.random((300, 12)) < 0.1] = np.nan
    columns = np.array([7, 0, 3, 5, 1, 11, 4, 2, 9])
    frames, i, j = _close_pairs(positions, columns, 0.03)
    block = positions[:, columns]
    distance = np.linalg.norm(block[:, :, None] - block[:, None, :], axis=-1)
    expected = np.nonzero((np.nan_to_num(distance, nan=np.inf) < 0.03) & np.triu(np.ones((9, 9), bool), 1))
    assert len(expected[0]) > 300  # the stacked markers are close in every frame both are seen
    assert sorted(zip(frames.tolist(), i.tolist(), j.tolist())) == sorted(zip(*(e.tolist() for e in expected)))


def test_a_tip_that_carried_on_with_the_other_ropes_lost_tip_hands_that_run_back():
    truth, structure, closest = crossing_ropes()
    positions = truth.positions.copy()
    positions[50:, 5] = np.nan  # the other rope's tip is lost before the pass ...
    positions[closest + 1:, 2] = truth.positions[closest + 1:, 5]  # ... and this tip carries on with it
    tracked = LabeledTraces.from_positions(positions, truth.meta)
    repaired, report = repair_swaps(tracked, structure)
    assert report.n_swaps == 1 and report.swaps[0, 1:].tolist() == [2, 5]
    start = int(report.swaps[0, 0])
    # where the tips pass within 6 cm either could be either; from the crossing on it is exact
    assert np.linalg.norm(truth.positions[start, 2] - truth.positions[start, 5]) < 0.06 and start <= closest + 1
    np.testing.assert_array_equal(repaired.positions[closest + 1:, 5], truth.positions[closest + 1:, 5])
    assert np.isnan(repaired.positions[start:, 2]).all()  # its own tip's data are not there to take
    assert (repaired.provenance[closest + 1:, 5] == Provenance.SWAPPED).all()
    np.testing.assert_array_equal(repaired.positions[:start], tracked.positions[:start])


def test_a_tip_run_that_fits_two_lost_tips_goes_to_the_one_it_carries_on_from():
    # a third rope hangs between the two with its tip blown aside and lost earlier: rope 1's tip, carried on by
    # rope 0's tip trace, fits its segment as well, but lies far from where that tip was last seen
    truth, structure, closest = crossing_ropes()
    between = np.zeros((N_FRAMES, 3, 3))
    between[:, :2] = [[0.075, 0.0, 0.087], [0.075, -0.2, 0.087]]
    between[:, 2] = between[:, 1] + 0.2 * np.array([0.0, -0.6, 0.8])
    exact = np.concatenate([truth.positions[:, :3], between, truth.positions[:, 3:]], axis=1)
    structure = RopeStructure.from_positions([np.arange(3), np.arange(3, 6), np.arange(6, 9)], exact[0])
    positions = exact.copy()
    positions[40:, 5] = np.nan  # the middle rope's tip is lost first ...
    positions[50:, 8] = np.nan  # ... then rope 1's, and rope 0's tip carries on with rope 1's
    positions[closest + 1:, 2] = exact[closest + 1:, 8]
    repaired, report = repair_swaps(LabeledTraces.from_positions(positions, truth.meta), structure)
    assert report.n_swaps == 1 and report.swaps[0, 1:].tolist() == [2, 8]
    np.testing.assert_array_equal(repaired.positions[closest + 1:, 8], exact[closest + 1:, 8])
    assert np.isnan(repaired.positions[40:, 5]).all()  # the middle rope's lost tip got nothing


def test_a_run_that_stretches_only_across_a_gap_goes_to_the_lost_trace_it_fits():
    # two 3-marker ropes hanging 0.4 m apart; from frame 50 rope 0's tip trace holds rope 1's tip, whose
    # own trace is lost, and rope 0's middle is missing: no segment is there to stretch, the span is
    t = np.arange(N_FRAMES)
    positions = np.zeros((N_FRAMES, 6, 3))
    for rope in range(2):
        for k in range(3):
            positions[:, 3 * rope + k] = np.column_stack([0.4 * rope + 0.02 * np.sin(t / 9.0), np.full(N_FRAMES, -0.2 * k),
                                                          np.zeros(N_FRAMES)])
    truth = LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0))
    structure = RopeStructure.from_positions([np.arange(3), np.arange(3, 6)], positions[0])
    tracked = positions.copy()
    tracked[40:, 5] = np.nan
    tracked[50:, 2] = positions[50:, 5]
    tracked[50:, 1] = np.nan
    repaired, report = repair_swaps(LabeledTraces.from_positions(tracked, truth.meta), structure)
    assert report.swaps.tolist() == [[50, 2, 5]]
    np.testing.assert_array_equal(repaired.positions[50:, 5], positions[50:, 5])
    assert np.isnan(repaired.positions[50:, [1, 2]]).all()
    np.testing.assert_array_equal(repaired.positions[:50], tracked[:50])


def _folding_rope():
    """(truth (F, 5, 3), structure): a 5-marker rope hanging straight, 0.2 m segments; from frame 50 its
    end swings up around marker 3, passing 2 cm from marker 2 and on out to the side."""
    t = np.arange(N_FRAMES)
    positions = np.zeros((N_FRAMES, 5, 3))
    for k in range(5):
        positions[:, k] = np.column_stack([0.02 * np.sin(t / 9.0), np.full(N_FRAMES, -0.2 * k), np.zeros(N_FRAMES)])
    structure = RopeStructure.from_positions([np.arange(5)], positions[0])
    angle = 0.1 + 0.03 * (t[50:] - 50)  # from straight up
    positions[50:, 4] = positions[50:, 3] + 0.2 * np.column_stack([np.sin(angle), np.cos(angle), np.zeros(len(angle))])
    return positions, structure


def _end_folded_onto(column: int):
    """(truth, tracked, structure): :func:`_folding_rope` with the end's trace lost from frame 48 and the trace
    of marker ``column`` carrying on with the end from frame 50."""
    positions, structure = _folding_rope()
    tracked = positions.copy()
    tracked[48:, 4] = np.nan
    tracked[50:, column] = positions[50:, 4]
    return positions, tracked, structure


def test_a_marker_inside_a_folding_rope_hands_its_own_rope_ends_run_back():
    # ribbon seed 23: as the rope folds, the trace of marker 2 carries on with the end, whose own trace is
    # lost, and marker 2 is hidden; its segment to marker 1 stretches as the end swings on
    positions, tracked, structure = _end_folded_onto(2)
    repaired, report = repair_swaps(LabeledTraces.from_positions(tracked, CaptureMeta(rate=100.0)), structure)
    assert report.swaps[:, 1:].tolist() == [[2, 4]]
    np.testing.assert_array_equal(repaired.positions[50:, 4], positions[50:, 4])
    assert np.isnan(repaired.positions[50:, 2]).all()
    np.testing.assert_array_equal(repaired.positions[:48], tracked[:48])


def test_a_marker_does_not_hand_its_run_to_an_end_that_is_only_hidden():
    # dangling-ropes seed 98: the top end's trace flickers, marker 3's trace goes astray for two frames,
    # stretching marker 2's segment to it, and is lost with marker 4's; marker 2 lies a segment from marker
    # 1, so it would fit the end's place, but the end is found again within n_after frames: it is not
    # lost, and marker 2's trace keeps its run (before, the exchange handed it the end's marker)
    positions, structure = _folding_rope()
    tracked = positions[:, [0, 1, 2, 3, 3]].copy()
    tracked[:, 4] -= [0.0, 0.2, 0.0]  # hanging straight throughout
    tracked[50:52, 3] += [0.15, 0.0, 0.0]
    tracked[52:, 3:] = np.nan
    for lost in (slice(49, 52), slice(55, 57), slice(63, 64)):
        tracked[lost, 0] = np.nan
    repaired, report = repair_swaps(LabeledTraces.from_positions(tracked, CaptureMeta(rate=100.0)), structure)
    assert report.n_swaps == 0
    np.testing.assert_array_equal(repaired.positions, tracked)


def test_a_marker_does_not_hand_its_run_to_the_lost_end_next_to_it():
    # marker 3's trace holds the folded end's location and the end's trace is lost: the end's one segment
    # is marker 3's own, so nothing could check the move
    _, tracked, structure = _end_folded_onto(3)
    _, report = repair_swaps(LabeledTraces.from_positions(tracked, CaptureMeta(rate=100.0)), structure)
    assert not (report.swaps[:, 1:] == [3, 4]).all(axis=1).any()


def test_a_rope_end_found_again_on_a_lost_marker_two_along_gives_it_that_run():
    # ribbon seed 3: the end's trace was found again on the marker two along as the ribbon folded, that
    # marker's own trace lost; both of its rope neighbours are there, and the run lies within reach of both
    positions, structure = _folding_rope()
    tracked = positions.copy()
    tracked[30:60, 2] = np.nan
    tracked[25:30, 4] = tracked[60:65, 4] = np.nan  # the end lost, found again on marker 2, lost again
    tracked[30:60, 4] = positions[30:60, 2]
    traces = LabeledTraces.from_positions(tracked, CaptureMeta(rate=100.0))
    moved, n_moved = move_ends_into_lost_middles(traces, structure)
    assert n_moved == 30
    np.testing.assert_array_equal(moved.positions[30:60, 2], positions[30:60, 2])
    assert (moved.provenance[30:60, 2] == Provenance.SWAPPED).all() and np.isnan(moved.positions[30:60, 4]).all()
    # a run that strays out of reach of marker 3 in one frame is left
    tracked[45, 4] += [0.0, 0.1, 0.0]
    assert move_ends_into_lost_middles(LabeledTraces.from_positions(tracked, traces.meta), structure)[1] == 0
    # and one with marker 1 missing all along: nothing to check it by
    tracked[45, 4] -= [0.0, 0.1, 0.0]
    tracked[25:65, 1] = np.nan
    assert move_ends_into_lost_middles(LabeledTraces.from_positions(tracked, traces.meta), structure)[1] == 0
