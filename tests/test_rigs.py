"""Synthetic rope rigs: ground truth, physics and artifacts (issue 2, section 5)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from nrusd.capture.model import CaptureMeta, LabeledTraces
from nrusd.capture.rigs import SCENES, ArtifactParams, RopeScene, make_scene, observe_markers, occlusion_mask
from nrusd.capture.rigs.actor import default_body
from nrusd.errors import ParameterError

ROPE_SCENES = ("dangling-ropes", "dropping-rope", "jump-rope", "ribbon")
ROPE_LENGTHS = {"dangling-ropes": 1.0, "dropping-rope": 1.2, "jump-rope": 2.7, "ribbon": 1.2}  # factory defaults
DURATION = 2.6  # s: 1.5 s stationary prefix + about a second of motion


@pytest.fixture(scope="module")
def scenes() -> dict[str, RopeScene]:
    return {name: make_scene(name, seed=0, duration=DURATION) for name in ROPE_SCENES}


def _runs(mask: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True down each column of an (F, M) bool mask."""
    padded = np.zeros((mask.shape[0] + 2, mask.shape[1]), dtype=np.int8)
    padded[1:-1] = mask
    edges = np.diff(padded, axis=0)
    starts = np.nonzero(edges.T == 1)
    stops = np.nonzero(edges.T == -1)
    return stops[1] - starts[1]


def test_rope_scenes_are_registered():
    assert set(ROPE_SCENES) <= set(SCENES)


@pytest.mark.parametrize("name", ROPE_SCENES)
def test_scene_shapes_and_rope_bookkeeping(scenes, name):
    scene = scenes[name]
    assert isinstance(scene, RopeScene)
    assert scene.rate == 100.0
    assert scene.n_frames == round(DURATION * 100)
    assert not np.isnan(scene.truth.positions).any()
    assert scene.curves.shape[:2] == (scene.n_frames, scene.n_ropes)
    for rope, columns in enumerate(scene.structure.ropes):
        assert np.all(scene.rope_of_trace[columns] == rope)
        np.testing.assert_array_equal(scene.order_along_rope[columns], np.arange(len(columns)))
        # each marker rides on its rope's true centreline, in order from the anchored end
        offsets = np.linalg.norm(scene.truth.positions[:, columns, None] - scene.curves[:, rope, None], axis=-1)
        assert offsets.min(axis=2).max() < 1e-12
        sample = offsets[0].argmin(axis=1)
        assert np.all(np.diff(sample) > 0)
    off_rope = scene.rope_of_trace == -1
    assert np.all(scene.order_along_rope[off_rope] == -1)
    assert off_rope.sum() == {"jump-rope": default_body().n_markers, "ribbon": 3}.get(name, 0)


@pytest.mark.parametrize("name", ROPE_SCENES)
def test_ropes_are_inextensible(scenes, name):
    scene = scenes[name]
    n_samples = scene.curves.shape[2]
    spacing = ROPE_LENGTHS[name] / (n_samples - 1)
    segments = np.linalg.norm(np.diff(scene.curves, axis=2), axis=-1) / spacing
    assert segments.max() < 1.01
    if name != "ribbon":  # a ribbon's centreline shortens where the strip twists; its edges never stretch
        assert segments.min() > 0.99
    # a straight chord never exceeds the arc between two markers (the structure's rest length)
    pairs, rest = scene.structure.segments()
    chords = np.linalg.norm(scene.truth.positions[:, pairs[:, 0]] - scene.truth.positions[:, pairs[:, 1]], axis=-1)
    assert np.all(chords <= rest * 1.01)


@pytest.mark.parametrize("name", ROPE_SCENES)
def test_stationary_prefix_is_still_then_the_scene_moves(scenes, name):
    scene = scenes[name]
    assert scene.stationary_frames >= scene.rate  # at least one second (3.4.1)
    prefix = scene.truth.positions[: scene.stationary_frames]
    assert np.abs(prefix - prefix.mean(axis=0)).max() < 1e-4  # 0.1 mm, far inside any gamma of 3.4.1
    moved = np.linalg.norm(scene.truth.positions - scene.truth.positions[0], axis=-1).max(axis=0)
    assert moved[scene.rope_of_trace >= 0].max() > 0.05


def test_hanging_ropes_start_at_their_rest_lengths(scenes):
    # straight hanging or lying ropes: chord = arc, the rest lengths 3.4.2 reads off the prefix
    for name in ("dangling-ropes", "dropping-rope"):
        scene = scenes[name]
        pairs, rest = scene.structure.segments()
        start = scene.truth.positions[0]
        np.testing.assert_allclose(np.linalg.norm(start[pairs[:, 0]] - start[pairs[:, 1]], axis=1), rest, rtol=2e-3)


def test_same_seed_same_scene_other_seed_differs():
    first = make_scene("ribbon", seed=4, duration=2.0)
    again = make_scene("ribbon", seed=4, duration=2.0)
    other = make_scene("ribbon", seed=5, duration=2.0)
    for name in ("positions", "frame_offsets", "labels"):
        np.testing.assert_array_equal(getattr(first.frames, name), getattr(again.frames, name))
    np.testing.assert_array_equal(first.truth.positions, again.truth.positions)
    np.testing.assert_array_equal(first.curves, again.curves)
    np.testing.assert_array_equal(first.normals, again.normals)
    assert not np.array_equal(first.truth.positions, other.truth.positions)
    assert first.frames.n_points != other.frames.n_points or not np.array_equal(first.frames.positions,
                                                                                 other.frames.positions)
    # motion and artifacts draw from separate streams: the truth does not depend on the artifacts
    clean = make_scene("ribbon", seed=4, duration=2.0, artifacts=ArtifactParams.none())
    np.testing.assert_array_equal(clean.truth.positions, first.truth.positions)


def test_no_artifacts_gives_the_truth_exactly():
    scene = make_scene("ribbon", seed=2, duration=2.0, artifacts=ArtifactParams.none())
    frames = scene.frames
    assert np.all(frames.counts == scene.n_markers)
    assert np.all(frames.labels >= 0)
    np.testing.assert_array_equal(frames.positions, scene.truth.positions[frames.frame_of_point(), frames.labels])
    labels = frames.labels.reshape(scene.n_frames, scene.n_markers)
    assert all(sorted(row) == list(range(scene.n_markers)) for row in labels)
    assert (np.diff(labels, axis=1) < 0).any()  # shuffled within frames: the labeling is the tracker's job
    assert scene.visible_samples().all()


@pytest.mark.parametrize("name", ROPE_SCENES)
def test_every_visible_truth_sample_is_in_the_cloud(scenes, name):
    scene = scenes[name]
    frames = scene.frames
    jitter = ArtifactParams().jitter_std
    frame_of_point = frames.frame_of_point()
    labelled = frames.labels >= 0
    error = np.linalg.norm(frames.positions[labelled] - scene.truth.positions[frame_of_point[labelled],
                                                                               frames.labels[labelled]], axis=1)
    lo, hi = ArtifactParams().split_separation
    # originals sit within jitter of the truth; split duplicates a few mm away (2.4.1)
    assert np.all((error < 6 * jitter) | ((error > lo - 6 * jitter) & (error < hi + 6 * jitter)))
    visible = scene.visible_samples()
    per_marker = np.zeros_like(visible, dtype=np.int64)
    np.add.at(per_marker, (frame_of_point[labelled], frames.labels[labelled]), 1)
    n_originals = int(visible.sum())
    n_duplicates = int(per_marker.sum()) - n_originals
    assert frames.n_points == n_originals + n_duplicates + int((frames.labels == -1).sum())
    assert visible[: scene.stationary_frames].mean() > 0.99  # gaps start after the prefix by default


def test_observed_counts_match_each_artifact():
    rate, n_frames, n_markers = 100.0, 3000, 12
    rng = np.random.default_rng(0)
    positions = np.repeat(rng.uniform(-1, 1, (1, n_markers, 3)), n_frames, axis=0)
    truth = LabeledTraces.from_positions(positions, CaptureMeta(rate=rate))
    clean = ArtifactParams.none()

    ghosts = observe_markers(truth, dataclasses.replace(clean, ghost_rate=5.0), np.random.default_rng(1))
    n_ghost = int((ghosts.labels == -1).sum())
    assert n_ghost > 0 and ghosts.n_points == n_frames * n_markers + n_ghost
    expected = 5.0 * n_frames / rate * ArtifactParams().ghost_lifetime_mean
    assert 0.6 * expected < n_ghost < 1.5 * expected

    splits = observe_markers(truth, dataclasses.replace(clean, split_rate=0.5), np.random.default_rng(2))
    frame_of_point = splits.frame_of_point()
    distance = np.linalg.norm(splits.positions - positions[frame_of_point, splits.labels], axis=1)
    duplicate = distance > 0
    lo, hi = clean.split_separation
    assert duplicate.sum() > 0 and np.all(splits.labels >= 0)
    assert np.all((distance[duplicate] >= lo - 1e-12) & (distance[duplicate] <= hi + 1e-12))

    empty = observe_markers(truth, dataclasses.replace(clean, empty_frame_rate=0.05), np.random.default_rng(3))
    n_empty = int((empty.counts == 0).sum())
    assert 0.03 * n_frames < n_empty < 0.07 * n_frames
    assert set(np.unique(empty.counts)) == {0, n_markers}

    jittered = observe_markers(truth, dataclasses.replace(clean, jitter_std=0.0005), np.random.default_rng(4))
    noise = jittered.positions - positions[jittered.frame_of_point(), jittered.labels]
    assert abs(noise.std() - 0.0005) < 2e-5 and abs(noise.mean()) < 2e-5


def test_gap_lengths_have_many_short_and_some_long_gaps():
    mask = occlusion_mask(30000, 20, 100.0, ArtifactParams(), np.random.default_rng(7))
    lengths = _runs(mask)
    assert len(lengths) > 500
    assert np.mean(lengths <= 5) > 0.6  # most gaps are small (3.4.3 fills them linearly)
    assert np.mean(lengths >= 50) > 0.04  # and some are long (midpoint displacement, 3.4.3)
    assert lengths.max() > 100
    # the Poisson start rate per marker-second is what the parameter says (merged overlaps aside)
    assert 0.8 * 0.2 * 300 * 20 < len(lengths) < 1.05 * 0.2 * 300 * 20
    assert not occlusion_mask(3000, 20, 100.0, ArtifactParams.none(), np.random.default_rng(7)).any()


REAL_GAPPY_CAPTURES = ("ezc3d-testFiles/BTS.c3d", "ezc3d-testFiles/Vicon.c3d",
                       "kineticstoolkit/kinematics_basket_sprint.c3d")


def _gap_statistics(missing: np.ndarray, rate: float) -> tuple[float, float, float]:
    """(gaps per marker-second, share <= 50 ms, share >= 500 ms) of the interior gaps of an (F, M) mask."""
    seen = ~missing
    frame = np.arange(len(missing))[:, None]
    first, last = seen.argmax(axis=0), len(seen) - 1 - seen[::-1].argmax(axis=0)
    lengths = _runs(missing & (frame > first) & (frame < last)) / rate  # seconds
    return len(lengths) / (missing.shape[1] * len(missing) / rate), np.mean(lengths <= 0.05), np.mean(lengths >= 0.5)


def test_gap_statistics_resemble_real_captures(shared_data):
    from nrusd.capture.model import traces_from_labeled_frames
    from nrusd.capture.readers import read_capture

    real = []
    for name in REAL_GAPPY_CAPTURES:
        path = shared_data / name
        if not path.is_file():
            pytest.skip(f"{path} is absent")
        traces = traces_from_labeled_frames(read_capture(path, keep_labels=True))
        real.append(_gap_statistics(np.isnan(traces.positions[..., 0]), traces.rate))
    real = np.array(real)
    synthetic = _gap_statistics(occlusion_mask(30000, 20, 100.0, ArtifactParams(), np.random.default_rng(7)), 100.0)
    low, high = real.min(axis=0), real.max(axis=0)
    assert low[0] <= synthetic[0] <= high[0]  # gap rate per marker-second
    assert low[1] - 0.05 <= synthetic[1] <= high[1]  # most gaps are short
    assert 0 < synthetic[2] <= high[2] + 0.02  # a few are long, as in the sprint capture


def test_time_varying_occlusion_weight_puts_gaps_where_it_is_high():
    n_frames, n_markers = 40000, 6
    weight = np.ones((n_frames, n_markers))
    weight[n_frames // 2:] = 4.0  # the second half is four times as occlusion-prone
    weight[:, 0] = 0.0
    params = dataclasses.replace(ArtifactParams(), gap_long_fraction=0.0, gap_short_max=1)  # 1-frame gaps: starts
    mask = occlusion_mask(n_frames, n_markers, 100.0, params, np.random.default_rng(3), occlusion_weight=weight)
    assert not mask[:, 0].any()
    first, second = mask[: n_frames // 2, 1:].sum(), mask[n_frames // 2:, 1:].sum()
    assert 3.3 < second / first < 4.8
    expected = params.gap_rate * (n_frames / 2 / 100.0) * (n_markers - 1)  # starts in the first half
    assert 0.85 * expected < first < 1.15 * expected


def test_fast_markers_are_lost_more_often():
    from nrusd.capture.rigs import motion_blur_weight

    t = np.arange(2000) / 100.0
    positions = np.zeros((2000, 2, 3))
    positions[:, 1, 0] = 4.0 * t  # 4 m/s: the blur speed doubles the gap rate
    weight = motion_blur_weight(positions, 100.0, ArtifactParams())
    np.testing.assert_allclose(weight[:, 0], 1.0)
    np.testing.assert_allclose(weight[:, 1], 2.0)


def test_occlusion_weight_scales_gaps_per_marker():
    weight = np.zeros(10)
    weight[:5] = 3.0
    mask = occlusion_mask(20000, 10, 100.0, ArtifactParams(), np.random.default_rng(0), occlusion_weight=weight)
    assert mask[:, :5].any(axis=0).all() and not mask[:, 5:].any()


def test_jump_rope_actor_is_rigid_and_turns_the_rope():
    scene = make_scene("jump-rope", seed=1, duration=6.0, artifacts=ArtifactParams.none())
    names = scene.truth.names
    positions = scene.truth.positions
    head = [names.index(n) for n in ("LFHD", "RFHD", "LBHD", "RBHD")]
    distances = np.linalg.norm(positions[:, head, None] - positions[:, None, head], axis=-1)
    np.testing.assert_allclose(distances, np.broadcast_to(distances[0], distances.shape), atol=1e-9)
    hand = positions[:, names.index("LFIN")]
    after_handover = slice(scene.stationary_frames + 100, None)
    rope_end = scene.curves[after_handover, 0, 0]
    assert np.linalg.norm(rope_end - hand[after_handover], axis=1).max() < 0.03  # the rope's end is in the hand
    rope_top = scene.curves[after_handover, 0, :, 1].max(axis=1)
    head_top = positions[after_handover][:, head, 1].max(axis=1)
    assert (rope_top > head_top + 0.2).any()  # the rope swings over the head
    assert scene.curves[after_handover, 0, :, 1].min() < 0.05  # and reaches down to the floor
    # in the T pose (3.3) the rope hangs apart from the actor
    actor = positions[0, scene.rope_of_trace == -1]
    rope = scene.curves[0, 0]
    assert np.linalg.norm(actor[:, None] - rope[None], axis=-1).min() > 0.3


def test_dropping_rope_drops_and_dangling_ropes_are_struck():
    scene = make_scene("dropping-rope", seed=0, duration=4.5, artifacts=ArtifactParams.none())
    top = scene.curves[0, 0, :, 1].max()
    assert np.allclose(scene.curves[0, 0, :, 1], top, atol=1e-3)  # lying on the bar
    assert scene.curves[-1, 0, -1, 1] < top - 0.5 * ROPE_LENGTHS["dropping-rope"]  # hanging off it
    dangling = make_scene("dangling-ropes", seed=0, duration=3.6, artifacts=ArtifactParams.none())
    tips = dangling.curves[:, :, -1]
    assert np.all(np.linalg.norm(tips - tips[0], axis=-1).max(axis=0) > 0.05)  # every rope was hit
    # struck ropes swing into each other but do not pass through: particles of two ropes stay ~1 cm apart
    n_frames, n_ropes, n_samples, _ = dangling.curves.shape
    rope = np.repeat(np.arange(n_ropes), n_samples)
    closest = []
    for frame in dangling.curves.reshape(n_frames, -1, 3):
        pairs = cKDTree(frame).query_pairs(0.02, output_type="ndarray")
        pairs = pairs[rope[pairs[:, 0]] != rope[pairs[:, 1]]]
        closest.append(np.linalg.norm(frame[pairs[:, 0]] - frame[pairs[:, 1]], axis=1).min(initial=1.0))
    assert np.min(closest) > 0.007 and np.mean(np.array(closest) < 0.02) > 0.01  # they did touch


def test_ribbon_normals_are_unit_and_across_the_centreline(scenes):
    scene = scenes["ribbon"]
    assert scene.normals is not None and scene.normals.shape == scene.curves.shape
    np.testing.assert_allclose(np.linalg.norm(scene.normals, axis=-1), 1.0, atol=1e-9)
    tangent = np.gradient(scene.curves, axis=2)
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    assert np.abs(np.einsum("fckd,fckd->fck", tangent, scene.normals)).max() < 1e-6
    assert scenes["dangling-ropes"].normals is None


@pytest.mark.parametrize("changes", [
    {"gap_rate": -1.0}, {"gap_long_fraction": 1.5}, {"jitter_std": float("nan")}, {"gap_short_max": 0},
    {"split_separation": (0.005, 0.002)}, {"ghost_lifetime_mean": 0.5}, {"blur_speed": 0.0},
])
def test_bad_artifact_parameters_are_refused(changes):
    with pytest.raises(ParameterError):
        ArtifactParams(**changes)


@pytest.mark.parametrize("call, word", [
    (lambda: make_scene("no-such-scene"), "dangling-ropes"),
    (lambda: make_scene("dangling-ropes", duration=1.0), "duration"),
    (lambda: make_scene("dangling-ropes", n_ropes=0), "n_ropes"),
    (lambda: make_scene("dangling-ropes", stationary_seconds=0.5), "stationary_seconds"),
    (lambda: make_scene("ribbon", colour="red"), "colour"),
    (lambda: make_scene("ribbon", seed=-1), "seed"),
])
def test_bad_scene_requests_name_the_problem(call, word):
    with pytest.raises(ParameterError, match=word):
        call()


def test_fast_projection_restores_lengths_and_keeps_pins():
    from nrusd.capture.rigs.rope_sim import FastProjection, chain_constraints, ladder_constraints

    rng = np.random.default_rng(0)
    for constraints, n_particles in ((chain_constraints(0, 30), 30), (ladder_constraints(0, 20, 20), 40)):
        rest_positions = rng.uniform(-1, 1, (n_particles, 3))
        rest = np.linalg.norm(rest_positions[constraints[:, 1]] - rest_positions[constraints[:, 0]], axis=1)
        inverse_mass = np.ones(n_particles)
        inverse_mass[0] = 0.0
        positions = rest_positions + rng.normal(0, 0.01, rest_positions.shape)
        pinned = positions[0].copy()
        FastProjection(constraints, rest, inverse_mass).project(positions, max_steps=10)
        lengths = np.linalg.norm(positions[constraints[:, 1]] - positions[constraints[:, 0]], axis=1)
        assert np.max(np.abs(lengths / rest - 1)) < 1e-4
        np.testing.assert_array_equal(positions[0], pinned)


def test_colliders_push_particles_to_their_surface():
    from nrusd.capture.rigs.rope_sim import Box, Capsule, Ground

    points = np.array([[0.0, -0.2, 0.0], [0.05, 1.0, 0.01], [0.5, 1.0, 0.0], [3.0, 3.0, 3.0]])
    Ground().resolve(points, 0.0, 0.01)
    assert points[0, 1] == pytest.approx(0.01)
    Capsule(lambda t: (np.array([0.0, 1.0, -1.0]), np.array([0.0, 1.0, 1.0])), 0.1).resolve(points, 0.0, 0.01)
    assert np.hypot(points[1, 0], points[1, 1] - 1.0) == pytest.approx(0.11)
    Box((0.5, 1.0, 0.0), (0.05, 0.02, 0.2)).resolve(points, 0.0, 0.01)
    assert points[2, 1] == pytest.approx(1.03)  # out through the nearest (top) face
    np.testing.assert_array_equal(points[3], [3.0, 3.0, 3.0])  # far away: untouched


def test_rope_contacts_separate_crossing_segments():
    from nrusd.capture.rigs.rope_sim import RopeContacts

    # two links crossing 2 mm apart, one along x and one along z
    points = np.array([[-0.02, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.002, -0.02], [0.0, 0.002, 0.02]])
    RopeContacts(np.array([[0, 1], [2, 3]]), chain=np.array([0, 1]), index=np.array([0, 0])).resolve(points, 0.0, 0.005)
    assert points[2, 1] - points[0, 1] == pytest.approx(0.01)  # pushed apart to two particle radii
    assert points[0, 1] == pytest.approx(-0.004) and points[2, 1] == pytest.approx(0.006)  # half each
