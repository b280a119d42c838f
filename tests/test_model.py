"""Array invariants of the capture data model (CSR frames, (F, M, 3) traces, provenance)."""
import numpy as np
import pytest

from nrusd.capture import (
    CaptureMeta,
    LabeledTraces,
    Provenance,
    UnlabeledFrames,
    frames_from_traces,
    traces_from_labeled_frames,
)
from nrusd.errors import CaptureContentError

META = CaptureMeta(rate=100.0)


def random_traces(n_frames=40, n_markers=5, gap_share=0.2, seed=0):
    rng = np.random.default_rng(seed)
    positions = rng.normal(size=(n_frames, n_markers, 3))
    positions[rng.random((n_frames, n_markers)) < gap_share] = np.nan
    return LabeledTraces.from_positions(positions, META)


def test_traces_round_trip_through_unlabeled_frames():
    traces = random_traces()
    frames = frames_from_traces(traces)
    assert frames.n_points == int(traces.present.sum())
    back = traces_from_labeled_frames(frames, n_markers=traces.n_markers)
    np.testing.assert_array_equal(back.positions, traces.positions)
    np.testing.assert_array_equal(back.provenance, traces.provenance)


def test_frame_views_and_counts_match_offsets():
    frames = UnlabeledFrames.from_frames([np.ones((2, 3)), np.zeros((0, 3)), np.full((3, 3), 2.0)], META)
    assert frames.n_frames == 3 and frames.n_points == 5
    np.testing.assert_array_equal(frames.counts, [2, 0, 3])
    np.testing.assert_array_equal(frames.frame_of_point(), [0, 0, 2, 2, 2])
    assert frames.frame(1).shape == (0, 3)
    np.testing.assert_array_equal(frames.frame(2), np.full((3, 3), 2.0))
    tail = frames.slice_frames(1, 3)
    assert tail.n_frames == 2 and tail.n_points == 3 and tail.meta.first_frame == 1


def test_zero_in_zero_out():
    frames = frames_from_traces(LabeledTraces.from_positions(np.full((4, 3, 3), np.nan), META))
    assert frames.n_points == 0 and frames.n_frames == 4


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_unlabeled_frames_reject_non_finite(bad):
    positions = np.zeros((3, 3))
    positions[1, 2] = bad
    with pytest.raises(CaptureContentError, match="NaN or inf"):
        UnlabeledFrames(positions=positions, frame_offsets=np.array([0, 3]), meta=META)


@pytest.mark.parametrize("axes", [[0], [2], [1, 2], [0, 2]])
def test_traces_reject_partial_nan_and_inconsistent_provenance(axes):
    positions = np.zeros((2, 1, 3))
    positions[0, 0, axes] = np.nan
    with pytest.raises(CaptureContentError, match="all of x, y and z"):
        LabeledTraces.from_positions(positions, META)
    positions[0, 0] = np.nan
    positions[1, 0, axes[0]] = np.inf  # a gap is fine, an infinite coordinate is not
    with pytest.raises(CaptureContentError, match="NaN or inf"):
        LabeledTraces.from_positions(positions, META)
    with pytest.raises(CaptureContentError, match="MISSING exactly"):
        LabeledTraces(positions=np.zeros((2, 1, 3)), provenance=np.zeros((2, 1)), meta=META)


def test_bad_offsets_and_rate_are_rejected():
    with pytest.raises(CaptureContentError, match="frame_offsets"):
        UnlabeledFrames(positions=np.zeros((3, 3)), frame_offsets=np.array([0, 2]), meta=META)
    with pytest.raises(CaptureContentError, match="rate"):
        CaptureMeta(rate=0.0)


def test_synthesized_codes_exclude_measured():
    synthesized = Provenance.synthesized()
    assert Provenance.MEASURED not in synthesized and Provenance.MISSING not in synthesized
    assert {Provenance.LINEAR, Provenance.MIDPOINT, Provenance.REGRESSION} <= synthesized
