"""Eq. 3.4 stretch helpers, and the swinging-rope generator the repair tests share."""
from __future__ import annotations

import numpy as np
import pytest

from nrusd.capture.model import CaptureMeta, LabeledTraces
from nrusd.errors import ParameterError
from nrusd.repair.stretch import (
    RopeReach,
    check_alpha,
    is_stretched,
    segment_lengths,
    stretch_ratios,
)
from nrusd.rope.structure import RopeStructure


def make_swinging_ropes(n_frames: int = 400, n_ropes: int = 2, n_markers: int = 5, seed: int = 0,
                        segment: float = 0.2, amplitude: float = 0.35, rate: float = 100.0):
    """Inextensible hanging chains, each segment swinging in two planes: (truth traces, structure).

    Segment ``k`` of a rope points down, turned by the sum of the first
    ``k`` joint angles (each a sum of two sinusoids), so the ropes bend and
    swing smoothly with exact rest lengths. Ropes hang 0.6 m apart.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / rate
    positions = np.zeros((n_frames, n_ropes * n_markers, 3))
    ropes = []
    for r in range(n_ropes):
        columns = np.arange(r * n_markers, (r + 1) * n_markers)
        ropes.append(columns)
        freq = rng.uniform(0.4, 1.2, size=(n_markers - 1, 2, 2))
        phase = rng.uniform(0, 2 * np.pi, size=(n_markers - 1, 2, 2))
        weight = amplitude / np.arange(1, n_markers)[:, None, None]
        angles = (weight[..., None] * np.sin(2 * np.pi * freq[..., None] * t + phase[..., None])).sum(axis=2)
        swing_x, swing_z = np.cumsum(angles[:, 0], axis=0), np.cumsum(angles[:, 1], axis=0)  # (K-1, F)
        direction = np.stack([np.sin(swing_x) * np.cos(swing_z), -np.cos(swing_x) * np.cos(swing_z), np.sin(swing_z)], axis=-1)
        anchor = np.array([0.6 * r, 2.0, 0.0])
        chain = anchor + segment * np.concatenate([np.zeros((1, n_frames, 3)), np.cumsum(direction, axis=0)])
        positions[:, columns] = chain.transpose(1, 0, 2)
    structure = RopeStructure(tuple(ropes), tuple(np.full(n_markers - 1, segment) for _ in ropes))
    return LabeledTraces.from_positions(positions, CaptureMeta(rate=rate, source_format="synthetic")), structure


def test_generator_ropes_keep_their_rest_lengths():
    truth, structure = make_swinging_ropes()
    ratios = stretch_ratios(truth.positions, structure)
    assert ratios.shape == (truth.n_frames, 8)
    np.testing.assert_allclose(ratios, 1.0, atol=1e-12)
    assert not is_stretched(truth.positions, structure, 0.12).any()
    # and they do move: the tips travel tens of centimetres
    assert np.ptp(truth.positions[:, structure.ropes[0][-1]], axis=0).max() > 0.2


def test_stretched_means_longer_than_one_plus_alpha_rest_lengths():
    structure = RopeStructure((np.array([0, 1, 2]),), (np.array([0.2, 0.2]),))
    positions = np.array([[[0, 0, 0], [0, -0.2 * 1.11, 0], [0, -0.2 * 1.11 - 0.2 * 1.13, 0]]], float)
    assert is_stretched(positions, structure, 0.12).tolist() == [[False, True]]
    # the printed eq. 3.4 (length > alpha x rest) would call both stretched
    assert (segment_lengths(positions, structure.segments()[0]) > 0.12 * 0.2).all()
    positions[0, 2] = np.nan
    assert is_stretched(positions, structure, 0.12).tolist() == [[False, False]]


def test_a_marker_must_lie_within_reach_of_its_nearest_present_rope_mates():
    # a rope 0-1-2-3 hanging 0.2 m apart, one frame; reach over two segments: 2 x 1.12 x 0.2 = 0.448 m
    structure = RopeStructure((np.arange(4),), (np.full(3, 0.2),))
    reach = RopeReach(structure, 5, alpha=0.12)
    positions = np.zeros((2, 5, 3))
    positions[:, :4, 1] = [2.0, 1.8, 1.6, 1.4]
    positions[0, 2] = np.nan  # marker 2 missing in frame 0: marker 3 is checked against marker 1
    near, far = np.array([0.0, 1.8 - 0.447, 0.0]), np.array([0.0, 1.8 - 0.449, 0.0])
    assert reach.fits(positions, 0, 3, near) and not reach.fits(positions, 0, 3, far)
    assert reach.fits(positions, 0, 4, far)  # a trace on no rope has nothing to reach
    assert not reach.fits(positions, 1, 3, near)  # marker 2 present: its own segment (0.247 m) is stretched
    positions[:, 3] = far
    out = reach.out_of_reach(positions)
    # frame 0: 1 and 3 are too far apart across missing 2; frame 1: only a segment stretches (3.4.2's business)
    np.testing.assert_array_equal(out, [[False, True, False, True, False], [False] * 5])


def test_within_reach_answers_fits_for_every_trace_at_once():
    structure = RopeStructure((np.arange(4), np.arange(4, 7)), (np.full(3, 0.2), np.full(2, 0.3)))
    reach = RopeReach(structure, 8, alpha=0.12)
    rng = np.random.default_rng(0)
    positions = rng.uniform(-0.5, 0.5, size=(30, 8, 3))
    positions[rng.random((30, 8)) < 0.4] = np.nan  # whole samples missing, some ropes entirely
    frames = rng.integers(0, 30, size=200)
    points = rng.uniform(-0.5, 0.5, size=(200, 3))
    within = reach.within_reach(positions, frames, points)
    expected = [[reach.fits(positions, f, column, point) for column in range(8)] for f, point in zip(frames, points)]
    np.testing.assert_array_equal(within, expected)
    assert within.any() and not within.all()


def test_strain_is_the_mean_length_error_of_the_segments_a_point_would_make_with_its_present_neighbours():
    # a rope 0-1-2 with rest lengths 0.2 and 0.3, and a marker on no rope
    structure = RopeStructure((np.arange(3),), (np.array([0.2, 0.3]),))
    reach = RopeReach(structure, 4, alpha=0.12)
    positions = np.zeros((3, 4, 3))
    positions[:, :3, 1] = [2.0, 1.8, 1.5]
    positions[1, 2] = np.nan  # frame 1: marker 1's lower neighbour missing
    positions[2, [0, 2]] = np.nan  # frame 2: both missing
    point = np.array([[0.0, 1.75, 0.0]] * 3)  # 0.25 m below marker 0, 0.25 m above marker 2
    strain = reach.strain(positions, np.arange(3), 1, point)
    np.testing.assert_allclose(strain[:2], [(0.25 / 0.2 - 1 + 1 - 0.25 / 0.3) / 2, 0.25 / 0.2 - 1])
    assert np.isnan(strain[2])
    # an end has one neighbour; a trace on no rope none
    np.testing.assert_allclose(reach.strain(positions, np.array([0]), 2, np.array([[0.0, 1.4, 0.0]])), [0.1 / 0.3])
    assert np.isnan(reach.strain(positions, np.arange(3), 3, point)).all()


def test_strains_of_every_sample_are_strain_column_by_column():
    # ropes in any column order, one of a single marker, and a column on no rope
    structure = RopeStructure((np.arange(4), np.array([6, 4, 5]), np.array([7])),
                              (np.full(3, 0.2), np.full(2, 0.3), np.zeros(0)))
    reach = RopeReach(structure, 9, alpha=0.12)
    rng = np.random.default_rng(1)
    positions = rng.uniform(-0.5, 0.5, size=(40, 9, 3))
    positions[rng.random((40, 9)) < 0.3] = np.nan
    frames = np.arange(40)
    expected = np.column_stack([reach.strain(positions, frames, column, positions[:, column]) for column in range(9)])
    np.testing.assert_array_equal(reach.strains(positions), expected)
    assert np.isnan(expected[:, [7, 8]]).all() and not np.isnan(expected).all()


@pytest.mark.parametrize("alpha", [0.0, 1.0, float("nan"), -0.1])
def test_bad_alpha_is_a_parameter_error(alpha):
    with pytest.raises(ParameterError, match="alpha"):
        check_alpha(alpha)


def test_limit_stretch_pulls_only_movable_samples_inside_every_limit():
    from nrusd.repair.stretch import limit_stretch, stretch_ratios

    structure = RopeStructure(ropes=(np.arange(4),), rest_lengths=(np.full(3, 0.1),))
    calm = np.array([[0.0, 0.0, 0.0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]])
    flung = calm.copy()
    flung[1:3] += [0.0, 0.5, 0.2]  # the two middle markers synthesized far off; the ends measured 0.3 m apart
    torn = calm.copy()
    torn[3] = [0.5, 0, 0]  # a measured stretch of the last segment: the data's, not ours to hide
    positions = np.stack([calm, flung, torn])
    movable = np.zeros((3, 4), dtype=bool)
    movable[:2, 1:3] = True
    movable[2, 1] = True  # the torn segment's ends are both measured
    before = positions.copy()
    limit_stretch(positions, movable, structure, 0.12)
    ratios = stretch_ratios(positions, structure)
    assert (ratios[:2] <= 1.12).all()
    np.testing.assert_array_equal(positions[0], before[0])  # nothing stretched: untouched
    np.testing.assert_array_equal(positions[~movable], before[~movable])  # fixed samples never move
    assert ratios[2, 2] > 1.12 and (ratios[2, :2] <= 1.12).all()


def test_limit_stretch_settles_a_near_taut_chain_inside_its_limits():
    from nrusd.repair.stretch import limit_stretch, stretch_ratios

    # fixed ends 0.67 m apart across three 0.2 m segments (limit 3 x 0.224 m): 2 mm of slack for the two
    # synthesized markers between, flung off to the side (dangling-ropes seed 81 left such a chain 1e-4 over)
    structure = RopeStructure(ropes=(np.arange(5),), rest_lengths=(np.full(4, 0.2),))
    positions = np.array([[[-0.2, 0, 0], [0, 0, 0], [0.335, 0.5, 0], [0.536, 0.5, 0], [0.67, 0, 0]]])
    movable = np.array([[False, False, True, True, False]])
    limit_stretch(positions, movable, structure, 0.12)
    assert (stretch_ratios(positions, structure) <= 1.12).all()
