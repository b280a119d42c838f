"""Leaf motion (2.5.4): rigid frames of three-marker leaves, and scaled, time-offset replay."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nrusd.errors import CaptureContentError, ParameterError
from nrusd.tree.leaf_motion import LeafMotionParams, captured_leaf_motion, leaf_frames, synthesize_leaf_motion

RATE = 100.0


def fluttering_leaves(n_frames=400, n_leaves=3, seed=0):
    """Leaves with known motion: rest markers rotated about the stem and moved. Returns markers, rotvecs, offsets."""
    rng = np.random.default_rng(seed)
    rest_local = np.array([[0.0, 0.0, 0.0], [0.04, 0.012, 0.0], [0.08, 0.0, 0.0]])  # stem, middle, end
    t = np.arange(n_frames) / RATE
    markers = np.zeros((n_frames, n_leaves, 3, 3))
    rotvecs = np.zeros((n_frames, n_leaves, 3))
    offsets = np.zeros((n_frames, n_leaves, 3))
    for leaf in range(n_leaves):
        base = rng.uniform(-1, 1, 3)
        rest = Rotation.from_rotvec(rng.normal(size=3))
        angle = 0.4 * np.sin(2 * np.pi * rng.uniform(1, 3) * t)[:, None] * np.array([0.3, 0.2, 0.93])
        moving = Rotation.from_rotvec(angle)
        offset = 0.01 * np.sin(2 * np.pi * 0.8 * t)[:, None] * np.array([1.0, 0.2, 0.5])
        for i in range(n_frames):
            markers[i, leaf] = base + offset[i] + (moving[i] * rest).apply(rest_local)
        rotvecs[:, leaf], offsets[:, leaf] = angle, offset
    return markers, rotvecs, offsets


def test_captured_motion_recovers_known_rotations_and_offsets():
    markers, rotvecs, offsets = fluttering_leaves()
    library = captured_leaf_motion(markers, rest_frames=slice(0, 1))
    # frame 0 has a zero rotation (sin 0), so the rest pose is the true rest pose
    np.testing.assert_allclose(library.rotations, rotvecs, atol=1e-9)
    np.testing.assert_allclose(library.offsets, offsets, atol=1e-12)
    quats = library.quaternions()
    np.testing.assert_allclose(np.linalg.norm(quats, axis=-1), 1.0)


def test_frames_are_orthonormal_and_degenerate_leaves_rejected():
    markers, _, _ = fluttering_leaves(n_frames=10)
    rotations, origins = leaf_frames(markers)
    np.testing.assert_allclose(np.swapaxes(rotations, -1, -2) @ rotations, np.broadcast_to(np.eye(3), rotations.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0)
    collinear = np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0]])
    with pytest.raises(CaptureContentError, match="collinear"):
        leaf_frames(collinear)
    gappy = markers.copy()
    gappy[3, 0, 1] = np.nan
    with pytest.raises(CaptureContentError, match="gaps"):
        captured_leaf_motion(gappy)


def test_synthesized_leaves_are_scaled_shifted_copies():
    markers, _, _ = fluttering_leaves()
    library = captured_leaf_motion(markers)
    params = LeafMotionParams(amplitude_range=(0.5, 1.5), max_time_offset=1.0, branch_coupling=0.0)
    motion, source = synthesize_leaf_motion(library, 50, RATE, params=params, seed=4)
    assert motion.rotations.shape == (library.n_frames, 50, 3)
    for leaf in range(50):
        ours = motion.rotations[:, leaf]
        lib = library.rotations[:, source[leaf]]
        # find the shift and scale: the synthesized leaf is a scaled, circularly shifted library leaf
        errors = [np.abs(ours - scale * np.roll(lib, -shift, axis=0)).max()
                  for shift in range(0, 101) for scale in [np.linalg.norm(ours) / max(np.linalg.norm(lib), 1e-12)]]
        assert min(errors) < 1e-9
        scale = np.linalg.norm(ours) / np.linalg.norm(lib)
        assert 0.5 - 1e-9 <= scale <= 1.5 + 1e-9
    again, _ = synthesize_leaf_motion(library, 50, RATE, params=params, seed=4)
    np.testing.assert_array_equal(again.rotations, motion.rotations)


def test_branch_coupling_scales_with_branch_motion():
    markers, _, _ = fluttering_leaves()
    library = captured_leaf_motion(markers)
    params = LeafMotionParams(amplitude_range=(1.0, 1.0), max_time_offset=0.0, branch_coupling=1.0)
    still, _ = synthesize_leaf_motion(library, 4, RATE, branch_scale=np.zeros(4), params=params)
    assert np.abs(still.rotations).max() == 0 and np.abs(still.offsets).max() == 0
    double, source = synthesize_leaf_motion(library, 4, RATE, branch_scale=np.full(4, 2.0), params=params)
    np.testing.assert_allclose(double.offsets, 2 * library.offsets[:, source])


def test_bad_parameters():
    with pytest.raises(ParameterError, match="amplitude_range"):
        LeafMotionParams(amplitude_range=(1.5, 0.5))
    with pytest.raises(ParameterError, match="branch_coupling"):
        LeafMotionParams(branch_coupling=2.0)


def test_collinear_leaves_of_the_rig_give_the_swing_of_their_axis():
    from nrusd.capture.rigs import ArtifactParams, make_scene
    from nrusd.capture.rigs.tree_scenes import MARKER_KINDS

    scene = make_scene("tree-leaves", 1, duration=6.0, artifacts=ArtifactParams.none())
    leaf = np.nonzero(scene.marker_kind == MARKER_KINDS.index("leaf"))[0]
    markers = scene.truth.positions[:, leaf].reshape(scene.n_frames, -1, 3, 3)  # stem, mid, end per leaf
    library = captured_leaf_motion(markers, rest_frames=slice(0, scene.stationary_frames))
    axis = markers[:, :, 2] - markers[:, :, 0]
    rest_axis = axis[: scene.stationary_frames].mean(axis=0)
    turned = Rotation.from_rotvec(library.rotations.reshape(-1, 3)).apply(
        np.broadcast_to(rest_axis, axis.shape).reshape(-1, 3)).reshape(axis.shape)
    cosine = np.sum(turned * axis, axis=-1) / np.linalg.norm(turned, axis=-1) / np.linalg.norm(axis, axis=-1)
    assert cosine.min() > 0.9999  # the recovered rotation carries each leaf axis onto its captured direction
    assert np.linalg.norm(library.rotations[scene.stationary_frames:], axis=-1).max() > np.radians(1)  # leaves move
