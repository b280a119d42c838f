"""Gap repair (3.4.3) against the truth of swinging ropes."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline, make_interp_spline
from test_repair_stretch import make_swinging_ropes

from nrusd.capture.model import LabeledTraces, Provenance
from nrusd.capture.rigs import ArtifactParams, make_scene
from nrusd.errors import ParameterError
from nrusd.repair.gaps import (
    SPLINE_KNOTS,
    GapParams,
    _GapFiller,
    _rotate_by_triangles,
    _spline_weights,
    blend_by_probes,
    fill_gaps,
    find_gaps,
    fit_neighbour_share,
    midpoint_estimate,
    order_gaps,
)
from nrusd.rope.structure import RopeStructure
from nrusd.repair.stretch import is_stretched


def cut(truth: LabeledTraces, *gaps: tuple[int, int, int]) -> LabeledTraces:
    """Truth with (column, start, stop) samples removed."""
    positions = truth.positions.copy()
    for column, start, stop in gaps:
        positions[start:stop, column] = np.nan
    return LabeledTraces.from_positions(positions, truth.meta)


def gap_error(filled: LabeledTraces, truth: LabeledTraces, column: int, start: int, stop: int) -> float:
    return float(np.linalg.norm(filled.positions[start:stop, column] - truth.positions[start:stop, column], axis=-1).mean())


def linear_error(truth: LabeledTraces, column: int, start: int, stop: int) -> float:
    k, e = start - 1, stop
    w = ((np.arange(start, stop) - k) / (e - k))[:, None]
    guess = truth.positions[k, column] + w * (truth.positions[e, column] - truth.positions[k, column])
    return float(np.linalg.norm(guess - truth.positions[start:stop, column], axis=-1).mean())


@pytest.fixture(scope="module")
def ropes():
    return make_swinging_ropes(n_frames=400, seed=3)


def test_small_gaps_are_linear(ropes):
    truth, structure = ropes
    filled = fill_gaps(cut(truth, (2, 100, 104)), structure)
    assert (filled.provenance[100:104, 2] == Provenance.LINEAR).all()
    k, e = truth.positions[99, 2], truth.positions[104, 2]
    expected = k + (np.arange(1, 5) / 5)[:, None] * (e - k)
    np.testing.assert_allclose(filled.positions[100:104, 2], expected)
    # everything else untouched
    assert (filled.provenance[:100] == Provenance.MEASURED).all()
    np.testing.assert_array_equal(filled.positions[:100], truth.positions[:100])


@pytest.mark.parametrize("column", [1, 2, 4])  # near the anchor, interior, rope end
def test_long_gaps_beat_linear_interpolation_at_least_twofold(ropes, column):
    truth, structure = ropes
    for start, length in ((60, 25), (150, 50), (250, 80)):
        filled = fill_gaps(cut(truth, (column, start, start + length)), structure)
        assert (filled.provenance[start : start + length, column] == Provenance.MIDPOINT).all()
        assert gap_error(filled, truth, column, start, start + length) < 0.5 * linear_error(truth, column, start, start + length)


def test_dissertation_midpoint_method_is_selectable_and_beats_linear_on_long_gaps(ropes):
    truth, structure = ropes
    params = GapParams(method="midpoint")
    errors, linear = [], []
    for column, start in ((2, 50), (3, 150), (4, 250)):
        filled = fill_gaps(cut(truth, (column, start, start + 80)), structure, params)
        assert (filled.provenance[start : start + 80, column] == Provenance.MIDPOINT).all()
        errors.append(gap_error(filled, truth, column, start, start + 80))
        linear.append(linear_error(truth, column, start, start + 80))
    assert np.mean(errors) < 0.5 * np.mean(linear)


def test_fast_path_without_probes_still_beats_linear_and_keeps_lengths(ropes):
    truth, structure = ropes
    holey = cut(truth, (2, 120, 180), (3, 130, 170))
    filled = fill_gaps(holey, structure, GapParams(n_probes=0))
    assert filled.present.all() and not is_stretched(filled.positions, structure, 0.12).any()
    for column, start, stop in ((2, 120, 180), (3, 130, 170)):
        assert gap_error(filled, truth, column, start, stop) < 0.5 * linear_error(truth, column, start, stop)


def test_filled_samples_never_stretch_a_segment(ropes):
    truth, structure = ropes
    positions = truth.positions.copy()
    positions[100:140, 3] = np.nan
    positions[90:150, 4] += [0.0, -0.02, 0.0]  # the rope end measured 2 cm off: a fill next to it must not overstretch
    holey = LabeledTraces.from_positions(positions, truth.meta)
    filled = fill_gaps(holey, structure, GapParams(max_stretch=0.1))
    pairs, rest = structure.segments()
    for a, b in ((2, 3), (3, 4)):
        lengths = np.linalg.norm(filled.positions[100:140, a] - filled.positions[100:140, b], axis=-1)
        assert lengths.max() <= 1.1 * 0.2 * (1 + 1e-6)


def test_filled_gap_converges_to_truth_as_it_shrinks(ropes):
    truth, structure = ropes
    errors = [gap_error(fill_gaps(cut(truth, (3, 200, 200 + n)), structure), truth, 3, 200, 200 + n) for n in (80, 40, 10)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-3  # under a millimetre for a 10-frame gap


def test_gap_session_of_neighbouring_markers_is_filled_without_stretch(ropes):
    truth, structure = ropes
    holey = cut(truth, (1, 100, 160), (2, 110, 140), (3, 90, 180), (7, 30, 45))
    filled = fill_gaps(holey, structure)
    assert filled.present.all()
    assert not is_stretched(filled.positions, structure, 0.12).any()
    for column, start, stop in ((1, 100, 160), (2, 110, 140), (3, 90, 180)):
        assert gap_error(filled, truth, column, start, stop) < 0.5 * linear_error(truth, column, start, stop)


def test_gaps_are_ordered_shortest_first_then_least_motion():
    present = np.ones((50, 3), bool)
    present[10:30, 0] = False
    present[5:15, 1] = False
    present[20:30, 2] = False
    positions = np.zeros((50, 3, 3))
    positions[:, 1, 0] = np.linspace(0, 1, 50)  # trace 1 moves, trace 2 does not
    order = order_gaps(find_gaps(present), positions)
    assert [(g.column, g.length) for g in order] == [(2, 10), (1, 10), (0, 20)]


def test_trace_ends_are_extrapolated_and_an_empty_trace_stays_empty(ropes):
    truth, structure = ropes
    holey = cut(truth, (4, 0, 30), (9, 370, 400))
    positions = holey.positions.copy()
    positions[:, 6] = np.nan
    holey = LabeledTraces.from_positions(positions, truth.meta)
    filled = fill_gaps(holey, structure)
    assert (filled.provenance[:30, 4] == Provenance.EXTRAPOLATED).all()
    assert (filled.provenance[370:, 9] == Provenance.EXTRAPOLATED).all()
    assert (filled.provenance[:, 6] == Provenance.MISSING).all()
    # held offset to the neighbour: close to the truth near the known end
    assert np.linalg.norm(filled.positions[29, 4] - truth.positions[29, 4]) < 0.01
    off = fill_gaps(holey, structure, GapParams(extrapolate=False))
    assert (off.provenance[:30, 4] == Provenance.MISSING).all()


def test_an_interior_marker_lost_to_the_end_is_held_between_its_neighbours():
    from nrusd.capture.model import CaptureMeta

    # a straight 5-marker rope swinging as a pendulum; the middle marker is lost from frame 40 to the end
    angle = 0.6 * np.sin(np.arange(200) / 20.0)
    along = 0.2 * np.arange(5)
    positions = np.stack([np.outer(np.sin(angle), along), -np.outer(np.cos(angle), along), np.zeros((200, 5))], axis=-1)
    truth = LabeledTraces.from_positions(positions, CaptureMeta(rate=100.0))
    structure = RopeStructure.from_positions([np.arange(5)], positions[0])
    filled = fill_gaps(cut(truth, (2, 40, 200)), structure)
    assert (filled.provenance[40:, 2] == Provenance.EXTRAPOLATED).all()
    error = np.linalg.norm(filled.positions[40:, 2] - positions[40:, 2], axis=-1)
    # the offset to one neighbour turns with the rope: held fixed, it misses by up to 18 cm here
    held = positions[40:, 1] + positions[39, 2] - positions[39, 1]
    assert error.max() < 1e-9 and np.linalg.norm(held - positions[40:, 2], axis=-1).max() > 0.15


def test_midpoint_estimate_is_exact_for_a_rigidly_translating_pair():
    offset = np.array([0.05, -0.19, 0.02])
    m_j = np.array([[0.0, 1.0, 0.0], [0.1, 1.1, 0.0], [0.2, 1.2, 0.0]])  # frames k, c, k+n
    m_i = m_j + offset
    estimate = midpoint_estimate(m_i[0], m_i[2], m_j[0], m_j[2], m_j[1], None, alpha=1.0, beta=0.0)
    np.testing.assert_allclose(estimate, m_i[1], atol=1e-12)
    # batched, and the beta term turns the estimate towards the neighbour direction at distance l^c (eq. 3.8)
    tilted = midpoint_estimate(m_i[[0]], m_i[[2]], m_j[[0]], m_j[[2]], m_j[[1]], np.array([[1.0, 0, 0]]), 1.0, 10.0)
    assert tilted.shape == (1, 3)
    assert np.linalg.norm(tilted[0] - m_j[1]) == pytest.approx(np.linalg.norm(offset))
    assert tilted[0, 0] - m_j[1, 0] > estimate[0] - m_j[1, 0]


def test_traces_on_no_rope_get_only_interior_gaps_filled_linearly(ropes):
    truth, structure = ropes
    single = type(structure)((structure.ropes[0],), (structure.rest_lengths[0],))
    filled = fill_gaps(cut(truth, (7, 100, 140), (8, 300, 400)), single)
    assert (filled.provenance[100:140, 7] == Provenance.LINEAR).all()
    assert (filled.provenance[300:, 8] == Provenance.MISSING).all()


@pytest.mark.parametrize("changes", [{"small_gap": 0}, {"method": "spline"}, {"alpha": -1.0},
                                     {"alpha": 0.0, "beta": 0.0}, {"context": 0}, {"n_probes": 9},
                                     {"max_stretch": 0.0}])
def test_bad_gap_parameters_name_the_parameter(changes):
    with pytest.raises(ParameterError, match=next(iter(changes))):
        GapParams(**changes)


@pytest.mark.parametrize("degree", [3, 5])
@pytest.mark.parametrize("known", [(-1, 6), (-2, -1, 6), (-2, -1, 6, 7), (-1, 6, 7), (-3, -2, -1, 6, 7, 8),
                                   tuple(range(-9, 0)) + tuple(range(6, 15))])
def test_spline_weights_reproduce_scipys_not_a_knot_splines(known, degree):
    # through up to degree + 1 points the weights are Lagrange's, beyond they come from a B-spline fit: both must be
    # scipy's not-a-knot spline of that degree (CubicSpline for the cubic)
    values = np.random.default_rng(1).normal(size=(len(known), 5))
    x = np.array(known, float)
    if len(known) <= degree + 1:
        expected = np.polynomial.polynomial.polyval(np.arange(6.0), np.polynomial.polynomial.polyfit(x, values, len(x) - 1)).T
    else:
        expected = make_interp_spline(x, values, k=degree)(np.arange(6.0))
    if degree == 3:
        np.testing.assert_allclose(CubicSpline(x, values, axis=0)(np.arange(6.0)), expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(_spline_weights(known, 6, degree) @ values, expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("degree, tolerance", [(3, 1e-9), (5, 1e-5)])
def test_spline_knots_far_from_a_gap_do_not_matter(degree, tolerance):
    # the reason held splines keep only SPLINE_KNOTS known frames on each side of a gap
    frames = np.r_[-120:0, 30:150]
    values = np.sin(frames / 7.0)[:, None] * np.array([[1.0, 0.3, -0.5]]) + 0.01 * np.random.default_rng(2).normal(size=(240, 3))
    full = make_interp_spline(frames, values, k=degree)(np.arange(30.0))
    near = np.abs(frames - np.where(frames < 0, -1, 30)) < SPLINE_KNOTS
    truncated = _spline_weights(tuple(frames[near].tolist()), 30, degree) @ values[near]
    np.testing.assert_allclose(truncated, full, rtol=0, atol=tolerance)


def test_closed_form_rigid_fit_is_kabschs_svd_solution():
    rng = np.random.default_rng(4)
    reference = rng.normal(size=(200, 3, 3))
    current = reference @ np.linalg.qr(rng.normal(size=(200, 3, 3)))[0] + 0.3 * rng.normal(size=(200, 3, 3))
    current[:20] = reference[:20] * [1, 1, -1]  # mirrored triangles: the best proper rotation, not the reflection
    reference -= reference.mean(axis=1, keepdims=True)
    current -= current.mean(axis=1, keepdims=True)
    vectors = rng.normal(size=(200, 3))
    u, _, vt = np.linalg.svd(np.einsum("nki,nkj->nij", current, reference))
    u[:, :, -1] *= np.sign(np.linalg.det(u @ vt))[:, None]
    expected = np.einsum("nij,nj->ni", u @ vt, vectors)
    np.testing.assert_allclose(_rotate_by_triangles(reference, current, vectors), expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("later", [300, 100])  # far apart: one batch; near: the second must see the first filled
def test_batched_gaps_fill_as_one_after_the_other(ropes, later, monkeypatch):
    # equal-length large gaps that cannot read each other's frames are estimated in one batch: the result
    # must be that of filling them one at a time in the seed's order
    truth, structure = ropes
    holey = cut(truth, (2, 40, 70), (3, later, later + 30), (7, later, later + 30))
    batched = fill_gaps(holey, structure)
    monkeypatch.setattr(_GapFiller, "read_span", lambda self, length: holey.n_frames)  # every gap sees every other
    in_turn = fill_gaps(holey, structure)
    np.testing.assert_allclose(batched.positions, in_turn.positions, rtol=0, atol=1e-12)


def probe_set(errors: dict[str, np.ndarray], n_probes: int = 6) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Estimates that miss the truth (zero) by ``errors[name] (L,)`` metres along x, at the gap and at every probe."""
    found = {name: np.zeros((1 + n_probes, len(e), 3)) for name, e in errors.items()}
    for name, e in errors.items():
        found[name][..., 0] = e
    return found, np.zeros((1 + n_probes, len(next(iter(errors.values()))), 3))


def test_blend_follows_the_better_estimate_frame_by_frame():
    # the spline all but exact at the gap's ends and worst in the middle, the rope's constraints the other way
    # round: per-frame weights beat both, where one weight per gap would have to compromise
    length = 21
    u = (np.arange(length) + 1) / (length + 1)
    spline = 0.02 * u * (1 - u) * 4
    neighbour = np.full(length, 0.01)
    found, truth = probe_set({"spline": spline, "neighbour": neighbour})
    blended = np.abs(blend_by_probes(found, truth)[:, 0])
    assert np.all(blended <= 1.1 * np.minimum(spline, neighbour))
    assert blended.mean() < min(spline.mean(), neighbour.mean())
    # both ends follow the spline, the middle the constraints
    assert blended[0] == pytest.approx(spline[0], rel=0.05) and blended[length // 2] == pytest.approx(0.01, rel=0.1)
    # the error of an interpolant depends on the distance to the nearest end, so both halves are weighed alike
    np.testing.assert_allclose(blended, blended[::-1], rtol=1e-12)


def test_blend_ignores_an_estimate_that_cannot_fill_the_gap_and_probes_it_cannot_fill():
    found, truth = probe_set({"spline": np.full(10, 0.004), "neighbour": np.full(10, 0.001), "rigid": np.full(10, 0.0)})
    found["rigid"][0] = np.nan  # not possible at the gap: exact on the probes, but left out
    found["neighbour"][3] = np.nan  # a probe that not every remaining estimate fills does not count
    truth[3] = 1.0
    blended = blend_by_probes(found, truth)
    assert np.isfinite(blended).all()
    weight = 1 / (1 + (1 / 4) ** 4)  # the inverse 4th power of the errors, normalised
    np.testing.assert_allclose(blended[:, 0], weight * 0.001 + (1 - weight) * 0.004, rtol=1e-9)
    # without any probe, the neighbour estimate alone
    found, truth = probe_set({"spline": np.full(10, 0.004), "neighbour": np.full(10, 0.001)}, n_probes=0)
    np.testing.assert_array_equal(blend_by_probes(found, truth), found["neighbour"][0])


def test_blend_of_a_batch_is_the_blend_of_each_gap_alone():
    # gaps blended together: a gap with fewer probes has NaN rows for the rest, an estimate it cannot fill is NaN
    # there only; each comes out as blended alone, the no-probe fallback too
    rng = np.random.default_rng(3)
    length, n_probes = 9, 6
    gaps = []
    for n in (6, 3, 0):
        found = {name: rng.normal(scale=0.01, size=(1 + n, length, 3)) for name in
                 ("neighbour", "midpoint", "spline", "spline+neighbours", "rigid")}
        truth = rng.normal(scale=0.01, size=(1 + n, length, 3))
        gaps.append((found, truth))
    gaps[1][0]["rigid"][0] = np.nan
    gaps[2][0]["neighbour"][0] = np.nan

    def padded(values):
        return np.concatenate([values, np.full((1 + n_probes - len(values), length, 3), np.nan)])

    batch = {name: np.stack([padded(found[name]) for found, _ in gaps]) for name in gaps[0][0]}
    blended = blend_by_probes(batch, np.stack([padded(truth) for _, truth in gaps]))
    for (found, truth), together in zip(gaps, blended):
        np.testing.assert_allclose(together, blend_by_probes(found, truth), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(blended[2], gaps[2][0]["midpoint"][0])  # no probe, no neighbour estimate: midpoint


def test_neighbour_share_is_the_probes_least_squares_fit_left_one_out():
    rng = np.random.default_rng(5)
    n_probes, length = 6, 12
    spline = rng.normal(size=(1 + n_probes, length, 3))
    correction = rng.normal(size=(1 + n_probes, length, 3))
    truth = spline + 0.3 * correction  # the marker misses by 0.3 of its neighbours' mean residual, everywhere
    np.testing.assert_allclose(fit_neighbour_share(spline, spline + correction, truth), truth, atol=1e-12)
    # with noise, probe p gets the least-squares share of the other probes, the gap that of all of them
    truth = spline + 0.3 * correction + 0.5 * rng.normal(size=spline.shape)
    shared = fit_neighbour_share(spline, spline + correction, truth)
    miss, corr = (truth - spline)[1:].reshape(n_probes, -1), correction[1:].reshape(n_probes, -1)
    share = (miss * corr).sum() / (corr * corr).sum()
    np.testing.assert_allclose(shared[0], spline[0] + share * correction[0], atol=1e-12)
    for p in range(n_probes):
        others = np.arange(n_probes) != p
        loo = (miss[others] * corr[others]).sum() / (corr[others] ** 2).sum()
        np.testing.assert_allclose(shared[1 + p], spline[1 + p] + loo * correction[1 + p], atol=1e-12)
    # a correction that points away from the truth gets no share, one that undershoots at most all of it
    np.testing.assert_allclose(fit_neighbour_share(spline, spline + correction, spline - correction), spline, atol=1e-12)
    np.testing.assert_allclose(fit_neighbour_share(spline, spline + correction, spline + 2 * correction),
                               spline + correction, atol=1e-12)


@pytest.fixture(scope="module")
def struck_ropes():
    """Five dangling ropes hit by sweeps of a stick (3.5, Fig. 3.9c): the rig's truth, no artifacts."""
    scene = make_scene("dangling-ropes", seed=21, duration=4.0, artifacts=ArtifactParams.none())
    columns = np.concatenate(scene.structure.ropes)
    remap = np.zeros(scene.truth.n_markers, dtype=np.int64)
    remap[columns] = np.arange(len(columns))
    structure = RopeStructure(tuple(remap[rope] for rope in scene.structure.ropes), scene.structure.rest_lengths)
    truth = LabeledTraces.from_positions(scene.truth.positions[:, columns], scene.truth.meta)
    return truth, structure


def test_short_gaps_in_struck_ropes_beat_the_markers_own_cubic_spline(struck_ropes):
    # the spline peer's best ground: gaps of 5-12 frames, where stick hits bend one rope marker but not its
    # neighbours, so the rope's constraints mislead -- the blend must still do better than the spline alone
    truth, structure = struck_ropes
    rng = np.random.default_rng(0)
    moving = 150  # the stationary prefix (3.4.1) is trivial for every filler
    ours, spline = [], []
    for _ in range(48):
        length = int(rng.integers(5, 13))
        column, start = int(rng.integers(truth.n_markers)), int(rng.integers(moving, truth.n_frames - length - 1))
        holey = cut(truth, (column, start, start + length))
        filled = fill_gaps(holey, structure)
        assert (filled.provenance[start : start + length, column] == Provenance.MIDPOINT).all()
        ours.append(gap_error(filled, truth, column, start, start + length))
        known = holey.present[:, column]
        frames = np.nonzero(known)[0]
        guess = CubicSpline(frames, holey.positions[frames, column], axis=0)(np.arange(start, start + length))
        spline.append(float(np.linalg.norm(guess - truth.positions[start : start + length, column], axis=-1).mean()))
    assert np.mean(ours) < 0.95 * np.mean(spline)


def test_quintic_spline_wins_short_gaps_in_smooth_motion_and_is_not_made_at_a_takes_start(ropes):
    truth, structure = ropes
    filler = _GapFiller(cut(truth, (2, 200, 208), (3, 1, 41)), structure, GapParams())
    found = filler.spline_estimates(np.array([2, 3]), np.array([200, 1]), 8)
    errors = {name: np.linalg.norm(found[name][0] - truth.positions[200:208, 2], axis=-1).mean() for name in ("spline", "quintic")}
    assert errors["quintic"] < 0.5 * errors["spline"]  # acceleration continuity pays in smooth swinging
    # one known sample before a gap at the start of a take: the quintic would extrapolate, so it is not made
    found = filler.spline_estimates(np.array([3]), np.array([1]), 40)
    assert np.isnan(found["quintic"]).all() and np.isfinite(found["spline"]).all()
    filled = fill_gaps(cut(truth, (3, 1, 41)), structure)
    assert (filled.provenance[1:41, 3] == Provenance.MIDPOINT).all()
    assert gap_error(filled, truth, 3, 1, 41) < 0.5 * linear_error(truth, 3, 1, 41)
