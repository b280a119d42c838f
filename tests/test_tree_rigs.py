"""Tree rigs with ground truth (2.3, 2.5.3, 4.3), procedural and QSM trees, and their synth layers."""
from __future__ import annotations

import numpy as np
import pytest

from nrusd.capture.rigs import ArtifactParams, make_scene
from nrusd.capture.rigs.tree_scenes import BRANCH, LEAF, LEAF_MARKER_OFFSETS, TIP
from nrusd.errors import CaptureFormatError, ParameterError
from nrusd.tree.procedural import ProceduralTreeParams, grow_procedural_tree
from nrusd.tree.qsm import capture_size_tree, read_qsm, read_qsm_csv, read_treeqsm_mat


@pytest.fixture(scope="module")
def branches():
    return make_scene("tree-branches", seed=3)


def test_procedural_sapling_is_capture_sized_and_deterministic():
    for seed in range(3):
        tree = grow_procedural_tree(seed=seed)
        height = tree.nodes[:, 1].max()
        assert 2.0 <= height <= 2.5
        n_children = np.bincount(tree.parent[1:], minlength=tree.n_nodes)
        assert np.all(tree.radius[n_children == 0] == pytest.approx(0.002))
        assert tree.radius[0] > 3 * tree.radius[n_children == 0].max()  # the pipe model thickens the trunk
    assert np.array_equal(grow_procedural_tree(seed=1).nodes, grow_procedural_tree(seed=1).nodes)
    assert not np.array_equal(grow_procedural_tree(seed=1).nodes[:50], grow_procedural_tree(seed=2).nodes[:50])
    with pytest.raises(ParameterError, match="first_branch"):
        ProceduralTreeParams(first_branch=1.2)


def test_branch_layout_spacing_and_truth_topology(branches):
    scene = branches
    assert 80 <= scene.n_markers <= 130  # 2.3: about 100 markers
    assert np.sum(scene.marker_parent < 0) == 1 and scene.marker_node[scene.marker_parent < 0][0] == 0
    rest = scene.truth.positions[0]
    child = np.flatnonzero(scene.marker_parent >= 0)
    same_branch = scene.marker_branch[child] == scene.marker_branch[scene.marker_parent[child]]
    gaps = np.linalg.norm(rest[child] - rest[scene.marker_parent[child]], axis=1)[same_branch]
    assert 0.06 < np.median(gaps) < 0.16 and gaps.max() < 0.23  # 8-15 cm along a branch (2.3)
    # every true parent marker lies on the path from its child to the root
    for marker in child:
        node, target = scene.marker_node[marker], scene.marker_node[scene.marker_parent[marker]]
        while node != target:
            node = scene.tree.parent[node]
            assert node >= 0
    tips = scene.marker_kind == TIP
    assert np.all(np.bincount(scene.tree.parent[1:], minlength=scene.tree.n_nodes)[scene.marker_node[tips]] == 0)


def test_phases_still_low_high_and_tip_gaps_in_high_wind(branches):
    scene = branches
    truth = scene.truth.positions
    still = slice(0, scene.stationary_frames)
    assert np.ptp(truth[still], axis=0).max() == 0.0
    assert np.all(scene.phase[still] == 0) and set(np.unique(scene.phase)) == {0, 1, 2}
    assert np.all(np.linalg.norm(scene.wind_velocity[still], axis=1) == 0)
    sway = np.linalg.norm(truth - truth[0], axis=-1)
    low, high = (np.percentile(sway[scene.phase == p], 99) for p in (1, 2))
    assert 0.002 < low < high
    speed = np.linalg.norm(scene.wind_velocity, axis=1)
    assert speed[scene.phase == 2].mean() > 2 * speed[scene.phase == 1].mean()
    seen = scene.visible_samples()
    tips, trunk_side = scene.marker_kind == TIP, scene.marker_kind == BRANCH
    missing = lambda phase, markers: 1 - seen[scene.phase == phase][:, markers].mean()  # noqa: E731
    assert missing(0, tips) == 0  # gaps start after the stationary prefix
    assert missing(2, tips) > 1.5 * missing(1, tips) and missing(2, tips) > missing(2, trunk_side)
    labels = scene.frames.labels
    assert np.sum(labels == -1) > 0  # ghosts
    frame_of = scene.frames.frame_of_point()
    pairs = frame_of[labels >= 0] * scene.n_markers + labels[labels >= 0]
    assert len(np.unique(pairs)) < len(pairs)  # split duplicates (2.4.1)
    # the fan stands upwind and blows at the crown
    to_crown = scene.tree.nodes.mean(axis=0) - scene.fan_position
    assert np.dot(to_crown, scene.wind_direction) > 0.8 * np.linalg.norm(to_crown[[0, 2]])


def test_tip_layout_uses_crown_tips_only():
    scene = make_scene("tree-tips", seed=2, duration=2.0, n_tips=30, artifacts=ArtifactParams.none())
    assert scene.n_markers == 30 and np.all(scene.marker_kind == TIP)
    n_children = np.bincount(scene.tree.parent[1:], minlength=scene.tree.n_nodes)
    assert np.all(n_children[scene.marker_node] == 0)
    centre = scene.tree.nodes[:, [0, 2]].mean(axis=0)
    reach = np.linalg.norm(scene.truth.positions[0][:, [0, 2]] - centre, axis=1)
    tips_all = np.linalg.norm(scene.tree.nodes[n_children == 0][:, [0, 2]] - centre, axis=1)
    assert np.median(reach) >= np.median(tips_all) - 0.05  # the periphery, not the inside
    again = make_scene("tree-tips", seed=2, duration=2.0, n_tips=30, artifacts=ArtifactParams.none())
    assert np.array_equal(scene.frames.positions, again.frames.positions)  # same seed, same capture
    with pytest.raises(ParameterError, match="n_tips"):
        make_scene("tree-tips", seed=0, duration=2.0, n_tips=10)


def test_leaves_carry_three_rigid_markers():
    scene = make_scene("tree-leaves", seed=1, duration=6.0, artifacts=ArtifactParams.none())
    leaf = np.flatnonzero(scene.marker_kind == LEAF)
    assert len(leaf) == 12
    stem, mid, end = leaf[0::3], leaf[1::3], leaf[2::3]
    assert np.array_equal(scene.marker_parent[mid], stem) and np.array_equal(scene.marker_parent[end], mid)
    positions = scene.truth.positions
    length = np.linalg.norm(positions[:, end] - positions[:, stem], axis=-1)
    assert np.allclose(length, LEAF_MARKER_OFFSETS[2] - LEAF_MARKER_OFFSETS[0], atol=1e-6)
    # the leaf flutters about its twig faster in wind than when still
    twig = positions[:, stem]
    flutter = np.linalg.norm(np.diff(positions[:, end] - twig, axis=0), axis=-1)
    assert flutter[: scene.stationary_frames - 1].max() == 0 and flutter[-200:].mean() > 0


def test_synth_writes_tree_truth_layers(run_cli, tmp_path):
    from nrusd.usd import check_file, open_stage, read_per_trace, read_traces
    from nrusd.usd.curves import read_curves

    code, out, err = run_cli("synth", "tree-leaves", "--seed", "4", "--duration", "2", "-o", tmp_path / "rig")
    assert code == 0, err
    files = sorted((tmp_path / "rig").glob("*.usd"))
    assert [f.name for f in files] == ["markers.usd", "tree.usd", "truth.usd"]
    for path in files:
        assert not [p for p in check_file(path) if p.severity == "error"]
    scene = make_scene("tree-leaves", seed=4, duration=2.0)
    truth_stage = open_stage(files[2])
    per_trace = read_per_trace(truth_stage, "/Capture/Traces")
    assert np.array_equal(per_trace["parent"], scene.marker_parent)
    assert np.array_equal(per_trace["node"], scene.marker_node)
    traces = read_traces(truth_stage, "/Capture/Traces")
    assert np.allclose(traces.positions, scene.truth.positions, atol=1e-6)
    tree_stage = open_stage(files[1])
    points, counts = read_curves(tree_stage, "/Capture/Tree")
    chains = scene.tree.branches()
    np.testing.assert_array_equal(counts, [len(chain) for chain in chains])
    np.testing.assert_allclose(points, scene.node_positions[:, np.concatenate(chains)], atol=1e-5)
    markers_stage = open_stage(files[0])
    capture = markers_stage.GetPrimAtPath("/Capture")
    assert np.allclose(capture.GetAttribute("nrusd:capture:fanPosition").Get(), scene.fan_position)
    wind = tree_stage.GetPrimAtPath("/Capture/Wind").GetAttribute("nrusd:wind:velocity")
    assert np.allclose(wind.Get(190), scene.wind_velocity[190], atol=1e-5)


def test_qsm_trees_scaled_to_capture_size(shared_data):
    big = read_treeqsm_mat(shared_data / "treeqsm" / "qsm.mat")
    assert big.n_nodes > 7000 and big.nodes[:, 1].max() == pytest.approx(25.7, abs=0.3)  # PROVENANCE: 25.7 m
    small = read_qsm_csv(shared_data / "rtwig" / "QSM.csv")
    assert small.n_nodes == 1150 and small.nodes[:, 1].max() == pytest.approx(3.7, abs=0.1)
    for tree in (big, small):
        sized = capture_size_tree(tree)
        assert sized.nodes[:, 1].max() <= 2.2 + 1e-9 and sized.nodes[:, 1].max() > 1.9
        assert 50 < sized.n_nodes <= 1200 and len(sized.branches()) >= 10
    scene = make_scene("tree-branches", seed=0, duration=2.0, qsm=str(shared_data / "rtwig" / "QSM.csv"))
    assert scene.n_markers > 50


def test_bad_qsm_files(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(CaptureFormatError):
        read_qsm_csv(empty)
    wrong = tmp_path / "wrong.csv"
    wrong.write_text("a,b\n1,2\n")
    with pytest.raises(CaptureFormatError, match="columns missing"):
        read_qsm_csv(wrong)
    garbage = tmp_path / "garbage.mat"
    garbage.write_bytes(b"not matlab")
    with pytest.raises(CaptureFormatError):
        read_treeqsm_mat(garbage)
    with pytest.raises(CaptureFormatError, match="QSM files"):
        read_qsm(tmp_path / "tree.txt")
